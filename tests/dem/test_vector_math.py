"""The tabulated power used for non-integer force exponents, against 80-bit numpy.power."""

import numpy as np
import pytest

from dem._kernels.vector_math import power_block, power_table


@pytest.mark.parametrize("p", [0.2820512820512822, 0.5, 1.0, 1e-4, -1.7, 2.3])
def test_power_block_matches_numpy_power(p):
    rng = np.random.default_rng(4)
    x = 10.0 ** rng.uniform(-40, 10, 5000)  # R xi in m^2 and beyond
    x = np.concatenate(
        [x, [1.0, 2.0, np.sqrt(2.0), np.nextafter(np.sqrt(2.0), 2), 2.3e-308]]
    )  # normal doubles only
    x = x[np.abs(p * np.log(x)) < 700]  # the documented domain
    out = np.empty_like(x)
    power_block(x, power_table(p), out, x.size, np.empty_like(x))
    exact = np.power(x.astype(np.longdouble), np.longdouble(p))
    # three roundings: the table's 2^(e p), its m0^p and the product
    assert np.max(np.abs(out - exact) / exact) < 1e-15


@pytest.mark.parametrize("p", [-0.5, 0.282, 0.5, 2.3])
def test_power_of_zero_and_subnormals_is_zero_and_of_inf_nan(p):
    """The force multiplies the power by the overlap, so 0 stands for x**p where x is 0 or
    subnormal (the product underflows for p > -1); a non-finite x gives NaN, for the
    blow-up checks."""
    x = np.array([0.0, 5e-324, 1e-310, np.inf, np.nan, 1.0])
    out = np.empty_like(x)
    power_block(x, power_table(p), out, len(x), np.empty_like(x))
    np.testing.assert_array_equal(out[:3], 0.0)
    assert np.isnan(out[3]) and np.isnan(out[4]) and out[5] == pytest.approx(1.0, rel=1e-15)
