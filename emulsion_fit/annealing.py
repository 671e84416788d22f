"""Monte Carlo annealing of all droplet centres and radii against the stack (paper Sec. II B).

Image model (analytic, local). A sphere of radius R blurred by a Gaussian of width s has the
closed form (isotropic case)

    occ(r) = Phi((R - r)/s) - Phi((-R - r)/s)
             - s / (r sqrt(2 pi)) [exp(-(r - R)^2 / 2 s^2) - exp(-(r + R)^2 / 2 s^2)],

which includes the inward shift ~ s^2/R of the half-level contour by curvature. For the
anisotropic PSF we use s = s_n, the effective sigma along the radial direction n,
s_n^2 = sum_a n_a^2 (sigma_psf,a^2 + d_a^2/12) (PSF plus voxel averaging), and in the
curvature term s^2 -> half the tangential variance, (tr Sigma - s_n^2)/2, which is what
the mean curvature of the surface couples to (it reduces to s^2 for an isotropic PSF). The union of
droplets is modelled by the clipped sum min(1, sum_i occ_i): exact deep inside and far
outside, and in the thin gap next to a contact closer to the blurred union than the
product form 1 - prod(1 - occ_i). The model image is I_bg + (I_drop - I_bg) min(1, S).

Cost. C = sum_voxels w (I - model)^2 / (2 sigma_noise^2), with w = 0 on voxels brighter than
the droplets (facets, which the sphere model does not contain) and on saturated voxels.
A move of droplet i changes occ_i only inside its bounding box, so the kernel updates the
stored sum S and the cost over those voxels only (the PERI pattern), keeping a sweep over a few
hundred droplets at a fraction of a second.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import ndimage

from . import StackError
from .reconstruction import effective_sigma_um

#: occupancy is exactly 1 (0) deeper than CUT sigmas inside (outside) the sphere surface
CUT = 4.5


@numba.njit(cache=True, inline="always")
def _occ(dz, dy, dx, R, s2z, s2y, s2x):
    r2 = dz * dz + dy * dy + dx * dx
    r = math.sqrt(r2)
    if r < 1e-6:
        r = 1e-6
    if r2 > 1e-12:
        inv = 1.0 / r2
        sn2 = (dz * dz * s2z + dy * dy * s2y + dx * dx * s2x) * inv
        sn4 = (dz * dz * s2z * s2z + dy * dy * s2y * s2y + dx * dx * s2x * s2x) * inv
        # the curved surface seen through the tangential blur spreads the edge along n by
        # var(|t|^2 / 2R) = tr(Sigma_t^2) / (2 R^2), Sigma_t the tangential covariance
        t4 = s2z * s2z + s2y * s2y + s2x * s2x - 2.0 * sn4 + sn2 * sn2
        s = math.sqrt(sn2 + t4 / (2.0 * R * R))
    else:
        sn2 = (s2z + s2y + s2x) / 3
        s = math.sqrt(sn2)
    u = (r - R) / s
    if u < -CUT:
        return 1.0
    if u > CUT:
        return 0.0
    v = (r + R) / s
    inv_sqrt2 = 0.7071067811865476
    val = 0.5 * math.erfc(u * inv_sqrt2) - 0.5 * math.erfc(v * inv_sqrt2)
    # curvature term: tangential PSF variance (trace minus normal) over 2 r, see module notes
    tang = 0.5 * (s2z + s2y + s2x - sn2)
    val -= tang / (s * r * 2.5066282746310002) * (math.exp(-0.5 * u * u) - math.exp(-0.5 * v * v))
    if val < 0.0:
        return 0.0
    if val > 1.0:
        return 1.0
    return val


@numba.njit(cache=True)
def _bbox(cz, cy, cx, reach, vox, shape, lo, hi):
    """Voxel index range [lo, hi) per axis of the voxels whose centres lie within ``reach[a]``
    (um) of (cz, cy, cx) along each axis a."""
    c = (cz, cy, cx)
    for a in range(3):
        lo[a] = max(0, int(math.floor((c[a] - reach[a]) / vox[a] - 0.5)))
        hi[a] = min(shape[a], int(math.ceil((c[a] + reach[a]) / vox[a] + 0.5)) + 1)


#: directions sampled per quarter circle by :func:`_support`
_SUPPORT_SAMPLES = 256


@numba.njit(cache=True)
def _support(R, s2, pad):
    """Half-widths (um) per axis of the region where :func:`_occ` of a droplet of radius R
    can be non-zero, plus ``pad``.

    occ = 0 where r > R + CUT s(n), s(n)^2 = n.Sigma.n + t4 / 2R^2 <= n.Sigma.n + tr(Sigma^2)
    / 2R^2. Along axis a the region reaches max_n (R + CUT s(n)) |n_a|, the maximum taken
    with the rest of n on the widest other axis; it is found on a grid of directions, plus
    the grid's largest possible miss (slope times half a step). With a PSF elongated along
    z this box holds about half the voxels of the cube R + CUT sigma_max; unlike that cube it
    also holds the wide tails of a droplet shrunk towards r_min (the curvature term).
    """
    c = (s2[0] * s2[0] + s2[1] * s2[1] + s2[2] * s2[2]) / (2.0 * R * R)
    out = np.empty(3)
    step = 0.5 * math.pi / _SUPPORT_SAMPLES
    for a in range(3):
        sa2 = s2[a]
        sb2 = 0.0
        for b in range(3):
            if b != a and s2[b] > sb2:
                sb2 = s2[b]
        best = 0.0
        for k in range(_SUPPORT_SAMPLES + 1):
            t = k * step
            ct = math.cos(t)
            st = math.sin(t)
            best = max(best, (R + CUT * math.sqrt(sa2 * ct * ct + sb2 * st * st + c)) * ct)
        # |d/dt (A(t) cos t)| <= A_max + |A'| <= R + CUT (s_max + |sb2 - sa2| / (2 s_min))
        s_lo = math.sqrt(min(sa2, sb2) + c)
        slope = R + CUT * (math.sqrt(max(sa2, sb2) + c) + abs(sb2 - sa2) / (2.0 * s_lo))
        out[a] = best + 0.5 * step * slope + pad
    return out


@numba.njit(parallel=True, cache=True)
def _add_spheres(S, params, s2, vox, sign):
    """S += sign * occ of every droplet. Parallel over z planes, droplets in index order within
    each, so that the sums do not depend on the number of threads."""
    shape = S.shape
    n = params.shape[0]
    lo = np.empty((n, 3), np.int64)
    hi = np.empty((n, 3), np.int64)
    for i in range(n):
        reach = _support(params[i, 3], s2, 0.0)
        _bbox(params[i, 0], params[i, 1], params[i, 2], reach, vox, shape, lo[i], hi[i])
    for iz in numba.prange(shape[0]):
        for i in range(n):
            if iz < lo[i, 0] or iz >= hi[i, 0]:
                continue
            cz, cy, cx, R = params[i, 0], params[i, 1], params[i, 2], params[i, 3]
            dz = (iz + 0.5) * vox[0] - cz
            for iy in range(lo[i, 1], hi[i, 1]):
                dy = (iy + 0.5) * vox[1] - cy
                for ix in range(lo[i, 2], hi[i, 2]):
                    dx = (ix + 0.5) * vox[2] - cx
                    S[iz, iy, ix] += sign * _occ(dz, dy, dx, R, s2[0], s2[1], s2[2])


@numba.njit(cache=True)
def _cost(S, image, weight, bg, contrast):
    c = 0.0
    nz, ny, nx = S.shape
    for iz in range(nz):
        for iy in range(ny):
            for ix in range(nx):
                if weight[iz, iy, ix]:
                    m = S[iz, iy, ix]
                    if m > 1.0:
                        m = 1.0
                    r = image[iz, iy, ix] - bg - contrast * m
                    c += r * r
    return c


@numba.njit(cache=True)
def _box_occupancy(p, s2, vox, lo, hi, out):
    """occ of droplet p = (z, y, x, R) at the voxels of the box [lo, hi), C order, into out."""
    k = 0
    for iz in range(lo[0], hi[0]):
        zc = (iz + 0.5) * vox[0]
        for iy in range(lo[1], hi[1]):
            yc = (iy + 0.5) * vox[1]
            for ix in range(lo[2], hi[2]):
                xc = (ix + 0.5) * vox[2]
                out[k] = _occ(zc - p[0], yc - p[1], xc - p[2], p[3], s2[0], s2[1], s2[2])
                k += 1


@numba.njit(parallel=True, cache=True)
def _own_occupancies(params, s2, vox, shape, own, own_lo, own_hi):
    """Each droplet's occupancy over its support box (:func:`_support`), kept between moves
    so that a move evaluates only the droplet's new occupancy."""
    for i in numba.prange(params.shape[0]):
        p = params[i]
        _bbox(p[0], p[1], p[2], _support(p[3], s2, 0.0), vox, shape, own_lo[i], own_hi[i])
        _box_occupancy(p, s2, vox, own_lo[i], own_hi[i], own[i])


