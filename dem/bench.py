"""``dem bench``: particle-steps per second of the force and integration loop.

The packing is a dense frictionless packing (phi ~ 0.64) in mechanical equilibrium, made
once by the engine itself and cached; each law then settles from it and runs with the same
time step rule as a scene.
With ``lammps=True`` the LAMMPS peer runs the same packing, time step and step count in the
same process, so the ratio is measured side by side.

:func:`scene_bench` times a whole scene instead (compression and relaxation), on our engine
and on LAMMPS through the deck of ``dem export-lammps``, at each thread / rank count.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from pathlib import Path

import h5py
import numba
import numpy as np

from . import laws, measure
from ._kernels.neighbours import cell_order, wrap_into_box
from .engine import Engine, State, at_rest
from .host import cpu_model
from .minimise import fire
from .packing import box_length_for, random_gas, volume_fraction

BENCH_LAWS = ("hertz_mindlin", "hertz_mindlin_mu_inf", "frictionless_hertz", "emulsion")
PAPER_LAW = Path(__file__).parent / "data" / "zhang_makse_2005_eq8.json"
TIME_STEP_FRACTION = 0.1
MAX_OVERLAP = 0.1
# Monodisperse spheres compressed this fast jam near 0.64: at 0.65 the packing is jammed
# for every law. Minimised, it stays put, so that the timing is of the contact loop, not of
# neighbour-list rebuilds in a flowing packing (see dense_packing).
BENCH_PHI = 0.65
SETTLE_STEPS = 2000
# unbalanced force ratio of the minimised packing
EQUILIBRIUM_TOLERANCE = 1e-6


def cache_dir() -> Path:
    root = os.environ.get("JAMMING_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "jamming"
    )
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def dense_packing(n, phi=BENCH_PHI, seed=7):
    """Unit-radius positions of a frictionless packing at ``phi`` in mechanical
    equilibrium; cached on disk. Returns ``(position, radius, box)``.

    Made by compressing a random gas at phi = 0.3 with the linear law at 1e-3 diameters
    per step, then minimising its energy by FIRE to an unbalanced force ratio of 1e-6.
    Damping alone leaves a ratio of 4e-2 after 3000 steps, and the frictionless laws then
    flow during the undamped timed runs, rebuilding their lists every ~45 steps while
    Hertz-Mindlin, held by friction, stays put (docs/engine.md).
    """
    path = cache_dir() / f"bench_packing_n{n}_phi{phi:g}_seed{seed}_fire.h5"
    if path.exists():
        with h5py.File(path, "r") as f:
            return f["position"][...], f["radius"][...], float(f.attrs["box_length"])
    radius = np.ones(n)
    position, radius, box = random_gas(radius, 0.3, seed)
    law = laws.linear(1.0 / (4.0 * math.pi), 1.0)
    state = at_rest(position, radius, 1.0, box, False)
    t = law.contact_time(state.mass, state.radius, MAX_OVERLAP)
    engine = Engine(state, law, TIME_STEP_FRACTION * t, 0.5 / t, 0.2)
    target = box_length_for(radius, phi)
    n_compress = math.ceil((box - target) / 2e-3)
    engine.advance(n_compress, (target - box) / n_compress)
    result = fire(engine, EQUILIBRIUM_TOLERANCE)
    if not result.converged:
        warnings.warn(
            f"bench packing N = {n}: FIRE stopped after {result.steps} steps at an unbalanced "
            f"force ratio of {result.unbalanced_force_ratio:.2g} (wanted < "
            f"{EQUILIBRIUM_TOLERANCE:g}); the frictionless laws may flow while timed",
            stacklevel=2,
        )
    wrap_into_box(state.position, state.box_length)
    with h5py.File(path, "w") as f:
        f["position"] = state.position
        f["radius"] = state.radius
        f.attrs["box_length"] = state.box_length
        f.attrs["unbalanced_force_ratio"] = result.unbalanced_force_ratio
        f.attrs["fire_steps"] = result.steps
    return state.position.copy(), state.radius.copy(), state.box_length


def tiling(n, smallest_tile=2000, largest_untiled=20_000):
    """(particles per tile, tiles per side) of the bench packing of ``n`` particles.

    Up to ``largest_untiled`` the packing is made whole; above, it is a packing of
    n / k^3 >= ``smallest_tile`` particles repeated k times along each axis (largest k),
    since compressing and minimising 10^6 particles would take hours here. A tiled
    periodic packing in equilibrium is one, with every contact a copy.
    """
    if n <= largest_untiled:
        return n, 1
    for k in range(int(round((n / smallest_tile) ** (1 / 3))) + 1, 1, -1):
        if n % k**3 == 0 and n // k**3 >= smallest_tile:
            return n // k**3, k
    raise ValueError(
        f"--n {n}: above {largest_untiled} the bench tiles a packing of n / k^3 >= "
        f"{smallest_tile} particles; give n = k^3 m (e.g. 128000, 1000000)"
    )


def tiled(state, k):
    """The settled :class:`State` repeated k x k x k times, renumbered in cell order.

    Velocities, spins, forces, torques and tangential springs are copied with the
    particles; a spring pair (i, j) touching through the periodic image shifted by s boxes
    joins i of tile T to j of tile T - s (mod k). Cell order is what a compressed gas has
    (``packing.random_gas``), so the tiles do not leave neighbours far apart in memory.
    """
    if k == 1:
        return state
    nb, box = state.n_particles, state.box_length
    offsets = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)

    def tile_of(t):
        return (t[..., 0] % k * k + t[..., 1] % k) * k + t[..., 2] % k

    position = (state.position[None] + box * offsets[:, None, :]).reshape(-1, 3)
    order = cell_order(position, k * box, 2.0 * float(state.radius.max()))
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    pairs, spring = state.spring_pairs, state.spring
    if pairs is not None and len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = state.position[i] - state.position[j]
        shift = -np.rint(d / box).astype(np.int64)  # image of j touching i: x_j - shift L
        t = np.arange(k**3)[:, None]
        first = rank[t * nb + i]
        second = rank[tile_of(offsets[:, None, :] - shift[None]) * nb + j]
        swap = first > second  # keep i < j; the spring of (j, i) is minus that of (i, j)
        pairs = np.stack([np.where(swap, second, first), np.where(swap, first, second)], -1)
        spring = np.where(swap[..., None], -1.0, 1.0) * spring[None]
        pairs, spring = pairs.reshape(-1, 2), spring.reshape(-1, 3)

    def copies(a):
        return None if a is None else np.tile(a, (k**3,) + (1,) * (a.ndim - 1))[order]

    return State(
        position=position[order],
        velocity=copies(state.velocity),
        radius=copies(state.radius),
        mass=copies(state.mass),
        box_length=k * box,
        force=copies(state.force),
        angular_velocity=copies(state.angular_velocity),
        torque=copies(state.torque),
        spring_pairs=pairs,
        spring=spring,
    )


def bench_law(name):
    """(law, radius m, density kg/m^3) of the paper's materials for a bench law name."""
    if name == "hertz_mindlin":
        return laws.hertz_mindlin(29e9, 0.2, 0.3), 1e-4, 2000.0
    if name == "hertz_mindlin_mu_inf":  # no Coulomb cap; LAMMPS: xmu = 1e4
        return laws.hertz_mindlin(29e9, 0.2, math.inf), 1e-4, 2000.0
    if name == "frictionless_hertz":
        return laws.hertz_mindlin(29e9, 0.2, 0.0), 1e-4, 2000.0
    if name == "emulsion":
        return laws.emulsion(laws.read_law_file(PAPER_LAW), 9.8e-3, 1e-6), 1e-6, 1000.0
    raise ValueError(f"--law {name!r}: must be one of {', '.join(BENCH_LAWS)}")


