"""Contact forces over the half neighbour list.

Every normal law of the project has the form F_n = K (R xi)^(n-1) xi (Hertz: n = 3/2,
K = (2/3) k_n; emulsion: n from the law file; linear: n = 1), so one kernel serves all,
with the exponent's special cases (1, 3/2) taken without a power at all and the general
case by a tabulated power (vector_math.py).

Arguments travel in three bundles: ``neighbours`` = (start, index, image), the half list in
CSR form with image codes (see ``neighbours.build_half_list``); ``law`` = (K, n, kind,
shear prefactor, mu, power table), :attr:`dem.laws.ContactLaw.kernel_parameters`; ``chunking`` =
(bounds, incoming_start, incoming), the chunk ranges and the rows they share
(``neighbours.shared_rows``).

Parallel scheme: particles are split into fixed chunks; chunk c owns the rows i of its
range and scatters the reaction on j into its own buffer ``buffer[c]``, so no two threads
write the same memory. The buffers are summed in chunk order, which makes the result
identical whatever the number of threads running the chunks (a deterministic mode).
Chunk c zeroes its own rows of ``buffer[c]`` before the pair loop; the rows of later chunks
that it also touches (:func:`~.neighbours.shared_rows`) are added into their owner's buffer
and cleared by :func:`add_shared`, so that every buffer is zero outside its own rows
whenever a pair loop starts.
"""

import numpy as np
from numba import njit, prange

from .neighbours import image_shifts
from .vector_math import FAST, NO_TABLE, power_block

LINEAR = 0
HERTZ = 1
POWER = 2


