"""Cell-list construction of the half Verlet list (pairs i < j) in a periodic cube."""

import numpy as np
from numba import njit, prange


@njit(cache=True)
def _cell_of(x, inv_cell, n_cells):
    c = int(x * inv_cell)
    if c >= n_cells:
        c = n_cells - 1
    elif c < 0:
        c = 0
    return c


@njit(cache=True)
def cell_order(position, box_length, cell_size):
    """Permutation that sorts particles by cell, so that neighbours sit close in memory."""
    n_cells = max(1, int(box_length / cell_size))
    inv = n_cells / box_length
    key = np.empty(position.shape[0], np.int64)
    for i in range(position.shape[0]):
        cx = _cell_of(position[i, 0], inv, n_cells)
        cy = _cell_of(position[i, 1], inv, n_cells)
        cz = _cell_of(position[i, 2], inv, n_cells)
        key[i] = (cz * n_cells + cy) * n_cells + cx
    return np.argsort(key, kind="mergesort")


@njit(cache=True)
def build_half_list(position, radius, box_length, skin, sort_rows=True, parts=1):
    """Pairs i < j with |x_i - x_j| < R_i + R_j + skin under the minimum image.

    Positions must lie in [0, box_length). Returns CSR arrays ``(start, index, image)``:
    the neighbours of i are ``index[start[i]:start[i+1]]``, each row sorted increasingly
    if ``sort_rows`` (so that the tangential springs of two successive lists can be merged
    in one pass: a frictionless scene has none and skips the sort);
    ``image[k]`` codes the periodic image through which the pair touches (see
    :func:`image_shifts`), so that the force loops need no rounding until the next build.
    The rows are found in ``parts`` ranges of particles run in parallel (a few per thread
    balance the load); the list does not depend on it.
    """
    n = position.shape[0]
    r_max = radius.max()
    reach = 2.0 * r_max + skin
    # Cells at least `reach` wide make the 27-cell stencil complete; wider ones only add
    # candidates. At most ~8 N cells: a dense packing has ~0.6 N and is unaffected, while a
    # few particles in a box of 10^3 diameters would otherwise allocate (L / reach)^3 = 7e8
    # cells (5 GB, 25 s for one pair).
    n_cells = min(int(box_length / reach), max(3, int((8.0 * n) ** (1.0 / 3.0))))
    if n_cells < 3:
        # too few cells for a 27-cell stencil without double counting
        return _all_pairs(position, radius, box_length, skin)
    cells = _sort_into_cells(position, radius, n_cells, box_length)
    most = 27 * np.diff(cells[1]).max()  # candidates of one row, at most
    parts = max(1, min(n, parts))
    part = np.linspace(0, n, parts + 1).astype(np.int64)
    # Each part fills its own region of a scratch list, sized from the number of centres
    # within reach at the mean density (the shell of contacts puts a half list well below
    # it); a region that would overflow is reported and the build retried with twice as much.
    per_particle = n / box_length**3 * 4.0 / 3.0 * np.pi * reach**3 + 4.0
    count = np.empty(n, np.int64)
    used = np.empty(parts, np.int64)
    while True:
        region = np.zeros(parts + 1, np.int64)
        for q in range(parts):
            region[q + 1] = region[q] + int(per_particle * (part[q + 1] - part[q])) + most
        scratch_index = np.empty(region[parts], np.uint32)
        scratch_image = np.empty(region[parts], np.uint8)
        if _fill_rows(
            position,
            radius,
            box_length,
            skin,
            sort_rows,
            cells,
            most,
            part,
            region,
            scratch_index,
            scratch_image,
            count,
            used,
        ):
            break
        per_particle *= 2.0
    start = np.zeros(n + 1, np.int64)
    for i in range(n):
        start[i + 1] = start[i] + count[i]
    index = np.empty(start[n], np.uint32)
    image = np.empty(start[n], np.uint8)
    for q in range(parts):
        to = start[part[q]]
        index[to : to + used[q]] = scratch_index[region[q] : region[q] + used[q]]
        image[to : to + used[q]] = scratch_image[region[q] : region[q] + used[q]]
    return start, index, image


@njit(cache=True)
def _all_pairs(position, radius, box_length, skin):
    """The half list by testing every pair, for boxes less than three cells wide."""
    n = position.shape[0]
    inv_box = 1.0 / box_length
    start = np.zeros(n + 1, np.int64)
    cap = 8 * n + 64
    index = np.empty(cap, np.uint32)
    image = np.empty(cap, np.uint8)
    m = 0
    for i in range(n):
        if m + n > cap:
            cap = 2 * cap + n
            index = _grow(index, cap)
            image = _grow(image, cap)
        for j in range(i + 1, n):
            code = _image_if_within(position, radius, i, j, box_length, inv_box, skin)
            if code >= 0:
                index[m] = j
                image[m] = code
                m += 1
        start[i + 1] = m
    return start, index[:m].copy(), image[:m].copy()


