"""Imaging calibration from the image: noise model, PSF and levels, facet sheet brightness,
area estimators against closed forms, and the model checks (emulsion_fit.calibration,
emulsion_fit.diagnostics). Stacks come from both generators: ``synth`` (exact partial
volumes) and the independently written ``phantom`` (point-sampled, FFT blur)."""

import numpy as np
import pytest

from emulsion_fit import StackError
from emulsion_fit.calibration import (
    NoiseModel,
    calibrate_facet_sheet,
    edge_voxels,
    estimate_noise_model,
    estimate_psf,
)
from emulsion_fit.detection import GreyLevels
from emulsion_fit.stack_io import Stack

VOX = np.array([0.4, 0.2, 0.2])
#: four well separated droplets: every edge voxel depends on one droplet only
CENTRES = np.array([[6.0, 6.0, 6.0], [6.0, 6.0, 16.0], [6.0, 16.0, 6.0], [6.0, 16.0, 16.0]])
RADII = np.array([3.4, 3.0, 3.8, 3.4])
SHAPE = (30, 110, 110)


def _spheres(psf, photons_per_grey=None, seed=0):
    from emulsion_fit.reconstruction import render_image_model

    img = render_image_model(SHAPE, VOX, psf, CENTRES, RADII, 30.0, 90.0, supersample=4)
    if photons_per_grey:
        rng = np.random.default_rng(seed)
        img = rng.poisson(img * photons_per_grey) / photons_per_grey
        img = img + rng.normal(0, 2.0, img.shape)
    return Stack(np.clip(np.rint(img), 0, 255).astype(np.uint8), VOX, psf)


def test_noise_model_recovers_photon_and_read_noise():
    # two flat slabs: var(I) = I / photons + read^2 + 1/12 (rounding)
    rng = np.random.default_rng(1)
    level = np.where(np.arange(40)[:, None, None] < 20, 30.0, 90.0) * np.ones((40, 64, 64))
    img = rng.poisson(level * 4.0) / 4.0 + rng.normal(0, 2.0, level.shape)
    stack = Stack(np.clip(np.rint(img), 0, 255).astype(np.uint8), VOX, (0.5, 0.17, 0.17))
    nm = estimate_noise_model(stack, GreyLevels(30.0, 90.0, 5.0, 0.0))
    for grey in (30.0, 90.0):
        true = np.sqrt(grey / 4.0 + 4.0 + 1 / 12)
        assert nm.sigma(grey) == pytest.approx(true, rel=0.05)
    assert nm.gain == pytest.approx(0.25, rel=0.15)


@pytest.mark.parametrize("psf", [(0.5, 0.17, 0.17), (0.3, 0.12, 0.12), (0.7, 0.25, 0.25)])
def test_psf_recovered_from_sphere_edges(psf):
    stack = _spheres(psf)
    # a start 30 % off in every sigma and droplets 0.1 um off
    est = estimate_psf(
        stack,
        CENTRES + 0.05,
        RADII + 0.1,
        GreyLevels(30, 90, 1, 0),
        np.ones(SHAPE, np.uint8),
        NoiseModel(0.0, 1.0, 0),
        initial_sigma_um=1.3 * np.asarray(psf),
    )
    # the closed-form edge model is exact to a few per cent for an anisotropic PSF
    np.testing.assert_allclose(est.psf_sigma_um, psf, rtol=0.04)
    np.testing.assert_allclose(est.radii_um, RADII, atol=0.02)
    # levels to 1 grey (1 % of the contrast)
    assert est.background_grey == pytest.approx(30.0, abs=0.6)
    assert est.droplet_grey == pytest.approx(90.0, abs=0.6)


def test_psf_with_noise_has_honest_errors_and_chi2():
    psf = (0.5, 0.17, 0.17)
    stack = _spheres(psf, photons_per_grey=4.0)
    nm = NoiseModel(0.25, 4.0 + 1 / 12, 0)
    est = estimate_psf(
        stack, CENTRES, RADII, GreyLevels(30, 90, 5, 0), np.ones(SHAPE, np.uint8), nm
    )
    assert est.reduced_chi2 == pytest.approx(1.0, abs=0.1)
    assert np.all(est.psf_sigma_se_um > 0)
    np.testing.assert_allclose(est.psf_sigma_um, psf, rtol=0.05)


