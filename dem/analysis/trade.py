"""The trade table of ``dem trade``: each point's cost and its distance from the reference.

Every run of a trade grid (:mod:`dem.study.trade`) is a one-series study; its critical
laws are fitted by the analysis of ``dem analyze`` (:func:`dem.analysis.critical.group_fits`,
95 % profile-likelihood fits of Eqs. 13 and 14), seed by seed. The error of a point in a
quantity is its seeds' estimates minus the mean of the reference's seeds; the interval is
the range over the point's seeds. The pressure is compared at a fixed distance above each
run's own phi_c (``phi_above_phi_c``), through each run's fit P = A (phi - phi_c)^alpha,
as a ratio to the geometric mean of the reference's. The reference is compared with
itself the same way: its row gives the scatter of its own seeds, below which no error
of another point can be resolved.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from .critical import group_fits, load_index

#: the quantities compared with the reference: (name, unit, kind); ``absolute`` errors are
#: differences, ``relative`` ones ratios minus one
QUANTITIES = (
    ("phi_c", "1", "absolute"),
    # the bisection's bracket, independent of the fit: where the fit's phi_c is flagged
    # (below a packing that unjams, an extrapolation), this one still holds
    ("phi_c_bracket_mid", "1", "absolute"),
    ("Z_c", "1", "absolute"),
    ("alpha", "1", "absolute"),
    ("beta", "1", "absolute"),
    ("pressure_at_delta_phi", "Pa", "relative"),
)


def run_estimates(study_dir, phi_above_phi_c) -> dict:
    """The critical-law estimates of one run (a study of one series and one seed).

    Parameters
    ----------
    study_dir : path-like
        A study directory written by ``dem study``.
    phi_above_phi_c : float
        phi - phi_c (1) at which the pressure is read from the run's fit.

    Returns
    -------
    dict
        ``phi_c`` (the pressure fit's threshold), ``alpha``, ``Z_c`` and ``beta`` (rattlers
        removed), ``pressure_at_delta_phi`` (Pa), the bracket ``phi_c_bracket_low`` and
        ``_high``, the packing counts and the analysis' flags; nan where a fit is missing.
    """
    frame = load_index(study_dir)
    if frame.empty:
        # why: the study's series table says (a compression that blew up, for one)
        series = Path(study_dir) / "series.csv"
        notes = pd.read_csv(series)["note"].dropna().tolist() if series.exists() else []
        return {
            "n_packings": 0,
            "n_undecided": 0,
            "flags": "; ".join(["no relaxed packings"] + notes),
            "n_flags": 1,
        }
    (result,) = group_fits(frame)
    pf, zf = result["pressure_fit"] or {}, result["coordination_fit"] or {}
    nan = math.nan
    low, high = result["phi_c_bracket"]
    alpha, prefactor = pf.get("exponent", nan), pf.get("prefactor", nan)
    return {
        "phi_c": pf.get("threshold", nan),
        "alpha": alpha,
        "Z_c": zf.get("offset", nan),
        "beta": zf.get("exponent", nan),
        "pressure_at_delta_phi": prefactor * phi_above_phi_c**alpha,
        "phi_c_bracket_low": low,
        "phi_c_bracket_high": high,
        "phi_c_bracket_mid": (low + high) / 2,
        "n_packings": len(frame),
        "n_jammed": result["n_jammed"],
        "n_unjammed": result["n_unjammed"],
        "n_undecided": len(result["undecided"]),
        "n_failed": len(result["failed"]),
        "flags": "; ".join(result["flags"]),
        "n_flags": len(result["flags"]),
    }


def _values(runs: pd.DataFrame, name) -> np.ndarray:
    """A quantity's column as floats; nan for records written before it was estimated."""
    return runs[name].to_numpy(float) if name in runs else np.full(len(runs), math.nan)


def _reference_values(runs: pd.DataFrame) -> dict:
    """Mean of the reference seeds' estimates (geometric for the pressure); nan if none."""
    out = {}
    for name, _, kind in QUANTITIES:
        v = _values(runs, name)
        v = v[np.isfinite(v) & ((v > 0) if kind == "relative" else True)]
        if not v.size:
            out[name] = math.nan
        elif kind == "relative":
            out[name] = float(np.exp(np.mean(np.log(v))))
        else:
            out[name] = float(np.mean(v))
    return out


