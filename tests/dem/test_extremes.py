"""The engine at its extremes (issue 11): stability limits, tiny and large overlaps, huge
boxes, the blow-up check of frictional relaxations, limits of the laws and of the fits.

Each test states the number it measured. References are closed forms (Eqs. 1, 8 and
4 pi sigma xi; the Verlet bound omega dt < 2 of the dynamical matrix; the pressure of a
compressed crystal), exact arithmetic on the stored coordinates (``decimal``), conservation
laws and dimensional analysis.
"""

import math
from decimal import Decimal, localcontext
from functools import lru_cache

import numpy as np
import pytest

from dem import laws, measure

from .builders import GLASS, R_GRAIN, RHO_GRAIN, engine_for, overlapping_packing, paper_emulsion_law

EPS = np.finfo(float).eps

# --- tiny overlaps, far from the origin, boxes of 10^3 diameters ------------------------------


def _law(name):
    if name == "hertz":
        return laws.hertz_mindlin(friction=0.0, **GLASS)
    if name == "linear":
        return laws.linear(9.8e-3, R_GRAIN)
    return paper_emulsion_law()


def _closed_form_force(name, overlap, r_eff):
    """F_n (N) at half-overlap ``overlap`` (m) and reduced radius ``r_eff`` (m), written out
    from the paper rather than taken from :mod:`dem.laws`."""
    if name == "hertz":  # Eq. 1: (2/3) k_n R^1/2 xi^3/2, k_n = 4G/(1-nu)
        k_n = 4 * GLASS["shear_modulus"] / (1 - GLASS["poisson_ratio"])
        return 2 / 3 * k_n * math.sqrt(r_eff) * overlap**1.5
    if name == "linear":
        return 4 * math.pi * 9.8e-3 * overlap
    # Eq. 8 from the law file: f = c sigma l (R/l)^(n-1) (xi/l)^n, l = 1 um, n = 1/0.78
    n, um = 1 / 0.78, 1e-6
    c = (math.pi / 2.67) ** n
    return c * 9.8e-3 * um * (r_eff / um) ** (n - 1) * (overlap / um) ** n


def _exact_overlap(x_i, x_j, shift, r_i, r_j):
    """xi = (R_i + R_j - |x_i - x_j + shift|) / 2 of the stored doubles, in 50-digit
    arithmetic: the overlap the engine should see, whatever the rounding of the placement."""
    with localcontext() as ctx:
        ctx.prec = 50
        d2 = sum((Decimal(x_i[a]) - Decimal(x_j[a]) + Decimal(shift[a])) ** 2 for a in range(3))
        return float((Decimal(r_i) + Decimal(r_j) - d2.sqrt()) / 2)


BIG_BOX = 1e3 * 2 * R_GRAIN  # 10^3 diameters


@pytest.mark.parametrize("name", ["hertz", "emulsion", "linear"])
@pytest.mark.parametrize("where", ["near the origin", "near 1e3 diameters", "across the face"])
def test_pair_force_at_overlap_1e_minus_9_radius_in_a_box_of_1e3_diameters(name, where):
    """Two spheres (R and 0.7 R) at xi = 1e-9 R, oblique, in a periodic box of 10^3
    diameters: near the origin, near the far corner (coordinates ~2e3 R, whose spacing of
    doubles is 4e-13 R, 4e-4 of the overlap) and straddling the corner of the box, so that
    the pair touches through the periodic image on all three axes.

    Reference: the closed form at the overlap of the stored coordinates in exact
    arithmetic. Bound: 4 n eps (R_i + R_j) / xi = 2.2e-6 for Hertz, the round-off of
    |x_i - x_j| ~ 2R. Measured: 3e-8 to 9e-8 inside the box (near 0 and near 1e3 D alike),
    at most 3.4e-7 across the face. Before the box shift was taken off the coordinate near
    L (``forces._branch``), (x_i - x_j) + L lost eps L across the face: 6.0e-5 (Hertz), and
    4.0e-5 of the overlap in :mod:`dem.measure`, whose pressure now obeys the same bound.
    """
    law = _law(name)
    r = np.array([R_GRAIN, 0.7 * R_GRAIN])
    r_eff = 2 * r[0] * r[1] / (r[0] + r[1])
    overlap = 1e-9 * R_GRAIN
    centre = {
        "near the origin": np.full(3, 3 * R_GRAIN),
        "near 1e3 diameters": np.full(3, BIG_BOX - 3 * R_GRAIN),
        "across the face": np.zeros(3),
    }[where]
    normal = np.array([1.0, 2.0, -0.5]) / math.sqrt(5.25)
    d = r.sum() - 2 * overlap
    x = np.array([centre + 0.5 * d * normal, centre - 0.5 * d * normal]) % BIG_BOX
    shift = -BIG_BOX * np.rint((x[0] - x[1]) / BIG_BOX)
    assert (where == "across the face") == bool(np.all(shift != 0))
    exact = _exact_overlap(x[0], x[1], shift, r[0], r[1])
    assert exact == pytest.approx(overlap, rel=1e-3)
    expected = _closed_form_force(name, exact, r_eff)
    bound = 4 * law.exponent * EPS * r.sum() / exact

    e = engine_for(x, r, BIG_BOX, law, density=1000.0)
    force = e.state.force[0]
    assert np.linalg.norm(force) / expected - 1 == pytest.approx(0, abs=bound)
    np.testing.assert_array_equal(e.state.force[1], -force)
    # the force is along the branch vector of the stored coordinates
    branch = x[0] - x[1] + shift
    np.testing.assert_allclose(force / np.linalg.norm(force), branch / np.linalg.norm(branch))

    net = measure.contact_network(x, r, BIG_BOX, law)
    assert net.n_contacts == 1
    virial = (r.sum() - 2 * exact) * expected  # r . F of the one contact
    pressure = measure.pressure(net, BIG_BOX)
    assert pressure / (virial / (3 * BIG_BOX**3)) - 1 == pytest.approx(0, abs=bound)


@pytest.mark.parametrize("name", ["hertz", "emulsion", "linear"])
def test_a_pair_touching_with_an_overlap_rounded_to_zero_has_zero_force(name):
    """|x_i - x_j|^2 < (R_i + R_j)^2 (the kernel's contact test) while sqrt of it rounds to
    R_i + R_j: the overlap is exactly 0. The emulsion law's power of 0 was NaN, so the force
    was; an unjamming emulsion packing of a study blew up so (non-finite velocities)."""
    r = np.full(2, 1e-6)
    # two droplets of that study's packing at the step its forces went NaN
    x = np.array(
        [
            [2.7590044650453063e-06, 7.137880397586037e-06, 8.216593149361942e-06],
            [3.092422438615128e-06, 9.038917766182872e-06, 7.692294209730156e-06],
        ]
    )
    d = x[0] - x[1]
    assert d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < (2 * r[0]) ** 2
    assert math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) == 2 * r[0]
    law = _law(name)
    e = engine_for(x, r, 1.491609697543755e-05, law, density=1000.0)
    np.testing.assert_array_equal(e.state.force, 0.0)
    e.advance(10)
    assert np.isfinite(e.state.position).all() and np.isfinite(e.state.velocity).all()