@njit(cache=True, parallel=True)
def _fill_rows(
    position,
    radius,
    box_length,
    skin,
    sort_rows,
    cells,
    most,
    part,
    region,
    index,
    image,
    count,
    used,
):
    """Rows of the particles of each part into the part's region; False if one overflowed.

    Writes the entries into the regions of ``index`` and ``image``, the row length of each
    particle into ``count`` and the entries each part wrote into ``used``.
    """
    parts = part.shape[0] - 1
    full = np.zeros(parts, np.bool_)
    for q in prange(parts):
        m = region[q]
        for i in range(part[q], part[q + 1]):
            if m + most > region[q + 1]:
                full[q] = True
                break
            first = m
            m = _row(i, position, radius, box_length, skin, cells, index, image, m)
            count[i] = m - first
            if sort_rows:
                _sort_row(index, image, first, m)
        used[q] = m - region[q]
    return not full.any()


@njit(cache=True)
def _row(i, position, radius, box_length, skin, cells, index, image, m):
    """Neighbours j > i of particle i from the 27 cells around it, written from m on."""
    members, cell_start, cell, packed, n_cells = cells
    xi, yi, zi = position[i, 0], position[i, 1], position[i, 2]
    ri = radius[i] + skin
    cx = cell[i, 0]
    for oz in range(-1, 2):
        cz, sz = _wrap_cell(cell[i, 2] + oz, n_cells)
        for oy in range(-1, 2):
            cy, sy = _wrap_cell(cell[i, 1] + oy, n_cells)
            # The three cells along x are one run of members unless the stencil crosses
            # the x face: then the run of two inner cells plus the wrapped one, whose
            # images are shifted by one box. Long runs mean fewer mispredicted loop
            # exits, the cost of this loop.
            row = (cz * n_cells + cy) * n_cells
            lo = max(cx - 1, 0)
            hi = min(cx + 1, n_cells - 1)
            code = 9 + (sy + 1) * 3 + (sz + 1)
            ys = yi + sy * box_length
            zs = zi + sz * box_length
            m = _scan(
                cell_start[row + lo],
                cell_start[row + hi + 1],
                members,
                packed,
                xi,
                ys,
                zs,
                ri,
                i,
                code,
                index,
                image,
                m,
            )
            if cx == 0 or cx == n_cells - 1:
                sx = 1 if cx == 0 else -1
                far = row + (n_cells - 1 if cx == 0 else 0)
                m = _scan(
                    cell_start[far],
                    cell_start[far + 1],
                    members,
                    packed,
                    xi + sx * box_length,
                    ys,
                    zs,
                    ri,
                    i,
                    code + 9 * sx,
                    index,
                    image,
                    m,
                )
    return m


@njit(cache=True)
def _sort_row(index, image, first, last):
    """Insertion sort of one row by neighbour index (rows hold a few entries)."""
    for a in range(first + 1, last):
        v = index[a]
        w = image[a]
        b = a - 1
        while b >= first and index[b] > v:
            index[b + 1] = index[b]
            image[b + 1] = image[b]
            b -= 1
        index[b + 1] = v
        image[b + 1] = w


@njit(cache=True)
def _scan(first, last, members, packed, xs, ys, zs, ri, i, code, index, image, m):
    """Append the members[first:last] j > i within reach of the image (xs, ys, zs) of i.

    Every candidate is written and kept by advancing m: no unpredictable branch per
    candidate. Returns the new count m.
    """
    # unsigned indices spare numba's negative-index wraparound on every access
    u = np.uint64(m)
    for t in range(first, last):
        s = np.uint64(t)
        j = members[s]
        dx = xs - packed[s, 0]
        dy = ys - packed[s, 1]
        dz = zs - packed[s, 2]
        cut = ri + packed[s, 3]
        index[u] = j
        image[u] = code
        u += np.uint64((j > i) & (dx * dx + dy * dy + dz * dz < cut * cut))
    m = np.int64(u)
    return m


@njit(cache=True)
def _sort_into_cells(position, radius, n_cells, box_length):
    """Counting sort of the particles by cell.

    Returns ``(members, cell_start, cell, packed, n_cells)``: particle indices cell by cell
    (increasing within a cell), the members of cell c being
    ``members[cell_start[c]:cell_start[c+1]]``; the (N, 3) cell coordinates of each
    particle; x, y, z, R of ``members`` in the same order (N, 4), so that a cell's
    candidates are read contiguously; and the number of cells per side.
    """
    n = position.shape[0]
    inv_cell = n_cells / box_length
    total = n_cells * n_cells * n_cells
    cell = np.empty((n, 3), np.int64)
    flat = np.empty(n, np.int64)
    cell_start = np.zeros(total + 1, np.int64)
    for i in range(n):
        for a in range(3):
            cell[i, a] = _cell_of(position[i, a], inv_cell, n_cells)
        flat[i] = (cell[i, 2] * n_cells + cell[i, 1]) * n_cells + cell[i, 0]
        cell_start[flat[i] + 1] += 1
    for c in range(total):
        cell_start[c + 1] += cell_start[c]
    cursor = cell_start[:-1].copy()
    members = np.empty(n, np.int64)
    packed = np.empty((n, 4))
    for i in range(n):
        s = cursor[flat[i]]
        cursor[flat[i]] += 1
        members[s] = i
        for a in range(3):
            packed[s, a] = position[i, a]
        packed[s, 3] = radius[i]
    return members, cell_start, cell, packed, n_cells


