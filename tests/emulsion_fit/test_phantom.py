"""Tests of the independent phantom generator against closed forms and conservation laws.

Nothing here compares with the other generator: volumes against 4/3 pi R^3 (or the
sphere minus its lens caps), facet brightness against its integral, the truth against its
own definitions, the PSF against unit mass and its second moment.
"""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from emulsion_fit import StackError, stack_io
from emulsion_fit import phantom as P

SMALL = {"box_length_um": 14.0, "psf_sigma_um": (0.3, 0.12, 0.12)}


@pytest.fixture(scope="module")
def packed():
    """A 14 um volume-conserving packing, noise-free intensity, no scatter."""
    return P.render_intensity(seed=5, area_scatter=0.0, **SMALL)


@pytest.fixture(scope="module")
def truncated():
    return P.render_intensity(seed=6, shape="truncated_spheres", volume_fraction=0.66, **SMALL)


@pytest.fixture(scope="module")
def periodic_window():
    """No margin: the window is the periodic box, droplets appear twice across it."""
    return P.render_intensity(
        seed=8, box_length_um=24.0, packing_margin_um=0.0, psf_sigma_um=(0.3, 0.12, 0.12)
    )


def _cap_volume(r, h):
    return math.pi * h * h * (3.0 * r - h) / 3.0


# ----------------------------------------------------------------- (a) volumes


def test_volume_conserving_occupancy(packed):
    _, tr, _ = packed
    whole = tr["whole_in_render_grid"]
    assert whole.sum() >= 3
    target = 4.0 / 3.0 * math.pi * tr["radii_um"][whole] ** 3
    rel = tr["volume_rendered_um3"][whole] / target - 1.0
    assert np.max(np.abs(rel)) < 0.02, rel
    # R' grows only as much as the faces take away
    assert np.all(tr["sphere_radii_um"] >= tr["radii_um"])
    assert np.all(tr["sphere_radii_um"] < 1.1 * tr["radii_um"])


def test_volume_conserving_with_film():
    _, tr, _ = P.render_intensity(seed=5, film=True, film_thickness_um=0.3, **SMALL)
    whole = tr["whole_in_render_grid"]
    assert whole.sum() >= 3
    target = 4.0 / 3.0 * math.pi * tr["radii_um"][whole] ** 3
    assert np.max(np.abs(tr["volume_rendered_um3"][whole] / target - 1.0)) < 0.02


def test_truncated_sphere_occupancy_is_sphere_minus_caps(truncated):
    _, tr, _ = truncated
    c, r = tr["centres_um"], tr["radii_um"]
    lo = np.asarray(tr["attrs"]["window_lo_um"])
    hi = np.asarray(tr["attrs"]["window_hi_um"])
    # a ball inside the window has all its overlapping neighbours in the truth
    inside = np.all((c - r[:, None] >= lo) & (c + r[:, None] <= hi), axis=1)
    inside &= tr["whole_in_render_grid"]
    assert np.all(tr["sphere_radii_um"] == r)
    checked = 0
    for a in np.nonzero(inside)[0]:
        normals, alphas, caps = [], [], 0.0
        for i, j in tr["contacts"]:
            if a not in (i, j):
                continue
            b = j if i == a else i
            v = c[b] - c[a]
            d = np.linalg.norm(v)
            dist = (d * d + r[a] ** 2 - r[b] ** 2) / (2 * d)  # radical plane from c_a
            caps += _cap_volume(r[a], r[a] - dist)
            normals.append(v / d)
            alphas.append(math.acos(dist / r[a]))
        # the closed form needs pairwise disjoint caps
        disjoint = all(
            math.acos(np.clip(normals[p] @ normals[q], -1, 1)) > alphas[p] + alphas[q]
            for p in range(len(normals))
            for q in range(p)
        )
        if not disjoint:
            continue
        expect = 4.0 / 3.0 * math.pi * r[a] ** 3 - caps
        assert tr["volume_rendered_um3"][a] == pytest.approx(expect, rel=0.01)
        checked += 1
    assert checked >= 1


def test_explicit_truncated_triple_closed_form():
    # droplet 0 touched by two droplets on opposite sides: two disjoint caps
    c = [[7.0, 7.0, 7.0], [7.0, 7.0, 12.6], [7.0, 7.0, 1.6]]
    r = [3.0, 2.8, 2.9]
    _, tr, _ = P.render_intensity(
        box_length_um=14.0, centres_um=c, radii_um=r, shape="truncated_spheres"
    )
    caps = 0.0
    for k in (1, 2):
        d = abs(c[k][2] - c[0][2])
        caps += _cap_volume(3.0, 3.0 - (d * d + 9.0 - r[k] ** 2) / (2 * d))
    expect = 4.0 / 3.0 * math.pi * 27.0 - caps
    assert tr["volume_rendered_um3"][0] == pytest.approx(expect, rel=0.01)


