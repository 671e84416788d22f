"""``dem plan``: what a run will model, its steps, its memory and its wall time, before it runs.

A plan reads a scene (or a study) and reports

- **the model**: the contact law and the kernel path the engine takes for it (linear,
  square-root or general power normal force; rotations, torques and tangential springs only
  for frictional scenes; how mu = inf is handled);
- **the steps** of each stage: the compression's steps exactly as
  :func:`dem.protocol.compression_plan` lays them out (the radii and the gas are drawn with
  the scene's seed, as :func:`dem.protocol.initial_state` draws them), and the relaxation's
  range, from its first possible verdict to its budget;
- **the memory**: every array the engine, the protocol and one measurement hold, sized as
  they size them (:func:`memory_forecast`);
- **the wall time** from rates measured on this machine (:func:`calibrate`: a few seconds
  of real protocol on small packings, cached per CPU model, thread count, package version
  and kernel sources);
- **warnings** for knobs outside :data:`COVERED_REGION`, the region in which this code's
  speed and accuracy have been measured, and outside the points of the measured trade table
  (:data:`TRADE_TABLES`, ``dem trade``), where the error of the answers is known.

The relaxation ends at its verdict, which depends on how far the packing lies from phi_c
and cannot be known before the run. The point forecast takes the mean length measured in
this project's trade studies at the packing's distance from the law's typical phi_c
(:data:`RELAXATION_WINDOWS`); the plan also reports both ends of the range.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import __version__
from ._kernels.forces import HERTZ, LINEAR
from .host import cpu_model
from .packing import box_length_for, particle_radii, random_gas
from .protocol import compression_plan, timing
from .scene import Scene, SceneError, parse_scene

# -- the region measured so far --------------------------------------------------------------
# (table, field, low, high, where it was measured). A knob outside it is not wrong, but the
# speed and accuracy of the answers there have not been measured (issue 11: the trade table).
COVERED_REGION = (
    (
        "particles",
        "count",
        100,
        10_000,
        "runs and studies at N = 100 (fixtures), 500 (quick), 2000 (standard); dem bench to 10^4",
    ),
    (
        "protocol",
        "compression_rate_diameter_per_step",
        1e-6,
        1e-3,
        "studies at 1e-6 to 3e-4 D/step (docs/measurements), fixtures at 1e-3; grains "
        "overlapped past max_overlap = 0.1 at 6e-4",
    ),
    (
        "protocol",
        "gas_compression_rate_diameter_per_step",
        1e-3,
        1e-3,
        "the presets' fast-gas schedule and docs/measurements/schedule_effect, at 1e-3 only",
    ),
    (
        "protocol",
        "target_phi",
        0.45,
        0.75,
        "packings of the studies and presets (phi_max 0.63-0.72)",
    ),
    (
        "protocol.relaxation",
        "window_steps",
        3000,
        40000,
        "fixtures (3000), bundled scenes (5000), presets (10000-40000)",
    ),
    (
        "protocol.relaxation",
        "max_steps",
        16_000,
        2_000_000,
        "tests' tiny study (1.6e4), fixtures (4e4), bundled scenes (6e4), presets (4e5-2e6)",
    ),
    (
        "protocol.relaxation",
        "pressure_tolerance",
        1e-3,
        2e-3,
        "presets (1e-3) and bundled scenes (2e-3)",
    ),
    (
        "integrator",
        "time_step_fraction",
        0.025,
        0.3,
        "dem bench --sweep time_step (energy and trajectory error); protocol runs at 0.1",
    ),
    ("integrator", "skin", 0.025, 0.3, "dem bench --sweep skin"),
    (
        "integrator",
        "damping",
        0.02,
        0.5,
        "presets 0.05, fixtures 0.1, docs/measurements/damping_effect 0.05 and 0.5",
    ),
    ("integrator", "max_overlap", 0.1, 0.2, "presets 0.1, fixtures 0.2"),
)

# Typical phi_c of the laws at N = 500-2000 (README, docs/study.md): a packing within
# NEAR_PHI_C of it may relax for its whole budget (critical slowing down). None: not measured.
TYPICAL_PHI_C = {"frictionless": 0.635, "mu_0.3_and_above": 0.567, "mu_inf": 0.537}
NEAR_PHI_C = 0.01
# Mean length of a relaxation in windows (relaxation_steps / window_steps) by the distance
# of phi from the series' own phi_c (its bracket's midpoint), measured over the trade grids
# run here (dem/data/trades/default.toml and emulsion.toml; docs/measurements/
# relaxation_windows.py regenerates them: 32 studies, 573 packings, N = 250-1000, windows of
# 5000 and 10^4 steps, damped relaxations within budgets of 40 windows; FIRE from 2 studies,
# 28 packings). Critical slowing down: a damped frictionless packing 0.002-0.005 above phi_c
# relaxes for 23 windows on average, 0.03 above it for 1.8. Within RELAXATION_EDGES' middle
# interval (|phi - phi_c| < 0.002) most packings stay undecided and use their whole budget:
# 0.90-0.93 of a 40-window budget and all of a 20-window one, so that interval is the budget.
RELAXATION_EDGES = (-0.03, -0.01, -0.005, -0.002, 0.002, 0.005, 0.01, 0.03)
BUDGET = math.inf  # "the whole budget"
RELAXATION_WINDOWS = {
    # (frictional, method): the mean in each interval of phi - phi_c between the edges,
    # from below -0.03 to above +0.03 (an interval without packings takes its neighbour's)
    (False, "damped"): (6.1, 6.1, 19.9, 27.3, BUDGET, 22.7, 16.6, 7.0, 1.8),
    (False, "fire"): (1.3, 1.3, 2.3, 2.3, 3.0, 1.8, 2.0, 1.4, 1.1),
    (True, "damped"): (1.3, 4.4, 25.0, 32.2, BUDGET, 17.7, 4.2, 1.5, 1.0),
}
# 0 < mu < 0.3 has no typical phi_c here: a frictional relaxation's median, 1.5 windows
UNKNOWN_PHI_C_WINDOWS = 1.5
# A study's packings within this distance of phi_c stay undecided (measured above: 68-91 %
# of those within 0.002, 28-29 % at 0.002-0.005, none beyond 0.01); the compression's
# onset of rigidity (where a study centres its scan, dem.study.runner.ISOSTATIC_Z) lies at
# phi_c + ONSET_FROM_PHI_C (the same studies: -0.043 [-0.047, -0.031] with friction,
# +0.005 [-0.006, +0.020] without).
UNDECIDED_HALF_WIDTH = 0.002
ONSET_FROM_PHI_C = {False: 0.005, True: -0.043}
# Below this phi the compressing gas has few contacts: its steps cost less than dense ones.
GAS_PHI = 0.5

# -- model -----------------------------------------------------------------------------------
FAMILIES = ("frictionless_linear", "frictionless_hertz", "frictionless_power", "frictional")


def law_family(law) -> str:
    """The kernel path of a :class:`~dem.laws.ContactLaw`: what its steps cost depends on it."""
    if law.frictional:
        return "frictional"
    return {LINEAR: "frictionless_linear", HERTZ: "frictionless_hertz"}.get(
        law.kind, "frictionless_power"
    )


def model_of(scene: Scene) -> dict:
    """What the engine integrates for ``scene``: the law, its kernel, rotations and springs.

    Mirrors :class:`dem.engine.Engine` and the force kernels: a law is frictional (and gets
    angular velocities, torques, a torque buffer per chunk and one tangential spring per
    neighbour entry) only when mu > 0 and the shear prefactor is positive; the normal force
    is evaluated as K xi (n = 1), K sqrt(R xi) xi (n = 3/2) or K (R xi)^(n - 1) xi, the power
    from a table of the law's exponent.
    """
    law = scene.contact_law()
    kernel = {LINEAR: "linear (n = 1)", HERTZ: "square root (n = 3/2)"}.get(
        law.kind, f"general power (n = {law.exponent:.4g}, (R xi)^(n-1) from a table)"
    )
    frictional = law.frictional
    if not frictional:
        coulomb = "none (frictionless)"
    elif math.isinf(law.friction):
        # forces._tangential_block skips the cap's pass when mu = inf
        coulomb = "mu = inf: no Coulomb cap (its pass over the contacts is skipped)"
    else:
        coulomb = f"mu = {law.friction:g}: springs capped at mu F_n"
    notes = []
    if scene.contact.law == "hertz_mindlin" and not frictional:
        notes.append("mu = 0: the frictionless path (Hertz normal force only)")
    if frictional:
        notes.append(
            "the damping acts on translations only; spins are judged by the rotational "
            "energy criterion"
        )
    if scene.protocol.relaxation.method == "fire":
        notes.append(
            "relaxation by FIRE (no damping; the relaxation's steps are FIRE steps, not "
            "physical time, and cost like damped ones plus one Python call each)"
        )
    return {
        "law": law.name,
        "family": law_family(law),
        "force_exponent": law.exponent,
        "normal_force_kernel": kernel,
        "frictional": frictional,
        "rotations": frictional,
        "torques": frictional,
        "tangential_springs": frictional,
        "springs_carried_across_rebuilds": frictional,
        "neighbour_rows_sorted": frictional,
        "coulomb_cap": coulomb,
        "friction": "inf" if math.isinf(law.friction) else law.friction,
        "notes": notes,
    }


# -- steps -----------------------------------------------------------------------------------
def _radii_and_box(scene: Scene):
    """Radii in the order the run holds them and the gas's box (m), drawn as
    :func:`dem.protocol.initial_state` draws them (the same seed, the same placement), so
    that the compression plan is the run's to the step. Beyond 2e5 particles the placement
    is skipped (radii in sorted order: the plan may then differ by a step)."""
    p = scene.particles
    rng = np.random.default_rng(scene.run.seed)
    radius = particle_radii(p.count, p.radius_mean_m, p.polydispersity, p.distribution, rng)
    if p.count <= 200_000:
        _, radius, box = random_gas(radius, scene.protocol.initial_phi, rng.integers(2**32))
        return radius, box
    radius = np.sort(radius)[::-1].copy()
    return radius, box_length_for(radius, scene.protocol.initial_phi)


def _first_sample_after(step, every):
    return (step // every + 1) * every


def relaxation_windows(law, phi, method="damped") -> float:
    """The mean relaxation length (windows) of a packing at ``phi`` measured at its distance
    from the law's typical phi_c (:data:`RELAXATION_WINDOWS`); ``inf`` for the whole budget."""
    phi_c = _typical_phi_c(law)
    if phi_c is None:
        return UNKNOWN_PHI_C_WINDOWS
    interval = int(np.searchsorted(RELAXATION_EDGES, phi - phi_c, side="right"))
    return RELAXATION_WINDOWS[(law.frictional, method)][interval]