def test_psf_of_the_independent_generator():
    """The phantom renders by point sampling and FFT blur: nothing shared with our model."""
    from emulsion_fit.phantom import render_phantom

    c = CENTRES[:, [0, 1, 2]] + np.array([2.0, 0, 0])
    stack, truth, _ = render_phantom(
        centres_um=c,
        radii_um=RADII,
        box_length_um=22.0,
        voxel_size_um=(0.3, 0.2, 0.2),
        psf_sigma_um=(0.55, 0.15, 0.15),
        shape="truncated_spheres",
        noise=False,
    )
    # phantom voxel k is centred at k d; ours at (k + 1/2) d
    centres = truth["centres_um"] + 0.5 * np.array([0.3, 0.2, 0.2])
    est = estimate_psf(
        stack,
        centres,
        truth["radii_um"],
        GreyLevels(35, 95, 1, 0),
        np.ones(stack.shape, np.uint8),
        NoiseModel(0.0, 1.0, 0),
    )
    np.testing.assert_allclose(est.psf_sigma_um, (0.55, 0.15, 0.15), rtol=0.05)


def test_robustness_stacks_do_not_tell_the_psf():
    """The grid's stacks carry the format's default PSF, as a file that states none: the
    estimate starts from it, not from the truth. Started from the truth, seed 2's strongly
    blurred synth row 5 read b +0.026; from the default, +0.143 (109 contacts)."""
    from emulsion_fit.bench import render_condition, robustness_conditions
    from emulsion_fit.stack_io import DEFAULT_PSF_SIGMA_UM

    condition = robustness_conditions(1, seed=1)[0]
    assert condition["psf_sigma_xy_um"] != DEFAULT_PSF_SIGMA_UM[1]
    stack, _ = render_condition(condition, 16.0)
    assert stack.attrs["psf_sigma_um_source"] == "default"
    np.testing.assert_array_equal(stack.psf_sigma_um, DEFAULT_PSF_SIGMA_UM)


def test_edge_fit_keeps_the_droplets_the_detection_found():
    """A cap cut by the border shows a patch that a far larger or displaced sphere fits as
    well. On this dense, strongly blurred grid stack (sigma_z 0.65 um) the edge fit sent a
    detected 5 um cap to a 13 um sphere; on the 32 um stack such runaways wrecked 20 of the
    72 interior droplets in the annealing that starts from them. Droplets the fit would move
    beyond ``EDGE_FIT_TRUST`` of R are held at their detection, outside the fit."""
    from scipy.spatial import cKDTree

    from emulsion_fit.bench import render_condition, robustness_conditions
    from emulsion_fit.detection import detect_droplets, estimate_grey_levels
    from emulsion_fit.pipeline import DEFAULT_OPTIONS, _calibrate_psf

    condition = next(
        c for c in robustness_conditions(4, seed=1) if c["generator"] == "synth" and c["seed"] == 1
    )
    stack, truth = render_condition(condition, 16.0)
    true_c, true_r = truth["centres_um"], truth["sphere_radii_um"]
    levels = estimate_grey_levels(stack)
    drops = detect_droplets(stack, levels)
    _, record, centres, radii = _calibrate_psf(
        stack, levels, drops.centres_um, drops.radii_um, dict(DEFAULT_OPTIONS)
    )
    dist, j = cKDTree(true_c).query(drops.centres_um)
    found = (dist < 0.3) & (np.abs(drops.radii_um - true_r[j]) < 0.05 * true_r[j])
    assert found.sum() >= 15
    assert np.all(np.linalg.norm(centres[found] - true_c[j[found]], axis=1) < 0.5)
    assert radii.max() < 1.5 * true_r.max()
    assert record["psf_fit"]["n_droplets_held"] > 0


