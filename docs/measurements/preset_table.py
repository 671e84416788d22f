"""The README's preset table from several ``dem trade`` outputs.

Each grid places every preset series: measured where one of its points has every knob of
the series, else by ``dem plan``'s forecast. This takes, per series, the measured
placement of whichever grid has one (the granular series from the default grid, the
emulsion ones from the emulsion grid), and prints the brief table (measured series and
each preset's total), as ``dem trade --table-only`` prints it for one grid.

    python docs/measurements/preset_table.py /tmp/trade_runs/default /tmp/trade_runs/emulsion
"""

import sys
from pathlib import Path

import pandas as pd

from dem.analysis.trade import preset_table


def merged(trade_dirs):
    points = pd.concat([pd.read_csv(Path(d) / "trade.csv") for d in trade_dirs], ignore_index=True)
    placed = pd.concat(
        [pd.read_csv(Path(d) / "trade_presets.csv") for d in trade_dirs], ignore_index=True
    )
    placed["system"] = placed["system"].fillna("")
    placed["point"] = placed["point"].fillna("")
    # per series: a measured placement first, then the grids in the order given
    placed["order"] = range(len(placed))
    placed["rank"] = (placed["placed"] != "measured").astype(int)
    best = placed.sort_values(["rank", "order"]).drop_duplicates(["preset", "series"])
    best = best.sort_values("order").drop(columns=["order", "rank"])
    return points, best


if __name__ == "__main__":
    points, presets = merged(sys.argv[1:])
    print("\n".join(preset_table(points, presets, brief=True)))
