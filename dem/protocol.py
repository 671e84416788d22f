"""The paper's protocol (Sec. III B): random gas at phi_0, isotropic compression at a constant
rate to phi, then constant-volume relaxation until the pressure is steady.

The compression rate is a strain per step: the box side shrinks by
``compression_rate_diameter_per_step`` mean diameters every step ("compressing 1e-7 of a
particle diameter per MD step in one spatial direction", Sec. IV A); an optional faster rate
applies to the contact-free gas below ``gas_phi``. Every step but the last is independent of
the target (:class:`CompressionPlan`), so that compressions of one scene to phi_1 < phi_2
follow the same path until phi_1; only the last step is shortened to land on target_phi.
Each sample (every ``sample_interval_steps``) measures the packing, checks for a blow-up and,
during the relaxation, applies the steadiness criterion of :func:`relaxation_verdict`.

The neighbour list is rebuilt at every checkpoint step and at the end of the compression,
with or without a writer: the order of the pair sums follows the list, so a state stored
at those points and resumed (a restart, or a study's branch) reproduces the run bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from . import measure
from .engine import Engine, State, at_rest
from .minimise import Fire
from .packing import box_length_for, particle_radii, random_gas, volume_fraction
from .scene import Scene, SceneError

TIMESERIES_UNITS = {
    "step": "1",
    "time_s": "s",
    "stage": "0 = compress, 1 = relax",
    "box_length_m": "m",
    "phi": "1",
    "pressure_Pa": "Pa",
    "coordination_number": "1",
    "n_floaters": "1",
    "n_contacts": "1",
    "kinetic_energy_J": "J",
    "elastic_energy_J": "J",
    "tangential_spring_energy_J": "J",
    "max_overlap_fraction": "xi / min(R_i, R_j)",
    "unbalanced_force_ratio": "1",
    "unbalanced_torque_ratio": "1 (mean |net torque| / (mean contact force x mean radius))",
    "rotational_kinetic_energy_J": "J",
}
STAGES = ("compress", "relax")


class BlowUp(RuntimeError):
    """The integration went unstable; ``diagnosis`` says how, the last good state is kept."""

    def __init__(self, diagnosis, last_good: State):
        super().__init__(diagnosis)
        self.diagnosis = diagnosis
        self.last_good = last_good

    def __reduce__(self):  # picklable, so that a worker process can report it
        return (BlowUp, (self.diagnosis, self.last_good))


@dataclass(frozen=True)
class Timing:
    """Time step and damping of a scene, derived from the contact time."""

    contact_time_s: float
    time_step_s: float
    damping_rate_per_s: float
    skin_m: float


def timing(scene: Scene, state: State) -> Timing:
    law = scene.contact_law()
    t = law.contact_time(state.mass, state.radius, scene.integrator.max_overlap)
    return Timing(
        t,
        scene.integrator.time_step_fraction * t,
        scene.integrator.damping / t,
        scene.integrator.skin * 2.0 * float(np.mean(state.radius)),
    )


def initial_state(scene: Scene) -> State:
    """The random non-overlapping gas of the scene, at rest, seeded by ``run.seed``."""
    p = scene.particles
    rng = np.random.default_rng(scene.run.seed)
    radius = particle_radii(p.count, p.radius_mean_m, p.polydispersity, p.distribution, rng)
    final_box = box_length_for(radius, scene.protocol.target_phi)
    skin = scene.integrator.skin * 2.0 * radius.mean()
    if final_box <= 2.0 * (2.0 * radius.max() + skin):
        raise SceneError(
            f"{scene.source}: [particles] count = {p.count}: too few particles; at target_phi "
            f"the box ({final_box / (2 * radius.mean()):.2f} diameters) must exceed twice the "
            f"neighbour reach ({2 * (2 * radius.max() + skin) / (2 * radius.mean()):.2f} "
            "diameters) for the minimum image"
        )
    try:
        position, radius, box = random_gas(radius, scene.protocol.initial_phi, rng.integers(2**32))
    except ValueError as err:
        raise SceneError(
            f"{scene.source}: [protocol] initial_phi = {scene.protocol.initial_phi}: {err}"
        ) from None
    return at_rest(position, radius, p.density_kg_per_m3, box, scene.contact_law().frictional)


@dataclass(frozen=True)
class CompressionPlan:
    """The box steps from the gas to target phi.

    ``segments`` are runs of full steps ``(count, box change per step in m)``, computed from
    the initial box and the rates alone: the first ``count`` steps of a segment are the same
    for every target that lies beyond it. One last step, of whatever size lands the box on
    ``target_box_length_m``, closes the compression.
    """

    initial_box_length_m: float
    target_box_length_m: float
    segments: tuple[tuple[int, float], ...]

    @property
    def n_steps(self) -> int:
        return sum(n for n, _ in self.segments) + 1

    def box_step(self, stage_step, box_length) -> tuple[float, int]:
        """``(box change per step (m), steps left at that size)`` at ``stage_step``."""
        done = 0
        for n, step in self.segments:
            if stage_step < done + n:
                return step, done + n - stage_step
            done += n
        return self.target_box_length_m - box_length, 1

    def shared_steps(self, other: "CompressionPlan") -> int:
        """Number of leading steps this plan and ``other`` take alike."""
        shared = 0
        for (n, step), (m, other_step) in zip(self.segments, other.segments):
            if step != other_step:
                break
            shared += min(n, m)
            if n != m:
                break
        return shared


def compression_plan(scene: Scene, radius, initial_box_length) -> CompressionPlan:
    """The :class:`CompressionPlan` of ``scene`` for particles of ``radius`` (m)."""
    pr = scene.protocol
    diameter = 2.0 * float(np.mean(radius))
    target = box_length_for(radius, pr.target_phi)
    box, segments = float(initial_box_length), []
    if pr.gas_compression_rate_diameter_per_step is not None:
        switch = max(box_length_for(radius, pr.gas_phi), target)
        step = pr.gas_compression_rate_diameter_per_step * diameter
        n = max(0, math.floor((box - switch) / step))
        segments.append((n, -step))
        box -= n * step
    step = pr.compression_rate_diameter_per_step * diameter
    segments.append((max(0, math.floor((box - target) / step)), -step))
    return CompressionPlan(float(initial_box_length), target, tuple(segments))


def relaxation_verdict(
    step,
    pressure,
    window_steps,
    tolerance,
    zero_pressure,
    unbalanced=math.nan,
    unbalanced_tolerance=math.inf,
    rotational_energy_change=math.nan,
    rotational_energy_tolerance=math.inf,
):
    """Is the relaxation over? Returns ``(verdict, drift)``.

    ``verdict`` is ``"zero_pressure"`` when the pressure stayed at or below
    ``zero_pressure`` over the whole last window (the packing is below jamming),
    ``"steady"`` when the linear trend of the pressure over the window changes it by less
    than ``tolerance`` of its mean, the last unbalanced ratio (force, and for frictional
    packings torque) is below ``unbalanced_tolerance`` and the rotational kinetic energy
    changed over the window by less than ``rotational_energy_tolerance`` of the elastic
    energy (``rotational_energy_change``: its range over the window over the mean elastic
    energy), else ``None``. ``drift`` is that relative change over one window (nan until
    the samples span a window). Judging the trend, not two end points, keeps slowly creeping
    packings near phi_c from passing as steady (pitfalls); the rotational check keeps a
    frictional packing whose spins still trade energy with its springs (the damping acts on
    translations only) from passing as static. The change, not the level, is judged: a
    floater, or a particle turning about the normal of its only contact, spins freely for
    ever and does no work on the packing.
    """
    step = np.asarray(step, float)
    pressure = np.asarray(pressure, float)
    if step.size < 3 or step[-1] - step[0] < window_steps:
        return None, math.nan
    inside = step >= step[-1] - window_steps
    s, p = step[inside], pressure[inside]
    if s.size < 3:
        return None, math.nan
    if np.max(p) <= zero_pressure:
        return "zero_pressure", 0.0
    slope = np.polyfit(s - s[0], p, 1)[0]
    drift = abs(slope) * window_steps / abs(np.mean(p))
    spinning = rotational_energy_change >= rotational_energy_tolerance
    if drift < tolerance and not (unbalanced >= unbalanced_tolerance) and not spinning:
        return "steady", drift
    return None, drift


def _mechanical_energy(row) -> float:
    """Kinetic (translation and rotation) plus normal and tangential spring energy (J) of a
    time-series row. The spring energy of a row resumed from a file written before it was
    recorded is nan, and the comparison that reads it is skipped (nan > x is False)."""
    return (
        row["kinetic_energy_J"]
        + row["elastic_energy_J"]
        + row.get("tangential_spring_energy_J", 0.0)
    )


def rotational_energy_change(rotational, elastic) -> float:
    """Range of the rotational kinetic energy over a window, over the mean elastic energy
    (J / J); 0 for an empty window or a packing without elastic energy."""
    rotational = np.asarray(rotational, float)
    mean_elastic = float(np.mean(elastic)) if len(elastic) else 0.0
    if rotational.size == 0 or mean_elastic <= 0:
        return 0.0
    return float(np.ptp(rotational)) / mean_elastic


class Run:
    """One compress-and-relax run of a scene, resumable from its output file.

    Use :meth:`start` for a new run or :func:`dem.io.resume` for a checkpointed one, then
    :meth:`execute`. ``writer(run)`` is called at every checkpoint and at the end.
    """

    def __init__(
        self,
        scene: Scene,
        state: State,
        *,
        timeseries=None,
        initial_box_length=None,
        threads=None,
        from_checkpoint=False,
    ):
        self.scene = scene
        self.state = state
        self.law = scene.contact_law()
        self.timing = timing(scene, state)
        self.plan = compression_plan(
            scene,
            state.radius,
            state.box_length if initial_box_length is None else initial_box_length,
        )
        self.timeseries = timeseries or {k: [] for k in TIMESERIES_UNITS}
        self.engine = Engine(
            state,
            self.law,
            self.timing.time_step_s,
            self.timing.damping_rate_per_s,
            self.timing.skin_m,
            threads if threads is not None else scene.run.threads,
            compute_forces=not from_checkpoint,
        )
        self.status = "running"
        self.diagnosis = ""
        # written into the run file as attributes (a study's series and role)
        self.annotations: dict[str, str] = {}
        self.drift = math.nan
        self._fire_stepper = None
        chosen = scene.protocol.relaxation.zero_pressure_Pa
        # below jamming the pressure decays to nothing; 1e-9 of G (grains) or of sigma/R
        # (droplets) is far below any jammed state the paper reports
        self.zero_pressure_Pa = 1e-9 * self.law.pressure_scale_Pa if chosen is None else chosen

    @classmethod
    def start(cls, scene: Scene, threads=None) -> "Run":
        return cls(scene, initial_state(scene), threads=threads)

    @property
    def threads(self) -> int:
        return self.engine.threads

    # -- measurement ---------------------------------------------------------------------
    def network(self) -> measure.ContactNetwork:
        s = self.state
        pairs, spring = self.engine.springs()
        return measure.contact_network(s.position, s.radius, s.box_length, self.law, pairs, spring)

    def sample(self) -> dict:
        """Measure the current state and append it to the time series."""
        s = self.state
        net = self.network()
        z, floaters = measure.coordination_number(net)
        row = {
            "step": s.step,
            "time_s": s.step * self.timing.time_step_s,
            "stage": STAGES.index(s.stage),
            "box_length_m": s.box_length,
            "phi": volume_fraction(s.radius, s.box_length),
            "pressure_Pa": measure.pressure(net, s.box_length),
            "coordination_number": z,
            "n_floaters": floaters,
            "n_contacts": net.n_contacts,
            "kinetic_energy_J": measure.kinetic_energy(
                s.mass, s.velocity, s.inertia, s.angular_velocity
            ),
            "elastic_energy_J": measure.elastic_energy(net, self.law),
            "tangential_spring_energy_J": measure.tangential_spring_energy(net, self.law),
            "max_overlap_fraction": float(
                np.max(net.overlap / np.minimum(s.radius[net.i], s.radius[net.j]))
            )
            if net.n_contacts
            else 0.0,
            "unbalanced_force_ratio": measure.unbalanced_force_ratio(s.force, net),
            "unbalanced_torque_ratio": measure.unbalanced_torque_ratio(s.torque, net, s.radius)
            if s.torque is not None
            else 0.0,
            "rotational_kinetic_energy_J": measure.kinetic_energy(
                np.zeros(0), np.zeros((0, 3)), s.inertia, s.angular_velocity
            )
            if s.angular_velocity is not None
            else 0.0,
        }
        for k, v in row.items():
            self.timeseries[k].append(v)
        return row

    def _check(self, row, previous):
        s = self.state
        if not (np.all(np.isfinite(s.position)) and np.all(np.isfinite(s.velocity))):
            return f"non-finite positions or velocities at step {s.step}"
        bound = self.scene.integrator.max_overlap
        if row["max_overlap_fraction"] > bound:
            return (
                f"overlap xi/R = {row['max_overlap_fraction']:.3g} at step {s.step} exceeds "
                f"[integrator] max_overlap = {bound:g}, the overlap the time step was made safe "
                "for (raise it, up to 0.5, for a smaller time step, or compress less)"
            )
        if previous is not None and s.stage == "relax" and previous["stage"] == 1:
            # at constant volume with damping >= 0 the mechanical energy cannot grow; the
            # tangential springs hold part of it, which a frictional relaxation releases
            # into motion (springs at 0.45 F_n, a fifth of the normal energy, were called
            # a blow-up when they were left out)
            e0, e1 = _mechanical_energy(previous), _mechanical_energy(row)
            floor = (
                1e-9
                * s.n_particles
                * float(self.law.elastic_energy(bound * s.radius.min(), s.radius.min()))
            )
            if e1 > 1.1 * e0 + floor:
                return (
                    f"mechanical energy grew from {e0:.4g} J to {e1:.4g} J at constant volume "
                    f"(step {s.step}): the integration is unstable"
                )
        return None

    # -- the protocol --------------------------------------------------------------------
    def execute(self, writer=None, progress=True):
        """Run to the end of the protocol; returns the final status string.

        Raises
        ------
        BlowUp
            After ``writer`` has stored the last good state with the diagnosis.
        """
        sc = self.scene
        rx = sc.protocol.relaxation
        every = sc.run.sample_interval_steps
        n_compress = self.n_compress
        total = n_compress + rx.max_steps
        bar = tqdm(
            total=total,
            initial=min(self._steps_in_protocol(), total),
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
            desc=sc.contact.law,
        )
        if not self.timeseries["step"]:
            self.sample()
        last_good = self._snapshot()
        previous = self._last_row()
        # a state handed in beyond max_overlap (or not finite) is refused before its first
        # step: integrated, it would be kept as "the last good state" of its own blow-up
        problem = self._check(previous, None)
        if problem:
            bar.close()
            self.status = "blow-up"
            self.diagnosis = problem + "; refused before the first step of this run"
            if writer:
                writer(self)
            raise BlowUp(self.diagnosis, last_good)
        while True:
            s = self.state
            if s.stage == "compress" and s.stage_step >= n_compress:
                s.stage, s.stage_step = "relax", 0
                self.engine.rebuild()  # a fixed point of the protocol: see the module notes
            if s.stage == "relax":
                verdict, self.drift = self._verdict()
                if verdict is not None or s.stage_step >= rx.max_steps:
                    self.status = verdict or "budget_exhausted"
                    break
            if s.stage == "compress":
                box_step, left = self.plan.box_step(s.stage_step, s.box_length)
            else:
                box_step, left = 0.0, rx.max_steps - s.stage_step
            n = min(every - s.step % every, left)
            if s.stage == "relax" and rx.method == "fire":
                self._fire().advance(n)
            else:
                self.engine.advance(n, box_step)
            bar.update(n)
            stage_length = n_compress if s.stage == "compress" else rx.max_steps
            if s.step % every and s.stage_step < stage_length:
                continue  # sample on multiples of the interval and at the end of a stage
            row = self.sample()
            problem = self._check(row, previous)
            if problem:
                bar.close()
                self.status, self.diagnosis = "blow-up", problem
                failed_step = s.step
                self.restore(last_good)
                self.diagnosis += (
                    f"; kept the last good state, step {self.state.step} (failed at {failed_step})"
                )
                if writer:
                    writer(self)
                raise BlowUp(self.diagnosis, last_good)
            previous = row
            last_good = self._snapshot()
            if s.step % sc.run.checkpoint_interval_steps == 0:
                if writer:
                    writer(self)
                # rebuilt with or without a writer, so that a resumed run, or a branch
                # started from this state, sees the very same neighbour list; FIRE restarts
                # here for the same reason (its adaptive step is not stored)
                self.engine.rebuild()
                if self._fire_stepper is not None:
                    self._fire_stepper.restart()
            bar.set_postfix(
                phi=f"{row['phi']:.4f}",
                P=f"{row['pressure_Pa']:.3g}Pa",
                Z=f"{row['coordination_number']:.2f}",
                refresh=False,
            )
        bar.close()
        if writer:
            writer(self)
        return self.status

    def _fire(self) -> Fire:
        """The FIRE stepper of a ``method = "fire"`` relaxation, over the current engine."""
        if self._fire_stepper is None or self._fire_stepper.engine is not self.engine:
            self._fire_stepper = Fire(self.engine)
        return self._fire_stepper

    @property
    def n_compress(self) -> int:
        """Steps of the compression stage."""
        return self.plan.n_steps

    def _steps_in_protocol(self):
        s = self.state
        return s.stage_step + (self.n_compress if s.stage == "relax" else 0)

    def _verdict(self):
        ts, rx = self.timeseries, self.scene.protocol.relaxation
        stage = np.asarray(ts["stage"])
        relax = stage == 1
        unbalanced = math.nan
        if ts["step"]:
            unbalanced = max(ts["unbalanced_force_ratio"][-1], ts["unbalanced_torque_ratio"][-1])
        steps = np.asarray(ts["step"])[relax]
        inside = steps >= (steps[-1] - rx.window_steps if steps.size else 0)
        rotational = rotational_energy_change(
            np.asarray(ts["rotational_kinetic_energy_J"])[relax][inside],
            np.asarray(ts["elastic_energy_J"])[relax][inside],
        )
        return relaxation_verdict(
            steps,
            np.asarray(ts["pressure_Pa"])[relax],
            rx.window_steps,
            rx.pressure_tolerance,
            self.zero_pressure_Pa,
            unbalanced,
            rx.unbalanced_force_tolerance,
            rotational,
            rx.rotational_energy_tolerance,
        )

    def _last_row(self):
        ts = self.timeseries
        return {k: ts[k][-1] for k in ts} if ts["step"] else None

    def _snapshot(self):
        self.engine.store_springs()
        return self.state.copy(), {k: list(v) for k, v in self.timeseries.items()}

    def restore(self, snapshot):
        """Return to a snapshot taken by :meth:`_snapshot` (state and time series)."""
        state, series = snapshot
        self.state = state.copy()
        self.timeseries = {k: list(v) for k, v in series.items()}
        self.engine = Engine(
            self.state,
            self.law,
            self.timing.time_step_s,
            self.timing.damping_rate_per_s,
            self.timing.skin_m,
            self.engine.threads,
            compute_forces=False,
        )

    def summary(self) -> dict:
        """Measurements of the current packing, as ``dem measure`` prints them."""
        pairs, spring = self.engine.springs()
        return summarize(
            self.state.position, self.state.radius, self.state.box_length, self.law, pairs, spring
        )


def summarize(position, radius, box_length, law, spring_pairs=None, spring=None) -> dict:
    """The standard measurements of one packing, as a JSON-ready dict (SI units)."""
    net = measure.contact_network(position, radius, box_length, law, spring_pairs, spring)
    z, floaters = measure.coordination_number(net)
    # a rattler cannot balance the forces on it: frictionless, fewer than d + 1 = 4 contacts
    # (the rule under which Z_c = 6); with friction two opposed contacts can balance, so
    # fewer than 2 (removing all below 4 would dismantle a packing near its Z_c = 4)
    min_contacts = 2 if law.frictional else 4
    z_rattler_free, rattlers = measure.rattler_free_coordination_number(net, min_contacts)
    stress = measure.stress_tensor(net, box_length)
    out = {
        "n_particles": int(len(radius)),
        "box_length_m": float(box_length),
        "phi": volume_fraction(np.asarray(radius), box_length),
        "pressure_Pa": float(np.trace(stress) / 3.0),
        "stress_Pa": stress.tolist(),
        "coordination_number": z,
        "n_contacts": net.n_contacts,
        "n_floaters": floaters,
        "coordination_number_rattlers_removed": z_rattler_free,
        "n_rattlers": rattlers,
        "rattler_min_contacts": min_contacts,
        "participation_number": measure.participation_number(net),
        "mean_normal_force_N": float(np.mean(net.normal_force)) if net.n_contacts else 0.0,
        "max_overlap_fraction": float(
            np.max(net.overlap / np.minimum(radius[net.i], radius[net.j]))
        )
        if net.n_contacts
        else 0.0,
    }
    if law.frictional and math.isfinite(law.friction):
        sigma = measure.plasticity_index(net, law.friction)
        out["fraction_plastic_contacts"] = float(np.mean(sigma > 1 - 1e-9)) if sigma.size else 0.0
    return out