def near_phi_c(law, phi) -> bool:
    """Whether ``phi`` lies within :data:`NEAR_PHI_C` of the law's typical phi_c."""
    phi_c = _typical_phi_c(law)
    return phi_c is not None and abs(phi - phi_c) < NEAR_PHI_C


def relaxation_samples(n_compress, every, steps) -> int:
    """Samples of a relaxation of ``steps`` steps after ``n_compress`` compression steps:
    at every multiple of the interval ``every`` and at its end."""
    if steps <= 0:
        return 0
    end = n_compress + steps
    return end // every - n_compress // every + (1 if end % every else 0)


def stage_steps(scene: Scene, radius, initial_box_length) -> dict:
    """Steps, samples and checkpoint writes of each stage, as :meth:`Run.execute` takes them.

    Returns a dict with ``compression`` (``steps``, ``gas_steps`` below :data:`GAS_PHI`,
    ``dense_steps``, ``samples``) and ``relaxation`` (``steps_min``: the first sample at
    which a verdict is possible, ``steps_expected``, ``steps_max``: the budget, and the
    samples of each), and the checkpoint writes of a ``dem run``.
    """
    plan = compression_plan(scene, radius, initial_box_length)
    every = scene.run.sample_interval_steps
    n_compress = plan.n_steps
    volume = 4.0 / 3.0 * math.pi * float(np.sum(radius**3))
    gas_box = (volume / GAS_PHI) ** (1.0 / 3.0)
    box, gas_steps = plan.initial_box_length_m, 0
    for count, step in plan.segments:
        # the box after k steps of this segment is box + k step (step < 0)
        if box > gas_box:
            gas_steps += min(count, max(0, math.ceil((gas_box - box) / step)))
        box += count * step
    gas_steps = min(gas_steps, n_compress)
    # samples: one before the first step, then at multiples of the interval and at the end
    compress_samples = 1 + n_compress // every + (1 if n_compress % every else 0)

    rx = scene.protocol.relaxation
    budget = rx.max_steps
    # relaxation samples start at the first multiple of the interval after the compression;
    # a verdict needs three of them spanning a window (protocol.relaxation_verdict)
    first = _first_sample_after(n_compress, every)
    span = max(math.ceil(rx.window_steps / every), 2) * every
    earliest = min(budget, first + span - n_compress)
    law = scene.contact_law()
    windows = relaxation_windows(law, scene.protocol.target_phi, rx.method)
    expected = budget if math.isinf(windows) else round(windows * rx.window_steps)
    expected = min(budget, max(earliest, expected))

    def relax_samples(steps):
        return relaxation_samples(n_compress, every, steps)

    return {
        "compression": {
            "steps": n_compress,
            "gas_steps": gas_steps,
            "dense_steps": n_compress - gas_steps,
            "samples": compress_samples,
            "segments": [{"steps": count, "box_step_m": step} for count, step in plan.segments]
            + [{"steps": 1, "box_step_m": "to target_phi"}],
        },
        "relaxation": {
            "near_phi_c": near_phi_c(law, scene.protocol.target_phi),
            # None: the whole budget (JSON has no infinity)
            "expected_windows": None if math.isinf(windows) else windows,
            "steps_min": earliest,
            "steps_expected": expected,
            "steps_max": budget,
            "window_steps": rx.window_steps,
            "samples_min": relax_samples(earliest),
            "samples_expected": relax_samples(expected),
            "samples_max": relax_samples(budget),
        },
        "sample_interval_steps": every,
        "checkpoint_interval_steps": scene.run.checkpoint_interval_steps,
    }