# ----------------------------------------------------------------- (b) facet brightness


def _pair(R=3.0, xi=0.3, ratio=1.05):
    n = np.array([0.3, 0.5, 0.81])
    n /= np.linalg.norm(n)
    mid = np.array([7.0, 7.0, 7.0])
    return [(mid - (R - xi) * n).tolist(), (mid + (R - xi) * n).tolist()], [R, R * ratio]


@pytest.mark.parametrize("shape", ["volume_conserving", "truncated_spheres"])
@pytest.mark.parametrize("profile", ["uniform", "graded", "soft_edge"])
def test_integrated_facet_brightness(shape, profile):
    centres, radii = _pair()
    common = dict(
        box_length_um=14.0,
        centres_um=centres,
        radii_um=radii,
        shape=shape,
        facet_profile=profile,
        area_prefactor=1.0,
        area_exponent=1.0,
        area_scatter=0.0,
    )
    with_facet, tr, _ = P.render_intensity(**common)
    without, _, _ = P.render_intensity(**common, facet_grey=95.0)
    at = tr["attrs"]
    assert len(tr["contacts"]) == 1 and not tr["facet_clipped"][0]
    area = tr["area_true_um2"][0]
    assert 0.3 < area / tr["face_area_um2"][0] < 0.9  # a large facet
    excess = float(np.sum(with_facet.astype(np.float64) - without)) * np.prod(at["voxel_size_um"])
    # Gaussian normal profile of FWHM t integrates to t sqrt(2 pi) / (2 sqrt(2 ln 2))
    t = at["facet_thickness_um"]
    assert at["facet_normal_integral_um"] == pytest.approx(1.0644670 * t, rel=1e-6)
    measured = excess / ((at["facet_grey"] - at["droplet_grey"]) * at["facet_normal_integral_um"])
    lateral = {
        "uniform": area,  # constant disc of area A_true
        "graded": area / (at["facet_grading_power"] + 1.0),  # int (1 - s^2/s_f^2)^p dA
        # erfc edge of sigma_e about the half-brightness radius: pi (s_h^2 + sigma_e^2)
        "soft_edge": area + math.pi * (at["facet_edge_width_um"] / 2.5631031) ** 2,
    }[profile]
    assert measured == pytest.approx(lateral, rel=0.03)


# ----------------------------------------------------------------- (c) seeds


def test_seed_reproducible():
    kw = dict(
        box_length_um=8.0,
        mean_radius_um=2.0,
        radius_distribution="bidisperse",
        packing_margin_um=4.0,
        psf_model="widefield_tail",
        film=True,
    )
    s1, t1, a1 = P.render_phantom(seed=11, **kw)
    s2, t2, a2 = P.render_phantom(seed=11, **kw)
    s3, _, _ = P.render_phantom(seed=12, **kw)
    assert s1.image.dtype == np.uint8 and s1.image.tobytes() == s2.image.tobytes()
    assert not np.array_equal(s1.image, s3.image)
    for k, v in t1.items():
        if k != "attrs":
            assert np.array_equal(v, t2[k]), k
    assert t1["attrs"] == t2["attrs"] and a1 == a2
    assert a1["generator"] == "emulsion_fit.phantom" and a1["seed"] == 11


# ----------------------------------------------------------------- (d) validation


@pytest.mark.parametrize(
    "opts, name",
    [
        ({"bogus_um": 1.0}, "bogus_um"),
        ({"volume_fraction": 0.95}, "volume_fraction"),
        ({"volume_fraction": "dense"}, "volume_fraction"),
        ({"shape": "cubes"}, "shape"),
        ({"psf_model": "airy"}, "psf_model"),
        ({"psf_sigma_um": (0.6, 0.2)}, "psf_sigma_um"),
        ({"voxel_size_um": (0.3, 0.2, 2.0)}, "voxel_size_um"),
        ({"facet_thickness_um": 0.05}, "facet_thickness_um"),
        ({"supersample": 2.5}, "supersample"),
        ({"film": "yes"}, "film"),
        ({"seed": -1}, "seed"),
        ({"centres_um": [[1.0, 2.0, 3.0]]}, "centres_um"),
        ({"centres_um": [[1.0, 2.0, 3.0]], "radii_um": [50.0]}, "radii_um"),
    ],
)
def test_option_errors_are_one_line_and_name_the_option(opts, name):
    with pytest.raises(StackError) as err:
        P.render_phantom(**opts)
    msg = str(err.value)
    assert "\n" not in msg and name in msg and ("allowed" in msg or "must" in msg)