PHI_FCC = math.pi / (3 * math.sqrt(2))  # touching face-centred cubic spheres


def compressed_fcc(cells, strain, offset=0.0):
    """A periodic fcc crystal of ``4 cells^3`` spheres of radius R_GRAIN, compressed
    affinely so that every one of its 12 contacts per sphere has xi = strain R; shifted
    by ``offset`` (m). Returns positions (m), radii (m), box side (m)."""
    lattice = 2 * math.sqrt(2) * R_GRAIN * (1 - strain)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    cell = np.array(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij")).reshape(3, -1).T
    x = ((cell[:, None, :] + basis[None]) * lattice).reshape(-1, 3) + 0.25 * lattice
    return x + offset, np.full(len(x), R_GRAIN), cells * lattice


@pytest.mark.parametrize("name", ["hertz", "emulsion", "linear"])
@pytest.mark.parametrize("offset_diameters", [0.0, 1e3])
def test_pressure_follows_the_law_power_down_to_phi_minus_phi_c_of_1e_minus_9(
    name, offset_diameters
):
    """A compressed fcc crystal (108 spheres) jams at phi_c = pi / (3 sqrt 2) with all
    12 contacts per sphere at xi = R epsilon, so P = 2 N d F(xi) / V with d = 2R(1 - eps)
    exactly. phi - phi_c from 1e-9 (xi = 4.5e-10 R) to 1e-4, the crystal at the origin or
    shifted by 10^3 diameters (then wrapped into the box by the measurement).

    Measured: P within 4.4e-7 of the closed form at every point (worst at phi - phi_c =
    1e-9, tolerance 1e-6); the threshold fit (phi_c free, as ``dem analyze`` fits)
    recovers phi_c to 2e-14 and the law's exponent n to 4.4e-6 (Hertz; the curvature of
    P in phi - phi_c over the range, tolerance 2e-5), the interval holding n. The shift
    rounds every coordinate to 4e-13 R, 1e-3 of the smallest overlap, yet P moves by less
    than 1e-6: in a balanced crystal the virial is stationary to first order in the
    displacements, so it is the pair test above that probes the forces.
    """
    from dem.analysis import fits

    law = _law(name)
    excess = np.logspace(-9, -4, 6)
    pressure, expected = [], []
    for dphi in excess:
        strain = 1 - (PHI_FCC / (PHI_FCC + dphi)) ** (1 / 3)
        x, r, box = compressed_fcc(3, strain, offset_diameters * 2 * R_GRAIN)
        net = measure.contact_network(x, r, box, law)
        assert net.n_contacts == 6 * len(r)
        pressure.append(measure.pressure(net, box))
        force = _closed_form_force(name, strain * R_GRAIN, R_GRAIN)
        expected.append(2 * len(r) * 2 * R_GRAIN * (1 - strain) * force / box**3)
    np.testing.assert_allclose(pressure, expected, rtol=1e-6)
    phi = PHI_FCC + excess
    fit = fits.threshold_power_law_fit(phi, pressure, lowest_threshold=phi.min() - 0.1)
    assert fit.threshold == pytest.approx(PHI_FCC, abs=1e-12)
    assert fit.exponent == pytest.approx(law.exponent, abs=2e-5)
    assert fit.exponent_interval[0] <= law.exponent <= fit.exponent_interval[1]


# --- time step at the stability limit --------------------------------------------------------


def _cross_matrices(normal):
    """(M, 3, 3) matrices [n]x with [n]x theta = n x theta."""
    zero = np.zeros(len(normal))
    nx, ny, nz = normal.T
    return np.stack(
        [
            np.stack([zero, -nz, ny], -1),
            np.stack([nz, zero, -nx], -1),
            np.stack([-ny, nx, zero], -1),
        ],
        1,
    )


def dynamical_matrix_top_mode(position, radius, box, law, density, rotations):
    """Largest omega^2 (1/s^2) of the packing's linearised dynamics and its mode.

    The stiffness matrix is assembled pair by pair, independently of the engine: per
    contact k_n n n + (-F_n / d)(1 - n n) between the centres (k_n = dF_n/d(delta)), and,
    with ``rotations``, the Mindlin spring k_t (1 - n n) on the slip
    u = x_i - x_j + a_i n x theta_i + a_j n x theta_j, a = R - xi (springs start at zero,
    mu = inf: no cap). Masses m = 4/3 pi R^3 rho and moments of inertia 2/5 m R^2.

    Returns ``(omega2, velocity (N, 3), angular_velocity (N, 3) or None)``: the mode as
    physical velocities, scaled so that the largest translational component is 1 m/s.
    """
    net = measure.contact_network(position, radius, box, law)
    n, dof = len(radius), 6 if rotations else 3
    stiffness = np.zeros((dof * n, dof * n))
    normal = net.normal
    distance = np.linalg.norm(net.branch, axis=1)
    nn = normal[:, :, None] * normal[:, None, :]
    k_n = law.normal_stiffness(net.overlap, net.r_eff)
    pair = k_n[:, None, None] * nn - (net.normal_force / distance)[:, None, None] * (np.eye(3) - nn)
    cross = _cross_matrices(normal)
    k_t = law.tangential_stiffness(net.overlap, net.r_eff) if rotations else None
    for c, (i, j) in enumerate(zip(net.i, net.j)):
        ti, tj = slice(dof * i, dof * i + 3), slice(dof * j, dof * j + 3)
        stiffness[ti, ti] += pair[c]
        stiffness[tj, tj] += pair[c]
        stiffness[ti, tj] -= pair[c]
        stiffness[tj, ti] -= pair[c]
        if rotations:
            # slip of the contact point from (x_i, theta_i, x_j, theta_j)
            slip = np.hstack(
                [
                    np.eye(3),
                    (radius[i] - net.overlap[c]) * cross[c],
                    -np.eye(3),
                    (radius[j] - net.overlap[c]) * cross[c],
                ]
            )
            rows = np.r_[dof * i : dof * i + 6, dof * j : dof * j + 6]
            stiffness[np.ix_(rows, rows)] += k_t[c] * slip.T @ (np.eye(3) - nn[c]) @ slip
    mass = density * 4 / 3 * math.pi * radius**3
    inertia = 2 / 5 * mass * radius**2
    per_dof = np.column_stack([mass] * 3 + ([inertia] * 3 if rotations else [])).ravel()
    scale = 1 / np.sqrt(per_dof)
    omega2, modes = np.linalg.eigh(stiffness * scale[:, None] * scale[None, :])
    mode = (modes[:, -1] * scale).reshape(n, dof)
    mode /= np.abs(mode[:, :3]).max()
    return omega2[-1], mode[:, :3].copy(), (mode[:, 3:].copy() if rotations else None)


@lru_cache(maxsize=None)
def relaxed_packing(n=64, seed=3):
    """A frictionless Hertz packing at phi = 0.66 (Z = 6.8, max xi / R = 0.025) minimised
    by FIRE to an unbalanced force ratio below 1e-10: positions (m), radii (m), box (m)."""
    from dem.minimise import fire

    x, r, box = overlapping_packing(n, 0.66, seed)
    e = engine_for(x, r, box, laws.hertz_mindlin(friction=0.0, **GLASS))
    assert fire(e, tolerance=1e-10, max_steps=100_000).converged
    return e.state.position.copy(), e.state.radius.copy(), e.state.box_length


def _total_kinetic_energy(state):
    return measure.kinetic_energy(state.mass, state.velocity, state.inertia, state.angular_velocity)


def _mode_kinetic_energy_growth(engine, velocity, spin, steps=400):
    """Largest kinetic energy over ``steps`` undamped steps after setting the velocities
    (m/s, rad/s) of one mode, over its initial value."""
    engine.state.velocity[:] = velocity
    if spin is not None:
        engine.state.angular_velocity[:] = spin
    start, largest = _total_kinetic_energy(engine.state), 0.0
    for _ in range(steps // 10):
        engine.advance(10)
        largest = max(largest, _total_kinetic_energy(engine.state) / start)
    return largest


@pytest.mark.parametrize("frictional", [False, True], ids=["frictionless", "mu=inf rotations"])
def test_stability_limit_of_a_dense_packing_is_that_of_its_fastest_mode(frictional):
    """64 spheres (Hertz, phi = 0.66, Z = 6.8) minimised, then given a velocity of 1e-9
    R omega along the fastest mode of the dynamical matrix (with rotations and Mindlin
    springs for mu = inf, whose top mode is 97 % rotational). Velocity Verlet conserves
    v^2 + omega^2 (1 - omega^2 dt^2 / 4) x^2 in a mode, so the mode's kinetic energy never
    exceeds its start for dt < 2 / omega and grows without bound beyond.

    Measured: 2 / omega = 1.57 contact times frictionless and 1.47 with rotations (t_c at
    the scene default max_overlap = 0.1), more than twice the 0.408 a scene may ask for
    (asserted). At 0.99 of it
    the kinetic energy stays at or below 0.9989 of its start over 400 steps; at 1.01 it
    grows 3.7e22 (frictionless) and 4.2e37 (rotations) times.
    """
    law = laws.hertz_mindlin(friction=math.inf if frictional else 0.0, **GLASS)
    x, r, box = relaxed_packing()
    omega2, velocity, spin = dynamical_matrix_top_mode(x, r, box, law, RHO_GRAIN, frictional)
    limit = 2 / math.sqrt(omega2)
    amplitude = 1e-9 * R_GRAIN * math.sqrt(omega2)
    growth = {}
    for fraction in (0.99, 1.01):
        e = engine_for(x, r, box, law)
        contact_time = law.contact_time(e.state.mass, e.state.radius, 0.1)
        e.time_step = fraction * limit
        growth[fraction] = _mode_kinetic_energy_growth(
            e, amplitude * velocity, None if spin is None else amplitude * spin
        )
    assert growth[0.99] <= 1 + 1e-6 and growth[1.01] > 1e10, growth
    assert limit / contact_time > 2 * laws.STABILITY_LIMIT_FRACTION


def test_rotational_stability_limit_of_a_frictional_chain_is_sqrt_of_inertia_over_k_t_a2():
    """Eight Hertz-Mindlin spheres (mu = inf) in a periodic chain at xi = 0.005 R, all
    spinning alike: each contact slips by 2 a theta (a = R - xi), so the mode is exactly
    harmonic with omega^2 = 4 k_t a^2 / I, k_t = 4G/(2-nu) sqrt(R xi) per unit relative
    slip and I = 2/5 m R^2 (and no translation moves). Verlet's limit is then
    dt = 2 / omega = sqrt(I / (k_t a^2)) = sqrt(1.4) (R/a) t_c, t_c = sqrt(m / (3.5 k_t))
    the contact time the engine takes for frictional scenes.

    Measured: the spin energy stays at or below 0.99968 of its start at 0.995 of the
    closed-form limit over 400 steps, and grows 2.8e48 times at 1.005.
    """
    law = laws.hertz_mindlin(friction=math.inf, **GLASS)
    n, r = 8, R_GRAIN
    overlap = 0.005 * r
    spacing = 2 * r - 2 * overlap
    box = n * spacing
    x = np.full((n, 3), box / 2)
    x[:, 0] = (np.arange(n) + 0.5) * spacing
    mass = RHO_GRAIN * 4 / 3 * math.pi * r**3
    k_t = 4 * GLASS["shear_modulus"] / (2 - GLASS["poisson_ratio"]) * math.sqrt(r * overlap)
    limit = math.sqrt(2 / 5 * mass * r**2 / (k_t * (r - overlap) ** 2))
    spin = np.zeros((n, 3))
    spin[:, 2] = 1e-9 * 2 / limit  # rad/s: a rim speed of 1e-9 R omega
    growth = {}
    for fraction in (0.995, 1.005):
        e = engine_for(x, np.full(n, r), box, law)
        assert limit / law.contact_time(e.state.mass, e.state.radius, overlap / r) == (
            pytest.approx(math.sqrt(1.4) * r / (r - overlap), rel=1e-12)
        )
        e.time_step = fraction * limit
        growth[fraction] = _mode_kinetic_energy_growth(e, np.zeros((n, 3)), spin)
    assert growth[0.995] <= 1 + 1e-9 and growth[1.005] > 1e10, growth


def relaxation_run(state, time_step=None, **scene):
    """A :class:`~dem.protocol.Run` of the bead scene of ``scene_text(**scene)`` that starts
    its constant-volume relaxation from ``state``, optionally at another ``time_step`` (s)
    than the scene's: the validator refuses fractions beyond 0.408 contact times, so a
    step beyond the true limit can only be imposed here."""
    import dataclasses

    from dem import parse_scene
    from dem.protocol import Run

    from .builders import scene_text

    state.stage, state.stage_step = "relax", 0
    run = Run(parse_scene(scene_text("hertz_mindlin", count=state.n_particles, **scene)), state)
    if time_step is not None:
        run.timing = dataclasses.replace(run.timing, time_step_s=time_step)
        run.engine.time_step = time_step
    return run


@pytest.mark.parametrize("frictional", [False, True], ids=["frictionless", "mu=inf rotations"])
def test_a_run_beyond_the_stability_limit_is_stopped_with_a_diagnosis(frictional):
    """The packing and mode of the test above, relaxed by the protocol (no damping, a
    sample and check every 20 steps): at 0.99 of the limit the run ends at its budget of
    400 steps; at 1.01 the check stops it and keeps the state of the sample before.
    Measured diagnoses: the mechanical energy grew by 15 % at step 80 (frictionless), the
    overlap reached xi / R = 0.86 against max_overlap = 0.1 at step 60 (rotations).
    """
    from dem.engine import at_rest
    from dem.protocol import BlowUp

    law = laws.hertz_mindlin(friction=math.inf if frictional else 0.0, **GLASS)
    x, r, box = relaxed_packing()
    omega2, velocity, spin = dynamical_matrix_top_mode(x, r, box, law, RHO_GRAIN, frictional)
    limit = 2 / math.sqrt(omega2)
    amplitude = 1e-9 * R_GRAIN * math.sqrt(omega2)

    def run_at(fraction):
        state = at_rest(x, r, RHO_GRAIN, box, frictional)
        state.velocity[:] = amplitude * velocity
        if frictional:
            state.angular_velocity[:] = amplitude * spin
        return relaxation_run(
            state,
            fraction * limit,
            friction=math.inf if frictional else 0.0,
            max_overlap=0.1,
            damping=0.0,
            sample=20,
            max_steps=400,
            window=10**6,
        )

    assert run_at(0.99).execute(progress=False) == "budget_exhausted"
    run = run_at(1.01)
    with pytest.raises(BlowUp, match="unstable|exceeds \\[integrator\\] max_overlap") as err:
        run.execute(progress=False)
    assert run.status == "blow-up" and "kept the last good state" in run.diagnosis
    assert err.value.last_good[0].step < 400


# --- the blow-up check of frictional relaxations ---------------------------------------------


def loaded_springs(friction, load, seed=1):
    """The minimised packing at rest, each contact holding a tangential spring of
    ``load * min(mu, 1) * F_n`` in a random tangent direction: the state a frictional
    packing is left in after its contacts were sheared. Returns a :class:`State`."""
    from dem.engine import at_rest

    x, r, box = relaxed_packing()
    net = measure.contact_network(x, r, box, laws.hertz_mindlin(friction=friction, **GLASS))
    direction = np.random.default_rng(seed).normal(size=(net.n_contacts, 3))
    direction -= np.sum(direction * net.normal, axis=1)[:, None] * net.normal
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    state = at_rest(x, r, RHO_GRAIN, box, True)
    state.spring_pairs = np.stack([net.i, net.j], axis=1)
    state.spring = load * min(friction, 1.0) * net.normal_force[:, None] * direction
    return state


def _spring_energy_over_normal_energy(load, friction):
    """|F_t|^2 / (2 k_t) over the Hertz energy (4/5) F_n xi, the same for every contact at
    |F_t| = f F_n: f^2 K / (1.6 k_t'), K = (2/3) 4G/(1-nu), k_t' = 4G/(2-nu)."""
    g, nu = GLASS["shear_modulus"], GLASS["poisson_ratio"]
    f = load * min(friction, 1.0)
    return f * f * (2 / 3 * 4 * g / (1 - nu)) / (1.6 * 4 * g / (2 - nu))


@pytest.mark.parametrize("friction, load", [(0.5, 0.9), (math.inf, 0.5)])
def test_a_stable_frictional_relaxation_releasing_its_springs_is_no_blow_up(friction, load):
    """The packing at rest with loaded springs, relaxed at 0.1 contact times with damping
    0.1 / t_c, checked every 20 steps for 3000 steps. The springs hold 0.19 (mu = 0.5,
    |F_t| = 0.45 F_n) and 0.23 (mu = inf, |F_t| = 0.5 F_n) of the normal elastic energy
    (closed form, matched by the run's first sample to 1e-12) and release it into spins
    and motion.

    Measured: the mechanical energy with the springs' share never grows from one sample
    to the next (largest ratio 0.99999 in both); kinetic plus normal energy alone, the
    check's sum before, grows by 10.6 % and 12.5 % between two samples: a blow-up to it
    (it stopped the mu = 0.5 run at step 20).
    """
    run = relaxation_run(
        loaded_springs(friction, load),
        friction=friction,
        max_overlap=0.1,
        damping=0.1,
        sample=20,
        max_steps=3000,
        window=10**6,
    )
    assert run.execute(progress=False) == "budget_exhausted"
    ts = {k: np.asarray(v) for k, v in run.timeseries.items()}
    assert ts["tangential_spring_energy_J"][0] / ts["elastic_energy_J"][0] == pytest.approx(
        _spring_energy_over_normal_energy(load, friction), rel=1e-12
    )
    without_springs = ts["kinetic_energy_J"] + ts["elastic_energy_J"]
    total = without_springs + ts["tangential_spring_energy_J"]
    assert np.max(total[1:] / total[:-1]) <= 1.0
    assert np.max(without_springs[1:] / without_springs[:-1]) > 1.1  # the old sum misfires
    assert total[-1] < 0.9 * total[0]  # the damping did dissipate


def test_an_unstable_frictional_relaxation_trips_the_energy_check():
    """The same loaded packing (mu = 0.5) at 1.5 times the rotational limit of its
    dynamical matrix: measured, the mechanical energy, springs included, grew from
    1.95e-4 J to 2.16e-4 J in the first 20 steps, and the run is stopped there.

    Left alone, measured: at 1.01 to 1.1 times the limit the unstable mode saturates at
    the Coulomb cap (mu = 0.5), its energy stops growing and no check fires; the run ends
    budget_exhausted, never steady. A scene cannot get there: the validator keeps dt at
    most 0.408 t_c, 3.6 times inside the limit of 1.47 t_c.
    """
    from dem.protocol import BlowUp

    x, r, box = relaxed_packing()
    law = laws.hertz_mindlin(friction=math.inf, **GLASS)
    omega2, _, _ = dynamical_matrix_top_mode(x, r, box, law, RHO_GRAIN, rotations=True)
    run = relaxation_run(
        loaded_springs(0.5, 0.9),
        1.5 * 2 / math.sqrt(omega2),
        friction=0.5,
        max_overlap=0.1,
        damping=0.1,
        sample=20,
        max_steps=3000,
        window=10**6,
    )
    with pytest.raises(BlowUp, match="mechanical energy grew .* the integration is unstable"):
        run.execute(progress=False)
    assert run.state.step == 0  # the last good state: the start


def test_energy_that_moves_from_the_springs_into_motion_is_no_blow_up():
    """The check's arithmetic on two rows: 0.3 J leaving the tangential springs for the
    kinetic energy conserves the mechanical energy; 0.3 J appearing from nowhere is a
    blow-up. Kinetic plus normal energy alone (2.3 J against at most 1.1 x 2 J) called
    both a blow-up. Rows without the spring column count it as 0."""
    from dem import parse_scene
    from dem.protocol import Run

    from .builders import scene_text

    run = Run.start(parse_scene(scene_text("hertz_mindlin", count=40, target_phi=0.6)))
    run.state.stage = "relax"
    before = {
        "stage": 1,
        "kinetic_energy_J": 1.0,
        "elastic_energy_J": 1.0,
        "tangential_spring_energy_J": 0.5,
        "max_overlap_fraction": 0.01,
    }
    released = dict(before, kinetic_energy_J=1.3, tangential_spring_energy_J=0.2)
    assert run._check(released, before) is None
    created = dict(before, kinetic_energy_J=1.3)  # 2.8 J against at most 1.1 x 2.5 J
    assert run._check(created, before).startswith("mechanical energy grew")
    old = {k: v for k, v in before.items() if k != "tangential_spring_energy_J"}
    assert run._check(dict(old, kinetic_energy_J=1.05), old) is None


def test_a_run_file_written_before_the_spring_energy_was_recorded_resumes(tmp_path):
    """A file without the column (written by an earlier version) resumes with nan in it,
    which the energy check skips once, and the run then records the springs' energy."""
    import h5py

    from dem import io, parse_scene
    from dem.protocol import Run

    from .builders import scene_text

    text = scene_text("hertz_mindlin", count=40, target_phi=0.6, max_steps=200, sample=100)
    run = Run.start(parse_scene(text))
    run.execute(writer=lambda r: io.write_run(tmp_path / "old.h5", r), progress=False)
    with h5py.File(tmp_path / "old.h5", "a") as f:
        del f["timeseries/tangential_spring_energy_J"]
        f.attrs["status"] = "running"
        f["state"].attrs["stage_step"] = 0  # relax once more
    resumed = io.resume(tmp_path / "old.h5")
    assert np.all(np.isnan(resumed.timeseries["tangential_spring_energy_J"]))
    assert resumed.execute(progress=False) == "budget_exhausted"
    assert math.isfinite(resumed.timeseries["tangential_spring_energy_J"][-1])


# --- large overlaps --------------------------------------------------------------------------


def _mechanical_energy(engine):
    """Kinetic plus normal and tangential spring energy (J) of an engine's state."""
    s = engine.state
    pairs, spring = engine.springs()
    net = measure.contact_network(s.position, s.radius, s.box_length, engine.law, pairs, spring)
    elastic = measure.elastic_energy(net, engine.law)
    return _total_kinetic_energy(s) + elastic + measure.tangential_spring_energy(net, engine.law)


@pytest.mark.parametrize("name", ["hertz", "hertz mu=0.3", "emulsion", "linear"])
def test_overlaps_up_to_0_4_radius_are_integrated_stably(name):
    """64 spheres squeezed to phi = 1.4: overlaps xi / R up to 0.35-0.43 (mean 0.16-0.18),
    settled under the law, agitated with 1 % of the elastic energy and run undamped for
    4000 steps at 0.1 contact times taken at max_overlap = 0.5 (the largest a scene
    accepts). Measured: the energy error stays between 1.3e-5 and 2.9e-5 for the
    frictionless laws (tolerance 1e-4); with mu = 0.3 the energy only falls, 0.19 % to
    0.92 % below its start as contacts slide (tolerance: never above it).
    """
    law = laws.hertz_mindlin(friction=0.3, **GLASS) if name == "hertz mu=0.3" else _law(name)
    x, r, box = overlapping_packing(64, 1.4, 3)
    e = engine_for(x, r, box, law, damping=0.5, max_overlap=0.5, density=1000.0)
    e.advance(2000)
    e.damping_rate = 0.0
    s = e.state
    net = measure.contact_network(s.position, s.radius, s.box_length, law)
    largest = np.max(net.overlap / np.minimum(s.radius[net.i], s.radius[net.j]))
    assert 0.3 < largest < 0.5
    v = np.random.default_rng(0).normal(size=(len(r), 3))
    v -= v.mean(axis=0)
    v *= math.sqrt(0.01 * _mechanical_energy(e) / (0.5 * np.sum(s.mass[:, None] * v**2)))
    s.velocity[:] = v
    start = _mechanical_energy(e)
    error = []
    for _ in range(40):
        e.advance(100)
        error.append(_mechanical_energy(e) / start - 1)
    if law.frictional:
        assert max(error) < 0, error
    else:
        assert max(map(abs, error)) < 1e-4, error


def test_a_state_beyond_max_overlap_is_refused_before_its_first_step():
    """What max_overlap does: the contact time (hence dt) is taken at that overlap, and a
    sample beyond it stops the run. A packing with overlaps up to 0.26 R handed to a
    relaxation with max_overlap = 0.1 is refused at step 0 with the measured overlap and
    the remedy in the message (it used to be integrated for one sample interval and then
    kept as "the last good state" of its own blow-up); with max_overlap = 0.3 it relaxes.
    The validator refuses max_overlap beyond 0.5."""
    from dem import SceneError, parse_scene
    from dem.engine import at_rest
    from dem.protocol import BlowUp

    from .builders import scene_text

    x, r, box = overlapping_packing(64, 1.0, 3)

    def relaxation(max_overlap):
        state = at_rest(x, r, RHO_GRAIN, box, False)
        return relaxation_run(
            state, max_overlap=max_overlap, friction=0.0, sample=20, max_steps=200, window=10**6
        )

    refused = relaxation(0.1)
    with pytest.raises(BlowUp, match=r"xi/R = 0.258 at step 0 exceeds \[integrator\] max_overlap"):
        refused.execute(progress=False)
    assert (
        "raise it, up to 0.5" in refused.diagnosis and "before the first step" in refused.diagnosis
    )
    assert refused.state.step == 0
    assert relaxation(0.3).execute(progress=False) == "budget_exhausted"
    with pytest.raises(SceneError, match=r"max_overlap = 0.6: must be a number in \(0, 0.5\]"):
        parse_scene(scene_text("hertz_mindlin", max_overlap=0.6))


# --- limits of the laws and dimensional analysis ---------------------------------------------


def _compress_and_relax(law, *, time_step=None, damping_rate=None):
    """100 spheres at phi = 0.64 compressed by 0.2 % of the box in 1000 steps and relaxed
    1000 more, damping 0.1 / t_c; optionally at a given time step (s) and damping rate
    (1/s). Returns the engine."""
    x, r, box = overlapping_packing(100, 0.64, 8)
    e = engine_for(x, r, box, law, damping=0.1, max_overlap=0.1)
    if time_step is not None:
        e.time_step, e.damping_rate = time_step, damping_rate
    e.advance(1000, -2e-3 * box / 1000)
    e.advance(1000)
    return e


def _largest_displacement_between(a, b):
    """Largest |x_a - x_b| under the minimum image (m) of two engines' final positions."""
    d = a.state.position - b.state.position
    return np.abs(d - a.state.box_length * np.rint(d / a.state.box_length)).max()


def test_vanishing_friction_converges_linearly_to_the_frictionless_path():
    """The frictional path (springs, spins, torques) with mu -> 0 against the frictionless
    one at the same time step and damping, over a compression and relaxation of 2000
    steps. Measured: mu = 1e-300 differs by 3.7e-14 R (round-off: the frictional
    neighbour rows are sorted, so forces are summed in another order); mu = 1e-9 and 1e-6
    by 1.10e-8 R and 1.10e-5 R, linear in mu (1.1e1 R per unit mu) as a first-order
    perturbation must be.

    Noticed: a scene's time step jumps by sqrt(k_n / (3.5 k_t)) = 0.567 between mu = 0 and
    any mu > 0 (the contact time includes the rotational mode), so the same per-step
    compression rate is 1.8 times faster in contact times for mu = 0: compare scenes across
    mu = 0 knowing that.
    """
    frictionless = laws.hertz_mindlin(friction=0.0, **GLASS)
    reference = _compress_and_relax(frictionless)
    same_step = dict(time_step=reference.time_step, damping_rate=reference.damping_rate)
    gap = {
        mu: _largest_displacement_between(
            _compress_and_relax(laws.hertz_mindlin(friction=mu, **GLASS), **same_step), reference
        )
        / R_GRAIN
        for mu in (1e-300, 1e-9, 1e-6)
    }
    assert gap[1e-300] < 1e-12, gap
    assert gap[1e-9] / 1e-9 == pytest.approx(gap[1e-6] / 1e-6, rel=1e-2), gap
    mass = reference.state.mass
    frictional = laws.hertz_mindlin(friction=1e-6, **GLASS)
    ratio = frictional.contact_time(mass, reference.state.radius, 0.1) / (
        frictionless.contact_time(mass, reference.state.radius, 0.1)
    )
    g, nu = GLASS["shear_modulus"], GLASS["poisson_ratio"]
    k_t_over_k_n = (4 * g / (2 - nu)) / (0.75 * 2 / 3 * 4 * g / (1 - nu))
    assert ratio == pytest.approx(1 / math.sqrt(3.5 * k_t_over_k_n), rel=1e-12)


def test_large_friction_converges_to_infinite_friction():
    """The same compression with mu from 0.3 to 1e9 against mu = inf. Measured (stress,
    largest component, relative): 9.5e-3 at mu = 0.3, 7.8e-4 at 10, 1.2e-5 at 1e3, 6.5e-6
    at 1e6, and bit for bit from 1e9 (so the mu = inf path, which skips the cap's pass,
    computes what a cap that never binds does). The convergence is not uniform because Mindlin's
    |F_t| / F_n grows like slip / xi at first touch: measured up to 3.1e6, on a contact of
    xi = 6.8e-8 R, so mu = 1e6 still caps a few new contacts."""

    def stress(e):
        s = e.state
        pairs, spring = e.springs()
        net = measure.contact_network(s.position, s.radius, s.box_length, e.law, pairs, spring)
        return measure.stress_tensor(net, s.box_length)

    infinite = stress(_compress_and_relax(laws.hertz_mindlin(friction=math.inf, **GLASS)))
    gap = {}
    for mu in (0.3, 10.0, 1e3, 1e6, 1e9):
        e = _compress_and_relax(laws.hertz_mindlin(friction=mu, **GLASS))
        gap[mu] = np.abs(stress(e) - infinite).max() / np.abs(infinite).max()
    assert gap[0.3] > 1e-3 and gap[1e6] < 2e-5 and gap[1e9] == 0.0, gap
    assert gap[0.3] > gap[10.0] > gap[1e3] > gap[1e6], gap


def _law_file_of_exponent_one(tmp_path):
    """A law file f = c sigma l (R/l)^0 (xi/l)^1 with c = pi / a = 4 pi: the linear law."""
    import json

    from .builders import PAPER_LAW_FILE

    data = json.loads(PAPER_LAW_FILE.read_text())
    data.update(
        area_prefactor=0.25,
        area_exponent=1.0,
        force_prefactor=4 * math.pi,
        force_exponent=1.0,
        radius_exponent=0.0,
        confidence_intervals={},
    )
    path = tmp_path / "exponent_one.json"
    path.write_text(json.dumps(data))
    return path


def _run_scene(text):
    from dem import parse_scene
    from dem.protocol import Run

    run = Run.start(parse_scene(text), threads=1)
    return run, run.execute(progress=False)


def test_emulsion_law_of_exponent_one_is_the_linear_law(tmp_path):
    """A law file of exponent 1 and prefactor 4 pi gives K = 4 pi sigma, the linear law,
    and a compress-and-relax run of 60 droplets identical to the linear scene's bit for
    bit (same kernel branch). The general power kernel (x^p from the table of p = 0) at
    n = 1 gives the linear forces to the last bit as well."""
    from dem._kernels.forces import LINEAR, POWER, frictionless_forces
    from dem._kernels.vector_math import power_table

    from .builders import PAPER_LAW_FILE, scene_text

    law_file = _law_file_of_exponent_one(tmp_path)
    emulsion_law = laws.emulsion(laws.read_law_file(law_file), 9.8e-3, 1e-6)
    linear_law = laws.linear(9.8e-3, 1e-6)
    assert emulsion_law.prefactor == linear_law.prefactor and emulsion_law.exponent == 1.0

    common = dict(count=60, target_phi=0.72, max_steps=1000, window=10**6, sample=250)
    linear_run, linear_status = _run_scene(scene_text("linear", **common))
    text = scene_text("emulsion", **common).replace(str(PAPER_LAW_FILE), str(law_file))
    assert str(law_file) in text
    emulsion_run, emulsion_status = _run_scene(text)
    assert emulsion_status == linear_status
    np.testing.assert_array_equal(emulsion_run.state.position, linear_run.state.position)
    for column in ("pressure_Pa", "coordination_number", "kinetic_energy_J"):
        np.testing.assert_array_equal(
            emulsion_run.timeseries[column], linear_run.timeseries[column], err_msg=column
        )

    e = linear_run.engine
    forces = []
    for kind in (LINEAR, POWER):
        out = np.zeros_like(e.state.force)
        frictionless_forces(
            e.state.position,
            e.state.radius,
            e.state.box_length,
            e._neighbours,
            (linear_law.prefactor, 1.0, kind, 0.0, 0.0, power_table(0.0)),
            e._chunking,
            e.buffer,
            out,
        )
        forces.append(out)
    assert np.abs(forces[0]).max() > 0
    np.testing.assert_array_equal(forces[1], forces[0])


def _scaled_scene(law, stiffness=1.0, length=1.0, tmp_path=None):
    """TOML of a 60-particle compress-and-relax scene (3400 steps) whose stiffness
    (G, or sigma) is multiplied by ``stiffness`` and every length (radii, and the emulsion
    law's length unit) by ``length``; returns (text, pressure scale in Pa)."""
    import json

    from .builders import PAPER_LAW_FILE, scene_text

    text = scene_text(
        law,
        count=60,
        target_phi=0.68 if law == "hertz_mindlin" else 0.72,
        max_steps=2000,
        window=10**6,
        sample=250,
        friction=0.3,
    )
    if law == "hertz_mindlin":
        modulus, radius = 5e6 * stiffness, 1e-4 * length
        text = text.replace("shear_modulus_Pa = 29e9", f"shear_modulus_Pa = {modulus!r}")
        return text.replace("radius_m = 1e-4", f"radius_m = {radius!r}"), modulus
    tension, radius = 4.9e-6 * stiffness, 1e-6 * length
    text = text.replace(
        "surface_tension_N_per_m = 9.8e-3", f"surface_tension_N_per_m = {tension!r}"
    )
    text = text.replace("radius_mean_m = 1e-6", f"radius_mean_m = {radius!r}")
    if law == "emulsion":
        data = json.loads(PAPER_LAW_FILE.read_text())
        data["length_unit_m"] *= length  # Eq. 8 has a length unit: it scales with the drops
        path = tmp_path / f"law_{length!r}.json"
        path.write_text(json.dumps(data))
        text = text.replace(str(PAPER_LAW_FILE), str(path))
    return text, tension / radius


@pytest.mark.parametrize("law", ["hertz_mindlin", "emulsion", "linear"])
@pytest.mark.parametrize(
    "change", ["stiffness x 1e6", "stiffness x 2^20", "particles 1e6 times smaller"]
)
def test_results_in_reduced_units_do_not_depend_on_the_units(law, change, tmp_path):
    """Dimensional analysis: with dt, damping and compression rate set in contact times and
    diameters per step, a stiffer material or smaller particles run the same dynamics in
    reduced units (x / R, P over G or sigma / R, phi, Z). Hertz-Mindlin (mu = 0.3, G from
    5e6 Pa, R = 1e-4 m), Eq. 8 and the linear law (sigma from 4.9e-6 N/m, R = 1 um), 60
    particles compressed to phi = 0.68 or 0.72 and relaxed, 3400 steps.

    Measured: stiffness x 2^20 is bit for bit the same run (every factor is a power of 2,
    and dt scales by 2^-10 exactly). Stiffness x 1e6: final P to 7e-15, positions to
    1.2e-12 R, the pressure series to 2.7e-12 of its peak. Particles of 1e-10 m (grains)
    and 1e-12 m (droplets, the law's length unit with them): final P to 8e-14, positions
    to 8e-11 R, the series to 2.5e-11 (the compression amplifies round-off). Tolerances
    1e-12 (final P), 1e-9 R, 1e-9 of the peak.
    """
    stiffness = {"stiffness x 1e6": 1e6, "stiffness x 2^20": 2.0**20}.get(change, 1.0)
    length = 1e-6 if change == "particles 1e6 times smaller" else 1.0
    results = []
    for factors in ((1.0, 1.0), (stiffness, length)):
        text, pressure_scale = _scaled_scene(law, *factors, tmp_path=tmp_path)
        run, status = _run_scene(text)
        radius = float(np.mean(run.state.radius))
        summary = run.summary()
        results.append(
            (
                status,
                run.state.step,
                run.state.position / radius,
                np.asarray(run.timeseries["pressure_Pa"]) / pressure_scale,
                summary["phi"],
                summary["coordination_number"],
            )
        )
    (status0, steps0, x0, p0, phi0, z0), (status1, steps1, x1, p1, phi1, z1) = results
    assert (status1, steps1, z1) == (status0, steps0, z0)
    assert p0[-1] > 0
    if change == "stiffness x 2^20":
        np.testing.assert_array_equal(x1, x0)
        np.testing.assert_array_equal(p1, p0)
    else:
        np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-9)
        np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-9 * p0.max())
        assert p1[-1] == pytest.approx(p0[-1], rel=1e-12)
        assert phi1 == pytest.approx(phi0, rel=1e-13)


