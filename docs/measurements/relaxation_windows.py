"""Relaxation lengths of the trade grids' packings, by distance from phi_c.

Reads the study directories of ``dem trade`` runs (``DIR/<system>/<point>/seed<k>/`` with
``index.csv`` and ``series.csv``), writes one row per packing to ``relaxation_lengths.csv``
beside this file, and prints the mean length in windows per interval of phi - phi_c (the
series' own bracket midpoint) for each (frictional, relaxation method): the values of
``dem.plan.RELAXATION_WINDOWS``.

    python docs/measurements/relaxation_windows.py /tmp/trade_runs/default /tmp/trade_runs/emulsion
"""

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from dem.plan import RELAXATION_EDGES

OUT = Path(__file__).with_name("relaxation_lengths.csv")


def packings(trade_dirs):
    rows = []
    for trade in trade_dirs:
        for index in sorted(Path(trade).glob("*/*/seed*/index.csv")):
            series_file = index.with_name("series.csv")
            if not series_file.exists():  # a study still running
                continue
            d = pd.read_csv(index)
            s = pd.read_csv(series_file).set_index("series")
            mid = 0.5 * (s["phi_c_bracket_low"] + s["phi_c_bracket_high"])
            rx = "scene.protocol.relaxation."
            method = d[rx + "method"] if rx + "method" in d else "damped"
            rows.append(
                pd.DataFrame(
                    {
                        "study": str(index.parent.relative_to(Path(trade).parent)),
                        "series": d["series"],
                        "role": d["role"],
                        "n_particles": d["n_particles"],
                        "friction": d["friction"],
                        "relaxation_method": method,
                        "relaxation_max_steps": d[rx + "max_steps"],
                        "relaxation_window_steps": d[rx + "window_steps"],
                        "phi": d["phi"],
                        "phi_c_bracket_mid": d["series"].map(mid),
                        "verdict": d["verdict"],
                        "status": d["status"],
                        "relaxation_steps": d["relaxation_steps"],
                    }
                )
            )
    return pd.concat(rows, ignore_index=True)


def table(d):
    d = d.assign(
        distance=d["phi"] - d["phi_c_bracket_mid"],
        windows=d["relaxation_steps"] / d["relaxation_window_steps"],
        budget_windows=d["relaxation_max_steps"] / d["relaxation_window_steps"],
        frictional=d["friction"] > 0,
    )
    d = d[np.isfinite(d["distance"])]
    d["interval"] = np.searchsorted(RELAXATION_EDGES, d["distance"], side="right")
    # budgets of 40 windows: shorter ones cut the long relaxations near phi_c
    full = d[d["budget_windows"] >= 40]
    out = full.groupby(["frictional", "relaxation_method", "interval"])["windows"].agg(
        ["size", "mean", "median"]
    )
    out["fraction_of_budget"] = (
        (d["windows"] / d["budget_windows"])
        .groupby([d["frictional"], d["relaxation_method"], d["interval"]])
        .mean()
    )
    return out


if __name__ == "__main__":
    d = packings(sys.argv[1:])
    d.to_csv(OUT, index=False)
    print(f"{len(d)} packings of {d['study'].nunique()} studies -> {OUT}")
    print("intervals of phi - phi_c between", RELAXATION_EDGES)
    print(table(d).round(2).to_string())
