"""LAMMPS as an engine (``dem run --engine lammps``) against our engine, and its restarts.

The independent reference is LAMMPS itself (Debian's lmp, 29 Sep 2021): pair granular's
Hertz normal force and incremental Mindlin spring, its integrator, fix deform and its
restart files. Skipped without lmp, as the other LAMMPS cross-checks.
"""

import json
import math
import re
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from dem import laws, measure
from dem.cli import main
from dem.engine import Engine, at_rest
from dem.peers.lammps import find_lammps, granular_pair_coeff, lammps_version, run_lammps
from dem.peers.lammps_engine import _read_dump_items, export_deck, run_deck
from dem.protocol import Run
from dem.scene import load_scene

from .builders import GLASS, R_GRAIN, RHO_GRAIN, engine_for, overlapping_packing, scene_text

pytestmark = [
    pytest.mark.lammps,
    pytest.mark.skipif(find_lammps() is None, reason="LAMMPS executable (lmp) not found"),
]


@pytest.mark.parametrize("friction", [0.0, 0.3])
def test_granular_forces_and_pressure_match_the_engine(friction):
    """Hertz on the same polydisperse packing, at rest (so no tangential force): the
    deck's pair style gives our engine's per-particle forces and contact pressure."""
    x, r, box = overlapping_packing(150, 0.66, 5)
    law = laws.hertz_mindlin(friction=friction, **GLASS)
    ours = engine_for(x, r, box, law).state
    ref = run_lammps(
        x,
        r,
        box,
        RHO_GRAIN,
        law="hertz_mindlin",
        pair_style="granular",
        n_steps=0,
        time_step=1e-9,
        dump_forces=True,
        friction=friction,
        **GLASS,
    )
    scale = np.max(np.linalg.norm(ours.force, axis=1))
    assert np.max(np.abs(ref["force"] - ours.force)) < 1e-9 * scale
    pressure = measure.pressure(measure.contact_network(x, r, box, law), box)
    assert ref["pressure_Pa"] == pytest.approx(pressure, rel=1e-9)


def test_the_spring_is_incremental_like_ours_not_a_stored_slip():
    """Two spheres sliding while the overlap doubles (xi 0.005 R -> 0.0105 R in 10 steps).
    Ours and mindlin/force add k_t sqrt(R xi) du at each step's overlap; gran/hertz/history
    returns the current stiffness times the whole slip. The mean of sqrt(xi) over the path
    is 0.85 of its end value, so that style is 17 % above: the reason the deck uses
    pair granular."""
    box, n_steps, dt = 20 * R_GRAIN, 10, 1e-11
    xi0 = 0.005 * R_GRAIN
    d = 2 * R_GRAIN - 2 * xi0
    x = np.array(
        [[0.5 * box - d / 2, 0.5 * box, 0.5 * box], [0.5 * box + d / 2, 0.5 * box, 0.5 * box]]
    )
    # approach at 5.5e3 m/s each (xi grows by v dt per step) and slide at 1e-3 m/s
    v = np.array([[5.5e3, 1e-3, 0.0], [-5.5e3, -1e-3, 0.0]])
    law = laws.hertz_mindlin(friction=0.3, **GLASS)
    state = at_rest(x, np.full(2, R_GRAIN), RHO_GRAIN, box, True)
    state.velocity[:] = v
    engine = Engine(state, law, dt, 0.0, 0.2 * R_GRAIN, 1)
    engine.advance(n_steps)
    _, spring = engine.springs()
    ours = -spring[0]  # the tangential force on particle 0
    common = dict(
        law="hertz_mindlin",
        n_steps=n_steps,
        time_step=dt,
        velocity=v,
        dump_final=True,
        friction=0.3,
        **GLASS,
    )
    tangential = {}
    for style in ("granular", "gran/hertz/history"):
        out = run_lammps(x, R_GRAIN, box, RHO_GRAIN, pair_style=style, **common)
        branch = out["final_position"][0] - out["final_position"][1]
        n = branch / np.linalg.norm(branch)
        f = out["final_force"][0]
        tangential[style] = f - np.dot(f, n) * n
    xi_end = (2 * R_GRAIN - np.linalg.norm(state.position[0] - state.position[1])) / 2
    assert xi_end / R_GRAIN == pytest.approx(0.0105, rel=0.02)
    assert np.linalg.norm(tangential["granular"] - ours) < 1e-4 * np.linalg.norm(ours)
    ratio = tangential["gran/hertz/history"][1] / ours[1]
    assert 1.10 < ratio < 1.20, ratio


