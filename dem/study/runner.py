"""Run a study: one compression per series, packings branched off it, phi_c by bisection.

Layout of a study directory::

    DIR/study.toml                      the study file as given
    DIR/law_fitted.json                 the law fitted from the study's stack, if it names one
    DIR/SERIES/compress.h5              the series' compression (a run file, resumable)
    DIR/SERIES/path/step_K.h5           compression states at checkpoint steps K
    DIR/SERIES/phi_0.6412345.h5         one run file per relaxed packing
    DIR/index.csv                       one row per packing (dem.study.index.packing_row)
    DIR/series.csv                      one row per series: the phi_c bracket

**Branching.** Every compression step but the last is independent of the target
(:class:`dem.protocol.CompressionPlan`), and the protocol rebuilds its neighbour list at
every checkpoint step, so a packing at phi is the series' state at the last stored
checkpoint before phi's own last step, resumed with phi's scene: bit for bit the packing an
independent ``dem run`` of that scene makes.

**Resuming.** Every decision is a function of finished run files, so running the study
again replays the same decisions: finished packings are read, not run; a packing or a
compression killed half way resumes from its last checkpoint.

Jobs run in local worker processes or on a Dask cluster (:mod:`dem.study.executors`); the
chunking of the force sums is the scene's ``[run] threads``, so the numbers depend neither
on the number of workers nor on where they run.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
from tqdm import tqdm

from .. import __version__
from .executors import DaskCluster, ProcessPool
from .index import packing_row, verdict_of
from .studyfile import Series, Study

COMPRESS = "compress.h5"


class StudyMismatch(RuntimeError):
    """A study directory holds runs of other scenes than the study file's."""


# The first scan of an auto series is centred where the compression's coordination number
# (floaters excluded) first reaches the isostatic value, 2d = 6 frictionless and d + 1 = 4
# with friction (the mu = inf limit): measured on our compressions, Z = 6 at phi = 0.63 for
# emulsions of phi_c ~ 0.635, Z = 4 at phi ~ 0.51 for mu = 0.3 grains of phi_c ~ 0.565 (the
# scan then climbs). Pressure thresholds, tied to the modulus or to P(phi_max), and the
# steepest rise of log P put the onset 0.05-0.2 low or scattered it at N = 500: the flowing
# packing's own pressure passes them first.
ISOSTATIC_Z = {False: 6.0, True: 4.0}


def _phi_name(phi):
    return f"phi_{phi:.7f}.h5"


def _round_phi(phi):
    return round(float(phi), 7)