def test_edge_voxels_of_a_droplet_centred_on_a_voxel_centre():
    """A detected centre exactly on a voxel centre has no radial direction there (it raised
    ZeroDivisionError on a robustness stack); the shell is the same as one a hair away."""
    stack = _spheres((0.5, 0.17, 0.17))
    vox = np.asarray(stack.voxel_size_um)
    on = (np.floor(CENTRES / vox) + 0.5) * vox
    weight = np.ones(SHAPE, np.uint8)
    flat, owner = edge_voxels(stack, on, RADII, weight, (0.5, 0.17, 0.17))
    near, _ = edge_voxels(stack, on + 1e-7, RADII, weight, (0.5, 0.17, 0.17))
    assert len(flat) > 0 and np.array_equal(flat, near)


def test_psf_needs_droplets():
    stack = _spheres((0.5, 0.17, 0.17))
    with pytest.raises(StackError, match="--psf-sigma"):
        estimate_psf(
            stack,
            CENTRES[:2],
            RADII[:2],
            GreyLevels(30, 90, 1, 0),
            np.ones(SHAPE, np.uint8),
            NoiseModel(0.0, 1.0, 0),
        )


def _pair(normal, profile, xi_um=0.3, thickness_um=0.3, film=False, facet_grey=205.0):
    """Two truncated spheres (R = 3.4 um, half overlap ``xi_um``) touching along ``normal``,
    rendered by the phantom without noise; returns the stack, our-convention centres, radii
    and the truth."""
    from emulsion_fit.phantom import render_phantom

    n = np.asarray(normal, float) / np.linalg.norm(normal)
    mid = np.array([8.0, 8.0, 8.0])
    c = np.array([mid - (3.4 - xi_um) * n, mid + (3.4 - xi_um) * n])
    vox = np.array([0.3, 0.2, 0.2])
    stack, truth, _ = render_phantom(
        centres_um=c,
        radii_um=np.array([3.4, 3.4]),
        box_length_um=16.0,
        voxel_size_um=tuple(vox),
        psf_sigma_um=(0.5, 0.17, 0.17),
        shape="truncated_spheres",
        facet_profile=profile,
        facet_thickness_um=thickness_um,
        film=film,
        facet_grey=facet_grey,
        area_scatter=0.0,
        noise=False,
    )
    return stack, truth["centres_um"] + 0.5 * vox, truth["radii_um"], truth


def _facet_area(normal, profile, matched, xi_um=0.3):
    """The facet's own share of A_mea on a rendered pair: the area measured with the facet
    minus that of the same pair without it (the droplets' few-nm rendering differences
    between the two generators, which the pipeline's radius fit absorbs, cancel), and the
    truth."""
    stack, c, r, truth = _pair(normal, profile, xi_um=xi_um)
    bare, *_ = _pair(normal, profile, xi_um=xi_um, facet_grey=95.0)
    return _area(stack, c, r, matched) - _area(bare, c, r, matched), truth


def _area(stack, c, r, matched):
    from emulsion_fit.pipeline import _measure

    con, _levels, _model = _measure(
        stack,
        c,
        r,
        np.ones(stack.shape, np.uint8),
        noise=1.0,
        facet_grey=205.0,
        facet_thickness_um=0.3 * GAUSS_FWHM_INTEGRAL,
        matched_rounds=2 if matched else 0,
    )
    assert len(con.pairs) == 1
    return con.area_mea_um2[0]


#: integral of the phantom's Gaussian normal profile per unit FWHM, sqrt(pi / (4 ln 2))
GAUSS_FWHM_INTEGRAL = 1.0644670194312262
TILTS = [(1, 0, 0), (0, 0, 1), (1, 0, 1)]


@pytest.mark.parametrize("normal", TILTS)
@pytest.mark.parametrize("profile, fraction", [("uniform", 1.0), ("graded", 0.5)])
def test_integral_estimator_closed_forms(normal, profile, fraction):
    """The excess-brightness integral over the cylinder divided by the sheet brightness is the
    facet's brightness-weighted area: A_true for a uniform disc, A_true / (p + 1) for the
    graded profile (1 - rho^2 / rho_f^2)^p, at any tilt (the blur conserves the integral).
    Measured: 0.95-1.00 of it along the axes and at 45 degrees, xi 0.15-0.4 um."""
    area, truth = _facet_area(normal, profile, matched=False)
    assert area == pytest.approx(fraction * truth["area_true_um2"][0], rel=0.06)


