"""Contact facets: geometry of the overlap and the measured area A_mea.

A facet is a thin bright disc in the radical plane of two overlapping droplets. Blurred by
the PSF (sigma_z ~ 3 sigma_xy) it loses most of its peak brightness, so a threshold would
undercount it; the blur conserves the integral, so we integrate the excess brightness
I - M over a cylinder around the plane, where M is the exact sphere-union model
(``reconstruction.render_image_model``, levels from the annealing), and divide by the sheet
brightness S = (I_facet - I_drop) t of a facet of thickness t:

    A_mea = sum_cylinder (I - M) dV / S.

S is an imaging calibration (facet grey level, default 210 from the paper, and thickness);
an error in it rescales every A_mea by one factor and so changes a, not b.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .packing import overlapping_pairs
from .reconstruction import effective_sigma_um
from .synth import contact_geometry


@dataclass
class Contacts:
    """Candidate contacts (pairs of overlapping reconstructed spheres) and their facets.

    Attributes
    ----------
    pairs : ndarray, shape (P, 2)
        Droplet indices (i < j).
    reduced_radius_um, xi_um : ndarray, shape (P,)
        R = 2 R1 R2/(R1 + R2) and half overlap of the reconstruction.
    area_cal_um2 : ndarray
        pi R xi (paper Eq. 6).
    area_mea_um2, area_sigma_um2 : ndarray
        Integrated facet area and its noise standard deviation.
    inside : ndarray of bool
        The integration cylinder lies inside the image.
    saturated : ndarray of bool
        A voxel of the cylinder is at 255.
    points_um, normals : ndarray, shape (P, 3)
    circle_radius_um : ndarray
        Radius of the sphere-sphere intersection circle.
    area_cal_sigma_um2 : ndarray or None
        Standard error of A_cal from the droplets' covariances (after the polish only).
    """

    pairs: np.ndarray
    reduced_radius_um: np.ndarray
    xi_um: np.ndarray
    area_cal_um2: np.ndarray
    area_mea_um2: np.ndarray
    area_sigma_um2: np.ndarray
    inside: np.ndarray
    saturated: np.ndarray
    points_um: np.ndarray
    normals: np.ndarray
    circle_radius_um: np.ndarray
    area_cal_sigma_um2: np.ndarray = None

    @property
    def significance(self):
        return self.area_mea_um2 / np.maximum(self.area_sigma_um2, 1e-300)


@numba.njit(parallel=True, cache=True)
def _integrate_cylinders(
    excess,
    image,
    mask,
    points,
    normals,
    rho_max,
    half_width,
    vox,
    sums,
    counts,
    n_saturated,
    n_outside,
):
    """Per cylinder: sum of ``excess`` over the masked voxels inside it, their count, and the
    saturated and out-of-image voxels. Cylinders in parallel (each writes its own entries)."""
    nz, ny, nx = excess.shape
    dims = (nz, ny, nx)
    for i in numba.prange(points.shape[0]):
        reach = rho_max[i] + half_width[i]
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for a in range(3):
            lo[a] = int(math.floor((points[i, a] - reach) / vox[a] - 0.5))
            hi[a] = int(math.ceil((points[i, a] + reach) / vox[a] + 0.5)) + 1
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        s_acc = 0.0
        c_acc = 0
        sat = 0
        out = 0
        for iz in range(lo[0], hi[0]):
            dz = (iz + 0.5) * vox[0] - points[i, 0]
            for iy in range(lo[1], hi[1]):
                dy = (iy + 0.5) * vox[1] - points[i, 1]
                for ix in range(lo[2], hi[2]):
                    dx = (ix + 0.5) * vox[2] - points[i, 2]
                    s = dz * n0 + dy * n1 + dx * n2
                    if abs(s) > half_width[i]:
                        continue
                    qz, qy, qx = dz - s * n0, dy - s * n1, dx - s * n2
                    if qz * qz + qy * qy + qx * qx > rho_max[i] * rho_max[i]:
                        continue
                    if (
                        iz < 0
                        or iy < 0
                        or ix < 0
                        or iz >= dims[0]
                        or iy >= dims[1]
                        or ix >= dims[2]
                    ):
                        out += 1
                        continue
                    if not mask[iz, iy, ix]:
                        continue
                    s_acc += excess[iz, iy, ix]
                    c_acc += 1
                    if image[iz, iy, ix] == 255:
                        sat += 1
        sums[i] = s_acc
        counts[i] = c_acc
        n_saturated[i] = sat
        n_outside[i] = out


@numba.njit(parallel=True, cache=True)
def _match_cylinders(
    resid, template, image, points, normals, rho_max, half_width, vox, sum_rt, sum_tt
):
    """Per cylinder: sum of resid * template and template^2 (matched filter). Cylinders in
    parallel."""
    nz, ny, nx = resid.shape
    for i in numba.prange(points.shape[0]):
        reach = rho_max[i] + half_width[i]
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        dims = (nz, ny, nx)
        for a in range(3):
            lo[a] = max(0, int(math.floor((points[i, a] - reach) / vox[a] - 0.5)))
            hi[a] = min(dims[a], int(math.ceil((points[i, a] + reach) / vox[a] + 0.5)) + 1)
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        rt = 0.0
        tt = 0.0
        for iz in range(lo[0], hi[0]):
            dz = (iz + 0.5) * vox[0] - points[i, 0]
            for iy in range(lo[1], hi[1]):
                dy = (iy + 0.5) * vox[1] - points[i, 1]
                for ix in range(lo[2], hi[2]):
                    dx = (ix + 0.5) * vox[2] - points[i, 2]
                    s = dz * n0 + dy * n1 + dx * n2
                    if abs(s) > half_width[i]:
                        continue
                    qz, qy, qx = dz - s * n0, dy - s * n1, dx - s * n2
                    if qz * qz + qy * qy + qx * qx > rho_max[i] * rho_max[i]:
                        continue
                    if image[iz, iy, ix] == 255:
                        continue
                    t = template[iz, iy, ix]
                    rt += resid[iz, iy, ix] * t
                    tt += t * t
        sum_rt[i] = rt
        sum_tt[i] = tt


def match_facets(stack, contacts, residual, template):
    """Matched-filter sums per contact cylinder: (sum r t, sum t^2).

    ``template`` is the facet model (grey levels) at the current areas; with r = I - M - F the
    amplitude update is A <- A (1 + sum r t / sum t^2). Weighting by the facet's own blurred
    profile keeps the droplet surfaces that cross a cylinder (where a few nm of radius error
    leave residuals) out of the estimate, and is the least-noisy linear estimator.
    """
    P = len(contacts.pairs)
    rt = np.zeros(P)
    tt = np.zeros(P)
    if P:
        rho_max, half_width = _cylinders(
            stack, contacts.points_um, contacts.normals, contacts.circle_radius_um
        )
        _match_cylinders(
            residual.astype(np.float32),
            template.astype(np.float32),
            stack.image,
            np.ascontiguousarray(contacts.points_um),
            np.ascontiguousarray(contacts.normals),
            rho_max,
            half_width,
            np.asarray(stack.voxel_size_um, float),
            rt,
            tt,
        )
    return rt, tt


@numba.njit(cache=True)
def _mark_cylinders(mask, points, normals, rho_max, half_width, vox):
    nz, ny, nx = mask.shape
    dims = (nz, ny, nx)
    for i in range(points.shape[0]):
        reach = rho_max[i] + half_width[i]
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for a in range(3):
            lo[a] = max(0, int(math.floor((points[i, a] - reach) / vox[a] - 0.5)))
            hi[a] = min(dims[a], int(math.ceil((points[i, a] + reach) / vox[a] + 0.5)) + 1)
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        for iz in range(lo[0], hi[0]):
            dz = (iz + 0.5) * vox[0] - points[i, 0]
            for iy in range(lo[1], hi[1]):
                dy = (iy + 0.5) * vox[1] - points[i, 1]
                for ix in range(lo[2], hi[2]):
                    dx = (ix + 0.5) * vox[2] - points[i, 2]
                    s = dz * n0 + dy * n1 + dx * n2
                    if abs(s) > half_width[i]:
                        continue
                    qz, qy, qx = dz - s * n0, dy - s * n1, dx - s * n2
                    if qz * qz + qy * qy + qx * qx <= rho_max[i] * rho_max[i]:
                        mask[iz, iy, ix] = True


def _cylinders(stack, points, normals, rc):
    sig2 = effective_sigma_um(stack.psf_sigma_um, stack.voxel_size_um) ** 2
    sigma_n = np.sqrt(normals**2 @ sig2)
    # largest in-plane variance (the in-plane direction closest to z)
    sig_in = np.sqrt(sig2[1:].max() + (sig2[0] - sig2[1:].max()) * (1 - normals[:, 0] ** 2))
    return np.maximum(rc, 0) + 3.0 * sig_in, 3.0 * sigma_n + 0.3


def facet_cylinder_mask(stack, centres_um, radii_um):
    """Voxels inside the integration cylinder of any overlapping pair (where facets can be)."""
    c = np.asarray(centres_um, float)
    r = np.asarray(radii_um, float)
    pairs, _, _ = overlapping_pairs(c, r)
    mask = np.zeros(stack.shape, bool)
    if len(pairs):
        points, normals, rc = contact_geometry(
            c[pairs[:, 0]], c[pairs[:, 1]], r[pairs[:, 0]], r[pairs[:, 1]]
        )
        rho_max, half_width = _cylinders(stack, points, normals, rc)
        _mark_cylinders(
            mask,
            np.ascontiguousarray(points),
            np.ascontiguousarray(normals),
            rho_max,
            half_width,
            np.asarray(stack.voxel_size_um, float),
        )
    return mask


def measure_contacts(
    stack, centres_um, radii_um, model, noise_grey, facet_sheet_grey_um, pairs=None, mask=None
):
    """Find overlapping pairs of reconstructed spheres and integrate their facets.

    Parameters
    ----------
    stack : Stack
    centres_um, radii_um : ndarray
        Reconstructed droplets.
    model : ndarray, float32, shape stack.shape
        Sphere-union image model without facets.
    noise_grey : float
        Per-voxel noise standard deviation.
    facet_sheet_grey_um : float
        S = (I_facet - I_drop) * thickness, grey levels times micrometres.
    pairs : ndarray, shape (P, 2), optional
        Evaluate these pairs instead of the overlapping ones (e.g. to compare two
        reconstructions on the same contacts).
    mask : ndarray of bool, optional
        Integrate only these voxels (default: all).

    Returns
    -------
    Contacts
    """
    c = np.asarray(centres_um, float)
    r = np.asarray(radii_um, float)
    if pairs is None:
        pairs, reduced, xi = overlapping_pairs(c, r)
    else:
        pairs = np.asarray(pairs, int).reshape(-1, 2)
        d = np.linalg.norm(c[pairs[:, 1]] - c[pairs[:, 0]], axis=1)
        r1, r2 = r[pairs[:, 0]], r[pairs[:, 1]]
        xi = (r1 + r2 - d) / 2
        reduced = 2 * r1 * r2 / (r1 + r2)
    P = len(pairs)
    if P == 0:
        z = np.zeros(0)
        return Contacts(
            pairs.reshape(0, 2),
            z,
            z,
            z,
            z,
            z,
            z.astype(bool),
            z.astype(bool),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            z,
        )
    points, normals, rc = contact_geometry(
        c[pairs[:, 0]], c[pairs[:, 1]], r[pairs[:, 0]], r[pairs[:, 1]]
    )
    rho_max, half_width = _cylinders(stack, points, normals, rc)
    excess = stack.image.astype(np.float32) - model
    sums = np.zeros(P)
    counts = np.zeros(P, np.int64)
    n_sat = np.zeros(P, np.int64)
    n_out = np.zeros(P, np.int64)
    if mask is None:
        mask = np.ones(stack.shape, np.uint8)
    _integrate_cylinders(
        excess,
        stack.image,
        mask.astype(np.uint8),
        np.ascontiguousarray(points),
        np.ascontiguousarray(normals),
        rho_max,
        half_width,
        np.asarray(stack.voxel_size_um, float),
        sums,
        counts,
        n_sat,
        n_out,
    )
    dv = stack.voxel_volume_um3
    area = sums * dv / facet_sheet_grey_um
    sigma = noise_grey * np.sqrt(np.maximum(counts, 1)) * dv / facet_sheet_grey_um
    return Contacts(
        pairs,
        reduced,
        xi,
        np.pi * reduced * xi,
        area,
        sigma,
        n_out == 0,
        n_sat > 0,
        points,
        normals,
        rc,
    )


def subset(contacts, mask):
    """The contacts selected by a boolean mask (every per-contact array cut alike)."""
    from dataclasses import fields

    out = {}
    for f in fields(contacts):
        v = getattr(contacts, f.name)
        out[f.name] = v[mask] if isinstance(v, np.ndarray) else v
    return Contacts(**out)
