"""The Mindlin spring and Coulomb cap (paper Eqs. 2-4) on two spheres, kernel level."""

import math

import numpy as np
import pytest

from dem import laws
from dem._kernels.forces import frictional_forces

from .builders import GLASS, R_GRAIN, engine_for


class Pair:
    """Two spheres touching along x at a fixed overlap; particle 0 slides at ``velocity``."""

    def __init__(self, friction, overlap=1e-3 * R_GRAIN, r=(R_GRAIN, 0.8 * R_GRAIN), box=5e-3):
        self.law = laws.hertz_mindlin(friction=friction, **GLASS)
        self.r = np.array(r)
        d = r[0] + r[1] - 2 * overlap
        self.x = np.array([[box / 2, box / 2, box / 2], [box / 2 - d, box / 2, box / 2]])
        self.box, self.overlap = box, overlap
        self.r_eff = 2 * r[0] * r[1] / (r[0] + r[1])
        # one neighbour entry, pair (0, 1), image code 13: no periodic shift
        self.neighbours = (np.array([0, 1, 1]), np.array([1], np.uint32), np.array([13], np.uint8))
        self.spring = np.zeros((1, 3))
        self.force = np.zeros((2, 3))
        self.torque = np.zeros((2, 3))
        self.chunking = (np.array([0, 2]), np.zeros(2, np.int64), np.zeros((0, 2), np.int64))

    def step(self, velocity, dt, spin=None):
        v = np.zeros((2, 3))
        v[0] = velocity
        w = np.zeros((2, 3)) if spin is None else spin
        frictional_forces(
            self.x,
            v,
            w,
            self.r,
            self.box,
            self.neighbours,
            self.spring,
            dt,
            self.law.kernel_parameters,
            self.chunking,
            np.zeros((1, 2, 3)),
            np.zeros((1, 2, 3)),
            self.force,
            self.torque,
        )

    @property
    def normal_force(self):
        return float(self.law.normal_force(self.overlap, self.r_eff))


def test_tangential_force_integrates_eq2():
    """F_t = k_t (R xi)^1/2 s with k_t = 8G/(2-nu) and 2s the relative displacement."""
    p = Pair(friction=math.inf)
    dt, v, n = 1e-9, np.array([0.0, 0.3, -0.1]), 50
    for _ in range(n):
        p.step(v, dt)
    s = 0.5 * v * n * dt  # the paper's s: half the relative tangential displacement
    k_t = 8 * GLASS["shear_modulus"] / (2 - GLASS["poisson_ratio"])
    expected = -k_t * math.sqrt(p.r_eff * p.overlap) * s  # opposes the slip of 0 against 1
    np.testing.assert_allclose(p.force[0, 1:], expected[1:], rtol=1e-12)
    np.testing.assert_allclose(p.force[1], -p.force[0], rtol=0, atol=0)


def test_spring_loaded_then_unloaded_returns_to_zero():
    p = Pair(friction=0.3)
    v = np.array([0.0, 0.2, 0.1])
    for sign in (1.0, -1.0):
        for _ in range(40):
            p.step(sign * v, 1e-9)
    assert np.abs(p.spring).max() <= 1e-12 * p.normal_force
    assert abs(p.force[0, 1]) <= 1e-12 * p.normal_force


def test_coulomb_cap_holds_to_round_off_and_stores_the_capped_spring():
    """|F_t| = mu F_n once sliding (Eq. 4); reversing unloads at once: no stored excess."""
    mu = 0.3
    p = Pair(friction=mu)
    v = np.array([0.0, 1.0, 0.0])
    for _ in range(3000):
        p.step(v, 1e-9)
        ft, fn = np.linalg.norm(p.force[0, 1:]), p.force[0, 0]  # n is exactly x here
        assert ft <= mu * fn * (1 + 1e-14)
    assert ft == pytest.approx(mu * fn, rel=1e-14)
    p.step(-v, 1e-9)
    assert np.linalg.norm(p.force[0, 1:]) < mu * fn * (1 - 1e-6)


