"""emulsion-fit bench --trade: one knob per configuration, errors summarised over seeds as
the table says, and (slow) a one-fit table written end to end."""

import csv
import math

import pytest

from emulsion_fit.bench import TRADE_COLUMNS, TRADE_ROWS, run_trade, trade_knobs, trade_summary
from emulsion_fit.cli import main


def test_each_trade_configuration_changes_only_its_own_knob():
    """The table varies one knob at a time from the default: a configuration that changed
    two would be read as the trade of one."""
    default = trade_knobs({}, {})
    columns = {
        "voxel_size_um": {"voxel_size_um"},
        "noise": {"photons_per_grey", "read_noise_grey"},
        "n_sweeps": {"n_sweeps"},
        "polish_iterations": {"polish_iterations"},
        "area_estimator": {"area_estimator"},
    }
    assert TRADE_ROWS[0][1] == "default"
    for label, knob, synth_kw, fit_kw in TRADE_ROWS[1:]:
        changed = {k for k, v in trade_knobs(synth_kw, fit_kw).items() if v != default[k]}
        assert changed and changed <= columns[knob], label


def test_the_summary_averages_the_seeds_and_counts_failed_fits():
    rows = [
        dict(
            configuration="x",
            knob="n_sweeps",
            b_error=0.02,
            a_rel_error=-0.10,
            n_contacts=300,
            wall_time_s=10.0,
            cpu_time_s=9.0,
        ),
        dict(
            configuration="x",
            knob="n_sweeps",
            b_error=-0.04,
            a_rel_error=0.30,
            n_contacts=310,
            wall_time_s=30.0,
            cpu_time_s=20.0,
        ),
        dict(
            configuration="x",
            knob="n_sweeps",
            error="too few contacts",
            wall_time_s=5.0,
            cpu_time_s=5.0,
        ),
    ]
    (s,) = trade_summary(rows)
    assert (s["seeds"], s["failed"]) == (3, 1)
    assert s["b_error_mean"] == pytest.approx(-0.01)
    assert (s["b_error_low"], s["b_error_high"]) == (-0.04, 0.02)
    assert s["abs_b_error_mean"] == pytest.approx(0.03)
    assert s["abs_a_rel_error_mean"] == pytest.approx(0.20)
    assert (s["abs_a_rel_error_low"], s["abs_a_rel_error_high"]) == (0.10, 0.30)
    # a failed fit costs time too: its wall time is counted
    assert s["wall_time_s_median"] == 10.0 and s["wall_time_s_high"] == 30.0


def test_trade_and_robustness_together_are_refused_in_one_line(tmp_path, capsys):
    assert main(["bench", str(tmp_path / "t.md"), "--trade", "--robustness"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--trade and --robustness" in err


@pytest.mark.slow
def test_a_one_fit_trade_writes_its_table_its_summary_and_its_plot(tmp_path):
    """One configuration (no annealing: the cheapest) on one 20 um stack: the CSV has the
    columns with their units and the provenance, the plot is written, and a second call
    reads the row instead of fitting again."""
    out = tmp_path / "trade.md"
    rows, summary = run_trade(
        str(out), box_length_um=20.0, seeds=(1,), rows=[TRADE_ROWS[5]], progress=False
    )
    with open(tmp_path / "trade.csv") as fh:
        table = list(csv.DictReader(fh))
    assert list(table[0]) == TRADE_COLUMNS
    assert table[0]["seed"] == "1" and table[0]["jamming_version"]
    assert float(table[0]["wall_time_s"]) > 0
    if not table[0]["error"]:
        assert math.isclose(float(table[0]["b_error"]), float(table[0]["b"]) - 0.78)
    assert (tmp_path / "trade_pareto.png").stat().st_size > 10_000
    again, _ = run_trade(
        str(out), box_length_um=20.0, seeds=(1,), rows=[TRADE_ROWS[5]], progress=False
    )
    assert again[0]["wall_time_s"] == pytest.approx(rows[0]["wall_time_s"])
