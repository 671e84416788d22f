"""Speed-accuracy table: voxel size, noise level and annealing sweeps versus the error in b
and a and the wall time (``emulsion-fit bench``). Not a timed test: wall times depend on the
machine and on its load, compare rows of one table only."""

from __future__ import annotations

import csv
import json
import math
import time

import numpy as np

from dem.host import cpu_model

from . import StackError, __version__
from .stack_io import DEFAULT_PSF_SIGMA_UM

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
    t, cpu = time.perf_counter(), time.process_time()
    from .synth import contact_geometry

    c, r, p = truth["centres_um"], truth["sphere_radii_um"], truth["contacts"]
    pts = contact_geometry(c[p[:, 0]], c[p[:, 1]], r[p[:, 0]], r[p[:, 1]])[0]
    inside = int(np.all((pts >= 0) & (pts < stack.extent_um), axis=1).sum())
    row = dict(configuration=label, plant_a=a0, plant_b=b0, contacts_in_image=inside)
    try:
        r = fit_stack(stack, progress=False, **kw)
    except StackError as exc:
        row.update(
            error=str(exc),
            wall_time_s=time.perf_counter() - t,
            cpu_time_s=time.process_time() - cpu,
        )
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
        # the process's CPU time (all threads): under other load, wall time stretches, this
        # does not
        cpu_time_s=time.process_time() - cpu,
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
        _markdown_table(fh, cols, results, error_column=1)
    return results