@numba.njit(cache=True)
def _move_delta(
    S,
    image,
    weight,
    new,
    s2,
    vox,
    bg,
    contrast,
    own,
    old_lo,
    old_hi,
    scratch,
    fresh,
    lo,
    hi,
    new_lo,
    new_hi,
):
    """Change of sum w (I - model)^2 if a droplet whose occupancy over the box [old_lo, old_hi)
    is ``own`` moves to ``new``; ``scratch`` gets dOcc over the union box [lo, hi), ``fresh``
    the new occupancy over the new support box [new_lo, new_hi)."""
    shape = S.shape
    _bbox(new[0], new[1], new[2], _support(new[3], s2, 0.0), vox, shape, new_lo, new_hi)
    for a in range(3):
        lo[a] = min(old_lo[a], new_lo[a])
        hi[a] = max(old_hi[a], new_hi[a])
    if (hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2]) > scratch.shape[0] or (
        new_hi[0] - new_lo[0]
    ) * (new_hi[1] - new_lo[1]) * (new_hi[2] - new_lo[2]) > fresh.shape[0]:
        return 1e300  # a move larger than the buffers: rejected
    old_y = old_hi[1] - old_lo[1]
    old_x = old_hi[2] - old_lo[2]
    delta = 0.0
    k = 0
    k_new = 0
    for iz in range(lo[0], hi[0]):
        zc = (iz + 0.5) * vox[0]
        z_old = old_lo[0] <= iz < old_hi[0]
        z_new = new_lo[0] <= iz < new_hi[0]
        for iy in range(lo[1], hi[1]):
            yc = (iy + 0.5) * vox[1]
            zy_old = z_old and old_lo[1] <= iy < old_hi[1]
            zy_new = z_new and new_lo[1] <= iy < new_hi[1]
            row = ((iz - old_lo[0]) * old_y + iy - old_lo[1]) * old_x - old_lo[2]
            for ix in range(lo[2], hi[2]):
                # outside its support box a droplet's occupancy is exactly 0
                o_old = 0.0
                if zy_old and old_lo[2] <= ix < old_hi[2]:
                    o_old = own[row + ix]
                o_new = 0.0
                if zy_new and new_lo[2] <= ix < new_hi[2]:
                    xc = (ix + 0.5) * vox[2]
                    o_new = _occ(zc - new[0], yc - new[1], xc - new[2], new[3], s2[0], s2[1], s2[2])
                    fresh[k_new] = o_new
                    k_new += 1
                d = o_new - o_old
                scratch[k] = d
                k += 1
                if d != 0.0 and weight[iz, iy, ix]:
                    m0 = S[iz, iy, ix]
                    m1 = m0 + d
                    if m0 > 1.0:
                        m0 = 1.0
                    if m1 > 1.0:
                        m1 = 1.0
                    if m0 != m1:
                        r0 = image[iz, iy, ix] - bg - contrast * m0
                        r1 = image[iz, iy, ix] - bg - contrast * m1
                        delta += r1 * r1 - r0 * r0
    return delta