# --- fits at their extremes ------------------------------------------------------------------


PHI = 0.64 + np.logspace(-3, -1, 10)


def test_fits_refuse_three_points_zero_pressures_and_constant_data():
    """Fail loudly: 3 points (3 parameters need a fourth for an interval), all-zero
    pressures (no log), and a constant response, which every threshold fits exactly: its
    intervals collapsed to points (measured before: alpha = 0 [0, 0], beta = 1e-3
    [1e-3, 1e-3], Z_c = 6 [6, 6], none flagged open) and read as certainties."""
    from dem.analysis import fits

    pressure = 1e6 * (PHI - 0.64) ** 1.5
    with pytest.raises(ValueError, match="at least 4 points to fit 3 parameters"):
        fits.threshold_power_law_fit(PHI[:3], pressure[:3])
    with pytest.raises(ValueError, match="must be positive .* 10 value"):
        fits.threshold_power_law_fit(PHI, np.zeros(10))
    with pytest.raises(ValueError, match="at every x: no power law"):
        fits.threshold_power_law_fit(PHI, np.full(10, 50.0))
    with pytest.raises(ValueError, match="at every x: no power law"):
        fits.excess_power_law_fit(PHI, np.full(10, 6.0), 0.64)
    with pytest.raises(ValueError, match="at least 4 points"):
        fits.excess_power_law_fit(PHI[:3], [6.1, 6.2, 6.3], 0.64)


