"""dem trade: grid files refused at the door, errors against a reference computed right,
presets matched with the point that has their knobs, and a tiny grid run end to end."""

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dem.analysis.figures import pareto_front
from dem.analysis.trade import (
    MATCH_COLUMNS,
    _knobs_of,
    _reference_values,
    errors_against_reference,
    knob_values,
    summarise_points,
    write_trade_table,
)
from dem.cli import TRADES
from dem.cli import main as dem_main
from dem.scene import SceneError
from dem.study.studyfile import load_study
from dem.study.trade import load_trade, parse_trade, point_study, run_trade

from .builders import scene_text

ROOT = Path(__file__).resolve().parents[2]

# a grid of two points (the reference and the baseline) of a few dozen droplets, fast
GRID = """
[trade]
name = "tiny"
seeds = [3]
phi_above_phi_c = 0.01
[trade.study]
phi_resolution = 1e-2
path_phi_min = 0.45
scan_step = 0.03
[trade.study.ladder]
delta_phi_min = 5e-3
delta_phi_max = 0.05
count = 4
[[system]]
name = "em"
scene = "scene.toml"
law = "emulsion"
phi_max = 0.72
[baseline]
particles = 50
compression_rate_diameter_per_step = 1e-3
schedule = "constant"
relaxation = "short"
relaxation_method = "damped"
time_step_fraction = 0.1
[reference]
particles = 60
[relaxations.short]
max_steps = 6000
window_steps = 1500
pressure_tolerance = 2e-3
[schedules.constant]
"""


def _grid(tmp_path, text=GRID):
    (tmp_path / "scene.toml").write_text(
        scene_text("emulsion", count=50, target_phi=0.72, sample=250, checkpoint=1000, seed=3)
    )
    (tmp_path / "grid.toml").write_text(text)
    return tmp_path / "grid.toml"


@pytest.mark.parametrize(
    "edit, message",
    [
        (("seeds = [3]", "seeds = []"), r"\[trade\] seeds = \[\]: must be a non-empty list"),
        (
            ("phi_above_phi_c = 0.01", "phi_above_phi_c = 0.5"),
            r"\[trade\] phi_above_phi_c = 0.5: must be a number in \(0, 0.1\]",
        ),
        (
            ('relaxation_method = "damped"', 'relaxation_method = "cg"'),
            r"point reference: \[protocol.relaxation\] method = 'cg': "
            r"must be one of 'damped', 'fire'",
        ),
        (('schedule = "constant"', 'schedule = "slow"'), r"must name a \[schedules.NAME\]"),
        (
            ("particles = 50", "particles = 2"),
            r"point baseline: \[particles\] count = 2: too few particles",
        ),
        (
            ("time_step_fraction = 0.1", "time_step_fraction = 3.0"),
            r"\[integrator\] time_step_fraction = 3.0: .*allowed range \(0, 0.408\]",
        ),
        (("[reference]", "[vary]\nparticles = [50]\n[reference]"), "repeats the baseline"),
        (("window_steps = 1500", "window = 1500"), r"\[relaxations.short\] window: unknown field"),
        (("[schedules.constant]", "[schedules.constant]\n[extra]"), r"\[extra\]: unknown table"),
        (('law = "emulsion"', "friction = 0.3"), "droplets are frictionless"),
        (("particles = 50\n", ""), r"\[baseline\] particles = None: is required"),
    ],
)
def test_bad_grid_files_are_refused_in_one_line_naming_file_field_and_range(
    tmp_path, edit, message
):
    path = _grid(tmp_path)
    assert edit[0] in GRID
    with pytest.raises(SceneError, match=message) as err:
        parse_trade(GRID.replace(*edit), source=str(path), base_dir=tmp_path)
    text = str(err.value)
    assert text.startswith(str(path)) and "\n" not in text