@numba.njit(cache=True)
def _apply(S, scratch, lo, hi):
    k = 0
    for iz in range(lo[0], hi[0]):
        for iy in range(lo[1], hi[1]):
            for ix in range(lo[2], hi[2]):
                S[iz, iy, ix] += scratch[k]
                k += 1


#: largest centre (per axis) or radius change of one Monte Carlo move (um); larger proposals are
#: rejected, which keeps the proposal symmetric and bounds the voxels a move can touch
MAX_MOVE_UM = 0.6


@numba.njit(parallel=True, cache=True)
def _sweep(
    S,
    image,
    weight,
    params,
    steps,
    n_accept,
    n_try,
    temperature,
    inv_2var,
    s2,
    vox,
    bg,
    contrast,
    colour_start,
    members,
    normals,
    uniforms,
    box_cells,
    r_min,
    r_max,
    delta,
    own,
    own_lo,
    own_hi,
):
    """One Monte Carlo sweep: for each droplet a centre move and a radius move.

    Droplets are visited colour by colour; the droplets of one colour
    (``members[colour_start[c]:colour_start[c + 1]]``) cannot touch the same voxel, so they
    move in parallel and the sweep equals a sequential one in that order, whatever the number
    of threads. ``normals`` (n, 4) and ``uniforms`` (n, 2) are the move's random numbers;
    ``delta[i]`` gets the change of sum w (I - model)^2 from droplet i's accepted moves.
    ``own[i]`` holds droplet i's occupancy over its support box [own_lo[i], own_hi[i])
    (:func:`_own_occupancies`) and is kept up to date.
    """
    for c in range(colour_start.size - 1):
        for t in numba.prange(colour_start[c], colour_start[c + 1]):
            i = members[t]
            lo = np.empty(3, np.int64)
            hi = np.empty(3, np.int64)
            new_lo = np.empty(3, np.int64)
            new_hi = np.empty(3, np.int64)
            new = np.empty(4)
            scratch = np.empty(box_cells, np.float64)
            fresh = np.empty(own.shape[1], np.float64)
            for kind in range(2):
                for a in range(4):
                    new[a] = params[i, a]
                if kind == 0:
                    for a in range(3):
                        new[a] += steps[i, 0] * normals[i, a]
                else:
                    new[3] += steps[i, 1] * normals[i, 3]
                n_try[i, kind] += 1
                too_far = False
                for a in range(4):
                    if abs(new[a] - params[i, a]) > MAX_MOVE_UM:
                        too_far = True
                if too_far or new[3] < r_min or new[3] > r_max:
                    steps[i, kind] *= 0.9
                    continue
                d = _move_delta(
                    S,
                    image,
                    weight,
                    new,
                    s2,
                    vox,
                    bg,
                    contrast,
                    own[i],
                    own_lo[i],
                    own_hi[i],
                    scratch,
                    fresh,
                    lo,
                    hi,
                    new_lo,
                    new_hi,
                )
                x = d * inv_2var / temperature
                if x <= 0.0 or uniforms[i, kind] < math.exp(-x):
                    _apply(S, scratch, lo, hi)
                    n_new = 1
                    for a in range(3):
                        n_new *= new_hi[a] - new_lo[a]
                    own[i, :n_new] = fresh[:n_new]
                    for a in range(3):
                        own_lo[i, a] = new_lo[a]
                        own_hi[i, a] = new_hi[a]
                    for a in range(4):
                        params[i, a] = new[a]
                    delta[i] += d
                    n_accept[i, kind] += 1
                    steps[i, kind] = min(steps[i, kind] * 1.2, 0.5)
                else:
                    # x1.2 / x0.9 settles at ~37 % acceptance
                    steps[i, kind] = max(steps[i, kind] * 0.9, 1e-4)


