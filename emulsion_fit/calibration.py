"""Imaging calibration estimated from the stack itself: noise, PSF, grey levels, facets.

Nothing the analysis assumes about the microscope has to come from our own synthesiser.

Noise model. Photon noise makes the variance grow with the grey level; we take
var(I) = g I + c and measure it from differences of neighbouring voxels along x in flat
regions of two classes (deep background, deep droplet interior): a difference of two
independent voxels has twice the voxel variance, and flat regions carry no signal gradient.

PSF and levels from the edge spread. Where a voxel lies in one droplet's edge and in no other
droplet's edge nor deep inside another, the image is the blurred step of one sphere (plus the
other droplets' faint tails, held fixed),
I = I_bg + (I_drop - I_bg) occ(x; c, R, Sigma), with occ the closed form used by the annealing
(``annealing._occ``: Gaussian PSF plus voxel averaging, curvature included) and
Sigma = diag(s_z^2, s_xy^2, s_xy^2) + diag(d^2)/12. A joint weighted least-squares fit of every
droplet's centre and radius and of the global (s_z, s_xy, I_bg, I_drop) to these free-surface
voxels separates the edge width (the PSF) from the edge position (the radius). The lateral
PSF is taken as symmetric (s_y = s_x), as for any objective with a round pupil. The reduced
chi^2 of that fit with the measured noise model is the goodness of fit of the droplet image
model: a PSF that is not Gaussian, or droplets that are not spheres, raise it above 1.

Facet sheet brightness from the resolved facets (:func:`calibrate_facet_sheet`): the in-plane
extent of a facet larger than the blur gives its area whatever its brightness.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np
from scipy import ndimage

from . import StackError
from .annealing import _bbox, _occ


@dataclass
class NoiseModel:
    """Per-voxel noise, var(I) = gain * I + offset (grey levels squared)."""

    gain: float
    offset: float
    n_voxels: int

    def sigma(self, grey):
        """Noise standard deviation at grey level(s) ``grey``."""
        return np.sqrt(np.maximum(self.gain * np.asarray(grey, float) + self.offset, 0.25))


@dataclass
class PSFEstimate:
    """Outcome of :func:`estimate_psf`.

    Attributes
    ----------
    psf_sigma_um, psf_sigma_se_um : ndarray, shape (3,)
        [s_z, s_xy, s_xy] and their standard errors (um), from the fit's covariance scaled by
        its reduced chi^2.
    background_grey, droplet_grey : float
        Levels of the edge fit.
    reduced_chi2 : float
        Weighted residual sum of squares per degree of freedom with the noise model; ~1 when
        spheres blurred by a Gaussian explain the free surfaces.
    n_voxels, n_droplets : int
        Free-surface voxels and droplets that entered the fit.
    n_droplets_held : int
        Droplets the fit would have moved beyond :data:`EDGE_FIT_TRUST` of their radius from
        the start (caps cut by the border, whose visible patch a far larger or displaced
        sphere fits as well): held at the start and left out of the fit.
    centres_um, radii_um : ndarray
        Droplets refined by the same fit (all of them; those without free surface, and the
        held ones, unchanged).
    """

    psf_sigma_um: np.ndarray
    psf_sigma_se_um: np.ndarray
    background_grey: float
    droplet_grey: float
    reduced_chi2: float
    n_voxels: int
    n_droplets: int
    centres_um: np.ndarray
    radii_um: np.ndarray
    n_droplets_held: int = 0

    def summary(self):
        d = asdict(self)
        for k in ("centres_um", "radii_um"):
            d.pop(k)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def estimate_noise_model(stack, levels):
    """Measure var(I) = g I + c from flat background and flat droplet interiors.

    Parameters
    ----------
    stack : Stack
    levels : detection.GreyLevels

    Returns
    -------
    NoiseModel
        With a single flat class (too little background in a dense packing) the variance is
        taken constant (g = 0).
    """
    img = stack.image.astype(np.float32)
    smooth = ndimage.gaussian_filter(img, 1.0)
    # flatness: the smoothed image varies little over a voxel in every direction
    grad = sum(np.abs(np.gradient(smooth, axis=a)) for a in range(3))
    contrast = levels.droplet - levels.background
    flat = grad < 0.05 * contrast
    classes = (
        flat & (smooth < levels.background + 0.15 * contrast),
        flat & (np.abs(smooth - levels.droplet) < 0.1 * contrast),
    )
    pts = []
    for cls in classes:
        both = cls[:, :, 1:] & cls[:, :, :-1] & (stack.image[:, :, 1:] < 255)
        n = int(both.sum())
        if n < 500:
            continue
        d = np.diff(img, axis=2)[both].astype(np.float64)
        pts.append((float(np.mean(img[:, :, 1:][both])), _clipped_variance(d) / 2, n))
    if not pts:
        return NoiseModel(0.0, float(levels.noise) ** 2, 0)
    if len(pts) == 1 or abs(pts[1][0] - pts[0][0]) < 5:
        var = float(np.mean([p[1] for p in pts]))
        return NoiseModel(0.0, max(var, 0.25), int(sum(p[2] for p in pts)))
    (i0, v0, n0), (i1, v1, n1) = pts
    g = max((v1 - v0) / (i1 - i0), 0.0)
    c = max(v0 - g * i0, 0.0)
    return NoiseModel(float(g), float(c), int(n0 + n1))


def _clipped_variance(d, n_sigma=4.0, rounds=3):
    """Variance of ``d`` after iterative clipping at ``n_sigma``, corrected for the clip.

    Not the median absolute deviation: differences of 8-bit grey levels are integers, and
    their MAD moves in steps of one grey level (a 10 % bias at sigma ~ 3)."""
    keep = np.ones(len(d), bool)
    for _ in range(rounds):
        m, s = d[keep].mean(), d[keep].std()
        keep = np.abs(d - m) <= n_sigma * max(s, 0.5)
    # a Gaussian clipped at 4 sigma keeps 99.94 % of its variance
    return float(d[keep].var() / 0.9989)


@numba.njit(cache=True)
def _classify(n_edge, n_inside, owner, params, s2, width, vox):
    """Per voxel: how many droplet edges it lies in (|r - R| < width s_n, s_n the effective
    sigma along the radial direction), how many droplets it is deep inside, and the last
    droplet whose edge it lies in."""
    nz, ny, nx = n_edge.shape
    dims = (nz, ny, nx)
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    smax = math.sqrt(max(s2[0], max(s2[1], s2[2])))
    for i in range(params.shape[0]):
        cz, cy, cx, R = params[i, 0], params[i, 1], params[i, 2], params[i, 3]
        _bbox(cz, cy, cx, np.full(3, R + width * smax), vox, dims, lo, hi)
        for iz in range(lo[0], hi[0]):
            dz = (iz + 0.5) * vox[0] - cz
            for iy in range(lo[1], hi[1]):
                dy = (iy + 0.5) * vox[1] - cy
                for ix in range(lo[2], hi[2]):
                    dx = (ix + 0.5) * vox[2] - cx
                    r2 = dz * dz + dy * dy + dx * dx
                    r = math.sqrt(r2)
                    if r2 > 1e-12:
                        sn = math.sqrt((dz * dz * s2[0] + dy * dy * s2[1] + dx * dx * s2[2]) / r2)
                    else:  # the voxel centre on the droplet's centre: no radial direction
                        sn = math.sqrt((s2[0] + s2[1] + s2[2]) / 3)
                    u = (r - R) / sn
                    if u < -width:
                        n_inside[iz, iy, ix] += 1
                    elif u < width:
                        n_edge[iz, iy, ix] += 1
                        owner[iz, iy, ix] = i


@numba.njit(parallel=True, cache=True)
def _edge_model(flat, owner, other, params, s2, vox, bg, contrast, ny, nx, out, jac):
    """Model bg + contrast min(1, occ_owner + other) at the selected voxels (``other``: the
    blurred tails of every other droplet there, held fixed), and (if jac has rows) its
    derivatives with respect to the owner's (z, y, x, R) and (ln s_z, ln s_xy, bg, contrast).
    Voxels in parallel."""
    h = 1e-4
    want = jac.shape[0] > 0
    for k in numba.prange(flat.shape[0]):
        f = flat[k]
        i = owner[k]
        dz = (f // (ny * nx) + 0.5) * vox[0] - params[i, 0]
        dy = ((f // nx) % ny + 0.5) * vox[1] - params[i, 1]
        dx = (f % nx + 0.5) * vox[2] - params[i, 2]
        R = params[i, 3]
        o = _occ(dz, dy, dx, R, s2[0], s2[1], s2[2])
        m = min(1.0, o + other[k])
        out[k] = bg + contrast * m
        if not want:
            continue
        if o + other[k] >= 1.0:
            for a in range(6):
                jac[k, a] = 0.0
            jac[k, 6] = 1.0
            jac[k, 7] = 1.0
            continue
        # moving the centre by +h moves the voxel by -h relative to it
        jac[k, 0] = contrast * (_occ(dz - h, dy, dx, R, s2[0], s2[1], s2[2]) - o) / h
        jac[k, 1] = contrast * (_occ(dz, dy - h, dx, R, s2[0], s2[1], s2[2]) - o) / h
        jac[k, 2] = contrast * (_occ(dz, dy, dx - h, R, s2[0], s2[1], s2[2]) - o) / h
        jac[k, 3] = contrast * (_occ(dz, dy, dx, R + h, s2[0], s2[1], s2[2]) - o) / h
        # d/d ln s = 2 s^2 d/d s^2 (the voxel term d^2/12 does not scale)
        e = 1e-4
        jac[k, 4] = contrast * (_occ(dz, dy, dx, R, s2[0] + e, s2[1], s2[2]) - o) / e
        jac[k, 5] = contrast * (_occ(dz, dy, dx, R, s2[0], s2[1] + e, s2[2] + e) - o) / e
        jac[k, 6] = 1.0
        jac[k, 7] = m


@numba.njit(cache=True)
def _droplet_blocks(owner, jac, r, D, B, gd):
    """The droplet blocks of the arrowhead normal matrix, summed voxel by voxel in order:
    D[i] += J_d^T J_d, B[i] += J_d^T J_g and gd[i] += J_d^T r over droplet i's voxels
    (J_d the voxel's four droplet columns of ``jac``, J_g its four global ones)."""
    for k in range(owner.shape[0]):
        i = owner[k]
        for a in range(4):
            ja = jac[k, a]
            for b in range(4):
                D[i, a, b] += ja * jac[k, b]
                B[i, a, b] += ja * jac[k, 4 + b]
            gd[i, a] += ja * r[k]


def edge_voxels(stack, centres_um, radii_um, weight, sigma_um, width=2.5):
    """Voxels whose model depends on exactly one droplet: inside one droplet's edge
    (|r - R| < ``width`` s_n) and in no other droplet's edge nor deep inside another.

    Returns flat voxel indices and the index of the droplet each belongs to.
    """
    vox = np.asarray(stack.voxel_size_um, float)
    params = np.ascontiguousarray(
        np.hstack([np.asarray(centres_um, float), np.asarray(radii_um, float)[:, None]])
    )
    s2 = np.asarray(sigma_um, float) ** 2 + vox**2 / 12
    n_edge = np.zeros(stack.shape, np.uint8)
    n_inside = np.zeros(stack.shape, np.uint8)
    owner = -np.ones(stack.shape, np.int64)
    _classify(n_edge, n_inside, owner, params, s2, float(width), vox)
    flat = np.flatnonzero((n_edge == 1) & (n_inside == 0) & (np.asarray(weight) > 0))
    return flat, owner.reshape(-1)[flat]


#: largest move of a droplet's centre or radius, as a fraction of its radius, that the edge fit
#: may make from the start (the detection is within a few per cent where it sees the droplet)
EDGE_FIT_TRUST = 0.1


def estimate_psf(
    stack,
    centres_um,
    radii_um,
    levels,
    weight,
    noise_model,
    initial_sigma_um=(0.5, 0.17, 0.17),
    voxels_per_droplet=1500,
    min_voxels_per_droplet=200,
    max_rounds=4,
    tolerance=0.02,
    seed=0,
):
    """Fit the PSF, the grey levels and every droplet to the voxels near droplet surfaces.

    Parameters
    ----------
    stack : Stack
    centres_um, radii_um : ndarray
        Detected droplets (start values).
    levels : detection.GreyLevels
        Start levels.
    weight : ndarray of bool or uint8
        Voxels allowed in the fit (facets, saturated and unexplained voxels excluded).
    noise_model : NoiseModel
    initial_sigma_um : sequence of 3 float
        Start of [s_z, s_xy, s_xy] (um).
    voxels_per_droplet : int
        Size of the random subset of edge voxels per droplet (speed: the sigmas' standard
        errors grow as its inverse square root).
    min_voxels_per_droplet : int
        Droplets with fewer single-droplet edge voxels are left out.
    max_rounds, tolerance : int, float
        The edge voxels are chosen with the current estimate; refit until the sigmas change
        by less than ``tolerance`` (relative) or ``max_rounds`` fits.

    Returns
    -------
    PSFEstimate

    Raises
    ------
    StackError
        With fewer than 3 droplets that show a free surface.
    """
    where = stack.path or "<memory>"
    c0 = np.asarray(centres_um, float)
    r0 = np.asarray(radii_um, float)
    c, r = c0.copy(), r0.copy()
    if len(r) < 3:
        raise StackError(
            f"{where}: {len(r)} droplets; the PSF cannot be estimated from the image, give it "
            "with --psf-sigma SZ SY SX (um)"
        )
    sig = np.asarray(initial_sigma_um, float)
    bg, contrast = levels.background, levels.droplet - levels.background
    held = np.zeros(len(r), bool)
    # the voxels that depend on one droplet only are chosen with the current PSF: iterate
    # until the estimate no longer changes the selection
    for _round in range(max_rounds):
        for _shrink in range(4):
            try:
                est = _fit_edges(
                    stack,
                    c,
                    r,
                    bg,
                    contrast,
                    weight,
                    noise_model,
                    sig,
                    voxels_per_droplet,
                    min_voxels_per_droplet,
                    seed,
                    held,
                )
                break
            except StackError:
                # too wide a guess leaves no voxel that depends on one droplet only
                if _shrink == 3:
                    raise
                sig = 0.7 * sig
        change = np.max(np.abs(est.psf_sigma_um / sig - 1))
        # a cap cut by the border shows a patch that a far larger or displaced sphere fits as
        # well: such a refit is a runaway (on a dense sigma_z 0.65 um stack, a 5.3 um cap
        # went to a 13 um sphere 9 um inside, which the annealing then kept); hold those at
        # the start, outside the fit, and fit again
        runaway = ~held & (
            (np.abs(est.radii_um - r0) > EDGE_FIT_TRUST * r0)
            | (np.linalg.norm(est.centres_um - c0, axis=1) > EDGE_FIT_TRUST * r0)
        )
        held |= runaway
        sig, c, r = est.psf_sigma_um, est.centres_um, est.radii_um
        c[held], r[held] = c0[held], r0[held]
        bg, contrast = est.background_grey, est.droplet_grey - est.background_grey
        if change < tolerance and not runaway.any():
            break
    est.centres_um, est.radii_um, est.n_droplets_held = c, r, int(held.sum())
    est.rounds = _round + 1
    return est


def _fit_edges(
    stack,
    c0,
    r0,
    bg0,
    contrast0,
    weight,
    noise_model,
    sig0,
    voxels_per_droplet,
    min_voxels_per_droplet,
    seed,
    held,
    max_trim_rounds=2,
):
    """One joint fit on the single-droplet edge voxels selected with the PSF ``sig0``, the
    ``held`` droplets left out; surface patches the model does not explain are left out and
    the fit repeated (``max_trim_rounds``)."""
    where = stack.path or "<memory>"
    nd = len(r0)
    # a margin: the voxels must cover the edge of the true PSF, not only of the guess
    flat, owner = edge_voxels(stack, c0, r0, weight, 1.25 * sig0)
    per = np.bincount(owner, minlength=nd)
    used = np.flatnonzero((per >= min_voxels_per_droplet) & ~held)
    if len(used) < 3:
        raise StackError(
            f"{where}: only {len(used)} droplets show a free surface (>= "
            f"{min_voxels_per_droplet} voxels facing the continuous phase alone); the PSF "
            "cannot be estimated from the image, give it with --psf-sigma SZ SY SX (um)"
        )
    keep = np.isin(owner, used)
    flat, owner = flat[keep], owner[keep]
    if len(flat) > voxels_per_droplet * len(used):
        pick = np.sort(
            np.random.default_rng(seed).choice(len(flat), voxels_per_droplet * len(used), False)
        )
        flat, owner = flat[pick], owner[pick]
    local = np.searchsorted(used, owner)
    y = stack.image.reshape(-1)[flat].astype(np.float64)
    # variances from the smoothed image: weights from the noisy values themselves would
    # favour voxels whose noise is low and bias the fit (Neyman's chi^2)
    smooth = ndimage.gaussian_filter(stack.image.astype(np.float32), 1.0).reshape(-1)[flat]
    w = 1.0 / noise_model.sigma(smooth)
    x = np.concatenate(
        [
            np.hstack([c0[used], r0[used, None]]).ravel(),
            np.log([sig0[0], 0.5 * (sig0[1] + sig0[2])]),
            [bg0, contrast0],
        ]
    )
    # the other droplets' blurred tails at these voxels (percent-level in narrow gaps, where
    # the z blur reaches across): held fixed at the current droplets and PSF
    from .annealing import model_sum

    vox = np.asarray(stack.voxel_size_um, float)
    total = model_sum(stack.shape, c0, r0, vox, sig0).reshape(-1)[flat]
    own = np.empty(len(flat))
    s2 = np.array([sig0[0] ** 2, sig0[1] ** 2, sig0[2] ** 2]) + vox**2 / 12
    ny, nx = stack.shape[1], stack.shape[2]
    params = np.ascontiguousarray(np.hstack([c0[used], r0[used, None]]))
    _edge_model(
        flat, local, np.zeros(len(flat)), params, s2, vox, 0.0, 1.0, ny, nx, own, np.empty((0, 8))
    )
    other = np.clip(total - own, 0.0, None)
    # parts of surfaces the sphere model does not explain (a neighbour the detection missed,
    # a split or merged detection, the rounded rim of a deformed droplet) would bend the PSF to
    # fit them: leave out the surface patches far above the typical misfit, refit
    patch = _surface_patches(stack, flat, local, x[: 4 * len(used)].reshape(-1, 4))
    for _trim in range(max_trim_rounds + 1):
        x, r, cov_global = _levenberg_marquardt(stack, flat, local, other, len(used), x, y, w)
        if _trim == max_trim_rounds:
            break
        bad_voxel = _misfit_patches(patch, r * r)
        per = np.bincount(local[~bad_voxel], minlength=len(used))
        keep_drop = per >= min_voxels_per_droplet // 2
        if not bad_voxel.any() and keep_drop.all():
            break
        if keep_drop.sum() < 3:
            break
        keep = ~bad_voxel & keep_drop[local]
        remap = -np.ones(len(used), np.int64)
        remap[keep_drop] = np.arange(keep_drop.sum())
        flat, local, y, w = flat[keep], remap[local[keep]], y[keep], w[keep]
        other, patch = other[keep], patch[keep]
        x = np.concatenate(
            [x[: 4 * len(used)].reshape(-1, 4)[keep_drop].ravel(), x[4 * len(used) :]]
        )
        used = used[keep_drop]
    nd = len(used)
    dof = max(len(flat) - len(x), 1)
    chi2 = float(r @ r / dof)
    se_log = np.sqrt(np.clip(np.diag(cov_global)[:2] * chi2, 0, None))
    p = x[: 4 * nd].reshape(nd, 4)
    sz, sxy, bg, contrast = np.exp(x[4 * nd]), np.exp(x[4 * nd + 1]), x[-2], x[-1]
    centres, radii = c0.copy(), r0.copy()
    centres[used], radii[used] = p[:, :3], p[:, 3]
    return PSFEstimate(
        np.array([sz, sxy, sxy]),
        np.array([sz * se_log[0], sxy * se_log[1], sxy * se_log[1]]),
        float(bg),
        float(bg + contrast),
        chi2,
        int(len(flat)),
        int(nd),
        centres,
        radii,
    )


#: directions that divide each droplet's surface into patches for the misfit trimming (about
#: 1/32 of the sphere each: small enough to isolate one neighbour's contact, large enough to
#: hold tens of voxels)
_PATCH_DIRECTIONS = 32


def _surface_patches(stack, flat, local, params):
    """Patch index of every edge voxel: its droplet and the nearest of a set of directions."""
    m = _PATCH_DIRECTIONS
    k = np.arange(m) + 0.5
    polar = np.arccos(1 - 2 * k / m)
    azimuth = np.pi * (1 + 5**0.5) * k
    dirs = np.stack(
        [np.cos(polar), np.sin(polar) * np.sin(azimuth), np.sin(polar) * np.cos(azimuth)], 1
    )
    vox = np.asarray(stack.voxel_size_um, float)
    pos = (np.stack(np.unravel_index(flat, stack.shape), 1) + 0.5) * vox
    d = pos - params[local, :3]
    return local * m + np.argmax(d @ dirs.T, axis=1)


def _misfit_patches(patch, chi2, min_voxels=10, factor=2.0, n_sigma=4.0):
    """Voxels of the patches whose mean squared normalised residual is both ``factor`` times
    the median patch's and ``n_sigma`` standard errors above it (a patch of n voxels that the
    model explains has mean chi^2 = 1 +- sqrt(2 / n) in units of the median)."""
    ids, inverse, n = np.unique(patch, return_inverse=True, return_counts=True)
    mean = np.bincount(inverse, weights=chi2) / n
    counted = n >= min_voxels
    if counted.sum() < 10:
        return np.zeros(len(patch), bool)
    typical = np.median(mean[counted])
    bad = counted & (mean > factor * typical) & (mean > typical * (1 + n_sigma * np.sqrt(2 / n)))
    return bad[inverse]


def _levenberg_marquardt(stack, flat, local, other, nd, x, y, w, max_iterations=40, tolerance=1e-7):
    """Weighted least squares of the edge model: per-droplet (z, y, x, R) blocks plus four
    global parameters (ln s_z, ln s_xy, bg, contrast), solved through the Schur complement of
    the block-diagonal droplet part (the normal matrix is block arrowhead).

    Returns the parameters, the weighted residuals, and the unscaled covariance of
    (ln s_z, ln s_xy, bg, contrast).
    """
    vox = np.asarray(stack.voxel_size_um, float)
    ny, nx = stack.shape[1], stack.shape[2]
    M = len(flat)
    out = np.empty(M)
    J = np.empty((M, 8))

    def evaluate(x, want_jac):
        p = np.ascontiguousarray(x[: 4 * nd].reshape(nd, 4))
        sz, sxy = np.exp(x[4 * nd]), np.exp(x[4 * nd + 1])
        s2 = np.array([sz * sz, sxy * sxy, sxy * sxy]) + vox**2 / 12
        _edge_model(
            flat, local, other, p, s2, vox, x[-2], x[-1], ny, nx, out, J if want_jac else J[:0]
        )
        if want_jac:
            J[:, 4] *= 2 * sz * sz
            J[:, 5] *= 2 * sxy * sxy
            J[:] *= w[:, None]
        return (y - out) * w

    def normal_equations(r):
        Jg = J[:, 4:]
        D = np.zeros((nd, 4, 4))
        B = np.zeros((nd, 4, 4))
        gd = np.zeros((nd, 4))
        _droplet_blocks(local, J, r, D, B, gd)
        return D, B, Jg.T @ Jg, gd, Jg.T @ r

    def solve(D, B, G, gd, gg, lam):
        Dl = D + lam * (D * np.eye(4)) + 1e-12 * np.eye(4)
        Dinv = np.linalg.inv(Dl)
        DinvB = Dinv @ B
        Gl = G + lam * np.diag(np.diag(G))
        schur = Gl - np.einsum("nab,nac->bc", B, DinvB)
        rhs = gg - np.einsum("nab,na->b", B, np.einsum("nab,nb->na", Dinv, gd))
        dg = np.linalg.solve(schur, rhs)
        dd = np.einsum("nab,nb->na", Dinv, gd - np.einsum("nab,b->na", B, dg))
        return np.concatenate([dd.ravel(), dg]), schur

    r = evaluate(x, True)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iterations):
        D, B, G, gd, gg = normal_equations(r)
        while True:
            step, _ = solve(D, B, G, gd, gg, lam)
            # a droplet barely inside the image can be ill-determined: cap its step (um)
            step[: 4 * nd] = np.clip(step[: 4 * nd], -0.3, 0.3)
            step[4 * nd : 4 * nd + 2] = np.clip(step[4 * nd : 4 * nd + 2], -0.3, 0.3)
            r_new = evaluate(x + step, False)
            cost_new = float(r_new @ r_new)
            if cost_new <= cost or lam > 1e8:
                break
            lam *= 10
        if cost_new > cost:
            break
        x = x + step
        done = cost - cost_new < tolerance * cost
        cost = cost_new
        lam = max(lam / 10, 1e-9)
        r = evaluate(x, True)
        if done:
            break
    D, B, G, gd, gg = normal_equations(r)
    _, schur = solve(D, B, G, gd, gg, 0.0)
    return x, r, np.linalg.inv(schur)


