"""The engine: particle state, neighbour list and the integration loop of one scene.

A frictionless scene stores no tangential springs and integrates no rotations; the
frictional path adds angular velocities, torques and one spring per neighbour entry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from ._kernels import forces as _forces
from ._kernels.integrate import REBUILD, advance
from ._kernels.neighbours import build_half_list, carry_springs, shared_rows, wrap_into_box
from .laws import ContactLaw

# stand-ins for the rotational arrays of a frictionless scene, contiguous like the real
# ones so that the kernels are not compiled a second time for another array layout
_NO_ROWS = np.zeros((0, 3))
_NO_INERTIA = np.zeros(0)
_NO_TORQUE_BUFFER = np.zeros((1, 0, 3))


@dataclass
class State:
    """Everything that evolves in a run, in SI units.

    ``force`` and ``torque`` are those of the current positions: a restart needs them,
    since recomputing them would add one more increment to the tangential springs.
    ``spring_pairs`` / ``spring`` hold the tangential springs keyed by particle pair
    (i < j), the form in which they are checkpointed.
    """

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    box_length: float
    force: np.ndarray
    angular_velocity: np.ndarray | None = None
    torque: np.ndarray | None = None
    spring_pairs: np.ndarray | None = None
    spring: np.ndarray | None = None
    step: int = 0
    stage: str = "compress"
    stage_step: int = 0

    @property
    def n_particles(self) -> int:
        return self.position.shape[0]

    @property
    def inertia(self) -> np.ndarray:
        """Moments of inertia of solid spheres, 2/5 m R^2 (kg m^2)."""
        return 0.4 * self.mass * self.radius**2

    def copy(self) -> "State":
        return State(
            **{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}
        )


def at_rest(position, radius, density, box_length, frictional) -> State:
    """A state with zero velocities (and spins) and forces not yet computed; it holds copies
    of ``position`` and ``radius``, so that running it leaves the caller's arrays alone."""
    mass = density * 4.0 / 3.0 * math.pi * radius**3
    n = len(radius)
    return State(
        position=np.array(position, float, order="C"),
        velocity=np.zeros((n, 3)),
        radius=np.array(radius, float, order="C"),
        mass=mass,
        box_length=float(box_length),
        force=np.zeros((n, 3)),
        angular_velocity=np.zeros((n, 3)) if frictional else None,
        torque=np.zeros((n, 3)) if frictional else None,
    )


