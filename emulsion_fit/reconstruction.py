"""Rendering spheres (and contact facets) into a confocal image model.

One forward model serves the synthesiser, the reconstruction of Fig. 1 and the
background model against which facet brightness is integrated:

    object(x) = I_bg + (I_drop - I_bg) * occ(x) + (I_facet - I_drop) * facet(x)
    image     = voxel average of (object convolved with a Gaussian PSF)

``occ`` is the union of the spheres and ``facet`` the thin bright discs, both rendered with a
partial-volume ramp on a grid ``supersample`` times finer than the voxels along every axis.
Averaging ``supersample`` sub-voxels per axis and the ramp together act as a box of one voxel,
which the analytic annealing model represents as an extra Gaussian variance d^2/12 per axis.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import StackError

#: point samples per axis of a cell that two spheres' surfaces cross (gap and rim of a contact)
_PAIR_SAMPLES = 5


@numba.njit(cache=True)
def _cell_ranges(centres, reach, pad, origin, h, dims):
    """Index range [lo, hi) per axis a of the cells within reach[i] + pad[a] of each centre."""
    n = centres.shape[0]
    lo = np.empty((n, 3), np.int64)
    hi = np.empty((n, 3), np.int64)
    for i in range(n):
        for a in range(3):
            r = reach[i] + pad[a]
            lo[i, a] = max(0, int(np.floor((centres[i, a] - r - origin[a]) / h[a])))
            hi[i, a] = min(dims[a], int(np.ceil((centres[i, a] + r - origin[a]) / h[a])) + 1)
    return lo, hi


@numba.njit(parallel=True, cache=True)
def _union_occupancy(occ, owner, centres, radii, origin, h):
    """Partial-volume occupancy of the union of spheres.

    A cell crossed by one surface gets v = 1/2 - s / w (s the signed distance of its centre,
    w = sum_a |n_a| h_a its width along the normal). A cell crossed by two surfaces (the gap
    beside a contact, the rim of a contact) is point-sampled with both spheres: the larger of
    the two partial volumes alone leaves a dark seam between nearly touching droplets that a
    facet estimator reads as a bright facet (~0.03 um^2 per contact, measured against a
    point-sampled renderer), and their sum double-counts the rim of a deep contact.
    ``owner`` holds the sphere of a cell's first partial volume (-1: none). The z planes run
    in parallel, each visiting the spheres in index order: the result does not depend on the
    number of threads.
    """
    nz, ny, nx = occ.shape
    m = _PAIR_SAMPLES
    lo, hi = _cell_ranges(centres, radii, 2 * h, origin, h, (nz, ny, nx))
    for iz in numba.prange(nz):
        for i in range(radii.shape[0]):
            if iz < lo[i, 0] or iz >= hi[i, 0]:
                continue
            R = radii[i]
            dz = origin[0] + (iz + 0.5) * h[0] - centres[i, 0]
            for iy in range(lo[i, 1], hi[i, 1]):
                dy = origin[1] + (iy + 0.5) * h[1] - centres[i, 1]
                for ix in range(lo[i, 2], hi[i, 2]):
                    if occ[iz, iy, ix] >= 1.0:
                        continue
                    dx = origin[2] + (ix + 0.5) * h[2] - centres[i, 2]
                    r = np.sqrt(dz * dz + dy * dy + dx * dx)
                    if r > 1e-12:
                        ramp = (abs(dz) * h[0] + abs(dy) * h[1] + abs(dx) * h[2]) / r
                    else:
                        ramp = h[0]
                    v = 0.5 - (r - R) / ramp
                    if v <= 0.0:
                        continue
                    if v >= 1.0:
                        occ[iz, iy, ix] = 1.0
                        continue
                    j = owner[iz, iy, ix]
                    if j < 0:
                        occ[iz, iy, ix] = v
                        owner[iz, iy, ix] = i
                        continue
                    # two surfaces cross this cell: the union by point samples
                    inside = 0
                    for kz in range(m):
                        pz = dz + ((kz + 0.5) / m - 0.5) * h[0]
                        qz = pz + centres[i, 0] - centres[j, 0]
                        for ky in range(m):
                            py = dy + ((ky + 0.5) / m - 0.5) * h[1]
                            qy = py + centres[i, 1] - centres[j, 1]
                            for kx in range(m):
                                px = dx + ((kx + 0.5) / m - 0.5) * h[2]
                                qx = px + centres[i, 2] - centres[j, 2]
                                if (
                                    pz * pz + py * py + px * px <= R * R
                                    or qz * qz + qy * qy + qx * qx <= radii[j] * radii[j]
                                ):
                                    inside += 1
                    # a third surface in the same cell (rare): keep the larger estimate
                    occ[iz, iy, ix] = max(occ[iz, iy, ix], inside / (m * m * m))


@numba.njit(cache=True)
def _sheet_fraction(s, wn, half_t):
    """Fraction of a cell centred at s along a normal (extent wn along it) inside the sheet
    |s| < half_t."""
    return max(min(s + wn / 2, half_t) - max(s - wn / 2, -half_t), 0.0) / wn


@numba.njit(parallel=True, cache=True)
def _facet_weights(obj, scale, points, normals, facet_radii, thickness, origin, h, sums, shape):
    """Partial-volume weight w of thin discs (centre p, unit normal n, radius r_f, thickness
    t), the largest where discs overlap: ``obj += scale * w`` (float32) on a grid of
    ``shape``, and sums[i] the summed weight of disc i. An empty ``obj`` (shape (0, 0, 0))
    computes the sums alone. Parallel over z planes, discs in index order within each (the
    result does not depend on the number of threads)."""
    nz, ny, nx = shape
    write = obj.shape[0] > 0
    s32 = np.float32(scale)
    half_t = thickness / 2
    reach = facet_radii + half_t + 2 * (h[0] + h[1] + h[2])
    lo, hi = _cell_ranges(points, reach, np.zeros(3), origin, h, (nz, ny, nx))
    plane_sums = np.zeros((nz, facet_radii.shape[0]))
    for iz in numba.prange(nz):
        plane = np.zeros((ny, nx) if write else (0, 0), np.float32)
        row_lo = np.full(ny, nx, np.int64)
        row_hi = np.zeros(ny, np.int64)
        for i in range(facet_radii.shape[0]):
            rf = facet_radii[i]
            if rf <= 0 or iz < lo[i, 0] or iz >= hi[i, 0]:
                continue
            n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
            wn = abs(n0) * h[0] + abs(n1) * h[1] + abs(n2) * h[2]
            # a cell has weight only if its centre is within half_t + wn / 2 of the mid-plane
            slab = half_t + wn / 2
            dz = origin[0] + (iz + 0.5) * h[0] - points[i, 0]
            for iy in range(lo[i, 1], hi[i, 1]):
                dy = origin[1] + (iy + 0.5) * h[1] - points[i, 1]
                s_row = dz * n0 + dy * n1
                ix_lo, ix_hi = lo[i, 2], hi[i, 2]
                if abs(n2) > 1e-9:
                    # |s_row + dx n2| <= slab for dx in an interval: its cells, one cell wider
                    e1 = (-slab - s_row) / n2
                    e2 = (slab - s_row) / n2
                    x0 = points[i, 2] + min(e1, e2) - origin[2]
                    x1 = points[i, 2] + max(e1, e2) - origin[2]
                    ix_lo = max(ix_lo, int(math.floor(x0 / h[2] - 0.5)) - 1)
                    ix_hi = min(ix_hi, int(math.ceil(x1 / h[2] - 0.5)) + 2)
                elif abs(s_row) >= slab:
                    continue
                for ix in range(ix_lo, ix_hi):
                    dx = origin[2] + (ix + 0.5) * h[2] - points[i, 2]
                    s = dz * n0 + dy * n1 + dx * n2
                    w_normal = _sheet_fraction(s, wn, half_t)
                    if w_normal <= 0:
                        continue
                    qz, qy, qx = dz - s * n0, dy - s * n1, dx - s * n2
                    rho = np.sqrt(qz * qz + qy * qy + qx * qx)
                    if rho > 1e-12:
                        wr = (abs(qz) * h[0] + abs(qy) * h[1] + abs(qx) * h[2]) / rho
                    else:
                        wr = h[2]
                    w_radial = min(1.0, max(0.0, 0.5 - (rho - rf) / wr))
                    w = w_normal * w_radial
                    plane_sums[iz, i] += w
                    if write and w > plane[iy, ix]:
                        plane[iy, ix] = w
                        row_lo[iy] = min(row_lo[iy], ix)
                        row_hi[iy] = max(row_hi[iy], ix + 1)
        if write:
            for iy in range(ny):
                for ix in range(row_lo[iy], row_hi[iy]):
                    obj[iz, iy, ix] += s32 * plane[iy, ix]
    for iz in range(nz):
        for i in range(facet_radii.shape[0]):
            sums[i] += plane_sums[iz, i]


def _fine_grid(shape, voxel_size_um, psf_sigma_um, supersample):
    ss = int(supersample)
    h = np.asarray(voxel_size_um, float) / ss
    # pad by 4 PSF sigmas (whole voxels) so that the blur sees the object beyond the window
    pad_vox = (
        np.ceil(4 * np.asarray(psf_sigma_um, float) / np.asarray(voxel_size_um, float)).astype(int)
        + 1
    )
    fine_shape = tuple(int((n + 2 * p) * ss) for n, p in zip(shape, pad_vox))
    origin = -pad_vox * np.asarray(voxel_size_um, float)
    return h, pad_vox, fine_shape, origin


def sphere_occupancy(centres_um, radii_um, shape, voxel_size_um, supersample=1, origin_um=None):
    """Partial-volume occupancy in [0, 1] of the union of spheres on a grid.

    Parameters
    ----------
    centres_um : ndarray, shape (N, 3)
        (z, y, x) centres, micrometres, in the frame where voxel (0,0,0) spans [0, d).
    radii_um : ndarray, shape (N,)
    shape : tuple of 3 int
        Grid shape (at ``supersample`` times the voxel resolution).
    voxel_size_um : sequence of 3 float
    supersample : int
    origin_um : sequence of 3 float, optional
        Physical position of the grid's low corner (default 0).

    Returns
    -------
    ndarray, float32, shape ``shape``
    """
    h = np.asarray(voxel_size_um, float) / int(supersample)
    origin = np.zeros(3) if origin_um is None else np.asarray(origin_um, float)
    occ = np.zeros(shape, np.float32)
    c = np.ascontiguousarray(centres_um, float).reshape(-1, 3)
    r = np.ascontiguousarray(radii_um, float).reshape(-1)
    if r.size:
        _union_occupancy(occ, np.full(shape, -1, np.int32), c, r, origin, h)
    return occ


def add_facets(
    obj,
    scale,
    points_um,
    normals,
    facet_radii_um,
    thickness_um,
    voxel_size_um,
    supersample=1,
    origin_um=None,
):
    """``obj += scale * w`` (float32 grid), w in [0, 1] the partial-volume weight of thin discs
    (the bright contact facets), the largest where discs overlap. Returns ``obj``."""
    h = np.asarray(voxel_size_um, float) / int(supersample)
    origin = np.zeros(3) if origin_um is None else np.asarray(origin_um, float)
    shape = obj.shape
    p = np.ascontiguousarray(points_um, float).reshape(-1, 3)
    if p.shape[0]:
        n = np.ascontiguousarray(normals, float).reshape(-1, 3)
        r = np.ascontiguousarray(facet_radii_um, float).reshape(-1).copy()
        target = np.pi * r**2 * thickness_um
        # the partial-volume ramp at the rim of a small disc overestimates its volume by ~1 %:
        # rescale each radius once so that the rendered volume is pi r^2 t
        sums = np.zeros(len(r))
        empty = np.zeros((0, 0, 0), np.float32)
        _facet_weights(empty, 0.0, p, n, r, float(thickness_um), origin, h, sums, shape)
        rendered = sums * np.prod(h)
        # only discs entirely inside the grid: a disc cut by the grid edge renders less
        reach = r + thickness_um / 2 + 2 * h.sum()
        top = origin + np.asarray(shape) * h
        whole = np.all((p - reach[:, None] > origin) & (p + reach[:, None] < top), axis=1)
        ok = whole & (rendered > 0) & (target > 0)
        r[ok] *= np.clip(np.sqrt(target[ok] / rendered[ok]), 0.9, 1.1)
        _facet_weights(obj, scale, p, n, r, float(thickness_um), origin, h, np.zeros(len(r)), shape)
    return obj


def facet_weight(
    points_um,
    normals,
    facet_radii_um,
    thickness_um,
    shape,
    voxel_size_um,
    supersample=1,
    origin_um=None,
):
    """Partial-volume weight in [0, 1] of thin discs (the bright contact facets)."""
    return add_facets(
        np.zeros(shape, np.float32),
        1.0,
        points_um,
        normals,
        facet_radii_um,
        thickness_um,
        voxel_size_um,
        supersample,
        origin_um,
    )


def render_image_model(
    shape,
    voxel_size_um,
    psf_sigma_um,
    centres_um,
    radii_um,
    background_grey,
    droplet_grey,
    facet_grey=None,
    facets=None,
    supersample=2,
):
    """Noise-free image model (float32 grey levels) of spheres and facets.

    Parameters
    ----------
    shape : tuple of 3 int
        Voxel grid (z, y, x) of the stack.
    voxel_size_um, psf_sigma_um : sequence of 3 float
    centres_um, radii_um : ndarray
    background_grey, droplet_grey : float
    facet_grey : float, optional
    facets : dict, optional
        ``points_um`` (M, 3), ``normals`` (M, 3), ``radii_um`` (M,), ``thickness_um`` float.
    supersample : int
        Sub-voxels per axis for partial volumes (synthesis: 2; analysis: 1 is enough).

    Returns
    -------
    ndarray, float32, shape ``shape``
    """
    for a in range(3):
        if shape[a] < 1:
            raise StackError(f"render: shape {shape} must be positive")
    h, pad_vox, fine_shape, origin = _fine_grid(shape, voxel_size_um, psf_sigma_um, supersample)
    # the fine grid is ~8x the stack: build the object in place, in float32 throughout
    if np.size(radii_um):
        obj = sphere_occupancy(centres_um, radii_um, fine_shape, voxel_size_um, supersample, origin)
        obj *= np.float32(droplet_grey - background_grey)
        obj += np.float32(background_grey)
    elif background_grey == 0:
        obj = np.zeros(fine_shape, np.float32)  # pages the facets do not touch stay unwritten
    else:
        obj = np.full(fine_shape, background_grey, np.float32)
    if facets is not None and len(facets["radii_um"]):
        add_facets(
            obj,
            facet_grey - droplet_grey,
            facets["points_um"],
            facets["normals"],
            facets["radii_um"],
            facets["thickness_um"],
            voxel_size_um,
            supersample,
            origin,
        )
    obj = _blur_and_bin(obj, np.asarray(psf_sigma_um, float) / h, int(supersample))
    pz, py, px = pad_vox
    return np.ascontiguousarray(
        obj[pz : pz + shape[0], py : py + shape[1], px : px + shape[2]], dtype=np.float32
    )


@numba.njit(parallel=True, cache=True)
def _blur_bin_middle(src, dst, weights, first, step):
    """dst[a, m, b] = sum_k weights[k] src[a, clamp(step m + first + k), b]: a 1-D filter
    along the middle axis with every ``step``-th output kept (edges repeat the last cell)."""
    n_outer, n_in, n_inner = src.shape
    n_out = dst.shape[1]
    for index in numba.prange(n_outer * n_out):
        a = index // n_out
        m = index % n_out
        for k in range(weights.size):
            i = min(max(step * m + first + k, 0), n_in - 1)
            w = np.float32(weights[k])
            for b in range(n_inner):
                dst[a, m, b] += w * src[a, i, b]


@numba.njit(parallel=True, cache=True)
def _blur_bin_last(src, dst, weights, first, step):
    """As :func:`_blur_bin_middle` along the last axis of a 2-D array (rows in parallel)."""
    n_rows, n_in = src.shape
    n_out = dst.shape[1]
    for row in numba.prange(n_rows):
        for m in range(n_out):
            acc = np.float32(0.0)
            for k in range(weights.size):
                i = min(max(step * m + first + k, 0), n_in - 1)
                acc += np.float32(weights[k]) * src[row, i]
            dst[row, m] = acc


def _binned_gaussian(sigma_cells, supersample, truncate=4.0):
    """Weights of a sampled Gaussian (radius ``int(truncate sigma + 1/2)`` cells, normalised,
    as ``scipy.ndimage.gaussian_filter1d``) followed by the mean over ``supersample`` cells,
    and the offset of its first tap."""
    radius = int(truncate * sigma_cells + 0.5)
    x = np.arange(-radius, radius + 1)
    g = np.exp(-0.5 * (x / sigma_cells) ** 2)
    g /= g.sum()
    w = np.zeros(g.size + supersample - 1)
    for s in range(supersample):
        w[s : s + g.size] += g / supersample
    return w, -radius


def _blur_and_bin(fine, sigma_cells, supersample):
    """Gaussian blur (``sigma_cells`` per axis, in fine cells) of a fine grid, then the mean
    over supersample^3 blocks. Both are separable, so each axis is filtered with the Gaussian
    and the box in one pass that keeps every ``supersample``-th cell: the later passes run on
    1/ss and 1/ss^2 of the cells, on all cores (the blur is most of a render's cost)."""
    out = np.ascontiguousarray(fine, np.float32)
    ss = int(supersample)
    for axis in range(3):
        w, first = _binned_gaussian(float(sigma_cells[axis]), ss)
        shape = out.shape
        n = shape[axis] // ss
        binned = np.zeros(shape[:axis] + (n,) + shape[axis + 1 :], np.float32)
        if axis < 2:
            outer, inner = int(np.prod(shape[:axis])), int(np.prod(shape[axis + 1 :]))
            _blur_bin_middle(
                out.reshape(outer, shape[axis], inner),
                binned.reshape(outer, n, inner),
                w,
                first,
                ss,
            )
        else:
            _blur_bin_last(out.reshape(-1, shape[2]), binned.reshape(-1, n), w, first, ss)
        out = binned
    return out


def render_facets(shape, voxel_size_um, psf_sigma_um, points_um, normals, areas_um2, thickness_um):
    """Image model (float32, 0 to 1) of contact facets alone: discs of the given areas.

    Parameters
    ----------
    shape, voxel_size_um, psf_sigma_um
        As for :func:`render_image_model`.
    points_um, normals : ndarray, shape (M, 3)
        Facet centres (um) and unit normals.
    areas_um2 : ndarray, shape (M,)
        Disc areas (um^2); negative ones are drawn as empty.
    thickness_um : float
        Facet thickness (um).
    """
    return render_image_model(
        shape,
        voxel_size_um,
        psf_sigma_um,
        np.zeros((0, 3)),
        np.zeros(0),
        0.0,
        0.0,
        1.0,
        dict(
            points_um=points_um,
            normals=normals,
            radii_um=np.sqrt(np.clip(areas_um2, 0, None) / np.pi),
            thickness_um=thickness_um,
        ),
        supersample=2,
    )


def film_slab_areas_um2(centres_um, radii_um, pairs, thickness_um):
    """Mean cross-section of the film slab between each pair (um^2), and its geometry.

    Between droplets whose free surfaces are the spheres, a film of thickness h is the slab
    |z| < h/2 about the radical plane cut from the spheres' union. The union widens away from
    the plane (rho^2 = r_c^2 + 2 d_1 z - z^2 towards the centre of droplet 1, d_1 from it to
    the plane), so the slab holds pi (r_c^2 + d h / 4 - h^2 / 12) h, d the distance of the
    centres: as thick as the overlap, a third more than the face disc pi r_c^2 h.

    Returns
    -------
    areas_um2, points_um, normals
    """
    from .synth import contact_geometry

    c1, c2 = centres_um[pairs[:, 0]], centres_um[pairs[:, 1]]
    pts, nrm, rc = contact_geometry(c1, c2, radii_um[pairs[:, 0]], radii_um[pairs[:, 1]])
    d = np.linalg.norm(c2 - c1, axis=1)
    h = float(thickness_um)
    return np.pi * np.clip(rc**2 + d * h / 4 - h**2 / 12, 0, None), pts, nrm


def render_film(
    shape, voxel_size_um, psf_sigma_um, centres_um, radii_um, pairs, facet_areas_um2, thickness_um
):
    """Image model (float32, 0 to 1) of the droplet a film of continuous phase takes away.

    The film of ``thickness_um`` is the slab about each pair's radical plane cut from the
    spheres' union (:func:`film_slab_areas_um2`), less the facet disc of ``facet_areas_um2``
    (negative areas: no facet), both drawn as sheets of that thickness. Subtracted from the
    spheres' occupancy it darkens each face outside its facet.
    """
    slab, pts, nrm = film_slab_areas_um2(centres_um, radii_um, pairs, thickness_um)
    args = (shape, voxel_size_um, psf_sigma_um, pts, nrm)
    face = render_facets(*args, slab, thickness_um)
    facet = render_facets(*args, np.clip(facet_areas_um2, 0, None), thickness_um)
    return np.clip(face - facet, 0, None)


def effective_sigma_um(psf_sigma_um, voxel_size_um):
    """PSF plus voxel averaging as one Gaussian: sigma_eff^2 = sigma_psf^2 + d^2 / 12 per axis."""
    return np.sqrt(
        np.asarray(psf_sigma_um, float) ** 2 + np.asarray(voxel_size_um, float) ** 2 / 12
    )


@numba.njit(parallel=True, cache=True)
def _rim_sheet(obj, points, normals, dist1, rad1, dist2, rad2, k, thickness, origin, h):
    """``obj += w``, the volume that contact lines rounded over ``k`` take from both droplets
    of each face, drawn as a sheet of ``thickness`` in the face plane: w = w_normal t / thickness
    with t(rho) = sum over the two droplets of (k / 4) (1 - |sqrt(rho^2 + d^2) - R| / k)^2_+,
    d the distance of the droplet's centre from the plane (see ``packing.rim_volumes``).
    Parallel over z planes; faces are added in index order within each."""
    nz, ny, nx = obj.shape
    half_t = thickness / 2
    reach = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        # t > 0 only where the sphere lies within k of its surface
        q = max((rad1[i] + k) ** 2 - dist1[i] ** 2, (rad2[i] + k) ** 2 - dist2[i] ** 2, 0.0)
        reach[i] = math.sqrt(q) + half_t + 2 * (h[0] + h[1] + h[2])
    lo, hi = _cell_ranges(points, reach, np.zeros(3), origin, h, (nz, ny, nx))
    for iz in numba.prange(nz):
        for i in range(points.shape[0]):
            if iz < lo[i, 0] or iz >= hi[i, 0]:
                continue
            n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
            wn = abs(n0) * h[0] + abs(n1) * h[1] + abs(n2) * h[2]
            dz = origin[0] + (iz + 0.5) * h[0] - points[i, 0]
            for iy in range(lo[i, 1], hi[i, 1]):
                dy = origin[1] + (iy + 0.5) * h[1] - points[i, 1]
                for ix in range(lo[i, 2], hi[i, 2]):
                    dx = origin[2] + (ix + 0.5) * h[2] - points[i, 2]
                    s = dz * n0 + dy * n1 + dx * n2
                    w_normal = _sheet_fraction(s, wn, half_t)
                    if w_normal <= 0:
                        continue
                    rho2 = dz * dz + dy * dy + dx * dx - s * s
                    t = 0.0
                    u = 1.0 - abs(math.sqrt(rho2 + dist1[i] ** 2) - rad1[i]) / k
                    if u > 0:
                        t += 0.25 * k * u * u
                    u = 1.0 - abs(math.sqrt(rho2 + dist2[i] ** 2) - rad2[i]) / k
                    if u > 0:
                        t += 0.25 * k * u * u
                    if t > 0:
                        obj[iz, iy, ix] += np.float32(w_normal * t / thickness)


def render_rim(shape, voxel_size_um, psf_sigma_um, centres_um, radii_um, pairs, rounding_um):
    """Image model (float32, droplet occupancy >= 0) of what contact lines rounded over
    ``rounding_um`` take from the sphere union.

    Where a droplet's face meets its free surface the union has a sharp crease. A droplet whose
    surface leaves the flat film smoothly (the smooth maximum of its distances to the sphere
    and to the plane, over a width k) lacks a band of depth <= k / 4 about the contact line, as
    wide as k R / r_c on the plane's side and on the sphere's: a volume of pi k^2 R / 3 per
    droplet and face, whatever the face's size (``packing.rim_volumes``). At the blur's scale
    that band is a sheet in the face plane, drawn here and blurred like the facets. Subtract it
    (times the droplet contrast) from the sphere model.

    Parameters
    ----------
    shape, voxel_size_um, psf_sigma_um
        As for :func:`render_image_model`.
    centres_um : ndarray, shape (N, 3)
    radii_um : ndarray, shape (N,)
    pairs : ndarray, shape (P, 2), int
        The overlapping pairs (faces).
    rounding_um : float
        Width k of the rounding (um).
    """
    from .synth import contact_geometry

    h, pad_vox, fine_shape, origin = _fine_grid(shape, voxel_size_um, psf_sigma_um, 2)
    obj = np.zeros(fine_shape, np.float32)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    if len(pairs) and rounding_um > 0:
        c1, c2 = centres_um[pairs[:, 0]], centres_um[pairs[:, 1]]
        r1, r2 = radii_um[pairs[:, 0]], radii_um[pairs[:, 1]]
        points, normals, _ = contact_geometry(c1, c2, r1, r2)
        d = np.linalg.norm(c2 - c1, axis=1)
        d1 = (d**2 + r1**2 - r2**2) / (2 * d)
        # two fine cells: every cell the sheet crosses gets its share along the normal
        thickness = 2 * float(np.max(h))
        _rim_sheet(
            obj,
            np.ascontiguousarray(points),
            np.ascontiguousarray(normals),
            d1,
            np.ascontiguousarray(r1, float),
            d - d1,
            np.ascontiguousarray(r2, float),
            float(rounding_um),
            thickness,
            origin,
            h,
        )
    obj = _blur_and_bin(obj, np.asarray(psf_sigma_um, float) / h, 2)
    pz, py, px = pad_vox
    return np.ascontiguousarray(
        obj[pz : pz + shape[0], py : py + shape[1], px : px + shape[2]], dtype=np.float32
    )