@pytest.mark.parametrize("shape", ["flat", "pure noise", "exponential", "falling"])
def test_a_fit_to_data_without_a_power_law_reports_what_it_cannot_bound(shape):
    """Pressures with no threshold power law (flat with 5 % scatter, log-normal noise of
    sd 1, exp(30 phi), falling with phi) over phi in [0.65, 0.75]. Measured: the phi_c
    interval reaches the search limit 0.55 and is flagged open there in every case; flat:
    alpha = 0.06 [-0.03, 0.27], open both sides; noise: alpha = -0.04 [-4.4, 2.7], phi_c
    at the edge; exponential: alpha = 4.3, phi_c at the edge; falling: alpha = -3.05,
    phi_c at the edge."""
    from dem.analysis import fits

    rng = np.random.default_rng(5)
    phi = np.linspace(0.65, 0.75, 10)
    y = {
        "flat": 100 * np.exp(0.05 * rng.standard_normal(10)),
        "pure noise": np.exp(rng.standard_normal(10)),
        "exponential": np.exp(30 * phi + 0.01 * rng.standard_normal(10)),
        "falling": 100 * (0.8 - phi) ** 2 * np.exp(0.01 * rng.standard_normal(10)),
    }[shape]
    fit = fits.threshold_power_law_fit(phi, y, lowest_threshold=phi.min() - 0.1)
    assert fit.threshold_interval_open[0]
    assert fit.threshold_interval[0] == pytest.approx(fit.threshold_search_range[0])
    assert fit.threshold_at_bound == (shape != "flat")
    if shape == "flat":
        assert fit.exponent_interval[0] < 0 < fit.exponent_interval[1]


