"""LAMMPS peer harness: run the project's contact laws in LAMMPS.

Used by the benchmarks and the cross-check tests. Everything is in SI units
(LAMMPS ``units si``): lengths in m, masses in kg, densities in kg/m^3, times
in s, forces in N, pressures in Pa.

Contact-law conventions (project, Zhang & Makse 2005)
-----------------------------------------------------
For two spheres of radii R1, R2 at centre distance d,

* R  = 2 R1 R2 / (R1 + R2)            (project's effective radius)
* xi = (R1 + R2 - d) / 2              (half the overlap)
* Hertz:   F_n = (2/3) k_n R^(1/2) xi^(3/2),  k_n = 4 G / (1 - nu)
* Mindlin: dF_t = k_t (R xi)^(1/2) ds,         k_t = 8 G / (2 - nu),
  where 2 s is the relative tangential displacement of the two centres.

LAMMPS ``pair_style gran/hertz/history`` (src/GRANULAR/pair_gran_hertz_history.cpp)
computes, with the full overlap delta = R1 + R2 - d = 2 xi and
Reff = R1 R2 / (R1 + R2) = R / 2,

* F_n = kn * delta * sqrt(delta * Reff)           (``polyhertz = sqrt(delta*Reff)``)
* F_t = kt * sqrt(delta * Reff) * u_t             (u_t: accumulated relative
  tangential displacement of the contact points, ``shear[]``)
* |F_t| <= xmu * |F_n|                            (xmu <= 1e4 is enforced by LAMMPS)

Since sqrt(delta * Reff) = sqrt(R xi), matching gives

* kn = k_n / 3 = 4 G / (3 (1 - nu)),
* kt = k_t / 2 = 4 G / (2 - nu).

The ``power`` law F = K (R xi)^(n-1) xi is tabulated for ``pair_style table
linear`` on a grid uniform in r^2 that coincides exactly with LAMMPS's internal
table, so the only approximation is LAMMPS's linear interpolation of F/r in r^2.
"""

from __future__ import annotations

import functools
import math
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "find_lammps",
    "lammps_version",
    "write_data_file",
    "write_power_table",
    "power_table_grid",
    "hertz_mindlin_lammps_coefficients",
    "granular_pair_coeff",
    "run_lammps",
]

#: Largest ``xmu`` that LAMMPS's granular pair styles accept; used for ``friction=inf``.
LAMMPS_MAX_XMU = 1.0e4

_LOOP_RE = re.compile(
    r"Loop time of\s+(\S+)\s+on\s+(\d+)\s+procs\s+for\s+(\d+)\s+steps\s+with\s+(\d+)\s+atoms"
)
_PRESSURE_TAG = "JAMMING_PRESSURE"
_TABLE_KEYWORD = "JAMMING_POWER"


def find_lammps() -> str | None:
    """Locate the LAMMPS executable.

    Returns
    -------
    str or None
        Absolute path of the executable. If the environment variable
        ``JAMMING_LAMMPS`` is set, it names the executable (a path or a name
        looked up on ``PATH``) and nothing else is tried; set it to an empty
        string to disable LAMMPS. Otherwise ``lmp``, ``lmp_serial``,
        ``lmp_mpi`` are looked up on ``PATH``. ``None`` when nothing is found.
    """
    env = os.environ.get("JAMMING_LAMMPS")
    if env is not None:
        env = env.strip()
        if not env:
            return None
        found = shutil.which(env)
        return os.path.abspath(found) if found else None
    for name in ("lmp", "lmp_serial", "lmp_mpi"):
        found = shutil.which(name)
        if found:
            return os.path.abspath(found)
    return None