def _colour_droplets(params, reach_um, vox, rng):
    """Greedy colouring: droplets whose boxes (centre +- (reach_um[i, a] + 2 voxels) along
    each axis a, which hold every voxel a move can touch) overlap get different colours.
    Returns (colour_start, members), the colours in random order."""
    from scipy.spatial import cKDTree

    n = len(params)
    half = np.asarray(reach_um, float).reshape(n, 3) + 2 * np.asarray(vox)[None, :]
    pairs = cKDTree(params[:, :3]).query_pairs(2 * half.max(), p=np.inf, output_type="ndarray")
    if len(pairs):
        gap = np.abs(params[pairs[:, 0], :3] - params[pairs[:, 1], :3])
        pairs = pairs[np.all(gap < half[pairs[:, 0]] + half[pairs[:, 1]], axis=1)]
    neighbours = [[] for _ in range(n)]
    for i, j in pairs:
        neighbours[i].append(j)
        neighbours[j].append(i)
    colour = np.full(n, -1)
    for i in rng.permutation(n):
        taken = {colour[j] for j in neighbours[i]}
        c = 0
        while c in taken:
            c += 1
        colour[i] = c
    order = rng.permutation(colour.max() + 1) if n else np.zeros(0, int)
    members = (
        np.concatenate([np.flatnonzero(colour == c) for c in order]) if n else np.zeros(0, int)
    )
    counts = np.array([np.sum(colour == c) for c in order], int)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), members.astype(np.int64)


def weight_map(stack, levels, facet_margin=0.25):
    """Voxels that enter the cost: not brighter than the droplets (facets) and not saturated.

    A voxel is excluded where the image smoothed over one voxel exceeds
    I_drop + ``facet_margin`` (I_drop - I_bg), dilated by one voxel.
    """
    smooth = ndimage.gaussian_filter(stack.image.astype(np.float32), 1.0)
    bright = smooth > levels.droplet + facet_margin * (levels.droplet - levels.background)
    bright = ndimage.binary_dilation(bright, iterations=1)
    bright |= stack.image == 255
    return (~bright).astype(np.uint8)


def unexplained_mask(S, image, background_grey, contrast_grey, sigma_vox=1.0, dilate=2):
    """Voxels that are bright in the image but background in the model: droplets the detection
    missed (mostly caps cut by the border). They are left out of the cost so that they pull
    neither the levels nor the neighbours."""
    model = background_grey + contrast_grey * np.minimum(S, 1.0)
    r = ndimage.gaussian_filter(image.astype(np.float32) - model.astype(np.float32), sigma_vox)
    m = (r > 0.5 * contrast_grey) & (S < 0.5)
    return ndimage.binary_dilation(m, iterations=dilate) if m.any() else m


#: voxels further than this many noise sigmas from a level fit are left out of it
LEVEL_CLIP_SIGMAS = 4.0