# Contacts are processed in blocks: a scalar pass over the neighbour entries gathers the
# contacts of a block into contiguous rows (structure of arrays), a branch-free pass over
# the block does the arithmetic, which LLVM vectorises, and a scalar pass scatters the
# forces. The block fits in the L1 cache.
BLOCK = 128
# rows of the block array
(
    DX,
    DY,
    DZ,
    RI,
    RJ,
    NX,
    NY,
    NZ,
    FN,
    ROOT,
    OVERLAP,
    SCRATCH,
    VX,
    VY,
    VZ,
    WIX,
    WIY,
    WIZ,
    WJX,
    WJY,
    WJZ,
    SX,
    SY,
    SZ,
    AI,
    AJ,
) = range(26)
FRICTIONLESS_ROWS = SCRATCH + 1
FRICTIONAL_ROWS = AJ + 1


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _normal_block(block, m, prefactor, power, kind, mantissa):
    """Unit normals n (j to i), F_n and sqrt(R xi) of the m contacts of a block; ``power``
    is the table of (R xi)^(n-1) of a general exponent (``vector_math.power_table``)."""
    dx, dy, dz, ri, rj = block[DX], block[DY], block[DZ], block[RI], block[RJ]
    nx, ny, nz, fn, root = block[NX], block[NY], block[NZ], block[FN], block[ROOT]
    xi = block[OVERLAP]
    for c in range(m):
        r = np.sqrt(dx[c] * dx[c] + dy[c] * dy[c] + dz[c] * dz[c])
        inv_r = 1.0 / r
        nx[c] = dx[c] * inv_r
        ny[c] = dy[c] * inv_r
        nz[c] = dz[c] * inv_r
        rs = ri[c] + rj[c]
        overlap = 0.5 * (rs - r)
        xi[c] = overlap
        root[c] = 2.0 * ri[c] * rj[c] / rs * overlap  # R xi, for now
    if kind == LINEAR:
        for c in range(m):
            fn[c] = prefactor * xi[c]
    elif kind == HERTZ:
        for c in range(m):
            root[c] = np.sqrt(root[c])
            fn[c] = prefactor * root[c] * xi[c]
    else:
        scaled = block[SCRATCH]
        power_block(root, power, scaled, m, mantissa)
        for c in range(m):
            fn[c] = prefactor * scaled[c] * xi[c]


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _tangential_block(block, m, shear_prefactor, friction, dt):
    """Turn, increment and (for finite mu) cap the springs of a block; lever arms R - xi
    (see :func:`frictional_chunks`)."""
    nx, ny, nz, fn, root = block[NX], block[NY], block[NZ], block[FN], block[ROOT]
    vx, vy, vz = block[VX], block[VY], block[VZ]
    wix, wiy, wiz, wjx, wjy, wjz = (
        block[WIX],
        block[WIY],
        block[WIZ],
        block[WJX],
        block[WJY],
        block[WJZ],
    )
    sx, sy, sz, ai, aj = block[SX], block[SY], block[SZ], block[AI], block[AJ]
    ri, rj, xi = block[RI], block[RJ], block[OVERLAP]
    for c in range(m):
        n0 = nx[c]
        n1 = ny[c]
        n2 = nz[c]
        a_i = ri[c] - xi[c]
        a_j = rj[c] - xi[c]
        ai[c] = a_i
        aj[c] = a_j
        wx = a_i * wix[c] + a_j * wjx[c]
        wy = a_i * wiy[c] + a_j * wjy[c]
        wz = a_i * wiz[c] + a_j * wjz[c]
        ux = vx[c] - (wy * n2 - wz * n1)
        uy = vy[c] - (wz * n0 - wx * n2)
        uz = vz[c] - (wx * n1 - wy * n0)
        un = ux * n0 + uy * n1 + uz * n2
        ux -= un * n0
        uy -= un * n1
        uz -= un * n2
        a = sx[c]
        b = sy[c]
        d = sz[c]
        sn = a * n0 + b * n1 + d * n2
        a -= sn * n0
        b -= sn * n1
        d -= sn * n2
        # restore |s| after removing its normal part (pitfalls: LAMMPS PR #4244)
        g = np.sqrt(1.0 + sn * sn / max(a * a + b * b + d * d, 1e-300))
        k = shear_prefactor * root[c] * dt
        sx[c] = a * g + k * ux
        sy[c] = b * g + k * uy
        sz[c] = d * g + k * uz
    if friction < np.inf:
        # Coulomb (Eq. 4); with mu = inf the cap never binds and is not computed
        for c in range(m):
            a = sx[c]
            b = sy[c]
            d = sz[c]
            cap = min(1.0, friction * fn[c] / np.sqrt(max(a * a + b * b + d * d, 1e-300)))
            sx[c] = a * cap
            sy[c] = b * cap
            sz[c] = d * cap


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _zero_rows(buf, lo, hi):
    """Rows [lo, hi) of a chunk's (N, 3) buffer set to zero: the chunk's own rows."""
    for i in range(lo, hi):
        for a in range(3):
            buf[i, a] = 0.0


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _branch(x_i, x_j, shift):
    """x_i - x_j + shift, with the box shift (0 or +-L) taken off the coordinate near L.

    That coordinate lies within a factor 2 of L, so subtracting L is exact (Sterbenz), and
    the difference of the two small numbers that remain is good to eps |x_i - x_j|. Formed
    as (x_i - x_j) + shift it would lose eps L: in a box of 10^3 diameters, 4e-13 R,
    4e-4 of an overlap of 1e-9 R.
    """
    return (x_i + min(shift, 0.0)) - (x_j - max(shift, 0.0))


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _stage_normal(block, slot, position, radius, shifts, i, ri, j, code, pair_i, pair_j):
    """Write the branch vector x_i - x_j (through the periodic image the neighbour list
    recorded) and both radii (R_i = ``ri``) of pair (i, j) into block column ``slot``;
    True if touching.

    Every entry is written and only a contact kept, by the caller advancing its count with
    the result: a third of the entries are not in contact, in no predictable pattern, and a
    branch on it would be mispredicted as often.
    """
    dx = _branch(position[i, 0], position[j, 0], shifts[code, 0])
    dy = _branch(position[i, 1], position[j, 1], shifts[code, 1])
    dz = _branch(position[i, 2], position[j, 2], shifts[code, 2])
    rj = radius[j]
    block[DX, slot] = dx
    block[DY, slot] = dy
    block[DZ, slot] = dz
    block[RI, slot] = ri
    block[RJ, slot] = rj
    pair_i[slot] = i
    pair_j[slot] = j
    return dx * dx + dy * dy + dz * dz < (ri + rj) * (ri + rj)