def errors_against_reference(runs: pd.DataFrame, reference: dict) -> pd.DataFrame:
    """Per run, its error in each of :data:`QUANTITIES` against ``reference``.

    Parameters
    ----------
    runs : pandas.DataFrame
        One row per run with a column per quantity.
    reference : dict
        The reference value of each quantity.

    Returns
    -------
    pandas.DataFrame
        ``runs`` with ``{name}_error`` (absolute: estimate - reference; relative:
        estimate / reference - 1).
    """
    runs = runs.copy()
    for name, _, kind in QUANTITIES:
        value = _values(runs, name)
        if kind == "relative":
            runs[f"{name}_error"] = value / reference[name] - 1.0
        else:
            runs[f"{name}_error"] = value - reference[name]
    return runs


def _error_column(name, unit, kind):
    return f"{name}_rel_error" if kind == "relative" else f"{name}_error"


def summarise_points(runs: pd.DataFrame) -> pd.DataFrame:
    """Per (system, point): the knobs, the wall time over seeds and each error's mean and
    range over seeds (columns named with their units).

    Parameters
    ----------
    runs : pandas.DataFrame
        One row per run, with ``system``, ``point``, ``seed``, ``wall_s`` and the
        ``{name}_error`` columns of :func:`errors_against_reference`.

    Returns
    -------
    pandas.DataFrame
    """
    rows = []
    nan_column = pd.Series([math.nan])  # a column runs of older records lack
    for (system, point), g in runs.groupby(["system", "point"], sort=False):
        first = g.iloc[0]
        row = {
            "system": system,
            "point": point,
            "knob": first["knob"],
            **{k: first[k] for k in KNOB_COLUMNS if k in g},
            "seeds": " ".join(str(int(s)) for s in g.seed),
            "wall_time_s_mean": float(g.wall_s.mean()),
            "wall_time_s_low": float(g.wall_s.min()),
            "wall_time_s_high": float(g.wall_s.max()),
            # records written before CPU time and load were kept have neither: nan
            "cpu_time_s_mean": float(g.get("cpu_s", pd.Series([math.nan])).mean()),
            "cpu_time_s_low": float(g.get("cpu_s", pd.Series([math.nan])).min()),
            "cpu_time_s_high": float(g.get("cpu_s", pd.Series([math.nan])).max()),
            "load_average_1min_mean": float(
                g.get("load_average_1min_start", pd.Series([math.nan])).mean() / 2
                + g.get("load_average_1min_end", pd.Series([math.nan])).mean() / 2
            ),
            "any_wall_time_resumed": bool(g.resumed.any()),
            "packings_mean": float(g.n_packings.mean()),
            "undecided_mean": float(g.n_undecided.mean()),
            "phi_c_bracket_low_mean": float(g.get("phi_c_bracket_low", nan_column).mean()),
            "phi_c_bracket_high_mean": float(g.get("phi_c_bracket_high", nan_column).mean()),
            # the analysis' flags (a fit at the edge of its search, an interval the data do
            # not bound, ...): the estimates are reported, and so is how many seeds had any
            "seeds_with_fit_flags": int((g.get("n_flags", pd.Series([0])) > 0).sum()),
        }
        for name, unit, kind in QUANTITIES:
            e = g[f"{name}_error"].to_numpy(float)
            ok = e[np.isfinite(e)]
            column = _error_column(name, unit, kind)
            estimate = _values(g, name)
            estimate = estimate[np.isfinite(estimate)]
            stem = f"{name}_{unit}" if unit != "1" else name
            row[f"{stem}_mean"] = float(estimate.mean()) if estimate.size else math.nan
            row[f"{stem}_low"] = float(estimate.min()) if estimate.size else math.nan
            row[f"{stem}_high"] = float(estimate.max()) if estimate.size else math.nan
            row[column] = float(ok.mean()) if ok.size else math.nan
            row[f"{column}_low"] = float(ok.min()) if ok.size else math.nan
            row[f"{column}_high"] = float(ok.max()) if ok.size else math.nan
            row[f"abs_{column}_mean"] = float(np.abs(ok).mean()) if ok.size else math.nan
            row[f"abs_{column}_low"] = float(np.abs(ok).min()) if ok.size else math.nan
            row[f"abs_{column}_high"] = float(np.abs(ok).max()) if ok.size else math.nan
            row[f"{name}_seeds_fitted"] = int(ok.size)
        rows.append(row)
    return pd.DataFrame(rows)