def clipped_levels(design, image, noise_grey, clip=LEVEL_CLIP_SIGMAS, rounds=3):
    """Linear least squares for grey levels, image ~ design @ levels, with the voxels more
    than ``clip`` noise sigmas off the fit left out and the fit repeated.

    A droplet the model holds where the image has none (a spurious or misplaced detection:
    12 of 227 on a dim synth stack) puts background voxels among the droplets'. In a plain
    fit they lowered the droplet level by 0.56 grey (0.7 % of the contrast), which the
    facet estimators, integrating over cylinders of tens of um^3, read as +20 % of area.

    Parameters
    ----------
    design : ndarray, shape (n, k)
    image : ndarray, shape (n,)
        Grey levels of the voxels.
    noise_grey : float
        Noise sigma (grey levels) at the droplet level.

    Returns
    -------
    ndarray, shape (k,)
    """
    keep = np.ones(len(image), bool)
    for _ in range(rounds):
        levels, *_ = np.linalg.lstsq(design[keep], image[keep], rcond=None)
        new = np.abs(image - design @ levels) < clip * noise_grey
        if new.sum() < 100 or np.array_equal(new, keep):
            break
        keep = new
    return levels


def fit_levels(S, image, weight):
    """Least-squares background and contrast: I ~ bg + contrast min(1, S) on weighted voxels."""
    w = weight.astype(bool)
    m = np.minimum(S[w], 1.0)
    y = image[w].astype(np.float64)
    A = np.vstack([np.ones_like(m), m]).T
    (bg, contrast), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(bg), float(contrast)


@dataclass
class AnnealResult:
    """Outcome of :func:`anneal`.

    Attributes
    ----------
    centres_um, radii_um : ndarray
        Annealed droplets.
    cost_history : ndarray, shape (n_sweeps + 1,)
        Cost C = sum w (I - model)^2 / (2 sigma^2) before the first sweep and after each one.
    temperature : ndarray, shape (n_sweeps,)
    acceptance : ndarray, shape (n_sweeps, 2)
        Fraction of accepted centre and radius moves per sweep.
    background_grey, contrast_grey : float
        Levels of the final model.
    noise_grey : float
    wall_time_s : float
    weight : ndarray of uint8
        Voxels that entered the final cost.
    unexplained : ndarray of bool
        Bright voxels that no droplet of the model covers (missed droplets).
    """

    centres_um: np.ndarray
    radii_um: np.ndarray
    cost_history: np.ndarray
    temperature: np.ndarray
    acceptance: np.ndarray
    background_grey: float
    contrast_grey: float
    noise_grey: float
    wall_time_s: float
    weight: np.ndarray
    unexplained: np.ndarray
    options: dict = field(default_factory=dict)


def model_sum(shape, centres_um, radii_um, voxel_size_um, psf_sigma_um):
    """S = sum_i occ_i on the voxel grid (float64)."""
    s2 = effective_sigma_um(psf_sigma_um, voxel_size_um) ** 2
    S = np.zeros(shape, np.float64)
    params = np.hstack(
        [np.asarray(centres_um, float).reshape(-1, 3), np.asarray(radii_um, float).reshape(-1, 1)]
    )
    _add_spheres(S, np.ascontiguousarray(params), s2, np.asarray(voxel_size_um, float), 1.0)
    return S


def model_image(
    shape, centres_um, radii_um, voxel_size_um, psf_sigma_um, background_grey, contrast_grey
):
    """Annealing model image I_bg + contrast min(1, sum_i occ_i) (float32)."""
    S = model_sum(shape, centres_um, radii_um, voxel_size_um, psf_sigma_um)
    return (background_grey + contrast_grey * np.minimum(S, 1.0)).astype(np.float32)


def image_cost(
    stack, centres_um, radii_um, levels, weight=None, background_grey=None, contrast_grey=None
):
    """Cost C of a set of spheres against the stack, in units of the noise variance."""
    S = model_sum(stack.shape, centres_um, radii_um, stack.voxel_size_um, stack.psf_sigma_um)
    if weight is None:
        weight = weight_map(stack, levels)
    if background_grey is None:
        background_grey, contrast_grey = fit_levels(S, stack.image, weight)
    return _cost(S, stack.image.astype(np.float32), weight, background_grey, contrast_grey) / (
        2 * levels.noise**2
    )