@njit(cache=True, parallel=True, error_model="numpy", fastmath=FAST)
def frictionless_chunks(position, radius, box_length, neighbours, law, chunking, buffer):
    """Pair forces of each chunk's rows into ``buffer[c]``; sum with :func:`reduce_chunks`."""
    start, index, image = neighbours
    prefactor, kind, power = law[0], law[2], law[5]
    bounds = chunking[0]
    n_chunks = bounds.shape[0] - 1
    shifts = image_shifts(box_length)
    for c in prange(n_chunks):
        buf = buffer[c]
        _zero_rows(buf, bounds[c], bounds[c + 1])
        block = np.empty((FRICTIONLESS_ROWS, BLOCK))
        pair_i = np.empty(BLOCK, np.uint64)
        pair_j = np.empty(BLOCK, np.uint64)
        mantissa = np.empty(BLOCK)
        m = 0
        for i in range(bounds[c], bounds[c + 1]):
            # unsigned indices spare numba's negative-index wraparound on every access
            u = np.uint64(i)
            ri = radius[u]
            for k in range(start[i], start[i + 1]):
                e = np.uint64(k)
                j = index[e]
                slot = np.uint64(m)
                m += _stage_normal(
                    block, slot, position, radius, shifts, u, ri, j, image[e], pair_i, pair_j
                )
                if m == BLOCK:
                    _normal_block(block, m, prefactor, power, kind, mantissa)
                    _scatter_normal(block, m, pair_i, pair_j, buf)
                    m = 0
        if m:
            _normal_block(block, m, prefactor, power, kind, mantissa)
            _scatter_normal(block, m, pair_i, pair_j, buf)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _scatter_normal(block, m, pair_i, pair_j, buf):
    for c in range(m):
        i = pair_i[c]
        j = pair_j[c]
        f = block[FN, c]
        for a in range(3):
            p = f * block[NX + a, c]
            buf[i, a] += p
            buf[j, a] -= p


