"""``dem analyze DIR``: fits, Table I, micromechanics, figures and the Markdown report.

Pure post-processing of the run files of a study directory: nothing is simulated, and
running it again rewrites the same tables, figures and report.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from . import figures
from .critical import group_fits, load_index, table_one
from .micromechanics import json_ready, micromechanics

PAPER_TABLE = Path(__file__).resolve().parents[1] / "data" / "table1.csv"
PRESSURES_PER_GROUP = 4  # packings per group for the distributions (Figs. 8, 9, 11-13)


def _fmt(value, digits=4):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def _with_interval(fit, field, digits=4):
    if not fit:
        return "-"
    lo, hi = fit[f"{field}_interval"]
    return f"{fit[field]:.{digits}g} [{lo:.{digits}g}, {hi:.{digits}g}]"


def _chosen(group: pd.DataFrame, count=PRESSURES_PER_GROUP) -> pd.DataFrame:
    """Jammed packings spread evenly in log pressure, lowest first."""
    jammed = group[group.verdict == "jammed"].sort_values("pressure_Pa")
    if len(jammed) <= count:
        return jammed
    logp = np.log(jammed.pressure_Pa.to_numpy())
    picks = [int(np.argmin(np.abs(logp - t))) for t in np.linspace(logp[0], logp[-1], count)]
    return jammed.iloc[sorted(set(picks))]


def _law_provenance(frame: pd.DataFrame) -> list[str]:
    lines = []
    import h5py

    seen = set()
    for path in frame[frame.law == "emulsion"].run_file:
        with h5py.File(path, "r") as f:
            law = f.attrs["law_file_json"]
        if not law or law in seen:
            continue
        seen.add(law)
        data = json.loads(law)
        ci = data.get("confidence_intervals", {})
        prov = data.get("provenance", {})
        a, b = data["area_prefactor"], data["area_exponent"]
        lines.append(
            f"- A_cal = {a:.4g} A_mea^{b:.4g} (95 % intervals a {ci.get('area_prefactor')}, "
            f"b {ci.get('area_exponent')}; {data.get('n_contacts')} contacts), hence "
            f"f = {data['force_prefactor']:.4g} sigma R^{data['radius_exponent']:.3g} "
            f"xi^{data['force_exponent']:.4g} (lengths in {data['length_unit_m']:g} m). "
            f"Source: {prov.get('input_file')} (emulsion_fit {prov.get('version')}, "
            f"{prov.get('created')})."
        )
    return lines


def analyze(study_dir, out_dir=None, confidence=0.95) -> Path:
    """Analyse a study directory; returns the path of ``report.md``."""
    study_dir = Path(study_dir)
    out = Path(out_dir) if out_dir else study_dir / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    frame = load_index(study_dir)
    if frame.empty:
        raise ValueError(f"{study_dir}: no run files (SERIES/phi_*.h5) to analyse")
    frame.to_csv(out / "index.csv", index=False)
    results = group_fits(frame, confidence)
    (out / "fits.json").write_text(json.dumps(json_ready(results), indent=1))
    table = table_one(results, PAPER_TABLE)
    table.to_csv(out / "table1.csv", index=False)

    figs = _figures(frame, results, out)
    text = _report(study_dir, frame, results, table, figs)
    path = out / "report.md"
    path.write_text(text)
    return path


def _figures(frame, results, out) -> dict:
    by_group = {r["group"]: r for r in results}
    series = []
    for group, g in frame.groupby("group"):
        r = by_group[group]
        entry = {
            "label": r["label"],
            "phi": g.phi.to_numpy(),
            "pressure_Pa": g.pressure_Pa.to_numpy(),
            "Z": g.coordination_number_rattlers_removed.to_numpy(),
            "verdict": g.verdict.to_numpy(),
            "participation_number": g.participation_number.to_numpy(),
        }
        pf, zf = r["pressure_fit"], r["coordination_fit"]
        if pf:
            entry["fit"] = {
                "phi_c": pf["threshold"],
                "alpha": pf["exponent"],
                "prefactor": pf["prefactor"],
            }
            if zf:
                entry["fit"].update(
                    Z_c=zf["offset"], beta=zf["exponent"], Z_prefactor=zf["prefactor"]
                )
        series.append((r, entry))
    figs = {}
    for system, test in (
        ("emulsion", lambda r: r["law"] != "hertz_mindlin"),
        ("granular", lambda r: r["law"] == "hertz_mindlin"),
    ):
        chosen = [e for r, e in series if test(r)]
        if chosen:
            figs[f"pressure_evolution_{system}"] = figures.plot_pressure_evolution(
                _bracket_histories(frame, [r for r, _ in series if test(r)]),
                out / f"fig3_pressure_evolution_{system}.png",
            )
            figs[f"equation_of_state_{system}"] = figures.plot_equation_of_state(
                chosen, out / f"fig4_equation_of_state_{system}.png"
            )
    figs["participation"] = figures.plot_participation(
        [e for _, e in series], out / "fig10_participation_number.png"
    )

    # distributions at a few pressures, for each system's first group (paper Sec. IV B)
    micro = {}
    for group, g in frame.groupby("group"):
        entries = []
        for _, row in _chosen(g).iterrows():
            m = micromechanics(row.run_file)
            m["label"] = f"P = {row.pressure_Pa:.3g} Pa"
            m["group"] = int(group)
            entries.append(m)
        micro[group] = entries
    (out / "micromechanics.json").write_text(json.dumps(json_ready(micro)))
    for system, frictional in (("emulsion", False), ("granular", True)):
        groups = [
            r
            for r in results
            if (r["law"] == "hertz_mindlin") == frictional and micro.get(r["group"])
        ]
        if not groups:
            continue
        # the paper's Sec. IV B uses the emulsions' slowest and the grains' fastest rate
        pick = (min if not frictional else max)(
            groups, key=lambda r: r["compression_rate_diameter_per_step"]
        )
        entries = micro[pick["group"]]
        tag = f"{system}: {pick['label']}"
        figs[f"normal_forces_{system}"] = figures.plot_force_distributions(
            entries, out / f"fig8_9_normal_forces_{system}.png"
        )
        if frictional:
            figs["tangential_forces"] = figures.plot_force_distributions(
                entries, out / "fig8b_tangential_forces.png", component="tangential"
            )
        low_high = [entries[0], entries[-1]] if len(entries) > 1 else entries
        figs[f"radial_distribution_{system}"] = figures.plot_radial_distribution(
            low_high, out / f"fig11_radial_distribution_{system}.png"
        )
        figs[f"contact_numbers_{system}"] = figures.plot_contact_numbers(
            entries, out / f"fig12_13_contact_numbers_{system}.png"
        )
        figs[f"_source_{system}"] = tag
    # P(Sigma) by rate at a common pressure (Fig. 5): per finite-mu group, the packing
    # nearest the geometric mean of the groups' median pressures
    finite = [
        r
        for r in results
        if r["law"] == "hertz_mindlin" and 0 < r["friction"] < math.inf and micro.get(r["group"])
    ]
    if finite:
        target = math.exp(
            np.mean(
                [np.log(np.median([m["pressure_Pa"] for m in micro[r["group"]]])) for r in finite]
            )
        )
        entries = []
        for r in sorted(finite, key=lambda r: -r["compression_rate_diameter_per_step"]):
            m = min(micro[r["group"]], key=lambda m: abs(math.log(m["pressure_Pa"] / target)))
            entries.append(dict(m, label=f"{r['label']}, P = {m['pressure_Pa']:.3g} Pa"))
        figs["plasticity"] = figures.plot_plasticity(entries, out / "fig5_plasticity_index.png")
        figs["_plasticity_entries"] = [
            (e["label"], (e.get("plasticity_index") or {}).get("fraction_near_one"))
            for e in entries
        ]
    rough = [(r, e) for r, e in series if r["law"] == "hertz_mindlin" and math.isinf(r["friction"])]
    if rough:
        entries = []
        for r, e in rough:
            sf = r["stress_coordination_fit"]
            entries.append(
                dict(
                    e,
                    fit={
                        "Z_c": sf["threshold"],
                        "exponent": sf["exponent"],
                        "prefactor": sf["prefactor"],
                    }
                    if sf
                    else {},
                )
            )
        figs["stress_vs_z"] = figures.plot_stress_vs_z(entries, out / "fig7_stress_vs_z.png")
    return figs


def _bracket_histories(frame, results) -> list[dict]:
    """Relaxation pressure of the two packings either side of each group's phi_c (Fig. 3)."""
    import h5py

    entries = []
    for r in results:
        low, high = r["phi_c_bracket"]
        if not (math.isfinite(low) and math.isfinite(high)):
            continue
        g = frame[frame.group == r["group"]]
        for phi, side in ((high, "jammed"), (low, "unjammed")):
            row = g.iloc[int(np.argmin(np.abs(g.phi.to_numpy() - phi)))]
            with h5py.File(row.run_file, "r") as f:
                stage = f["timeseries/stage"][...] == 1
                step = f["timeseries/step"][...][stage]
                pressure = f["timeseries/pressure_Pa"][...][stage]
            entries.append(
                {
                    "label": f"{r['label']}: phi = {row.phi:.5f} ({side})",
                    "step": step - step[0],
                    "pressure_Pa": pressure,
                }
            )
    return entries


