"""Command line: ``emulsion-fit synth | fit | score | plot | bench``.

Every bad input ends with one line on stderr, ``emulsion-fit: error: ...``, and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from . import StackError, __version__


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, non-zero exit
        sys.stderr.write(f"emulsion-fit: error: {self.prog}: {message}\n")
        sys.exit(2)


def _positive(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={text!r} is not a number") from None
        if not np.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name}={text!r} must be a positive number")
        return v

    return conv


def _results_path(law_path):
    base = law_path[:-5] if law_path.endswith(".json") else law_path
    return base + ".fit.h5"


def cmd_synth(args):
    from .stack_io import write_stack
    from .synth import synthesize

    stack, truth, attrs = synthesize(
        box_length_um=args.box_length_um,
        volume_fraction=args.volume_fraction,
        mean_radius_um=args.mean_radius_um,
        polydispersity=args.polydispersity,
        area_prefactor=args.area_prefactor,
        area_exponent=args.area_exponent,
        area_scatter=args.area_scatter,
        voxel_size_um=tuple(args.voxel_size) if args.voxel_size else None,
        psf_sigma_um=tuple(args.psf_sigma) if args.psf_sigma else None,
        photons_per_grey=args.photons_per_grey,
        read_noise_grey=args.read_noise_grey,
        facet_grey=args.facet_grey,
        facet_thickness_um=args.facet_thickness_um,
        droplet_volume=args.droplet_volume,
        seed=args.seed,
    )
    attrs["command"] = " ".join(sys.argv)
    write_stack(args.output, stack, truth, attrs)
    from .synth import contact_geometry

    ext = stack.extent_um
    c, r, p = truth["centres_um"], truth["sphere_radii_um"], truth["contacts"]
    n_in = int(np.all((c >= 0) & (c < ext), axis=1).sum())
    pts = (
        contact_geometry(c[p[:, 0]], c[p[:, 1]], r[p[:, 0]], r[p[:, 1]])[0]
        if len(p)
        else np.zeros((0, 3))
    )
    k_in = int(np.all((pts >= 0) & (pts < ext), axis=1).sum())
    print(
        f"wrote {args.output}: image {stack.shape} voxels of {stack.voxel_size_um.tolist()} um, "
        f"{n_in} droplet centres and {k_in} contact points inside the image "
        f"(plant a={truth['attrs']['area_prefactor']}, b={truth['attrs']['area_exponent']}, "
        f"seed={args.seed})"
    )


def _fit_options(args):
    return dict(
        n_sweeps=args.sweeps,
        change_tolerance=args.change_tolerance,
        min_significance=args.min_significance,
        min_xi_um=args.min_xi_um,
        facet_grey=args.facet_grey,
        facet_thickness_um=args.facet_thickness_um,
        psf_sigma_um=tuple(args.psf_sigma) if args.psf_sigma else None,
        area_estimator=args.area_estimator,
        matched_rounds=args.matched_rounds,
        radius_definition=args.radius,
        film=args.film,
        rim=args.rim,
        method=args.method,
        deming_ratio=args.deming_ratio,
        n_bootstrap=args.bootstrap,
        seed=args.seed,
        min_contacts=args.min_contacts,
    )


def format_report(law):
    r = law["fit_report"]
    fa, fb = r["after_annealing"], r["before_annealing"]
    c = r["counts"]
    lines = [
        f"droplets: {c['droplets']} ({c['droplets_cut_by_border']} cut by the border)",
        f"contacts: {c['candidates_after']} overlapping pairs after annealing, "
        f"{c['selected_after']} used (rejected, overlapping: "
        f"{c['rejected_changed']} changed > tolerance, "
        f"{c['rejected_border']} at the border, {c['rejected_saturated']} saturated, "
        f"{c['rejected_small_xi']} with small xi, {c['rejected_faint']} faint)",
        f"after annealing : A_cal = {fa['area_prefactor']:.3f} A_mea^{fa['area_exponent']:.3f}  "
        f"b in [{fa['ci_area_exponent'][0]:.3f}, {fa['ci_area_exponent'][1]:.3f}], "
        f"a in [{fa['ci_area_prefactor'][0]:.3f}, {fa['ci_area_prefactor'][1]:.3f}] "
        f"({100 * fa['level']:.0f} %), N = {fa['n_contacts']}, "
        f"rms log residual {fa['residual_rms']:.3f}",
    ]
    if fb is not None:
        e = r["annealing_effect"]
        lines.append(
            f"before annealing: A_cal = {fb['area_prefactor']:.3g} "
            f"A_mea^{fb['area_exponent']:.3f}  "
            f"b in [{fb['ci_area_exponent'][0]:.3f}, {fb['ci_area_exponent'][1]:.3f}], "
            f"N = {fb['n_contacts']}, rms log residual {fb['residual_rms']:.3f}"
            + (
                "  (b on the estimator's bound: the detected droplets give no usable law)"
                if fb.get("at_bound")
                else ""
            )
        )
        ciw = (
            "n/a (degenerate before)"
            if e["ci_width_ratio"] is None
            else f"x{e['ci_width_ratio']:.2f}"
        )
        lines.append(
            f"annealing changed b by {e['exponent_change']:+.3f}, "
            f"a by x{e['prefactor_ratio']:.3g}; "
            f"rms log residual x{e['residual_rms_ratio']:.2f}, width of the b interval {ciw}; "
            f"image cost {r['image_cost_before']:.4g} -> {r['image_cost_after']:.4g}"
        )
    else:
        lines.append("before annealing: fewer than 5 usable contacts, no fit")
    lines.append(
        f"force law: f = {law['force_prefactor']:.4f} sigma R^{law['radius_exponent']:.3f} "
        f"xi^{law['force_exponent']:.3f} (lengths in um)"
    )
    lines += _calibration_lines(r.get("calibration", {}))
    split = r.get("checks", {}).get("orientation_split")
    if split:
        lines.append(
            f"check: b from facets facing z {split['b_z']:.3f} (N = {split['n_z']}), facing the "
            f"image plane {split['b_plane']:.3f} (N = {split['n_plane']}): "
            f"{split['sigmas']:.1f} sigma apart"
        )
    ratio = r.get("checks", {}).get("contact_residual_ratio")
    if ratio is not None:
        lines.append(f"check: residual around contacts / inside droplets = {ratio:.2f}")
    est = r.get("checks", {}).get("estimator_split")
    if est:
        lines.append(
            f"check: the {est['other']} area estimator gives b {est['b_other']:.3f} "
            f"[{est['ci_b_other'][0]:.3f}, {est['ci_b_other'][1]:.3f}] "
            f"({est['difference']:+.3f}, {est['sigmas']:.1f} sigma)"
        )
    rim = r.get("checks", {}).get("rim_split")
    if rim and rim["k_um"] > 0:
        lines.append(
            f"check: contact lines rounded over {rim['k_um']:.3f} +- {rim['se_um']:.3f} um; "
            f"with the rounding modelled b would be {rim['b_other']:.3f} "
            f"[{rim['ci_b_other'][0]:.3f}, {rim['ci_b_other'][1]:.3f}] "
            f"({rim['difference']:+.3f}, {rim['sigmas']:.1f} sigma)"
        )
    elif rim and rim.get("k_upper_um") is not None:
        lines.append(f"check: contact lines sharp (rounding < {rim['k_upper_um']:.3f} um)")
    significance = r.get("checks", {}).get("facet_median_significance")
    if significance is not None:
        lines.append(f"check: median facet significance A_mea / sigma = {significance:.1f}")
    rd = r.get("checks", {}).get("radius_definition")
    if rd:
        lines.append(
            f"check: with the {rd['other']} radius instead of the {rd['definition']} radius b "
            f"would be {rd['b_other']:.3f} [{rd['ci_b_other'][0]:.3f}, {rd['ci_b_other'][1]:.3f}]"
            f" ({rd['difference']:+.3f}), a {rd['a_other']:.3f}"
        )
    ci_sys = r.get("checks", {}).get("ci_area_exponent_with_systematic")
    if ci_sys:
        names = " and ".join(
            n.replace("_", " ") for n in r["checks"].get("systematic_from", ["orientation_split"])
        )
        lines.append(f"b with the systematic of the {names}: [{ci_sys[0]:.3f}, {ci_sys[1]:.3f}]")
    stages = ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in r.get("wall_time_s", {}).items())
    lines.append(f"time: {stages}")
    for w in r.get("warnings", []):
        lines.append(f"WARNING [{w['code']}]: {w['message']}")
    return "\n".join(lines)


def _calibration_lines(cal):
    if not cal:
        return []
    psf = cal.get("psf_fit")
    if cal.get("psf_source") == "estimated" and psf:
        se = psf["psf_sigma_se_um"]
        line = (
            f"PSF estimated from {psf['n_droplets']} droplet edges: sigma_z "
            f"{psf['psf_sigma_um'][0]:.3f} +- {se[0]:.3f}, sigma_xy {psf['psf_sigma_um'][1]:.3f} "
            f"+- {se[1]:.3f} um (reduced chi^2 {psf['reduced_chi2']:.2f}"
            f"; {psf.get('n_droplets_held', 0)} droplets held at their detection)"
        )
    else:
        line = f"PSF {cal.get('psf_source')}: {cal.get('psf_sigma_um')} um"
        if psf:
            line += (
                f" (estimate from the droplet edges {np.round(psf['psf_sigma_um'], 3).tolist()} "
                f"um, reduced chi^2 {psf['reduced_chi2']:.2f})"
            )
    if cal.get("psf_stated_source") not in (None, "default"):
        line += f"; the file states {cal['psf_stated_um']} um"
    out = [line]
    nm = cal.get("noise_model")
    if nm:
        out.append(
            f"noise: var = {nm['gain']:.3f} I + {nm['offset_grey2']:.2f} (grey^2); levels "
            f"background {cal['grey_levels'][0]:.1f}, droplets {cal['grey_levels'][1]:.1f}"
        )
    f = cal.get("facet")
    sheet = (cal["facet_grey"] - cal["grey_levels"][1]) * cal["facet_thickness_um"]
    if isinstance(f, dict):
        out.append(
            f"facets ({cal['facet_source']}): sheet brightness {f['sheet_grey_um']:.1f} +- "
            f"{f['sheet_se_grey_um']:.1f} grey um from {f['n_facets']} resolved facets "
            f"(spread {f['log_ratio_spread']:.2f}); used {sheet:.1f} grey um"
        )
    else:
        out.append(f"facets ({cal.get('facet_source')}): {f}; used {sheet:.1f} grey um")
    rim, film = cal.get("rim", {}), cal.get("film", {})
    if rim.get("mode") == "auto":
        if rim.get("applied"):
            out.append(
                f"contact lines rounded over {rim['k_um']:.3f} +- {rim['se_um']:.3f} um "
                "(estimated; modelled)"
            )
        elif "k_upper_um" in rim:
            out.append(f"contact lines sharp (estimated; rounding < {rim['k_upper_um']:.3f} um)")
    if film.get("mode") == "auto" and "thickness_um" in film:
        out.append(
            f"film of continuous phase {film['thickness_um']:.3f} um (estimated; "
            + (
                "modelled"
                if film.get("applied")
                else "not modelled: it does not lower the residual"
                if film["thickness_um"] > 0
                else "none seen"
            )
            + (
                f"; droplets polished again with {film['polished_with_um']:.3f} um)"
                if "polished_with_um" in film
                else ")"
            )
        )
    return out


def cmd_fit(args):
    from .lawfile import write_law
    from .pipeline import fit_stack, law_dict, write_results
    from .stack_io import file_sha256, read_stack

    stack = read_stack(args.stack, voxel_size_um=args.voxel_size)
    result = fit_stack(stack, progress=not args.no_progress, **_fit_options(args))
    law = law_dict(result, os.path.abspath(args.stack), file_sha256(args.stack))
    results = args.results or _results_path(args.output)
    law["provenance"]["results_file"] = os.path.abspath(results)
    law["provenance"]["command"] = " ".join(sys.argv)
    write_results(results, result, law["provenance"])
    write_law(args.output, law)
    print(format_report(law))
    print(f"wrote {args.output} and {results}")


def cmd_score(args):
    from .lawfile import read_law
    from .pipeline import read_results
    from .score import score
    from .stack_io import read_stack, read_truth

    law = read_law(args.law)
    stack = read_stack(args.stack, voxel_size_um=args.voxel_size)
    res = read_results(
        args.results or law["provenance"].get("results_file") or _results_path(args.law)
    )
    s = score(res, read_truth(args.stack), stack.extent_um)
    s["law"] = dict(
        a=law["area_prefactor"],
        b=law["area_exponent"],
        a_ci=law["confidence_intervals"]["area_prefactor"],
        b_ci=law["confidence_intervals"]["area_exponent"],
        b_error=law["area_exponent"] - s["plant"]["b"],
        a_relative_error=law["area_prefactor"] / s["plant"]["a"] - 1,
    )
    fb = law.get("fit_report", {}).get("before_annealing")
    if fb:
        s["law_before_annealing"] = dict(
            a=fb["area_prefactor"],
            b=fb["area_exponent"],
            b_error=fb["area_exponent"] - s["plant"]["b"],
            a_relative_error=fb["area_prefactor"] / s["plant"]["a"] - 1,
        )
    if args.json:
        print(json.dumps(s, indent=2))
        return
    for stage in ("initial", "annealed"):
        d = s[stage]
        print(
            f"droplets {stage:9s}: recall {d['recall']:.3f} precision {d['precision']:.3f} | all "
            f"matched: centre rms {d['centre_rms_um']:.3f} um, "
            f"radius bias {d['radius_bias_um']:+.3f} "
            f"rms {d['radius_rms_um']:.3f} um | {d['whole_droplets']} whole: centre rms "
            f"{d['whole_centre_rms_um']:.3f} um, radius rms {d['whole_radius_rms_um']:.3f} um"
        )
    for tag in ("before", "after"):
        d = s[f"contacts_{tag}"]
        line = (
            f"contacts {tag:6s}: {d['selected']} used ({d['selected_false_contacts']} not true "
            f"contacts)"
        )
        if "area_mea_log_rms" in d:
            line += (
                f" | A_mea - A_true bias {d['area_mea_bias_um2']:+.3f} rms "
                f"{d['area_mea_rms_um2']:.3f} um^2, "
                f"ln(A_mea/A_true) bias {d['area_mea_log_bias']:+.3f} rms "
                f"{d['area_mea_log_rms']:.3f} | ln(A_cal/A_cal_true) bias "
                f"{d['area_cal_log_bias']:+.3f} rms {d['area_cal_log_rms']:.3f} | xi bias "
                f"{d['xi_bias_um']:+.4f} rms {d['xi_rms_um']:.4f} um"
            )
        print(line)
    L = s["law"]
    print(
        f"law after annealing : b = {L['b']:.3f} "
        f"(plant {s['plant']['b']}, error {L['b_error']:+.3f}), "
        f"a = {L['a']:.3f} (plant {s['plant']['a']}, error {100 * L['a_relative_error']:+.1f} %)"
    )
    if "law_before_annealing" in s:
        B = s["law_before_annealing"]
        print(
            f"law before annealing: b = {B['b']:.3f} (error {B['b_error']:+.3f}), a = {B['a']:.3f} "
            f"(error {100 * B['a_relative_error']:+.1f} %)"
        )


def cmd_plot(args):
    from .plot import plot_figures

    paths = plot_figures(
        args.stack,
        args.law,
        args.output,
        results_path=args.results,
        voxel_size_um=args.voxel_size,
        slice_index=args.slice,
    )
    print("wrote " + ", ".join(paths))


def cmd_bench(args):
    from .bench import run_bench

    if args.trade:
        from .bench import run_trade

        if args.robustness:
            raise StackError("bench: --trade and --robustness are two tables; give one")
        _rows, summary = run_trade(
            args.output, box_length_um=args.box_length_um or 20.0, seeds=tuple(args.seeds)
        )
        print(json.dumps(summary, indent=1))
        return
    args.box_length_um = args.box_length_um or 32.0
    if args.robustness:
        from .bench import run_robustness

        _rows, summary = run_robustness(
            args.output,
            n_per_generator=args.stacks_per_generator,
            box_length_um=args.box_length_um,
            seed=args.seed,
            quick=args.quick,
            fit_options=dict(n_sweeps=args.sweeps) if args.sweeps is not None else None,
        )
        print(json.dumps(summary, indent=1))
        return
    run_bench(args.output, quick=args.quick, box_length_um=args.box_length_um, seed=args.seed)


def build_parser():
    p = _Parser(
        prog="emulsion-fit",
        description="Confocal stacks of compressed emulsions to a "
        "force-law file (Zhang & Makse 2005, Sec. II B).",
    )
    p.add_argument("--version", action="version", version=__version__)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("synth", help="make a synthetic stack with a planted area law")
    s.add_argument("output", help="HDF5 file to write (.h5)")
    s.add_argument("--box-length-um", type=_positive("box-length-um"), default=20.0)
    s.add_argument("--volume-fraction", type=_positive("volume-fraction"), default=0.80)
    s.add_argument("--mean-radius-um", type=_positive("mean-radius-um"), default=3.4)
    s.add_argument("--polydispersity", type=float, default=0.10)
    s.add_argument("--area-prefactor", type=_positive("area-prefactor"), default=2.67)
    s.add_argument("--area-exponent", type=_positive("area-exponent"), default=0.78)
    s.add_argument(
        "--area-scatter",
        type=float,
        default=0.10,
        help="standard deviation of ln(eps) in A_cal = a A_true^b eps",
    )
    s.add_argument(
        "--voxel-size", type=_positive("voxel-size"), nargs=3, metavar=("DZ", "DY", "DX")
    )
    s.add_argument("--psf-sigma", type=_positive("psf-sigma"), nargs=3, metavar=("SZ", "SY", "SX"))
    s.add_argument("--photons-per-grey", type=float, default=4.0)
    s.add_argument("--read-noise-grey", type=float, default=2.0)
    s.add_argument("--facet-grey", type=_positive("facet-grey"), default=210.0)
    s.add_argument("--facet-thickness-um", type=_positive("facet-thickness-um"), default=0.4)
    s.add_argument(
        "--droplet-volume",
        choices=["conserved", "truncated"],
        default="conserved",
        help="conserved: each droplet keeps its undeformed ball's volume, its free surface "
        "bulging (default); truncated: the undeformed sphere cut at its contacts",
    )
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_synth)

    f = sub.add_parser("fit", help="fit the area law of a stack and write the law file")
    f.add_argument("stack", help="HDF5 (image, voxel_size_um) or multipage TIFF")
    f.add_argument("-o", "--output", required=True, help="law file to write (.json)")
    f.add_argument("--results", help="per-contact results (default: LAW.fit.h5)")
    f.add_argument(
        "--voxel-size",
        type=_positive("voxel-size"),
        nargs=3,
        metavar=("DZ", "DY", "DX"),
        help="micrometres; required for TIFF, overrides the HDF5 attribute",
    )
    f.add_argument(
        "--psf-sigma",
        type=_positive("psf-sigma"),
        nargs=3,
        metavar=("SZ", "SY", "SX"),
        help="Gaussian PSF sigmas in um; default: the file's psf_sigma_um if it states one, "
        "else estimated from the droplets' free surfaces (a given PSF is compared with the "
        "estimate)",
    )
    f.add_argument(
        "--sweeps",
        type=int,
        default=40,
        help="annealing sweeps (default 40; on the 32 um stack 25 left b seed-dependent, "
        "0.77-0.81, docs/emulsion_fit.md)",
    )
    f.add_argument(
        "--change-tolerance",
        type=_positive("change-tolerance"),
        default=0.05,
        help="keep contacts whose droplets' R and x changed by less than this fraction of R",
    )
    f.add_argument(
        "--min-significance",
        type=float,
        default=5.0,
        help="log-log methods only: keep facets with A_mea >= this many noise sigmas",
    )
    f.add_argument(
        "--facet-grey",
        type=_positive("facet-grey"),
        help="facet grey level (8-bit); default: the facets' sheet brightness is estimated "
        "from the laterally resolved facets",
    )
    f.add_argument(
        "--facet-thickness-um",
        type=_positive("facet-thickness-um"),
        help="facet thickness of the template (um, default 0.4)",
    )
    f.add_argument(
        "--radius",
        choices=["sphere", "volume"],
        default="volume",
        help="undeformed radius R in xi = (R1 + R2 - d) / 2: volume: the ball with the "
        "reconstructed droplet's volume (liquid droplets keep theirs; default); sphere: the "
        "fitted sphere's (the paper's reconstruction). fit reports b under the other too",
    )
    f.add_argument(
        "--film",
        choices=["auto", "off"],
        default="auto",
        help="a dark film of continuous phase on the faces around the facets: auto (default) "
        "estimates its thickness from the image and models it if it is there",
    )
    f.add_argument(
        "--rim",
        choices=["auto", "off"],
        default="off",
        help="contact lines rounded where the film meets the free surface (a darker band "
        "about each face): auto estimates the rounding width from the image and models it "
        "if it is there; off (default): sharp creases, as the sphere union has. auto "
        "mends b on faint facets but reads a film as a rim (docs/emulsion_fit.md)",
    )
    f.add_argument(
        "--area-estimator",
        choices=["matched", "integral"],
        default="matched",
        help="matched: integral then matched filter (default); integral: the excess "
        "brightness integral alone (no facet shape assumed)",
    )
    f.add_argument(
        "--matched-rounds",
        type=int,
        help="rounds of the matched filter's area update (default 2); under strong axial "
        "blur (sigma_z >~ 0.6 um) 2 are not converged, each round costs one facet render "
        "per area measurement (docs/emulsion_fit.md)",
    )
    f.add_argument(
        "--method",
        choices=["effective_variance", "moment", "deming", "ols"],
        default="effective_variance",
    )
    f.add_argument(
        "--min-xi-um",
        type=float,
        default=0.05,
        help="keep contacts with half overlap xi >= this (effective_variance)",
    )
    f.add_argument("--deming-ratio", type=_positive("deming-ratio"), default=1.0)
    f.add_argument("--bootstrap", type=int, default=1000)
    f.add_argument("--min-contacts", type=int, default=10)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--no-progress", action="store_true")
    f.set_defaults(func=cmd_fit)

    c = sub.add_parser("score", help="compare a fit with the ground truth of a synthetic stack")
    c.add_argument("stack")
    c.add_argument("law")
    c.add_argument("--results")
    c.add_argument("--voxel-size", type=_positive("voxel-size"), nargs=3)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_score)

    g = sub.add_parser("plot", help="draw the paper's Fig. 1 and Fig. 2")
    g.add_argument("stack")
    g.add_argument("law")
    g.add_argument("-o", "--output", default="emulsion_fit", help="prefix of the PNG files")
    g.add_argument("--results")
    g.add_argument("--voxel-size", type=_positive("voxel-size"), nargs=3)
    g.add_argument("--slice", type=int, help="z index of the slice (default: middle)")
    g.set_defaults(func=cmd_plot)

    b = sub.add_parser("bench", help="speed-accuracy table (voxel size, noise, sweeps)")
    b.add_argument("output", help="Markdown table to write (.md); a .csv is written beside it")
    b.add_argument("--quick", action="store_true", help="small stacks, a few rows")
    b.add_argument(
        "--box-length-um",
        type=_positive("box-length-um"),
        help="side of the synthetic stacks (default 32; 20 with --trade)",
    )
    b.add_argument("--seed", type=int, default=1)
    b.add_argument(
        "--trade",
        action="store_true",
        help="speed-accuracy trade: voxel size, noise, sweeps, polish, area estimator, one at "
        "a time from the default, on the stacks of --seeds; CSV, summary and Pareto plot",
    )
    b.add_argument(
        "--seeds", type=int, nargs="+", default=[1, 2], help="stacks of the --trade table"
    )
    b.add_argument(
        "--robustness",
        action="store_true",
        help="robustness table over imaging conditions and both generators (synth, phantom)",
    )
    b.add_argument("--stacks-per-generator", type=int, default=8)
    b.add_argument("--sweeps", type=int, help="annealing sweeps of the robustness fits")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except StackError as exc:
        sys.stderr.write(f"emulsion-fit: error: {exc}\n")
        return 2
    except (OSError, KeyError) as exc:
        sys.stderr.write(f"emulsion-fit: error: {exc}\n")
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