def run_bench(
    n=10_000, law_names=BENCH_LAWS, steps=None, threads=(0,), lammps=False, skin=0.1, repeat=3
):
    """Time each law at each thread count on the same packing; JSON-ready figures.

    ``threads`` lists thread counts (0: all cores). With ``lammps`` the peer runs the same
    settled positions and velocities, time step, neighbour skin and steps with as many MPI
    ranks as threads.
    Each side is timed ``repeat`` times and the best run kept: on a shared two-core machine
    single runs scatter by +-5 % and more (by up to 1.7x on a noisy host). Each repeat goes
    round all laws and thread counts on our engine and then on LAMMPS, so that a slow spell
    of the machine falls on all of them alike and the ratios keep.
    """
    n_tile, tiles = tiling(n)
    position1, radius1, box1 = dense_packing(n_tile)
    steps = steps or max(200, int(2e7 / n))
    counts = [t or numba.config.NUMBA_NUM_THREADS for t in threads]
    cases = []
    for name in law_names:
        law, r, density = bench_law(name)
        for count in counts:
            cases.append(
                _settle(name, law, r, density, position1, radius1, box1, count, skin, tiles)
            )
    peer_runs = [[] for _ in cases]
    for _ in range(repeat):
        for case in cases:
            _timed_run(case, steps)
        if lammps:
            for case, runs in zip(cases, peer_runs):
                runs.append(_lammps_run(case, steps))
    results = [_entry(case, steps) for case in cases]
    if lammps:
        for entry, runs in zip(results, peer_runs):
            entry["lammps"] = _lammps_entry(runs, entry)
    out = {"n_particles": n, "threads": counts[0], "cpu_model": cpu_model(), "results": results}
    first = {}
    for e in results:
        first.setdefault(e["law"], e)
    head = first.get("hertz_mindlin", results[0])
    out.update({k: head[k] for k in ("particle_steps_per_s", "contacts_per_particle")})
    for e in results:
        ref = next(
            (h for h in results if h["law"] == "hertz_mindlin" and h["threads"] == e["threads"]),
            None,
        )
        if ref is not None and e is not ref:
            e["over_hertz_mindlin"] = e["particle_steps_per_s"] / ref["particle_steps_per_s"]
    return out