def _report(study_dir, frame, results, table, figs) -> str:
    lines = [
        f"# Jamming study `{Path(study_dir).name}`",
        "",
        f"Analysed by dem {__version__} from {len(frame)} run files in `{study_dir}` "
        "(pure post-processing: `dem analyze` reruns give the same report). Reference: "
        "Zhang & Makse, PRE 72, 011301 (2005), Sec. IV and Table I.",
        "",
    ]
    info_path = Path(study_dir) / "study_info.json"
    if info_path.exists():
        info = json.loads(info_path.read_text())
        lines += [
            f"Run by dem {info['version']} on {info['cpu']} with {info['workers']} workers x "
            f"{info['threads_per_worker']} threads; the last `dem study` invocation took "
            f"{info['wall_s_this_invocation']:.0f} s (finished {info['finished']}).",
            "",
        ]

    def values(column):  # every value a knob takes in the study
        return ", ".join(sorted({f"{v:g}" for v in frame[column] if isinstance(v, float)}))

    lines += [
        "## The protocol",
        "",
        f"- Random gas at phi = {values('scene.protocol.initial_phi')} in a periodic cube, "
        "isotropic compression, constant-volume relaxation with global damping "
        f"{values('scene.integrator.damping')} / t_c; time step "
        f"{values('scene.integrator.time_step_fraction')} t_c (t_c = sqrt(m/k) at the "
        f"largest allowed overlap xi/R = {values('scene.integrator.max_overlap')}); a "
        "knob with several values names them in the series labels.",
        "- Rates are strains per step (the box side shrinks by the rate in mean diameters "
        "each step). Because t_c is taken at `max_overlap` and the step is a fraction of "
        "it, the same per-step rate means another physical rate when either changes: the "
        "table below gives each rate also per contact time and in m/s.",
    ]
    if values("scene.protocol.gas_compression_rate_diameter_per_step"):
        lines.append(
            "- Named schedule: the contact-free gas is compressed at "
            f"{values('scene.protocol.gas_compression_rate_diameter_per_step')} D/step up to "
            f"phi = {values('scene.protocol.gas_phi')}, then at the series' rate."
        )
    lines += [
        "- Verdicts: *jammed* = the pressure's linear trend over the last window changed it "
        "by less than the tolerance, with the unbalanced force (and, with friction, torque) "
        "ratio under tolerance and the spin energy under its fraction of the elastic energy; "
        "*unjammed* = the pressure stayed at zero over a whole window; *undecided* = the "
        "budget ran out first. Undecided states are listed and never fitted.",
        "- Fits: P = A (phi - phi_c)^alpha by least squares on log P with phi_c free (Eq. 13); "
        "Z - Z_c = B (phi - phi_c)^beta by least squares on Z with phi_c from the pressure fit "
        "(Eq. 14); 95 % intervals by profile likelihood (t threshold), the Z intervals widened "
        "to the union over phi_c's interval. Fit range: every jammed packing of the group "
        "(the range of phi - phi_c is given per group).",
        "- Z is given two ways: floaters (no contact) excluded, as the paper defines it, and "
        "with rattlers removed iteratively (fewer than 4 contacts frictionless, the rule "
        "under which Z_c = 6; fewer than 2 with friction, since two opposed frictional "
        "contacts can balance while the 4-contact rule would dismantle a packing near "
        "its Z_c = 4).",
        "",
        "## The law",
        "",
    ]
    provenance = _law_provenance(frame)
    lines += provenance or ["- no emulsion-law series in this study"]
    lines += ["", "## Table I, ours beside the paper's", ""]
    header = (
        "| ours | N | rate (D/step) | D per t_c | phi_c bracket | phi_c fit | Z_c (rattlers "
        "removed) | Z_c (floaters excl.) | alpha | beta | paper row | paper phi_c, Z_c, "
        "alpha, beta |"
    )
    lines += [header, "|" + "---|" * 12]
    for _, t in table.iterrows():
        paper = (
            f"{_fmt(t.get('paper_phi_c'))}, {_fmt(t.get('paper_Z_c'))}, "
            f"{_fmt(t.get('paper_alpha'))}, {_fmt(t.get('paper_beta'))}"
        )
        lines.append(
            f"| {t.ours} | {t.n_particles} | {t.rate_diameter_per_step:.3g} | "
            f"{t.rate_diameter_per_contact_time:.3g} | [{_fmt(t.phi_c_bracket_low, 5)}, "
            f"{_fmt(t.phi_c_bracket_high, 5)}] | {_ci(t, 'phi_c_fit', 5)} | "
            f"{_ci(t, 'Z_c_rattlers_removed')} | {_ci(t, 'Z_c_floaters_excluded')} | "
            f"{_ci(t, 'alpha')} | {_ci(t, 'beta')} | {t.paper_row} | {paper} |"
        )
    lines += ["", "Differences from the paper's row (ours - paper; `table1.csv` has them all):", ""]
    for _, t in table.iterrows():
        if "phi_c_fit_minus_paper" in t and isinstance(t.get("paper_phi_c"), float):
            lines.append(
                f"- {t.ours}: phi_c {_fmt(t.get('phi_c_fit_minus_paper'), 3)}, Z_c (floaters "
                f"excluded) {_fmt(t.get('Z_c_floaters_excluded_minus_paper'), 3)}, alpha "
                f"{_fmt(t.get('alpha_minus_paper'), 3)}, beta {_fmt(t.get('beta_minus_paper'), 3)}"
            )
    lines += ["", "## Series", ""]
    for r in results:
        pf = r["pressure_fit"]
        lines.append(f"### {r['label']}")
        lines.append("")
        lines.append(
            f"- N = {r['n_particles']}, seeds {r['seeds']}; rate "
            f"{r['compression_rate_diameter_per_step']:.3g} D/step = "
            f"{r['compression_rate_diameter_per_contact_time']:.3g} D per contact time "
            f"= {r['compression_speed_m_per_s']:.3g} m/s of the box side (the paper's mapping "
            f"would call it {_fmt(r['paper_rate_m_per_s'], 3)} m/s)."
        )
        lines.append(
            f"- {r['n_jammed']} jammed, {r['n_unjammed']} unjammed, {len(r['undecided'])} "
            f"undecided, {len(r['failed'])} failed. phi_c bracket (seeds pooled): "
            f"[{_fmt(r['phi_c_bracket'][0], 6)}, {_fmt(r['phi_c_bracket'][1], 6)}]; by seed: "
            + ", ".join(
                f"{k}: [{_fmt(v[0], 6)}, {_fmt(v[1], 6)}]"
                for k, v in r["phi_c_bracket_by_seed"].items()
            )
        )
        if pf:
            lines.append(
                f"- Pressure fit over phi in [{pf['x_range'][0]:.5f}, {pf['x_range'][1]:.5f}] "
                f"({pf['n_points']} packings): phi_c = {_with_interval(pf, 'threshold', 5)}, "
                f"alpha = {_with_interval(pf, 'exponent')}, log-residual sd "
                f"{pf['residual_sd']:.3g}."
            )
        nf = r["pressure_fit_near"]
        if nf:
            lines.append(
                f"- The same fit over phi in [{nf['x_range'][0]:.5f}, {nf['x_range'][1]:.5f}] "
                f"only ({nf['n_points']} packings nearest phi_c): phi_c = "
                f"{_with_interval(nf, 'threshold', 5)}, alpha = {_with_interval(nf, 'exponent')}."
            )
        for key, name in (
            ("coordination_fit", "rattlers removed"),
            ("coordination_fit_paper_z", "floaters excluded"),
        ):
            zf = r[key]
            if zf:
                lines.append(
                    f"- Z ({name}): Z_c = {_with_interval(zf, 'offset')}, beta = "
                    f"{_with_interval(zf, 'exponent')}."
                )
        sf = r["stress_coordination_fit"]
        if sf:
            lines.append(
                f"- sigma ~ (Z - Z_c)^x (Eq. 19): Z_c = {_with_interval(sf, 'threshold')}, "
                f"x = {_with_interval(sf, 'exponent')}."
            )
        for u in r["undecided"]:
            lines.append(
                f"- undecided: {u['series']} at phi = {u['phi']:.6f} (drift "
                f"{_fmt(u['relaxation_drift'], 3)} per window)"
            )
        for u in r["unfinished"]:
            lines.append(
                f"- unfinished (the study was stopped; rerun it to finish): "
                f"{u['series']} at phi = {u['phi']:.6f}"
            )
        for flag in r["flags"]:
            lines.append(f"- **flag:** {flag}")
        lines.append("")
    lines += _comparison(results, figs)
    lines += ["", "## Figures", ""]
    for key, path in figs.items():
        if key.startswith("_"):
            continue
        lines += [f"![{key}]({Path(path).name})", ""]
    return "\n".join(lines) + "\n"