# -- jobs (run in worker processes) ---------------------------------------------------------
def compress_job(spec: dict) -> dict:
    """Compress a series from the gas to phi_max, storing states along the path."""
    from .. import io
    from ..protocol import BlowUp, Run
    from ..scene import parse_scene

    out = Path(spec["dir"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "path").mkdir(exist_ok=True)
    target = out / COMPRESS
    if target.exists():
        with h5py.File(target, "r") as f:
            stored = str(f.attrs["scene_toml"])
        if stored != spec["scene_toml"]:
            raise StudyMismatch(
                f"{target}: holds the compression of another scene than {spec['source']} "
                "(the study file changed?); give a new study directory, or delete this series' "
                "folder to run it anew"
            )
    done = target.exists() and _status(target) in ("compressed", "blow-up")
    if not done:
        if target.exists():
            run = io.resume(target)
        else:
            run = Run.start(parse_scene(spec["scene_toml"], spec["source"], spec["base_dir"]))
        run.annotations = {"study_series": spec["series"], "study_role": "compression"}
        path_phi_min = spec["path_phi_min"]

        def writer(r):
            _stop_if_orphaned(spec)
            io.write_run(target, r)
            s = r.state
            if s.stage == "compress" and s.step % r.scene.run.checkpoint_interval_steps == 0:
                if r.timeseries["phi"][-1] >= path_phi_min:
                    # copied under a temporary name: a kill mid-copy leaves no torn state
                    state = out / "path" / f"step_{s.step:012d}.h5"
                    shutil.copyfile(target, state.with_suffix(".tmp"))
                    os.replace(state.with_suffix(".tmp"), state)

        try:
            run.execute(writer=writer, progress=False)
        except BlowUp:
            return _blown_up(out)
        run.status = "compressed"
        io.write_run(target, run)
    elif _status(target) == "blow-up":
        return _blown_up(out)
    return compression_summary(out)


def _blown_up(series_dir) -> dict:
    """The summary of a compression that blew up: compress.h5 keeps the diagnosis and the
    last good state, and the path up to it is sound (every packing below it retraces the
    same steps), so the series can go on below ``phi_reached``, the last good phi."""
    target = Path(series_dir) / COMPRESS
    with h5py.File(target, "r") as f:
        reached = float(f["timeseries/phi"][-1])
    return dict(compression_summary(series_dir), failed=_diagnosis(target), phi_reached=reached)


def compression_summary(series_dir) -> dict:
    """Stored path states and the onset of rigidity seen during the compression."""
    series_dir = Path(series_dir)
    with h5py.File(series_dir / COMPRESS, "r") as f:
        phi = f["timeseries/phi"][...]
        z = f["timeseries/coordination_number"][...]
        stage = f["timeseries/stage"][...]
        friction = json.loads(f.attrs["law_json"]).get("friction", 0.0)
    frictional = friction == "inf" or float(friction) > 0
    rigid = (stage == 0) & (z >= ISOSTATIC_Z[frictional])
    onset = float(phi[np.argmax(rigid)]) if rigid.any() else math.nan
    states = sorted(
        (int(p.stem.split("_")[1]), str(p)) for p in (series_dir / "path").glob("step_*.h5")
    )
    return {"onset_phi": onset, "path_states": states}


def packing_job(spec: dict) -> dict:
    """Relax one packing of a series at target phi; returns its index row."""
    from .. import io
    from ..protocol import BlowUp, Run, compression_plan
    from ..scene import parse_scene

    out = Path(spec["file"])
    if out.exists() and _status(out) not in ("running",):
        return packing_row(out)
    if out.exists():
        run = io.resume(out)
    else:
        scene = parse_scene(spec["scene_toml"], spec["source"], spec["base_dir"])
        series_scene = parse_scene(spec["series_scene_toml"], spec["source"], spec["base_dir"])
        with h5py.File(Path(spec["series_dir"]) / COMPRESS, "r") as f:
            radius = f["radius"][...]
            initial_box = float(f["state"].attrs["initial_box_length_m"])
        shared = compression_plan(scene, radius, initial_box).shared_steps(
            compression_plan(series_scene, radius, initial_box)
        )
        usable = [p for step, p in spec["path_states"] if step <= shared]
        run = io.resume(usable[-1], scene=scene) if usable else Run.start(scene)
    run.annotations = {"study_series": spec["series"], "study_role": spec["role"]}

    def writer(r):
        _stop_if_orphaned(spec)
        io.write_run(out, r)

    try:
        run.execute(writer=writer, progress=False)
    except BlowUp:
        pass  # the run file holds the diagnosis and the last good state; verdict "failed"
    return packing_row(out)


def _stop_if_orphaned(spec):
    """Stop a job whose study is gone, before it writes its next checkpoint, so that the
    resumed study, which may run the same packing, never races it for the file (the guard
    comes from the executor: :mod:`dem.study.executors`)."""
    guard = spec.get("guard")
    if guard is not None:
        guard()


def _diagnosis(path) -> str:
    with h5py.File(path, "r") as f:
        return str(f.attrs["diagnosis"])


def _status(path) -> str:
    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs["status"])
    except (OSError, KeyError):
        return "missing"


# -- series logic (in the main process) -----------------------------------------------------
@dataclass
class Job:
    kind: str  # "compress" or "packing"
    spec: dict
    label: str


def bracket(rows) -> tuple[float, float]:
    """(highest unjammed phi below the lowest jammed phi, lowest jammed phi); nan if absent."""
    jammed = [r["phi"] for r in rows if r["verdict"] == "jammed"]
    low = min(jammed) if jammed else math.nan
    unjammed = [r["phi"] for r in rows if r["verdict"] == "unjammed" and not r["phi"] >= low]
    return (max(unjammed) if unjammed else math.nan), low


