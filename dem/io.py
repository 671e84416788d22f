"""HDF5 files: run output with checkpoint, and the minimal packing format ``dem measure`` reads.

A run file is a superset of the minimal packing format (root datasets ``position`` (N, 3)
and ``radius`` (N,) in metres, root attribute ``box_length`` in metres), so every tool that
reads a packing reads a run. The rest of the state needed to resume sits in ``/state``, the
time series in ``/timeseries`` and the final contact list in ``/contacts``. Every dataset
carries a ``unit`` attribute. The file is written whole to a temporary name and renamed, so
a run killed while writing keeps its previous checkpoint.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from ._kernels.neighbours import wrap_into_box
from .engine import State
from .protocol import TIMESERIES_UNITS, Run
from .scene import SceneError, parse_scene

FORMAT = "jamming-dem-run"
FORMAT_VERSION = 2


class PackingFileError(ValueError):
    """A packing or run file is missing, unreadable or lacks a field."""


def _open(path, what):
    try:
        return h5py.File(path, "r")
    except OSError as err:  # FileNotFoundError included
        raise PackingFileError(f"{path}: cannot open {what} ({err})") from None


def _dataset(group, name, data, unit):
    d = group.create_dataset(name, data=np.asarray(data))
    d.attrs["unit"] = unit
    return d


def write_run(path, run: Run):
    """Write the run's current state, time series, contacts and metadata to ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    s, sc = run.state, run.scene
    run.engine.store_springs()
    net = run.network()
    with h5py.File(tmp, "w") as f:
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["version"] = __version__
        a["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        a["scene_toml"] = sc.text
        a["scene_source"] = sc.source
        a["scene_json"] = json.dumps(sc.as_dict(), default=str)
        a["law_json"] = json.dumps(run.law.description, default=str)
        a["law_file_json"] = json.dumps(sc.law_data) if sc.law_data else ""
        a["seed"] = sc.run.seed
        a["threads"] = run.threads
        a["status"] = run.status
        a["diagnosis"] = run.diagnosis
        a["relaxation_drift"] = run.drift
        a["zero_pressure_Pa"] = run.zero_pressure_Pa
        a["contact_time_s"] = run.timing.contact_time_s
        a["time_step_s"] = run.timing.time_step_s
        a["damping_rate_per_s"] = run.timing.damping_rate_per_s
        a.update(run.annotations)
        a["box_length"] = s.box_length
        a["box_length_unit"] = "m"
        a["order_within_step"] = (
            "half kick, drift, affine rescale to the new box, neighbour "
            "check, forces in the new box, half kick"
        )
        inside = s.position.copy()
        wrap_into_box(inside, s.box_length)  # between list builds the engine's are unwrapped
        _dataset(f, "position", inside, "m")
        _dataset(f, "radius", s.radius, "m")
        g = f.create_group("state")
        g.attrs.update(
            {
                "step": s.step,
                "stage": s.stage,
                "stage_step": s.stage_step,
                "n_compress_steps": run.n_compress,
                "initial_box_length_m": run.plan.initial_box_length_m,
            }
        )
        _dataset(g, "velocity", s.velocity, "m/s")
        _dataset(g, "mass", s.mass, "kg")
        _dataset(g, "force", s.force, "N")
        if s.angular_velocity is not None:
            _dataset(g, "angular_velocity", s.angular_velocity, "rad/s")
            _dataset(g, "torque", s.torque, "N m")
            _dataset(g, "spring_pairs", s.spring_pairs, "particle index i < j")
            _dataset(g, "spring", s.spring, "N (tangential spring; force on i is minus it)")
        t = f.create_group("timeseries")
        for k, unit in TIMESERIES_UNITS.items():
            _dataset(
                t,
                k,
                np.asarray(
                    run.timeseries[k],
                    float if k not in ("step", "stage", "n_floaters", "n_contacts") else np.int64,
                ),
                unit,
            )
        c = f.create_group("contacts")
        _dataset(c, "i", net.i, "particle index")
        _dataset(c, "j", net.j, "particle index")
        _dataset(c, "branch_vector", net.branch, "m (x_i - x_j, minimum image)")
        _dataset(c, "overlap", net.overlap, "m (xi, half the overlap)")
        _dataset(c, "normal_force", net.normal_force, "N")
        _dataset(c, "tangential_force", net.tangential_force, "N (on i)")
        summary = run.summary()
        f.attrs["summary_json"] = json.dumps(summary)
    os.replace(tmp, path)


def resume(path, threads=None, scene=None) -> Run:
    """Rebuild a :class:`~dem.protocol.Run` from its output file, at its last checkpoint.

    ``scene`` replaces the stored scene: a study branches a packing off a stored
    compression state by resuming it with another target phi and relaxation. It must agree
    with the stored scene in everything that shaped the path so far.
    """
    path = Path(path)
    with _open(path, "run file") as f:
        if f.attrs.get("format") != FORMAT:
            raise PackingFileError(
                f"{path}: attribute 'format' is not '{FORMAT}': not a dem run file"
            )
        if f.attrs.get("format_version") != FORMAT_VERSION:
            raise PackingFileError(
                f"{path}: format_version {f.attrs.get('format_version')} cannot be resumed by "
                f"this version (format_version {FORMAT_VERSION})"
            )
        law_json = f.attrs["law_file_json"]
        try:
            stored = parse_scene(
                f.attrs["scene_toml"],
                source=f"{path} (stored scene)",
                law_data=json.loads(law_json) if law_json else None,
            )
        except SceneError as err:
            raise PackingFileError(str(err)) from None
        if scene is not None:
            _check_same_path(stored, scene, path)
        else:
            # the run keeps the provenance it started with: a resumed run writes the file
            # an uninterrupted one writes
            scene = dataclasses.replace(stored, source=str(f.attrs["scene_source"]))
        g = f["state"]
        frictional = "angular_velocity" in g
        state = State(
            position=f["position"][...],
            velocity=g["velocity"][...],
            radius=f["radius"][...],
            mass=g["mass"][...],
            box_length=float(f.attrs["box_length"]),
            force=g["force"][...],
            angular_velocity=g["angular_velocity"][...] if frictional else None,
            torque=g["torque"][...] if frictional else None,
            spring_pairs=g["spring_pairs"][...] if frictional else None,
            spring=g["spring"][...] if frictional else None,
            step=int(g.attrs["step"]),
            stage=str(g.attrs["stage"]),
            stage_step=int(g.attrs["stage_step"]),
        )
        stored = f["timeseries"]
        length = stored["step"].shape[0]
        # a column added since the file was written (tangential_spring_energy_J) reads as
        # nan: unknown, never a number the checks would mistake for a measurement
        series = {
            k: stored[k][...].tolist() if k in stored else [math.nan] * length
            for k in TIMESERIES_UNITS
        }
        keep = [i for i, st in enumerate(series["step"]) if st <= state.step]
        series = {k: [v[i] for i in keep] for k, v in series.items()}
        run = Run(
            scene,
            state,
            timeseries=series,
            initial_box_length=float(g.attrs["initial_box_length_m"]),
            threads=threads or int(f.attrs["threads"]),
            from_checkpoint=True,
        )
        run.status = str(f.attrs["status"])
        run.annotations = {k: str(v) for k, v in f.attrs.items() if k.startswith("study_")}
        return run


def _check_same_path(stored, scene, path):
    """A branch may change the target and the relaxation, nothing that made the path."""
    a, b = stored.as_dict(), scene.as_dict()
    for d in (a, b):
        d.pop("source")
        d["protocol"] = {
            k: v for k, v in d["protocol"].items() if k not in ("target_phi", "relaxation")
        }
        d["run"].pop("threads")
    for table in a:
        if a[table] != b[table]:
            raise PackingFileError(
                f"{path}: [{table}] of {scene.source} differs from the stored scene; a run "
                "resumes under another scene only with another target_phi or relaxation"
            )


def packing_scene(path, extras, scene_file=None):
    """The scene that gives a packing its material and contact law.

    Parameters
    ----------
    path : path-like
        The packing or run file, named in error messages.
    extras : dict
        The ``extras`` :func:`read_packing` returned for it.
    scene_file : path-like, optional
        A scene file; it takes precedence over the scene a run file stores.

    Returns
    -------
    Scene or None
        None for a minimal packing file read without ``scene_file``.
    """
    from .scene import load_scene

    if scene_file is not None:
        return load_scene(scene_file)
    if "scene_toml" not in extras:
        return None
    try:
        return parse_scene(
            extras["scene_toml"], source=f"{path} (stored scene)", law_data=extras["law_data"]
        )
    except SceneError as err:
        raise PackingFileError(str(err)) from None


def read_packing(path):
    """Read ``(position (N,3) m, radius (N,) m, box_length m, extras)`` from a packing file.

    ``extras`` holds the tangential springs and the stored scene when the file is a run
    file; for the minimal format it is empty.
    """
    path = Path(path)
    with _open(path, "packing file") as f:
        for name in ("position", "radius"):
            if name not in f:
                raise PackingFileError(
                    f"{path}: missing root dataset '{name}' (see README: packing files)"
                )
        if "box_length" not in f.attrs:
            raise PackingFileError(f"{path}: missing root attribute 'box_length' (float, metres)")
        position = np.asarray(f["position"][...], float)
        radius = np.asarray(f["radius"][...], float)
        box = float(f.attrs["box_length"])
        extras = {}
        if f.attrs.get("format") == FORMAT:
            extras["scene_toml"] = f.attrs["scene_toml"]
            law_json = f.attrs["law_file_json"]
            extras["law_data"] = json.loads(law_json) if law_json else None
            if "spring_pairs" in f["state"]:
                extras["spring_pairs"] = f["state/spring_pairs"][...]
                extras["spring"] = f["state/spring"][...]
    n = len(radius)
    if position.shape != (n, 3):
        raise PackingFileError(
            f"{path}: dataset 'position' has shape {position.shape}; "
            f"expected ({n}, 3) to match 'radius'"
        )
    if not (np.isfinite(box) and box > 0):
        raise PackingFileError(
            f"{path}: attribute 'box_length' = {box!r} must be a positive number of metres"
        )
    if not np.all(np.isfinite(radius)) or np.any(radius <= 0):
        raise PackingFileError(
            f"{path}: dataset 'radius' must hold positive finite radii in metres"
        )
    if not np.all(np.isfinite(position)) or np.any(position < 0) or np.any(position >= box):
        raise PackingFileError(
            f"{path}: dataset 'position' must lie inside [0, box_length) = [0, {box:g}) m"
        )
    if 2.0 * radius.max() * 2 >= box:
        raise PackingFileError(
            f"{path}: box_length = {box:g} m is under four particle radii; "
            "the minimum image needs more"
        )
    return position, radius, box, extras