def _settle(name, law, r, density, position1, radius1, box1, threads, skin, tiles=1):
    """The bench packing relaxed under ``law`` (and the kernels compiled), not timed; a
    packing of ``tiles``^3 copies of the settled one if ``tiles`` > 1."""
    state = at_rest(position1 * r, radius1 * r, density, box1 * r, law.frictional)
    t = law.contact_time(state.mass, state.radius, MAX_OVERLAP)
    dt = TIME_STEP_FRACTION * t
    engine = Engine(state, law, dt, 0.5 / t, skin * 2 * r, threads)
    engine.advance(SETTLE_STEPS)
    engine.store_springs()
    network = measure.contact_network(state.position, state.radius, state.box_length, law)
    unbalanced = measure.unbalanced_force_ratio(state.force, network)
    settled = tiled(state.copy(), tiles)
    if tiles > 1:
        engine = Engine(settled.copy(), law, dt, 0.0, skin * 2 * r, threads, compute_forces=False)
    builds = []
    for _ in range(5):
        start = time.perf_counter()
        engine.rebuild()
        builds.append(time.perf_counter() - start)
    return {
        "build_s": min(builds),
        "name": name,
        "law": law,
        "density": density,
        "threads": threads,
        "dt": dt,
        "skin": skin * 2 * r,
        "settled": settled,
        "tiles": tiles,
        "contacts_per_particle": 2.0 * network.n_contacts / network.n_particles,
        "unbalanced_force_ratio": unbalanced,
        "walls": [],
        "rebuilds": [],
    }


def _timed_run(case, steps):
    # every timed run, ours and the peer's, starts from the same settled state, undamped
    law = case["law"]
    state = case["settled"].copy()
    engine = Engine(
        state, law, case["dt"], 0.0, case["skin"], case["threads"], compute_forces=False
    )
    before = engine.n_rebuilds
    start = time.perf_counter()
    engine.advance(steps)
    case["walls"].append(time.perf_counter() - start)
    case["rebuilds"].append(engine.n_rebuilds - before)
    arrays = [
        state.position,
        state.velocity,
        state.force,
        state.radius,
        state.mass,
        engine.inv_mass,
        engine.buffer,
        engine._reference,
    ]
    if law.frictional:
        arrays += [state.angular_velocity, state.torque, engine.torque_buffer, engine.inv_inertia]
    n = state.n_particles
    case["state_bytes"] = sum(a.nbytes for a in arrays) / n
    case["list_bytes"] = (sum(a.nbytes for a in engine._neighbours) + engine._spring.nbytes) / n
    case["entries"] = engine.neighbour_entries / n


def _entry(case, steps):
    settled = case["settled"]
    n = settled.n_particles
    wall = min(case["walls"])
    return {
        "law": case["name"],
        "n_particles": n,
        "steps": steps,
        "wall_s": wall,
        "wall_s_all": case["walls"],
        "threads": case["threads"],
        "particle_steps_per_s": n * steps / wall,
        "contacts_per_particle": case["contacts_per_particle"],
        "tiles_per_side": case["tiles"],
        "neighbour_entries_per_particle": case["entries"],
        "phi": volume_fraction(settled.radius, settled.box_length),
        "time_step_s": case["dt"],
        "skin_m": case["skin"],
        "rebuilds": case["rebuilds"],
        "neighbour_list_build_s": case["build_s"],
        "unbalanced_force_ratio": case["unbalanced_force_ratio"],
        "particle_state_bytes_per_particle": case["state_bytes"],
        "neighbour_list_bytes_per_particle": case["list_bytes"],
    }


def _lammps_run(case, steps):
    """One timed LAMMPS run of a case's settled state (``{"error": ...}`` without lmp)."""
    from .peers import lammps as peer

    if peer.find_lammps() is None:
        return {"error": "lmp not found (apt-get install -y lammps, or set JAMMING_LAMMPS)"}
    law, settled = case["law"], case["settled"]
    if law.frictional:
        kw = {
            "law": "hertz_mindlin",
            "shear_modulus": 29e9,
            "poisson_ratio": 0.2,
            "friction": law.friction,
        }
    else:  # frictionless: LAMMPS tabulates F(r) of the same power law (pair_style table)
        kw = {"law": "power", "prefactor": law.prefactor, "exponent": law.exponent}
    run = peer.run_lammps(
        settled.position,
        settled.radius,
        settled.box_length,
        case["density"],
        n_steps=steps,
        time_step=case["dt"],
        ranks=case["threads"],
        velocity=settled.velocity,
        skin=case["skin"],  # the same neighbour lists on both sides, not LAMMPS' 0.1 R_max
        **kw,
    )
    run["pair_style"] = "gran/hertz/history" if law.frictional else "table"
    return run