@pytest.fixture(scope="module")
def beads(tmp_path_factory):
    """300 frictional beads (mu = 0.3) compressed to phi = 0.66 and relaxed by both
    engines for the same 6000 steps (a pressure tolerance no run meets: the engines' tests
    stop at different steps, and a packing still relaxing would be compared with a later
    one of itself), LAMMPS on 2 ranks through the command line."""
    tmp = tmp_path_factory.mktemp("beads")
    scene_path = tmp / "beads.toml"
    scene_path.write_text(
        scene_text(
            "hertz_mindlin",
            count=300,
            target_phi=0.66,
            rate=2e-3,
            max_steps=6000,
            window=1000,
            sample=100,
            checkpoint=2000,
            friction=0.3,
            seed=1,
            tolerance=1e-12,
        )
    )
    ours = Run.start(load_scene(scene_path), threads=1)
    ours.execute(progress=False)
    output = tmp / "lammps.h5"
    code = main(
        ["run", str(scene_path), "-o", str(output), "--engine", "lammps", "--ranks", "2", "-q"]
    )
    assert code == 0
    return scene_path, ours, output


def test_compress_and_relax_gives_our_pressure_and_coordination(beads, capsys):
    """Same gas, law, time step and compression: the two runs part ways in detail (granular
    dynamics amplifies the lever-arm, damping-discretisation and deform-order differences,
    docs/lammps.md), so the contacts differ, but not the packing's state. Measured over
    seeds 1-3 after the same steps: dP/P = +0.15, -0.13, -0.20 % and dZ = +0.007, +0.007,
    +0.020 (1-3 contacts of ~960); bounds 1 % and 0.1."""
    _, ours, output = beads
    assert main(["measure", str(output), "--json"]) == 0
    theirs = json.loads(capsys.readouterr().out)
    mine = ours.summary()
    assert theirs["phi"] == pytest.approx(mine["phi"], rel=1e-12)
    assert theirs["pressure_Pa"] == pytest.approx(mine["pressure_Pa"], rel=1e-2)
    assert abs(theirs["coordination_number"] - mine["coordination_number"]) < 0.1
    assert theirs["n_floaters"] <= 3


@pytest.mark.parametrize("law", ["emulsion", "linear"])
def test_frictionless_droplets_agree_as_well_as_two_of_our_packings(law, tmp_path):
    """The monodisperse emulsion as LAMMPS' table, and the polydisperse linear law as Hooke
    damped by Langevin's drag at T = 0, both for the same steps (a tolerance no run meets).
    Frictionless packings still creep at the end of the budget and the runs part ways:
    measured |dP| / P of 1.0-1.8 % (emulsion) and 0.2-3.0 % (linear) over seeds 11-12,
    where two seeds of our own engine differ by 1.5-2 %; bound 6 %, Z within 0.3."""
    text = scene_text(
        law,
        count=200,
        target_phi=0.75,
        rate=2e-3,
        max_steps=6000,
        window=1000,
        sample=100,
        checkpoint=2000,
        tolerance=1e-12,
        seed=11,
    )
    if law == "emulsion":
        text = text.replace("polydispersity = 0.1", "polydispersity = 0.0")
    scene = load_scene(_write(tmp_path, text))
    ours = Run.start(scene, threads=1)
    ours.execute(progress=False)
    from dem.peers.lammps_engine import run_scene

    theirs = run_scene(scene, tmp_path / "lammps.h5")
    assert theirs.state.step == ours.state.step
    expected = "pair_style table" if law == "emulsion" else "fix damping all langevin 0.0 0.0"
    assert expected in theirs.annotations["lammps_deck"]
    a, b = ours.summary(), theirs.summary()
    assert b["pressure_Pa"] == pytest.approx(a["pressure_Pa"], rel=0.06)
    assert abs(b["coordination_number"] - a["coordination_number"]) < 0.3
    if law == "emulsion":
        error = json.loads(theirs.annotations["lammps_table_error_json"])
        assert error["max_relative_error_xi_ge_1e-3R"] < 1e-6


