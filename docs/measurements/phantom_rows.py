"""Refit the phantom rows of the two recorded robustness grids with the current code.

    python docs/measurements/phantom_rows.py docs/measurements/emulsion_robustness_phantom_refit.csv

The synth rows are not refitted: nothing in the change this was written for (the film
template) acts on a stack without a film, and the synth generator draws none. Rows already
in OUT.csv are kept, so the run resumes.
"""

import csv
import json
import os
import sys

from emulsion_fit import bench

GRIDS = ((1, 4), (2, 6))  # (seed, stacks per generator) of emulsion_robustness{,_seed2}.csv


def main(out):
    done = set()
    if os.path.exists(out):
        with open(out) as fh:
            done = {(r["grid_seed"], r["seed"]) for r in csv.DictReader(fh)}
    for grid_seed, n in GRIDS:
        for c in bench.robustness_conditions(n, seed=grid_seed):
            if c["generator"] != "phantom" or (str(grid_seed), str(c["seed"])) in done:
                continue
            row = dict(grid_seed=grid_seed, **bench.robustness_row(c, 32.0, {}))
            print(json.dumps(row, default=str), flush=True)
            new = not os.path.exists(out)
            with open(out, "a", newline="") as fh:
                w = csv.DictWriter(
                    fh, ["grid_seed"] + bench.ROBUSTNESS_COLUMNS, extrasaction="ignore"
                )
                if new:
                    w.writeheader()
                w.writerow(row)


if __name__ == "__main__":
    main(sys.argv[1])