def _markdown_table(fh, cols, rows, error_column):
    """Rows as a Markdown table; a row that failed shows its error in ``error_column``."""
    fh.write("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n")
    for r in rows:
        cells = [f"{r[c]:.3f}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in cols]
        if r.get("error"):
            cells[error_column] = "error: " + str(r["error"])[:80]
        fh.write("| " + " | ".join(cells) + " |\n")


#: imaging conditions of the robustness table (issue 9), none of which the analysis is told
ROBUSTNESS_RANGES = dict(
    psf_sigma_z_um=(0.3, 0.7),
    psf_sigma_xy_um=(0.10, 0.25),
    background_grey=(20.0, 50.0),
    droplet_grey=(70.0, 120.0),
    facet_grey=(150.0, 250.0),
    facet_thickness_um=(0.15, 0.5),
    voxel_z_um=(0.2, 0.4),
    voxel_xy_um=(0.2, 0.4),
    area_exponent=(0.70, 0.95),
    area_prefactor=(1.8, 3.2),
)
GENERATORS = ("synth", "phantom")
PHANTOM_PROFILES = ("uniform", "soft_edge", "graded")


def robustness_conditions(n_per_generator, seed=0):
    """A Latin-hypercube sample of :data:`ROBUSTNESS_RANGES` for each generator (seeded).

    The lateral voxel is kept no coarser than the axial one (confocal stacks are never
    finer along z); phantom rows alternate the film and cycle the facet profiles.
    """
    from scipy.stats import qmc

    keys = list(ROBUSTNESS_RANGES)
    rows = []
    for g, gen in enumerate(GENERATORS):
        u = qmc.LatinHypercube(d=len(keys), seed=seed + 101 * g).random(n_per_generator)
        for k in range(n_per_generator):
            c = {
                key: lo + (hi - lo) * u[k, m]
                for m, (key, (lo, hi)) in enumerate(ROBUSTNESS_RANGES.items())
            }
            c["voxel_xy_um"] = min(c["voxel_xy_um"], c["voxel_z_um"])
            c["generator"] = gen
            c["seed"] = seed + 1000 * g + k
            if gen == "phantom":
                c["film"] = bool(k % 2)
                c["facet_profile"] = PHANTOM_PROFILES[k % len(PHANTOM_PROFILES)]
            else:
                c["film"] = False
                c["facet_profile"] = "uniform"
            rows.append({k2: (round(v, 4) if isinstance(v, float) else v) for k2, v in c.items()})
    # generators alternate, so that a table cut short still holds both
    return [rows[k + g * n_per_generator] for k in range(n_per_generator) for g in range(2)]


def render_condition(c, box_length_um):
    """The stack and truth of one condition, from its generator."""
    vox = (c["voxel_z_um"], c["voxel_xy_um"], c["voxel_xy_um"])
    psf = (c["psf_sigma_z_um"], c["psf_sigma_xy_um"], c["psf_sigma_xy_um"])
    common = dict(
        box_length_um=box_length_um,
        area_prefactor=c["area_prefactor"],
        area_exponent=c["area_exponent"],
        voxel_size_um=vox,
        psf_sigma_um=psf,
        background_grey=c["background_grey"],
        droplet_grey=c["droplet_grey"],
        facet_grey=c["facet_grey"],
        facet_thickness_um=c["facet_thickness_um"],
        seed=c["seed"],
    )
    if c["generator"] == "phantom":
        from .phantom import render_phantom

        stack, truth, _ = render_phantom(film=c["film"], facet_profile=c["facet_profile"], **common)
    else:
        from .synth import synthesize

        stack, truth, _ = synthesize(**common)
    # the analysis is not told the PSF: a file attribute would only be compared with it, and
    # the estimate starts from the format's default, as on a file that states none
    stack.attrs["psf_sigma_um_source"] = "default"
    stack.psf_sigma_um = np.array(DEFAULT_PSF_SIGMA_UM)
    return stack, truth


def robustness_row(c, box_length_um, fit_options):
    from .pipeline import fit_stack

    t = time.perf_counter()
    stack, truth = render_condition(c, box_length_um)
    row = dict(c, render_s=time.perf_counter() - t)
    a0, b0 = c["area_prefactor"], c["area_exponent"]
    t = time.perf_counter()
    try:
        r = fit_stack(stack, progress=False, **fit_options)
    except Exception as exc:  # a row that fails is a result of the table, not a crash
        row.update(error=f"{type(exc).__name__}: {exc}", wall_time_s=time.perf_counter() - t)
        return row
    fa = r.fit_after
    ci = fa.ci_area_exponent
    ci_sys = r.checks.get("ci_area_exponent_with_systematic", ci)
    row.update(
        n_contacts=fa.n_contacts,
        b=fa.area_exponent,
        b_error=fa.area_exponent - b0,
        b_ci_low=ci[0],
        b_ci_high=ci[1],
        b_covered=bool(ci[0] <= b0 <= ci[1]),
        b_covered_with_systematic=bool(ci_sys[0] <= b0 <= ci_sys[1]),
        a=fa.area_prefactor,
        a_rel_error=fa.area_prefactor / a0 - 1,
        psf_estimate=";".join(f"{v:.3f}" for v in r.calibration.get("psf_sigma_um", [])),
        sheet_estimate=(r.calibration["facet"] or {}).get("sheet_grey_um")
        if isinstance(r.calibration.get("facet"), dict)
        else None,
        sheet_true=(c["facet_grey"] - c["droplet_grey"])
        * c["facet_thickness_um"]
        # the phantom's facet has a Gaussian normal profile of that FWHM, synth's a slab
        * (math.sqrt(math.pi / (4 * math.log(2))) if c["generator"] == "phantom" else 1.0),
        rim_true_um=truth.get("attrs", {}).get("edge_rounding_um", 0.0),
        rim_estimate_um=r.calibration["rim"]["k_um"],
        film_estimate_um=r.calibration.get("film", {}).get("thickness_um"),
        # the law rests on the fit after annealing; the one before shows what annealing buys
        b_before=r.fit_before.area_exponent if r.fit_before is not None else None,
        a_before=r.fit_before.area_prefactor if r.fit_before is not None else None,
        warnings=";".join(w["code"] for w in r.warnings),
        **_check_values(r),
        wall_time_s=time.perf_counter() - t,
        **{f"stage_{k}": v for k, v in r.wall_time_s.items()},
    )
    return row


def _check_values(r):
    """The numbers behind the warnings, so that thresholds can be judged on the table."""
    facet = r.calibration.get("facet")
    psf_fit = r.calibration.get("psf_fit") or {}
    split = r.checks.get("orientation_split") or {}
    estimators = r.checks.get("estimator_split") or {}
    rim = r.checks.get("rim_split") or {}
    return dict(
        psf_reduced_chi2=psf_fit.get("reduced_chi2"),
        facet_log_ratio_spread=facet.get("log_ratio_spread") if isinstance(facet, dict) else None,
        contact_residual_ratio=r.checks.get("contact_residual_ratio"),
        orientation_split_sigmas=split.get("sigmas"),
        orientation_split_difference=split.get("difference"),
        estimator_split_sigmas=estimators.get("sigmas"),
        estimator_split_difference=estimators.get("difference"),
        rim_split_um=rim.get("k_um"),
        rim_split_sigmas=rim.get("sigmas"),
        rim_split_difference=rim.get("difference"),
        facet_median_significance=r.checks.get("facet_median_significance"),
        radius_definition_difference=(r.checks.get("radius_definition") or {}).get("difference"),
    )


def robustness_summary(rows, min_contacts=300, b_tol=0.03, a_tol=0.10):
    """The issue's figures over rows with at least ``min_contacts`` usable contacts."""
    ok = [r for r in rows if "error" not in r and r.get("n_contacts", 0) >= min_contacts]
    if not ok:
        return dict(rows=len(rows), rows_counted=0)
    within = [abs(r["b_error"]) <= b_tol and abs(r["a_rel_error"]) <= a_tol for r in ok]
    outside_unwarned = [r for r, w in zip(ok, within) if not w and not r.get("warnings")]
    return dict(
        rows=len(rows),
        rows_counted=len(ok),
        within_tolerance=float(np.mean(within)),
        b_within=float(np.mean([abs(r["b_error"]) <= b_tol for r in ok])),
        a_within=float(np.mean([abs(r["a_rel_error"]) <= a_tol for r in ok])),
        b_coverage=float(np.mean([r["b_covered"] for r in ok])),
        b_coverage_with_systematic=float(np.mean([r["b_covered_with_systematic"] for r in ok])),
        outside_tolerance_unwarned=len(outside_unwarned),
        median_wall_time_s=float(np.median([r["wall_time_s"] for r in ok])),
    )


ROBUSTNESS_COLUMNS = [
    "generator",
    "seed",
    "facet_profile",
    "film",
    "psf_sigma_z_um",
    "psf_sigma_xy_um",
    "voxel_z_um",
    "voxel_xy_um",
    "background_grey",
    "droplet_grey",
    "facet_grey",
    "facet_thickness_um",
    "area_exponent",
    "b",
    "b_error",
    "b_ci_low",
    "b_ci_high",
    "b_covered",
    "b_covered_with_systematic",
    "area_prefactor",
    "a",
    "a_rel_error",
    "n_contacts",
    "psf_estimate",
    "sheet_true",
    "sheet_estimate",
    "rim_true_um",
    "rim_estimate_um",
    "film_estimate_um",
    "b_before",
    "a_before",
    "warnings",
    "psf_reduced_chi2",
    "facet_log_ratio_spread",
    "contact_residual_ratio",
    "orientation_split_sigmas",
    "orientation_split_difference",
    "estimator_split_sigmas",
    "estimator_split_difference",
    "rim_split_um",
    "rim_split_sigmas",
    "rim_split_difference",
    "facet_median_significance",
    "radius_definition_difference",
    "wall_time_s",
    "render_s",
    "error",
]


def run_robustness(
    output, n_per_generator=8, box_length_um=32.0, seed=0, fit_options=None, quick=False
):
    """Robustness table over imaging conditions and both generators (``emulsion-fit bench
    --robustness``). Rows already in ``output``'s CSV are kept (the table resumes)."""
    import os

    if quick:
        n_per_generator, box_length_um = min(n_per_generator, 1), min(box_length_um, 20.0)
    base = output[:-3] if output.endswith(".md") else output
    done = {}
    if os.path.exists(base + ".csv"):
        with open(base + ".csv") as fh:
            for r in csv.DictReader(fh):
                done[(r["generator"], r["seed"])] = r
    rows = []
    conds = robustness_conditions(n_per_generator, seed)
    from tqdm import tqdm

    for c in tqdm(conds, desc="robustness", unit="stack"):
        key = (c["generator"], str(c["seed"]))
        if key in done:
            rows.append(_typed(done[key]))
            continue
        row = robustness_row(c, box_length_um, fit_options or {})
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)
        _write_robustness(base, rows, box_length_um, seed, cpu_model())
    return _write_robustness(base, rows, box_length_um, seed, cpu_model())


