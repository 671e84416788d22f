"""Conservation laws, symmetries and stability of the integrator on small packings."""

import math

import numpy as np
import pytest

from dem import laws, measure
from dem.engine import Engine, at_rest

from .builders import GLASS, R_GRAIN, RHO_GRAIN, engine_for, overlapping_packing, paper_emulsion_law


def total_energy(engine):
    s = engine.state
    net = measure.contact_network(s.position, s.radius, s.box_length, engine.law)
    return measure.kinetic_energy(s.mass, s.velocity) + measure.elastic_energy(net, engine.law)


def agitated_packing(law, n=100, seed=5, fraction=0.1, kinetic_over_elastic=1.0):
    x, r, box = overlapping_packing(n, 0.66, seed, radius=1e-4)
    rng = np.random.default_rng(seed)
    e = engine_for(x, r, box, law, fraction=0.1, damping=0.5)
    e.advance(4000)  # settle into a force-balanced state of this law
    e.time_step *= fraction / 0.1
    e.damping_rate = 0.0
    # kinetic energy in a chosen ratio to the stored elastic energy
    e0 = total_energy(e)
    v = rng.normal(size=(n, 3))
    v -= v.mean(axis=0)
    v *= math.sqrt(kinetic_over_elastic * e0 / (0.5 * np.sum(e.state.mass[:, None] * v**2)))
    e.state.velocity[:] = v
    return e


def test_newton_third_law_and_zero_net_force_and_torque():
    """Sum of forces vanishes; sum of spins' torques plus orbital torques r x F vanishes."""
    law = laws.hertz_mindlin(friction=0.3, **GLASS)
    x, r, box = overlapping_packing(150, 0.66, 1)
    rng = np.random.default_rng(0)
    e = engine_for(
        x,
        r,
        box,
        law,
        velocity=rng.normal(0, 0.05, (150, 3)),
        angular_velocity=rng.normal(0, 500.0, (150, 3)),
    )
    e.advance(200)  # build up tangential springs
    s = e.state
    scale = np.abs(s.force).max()
    assert np.abs(s.force.sum(axis=0)).max() < 1e-12 * scale * len(r)
    pairs, spring = e.springs()
    assert len(pairs) > 50
    net = measure.contact_network(s.position, s.radius, s.box_length, law, pairs, spring)
    orbital = np.cross(net.branch, net.force).sum(axis=0)  # x_i x F + x_j x (-F) = r_ij x F
    total = s.torque.sum(axis=0) + orbital
    assert np.abs(total).max() < 1e-11 * np.abs(s.torque).max() * len(r)


def test_energy_conservation_frictionless_without_damping():
    """Velocity Verlet conserves energy: over 4e4 steps at the default dt = 0.1 contact
    times the relative error stays bounded (measured 2e-4 to 5e-4, the O(dt^2) offset of a
    symplectic scheme plus the kicks of contacts opening where xi^(1/2) is not smooth)
    and does not drift: the last quarter's mean is within 3e-4 of the first quarter's,
    which a systematic gain of 1e-8 per step would break."""
    e = agitated_packing(laws.hertz_mindlin(friction=0.0, **GLASS))
    e0 = total_energy(e)
    error = []
    for _ in range(20):
        e.advance(2000)
        error.append(total_energy(e) / e0 - 1.0)
    assert max(map(abs, error)) < 1e-3, error
    assert abs(np.mean(error[-5:]) - np.mean(error[:5])) < 3e-4, error


def test_energy_error_is_second_order_in_time_step():
    """Halving dt divides the energy error over a fixed physical time by 4.

    Small agitation of a packing settled under its own law, so that contacts barely open or
    close (where xi^(1/2) is not smooth and the order would drop): the scheme's order shows.
    """
    law = laws.hertz_mindlin(friction=0.0, **GLASS)
    errors = []
    for fraction in (0.2, 0.1, 0.05):
        e = agitated_packing(law, n=80, seed=9, fraction=fraction, kinetic_over_elastic=1e-3)
        e0 = total_energy(e)
        worst = 0.0
        for _ in range(int(round(40 * 0.2 / fraction))):
            e.advance(5)
            worst = max(worst, abs(total_energy(e) - e0))
        errors.append(worst / e0)
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(3.5 < q < 4.5 for q in ratios), (errors, ratios)


def test_stability_limit_of_a_compressed_chain_is_one_contact_time():
    """Velocity Verlet on a periodic chain of springs k and masses m: the fastest mode has
    omega = 2 sqrt(k/m), so dt < 2/omega = sqrt(m/k), exactly one contact time. Checked by
    experiment on both sides of the limit (linear law, so k does not depend on overlap)."""
    law = laws.linear(9.8e-3, 1e-6)
    n, r = 8, 1e-6
    spacing = 2 * r * 0.99
    box = n * spacing
    x = np.zeros((n, 3)) + box / 2
    x[:, 0] = (np.arange(n) + 0.5) * spacing
    x[:, 0] += 1e-3 * spacing * (-1.0) ** np.arange(n)  # seed the zone-boundary mode
    amplitude = {}
    for fraction in (0.95, 1.05):
        e = engine_for(x, np.full(n, r), box, law, fraction=fraction, density=1000.0)
        e.advance(300)
        d = e.state.position[:, 0] - x[:, 0]
        amplitude[fraction] = np.abs(d - box * np.rint(d / box)).max() / (1e-3 * spacing)
    assert amplitude[0.95] < 3.0 and amplitude[1.05] > 30.0, amplitude
    # the validator's packing-wide bound lies safely inside the chain's limit
    assert laws.STABILITY_LIMIT_FRACTION < 0.95


