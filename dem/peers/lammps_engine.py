"""LAMMPS as an engine for a scene: the deck (``dem export-lammps``), the run (``dem run
--engine lammps``) and the reading of its results into our run file.

The deck runs our protocol (``dem/protocol.py``) in LAMMPS, ``units si``:

* the same random gas: :func:`dem.protocol.initial_state` written as a data file;
* the contact law as a LAMMPS pair style, exact where LAMMPS has it
  (``pair_style granular``: Hertz normal with the incremental Mindlin spring and the Coulomb
  cap, or Hooke for the linear law), tabulated where it does not (the emulsion law of a
  monodisperse scene as ``pair_style table``, with the table's error stated); anything else
  is refused (:class:`LammpsUnsupported`);
* the compression plan of :func:`dem.protocol.compression_plan`, block by block, each block a
  ``fix deform ... final 0 L`` over a ``run``: the box side is linear in the step within a
  segment, as in our plan;
* the constant-volume relaxation in windows of ``window_steps``, judged at the end of each
  window by the scene's pressure trend and unbalanced force (and torque) ratios;
* the damping -gamma m v of ``dem/_kernels/integrate.py`` as a drag force;
* checkpoints (``write_restart``) after every block and window, from which the same deck
  resumes (``-var resume 1``) with the tangential history intact.

Where LAMMPS differs from our engine, the deck's header says so (see ``docs/lammps.md``).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..engine import State
from ..packing import volume_fraction
from ..protocol import TIMESERIES_UNITS, Run, compression_plan, initial_state, timing
from ..scene import Scene, SceneError
from .lammps import (
    LAMMPS_MAX_XMU,
    _tail,
    find_lammps,
    granular_pair_coeff,
    lammps_version,
    launch,
    power_table_grid,
    write_data_file,
    write_power_table,
)

__all__ = [
    "Deck",
    "LammpsUnsupported",
    "LammpsRunError",
    "export_deck",
    "power_table_error",
    "run_deck",
    "read_run",
    "run_scene",
]

DECK_FILE = "in.lammps"
DATA_FILE = "data.lmp"
TABLE_FILE = "power.table"
SERIES_FILE = "series.txt"
FINAL_DUMP = "final.dump"
CONTACTS_DUMP = "contacts.dump"
CHECKPOINT_LABEL = "checkpoint.label"
MANIFEST = "deck.json"
LOG_FILE = "log.lammps"

# Table of the emulsion law: points on a grid uniform in r^2 over xi in [0, max_overlap R].
# 50 000 points (4 MB) give a relative error of 1.6e-7 (max_overlap = 0.1) and 5.9e-7
# (0.2) for xi >= 1e-3 R, n = 1.282; 20 000 gave 1.0e-6 and 3.7e-6 (power_table_error
# measures it for each deck).
TABLE_POINTS = 50000
# Any nonzero seed: the Langevin drag runs at T = 0, where its random force is exactly 0.
LANGEVIN_SEED = 48271
# the columns fix print writes into series.txt, with their units
SERIES_COLUMNS = {
    "step": "1",
    "time_s": "s",
    "box_length_m": "m",
    "pressure_Pa": "Pa (virial of the contact forces)",
    "translational_kinetic_energy_J": "J",
    "rotational_kinetic_energy_J": "J",
    "n_contacts": "1",
    "n_floaters": "1",
    "unbalanced_force_ratio": "1 (mean |net force| on non-floaters / mean normal force)",
    "unbalanced_torque_ratio": "1 (mean |net torque| / (mean normal force x mean radius))",
    "stage": "0 = compress, 1 = relax",
}


class LammpsUnsupported(SceneError):
    """The scene asks for something LAMMPS cannot run as our engine does."""


class LammpsRunError(RuntimeError):
    """LAMMPS is missing, failed, or left files the reader cannot use."""


@dataclass(frozen=True)
class Deck:
    """A LAMMPS deck written for a scene by :func:`export_deck`.

    Attributes
    ----------
    directory : Path
        Holds ``in.lammps``, ``data.lmp`` (and ``power.table``) and ``deck.json``.
    notes : tuple of str
        What the user must be told: substitutions (mu = inf, tabulation) and differences
        from our engine. Also written as comments at the head of the deck.
    table_error : dict or None
        :func:`power_table_error` of the tabulated law, None when no table is used.
    n_compress_steps : int
        Steps of the compression stage (as :attr:`dem.protocol.Run.n_compress`).
    time_step_s, contact_time_s, damping_rate_per_s, skin_m : float
        From :func:`dem.protocol.timing`.
    initial_box_length_m : float
        Side of the gas' box, m.
    frictional : bool
        The deck stores tangential history (and dumps it at the end).
    pair_lines : tuple of str
        The deck's pair style, coefficients and integrator lines.
    """

    directory: Path
    notes: tuple[str, ...]
    table_error: dict | None
    n_compress_steps: int
    time_step_s: float
    contact_time_s: float
    damping_rate_per_s: float
    skin_m: float
    initial_box_length_m: float
    frictional: bool
    pair_lines: tuple[str, ...] = field(default=())

    @property
    def text(self) -> str:
        return (self.directory / DECK_FILE).read_text()


# -- the contact law ------------------------------------------------------------------------


def _monodisperse(scene: Scene) -> bool:
    p = scene.particles
    return p.distribution == "monodisperse" or p.polydispersity == 0.0


def _pair_lines(scene: Scene, directory: Path, radius) -> tuple[list[str], list[str], dict | None]:
    """(pair style and integrator lines, notes, table error) of the scene's contact law."""
    c, law = scene.contact, scene.contact_law()
    notes: list[str] = []
    if c.law == "hertz_mindlin":
        if law.frictional:
            if math.isinf(c.friction):
                notes.append(
                    f'friction = "inf" runs as xmu = {LAMMPS_MAX_XMU:g}, the largest mu LAMMPS '
                    "accepts: the Coulomb cap then binds only where |F_t| > 1e4 F_n"
                )
            notes.append(
                "tangential: LAMMPS takes the slip velocity of the contact point with lever "
                "arms R_i, R_j and the torque with R_i - xi, R_j - xi; our engine uses R - xi "
                "for both (angular momentum exact): spins and springs differ by O(xi/R)"
            )
        lines = [
            "pair_style granular",
            granular_pair_coeff(c.shear_modulus_Pa, c.poisson_ratio, c.friction),
            "fix integrate all nve/sphere",
        ]
        return lines, notes, None
    if c.law == "linear":
        # f = 4 pi sigma xi = kn delta with delta = 2 xi: kn = 2 pi sigma, exact
        kn = 2.0 * math.pi * c.surface_tension_N_per_m
        lines = [
            "pair_style granular",
            f"pair_coeff * * hooke {kn!r} 0.0 tangential linear_nohistory 0.0 0.0 "
            "damping viscoelastic",
            "fix integrate all nve/sphere",
        ]
        return lines, notes, None
    # the emulsion law F = K (R xi)^(n-1) xi has no LAMMPS pair style: a table of F(r)
    if not _monodisperse(scene):
        raise LammpsUnsupported(
            f"{scene.source}: [particles] polydispersity = {scene.particles.polydispersity:g}: "
            "LAMMPS cannot run the emulsion law for unequal radii (pair_style table is a "
            "function of the distance only, one table per type pair); allowed: 0 "
            "(monodisperse), or run it with --engine dem"
        )
    big_r = float(radius[0])
    max_overlap = scene.integrator.max_overlap
    write_power_table(
        directory / TABLE_FILE,
        big_r,
        law.prefactor,
        law.exponent,
        n_points=TABLE_POINTS,
        max_overlap=max_overlap,
    )
    error = power_table_error(big_r, law.prefactor, law.exponent, TABLE_POINTS, max_overlap)
    notes.append(
        f"emulsion law F = K (R xi)^(n-1) xi (K = {law.prefactor:.6g} N m^(1-2n), n = "
        f"{law.exponent:.6g}) runs as pair_style table linear {TABLE_POINTS} over xi <= "
        f"{max_overlap:g} R; its relative error against the law is at most "
        f"{error['max_relative_error_xi_ge_1e-3R']:.2e} for xi >= 1e-3 R, "
        f"{error['max_relative_error_xi_ge_1e-2R']:.2e} for xi >= 1e-2 R, and up to "
        f"{error['max_relative_error_first_interval']:.2g} within the first table interval "
        f"(xi < {error['first_interval_xi_over_R']:.2e} R, forces below "
        f"{error['force_at_first_interval_over_force_at_max_overlap']:.1e} of the force at "
        "max_overlap); a pair beyond max_overlap stops LAMMPS (table inner cutoff)"
    )
    lines = [
        f"pair_style table linear {TABLE_POINTS}",
        f"pair_coeff 1 1 {TABLE_FILE} JAMMING_POWER {2.0 * big_r!r}",
        "fix integrate all nve",
    ]
    return lines, notes, error


