"""Rendering against closed forms (volumes, facet areas, blur conservation) and the analytic
annealing model against the exact renderer (two independent implementations)."""

import numpy as np
import pytest

from emulsion_fit.annealing import model_image
from emulsion_fit.packing import lens_cap_volume
from emulsion_fit.reconstruction import facet_weight, render_image_model, sphere_occupancy
from emulsion_fit.synth import contact_geometry

VOXEL = (0.4, 0.2, 0.2)
PSF = (0.5, 0.17, 0.17)


@pytest.mark.parametrize("supersample", [1, 2])
@pytest.mark.parametrize("radius", [2.0, 3.4])
def test_sphere_volume_matches_4_3_pi_r3_on_anisotropic_voxels(supersample, radius):
    # physics: partial-volume occupancy integrates to the ball volume 4/3 pi R^3 (closed form);
    # the linear ramp misses the surface curvature, an error ~ (grid spacing / R) that must
    # shrink with supersampling
    tol = 0.065 * max(VOXEL) / supersample / radius
    shape = tuple(int(10 / d * supersample) for d in VOXEL)
    occ = sphere_occupancy(
        np.array([[5.03, 4.91, 5.07]]), np.array([radius]), shape, VOXEL, supersample
    )
    volume = occ.sum() * np.prod(VOXEL) / supersample**3
    assert volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=tol)


def test_union_of_two_spheres_volume_is_sum_minus_lens():
    # physics: |A u B| = |A| + |B| - |lens|, lens = two caps (closed form)
    R1, R2, d = 3.0, 2.5, 4.8
    c = np.array([[6.0, 6.0, 4.0], [6.0, 6.0, 4.0 + d]])
    ss = 2
    shape = tuple(int(13 / v * ss) for v in VOXEL)
    occ = sphere_occupancy(c, np.array([R1, R2]), shape, VOXEL, ss)
    h1 = (d**2 + R1**2 - R2**2) / (2 * d)
    lens = lens_cap_volume(R1, h1) + lens_cap_volume(R2, d - h1)
    exact = 4 / 3 * np.pi * (R1**3 + R2**3) - lens
    assert occ.sum() * np.prod(VOXEL) / ss**3 == pytest.approx(exact, rel=2e-3)


@pytest.mark.parametrize("normal", [(0, 0, 1), (1, 0, 0), (0.6, 0.0, 0.8), (0.48, 0.6, 0.64)])
def test_facet_weight_integrates_to_pi_r2_t_for_tilted_discs(normal):
    # physics: a disc of radius r and thickness t has volume pi r^2 t whatever its tilt
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    r, t = 1.1, 0.4
    shape = tuple(int(6 / v * 2) for v in VOXEL)
    fw = facet_weight(np.array([[3.0, 3.0, 3.0]]), n[None], np.array([r]), t, shape, VOXEL, 2)
    assert fw.sum() * np.prod(VOXEL) / 8 == pytest.approx(np.pi * r**2 * t, rel=2e-3)


def test_blur_conserves_facet_signal_so_excess_integral_is_contrast_t_area():
    # physics: convolution with a normalised PSF conserves the integral; the excess of a facet
    # over the droplet model integrates to (I_facet - I_drop) t A, the basis of A_mea
    c = np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 11.4]])
    R = np.array([3.4, 3.4])
    p, n, rc = contact_geometry(c[:1], c[1:], R[:1], R[1:])
    area = 1.3
    fac = dict(points_um=p, normals=n, radii_um=np.array([np.sqrt(area / np.pi)]), thickness_um=0.4)
    shape = (26, 50, 82)
    with_f = render_image_model(shape, VOXEL, PSF, c, R, 30, 90, 210, fac)
    without = render_image_model(shape, VOXEL, PSF, c, R, 30, 90)
    excess = (with_f - without).sum() * np.prod(VOXEL)
    # facet radii are rescaled so that the rendered volume is pi r^2 t (the partial-volume ramp
    # at the rim alone overestimates a 0.64 um disc by ~1 %)
    assert excess == pytest.approx(120 * 0.4 * area, rel=2e-3)
    # blurred, even this facet seen edge-on in the sharp x direction keeps only ~half its peak
    # contrast (less for tilted ones): a threshold at the facet grey level would miss it
    assert (with_f - without).max() < 0.6 * 120


def test_analytic_blurred_sphere_agrees_with_exact_renderer():
    # two implementations of one image model: closed-form blurred ball (annealing) versus
    # supersampled partial volumes convolved with the PSF (synthesis)
    c = np.array([[6.0, 6.1, 5.9]])
    R = np.array([3.4])
    shape = (30, 60, 60)
    exact = render_image_model(shape, VOXEL, PSF, c, R, 30, 90, supersample=2)
    analytic = model_image(shape, c, R, VOXEL, PSF, 30, 60)
    diff = analytic - exact
    assert np.sqrt(np.mean(diff**2)) < 0.3  # grey levels, for a contrast of 60
    assert np.abs(diff).max() < 2.0