def test_the_run_file_records_the_engine_and_reads_like_ours(beads):
    scene_path, ours, output = beads
    with h5py.File(output) as f:
        assert f.attrs["engine"] == "lammps"
        assert f.attrs["lammps_version"] == lammps_version(find_lammps())
        assert "mpirun" in f.attrs["lammps_command"] and f.attrs["lammps_ranks"] == "2"
        assert "pair_style granular" in f.attrs["lammps_deck"]
        assert json.loads(f.attrs["lammps_table_error_json"]) is None
        assert f.attrs["status"] in ("steady", "budget_exhausted")
        ts = f["timeseries"]
        assert set(ts) == set(ours.timeseries)
        assert ts["step"][0] == 0 and ts["stage"][-1] == 1
        assert ts["pressure_Pa"].attrs["unit"] == "Pa"
        # the springs LAMMPS kept are the ones dem.measure uses for the tangential forces
        assert len(f["state/spring"]) > 0.5 * len(f["contacts/i"])
        assert f.attrs["time_step_s"] == ours.timing.time_step_s
    # the last row is dem.measure's, the earlier ones LAMMPS'
    with h5py.File(output) as f:
        summary = json.loads(f.attrs["summary_json"])
        assert f["timeseries/pressure_Pa"][-1] == pytest.approx(summary["pressure_Pa"], rel=1e-12)
        assert math.isnan(f["timeseries/elastic_energy_J"][-2])


def _frictional_restart_scene(tmp_path):
    """150 frictional beads compressed to phi = 0.66 and relaxed with a checkpoint every 500
    steps: springs that a restart must carry."""
    return load_scene(
        _write(
            tmp_path,
            scene_text(
                "hertz_mindlin",
                count=150,
                target_phi=0.66,
                rate=2e-3,
                max_steps=3000,
                window=1000,
                sample=100,
                checkpoint=500,
            ),
        )
    )


def test_resumed_deck_keeps_the_tangential_history(tmp_path):
    """A deck stopped at a relaxation checkpoint and resumed in a new LAMMPS process ends
    bit for bit where the uninterrupted deck ends: the springs came back with the restart
    (LAMMPS logs it restoring pair granular's NEIGH_HISTORY fix)."""
    scene = _frictional_restart_scene(tmp_path)
    whole = export_deck(scene, tmp_path / "whole")
    parts = export_deck(scene, tmp_path / "parts")
    run_deck(whole.directory)
    halted = run_deck(parts.directory, halt_after_step=whole.n_compress_steps + 1)
    assert halted["status"] == "halted" and not (parts.directory / "final.dump").exists()
    label = (parts.directory / "checkpoint.label").read_text().strip()
    assert label == f"checkpoint_{whole.n_compress_steps + 1000}"
    run_deck(parts.directory, resume=True)
    log = (parts.directory / "log.lammps").read_text()
    assert re.search(
        r"Resetting peratom fix info from restart file:\s+fix style: NEIGH_HISTORY, "
        r"fix ID: NEIGH_HISTORY_GRANULAR",
        log,
    )
    for dump, item in (("final.dump", "ATOMS"), ("contacts.dump", "ENTRIES")):
        a = _read_dump_items(whole.directory / dump, item)
        b = _read_dump_items(parts.directory / dump, item)
        assert a[0] == b[0] and np.array_equal(a[2], b[2])
    # a resumed stretch writes its rows again, and a stage's end can repeat a sampled step:
    # the same values, read once per step
    rows = []
    for deck in (whole, parts):
        series = np.loadtxt(deck.directory / "series.txt")
        _, first = np.unique(series[:, 0], return_index=True)
        rows.append(series[first])
    np.testing.assert_array_equal(*rows)