class SeriesDriver:
    """Decides a series' packings from the finished ones (a generator of job batches)."""

    def __init__(self, study: Study, series: Series, out: Path, law_file=None):
        self.study, self.series, self.out = study, series, out / series.key
        self.law_file = law_file
        self.rows: list[dict] = []
        self.notes: list[str] = []
        self.phi_max = series.phi_max
        self.path_states: list = []

    def _packing(self, phi, role) -> Job:
        phi = _round_phi(phi)
        s = self.series
        spec = {
            "file": str(self.out / _phi_name(phi)),
            "scene_toml": s.scene_toml(phi, self.law_file),
            "series_scene_toml": s.scene_toml(None, self.law_file),
            "source": f"series {s.key} at phi = {phi:.7f}",
            "base_dir": s.base_dir,
            "series_dir": str(self.out),
            "path_states": self.path_states,
            "series": s.key,
            "role": role,
            "target_phi": phi,
        }
        return Job("packing", spec, f"{s.key} phi={phi:.5f}")

    def _have(self, phi):
        phi = _round_phi(phi)
        return any(abs(r["target_phi"] - phi) < 5e-8 for r in self.rows)

    def jobs(self):
        s, st = self.series, self.study
        spec = {
            "dir": str(self.out),
            "scene_toml": s.scene_toml(None, self.law_file, compress_only=True),
            "source": f"series {s.key}",
            "base_dir": s.base_dir,
            "path_phi_min": st.path_phi_min,
            "series": s.key,
        }
        (summary,) = yield [Job("compress", spec, f"{s.key} compression")]
        if "failed" in summary:
            # the grains' largest overlap grows with N at fixed phi: a path that a small
            # series survives can trip max_overlap near phi_max in a large one
            reached = summary["phi_reached"]
            self.notes.append(f"the compression blew up: {summary['failed']}")
            if not summary["path_states"] or reached <= st.path_phi_min:
                return
            self.notes.append(f"the series goes on below phi = {reached:.5f}, the last good state")
            self.phi_max = min(self.phi_max, _round_phi(reached))
        self.path_states = summary["path_states"]
        if s.targets is not None:
            self.rows += yield [self._packing(phi, "target") for phi in s.targets]
            return
        # scan around the onset the compression saw, widening until phi_c is bracketed
        onset = summary["onset_phi"]
        if not math.isfinite(onset):
            self.notes.append(f"the compression to phi_max = {self.phi_max} never became rigid")
            return
        step = st.scan_step
        lo_lim = max(st.path_phi_min, s.scene_at(law_file=self.law_file).protocol.initial_phi)
        batch = [onset + k * step for k in (-2, -1, 0, 1)]
        while True:
            batch = [p for p in batch if lo_lim < p <= self.phi_max and not self._have(p)]
            if not batch and not self.rows:  # the onset lies outside the stored path
                batch = [min(max(onset, lo_lim + step), self.phi_max)]
            if batch:
                self.rows += yield [self._packing(p, "scan") for p in batch]
            low, high = bracket(self.rows)
            if math.isfinite(low) and math.isfinite(high):
                break
            done = [r["target_phi"] for r in self.rows]
            if not math.isfinite(high):  # nothing jammed yet: go up
                nxt = max(done) + step
                if nxt > self.phi_max:
                    self.notes.append(f"no jammed packing up to phi_max = {self.phi_max}")
                    return
                batch = [nxt, nxt + step]
            else:  # nothing unjammed below the lowest jammed: go down
                nxt = min(done) - step
                if nxt <= lo_lim:
                    self.notes.append(f"jammed down to phi = {min(done):.4f}; no unjammed bracket")
                    break
                batch = [nxt, nxt - step]
        # bisection along the stored path; an undecided midpoint is stepped around (the
        # midpoints of its two halves), never counted on either side, until the series has
        # max_undecided of them: each costs the whole relaxation budget
        while True:
            low, high = bracket(self.rows)
            if not (math.isfinite(low) and high - low > st.phi_resolution):
                break
            undecided = sum(r["verdict"] == "undecided" for r in self.rows)
            if undecided >= st.max_undecided:
                self.notes.append(
                    f"bisection stopped at {undecided} undecided states (max_undecided), "
                    f"bracket width {high - low:.2g}"
                )
                break
            mid = 0.5 * (low + high)
            batch = [mid] if not self._have(mid) else [0.5 * (low + mid), 0.5 * (mid + high)]
            batch = [p for p in batch if not self._have(p)]
            if not batch:
                self.notes.append(f"bisection stopped by undecided states near phi = {mid:.6f}")
                break
            self.rows += yield [self._packing(p, "bisection") for p in batch]
        low, high = bracket(self.rows)
        if math.isfinite(high):
            ladder = [high + d for d in st.ladder.deltas()]
            ladder = [p for p in ladder if p <= self.phi_max and not self._have(p)]
            if ladder:
                self.rows += yield [self._packing(p, "ladder") for p in ladder]

    def summary(self) -> dict:
        low, high = bracket(self.rows)
        verdicts = ("jammed", "unjammed", "undecided", "failed")
        counts = {v: sum(r["verdict"] == v for r in self.rows) for v in verdicts}
        return {
            "series": self.series.key,
            "group": self.series.group,
            "phi_c_bracket_low": low,
            "phi_c_bracket_high": high,
            "phi_resolution": self.study.phi_resolution,
            **{f"n_{k}": v for k, v in counts.items()},
            "note": "; ".join(self.notes),
        }