#: trial scales of the facet areas for the shape fit of :func:`calibrate_facet_sheet`: a
#: wide grid while the sheet brightness may be far off, then a fine one (a parabola through
#: the wide grid's points reads the areas 3 % high, measured on rendered stacks)
AREA_SCALES = (0.25, 0.4, 0.63, 1.0, 1.6, 2.5, 4.0)
AREA_SCALES_FINE = (0.61, 0.72, 0.85, 1.0, 1.18, 1.39, 1.64)


@dataclass
class FacetCalibration:
    """Sheet brightness S = (I_facet - I_drop) t of the facets, measured on the stack.

    Attributes
    ----------
    sheet_grey_um, sheet_se_grey_um : float
        S and its standard error (grey levels x um).
    assumed_sheet_grey_um : float
        S the areas were measured with before the calibration.
    n_facets : int
        Laterally resolved facets that entered the median.
    log_ratio_spread : float
        Robust standard deviation of ln(A_integrated / A_shape) over those facets: a few
        tenths when the facets are discs; much more when the shape model does not hold.
    """

    sheet_grey_um: float
    sheet_se_grey_um: float
    assumed_sheet_grey_um: float
    n_facets: int
    log_ratio_spread: float

    def summary(self):
        return asdict(self)


def resolved_facets(stack, contacts, min_resolution=1.5, min_significance=20.0):
    """Facets whose radius exceeds ``min_resolution`` times the in-plane blur (geometric
    mean of its two axes), bright far above the noise, inside the image and unsaturated:
    their in-plane extent is seen."""
    from .reconstruction import effective_sigma_um

    sig2 = effective_sigma_um(stack.psf_sigma_um, stack.voxel_size_um) ** 2
    n = contacts.normals
    # in the facet plane: the horizontal axis sees the lateral blur, the other one a mixture
    lateral = sig2[1:].max()
    tilted = lateral + (sig2[0] - lateral) * (1 - n[:, 0] ** 2)
    blur = (lateral * tilted) ** 0.25
    radius = np.sqrt(np.clip(contacts.area_mea_um2, 0, None) / np.pi)
    return (
        contacts.inside
        & ~contacts.saturated
        & (contacts.significance >= min_significance)
        & (radius >= min_resolution * blur)
    )