@functools.lru_cache(maxsize=None)
def lammps_version(exe: str) -> str:
    """Version string of a LAMMPS executable.

    Parameters
    ----------
    exe : str
        Path of the LAMMPS executable.

    Returns
    -------
    str
        The version as LAMMPS prints it, e.g. ``"29 Sep 2021 - Update 2"``.

    Raises
    ------
    RuntimeError
        If ``exe -h`` fails or prints no recognisable version.
    """
    try:
        proc = subprocess.run(
            [exe, "-h"], capture_output=True, text=True, timeout=60, env=_lammps_env()
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RuntimeError(f"could not run {exe!r} -h: {exc}") from exc
    text = proc.stdout + proc.stderr
    m = re.search(r"Large-scale Atomic/Molecular Massively Parallel Simulator\s*-\s*(.+)", text)
    if m:
        return m.group(1).strip()
    m = re.search(r"LAMMPS\s*\(([^)]+)\)", text)
    if m:
        return m.group(1).strip()
    raise RuntimeError(f"no LAMMPS version found in output of {exe!r} -h:\n{text[-2000:]}")


def _lammps_env() -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _as_arrays(position, radius, box_length, density):
    pos = np.asarray(position, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"position must have shape (N, 3), got {pos.shape}")
    n = pos.shape[0]
    if n == 0:
        raise ValueError("need at least one particle")
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
    rho = np.broadcast_to(np.asarray(density, dtype=np.float64), (n,)).copy()
    box = float(box_length)
    if not (box > 0.0 and math.isfinite(box)):
        raise ValueError(f"box_length must be positive and finite, got {box_length!r}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("position contains non-finite values")
    if not np.all(rad > 0.0):
        raise ValueError("radius must be positive")
    if not np.all(rho > 0.0):
        raise ValueError("density must be positive")
    return pos, rad, box, rho


def _wrap(pos: np.ndarray, box: float) -> np.ndarray:
    w = np.mod(pos, box)
    w[w >= box] = 0.0  # np.mod can round up to exactly box for tiny negatives
    return w


def write_data_file(
    path, position, radius, box_length, density, *, velocity=None, angular_velocity=None
) -> Path:
    """Write a LAMMPS ``atom_style sphere`` data file for a periodic cube.

    Parameters
    ----------
    path : str or path-like
        File to write.
    position : array_like, shape (N, 3)
        Particle centres, m. Wrapped into [0, L) before writing.
    radius : float or array_like, shape (N,)
        Particle radii, m.
    box_length : float
        Edge L of the periodic cube [0, L)^3, m.
    density : float or array_like, shape (N,)
        Material density, kg/m^3 (LAMMPS derives mass = density * 4/3 pi r^3).
    velocity : array_like, shape (N, 3), optional
        Translational velocities, m/s; default zero.
    angular_velocity : array_like, shape (N, 3), optional
        Angular velocities, rad/s; default zero.

    Returns
    -------
    pathlib.Path
        The path written. Atom ID i+1 is input particle i; all atoms have type 1.
        A ``Velocities`` section is written only when a velocity is given.
        Numbers are written with 17 significant digits, so the coordinates
        LAMMPS reads are bit-identical to the wrapped input.
    """
    pos, rad, box, rho = _as_arrays(position, radius, box_length, density)
    pos = _wrap(pos, box)
    n = pos.shape[0]
    path = Path(path)
    lines = [
        "LAMMPS data file written by dem.peers.lammps (units si)",
        "",
        f"{n} atoms",
        "1 atom types",
        "",
        f"0.0 {box!r} xlo xhi",
        f"0.0 {box!r} ylo yhi",
        f"0.0 {box!r} zlo zhi",
        "",
        "Atoms # sphere",
        "",
    ]
    body = np.column_stack([np.arange(1, n + 1), np.ones(n), 2.0 * rad, rho, pos])
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
        np.savetxt(fh, body, fmt=["%d", "%d", "%.17g", "%.17g", "%.17g", "%.17g", "%.17g"])
        if velocity is not None or angular_velocity is not None:
            vel = np.zeros((n, 3)) if velocity is None else np.asarray(velocity, np.float64)
            omg = (
                np.zeros((n, 3))
                if angular_velocity is None
                else np.asarray(angular_velocity, np.float64)
            )
            if vel.shape != (n, 3) or omg.shape != (n, 3):
                raise ValueError("velocity and angular_velocity must have shape (N, 3)")
            fh.write("\nVelocities\n\n")
            np.savetxt(
                fh, np.column_stack([np.arange(1, n + 1), vel, omg]), fmt=["%d"] + ["%.17g"] * 6
            )
    return path


def hertz_mindlin_lammps_coefficients(
    shear_modulus: float, poisson_ratio: float, friction: float
) -> tuple[float, float, float]:
    """LAMMPS ``gran/hertz/history`` coefficients for the project's Hertz-Mindlin law.

    Parameters
    ----------
    shear_modulus : float
        G, Pa.
    poisson_ratio : float
        nu, dimensionless, in (-1, 0.5].
    friction : float
        Coulomb coefficient mu >= 0; ``math.inf`` means no cap and maps to the
        largest value LAMMPS accepts (``LAMMPS_MAX_XMU`` = 1e4).

    Returns
    -------
    kn, kt, xmu : float
        kn = 4G/(3(1-nu)) and kt = 4G/(2-nu), both in Pa (LAMMPS multiplies them
        by sqrt(delta * Reff), delta the full overlap, Reff = R1R2/(R1+R2)), and xmu.
    """
    g = float(shear_modulus)
    nu = float(poisson_ratio)
    mu = float(friction)
    if not g > 0.0:
        raise ValueError("shear_modulus must be positive")
    if not -1.0 < nu <= 0.5:
        raise ValueError("poisson_ratio must be in (-1, 0.5]")
    if math.isnan(mu) or mu < 0.0:
        raise ValueError("friction must be >= 0")
    if math.isinf(mu):
        mu = LAMMPS_MAX_XMU
    elif mu > LAMMPS_MAX_XMU:
        raise ValueError(f"LAMMPS accepts friction <= {LAMMPS_MAX_XMU}; use math.inf for no cap")
    kn = 4.0 * g / (3.0 * (1.0 - nu))
    kt = 4.0 * g / (2.0 - nu)
    return kn, kt, mu


def granular_pair_coeff(shear_modulus: float, poisson_ratio: float, friction: float) -> str:
    """``pair_coeff`` of ``pair_style granular`` for the project's Hertz-Mindlin law.

    Parameters
    ----------
    shear_modulus, poisson_ratio, friction : float
        G (Pa), nu and mu as in :func:`hertz_mindlin_lammps_coefficients` (``math.inf``
        maps to ``LAMMPS_MAX_XMU``); mu = 0 is frictionless.

    Returns
    -------
    str
        ``pair_coeff * * hertz kn 0 tangential mindlin/force kt 0 xmu damping viscoelastic``
        (``tangential linear_nohistory 0 0`` when mu = 0), all damping zero.

    Notes
    -----
    pair granular's ``hertz`` is F_n = kn delta sqrt(delta Reff), as gran/hertz/history.
    ``mindlin/force`` stores the elastic tangential force and adds -kt a du each step
    (a = sqrt(delta Reff) = sqrt(R xi)), capped at xmu F_n: the incremental Mindlin spring
    of paper Eq. 2 that our engine integrates. gran/hertz/history instead stores the slip u
    and returns kt a u, which rescales the whole stored force whenever the overlap changes.
    """
    kn, kt, xmu = hertz_mindlin_lammps_coefficients(shear_modulus, poisson_ratio, friction)
    if xmu > 0.0:
        tangential = f"tangential mindlin/force {kt!r} 0.0 {xmu!r}"
    else:
        tangential = "tangential linear_nohistory 0.0 0.0"
    return f"pair_coeff * * hertz {kn!r} 0.0 {tangential} damping viscoelastic"


def power_table_grid(radius: float, n_points: int, max_overlap: float) -> np.ndarray:
    """Centre distances of the ``pair_style table`` grid (uniform in r^2).

    Parameters
    ----------
    radius : float
        Particle radius (monodisperse), m.
    n_points : int
        Number of table points (>= 2).
    max_overlap : float
        Largest xi / radius covered; the table spans r in [2R - 2 xi_max, 2R].

    Returns
    -------
    numpy.ndarray, shape (n_points,)
        r_i = sqrt(rlo^2 + (rc^2 - rlo^2) i / (n_points - 1)), m, the formula
        LAMMPS itself uses for an ``RSQ`` table.
    """
    rc = 2.0 * radius
    rlo = rc - 2.0 * max_overlap * radius
    i = np.arange(n_points, dtype=np.float64)
    return np.sqrt(rlo * rlo + (rc * rc - rlo * rlo) * i / (n_points - 1))


def write_power_table(
    path,
    radius: float,
    prefactor: float,
    exponent: float,
    *,
    n_points: int = 20000,
    max_overlap: float = 0.25,
) -> tuple[float, float]:
    """Write a ``pair_style table`` file for F = K (R xi)^(n-1) xi, monodisperse.

    Parameters
    ----------
    path : str or path-like
        File to write; the table keyword is ``JAMMING_POWER``.
    radius : float
        Particle radius, m (then R = radius and xi = (2 radius - r)/2).
    prefactor : float
        K, N m^(1-2n).
    exponent : float
        n, dimensionless (> 1 keeps F/r smooth enough to interpolate).
    n_points : int, optional
        Table length N; must equal the N of ``pair_style table linear N``.
    max_overlap : float, optional
        Largest xi / radius the table covers (0 < max_overlap < 1); LAMMPS stops
        with "Pair distance < table inner cutoff" beyond it.

    Returns
    -------
    rlo, rc : float
        Inner and outer (cutoff) centre distance of the table, m.

    Notes
    -----
    Columns are r (m), energy E(r) = 2 K R^(n-1) xi^(n+1) / (n+1) (J; E = 0 at
    contact, -dE/dr = F since dxi/dr = -1/2) and force F (N, positive repulsive).
    The grid is uniform in r^2 with the LAMMPS formula, so LAMMPS uses the file
    values unchanged (no re-splining) and interpolates F/r linearly in r^2.

    Accuracy: the grid step in xi is h ~ max_overlap * R / n_points, and a pair
    force at overlap xi carries a relative interpolation error of about
    n (n - 1) / 8 * (h / xi)^2 (larger only within a few steps of contact).
    Measured with the defaults (h = 1.25e-5 R): 6e-8 of the largest particle
    force for xi up to 0.1 R, but 3e-5 for a packing with xi ~ 1e-3 R; for
    such small overlaps lower ``max_overlap`` or raise ``n_points``.
    """
    if n_points < 2:
        raise ValueError("n_points must be >= 2")
    if not 0.0 < max_overlap < 1.0:
        raise ValueError("max_overlap must be in (0, 1)")
    big_r = float(radius)
    k = float(prefactor)
    n = float(exponent)
    r = power_table_grid(big_r, n_points, max_overlap)
    rc = 2.0 * big_r
    rlo = rc - 2.0 * max_overlap * big_r
    xi = np.maximum((rc - r) / 2.0, 0.0)
    xi[-1] = 0.0
    force = k * big_r ** (n - 1.0) * xi**n
    energy = 2.0 * k * big_r ** (n - 1.0) * xi ** (n + 1.0) / (n + 1.0)
    with open(path, "w") as fh:
        fh.write(f"# F = K (R xi)^(n-1) xi, K = {k!r} N m^(1-2n), n = {n!r}, R = {big_r!r} m\n")
        fh.write(f"{_TABLE_KEYWORD}\n")
        fh.write(f"N {n_points} RSQ {rlo!r} {rc!r}\n\n")
        body = np.column_stack([np.arange(1, n_points + 1), r, energy, force])
        np.savetxt(fh, body, fmt=["%d", "%.17g", "%.17g", "%.17g"])
    return rlo, rc


def _tail(path: Path, n_lines: int = 40) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return f"(no log at {path})"
    return "\n".join(lines[-n_lines:])


def launch(cmd, directory, timeout, log, error=RuntimeError):
    """Run a LAMMPS command line in ``directory``; a timeout or a failed start raises
    ``error`` with the tail of ``log``. Returns the finished process (output captured)."""
    try:
        return subprocess.run(
            cmd, cwd=directory, capture_output=True, text=True, timeout=timeout, env=_lammps_env()
        )
    except subprocess.TimeoutExpired as exc:
        raise error(
            f"LAMMPS timed out after {timeout} s in {directory}: {' '.join(cmd)}\n"
            f"--- log tail ---\n{_tail(log)}"
        ) from exc
    except OSError as exc:
        raise error(f"could not start LAMMPS: {' '.join(cmd)}: {exc}") from exc


def _read_dump(path: Path, n: int, n_values: int) -> np.ndarray:
    """Per-atom values (N, n_values) of a single-frame dump whose first column is the ID."""
    lines = path.read_text().splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.startswith("ITEM: ATOMS")) + 1
    except StopIteration as exc:
        raise RuntimeError(f"no ATOMS section in dump {path}") from exc
    data = np.loadtxt(lines[start : start + n], dtype=np.float64, ndmin=2)
    if data.shape != (n, n_values + 1):
        raise RuntimeError(f"dump {path} has shape {data.shape}, expected ({n}, {n_values + 1})")
    ids = data[:, 0].astype(np.int64)
    if not np.array_equal(np.sort(ids), np.arange(1, n + 1)):
        raise RuntimeError(f"dump {path} does not hold atom IDs 1..{n}")
    values = np.empty((n, n_values))
    values[ids - 1] = data[:, 1:]
    return values


def run_lammps(
    position,
    radius,
    box_length,
    density,
    *,
    law: str,
    n_steps: int,
    time_step: float,
    ranks: int = 1,
    workdir=None,
    dump_forces: bool = False,
    velocity=None,
    angular_velocity=None,
    dump_final: bool = False,
    skin: float | None = None,
    exe: str | None = None,
    timeout: float | None = None,
    pair_style: str = "gran/hertz/history",
    **law_params,
) -> dict:
    """Run a constant-volume NVE simulation of a periodic sphere packing in LAMMPS.

    Particles start with zero translational and angular velocity unless given. With
    ``dump_forces`` a ``run 0`` first records the per-atom forces and the
    virial pressure of the input configuration; then ``run n_steps`` is timed.

    Parameters
    ----------
    position : array_like, shape (N, 3)
        Particle centres, m (wrapped into [0, L)).
    radius : float or array_like, shape (N,)
        Radii, m.
    box_length : float
        Edge L of the periodic cube, m.
    density : float or array_like
        Material density, kg/m^3.
    law : {"hertz_mindlin", "power"}
        ``"hertz_mindlin"``: ``pair_style gran/hertz/history`` with zero damping
        (gamma_n = gamma_t = 0, dampflag 0) and ``fix nve/sphere``; needs
        ``shear_modulus`` (Pa), ``poisson_ratio`` and ``friction`` (``math.inf``:
        no cap, i.e. xmu = 1e4). ``"power"``: frictionless F = K (R xi)^(n-1) xi
        with ``pair_style table linear`` and ``fix nve``; monodisperse only; needs
        ``prefactor`` K (N m^(1-2n)) and ``exponent`` n; optional
        ``table_points`` (default 20000) and ``table_max_overlap`` (largest
        xi/R, default 0.25).
    n_steps : int
        Number of timed MD steps (>= 0).
    time_step : float
        Time step, s.
    ranks : int, optional
        MPI ranks; > 1 runs ``mpirun --allow-run-as-root --oversubscribe -np ranks``.
    workdir : str or path-like, optional
        Directory for the input, data, log and dump files (created; kept).
        By default a temporary directory, removed afterwards.
    dump_forces : bool, optional
        Also return the forces and virial pressure at the input configuration.
    velocity, angular_velocity : array_like, shape (N, 3), optional
        Initial velocities (m/s) and angular velocities (rad/s); default zero.
    dump_final : bool, optional
        Also return the state after the timed run (see Returns).
    skin : float, optional
        Neighbour skin, m; default 0.1 * max radius (the LAMMPS SI default of
        1 mm would be far too large for grains).
    exe : str, optional
        LAMMPS executable; default :func:`find_lammps`.
    timeout : float, optional
        Wall-clock limit for the LAMMPS process, s.
    pair_style : {"gran/hertz/history", "granular"}, optional
        For ``"hertz_mindlin"``: the classic style (the benches' and cross-checks'), or
        ``pair_style granular`` with :func:`granular_pair_coeff`, the style of the decks
        ``dem export-lammps`` writes.
    **law_params
        Parameters of ``law`` (see above).

    Returns
    -------
    dict
        ``loop_time_s`` (s, of the timed run), ``n_steps``, ``n_particles``,
        ``ranks``, ``particle_steps_per_s`` (N * n_steps / loop_time, NaN when
        n_steps = 0), ``lammps_version``, ``command`` (the command line, a
        string); with ``dump_forces`` also ``force`` (N, 3) in N, input order, and
        ``pressure_Pa``, the virial-only pressure (1/3V) sum over pairs
        r_ij . F_ij from ``compute pressure NULL virial``. With ``dump_final``
        also ``final_position`` (m, unwrapped: continuous with ``position``),
        ``final_velocity`` (m/s), ``final_angular_velocity`` (rad/s) and
        ``final_force`` (N), each (N, 3) in input order, and
        ``final_pressure_Pa`` (virial only, Pa), after the last step.

    Raises
    ------
    RuntimeError
        If LAMMPS is missing or fails (the message has the tail of its log).
    ValueError
        On invalid parameters.
    """
    pos, rad, box, rho = _as_arrays(position, radius, box_length, density)
    n = pos.shape[0]
    n_steps = int(n_steps)
    ranks = int(ranks)
    if n_steps < 0:
        raise ValueError("n_steps must be >= 0")
    if ranks < 1:
        raise ValueError("ranks must be >= 1")
    dt = float(time_step)
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError("time_step must be positive")
    if skin is None:
        skin = 0.1 * float(rad.max())
    skin = float(skin)
    if not skin > 0.0:
        raise ValueError("skin must be positive")
    exe = exe or find_lammps()
    if exe is None:
        raise RuntimeError("LAMMPS executable not found (set JAMMING_LAMMPS or put lmp on PATH)")

    params = dict(law_params)

    def take(name, default=None, required=True):
        if name in params:
            return params.pop(name)
        if required:
            raise ValueError(f"law {law!r} needs parameter {name!r}")
        return default

    header = [
        "# written by dem.peers.lammps",
        "units si",
        "dimension 3",
        "boundary p p p",
        "atom_style sphere",
        "read_data data.lmp",
        f"neighbor {skin!r} bin",
        "neigh_modify delay 0 every 1 check yes",
    ]
    if law == "hertz_mindlin":
        material = (take("shear_modulus"), take("poisson_ratio"), take("friction"))
        kn, kt, xmu = hertz_mindlin_lammps_coefficients(*material)
        if pair_style == "gran/hertz/history":
            pair = [
                f"pair_style gran/hertz/history {kn!r} {kt!r} 0.0 0.0 {xmu!r} 0",
                "pair_coeff * *",
            ]
        elif pair_style == "granular":
            pair = ["pair_style granular", granular_pair_coeff(*material)]
        else:
            raise ValueError(
                f"pair_style {pair_style!r}: expected 'gran/hertz/history' or 'granular'"
            )
        physics = ["comm_modify vel yes", *pair, "fix integrate all nve/sphere"]
        table = None
    elif law == "power":
        k = float(take("prefactor"))
        expo = float(take("exponent"))
        n_points = int(take("table_points", 20000, required=False))
        max_overlap = float(take("table_max_overlap", 0.25, required=False))
        r0 = float(rad[0])
        if np.max(np.abs(rad - r0)) > 1e-12 * r0:
            raise ValueError("law 'power' supports monodisperse packings only")
        if not k > 0.0 or not expo > 0.0:
            raise ValueError("prefactor and exponent must be positive")
        table = (r0, k, expo, n_points, max_overlap)
        physics = [
            f"pair_style table linear {n_points}",
            f"pair_coeff 1 1 power.table {_TABLE_KEYWORD}",
            "fix integrate all nve",
        ]
    else:
        raise ValueError(f"unknown law {law!r}; expected 'hertz_mindlin' or 'power'")
    if params:
        raise ValueError(f"unexpected parameters for law {law!r}: {sorted(params)}")

    common = [
        f"timestep {dt!r}",
        "compute p all pressure NULL virial",
        "thermo_style custom step atoms c_p",
        "thermo_modify norm no flush yes",
        f"thermo {max(n_steps, 1)}",
    ]
    script = header + physics + common
    if dump_forces:
        script += [
            "dump fdump all custom 1 forces.dump id fx fy fz",
            'dump_modify fdump sort id format float "%.17g"',
            "run 0",
            f'print "{_PRESSURE_TAG} $(c_p:%.17g)"',
            "undump fdump",
        ]
    if n_steps > 0 or not dump_forces:
        script.append(f"run {n_steps}")
    if dump_final:
        script += [
            "write_dump all custom final.dump id xu yu zu vx vy vz omegax omegay omegaz"
            ' fx fy fz modify sort id format float "%.17g"',
            f'print "{_PRESSURE_TAG}_FINAL $(c_p:%.17g)"',
        ]

    if ranks > 1:
        mpirun = shutil.which("mpirun")
        if mpirun is None:
            raise RuntimeError("ranks > 1 needs mpirun on PATH")
        cmd = [mpirun, "--allow-run-as-root", "--oversubscribe", "-np", str(ranks), exe]
    else:
        cmd = [exe]
    cmd += ["-in", "in.lammps", "-log", "log.lammps", "-screen", "none", "-nocite"]

    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="jamming-lammps-")
        wd = Path(tmp.name)
    else:
        wd = Path(workdir)
        wd.mkdir(parents=True, exist_ok=True)
    try:
        write_data_file(
            wd / "data.lmp",
            pos,
            rad,
            box,
            rho,
            velocity=velocity,
            angular_velocity=angular_velocity,
        )
        if table is not None:
            r0, k, expo, n_points, max_overlap = table
            write_power_table(
                wd / "power.table", r0, k, expo, n_points=n_points, max_overlap=max_overlap
            )
        (wd / "in.lammps").write_text("\n".join(script) + "\n")
        log = wd / "log.lammps"
        proc = launch(cmd, wd, timeout, log)
        text = log.read_text(errors="replace") if log.exists() else ""
        loops = _LOOP_RE.findall(text)
        if proc.returncode != 0 or "ERROR" in text or not loops:
            raise RuntimeError(
                f"LAMMPS failed (exit status {proc.returncode}) in {wd}: {' '.join(cmd)}\n"
                f"--- log tail ---\n{_tail(log)}\n"
                f"--- stderr tail ---\n{proc.stderr[-2000:]}\n"
                f"--- stdout tail ---\n{proc.stdout[-2000:]}"
            )
        loop_time, procs, steps, atoms = loops[-1]
        loop_time = float(loop_time)
        if int(atoms) != n or int(steps) != n_steps or int(procs) != ranks:
            raise RuntimeError(
                f"unexpected LAMMPS loop line {loops[-1]} (expected {ranks} procs, "
                f"{n_steps} steps, {n} atoms; atoms lost?)\n--- log tail ---\n{_tail(log)}"
            )
        rate = n * n_steps / loop_time if n_steps > 0 and loop_time > 0 else float("nan")
        result = {
            "loop_time_s": loop_time,
            "n_steps": n_steps,
            "n_particles": n,
            "ranks": ranks,
            "particle_steps_per_s": rate,
            "lammps_version": lammps_version(exe),
            "command": " ".join(cmd),
        }
        if dump_forces:
            result["force"] = _read_dump(wd / "forces.dump", n, 3)
            m = re.search(rf"^{_PRESSURE_TAG}\s+(\S+)", text, flags=re.M)
            if m is None:
                raise RuntimeError(f"no pressure line in LAMMPS log\n{_tail(log)}")
            result["pressure_Pa"] = float(m.group(1))
        if dump_final:
            final = _read_dump(wd / "final.dump", n, 12)
            # LAMMPS unwraps relative to the wrapped data file; undo our wrapping too
            result["final_position"] = final[:, 0:3] + (pos - _wrap(pos, box))
            result["final_velocity"] = final[:, 3:6]
            result["final_angular_velocity"] = final[:, 6:9]
            result["final_force"] = final[:, 9:12]
            m = re.search(rf"^{_PRESSURE_TAG}_FINAL\s+(\S+)", text, flags=re.M)
            if m is None:
                raise RuntimeError(f"no final pressure line in LAMMPS log\n{_tail(log)}")
            result["final_pressure_Pa"] = float(m.group(1))
        return result
    finally:
        if tmp is not None:
            tmp.cleanup()
