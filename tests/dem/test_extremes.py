"""The engine at its extremes (issue 11): stability limits, tiny and large overlaps, huge
boxes, the blow-up check of frictional relaxations, limits of the laws and of the fits.

Each test states the number it measured. References are closed forms (Eqs. 1, 8 and
4 pi sigma xi; the Verlet bound omega dt < 2 of the dynamical matrix; the pressure of a
compressed crystal), exact arithmetic on the stored coordinates (``decimal``), conservation
laws and dimensional analysis.
"""

import math
from decimal import Decimal, localcontext

import numpy as np
import pytest

from dem import laws, measure

from .builders import GLASS, R_GRAIN, engine_for, paper_emulsion_law

EPS = np.finfo(float).eps

# --- tiny overlaps, far from the origin, boxes of 10^3 diameters ------------------------------


def _law(name):
    if name == "hertz":
        return laws.hertz_mindlin(friction=0.0, **GLASS)
    if name == "linear":
        return laws.linear(9.8e-3, R_GRAIN)
    return paper_emulsion_law()


def _closed_form_force(name, overlap, r_eff):
    """F_n (N) at half-overlap ``overlap`` (m) and reduced radius ``r_eff`` (m), written out
    from the paper rather than taken from :mod:`dem.laws`."""
    if name == "hertz":  # Eq. 1: (2/3) k_n R^1/2 xi^3/2, k_n = 4G/(1-nu)
        k_n = 4 * GLASS["shear_modulus"] / (1 - GLASS["poisson_ratio"])
        return 2 / 3 * k_n * math.sqrt(r_eff) * overlap**1.5
    if name == "linear":
        return 4 * math.pi * 9.8e-3 * overlap
    # Eq. 8 from the law file: f = c sigma l (R/l)^(n-1) (xi/l)^n, l = 1 um, n = 1/0.78
    n, um = 1 / 0.78, 1e-6
    c = (math.pi / 2.67) ** n
    return c * 9.8e-3 * um * (r_eff / um) ** (n - 1) * (overlap / um) ** n


def _exact_overlap(x_i, x_j, shift, r_i, r_j):
    """xi = (R_i + R_j - |x_i - x_j + shift|) / 2 of the stored doubles, in 50-digit
    arithmetic: the overlap the engine should see, whatever the rounding of the placement."""
    with localcontext() as ctx:
        ctx.prec = 50
        d2 = sum((Decimal(x_i[a]) - Decimal(x_j[a]) + Decimal(shift[a])) ** 2 for a in range(3))
        return float((Decimal(r_i) + Decimal(r_j) - d2.sqrt()) / 2)


BIG_BOX = 1e3 * 2 * R_GRAIN  # 10^3 diameters


@pytest.mark.parametrize("name", ["hertz", "emulsion", "linear"])
@pytest.mark.parametrize("where", ["near the origin", "near 1e3 diameters", "across the face"])
def test_pair_force_at_overlap_1e_minus_9_radius_in_a_box_of_1e3_diameters(name, where):
    """Two spheres (R and 0.7 R) at xi = 1e-9 R, oblique, in a periodic box of 10^3
    diameters: near the origin, near the far corner (coordinates ~2e3 R, whose spacing of
    doubles is 4e-13 R, 4e-4 of the overlap) and straddling the corner of the box, so that
    the pair touches through the periodic image on all three axes.

    Reference: the closed form at the overlap of the stored coordinates in exact
    arithmetic. Bound: 4 n eps (R_i + R_j) / xi = 2.2e-6 for Hertz, the round-off of
    |x_i - x_j| ~ 2R. Measured: 3e-8 to 9e-8 inside the box (near 0 and near 1e3 D alike),
    at most 3.4e-7 across the face. Before the box shift was taken off the coordinate near
    L (``forces._branch``), (x_i - x_j) + L lost eps L across the face: 6.0e-5 (Hertz), and
    4.0e-5 of the overlap in :mod:`dem.measure`, whose pressure now obeys the same bound.
    """
    law = _law(name)
    r = np.array([R_GRAIN, 0.7 * R_GRAIN])
    r_eff = 2 * r[0] * r[1] / (r[0] + r[1])
    overlap = 1e-9 * R_GRAIN
    centre = {
        "near the origin": np.full(3, 3 * R_GRAIN),
        "near 1e3 diameters": np.full(3, BIG_BOX - 3 * R_GRAIN),
        "across the face": np.zeros(3),
    }[where]
    normal = np.array([1.0, 2.0, -0.5]) / math.sqrt(5.25)
    d = r.sum() - 2 * overlap
    x = np.array([centre + 0.5 * d * normal, centre - 0.5 * d * normal]) % BIG_BOX
    shift = -BIG_BOX * np.rint((x[0] - x[1]) / BIG_BOX)
    assert (where == "across the face") == bool(np.all(shift != 0))
    exact = _exact_overlap(x[0], x[1], shift, r[0], r[1])
    assert exact == pytest.approx(overlap, rel=1e-3)
    expected = _closed_form_force(name, exact, r_eff)
    bound = 4 * law.exponent * EPS * r.sum() / exact

    e = engine_for(x, r, BIG_BOX, law, density=1000.0)
    force = e.state.force[0]
    assert np.linalg.norm(force) / expected - 1 == pytest.approx(0, abs=bound)
    np.testing.assert_array_equal(e.state.force[1], -force)
    # the force is along the branch vector of the stored coordinates
    branch = x[0] - x[1] + shift
    np.testing.assert_allclose(force / np.linalg.norm(force), branch / np.linalg.norm(branch))

    net = measure.contact_network(x, r, BIG_BOX, law)
    assert net.n_contacts == 1
    virial = (r.sum() - 2 * exact) * expected  # r . F of the one contact
    pressure = measure.pressure(net, BIG_BOX)
    assert pressure / (virial / (3 * BIG_BOX**3)) - 1 == pytest.approx(0, abs=bound)


