"""A compressed polydisperse sphere packing to image (independent of ``dem``).

Spheres are drawn at random in a periodic cube at the requested nominal volume fraction
phi = sum(4/3 pi R^3) / L^3 and relaxed with FIRE (Bitzek et al., PRL 97, 170201, 2006)
on the harmonic overlap energy E = sum_pairs (R_i + R_j - d_ij)^2 / 2 until the largest
net force is below ``force_tol_um`` times the mean overlap. Above jamming (phi_c ~ 0.64)
the relaxed packing keeps overlaps that grow with phi - phi_c: these are the contacts.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import StackError


def draw_radii(n, mean_radius_um, polydispersity, rng):
    """Radii from a lognormal with the given mean and relative standard deviation."""
    if polydispersity <= 0:
        return np.full(n, float(mean_radius_um))
    s2 = np.log1p(polydispersity**2)
    mu = np.log(mean_radius_um) - s2 / 2
    return np.exp(rng.normal(mu, np.sqrt(s2), n))


def make_packing(
    box_length_um,
    volume_fraction,
    mean_radius_um=3.4,
    polydispersity=0.1,
    seed=0,
    max_iterations=20000,
    force_tol=1e-3,
):
    """Relaxed, overlapping sphere packing in a periodic cube.

    Parameters
    ----------
    box_length_um : float
        Side L of the periodic cube, micrometres.
    volume_fraction : float
        Nominal phi = sum of sphere volumes / L^3, in (0.05, 0.95).
    mean_radius_um : float
        Mean undeformed radius (paper: 3.4 um).
    polydispersity : float
        Relative standard deviation of the radii.
    seed : int
    max_iterations : int
    force_tol : float
        Stop when max |F| < force_tol * mean overlap (forces in units of overlap length).

    Returns
    -------
    centres_um : ndarray, shape (N, 3)
        (z, y, x) positions in [0, L).
    radii_um : ndarray, shape (N,)
    info : dict
        Iterations used, final max force, mean overlap.
    """
    if not (0.05 < volume_fraction < 0.95):
        raise StackError(f"volume_fraction={volume_fraction} must lie in (0.05, 0.95)")
    rng = np.random.default_rng(seed)
    L = float(box_length_um)
    v_box = L**3
    v_mean = 4 / 3 * np.pi * mean_radius_um**3 * (1 + 3 * polydispersity**2)
    n = max(1, int(round(volume_fraction * v_box / v_mean)))
    radii = draw_radii(n, mean_radius_um, polydispersity, rng)
    # rescale so that the nominal volume fraction is exact
    radii *= (volume_fraction * v_box / (4 / 3 * np.pi * np.sum(radii**3))) ** (1 / 3)
    x = rng.uniform(0, L, (n, 3))
    if n == 1:
        return x, radii, {"iterations": 0, "max_force": 0.0, "mean_overlap_um": 0.0}

    # a pair must not touch through two periodic images: L > 2 (R_i + R_j)
    if L <= 4 * radii.max():
        raise StackError(
            f"box_length_um={L} is too small for radii up to {radii.max():.2f} um; "
            "need box_length_um > 4 R_max"
        )
    skin = min(0.3 * mean_radius_um, 0.99 * (L / 2 - 2 * radii.max()))
    cutoff = 2 * radii.max() + skin

    def pairs_of(pos):
        t = cKDTree(pos, boxsize=L)
        return t.query_pairs(cutoff, output_type="ndarray")

    def forces(pos, pairs):
        d = pos[pairs[:, 1]] - pos[pairs[:, 0]]
        d -= L * np.round(d / L)
        r = np.sqrt(np.sum(d * d, axis=1))
        ov = radii[pairs[:, 0]] + radii[pairs[:, 1]] - r
        m = ov > 0
        fvec = (ov[m] / r[m])[:, None] * d[m]
        f = np.zeros_like(pos)
        for k in range(3):
            f[:, k] -= np.bincount(pairs[m, 0], fvec[:, k], minlength=n)
            f[:, k] += np.bincount(pairs[m, 1], fvec[:, k], minlength=n)
        return f, ov[m]

    # FIRE parameters (Bitzek et al. 2006), unit mass
    dt, dt_max, alpha0 = 0.05, 0.3, 0.1
    alpha, n_pos = alpha0, 0
    v = np.zeros_like(x)
    pairs = pairs_of(x)
    x_ref = x.copy()
    it = 0
    fmax = np.inf
    ov = np.zeros(1)
    for it in range(1, max_iterations + 1):
        if np.max(np.abs(((x - x_ref + L / 2) % L) - L / 2)) > skin / 2:
            pairs = pairs_of(x)
            x_ref = x.copy()
        f, ov = forces(x, pairs)
        fmax = np.max(np.sqrt(np.sum(f * f, axis=1)))
        mean_ov = ov.mean() if ov.size else 0.0
        if mean_ov == 0.0 or fmax < force_tol * mean_ov:
            break
        p = np.sum(f * v)
        if p > 0:
            fn = np.linalg.norm(f)
            v = (1 - alpha) * v + alpha * np.linalg.norm(v) * f / max(fn, 1e-300)
            n_pos += 1
            if n_pos > 5:
                dt = min(dt * 1.1, dt_max)
                alpha *= 0.99
        else:
            v[:] = 0
            dt *= 0.5
            alpha = alpha0
            n_pos = 0
        v += dt * f
        x = (x + dt * v) % L
    return (
        x,
        radii,
        {
            "iterations": it,
            "max_force": float(fmax),
            "mean_overlap_um": float(ov.mean()) if ov.size else 0.0,
        },
    )


def window_copies(centres_um, radii_um, box_length_um, margin_um):
    """Periodic copies of the spheres that reach into the window [-margin, L + margin]^3.

    Returns
    -------
    centres_um : ndarray, shape (M, 3)
    radii_um : ndarray, shape (M,)
    source_index : ndarray, shape (M,), int
        Index of the original sphere each copy comes from.
    shift : ndarray, shape (M, 3), int
        Periodic image (in box lengths) of each copy.
    """
    L = box_length_um
    out_c, out_r, out_s, out_k = [], [], [], []
    for sz in (-1, 0, 1):
        for sy in (-1, 0, 1):
            for sx in (-1, 0, 1):
                s = np.array([sz, sy, sx])
                c = centres_um + L * s
                reach = radii_um + margin_um
                ok = np.all((c + reach[:, None] > 0) & (c - reach[:, None] < L), axis=1)
                idx = np.nonzero(ok)[0]
                out_c.append(c[idx])
                out_r.append(radii_um[idx])
                out_s.append(idx)
                out_k.append(np.repeat(s[None], idx.size, axis=0))
    return (
        np.concatenate(out_c),
        np.concatenate(out_r),
        np.concatenate(out_s),
        np.concatenate(out_k),
    )


def overlapping_pairs(centres_um, radii_um, box_length_um=None):
    """Pairs (i < j) of spheres that overlap, with reduced radius and half overlap.

    Parameters
    ----------
    centres_um : ndarray, shape (N, 3)
    radii_um : ndarray, shape (N,)
    box_length_um : float, optional
        Periodic cube side (minimum-image separations); open space if omitted.

    Returns
    -------
    pairs : ndarray, shape (P, 2), int
    reduced_radius_um : ndarray, shape (P,)
        R = 2 R1 R2 / (R1 + R2) (paper's convention, docs/law_file.md).
    xi_um : ndarray, shape (P,)
        Half overlap xi = (R1 + R2 - |x1 - x2|) / 2 > 0.
    """
    n = len(radii_um)
    if n < 2:
        return np.zeros((0, 2), int), np.zeros(0), np.zeros(0)
    c = np.asarray(centres_um, float)
    if box_length_um is None:
        t = cKDTree(c)
    else:
        c = np.mod(c, box_length_um)
        t = cKDTree(c, boxsize=box_length_um)
    pairs = t.query_pairs(2 * radii_um.max(), output_type="ndarray")
    if pairs.size == 0:
        return np.zeros((0, 2), int), np.zeros(0), np.zeros(0)
    pairs = np.sort(pairs, axis=1)
    d = _separations(c, pairs, box_length_um)
    r1, r2 = radii_um[pairs[:, 0]], radii_um[pairs[:, 1]]
    xi = (r1 + r2 - d) / 2
    m = xi > 0
    pairs, xi = pairs[m], xi[m]
    r1, r2 = r1[m], r2[m]
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order], (2 * r1 * r2 / (r1 + r2))[order], xi[order]


def _separations(centres_um, pairs, box_length_um=None):
    dv = centres_um[pairs[:, 1]] - centres_um[pairs[:, 0]]
    if box_length_um is not None:
        dv -= box_length_um * np.rint(dv / box_length_um)
    return np.linalg.norm(dv, axis=1)


def lens_cap_volume(r, h):
    """Volume of the cap of a sphere of radius r beyond a plane at distance h from its centre."""
    t = np.clip(r - h, 0, 2 * r)
    return np.pi * t**2 * (3 * r - t) / 3


def truncated_volumes(centres_um, radii_um, box_length_um=None):
    """Volume of each sphere cut by the radical planes of the spheres it overlaps (um^3).

    That is the reconstruction's droplet shape: 4/3 pi R^3 minus the caps beyond those planes,
    in closed form. Caps of one droplet that overlap each other, at three-droplet junctions,
    are counted twice: a second-order error in the overlaps. Can be <= 0 for a sphere buried
    in its neighbours.
    """
    c = np.asarray(centres_um, float)
    r = np.asarray(radii_um, float)
    pairs, _, _ = overlapping_pairs(c, r, box_length_um)
    volume = 4 / 3 * np.pi * r**3
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = _separations(c, pairs, box_length_um)
        # distance from each centre to the radical plane; the cap beyond it has height R - h
        h_i = (d**2 + r[i] ** 2 - r[j] ** 2) / (2 * d)
        h_j = d - h_i
        np.subtract.at(volume, i, lens_cap_volume(r[i], h_i))
        np.subtract.at(volume, j, lens_cap_volume(r[j], h_j))
    return volume


def rim_volumes(centres_um, radii_um, rounding_um, box_length_um=None):
    """Volume each droplet loses to its contact lines rounded over ``rounding_um`` (um^3).

    The rounded droplet is smax(s, g; k) < 0, s and g its signed distances to the sphere and
    to a face's plane, smax the polynomial smooth maximum over k. Near a face the two
    distances differ by u = sqrt(rho^2 + h^2) - R (rho from the face's axis, h from the
    centre to the plane), so the droplet lacks a sheet of t = (k / 4) (1 - |u| / k)^2_+. With
    rho drho = (u + R) du its face integral is, m = min((R - h) / k, 1),

        (pi k^2 / 2) [R / 3 + k / 12 + R (1 - (1 - m)^3) / 3 - k (m^2 / 2 - 2 m^3 / 3 + m^4 / 4)],

    pi k^2 R / 3 once the overlap R - h exceeds k: the same for a small face as for a large
    one, which is why the rounding costs small facets most.

    Parameters
    ----------
    centres_um : ndarray, shape (N, 3)
    radii_um : ndarray, shape (N,)
    rounding_um : float
        k; 0 gives zeros.
    box_length_um : float, optional

    Returns
    -------
    ndarray, shape (N,)
    """
    c = np.asarray(centres_um, float)
    r = np.asarray(radii_um, float)
    out = np.zeros(len(r))
    k = float(rounding_um)
    if k <= 0:
        return out
    pairs, _, _ = overlapping_pairs(c, r, box_length_um)
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = _separations(c, pairs, box_length_um)
        h_i = (d**2 + r[i] ** 2 - r[j] ** 2) / (2 * d)
        for side, h in ((i, h_i), (j, d - h_i)):
            R = r[side]
            m = np.clip((R - h) / k, 0.0, 1.0)
            inner = R * (1 - (1 - m) ** 3) / 3 - k * (m**2 / 2 - 2 * m**3 / 3 + m**4 / 4)
            np.add.at(out, side, np.pi * k**2 / 2 * (R / 3 + k / 12 + inner))
    return out


def volume_equivalent_radii(centres_um, radii_um, box_length_um=None, rim_um=0.0, removed_um3=None):
    """Radius of the undeformed ball with each reconstructed droplet's volume.

    The droplet is its sphere cut by the radical planes of the spheres it overlaps
    (:func:`truncated_volumes`), less what its contact lines rounded over ``rim_um`` take
    (:func:`rim_volumes`) and ``removed_um3`` (a film of continuous phase on its faces). A
    liquid droplet keeps its volume when pressed, so this, not the fitted sphere's radius, is
    the radius before deformation; the fitted sphere follows the free surface, which bulges
    out as the faces flatten.

    Parameters
    ----------
    centres_um : ndarray, shape (N, 3)
    radii_um : ndarray, shape (N,)
        Radii of the spheres the droplets are cut from.
    box_length_um : float, optional
        Periodic cube side; open space if omitted.
    rim_um : float
        Rounding width of the contact lines (0: sharp creases).
    removed_um3 : ndarray, shape (N,), optional
        Further volume each droplet lacks (um^3).

    Returns
    -------
    ndarray, shape (N,), micrometres
        NaN where the caps add up to more than the sphere (a droplet buried in its neighbours:
        no volume to speak of, and its contacts are left out).
    """
    volume = truncated_volumes(centres_um, radii_um, box_length_um) - rim_volumes(
        centres_um, radii_um, rim_um, box_length_um
    )
    if removed_um3 is not None:
        volume = volume - removed_um3
    out = np.full(len(volume), np.nan)
    ok = volume > 0
    out[ok] = np.cbrt(volume[ok] * 3 / (4 * np.pi))
    return out


def volume_conserving_radii(centres_um, radii_um, box_length_um=None, tolerance_um=1e-7):
    """Sphere radii R' whose truncated spheres hold the volumes of the undeformed balls.

    The inverse of :func:`volume_equivalent_radii`: a droplet of undeformed radius R pressed
    by its neighbours keeps 4/3 pi R^3, so its free surface bulges to R' > R. Solved by the
    fixed point R' <- R' + (R - R_vol(R')), which converges because R_vol grows with R' at a
    rate between 0 and 1 (the free surface's share of the sphere).

    Parameters
    ----------
    centres_um : ndarray, shape (N, 3)
    radii_um : ndarray, shape (N,)
        Undeformed radii R.
    box_length_um : float, optional
        Periodic cube side; open space if omitted.
    tolerance_um : float
        Largest |R_vol(R') - R| accepted.

    Returns
    -------
    ndarray, shape (N,), micrometres
    """
    r = np.asarray(radii_um, float)
    rp = r.copy()
    for _ in range(200):
        rv = volume_equivalent_radii(centres_um, rp, box_length_um)
        if not np.all(np.isfinite(rv)):
            raise ValueError(
                "volume_conserving_radii: a droplet is buried in its neighbours "
                f"({int(np.sum(~np.isfinite(rv)))} of {len(r)}); lower the volume fraction"
            )
        step = r - rv
        rp = rp + step
        if np.max(np.abs(step)) < tolerance_um:
            return rp
    raise ValueError(
        f"volume_conserving_radii: no convergence (largest step {np.max(np.abs(step)):.2e} um)"
    )
