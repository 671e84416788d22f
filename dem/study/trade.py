"""Trade grids (TOML): the knobs that buy speed, each point a small study, run at the door.

A trade grid names systems (a base scene and its law or friction), a *baseline* setting of
the knobs a user chooses (number of particles, compression rate, compression schedule,
relaxation criterion and budget, relaxation method, time-step fraction), the values each
knob takes in turn while the others stay at the baseline (``[vary]``), and the
high-accuracy *reference* the errors are taken against. Every point is run for every seed
as one ``dem study`` of one series (:mod:`dem.study.runner`), in
``DIR/SYSTEM/POINT/seedK``; its wall time is that study's, on one worker process.

The grid's own fields are checked here; every point's scene and study are checked by the
scene and study parsers themselves, so an error names the grid file, the point and the
field with its allowed range in one line (``docs/trade.md`` lists the fields).
"""

from __future__ import annotations

import copy
import json
import math
import os
import resource
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tomli_w
import tomllib

from .. import __version__
from ..protocol import initial_state
from ..scene import SceneError, _Table, parse_scene, read_input
from .studyfile import load_study

#: the knobs of a point, in the order a table lists them
KNOBS = (
    "particles",
    "compression_rate_diameter_per_step",
    "schedule",
    "relaxation",
    "relaxation_method",
    "time_step_fraction",
)
#: the fields of a [relaxations.NAME] and a [schedules.NAME] table
RELAXATION_FIELDS = (
    "max_steps",
    "window_steps",
    "pressure_tolerance",
    "unbalanced_force_tolerance",
)
SCHEDULE_FIELDS = ("gas_compression_rate_diameter_per_step", "gas_phi")
#: how a point that changes a knob is named (folders, plots)
SHORT_NAMES = {
    "particles": "N",
    "compression_rate_diameter_per_step": "rate",
    "schedule": "schedule",
    "relaxation": "relaxation",
    "relaxation_method": "method",
    "time_step_fraction": "dt",
}
REFERENCE = "reference"
BASELINE = "baseline"


@dataclass(frozen=True)
class System:
    """A base scene and the law (droplets) or friction (grains) it is run with."""

    name: str
    scene_path: str
    law: str | None
    friction: float | None
    phi_max: float


@dataclass(frozen=True)
class Point:
    """One setting of the knobs (:data:`KNOBS`), named after the knob it changes."""

    name: str
    knob: str
    knobs: dict


@dataclass(frozen=True)
class TradeGrid:
    name: str
    source: str
    text: str
    seeds: tuple[int, ...]
    reference_seeds: tuple[int, ...]
    phi_above_phi_c: float
    study: dict
    systems: tuple[System, ...]
    points: tuple[Point, ...]  # the reference first, then the baseline, then the variations
    relaxations: dict
    schedules: dict
    presets: dict


def load_trade(path) -> TradeGrid:
    """Read and validate a trade grid file."""
    path = Path(path)
    return parse_trade(read_input(path, "trade grid"), source=str(path), base_dir=path.parent)


def _seeds(table, key, default):
    seeds = table.get(key, default)
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
    ):
        table.fail(key, seeds, "must be a non-empty list of integers >= 0")
    if len(set(seeds)) != len(seeds):
        table.fail(key, seeds, "lists a seed twice")
    return tuple(seeds)


def _named_tables(data, name, fields, source):
    """[NAME.X] tables whose keys are among ``fields`` (values checked by the scene parser)."""
    raw = data.get(name, {})
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise SceneError(f"{source}: [{name}]: must hold tables [{name}.NAME]")
    for label, table in raw.items():
        for key in table:
            if key not in fields:
                raise SceneError(
                    f"{source}: [{name}.{label}] {key}: unknown field; the fields are "
                    + ", ".join(fields)
                )
    return {label: dict(table) for label, table in raw.items()}


