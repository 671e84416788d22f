"""Speed-accuracy table: voxel size, noise level and annealing sweeps versus the error in b
and a and the wall time (``emulsion-fit bench``). Not a timed test: wall times depend on the
machine and on its load, compare rows of one table only."""

from __future__ import annotations

import csv
import json
import time

import numpy as np

from . import StackError, __version__

#: (label, synth overrides, fit overrides); the first row is the default configuration
ROWS = [
    ("default (0.4/0.2/0.2 um, 4 photons/grey, 40 sweeps)", {}, {}),
    ("0 sweeps (detection + polish only)", {}, {"n_sweeps": 0}),
    ("10 sweeps", {}, {"n_sweeps": 10}),
    ("no polish (annealing only, radius-bias corrected)", {}, {"polish_iterations": 0}),
    (
        "high noise (1 photon/grey, read noise 4)",
        {"photons_per_grey": 1.0, "read_noise_grey": 4.0},
        {},
    ),
    ("low noise (16 photons/grey)", {"photons_per_grey": 16.0}, {}),
    ("coarse voxels 0.6/0.3/0.3 um", {"voxel_size_um": (0.6, 0.3, 0.3)}, {}),
    ("fine voxels 0.3/0.15/0.15 um", {"voxel_size_um": (0.3, 0.15, 0.15)}, {}),
    ("plant b = 0.70, a = 2.0", {"area_exponent": 0.70, "area_prefactor": 2.0}, {}),
    ("plant b = 0.90, a = 3.5", {"area_exponent": 0.90, "area_prefactor": 3.5}, {}),
]
QUICK = [0, 1, 4, 6]


def run_row(label, synth_kw, fit_kw, box_length_um, seed):
    from .pipeline import fit_stack
    from .synth import synthesize

    stack, truth, _ = synthesize(box_length_um=box_length_um, seed=seed, **synth_kw)
    a0, b0 = truth["attrs"]["area_prefactor"], truth["attrs"]["area_exponent"]
    kw = dict(n_sweeps=40)
    kw.update(fit_kw)
    t = time.perf_counter()
    from .synth import contact_geometry

    c, r, p = truth["centres_um"], truth["radii_um"], truth["contacts"]
    pts = contact_geometry(c[p[:, 0]], c[p[:, 1]], r[p[:, 0]], r[p[:, 1]])[0]
    inside = int(np.all((pts >= 0) & (pts < stack.extent_um), axis=1).sum())
    row = dict(configuration=label, plant_a=a0, plant_b=b0, contacts_in_image=inside)
    try:
        r = fit_stack(stack, progress=False, **kw)
    except StackError as exc:
        row.update(error=str(exc), wall_time_s=time.perf_counter() - t)
        return row
    fa, fb = r.fit_after, r.fit_before
    row.update(
        n_contacts=fa.n_contacts,
        b=fa.area_exponent,
        b_error=fa.area_exponent - b0,
        b_ci_halfwidth=float(np.diff(fa.ci_area_exponent)[0] / 2),
        a=fa.area_prefactor,
        a_rel_error=fa.area_prefactor / a0 - 1,
        b_before=fb.area_exponent if fb else float("nan"),
        b_error_before=(fb.area_exponent - b0) if fb else float("nan"),
        wall_time_s=time.perf_counter() - t,
        annealing_s=r.wall_time_s.get("annealing_s", 0.0),
    )
    return row


def run_bench(output, quick=False, box_length_um=32.0, seed=1, rows=None):
    """Run the table and write Markdown (``output``) and CSV (``output`` with .csv)."""
    chosen = [ROWS[i] for i in (QUICK if quick else range(len(ROWS)))] if rows is None else rows
    if quick:
        box_length_um = min(box_length_um, 24.0)
    results = []
    for label, skw, fkw in chosen:
        row = run_row(label, skw, fkw, box_length_um, seed)
        results.append(row)
        print(json.dumps(row))
    cols = [
        "configuration",
        "plant_b",
        "b",
        "b_error",
        "b_ci_halfwidth",
        "b_error_before",
        "plant_a",
        "a",
        "a_rel_error",
        "n_contacts",
        "wall_time_s",
        "annealing_s",
    ]
    base = output[:-3] if output.endswith(".md") else output
    with open(base + ".csv", "w", newline="") as fh:
        w = csv.DictWriter(
            fh, fieldnames=cols + ["contacts_in_image", "error"], extrasaction="ignore"
        )
        w.writeheader()
        for r in results:
            w.writerow(r)
    with open(output, "w") as fh:
        fh.write(
            f"# emulsion-fit bench (version {__version__}, box {box_length_um} um, seed {seed})\n\n"
        )
        fh.write("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n")
        for r in results:
            cells = []
            for c in cols:
                v = r.get(c, "")
                cells.append(f"{v:.3f}" if isinstance(v, float) else str(v))
            if "error" in r:
                cells[1] = "error: " + r["error"][:60]
            fh.write("| " + " | ".join(cells) + " |\n")
    return results
