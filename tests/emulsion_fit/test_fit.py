"""Errors-in-variables fit of ln A_cal against ln A_mea."""

import numpy as np
import pytest

from emulsion_fit import StackError
from emulsion_fit.fit import fit_power_law


@pytest.mark.parametrize("method", ["effective_variance", "moment", "deming", "ols"])
@pytest.mark.parametrize("a,b", [(2.67, 0.78), (2.0, 0.7), (3.5, 0.9)])
def test_exact_power_law_is_recovered(method, a, b):
    # reference: the power law itself, A_cal = a A_mea^b without noise
    A = np.geomspace(0.1, 10, 60)
    f = fit_power_law(A, a * A**b, method=method, n_bootstrap=50)
    assert f.area_exponent == pytest.approx(b, abs=1e-10)
    assert f.area_prefactor == pytest.approx(a, rel=1e-10)
    assert f.ci_area_exponent[0] <= b + 1e-9 and f.ci_area_exponent[1] >= b - 1e-9


def test_moment_estimator_corrects_attenuation_that_biases_ols():
    # reference: known x-error variance; OLS slope is attenuated by Sxx/(Sxx + sx^2)
    rng = np.random.default_rng(4)
    b_m, b_o = [], []
    for _ in range(20):
        A = np.exp(rng.uniform(-1.5, 1.5, 400))
        y = 2.67 * A**0.78 * np.exp(rng.normal(0, 0.1, A.size))
        sx = 0.3
        A_obs = A * np.exp(rng.normal(0, sx, A.size))
        b_m.append(
            fit_power_law(A_obs, y, sx * A_obs, method="moment", n_bootstrap=10).area_exponent
        )
        b_o.append(fit_power_law(A_obs, y, method="ols", n_bootstrap=10).area_exponent)
    assert np.mean(b_m) == pytest.approx(0.78, abs=0.01)
    att = 0.75 / (0.75 + 0.09)  # var of U(-1.5, 1.5) = 0.75
    assert np.mean(b_o) == pytest.approx(0.78 * att, abs=0.01)


def _plant_like(rng, n=200, a=2.67, b=0.78, scatter=0.1, noise_um2=0.08):
    """Contacts as the synthesiser makes them: geometry first, facet area with scatter + noise."""
    A_cal = np.exp(rng.uniform(np.log(0.5), np.log(8.0), n))
    eps = np.exp(rng.normal(0, scatter, n))
    A_true = (A_cal / (a * eps)) ** (1 / b)
    A_mea = A_true + rng.normal(0, noise_um2, n)
    return A_mea, A_cal, np.full(n, noise_um2)


def test_effective_variance_is_unbiased_for_the_plant_noise_model_where_loglog_is_not():
    # reference: the planted b; the log-log fit of A_cal on A_mea is attenuated by the scatter
    # in the facet area at given geometry (the plant's model), and cannot take A_mea <= 0
    rng = np.random.default_rng(5)
    b_ev, b_ols, a_ev = [], [], []
    for _ in range(12):
        A_mea, A_cal, s = _plant_like(rng, n=400)
        f = fit_power_law(A_mea, A_cal, s, n_bootstrap=2)
        b_ev.append(f.area_exponent)
        a_ev.append(f.area_prefactor)
        pos = A_mea > 0
        b_ols.append(
            fit_power_law(A_mea[pos], A_cal[pos], method="ols", n_bootstrap=2).area_exponent
        )
    assert np.mean(b_ev) == pytest.approx(0.78, abs=0.01)
    # the plant's a is the median law's (median(eps) = 1); standard error of the mean ~0.3 %
    assert np.mean(a_ev) == pytest.approx(2.67, rel=0.01)
    assert np.mean(b_ols) < 0.76


def test_bootstrap_interval_covers_truth_at_roughly_nominal_rate():
    rng = np.random.default_rng(7)
    hits = 0
    trials = 25
    for k in range(trials):
        A_mea, A_cal, s = _plant_like(rng)
        f = fit_power_law(A_mea, A_cal, s, n_bootstrap=100, seed=k)
        hits += f.ci_area_exponent[0] <= 0.78 <= f.ci_area_exponent[1]
    assert hits >= 20  # 95 % nominal; P(hits < 20) ~ 1e-3 for a correct interval