#: the knob columns of the trade tables, with units
KNOB_COLUMNS = (
    "n_particles",
    "compression_rate_diameter_per_step",
    "compression_rate_diameter_per_contact_time",
    "schedule",
    "gas_compression_rate_diameter_per_step",
    "relaxation",
    "relaxation_max_steps",
    "relaxation_window_steps",
    "relaxation_pressure_tolerance",
    "relaxation_unbalanced_force_tolerance",
    "relaxation_method",
    "time_step_fraction",
    "law",
    "friction",
    "law_file",
    "phi_resolution",
)


def knob_values(study) -> dict:
    """The knob columns of the one-series ``study`` (:data:`KNOB_COLUMNS`), read from the
    scene it runs: the same function describes trade points and preset series, so that a
    preset series is matched with a measured point only when every knob agrees."""
    return _knobs_of(study.series[0], study.phi_resolution)


def _knobs_of(series, phi_resolution) -> dict:
    scene = series.scene_at(law_file=_any_law(series))
    p, rx = scene.protocol, scene.protocol.relaxation
    law = scene.contact.law
    return {
        "n_particles": scene.particles.count,
        "compression_rate_diameter_per_step": p.compression_rate_diameter_per_step,
        "compression_rate_diameter_per_contact_time": p.compression_rate_diameter_per_step
        / scene.integrator.time_step_fraction,
        "gas_compression_rate_diameter_per_step": p.gas_compression_rate_diameter_per_step
        if p.gas_compression_rate_diameter_per_step is not None
        else math.nan,
        "relaxation_max_steps": rx.max_steps,
        "relaxation_window_steps": rx.window_steps,
        "relaxation_pressure_tolerance": rx.pressure_tolerance,
        "relaxation_unbalanced_force_tolerance": rx.unbalanced_force_tolerance,
        "relaxation_method": rx.method,
        "time_step_fraction": scene.integrator.time_step_fraction,
        "law": law,
        "friction": scene.contact.friction if law == "hertz_mindlin" else 0.0,
        "law_file": "fitted" if series.law_file_fitted else str(scene.contact.law_file or ""),
        "phi_resolution": phi_resolution,
    }


def _any_law(series):
    # a series whose law is fitted from a stack has no law file before the study runs;
    # its knobs are read with the paper's law in its place (law_file then says "fitted")
    if series.law_file_fitted:
        return str(Path(__file__).resolve().parents[1] / "data" / "zhang_makse_2005_eq8.json")
    return None


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-9)
    return a == b


#: what must agree for a preset series to be the measured point (the study's resolution
#: too: it sets how many packings the bisection runs)
MATCH_COLUMNS = tuple(k for k in KNOB_COLUMNS if k not in ("schedule", "relaxation"))


def place_presets(grid, points: pd.DataFrame, study_knobs: dict, workers=1) -> list[dict]:
    """Each preset's series beside the grid: measured where a point of the grid has every
    knob of the series (:data:`MATCH_COLUMNS`), else forecast by ``dem plan`` on one worker
    with no error, since none was measured.

    Parameters
    ----------
    grid : dem.study.trade.TradeGrid
    points : pandas.DataFrame
        :func:`summarise_points`.
    study_knobs : dict
        (system, point) -> :func:`knob_values` of that point's study.

    Returns
    -------
    list of dict
        One per series of each preset (every seed): ``preset``, ``series``, ``group``
        (the series without its seed), ``system`` (the grid's system of that law and
        friction, "" if none), ``placed`` (``measured`` or ``forecast``), ``point`` (the
        matching point, if measured), ``cost_s`` (s, one worker: the point's CPU time,
        mean over seeds, or ``dem plan``'s forecast of the wall time of an idle worker),
        ``wall_time_s`` (the point's, nan if forecast), ``forecast_s`` (``dem plan``'s, for
        every series) and the knobs.
    """
    from ..plan import plan_study
    from ..study.studyfile import load_study

    placed = []
    for preset, path in grid.presets.items():
        study = load_study(path)
        # the forecast of every series, measured or not: beside a measured one it shows
        # how far the forecast lies from the measurement on this machine
        plan = {r["series"]: r for r in plan_study(study, workers=workers)["series"]}
        for series in study.series:
            knobs = _knobs_of(series, study.phi_resolution)
            system = _system_of(grid, knobs) or ""
            entry = {
                "preset": preset,
                "series": series.key,
                "group": series.group,
                "system": system,
                "forecast_s": float(plan[series.key]["work_s"]),
                **knobs,
            }
            match = [
                key
                for key, k in study_knobs.items()
                if key[0] == system and all(_same(k[c], knobs[c]) for c in MATCH_COLUMNS)
            ]
            if match:
                row = points[(points.system == match[0][0]) & (points.point == match[0][1])]
                entry.update(
                    placed="measured",
                    point=match[0][1],
                    cost_s=float(row.cpu_time_s_mean.iloc[0]),
                    wall_time_s=float(row.wall_time_s_mean.iloc[0]),
                )
            else:
                entry.update(
                    placed="forecast", point="", cost_s=entry["forecast_s"], wall_time_s=math.nan
                )
            placed.append(entry)
    return placed


