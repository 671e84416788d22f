"""The study layer: target-independent compression, branching, classification, resuming."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pandas as pd
import pytest

from dem import io, parse_scene
from dem.protocol import Run, compression_plan
from dem.study.index import packing_row
from dem.study.runner import bracket, compress_job, packing_job, run_study
from dem.study.studyfile import load_study, parse_study

from .builders import STUDY, scene_text, tiny_study


def _scene(law, target, **kw):
    return scene_text(
        law,
        count=80,
        target_phi=target,
        rate=kw.pop("rate", 1e-3),
        max_steps=3000,
        window=10**6,
        sample=250,
        checkpoint=1000,
        **kw,
    )


def test_compression_plan_is_the_same_path_for_every_target():
    """Compressions to phi_1 < phi_2 share every step but phi_1's last (issue: one
    compression per series); the gas schedule keeps that property."""
    extra = "gas_compression_rate_diameter_per_step = 4e-3\ngas_phi = 0.45\n"
    for schedule in ("", extra):
        low = parse_scene(
            _scene("linear", 0.62).replace(
                "[protocol.relaxation]", schedule + "[protocol.relaxation]"
            )
        )
        high = parse_scene(
            _scene("linear", 0.70).replace(
                "[protocol.relaxation]", schedule + "[protocol.relaxation]"
            )
        )
        radius = np.full(80, 1e-6)
        a = compression_plan(low, radius, 1e-5)
        b = compression_plan(high, radius, 1e-5)
        assert a.shared_steps(b) == a.n_steps - 1
        assert b.n_steps > a.n_steps
        box = 1e-5
        for k in range(a.n_steps - 1):
            step, _ = a.box_step(k, box)
            assert step == b.box_step(k, box)[0]
            box += step
        last, left = a.box_step(a.n_steps - 1, box)
        assert left == 1 and box + last == pytest.approx(a.target_box_length_m, rel=1e-14)


@pytest.mark.parametrize("law", ["hertz_mindlin", "emulsion"])
def test_branched_packing_equals_an_independent_run_bit_for_bit(tmp_path, law):
    """A packing branched off a series' compression (resumed from a stored path state with
    its own target) is the packing an independent `dem run` of its scene makes."""
    high, low = (0.68, 0.655) if law == "hertz_mindlin" else (0.76, 0.72)
    series_text, text = _scene(law, high, rate=2e-4), _scene(law, low, rate=2e-4)
    series = tmp_path / "series"
    summary = compress_job(
        {
            "dir": str(series),
            "scene_toml": series_text.replace("max_steps = 3000", "max_steps = 0"),
            "source": "series",
            "base_dir": ".",
            "path_phi_min": 0.3,
            "series": "s",
        }
    )
    assert len(summary["path_states"]) >= 2
    branch = tmp_path / "branch.h5"
    row = packing_job(
        {
            "file": str(branch),
            "scene_toml": text,
            "series_scene_toml": series_text,
            "source": "branch",
            "base_dir": ".",
            "series_dir": str(series),
            "path_states": summary["path_states"],
            "series": "s",
            "role": "target",
        }
    )
    independent = tmp_path / "independent.h5"
    run = Run.start(parse_scene(text))
    run.execute(writer=lambda r: io.write_run(independent, r), progress=False)
    assert row["target_phi"] == low and row["phi"] == pytest.approx(low, rel=1e-12)
    names = [
        "position",
        "state/velocity",
        "state/force",
        "timeseries/pressure_Pa",
        "timeseries/step",
        "contacts/normal_force",
    ]
    if law == "hertz_mindlin":
        names += ["state/spring", "state/angular_velocity", "state/torque"]
    with h5py.File(branch) as a, h5py.File(independent) as b:
        assert a.attrs["scene_toml"] == b.attrs["scene_toml"]
        for name in names:
            np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)


def test_bracket_takes_the_highest_unjammed_below_the_lowest_jammed():
    rows = [
        {"phi": 0.60, "verdict": "unjammed"},
        {"phi": 0.62, "verdict": "undecided"},
        {"phi": 0.63, "verdict": "jammed"},
        {"phi": 0.64, "verdict": "unjammed"},  # above a jammed one: not in the bracket
        {"phi": 0.65, "verdict": "jammed"},
    ]
    assert bracket(rows) == (0.60, 0.63)
    assert np.isnan(bracket(rows[:1])[1])


def test_study_locates_phi_c_and_lists_every_packing(tmp_path):
    """An auto series brackets phi_c between an unjammed and a jammed packing to the
    resolution asked (or says why not), and the index has one row per run file."""
    study = load_study(tiny_study(tmp_path))
    result = run_study(study, tmp_path / "out", workers=1, progress=False)
    index, series = result["index"], result["series"].iloc[0]
    files = sorted((tmp_path / "out" / study.series[0].key).glob("phi_*.h5"))
    assert len(files) == len(index)
    low, high = series["phi_c_bracket_low"], series["phi_c_bracket_high"]
    assert low < high
    assert high - low <= 4e-3 or "undecided" in series["note"]
    assert (index.loc[index.role == "ladder", "verdict"] == "jammed").all()
    jammed = index[index.verdict == "jammed"]
    assert (jammed.pressure_Pa > 0).all()
    unjammed = index[(index.verdict == "unjammed")]
    assert (unjammed.phi <= low).all() or (unjammed.phi > high).any()
    # every scene parameter is a column, and the rate is stated three ways
    for column in (
        "scene.integrator.damping",
        "scene.particles.count",
        "compression_rate_diameter_per_contact_time",
        "compression_speed_m_per_s",
    ):
        assert column in index
    on_disk = pd.read_csv(tmp_path / "out" / "index.csv")
    assert len(on_disk) == len(index)
    # analysis reproduces the row from the file alone
    again = packing_row(files[0])
    stored = index.set_index("run_file").loc[str(files[0])]
    assert again["pressure_Pa"] == stored["pressure_Pa"] and again["verdict"] == stored["verdict"]


def test_a_study_killed_with_sigkill_resumes_without_rerunning_finished_packings(tmp_path):
    study_file = tiny_study(tmp_path)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "dem.cli",
        "study",
        str(study_file),
        "-o",
        str(out),
        "-q",
        "--workers",
        "1",
    ]
    victim = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 300
    while time.time() < deadline and victim.poll() is None:
        if out.joinpath("index.csv").exists() and len(pd.read_csv(out / "index.csv")) >= 3:
            os.killpg(victim.pid, signal.SIGKILL)
            break
        time.sleep(0.2)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL, "the study ended before it could be killed"
    finished = {
        p: p.stat().st_mtime_ns
        for p in out.rglob("phi_*.h5")
        if packing_row(p)["verdict"] != "running"
    }
    assert len(finished) >= 3
    subprocess.run(cmd, check=True, capture_output=True)
    for p, mtime in finished.items():
        assert p.stat().st_mtime_ns == mtime, f"{p.name} was run again"
    resumed = pd.read_csv(out / "index.csv").sort_values("target_phi").reset_index(drop=True)
    whole = run_study(load_study(study_file), tmp_path / "whole", workers=1, progress=False)
    whole = whole["index"].sort_values("target_phi").reset_index(drop=True)
    assert list(resumed.target_phi) == list(whole.target_phi)
    np.testing.assert_array_equal(resumed.pressure_Pa, whole.pressure_Pa)


@pytest.mark.parametrize(
    "edit, message",
    [
        (("phi_resolution = 4e-3", "phi_resolution = 0.5"), r"\[study\] phi_resolution = 0.5"),
        (('scene = "scene.toml"', 'scene = "nope.toml"'), r"scene = 'nope.toml': not found"),
        (('laws = ["emulsion"]', "friction = [0.3]"), "droplets are frictionless"),
        (("seeds = [3]", "seeds = [-1]"), r"seeds = \[-1\]: each must be an integer"),
        (("phi_max = 0.72", "targets = [0.99]"), "targets"),
    ],
)
def test_bad_study_files_name_the_field_and_range(tmp_path, edit, message):
    path = tiny_study(tmp_path)
    with pytest.raises(Exception, match=message):
        parse_study(STUDY.replace(*edit), source=str(path), base_dir=tmp_path)


@pytest.mark.parametrize(
    "pressure, unbalanced, spin, verdict",
    [
        (lambda s: 50.0 + 0.0 * s, 1e-4, 0.0, "jammed"),  # flat, balanced
        (lambda s: 0.0 * s, np.nan, 0.0, "unjammed"),  # decayed to nothing
        (lambda s: 50.0 * np.exp(-s / 2e5), 1e-4, 0.0, "undecided"),  # still drifting
        (lambda s: 50.0 + 0.0 * s, 0.2, 0.0, "undecided"),  # flat but out of balance
        (lambda s: 50.0 + 0.0 * s, 1e-4, 5e-2, "undecided"),  # balanced, spins trading energy
    ],
)
def test_classifier_on_series_built_to_be_jammed_unjammed_and_drifting(
    pressure, unbalanced, spin, verdict
):
    """The verdict reads the trend of the pressure, the force and torque balance and the
    spin energy; a budget that runs out leaves the state undecided, never jammed."""
    from dem.protocol import relaxation_verdict
    from dem.study.index import verdict_of

    steps = np.arange(0, 20001, 500)
    status, _ = relaxation_verdict(
        steps, pressure(steps), 10000, 1e-3, 1e-6, unbalanced, 1e-2, spin, 1e-3
    )
    assert verdict_of(status or "budget_exhausted") == verdict


def _flat(tree):
    """The floats of a JSON tree, in order."""
    if isinstance(tree, dict):
        return [v for k in sorted(tree) for v in _flat(tree[k])]
    if isinstance(tree, list):
        return [v for x in tree for v in _flat(x)]
    return [tree] if isinstance(tree, float) else []


def _skeleton(tree):
    """A JSON tree with every float replaced by None."""
    if isinstance(tree, dict):
        return {k: _skeleton(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_skeleton(x) for x in tree]
    return None if isinstance(tree, float) else tree


def test_analysis_of_a_stored_study_reproduces_its_stored_tables(tmp_path):
    """`dem analyze` is pure post-processing: on the run files of a stored study it gives
    the stored Table I and fits again (fixtures/studies/tiny_emulsion)."""
    import json
    from pathlib import Path

    from dem.analysis.report import analyze

    stored = Path(__file__).resolve().parents[2] / "fixtures" / "studies" / "tiny_emulsion"
    report = analyze(stored, tmp_path)
    assert "Table I" in report.read_text()
    ours = pd.read_csv(tmp_path / "table1.csv")
    expected = pd.read_csv(stored / "expected" / "table1.csv")
    pd.testing.assert_frame_equal(ours, expected)
    fits = json.loads((tmp_path / "fits.json").read_text())
    expected = json.loads((stored / "expected" / "fits.json").read_text())
    # the fits' numbers to the optimiser's tolerance: their last digits move with the scipy
    # release (1.17 changes them at 1e-8), everything else exactly
    assert _flat(fits) == pytest.approx(_flat(expected), rel=1e-6, abs=1e-12)
    assert _skeleton(fits) == _skeleton(expected)
    assert fits[0]["undecided"], "the fixture has undecided states: they must be listed"
    for u in fits[0]["undecided"]:
        assert f"{u['phi']:.6f}" in report.read_text()


def test_free_spin_is_not_relaxation_but_spin_that_trades_energy_is():
    """A floater spinning at constant energy does no work: only the change of the spin
    energy over the window, relative to the elastic energy, holds a verdict back."""
    from dem.protocol import rotational_energy_change

    assert rotational_energy_change([5.0, 5.0, 5.0], [100.0, 100.0, 100.0]) == 0.0
    assert rotational_energy_change([5.0, 3.0, 1.0], [100.0, 100.0, 100.0]) == pytest.approx(0.04)
    assert rotational_energy_change([], []) == 0.0


def test_dem_study_and_analyze_refuse_bad_input_with_one_line_and_status_2(tmp_path, capsys):
    from dem.cli import main

    path = tiny_study(tmp_path)
    path.write_text(STUDY.replace("scan_step = 0.02", "scan_step = -1"))
    assert main(["study", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "[study] scan_step = -1" in err
    assert main(["analyze", str(tmp_path / "empty")]) == 2
    assert "no run files" in capsys.readouterr().err


def test_a_series_whose_compression_blows_up_goes_on_below_its_last_good_state(tmp_path):
    """Compressing far past the overlap the time step was made for stops the compression
    with the diagnosis (its compress.h5 keeps the last good state); the series is reported
    and goes on with the path below that state, whose packings are the same as any run's."""
    text = scene_text(
        "emulsion",
        count=100,
        target_phi=0.95,
        rate=2e-3,
        max_overlap=0.12,
        sample=100,
        checkpoint=100,
        seed=3,
    )
    (tmp_path / "scene.toml").write_text(text)
    (tmp_path / "study.toml").write_text(STUDY.replace("phi_max = 0.72", "phi_max = 0.95"))
    result = run_study(
        load_study(tmp_path / "study.toml"), tmp_path / "out", workers=1, progress=False
    )
    note = result["series"].iloc[0]["note"]
    # measured: the compression at 1e-3 D/step trips 0.12 at phi ~ 0.68, past phi_c ~ 0.64
    assert "compression blew up" in note and "max_overlap = 0.12" in note
    reached = float(note.split("goes on below phi = ")[1].split(",")[0])
    with h5py.File(tmp_path / "out" / result["series"].iloc[0]["series"] / "compress.h5") as f:
        assert f.attrs["status"] == "blow-up"
        assert reached == pytest.approx(f["timeseries/phi"][-1], abs=1e-5)  # 5 digits
        assert f["timeseries/max_overlap_fraction"][-1] <= 0.12
    index = result["index"]
    assert len(index) >= 6 and index.phi.max() <= reached + 1e-5
    assert (index.verdict == "jammed").any() and (index.verdict == "unjammed").any()
    assert (index.status != "blow-up").all()


