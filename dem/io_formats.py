"""Files other tools open: extended XYZ, LAMMPS text dumps and contact lists (``dem export``).

:mod:`dem.io` holds our own HDF5 packing and run files; this module writes the formats the
field's viewers and codes read, and reads the first two back (a round trip is tested). Every
number is SI and written with 17 significant digits (``%.17g``), so reading a file back
returns the very floats that were written.

Extended XYZ (``.xyz``, ``.extxyz``)
    One frame per input file, for OVITO and ASE. The comment line of each frame holds
    ``Lattice="L 0 0 0 L 0 0 0 L"``, ``Origin="0 0 0"``, ``pbc="T T T"``,
    ``Properties=species:S:1:pos:R:3:radius:R:1:velo:R:3:force:R:3``, ``units`` (SI), the
    ``step`` and ``time_s`` of the state and its provenance (``source``, ``scene``, ``law``,
    ``seed``, ``version`` ...) as key=value pairs. The species is ``X``, the name ASE and
    OVITO give a particle that is no chemical element.
LAMMPS text dump (``.dump``, ``.lammpstrj``)
    The layout LAMMPS writes under ``units si`` with ``dump_modify units yes time yes``:
    ``ITEM: UNITS`` (``si``, first frame only), ``ITEM: TIME`` (s), ``ITEM: TIMESTEP``,
    ``ITEM: NUMBER OF ATOMS``, ``ITEM: BOX BOUNDS pp pp pp`` and
    ``ITEM: ATOMS id type x y z radius vx vy vz fx fy fz``, with ``id`` = index + 1 and
    ``type`` 1. A dump has no place for the provenance: it goes in the sidecar
    ``OUT.json`` (``packing.dump.json``), one entry per frame.
Contact list (``.csv``)
    One row per contact (i < j, 0-based indices into the packing's arrays), with the
    unit in each column name (:data:`CONTACT_COLUMNS`); the law, the box and the provenance
    in the sidecar ``OUT.json``. The forces are those of :func:`dem.measure.contact_network`,
    the same that ``dem measure`` and the run's time series use.

Velocities are the peculiar (non-affine) velocities the engine integrates and damps;
forces are the sums of the contact forces on each particle. A minimal packing file has
neither: its frames carry positions and radii only, at step 0.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from . import __version__, io, measure
from .scene import load_scene

FORMATS = {
    "xyz": (".xyz", ".extxyz"),
    "lammps-dump": (".dump", ".lammpstrj"),
    "contacts-csv": (".csv",),
}

XYZ_UNITS = "SI: lengths m, velocities m/s, forces N, time s"
XYZ_SPECIES = "X"
DUMP_UNITS = "si"  # LAMMPS' name of its SI unit style
FRAME_KEYS = ("step", "time_s")  # sidecar entries of a frame that are not provenance

# column -> meaning of the contact list; the unit is the suffix of each name
CONTACT_COLUMNS = {
    "i": "particle index (0-based: the row of the packing's arrays; the dump's id - 1)",
    "j": "particle index, j > i",
    "overlap_m": "xi = (R_i + R_j - |x_i - x_j|) / 2",
    "effective_radius_m": "R = 2 R_i R_j / (R_i + R_j)",
    "normal_force_N": "F_n >= 0, repulsive, on i along n = (x_i - x_j) / |x_i - x_j|",
    "tangential_force_x_N": "F_t, tangential force on i from j (zero for frictionless laws)",
    "tangential_force_y_N": "",
    "tangential_force_z_N": "",
    "force_x_N": "F_n n + F_t, total force on i from j; j feels minus it",
    "force_y_N": "",
    "force_z_N": "",
    "branch_x_m": "x_i - x_j under the minimum image",
    "branch_y_m": "",
    "branch_z_m": "",
}


class FormatError(ValueError):
    """An exchange file that cannot be written or read as asked (one line, naming the file)."""


@dataclass(frozen=True)
class Frame:
    """One state of a packing in a periodic cube, as the exchange formats carry it.

    Attributes
    ----------
    position : (N, 3) float
        Particle centres inside [0, box_length) (m).
    radius : (N,) float
        Radii (m).
    box_length : float
        Side of the periodic cube (m).
    velocity : (N, 3) float or None
        Peculiar (non-affine) velocities (m/s); None for a minimal packing file.
    force : (N, 3) float or None
        Sum of the contact forces on each particle (N); None for a minimal packing file.
    step : int
        Time step of the state (0 for a minimal packing file).
    time_s : float or None
        step x time step (s); None when the file does not know its time step.
    provenance : dict of str to str
        Where the state came from: ``source``, ``scene``, ``law``, ``seed``, ``version``
        and, for run files, ``status`` and a study's ``study_series`` and ``study_role``.
    """

    position: np.ndarray
    radius: np.ndarray
    box_length: float
    velocity: np.ndarray | None = None
    force: np.ndarray | None = None
    step: int = 0
    time_s: float | None = None
    provenance: dict = field(default_factory=dict)

    @property
    def n_particles(self) -> int:
        return int(self.radius.size)

    @property
    def dynamic(self) -> bool:
        """Whether the frame carries velocities and forces."""
        return self.velocity is not None


# -- from our files -----------------------------------------------------------------------
def read_frame(path, scene=None) -> Frame:
    """The state stored in a packing or run file (:mod:`dem.io`), with its provenance.

    A run file holds one state, its last checkpoint; a study's ``SERIES/path/step_K.h5``
    are the states along a compression.

    Parameters
    ----------
    path : path-like
        Packing or run file.
    scene : Scene, optional
        Named as the provenance's ``scene`` and ``law`` in place of the stored ones.
    """
    path = Path(path)
    position, radius, box, extras = io.read_packing(path)
    n = radius.size
    with h5py.File(path, "r") as f:
        a = f.attrs
        if a.get("format") != io.FORMAT:
            provenance = {"source": str(path), "scene": "none", "law": "none"}
            provenance.update(seed="none", version="none")
            if scene is not None:
                provenance.update(scene=scene.source, law=scene.contact.law)
            return Frame(position, radius, box, provenance=provenance)
        try:
            velocity = np.asarray(f["state/velocity"][...], float)
            force = np.asarray(f["state/force"][...], float)
            step = int(f["state"].attrs["step"])
            time_step = float(a["time_step_s"])
            law = json.loads(a["law_json"])
            provenance = {
                "source": str(path),
                "scene": str(a["scene_source"]),
                "law": str(law["law"]),
                "seed": str(int(a["seed"])),
                "version": str(a["version"]),
                "status": str(a["status"]),
            }
        except KeyError as err:
            raise io.PackingFileError(f"{path}: run file without {err}") from None
        if "friction" in law:
            provenance["friction"] = str(law["friction"])
        for key in ("study_series", "study_role"):
            if key in a:
                provenance[key] = str(a[key])
    if scene is not None:
        provenance.update(scene=scene.source, law=scene.contact.law)
    for name, values in (("state/velocity", velocity), ("state/force", force)):
        if values.shape != (n, 3) or not np.all(np.isfinite(values)):
            raise io.PackingFileError(
                f"{path}: dataset '{name}' must hold ({n}, 3) finite numbers, "
                f"has shape {values.shape}"
            )
    return Frame(position, radius, box, velocity, force, step, step * time_step, provenance)


# -- extended XYZ ---------------------------------------------------------------------------
def _xyz_value(value: str) -> str:
    if value and not any(c in value for c in ' "=\\\t'):
        return value
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _xyz_properties(dynamic: bool) -> str:
    spec = "species:S:1:pos:R:3:radius:R:1"
    return spec + (":velo:R:3:force:R:3" if dynamic else "")


def write_xyz(path, frames) -> Path:
    """Write ``frames`` to an extended XYZ file, one frame after the other.

    Parameters
    ----------
    path : path-like
    frames : sequence of Frame
        All with or all without velocities and forces.
    """
    frames = _same_columns(path, frames)
    with _replacing(path) as out:
        for fr in frames:
            box = f"{fr.box_length:.17g}"
            pairs = {
                "Lattice": f"{box} 0 0 0 {box} 0 0 0 {box}",
                "Origin": "0 0 0",
                "pbc": "T T T",
                "Properties": _xyz_properties(fr.dynamic),
                "units": XYZ_UNITS,
                "step": str(fr.step),
                **({} if fr.time_s is None else {"time_s": f"{fr.time_s:.17g}"}),
                **fr.provenance,
                "exported_by": f"dem {__version__}",
            }
            out.write(f"{fr.n_particles}\n")
            out.write(" ".join(f"{k}={_xyz_value(str(v))}" for k, v in pairs.items()) + "\n")
            table = _columns(fr, ("position", "radius", "velocity", "force"))
            np.savetxt(out, table, fmt=" ".join([XYZ_SPECIES] + ["%.17g"] * table.shape[1]))
    return Path(path)


def read_xyz(path) -> list[Frame]:
    """Read the frames of an extended XYZ file that ``dem export`` wrote.

    Raises
    ------
    FormatError
        When the file is not an extended XYZ of a periodic cube in SI units with the
        columns ``pos`` and ``radius``.
    """
    path = Path(path)
    lines = _read_lines(path)
    frames, k = [], 0
    while k < len(lines):
        if not lines[k].strip():
            k += 1
            continue
        try:
            n = int(lines[k])
        except ValueError:
            raise FormatError(
                f"{path}:{k + 1}: expected the particle count of a frame, found {lines[k][:40]!r}"
            ) from None
        if k + 2 + n > len(lines):
            raise FormatError(f"{path}:{k + 1}: frame of {n} particles is cut short")
        info = _xyz_comment(path, k + 2, lines[k + 1])
        frames.append(_xyz_frame(path, k + 3, info, lines[k + 2 : k + 2 + n]))
        k += 2 + n
    if not frames:
        raise FormatError(f"{path}: no frame")
    return frames


def _xyz_comment(path, line_number, line) -> dict:
    try:
        tokens = shlex.split(line)
    except ValueError as err:
        raise FormatError(f"{path}:{line_number}: unreadable comment line ({err})") from None
    info = {}
    for token in tokens:
        key, _, value = token.partition("=")
        info[key] = value
    for key in ("Lattice", "Properties"):
        if key not in info:
            raise FormatError(f"{path}:{line_number}: comment line has no {key}=")
    if info.get("units") != XYZ_UNITS:
        raise FormatError(
            f"{path}:{line_number}: units={info.get('units')!r}; this reader reads the SI "
            f'files dem export writes (units="{XYZ_UNITS}")'
        )
    if info.get("pbc", "T T T").split() != ["T", "T", "T"]:
        raise FormatError(f'{path}:{line_number}: pbc={info["pbc"]!r}: expected "T T T"')
    return info


def _xyz_frame(path, first_row, info, rows) -> Frame:
    where = f"{path}:{first_row - 1}"
    try:
        lattice = np.array(info["Lattice"].split(), float).reshape(3, 3)
        origin = np.array(info.get("Origin", "0 0 0").split(), float).reshape(3)
    except ValueError:
        raise FormatError(f"{where}: Lattice and Origin must hold 9 and 3 numbers") from None
    box = lattice[0, 0]
    if not (box > 0 and np.array_equal(lattice, box * np.eye(3))):
        raise FormatError(f"{where}: Lattice={info['Lattice']!r} is not a cube")
    spec = info["Properties"].split(":")
    if len(spec) % 3:
        raise FormatError(f"{where}: Properties={info['Properties']!r} is not name:type:count ...")
    columns, at = {}, 0
    for name, kind, count in zip(spec[::3], spec[1::3], spec[2::3]):
        columns[name] = (at, int(count), kind)
        at += int(count)
    for name in ("species", "pos", "radius"):
        if name not in columns:
            raise FormatError(f"{where}: Properties has no {name}")
    numeric = [
        c
        for name, (start, count, kind) in columns.items()
        if kind == "R"
        for c in range(start, start + count)
    ]
    try:
        table = np.loadtxt(rows, usecols=numeric, ndmin=2)
    except ValueError as err:
        raise FormatError(f"{where}: unreadable particle rows ({err})") from None
    where_in_table = {c: k for k, c in enumerate(numeric)}

    def take(name):
        if name not in columns:
            return None
        start, count, _ = columns[name]
        values = table[:, [where_in_table[c] for c in range(start, start + count)]]
        return values[:, 0].copy() if count == 1 else values

    reserved = {"Lattice", "Origin", "pbc", "Properties", "units", "step", "time_s"}
    return Frame(
        position=take("pos") - origin,
        radius=take("radius"),
        box_length=float(box),
        velocity=take("velo"),
        force=take("force"),
        step=int(info.get("step", 0)),
        time_s=float(info["time_s"]) if "time_s" in info else None,
        provenance={k: v for k, v in info.items() if k not in reserved},
    )


# -- LAMMPS text dump -----------------------------------------------------------------------
DUMP_COLUMNS = "id type x y z radius"
DUMP_DYNAMIC_COLUMNS = " vx vy vz fx fy fz"


def write_lammps_dump(path, frames) -> list[Path]:
    """Write ``frames`` to a LAMMPS text dump and their provenance to ``path + '.json'``.

    Parameters
    ----------
    path : path-like
    frames : sequence of Frame
        All with or all without velocities and forces.

    Returns
    -------
    list of Path
        The dump and its sidecar.
    """
    frames = _same_columns(path, frames)
    with _replacing(path) as out:
        for k, fr in enumerate(frames):
            if k == 0:
                out.write(f"ITEM: UNITS\n{DUMP_UNITS}\n")
            if fr.time_s is not None:
                out.write(f"ITEM: TIME\n{fr.time_s:.17g}\n")
            box = f"0 {fr.box_length:.17g}\n"
            out.write(f"ITEM: TIMESTEP\n{fr.step}\nITEM: NUMBER OF ATOMS\n{fr.n_particles}\n")
            out.write("ITEM: BOX BOUNDS pp pp pp\n" + 3 * box)
            out.write(f"ITEM: ATOMS {DUMP_COLUMNS}{DUMP_DYNAMIC_COLUMNS if fr.dynamic else ''}\n")
            table = _columns(fr, ("position", "radius", "velocity", "force"))
            ids = np.arange(1, fr.n_particles + 1)
            np.savetxt(
                out,
                np.column_stack([ids, table]),
                fmt=" ".join(["%d", "1"] + ["%.17g"] * table.shape[1]),
            )
    sidecar = _write_sidecar(
        path,
        {
            "format": "LAMMPS text dump (dump_modify units yes time yes)",
            "units": {
                "x y z radius": "m",
                "vx vy vz": "m/s (peculiar, non-affine velocity)",
                "fx fy fz": "N (sum of the contact forces)",
                "TIME": "s",
                "TIMESTEP": "time steps of the run",
            },
            "id": "particle index + 1 (the row of the packing's arrays, 1-based)",
            "frames": [dict(step=fr.step, time_s=fr.time_s, **fr.provenance) for fr in frames],
        },
    )
    return [Path(path), sidecar]


def read_lammps_dump(path) -> list[Frame]:
    """Read the frames of a LAMMPS text dump in SI units, ordered by atom id.

    The provenance comes from the sidecar ``path + '.json'`` when it is there.

    Raises
    ------
    FormatError
        When the file lacks ``ITEM: UNITS si`` (a dump's numbers are in the unit style of
        the run that wrote it), is not an orthogonal periodic cube, or lacks a column.
    """
    path = Path(path)
    lines = _read_lines(path)
    frames, units, k = [], None, 0
    item = {}
    while k < len(lines):
        line = lines[k].strip()
        k += 1
        if not line:
            continue
        if not line.startswith("ITEM: "):
            raise FormatError(f"{path}:{k}: expected an ITEM: line, found {line[:40]!r}")
        name = line[6:]
        if name == "UNITS":
            units = lines[k].strip()
            k += 1
        elif name == "TIME":
            item["time_s"] = _number(path, k + 1, lines[k], float)
            k += 1
        elif name == "TIMESTEP":
            item["step"] = _number(path, k + 1, lines[k], int)
            k += 1
        elif name == "NUMBER OF ATOMS":
            item["n"] = _number(path, k + 1, lines[k], int)
            k += 1
        elif name.startswith("BOX BOUNDS"):
            if name.split()[2:] != ["pp", "pp", "pp"]:
                raise FormatError(f"{path}:{k}: {line!r}: expected an orthogonal pp pp pp box")
            try:
                bounds = np.array([lines[k + d].split() for d in range(3)], float)
            except ValueError:
                raise FormatError(f"{path}:{k + 1}: unreadable box bounds") from None
            item["bounds"] = bounds
            k += 3
        elif name.startswith("ATOMS"):
            if units != DUMP_UNITS:
                raise FormatError(
                    f"{path}: ITEM: UNITS is {units!r}: this reader reads SI dumps "
                    f"('ITEM: UNITS' '{DUMP_UNITS}', as dem export and LAMMPS' "
                    "dump_modify units yes under units si write)"
                )
            for need in ("step", "n", "bounds"):
                if need not in item:
                    raise FormatError(f"{path}:{k}: frame without its {need}")
            n = item["n"]
            rows = lines[k : k + n]
            if len(rows) < n:
                raise FormatError(f"{path}:{k}: frame of {n} atoms is cut short")
            frames.append(_dump_frame(path, k, name.split()[1:], rows, item))
            item = {}
            k += n
        else:  # an ITEM we do not use: skipped up to the next one, as OVITO does
            while k < len(lines) and not lines[k].startswith("ITEM: "):
                k += 1
    if not frames:
        raise FormatError(f"{path}: no frame")
    sidecar = Path(str(path) + ".json")
    if sidecar.exists():
        try:
            meta = json.loads(sidecar.read_text())
        except (OSError, ValueError) as err:
            raise FormatError(f"{sidecar}: unreadable sidecar of {path.name} ({err})") from None
        stored = meta.get("frames", [])
        if len(stored) == len(frames):
            made_by = {"exported_by": meta["exported_by"]} if "exported_by" in meta else {}
            frames = [
                replace(
                    fr, provenance={k: v for k, v in entry.items() if k not in FRAME_KEYS} | made_by
                )
                for fr, entry in zip(frames, stored)
            ]
    return frames


def _dump_frame(path, line_number, names, rows, item) -> Frame:
    where = f"{path}:{line_number}"
    try:
        table = np.loadtxt(rows, ndmin=2)
    except ValueError as err:
        raise FormatError(f"{where}: unreadable atom rows ({err})") from None
    if table.shape[1] != len(names):
        raise FormatError(f"{where}: {table.shape[1]} columns for the {len(names)} names")
    column = {name: table[:, k] for k, name in enumerate(names)}
    ids = column.get("id")
    if ids is None or not np.array_equal(np.sort(ids), np.arange(1, len(ids) + 1)):
        raise FormatError(f"{where}: column id must number the atoms 1..{len(rows)}")
    order = np.argsort(ids)
    bounds = item["bounds"]
    sides = bounds[:, 1] - bounds[:, 0]
    if not (sides[0] > 0 and np.all(sides == sides[0])):
        raise FormatError(f"{where}: box bounds {bounds.tolist()} are not a cube")

    def vector(*candidates):
        for x, y, z in candidates:
            if all(c in column for c in (x, y, z)):
                return np.column_stack([column[x], column[y], column[z]])[order]
        return None

    position = vector(("x", "y", "z"), ("xu", "yu", "zu"))
    if position is None:
        raise FormatError(f"{where}: no x y z columns")
    if "radius" in column:
        radius = column["radius"][order]
    elif "diameter" in column:
        radius = 0.5 * column["diameter"][order]
    else:
        raise FormatError(f"{where}: no radius or diameter column")
    return Frame(
        position=position - bounds[:, 0],
        radius=radius,
        box_length=float(sides[0]),
        velocity=vector(("vx", "vy", "vz")),
        force=vector(("fx", "fy", "fz")),
        step=item["step"],
        time_s=item.get("time_s"),
    )


# -- contact list ---------------------------------------------------------------------------
def write_contacts_csv(path, frame: Frame, network: measure.ContactNetwork, law) -> list[Path]:
    """Write the contact list of one packing as CSV and its provenance to ``path + '.json'``.

    Parameters
    ----------
    path : path-like
    frame : Frame
        The packing (for the box and the provenance).
    network : ContactNetwork
        Its contacts, from :func:`dem.measure.contact_network`.
    law : ContactLaw
        The law that gave the forces, recorded in the sidecar.

    Returns
    -------
    list of Path
        The CSV and its sidecar.
    """
    table = pd.DataFrame(
        {
            "i": network.i,
            "j": network.j,
            "overlap_m": network.overlap,
            "effective_radius_m": network.r_eff,
            "normal_force_N": network.normal_force,
            **{
                f"tangential_force_{a}_N": network.tangential_force[:, k]
                for k, a in enumerate("xyz")
            },
            **{f"force_{a}_N": network.force[:, k] for k, a in enumerate("xyz")},
            **{f"branch_{a}_m": network.branch[:, k] for k, a in enumerate("xyz")},
        },
        columns=list(CONTACT_COLUMNS),
    )
    with _replacing(path) as out:
        table.to_csv(out, index=False, float_format="%.17g")
    sidecar = _write_sidecar(
        path,
        {
            "format": "contact list, one row per contact",
            "columns": {k: v for k, v in CONTACT_COLUMNS.items() if v},
            "n_particles": frame.n_particles,
            "n_contacts": network.n_contacts,
            "box_length_m": frame.box_length,
            "step": frame.step,
            "time_s": frame.time_s,
            "contact_law": law.description,
            **frame.provenance,
        },
    )
    return [Path(path), sidecar]


# -- dem export ------------------------------------------------------------------------------
def format_of(output, fmt=None) -> str:
    """The format asked for: ``fmt`` when given, else the one the suffix of ``output`` names."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise FormatError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
        return fmt
    suffix = Path(output).suffix.lower()
    for name, suffixes in FORMATS.items():
        if suffix in suffixes:
            return name
    known = ", ".join(f"{s} ({name})" for name, ss in FORMATS.items() for s in ss)
    raise FormatError(
        f"{output}: cannot tell the format from the suffix {suffix!r} (known: {known}); "
        "give --format"
    )