def _typed(r):
    out = {}
    for k, v in r.items():
        if v in ("", None):
            continue
        if v in ("True", "False"):
            out[k] = v == "True"
            continue
        try:
            out[k] = float(v) if any(ch in v for ch in ".e") else int(v)
        except ValueError:
            out[k] = v
    return out


def _write_csv(path, columns, rows):
    """Rows (dicts) as CSV with ``columns``; other keys are left out."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _write_robustness(base, rows, box_length_um, seed, cpu):
    _write_csv(base + ".csv", ROBUSTNESS_COLUMNS, rows)
    summary = robustness_summary(rows)
    with open(base + ".md", "w") as fh:
        fh.write(
            f"# emulsion-fit robustness (version {__version__}, box {box_length_um} um, "
            f"seed {seed}, CPU {cpu})\n\n"
        )
        fh.write("```\n" + json.dumps(summary, indent=1) + "\n```\n\n")
        cols = [
            "generator",
            "facet_profile",
            "film",
            "psf_sigma_z_um",
            "psf_sigma_xy_um",
            "voxel_z_um",
            "voxel_xy_um",
            "facet_thickness_um",
            "area_exponent",
            "b_error",
            "b_covered",
            "b_covered_with_systematic",
            "a_rel_error",
            "n_contacts",
            "warnings",
            "wall_time_s",
        ]
        _markdown_table(fh, cols, rows, error_column=-2)
    return rows, summary


# -- the speed-accuracy trade (issue 11) ------------------------------------------------------
#: the knobs a user of ``emulsion-fit fit`` chooses, one at a time from the default:
#: (label, knob, synth overrides, fit overrides)
TRADE_ROWS = [
    ("default", "default", {}, {}),
    ("voxels 0.6/0.3/0.3 um", "voxel_size_um", {"voxel_size_um": (0.6, 0.3, 0.3)}, {}),
    ("voxels 0.3/0.15/0.15 um", "voxel_size_um", {"voxel_size_um": (0.3, 0.15, 0.15)}, {}),
    ("noise 1 photon/grey, read 4", "noise", {"photons_per_grey": 1.0, "read_noise_grey": 4.0}, {}),
    ("noise 16 photons/grey", "noise", {"photons_per_grey": 16.0}, {}),
    ("0 sweeps", "n_sweeps", {}, {"n_sweeps": 0}),
    ("10 sweeps", "n_sweeps", {}, {"n_sweeps": 10}),
    ("polish off", "polish_iterations", {}, {"polish_iterations": 0}),
    ("integral area estimator", "area_estimator", {}, {"area_estimator": "integral"}),
]
#: the columns of the trade table (units in the names)
TRADE_COLUMNS = [
    "configuration",
    "knob",
    "seed",
    "box_length_um",
    "voxel_size_um",
    "photons_per_grey",
    "read_noise_grey",
    "n_sweeps",
    "polish_iterations",
    "area_estimator",
    "plant_a",
    "plant_b",
    "b",
    "b_error",
    "b_ci_halfwidth",
    "a",
    "a_rel_error",
    "n_contacts",
    "contacts_in_image",
    "wall_time_s",
    "cpu_time_s",
    "annealing_s",
    "load_average_1min",
    "jamming_version",
    "cpu_model",
    "numba_threads",
    "error",
]


def trade_knobs(synth_kw, fit_kw) -> dict:
    """The knob columns of a trade configuration: the generator's and the fit's defaults
    with the configuration's overrides."""
    from .pipeline import DEFAULT_OPTIONS
    from .synth import DEFAULTS

    imaging = dict(DEFAULTS, **synth_kw)
    fitting = dict(DEFAULT_OPTIONS, **fit_kw)
    return dict(
        voxel_size_um="/".join(f"{v:g}" for v in imaging["voxel_size_um"]),
        photons_per_grey=imaging["photons_per_grey"],
        read_noise_grey=imaging["read_noise_grey"],
        n_sweeps=fitting["n_sweeps"],
        polish_iterations=fitting["polish_iterations"],
        area_estimator=fitting["area_estimator"],
    )