@pytest.mark.parametrize("normal", TILTS)
def test_matched_filter_on_its_own_model(normal):
    """Where its model holds (a uniform disc) the matched filter is within 5 % at any tilt
    (measured 0.95-1.01, xi 0.15-0.4 um)."""
    area, truth = _facet_area(normal, "uniform", matched=True)
    assert area == pytest.approx(truth["area_true_um2"][0], rel=0.05)


def test_matched_filter_off_its_model():
    """On graded facets the disc template is wrong and the matched filter reads low: 0.85-0.98
    of the brightness-weighted area (measured, xi 0.15-0.4 um, normals along z and x; the
    larger the facet, the lower), while the model-light integral reads 0.95-0.98. Both bounds
    are asserted so that a change of either estimator shows here."""
    for normal in ((1, 0, 0), (0, 0, 1)):
        for xi in (0.15, 0.4):
            matched, truth = _facet_area(normal, "graded", matched=True, xi_um=xi)
            integral, _ = _facet_area(normal, "graded", matched=False, xi_um=xi)
            weighted = 0.5 * truth["area_true_um2"][0]
            assert 0.8 < matched / weighted < 0.99
            assert 0.93 < integral / weighted < 1.05


@pytest.mark.parametrize("normal", TILTS)
def test_droplet_model_alone_reads_no_facet(normal):
    """A pair without a facet, measured with the true droplets, reads |A_mea| < 0.05 um^2
    (measured -0.04 to +0.04: our partial volumes and the phantom's point samples differ by
    ~1 nm on the free surfaces crossing the cylinder). Before the union occupancy sampled the
    cells two surfaces cross, a dark seam between the droplets read +0.02 to +0.06 um^2."""
    for xi in (0.15, 0.3):
        stack, c, r, _ = _pair(normal, "uniform", xi_um=xi, facet_grey=95.0)
        for matched in (False, True):
            assert abs(_area(stack, c, r, matched)) < 0.05


def _pairs_stack(film=False, seed=3, offset_um=2.2, shape="truncated_spheres", lattice=(2, 2, 2)):
    """Pairs of droplets (R = 2.5 um, centres 2 ``offset_um`` apart: xi = 0.3 um; a pair
    (low, high) draws each pair's offset uniformly between them) with normals of every kind
    on a ``lattice`` 12 um apart, rendered by the phantom with noise: enough resolved facets
    to calibrate the sheet brightness, and to see a film. Returns the free-surface spheres
    (R' for volume-conserving droplets)."""
    from emulsion_fit.phantom import render_phantom

    rng = np.random.default_rng(seed)
    centres = []
    for corner in np.ndindex(*lattice):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        mid = 6.5 + 12.0 * np.asarray(corner, float) + rng.uniform(-0.3, 0.3, 3)
        offset = offset_um if np.isscalar(offset_um) else rng.uniform(*offset_um)
        centres += [mid - offset * n, mid + offset * n]
    vox = np.array([0.3, 0.2, 0.2])
    stack, truth, _ = render_phantom(
        centres_um=np.array(centres),
        radii_um=np.full(len(centres), 2.5),
        box_length_um=12.0 * max(lattice) + 1.0,
        voxel_size_um=tuple(vox),
        psf_sigma_um=(0.5, 0.17, 0.17),
        shape=shape,
        facet_thickness_um=0.3,
        film=film,
        area_scatter=0.0,
        seed=seed,
    )
    radii = truth.get("sphere_radii_um", truth["radii_um"])
    return stack, truth["centres_um"] + 0.5 * vox, radii, truth


def _measure_pairs(stack, c, r, facet_grey, film=None, rim=None):
    from emulsion_fit.pipeline import _measure

    return _measure(
        stack,
        c,
        r,
        np.ones(stack.shape, np.uint8),
        noise=5.0,
        facet_grey=facet_grey,
        facet_thickness_um=0.3 * GAUSS_FWHM_INTEGRAL,
        film=film,
        rim=rim,
    )