def parse_trade(text, source="<trade>", base_dir=".") -> TradeGrid:
    """Validate trade grid TOML ``text``; scene and preset paths are relative to ``base_dir``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{source}: not valid TOML ({err})") from None
    tables = (
        "trade",
        "system",
        "baseline",
        "vary",
        "reference",
        "relaxations",
        "schedules",
        "presets",
    )
    for key in data:
        if key not in tables:
            raise SceneError(
                f"{source}: [{key}]: unknown table; the tables are "
                + ", ".join(f"[{t}]" for t in tables)
            )
    base_dir = Path(base_dir)
    tr = _Table(data, "trade", source)
    name = tr.get("name", Path(source).stem)
    if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
        tr.fail("name", name, "letters, digits, '-' and '_' only (it names folders)")
    seeds = _seeds(tr, "seeds", [1, 2])
    reference_seeds = _seeds(tr, "reference_seeds", list(seeds))
    delta = tr.number("phi_above_phi_c", 0.0, 0.1, 0.01)
    study = tr.get("study", {})
    if not isinstance(study, dict):
        tr.fail("study", study, "must be a table: the [study] fields of every point's study")
    tr.finish()

    relaxations = _named_tables(data, "relaxations", RELAXATION_FIELDS, source)
    schedules = _named_tables(data, "schedules", SCHEDULE_FIELDS, source)

    blocks = data.get("system")
    if not isinstance(blocks, list) or not blocks:
        raise SceneError(f"{source}: [[system]]: at least one system table is required")
    systems = []
    for k, block in enumerate(blocks):
        t = _Table({"system": block}, "system", source)
        t.name = f"system {k + 1}"
        sname = t.get("name")
        if not isinstance(sname, str) or not sname.replace("_", "").replace("-", "").isalnum():
            t.fail("name", sname, "is required: letters, digits, '-' and '_' (it names folders)")
        scene = t.get("scene")
        if not isinstance(scene, str) or not (base_dir / scene).is_file():
            t.fail("scene", scene, "is required: the path of an existing base scene (TOML)")
        scene_path = (base_dir / scene).resolve()
        base = parse_scene(scene_path.read_text(), str(scene_path), scene_path.parent)
        frictional = base.contact.law == "hertz_mindlin"
        law = friction = None
        if frictional:
            friction = t.number(
                "friction", 0.0, math.inf, base.contact.friction, lo_open=False, allow_inf=True
            )
            if t.get("law") is not None:
                t.fail("law", t.get("law"), "grain scenes take friction, not a law")
        else:
            law = t.choice("law", ("emulsion", "linear"), base.contact.law)
            if t.get("friction") is not None:
                t.fail("friction", t.get("friction"), "droplets are frictionless")
        phi_max = t.number("phi_max", base.protocol.initial_phi, 0.95, base.protocol.target_phi)
        t.finish()
        if any(s.name == sname for s in systems):
            t.fail("name", sname, "names two systems")
        systems.append(System(sname, str(scene_path), law, friction, phi_max))

    bl = _Table(data, "baseline", source)
    baseline = {knob: bl.get(knob) for knob in KNOBS}
    for knob, value in baseline.items():
        if value is None:
            bl.fail(
                knob, value, "is required: the baseline sets every knob (" + ", ".join(KNOBS) + ")"
            )
    bl.finish()
    points = []
    rf = _Table(data, "reference", source)
    reference = dict(baseline, **{knob: rf.get(knob) for knob in KNOBS if rf.get(knob) is not None})
    rf.finish()
    points.append(Point(REFERENCE, REFERENCE, reference))
    points.append(Point(BASELINE, BASELINE, baseline))
    vy = _Table(data, "vary", source)
    for knob in KNOBS:
        values = vy.get(knob, [])
        if not isinstance(values, list):
            vy.fail(knob, values, "must be a list of values, each making one point")
        for value in values:
            if value == baseline[knob]:
                vy.fail(knob, values, f"repeats the baseline's {value!r}")
            label = f"{SHORT_NAMES[knob]}={_text(value)}"
            points.append(Point(label, knob, dict(baseline, **{knob: value})))
    vy.finish()

    presets = data.get("presets", {})
    if not isinstance(presets, dict) or not all(isinstance(v, str) for v in presets.values()):
        raise SceneError(f"{source}: [presets]: must map preset names to study files")
    presets = {k: str((base_dir / v).resolve()) for k, v in presets.items()}
    for k, path in presets.items():
        if not Path(path).is_file():
            raise SceneError(f"{source}: [presets] {k} = {path!r}: study file not found")

    grid = TradeGrid(
        name,
        source,
        text,
        seeds,
        reference_seeds,
        delta,
        study,
        tuple(systems),
        tuple(points),
        relaxations,
        schedules,
        presets,
    )
    # every point of every system must make a valid scene and study: checked now, at the door
    with tempfile.TemporaryDirectory() as tmp:
        for system in grid.systems:
            for point in grid.points:
                point_study(
                    grid, system, point, grid.seeds[0], Path(tmp) / system.name / point.name
                )
    return grid


def _text(value) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _named(tables, table, name, knob, where) -> dict:
    """The [TABLE.NAME] table a knob names."""
    if name not in tables:
        raise SceneError(
            f"{where}: {knob} = {name!r}: must name a [{table}.NAME] table ("
            + ", ".join(map(repr, tables))
            + ")"
        )
    return tables[name]


def point_scene(grid: TradeGrid, system: System, point: Point) -> dict:
    """The base scene of ``system`` with the knobs of ``point`` (TOML data)."""
    where = f"{grid.source}: [[system]] {system.name}, point {point.name}"
    data = tomllib.loads(Path(system.scene_path).read_text())
    knobs = point.knobs
    data["particles"]["count"] = knobs["particles"]
    protocol = data["protocol"]
    for key in SCHEDULE_FIELDS:
        protocol.pop(key, None)
    protocol.update(_named(grid.schedules, "schedules", knobs["schedule"], "schedule", where))
    relaxation = _named(grid.relaxations, "relaxations", knobs["relaxation"], "relaxation", where)
    protocol.setdefault("relaxation", {}).update(relaxation)
    # the scene parser checks it: "fire" only for frictionless laws
    protocol["relaxation"]["method"] = knobs["relaxation_method"]
    data.setdefault("integrator", {})["time_step_fraction"] = knobs["time_step_fraction"]
    # the scene's own parser checks every value against its range, named by this point,
    # and the run's start checks the box against the neighbour reach (too few particles)
    scene = parse_scene(tomli_w.dumps(data), source=where, base_dir=Path(system.scene_path).parent)
    initial_state(scene)
    return data


def point_study(grid: TradeGrid, system: System, point: Point, seed: int, directory: Path):
    """Write the scene and the one-series study of ``point`` and ``seed`` into
    ``directory`` and return the parsed :class:`dem.study.studyfile.Study`."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    scene = point_scene(grid, system, point)
    # law files are named relative to the base scene: make them absolute for the copy
    law_file = scene.get("contact", {}).get("law_file")
    if law_file:
        scene["contact"]["law_file"] = str((Path(system.scene_path).parent / law_file).resolve())
    (directory / "scene.toml").write_text(tomli_w.dumps(scene))
    series = {
        "name": system.name,
        "scene": "scene.toml",
        "compression_rates_diameter_per_step": [
            float(point.knobs["compression_rate_diameter_per_step"])
        ],
        "seeds": [int(seed)],
        "phi_max": system.phi_max,
    }
    if system.friction is not None:
        series["friction"] = ["inf" if math.isinf(system.friction) else system.friction]
    else:
        series["laws"] = [system.law]
    study = dict(copy.deepcopy(grid.study))
    study["name"] = f"{grid.name}-{system.name}-{point.name}".replace("=", "_")
    text = tomli_w.dumps({"study": study, "series": [series]})
    path = directory / "study.toml"
    path.write_text(text)
    try:
        return load_study(path)
    except SceneError as err:
        raise SceneError(
            f"{grid.source}: [trade.study] or [[system]] {system.name}, point {point.name}: "
            f"{str(err).split(': ', 1)[-1]}"
        ) from None