def calibrate_facet_sheet(
    stack,
    contacts,
    image_model,
    facet_contrast_grey,
    thickness_um,
    sheet_grey_um,
    min_facets=8,
    scales=AREA_SCALES,
    **selection,
):
    """Measure the facets' sheet brightness from the shapes of the laterally resolved ones.

    The integrated estimator gives A_int = E / S with E the facet's integrated excess
    brightness: its scale rests on S. For a facet whose in-plane extent is resolved, the
    extent itself gives the area: discs of areas lambda A_int (``scales``) are rendered
    and matched to the residual image, and the best lambda (a parabola through the matched
    filter's explained variance in ln lambda) gives A_shape = lambda A_int, whatever the
    brightness. Then S = S_assumed median(A_int / A_shape).

    Parameters
    ----------
    stack : Stack
    contacts : contacts.Contacts
        Areas measured with ``sheet_grey_um``.
    image_model : ndarray, float32
        Spheres plus every facet at its measured area (grey levels).
    facet_contrast_grey, thickness_um : float
        The facet model the areas were measured with (I_facet - I_drop, and thickness).
    sheet_grey_um : float
        S_assumed = facet_contrast_grey * thickness_um.
    min_facets : int
        Fewer resolved facets give no calibration (None).
    scales : sequence of float
        Trial scales lambda, geometric, centred on 1.
    **selection
        Passed to :func:`resolved_facets`.

    Returns
    -------
    FacetCalibration or None
    """
    from .contacts import match_facets, subset
    from .reconstruction import render_facets

    big = resolved_facets(stack, contacts, **selection)
    if big.sum() < min_facets:
        return None
    sub = subset(contacts, big)
    area = sub.area_mea_um2

    def template(scale):
        return facet_contrast_grey * render_facets(
            stack.shape,
            stack.voxel_size_um,
            stack.psf_sigma_um,
            sub.points_um,
            sub.normals,
            scale * area,
            thickness_um,
        )

    own = template(1.0)
    # each resolved facet's own signal back into the residual, its neighbours' left out
    resid = stack.image.astype(np.float32) - image_model + own
    scores = []
    for s in scales:
        t = own if s == 1.0 else template(s)
        rt, tt = match_facets(stack, sub, resid, t)
        scores.append(rt**2 / np.maximum(tt, 1e-12))
    scores = np.array(scores)
    x = np.log(scales)
    best = np.argmax(scores, axis=0)
    interior = (best > 0) & (best < len(scales) - 1)
    k = np.clip(best, 1, len(scales) - 2)
    cols = np.arange(len(area))
    y0, y1, y2 = scores[k - 1, cols], scores[k, cols], scores[k + 1, cols]
    h = x[1] - x[0]
    curv = y0 - 2 * y1 + y2
    shift = np.where(curv < 0, 0.5 * h * (y0 - y2) / np.where(curv < 0, curv, -1), 0.0)
    log_scale = x[k] + np.clip(shift, -h, h)
    # a best scale at the end of the grid is not bracketed: that facet is not a resolved disc
    log_ratio = -log_scale[interior]
    if len(log_ratio) < min_facets:
        return None
    med = float(np.median(log_ratio))
    spread = float(1.4826 * np.median(np.abs(log_ratio - med)))
    se = 1.2533 * spread / np.sqrt(len(log_ratio))
    sheet = sheet_grey_um * np.exp(med)
    return FacetCalibration(
        float(sheet), float(sheet * se), float(sheet_grey_um), int(len(log_ratio)), spread
    )