def _pairs_rim_check(shape):
    """The pipeline's rim check on 36 pairs of droplets overlapping by xi = 0.04-0.46 um, the
    law fitted with sharp creases from the true free-surface spheres: (fit, check)."""
    from emulsion_fit.fit import fit_power_law
    from emulsion_fit.pipeline import _measure, _rim_check

    stack, c, r, _truth = _pairs_stack(shape=shape, offset_um=(2.0, 2.46), lattice=(4, 3, 3))
    weight = np.ones(stack.shape, np.uint8)
    kw = dict(
        noise=5.0,
        facet_grey=205.0,
        facet_thickness_um=0.3 * GAUSS_FWHM_INTEGRAL,
        film=None,
        renders={},
    )
    con, _levels, _model = _measure(stack, c, r, weight, **kw)
    sel = con.inside & (con.xi_um > 0.02)
    fit = fit_power_law(
        con.area_mea_um2[sel], con.area_cal_um2[sel], con.area_sigma_um2[sel], n_bootstrap=300
    )
    return fit, _rim_check(stack, c, r, weight, kw, con, sel, fit, "sphere", dict(n_bootstrap=300))


@pytest.mark.parametrize(
    "assumed_grey",
    [
        pytest.param(205.0, marks=pytest.mark.slow),
        160.0,
        pytest.param(280.0, marks=pytest.mark.slow),
    ],
)
def test_facet_sheet_from_resolved_facets(assumed_grey):
    """Whatever facet grey level the areas are first measured with (the true one, or a
    sheet brightness 40 % too dark or 70 % too bright), the pipeline's calibration loop
    ends on the true sheet brightness and the true areas."""
    from emulsion_fit.pipeline import _measure_calibrated

    stack, c, r, truth = _pairs_stack()
    thickness = 0.3 * GAUSS_FWHM_INTEGRAL
    record = {}
    measure = dict(noise=5.0, facet_thickness_um=thickness, matched_rounds=2, film_mode="off")
    con, _levels, _model, grey = _measure_calibrated(
        stack, c, r, np.ones(stack.shape, np.uint8), assumed_grey, measure, record, True
    )
    true_sheet = (205.0 - 95.0) * thickness
    assert record["facet_source"] == "estimated"
    assert record["facet"]["sheet_grey_um"] == pytest.approx(true_sheet, rel=0.06)
    assert record["facet"]["log_ratio_spread"] < 0.3
    ratio = con.area_mea_um2 / truth["area_true_um2"][_truth_index(con.pairs, truth)]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.06)


def test_facet_given_mismatch_warns_only_when_wrong():
    """The check of a given facet calibration: silent for the true one, a warning for one
    that is 40 % off."""
    from emulsion_fit.diagnostics import calibration_warnings

    stack, c, r, _truth = _pairs_stack()
    thickness = 0.3 * GAUSS_FWHM_INTEGRAL
    codes = {}
    for given in (205.0, 95.0 + 0.6 * 110.0):
        con, levels, model = _measure_pairs(stack, c, r, given)
        drop = levels[0] + levels[1]
        sheet = (given - drop) * thickness
        cal = calibrate_facet_sheet(stack, con, model, given - drop, thickness, sheet, min_facets=5)
        record = dict(facet=cal.summary(), facet_source="given", facet_grey=given)
        codes[given] = [w["code"] for w in calibration_warnings(record)]
    assert codes[205.0] == []
    assert codes[95.0 + 0.6 * 110.0] == ["facet_given_mismatch"]


def test_film_detected_and_modelled_only_when_present():
    """A dark film of continuous phase on the faces outside the facets makes the excess
    integral read low (0.6 of the area, measured); estimated from the image and modelled, the
    areas come back, and on a stack without a film nothing is added."""
    true_sheet_grey = 205.0
    results = {}
    for film in (False, True):
        stack, c, r, truth = _pairs_stack(film=film)
        record = {"mode": "auto"}
        con, _levels, _model = _measure_pairs(stack, c, r, true_sheet_grey, film=record)
        ratio = np.median(con.area_mea_um2 / truth["area_true_um2"][_truth_index(con.pairs, truth)])
        results[film] = (record, ratio)
    off, on = results[False], results[True]
    assert not off[0]["applied"]
    assert off[1] == pytest.approx(1.0, abs=0.06)
    assert on[0]["applied"]
    # the phantom's film is 0.15 um of continuous phase
    assert on[0]["thickness_um"] == pytest.approx(0.15, rel=0.4)
    assert on[1] == pytest.approx(1.0, abs=0.12)