def test_defaults_and_issue9_validate():
    o = P.validate_options({})
    assert set(o) == set(P.PHANTOM_DEFAULTS)
    o9 = P.validate_options(P.ISSUE9_STACK)
    assert o9["shape"] == "truncated_spheres" and o9["facet_profile"] == "uniform"
    assert o9["psf_sigma_um"] == [0.6, 0.2, 0.2] and o9["voxel_size_um"] == [0.3, 0.2, 0.2]


# ----------------------------------------------------------------- (e) truth


@pytest.mark.parametrize("which", ["packed", "truncated", "periodic_window"])
def test_truth_consistency(which, request):
    _, tr, _ = request.getfixturevalue(which)
    at = tr["attrs"]
    c, r, rp = tr["centres_um"], tr["radii_um"], tr["sphere_radii_um"]
    pairs = tr["contacts"]
    assert pairs.dtype == np.int64 and np.all(pairs[:, 0] < pairs[:, 1])
    assert len(pairs) == at["n_contacts"] == len(np.unique(pairs, axis=0))
    # complete: every overlapping pair of truth droplets is a contact, and nothing else
    tree = cKDTree(c)
    expect = {
        (i, j)
        for i, j in tree.query_pairs(2 * r.max())
        if np.linalg.norm(c[i] - c[j]) < r[i] + r[j]
    }
    assert expect == {tuple(p) for p in pairs.tolist()}
    i, j = pairs[:, 0], pairs[:, 1]
    v = c[j] - c[i]
    d = np.linalg.norm(v, axis=1)
    rr = 2 * r[i] * r[j] / (r[i] + r[j])
    np.testing.assert_allclose(tr["reduced_radius_um"], rr, rtol=1e-12)
    np.testing.assert_allclose(tr["xi_um"], 0.5 * (r[i] + r[j] - d), rtol=1e-9, atol=1e-12)
    assert np.all(tr["xi_um"] > 0)
    np.testing.assert_allclose(tr["area_cal_um2"], math.pi * rr * tr["xi_um"], rtol=1e-12)
    np.testing.assert_allclose(tr["contact_normals"], v / d[:, None], atol=1e-9)
    # clipped to 0.9 of the face; otherwise the law holds exactly (area_scatter = 0 in
    # "packed"; in general up to the recorded scatter factor)
    a, b = at["area_prefactor"], at["area_exponent"]
    assert np.all(tr["area_true_um2"] <= 0.9 * tr["face_area_um2"] * (1 + 1e-12))
    free = ~tr["facet_clipped"]
    np.testing.assert_allclose(
        tr["area_cal_um2"][free],
        a * tr["scatter_factor"][free] * tr["area_true_um2"][free] ** b,
        rtol=1e-10,
    )
    if which == "packed":
        assert np.all(tr["scatter_factor"] == 1.0)
    else:  # ln eps ~ N(0, 0.08)
        assert 0.03 < np.std(np.log(tr["scatter_factor"])) < 0.15
    if which == "periodic_window":  # images of one droplet, distinct copies in the truth
        pid = tr["periodic_index"]
        assert len(np.unique(pid)) < len(pid)
    assert at["n_facets_clipped"] == int(tr["facet_clipped"].sum())
    # contact points lie on the face: inside both free-surface balls, near the centre line
    p = tr["contact_points_um"]
    assert np.all(np.linalg.norm(p - c[i], axis=1) <= rp[i] + 1e-9)
    assert np.all(np.linalg.norm(p - c[j], axis=1) <= rp[j] + 1e-9)
    off_axis = np.linalg.norm(np.cross(p - c[i], v / d[:, None]), axis=1)
    assert np.all(off_axis < 1e-9)
    assert np.all(tr["face_area_um2"] > 0)
    if which == "truncated":  # flat faces on the radical planes of the R balls
        dist = np.einsum("ij,ij->i", p - c[i], v / d[:, None])
        np.testing.assert_allclose(dist, (d * d + r[i] ** 2 - r[j] ** 2) / (2 * d), atol=1e-9)
    lo, hi = np.asarray(at["window_lo_um"]), np.asarray(at["window_hi_um"])
    inw = np.all((p >= lo) & (p <= hi), axis=1)
    assert np.array_equal(inw, tr["contact_in_window"])
    assert at["n_contacts_in_window"] == int(inw.sum()) > 0


def test_volume_conserving_faces_on_radical_planes_of_free_surfaces(packed):
    _, tr, _ = packed
    c, rp = tr["centres_um"], tr["sphere_radii_um"]
    i, j = tr["contacts"].T
    v = c[j] - c[i]
    d = np.linalg.norm(v, axis=1)
    dist = np.einsum("ij,ij->i", tr["contact_points_um"] - c[i], v / d[:, None])
    radical = (d * d + rp[i] ** 2 - rp[j] ** 2) / (2 * d)
    # curved faces bulge into the larger droplet by the sag of the Laplace curvature
    sag = dist - radical
    bigger_j = rp[j] > rp[i]
    assert np.all(sag[bigger_j] >= -1e-12) and np.all(sag[~bigger_j] <= 1e-12)
    assert np.max(np.abs(sag)) < 0.2


