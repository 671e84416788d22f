"""Critical laws of a study: phi_c two ways, P ~ (phi-phi_c)^alpha, Z-Z_c ~ (phi-phi_c)^beta.

The index is rebuilt from the run files (:func:`dem.study.index.packing_row`), so the
analysis needs nothing but the files. Packings are grouped by everything that shaped them
except the seed and the target (law, friction, rate, N, ...): a *group* is one row of
Table I, its seeds pooled. Only *jammed* packings enter the fits; undecided ones are listed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..study.index import packing_row
from ..study.runner import bracket
from . import fits

# what distinguishes one Table I row from another: everything but seed and target
GROUP_COLUMNS = [
    "law",
    "friction",
    "compression_rate_diameter_per_step",
    "n_particles",
    "scene.protocol.gas_compression_rate_diameter_per_step",
    "scene.integrator.damping",
    "scene.integrator.time_step_fraction",
    "scene.contact.law_file",
]
# the knobs a label names when they differ between the groups of one analysis
PROTOCOL_KNOBS = {
    "scene.protocol.gas_compression_rate_diameter_per_step": "fast gas (D/step)",
    "scene.integrator.damping": "damping (1/t_c)",
    "scene.integrator.time_step_fraction": "dt (t_c)",
}
MIN_FIT_POINTS = 4
# the free threshold of a fit is searched this far below the smallest x fitted; an interval
# that reaches the edge is reported open (the data do not bound it)
PHI_C_SEARCH = 0.1
Z_C_SEARCH = 3.0
# the second, narrower fit range: jammed packings within this of the lowest jammed phi
NEAR_RANGE = 0.02
# each fit of a group, as the flags name it, and its parameters
FIT_NAMES = {
    "pressure_fit": ("pressure fit (Eq. 13)", {"threshold": "phi_c", "exponent": "alpha"}),
    "pressure_fit_near": ("pressure fit near phi_c", {"threshold": "phi_c", "exponent": "alpha"}),
    "coordination_fit": ("Z fit, rattlers removed (Eq. 14)", {"offset": "Z_c", "exponent": "beta"}),
    "coordination_fit_paper_z": (
        "Z fit, floaters excluded (Eq. 14)",
        {"offset": "Z_c", "exponent": "beta"},
    ),
    "stress_coordination_fit": (
        "sigma ~ (Z - Z_c)^x fit (Eq. 19)",
        {"threshold": "Z_c", "exponent": "x"},
    ),
}


def load_index(study_dir) -> pd.DataFrame:
    """One row per relaxed packing of a study directory, read from the run files."""
    files = sorted(Path(study_dir).glob("*/phi_*.h5"))
    rows = [packing_row(p) for p in files]
    frame = pd.DataFrame(rows)
    if frame.empty:
        return frame
    for column in GROUP_COLUMNS:
        if column not in frame:
            frame[column] = np.nan
    keys = frame[GROUP_COLUMNS].apply(lambda c: c.map(repr)).agg("|".join, axis=1)
    frame["group"] = pd.Categorical(keys).codes
    # a label names the law and rate, and the protocol knobs that differ between groups
    varying = [c for c in PROTOCOL_KNOBS if frame[c].map(repr).nunique() > 1]
    frame["label"] = frame.apply(lambda row: _label(row, varying), axis=1)
    return frame


def _label(row, varying=()) -> str:
    if row["law"] == "hertz_mindlin":
        mu = "inf" if math.isinf(row["friction"]) else f"{row['friction']:g}"
        name = f"granular mu={mu}"
    elif row["law"] == "emulsion":
        source = str(row.get("scene.contact.law_file", ""))
        name = "emulsion (fitted law)" if "law_fitted" in source else "emulsion"
    else:
        name = row["law"]
    label = f"{name}, {row['compression_rate_diameter_per_step']:.3g} D/step"
    for column in varying:
        value = row[column]
        missing = value is None or (isinstance(value, float) and not math.isfinite(value))
        label += f", {PROTOCOL_KNOBS[column]} " + ("none" if missing else f"{value:g}")
    return label


def _interval(fit, name):
    lo, hi = getattr(fit, f"{name}_interval")
    return float(lo), float(hi)


def group_fits(frame: pd.DataFrame, confidence=0.95) -> list[dict]:
    """Per group: phi_c bracket (per seed and pooled), the fits of Eqs. 13, 14 (and 19 for
    mu = inf), with intervals, fit ranges and every flag."""
    out = []
    for group, g in frame.groupby("group"):
        first = g.iloc[0]
        rows = g.to_dict("records")
        low, high = bracket(rows)
        seeds = {int(seed): bracket(s.to_dict("records")) for seed, s in g.groupby("seed")}
        res = {
            "group": int(group),
            "label": first["label"],
            "law": first["law"],
            "friction": float(first["friction"]),
            "compression_rate_diameter_per_step": float(
                first["compression_rate_diameter_per_step"]
            ),
            "compression_rate_diameter_per_contact_time": float(
                first["compression_rate_diameter_per_contact_time"]
            ),
            "compression_speed_m_per_s": float(first["compression_speed_m_per_s"]),
            "paper_rate_m_per_s": float(first["paper_rate_m_per_s"]),
            "n_particles": int(first["n_particles"]),
            "seeds": sorted(seeds),
            "phi_c_bracket": [low, high],
            "phi_c_bracket_by_seed": {k: list(v) for k, v in seeds.items()},
            "n_jammed": int((g.verdict == "jammed").sum()),
            "n_unjammed": int((g.verdict == "unjammed").sum()),
            "undecided": g.loc[
                g.verdict == "undecided", ["series", "phi", "relaxation_drift"]
            ].to_dict("records"),
            "failed": g.loc[g.verdict == "failed", ["series", "phi"]].to_dict("records"),
            # a study stopped mid-relaxation leaves these: resumable, not yet classified
            "unfinished": g.loc[g.verdict == "running", ["series", "phi"]].to_dict("records"),
            "flags": [],
        }
        jammed = g[g.verdict == "jammed"].sort_values("phi")
        res.update(_fits(jammed, res, confidence))
        out.append(res)
    return out


def _fits(jammed, res, confidence) -> dict:
    out = {
        "pressure_fit": None,
        "coordination_fit": None,
        "coordination_fit_paper_z": None,
        "stress_coordination_fit": None,
        "pressure_fit_near": None,
    }
    if len(jammed) < MIN_FIT_POINTS:
        res["flags"].append(f"only {len(jammed)} jammed packings: no fit")
        return out
    phi = jammed.phi.to_numpy()
    try:
        p_fit = fits.threshold_power_law_fit(
            phi,
            jammed.pressure_Pa.to_numpy(),
            confidence=confidence,
            lowest_threshold=phi.min() - PHI_C_SEARCH,
        )
    except ValueError as err:
        res["flags"].append(f"pressure fit failed: {err}")
        return out
    out["pressure_fit"] = p_fit.as_dict()
    # the same fit over the packings nearest phi_c only: how much alpha owes to the range
    near = phi <= phi.min() + NEAR_RANGE
    if near.sum() >= MIN_FIT_POINTS and near.sum() < phi.size:
        try:
            out["pressure_fit_near"] = fits.threshold_power_law_fit(
                phi[near],
                jammed.pressure_Pa.to_numpy()[near],
                confidence=confidence,
                lowest_threshold=phi.min() - PHI_C_SEARCH,
            ).as_dict()
        except ValueError:
            pass
    low, high = res["phi_c_bracket"]
    if math.isfinite(low) and p_fit.threshold_interval[1] < low:
        res["flags"].append(
            f"fitted phi_c = {p_fit.threshold:.5f} (interval up to "
            f"{p_fit.threshold_interval[1]:.5f}) lies below phi = {low:.5f}, a packing that "
            "unjams: the power law does not hold down to phi_c (a frictional jump in stress?)"
        )
    if math.isfinite(high) and p_fit.threshold_interval[0] > high:
        res["flags"].append(
            f"fitted phi_c = {p_fit.threshold:.5f} lies above phi = {high:.5f}, a jammed packing"
        )
    if p_fit.threshold_at_bound:
        res["flags"].append("fitted phi_c sits at the edge of its search range")
    if not math.isfinite(low):
        res["flags"].append(
            "no unjammed packing below the jammed ones: phi_c is not bracketed from below, "
            "the fitted phi_c extrapolates the jammed side"
        )
    for key, column in (
        ("coordination_fit", "coordination_number_rattlers_removed"),
        ("coordination_fit_paper_z", "coordination_number"),
    ):
        try:
            z_fit = fits.excess_power_law_fit(
                phi,
                jammed[column].to_numpy(),
                p_fit.threshold,
                x_c_interval=p_fit.threshold_interval,
                confidence=confidence,
            )
            out[key] = z_fit.as_dict()
        except ValueError as err:
            res["flags"].append(f"{column} fit failed: {err}")
    if math.isinf(res["friction"]):
        try:
            z = jammed.coordination_number_rattlers_removed.to_numpy()
            out["stress_coordination_fit"] = fits.threshold_power_law_fit(
                z,
                jammed.pressure_Pa.to_numpy(),
                confidence=confidence,
                lowest_threshold=z.min() - Z_C_SEARCH,
            ).as_dict()
        except ValueError as err:
            res["flags"].append(f"sigma ~ (Z - Z_c)^x fit failed: {err}")
    res["flags"] += _unbounded_flags(out)
    return out


def _unbounded_flags(out) -> list[str]:
    """One flag per fit whose estimate or interval ends sit on a limit of the search: there
    the numbers are the limit, not what the data say."""
    flags = []
    low_beta, high_beta = fits.EXCESS_EXPONENT_RANGE
    for key, (name, parameters) in FIT_NAMES.items():
        fit = out.get(key)
        if not fit:
            continue
        open_ends = []
        for field, label in parameters.items():
            low, high = fit[f"{field}_interval_open"]
            sides = [side for side, is_open in (("below", low), ("above", high)) if is_open]
            if sides:
                open_ends.append(f"{label} ({' and '.join(sides)})")
        at_edge = []
        if key != "pressure_fit" and fit.get("threshold_at_bound"):
            at_edge.append(parameters["threshold"])
        if "offset" in parameters and not (
            low_beta * (1 + 1e-6) < fit["exponent"] < high_beta * (1 - 1e-6)
        ):
            at_edge.append("beta")
        if at_edge:
            flags.append(f"{name}: fitted {' and '.join(at_edge)} at the edge of the search range")
        if open_ends:
            flags.append(
                f"{name}: the data do not bound {', '.join(open_ends)}; those interval "
                "ends are limits of the search, not of the confidence"
            )
    return flags


def table_one(results: list[dict], paper_csv) -> pd.DataFrame:
    """Our Table I rows, each beside the paper's row of the same system, friction and
    (nearest) rate in diameters per step, with the differences."""
    paper = pd.read_csv(paper_csv, comment="#")
    rows = []
    for r in results:
        system = "granular" if r["law"] == "hertz_mindlin" else "emulsion"
        friction = r["friction"]
        cands = paper[paper.system == system]
        cands = cands[cands.friction.astype(float) == (friction if system == "granular" else 0.0)]
        row = {
            "ours": r["label"],
            "n_particles": r["n_particles"],
            "rate_diameter_per_step": r["compression_rate_diameter_per_step"],
            "rate_diameter_per_contact_time": r["compression_rate_diameter_per_contact_time"],
            "phi_c_bracket_low": r["phi_c_bracket"][0],
            "phi_c_bracket_high": r["phi_c_bracket"][1],
        }
        pf, zf = r["pressure_fit"], r["coordination_fit"]
        row.update(_estimate("phi_c_fit", pf, "threshold"))
        row.update(_estimate("alpha", pf, "exponent"))
        row.update(_estimate("Z_c_rattlers_removed", zf, "offset"))
        row.update(_estimate("beta", zf, "exponent"))
        row.update(_estimate("Z_c_floaters_excluded", r["coordination_fit_paper_z"], "offset"))
        if r["law"] == "linear" or cands.empty:
            row["paper_row"] = "none (the paper gives no Table I row for this system)"
        else:
            k = np.argmin(
                np.abs(
                    np.log(
                        cands.diameter_fraction_per_step / r["compression_rate_diameter_per_step"]
                    )
                )
            )
            p = cands.iloc[k]
            row["paper_row"] = (
                f"{system}, mu={p.friction}, {p.compression_rate_m_per_s} m/s "
                f"({p.diameter_fraction_per_step:g} D/step)"
            )
            for ours, theirs in (
                ("phi_c_fit", "phi_c"),
                ("Z_c_floaters_excluded", "Z_c"),
                ("alpha", "alpha"),
                ("beta", "beta"),
            ):
                row[f"paper_{theirs}"] = float(p[theirs])
                row[f"{ours}_minus_paper"] = row[ours] - float(p[theirs])
        rows.append(row)
    return pd.DataFrame(rows)


def _estimate(name, fit, field):
    if not fit:
        return {name: math.nan, f"{name}_low": math.nan, f"{name}_high": math.nan}
    lo, hi = fit[f"{field}_interval"]
    return {name: fit[field], f"{name}_low": lo, f"{name}_high": hi}
