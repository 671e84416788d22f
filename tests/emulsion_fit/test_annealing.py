"""Monte Carlo annealing and the exact-model polish on a small stack with known droplets."""

import numpy as np

from emulsion_fit.annealing import anneal, image_cost, polish_exact, radius_bias_um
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