# -- memory ----------------------------------------------------------------------------------
# Coordination numbers (contacts per particle, floaters included) above jamming: 6-7 for
# frictionless packings (6.7 in the bench packing at phi = 0.65), 4-5 with friction; taken
# high, so that the forecast bounds the arrays of the densest state.
DENSE_COORDINATION = {False: 7.0, True: 5.5}
# Pairs within the skin beyond contact: the half list holds Z/2 + SHELL_ENRICHMENT x the
# ideal-gas count of centres in the shell (2R, 2R + skin) per particle; 1.34 reproduces the
# bench packing's 4.5 entries at phi = 0.65, skin 0.1 D.
SHELL_ENRICHMENT = 1.34


def memory_forecast(scene: Scene, threads: int, n_samples: int) -> dict:
    """Bytes of the arrays a run of ``scene`` holds at its densest state, by part.

    Sized as the code sizes them: the state (positions, velocities, forces, radii, masses;
    spins and torques with friction), the engine (one force buffer, and one torque buffer,
    per chunk; inverse masses and inertias; the reference positions of the list), the half
    list (row starts int64, neighbour uint32 and image code uint8 per entry, a 3-vector
    spring per entry with friction), the protocol's copy of the last good state, the time
    series, and the larger of the two transient peaks: a neighbour-list rebuild (cells,
    scratch rows, the new list and its springs beside the old) and a sample or checkpoint
    (the contact network of :func:`dem.measure.contact_network` and its temporaries). The
    latter is one lumped constant, 300 bytes per contact, read off the peak RSS of dense
    runs of 80 000 particles: tracemalloc sees 150 B per contact in numpy arrays during a
    sample frictionless and 250 with friction; the rest is the list without skin that
    numba allocates, the checkpoint's second network and the allocator's pages.

    Parameters
    ----------
    scene : Scene
    threads : int
        The number of chunks of the force sums (the scene's [run] threads, 0: all cores).
    n_samples : int
        Samples the run takes (its time series' length).

    Returns
    -------
    dict
        ``memory_bytes`` (resident plus the larger transient), ``parts`` (bytes each) and
        the assumed ``contacts_per_particle`` and ``neighbour_entries_per_particle``.
    """
    import numba

    law = scene.contact_law()
    fr = law.frictional
    n = scene.particles.count
    chunks = threads or numba.config.NUMBA_NUM_THREADS
    phi = scene.protocol.target_phi
    skin = scene.integrator.skin  # in mean diameters
    poly = scene.particles.polydispersity
    reach = 2.0 * (1.0 + 2.0 * poly) + 2.0 * skin  # largest reach over the mean radius
    contacts = 0.5 * DENSE_COORDINATION[fr]
    shell = 0.5 * phi * ((2.0 + 2.0 * skin) ** 3 - 8.0)
    entries = contacts + SHELL_ENRICHMENT * shell
    state = n * (3 * 24 + 16 + (2 * 24 if fr else 0))
    engine = n * (chunks * 24 * (2 if fr else 1) + 8 * (2 if fr else 1) + 24)
    neighbours = n * (8 + entries * (4 + 1 + (24 if fr else 0)))
    # the shared rows of the chunks: (row, chunk) int64 pairs for ~10 % of the rows
    chunking = int(n * 0.15 * 16) if chunks > 1 else 0
    # the last good state (and its springs, by pair) that the protocol keeps
    snapshot = state + (n * contacts * 1.5 * (16 + 24) if fr else 0)
    timeseries = 2 * 16 * n_samples * 32
    resident = state + engine + neighbours + chunking + snapshot + timeseries
    # rebuild: cells (cell (N, 3) int64, flat, members, packed (N, 4), up to 8 N cell starts
    # and their cursors), scratch rows sized from the centres within reach, the new list
    scratch_rows = phi * reach**3 + 4.0
    cells = n * (24 + 8 + 8 + 32 + 2 * 8 * min(8.0, (1.0 / phi) * 4.19 / reach**3 * 8))
    rebuild = cells + n * (scratch_rows * 5 + 8 + 8 + entries * (5 + (24 if fr else 0)))
    # sample: the engine's springs by pair (frictional), a copy of the positions, a list
    # without skin, and ~300 bytes per contact of network arrays and temporaries
    springs_by_pair = n * entries * (1 + 8 + 16 + 16) + n * contacts * 1.5 * 40 if fr else 0
    sample = n * (24 + 130 + contacts * 300) + springs_by_pair
    parts = {
        "particle_state": state,
        "engine_buffers": engine,
        "neighbour_list": neighbours + chunking,
        "last_good_state": snapshot,
        "timeseries": timeseries,
        "transient_rebuild": rebuild,
        "transient_sample": sample,
    }
    return {
        "memory_bytes": int(resident + max(rebuild, sample)),
        "resident_bytes": int(resident),
        "parts": {k: int(v) for k, v in parts.items()},
        "contacts_per_particle": contacts,
        "neighbour_entries_per_particle": entries,
        "chunks": chunks,
        "note": "arrays of the run only; the Python process with numpy, numba and h5py "
        "loaded adds ~150-200 MB of resident memory",
    }


# -- calibration -----------------------------------------------------------------------------
CALIBRATION_SIZES = (128, 1000)
CALIBRATION_VERSION = 3
_FAMILY_SCENE = {
    "frictional": (
        "radius_m = 1e-4\ndensity_kg_per_m3 = 2000.0",
        'law = "hertz_mindlin"\nshear_modulus_Pa = 29e9\npoisson_ratio = 0.2\nfriction = 0.3',
        0.60,
    ),
    "frictionless_hertz": (
        "radius_m = 1e-4\ndensity_kg_per_m3 = 2000.0",
        'law = "hertz_mindlin"\nshear_modulus_Pa = 29e9\npoisson_ratio = 0.2\nfriction = 0.0',
        0.64,
    ),
    "frictionless_power": (
        "radius_m = 1e-6\ndensity_kg_per_m3 = 1000.0",
        'law = "emulsion"\nsurface_tension_N_per_m = 9.8e-3\n'
        f'law_file = "{Path(__file__).parent / "data" / "zhang_makse_2005_eq8.json"}"',
        0.64,
    ),
    "frictionless_linear": (
        "radius_m = 1e-6\ndensity_kg_per_m3 = 1000.0",
        'law = "linear"\nsurface_tension_N_per_m = 9.8e-3',
        0.64,
    ),
}


