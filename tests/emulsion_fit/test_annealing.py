"""Monte Carlo annealing and the exact-model polish on a small stack with known droplets."""

import math

import numba
import numpy as np

from emulsion_fit.annealing import CUT, _occ, anneal, image_cost, polish_exact, radius_bias_um
from emulsion_fit.detection import estimate_grey_levels


def test_annealing_decreases_cost_and_recovers_perturbed_droplets(small_pair_stack):
    # reference: the synthesiser's droplets; start 0.15 um / 3 % away from them
    stack, truth = small_pair_stack
    rng = np.random.default_rng(0)
    c0 = truth["centres_um"] + rng.normal(0, 0.15, truth["centres_um"].shape)
    r0 = truth["sphere_radii_um"] * (1 + rng.normal(0, 0.03, truth["sphere_radii_um"].shape))
    levels = estimate_grey_levels(stack)
    res = anneal(stack, c0, r0, levels, n_sweeps=40, progress=False, seed=1)
    h = res.cost_history
    assert h[-1] < 0.7 * h[0]
    # mostly downhill: no level-refit step raises the cost by more than 1 %
    assert np.all(np.diff(h) < 0.01 * h[0])
    dc = np.linalg.norm(res.centres_um - truth["centres_um"], axis=1)
    dr = res.radii_um - truth["sphere_radii_um"]
    # from 0.26 um (centres) and 0.10 um (radii) rms at the start
    assert np.sqrt(np.mean(dc**2)) < 0.05
    assert np.sqrt(np.mean(dr**2)) < 0.03
    assert res.cost_history.shape == (41,)
    assert np.all((res.acceptance >= 0) & (res.acceptance <= 1))


def test_exact_polish_reaches_nanometre_level_overlaps(small_pair_stack):
    # reference: the half overlaps of the drawn spheres (the sphere model's own xi)
    stack, truth = small_pair_stack
    levels = estimate_grey_levels(stack)
    rng = np.random.default_rng(3)
    c0 = truth["centres_um"] + rng.normal(0, 0.05, truth["centres_um"].shape)
    r0 = truth["sphere_radii_um"] + rng.normal(0, 0.03, truth["sphere_radii_um"].shape)
    res = anneal(stack, c0, r0, levels, n_sweeps=20, progress=False)
    c1, r1, hist = polish_exact(stack, res.centres_um, res.radii_um, res.weight, n_iterations=3)
    assert hist[-1] <= hist[0]
    p = truth["contacts"]
    c, r = truth["centres_um"], truth["sphere_radii_um"]
    d = np.linalg.norm(c1[p[:, 0]] - c1[p[:, 1]], axis=1)
    xi = (r1[p[:, 0]] + r1[p[:, 1]] - d) / 2
    xi_true = (r[p[:, 0]] + r[p[:, 1]] - np.linalg.norm(c[p[:, 0]] - c[p[:, 1]], axis=1)) / 2
    assert np.max(np.abs(xi - xi_true)) < 0.02


def test_cost_is_lowest_at_truth_along_each_parameter(small_pair_stack):
    # the cost function itself: moving one droplet off its true position raises it
    stack, truth = small_pair_stack
    levels = estimate_grey_levels(stack)
    c, r = truth["centres_um"].copy(), truth["sphere_radii_um"].copy()
    base = image_cost(stack, c, r, levels)
    for axis in range(3):
        cc = c.copy()
        cc[2, axis] += 0.1
        assert image_cost(stack, cc, r, levels) > base
    rr = r.copy()
    rr[2] += 0.05
    assert image_cost(stack, c, rr, levels) > base


def test_radius_bias_of_analytic_model_is_small():
    # the clipped closed-form model against the exact renderer: a few nanometres
    assert abs(radius_bias_um((0.4, 0.2, 0.2), (0.5, 0.17, 0.17), 3.4)) < 0.02


def test_annealing_gives_the_same_droplets_on_one_and_two_threads(tmp_path):
    # the colours keep parallel moves apart and the random numbers are drawn per droplet, so a
    # seed fixes the packing whatever the thread count (each run in its own process: numba's
    # thread count is fixed at start)
    import os
    import subprocess
    import sys

    from tests.emulsion_fit.conftest import FIXTURES

    script = (
        "import sys, numpy as np\n"
        "from emulsion_fit.stack_io import read_stack\n"
        "from emulsion_fit.detection import detect_droplets, estimate_grey_levels\n"
        "from emulsion_fit.annealing import anneal\n"
        "st = read_stack(sys.argv[1]); d = detect_droplets(st)\n"
        "r = anneal(st, d.centres_um, d.radii_um, estimate_grey_levels(st), n_sweeps=3,\n"
        "           progress=False, seed=4)\n"
        "np.save(sys.argv[2], np.hstack([r.centres_um, r.radii_um[:, None]]))\n"
    )
    out = {}
    for threads in (1, 2):
        out[threads] = tmp_path / f"t{threads}.npy"
        env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
        stack = os.path.join(FIXTURES, "small_b078_seed3.h5")
        cmd = [sys.executable, "-c", script, stack, str(out[threads])]
        subprocess.run(cmd, env=env, check=True)
    one, two = np.load(out[1]), np.load(out[2])
    assert len(one) > 30
    np.testing.assert_array_equal(one, two)