def trade_row(label, knob, synth_kw, fit_kw, box_length_um, seed):
    """One fit of the trade: the stack of ``seed`` (a new packing and new noise) imaged with
    ``synth_kw``, fitted with ``fit_kw``; its knobs, errors and wall time (s, fit only)."""
    import os

    import numba

    row = run_row(label, synth_kw, fit_kw, box_length_um, seed)
    row.update(
        knob=knob,
        seed=seed,
        box_length_um=box_length_um,
        **trade_knobs(synth_kw, fit_kw),
        jamming_version=__version__,
        cpu_model=cpu_model(),
        numba_threads=numba.config.NUMBA_NUM_THREADS,
        # other processes on the host stretch the wall time: recorded beside it
        load_average_1min=os.getloadavg()[0],
    )
    return row


def trade_summary(rows):
    """Per configuration: the seeds' mean error in b and a, their range, and the wall time.

    Parameters
    ----------
    rows : list of dict
        Rows of :func:`trade_row` (a failed fit has ``error`` and is counted, not averaged).

    Returns
    -------
    list of dict
        ``configuration``, ``knob``, ``seeds``, ``failed``, ``b_error_mean`` and the range
        ``b_error_low``/``b_error_high``, the same for ``abs_b_error`` and ``a_rel_error``
        and ``abs_a_rel_error``, and ``wall_time_s_median``/``_low``/``_high`` (s).
    """
    out = []
    for label in dict.fromkeys(r["configuration"] for r in rows):
        group = [r for r in rows if r["configuration"] == label]
        good = [r for r in group if not r.get("error")]
        s = dict(
            configuration=label,
            knob=group[0].get("knob", ""),
            seeds=len(group),
            failed=len(group) - len(good),
        )
        for name, values in (
            ("b_error", [r["b_error"] for r in good]),
            ("abs_b_error", [abs(r["b_error"]) for r in good]),
            ("a_rel_error", [r["a_rel_error"] for r in good]),
            ("abs_a_rel_error", [abs(r["a_rel_error"]) for r in good]),
            ("n_contacts", [r["n_contacts"] for r in good]),
        ):
            v = np.asarray(values, float)
            s[f"{name}_mean"] = float(v.mean()) if v.size else math.nan
            s[f"{name}_low"] = float(v.min()) if v.size else math.nan
            s[f"{name}_high"] = float(v.max()) if v.size else math.nan
        for name in ("wall_time_s", "cpu_time_s"):
            t = np.asarray([r.get(name, math.nan) for r in group], float)
            s[f"{name}_median"] = float(np.median(t))
            s[f"{name}_low"], s[f"{name}_high"] = float(t.min()), float(t.max())
        out.append(s)
    return out