def calibration_scene_text(family, count, threads, relax_steps=1000, target_phi=None) -> str:
    """A short protocol of ``family``'s paper material: a gas at phi = 0.3 compressed at
    2e-3 D/step to a dense packing, then ``relax_steps`` steps at constant volume (the
    window is longer than the budget, so that it runs them all)."""
    particles, contact, target = _FAMILY_SCENE[family]
    target = target if target_phi is None else target_phi
    return f"""
[particles]
count = {count}
{particles}
[contact]
{contact}
[protocol]
initial_phi = 0.3
target_phi = {target}
compression_rate_diameter_per_step = 2e-3
[protocol.relaxation]
max_steps = {relax_steps}
window_steps = 1000000
[integrator]
time_step_fraction = 0.1
damping = 0.1
max_overlap = 0.3
[run]
seed = 5
sample_interval_steps = 100
checkpoint_interval_steps = 1000
threads = {threads}
"""


# Calls of the engine slower than this many times the median step are left out of a rate:
# on a shared machine a call now and then waits for a core (OpenMP threads wait at every
# step's barrier for a thread that was descheduled); one such call among the few of a
# short calibration made a gas rate 50x too slow. The moderate tail of a busy machine
# (calls at 2-6x the median with two threads on two shared cores) stays in: runs see it.
OUTLIER_FACTOR = 10.0


def _step_s(calls):
    """Mean wall time per step (s) of ``calls`` [(steps, wall s)] without the calls slower
    than :data:`OUTLIER_FACTOR` x the median step; the plain mean; and the plain mean over
    the median, a measure of the contention during the calls."""
    if not calls:
        return math.nan, math.nan, math.nan
    per_step = np.array([w / k for k, w in calls])
    median = float(np.median(per_step))
    keep = [c for c, x in zip(calls, per_step) if x <= OUTLIER_FACTOR * median]
    mean = sum(w for _, w in calls) / sum(k for k, _ in calls)
    kept = sum(w for _, w in keep) / sum(k for k, _ in keep)
    return kept, mean, mean / median


def _timed_run(scene, write_to=None):
    """Run ``scene`` with its engine's steps timed call by call, by phase (the gas below
    :data:`GAS_PHI`, the dense packing beyond it and the relaxation); returns the costs.

    With ``write_to`` (a path) the run writes its checkpoints there as ``dem run`` does,
    each write timed, and ``wall_s`` is the run's whole wall time: the costs are then the
    run's own. Without, three writes of the final state are timed after the run.
    """
    from . import io
    from .protocol import Run

    t0 = time.perf_counter()
    run = Run.start(scene)
    start_s = time.perf_counter() - t0
    engine = run.engine
    advance = engine.advance
    calls = {"gas": [], "dense": [], "relax": []}
    writes = []
    volume = 4.0 / 3.0 * math.pi * float(np.sum(run.state.radius**3))

    def timed(n_steps, box_step=0.0):
        s = run.state
        if s.stage != "compress":
            phase = "relax"  # a fixed box: few neighbour-list rebuilds
        else:
            phase = "gas" if volume / s.box_length**3 < GAS_PHI else "dense"
        a = time.perf_counter()
        advance(n_steps, box_step)
        calls[phase].append((n_steps, time.perf_counter() - a))

    def writer(r):
        a = time.perf_counter()
        io.write_run(write_to, r)
        writes.append(time.perf_counter() - a)

    engine.advance = timed
    a = time.perf_counter()
    run.execute(writer=writer if write_to is not None else None, progress=False)
    execute_s = time.perf_counter() - a
    wall_s = time.perf_counter() - t0
    samples = len(run.timeseries["step"])
    in_run_writes = sum(writes)
    if write_to is None:
        with tempfile.TemporaryDirectory() as tmp:
            for _ in range(3):
                a = time.perf_counter()
                io.write_run(Path(tmp) / "calibration.h5", run)
                writes.append(time.perf_counter() - a)
    gas_step, gas_mean, gas_spread = _step_s(calls["gas"])
    dense_step, dense_mean, dense_spread = _step_s(calls["dense"])
    relax_step, relax_mean, relax_spread = _step_s(calls["relax"])
    stepping = sum(w for c in calls.values() for _, w in c)
    return {
        "n_particles": run.state.n_particles,
        "wall_s": wall_s,
        "start_s": start_s,
        "gas_steps": sum(k for k, _ in calls["gas"]),
        "gas_step_s": gas_step,
        "dense_steps": sum(k for k, _ in calls["dense"]),
        "dense_step_s": dense_step,
        "gas_step_mean_s": gas_mean,
        "dense_step_mean_s": dense_mean,
        "relax_steps": sum(k for k, _ in calls["relax"]),
        "relax_step_s": relax_step,
        "relax_step_mean_s": relax_mean,
        "mean_over_median": float(np.nanmax([gas_spread, dense_spread, relax_spread])),
        "samples": samples,
        # measurements, checks, the copy of the last good state, the verdict
        "per_sample_s": max(0.0, execute_s - stepping - in_run_writes) / samples,
        "write_s": min(writes) if write_to is None else float(np.mean(writes)),
        "rebuilds": engine.n_rebuilds,
    }


def own_costs(measured: dict) -> dict:
    """A calibration made of one run's own measured costs (:func:`_timed_run` with
    ``write_to``), valid at that run's N: for checking a forecast against its run on a
    machine whose load changes from minute to minute."""
    dense = measured["dense_step_mean_s"]
    gas = measured["gas_step_mean_s"] if measured["gas_steps"] else dense
    relax = measured["relax_step_mean_s"] if measured["relax_steps"] else dense
    return {
        # plain means: the run's wall time holds every call, slow ones included
        "gas_step": [gas, 0.0],
        "dense_step": [dense, 0.0],
        "relax_step": [relax, 0.0],
        "sample": [measured["per_sample_s"], 0.0],
        "write": [measured["write_s"], 0.0],
        "start": [measured["start_s"], 0.0],
        "startup_s": 0.0,
        "mean_over_median": measured["mean_over_median"],
        "measured": "the run's own",
    }


