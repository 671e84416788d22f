"""FIRE energy minimisation: equilibria against closed forms and the dynamics."""

import math

import numpy as np
import pytest

from dem import bench, laws, measure
from dem.minimise import Fire, fire

from .builders import GLASS, R_GRAIN, engine_for, overlapping_packing, paper_emulsion_law

LINEAR = laws.linear(9.8e-3, R_GRAIN)


def test_compressed_ring_ends_equally_spaced():
    """Four spheres on a periodic line of 7.6 R, each overlapping both neighbours: the only
    equilibrium spaces them L/4 apart, whatever the start."""
    r = R_GRAIN
    box = 7.6 * r
    x = np.zeros((4, 3))
    x[:, 0] = np.array([0.0, 1.7, 4.0, 5.7]) * r
    x[:, 1:] = 0.5 * box
    engine = engine_for(x, np.full(4, r), box, LINEAR)
    result = fire(engine, tolerance=1e-10)
    assert result.converged and result.unbalanced_force_ratio < 1e-10
    gaps = np.diff(np.sort(engine.state.position[:, 0] % box), append=np.nan)[:3]
    np.testing.assert_allclose(gaps, box / 4, rtol=1e-8)
    np.testing.assert_array_equal(engine.state.velocity, 0.0)


@pytest.mark.parametrize("law", [LINEAR, paper_emulsion_law()], ids=["linear", "emulsion"])
def test_minimised_jammed_packing_is_a_fixed_point_of_the_dynamics(law):
    """From rest at a minimum, undamped dynamics stays put; from the damped-only packing it
    does not, and the minimum has less elastic energy."""
    r = 1e-6 if law.name == "emulsion" else R_GRAIN
    x, rad, box = overlapping_packing(200, 0.68, 5, radius=r)
    density = 1000.0
    before = engine_for(x, rad, box, law, density=density)
    e_before = measure.elastic_energy(measure.contact_network(x, rad, box, law), law)
    engine = engine_for(x, rad, box, law, density=density)
    result = fire(engine, tolerance=1e-9)
    assert result.converged
    s = engine.state
    network = measure.contact_network(s.position, s.radius, s.box_length, law)
    e_min = measure.elastic_energy(network, law)
    assert 0 < e_min < e_before and measure.pressure(network, box) > 0
    moved = {}
    for name, e in (("damped only", before), ("minimised", engine)):
        x0 = e.state.position.copy()
        e.advance(2000)
        d = e.state.position - x0
        d -= box * np.rint(d / box)
        moved[name] = np.abs(d).max() / r
    assert moved["minimised"] < 1e-6 < moved["damped only"]


def test_gas_is_already_in_equilibrium():
    x = np.array([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0]]) * R_GRAIN
    result = fire(engine_for(x, np.full(2, R_GRAIN), 10 * R_GRAIN, LINEAR))
    assert result == type(result)(0, 0.0, True)


def test_moving_gas_keeps_its_step_above_the_floor():
    """A gas never has positive power, so every FIRE step is 'uphill' and halves the step:
    it stops at 0.02 of the engine's step (it reached 0 within 1100 steps before). The
    drifting spheres stop and stay put."""
    x = np.array([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0], [3.0, 7.0, 2.0]]) * R_GRAIN
    engine = engine_for(x, np.full(3, R_GRAIN), 10 * R_GRAIN, LINEAR)
    engine.state.velocity[:] = np.random.default_rng(1).normal(size=(3, 3)) * 1e-3
    dt = engine.time_step
    stepper = Fire(engine)
    stepper.advance(3000)
    assert engine.time_step == pytest.approx(0.02 * dt)
    assert np.isfinite(engine.state.position).all()
    np.testing.assert_array_equal(engine.state.velocity, 0.0)


def test_frictional_law_is_refused():
    x, rad, box = overlapping_packing(50, 0.66, 3)
    engine = engine_for(x, rad, box, laws.hertz_mindlin(friction=0.3, **GLASS))
    with pytest.raises(ValueError, match="frictional"):
        fire(engine)


def test_step_and_damping_restored_and_budget_reported():
    x, rad, box = overlapping_packing(120, 0.66, 3)
    engine = engine_for(x, rad, box, LINEAR, damping=0.5)
    dt, gamma = engine.time_step, engine.damping_rate
    result = fire(engine, tolerance=1e-300, max_steps=300, check_every=100)
    assert (result.steps, result.converged) == (300, False)
    assert math.isfinite(result.unbalanced_force_ratio)
    assert (engine.time_step, engine.damping_rate) == (dt, gamma)


def test_bench_packing_is_in_mechanical_equilibrium(tmp_path, monkeypatch):
    monkeypatch.setenv("JAMMING_CACHE", str(tmp_path))
    x, rad, box = bench.dense_packing(300)
    assert np.all((x >= 0) & (x < box))
    law = laws.linear(1.0 / (4.0 * math.pi), 1.0)
    engine = engine_for(x, rad, box, law, density=1.0)
    network = measure.contact_network(x, rad, box, law)
    assert 2 * network.n_contacts / 300 > 6  # jammed: above isostatic
    assert measure.unbalanced_force_ratio(engine.state.force, network) < bench.EQUILIBRIUM_TOLERANCE