def test_infinite_friction_never_caps():
    p = Pair(friction=math.inf)
    v = np.array([0.0, 1.0, 0.0])
    for _ in range(3000):
        p.step(v, 1e-9)
    assert np.linalg.norm(p.force[0, 1:]) > 10 * p.normal_force


def test_spring_turned_into_the_new_tangent_plane_keeps_its_magnitude():
    """pitfalls (LAMMPS PR #4244): project out the normal part, then restore |s|."""
    p = Pair(friction=math.inf)
    for _ in range(20):
        p.step(np.array([0.0, 0.5, 0.0]), 1e-9)
    before = np.linalg.norm(p.spring[0])
    # turn the contact normal by 1e-3 rad about z by moving particle 1, no slip
    c = p.x[0]
    rel = p.x[1] - c
    a = 1e-3
    p.x[1] = c + np.array(
        [
            rel[0] * math.cos(a) - rel[1] * math.sin(a),
            rel[0] * math.sin(a) + rel[1] * math.cos(a),
            rel[2],
        ]
    )
    p.step(np.zeros(3), 1e-9)
    n = (p.x[0] - p.x[1]) / np.linalg.norm(p.x[0] - p.x[1])
    assert np.linalg.norm(p.spring[0]) == pytest.approx(before, rel=1e-14)
    assert abs(p.spring[0] @ n) < 1e-14 * before


def test_rolling_without_slip_loads_no_spring():
    """Contact points move together when v_0 = -(a_0 w_0 + a_1 w_1) x n: no tangential force."""
    p = Pair(friction=math.inf)
    w = np.zeros((2, 3))
    w[0, 2] = 1000.0  # spin of 0 about z
    a0 = p.r[0] - p.overlap
    n = np.array([1.0, 0.0, 0.0])
    v0 = np.cross(a0 * w[0], n)  # cancels the surface velocity of 0 at the contact
    for _ in range(50):
        p.step(v0, 1e-9, spin=w)
    assert np.abs(p.spring).max() < 1e-12 * p.normal_force


def test_frictionless_scene_carries_no_rotation_or_springs():
    """mu = 0 takes the frictionless path: no spins, torques or tangential history."""
    law = laws.hertz_mindlin(friction=0.0, **GLASS)
    assert not law.frictional
    p = Pair(friction=0.3)
    e = engine_for(p.x, p.r, p.box, law)
    assert e.state.angular_velocity is None and e.torque_buffer is None
    assert e.springs()[0].shape == (0, 2)


def test_pair_across_a_periodic_face_slides_like_the_same_pair_inside():
    """Relative velocities across a face need no box-rate correction (pitfalls, LAMMPS PR
    #5191): a sliding pair straddling the face of a shrinking box evolves exactly as the
    same pair in the middle, friction on."""
    law = laws.hertz_mindlin(friction=0.3, **GLASS)
    r = np.array([R_GRAIN, R_GRAIN])
    box = 20 * R_GRAIN
    results = []
    for centre in (box / 2, 0.0):
        x = (
            np.array(
                [
                    [centre + 0.999 * R_GRAIN, box / 2, box / 2],
                    [centre - 0.999 * R_GRAIN, box / 2, box / 2],
                ]
            )
            % box
        )
        v = np.array([[-0.01, 0.05, 0.0], [0.01, -0.05, 0.0]])
        e = engine_for(x, r, box, law, velocity=v)
        e.advance(12, -1e-5 * box)  # well within one contact duration
        d = e.state.position[0] - e.state.position[1]
        d -= e.state.box_length * np.rint(d / e.state.box_length)
        results.append((d, e.springs()[1], e.state.angular_velocity.copy()))
    (d0, s0, w0), (d1, s1, w1) = results
    assert len(s0) == 1 and np.abs(s0).max() > 0
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-12 * R_GRAIN)
    np.testing.assert_allclose(s1, s0, rtol=1e-9, atol=1e-9 * np.abs(s0).max())
    np.testing.assert_allclose(w1, w0, rtol=1e-9, atol=1e-9 * np.abs(w0).max())