def _lammps_entry(runs, entry):
    """The best of a case's LAMMPS runs, and our rate over it."""
    if "error" in runs[0]:
        return runs[0]
    res = max(runs, key=lambda r: r["particle_steps_per_s"])
    return {
        "ranks": entry["threads"],
        "particle_steps_per_s": res["particle_steps_per_s"],
        "loop_time_s": res["loop_time_s"],
        "loop_time_s_all": [r["loop_time_s"] for r in runs],
        "lammps_version": res.get("lammps_version"),
        "pair_style": res["pair_style"],
        "dem_over_lammps": entry["particle_steps_per_s"] / res["particle_steps_per_s"],
    }


def scene_bench(scene_path, counts=(1, 2), lammps=True, workdir=None):
    """Particle-steps per second of a scene's whole protocol on both engines.

    Parameters
    ----------
    scene_path : path-like
        A scene file.
    counts : sequence of int
        Threads of our engine, and MPI ranks of LAMMPS (``mpirun -np``), one row each.
    lammps : bool
        Also run LAMMPS (the deck of ``dem export-lammps``); skipped with a note when lmp
        is missing.
    workdir : path-like, optional
        Where the decks run (default: a temporary directory).

    Returns
    -------
    dict
        ``cpu_model``, ``n_particles`` and ``rows``: per engine and count, the steps run
        (each engine stops its relaxation by its own test, so the counts differ), the wall
        time (s) and particle-steps/s. Our wall time excludes the set-up (the gas, the
        first neighbour list, loading the compiled kernels); LAMMPS' is the whole process
        (start, checkpoints, final dumps) and ``loop_s`` its time inside ``run`` commands.
        ``dem_over_lammps_in_loop``: per count, our rate over LAMMPS' inside its loops.
    """
    import tempfile

    from .peers import lammps as peer
    from .peers.lammps_engine import _read_dump_items, export_deck, run_deck
    from .protocol import Run
    from .scene import load_scene

    scene = load_scene(scene_path)
    n = scene.particles.count
    rows, note = [], None
    tmp = tempfile.TemporaryDirectory(prefix="jamming-bench-") if workdir is None else None
    root = Path(tmp.name if tmp else workdir)
    try:
        for count in counts:
            Run.start(scene, threads=count).engine.advance(1)  # load the compiled kernels
            run = Run.start(scene, threads=count)
            start = time.perf_counter()
            status = run.execute(progress=False)
            wall = time.perf_counter() - start
            rows.append(
                {
                    "engine": "dem",
                    "count": count,
                    "steps": run.state.step,
                    "status": status,
                    "wall_s": wall,
                    "particle_steps_per_s": n * run.state.step / wall,
                    "pressure_Pa": run.summary()["pressure_Pa"],
                }
            )
            if not lammps:
                continue
            if peer.find_lammps() is None:
                note = "lmp not found (apt-get install -y lammps, or set JAMMING_LAMMPS)"
                continue
            deck = export_deck(scene, root / f"ranks{count}")
            record = run_deck(deck.directory, ranks=count)
            steps = _read_dump_items(deck.directory / "final.dump", "ATOMS")[0]
            rows.append(
                {
                    "engine": f"LAMMPS {record['lammps_version']}",
                    "count": count,
                    "steps": steps,
                    "status": record["status"],
                    "wall_s": record["wall_s"],
                    "loop_s": record["loop_s"],
                    "particle_steps_per_s": n * steps / record["wall_s"],
                    "particle_steps_per_s_in_loop": n * steps / record["loop_s"],
                }
            )
    finally:
        if tmp is not None:
            tmp.cleanup()
    ratios = {}
    for count in counts:
        ours = [r for r in rows if r["count"] == count and r["engine"] == "dem"]
        peer = [r for r in rows if r["count"] == count and r["engine"] != "dem"]
        if ours and peer:
            ratios[count] = (
                ours[0]["particle_steps_per_s"] / peer[0]["particle_steps_per_s_in_loop"]
            )
    return {
        "cpu_model": cpu_model(),
        "scene": str(scene_path),
        "n_particles": n,
        "rows": rows,
        "dem_over_lammps_in_loop": ratios,
        "note": note,
    }