def export(inputs, output, fmt=None, scene_file=None) -> list[Path]:
    """Write packing or run files to an exchange format; ``dem export`` calls it.

    Parameters
    ----------
    inputs : sequence of path-like
        Packing or run files, one frame each, in the order given (a study's
        ``SERIES/path/step_*.h5`` make a trajectory of its compression).
    output : path-like
        File to write; a sidecar ``output + '.json'`` goes beside dumps and contact lists.
    fmt : {'xyz', 'lammps-dump', 'contacts-csv'}, optional
        Default: from the suffix of ``output`` (:data:`FORMATS`).
    scene_file : path-like, optional
        Scene giving the material and contact law of a minimal packing file (or replacing
        a run file's); the contact list needs one.

    Returns
    -------
    list of Path
        The files written.
    """
    fmt = format_of(output, fmt)
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise FormatError("no packing or run file to export")
    output = Path(output)
    if not output.parent.is_dir():
        raise FormatError(f"{output}: directory {output.parent} does not exist")
    if fmt != "contacts-csv":
        scene = None if scene_file is None else load_scene(scene_file)
        frames = [read_frame(p, scene) for p in inputs]
        if fmt == "xyz":
            return [write_xyz(output, frames)]
        return write_lammps_dump(output, frames)
    if len(inputs) != 1:
        raise FormatError(f"{output}: a contact list holds one packing; {len(inputs)} files given")
    (path,) = inputs
    position, radius, box, extras = io.read_packing(path)
    scene = io.packing_scene(path, extras, scene_file)
    if scene is None:
        raise FormatError(
            f"{path} has no stored scene: give --scene SCENE.toml for the contact law"
        )
    law = scene.contact_law()
    network = measure.contact_network(
        position, radius, box, law, extras.get("spring_pairs"), extras.get("spring")
    )
    return write_contacts_csv(output, read_frame(path, scene if scene_file else None), network, law)