def test_lammps_2021_drops_gran_hertz_history_after_clear_but_not_pair_granular(tmp_path):
    """What the deck's restart path avoids. Each style builds its springs for 500 steps
    from a relaxing frictional packing, writes a restart and runs 1000 more steps; the
    restart is then read (a) after ``clear`` in the same LAMMPS session and (b) by a new
    process, each followed by the same 1000 steps. pair granular ends at the same pressure
    all three ways. gran/hertz/history does in the new process, but not after ``clear``:
    it names its history fix by an instance counter that ``clear`` does not reset
    (NEIGH_HISTORY_HH1 against HH0 in the file), so the springs are silently dropped and
    the pressure moved by 2.5 % (measured)."""
    scene = _frictional_restart_scene(tmp_path)
    deck = export_deck(scene, tmp_path / "deck")
    run_deck(deck.directory, halt_after_step=deck.n_compress_steps + 1)
    start = deck.directory / (deck.directory / "checkpoint.label").read_text().strip()
    coeff = granular_pair_coeff(GLASS["shear_modulus"], GLASS["poisson_ratio"], 0.3).split()
    styles = {
        "granular": ["pair_style granular", " ".join(coeff)],
        "gran/hertz/history": [
            f"pair_style gran/hertz/history {coeff[4]} {coeff[8]} 0.0 0.0 0.3 0",
            "pair_coeff * *",
        ],
    }
    kept = ("neighbor", "neigh_modify", "timestep", "fix integrate", "fix damping")
    setup = [line for line in deck.text.splitlines() if line.startswith(kept)]

    def part(restart, pair, tag, write=None):
        lines = ["units si", "atom_style sphere", "boundary p p p", "comm_modify vel yes"]
        read = f"read_data {restart}" if restart.endswith(".data") else f"read_restart {restart}"
        lines += [read, *pair, *setup]
        lines += ["compute p all pressure NULL virial", "thermo_style custom step c_p"]
        if write:
            lines += ["run 500", f"write_restart {write}"]
        return lines + ["run 1000", f'print "PRESSURE_{tag} $(c_p:%.17g)"']

    def lammps(lines, name):
        (tmp_path / f"{name}.in").write_text("\n".join(lines) + "\n")
        subprocess.run(
            [find_lammps(), "-in", f"{name}.in", "-log", f"{name}.log", "-screen", "none"],
            cwd=tmp_path,
            check=True,
        )
        log = (tmp_path / f"{name}.log").read_text()
        return {k: float(v) for k, v in re.findall(r"^PRESSURE_(\w+) (\S+)", log, re.M)}

    # the packing without any history (a data file), for both styles
    header = ["units si", "atom_style sphere", "boundary p p p", "comm_modify vel yes"]
    lammps(
        header + [f"read_restart {start}", *styles["granular"], "write_data state.data"], "to_data"
    )
    for style, pair in styles.items():
        own = f"own_{style.replace('/', '_')}.restart"
        same = lammps(
            part("state.data", pair, "continued", write=own)
            + ["clear"]
            + part(own, pair, "cleared"),
            "session",
        )
        fresh = lammps(part(own, pair, "fresh"), "fresh")["fresh"]
        assert fresh == same["continued"], style
        if style == "granular":
            assert same["cleared"] == same["continued"]
        elif "2021" in lammps_version(find_lammps()):
            assert abs(same["cleared"] / same["continued"] - 1) > 1e-3


