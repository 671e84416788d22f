"""Measurements on a packing: contact network, stress, pressure, coordination number.

Each function takes plain arrays (or a :class:`ContactNetwork`) and returns numbers in SI
units; the run's time series, ``dem measure`` and the tests all use these same functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._kernels.neighbours import build_half_list, wrap_into_box
from .laws import ContactLaw


@dataclass(frozen=True)
class ContactNetwork:
    """The contacts of a packing (pairs with xi > 0), each listed once with i < j.

    Attributes
    ----------
    i, j : (M,) int
    branch : (M, 3) float
        x_i - x_j under the minimum image (m).
    overlap : (M,) float
        xi = (R_i + R_j - |branch|) / 2 (m).
    r_eff : (M,) float
        R = 2 R_i R_j / (R_i + R_j) (m).
    normal_force : (M,) float
        F_n >= 0 (N), repulsive.
    tangential_force : (M, 3) float
        Tangential force exerted on i by j (N); zeros for frictionless laws.
    n_particles : int
    """

    i: np.ndarray
    j: np.ndarray
    branch: np.ndarray
    overlap: np.ndarray
    r_eff: np.ndarray
    normal_force: np.ndarray
    tangential_force: np.ndarray
    n_particles: int

    @property
    def n_contacts(self) -> int:
        return int(self.i.size)

    @property
    def normal(self) -> np.ndarray:
        """Unit vectors n from j to i, (M, 3)."""
        return self.branch / np.linalg.norm(self.branch, axis=1)[:, None]

    @property
    def force(self) -> np.ndarray:
        """Total force on i from j, F_n n + F_t (N), (M, 3)."""
        return self.normal_force[:, None] * self.normal + self.tangential_force

    @property
    def contacts_per_particle(self) -> np.ndarray:
        """Number of contacts of each particle, (N,)."""
        return np.bincount(np.concatenate([self.i, self.j]), minlength=self.n_particles)


def contact_network(
    position, radius, box_length, law: ContactLaw, spring_pairs=None, spring=None
) -> ContactNetwork:
    """Find the contacts and their forces.

    Parameters
    ----------
    position : (N, 3) float, m
    radius : (N,) float, m
    box_length : float, m
    law : ContactLaw
    spring_pairs, spring : (K, 2) int and (K, 3) float, optional
        Tangential springs by pair (i < j), as the engine stores them (N); the tangential
        force on i is minus the spring. Without them tangential forces are zero.
    """
    position = np.asarray(position, float)
    radius = np.asarray(radius, float)
    position = position.copy()
    wrap_into_box(position, float(box_length))  # the engine's positions may be unwrapped
    start, index, _ = build_half_list(position, radius, float(box_length), 0.0)
    i = np.repeat(np.arange(len(radius)), np.diff(start))
    j = index
    # the box shift is taken off the coordinate near L, exactly, as in the force kernel
    # (forces._branch): (x_i - x_j) + shift would lose eps L to rounding
    shift = -box_length * np.rint((position[i] - position[j]) / box_length)
    branch = (position[i] + np.minimum(shift, 0.0)) - (position[j] - np.maximum(shift, 0.0))
    distance = np.linalg.norm(branch, axis=1)
    overlap = 0.5 * (radius[i] + radius[j] - distance)
    keep = overlap > 0.0
    i, j, branch, overlap = i[keep], j[keep], branch[keep], overlap[keep]
    r_eff = 2.0 * radius[i] * radius[j] / (radius[i] + radius[j])
    tangential = np.zeros_like(branch)
    if spring_pairs is not None and len(spring_pairs):
        n = len(radius)
        keys = np.asarray(spring_pairs[:, 0], np.int64) * n + spring_pairs[:, 1]
        order = np.argsort(keys)
        want = i.astype(np.int64) * n + j
        at = np.clip(np.searchsorted(keys[order], want), 0, len(keys) - 1)
        found = keys[order][at] == want
        tangential[found] = -np.asarray(spring)[order][at[found]]
    return ContactNetwork(
        i, j, branch, overlap, r_eff, law.normal_force(overlap, r_eff), tangential, len(radius)
    )


def stress_tensor(network: ContactNetwork, box_length) -> np.ndarray:
    """sigma_ab = (1/V) sum_k r^k_a F^k_b (Pa), compression positive (paper Sec. III C 1)."""
    return network.branch.T @ network.force / box_length**3


def pressure(network: ContactNetwork, box_length) -> float:
    """Contact pressure, the mean of the diagonal of the stress tensor (Pa)."""
    return float(np.trace(stress_tensor(network, box_length)) / 3.0)


def coordination_number(network: ContactNetwork) -> tuple[float, int]:
    """Z = 2M/N over the contact network, floaters (no contact) excluded; and the floaters.

    Returns ``(Z, n_floaters)``; Z is 0 when every particle floats.
    """
    z = network.contacts_per_particle
    floaters = int(np.count_nonzero(z == 0))
    n = network.n_particles - floaters
    return (2.0 * network.n_contacts / n if n else 0.0), floaters


def rattler_free_coordination_number(network: ContactNetwork, min_contacts=4) -> tuple[float, int]:
    """Z after removing, repeatedly, particles with fewer than ``min_contacts`` contacts.

    ``min_contacts = d + 1 = 4`` is the frictionless convention under which Z_c = 6 at
    jamming (pitfalls: measurement conventions). Returns ``(Z, n_rattlers)``.
    """
    alive = np.ones(network.n_particles, bool)
    live_contact = np.ones(network.n_contacts, bool)
    while True:
        counts = np.bincount(
            np.concatenate([network.i[live_contact], network.j[live_contact]]),
            minlength=network.n_particles,
        )
        drop = alive & (counts < min_contacts)
        if not drop.any():
            break
        alive &= ~drop
        live_contact &= alive[network.i] & alive[network.j]
    n = int(alive.sum())
    return (2.0 * int(live_contact.sum()) / n if n else 0.0), network.n_particles - n


def kinetic_energy(mass, velocity, inertia=None, angular_velocity=None) -> float:
    """Translational plus rotational kinetic energy (J)."""
    e = 0.5 * float(np.sum(mass * np.einsum("ij,ij->i", velocity, velocity)))
    if angular_velocity is not None:
        e += 0.5 * float(
            np.sum(inertia * np.einsum("ij,ij->i", angular_velocity, angular_velocity))
        )
    return e


def elastic_energy(network: ContactNetwork, law: ContactLaw) -> float:
    """Energy stored in the normal springs (J)."""
    return float(np.sum(law.elastic_energy(network.overlap, network.r_eff)))


def tangential_spring_energy(network: ContactNetwork, law: ContactLaw) -> float:
    """Energy stored in the tangential springs (J): sum of |F_t|^2 / (2 k_t).

    The springs hold forces (N); k_t = dF_t/du (N/m) is the law's stiffness per unit
    relative slip u at the contact's current overlap
    (:meth:`~dem.laws.ContactLaw.tangential_stiffness`). 0 for frictionless laws.
    """
    if not law.frictional or network.n_contacts == 0:
        return 0.0
    stiffness = law.tangential_stiffness(network.overlap, network.r_eff)
    squared = np.einsum("ij,ij->i", network.tangential_force, network.tangential_force)
    return float(np.sum(squared / (2.0 * stiffness)))


def unbalanced_force_ratio(net_force, network: ContactNetwork) -> float:
    """Mean |net force| on non-floaters over the mean contact force (YADE's criterion).

    0 for a packing in exact mechanical equilibrium; nan when there are no contacts.
    """
    if network.n_contacts == 0:
        return math.nan
    touching = network.contacts_per_particle > 0
    mean_net = float(np.mean(np.linalg.norm(net_force[touching], axis=1)))
    return mean_net / float(np.mean(np.linalg.norm(network.force, axis=1)))


def unbalanced_torque_ratio(net_torque, network: ContactNetwork, radius) -> float:
    """Mean |net torque| on non-floaters over (mean contact force x mean radius).

    The rotational counterpart of :func:`unbalanced_force_ratio`; nan without contacts.
    """
    if network.n_contacts == 0:
        return math.nan
    touching = network.contacts_per_particle > 0
    mean_net = float(np.mean(np.linalg.norm(net_torque[touching], axis=1)))
    scale = float(np.mean(np.linalg.norm(network.force, axis=1))) * float(np.mean(radius))
    return mean_net / scale


def participation_number(network: ContactNetwork) -> float:
    """Gamma = (M sum q_i^2)^-1 with q_i = f_i / sum f (paper Eq. 11); 1 if homogeneous."""
    f = np.linalg.norm(network.force, axis=1)
    if f.size == 0 or f.sum() == 0.0:
        return math.nan
    q = f / f.sum()
    return float(1.0 / (f.size * np.sum(q * q)))


def plasticity_index(network: ContactNetwork, friction) -> np.ndarray:
    """Sigma = F_t / (mu F_n) per contact (paper Eq. 12), in [0, 1]; empty if mu is 0 or inf."""
    if not (0.0 < friction < math.inf):
        return np.zeros(0)
    ft = np.linalg.norm(network.tangential_force, axis=1)
    return ft / (friction * network.normal_force)


def radial_distribution(position, box_length, r_max, bins=200):
    """g(r) of particle centres in a periodic cube, up to ``r_max`` < L/2 (m).

    Returns ``(r, g)``: bin centres (m) and g normalised by the ideal-gas pair count, so an
    uncorrelated gas has g = 1 (paper Fig. 11 plots it against r / D).
    """
    position = np.asarray(position, float)
    n = len(position)
    if not 0 < r_max < box_length / 2:
        raise ValueError(f"r_max = {r_max:g} m must lie in (0, L/2 = {box_length / 2:g} m)")
    radius = np.full(n, r_max / 2)
    wrapped = position.copy()
    wrap_into_box(wrapped, float(box_length))
    start, index, _ = build_half_list(wrapped, radius, float(box_length), 0.0)
    i = np.repeat(np.arange(n), np.diff(start))
    d = wrapped[i] - wrapped[index]
    d -= box_length * np.rint(d / box_length)
    dist = np.linalg.norm(d, axis=1)
    counts, edges = np.histogram(dist, bins=bins, range=(0.0, r_max))
    shell = 4.0 / 3.0 * math.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    ideal = 0.5 * n * (n - 1) / box_length**3 * shell
    return 0.5 * (edges[1:] + edges[:-1]), counts / ideal


def force_distribution(network: ContactNetwork, bins=40, component="normal"):
    """P(f / <f>) of the normal or tangential force magnitudes (paper Figs. 6, 8, 9).

    Returns ``(x, p)`` with x = f / <f> at bin centres and p a probability density in x.
    """
    f = (
        network.normal_force
        if component == "normal"
        else np.linalg.norm(network.tangential_force, axis=1)
    )
    if f.size == 0 or f.mean() == 0:
        return np.zeros(0), np.zeros(0)
    x = f / f.mean()
    p, edges = np.histogram(x, bins=bins, range=(0.0, max(x.max(), 1e-12)), density=True)
    return 0.5 * (edges[1:] + edges[:-1]), p


def contact_number_distribution(network: ContactNetwork, exclude_floaters=True):
    """Fraction of particles with z = 0, 1, 2, ... contacts (paper Figs. 12, 13)."""
    z = network.contacts_per_particle
    if exclude_floaters:
        z = z[z > 0]
    if z.size == 0:
        return np.zeros(0)
    return np.bincount(z) / z.size