def test_a_film_that_worsens_the_fit_is_not_modelled(monkeypatch):
    """Each film step is a projection with the facets held; a film that makes the fit in the
    contacts' cylinders worse once the areas are measured again is taking up a misfit of the
    facets (read on three synth grid rows, which have no film, with b 0.02-0.044 too high).
    A step claimed on a stack without a film is not modelled and leaves the areas alone."""
    from emulsion_fit import pipeline

    stack, c, r, _truth = _pairs_stack(film=False)
    plain, _levels, _model = _measure_pairs(stack, c, r, 205.0)
    steps = iter([(0.3, 0.01)])
    monkeypatch.setattr(pipeline, "_film_step", lambda *a: next(steps, (0.0, 0.01)))
    record = {"mode": "auto"}
    con, _levels, _model = _measure_pairs(stack, c, r, 205.0, film=record)
    assert record["darkness"] == pytest.approx(0.3)
    assert record["explained"] < 0
    assert not record["applied"]
    np.testing.assert_allclose(con.area_mea_um2, plain.area_mea_um2)


def test_film_thickness_follows_the_slab_cut_from_the_spheres_union():
    """A film of thickness h between droplets is the slab |z| < h/2 cut from the union of
    their free-surface spheres, which widens away from the radical plane: as thick as the
    overlap, it holds a third more than the face disc. Measured on the phantom's 0.15 um
    film, for truncated and volume-conserving droplets at xi = 0.3 and 0.1 um: 0.129-0.174 um
    and areas 0.965-1.075 of the truth; the face-disc template read 0.152-0.209 um and areas
    up to 1.25."""
    for offset, shape in (
        (2.2, "truncated_spheres"),
        (2.4, "truncated_spheres"),
        (2.2, "volume_conserving"),
        (2.4, "volume_conserving"),
    ):
        stack, c, r, truth = _pairs_stack(film=True, offset_um=offset, shape=shape)
        record = {"mode": "auto"}
        con, _levels, _model = _measure_pairs(stack, c, r, 205.0, film=record)
        ratio = np.median(con.area_mea_um2 / truth["area_true_um2"][_truth_index(con.pairs, truth)])
        assert record["thickness_um"] == pytest.approx(0.15, rel=0.2), (offset, shape)
        assert ratio == pytest.approx(1.0, abs=0.1), (offset, shape)


def test_polish_with_the_film_keeps_the_true_spheres():
    """A film of continuous phase darkens each face outside its facet. A polish that does not
    model it pushes the droplets of a pair apart (0.037 um, measured) and shrinks them, so xi
    reads ~0.03 um short; with the film (0.15 um, the phantom's) in its model the true
    spheres stay where they are. Truncated spheres: the phantom does not round their edges,
    so the film is all that the spheres do not explain."""
    from emulsion_fit.annealing import polish_exact
    from emulsion_fit.packing import overlapping_pairs

    stack, c, r, truth = _pairs_stack(film=True)
    pairs = overlapping_pairs(c, r)[0]
    areas = truth["area_true_um2"][_truth_index(pairs, truth)]

    def xi_error(film_um):
        c1, r1, _ = polish_exact(
            stack,
            c,
            r,
            np.ones(stack.shape, np.uint8),
            n_iterations=3,
            facet_pairs=pairs,
            facet_areas_um2=areas,
            facet_grey=205.0,
            facet_thickness_um=0.3 * GAUSS_FWHM_INTEGRAL,
            noise_grey=5.0,
            film_um=film_um,
        )
        i, j = pairs[:, 0], pairs[:, 1]
        d1, d0 = (np.linalg.norm(x[i] - x[j], axis=1) for x in (c1, c))
        return np.mean((r1[i] - r[i] + r1[j] - r[j] - (d1 - d0)) / 2)

    assert xi_error(0.0) < -0.015
    assert abs(xi_error(0.15)) < 0.004