PHI_FCC = math.pi / (3 * math.sqrt(2))  # touching face-centred cubic spheres


def compressed_fcc(cells, strain, offset=0.0):
    """A periodic fcc crystal of ``4 cells^3`` spheres of radius R_GRAIN, compressed
    affinely so that every one of its 12 contacts per sphere has xi = strain R; shifted
    by ``offset`` (m). Returns positions (m), radii (m), box side (m)."""
    lattice = 2 * math.sqrt(2) * R_GRAIN * (1 - strain)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    cell = np.array(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij")).reshape(3, -1).T
    x = ((cell[:, None, :] + basis[None]) * lattice).reshape(-1, 3) + 0.25 * lattice
    return x + offset, np.full(len(x), R_GRAIN), cells * lattice


@pytest.mark.parametrize("name", ["hertz", "emulsion", "linear"])
@pytest.mark.parametrize("offset_diameters", [0.0, 1e3])
def test_pressure_follows_the_law_power_down_to_phi_minus_phi_c_of_1e_minus_9(
    name, offset_diameters
):
    """A compressed fcc crystal (108 spheres) jams at phi_c = pi / (3 sqrt 2) with all
    12 contacts per sphere at xi = R epsilon, so P = 2 N d F(xi) / V with d = 2R(1 - eps)
    exactly. phi - phi_c from 1e-9 (xi = 4.5e-10 R) to 1e-4, the crystal at the origin or
    shifted by 10^3 diameters (then wrapped into the box by the measurement).

    Measured: P within 4.4e-7 of the closed form at every point (worst at phi - phi_c =
    1e-9, tolerance 1e-6); the threshold fit (phi_c free, as ``dem analyze`` fits)
    recovers phi_c to 2e-14 and the law's exponent n to 4.4e-6 (Hertz; the curvature of
    P in phi - phi_c over the range, tolerance 2e-5), the interval holding n.
    """
    from dem.analysis import fits

    law = _law(name)
    excess = np.logspace(-9, -4, 6)
    pressure, expected = [], []
    for dphi in excess:
        strain = 1 - (PHI_FCC / (PHI_FCC + dphi)) ** (1 / 3)
        x, r, box = compressed_fcc(3, strain, offset_diameters * 2 * R_GRAIN)
        net = measure.contact_network(x, r, box, law)
        assert net.n_contacts == 6 * len(r)
        pressure.append(measure.pressure(net, box))
        force = _closed_form_force(name, strain * R_GRAIN, R_GRAIN)
        expected.append(2 * len(r) * 2 * R_GRAIN * (1 - strain) * force / box**3)
    np.testing.assert_allclose(pressure, expected, rtol=1e-6)
    phi = PHI_FCC + excess
    fit = fits.threshold_power_law_fit(phi, pressure, lowest_threshold=phi.min() - 0.1)
    assert fit.threshold == pytest.approx(PHI_FCC, abs=1e-12)
    assert fit.exponent == pytest.approx(law.exponent, abs=2e-5)
    assert fit.exponent_interval[0] <= law.exponent <= fit.exponent_interval[1]
