"""The near list that the pair loops walk: every contact is in it, whatever its margin, under
compression, expansion and a fixed box; the springs of the pairs that leave it are forgotten."""

import numpy as np
import pytest

from dem import laws, measure
from dem._kernels.neighbours import build_near_list

from .builders import GLASS, R_GRAIN, engine_for, overlapping_packing, paper_emulsion_law

LAWS = {
    "frictionless_hertz": lambda: laws.hertz_mindlin(**GLASS, friction=0.0),
    "hertz_mindlin": lambda: laws.hertz_mindlin(**GLASS, friction=0.3),
    "hertz_mindlin_mu_inf": lambda: laws.hertz_mindlin(**GLASS, friction=np.inf),
    "emulsion": paper_emulsion_law,
}


def _contacts(engine):
    s = engine.state
    network = measure.contact_network(s.position, s.radius, s.box_length, engine.law)
    return set(zip(network.i.tolist(), network.j.tolist()))


@pytest.mark.parametrize("law_name", list(LAWS))
@pytest.mark.parametrize("box_rate", [-1e-4, 0.0, 1e-4])  # diameters per step
def test_forces_do_not_depend_on_the_near_margin(law_name, box_rate):
    """Margins 0 (the near list rebuilt every step), a tenth of the skin (the default) and
    the whole skin (never rebuilt between neighbour-list builds) give the same forces,
    torques and springs to round-off over 300 steps in which contacts open and close: a
    contact missed for one step would change a force by its own size. The order of the
    sums depends on the history of the near list's builds, hence round-off, not bits."""
    law = LAWS[law_name]()
    radius_scale = 1e-6 if law_name == "emulsion" else R_GRAIN
    x, r, box = overlapping_packing(n=150, phi=0.66, seed=5, radius=radius_scale)
    rng = np.random.default_rng(1)
    kick = rng.normal(size=x.shape)
    runs = {}
    for margin in (0.0, 0.1, 1.0):
        e = engine_for(x, r, box, law, near_margin_fraction=margin)
        # thermal-like motion of 2e-3 R per step, so that pairs come into and out of touch
        e.state.velocity[:] = kick * (2e-3 * r.mean() / e.time_step)
        before = _contacts(e)
        samples = []
        for _ in range(10):
            e.advance(30, box_rate * 2 * r.mean())
            frictional = e.state.torque if law.frictional else np.zeros(0)
            samples.append((e.state.force.copy(), frictional.copy()))
        runs[margin] = (samples, e)
    after = _contacts(e)
    assert before - after and after - before, "no contact opened or closed: the test is idle"
    reference, e_ref = runs[1.0]
    for margin in (0.0, 0.1):
        samples, e = runs[margin]
        for (force, torque), (force_ref, torque_ref) in zip(samples, reference):
            scale = np.abs(force_ref).max()
            assert np.abs(force - force_ref).max() < 1e-8 * scale, margin
            if law.frictional:
                assert np.abs(torque - torque_ref).max() < 1e-8 * np.abs(torque_ref).max()
        if law.frictional:
            pairs, spring = e.springs()
            pairs_ref, spring_ref = e_ref.springs()
            assert {tuple(p) for p in pairs} == {tuple(p) for p in pairs_ref}
        assert e.n_rebuilds == e_ref.n_rebuilds
    # margin 0 rebuilds the near list every step; the whole skin with the neighbour list
    # only, but for an expanding box, where its test is stricter (pairs of small radii)
    assert runs[0.0][1].n_near_builds >= 300
    if box_rate <= 0:
        assert e_ref.n_near_builds == e_ref.n_rebuilds
    assert 0 < runs[0.1][1].n_near_builds < 300


def test_a_pair_that_leaves_the_near_list_forgets_its_spring():
    """Three neighbours of particle 0: touching (1), 0.05 R apart (2) and 0.5 R apart (3),
    all with springs. With a margin of 0.1 R, 1 and 2 move to the front of the row in
    their order and keep their springs; 3 goes behind them, its spring zeroed."""
    r = 1.0
    position = np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 7.0], [7.05, 5.0, 5.0], [5.0, 7.5, 5.0]])
    radius = np.full(4, r)
    start = np.array([0, 3, 3, 3, 3])
    index = np.array([3, 1, 2], np.uint32)
    image = np.full(3, 13, np.uint8)  # no periodic shift
    spring = np.array([[3.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    count = np.zeros(4, np.uint32)
    reference = np.zeros((4, 3))
    build_near_list(
        position,
        radius,
        20.0,
        (start, index, image),
        0.1 * r,
        np.array([0, 4]),
        count,
        spring,
        reference,
    )
    assert count.tolist() == [2, 0, 0, 0]
    assert index.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(spring[:, 0], [1.0, 2.0, 0.0])
    np.testing.assert_allclose(reference, position / 20.0, rtol=1e-15)