def test_one_sided_data_far_above_phi_c_give_honest_intervals():
    """All ten packings far above phi_c (phi - phi_c in [0.05, 0.1], 2 % log-normal
    noise, 200 seeded repeats): the intervals of phi_c and alpha cover the planted 0.64
    and 1.5 in 94 % and 94 % of repeats (expected 95 %, sd 1.5 %), and the phi_c interval
    is flagged open in 55 % of them: the data are one-sided and often do not bound it."""
    from dem.analysis import fits

    rng = np.random.default_rng(20050704)
    phi = 0.64 + np.linspace(0.05, 0.1, 10)
    clean = 1e6 * (phi - 0.64) ** 1.5
    covered, flagged = np.zeros(2), 0
    for _ in range(200):
        y = clean * np.exp(0.02 * rng.standard_normal(10))
        fit = fits.threshold_power_law_fit(phi, y, lowest_threshold=phi.min() - 0.1)
        covered += [
            fit.threshold_interval[0] <= 0.64 <= fit.threshold_interval[1],
            fit.exponent_interval[0] <= 1.5 <= fit.exponent_interval[1],
        ]
        flagged += any(fit.threshold_interval_open) or fit.threshold_at_bound
    assert np.all((0.90 <= covered / 200) & (covered / 200 <= 0.985)), covered / 200
    assert flagged > 50