def test_volume_equivalent_radius_of_two_truncated_spheres():
    # closed form: each sphere loses the cap beyond the radical plane, pi t^2 (3R - t) / 3
    from emulsion_fit.packing import volume_equivalent_radii

    R1, R2, d = 3.0, 2.5, 5.2
    h1 = (d**2 + R1**2 - R2**2) / (2 * d)
    caps = [lens_cap_volume(R1, h1), lens_cap_volume(R2, d - h1)]
    got = volume_equivalent_radii(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, d]]), np.array([R1, R2]))
    for R, cap, r in zip((R1, R2), caps, got):
        assert 4 / 3 * np.pi * r**3 == pytest.approx(4 / 3 * np.pi * R**3 - cap, rel=1e-12)


def test_volume_equivalent_radius_recovers_undeformed_radii_of_the_phantom():
    """The phantom's volume-conserving droplets are spheres of radius R' > R cut by their
    Laguerre faces, R' solved so that the volume is 4/3 pi R^3. From the free-surface spheres
    (the reconstruction's), the volume-equivalent radius gives back most of R' - R: measured
    median R_vol - R = +5 nm where R' - R = +22 nm (droplets whole in a 20 um render; the
    rounded edges and curved faces, which the truncated sphere lacks, make the rest)."""
    from emulsion_fit.packing import volume_equivalent_radii
    from emulsion_fit.phantom import render_phantom

    _, truth, _ = render_phantom(box_length_um=20.0, seed=4, noise=False, supersample=1)
    c, R, Rp = truth["centres_um"], truth["radii_um"], truth["sphere_radii_um"]
    whole = truth["whole_in_render_grid"]
    r_vol = volume_equivalent_radii(c, Rp)
    assert np.median(np.abs(Rp - R)[whole]) > 0.01
    assert np.median(np.abs(r_vol - R)[whole]) < 0.35 * np.median(np.abs(Rp - R)[whole])


def test_volume_conserving_radii_give_each_cut_sphere_its_undeformed_volume():
    # closed form for a pair: 4/3 pi R'^3 minus the cap beyond the radical plane = 4/3 pi R^3
    from emulsion_fit.packing import volume_conserving_radii

    R = np.array([3.0, 2.5])
    d = 5.2
    Rp = volume_conserving_radii(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, d]]), R)
    assert np.all(Rp > R)
    h1 = (d**2 + Rp[0] ** 2 - Rp[1] ** 2) / (2 * d)
    kept = 4 / 3 * np.pi * Rp**3 - np.array(
        [lens_cap_volume(Rp[0], h1), lens_cap_volume(Rp[1], d - h1)]
    )
    np.testing.assert_allclose(kept, 4 / 3 * np.pi * R**3, rtol=1e-6)


def test_volume_conserving_radii_are_periodic_and_shift_invariant():
    # a dense periodic packing moved across the faces of its box keeps every R'
    from emulsion_fit.packing import make_packing, volume_conserving_radii, volume_equivalent_radii

    L = 20.0
    c, r, _ = make_packing(L, 0.80, 3.4, 0.1, seed=2)
    Rp = volume_conserving_radii(c, r, L)
    Rp_shifted = volume_conserving_radii(c + np.array([7.3, -11.1, 19.9]), r, L)
    np.testing.assert_allclose(Rp_shifted, Rp, atol=1e-9)
    np.testing.assert_allclose(volume_equivalent_radii(c, Rp, L), r, atol=1e-6)
    # 10-70 nm of bulge at phi = 0.80 (module docstring of synth)
    assert 0.005 < np.min(Rp - r) and np.max(Rp - r) < 0.1


def test_synth_draws_inflated_spheres_and_plants_with_the_undeformed_radii():
    from emulsion_fit.synth import synthesize

    c = np.array([[5.0, 6.0, 5.0], [5.0, 6.0, 11.4]])
    r = np.array([3.4, 3.3])
    for volume, inflated in (("conserved", True), ("truncated", False)):
        _, truth, _ = synthesize(c, r, shape=(25, 60, 85), droplet_volume=volume, seed=0)
        assert np.all(truth["radii_um"] == r)
        assert np.all(truth["sphere_radii_um"] > r) == inflated
        d = np.linalg.norm(c[1] - c[0])
        assert truth["xi_um"][0] == pytest.approx((r.sum() - d) / 2, rel=1e-12)
        assert np.all(np.abs(truth["volume_ratio"] - 1) < 1e-6) == inflated


def _smooth_max(a, b, k):
    h = np.clip((k - np.abs(a - b)) / k, 0, None)
    return np.maximum(a, b) + 0.25 * h * h * k


def _rounded_face_loss(R, h, k):
    """Volume between a sphere cut by a plane at h from its centre and the same droplet with
    the crease rounded by the smooth maximum over k: axisymmetric quadrature of the shapes."""
    rho = np.linspace(0, np.sqrt((R + k) ** 2 - h**2) + 0.05, 1500)
    z = np.linspace(-0.6, 0.0, 6001)
    P, Z = np.meshgrid(rho, z, indexing="ij")
    s = np.sqrt(P**2 + (Z + h) ** 2) - R
    lost = (s < 0) & (Z < 0) & ~(_smooth_max(s, Z, k) < 0)
    return np.trapezoid(2 * np.pi * rho * lost.sum(axis=1) * (z[1] - z[0]), rho)


