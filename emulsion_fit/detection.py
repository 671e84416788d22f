"""Droplet detection: grey levels, watershed of the distance transform, radius from volume.

Every length is physical: the distance transform, the peak footprint and the region
properties use the per-axis voxel size (anisotropic voxels, z coarser than x, y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.feature import peak_local_max
from skimage.filters import threshold_otsu
from skimage.segmentation import watershed

from . import StackError


@dataclass
class GreyLevels:
    """Grey levels of the image classes and the per-voxel noise (grey levels)."""

    background: float
    droplet: float
    noise: float
    saturated_fraction: float


@dataclass
class Droplets:
    """Detected droplets.

    Attributes
    ----------
    centres_um : ndarray, shape (N, 3)
        (z, y, x), micrometres; voxel (0, 0, 0) spans [0, d).
    radii_um : ndarray, shape (N,)
        Undeformed radius from the region volume, R = (3 V / 4 pi)^(1/3); for droplets cut by
        the border, the maximum of the distance transform instead.
    cut_by_border : ndarray of bool, shape (N,)
    labels : ndarray of int32, shape (nz, ny, nx)
        Watershed regions (0 = background).
    """

    centres_um: np.ndarray
    radii_um: np.ndarray
    cut_by_border: np.ndarray
    labels: np.ndarray


def estimate_grey_levels(stack):
    """Background and droplet grey levels (Otsu split of the smoothed image) and noise.

    Raises
    ------
    StackError
        For a constant image or one without droplet contrast.
    """
    img = stack.image
    where = stack.path or "<memory>"
    lo, hi = int(img.min()), int(img.max())
    if lo == hi:
        raise StackError(f"{where}: image is constant (every voxel = {lo}); no droplets to detect")
    smooth = ndimage.gaussian_filter(img.astype(np.float32), 1.0)
    t = threshold_otsu(smooth)
    # in a dense packing the blurred gaps are brighter than the background, so the
    # background is the darkest percentile, not the median of the dark class
    bg = float(np.percentile(smooth, 1))
    drop = float(np.median(smooth[smooth > t]))
    # noise from the difference of neighbouring voxels along x inside droplets
    diff = np.diff(img.astype(np.float32), axis=2)
    inside = (smooth[:, :, 1:] > t) & (smooth[:, :, :-1] > t)
    d = diff[inside] if inside.any() else diff.ravel()
    noise = float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2))
    sat = float(np.mean(img == 255))
    if drop - bg < 3 * max(noise, 1.0):
        raise StackError(
            f"{where}: droplet/background contrast {drop - bg:.1f} grey levels is below "
            f"3x the noise ({noise:.1f}); no droplets to detect"
        )
    return GreyLevels(bg, drop, max(noise, 0.5), sat)


def _ellipsoid_footprint(radius_um, voxel_size_um):
    half = np.maximum(1, np.floor(radius_um / np.asarray(voxel_size_um))).astype(int)
    zz, yy, xx = np.ogrid[-half[0] : half[0] + 1, -half[1] : half[1] + 1, -half[2] : half[2] + 1]
    v = np.asarray(voxel_size_um)
    return (zz * v[0]) ** 2 + (yy * v[1]) ** 2 + (xx * v[2]) ** 2 <= radius_um**2


def detect_droplets(
    stack, levels=None, min_radius_um=1.0, max_radius_um=15.0, min_separation_um=2.0
):
    """Detect droplets in a stack.

    Parameters
    ----------
    stack : Stack
    levels : GreyLevels, optional
    min_radius_um, max_radius_um : float
        Plausible radii. A median detected radius outside this range means a wrong
        ``voxel_size_um`` and raises.
    min_separation_um : float
        Radius of the footprint within which a distance-transform maximum must be the largest.

    Returns
    -------
    Droplets
    """
    where = stack.path or "<memory>"
    if levels is None:
        levels = estimate_grey_levels(stack)
    v = stack.voxel_size_um
    smooth = ndimage.gaussian_filter(stack.image.astype(np.float32), 1.0)
    binary = smooth > 0.5 * (levels.background + levels.droplet)
    binary = ndimage.binary_fill_holes(binary)
    edt = ndimage.distance_transform_edt(binary, sampling=v)
    fp = _ellipsoid_footprint(min_separation_um, v)
    peaks = peak_local_max(
        edt,
        footprint=fp,
        threshold_abs=0.5 * min_radius_um,
        exclude_border=False,
        labels=ndimage.label(binary)[0],
    )
    if len(peaks) == 0:
        raise StackError(
            f"{where}: no droplet of radius >= {min_radius_um} um found "
            f"(check voxel_size_um={v.tolist()})"
        )
    markers = np.zeros(stack.shape, np.int32)
    markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
    labels = watershed(-edt, markers, mask=binary).astype(np.int32)
    n = len(peaks)
    idx = np.arange(1, n + 1)
    counts = ndimage.sum_labels(np.ones_like(labels), labels, idx)
    com = np.array(ndimage.center_of_mass(np.ones_like(labels), labels, idx)).reshape(-1, 3)
    centres = (com + 0.5) * v
    volume = counts * stack.voxel_volume_um3
    r_volume = (3 * volume / (4 * np.pi)) ** (1 / 3)
    r_edt = ndimage.maximum(edt, labels, idx)
    # regions touching a face of the image are cut: their volume underestimates R
    border = np.zeros(n, bool)
    for ax in range(3):
        for sl in (0, -1):
            face = np.take(labels, sl, axis=ax)
            u = np.unique(face)
            border[u[u > 0] - 1] = True
    # refine with a sphere fitted to each region's free surface (the half-level crossings
    # towards the background): unbiased by neighbours, and valid for droplets cut by the border
    thr = 0.5 * (levels.background + levels.droplet)
    fit_c, fit_r, n_pts, fit_res = fit_free_surfaces(labels, smooth, thr, v, n)
    well = (n_pts >= 100) & np.isfinite(fit_res) & (fit_r > 0)
    if well.sum() >= 3:
        # round droplets look round only with the right voxel size: elongated ones fit badly
        rel = float(np.median(fit_res[well] / fit_r[well]))
        if rel > 0.08:
            raise StackError(
                f"{where}: droplet surfaces deviate from spheres by {100 * rel:.0f} % of "
                f"R (expected < 8 %); voxel_size_um={v.tolist()} is probably wrong "
                "(order is [dz, dy, dx], micrometres)"
            )
    ok = (n_pts >= 30) & (fit_r >= 0.5 * min_radius_um) & (fit_r <= max_radius_um)
    ok &= np.linalg.norm(fit_c - centres, axis=1) < np.maximum(fit_r, r_volume)
    if ok.sum() >= 3:
        ok &= fit_r < 1.6 * np.median(fit_r[ok])
    centres = np.where(ok[:, None], fit_c, np.where(border[:, None], (peaks + 0.5) * v, centres))
    radii = np.where(ok, fit_r, np.where(border, np.maximum(r_edt, r_volume), r_volume))
    keep = ok | ((r_volume >= 0.5 * min_radius_um) & ~border)
    # two regions of one droplet (a plateau of the distance transform) fit the same sphere
    order = np.argsort(-n_pts)
    for a_i, i in enumerate(order):
        if not keep[i]:
            continue
        for j in order[a_i + 1 :]:
            if keep[j] and np.linalg.norm(centres[i] - centres[j]) < 0.5 * min(radii[i], radii[j]):
                keep[j] = False
                labels[labels == j + 1] = i + 1
    interior = keep & ~border
    ref = interior if interior.sum() >= 3 else keep
    if ref.any():
        med = float(np.median(radii[ref]))
        if not (min_radius_um <= med <= max_radius_um):
            raise StackError(
                f"{where}: median droplet radius {med:.3g} um outside "
                f"[{min_radius_um}, {max_radius_um}] um; check voxel_size_um={v.tolist()}"
            )
    remap = np.zeros(n + 1, np.int32)
    remap[idx[keep]] = np.arange(1, keep.sum() + 1)
    labels = remap[labels]
    n_keep = int(keep.sum())
    border = np.zeros(n_keep, bool)
    for ax in range(3):
        for sl in (0, -1):
            u = np.unique(np.take(labels, sl, axis=ax))
            border[u[u > 0] - 1] = True
    # a droplet whose fitted sphere crosses the image box is cut even if its region is not
    ext = np.asarray(stack.shape) * v
    cr, rr = centres[keep], radii[keep]
    border |= np.any((cr - rr[:, None] < 0) | (cr + rr[:, None] > ext), axis=1)
    return Droplets(cr, rr, border, labels)


def fit_free_surfaces(labels, smooth, threshold, voxel_size_um, n_regions):
    """Least-squares sphere through each region's sub-voxel crossings of ``threshold``.

    A crossing is located by linear interpolation between a voxel of region l and a
    background neighbour along each axis; the sphere solves |x|^2 = 2 c.x + (R^2 - |c|^2)
    (algebraic fit, exact for points on a sphere).

    Returns
    -------
    centres_um : ndarray, shape (n_regions, 3)
    radii_um : ndarray, shape (n_regions,)
    n_points : ndarray of int, shape (n_regions,)
    residual_um : ndarray, shape (n_regions,)
        Root-mean-square distance of the crossings from the fitted sphere.
    """
    pts, labs = [], []
    v = np.asarray(voxel_size_um, float)
    for ax in range(3):
        for step in (1, -1):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            if step == 1:
                a[ax], b[ax] = slice(0, -1), slice(1, None)
            else:
                a[ax], b[ax] = slice(1, None), slice(0, -1)
            la, lb = labels[tuple(a)], labels[tuple(b)]
            m = (la > 0) & (lb == 0)
            idx = np.argwhere(m)
            sa = smooth[tuple(a)][m]
            sb = smooth[tuple(b)][m]
            t = np.clip((sa - threshold) / np.maximum(sa - sb, 1e-6), 0, 1)
            base = idx.astype(float)
            if step == -1:
                base[:, ax] += 1
            base[:, ax] += step * t
            pts.append((base + 0.5) * v)
            labs.append(la[m])
    pts = np.concatenate(pts)
    labs = np.concatenate(labs)
    centres = np.zeros((n_regions, 3))
    radii = np.zeros(n_regions)
    residual = np.full(n_regions, np.inf)
    counts = np.bincount(labs, minlength=n_regions + 1)[1:]
    order = np.argsort(labs, kind="stable")
    pts, labs = pts[order], labs[order]
    bounds = np.concatenate([[0], np.cumsum(counts)])
    for k in range(n_regions):
        p = pts[bounds[k] : bounds[k + 1]]
        if len(p) < 10:
            continue
        A = np.hstack([2 * p, np.ones((len(p), 1))])
        y = np.sum(p * p, axis=1)
        sol, *_ = np.linalg.lstsq(A, y, rcond=None)
        c = sol[:3]
        r2 = sol[3] + c @ c
        if r2 > 0:
            centres[k], radii[k] = c, np.sqrt(r2)
            residual[k] = np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - radii[k]) ** 2))
    return centres, radii, counts, residual