# ----------------------------------------------------------------- (f) PSF


@pytest.mark.parametrize("model", ["gaussian", "widefield_tail"])
def test_psf_conserves_brightness_and_has_the_stated_width(model):
    o = P.validate_options({"psf_model": model, "psf_sigma_um": (0.5, 0.2, 0.25)})
    comps = P._psf_components(o)
    assert sum(w for w, _ in comps) == pytest.approx(1.0)
    h = np.array([0.1, 0.05, 0.05])
    rng = np.random.default_rng(0)
    obj = np.zeros((120, 96, 96), np.float32)
    obj[30:90, 24:72, 24:72] = rng.uniform(0, 200, (60, 48, 48))
    for s in (1, 3):
        out = P.blur_and_bin(obj, h, comps, s)
        assert out.shape == tuple(n // s for n in obj.shape)
        # total brightness: the sum over voxels times s^3 samples per voxel
        assert out.sum(dtype=np.float64) * s**3 == pytest.approx(
            obj.sum(dtype=np.float64), rel=1e-5
        )
    delta = np.zeros((120, 96, 96), np.float32)
    delta[60, 48, 48] = 1.0
    psf = P.blur_and_bin(delta, h, comps, 1).astype(np.float64)
    assert psf.sum() == pytest.approx(1.0, rel=1e-5)
    z = (np.arange(120) - 60) * h[0]
    var_z = np.sum(psf.sum(axis=(1, 2)) * z**2)
    expect = sum(w * sg[0] ** 2 for w, sg in comps)
    assert var_z == pytest.approx(expect, rel=0.01)


# ----------------------------------------------------------------- file round trip


def test_write_phantom_round_trip(tmp_path):
    path = str(tmp_path / "ph.h5")
    stack, truth, attrs = P.write_phantom(path, box_length_um=8.0, mean_radius_um=2.0, seed=3)
    back = stack_io.read_stack(path)
    assert np.array_equal(back.image, stack.image)
    np.testing.assert_allclose(back.psf_sigma_um, P.PHANTOM_DEFAULTS["psf_sigma_um"])
    np.testing.assert_allclose(back.voxel_size_um, P.PHANTOM_DEFAULTS["voxel_size_um"])
    assert back.attrs["generator"] == "emulsion_fit.phantom"
    t = stack_io.read_truth(path)
    assert np.array_equal(t["contacts"], truth["contacts"])
    assert t["attrs"]["n_contacts"] == truth["attrs"]["n_contacts"]
    assert t["attrs"]["area_prefactor"] == 2.2


def test_score_compares_centres_in_the_stack_format_s_voxel_convention():
    """The phantom centres voxel k at k d, the stack format (and the fit) at (k + 1/2) d: a fit
    that finds the phantom's droplets exactly scores a centre error of 0, not half a voxel."""
    from emulsion_fit.score import score

    vox = np.array([0.3, 0.2, 0.2])
    centres = np.array([[4.0, 4.0, 4.0], [4.0, 4.0, 9.5], [9.0, 5.0, 6.0]])
    radii = np.array([2.0, 2.5, 2.2])
    attrs = dict(area_prefactor=2.2, area_exponent=0.85, area_scatter=0.0, voxel_size_um=vox)
    truth = dict(
        centres_um=centres,
        radii_um=radii,
        contacts=np.zeros((0, 2), int),
        attrs=dict(attrs, voxel_centre_offset=0.0),
    )
    found = centres + vox / 2  # the same droplets in the format's coordinates
    results = {}
    for stage in ("initial", "annealed"):
        results[f"droplets/{stage}_centres_um"] = found
        results[f"droplets/{stage}_radii_um"] = radii
    for tag in ("before", "after"):
        results[f"contacts_{tag}/pairs"] = np.zeros((0, 2), int)
        results[f"contacts_{tag}/selected"] = np.zeros(0, bool)
        for k in ("area_mea_um2", "area_cal_um2", "xi_um"):
            results[f"contacts_{tag}/{k}"] = np.zeros(0)
    extent = np.array([14.0, 14.0, 14.0])
    s = score(results, truth, extent)
    assert s["annealed"]["centre_rms_um"] == pytest.approx(0.0, abs=1e-12)
    assert s["annealed"]["recall"] == 1.0
    # a truth in the format's own convention (synth's; no attribute) is compared as it is
    s = score(results, dict(truth, attrs=attrs), extent)
    assert s["annealed"]["centre_rms_um"] == pytest.approx(np.linalg.norm(vox / 2))