def _line(x0, y0, x1, y1):
    """(intercept, slope) through two points, both clipped at 0."""
    slope = max(0.0, (y1 - y0) / (x1 - x0))
    return max(0.0, y0 - slope * x0), slope


def _startup_s(family, threads) -> float:
    """Wall time of a fresh process that imports dem and runs 20 steps of 64 particles of
    ``family``: interpreter, imports, loading the cached kernels, one checkpoint."""
    text = calibration_scene_text(family, 64, threads, relax_steps=0, target_phi=0.302)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "s.toml").write_text(text)
        code = (
            "import sys\nfrom dem.cli import main\n"
            "sys.exit(main(['run', 's.toml', '-o', 'o.h5', '-q']))\n"
        )
        import numba

        env = dict(os.environ)
        # the child imports this checkout's dem, installed or not, and loads the kernels
        # this process compiled (JAMMING_CACHE may point elsewhere, e.g. in tests)
        env["NUMBA_CACHE_DIR"] = str(Path(numba.config.CACHE_DIR).parent)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")]
        )
        a = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", code], cwd=tmp, env=env, capture_output=True, check=True
        )
        return time.perf_counter() - a


def calibrate(family, threads, startup=True) -> dict:
    """Measure this machine's costs for ``family`` at ``threads`` (a few seconds).

    Runs the calibration protocol (:func:`calibration_scene_text`) at two sizes,
    :data:`CALIBRATION_SIZES`, timing the engine's steps in the gas (phi < :data:`GAS_PHI`),
    in the dense compression (with its neighbour-list rebuilds) and in the relaxation at
    fixed box (1000 steps, the figure every relaxation forecast uses), the per-sample work of
    the protocol (measurements, checks, the copy of the last good state, the verdict), one
    checkpoint write and the placement of the gas; each cost is a line a + b N through the
    two sizes. A fresh process running a tiny scene gives the start-up time (unless
    ``startup`` is false: then 0, for forecasts of runs in a process that has its kernels).

    Returns
    -------
    dict
        Per cost ``[a (s), b (s per particle)]``: ``gas_step``, ``dense_step``,
        ``relax_step``, ``sample``, ``write``, ``start``; ``startup_s``; the measured points;
        the load average and time of the calibration.
    """
    # warm the kernels (loading them from the cache is start-up time, not step time)
    _timed_run(parse_scene(calibration_scene_text(family, 64, threads, relax_steps=50)))
    small, large = (
        _timed_run(parse_scene(calibration_scene_text(family, n, threads)))
        for n in CALIBRATION_SIZES
    )
    n0, n1 = small["n_particles"], large["n_particles"]
    out = {"family": family, "threads": threads, "points": [small, large]}
    for key, value in (
        ("gas_step", lambda m: m["gas_step_s"]),
        ("dense_step", lambda m: m["dense_step_s"]),
        ("relax_step", lambda m: m["relax_step_s"]),
        ("sample", lambda m: m["per_sample_s"]),
        ("write", lambda m: m["write_s"]),
        ("start", lambda m: m["start_s"]),
    ):
        out[key] = list(_line(n0, value(small), n1, value(large)))
    out["mean_over_median"] = max(small["mean_over_median"], large["mean_over_median"])
    out["startup_s"] = _startup_s(family, threads) if startup else 0.0
    out["load_average"] = os.getloadavg()[0]
    out["measured"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return out


def _kernel_digest() -> str:
    """The digest of the kernel sources (the name of their numba cache directory)."""
    import numba

    from . import _kernels  # noqa: F401  (sets numba.config.CACHE_DIR)

    return Path(numba.config.CACHE_DIR).name


def cache_path() -> Path:
    from .bench import cache_dir

    return cache_dir() / "plan_rates.json"


def calibration_key(family, threads) -> str:
    return (
        f"{cpu_model()}|cores={os.cpu_count()}|threads={threads}|dem={__version__}|"
        f"{_kernel_digest()}|v{CALIBRATION_VERSION}|{family}"
    )


def rates(family, threads, recalibrate=False) -> tuple[dict, str]:
    """This machine's measured costs for ``family`` at ``threads``, and where they came from
    (``"cache"`` with the file, or ``"measured now"``)."""
    path = cache_path()
    key = calibration_key(family, threads)
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        cached = {}
    if not recalibrate and key in cached:
        return cached[key], f"cache {path} (measured {cached[key]['measured']})"
    entry = calibrate(family, threads)
    try:  # another plan may have written meanwhile: keep its entries
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        cached = {}
    cached[key] = entry
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(cached, indent=1))
    os.replace(tmp, path)
    return entry, f"measured now ({entry['measured']}), cached in {path}"


def _cost(line, n):
    a, b = line
    return a + b * n


# -- the forecast ----------------------------------------------------------------------------
def _typical_phi_c(law):
    if not law.frictional:
        return TYPICAL_PHI_C["frictionless"]
    if math.isinf(law.friction):
        return TYPICAL_PHI_C["mu_inf"]
    if law.friction >= 0.3:
        return TYPICAL_PHI_C["mu_0.3_and_above"]
    return None


#: the measured trade tables (``dem trade``'s trade.csv of the bundled grids, copied from
#: docs/measurements/dem_trade.csv and dem_trade_emulsion.csv): the knob values whose
#: answers' errors are measured
TRADE_TABLES = tuple(
    Path(__file__).parent / "data" / "trades" / f"{grid}_measured.csv"
    for grid in ("default", "emulsion")
)
#: (table, field, the trade table's column) of the knobs compared with it
TRADE_KNOBS = (
    ("particles", "count", "n_particles"),
    ("protocol", "compression_rate_diameter_per_step", "compression_rate_diameter_per_step"),
    ("protocol.relaxation", "max_steps", "relaxation_max_steps"),
    ("protocol.relaxation", "window_steps", "relaxation_window_steps"),
    ("protocol.relaxation", "pressure_tolerance", "relaxation_pressure_tolerance"),
    ("integrator", "time_step_fraction", "time_step_fraction"),
)