def anneal(
    stack,
    centres_um,
    radii_um,
    levels,
    n_sweeps=40,
    temperature_start=10.0,
    temperature_end=0.05,
    step_um=0.2,
    seed=0,
    progress=True,
    r_min_um=0.3,
    r_max_um=30.0,
):
    """Anneal droplet centres and radii to the stack.

    Parameters
    ----------
    stack : Stack
    centres_um : ndarray, shape (N, 3)
    radii_um : ndarray, shape (N,)
    levels : detection.GreyLevels
        Start levels and the noise sigma (grey) that sets the cost scale.
    n_sweeps : int
        Monte Carlo sweeps (each: one centre and one radius move per droplet).
    temperature_start, temperature_end : float
        Geometric schedule in units of the likelihood scale (T = 1: sampling the posterior).
    step_um : float
        Initial proposal width; adapted per droplet towards ~35 % acceptance.
    seed : int
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    AnnealResult
    """
    if n_sweeps < 0:
        raise StackError(f"anneal: n_sweeps={n_sweeps} must be >= 0")
    if not (temperature_start > 0 and temperature_end > 0):
        raise StackError("anneal: temperatures must be > 0")
    t0 = time.perf_counter()
    vox = np.asarray(stack.voxel_size_um, float)
    s2 = effective_sigma_um(stack.psf_sigma_um, vox) ** 2
    params = np.ascontiguousarray(
        np.hstack(
            [
                np.asarray(centres_um, float).reshape(-1, 3),
                np.asarray(radii_um, float).reshape(-1, 1),
            ]
        )
    )
    n = len(params)
    image = stack.image.astype(np.float32)
    weight0 = weight_map(stack, levels)
    S = np.zeros(stack.shape, np.float64)
    _add_spheres(S, params, s2, vox, 1.0)
    weight = weight0.copy()
    bg, contrast = fit_levels(S, image, weight)
    unexplained = unexplained_mask(S, image, bg, contrast)
    weight[unexplained] = 0
    bg, contrast = fit_levels(S, image, weight)
    inv_2var = 1.0 / (2 * levels.noise**2)
    history = [_cost(S, image, weight, bg, contrast) * inv_2var]
    temps = (
        (
            temperature_start
            * (temperature_end / temperature_start) ** (np.arange(n_sweeps) / max(n_sweeps - 1, 1))
        )
        if n_sweeps
        else np.zeros(0)
    )
    steps = np.full((n, 2), float(step_um))
    acc = np.zeros((n_sweeps, 2))
    rng = np.random.default_rng(seed)
    iterator = range(n_sweeps)
    if progress and n_sweeps:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="annealing", unit="sweep", leave=False)
    cost = history[0]
    shape = np.asarray(stack.shape)
    own, own_lo, own_hi = None, np.empty((n, 3), np.int64), np.empty((n, 3), np.int64)
    for k in iterator:
        n_acc = np.zeros((n, 2), np.int64)
        n_try = np.zeros((n, 2), np.int64)
        # a droplet's support box after this sweep's radius move (at most MAX_MOVE_UM); its
        # moves touch only voxels within that reach + MAX_MOVE_UM (the centre move) of its
        # centre: the colouring's boxes and the scratch buffer's size
        reach = np.array([_support(R + MAX_MOVE_UM, s2, 0.0) for R in params[:, 3]])
        colour_start, members = _colour_droplets(params, reach + MAX_MOVE_UM, vox, rng)
        support = int(np.prod(np.minimum(np.ceil(2 * reach / vox + 4), shape), axis=1).max())
        box = np.ceil(2 * (reach + MAX_MOVE_UM) / vox + 4)
        box_cells = int(np.prod(np.minimum(box, shape), axis=1).max())
        if own is None or support > own.shape[1]:
            own = np.empty((n, support))
            _own_occupancies(params, s2, vox, shape, own, own_lo, own_hi)
        delta = np.zeros(n)
        _sweep(
            S,
            image,
            weight,
            params,
            steps,
            n_acc,
            n_try,
            float(temps[k]),
            inv_2var,
            s2,
            vox,
            bg,
            contrast,
            colour_start,
            members,
            rng.standard_normal((n, 4)),
            rng.random((n, 2)),
            box_cells,
            float(r_min_um),
            float(r_max_um),
            delta,
            own,
            own_lo,
            own_hi,
        )
        cost += delta.sum() * inv_2var
        if k % 10 == 9 or k == n_sweeps - 1:
            # refit the levels and resynchronise the stored cost with a full evaluation
            S[:] = 0.0
            _add_spheres(S, params, s2, vox, 1.0)
            weight = weight0.copy()
            unexplained = unexplained_mask(S, image, bg, contrast)
            weight[unexplained] = 0
            bg, contrast = fit_levels(S, image, weight)
            cost = _cost(S, image, weight, bg, contrast) * inv_2var
        history.append(cost)
        acc[k] = n_acc.sum(0) / np.maximum(n_try.sum(0), 1)
    return AnnealResult(
        params[:, :3].copy(),
        params[:, 3].copy(),
        np.asarray(history),
        temps,
        acc,
        bg,
        contrast,
        float(levels.noise),
        time.perf_counter() - t0,
        weight,
        unexplained,
        dict(
            n_sweeps=n_sweeps,
            temperature_start=temperature_start,
            temperature_end=temperature_end,
            step_um=step_um,
            seed=seed,
        ),
    )