def test_too_few_contacts_is_an_error():
    with pytest.raises(StackError, match="usable contacts"):
        fit_power_law(np.array([1.0, 2.0]), np.array([1.0, 2.0]))


def test_a_start_outside_the_exponent_bounds_gives_a_fit_at_the_bound_not_an_error():
    # the effective-variance start comes from a log-log regression, which degenerate data
    # (facets below the noise) can put past b = 5; the fit then stops at the bound, flagged
    A = np.geomspace(0.5, 2, 40)
    noisy = A**8 * np.exp(np.random.default_rng(0).normal(0, 0.05, A.size))
    f = fit_power_law(A, noisy, np.full(A.size, 0.01), n_bootstrap=20)
    assert f.area_exponent == pytest.approx(5.0) and f.at_bound


def test_frozen_variance_solve_matches_scipy_least_squares():
    # the compiled Gauss-Newton of each reweighting step against scipy's trust-region solver
    # on the same frozen variances: the same minimum, inside the bounds and on them
    from scipy.optimize import least_squares

    from emulsion_fit.fit import _BOUNDS_HI, _BOUNDS_LO, _frozen_variance_solve

    rng = np.random.default_rng(11)
    for true_b, lo_b in ((0.85, 0.2), (0.85, 0.95)):  # the second puts the minimum on a bound
        lo = np.array([lo_b, _BOUNDS_LO[1]])
        A_c = np.exp(rng.uniform(np.log(0.2), np.log(8.0), 300))
        mu = (A_c / 2.2) ** (1 / true_b)
        sq = 0.05 + 0.1 * mu
        A_m = mu + rng.normal(0, 1, 300) * sq

        def resid(p):
            return (A_m - np.exp((np.log(A_c) - p[1]) / p[0])) / sq

        ref = least_squares(resid, [1.0, 0.5], bounds=(lo, _BOUNDS_HI), xtol=1e-14, ftol=1e-14)
        x = np.array([1.0, 0.5])
        _frozen_variance_solve(A_m, np.log(A_c), sq, x, lo, _BOUNDS_HI)
        np.testing.assert_allclose(x, ref.x, rtol=0, atol=1e-7)
        if lo_b > 0.85:
            assert x[0] == lo_b


def _contacts(area_mea, area_cal, sigma):
    from types import SimpleNamespace

    return SimpleNamespace(
        area_mea_um2=area_mea,
        area_cal_um2=area_cal,
        area_sigma_um2=np.full_like(area_mea, sigma),
        area_cal_sigma_um2=None,
    )


@pytest.mark.parametrize("offset_um2", [0.0, 0.05])
def test_rim_split_sees_a_size_independent_area_deficit(offset_um2):
    """An unmodelled rounded contact line takes the same area off every facet, so the sharp
    model's b falls; the rim split compares it with the reading that has the area back and
    warns when they differ by > 3 sigma, and only then (plant b = 0.80, 300 contacts; measured
    with 0.05 um^2 taken off: b 0.656 against 0.810)."""
    from emulsion_fit.diagnostics import result_warnings, rim_split

    rng = np.random.default_rng(5)
    # the plant's noise model: A_cal = a eps A_true^b, the scatter eps in the facet area
    a_cal = np.exp(rng.normal(np.log(0.9), 0.5, 300))
    a_true = (a_cal / (2.5 * np.exp(rng.normal(0.0, 0.08, 300)))) ** (1 / 0.8)
    a_mea = a_true + rng.normal(0.0, 0.01, 300)
    everyone = np.ones(300, bool)
    kw = dict(n_bootstrap=300)
    sharp = _contacts(a_mea - offset_um2, a_cal, 0.01)
    fit = fit_power_law(sharp.area_mea_um2, a_cal, sharp.area_sigma_um2, **kw)
    rim = {"k_um": 0.14 if offset_um2 else 0.0, "se_um": 0.002}
    check = rim_split(_contacts(a_mea, a_cal, 0.01), everyone, fit, rim, kw)
    warned = [w for w in result_warnings(dict(rim_split=check)) if w["code"] == "rim_split"]
    assert check["b_other"] == pytest.approx(0.80, abs=0.03)
    if offset_um2:
        assert fit.area_exponent < 0.75
        assert check["difference"] > 0.05 and check["sigmas"] > 3.0
        assert len(warned) == 1 and "0.140 um" in warned[0]["message"]
    else:
        assert abs(check["difference"]) < 1e-12 and not warned
