"""Extreme stacks: each gets a clear error or a documented behaviour, never a silent law."""

import numpy as np
import pytest

from emulsion_fit import StackError
from emulsion_fit.detection import detect_droplets
from emulsion_fit.pipeline import fit_stack
from emulsion_fit.stack_io import Stack
from emulsion_fit.synth import synthesize

FAST = dict(n_sweeps=3, polish_iterations=1, n_bootstrap=20)


def test_single_droplet_is_refused():
    stack, _, _ = synthesize(np.array([[5.0, 5.0, 5.0]]), np.array([3.4]), shape=(25, 50, 50))
    with pytest.raises(StackError, match="1 droplet detected"):
        fit_stack(stack, progress=False, **FAST)


def test_separated_droplets_have_no_contacts_and_no_law():
    c = np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 13.0], [5.0, 13.0, 9.0]])
    stack, truth, _ = synthesize(c, np.array([3.2, 3.3, 3.1]), shape=(25, 90, 90))
    assert len(truth["contacts"]) == 0
    with pytest.raises(StackError, match="usable contacts"):
        fit_stack(stack, progress=False, **FAST)


def test_constant_image_is_refused():
    with pytest.raises(StackError, match="constant"):
        fit_stack(Stack(np.full((20, 40, 40), 90, np.uint8), (0.4, 0.2, 0.2)), progress=False)


def test_mostly_saturated_image_is_refused():
    stack, _, _ = synthesize(
        np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 11.4]]),
        np.array([3.4, 3.4]),
        shape=(25, 50, 85),
        droplet_grey=300.0,
    )
    with pytest.raises(StackError, match="saturated"):
        fit_stack(stack, progress=False, **FAST)


def test_saturated_facets_are_flagged_and_left_out(small_pair_stack):
    # facets at 900 grey clip at 255: their integral is too small, so they must not enter the fit
    from emulsion_fit.annealing import weight_map
    from emulsion_fit.detection import estimate_grey_levels
    from emulsion_fit.pipeline import DEFAULT_OPTIONS, _measure, _select

    stack0, truth = small_pair_stack
    stack, truth, _ = synthesize(
        truth["centres_um"],
        truth["radii_um"],
        shape=stack0.shape,
        facet_grey=900.0,
        area_scatter=0.0,
        seed=2,
    )
    assert (stack.image == 255).any()
    lv = estimate_grey_levels(stack)
    con, _, _ = _measure(
        stack,
        truth["centres_um"],
        truth["sphere_radii_um"],
        weight_map(stack, lv),
        lv.noise,
        900.0,
        0.4,
    )
    assert con.saturated.any()
    sel = _select(con, dict(DEFAULT_OPTIONS, min_xi_um=0.0))
    assert not np.any(sel & con.saturated)


def test_droplets_cut_by_border_are_detected_and_their_edge_contacts_dropped():
    # two droplets straddling the x = 0 face touch across a facet that leaves the image
    c = np.array([[5.0, 5.0, 0.5], [5.0, 11.4, 0.5], [5.0, 8.2, 6.0]])
    r = np.array([3.4, 3.4, 3.4])
    stack, truth, _ = synthesize(c, r, shape=(25, 85, 60), area_scatter=0.0)
    d = detect_droplets(stack)
    assert d.cut_by_border.sum() >= 2
    from emulsion_fit.contacts import measure_contacts

    con = measure_contacts(
        stack,
        truth["centres_um"],
        truth["sphere_radii_um"],
        np.zeros(stack.shape, np.float32),
        1.0,
        48.0,
        pairs=truth["contacts"],
    )
    k = {tuple(p): i for i, p in enumerate(truth["contacts"])}
    assert not con.inside[k[(0, 1)]]  # its facet is centred on the x = 0 face


def _fit_20um(**synth_options):
    """A 20 um stack of the synth generator (~40 usable contacts), fitted briefly."""
    stack, truth, _ = synthesize(box_length_um=20.0, seed=3, **synth_options)
    return fit_stack(stack, progress=False, n_sweeps=3, polish_iterations=1, n_bootstrap=50)


def _codes(result):
    return {w["code"] for w in result.warnings}


def test_facets_below_one_voxel_warn_that_b_is_not_measured():
    # a = 60 plants facets of median 0.012 um^2, 0.3 of a voxel's 0.04 um^2: A_mea is noise
    # (the selection keeps faint contacts, so only the significance check can tell)
    r = _fit_20um(area_prefactor=60.0)
    assert r.checks["facet_median_significance"] < 3.0
    assert "facets_unresolved" in _codes(r)