def power_table_error(radius, prefactor, exponent, n_points, max_overlap, samples=200_000):
    """Relative error of LAMMPS' ``pair_style table linear`` against F = K (R xi)^(n-1) xi.

    Emulates LAMMPS (src/pair_table.cpp, LINEAR): the file's F_i on the r^2 grid of
    :func:`~dem.peers.lammps.power_table_grid` become F_i / r_i, interpolated linearly in
    r^2 and multiplied by r.

    Parameters
    ----------
    radius : float
        R, m (monodisperse: R_eff = R).
    prefactor, exponent : float
        K (N m^(1-2n)) and n.
    n_points : int
        Table length.
    max_overlap : float
        Largest xi / R the table covers.
    samples : int, optional
        Overlaps sampled, geometrically spaced from 1e-7 R to ``max_overlap`` R.

    Returns
    -------
    dict
        ``max_relative_error_xi_ge_1e-3R``, ``..._1e-2R``: max |F_table / F - 1| over
        xi >= 1e-3 R and 1e-2 R; ``max_relative_error_beyond_first_interval``;
        ``max_relative_error_first_interval`` (next to contact, where F ~ xi^n is not
        linear in r^2); ``first_interval_xi_over_R``; ``force_at_first_interval_over_force_
        at_max_overlap``; ``table_points`` and ``max_overlap``.
    """
    big_r, k, n = float(radius), float(prefactor), float(exponent)
    r_grid = power_table_grid(big_r, n_points, max_overlap)
    rc = 2.0 * big_r
    rlo = rc - 2.0 * max_overlap * big_r
    xi_grid = np.maximum((rc - r_grid) / 2.0, 0.0)
    xi_grid[-1] = 0.0
    f_file = k * big_r ** (n - 1.0) * xi_grid**n
    inner_sq = rlo * rlo
    delta = (rc * rc - inner_sq) / (n_points - 1)
    inv_delta = 1.0 / delta
    rsq_grid = inner_sq + np.arange(n_points) * delta
    f_over_r = f_file / np.sqrt(rsq_grid)
    df = np.diff(f_over_r)
    xi = big_r * np.geomspace(1e-7, max_overlap * (1 - 1e-12), samples)
    r = rc - 2.0 * xi
    rsq = r * r
    index = np.minimum(((rsq - inner_sq) * inv_delta).astype(np.int64), n_points - 2)
    fraction = (rsq - rsq_grid[index]) * inv_delta
    f_table = (f_over_r[index] + fraction * df[index]) * r
    exact = k * (big_r * xi) ** (n - 1.0) * xi
    rel = np.abs(f_table / exact - 1.0)
    first = xi_grid[-2]  # the grid point next to contact
    beyond = xi >= first

    def worst(mask):
        return float(rel[mask].max()) if mask.any() else math.nan

    f_max = k * big_r ** (n - 1.0) * (max_overlap * big_r) ** n
    return {
        "table_points": int(n_points),
        "max_overlap": float(max_overlap),
        "max_relative_error_xi_ge_1e-3R": worst(xi >= 1e-3 * big_r),
        "max_relative_error_xi_ge_1e-2R": worst(xi >= 1e-2 * big_r),
        "max_relative_error_beyond_first_interval": worst(beyond),
        "max_relative_error_first_interval": worst(~beyond),
        "first_interval_xi_over_R": float(first / big_r),
        "force_at_first_interval_over_force_at_max_overlap": float(
            k * big_r ** (n - 1.0) * first**n / f_max
        ),
    }