def run_trade(output, box_length_um=20.0, seeds=(1, 2), rows=None, progress=True, run=True):
    """The trade table of ``emulsion-fit bench --trade``: every configuration of
    :data:`TRADE_ROWS` on the stack of every seed; writes ``OUT.csv`` (one row per fit),
    ``OUT.md`` (the per-configuration summary) and ``OUT_pareto.png``.

    Rows already in ``OUT.csv`` are kept, so that an interrupted table resumes.

    Parameters
    ----------
    output : str
        The Markdown file (``.md``); the CSV and the plot are written beside it.
    box_length_um : float
        Side of the synthetic stacks (um); 20 um stacks take about a quarter of the
        32 um stack's time.
    seeds : sequence of int
        Synthetic stacks (packing and noise); the spread over them is the interval.
    rows : list, optional
        Configurations (default :data:`TRADE_ROWS`).
    run : bool
        False: fit nothing; the table of the fits already in ``OUT.csv``.

    Returns
    -------
    (list of dict, list of dict)
        The per-fit rows and :func:`trade_summary`.
    """
    import os

    from tqdm import tqdm

    base = output[:-3] if output.endswith(".md") else output
    done = {}
    if os.path.exists(base + ".csv"):
        with open(base + ".csv") as fh:
            for r in csv.DictReader(fh):
                done[(r["configuration"], int(r["seed"]), float(r["box_length_um"]))] = _typed(r)
    chosen = TRADE_ROWS if rows is None else rows
    # seed-major: a table cut short has every configuration of its first seed
    jobs = [(seed, row) for seed in seeds for row in chosen]
    results = []
    for seed, (label, knob, skw, fkw) in tqdm(
        jobs, desc="emulsion-fit trade", unit="fit", disable=not progress
    ):
        key = (label, int(seed), float(box_length_um))
        if key not in done and not run:
            continue
        row = done.get(key) or trade_row(label, knob, skw, fkw, box_length_um, seed)
        results.append(row)
        _write_trade(base, results, box_length_um, seeds)
    return results, _write_trade(base, results, box_length_um, seeds)