def outside_trade_table(scene: Scene, tables=TRADE_TABLES) -> list[str]:
    """One line for every knob of ``scene`` outside the range of the measured trade points of
    its law family (same law, friction zero or not); one line if the family has none."""
    import pandas as pd

    tables = [Path(t) for t in tables if Path(t).exists()]
    if not tables:
        return []
    points = pd.concat([pd.read_csv(t) for t in tables], ignore_index=True)
    c = scene.contact
    frictional = c.law == "hertz_mindlin" and c.friction != 0.0
    family = points[(points["law"] == c.law) & ((points["friction"] != 0.0) == frictional)]
    family = family[family["relaxation_method"] == scene.protocol.relaxation.method]
    what = f"{c.law}" + (f", mu = {c.friction:g}" if c.law == "hertz_mindlin" else "")
    source = "dem trade " + ", ".join(t.name for t in tables)
    if family.empty:
        return [
            f"the trade table ({source}) has no point of this law ({what}) and relaxation "
            f"method ({scene.protocol.relaxation.method}): the error of its answers against a "
            "reference is not measured"
        ]
    values = _knob_values(scene)
    out = []
    for name, key, column in TRADE_KNOBS:
        v, lo, hi = values[(name, key)], family[column].min(), family[column].max()
        # a relative margin: 1e-5 and 1.0000001e-5 are one rate
        if not lo * (1 - 1e-9) <= v <= hi * (1 + 1e-9):
            out.append(
                f"[{name}] {key} = {v:g} lies outside the trade table's points [{lo:g}, "
                f"{hi:g}] ({source}, {what}): the error of the answers there is not measured"
            )
    return out


def _knob_values(scene: Scene) -> dict:
    """The knobs of :data:`COVERED_REGION` and :data:`TRADE_KNOBS`, by (table, field)."""
    p, rx, ig = scene.protocol, scene.protocol.relaxation, scene.integrator
    return {
        ("particles", "count"): scene.particles.count,
        ("protocol", "compression_rate_diameter_per_step"): p.compression_rate_diameter_per_step,
        ("protocol", "gas_compression_rate_diameter_per_step"): (
            p.gas_compression_rate_diameter_per_step
        ),
        ("protocol", "target_phi"): p.target_phi,
        ("protocol.relaxation", "max_steps"): rx.max_steps,
        ("protocol.relaxation", "window_steps"): rx.window_steps,
        ("protocol.relaxation", "pressure_tolerance"): rx.pressure_tolerance,
        ("integrator", "time_step_fraction"): ig.time_step_fraction,
        ("integrator", "skin"): ig.skin,
        ("integrator", "damping"): ig.damping,
        ("integrator", "max_overlap"): ig.max_overlap,
    }


def outside_covered_region(scene: Scene) -> list[str]:
    """One line for every knob of ``scene`` outside :data:`COVERED_REGION`."""
    values = _knob_values(scene)
    out = []
    for table, key, lo, hi, where in COVERED_REGION:
        v = values[(table, key)]
        if v is not None and not lo <= v <= hi:
            out.append(
                f"[{table}] {key} = {v:g} lies outside the measured region [{lo:g}, {hi:g}] "
                f"({where}): speed and accuracy there are not measured"
            )
    return out


def knob_warnings(scene: Scene) -> list[str]:
    """:func:`outside_covered_region` and :func:`outside_trade_table`."""
    return outside_covered_region(scene) + outside_trade_table(scene)


def plan_scene(
    scene: Scene,
    threads=None,
    recalibrate=False,
    calibration=None,
    relaxation="expected",
    radii_and_box=None,
) -> dict:
    """The forecast of a ``dem run`` of ``scene``: model, steps, memory and wall time.

    Parameters
    ----------
    scene : Scene
    threads : int, optional
        Threads of the run (default: the scene's [run] threads; 0: all cores).
    recalibrate : bool
        Measure this machine's rates anew instead of reading the cache.
    calibration : dict, optional
        Costs from :func:`calibrate` to use instead of the cache.
    relaxation : {"expected", "max", "min"}
        Which relaxation length ``forecast_wall_s`` assumes.
    radii_and_box : tuple, optional
        ``(radius (N,) m, initial box length m)`` of the scene's gas, when known (the
        packings of a study series share their compression's).

    Returns
    -------
    dict
        JSON-ready: ``forecast_wall_s`` (s), ``forecast_wall_s_min`` / ``_max`` (the
        relaxation's range), ``memory_bytes``, ``model``, ``stages``, ``memory``,
        ``calibration_source``, ``warnings``.
    """
    import numba

    threads = scene.run.threads if threads is None else threads
    running = min(threads or numba.config.NUMBA_NUM_THREADS, numba.config.NUMBA_NUM_THREADS)
    law = scene.contact_law()
    family = law_family(law)
    radius, box = radii_and_box if radii_and_box is not None else _radii_and_box(scene)
    steps = stage_steps(scene, radius, box)
    if calibration is None:
        calibration, source = rates(family, running, recalibrate)
    else:
        source = f"given ({calibration.get('measured', '?')})"
    n = scene.particles.count
    c, rx = steps["compression"], steps["relaxation"]
    gas_step = _cost(calibration["gas_step"], n)
    dense_step = _cost(calibration["dense_step"], n)
    relax_step = _cost(calibration["relax_step"], n)
    sample = _cost(calibration["sample"], n)
    write = _cost(calibration["write"], n)
    start = calibration["startup_s"] + _cost(calibration["start"], n)
    compression_s = (
        c["gas_steps"] * gas_step + c["dense_steps"] * dense_step + c["samples"] * sample
    )
    warnings = knob_warnings(scene)
    phi_c = _typical_phi_c(law)
    if rx["near_phi_c"]:
        windows = rx["expected_windows"]
        mean = "its whole budget" if windows is None else f"{windows:g} windows"
        warnings.append(
            f"target_phi = {scene.protocol.target_phi:g} lies within {NEAR_PHI_C:g} of this "
            f"law's typical phi_c ~ {phi_c:g}: the relaxation slows down critically and may "
            f"use its whole budget ({rx['steps_max']} steps; the forecast takes the mean "
            f"measured at this distance, {mean})"
        )

    def total(which):
        relax_steps = rx[f"steps_{which}"]
        samples = relaxation_samples(c["steps"], steps["sample_interval_steps"], relax_steps)
        relax_s = relax_steps * relax_step + samples * sample
        end = c["steps"] + relax_steps
        writes = end // steps["checkpoint_interval_steps"] + 1
        return relax_s, writes, start + compression_s + relax_s + writes * write, relax_steps

    relax_s, writes, wall, relax_steps = total(relaxation)
    times = timing_of(scene, radius)
    memory = memory_forecast(scene, threads, c["samples"] + rx["samples_expected"])
    spread = calibration.get("mean_over_median", 1.0)
    if spread > 1.5:
        warnings.append(
            f"the rates were measured under contention (mean step {spread:.1f} x the median): "
            "the forecast is uncertain by as much"
        )
    load_now = os.getloadavg()[0]
    load_then = calibration.get("load_average", math.nan)
    if math.isfinite(load_then) and abs(load_now - load_then) > 1.0:
        warnings.append(
            f"the load average is {load_now:.1f} now and was {load_then:.1f} when the rates "
            "were measured: other processes share the cores differently (--recalibrate)"
        )
    cores = os.cpu_count() or 1
    if running > 1 and load_now >= cores:
        # measured here: 128 particles, two threads on two cores shared with two other
        # jobs, 110 us per step (median) against 23 us on one thread
        warnings.append(
            f"{running} threads while the load average ({load_now:.1f}) fills the {cores} "
            "cores: every step waits at its barrier for a descheduled thread; one thread "
            "may run faster (NUMBA_NUM_THREADS=1 runs the scene's chunks, so its numbers, "
            "on one thread)"
        )
    return {
        "kind": "scene",
        "source": scene.source,
        "n_particles": n,
        "threads": running,
        "forecast_wall_s": wall,
        "forecast_wall_s_min": total("min")[2],
        "forecast_wall_s_max": total("max")[2],
        "memory_bytes": memory["memory_bytes"],
        "model": model_of(scene),
        "time_step_s": times["time_step_s"],
        "contact_time_s": times["contact_time_s"],
        "stages": {
            "start": {"wall_s": start, "startup_s": calibration["startup_s"]},
            "compression": {**c, "wall_s": compression_s},
            "relaxation": {
                **rx,
                "forecast_uses": relaxation,
                "steps_forecast": relax_steps,
                "wall_s": relax_s,
            },
            "checkpoints": {"writes": writes, "wall_s": writes * write},
        },
        "memory": memory,
        "calibration_source": source,
        "calibration": {
            k: calibration[k]
            for k in ("gas_step", "dense_step", "relax_step", "sample", "write", "start")
        },
        "rates_particle_steps_per_s": {
            "gas": n / gas_step,
            "dense": n / dense_step,
            "relaxation": n / relax_step,
        },
        "warnings": warnings,
    }