# -- the deck -------------------------------------------------------------------------------


def _compression_blocks(plan, checkpoint_every):
    """``(label, steps, box length at the end (m))`` of each ``run`` of the compression.

    Blocks end at the plan's segment ends and at multiples of ``checkpoint_every``; the box
    side at the end of a block is the plan's, L0 + k * (box change per step) in a segment.
    """
    blocks = []
    step, box = 0, plan.initial_box_length_m
    for count, box_step in plan.segments:
        start_box, start_step = box, step
        end = step + count
        while step < end:
            stop = min(end, (step // checkpoint_every + 1) * checkpoint_every)
            box = start_box + (stop - start_step) * box_step
            blocks.append((f"block_{len(blocks)}", stop - step, box))
            step = stop
        box = start_box + count * box_step
    # the last step lands on target whatever its size (CompressionPlan.box_step)
    blocks.append((f"block_{len(blocks)}", 1, float(plan.target_box_length_m)))
    return blocks


def _checkpoint():
    """Deck lines that store a restart to resume from.

    The restart is named by its step and written before the label file names it; the label
    file is replaced by a rename, so a run killed at any point leaves a label that names a
    complete restart file. On resume the deck finds where to continue from the step the
    restart holds.
    """
    return [
        "write_restart checkpoint_$(step)",
        f'print "checkpoint_$(step)" file {CHECKPOINT_LABEL}.tmp screen no',
        f"shell mv {CHECKPOINT_LABEL}.tmp {CHECKPOINT_LABEL}",
        'if "${previous_checkpoint} != none" then "shell rm ${previous_checkpoint}"',
        "variable previous_checkpoint string checkpoint_$(step)",
        'if "${halt_after_step} >= 0 && $(step) >= ${halt_after_step}" then '
        '"print JAMMING_HALTED" "quit 0"',
    ]


def _run(steps) -> list[str]:
    """Deck lines of one ``run``, with the neighbour lists made anew at its setup.

    LAMMPS 2021 rebuilds an occasional list (compute contact/atom, pair/local) only if it
    is older than the last reneighbouring. Built at the last step of one run, it is reused
    at the setup of the next at the same step, after the setup has rebuilt the ghost
    atoms and sorted the atoms: its indices then point at other atoms (measured: 12
    contacts counted for 179 after a compression block), until the next reneighbouring.
    A compute that asks for a list of its own, defined at one run and deleted at the next
    (and never evaluated), changes the set of requests, so that every init creates all
    lists anew. (Changing ``neigh_modify one`` instead crashed fix neigh/history, whose
    pages are sized by it.)
    """
    return [
        'if "${list_toggle} == 0" then "compute list_refresh all coord/atom cutoff 1e-12" '
        'else "uncompute list_refresh"',
        "variable list_toggle equal $(1-v_list_toggle)",
        f"run {steps}",
    ]


def _at_least(expression: str, floor) -> str:
    """LAMMPS formula for max(expression, floor): LAMMPS 2021 has no two-argument max()."""
    return f"(({expression})>{floor})*({expression})+(({expression})<={floor})*{floor}"


def _lammps_number(x: float) -> str:
    return "1e300" if math.isinf(x) else repr(float(x))


def _damping_lines(scene: Scene, state, t) -> tuple[list[str], str]:
    """Deck lines for the damping force -gamma m v of ``dem/_kernels/integrate.py``, and
    the note on its discretisation."""
    gamma = t.damping_rate_per_s
    if gamma == 0.0:
        lines = ["# no damping: [integrator] damping = 0"]
    elif _monodisperse(scene):
        # -gamma m v with one mass for all: fix viscous' coefficient is gamma m (kg/s)
        mass = float(state.mass[0])
        lines = [
            f"# damping -gamma m v: gamma = {gamma!r} 1/s, m = {mass!r} kg",
            f"fix damping all viscous {gamma * mass!r}",
        ]
    else:
        # fix viscous' coefficient is one per atom type, not per mass; Langevin's drag is
        # -m v / damp for every atom, and at T = 0 its random force is exactly zero
        lines = [
            f"# damping -gamma m v, gamma = {gamma!r} 1/s, as Langevin's drag -m v / damp at "
            "T = 0 (no random force)",
            f"fix damping all langevin 0.0 0.0 {1.0 / gamma!r} {LANGEVIN_SEED}",
        ]
    note = (
        "damping: LAMMPS applies -gamma m v at the half-step velocity, v(t+dt) = "
        "v_half (1 - gamma dt/2) + dt/2 F/m; our engine uses the implicit form v(t+dt) = "
        f"(v_half + dt/2 F/m) / (1 + gamma dt/2): the same to O((gamma dt)^2) = "
        f"{(gamma * t.time_step_s) ** 2:.1e} per step"
    )
    return lines, note


def _measurement_lines(mean_radius: float) -> list[str]:
    """Computes and variables of one row of series.txt (``SERIES_COLUMNS``) and of the
    relaxation test: the contact pressure, kinetic energies, contacts, floaters and the
    unbalanced force and torque ratios (over the mean normal force: LAMMPS' pair/local
    gives a contact's normal force, not its total)."""
    return [
        "# measurements (docs/lammps.md)",
        "compute pressure_virial all pressure NULL virial",
        "compute translational_ke all ke",
        "compute rotational_ke all erotate/sphere",
        "compute contacts all contact/atom",
        "compute torque all property/atom tqx tqy tqz",
        "compute normal_force all pair/local force cutoff radius",
        "compute normal_force_sum all reduce sum c_normal_force",
        "variable touching atom c_contacts>0",
        "variable net_force atom sqrt(fx*fx+fy*fy+fz*fz)*v_touching",
        "variable net_torque atom "
        "sqrt(c_torque[1]*c_torque[1]+c_torque[2]*c_torque[2]+c_torque[3]*c_torque[3])"
        "*v_touching",
        "compute sums all reduce sum c_contacts v_touching v_net_force v_net_torque",
        "variable n_contacts equal c_sums[1]/2",
        "variable n_floaters equal count(all)-c_sums[2]",
        # counts of 0 and forces of 0 give ratios of 0, not a division by zero
        f"variable mean_normal_force equal c_normal_force_sum/({_at_least('v_n_contacts', 1)})",
        "variable unbalanced_force_ratio equal "
        f"c_sums[3]/({_at_least('c_sums[2]', 1)})/({_at_least('v_mean_normal_force', 1e-300)})",
        f"variable unbalanced_torque_ratio equal c_sums[4]/({_at_least('c_sums[2]', 1)})/"
        f"({_at_least('v_mean_normal_force', 1e-300)})/{mean_radius!r}",
    ]


def _final_state_lines(frictional: bool, print_row: str) -> list[str]:
    """Deck lines that write the final state our reader takes: every atom (17 digits) and,
    with friction, the elastic tangential force of every touching pair."""
    lines = [
        f"dump final all custom 1 {FINAL_DUMP} id radius x y z vx vy vz omegax omegay omegaz "
        "fx fy fz tqx tqy tqz",
        'dump_modify final sort id format float "%.17g"',
    ]
    if frictional:
        # the elastic tangential force on atom 1 of each touching pair (pair granular's
        # single(): svector[0..2] = fs), beside the IDs of the pair
        lines += [
            "compute pair_ids all property/local patom1 patom2 cutoff radius",
            "compute pair_tangential all pair/local p1 p2 p3 cutoff radius",
            f"dump contacts all local 1 {CONTACTS_DUMP} index c_pair_ids[1] c_pair_ids[2] "
            "c_pair_tangential[1] c_pair_tangential[2] c_pair_tangential[3]",
            'dump_modify contacts format float "%.17g"',
        ]
    lines += [
        # the dumps write at the setup of run 0, which also evaluates the computes again
        # (a checkpoint's init leaves them stale); its setup recomputes the forces at the
        # same positions and leaves the tangential history as it is
        *_run(0),
        print_row,
        "undump final",
        *(["undump contacts"] if frictional else []),
    ]
    return lines


def _relaxation_lines(rx, every, end_step, zero_pressure, frictional) -> list[str]:
    """Deck lines of the constant-volume relaxation: windows of ``rx.window_steps`` until
    ``end_step``, each judged at its end by the scene's tests (``relaxation_verdict``: zero
    pressure over the window, else the pressure trend and the unbalanced ratios), with a
    checkpoint after each."""
    ratio_test = f"$(v_unbalanced_force_ratio) < {_lammps_number(rx.unbalanced_force_tolerance)}"
    if frictional:
        ratio_test += (
            f" && $(v_unbalanced_torque_ratio) < {_lammps_number(rx.unbalanced_force_tolerance)}"
        )
    return [
        "",
        "# relaxation at constant volume, judged at the end of each window",
        "label relax",
        "variable stage equal 1",
        "label relax_window",
        f"variable relax_left equal {end_step}-step",
        'if "${relax_left} <= 0" then "variable status string budget_exhausted" "jump SELF finish"',
        # min(window, left) = window - max(window - left, 0)
        f"variable window_now equal {rx.window_steps}-"
        f"({_at_least(f'{rx.window_steps}-v_relax_left', 0)})",
        f"fix pressure_window all vector {every} c_pressure_virial",
        *_run("${window_now}"),
        f'if "$(max(f_pressure_window)) <= {zero_pressure!r}" then '
        '"variable status string zero_pressure" "jump SELF finish"',
        # our drift: |slope per step| x window / |mean|; slope() is per sample
        f"variable drift equal abs(slope(f_pressure_window))/{every}*{rx.window_steps}/"
        f"({_at_least('abs(ave(f_pressure_window))', 1e-300)})",
        f'if "$(v_drift) < {rx.pressure_tolerance!r} && {ratio_test}" then '
        '"variable status string steady" "jump SELF finish"',
        "unfix pressure_window",
        *_checkpoint(),
        "jump SELF relax_window",
    ]


def export_deck(scene: Scene, directory) -> Deck:
    """Write a LAMMPS deck that runs ``scene``'s protocol into ``directory``.

    Parameters
    ----------
    scene : Scene
        A validated scene (:func:`dem.scene.load_scene`).
    directory : path-like
        Created if needed; ``in.lammps``, ``data.lmp``, ``deck.json`` (and ``power.table``)
        are written into it.

    Returns
    -------
    Deck

    Raises
    ------
    LammpsUnsupported
        For a law LAMMPS cannot run (the emulsion law with unequal radii), in one line.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = initial_state(scene)
    t = timing(scene, state)
    plan = compression_plan(scene, state.radius, state.box_length)
    law = scene.contact_law()
    pair, notes, table_error = _pair_lines(scene, directory, state.radius)
    density = scene.particles.density_kg_per_m3
    write_data_file(directory / DATA_FILE, state.position, state.radius, state.box_length, density)

    damping, note = _damping_lines(scene, state, t)
    notes.append(note)
    rates = [scene.protocol.compression_rate_diameter_per_step]
    if scene.protocol.gas_compression_rate_diameter_per_step is not None:
        rates.insert(0, scene.protocol.gas_compression_rate_diameter_per_step)
    notes.append(
        "compression: fix deform changes the box at the end of a step, after the forces; "
        "our engine rescales before them: LAMMPS' forces (and the rows of series.txt) see "
        "the box one step behind, a strain of "
        + " then ".join(f"{rate:g}" for rate in rates)
        + " diameter / L per step"
    )
    rx = scene.protocol.relaxation
    every = scene.run.sample_interval_steps
    notes.append(
        "relaxation: judged at the end of each window of "
        f"{rx.window_steps} steps from the end of the compression (our engine slides the "
        "window sample by sample, so it may stop up to one window sooner); the pressure "
        "trend, and the unbalanced force (and torque) ratio over the mean NORMAL contact "
        "force (ours: the total); the rotational-energy test is not applied (LAMMPS' "
        "granular styles compute no elastic energy)"
    )
    # the threshold of dem.protocol.Run: 1e-9 of the law's modulus scale unless given
    zero_pressure = (
        1e-9 * law.pressure_scale_Pa if rx.zero_pressure_Pa is None else float(rx.zero_pressure_Pa)
    )
    n_compress = plan.n_steps
    end_step = n_compress + rx.max_steps
    blocks = _compression_blocks(plan, scene.run.checkpoint_interval_steps)
    frictional = law.frictional

    head = [
        f"# LAMMPS deck for {scene.source}, written by dem {__version__} (dem export-lammps)",
        "# It runs the scene's protocol: the random gas of data.lmp, compression at the",
        "# scene's rate, constant-volume relaxation until steady. Units: si (m, kg, s, N, Pa).",
        f"# law: {json.dumps(law.description, default=str)}",
        f"# N = {scene.particles.count}, seed = {scene.run.seed}, dt = {t.time_step_s!r} s = "
        f"{scene.integrator.time_step_fraction:g} t_c, t_c = {t.contact_time_s!r} s",
        f"# compression: {n_compress} steps, box {plan.initial_box_length_m!r} m -> "
        f"{float(plan.target_box_length_m)!r} m, segments (steps, box change per step in m) "
        f"{list(plan.segments)} and one last step onto target",
        f"# relaxation: at most {rx.max_steps} steps in windows of {rx.window_steps}",
        "#",
        "# Run:    lmp -in in.lammps            (mpirun -np N lmp -in in.lammps)",
        "# Resume: lmp -in in.lammps -var resume 1   (from the last checkpoint; the tangential",
        "#         history is restored with the restart, docs/lammps.md)",
        "#",
        "# Differences from dem's own engine:",
    ]
    head += [f"#  - {note}" for note in notes]
    # one row of series.txt (SERIES_COLUMNS); print and fix print evaluate it when they print
    row = " ".join(
        [
            "$(step)",
            # not LAMMPS' time, which restarts from 0 at a read_restart (LAMMPS 2021)
            "$(step*dt:%.17g)",
            "$(lx:%.17g)",
            "$(c_pressure_virial:%.17g)",
            "$(c_translational_ke:%.17g)",
            "$(c_rotational_ke:%.17g)",
            "$(v_n_contacts)",
            "$(v_n_floaters)",
            "$(v_unbalanced_force_ratio:%.17g)",
            "$(v_unbalanced_torque_ratio:%.17g)" if frictional else "0",
            "$(v_stage)",
        ]
    )
    print_row = f'print "{row}" append {SERIES_FILE} screen no'
    lines = head + [
        "",
        "variable resume index 0",
        "variable halt_after_step index -1",
        "variable previous_checkpoint string none",
        "variable status string running",
        "variable stage equal 0",
        "variable list_toggle equal 0",
        "units si",
        "dimension 3",
        "boundary p p p",
        "atom_style sphere",
        "atom_modify map array",
        "comm_modify vel yes",
        f'if "${{resume}} == 0" then "read_data {DATA_FILE}" else '
        f'"variable resume_file file {CHECKPOINT_LABEL}" '
        '"read_restart ${resume_file}" '
        '"variable previous_checkpoint string ${resume_file}"',
        "# after read_restart as after read_data: the pair style and every fix are set anew",
        *pair,
        f"neighbor {t.skin_m!r} bin",
        "neigh_modify delay 0 every 1 check yes",
        f"timestep {t.time_step_s!r}",
        *damping,
        *_measurement_lines(float(np.mean(state.radius))),
        f"thermo {every}",
        # every compute a row reads, so that they are current at the end of each run
        "thermo_style custom step time lx c_pressure_virial c_translational_ke "
        "c_rotational_ke v_n_contacts v_n_floaters v_unbalanced_force_ratio "
        "v_unbalanced_torque_ratio",
        "thermo_modify norm no flush yes lost error",
        f'fix series all print {every} "{row}" append {SERIES_FILE} screen no',
    ]
    # on resume, continue where the restored step says: the relaxation, or a block's start
    jump = [f'if "${{resume}} != 0 && $(step) >= {n_compress}" then "jump SELF relax"']
    start = 0
    for label, steps, _ in blocks:
        jump.append(f'if "${{resume}} != 0 && $(step) == {start}" then "jump SELF {label}"')
        start += steps
    jump.append(
        'if "${resume} != 0" then "print \'JAMMING_ERROR no block starts at the step of '
        '${resume_file}\'" "quit 1"'
    )
    lines += jump + [
        "",
        "# step 0: the forces of the gas and the first row of the series",
        *_run(0),
        print_row,
        "",
        "# compression: the plan's blocks, the box side linear in the step within each",
    ]
    for index, (label, steps, box_end) in enumerate(blocks):
        lines += [
            f"label {label}",
            f"fix compress all deform 1 x final 0.0 {box_end!r} y final 0.0 {box_end!r} "
            f"z final 0.0 {box_end!r} remap x",
            *_run(steps),
            "unfix compress",
        ]
        if index == len(blocks) - 1:
            lines.append(print_row)  # our engine samples at the end of the compression
        lines += _checkpoint()
    lines += _relaxation_lines(rx, every, end_step, zero_pressure, frictional)
    lines += ["", "label finish", 'print "JAMMING_STATUS ${status}"']
    lines += _final_state_lines(frictional, print_row)
    lines.append('print "JAMMING_DONE"')
    text = "\n".join(lines) + "\n"
    (directory / DECK_FILE).write_text(text)
    deck = Deck(
        directory=directory,
        notes=tuple(notes),
        table_error=table_error,
        n_compress_steps=n_compress,
        time_step_s=t.time_step_s,
        contact_time_s=t.contact_time_s,
        damping_rate_per_s=t.damping_rate_per_s,
        skin_m=t.skin_m,
        initial_box_length_m=plan.initial_box_length_m,
        frictional=frictional,
        pair_lines=tuple(pair),
    )
    manifest = {
        "format": "jamming-lammps-deck",
        "dem_version": __version__,
        "scene_source": scene.source,
        "scene_toml": scene.text,
        "law_data": scene.law_data,
        "notes": list(notes),
        "table_error": table_error,
        "n_compress_steps": n_compress,
        "end_step": end_step,
        "initial_box_length_m": plan.initial_box_length_m,
        "time_step_s": t.time_step_s,
        "series_columns": SERIES_COLUMNS,
    }
    (directory / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
    return deck


# -- running the deck -----------------------------------------------------------------------


def _command(exe: str, ranks: int) -> list[str]:
    if ranks > 1:
        mpirun = shutil.which("mpirun")
        if mpirun is None:
            raise LammpsRunError(
                f"--ranks {ranks} needs mpirun on PATH (apt-get install openmpi-bin)"
            )
        # as root, Open MPI refuses to start without --allow-run-as-root; --oversubscribe
        # lets more ranks than cores start (for tests; slower than ranks <= cores)
        return [mpirun, "--allow-run-as-root", "--oversubscribe", "-np", str(ranks), exe]
    return [exe]


def run_deck(directory, *, ranks=1, resume=False, halt_after_step=None, exe=None, timeout=None):
    """Run the deck in ``directory`` with LAMMPS; return a record of the run.

    Parameters
    ----------
    directory : path-like
        Written by :func:`export_deck`.
    ranks : int, optional
        MPI ranks; > 1 runs under ``mpirun -np ranks``.
    resume : bool, optional
        Continue from the last checkpoint (``-var resume 1``).
    halt_after_step : int, optional
        Stop (exit status 0, no final dumps) at the first checkpoint at or after this step:
        for tests of the resume path.
    exe : str, optional
        LAMMPS executable; default :func:`~dem.peers.lammps.find_lammps`.
    timeout : float, optional
        Wall-clock limit, s.

    Returns
    -------
    dict
        ``command`` (str), ``wall_s`` (s), ``loop_s`` (sum of LAMMPS' loop times, s),
        ``lammps_version``, ``ranks``, ``status`` (the deck's verdict, or ``"halted"``),
        ``log`` (path).

    Raises
    ------
    LammpsRunError
        If LAMMPS is missing or fails; the message ends with the tail of its log.
    """
    directory = Path(directory)
    ranks = int(ranks)
    if ranks < 1:
        raise LammpsRunError(f"--ranks {ranks}: must be at least 1")
    if not (directory / DECK_FILE).exists():
        raise LammpsRunError(f"{directory}: no {DECK_FILE} (write it with dem export-lammps)")
    exe = exe or find_lammps()
    if exe is None:
        raise LammpsRunError(
            "LAMMPS executable not found: install it (apt-get install lammps) or set "
            "JAMMING_LAMMPS to its path"
        )
    log = directory / LOG_FILE
    cmd = _command(exe, ranks) + ["-in", DECK_FILE, "-log", LOG_FILE, "-screen", "none", "-nocite"]
    if resume:
        if not (directory / CHECKPOINT_LABEL).exists():
            raise LammpsRunError(f"{directory}: no {CHECKPOINT_LABEL}: nothing to resume")
        cmd += ["-var", "resume", "1"]
        # keep the log of the interrupted part beside the new one
        if log.exists():
            log.replace(directory / f"{LOG_FILE}.before_resume_{int(time.time())}")
    else:
        for stale in (SERIES_FILE, FINAL_DUMP, CONTACTS_DUMP, CHECKPOINT_LABEL):
            (directory / stale).unlink(missing_ok=True)
        for stale in directory.glob("checkpoint_*"):
            stale.unlink()
    if halt_after_step is not None:
        cmd += ["-var", "halt_after_step", str(int(halt_after_step))]
    start = time.perf_counter()
    proc = launch(cmd, directory, timeout, log, LammpsRunError)
    wall = time.perf_counter() - start
    text = log.read_text(errors="replace") if log.exists() else ""
    halted = "\nJAMMING_HALTED" in text
    if (
        proc.returncode != 0
        or re.search(r"^ERROR", text, re.M)
        or not (halted or "\nJAMMING_DONE" in text)
    ):
        raise LammpsRunError(
            f"LAMMPS failed (exit status {proc.returncode}) in {directory}: {' '.join(cmd)}\n"
            f"--- log tail ---\n{_tail(log)}\n--- stderr tail ---\n{proc.stderr[-2000:]}"
        )
    status = re.findall(r"^JAMMING_STATUS (\S+)", text, re.M)
    loops = re.findall(r"^Loop time of\s+(\S+)\s+on", text, re.M)
    return {
        "command": " ".join(cmd),
        "wall_s": wall,
        "loop_s": float(sum(float(x) for x in loops)),
        "lammps_version": lammps_version(exe),
        "ranks": ranks,
        "status": "halted" if halted else status[-1],
        "log": str(log),
    }


# -- reading the results back ---------------------------------------------------------------


def _read_dump_items(path: Path, item: str):
    """``(step, header names, rows (M, K))`` of a single-frame dump's ``ITEM: item`` block."""
    lines = path.read_text().splitlines()
    try:
        step = int(lines[lines.index("ITEM: TIMESTEP") + 1])
        at = next(i for i, line in enumerate(lines) if line.startswith(f"ITEM: {item}"))
    except (ValueError, StopIteration):
        raise LammpsRunError(f"{path}: not a LAMMPS dump with an ITEM: {item} block") from None
    names = lines[at].split()[2:]
    rows = np.loadtxt(lines[at + 1 :], dtype=np.float64, ndmin=2).reshape(-1, len(names))
    return step, names, rows


def _read_series(path: Path) -> dict[str, np.ndarray]:
    """Columns of ``series.txt``; a step written twice (a resumed stretch) keeps its last row."""
    rows = {}
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        values = line.split()
        if len(values) != len(SERIES_COLUMNS):
            raise LammpsRunError(
                f"{path}: a row has {len(values)} columns, expected {len(SERIES_COLUMNS)}"
            )
        rows[int(float(values[0]))] = [float(v) for v in values]
    table = np.array([rows[k] for k in sorted(rows)], float).reshape(-1, len(SERIES_COLUMNS))
    return {name: table[:, i] for i, name in enumerate(SERIES_COLUMNS)}


def read_run(directory, scene: Scene, record: dict) -> Run:
    """Rebuild a :class:`~dem.protocol.Run` at the final state of a finished deck.

    Parameters
    ----------
    directory : path-like
        The deck's directory after :func:`run_deck`.
    scene : Scene
        The scene the deck was written for.
    record : dict
        What :func:`run_deck` returned (engine, version, command, status).

    Returns
    -------
    Run
        Its state is LAMMPS' final state (positions wrapped into the box, velocities, spins,
        forces, torques and the tangential springs); its time series holds LAMMPS' rows
        (``SERIES_COLUMNS``; nan where LAMMPS gives nothing) and, at the last step, a row
        measured by :mod:`dem.measure` on the final state. ``annotations`` record the
        engine, the deck and the table error; ``io.write_run`` writes them.
    """
    directory = Path(directory)
    manifest = json.loads((directory / MANIFEST).read_text())
    state0 = initial_state(scene)
    n = state0.n_particles
    step, names, atoms = _read_dump_items(directory / FINAL_DUMP, "ATOMS")
    column = {name: k for k, name in enumerate(names)}
    if atoms.shape[0] != n:
        raise LammpsRunError(f"{directory / FINAL_DUMP}: {atoms.shape[0]} atoms, the scene has {n}")
    order = np.argsort(atoms[:, column["id"]])
    atoms = atoms[order]

    def take(*keys):
        return np.ascontiguousarray(atoms[:, [column[k] for k in keys]])

    radius = atoms[:, column["radius"]].copy()
    if not np.array_equal(radius, state0.radius):
        raise LammpsRunError(f"{directory / FINAL_DUMP}: radii differ from the scene's gas")
    lines = (directory / FINAL_DUMP).read_text().splitlines()
    box = float(lines[lines.index("ITEM: BOX BOUNDS pp pp pp") + 1].split()[1])
    law = scene.contact_law()
    frictional = law.frictional
    position = take("x", "y", "z")
    position[position >= box] -= box  # LAMMPS keeps [lo, hi); a round-off may touch hi
    position[position < 0.0] += box
    spring_pairs = spring = None
    if frictional:
        _, _, contacts = _read_dump_items(directory / CONTACTS_DUMP, "ENTRIES")
        ids = contacts[:, 1:3].astype(np.int64) - 1
        tangential_on_first = contacts[:, 3:6]
        # our spring on pair (i < j) is minus the tangential force on i
        flip = ids[:, 0] > ids[:, 1]
        pairs = np.where(flip[:, None], ids[:, ::-1], ids)
        springs = np.where(flip[:, None], tangential_on_first, -tangential_on_first)
        pairs, first = np.unique(pairs, axis=0, return_index=True)
        springs = springs[first]
        keep = np.any(springs != 0.0, axis=1)
        spring_pairs, spring = pairs[keep], np.ascontiguousarray(springs[keep])
    state = State(
        position=position,
        velocity=take("vx", "vy", "vz"),
        radius=radius,
        mass=state0.mass,
        box_length=box,
        force=take("fx", "fy", "fz"),
        angular_velocity=take("omegax", "omegay", "omegaz") if frictional else None,
        torque=take("tqx", "tqy", "tqz") if frictional else None,
        spring_pairs=spring_pairs,
        spring=spring,
        step=step,
        stage="relax" if step >= manifest["n_compress_steps"] else "compress",
        stage_step=step - manifest["n_compress_steps"]
        if step >= manifest["n_compress_steps"]
        else step,
    )
    series = _read_series(directory / SERIES_FILE)
    run_time_step = manifest["time_step_s"]  # time_s = step x dt, as dem.protocol.Run
    before = series["step"] < step
    nan = np.full(int(before.sum()), math.nan)
    floaters = series["n_floaters"][before]
    contacts_count = series["n_contacts"][before]
    touching = n - floaters
    timeseries = {
        "step": series["step"][before].astype(np.int64).tolist(),
        "time_s": (series["step"][before] * run_time_step).tolist(),
        "stage": series["stage"][before].astype(np.int64).tolist(),
        "box_length_m": series["box_length_m"][before].tolist(),
        "phi": [volume_fraction(radius, b) for b in series["box_length_m"][before]],
        "pressure_Pa": series["pressure_Pa"][before].tolist(),
        "coordination_number": np.where(
            touching > 0, 2.0 * contacts_count / np.maximum(touching, 1), 0.0
        ).tolist(),
        "n_floaters": floaters.astype(np.int64).tolist(),
        "n_contacts": contacts_count.astype(np.int64).tolist(),
        "kinetic_energy_J": (
            series["translational_kinetic_energy_J"][before]
            + series["rotational_kinetic_energy_J"][before]
        ).tolist(),
        "elastic_energy_J": nan.tolist(),
        "tangential_spring_energy_J": nan.tolist(),
        "max_overlap_fraction": nan.tolist(),
        "unbalanced_force_ratio": series["unbalanced_force_ratio"][before].tolist(),
        "unbalanced_torque_ratio": series["unbalanced_torque_ratio"][before].tolist(),
        "rotational_kinetic_energy_J": series["rotational_kinetic_energy_J"][before].tolist(),
    }
    assert set(timeseries) == set(TIMESERIES_UNITS)
    run = Run(
        scene,
        state,
        timeseries=timeseries,
        initial_box_length=manifest.get("initial_box_length_m", state0.box_length),
        threads=scene.run.threads,
        from_checkpoint=True,
    )
    run.sample()  # the last row, measured by dem.measure on LAMMPS' final state
    run.status = record["status"]
    verdict, run.drift = run._verdict()
    run.annotations = {
        "engine": "lammps",
        "lammps_version": record["lammps_version"],
        "lammps_command": record["command"],
        "lammps_ranks": str(record["ranks"]),
        "lammps_wall_s": repr(record["wall_s"]),
        "lammps_deck": (directory / DECK_FILE).read_text(),
        "lammps_notes_json": json.dumps(manifest["notes"]),
        "lammps_table_error_json": json.dumps(manifest["table_error"]),
        "lammps_verdict": record["status"],
        "dem_verdict_on_lammps_series": str(verdict),
        "timeseries_source": (
            "LAMMPS (series.txt of the deck, columns docs/lammps.md) but the last row, which "
            "dem.measure took on LAMMPS' final state; nan: LAMMPS gives no elastic energy, "
            "tangential spring energy or largest overlap; LAMMPS' unbalanced ratios divide "
            "by the mean normal contact force, ours by the mean total contact force"
        ),
    }
    return run


def run_scene(scene: Scene, output, *, ranks=1, workdir=None, exe=None, progress=None) -> Run:
    """``dem run SCENE --engine lammps``: export, run LAMMPS, write our run file.

    Parameters
    ----------
    scene : Scene
    output : path-like
        The run file (HDF5) to write, as ``dem run -o``.
    ranks : int, optional
        MPI ranks.
    workdir : path-like, optional
        Where the deck runs; default ``OUTPUT.lammps/`` beside the output. A work directory
        that holds a checkpoint of the very same deck is resumed, not started again.
    exe : str, optional
        LAMMPS executable.
    progress : callable, optional
        Called with one line of text at each stage.

    Returns
    -------
    Run
        As :func:`read_run`; the run file has been written.
    """
    from .. import io

    say = progress or (lambda line: None)
    output = Path(output)
    workdir = Path(workdir) if workdir is not None else output.with_name(output.name + ".lammps")
    previous = (workdir / DECK_FILE).read_text() if (workdir / DECK_FILE).exists() else None
    deck = export_deck(scene, workdir)
    resume = (
        previous == deck.text
        and (workdir / CHECKPOINT_LABEL).exists()
        and not (workdir / FINAL_DUMP).exists()
    )
    for note in deck.notes:
        say(f"note: {note}")
    say(
        f"LAMMPS: {'resuming' if resume else 'running'} {workdir / DECK_FILE} on {ranks} rank"
        f"{'s' if ranks > 1 else ''} (log {workdir / LOG_FILE})"
    )
    record = run_deck(workdir, ranks=ranks, resume=resume, exe=exe)
    run = read_run(workdir, scene, record)
    io.write_run(output, run)
    return run