def _system_of(grid, knobs):
    for s in grid.systems:
        if (
            s.friction is not None
            and knobs["law"] == "hertz_mindlin"
            and _same(float(s.friction), float(knobs["friction"]))
        ):
            return s.name
        if s.law is not None and knobs["law"] == s.law:
            return s.name
    return None


def write_trade_table(grid, records, out) -> dict:
    """Fit every finished run, compute the errors, place the presets and write
    ``OUT/trade_runs.csv`` (one row per run), ``OUT/trade.csv`` (one row per point),
    ``OUT/trade_presets.csv``, ``OUT/trade.md`` and ``OUT/trade_pareto_SYSTEM.png``.

    Returns
    -------
    dict
        ``runs``, ``points`` and ``presets`` DataFrames and the written ``files``.
    """
    from ..host import cpu_model
    from ..study.studyfile import load_study
    from ..study.trade import REFERENCE

    out = Path(out)
    rows, study_knobs = [], {}
    for rec in records:
        study = load_study(Path(rec["directory"]) / "study.toml")
        knobs = knob_values(study)
        point = next(p for p in grid.points if p.name == rec["point"])
        knobs.update(schedule=point.knobs["schedule"], relaxation=point.knobs["relaxation"])
        study_knobs[(rec["system"], rec["point"])] = knobs
        estimates = run_estimates(rec["directory"], grid.phi_above_phi_c)
        rows.append({**rec, **knobs, **estimates})
    runs = pd.DataFrame(rows)
    parts = []
    for system, g in runs.groupby("system", sort=False):
        reference = _reference_values(g[g.point == REFERENCE])
        parts.append(errors_against_reference(g, reference))
    runs = pd.concat(parts, ignore_index=True)
    runs["scene_file"] = [str(Path(d) / "scene.toml") for d in runs.directory]
    runs["jamming_version"] = __version__
    points = summarise_points(runs)
    points["cpu_model"] = runs.cpu_model.iloc[0] if "cpu_model" in runs else cpu_model()
    points["threads_per_run"] = int(runs.threads_per_run.max())
    points["jamming_version"] = __version__
    presets = pd.DataFrame(place_presets(grid, points, study_knobs))
    files = {
        "runs": out / "trade_runs.csv",
        "points": out / "trade.csv",
        "presets": out / "trade_presets.csv",
    }
    runs.to_csv(files["runs"], index=False)
    points.to_csv(files["points"], index=False)
    presets.to_csv(files["presets"], index=False)
    files["markdown"] = out / "trade.md"
    files["markdown"].write_text(trade_markdown(grid, points, presets))
    for system in points.system.unique():
        files[f"pareto_{system}"] = plot_trade(
            grid,
            points[points.system == system],
            presets,
            system,
            out / f"trade_pareto_{system}.png",
        )
    return {"runs": runs, "points": points, "presets": presets, "files": files}


METRICS = (
    ("phi_c", r"|$\phi_c$ error| (1)"),
    ("phi_c_bracket_mid", r"|$\phi_c$ bracket mid error| (1)"),
    ("Z_c", r"|$Z_c$ error| (1)"),
    ("alpha", r"|$\alpha$ error| (1)"),
    ("beta", r"|$\beta$ error| (1)"),
    ("pressure_at_delta_phi", "|pressure ratio - 1| at fixed phi - phi_c (1)"),
)