@pytest.mark.parametrize("film, shape", [(True, "truncated_spheres"), (False, "volume_conserving")])
def test_only_a_film_that_is_there_is_polished_with(film, shape):
    """The film template also reads the rounded contact lines' darkness (0.013 um on pairs
    rounded over 0.15 um, no film), but that film takes away 0.2 % of the squared residual in
    the cylinders, a real one (0.15 um) 8 %: only the second is polished with."""
    from emulsion_fit.pipeline import FILM_POLISH_MIN_EXPLAINED

    stack, c, r, _truth = _pairs_stack(film=film, shape=shape)
    record = {"mode": "auto"}
    _measure_pairs(stack, c, r, 205.0, film=record)
    assert record["applied"]
    assert (record["explained"] >= FILM_POLISH_MIN_EXPLAINED) == film


def test_volume_radii_take_off_the_film():
    """A volume-conserving droplet under a film lacks half of each face's slab outside the
    facet; its free surface bulges to keep the volume. From the phantom's free-surface spheres
    and areas, the volume radii with the film (and the phantom's 0.15 um rounding) taken off
    give the undeformed R to 0.2 nm; without the film they are 4.5 nm over."""
    from types import SimpleNamespace

    from emulsion_fit.packing import overlapping_pairs
    from emulsion_fit.pipeline import _volume_radii

    _stack, c, r, truth = _pairs_stack(film=True, shape="volume_conserving")
    pairs = overlapping_pairs(c, r)[0]
    contacts = SimpleNamespace(
        pairs=pairs, area_mea_um2=truth["area_true_um2"][_truth_index(pairs, truth)]
    )
    error = _volume_radii(c, r, contacts, 0.15, 0.15) - truth["radii_um"]
    assert np.all(np.abs(error) < 0.001)
    assert np.all(_volume_radii(c, r, contacts, 0.15, 0.0) - truth["radii_um"] > 0.003)


def _truth_index(pairs, truth):
    lookup = {tuple(p): k for k, p in enumerate(np.sort(truth["contacts"], axis=1))}
    return np.array([lookup[tuple(p)] for p in np.sort(pairs, axis=1)])


def test_film_is_judged_on_the_final_droplets_only(monkeypatch, small_pair_stack):
    """The facet measurements that feed the polish run without the film alternation (before
    that polish the facets' tails have pulled the droplets together and the gaps beside the
    facets read as a film that is not there); the measurements of the final droplets run it.
    A stack without a film is not polished with one."""
    import emulsion_fit.pipeline as pipeline

    modes = []
    films = []
    measure, polish = pipeline._measure, pipeline.polish_exact

    def spy(*args, film=None, **kwargs):
        modes.append(None if film is None else film.get("mode"))
        return measure(*args, film=film, **kwargs)

    def polish_spy(*args, film_um=0.0, **kwargs):
        films.append(film_um)
        return polish(*args, film_um=film_um, **kwargs)

    monkeypatch.setattr(pipeline, "_measure", spy)
    monkeypatch.setattr(pipeline, "polish_exact", polish_spy)
    stack, _truth = small_pair_stack
    try:
        pipeline.fit_stack(stack, progress=False, n_sweeps=2, min_contacts=1, n_bootstrap=50)
    except StackError:
        pass  # five droplets make too few contacts for some of the checks' fits
    first_auto = modes.index("auto")
    assert first_auto > 0 and set(modes[:first_auto]) == {"off"}
    assert set(modes[first_auto:]) == {"auto"}
    assert len(films) >= 2 and set(films) == {0.0}


def test_dim_facets_are_calibrated_from_fainter_shapes_first():
    """Facets 50 grey over the droplets (sheet 20 grey um against the assumed 48): measured
    with the assumed sheet they look 2.4x too small, and too few of those >= 20 sigma are
    bracketed by the trial discs. The first estimate falls back on those >= 10 sigma; the
    rounds after it see the facets at their size. Without it a came out 4x too large."""
    from emulsion_fit.pipeline import fit_stack
    from emulsion_fit.synth import synthesize

    stack, _, _ = synthesize(box_length_um=20.0, seed=3, facet_grey=140.0)
    r = fit_stack(stack, progress=False, n_sweeps=3, polish_iterations=1, n_bootstrap=50)
    cal = r.calibration
    assert cal["facet_source"] == "estimated"
    assert cal["facet_min_significance_history"][0] == 10.0
    assert cal["facet"]["sheet_grey_um"] == pytest.approx((140.0 - 90.0) * 0.4, rel=0.15)
    assert "facet_calibration_missing" not in {w["code"] for w in r.warnings}