def radius_bias_um(voxel_size_um, psf_sigma_um, radius_um=3.4):
    """Bias of the analytic model's radius against the exact forward model.

    An isolated sphere is rendered with ``reconstruction.render_image_model`` (partial volumes
    on a 2x finer grid, Gaussian PSF, voxel averaging) and the radius minimising the analytic
    model's cost is found by a parabola through a few trial radii. Annealed radii are
    corrected by subtracting this bias (a few nanometres, but xi = (R1 + R2 - d)/2 is small).
    """
    from .reconstruction import render_image_model

    v = np.asarray(voxel_size_um, float)
    half = radius_um + 4 * np.max(psf_sigma_um) + 1.0
    shape = tuple(int(np.ceil(2 * half / d)) for d in v)
    c = (np.asarray(shape) * v / 2 + 0.37 * v)[None]
    img = render_image_model(
        shape, v, psf_sigma_um, c, np.array([radius_um]), 0.0, 1.0, supersample=2
    ).astype(np.float32)
    w = np.ones(shape, np.uint8)
    trial = np.linspace(-0.03, 0.03, 7)
    costs = []
    for d in trial:
        S = model_sum(shape, c, np.array([radius_um + d]), v, psf_sigma_um)
        costs.append(_cost(S, img, w, 0.0, 1.0))
    p = np.polyfit(trial, costs, 2)
    return float(-p[1] / (2 * p[0])) if p[0] > 0 else 0.0


@numba.njit(parallel=True, cache=True)
def _normal_equations(S, resid, weight, params, s2, vox, contrast, JTJ, JTr):
    """Per droplet: J^T W J and J^T W r, J = d model / d(z, y, x, R) of the clipped-sum model.
    Droplets in parallel (each writes only its own rows)."""
    shape = S.shape
    h = 1e-3
    for i in numba.prange(params.shape[0]):
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        g = np.empty(4)
        cz, cy, cx, R = params[i, 0], params[i, 1], params[i, 2], params[i, 3]
        _bbox(cz, cy, cx, _support(R, s2, h), vox, shape, lo, hi)
        for iz in range(lo[0], hi[0]):
            dz = (iz + 0.5) * vox[0] - cz
            for iy in range(lo[1], hi[1]):
                dy = (iy + 0.5) * vox[1] - cy
                for ix in range(lo[2], hi[2]):
                    if not weight[iz, iy, ix]:
                        continue
                    dx = (ix + 0.5) * vox[2] - cx
                    o = _occ(dz, dy, dx, R, s2[0], s2[1], s2[2])
                    if o == 0.0 or o == 1.0:
                        continue
                    if S[iz, iy, ix] - o >= 1.0:
                        continue  # inside another droplet: this one does not change the model
                    # moving the centre by +h shifts the relative position by -h
                    g[0] = (_occ(dz - h, dy, dx, R, s2[0], s2[1], s2[2]) - o) / h
                    g[1] = (_occ(dz, dy - h, dx, R, s2[0], s2[1], s2[2]) - o) / h
                    g[2] = (_occ(dz, dy, dx - h, R, s2[0], s2[1], s2[2]) - o) / h
                    g[3] = (_occ(dz, dy, dx, R + h, s2[0], s2[1], s2[2]) - o) / h
                    r = resid[iz, iy, ix]
                    for a in range(4):
                        ga = contrast * g[a]
                        JTr[i, a] += ga * r
                        for b in range(4):
                            JTJ[i, a, b] += ga * contrast * g[b]


#: the polish with a film leaves out the voxels where the film takes more than this fraction
#: of the droplet contrast
FILM_POLISH_MASK = 0.01