# -- the study ------------------------------------------------------------------------------
def _write_csv(frame: pd.DataFrame, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    frame.to_csv(tmp, index=False)
    os.replace(tmp, path)


def fit_law_from_stack(study: Study, out: Path, progress=True) -> Path:
    """The study's law fitted from its stack by emulsion_fit (once; kept in DIR)."""
    law = out / "law_fitted.json"
    if law.exists():
        return law
    from emulsion_fit.cli import main as emulsion_fit

    argv = ["fit", study.stack, "-o", str(law)] + ([] if progress else ["--no-progress"])
    if emulsion_fit(argv) != 0:
        raise RuntimeError(f"emulsion-fit could not fit {study.stack}")
    return law


class StudyLocked(RuntimeError):
    """Another ``dem study`` is running in the same directory."""


def _lock(out: Path):
    """Hold DIR/.lock for the life of the returned file: two studies writing one
    directory would race for its run files."""
    import fcntl

    handle = open(out / ".lock", "w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise StudyLocked(f"{out}: another dem study is running in this directory") from None
    return handle


def run_study(study: Study, out, workers=0, progress=True, scheduler=None) -> dict:
    """Run (or continue) ``study`` in directory ``out``; returns the index and series tables.

    Parameters
    ----------
    study : Study
    out : path-like
        The study directory (created; a study already in it is continued).
    workers : int
        Local worker processes (0: one per core); ignored with ``scheduler``.
    progress : bool
        Show a progress bar.
    scheduler : str, optional
        Address of a ``dask.distributed`` scheduler to send the jobs to instead. The
        directory is then taken as an absolute path, which every worker must see.

    Returns
    -------
    dict
        ``index`` (one row per packing), ``series`` (one row per series; both
        DataFrames) and ``wall_s``, this invocation's wall time (s).
    """
    out = Path(out)
    if scheduler is not None:
        # workers run in other directories, maybe on other machines
        out = out.absolute()
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    (out / "study.toml").write_text(study.text)
    t0 = time.time()
    law_file = None
    if any(s.law_file_fitted for s in study.series):
        law_file = fit_law_from_stack(study, out, progress)
    drivers = [
        SeriesDriver(study, s, out, law_file if s.law_file_fitted else None) for s in study.series
    ]
    try:
        executor = DaskCluster(scheduler, out) if scheduler is not None else ProcessPool(workers)
    except BaseException:
        lock.close()
        raise
    gens = {}
    for d in drivers:
        gens[d] = d.jobs()
    waiting = {}  # driver -> [results or None] for its current batch
    queue = []  # (driver, index, job)
    running = {}
    rows = []
    bar = tqdm(total=0, unit="run", disable=not progress, dynamic_ncols=True, desc=study.name)

    order = {d: k for k, d in enumerate(drivers)}

    def advance(driver, results):
        try:
            batch = gens[driver].send(results) if results is not None else next(gens[driver])
        except StopIteration:
            return
        waiting[driver] = [None] * len(batch)
        queue.extend((driver, k, job) for k, job in enumerate(batch))
        # the earliest series first, so that an interrupted study leaves whole series
        queue.sort(key=lambda item: order[item[0]])
        bar.total += len(batch)
        bar.refresh()

    try:
        for d in drivers:
            advance(d, None)
        while queue or running:
            slots = executor.slots
            while queue and len(running) < slots:
                driver, k, job = queue.pop(0)
                fn = compress_job if job.kind == "compress" else packing_job
                running[executor.submit(fn, job.spec, job.label)] = (driver, k, job)
            bar.set_postfix_str("running: " + ", ".join(j.label for _, _, j in running.values()))
            for fut in executor.wait_any(list(running)):
                driver, k, job = running.pop(fut)
                result = fut.result()
                bar.update(1)
                if job.kind == "packing":
                    rows.append(result)
                    _write_csv(pd.DataFrame(rows), out / "index.csv")
                slot = waiting[driver]
                slot[k] = result
                if all(r is not None for r in slot):
                    del waiting[driver]
                    advance(driver, slot)
        described = executor.describe()
    finally:
        bar.close()
        executor.close()
        lock.close()
    index = pd.DataFrame(rows)
    series = pd.DataFrame([d.summary() for d in drivers])
    _write_csv(index, out / "index.csv")
    _write_csv(series, out / "series.csv")
    wall = time.time() - t0
    info = {
        "study": study.name,
        "study_file": study.source,
        "version": __version__,
        "finished": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "wall_s_this_invocation": wall,
        **described,
        "law_file": str(law_file) if law_file else None,
    }
    (out / "study_info.json").write_text(json.dumps(info, indent=1))
    return {"index": index, "series": series, "wall_s": wall}


__all__ = ["run_study", "packing_job", "compress_job", "bracket", "verdict_of"]
