"""Command line: end to end on a committed fixture, and one-line errors for bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from emulsion_fit.cli import main
from emulsion_fit.lawfile import read_law

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FIXTURES = os.path.join(ROOT, "fixtures", "stacks")

SMALL = os.path.join(FIXTURES, "small_b078_seed3.h5")


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "emulsion_fit.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def small_fit(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "law.json"
    p = run("fit", SMALL, "-o", str(out), "--sweeps", "20", "--bootstrap", "200", "--no-progress")
    assert p.returncode == 0, p.stderr
    return out, p.stdout


def test_fit_writes_valid_law_with_provenance(small_fit):
    out, stdout = small_fit
    law = read_law(str(out))
    assert law["provenance"]["input_sha256"] and len(law["provenance"]["input_sha256"]) == 64
    assert law["provenance"]["options"]["n_sweeps"] == 20
    assert law["n_contacts"] >= 20
    assert "annealing changed b by" in stdout
    assert os.path.exists(law["provenance"]["results_file"])


def test_fixture_plant_is_recovered_within_its_interval(small_fit):
    # the committed fixture has ~50 usable contacts: b = 0.78 within +-0.15 and a within 20 %;
    # the tight +-0.03 check is the slow 300-contact test
    law = read_law(str(small_fit[0]))
    assert abs(law["area_exponent"] - 0.78) < 0.15
    assert abs(law["area_prefactor"] / 2.67 - 1) < 0.2
    before = law["fit_report"]["before_annealing"]
    assert before is None or abs(before["area_exponent"] - 0.78) > abs(law["area_exponent"] - 0.78)


def test_score_reports_recall_and_errors(small_fit):
    out, _ = small_fit
    p = run("score", SMALL, str(out), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["annealed"]["recall"] > 0.9
    assert s["annealed"]["whole_centre_rms_um"] < s["initial"]["whole_centre_rms_um"]
    assert s["contacts_after"]["xi_rms_um"] < 0.02


def test_plot_writes_two_figures(small_fit, tmp_path):
    out, _ = small_fit
    p = run("plot", SMALL, str(out), "-o", str(tmp_path / "f"))
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "f_fig1.png").exists() and (tmp_path / "f_fig2.png").exists()


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["fit", "/no/such.h5", "-o", "x.json"], "no such file"),
        (
            ["fit", SMALL, "-o", "x.json", "--voxel-size", "0.2", "0.2", "0.4", "--sweeps", "0"],
            "voxel_size_um",
        ),
        (["fit", SMALL, "-o", "x.json", "--voxel-size", "400", "200", "200"], "voxel_size_um"),
        (["synth", "x.h5", "--volume-fraction", "2"], "volume_fraction"),
        (["fit", SMALL], "--output"),
        (["fit", SMALL, "-o", "x.json", "--matched-rounds", "0"], "matched_rounds"),
        (["synth", "x.h5", "--box-length-um", "-3"], "box-length-um"),
    ],
)
def test_bad_input_gives_one_line_error_and_nonzero_exit(args, fragment, tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "emulsion_fit.cli", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert p.returncode == 2
    lines = [line for line in p.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and fragment in lines[0] and lines[0].startswith("emulsion-fit: error")


def test_tiff_input_needs_voxel_size(tmp_path):
    import tifffile

    from emulsion_fit.stack_io import read_stack

    img = np.random.default_rng(0).integers(0, 255, (8, 16, 16), dtype=np.uint8)
    p = tmp_path / "s.tif"
    tifffile.imwrite(str(p), img)
    assert main(["fit", str(p), "-o", str(tmp_path / "l.json")]) == 2
    s = read_stack(str(p), voxel_size_um=(0.4, 0.2, 0.2))
    assert s.image.shape == (8, 16, 16) and np.all(s.voxel_size_um == [0.4, 0.2, 0.2])


def test_synth_records_seed_and_version(tmp_path):
    import h5py

    out = tmp_path / "s.h5"
    assert main(["synth", str(out), "--box-length-um", "20", "--seed", "9"]) == 0
    with h5py.File(out, "r") as f:
        assert f.attrs["seed"] == 9 and f.attrs["version"]
        assert "truth" in f and f["image"].dtype == np.uint8
        assert list(f["image"].attrs["voxel_size_um"]) == [0.4, 0.2, 0.2]


@pytest.mark.parametrize("name,a,b", [("small_b070_a200_seed5.h5", 2.0, 0.70)])
def test_other_fixture_plant_is_recovered_loosely(name, a, b):
    # a second plant on a committed fixture (~40 usable contacts): b within 0.15, a within 25 %
    from emulsion_fit.pipeline import fit_stack
    from emulsion_fit.stack_io import read_stack

    r = fit_stack(
        read_stack(os.path.join(FIXTURES, name)), progress=False, n_sweeps=20, n_bootstrap=100
    )
    assert abs(r.fit_after.area_exponent - b) < 0.15
    assert abs(r.fit_after.area_prefactor / a - 1) < 0.25
    # its facets are the estimators' discs: the estimator check stays silent (0.56 sigma)
    assert r.checks["estimator_split"]["sigmas"] < 3