def timing_of(scene: Scene, radius) -> dict:
    """Contact time and time step (s) of ``scene`` for particles of ``radius`` (m)."""
    from .engine import at_rest

    state = at_rest(
        np.zeros((len(radius), 3)), radius, scene.particles.density_kg_per_m3, 1.0, False
    )
    t = timing(scene, state)
    return {"contact_time_s": t.contact_time_s, "time_step_s": t.time_step_s}


# -- studies ---------------------------------------------------------------------------------
def _study_jobs(study, series, recalibrate, calibrations, threads_per_worker):
    """The forecast of one series: its batches of jobs (wall s each, run one batch after
    another as :class:`dem.study.runner.SeriesDriver` yields them) and its packings."""
    law_file = _law_file_of(series)

    def scene(phi=None, compress_only=False):
        where = f"series {series.key}" + (f" at phi = {phi:.5f}" if phi else "")
        text = series.scene_toml(phi, law_file, compress_only=compress_only)
        return parse_scene(text, source=where, base_dir=series.base_dir)

    base = scene()
    law = base.contact_law()
    family = law_family(law)
    threads = base.run.threads or threads_per_worker
    running = min(threads, threads_per_worker)
    if (family, running) not in calibrations:
        calibrations[(family, running)] = rates(family, running, recalibrate)
    calibration, source = calibrations[(family, running)]
    n = base.particles.count
    # start-up (interpreter, imports, kernels) is paid once per worker, not per job
    startup = calibration["startup_s"]
    gas = _radii_and_box(base)  # the same seed and particles for every packing of the series
    compression = plan_scene(
        scene(compress_only=True), threads, calibration=calibration, radii_and_box=gas
    )
    # compress_job copies the run file into path/ at every checkpoint: a second write each
    compression_s = (
        compression["forecast_wall_s"] - startup + compression["stages"]["checkpoints"]["wall_s"]
    )
    # a packing resumes from the last stored state before its own last step: on average
    # half a checkpoint interval of dense compression before its relaxation
    resumed_s = _cost(calibration["start"], n) + 0.5 * base.run.checkpoint_interval_steps * _cost(
        calibration["dense_step"], n
    )
    write_s = _cost(calibration["write"], n)

    def packing(phi):
        p = plan_scene(scene(phi), threads, calibration=calibration, radii_and_box=gas)
        rx = p["stages"]["relaxation"]
        writes = rx["steps_forecast"] // base.run.checkpoint_interval_steps + 1
        return resumed_s + rx["wall_s"] + writes * write_s, rx["steps_forecast"]

    batches, roles, relaxation_steps = [[compression_s]], {}, 0
    for batch in _driver_batches(study, series, law_file, law):
        costs = [packing(phi) for phi, _ in batch]
        batches.append([wall for wall, _ in costs])
        relaxation_steps += sum(steps for _, steps in costs)
        for _, role in batch:
            roles[role] = roles.get(role, 0) + 1
    return {
        "series": series.key,
        "law": law.name,
        "family": family,
        "threads": running,
        "startup_s": startup,
        "batch_wall_s": batches,
        "packings": sum(roles.values()),
        "roles": roles,
        "compression_steps": compression["stages"]["compression"]["steps"],
        "relaxation_steps": relaxation_steps,
        "work_s": sum(sum(b) for b in batches),
        "memory_bytes": compression["memory_bytes"],
        "calibration_source": source,
        # the series' own scene: the compress-only one has no relaxation (max_steps = 0)
        "warnings": knob_warnings(base),
    }


def _driver_batches(study, series, law_file, law):
    """The batches of (phi, role) that the study's own series driver
    (:class:`dem.study.runner.SeriesDriver`) asks for when every packing ends as a model of
    the measured studies says: phi_c at the law's typical value, undecided within
    :data:`UNDECIDED_HALF_WIDTH` of it, the compression's onset at
    :data:`ONSET_FROM_PHI_C` from it."""
    from .study.runner import SeriesDriver

    phi_c = _typical_phi_c(law) or TYPICAL_PHI_C["mu_0.3_and_above"]
    driver = SeriesDriver(study, series, Path(tempfile.gettempdir()), law_file)
    jobs = driver.jobs()
    next(jobs)  # the compression
    summary = {
        "onset_phi": phi_c + ONSET_FROM_PHI_C[law.frictional],
        "path_states": [(0, None)],
        "phi_reached": series.phi_max,
    }
    batches = []
    try:
        batch = jobs.send([summary])
        while True:
            specs = [(job.spec["target_phi"], job.spec["role"]) for job in batch]
            batches.append(specs)
            rows = []
            for phi, _ in specs:
                d = phi - phi_c
                verdict = (
                    "undecided"
                    if abs(d) < UNDECIDED_HALF_WIDTH
                    else ("jammed" if d > 0 else "unjammed")
                )
                rows.append({"target_phi": phi, "phi": phi, "verdict": verdict})
            batch = jobs.send(rows)
    except StopIteration:
        pass
    return batches


def _law_file_of(series):
    if series.law_file_fitted:
        return str(Path(__file__).parent / "data" / "zhang_makse_2005_eq8.json")
    return None