@njit(cache=True)
def _wrap_cell(c, n_cells):
    """Cell index wrapped into [0, n_cells), and the box shift (-1, 0, 1) of x_i - x_j."""
    if c < 0:
        return c + n_cells, 1
    if c >= n_cells:
        return c - n_cells, -1
    return c, 0


@njit(cache=True)
def _image_if_within(position, radius, i, j, box_length, inv_box, skin):
    """Image code of the pair if it is within reach, else -1."""
    dx = position[i, 0] - position[j, 0]
    dy = position[i, 1] - position[j, 1]
    dz = position[i, 2] - position[j, 2]
    sx = -np.rint(dx * inv_box)
    sy = -np.rint(dy * inv_box)
    sz = -np.rint(dz * inv_box)
    dx += box_length * sx
    dy += box_length * sy
    dz += box_length * sz
    cut = radius[i] + radius[j] + skin
    if dx * dx + dy * dy + dz * dz >= cut * cut:
        return -1
    return int(sx + 1.0) * 9 + int(sy + 1.0) * 3 + int(sz + 1.0)


@njit(cache=True)
def image_shifts(box_length):
    """(27, 3) shifts (m): x_i - x_j + shifts[image[k]] is the branch vector of entry k."""
    shifts = np.empty((27, 3))
    for code in range(27):
        shifts[code, 0] = (code // 9 - 1) * box_length
        shifts[code, 1] = (code // 3 % 3 - 1) * box_length
        shifts[code, 2] = (code % 3 - 1) * box_length
    return shifts


@njit(cache=True)
def wrap_into_box(position, box_length):
    """Map positions into [0, box_length) in place (the force loops leave them unwrapped)."""
    for i in range(position.shape[0]):
        for a in range(3):
            x = position[i, a]
            x -= box_length * np.floor(x / box_length)
            if x >= box_length:  # x was a tiny negative number: x + L rounds to L
                x -= box_length
            position[i, a] = max(x, 0.0)


@njit(cache=True)
def _grow(a, cap):
    out = np.empty(cap, a.dtype)
    out[: a.shape[0]] = a
    return out


@njit(cache=True)
def carry_springs(old_start, old_index, old_spring, new_start, new_index):
    """Tangential springs of the new list, copied from the old one pair by pair.

    A contact keeps its history across a rebuild (pitfalls: lethe PR #642); pairs new to
    the list start with a zero spring.
    """
    n = new_start.shape[0] - 1
    spring = np.zeros((new_index.shape[0], 3))
    for i in range(n):
        a = old_start[i]
        a_end = old_start[i + 1]
        for k in range(new_start[i], new_start[i + 1]):
            j = new_index[k]
            while a < a_end and old_index[a] < j:
                a += 1
            if a < a_end and old_index[a] == j:
                spring[k, 0] = old_spring[a, 0]
                spring[k, 1] = old_spring[a, 1]
                spring[k, 2] = old_spring[a, 2]
    return spring


@njit(cache=True)
def shared_rows(bounds, start, index):
    """Rows of one chunk that the pairs of an earlier chunk also touch.

    Chunk b scatters the reaction of a pair i < j on j into its own buffer, and j may
    belong to a later chunk c. Returns ``(incoming_start, incoming)``: the entries
    ``incoming[incoming_start[c]:incoming_start[c+1]]`` are the (row j, chunk b) whose
    buffer-b value chunk c must add to its own, sorted by b then j. With particles in
    cell order these are the neighbours across the slab faces, a fraction of the rows.
    """
    n = start.shape[0] - 1
    n_chunks = bounds.shape[0] - 1
    last = np.full(n, -1, np.int64)
    owner = np.empty(n, np.int64)
    for c in range(n_chunks):
        owner[bounds[c] : bounds[c + 1]] = c
    keys = np.empty(index.shape[0], np.int64)
    m = 0
    for b in range(n_chunks):
        for k in range(start[bounds[b]], start[bounds[b + 1]]):
            j = np.int64(index[k])
            if j >= bounds[b + 1] and last[j] != b:
                last[j] = b
                keys[m] = (owner[j] * n_chunks + b) * n + j
                m += 1
    keys = np.sort(keys[:m])
    incoming = np.empty((m, 2), np.int64)
    incoming_start = np.zeros(n_chunks + 1, np.int64)
    for k in range(m):
        incoming[k, 0] = keys[k] % n
        incoming[k, 1] = keys[k] // n % n_chunks
        incoming_start[keys[k] // n // n_chunks + 1] += 1
    for c in range(n_chunks):
        incoming_start[c + 1] += incoming_start[c]
    return incoming_start, incoming