def _write(tmp_path, text):
    path = Path(tmp_path) / "scene.toml"
    path.write_text(text)
    return path


def _small_frictional_scene(**overrides):
    """150 beads compressed to phi = 0.66 at 2e-3 D/step and relaxed up to 2000 steps."""
    options = dict(count=150, target_phi=0.66, rate=2e-3, max_steps=2000, window=1000, sample=100)
    return scene_text("hertz_mindlin", **{**options, **overrides})


def test_scene_bench_times_both_engines_and_names_the_cpu(tmp_path, capsys):
    from dem.bench import cpu_model

    path = _write(tmp_path, _small_frictional_scene(checkpoint=1000))
    assert main(["bench", "--scene", str(path), "--lammps", "--threads", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["cpu_model"] == cpu_model() and res["cpu_model"]
    dem_row, lammps_row = res["rows"]
    assert dem_row["engine"] == "dem" and lammps_row["engine"].startswith("LAMMPS")
    for row in (dem_row, lammps_row):
        assert row["count"] == 1 and row["particle_steps_per_s"] > 0
        assert row["particle_steps_per_s"] == pytest.approx(150 * row["steps"] / row["wall_s"])
    assert res["dem_over_lammps_in_loop"]["1"] == pytest.approx(
        dem_row["particle_steps_per_s"] / lammps_row["particle_steps_per_s_in_loop"]
    )


def test_dem_run_again_resumes_a_killed_deck(tmp_path, capsys):
    """``dem run --engine lammps`` over a work directory whose deck (the same one) stopped
    at a checkpoint continues it, and ends where an uninterrupted run ends."""
    path = _write(tmp_path, _small_frictional_scene(checkpoint=500, tolerance=1e-12))
    scene = load_scene(path)
    whole = tmp_path / "whole.h5"
    assert main(["run", str(path), "-o", str(whole), "--engine", "lammps", "-q"]) == 0
    killed = tmp_path / "killed.h5"
    deck = export_deck(scene, tmp_path / "killed.h5.lammps")
    assert run_deck(deck.directory, halt_after_step=600)["status"] == "halted"
    capsys.readouterr()
    assert main(["run", str(path), "-o", str(killed), "--engine", "lammps"]) == 0
    assert "LAMMPS: resuming" in capsys.readouterr().err
    with h5py.File(whole) as a, h5py.File(killed) as b:
        for name in ("position", "state/velocity", "state/spring", "timeseries/pressure_Pa"):
            np.testing.assert_array_equal(a[name][...], b[name][...])


def test_a_small_series_brackets_jamming_alike(tmp_path):
    """300 beads (mu = 0.3, seed 1) compressed to phi = 0.58 and 0.59 and relaxed for up
    to 20 000 steps: on both engines the first is still creeping at the end of its budget
    (pressure decaying, 3.2e6 and 3.3e6 Pa) and the second is steady (2.0e7 and 1.9e7 Pa),
    so both put the onset of a steady jammed state in (0.58, 0.59]. Measured over
    phi = 0.54-0.62: the same verdict at every phi on both engines."""
    from dem.peers.lammps_engine import run_scene

    verdicts = {}
    for phi in (0.58, 0.59):
        text = scene_text(
            "hertz_mindlin",
            count=300,
            target_phi=phi,
            rate=2e-3,
            max_steps=20000,
            window=2000,
            sample=200,
            checkpoint=4000,
            friction=0.3,
            seed=1,
        )
        scene = load_scene(_write(tmp_path, text))
        ours = Run.start(scene, threads=1)
        ours.execute(progress=False)
        theirs = run_scene(scene, tmp_path / f"lammps_{phi}.h5")
        verdicts[phi] = (ours.status, theirs.status)
    assert verdicts[0.58] == ("budget_exhausted", "budget_exhausted")
    assert verdicts[0.59] == ("steady", "steady")