@pytest.mark.parametrize(
    "R1, R2, d, k",
    [(3.0, 3.0, 5.9, 0.15), (3.0, 2.5, 5.2, 0.15), (3.4, 3.4, 6.76, 0.1), (2.0, 2.2, 4.1, 0.3)],
)
def test_rim_volume_is_what_a_rounded_crease_takes_and_the_render_holds_it(R1, R2, d, k):
    """The closed form of ``rim_volumes`` (a sheet t(rho) linear in the distances) against a
    quadrature of the smooth-maximum shapes themselves, for overlaps below and above k:
    measured within 1.5 % at k = 0.1-0.15 um and 4 % at k = 0.3 um on R = 2 um. The blurred
    render conserves that volume (0.2 %)."""
    from emulsion_fit.packing import rim_volumes
    from emulsion_fit.reconstruction import render_rim

    centres = np.array([[6.0, 7.0, 7.0], [6.0, 7.0, 7.0 + d]])
    radii = np.array([R1, R2])
    h1 = (d * d + R1 * R1 - R2 * R2) / (2 * d)
    got = rim_volumes(centres, radii, k)
    np.testing.assert_allclose(
        got, [_rounded_face_loss(R1, h1, k), _rounded_face_loss(R2, d - h1, k)], rtol=0.05
    )
    vox = (0.25, 0.2, 0.2)
    image = render_rim((56, 70, 70), vox, (0.5, 0.18, 0.18), centres, radii, [[0, 1]], k)
    assert float(image.sum(dtype=np.float64)) * np.prod(vox) == pytest.approx(got.sum(), rel=0.01)


def test_rim_model_explains_the_phantoms_rounded_contact_line():
    """The phantom rounds its droplets' face edges by the smooth maximum (edge_rounding_um).
    The image of a rounded pair less that of the sharp one, each against its own free-surface
    spheres, is the dark band the rim model draws: measured, the model takes 96-98 % of its
    squared norm away and holds its volume to 1-3 % (xi = 0.05 and 0.3 um)."""
    from emulsion_fit import phantom as P
    from emulsion_fit.reconstruction import render_rim

    n = np.array([0.3, 0.5, 0.81])
    n /= np.linalg.norm(n)
    mid = np.array([7.0, 7.0, 7.0])
    for R, xi in ((3.0, 0.05), (3.4, 0.3)):
        centres = [(mid - (R - xi) * n).tolist(), (mid + (R - xi) * n).tolist()]
        diff = {}
        for k in (0.0, 0.15):
            img, truth, _ = P.render_intensity(
                box_length_um=14.0,
                centres_um=centres,
                radii_um=[R, 1.05 * R],
                shape="volume_conserving",
                area_prefactor=1.0,
                area_exponent=1.0,
                area_scatter=0.0,
                facet_grey=95.0,  # no facet: the droplets alone
                edge_rounding_um=k,
                noise=False,
            )
            at = truth["attrs"]
            vox, psf = at["voxel_size_um"], at["psf_sigma_um"]
            c = np.asarray(truth["centres_um"], float) + 0.5 * np.asarray(vox)
            rp = np.asarray(truth["sphere_radii_um"], float)
            contrast = at["droplet_grey"] - at["background_grey"]
            spheres = render_image_model(
                img.shape, vox, psf, c, rp, at["background_grey"], at["droplet_grey"]
            )
            diff[k] = img.astype(np.float64) - spheres
            if k:
                band = -contrast * render_rim(img.shape, vox, psf, c, rp, [[0, 1]], k)
        D = diff[0.15] - diff[0.0]
        assert np.sum((D - band) ** 2) < 0.1 * np.sum(D**2), (R, xi)
        assert band.sum() == pytest.approx(D.sum(), rel=0.05), (R, xi)


def test_volume_radius_with_the_rim_recovers_the_phantoms_undeformed_radii():
    """With the phantom's own rounding (0.15 um) taken off the truncated spheres, the volume
    radius comes within 2 nm of the undeformed one: measured median |R_vol - R| 5.0 nm with
    sharp creases, 1.8 nm with the rim (R' - R: 22 nm)."""
    from emulsion_fit.packing import volume_equivalent_radii
    from emulsion_fit.phantom import render_phantom

    _, truth, _ = render_phantom(box_length_um=20.0, seed=4, noise=False, supersample=1)
    c, R, Rp = truth["centres_um"], truth["radii_um"], truth["sphere_radii_um"]
    whole = truth["whole_in_render_grid"]
    k = truth["attrs"]["edge_rounding_um"]
    sharp = np.median(np.abs(volume_equivalent_radii(c, Rp) - R)[whole])
    rounded = np.median(np.abs(volume_equivalent_radii(c, Rp, rim_um=k) - R)[whole])
    assert rounded < 0.5 * sharp
