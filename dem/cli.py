"""Command line: ``dem run``, ``dem study``, ``dem analyze``, ``dem measure``, ``dem export``,
``dem export-lammps``, ``dem plot``, ``dem bench``, ``dem plan``, ``dem trade``, ``dem demo``.

Errors in inputs print one line naming the file, the field and the allowed range, and
exit with status 2; a blow-up exits with status 3 after saving the last good state.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
from pathlib import Path

from . import __version__

DATA = Path(__file__).parent / "data"
PRESETS = DATA / "studies"
TRADES = DATA / "trades"


class UsageError(ValueError):
    """A command line that cannot be carried out as given."""


def _json_default(x):
    return float(x) if hasattr(x, "__float__") else str(x)


def _dumps(obj):
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(w) for k, w in v.items()}
        if isinstance(v, list):
            return [clean(w) for w in v]
        return v

    return json.dumps(clean(obj), default=_json_default)


def cmd_run(args):
    from . import io
    from .protocol import BlowUp, Run
    from .scene import load_scene

    if args.engine == "lammps":
        return _run_on_lammps(args)
    if args.ranks != 1:
        raise UsageError(f"dem run --ranks {args.ranks}: MPI ranks are for --engine lammps")
    if args.resume:
        run = io.resume(args.resume, threads=args.threads)
        out = Path(args.resume)
        if run.status not in ("running", "blow-up"):
            print(f"{out}: run already finished ({run.status}); nothing to do")
            return 0
    else:
        if not args.scene or not args.output:
            raise UsageError("give SCENE.toml -o OUT.h5, or --resume OUT.h5")
        run = Run.start(load_scene(args.scene), threads=args.threads)
        out = Path(args.output)
    t = run.timing
    print(
        f"dem {__version__}: {run.scene.particles.count} particles, law {run.law.name}, "
        f"dt = {t.time_step_s:.3g} s ({run.scene.integrator.time_step_fraction:g} of the "
        f"contact time {t.contact_time_s:.3g} s), {run.n_compress} compression steps, "
        f"{run.threads} threads",
        file=sys.stderr,
    )
    try:
        status = run.execute(writer=lambda r: io.write_run(out, r), progress=not args.quiet)
    except BlowUp as err:
        print(f"dem run: blow-up: {err.diagnosis}; last good state saved in {out}", file=sys.stderr)
        return 3
    summary = run.summary()
    summary.update(status=status, relaxation_drift=run.drift, output=str(out))
    print(_format_summary(summary) if not args.json else _dumps(summary))
    return 0


def _run_on_lammps(args):
    """``dem run SCENE -o OUT.h5 --engine lammps``: the deck of ``dem export-lammps``, run
    by LAMMPS, read back into our run file (dem/peers/lammps_engine.py, docs/lammps.md)."""
    from .peers.lammps_engine import LammpsRunError, run_scene
    from .scene import load_scene

    if args.resume or not args.scene or not args.output:
        raise UsageError(
            "dem run --engine lammps takes SCENE.toml -o OUT.h5 (run it again to resume "
            "from the deck's last checkpoint in OUT.h5.lammps/)"
        )
    scene = load_scene(args.scene)

    def say(line):
        if not args.quiet:
            print(f"dem run: {line}", file=sys.stderr)

    try:
        run = run_scene(scene, args.output, ranks=args.ranks, progress=say)
    except LammpsRunError as err:
        raise UsageError(str(err)) from None
    summary = run.summary()
    summary.update(
        status=run.status,
        relaxation_drift=run.drift,
        output=str(args.output),
        engine=f"LAMMPS {run.annotations['lammps_version']}",
        wall_s=float(run.annotations["lammps_wall_s"]),
    )
    print(_format_summary(summary) if not args.json else _dumps(summary))
    return 0


def cmd_export_lammps(args):
    from .peers.lammps_engine import export_deck
    from .scene import load_scene

    deck = export_deck(load_scene(args.scene), args.output)
    for name in sorted(p.name for p in deck.directory.iterdir()):
        print(deck.directory / name)
    for note in deck.notes:
        print(f"note: {note}")
    return 0


def _format_summary(s):
    drift = s["relaxation_drift"]
    drift = (
        f"pressure drift over the last window {drift:.2e}"
        if math.isfinite(drift)
        else "the relaxation did not span one window"
    )
    lines = [
        f"  status               {s['status']} ({drift})",
        f"  phi                  {s['phi']:.4f}",
        f"  pressure             {s['pressure_Pa']:.4g} Pa",
        f"  coordination number  {s['coordination_number']:.3f} ({s['n_floaters']} floaters "
        f"excluded; {s['coordination_number_rattlers_removed']:.3f} with {s['n_rattlers']} "
        "rattlers removed)",
        f"  contacts             {s['n_contacts']}",
        f"  participation number {s['participation_number']:.3f}",
    ]
    if "fraction_plastic_contacts" in s:
        lines.append(
            f"  plastic contacts     {100 * s['fraction_plastic_contacts']:.1f} % (Sigma = 1)"
        )
    if "engine" in s:
        lines.append(f"  engine               {s['engine']}, {s['wall_s']:.1f} s")
    lines.append(f"  output               {s['output']}")
    return "\n".join(lines)


def cmd_measure(args):
    from . import io
    from .protocol import summarize

    position, radius, box, extras = io.read_packing(args.packing)
    scene = io.packing_scene(args.packing, extras, args.scene)
    if scene is None:
        raise UsageError(
            f"{args.packing} has no stored scene: give --scene SCENE.toml for the "
            "material and contact law"
        )
    summary = summarize(
        position, radius, box, scene.contact_law(), extras.get("spring_pairs"), extras.get("spring")
    )
    if args.json:
        print(_dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k:40s} {v}")
    return 0


def cmd_export(args):
    from .io_formats import export

    for path in export(args.inputs, args.output, args.format, args.scene):
        print(path)
    return 0


def cmd_bench(args):
    from .bench import BENCH_LAWS, run_bench
    from .host import cpu_model

    if args.sweep:
        return _sweep(args)
    if args.scene:
        return _scene_bench(args)
    if args.repeat < 1:
        raise UsageError(f"dem bench --repeat {args.repeat}: must be at least 1")
    names = BENCH_LAWS if args.law == "all" else (args.law,)
    threads = tuple(int(t) for t in args.threads.split(","))
    try:
        sizes = [int(float(n)) for n in args.n.split(",")]
    except ValueError:
        raise UsageError(
            f"dem bench --n {args.n}: give particle counts, e.g. 2000,128000,1e6"
        ) from None
    runs = []
    for n in sizes:
        try:
            res = run_bench(
                n, names, args.steps, threads, args.lammps, skin=args.skin, repeat=args.repeat
            )
        except ValueError as err:
            raise UsageError(f"dem bench {err}") from err
        # the process's peak so far: with N increasing, that of the largest run
        res["peak_resident_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        runs.append(res)
        if not args.json:
            _print_bench(res, args.repeat)
    if args.json:
        print(_dumps(runs[0] if len(runs) == 1 else {"cpu_model": cpu_model(), "runs": runs}))
    elif len(runs) > 1:
        _print_scaling(runs)
    return 0


def _print_bench(res, repeat):
    first = res["results"][0]
    tiles = first["tiles_per_side"]
    made = f" ({tiles}^3 copies of a settled N = {first['n_particles'] // tiles**3})"
    print(
        f"dem bench: N = {res['n_particles']}{made if tiles > 1 else ''}, "
        f"phi = {first['phi']:.3f}, {first['steps']} steps, best of {repeat} runs on each "
        f"side; peak memory {res['peak_resident_bytes'] / 2**30:.2f} GiB; CPU {res['cpu_model']}"
    )
    print(
        f"  {'law':20s} {'threads':>7s} {'particle-steps/s':>17s} {'vs HM':>6s} {'Z':>5s} "
        f"{'B/particle':>10s} {'LAMMPS p-steps/s':>17s} {'dem/LAMMPS':>10s}"
    )
    for e in res["results"]:
        peer = e.get("lammps", {})
        nbytes = e["particle_state_bytes_per_particle"] + e["neighbour_list_bytes_per_particle"]
        nan = float("nan")
        print(
            f"  {e['law']:20s} {e['threads']:7d} {e['particle_steps_per_s']:17.3e} "
            f"{e.get('over_hertz_mindlin', 1.0):6.2f} {e['contacts_per_particle']:5.2f} "
            f"{nbytes:10.0f} {peer.get('particle_steps_per_s', nan):17.3e} "
            f"{peer.get('dem_over_lammps', nan):10.2f}"
        )


def _print_scaling(runs):
    """Particle-steps/s of each law and thread count against N, relative to the first N."""
    sizes = [r["n_particles"] for r in runs]
    print(f"scaling: particle-steps/s relative to N = {sizes[0]}")
    print(f"  {'law':20s} {'threads':>7s} " + " ".join(f"{n:>10d}" for n in sizes))
    for k, e in enumerate(runs[0]["results"]):
        rates = [r["results"][k]["particle_steps_per_s"] for r in runs]
        print(
            f"  {e['law']:20s} {e['threads']:7d} "
            + " ".join(f"{rate / rates[0]:10.3f}" for rate in rates)
        )


def _scene_bench(args):
    from .bench import scene_bench

    counts = tuple(int(t) for t in args.threads.split(",")) if args.threads != "0" else (1, 2)
    res = scene_bench(args.scene, counts, lammps=args.lammps)
    if args.json:
        print(_dumps(res))
        return 0
    print(f"dem bench --scene {res['scene']}: N = {res['n_particles']}; CPU {res['cpu_model']}")
    print(
        f"  {'engine':30s} {'threads/ranks':>13s} {'steps':>8s} {'wall s':>8s} "
        f"{'particle-steps/s':>17s} {'(in run loops)':>15s}  status"
    )
    for r in res["rows"]:
        loop = r.get("particle_steps_per_s_in_loop")
        print(
            f"  {r['engine']:30s} {r['count']:13d} {r['steps']:8d} {r['wall_s']:8.2f} "
            f"{r['particle_steps_per_s']:17.3e} {'' if loop is None else f'{loop:.3e}':>15s}  "
            f"{r['status']}"
        )
    for count, ratio in res["dem_over_lammps_in_loop"].items():
        print(f"  dem / LAMMPS (in its run loops), {count} threads / ranks: {ratio:.2f}")
    if res["note"]:
        print(f"  note: {res['note']}")
    return 0


def _sweep(args):
    from .tradeoff import skin_sweep, time_step_sweep

    law = "frictionless_hertz" if args.law == "all" else args.law
    n = 4000 if args.n == "10000" else int(float(args.n))
    res = time_step_sweep(law, n) if args.sweep == "time_step" else skin_sweep(law, n)
    if args.json:
        print(_dumps(res))
        return 0
    rows = res["rows"]
    print(f"dem bench --sweep {args.sweep}: law {law}, N = {n}")
    keys = list(rows[0])
    print("  " + "  ".join(f"{k:>26s}" for k in keys))
    for row in rows:
        print(
            "  "
            + "  ".join(f"{v:26.4g}" if isinstance(v, float) else f"{v:26d}" for v in row.values())
        )
    return 0


def cmd_demo(args):
    """The README's main job: the quick preset (law fitted from the bundled stack, emulsion
    and granular series), then its analysis and report."""
    import pandas as pd

    from .analysis.report import analyze
    from .study.runner import run_study
    from .study.studyfile import load_study

    out = Path(args.output_dir)
    study = load_study(PRESETS / "quick.toml")
    print(
        f"[demo] dem {__version__}: preset quick ({len(study.series)} series; law fitted from "
        f"{Path(study.stack).name}) -> {out}/",
        file=sys.stderr,
    )
    result = run_study(study, out, progress=not args.quiet)
    report = analyze(out)
    table = pd.read_csv(report.parent / "table1.csv")
    print(f"{'series':40s} {'phi_c bracket':>22s} {'phi_c fit':>9s} {'alpha':>6s} {'Z_c':>6s}")
    for _, t in table.iterrows():
        bracket = f"[{t.phi_c_bracket_low:.4f}, {t.phi_c_bracket_high:.4f}]"
        print(
            f"{t.ours:40s} {bracket:>22s} {t.phi_c_fit:9.4f} {t.alpha:6.2f} "
            f"{t.Z_c_rattlers_removed:6.2f}"
        )
    print(f"{len(result['index'])} packings in {result['wall_s']:.0f} s; report: {report}")
    return 0


def cmd_study(args):
    from .study.executors import ClusterError, require_distributed
    from .study.runner import StudyLocked, StudyMismatch, run_study
    from .study.studyfile import load_study

    if bool(args.study) == bool(args.preset):
        raise UsageError("give STUDY.toml or --preset quick|standard|paper, not both")
    study = load_study(args.study or PRESETS / f"{args.preset}.toml")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"dem study --workers {args.workers}: must be at least 1")
    if args.scheduler is not None:
        if args.workers is not None:
            raise UsageError(
                "dem study --workers sizes the local process pool; with --scheduler the "
                "cluster's workers run the jobs (dask worker --nworkers N)"
            )
        try:
            require_distributed()
        except ClusterError as err:
            raise UsageError(str(err)) from None
    where = f"Dask cluster at {args.scheduler}" if args.scheduler else "local worker processes"
    print(
        f"dem {__version__}: study {study.name}, {len(study.series)} series -> {args.output} "
        f"({where})",
        file=sys.stderr,
    )
    try:
        result = run_study(
            study,
            args.output,
            workers=args.workers or 0,
            progress=not args.quiet,
            scheduler=args.scheduler,
        )
    except (StudyLocked, StudyMismatch, ClusterError) as err:
        raise UsageError(str(err)) from None
    series = result["series"]
    for _, s in series.iterrows():
        print(
            f"  {s['series']:40s} phi_c in [{s['phi_c_bracket_low']:.5f}, "
            f"{s['phi_c_bracket_high']:.5f}]  jammed {s['n_jammed']}, unjammed "
            f"{s['n_unjammed']}, undecided {s['n_undecided']}"
            + (f"  ({s['note']})" if isinstance(s["note"], str) and s["note"] else "")
        )
    print(
        f"  {len(result['index'])} packings in {result['wall_s']:.0f} s; "
        f"index {args.output}/index.csv"
    )
    return 0


def cmd_trade(args):
    """``dem trade GRID.toml -o DIR``: every point of a trade grid run as a one-series study
    per seed, then the table, the Pareto plots and the presets beside them."""
    from .analysis.trade import write_trade_table
    from .study.runner import StudyLocked, StudyMismatch
    from .study.trade import load_trade, run_trade

    grid = load_trade(args.grid or TRADES / "default.toml")
    unknown_points = set(args.point or ()) - {p.name for p in grid.points}
    if unknown_points:
        raise UsageError(
            f"dem trade --point {' '.join(sorted(unknown_points))}: not in {grid.source} "
            "(points: " + ", ".join(p.name for p in grid.points) + ")"
        )
    unknown = set(args.system or ()) - {s.name for s in grid.systems}
    if unknown:
        raise UsageError(
            f"dem trade --system {' '.join(sorted(unknown))}: not in {grid.source} (systems: "
            + ", ".join(s.name for s in grid.systems)
            + ")"
        )
    print(
        f"dem {__version__}: trade grid {grid.name}, {len(grid.systems)} systems x "
        f"{len(grid.points)} points, seeds {list(grid.seeds)} -> {args.output}",
        file=sys.stderr,
    )
    try:
        if not args.table_only:
            run_trade(
                grid, args.output, args.system, progress=not args.quiet, only_points=args.point
            )
    except (StudyLocked, StudyMismatch) as err:
        raise UsageError(str(err)) from None
    # the table needs every system's reference: it is made of every finished run
    records = run_trade(grid, args.output, None, progress=False, run=False)
    if not records:
        raise UsageError(f"dem trade: {args.output} holds no finished run of {grid.source}")
    table = write_trade_table(grid, records, args.output)
    for path in table["files"].values():
        print(path)
    return 0


def cmd_plan(args):
    """The forecast of a run or a study before it runs (dem.plan)."""
    from .plan import format_plan, load_plan_input, plan_scene, plan_study
    from .scene import Scene

    if args.threads is not None and args.threads < 0:
        raise UsageError(f"dem plan --threads {args.threads}: must be 0 (all cores) or more")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"dem plan --workers {args.workers}: must be at least 1")
    what = load_plan_input(args.file)
    if isinstance(what, Scene):
        if args.workers is not None:
            raise UsageError("dem plan --workers applies to a study file, not to a scene")
        plan = plan_scene(what, threads=args.threads, recalibrate=args.recalibrate)
    else:
        if args.threads is not None:
            raise UsageError("dem plan --threads applies to a scene; a study's runs use theirs")
        plan = plan_study(what, workers=args.workers, recalibrate=args.recalibrate)
    print(_dumps(plan) if args.json else format_plan(plan))
    return 0


def cmd_analyze(args):
    from .analysis.report import analyze

    try:
        path = analyze(args.study_dir, args.output)
    except ValueError as err:
        raise UsageError(str(err)) from None
    print(path)
    return 0


def cmd_plot(args):
    from .io import PackingFileError
    from .plot import plot_run

    try:
        out = plot_run(args.run, args.output)
    except (OSError, KeyError) as err:
        raise PackingFileError(
            f"{args.run}: not a dem run file with a time series ({err})"
        ) from None
    print(out)
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(prog="dem", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"dem {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run a scene's compress-and-relax protocol")
    p.add_argument("scene", nargs="?", help="scene file (TOML)")
    p.add_argument("-o", "--output", help="output run file (HDF5)")
    p.add_argument("--resume", metavar="OUT.h5", help="continue a run from its last checkpoint")
    p.add_argument(
        "--threads", type=int, default=None, help="threads (default: the scene's [run] threads)"
    )
    p.add_argument(
        "--engine",
        choices=("dem", "lammps"),
        default="dem",
        help="dem (default) or lammps: the deck of dem export-lammps, run by lmp, read back "
        "into the run file (docs/lammps.md)",
    )
    p.add_argument("--ranks", type=int, default=1, help="MPI ranks for --engine lammps")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "export-lammps", help="write a LAMMPS deck (units si) that runs a scene's protocol"
    )
    p.add_argument("scene", help="scene file (TOML)")
    p.add_argument("-o", "--output", required=True, help="directory for in.lammps and data.lmp")
    p.set_defaults(func=cmd_export_lammps)

    p = sub.add_parser("measure", help="measure a packing file")
    p.add_argument(
        "packing",
        help="HDF5 packing (root datasets position, radius; attribute box_length, metres)",
    )
    p.add_argument("--scene", help="scene file giving material and contact law")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_measure)

    p = sub.add_parser(
        "export", help="write packing or run files as extended XYZ, LAMMPS dump or contact CSV"
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="FILE",
        help="packing or run files (HDF5), one frame each, in the order given",
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        help="output file: .xyz (extended XYZ), .dump or .lammpstrj (LAMMPS text dump), "
        ".csv (contact list); dumps and contact lists get a sidecar OUT.json",
    )
    p.add_argument(
        "--format", choices=("xyz", "lammps-dump", "contacts-csv"), help="overrides the suffix"
    )
    p.add_argument("--scene", help="scene file giving material and contact law")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("bench", help="time the force and integration loop")
    p.add_argument(
        "--n",
        default="10000",
        help="particles, or comma-separated counts for a scaling table (default 10000; "
        "above 20000 a tiled packing, N = k^3 m with m >= 2000, e.g. 1000000)",
    )
    p.add_argument(
        "--law",
        default="all",
        choices=("all", "hertz_mindlin", "hertz_mindlin_mu_inf", "emulsion", "frictionless_hertz"),
    )
    p.add_argument("--steps", type=int, default=None, help="steps timed (default 2e7 / N)")
    p.add_argument(
        "--threads",
        default="0",
        help="comma-separated thread counts, 0 = all cores (default 0; e.g. 1,2 to time both)",
    )
    p.add_argument(
        "--skin",
        type=float,
        default=0.1,
        help="neighbour skin, fraction of a diameter (LAMMPS too, with --lammps)",
    )
    p.add_argument(
        "--repeat", type=int, default=3, help="timed runs per law and side; the best is kept"
    )
    p.add_argument(
        "--sweep",
        choices=("time_step", "skin"),
        help="measure the speed-accuracy trade of a knob instead (N defaults to 4000)",
    )
    p.add_argument(
        "--lammps",
        action="store_true",
        help="time LAMMPS on the same packing, as many MPI ranks as threads",
    )
    p.add_argument(
        "--scene",
        help="time this scene's whole protocol instead, on dem at each --threads count "
        "(default 1,2) and, with --lammps, on LAMMPS with as many MPI ranks",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("study", help="run (or continue) a study: series of packings, phi_c")
    p.add_argument("study", nargs="?", help="study file (TOML, docs/study.md)")
    p.add_argument("--preset", choices=("quick", "standard", "paper"), help="a bundled study")
    p.add_argument("-o", "--output", required=True, help="study directory (resumable)")
    p.add_argument("--workers", type=int, help="worker processes (default: all cores)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="send the runs to this dask.distributed scheduler (tcp://HOST:8786) instead of "
        "local worker processes; every worker must see DIR at the same path",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "plan", help="forecast a scene's or a study's model, steps, memory and wall time"
    )
    p.add_argument("file", help="scene or study file (TOML)")
    p.add_argument("--threads", type=int, help="threads of the run (default: the scene's)")
    p.add_argument("--workers", type=int, help="a study's worker processes (default: all cores)")
    p.add_argument(
        "--recalibrate", action="store_true", help="measure this machine's rates anew (seconds)"
    )
    p.add_argument("--json", action="store_true", help="print the forecast as one JSON object")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser(
        "trade",
        help="speed against accuracy: a grid of N, rate, schedule, relaxation and time step, "
        "each point a study, errors against a reference, Pareto plots (docs/trade.md)",
    )
    p.add_argument("grid", nargs="?", help="trade grid file (TOML; default: the bundled default)")
    p.add_argument("-o", "--output", required=True, help="trade directory (resumable)")
    p.add_argument(
        "--system",
        nargs="+",
        help="run only these systems of the grid (the table is then made of every finished run)",
    )
    p.add_argument(
        "--point",
        nargs="+",
        help="run only these points (reference, baseline, N=250, ...): several processes "
        "can share a grid this way",
    )
    p.add_argument(
        "--table-only",
        action="store_true",
        help="run nothing: write the table and plots of the runs finished so far",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_trade)

    p = sub.add_parser("analyze", help="fits, Table I, micromechanics, figures and report")
    p.add_argument("study_dir", help="a study directory written by dem study")
    p.add_argument("-o", "--output", help="where the report goes (default: DIR/analysis)")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("plot", help="plot a run's time series (pressure, Z, phi, kinetic energy)")
    p.add_argument("run", help="run file (HDF5) written by dem run")
    p.add_argument("-o", "--output", help="PNG file (default: beside the run file)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("demo", help="the quick preset end to end: law, series, report")
    p.add_argument("--output-dir", default="jamming-demo", help="where the run files go")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_demo)

    args = parser.parse_args(argv)
    from .io import PackingFileError
    from .io_formats import FormatError
    from .laws import LawFileError
    from .scene import SceneError

    try:
        return args.func(args)
    except (SceneError, LawFileError, PackingFileError, FormatError, UsageError) as err:
        print(f"dem {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