@njit(cache=True, parallel=True, error_model="numpy", fastmath=FAST)
def frictional_chunks(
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
):
    """Hertz normal force plus the Mindlin tangential spring with Coulomb cap.

    ``spring[k]`` is the elastic tangential force of neighbour entry k (N), the force that
    particle j exerts on i being ``F_n n - spring``. Each step the spring is first turned
    into the current tangent plane at constant magnitude, then incremented by
    ``shear_prefactor * sqrt(R xi) * du``, du the relative tangential slip of the contact
    point over the step (paper Eq. 2 with 2 s = u), then capped at ``friction * F_n``
    (Eq. 4) and stored capped. The lever arms R_i - xi and R_j - xi put the contact point
    at the middle of the overlap, for both particles, so the angular momentum of the
    packing is conserved exactly. A pair that separates forgets its spring.
    """
    start, index, image = neighbours
    prefactor, shear_prefactor, friction = law[0], law[3], law[4]
    bounds = chunking[0]
    n_chunks = bounds.shape[0] - 1
    shifts = image_shifts(box_length)
    for c in prange(n_chunks):
        buf = buffer[c]
        tbuf = torque_buffer[c]
        _zero_rows(buf, bounds[c], bounds[c + 1])
        _zero_rows(tbuf, bounds[c], bounds[c + 1])
        block = np.empty((FRICTIONAL_ROWS, BLOCK))
        pair_i = np.empty(BLOCK, np.uint64)
        pair_j = np.empty(BLOCK, np.uint64)
        entry = np.empty(BLOCK, np.uint64)
        mantissa = np.empty(BLOCK)
        m = 0
        for i in range(bounds[c], bounds[c + 1]):
            # unsigned indices spare numba's negative-index wraparound on every access
            u = np.uint64(i)
            ri = radius[u]
            for k in range(start[i], start[i + 1]):
                e = np.uint64(k)
                j = index[e]
                slot = np.uint64(m)
                touching = _stage_normal(
                    block, slot, position, radius, shifts, u, ri, j, image[e], pair_i, pair_j
                )
                for a in range(3):
                    block[SX + a, slot] = spring[e, a]
                    # a pair that separated forgets its spring; a contact's is rewritten
                    spring[e, a] = 0.0
                entry[slot] = e
                m += touching
                if m == BLOCK:
                    _gather_motion(block, m, pair_i, pair_j, velocity, angular_velocity)
                    _frictional_block(block, m, prefactor, shear_prefactor, friction, dt, mantissa)
                    _scatter_frictional(block, m, pair_i, pair_j, entry, spring, buf, tbuf)
                    m = 0
        if m:
            _gather_motion(block, m, pair_i, pair_j, velocity, angular_velocity)
            _frictional_block(block, m, prefactor, shear_prefactor, friction, dt, mantissa)
            _scatter_frictional(block, m, pair_i, pair_j, entry, spring, buf, tbuf)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _gather_motion(block, m, pair_i, pair_j, velocity, angular_velocity):
    """Relative velocity and both spins of the m contacts of a block.

    Gathered for the contacts only, after the normal staging has dropped the entries not
    in contact (a quarter of them in a dense packing): 5-8 % off the frictional pair loop at
    N = 10^4, against gathering them for every entry.
    """
    for c in range(m):
        i = pair_i[c]
        j = pair_j[c]
        for a in range(3):
            block[VX + a, c] = velocity[i, a] - velocity[j, a]
            block[WIX + a, c] = angular_velocity[i, a]
            block[WJX + a, c] = angular_velocity[j, a]


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _frictional_block(block, m, prefactor, shear_prefactor, friction, dt, mantissa):
    _normal_block(block, m, prefactor, NO_TABLE, HERTZ, mantissa)
    _tangential_block(block, m, shear_prefactor, friction, dt)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _scatter_frictional(block, m, pair_i, pair_j, entry, spring, buf, tbuf):
    for c in range(m):
        i = pair_i[c]
        j = pair_j[c]
        k = entry[c]
        n0 = block[NX, c]
        n1 = block[NY, c]
        n2 = block[NZ, c]
        a = block[SX, c]
        b = block[SY, c]
        d = block[SZ, c]
        spring[k, 0] = a
        spring[k, 1] = b
        spring[k, 2] = d
        fn = block[FN, c]
        px = fn * n0 - a
        py = fn * n1 - b
        pz = fn * n2 - d
        buf[i, 0] += px
        buf[i, 1] += py
        buf[i, 2] += pz
        buf[j, 0] -= px
        buf[j, 1] -= py
        buf[j, 2] -= pz
        # torque on i: (-a_i n) x F = a_i n x s; on j: (a_j n) x (-F) = a_j n x s
        cx = n1 * d - n2 * b
        cy = n2 * a - n0 * d
        cz = n0 * b - n1 * a
        ai = block[AI, c]
        aj = block[AJ, c]
        tbuf[i, 0] += ai * cx
        tbuf[i, 1] += ai * cy
        tbuf[i, 2] += ai * cz
        tbuf[j, 0] += aj * cx
        tbuf[j, 1] += aj * cy
        tbuf[j, 2] += aj * cz


@njit(cache=True)
def frictionless_forces(position, radius, box_length, neighbours, law, chunking, buffer, force):
    """Total contact force on each particle (N), into ``force``."""
    frictionless_chunks(position, radius, box_length, neighbours, law, chunking, buffer)
    reduce_chunks(chunking, buffer, force)


@njit(cache=True)
def frictional_forces(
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
    force,
    torque,
):
    """Forces and torques (N, N m); springs advanced by a slip over ``dt`` (0: evaluation only)."""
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
    reduce_chunks(chunking, buffer, force)
    reduce_chunks(chunking, torque_buffer, torque)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def add_shared(incoming_start, incoming, buffer, c):
    """Complete the rows of chunk c in ``buffer[c]``: add the reactions that earlier chunks
    scattered on them, in chunk order, and clear those for the next pair loop."""
    own = buffer[c]
    for k in range(incoming_start[c], incoming_start[c + 1]):
        i = np.uint64(incoming[k, 0])
        b = np.uint64(incoming[k, 1])
        for a in range(3):
            own[i, a] += buffer[b, i, a]
            buffer[b, i, a] = 0.0


@njit(cache=True, parallel=True)
def reduce_chunks(chunking, buffer, out):
    """Total force (or torque) of every particle into ``out``."""
    bounds, incoming_start, incoming = chunking
    for c in prange(bounds.shape[0] - 1):
        add_shared(incoming_start, incoming, buffer, c)
        for i in range(bounds[c], bounds[c + 1]):
            for a in range(3):
                out[i, a] = buffer[c, i, a]