# -- helpers --------------------------------------------------------------------------------
def _columns(frame: Frame, names) -> np.ndarray:
    parts = [getattr(frame, name) for name in names]
    return np.column_stack([p for p in parts if p is not None])


def _same_columns(path, frames):
    frames = list(frames)
    kinds = {fr.dynamic for fr in frames}
    if len(kinds) > 1:
        raise FormatError(
            f"{path}: some inputs are minimal packing files (positions and radii only) and "
            "some run files (with velocities and forces); export them to separate files"
        )
    return frames


@contextlib.contextmanager
def _replacing(path):
    """Write to a temporary name, then rename: a killed export leaves no torn file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", newline="\n") as out:
            yield out
        os.replace(tmp, path)
    except OSError as err:
        raise FormatError(f"{path}: cannot write ({err.strerror or err})") from None
    finally:
        tmp.unlink(missing_ok=True)


def _write_sidecar(path, meta) -> Path:
    sidecar = Path(str(path) + ".json")
    meta = {"file": Path(path).name, **meta, "exported_by": f"dem {__version__}"}
    with _replacing(sidecar) as out:
        json.dump(meta, out, indent=1)
    return sidecar


def _read_lines(path) -> list[str]:
    try:
        return Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise FormatError(f"{path}: cannot read ({err})") from None


def _number(path, line_number, text, kind):
    try:
        return kind(text.strip())
    except ValueError:
        raise FormatError(f"{path}:{line_number}: expected a number, found {text[:40]!r}") from None


__all__ = [
    "Frame",
    "FormatError",
    "CONTACT_COLUMNS",
    "FORMATS",
    "export",
    "format_of",
    "read_frame",
    "read_xyz",
    "write_xyz",
    "read_lammps_dump",
    "write_lammps_dump",
    "write_contacts_csv",
]