def plot_trade(grid, points, presets, system, path):
    """The Pareto plot of one system: every metric's |error| against wall time."""
    from ..study.trade import REFERENCE
    from .figures import plot_pareto

    entries = []
    for _, p in points.iterrows():
        errors = {}
        for name, unit, kind in QUANTITIES:
            c = _error_column(name, unit, kind)
            errors[name] = (p[f"abs_{c}_mean"], p[f"abs_{c}_low"], p[f"abs_{c}_high"])
        measured = (
            presets[(presets.system == system) & (presets.placed == "measured")]
            if len(presets)
            else presets
        )
        names = sorted(set(measured[measured.point == p.point].preset)) if len(measured) else []
        entries.append(
            {
                "label": p.point
                + (f" (= {', '.join(names)})" if names else "")
                + (
                    " (resumed: cost of its last invocation only)"
                    if p.any_wall_time_resumed
                    else ""
                ),
                # CPU time: on this shared machine the wall time also counts the periods
                # other processes held the cores (or had ours stopped)
                "cost_s": p.cpu_time_s_mean,
                "cost_s_low": p.cpu_time_s_low,
                "cost_s_high": p.cpu_time_s_high,
                "kind": "reference" if p.point == REFERENCE else ("preset" if names else "grid"),
                "errors": errors,
            }
        )
    forecast = (
        presets[(presets.system == system) & (presets.placed == "forecast")]
        if len(presets)
        else presets
    )
    # one band per preset: its series of this system, lowest to highest forecast
    lines = [
        (
            f"{preset} (N = {g.n_particles.iloc[0]}, {g.group.nunique()} series)",
            float(g.cost_s.min()),
            float(g.cost_s.max()),
        )
        for preset, g in (forecast.groupby("preset", sort=False) if len(forecast) else ())
    ]
    first = points.iloc[0]
    title = (
        f"dem trade {grid.name}, system {system}: jamming {__version__}, {first.cpu_model}, "
        f"{first.threads_per_run} thread per run; errors against the reference (star), "
        f"bars: range over seeds {', '.join(map(str, grid.seeds))}"
    )
    return plot_pareto(entries, list(METRICS), path, title=title, forecasts=lines)


def _cell(value, lo, hi, digits=3, signed=True):
    if not (isinstance(value, float) and math.isfinite(value)):
        return "-"
    f = f"{{:+.{digits}g}}" if signed else f"{{:.{digits}g}}"
    # the reference against itself with one seed: round-off of its mean, shown as zero
    value, lo, hi = (0.0 if abs(v) < 1e-12 else v for v in (value, lo, hi))
    return f"{f.format(value)} [{f.format(lo)}, {f.format(hi)}]"


def _error_cells(point) -> list[str]:
    """A point's errors, mean [range] over seeds, as table cells."""
    columns = [_error_column(name, unit, kind) for name, unit, kind in QUANTITIES]
    return [_cell(point[c], point[f"{c}_low"], point[f"{c}_high"], 2) for c in columns]


