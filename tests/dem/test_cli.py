"""The command line: run, resume, measure (including a packing file it did not write)."""

import json
import math

import h5py
import numpy as np
import pytest

from dem.cli import main

from .builders import GLASS, overlapping_packing, scene_text


def hertz_pressure_reference(x, r, box):
    """(1/3V) sum r_ij . F_ij with Eq. 1 over minimum-image pairs, plain numpy."""
    k_n = 4 * GLASS["shear_modulus"] / (1 - GLASS["poisson_ratio"])
    total, contacts = 0.0, 0
    for i in range(len(r)):
        d = x[i] - x[i + 1 :]
        d -= box * np.rint(d / box)
        dist = np.linalg.norm(d, axis=1)
        xi = 0.5 * (r[i] + r[i + 1 :] - dist)
        touch = xi > 0
        reff = 2 * r[i] * r[i + 1 :][touch] / (r[i] + r[i + 1 :][touch])
        total += np.sum(dist[touch] * 2 / 3 * k_n * np.sqrt(reff) * xi[touch] ** 1.5)
        contacts += touch.sum()
    return total / (3 * box**3), contacts


def test_measure_reads_a_minimal_packing_file(tmp_path, capsys):
    x, r, box = overlapping_packing(120, 0.66, 31)
    path = tmp_path / "packing.h5"
    with h5py.File(path, "w") as f:
        f["position"] = x
        f["radius"] = r
        f.attrs["box_length"] = box
    scene = tmp_path / "glass.toml"
    scene.write_text(scene_text("hertz_mindlin", friction=0.0))
    assert main(["measure", str(path), "--scene", str(scene), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "n_particles",
        "phi",
        "pressure_Pa",
        "stress_Pa",
        "coordination_number",
        "n_contacts",
        "n_floaters",
    ):
        assert key in out
    p, m = hertz_pressure_reference(x, r, box)
    assert out["pressure_Pa"] == pytest.approx(p, rel=1e-12)
    assert out["n_contacts"] == m and out["n_particles"] == 120
    assert np.asarray(out["stress_Pa"]).shape == (3, 3)
    assert out["phi"] == pytest.approx(4 / 3 * math.pi * np.sum(r**3) / box**3)
    assert out["coordination_number"] == pytest.approx(2 * m / (120 - out["n_floaters"]))


def test_measure_an_empty_contact_set(tmp_path, capsys):
    """A dilute gas: no contact, zero pressure, everybody a floater, Z = 0 (not nan)."""
    rng = np.random.default_rng(0)
    path = tmp_path / "gas.h5"
    with h5py.File(path, "w") as f:
        f["position"] = np.array([[1e-4, 1e-4, 1e-4], [5e-4, 5e-4, 5e-4]]) + rng.uniform(
            0, 1e-5, (2, 3)
        )
        f["radius"] = np.full(2, 1e-4)
        f.attrs["box_length"] = 1e-3
    scene = tmp_path / "glass.toml"
    scene.write_text(scene_text("hertz_mindlin"))
    assert main(["measure", str(path), "--scene", str(scene), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_contacts"] == 0 and out["pressure_Pa"] == 0.0
    assert out["n_floaters"] == 2 and out["coordination_number"] == 0.0


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda f: f.attrs.__delitem__("box_length"), "missing root attribute 'box_length'"),
        (lambda f: f.__delitem__("radius"), "missing root dataset 'radius'"),
        (lambda f: f["position"].__setitem__((0, 0), 2e-3), r"must lie inside \[0, box_length\)"),
    ],
)
def test_measure_rejects_bad_packing_files(tmp_path, capsys, edit, message):
    x, r, box = overlapping_packing(120, 0.66, 31)
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as f:
        f["position"] = x
        f["radius"] = r
        f.attrs["box_length"] = box
        edit(f)
    scene = tmp_path / "glass.toml"
    scene.write_text(scene_text("hertz_mindlin"))
    assert main(["measure", str(path), "--scene", str(scene)]) == 2
    err = capsys.readouterr().err
    assert "bad.h5" in err and len(err.strip().splitlines()) == 1
    import re

    assert re.search(message, err)


def test_run_then_measure_then_resume(tmp_path, capsys):
    scene = tmp_path / "small.toml"
    scene.write_text(scene_text("emulsion", target_phi=0.7, max_steps=4000))
    out = tmp_path / "run.h5"
    assert main(["run", str(scene), "-o", str(out), "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] in ("steady", "budget_exhausted") and summary["pressure_Pa"] > 0
    assert main(["measure", str(out), "--json"]) == 0  # the stored scene is enough
    measured = json.loads(capsys.readouterr().out)
    assert measured["pressure_Pa"] == pytest.approx(summary["pressure_Pa"], rel=1e-12)
    assert main(["run", "--resume", str(out)]) == 0
    assert "already finished" in capsys.readouterr().out


def test_bench_prints_the_promised_figures(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("JAMMING_CACHE", str(tmp_path))
    assert (
        main(
            [
                "bench",
                "--n",
                "300",
                "--steps",
                "50",
                "--law",
                "frictionless_hertz",
                "--threads",
                "1",
                "--repeat",
                "2",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    for key in ("particle_steps_per_s", "n_particles", "contacts_per_particle", "threads"):
        assert key in out
    assert out["n_particles"] == 300 and out["particle_steps_per_s"] > 0
    (entry,) = out["results"]
    assert len(entry["wall_s_all"]) == 2 and entry["wall_s"] == min(entry["wall_s_all"])
    assert 0 < entry["neighbour_list_build_s"] < entry["wall_s"]
    assert 0 <= entry["unbalanced_force_ratio"] < 0.1
    assert main(["bench", "--repeat", "0"]) == 2
    assert main(["bench", "--n", "many"]) == 2
    assert main(["bench", "--n", "100003"]) == 2  # above 20000 only N = k^3 m tiles
    assert "--n 100003" in capsys.readouterr().err


def test_plot_draws_the_time_series(tmp_path, capsys):
    scene = tmp_path / "small.toml"
    scene.write_text(scene_text("linear", target_phi=0.7, max_steps=2000))
    out = tmp_path / "run.h5"
    assert main(["run", str(scene), "-o", str(out), "-q"]) == 0
    assert main(["plot", str(out), "-o", str(tmp_path / "ts.png")]) == 0
    assert (tmp_path / "ts.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("sweep", ["time_step", "skin"])
def test_bench_sweeps_print_their_tables(sweep, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("JAMMING_CACHE", str(tmp_path))
    assert (
        main(["bench", "--sweep", sweep, "--n", "300", "--law", "frictionless_hertz", "--json"])
        == 0
    )
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert len(rows) == 5
    if sweep == "time_step":  # the error grows with the step, as dt^2
        errors = [r["max_relative_energy_error"] for r in rows]
        assert errors == sorted(errors) and errors[-1] / errors[2] > 4