def schedule(series_batches, workers) -> float:
    """Makespan (s) of series whose batches run one after another, each batch's jobs in
    parallel, on ``workers`` slots, the earliest series first (as dem.study.runner does)."""
    import heapq

    free = [0.0] * workers  # when each slot frees
    heapq.heapify(free)
    ready = [(0.0, k, 0) for k in range(len(series_batches))]  # (time, series, batch)
    end = 0.0
    while ready:
        ready.sort()
        t, k, b = ready.pop(0)
        jobs = series_batches[k][b]
        finish = t
        for w in sorted(jobs, reverse=True):
            slot = heapq.heappop(free)
            done = max(slot, t) + w
            heapq.heappush(free, done)
            finish = max(finish, done)
        end = max(end, finish)
        if b + 1 < len(series_batches[k]):
            ready.append((finish, k, b + 1))
    return end


def plan_study(study, workers=None, recalibrate=False) -> dict:
    """The forecast of a ``dem study``: the sum over its runs and the wall time on
    ``workers`` local processes (default: all cores, as ``dem study``).

    The packings of an auto series are estimated, not known: the study's own series driver
    decides them against a model of their outcomes (:func:`_driver_batches`), and each
    relaxes for the mean length measured at its distance from phi_c
    (:data:`RELAXATION_WINDOWS`). Over the 32 measured trade studies the forecast steps
    are 0.60-1.64x those the packings took (median 0.98; before, 1.4-4x and 22x for FIRE);
    on the tiny study of the fixtures, not among them, 439 300 forecast against 437 641.
    The makespan schedules the batches of the series on the workers, the earliest series
    first, much as :func:`dem.study.runner.run_study` does (a batch is handed out whole
    when it is ready), plus one start-up per worker.
    """
    cores = os.cpu_count() or 1
    workers = workers or cores
    threads_per_worker = max(1, cores // workers)
    calibrations: dict = {}
    rows = [
        _study_jobs(study, s, recalibrate, calibrations, threads_per_worker) for s in study.series
    ]
    startup = max(r["startup_s"] for r in rows)
    wall = startup + schedule([r["batch_wall_s"] for r in rows], workers)
    warnings = []
    for r in rows:
        warnings += [f"{r['series']}: {w}" for w in r["warnings"]]
    if any(s.law_file_fitted for s in study.series):
        warnings.append(
            "the law is fitted from the study's stack first (emulsion-fit fit): not forecast; "
            "its exponent is taken as the paper's (Eq. 8)"
        )
    return {
        "kind": "study",
        "source": study.source,
        "workers": workers,
        "threads_per_worker": threads_per_worker,
        "forecast_wall_s": wall,
        "forecast_work_s": sum(r["work_s"] for r in rows) + workers * startup,
        # each worker holds one job at a time
        "memory_bytes": workers * max(r["memory_bytes"] for r in rows),
        "runs": sum(1 + r["packings"] for r in rows),
        "series": rows,
        "calibration_source": sorted({r["calibration_source"] for r in rows}),
        "warnings": warnings,
    }


# -- text ------------------------------------------------------------------------------------
def _duration(s):
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    if s < 172800:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def _bytes(b):
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= scale:
            return f"{b / scale:.1f} {unit}"
    return f"{b} B"


def format_plan(p: dict) -> str:
    """The plan as ``dem plan`` prints it."""
    lines = []
    if p["kind"] == "scene":
        m, s = p["model"], p["stages"]
        c, rx = s["compression"], s["relaxation"]
        lines += [
            f"dem plan {p['source']}: {p['n_particles']} particles, {p['threads']} threads",
            f"  law              {m['law']}, normal force kernel {m['normal_force_kernel']}",
            "  rotations        "
            + (
                "yes: spins, torques, tangential springs carried across rebuilds"
                if m["rotations"]
                else "no (frictionless: no spins, no torques, no tangential springs)"
            ),
            f"  Coulomb          {m['coulomb_cap']}",
        ]
        lines += [f"  note             {x}" for x in m["notes"]]
        lines += [
            f"  time step        {p['time_step_s']:.3g} s "
            f"({p['contact_time_s']:.3g} s contact time)",
            f"  compression      {c['steps']} steps ({c['gas_steps']} in the gas below phi = "
            f"{GAS_PHI}, {c['dense_steps']} dense), {c['samples']} samples: "
            f"{_duration(c['wall_s'])}",
            f"  relaxation       {rx['steps_min']} to {rx['steps_max']} steps (first verdict "
            f"possible to budget; window {rx['window_steps']}), forecast {rx['steps_forecast']}: "
            f"{_duration(rx['wall_s'])}",
            f"  start, writes    {_duration(s['start']['wall_s'])} start-up, "
            f"{s['checkpoints']['writes']} checkpoint writes "
            f"{_duration(s['checkpoints']['wall_s'])}",
            f"  memory           {_bytes(p['memory_bytes'])} of arrays (resident "
            f"{_bytes(p['memory']['resident_bytes'])}, plus the larger transient)",
            f"  wall time        {_duration(p['forecast_wall_s'])} (range "
            f"{_duration(p['forecast_wall_s_min'])} to {_duration(p['forecast_wall_s_max'])})",
            f"  rates            {p['rates_particle_steps_per_s']['gas']:.3g} particle-steps/s "
            f"in the gas, {p['rates_particle_steps_per_s']['dense']:.3g} dense, "
            f"{p['rates_particle_steps_per_s']['relaxation']:.3g} relaxing",
            f"  calibration      {p['calibration_source']}",
        ]
    else:
        lines.append(
            f"dem plan {p['source']}: {len(p['series'])} series, about {p['runs']} runs, "
            f"{p['workers']} workers x {p['threads_per_worker']} threads"
        )
        for r in p["series"]:
            roles = ", ".join(f"{v} {k}" for k, v in r["roles"].items() if v)
            lines.append(
                f"  {r['series']:40s} {r['law']:14s} compression {r['compression_steps']} "
                f"steps, ~{r['packings']} packings ({roles}): {_duration(r['work_s'])} of one "
                "worker"
            )
        lines += [
            f"  memory           {_bytes(p['memory_bytes'])} of arrays over the workers",
            f"  wall time        {_duration(p['forecast_wall_s'])} on {p['workers']} workers "
            f"({_duration(p['forecast_work_s'])} of work)",
            f"  calibration      {'; '.join(p['calibration_source'])}",
        ]
    lines += [f"  warning: {w}" for w in p["warnings"]]
    return "\n".join(lines)


def load_plan_input(path):
    """A scene or a study from a TOML file (a study has [study] or [[series]] tables)."""
    import tomllib

    from .scene import load_scene
    from .study.studyfile import load_study

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise SceneError(f"{path}: not valid TOML ({err})") from None
    if "study" in data or "series" in data:
        return load_study(path)
    return load_scene(path)