def test_a_study_holds_the_time_step_and_max_overlap_fixed(tmp_path):
    """The per-step rate changes its physical meaning with the time-step fraction and with
    max_overlap (where the contact time is taken): one study, one of each."""
    tiny_study(tmp_path)
    other = (tmp_path / "scene.toml").read_text().replace("max_overlap = 0.2", "max_overlap = 0.1")
    (tmp_path / "other.toml").write_text(other)
    text = STUDY + '\n[[series]]\nname = "em2"\nscene = "other.toml"\nphi_max = 0.72\n'
    with pytest.raises(Exception, match=r"\[integrator\] max_overlap = 0.1 differs from 0.2"):
        parse_study(text, source="study.toml", base_dir=tmp_path)


def test_two_studies_in_one_directory_are_refused(tmp_path):
    """A second `dem study` on a directory in use would race the first for its files."""
    from dem.study.runner import StudyLocked, _lock

    out = tmp_path / "out"
    out.mkdir()
    held = _lock(out)
    with pytest.raises(StudyLocked, match="another dem study is running"):
        run_study(load_study(tiny_study(tmp_path)), out, workers=1, progress=False)
    held.close()


def test_a_series_folder_holding_another_compression_is_refused(tmp_path):
    """Resuming must not mix runs of two scenes: a changed study file stops with a message."""
    from dem.study.runner import StudyMismatch

    spec = {
        "dir": str(tmp_path / "series"),
        "scene_toml": _scene("linear", 0.66).replace("max_steps = 3000", "max_steps = 0"),
        "source": "series",
        "base_dir": ".",
        "path_phi_min": 0.5,
        "series": "s",
    }
    compress_job(spec)
    with pytest.raises(StudyMismatch, match="another scene"):
        compress_job(dict(spec, scene_toml=spec["scene_toml"].replace("0.66", "0.67")))