def test_the_unresolved_facet_warning_fires_below_its_threshold_only():
    from emulsion_fit.diagnostics import result_warnings

    assert [w["code"] for w in result_warnings({"facet_median_significance": 1.9})] == [
        "facets_unresolved"
    ]
    assert result_warnings({"facet_median_significance": 27.7}) == []


@pytest.mark.slow
@pytest.mark.parametrize(
    "synth_options",
    [dict(photons_per_grey=0.0, read_noise_grey=0.0), dict(polydispersity=0.0)],
    ids=["noise-free", "one-droplet-size"],
)
def test_noise_free_and_monodisperse_stacks_are_fitted_without_warnings(synth_options):
    # neither is an extreme for the pipeline: the noise model falls to quantisation only
    # (gain 0) and one droplet size still gives a range of xi; the law covers the plant
    r = _fit_20um(**synth_options)
    lo, hi = r.fit_after.ci_area_exponent
    assert lo < 0.78 < hi
    assert abs(r.fit_after.area_prefactor / 2.67 - 1) < 0.15
    assert not _codes(r)
    if synth_options.get("photons_per_grey") == 0.0:
        assert r.calibration["noise_model"]["gain"] == 0.0
        assert r.calibration["noise_model"]["offset_grey2"] < 1 / 12  # rounding only


def test_estimator_split_is_silent_when_both_estimators_read_the_areas_and_fires_otherwise():
    """Two area estimators of the same contacts: reading the same areas to within their
    noise, their exponents agree; one that stretches the small facets (a rim or film
    deficit) moves b by several sigma and warns."""
    from types import SimpleNamespace

    from emulsion_fit.diagnostics import estimator_split, result_warnings
    from emulsion_fit.fit import fit_power_law

    rng = np.random.default_rng(7)
    true = np.exp(rng.uniform(np.log(0.2), np.log(3.0), 300))
    a_cal = 2.67 * true**0.78 * np.exp(rng.normal(0, 0.1, true.size))
    sigma = np.full(true.size, 0.03)

    def contacts(area):
        return SimpleNamespace(
            area_mea_um2=area,
            area_cal_um2=a_cal,
            area_sigma_um2=sigma,
            area_cal_sigma_um2=0.05 * a_cal,
        )

    kw = dict(n_bootstrap=200, seed=0)
    matched = true + rng.normal(0, 0.03, true.size)
    fit = fit_power_law(matched, a_cal, sigma, sigma_area_cal_um2=0.05 * a_cal, **kw)
    selected = np.ones(true.size, bool)
    same = estimator_split(
        contacts(true + rng.normal(0, 0.03, true.size)), selected, fit, "matched", "integral", kw
    )
    assert same["sigmas"] < 3 and not result_warnings({"estimator_split": same})
    stretched = estimator_split(contacts(true**1.25), selected, fit, "matched", "integral", kw)
    assert stretched["difference"] == pytest.approx(0.78 / 1.25 - 0.78, abs=0.03)
    assert stretched["sigmas"] > 3
    assert [w["code"] for w in result_warnings({"estimator_split": stretched})] == [
        "estimator_split"
    ]
    # the conservative error: independent intervals in quadrature
    assert estimator_split(contacts(matched), selected, fit, "m", "i", kw)["sigmas"] < 1e-6


def test_interval_with_systematic_widens_by_each_warned_split_only():
    """Half of each warned split's difference joins the interval's half-width in quadrature;
    a split that stayed silent, or no warning at all, leaves the interval alone."""
    from types import SimpleNamespace

    from emulsion_fit.diagnostics import interval_with_systematic

    fit = SimpleNamespace(area_exponent=0.80, ci_area_exponent=(0.77, 0.83))
    checks = {"orientation_split": {"difference": 0.08}, "estimator_split": {"difference": -0.06}}

    def warned(*codes):
        return [{"code": c} for c in codes]

    assert interval_with_systematic(fit, checks, warned("contact_residual")) is None
    (lo, hi), names = interval_with_systematic(fit, checks, warned("orientation_split"))
    assert names == ["orientation_split"]
    assert (lo, hi) == pytest.approx((0.80 - 0.05, 0.80 + 0.05))  # hypot(0.03, 0.04)
    (lo, hi), names = interval_with_systematic(
        fit, checks, warned("estimator_split", "orientation_split")
    )
    assert names == ["orientation_split", "estimator_split"]
    half = np.sqrt(0.03**2 + 0.04**2 + 0.03**2)
    assert (lo, hi) == pytest.approx((0.80 - half, 0.80 + half))
    # a warning whose check was not recorded (the other fit failed) adds nothing
    assert interval_with_systematic(fit, {}, warned("estimator_split")) is None