@numba.njit
def _ray_extent(R, s2, a, dirs):
    """Largest |x_a| over points r n (n in dirs) of non-zero occupancy, marching in from far
    outside along each ray in steps of 1e-4 of the start radius."""
    r_far = R + 3 * CUT * math.sqrt(max(s2[0], max(s2[1], s2[2]))) + 1.0
    best = 0.0
    for k in range(dirs.shape[0]):
        n = dirs[k]
        r = r_far
        while r > 0 and _occ(n[0] * r, n[1] * r, n[2] * r, R, s2[0], s2[1], s2[2]) == 0.0:
            r -= 1e-4 * r_far
        best = max(best, abs(n[a]) * r)
    return best


def test_support_box_holds_every_non_zero_occupancy():
    # the per-axis support box of _support against the closed-form occupancy itself: every
    # voxel centre outside it must give exactly 0, for radii from 0.3 to 15 um and PSFs from
    # isotropic to 6x elongated
    from emulsion_fit.annealing import _support

    rng = np.random.default_rng(7)
    for _ in range(40):
        R = float(np.exp(rng.uniform(np.log(0.3), np.log(15.0))))
        s2 = np.exp(rng.uniform(np.log(0.05), np.log(1.0), 3)) ** 2
        reach = _support(R, s2, 0.0)
        # points just beyond the box along one axis, anywhere across the other two
        for a in range(3):
            p = rng.uniform(-1, 1, (2000, 3)) * reach
            p[:, a] = np.sign(p[:, a]) * reach[a] * (1 + rng.uniform(0, 0.05, 2000))
            occ = [_occ(z, y, x, R, *s2) for z, y, x in p]
            assert max(occ) == 0.0
        # and the box is not loose: along rays, the outermost non-zero occupancy reaches the
        # box face to within 3 % wherever the droplet is larger than the blur
        if R > 4 * np.sqrt(s2.max()):
            dirs = rng.normal(size=(4000, 3))
            dirs /= np.linalg.norm(dirs, axis=1)[:, None]
            for a in range(3):
                assert _ray_extent(R, s2, a, dirs) > 0.97 * reach[a]
    # a confocal PSF, 3x longer along z: the box holds about half the cube's voxels
    reach = _support(3.4, np.array([0.6, 0.2, 0.2]) ** 2, 0.0)
    assert np.prod(reach) / (3.4 + CUT * 0.6) ** 3 < 0.6
    # but a droplet shrunk towards r_min is wider than that cube: its curvature term
    # tr(Sigma^2) / 2R^2 spreads the edge beyond CUT sigma_max (the cube missed such voxels)
    s2 = np.array([0.6, 0.2, 0.2]) ** 2
    reach = _support(0.31, s2, 0.0)
    assert reach.min() > 0.31 + CUT * 0.6
    assert _occ(-1.55, -3.3, 0.33, 0.31, *s2) > 0.0


def test_sweeps_keep_stored_occupancies_and_sum_consistent(small_pair_stack):
    # the sweep updates the model sum S and each droplet's stored occupancy move by move; after
    # many moves both must equal what a fresh evaluation of the final droplets gives
    from emulsion_fit.annealing import _add_spheres, _own_occupancies, _sweep, effective_sigma_um

    stack, truth = small_pair_stack
    vox = np.asarray(stack.voxel_size_um, float)
    s2 = effective_sigma_um(stack.psf_sigma_um, vox) ** 2
    rng = np.random.default_rng(5)
    n = len(truth["sphere_radii_um"])
    params = np.hstack(
        [
            truth["centres_um"] + rng.normal(0, 0.1, (n, 3)),
            truth["sphere_radii_um"][:, None] + rng.normal(0, 0.05, (n, 1)),
        ]
    )
    shape = np.asarray(stack.shape)
    S = np.zeros(stack.shape)
    _add_spheres(S, params, s2, vox, 1.0)
    cap = 200_000
    own, lo, hi = np.empty((n, cap)), np.empty((n, 3), np.int64), np.empty((n, 3), np.int64)
    _own_occupancies(params, s2, vox, shape, own, lo, hi)
    image = stack.image.astype(np.float32)
    weight = np.ones(stack.shape, np.uint8)
    steps = np.full((n, 2), 0.2)
    # one droplet per colour: sequential moves, each touching its neighbours' voxels
    colour_start, members = np.arange(n + 1), np.arange(n)
    accepted = 0
    for _ in range(15):
        n_acc = np.zeros((n, 2), np.int64)
        _sweep(
            S, image, weight, params, steps, n_acc, np.zeros((n, 2), np.int64), 1e9, 1.0,
            s2, vox, 35.0, 60.0, colour_start, members, rng.standard_normal((n, 4)),
            rng.random((n, 2)), 400_000, 0.3, 30.0, np.zeros(n), own, lo, hi,
        )  # fmt: skip
        accepted += n_acc.sum()
    assert accepted > 50  # T = 1e9: nearly every move is taken
    fresh = np.zeros(stack.shape)
    _add_spheres(fresh, params, s2, vox, 1.0)
    np.testing.assert_allclose(S, fresh, rtol=0, atol=1e-12)
    own2, lo2, hi2 = np.empty_like(own), np.empty_like(lo), np.empty_like(hi)
    _own_occupancies(params, s2, vox, shape, own2, lo2, hi2)
    np.testing.assert_array_equal(lo, lo2)
    np.testing.assert_array_equal(hi, hi2)
    for i in range(n):
        m = int(np.prod(hi[i] - lo[i]))
        np.testing.assert_array_equal(own[i, :m], own2[i, :m])