def polish_exact(
    stack,
    centres_um,
    radii_um,
    weight,
    n_iterations=4,
    damping=0.8,
    facet_pairs=None,
    facet_areas_um2=None,
    facet_grey=210.0,
    facet_thickness_um=0.4,
    return_covariance=False,
    rim_um=0.0,
    noise_grey=None,
    film_um=0.0,
):
    """Gauss-Newton refinement of the annealed droplets against the exact forward model.

    The residual is taken from the exact sphere-union model (``render_image_model``,
    2x supersampled), the Jacobian from the analytic local model, one 4x4 system per droplet
    (block Jacobi, damped). At convergence J^T W r = 0 with r the exact-model residual, so the
    fixed point is the exact model's optimum; this removes the bias of the clipped-sum model
    at the necks of contacts. If ``facet_pairs`` and ``facet_areas_um2`` are given, the model
    also contains those facets (discs of the measured area in the current radical planes), so
    that their blurred tails do not pull the droplets together. With ``rim_um`` > 0 the
    spheres' contact lines are rounded over that width (``reconstruction.render_rim``): the
    darker band about each face otherwise shrinks the spheres. With ``film_um`` > 0 a film of
    continuous phase that thick darkens each facet pair's face outside its facet
    (``reconstruction.render_film``), which otherwise shrinks the spheres too (by 0.05 um
    on a 0.15 um film, measured), and the voxels where the film darkens the model by more
    than ``FILM_POLISH_MASK`` of the contrast are left out. With ``noise_grey`` (the
    noise sigma, grey levels) the grey levels are fitted with the outliers left out
    (:func:`clipped_levels`).

    Returns
    -------
    centres_um, radii_um : ndarray
    history : list of float
        Weighted residual sum of squares (grey^2) of the exact model before each step.
    covariance : ndarray, shape (N, 4, 4)
        Only with ``return_covariance``: sigma^2 (J^T W J)^-1 of (z, y, x, R) per droplet, um^2.
    """
    from .reconstruction import render_facets, render_film, render_image_model

    vox = np.asarray(stack.voxel_size_um, float)
    s2 = effective_sigma_um(stack.psf_sigma_um, vox) ** 2
    params = np.ascontiguousarray(
        np.hstack(
            [
                np.asarray(centres_um, float).reshape(-1, 3),
                np.asarray(radii_um, float).reshape(-1, 1),
            ]
        )
    )
    image = stack.image.astype(np.float64)
    w = weight.astype(bool)
    masked = False
    history = []
    for _ in range(n_iterations + 1):
        occ = render_image_model(
            stack.shape,
            vox,
            stack.psf_sigma_um,
            params[:, :3],
            params[:, 3],
            0.0,
            1.0,
            supersample=2,
        ).astype(np.float64)
        if rim_um > 0:
            from .packing import overlapping_pairs
            from .reconstruction import render_rim

            rp = overlapping_pairs(params[:, :3], params[:, 3])[0]
            occ -= render_rim(
                stack.shape, vox, stack.psf_sigma_um, params[:, :3], params[:, 3], rp, rim_um
            )
        fac = np.zeros_like(occ)
        if facet_pairs is not None and len(facet_pairs):
            from .synth import contact_geometry

            fp = np.asarray(facet_pairs, int)
            pts, nrm, _ = contact_geometry(
                params[fp[:, 0], :3], params[fp[:, 1], :3], params[fp[:, 0], 3], params[fp[:, 1], 3]
            )
            fac = render_facets(
                stack.shape, vox, stack.psf_sigma_um, pts, nrm, facet_areas_um2, facet_thickness_um
            ).astype(np.float64)
            if film_um > 0:
                film = render_film(
                    stack.shape,
                    vox,
                    stack.psf_sigma_um,
                    params[:, :3],
                    params[:, 3],
                    fp,
                    facet_areas_um2,
                    film_um,
                )
                occ -= film
                if not masked:
                    # the faces' grey rests on the film's model more than on the spheres: fit
                    # the spheres to their free surfaces. On the grid's film row, with those
                    # voxels in, 9 steps took the radii's error from -0.050 to -0.019 um; with
                    # them out, from -0.028 to -0.006 um
                    weight = (weight.astype(bool) & (film < FILM_POLISH_MASK)).astype(np.uint8)
                    w = weight.astype(bool)
                    masked = True
        # model = bg + k occ + (I_facet - bg - k) F is linear in (bg, k): fit them with the facets
        # in place, otherwise the facets' tails inflate the droplet level and every droplet shrinks
        A = np.vstack([1.0 - fac[w], occ[w] - fac[w]]).T
        y = image[w] - facet_grey * fac[w]
        if noise_grey is None:
            (bg, contrast), *_ = np.linalg.lstsq(A, y, rcond=None)
        else:
            bg, contrast = clipped_levels(A, y, noise_grey)
        model = bg * (1.0 - fac) + contrast * (occ - fac) + facet_grey * fac
        resid = (image - model) * w
        history.append(float(np.sum(resid**2)))
        S = np.zeros(stack.shape, np.float64)
        _add_spheres(S, params, s2, vox, 1.0)
        JTJ = np.zeros((len(params), 4, 4))
        JTr = np.zeros((len(params), 4))
        _normal_equations(S, resid, weight, params, s2, vox, float(contrast), JTJ, JTr)
        if len(history) == n_iterations + 1:
            break
        for i in range(len(params)):
            M = JTJ[i] + 1e-6 * np.trace(JTJ[i]) * np.eye(4) + 1e-9 * np.eye(4)
            step = np.linalg.solve(M, JTr[i])
            # a droplet barely inside the image can be ill-determined: cap the step
            step = np.clip(step, -0.1, 0.1)
            params[i] += damping * step
    # parameter covariance of each droplet, sigma^2 (J^T W J)^-1 (block-diagonal approximation)
    var = history[-1] / max(int(w.sum()) - 4 * len(params), 1)
    cov = np.empty((len(params), 4, 4))
    for i in range(len(params)):
        try:
            cov[i] = var * np.linalg.inv(JTJ[i] + 1e-9 * np.eye(4))
        except np.linalg.LinAlgError:
            cov[i] = np.eye(4)
    if return_covariance:
        return params[:, :3].copy(), params[:, 3].copy(), history, cov
    return params[:, :3].copy(), params[:, 3].copy(), history