def _study_frame(phi, pressure, z, verdict):
    """An index as :func:`dem.analysis.critical.load_index` builds it, one group."""
    import pandas as pd

    n = len(phi)
    return pd.DataFrame(
        dict(
            group=0,
            label="emulsion",
            law="emulsion",
            friction=0.0,
            compression_rate_diameter_per_step=1e-3,
            compression_rate_diameter_per_contact_time=0.01,
            compression_speed_m_per_s=1.0,
            paper_rate_m_per_s=1.0,
            n_particles=100,
            seed=np.arange(n) % 2,
            verdict=verdict,
            phi=phi,
            series="s",
            relaxation_drift=0.0,
            pressure_Pa=pressure,
            coordination_number_rattlers_removed=z,
            coordination_number=z,
        )
    )


@pytest.mark.parametrize(
    "case",
    ["power law", "all above phi_c", "all below phi_c", "3 jammed", "no power law", "constant"],
)
def test_study_analysis_flags_every_fit_it_cannot_trust(case):
    """``dem analyze``'s group fits on synthetic indexes: 4 unjammed packings below
    phi_c = 0.64 and 10 jammed ones with P = 1e3 (phi - phi_c)^1.28 (5 % noise) and
    Z = 6 + 5 (phi - phi_c)^0.5 (noise 0.02) raise no flag; each degenerate index does:
    no unjammed packing (phi_c not bracketed from below), no jammed one, 3 jammed, a
    pressure and Z with no trend (every interval open at the search limits, now said so
    fit by fit; before, only phi_c's edge was flagged and Z_c = 6.0 [-1069, 3298] went
    unremarked), a constant pressure (the fit refuses). Each flag names the reason."""
    from dem.analysis import critical

    rng = np.random.default_rng(3)
    below = np.linspace(0.60, 0.635, 4)
    pressure = 1e3 * (PHI - 0.64) ** 1.28 * np.exp(0.05 * rng.standard_normal(10))
    z = 6 + 5 * (PHI - 0.64) ** 0.5 + 0.02 * rng.standard_normal(10)
    unjammed, jammed = ["unjammed"] * 4, ["jammed"] * 10
    zeros = np.zeros(4)
    frame = {
        "power law": (
            np.r_[below, PHI],
            np.r_[zeros, pressure],
            np.r_[zeros, z],
            unjammed + jammed,
        ),
        "all above phi_c": (PHI, pressure, z, jammed),
        "all below phi_c": (below, zeros, zeros, unjammed),
        "3 jammed": (
            np.r_[below, PHI[:3]],
            np.r_[zeros, pressure[:3]],
            np.r_[zeros, z[:3]],
            unjammed + jammed[:3],
        ),
        "no power law": (
            np.r_[below, PHI],
            np.r_[zeros, 50 * np.exp(0.05 * rng.standard_normal(10))],
            np.r_[zeros, rng.normal(6, 0.5, 10)],
            unjammed + jammed,
        ),
        "constant": (
            np.r_[below, PHI],
            np.r_[zeros, np.full(10, 50.0)],
            np.r_[zeros, z],
            unjammed + jammed,
        ),
    }[case]
    result = critical.group_fits(_study_frame(*frame))[0]
    flags = " | ".join(result["flags"])
    expected = {
        "power law": None,
        "all above phi_c": "not bracketed from below",
        "all below phi_c": "only 0 jammed packings: no fit",
        "3 jammed": "only 3 jammed packings: no fit",
        "no power law": "rattlers removed (Eq. 14): the data do not bound Z_c (below and above)",
        "constant": "pressure fit failed: y = 50 at every x: no power law",
    }[case]
    if expected is None:
        assert result["flags"] == []
        low, high = result["pressure_fit"]["exponent_interval"]
        assert low < 1.28 < high
    else:
        assert expected in flags, flags
    if case in ("all below phi_c", "3 jammed", "constant"):
        assert result["pressure_fit"] is None and result["coordination_fit"] is None