def test_dem_trade_refuses_a_bad_grid_with_status_2_and_one_line(tmp_path, capsys):
    path = _grid(tmp_path, GRID.replace("seeds = [3]", "seeds = [3, 3]"))
    assert dem_main(["trade", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "seeds = [3, 3]: lists a seed twice" in err


@pytest.mark.parametrize("name", ["default", "emulsion", "larger"])
def test_the_bundled_grids_are_valid(name):
    grid = load_trade(TRADES / f"{name}.toml")
    assert grid.points[0].name == "reference" and grid.points[1].name == "baseline"
    assert len({p.name for p in grid.points}) == len(grid.points)


def test_the_bundled_grid_is_valid_and_its_baseline_is_the_quick_presets_granular_series():
    """The README places quick on the plot as measured: that holds only while quick's
    granular series at 1e-4 D/step has every knob of the default grid's baseline."""
    grid = load_trade(TRADES / "default.toml")
    granular = next(s for s in grid.systems if s.name == "granular")
    baseline = next(p for p in grid.points if p.name == "baseline")
    rate5 = next(p for p in grid.points if p.name == "rate=1e-05")
    quick = load_study(ROOT / "dem" / "data" / "studies" / "quick.toml")
    series = {s.group: s for s in quick.series}
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        for point, group in (
            (baseline, "granular-mu0.3-rate0.0001"),
            (rate5, "granular-mu0.3-rate1e-5"),
        ):
            study = point_study(grid, granular, point, 1, Path(tmp) / point.name)
            ours = knob_values(study)
            theirs = _knobs_of(series[group], quick.phi_resolution)
            assert {c: ours[c] for c in MATCH_COLUMNS} == {c: theirs[c] for c in MATCH_COLUMNS}
        # and a point that differs in one knob does not match
        loose = next(p for p in grid.points if p.name == "relaxation=loose")
        other = knob_values(point_study(grid, granular, loose, 1, Path(tmp) / "loose"))
        theirs = _knobs_of(series["granular-mu0.3-rate0.0001"], quick.phi_resolution)
        assert other["relaxation_max_steps"] != theirs["relaxation_max_steps"]


def _runs(point, seeds, phi_c, z_c, alpha, beta, pressure, wall):
    return pd.DataFrame(
        {
            "system": "s",
            "point": point,
            "knob": point,
            "seed": seeds,
            "phi_c": phi_c,
            "Z_c": z_c,
            "alpha": alpha,
            "beta": beta,
            "pressure_at_delta_phi": pressure,
            "wall_s": wall,
            "resumed": False,
            "n_packings": 10,
            "n_undecided": 1,
        }
    )


def test_errors_are_estimates_minus_the_reference_seed_mean_with_the_range_over_seeds():
    """A synthetic reference (two seeds) and a point (two seeds) whose errors are known by
    hand: differences from the reference's mean, pressure ratios to its geometric mean."""
    ref = _runs(
        "reference",
        [1, 2],
        [0.640, 0.642],
        [6.0, 6.2],
        [1.5, 1.7],
        [0.5, 0.7],
        [1.0, 4.0],
        [100.0, 120.0],
    )
    point = _runs(
        "fast",
        [1, 2],
        [0.650, 0.630],
        [5.0, math.nan],
        [1.0, 1.2],
        [0.6, 0.6],
        [2.0, 8.0],
        [10.0, 14.0],
    )
    ref["phi_c_bracket_mid"] = [0.645, 0.647]
    point["phi_c_bracket_mid"] = [0.650, 0.652]
    reference = _reference_values(ref)
    assert reference["phi_c"] == pytest.approx(0.641)
    assert reference["pressure_at_delta_phi"] == pytest.approx(2.0)  # sqrt(1 * 4)
    runs = errors_against_reference(pd.concat([ref, point], ignore_index=True), reference)
    fast = runs[runs.point == "fast"]
    np.testing.assert_allclose(fast.phi_c_error, [0.009, -0.011], atol=1e-12)
    np.testing.assert_allclose(fast.pressure_at_delta_phi_error, [0.0, 3.0])
    table = summarise_points(runs).set_index("point")
    f = table.loc["fast"]
    assert f.phi_c_error == pytest.approx(-0.001)
    assert (f.phi_c_error_low, f.phi_c_error_high) == pytest.approx((-0.011, 0.009))
    assert f.abs_phi_c_error_mean == pytest.approx(0.010)
    # the bracket's midpoint is compared the same way, independently of the fit
    assert f.phi_c_bracket_mid_error == pytest.approx(0.005)
    assert (f.phi_c_bracket_mid_error_low, f.phi_c_bracket_mid_error_high) == pytest.approx(
        (0.004, 0.006)
    )
    # a record written before a quantity was estimated gives nan, not a crash
    old = summarise_points(errors_against_reference(point.drop(columns="beta"), reference))
    assert math.isnan(old.beta_error.iloc[0]) and old.beta_seeds_fitted.iloc[0] == 0
    # a seed without a fit is left out of the mean, and the count says so
    assert f.Z_c_error == pytest.approx(5.0 - 6.1) and f.Z_c_seeds_fitted == 1
    assert f.pressure_at_delta_phi_rel_error == pytest.approx(1.5)
    assert (f.wall_time_s_mean, f.wall_time_s_low, f.wall_time_s_high) == (12.0, 10.0, 14.0)
    # the reference against itself: the scatter of its own seeds, centred on zero
    r = table.loc["reference"]
    assert r.phi_c_error == pytest.approx(0.0, abs=1e-12)
    assert (r.phi_c_error_low, r.phi_c_error_high) == pytest.approx((-0.001, 0.001))


def test_the_pareto_front_keeps_the_points_no_other_beats_on_cost_and_error():
    cost = [1.0, 2.0, 3.0, 4.0, 2.5, np.nan]
    error = [0.5, 0.6, 0.1, 0.05, 0.1, 0.0]
    # (2, 0.6) is beaten by (1, 0.5); (3, 0.1) by (2.5, 0.1); the nan point is left out
    assert pareto_front(cost, error) == [0, 4, 3]


@pytest.mark.slow
def test_a_tiny_grid_runs_end_to_end_and_writes_the_table_and_the_plot(tmp_path):
    """Two points of 50 and 60 droplets, one seed: each a study, then the table (units in
    the column names, the reference's own error zero) and the Pareto plot; a second call
    runs nothing."""
    grid = load_trade(_grid(tmp_path))
    records = run_trade(grid, tmp_path / "out", progress=False)
    assert [r["point"] for r in records] == ["reference", "baseline"]
    assert all(r["wall_s"] > 0 and r["cpu_s"] > 0 for r in records)
    table = write_trade_table(grid, records, tmp_path / "out")
    points = pd.read_csv(table["files"]["points"])
    for column in (
        "n_particles",
        "compression_rate_diameter_per_step",
        "time_step_fraction",
        "relaxation_max_steps",
        "wall_time_s_mean",
        "cpu_time_s_mean",
        "phi_c_error",
        "Z_c_error",
        "alpha_error",
        "beta_error",
        "pressure_at_delta_phi_rel_error",
        "pressure_at_delta_phi_Pa_mean",
        "cpu_model",
        "jamming_version",
    ):
        assert column in points, column
    assert list(points.point) == ["reference", "baseline"]
    ref = points.set_index("point").loc["reference"]
    assert ref.phi_c_error == 0.0 or math.isnan(ref.phi_c_error)
    runs = pd.read_csv(table["files"]["runs"])
    assert {"seed", "scene_file", "law", "jamming_version"} <= set(runs.columns)
    assert table["files"]["pareto_em"].stat().st_size > 10_000
    again = run_trade(grid, tmp_path / "out", progress=False)
    assert [r["wall_s"] for r in again] == [r["wall_s"] for r in records]


def test_the_table_of_stored_runs_has_units_in_its_columns_and_a_plot(tmp_path):
    """The stored tiny study (fixtures/studies/tiny_emulsion) as the reference and as the
    baseline of a grid: the table is made from the run files alone, the baseline's errors
    are zero since its runs are the reference's, and the plot is written."""
    stored = ROOT / "fixtures" / "studies" / "tiny_emulsion"
    grid = load_trade(_grid(tmp_path))
    records = []
    for point in ("reference", "baseline"):
        directory = tmp_path / "out" / "em" / point / "seed3"
        shutil.copytree(stored, directory)
        study = directory / "study.toml"
        scene = ROOT / "fixtures" / "studies" / "tiny_emulsion_scene.toml"
        study.write_text(study.read_text().replace('"tiny_emulsion_scene.toml"', f'"{scene}"'))
        records.append(
            dict(
                system="em",
                point=point,
                knob=point,
                seed=3,
                directory=str(directory),
                wall_s=10.0,
                cpu_s=9.0,
                resumed=False,
                threads_per_run=1,
                cpu_model="test",
                load_average_1min_start=1.0,
                load_average_1min_end=1.0,
            )
        )
    table = write_trade_table(grid, records, tmp_path / "out")
    points = table["points"].set_index("point")
    assert points.loc["baseline", "phi_c_error"] == pytest.approx(0.0, abs=1e-12)
    assert np.isfinite(points.loc["baseline", "phi_c_mean"])
    assert table["files"]["pareto_em"].exists()
    assert "| baseline |" in table["files"]["markdown"].read_text()


def test_a_fire_point_of_a_frictional_system_is_refused_naming_the_point(tmp_path):
    text = (
        (TRADES / "default.toml")
        .read_text()
        .replace("[vary]", '[vary]\nrelaxation_method = ["fire"]')
    )
    with pytest.raises(
        SceneError,
        match=r"point method=fire: \[protocol.relaxation\] method = "
        r"'fire': needs a frictionless law \(friction = 0.3\)",
    ):
        parse_trade(text, source="default.toml", base_dir=TRADES)


def test_a_run_without_packings_is_flagged_with_its_series_note(tmp_path):
    # a compression that blew up leaves no packing; the trade counts the seed as flagged
    from dem.analysis.trade import run_estimates

    (tmp_path / "series.csv").write_text(
        "series,group,note\ngranular-seed1,granular,the compression blew up: overlap xi/R = 0.1\n"
    )
    out = run_estimates(tmp_path, 0.01)
    assert out["n_packings"] == 0 and out["n_flags"] == 1
    assert out["flags"] == "no relaxed packings; the compression blew up: overlap xi/R = 0.1"