@dataclass
class Engine:
    """Integrates one :class:`State` under one :class:`~dem.laws.ContactLaw`.

    Parameters
    ----------
    state : State
        Advanced in place.
    law : ContactLaw
    time_step : float
        dt (s).
    damping_rate : float
        gamma (1/s) of the global damping force -gamma m v.
    skin : float
        Neighbour-list skin (m).
    threads : int
        Threads running the force chunks (0: all cores).
    chunks : int
        Number of chunks the particles are split into (0: one per thread), balanced by
        work at every neighbour-list build. The chunk buffers are summed in a fixed order,
        so results depend on the number of chunks, never on the number of threads
        running them.
    compute_forces : bool
        Evaluate forces (with zero spring increment) at construction; off when the state
        comes from a checkpoint that carries its forces.
    """

    state: State
    law: ContactLaw
    time_step: float
    damping_rate: float
    skin: float
    threads: int = 0
    compute_forces: bool = True
    chunks: int = 0
    n_rebuilds: int = field(default=0, init=False)

    def __post_init__(self):
        s = self.state
        self.threads = self.threads or numba.config.NUMBA_NUM_THREADS
        numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
        n = s.n_particles
        self.chunks = self.chunks or self.threads
        self.bounds = np.linspace(0, n, self.chunks + 1).astype(np.int64)
        self.buffer = np.zeros((self.chunks, n, 3))
        self.inv_mass = 1.0 / s.mass
        self.r_max = float(s.radius.max())
        frictional = self.law.frictional
        if frictional and (s.angular_velocity is None or s.torque is None):
            raise ValueError("a frictional law needs angular velocities and torques in the state")
        self.torque_buffer = np.zeros((self.chunks, n, 3)) if frictional else None
        self.inv_inertia = 1.0 / s.inertia if frictional else None
        # the kernels' bundles (see _kernels/forces.py): the half list (start, index,
        # image) and the chunking (bounds, incoming_start, incoming)
        self._neighbours = (
            np.zeros(n + 1, np.int64),
            np.zeros(0, np.uint32),
            np.zeros(0, np.uint8),
        )
        self._spring = np.zeros((0, 3))
        if frictional and s.spring_pairs is not None and len(s.spring_pairs):
            start, index, order = _csr_from_pairs(s.spring_pairs, n)
            self._neighbours = (start, index, np.zeros(len(index), np.uint8))
            self._spring = np.ascontiguousarray(s.spring[order], float)
        self.rebuild()
        if self.compute_forces:
            self.evaluate_forces()

    @property
    def frictional(self) -> bool:
        return self.law.frictional

    def rebuild(self):
        """Wrap the positions into the box and rebuild the neighbour list, keeping the springs."""
        s = self.state
        wrap_into_box(s.position, s.box_length)
        start, index, image = build_half_list(
            s.position, s.radius, s.box_length, self.skin, self.frictional, 4 * self.threads
        )
        if self.frictional:
            old_start, old_index, _ = self._neighbours
            self._spring = carry_springs(old_start, old_index, self._spring, start, index)
        self._neighbours = (start, index, image)
        bounds = balanced_bounds(start, self.chunks)
        if not np.array_equal(bounds, self.bounds):
            # rows change owner: no buffer may keep values in rows that are no longer its
            # own (the pair loop about to run, or the forces already stored, supersede them)
            self.bounds = bounds
            self.buffer[:] = 0.0
            if self.torque_buffer is not None:
                self.torque_buffer[:] = 0.0
        self._chunking = (self.bounds, *shared_rows(self.bounds, start, index))
        self._reference = s.position / s.box_length
        self._box_at_build = s.box_length
        self.n_rebuilds += 1

    def evaluate_forces(self):
        """Forces (and torques) of the current positions, springs left as they are."""
        s = self.state
        if self.frictional:
            _forces.frictional_forces(
                s.position,
                s.velocity,
                s.angular_velocity,
                s.radius,
                s.box_length,
                self._neighbours,
                self._spring,
                0.0,
                self.law.kernel_parameters,
                self._chunking,
                self.buffer,
                self.torque_buffer,
                s.force,
                s.torque,
            )
        else:
            _forces.frictionless_forces(
                s.position,
                s.radius,
                s.box_length,
                self._neighbours,
                self.law.kernel_parameters,
                self._chunking,
                self.buffer,
                s.force,
            )

    def advance(self, n_steps, box_step=0.0):
        """Advance ``n_steps`` steps, the box side changing by ``box_step`` (m) each step."""
        s, law = self.state, self.law
        reach = 2.0 * self.r_max + self.skin
        if self.frictional:
            w, torque, inv_inertia, torque_buffer = (
                s.angular_velocity,
                s.torque,
                self.inv_inertia,
                self.torque_buffer,
            )
        else:
            w = torque = _NO_ROWS
            inv_inertia, torque_buffer = _NO_INERTIA, _NO_TORQUE_BUFFER
        done_total, mid = 0, False
        while done_total < n_steps:
            done, box, status = advance(
                n_steps - done_total,
                mid,
                s.position,
                s.velocity,
                w,
                s.force,
                torque,
                self.inv_mass,
                inv_inertia,
                s.radius,
                s.box_length,
                box_step,
                self.time_step,
                self.damping_rate,
                self._neighbours,
                self._spring,
                self._reference,
                self._box_at_build,
                reach,
                self.r_max,
                law.kernel_parameters,
                self._chunking,
                self.buffer,
                torque_buffer,
            )
            s.box_length = box
            done_total += done
            mid = status == REBUILD
            if mid:
                self.rebuild()
        s.step += n_steps
        s.stage_step += n_steps

    def springs(self):
        """Nonzero tangential springs as ``(pairs (M, 2) int, spring (M, 3) N)``, i < j."""
        if not self.frictional:
            return np.zeros((0, 2), np.int64), np.zeros((0, 3))
        keep = np.any(self._spring != 0.0, axis=1)
        start, index, _ = self._neighbours
        rows = np.repeat(np.arange(self.state.n_particles), np.diff(start))
        pairs = np.stack([rows, index], axis=1)[keep]
        return pairs, self._spring[keep].copy()

    def store_springs(self):
        """Copy the springs into the state (before a checkpoint or a copy)."""
        self.state.spring_pairs, self.state.spring = self.springs()

    @property
    def neighbour_entries(self) -> int:
        return int(self._neighbours[1].shape[0])


def balanced_bounds(start, chunks, entries_per_particle=1.0):
    """Chunk boundaries that give each chunk the same work: its neighbour entries plus
    ``entries_per_particle`` for the kick and the row of each particle.

    Split by particle count, the first chunk of a cell-ordered packing would hold the
    pairs across both its faces (the middle one and the periodic one, since i < j): 12 %
    more entries than the second at N = 10^4.
    """
    n = len(start) - 1
    work = start + entries_per_particle * np.arange(n + 1)
    targets = work[-1] * np.arange(chunks + 1) / chunks
    bounds = np.searchsorted(work, targets).astype(np.int64)
    bounds[0], bounds[-1] = 0, n
    return bounds


def _csr_from_pairs(pairs, n):
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs = pairs[order]
    start = np.zeros(n + 1, np.int64)
    np.add.at(start, pairs[:, 0] + 1, 1)
    return np.cumsum(start), np.ascontiguousarray(pairs[:, 1], np.uint32), order