def test_rim_estimated_only_where_the_contact_lines_are_rounded():
    """The phantom's volume-conserving droplets have their face edges rounded over 0.15 um;
    its truncated spheres have sharp creases. Measured from the true free-surface spheres, the
    rounding is estimated (measured: 0.147 +- 0.006 um) and modelled on the first, and not
    modelled on the second; the areas read 0.97 of the truth on both (0.94 on the rounded
    pairs with sharp creases assumed: these facets are large, the rim costs small ones most)."""
    results = {}
    for shape in ("truncated_spheres", "volume_conserving"):
        stack, c, r, truth = _pairs_stack(shape=shape)
        rim = {"mode": "auto", "k_um": 0.0}
        con, _levels, _model = _measure_pairs(stack, c, r, 205.0, rim=rim)
        ratio = np.median(con.area_mea_um2 / truth["area_true_um2"][_truth_index(con.pairs, truth)])
        results[shape] = (rim, ratio)
    sharp, rounded = results["truncated_spheres"], results["volume_conserving"]
    assert not sharp[0]["applied"]
    assert rounded[0]["applied"]
    assert rounded[0]["k_um"] == pytest.approx(0.15, rel=0.25)
    assert sharp[1] == pytest.approx(1.0, abs=0.06)
    assert rounded[1] == pytest.approx(1.0, abs=0.06)


@pytest.mark.slow
def test_rim_check_warns_where_the_contact_lines_are_rounded():
    """Rounded contact lines (the phantom's volume-conserving droplets, 0.15 um) read as
    missing facet area of the same size on small facets as on large ones, so b fitted with
    the sharp creases of the sphere union falls; the rim check measures the rounding, b with
    it modelled, and warns. On truncated spheres (sharp creases) it sees none and is silent.
    Plant b = 0.85; measured: sharp 0.862 and no rim (k < 0.059 um); rounded 0.786, the rim
    0.142 +- 0.007 um, b with it 0.867 (3.5 sigma)."""
    from emulsion_fit.diagnostics import result_warnings

    for shape, rounded in (("truncated_spheres", False), ("volume_conserving", True)):
        fit, check = _pairs_rim_check(shape)
        warned = {w["code"] for w in result_warnings(dict(rim_split=check))}
        assert ("rim_split" in warned) == rounded
        if rounded:
            assert check["k_um"] == pytest.approx(0.15, rel=0.25)
            assert fit.area_exponent < 0.80
            assert check["b_other"] == pytest.approx(0.85, abs=0.03)
        else:
            assert check["k_um"] == 0.0
            assert fit.area_exponent == pytest.approx(0.85, abs=0.03)


def test_levels_for_the_facet_areas_ignore_a_spurious_droplet():
    """A droplet the model holds where the image shows background (a spurious detection)
    puts background voxels among the droplets'. A plain two-level fit then reads the droplet
    level low by ~contrast x (their share), which the facet integrals turn into area; the
    clipped fit leaves those voxels out and recovers both levels."""
    from emulsion_fit.annealing import clipped_levels

    rng = np.random.default_rng(4)
    bg, contrast, noise = 31.0, 80.0, 5.0
    occupancy = np.concatenate([np.ones(60000), np.zeros(30000), rng.uniform(0, 1, 10000)])
    image = bg + contrast * occupancy + rng.normal(0, noise, occupancy.size)
    model = occupancy.copy()
    model[:1000] = 0.0  # a droplet the model misses: bright outliers
    model[65000:67000] = 1.0  # a spurious droplet in the background: dark outliers
    A = np.vstack([np.ones(model.size), model]).T
    (plain_bg, plain_contrast), *_ = np.linalg.lstsq(A, image, rcond=None)
    assert abs(plain_bg + plain_contrast - bg - contrast) > 1.0
    fit_bg, fit_contrast = clipped_levels(A, image, noise)
    assert fit_bg == pytest.approx(bg, abs=0.15)
    assert fit_bg + fit_contrast == pytest.approx(bg + contrast, abs=0.1)