def _ci(t, name, digits=4):
    value = t.get(name)
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}g} [{t[name + '_low']:.{digits}g}, {t[name + '_high']:.{digits}g}]"


def _comparison(results, figs) -> list[str]:
    """Emulsions against grains, in words and numbers."""
    lines = ["## Emulsions against grains", ""]

    def phi_c(r):
        pf = r["pressure_fit"]
        return (pf["threshold"], pf["threshold_interval"]) if pf else (math.nan, (math.nan,) * 2)

    emulsion = [r for r in results if r["law"] == "emulsion"]
    granular = sorted(
        [r for r in results if r["law"] == "hertz_mindlin" and 0 < r["friction"] < math.inf],
        key=lambda r: -r["compression_rate_diameter_per_step"],
    )
    rough = [r for r in results if r["law"] == "hertz_mindlin" and math.isinf(r["friction"])]
    for r in emulsion:
        value, (lo, hi) = phi_c(r)
        pf = r["pressure_fit"]
        lines.append(
            f"- {r['label']}: phi_c = {_fmt(value, 5)} [{_fmt(lo, 5)}, {_fmt(hi, 5)}], "
            f"alpha = {_fmt(pf['exponent'] if pf else None, 3)}."
        )
    if len(emulsion) > 1:
        ivs = [phi_c(r)[1] for r in emulsion]
        overlap = max(iv[0] for iv in ivs) <= min(iv[1] for iv in ivs)
        lines.append(
            "- Emulsion phi_c at different rates: intervals "
            f"{'overlap' if overlap else 'do NOT overlap'} "
            "(the paper: phi_c = 0.645 independent of rate)."
        )
    for r in granular:
        value, (lo, hi) = phi_c(r)
        lines.append(
            f"- {r['label']}: phi_c = {_fmt(value, 5)} [{_fmt(lo, 5)}, {_fmt(hi, 5)}], "
            f"bracket [{_fmt(r['phi_c_bracket'][0], 5)}, {_fmt(r['phi_c_bracket'][1], 5)}]."
        )
    fitted = [r for r in granular if r["pressure_fit"]]
    if len(fitted) > 1:
        values = [phi_c(r)[0] for r in fitted]
        falling = all(a > b for a, b in zip(values, values[1:]))
        fast, slow = phi_c(fitted[0])[1], phi_c(fitted[-1])[1]
        separate = slow[1] < fast[0]
        brackets = ", ".join(
            f"[{_fmt(r['phi_c_bracket'][0], 5)}, {_fmt(r['phi_c_bracket'][1], 5)}]"
            for r in granular
        )
        lines.append(
            f"- Granular mu = 0.3, fastest to slowest fitted rate: phi_c "
            f"{'falls monotonically' if falling else 'does not fall monotonically'} "
            f"({', '.join(_fmt(v, 5) for v in values)}); the extremes' intervals "
            f"{'do not overlap' if separate else 'overlap'} (the paper: 0.604 down to 0.576). "
            f"Brackets, fastest to slowest: {brackets}."
        )
    if emulsion and granular:
        e = np.nanmean([phi_c(r)[0] for r in emulsion])
        g = np.nanmax([phi_c(r)[0] for r in granular])
        lines.append(
            f"- Emulsions jam {'above' if e > g else 'BELOW'} every granular mu = 0.3 series "
            f"(emulsion mean phi_c {e:.4f}, highest granular {g:.4f})."
        )
    for r in rough:
        value, (lo, hi) = phi_c(r)
        same = [
            g
            for g in granular
            if g["compression_rate_diameter_per_step"] == r["compression_rate_diameter_per_step"]
        ]
        cmp = ""
        if same:
            cmp = f"; mu = 0.3 at the same rate: {_fmt(phi_c(same[0])[0], 5)}"
        zf = r["coordination_fit"]
        lines.append(
            f"- {r['label']}: phi_c = {_fmt(value, 5)} [{_fmt(lo, 5)}, {_fmt(hi, 5)}]{cmp}; "
            f"Z_c (rattlers removed) = {_fmt(zf['offset'] if zf else None, 3)} "
            "(the paper: 3.98)."
        )
    for label, fraction in figs.get("_plasticity_entries", []):
        lines.append(
            f"- Fraction of contacts at Sigma >= 0.99, {label}: "
            f"{_fmt(100 * fraction if fraction is not None else None, 3)} %"
        )
    return lines