def test_forces_invariant_under_translation_across_periodic_images():
    law = laws.hertz_mindlin(friction=0.0, **GLASS)
    x, r, box = overlapping_packing(150, 0.66, 2)
    f0 = engine_for(x, r, box, law).state.force
    shifted = (x + np.array([0.37, -0.81, 0.55]) * box) % box
    f1 = engine_for(shifted, r, box, law).state.force
    np.testing.assert_allclose(f1, f0, rtol=1e-9, atol=1e-9 * np.abs(f0).max())


def test_forces_rotate_with_a_cubic_rotation_of_the_packing():
    """A 90 degree turn about z maps the periodic cube onto itself: forces turn with it."""
    law = laws.hertz_mindlin(friction=0.0, **GLASS)
    x, r, box = overlapping_packing(150, 0.66, 4)
    f0 = engine_for(x, r, box, law).state.force
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    f1 = engine_for((x @ turn.T) % box, r, box, law).state.force
    np.testing.assert_allclose(f1, f0 @ turn.T, rtol=1e-9, atol=1e-9 * np.abs(f0).max())


def test_trajectory_independent_of_neighbour_skin():
    """The skin only decides when lists are rebuilt; the dynamics must not see it."""
    law = paper_emulsion_law()
    x, r, box = overlapping_packing(120, 0.66, 6, radius=1e-6)
    out = []
    for skin in (0.02, 0.3):
        e = engine_for(x, r, box, law, skin_fraction=skin, density=1000.0, damping=0.1)
        e.advance(1500, -1e-4 * box / 1500)
        out.append((e.state.position.copy(), e.n_rebuilds))
    (p0, n0), (p1, n1) = out
    assert n0 > n1  # the thin skin did rebuild more often
    d = p0 - p1
    final_box = e.state.box_length
    d -= final_box * np.rint(d / final_box)
    assert np.abs(d).max() < 1e-9 * r.mean()


@pytest.mark.parametrize("frictional", [False, True])
def test_results_identical_for_one_and_two_threads(frictional):
    """Fixed chunks summed in a fixed order: threads change the speed, not one bit."""
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs two cores")
    law = laws.hertz_mindlin(friction=0.3 if frictional else 0.0, **GLASS)
    x, r, box = overlapping_packing(200, 0.64, 8)
    runs = []
    for threads in (1, 2):
        e = engine_for(x, r, box, law, damping=0.05, threads=threads, chunks=3)
        e.advance(300)
        runs.append(e.state.position.copy())
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("frictional", [False, True])
def test_chunking_changes_only_the_order_of_sums(frictional):
    """Chunks share the rows of their neighbours (also across the periodic faces): forces,
    torques and a short trajectory agree with one chunk to round-off for any chunk count."""
    law = laws.hertz_mindlin(friction=0.3 if frictional else 0.0, **GLASS)
    x, r, box = overlapping_packing(200, 0.64, 8)
    runs = {}
    for chunks in (1, 3, 7):
        e = engine_for(x, r, box, law, damping=0.05, chunks=chunks)
        first = e.state.force.copy()
        e.advance(200)
        torque = None if e.state.torque is None else e.state.torque.copy()
        runs[chunks] = (first, torque), e.state.position.copy(), e.state.force.copy()
        assert chunks == 1 or len(e._chunking[2]) > 0  # rows really are shared
    (f1, t1), x1, g1 = runs[1]
    scale = np.abs(f1).max()
    for chunks in (3, 7):
        (f, t), x_end, g = runs[chunks]
        np.testing.assert_allclose(f, f1, rtol=0, atol=1e-12 * scale)
        if frictional:
            assert np.abs(t1).max() > 0
            np.testing.assert_allclose(t, t1, rtol=0, atol=1e-8 * np.abs(t1).max())
        np.testing.assert_allclose(x_end, x1, rtol=0, atol=1e-10 * r.mean())
        np.testing.assert_allclose(g, g1, rtol=0, atol=1e-9 * scale)


def test_free_flight_and_damping_without_contacts():
    """No contact at all: free flight x = x0 + v t; with damping gamma the velocity decays by
    the scheme's exact factor ((1 - g dt/2) / (1 + g dt/2)) per step, the Pade form of
    exp(-g dt), and positions advance by the matching geometric sum."""
    law = laws.hertz_mindlin(friction=0.3, **GLASS)
    r = np.full(2, 1e-4)
    box = 4e-3
    x = np.array([[1e-3, 1e-3, 1e-3], [3e-3, 3e-3, 3e-3]])
    v = np.array([[0.3, -0.2, 0.1], [-0.1, 0.05, 0.2]])
    e = engine_for(x, r, box, law, velocity=v, damping=0.0)
    steps = 200
    e.advance(steps)
    dt = e.time_step
    expected = (x + v * dt * steps) % box
    np.testing.assert_allclose(e.state.position % box, expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(e.state.velocity, v)

    e = engine_for(x, r, box, law, velocity=v, damping=0.5)
    a = 0.5 * e.damping_rate * e.time_step
    q = (1 - a) / (1 + a)
    e.advance(steps)
    np.testing.assert_allclose(e.state.velocity, v * q**steps, rtol=1e-12)
    travelled = v * e.time_step * (1 - a) * (1 - q**steps) / (1 - q)
    np.testing.assert_allclose(e.state.position % box, (x + travelled) % box, rtol=0, atol=1e-15)


def test_a_state_at_rest_does_not_move_the_callers_arrays():
    x, r, box = overlapping_packing(50, 0.66, 3)
    x0 = x.copy()
    state = at_rest(x, r, RHO_GRAIN, box, False)
    Engine(state, laws.linear(9.8e-3, R_GRAIN), 1e-9, 0.0, 0.2 * R_GRAIN).advance(20)
    np.testing.assert_array_equal(x, x0)
    assert np.any(state.position != x0)