def _write_trade(base, rows, box_length_um, seeds):
    _write_csv(base + ".csv", TRADE_COLUMNS, rows)
    summary = trade_summary(rows)
    cpu = rows[0].get("cpu_model", cpu_model()) if rows else cpu_model()
    threads = rows[0].get("numba_threads", "") if rows else ""
    head = (
        f"emulsion-fit trade (jamming {__version__}; synth stacks of {box_length_um:g} um, "
        f"planted A_cal = {rows[0]['plant_a']:g} A_mea^{rows[0]['plant_b']:g}; seeds "
        f"{', '.join(map(str, seeds))}; CPU {cpu}, {threads} numba threads)"
        if rows
        else "emulsion-fit trade: no rows"
    )
    with open(base + ".md", "w") as fh:
        fh.write(f"# {head}\n\n")
        fh.write(
            "| configuration | seeds | b - b_planted, mean [range] | a / a_planted - 1, mean "
            "[range] | contacts | wall time (s), median [range] | CPU time (s), median |\n"
            "|---|---|---|---|---|---|---|\n"
        )
        for s in summary:
            fh.write(
                f"| {s['configuration']} | {s['seeds'] - s['failed']}"
                + (f" ({s['failed']} failed)" if s["failed"] else "")
                + f" | {s['b_error_mean']:+.3f} [{s['b_error_low']:+.3f}, {s['b_error_high']:+.3f}]"
                f" | {s['a_rel_error_mean']:+.3f} [{s['a_rel_error_low']:+.3f}, "
                f"{s['a_rel_error_high']:+.3f}] | {s['n_contacts_mean']:.0f} | "
                f"{s['wall_time_s_median']:.0f} [{s['wall_time_s_low']:.0f}, "
                f"{s['wall_time_s_high']:.0f}] | {s['cpu_time_s_median']:.0f} |\n"
            )
    if rows:
        from dem.analysis.figures import plot_pareto

        points = [
            dict(
                label=s["configuration"],
                # CPU time: the wall time also counts what other processes took
                cost_s=s["cpu_time_s_median"],
                cost_s_low=s["cpu_time_s_low"],
                cost_s_high=s["cpu_time_s_high"],
                kind="reference" if s["knob"] == "default" else "grid",
                errors={
                    "b": (s["abs_b_error_mean"], s["abs_b_error_low"], s["abs_b_error_high"]),
                    "a": (
                        s["abs_a_rel_error_mean"],
                        s["abs_a_rel_error_low"],
                        s["abs_a_rel_error_high"],
                    ),
                },
            )
            for s in summary
        ]
        plot_pareto(
            points,
            [("b", "|b - b_planted| (1)"), ("a", "|a / a_planted - 1| (1)")],
            base + "_pareto.png",
            title=head + "; star: the default; bars: range over seeds",
            cost_label="CPU time of the fit (s, median over seeds)",
        )
    return summary