def trade_markdown(grid, points, presets) -> str:
    """The tables of ``docs/trade.md``: the points and where the presets sit."""
    from ..study.trade import REFERENCE

    lines = [
        f"# dem trade {grid.name} (jamming {__version__})",
        "",
        f"Seeds {', '.join(map(str, grid.seeds))} (reference: "
        f"{', '.join(map(str, grid.reference_seeds))}); pressure compared at phi - phi_c = "
        f"{grid.phi_above_phi_c:g}; errors: mean over seeds [range]; wall time per run "
        "(one series, one seed) on one worker process, mean [range] over seeds; CPU time "
        "of the run's processes (the wall time stretches when other processes share the "
        f"cores: mean load average {points.load_average_1min_mean.mean():.1f}).",
        "",
    ]
    for system, g in points.groupby("system", sort=False):
        lines += [f"## {system}", ""]
        if not (g.point == REFERENCE).any():
            lines += ["The reference has not finished: no errors are computed.", ""]
        else:
            ref = g[g.point == REFERENCE].iloc[0]
            lines += [
                f"Reference: N = {ref.n_particles}, {ref.compression_rate_diameter_per_step:g} "
                f"D/step, relaxation {ref.relaxation}, dt = {ref.time_step_fraction:g} t_c: "
                f"phi_c {ref.phi_c_mean:.4f}, Z_c {ref.Z_c_mean:.2f}, alpha {ref.alpha_mean:.2f}, "
                f"beta {ref.beta_mean:.2f}, pressure at +{grid.phi_above_phi_c:g} "
                f"{ref.pressure_at_delta_phi_Pa_mean:.3g} Pa (means over its seeds).",
                "",
            ]
        lines += [
            "| point | N | D/step | wall time (s) | CPU time (s) | phi_c error "
            "| phi_c bracket mid error | Z_c error | alpha error | beta error "
            "| pressure ratio - 1 | packings (undecided) | seeds flagged |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for _, p in g.iterrows():
            cells = _error_cells(p)
            wall = _cell(p.wall_time_s_mean, p.wall_time_s_low, p.wall_time_s_high, 3, False)
            lines.append(
                f"| {p.point} | {p.n_particles} | {p.compression_rate_diameter_per_step:g} | "
                f"{wall}{' (resumed)' if p.any_wall_time_resumed else ''} | "
                f"{p.cpu_time_s_mean:.0f} | "
                + " | ".join(cells)
                + f" | {p.packings_mean:.0f} ({p.undecided_mean:.1f}) | "
                f"{p.seeds_with_fit_flags} of {len(p.seeds.split())} |"
            )
        lines += [
            "",
            "The estimates (mean [range] over seeds; phi_c and alpha from the pressure fit, "
            "Z_c and beta with rattlers removed, the pressure from each run's fit):",
            "",
            "| point | phi_c | Z_c | alpha | beta | pressure at phi_c + "
            f"{grid.phi_above_phi_c:g} (Pa) | phi_c bracket (seed means) |",
            "|---|---|---|---|---|---|---|",
        ]
        for _, p in g.iterrows():
            cells = [
                _cell(p[f"{stem}_mean"], p[f"{stem}_low"], p[f"{stem}_high"], 4, False)
                for stem in ("phi_c", "Z_c", "alpha", "beta", "pressure_at_delta_phi_Pa")
            ]
            lines.append(
                f"| {p.point} | "
                + " | ".join(cells)
                + f" | [{p.phi_c_bracket_low_mean:.4f}, {p.phi_c_bracket_high_mean:.4f}] |"
            )
        lines.append("")
    if len(presets):
        lines += ["## Presets", ""] + preset_table(points, presets) + [""]
        lines += ["## Presets (brief, for the README)", ""]
        lines += preset_table(points, presets, brief=True) + [""]
    return "\n".join(lines)


def preset_table(points, presets, brief=False) -> list[str]:
    """The preset table (Markdown lines): per preset and series (seeds pooled), its cost
    here on one worker and its distance from the reference, measured where a point of the
    grid has every knob of the series, else ``dem plan``'s forecast and no distance; then
    each preset's total. ``brief`` (the README's): the measured series and the totals."""
    lines = [
        "| preset | series (seeds) | N | cost here, one worker | phi_c error "
        "| phi_c bracket mid error | Z_c error | alpha error | beta error "
        "| pressure ratio - 1 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    from ..plan import _duration

    for (preset, group), g in presets.groupby(["preset", "group"], sort=False):
        first = g.iloc[0]
        if brief and first.placed != "measured":
            continue
        seeds = len(g)
        if first.placed == "measured":
            p = points[(points.system == first.system) & (points.point == first.point)].iloc[0]
            wall = (
                f"{_duration(first.cost_s)} CPU per seed (measured: point {first.point}; "
                f"dem plan forecast {_duration(first.forecast_s)})"
            )
            errors = _error_cells(p)
        else:
            wall = f"{_duration(first.cost_s)} per seed (dem plan forecast)"
            errors = ["not measured"] * len(QUANTITIES)
        lines.append(
            f"| {preset} | {group} ({seeds}) | {first.n_particles} | {wall} | "
            + " | ".join(errors)
            + " |"
        )
    for preset, g in presets.groupby("preset", sort=False):
        measured = g[g.placed == "measured"].cost_s.sum()
        forecast = g[g.placed == "forecast"].cost_s.sum()
        lines.append(
            f"| **{preset}** | all {len(g)} series | {g.n_particles.iloc[0]} | "
            f"{_duration(measured + forecast)} of one "
            f"worker ({_duration(measured)} measured, {_duration(forecast)} forecast) |"
            + " |"
            * len(QUANTITIES)
        )
    return lines