def point_directory(out, system: System, point: Point, seed: int) -> Path:
    return Path(out) / system.name / point.name.replace("=", "_") / f"seed{seed}"


def runs(grid: TradeGrid, only_systems=None, forecast=None, only_points=None):
    """(system, point, seed) of every run, in the order they are run: per system the
    reference first (every error needs it), then the baseline, then the variations,
    cheapest first by ``forecast(system, point)`` (s) if given, so that a grid cut short
    has measured the most points."""
    out = []
    for system in grid.systems:
        if only_systems and system.name not in only_systems:
            continue
        first, rest = list(grid.points[:2]), list(grid.points[2:])
        if forecast is not None:
            rest.sort(key=lambda point: forecast(system, point))
        for point in first + rest:
            if only_points and point.name not in only_points:
                continue
            seeds = grid.reference_seeds if point.name == REFERENCE else grid.seeds
            out += [(system, point, seed) for seed in seeds]
    return out


def forecast_s(grid: TradeGrid, system: System, point: Point) -> float:
    """``dem plan``'s forecast of one run of ``point`` on one worker (s)."""
    from ..plan import plan_study

    with tempfile.TemporaryDirectory() as tmp:
        study = point_study(grid, system, point, grid.seeds[0], Path(tmp))
        return float(plan_study(study, workers=1)["forecast_work_s"])


