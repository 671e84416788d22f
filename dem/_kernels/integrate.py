"""Velocity-Verlet steps with global viscous damping in an affinely shrinking periodic box.

Order within one step, fixed so that a restart reproduces a run (pitfalls: LAMMPS #2944):
half kick with F(t), drift, affine rescale of all positions to the new box length, neighbour
list check (positions are wrapped into the box only when the list is rebuilt), forces in
the new box, second half kick. Damping -gamma m v acts on the peculiar (non-affine)
velocity, discretised as v <- v (1 - gamma dt/2) + dt/2 F/m, then
v <- (v + dt/2 F/m) / (1 + gamma dt/2): time-reversible when gamma = 0, second order.

To touch each particle's memory as few times as possible, one parallel pass completes the
chunk force buffers, does the closing half kicks (translation and rotation) of a step and,
when another step follows, its opening half kicks, the drift and the largest displacement
since the list was built: two passes over the particles per step, the other being the pair
loop.
"""

import numpy as np
from numba import njit, prange

from .forces import FAST, add_shared, frictional_chunks, frictionless_chunks

CONTINUE = 0
REBUILD = 1


@njit(cache=True, parallel=True, error_model="numpy", fastmath=FAST)
def _close_and_open(
    chunking,
    buffer,
    force,
    velocity,
    position,
    inv_mass,
    dt,
    keep,
    shrink,
    close,
    open_next,
    scale,
    new_box,
    reference_reduced,
    torque_buffer,
    torque,
    angular_velocity,
    inv_inertia,
):
    """Complete the chunk buffers and close the step (half kick) if ``close``; open the next step
    (half kick, drift, affine rescale) if ``open_next``. Rotations are integrated when
    ``angular_velocity`` has rows (frictional scenes) and skipped otherwise.

    ``force`` and ``torque`` are written only when no step opens, i.e. when the caller is
    about to read them; a step that opens without closing reads them. Returns the largest
    displacement (m) since the list was built.
    """
    # The kicks a step skips are multiplications by 1 and additions of 0 * F, exact for
    # finite forces: every combination of close/open runs the same branch-free arithmetic,
    # so that a run resumed between two steps reproduces the uninterrupted one bit for bit.
    bounds, incoming_start, incoming = chunking
    half = 0.5 * dt
    closing = 1.0 if close else 0.0
    opening = 1.0 if open_next else 0.0
    close_factor = shrink if close else 1.0
    open_factor = keep if open_next else 1.0
    n_chunks = bounds.shape[0] - 1
    d2 = np.zeros(n_chunks)
    inv = 1.0 / new_box
    for c in prange(n_chunks):
        lo = np.uint64(bounds[c])
        hi = np.uint64(bounds[c + 1])
        # closing a step completes this chunk's rows of its own buffer; a step that only
        # opens uses the forces that the previous closing (or an evaluation) wrote
        if close:
            add_shared(incoming_start, incoming, buffer, c)
            f = buffer[c]
        else:
            f = force
        if open_next:
            m = 0.0
            for i in range(lo, hi):  # unsigned: no negative-index wraparound
                h = half * inv_mass[i]
                s = 0.0
                for a in range(3):
                    v = _kick(
                        velocity[i, a], h * f[i, a], closing, opening, close_factor, open_factor
                    )
                    velocity[i, a] = v
                    # not wrapped: the neighbour list's image codes hold until the next
                    # build, so the reduced displacement has no periodic jumps to remove
                    x = (position[i, a] + v * dt) * scale
                    position[i, a] = x
                    d = x * inv - reference_reduced[i, a]
                    s += d * d
                m = max(m, s)
            d2[c] = m
        else:
            for i in range(lo, hi):
                h = half * inv_mass[i]
                for a in range(3):
                    velocity[i, a] = _kick(
                        velocity[i, a], h * f[i, a], closing, opening, close_factor, open_factor
                    )
                    force[i, a] = f[i, a]
        if angular_velocity.shape[0] > 0:
            if close:
                add_shared(incoming_start, incoming, torque_buffer, c)
                t = torque_buffer[c]
            else:
                t = torque
            for i in range(lo, hi):
                h = half * inv_inertia[i]
                for a in range(3):
                    w = angular_velocity[i, a]
                    angular_velocity[i, a] = (w + closing * (h * t[i, a])) + opening * (h * t[i, a])
                    if not open_next:
                        torque[i, a] = t[i, a]
    return np.sqrt(d2.max()) * new_box


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _kick(v, dv, closing, opening, close_factor, open_factor):
    """Closing half kick and damping, then opening damping and half kick, of one component."""
    return ((v + closing * dv) * close_factor) * open_factor + opening * dv


@njit(cache=True)
def _stale(displacement, box_length, box_at_build, reach, r_max):
    # A pair left out at build time was at least `reach` = 2 R_max + skin apart; after an
    # affine shrink by box/box_at_build and non-affine moves of at most d each, it is at
    # least reach * ratio - 2 d apart, and must stay beyond contact (2 R_max).
    return 2.0 * displacement >= reach * (box_length / box_at_build) - 2.0 * r_max


@njit(cache=True)
def advance(
    n_steps,
    mid_step,
    position,
    velocity,
    angular_velocity,
    force,
    torque,
    inv_mass,
    inv_inertia,
    radius,
    box_length,
    box_step,
    dt,
    damping,
    neighbours,
    spring,
    reference_reduced,
    box_at_build,
    reach,
    r_max,
    law,
    chunking,
    buffer,
    torque_buffer,
):
    """Advance up to ``n_steps`` steps; return (steps done, box length, status).

    A frictional scene passes angular velocities, torques, springs and a torque buffer; a
    frictionless one passes them with zero rows, and then integrates no rotation and keeps
    no spring. ``force`` (and ``torque``) must hold the current forces on entry, and the
    chunk buffers be zero outside their own rows, as the force kernels with
    :func:`~.forces.reduce_chunks` and this function leave them. Returns early with
    status REBUILD in the middle of a step (after the drift, before the forces) when the
    neighbour list may miss a contact; the caller rebuilds it and calls again with
    ``mid_step=True`` to finish that step.
    """
    frictional = angular_velocity.shape[0] > 0
    keep = 1.0 - 0.5 * damping * dt
    shrink = 1.0 / (1.0 + 0.5 * damping * dt)
    done = 0
    close = False
    while True:
        open_next = done < n_steps and not mid_step
        new_box = box_length + box_step if open_next else box_length
        if close or open_next:
            d = _close_and_open(
                chunking,
                buffer,
                force,
                velocity,
                position,
                inv_mass,
                dt,
                keep,
                shrink,
                close,
                open_next,
                new_box / box_length,
                new_box,
                reference_reduced,
                torque_buffer,
                torque,
                angular_velocity,
                inv_inertia,
            )
            box_length = new_box
            if open_next and _stale(d, box_length, box_at_build, reach, r_max):
                return done, box_length, REBUILD
        if done >= n_steps:
            return done, box_length, CONTINUE
        mid_step = False
        if frictional:
            frictional_chunks(
                position,
                velocity,
                angular_velocity,
                radius,
                box_length,
                neighbours,
                spring,
                dt,
                law,
                chunking,
                buffer,
                torque_buffer,
            )
        else:
            frictionless_chunks(position, radius, box_length, neighbours, law, chunking, buffer)
        close = True
        done += 1