RUN_RECORD = "trade_run.json"


def _cpu_s() -> float:
    """User and system CPU time (s) of this process and of its children that have ended
    (a study's worker processes end, and are waited for, when the study returns)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def run_trade(
    grid: TradeGrid, out, only_systems=None, progress=True, run=True, only_points=None
) -> list[dict]:
    """Run (or continue) every point of ``grid`` for every seed in ``out``.

    Each run is a one-series ``dem study`` on one worker process; a finished run leaves
    ``trade_run.json`` (its wall time, the host, the version) in its directory and is not
    run again. A run interrupted and continued has its wall time marked ``resumed``: it
    then counts only the last invocation.

    With ``run=False`` nothing is run: the records of the finished runs are returned.
    ``only_systems`` and ``only_points`` (names) restrict the runs, so that several
    processes can share a grid (each study directory is locked by the one running it).

    Returns
    -------
    list of dict
        One record per run: ``system``, ``point``, ``seed``, ``directory``, ``wall_s`` (s),
        ``resumed`` and the provenance.
    """
    from tqdm import tqdm

    from ..host import cpu_model
    from .runner import StudyLocked, run_study

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if run:
        (out / "trade.toml").write_text(grid.text)
    forecast = (lambda s, p: forecast_s(grid, s, p)) if run else None
    todo = runs(grid, only_systems, forecast, only_points)
    records = []
    bar = tqdm(
        todo, desc=f"dem trade {grid.name}", unit="study", disable=not progress, dynamic_ncols=True
    )
    for system, point, seed in bar:
        directory = point_directory(out, system, point, seed)
        record_file = directory / RUN_RECORD
        if record_file.exists():
            records.append(json.loads(record_file.read_text()))
            continue
        if not run:
            continue
        bar.set_postfix_str(f"{system.name} {point.name} seed {seed}")
        resumed = (directory / "index.csv").exists()
        study = point_study(grid, system, point, seed, directory)
        load = os.getloadavg()[0]
        t0, cpu0 = time.perf_counter(), _cpu_s()
        try:
            result = run_study(study, directory, workers=1, progress=False)
        except StudyLocked:
            # another process sharing the grid runs this one; its record will be there
            continue
        record = {
            "system": system.name,
            "point": point.name,
            "knob": point.knob,
            "seed": seed,
            "directory": str(directory),
            "wall_s": time.perf_counter() - t0,
            "study_wall_s": result["wall_s"],
            # the CPU time of this process and its reaped worker: other processes on the
            # host stretch the wall time, not this (the load average says how much)
            "cpu_s": _cpu_s() - cpu0,
            "load_average_1min_start": load,
            "load_average_1min_end": os.getloadavg()[0],
            "resumed": resumed,
            "workers": 1,
            "threads_per_run": study.series[0].scene_at().run.threads,
            "cpu_model": cpu_model(),
            "version": __version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        record_file.write_text(json.dumps(record, indent=1))
        records.append(record)
    return records
