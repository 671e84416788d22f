"""An independent generator of synthetic confocal stacks of compressed emulsions.

This module is a second, independently written "phantom" generator, meant to test the
analysis on stacks it was not tuned on. Its physics differs on purpose from a
"truncated spheres, uniform disc, Gaussian PSF" model:

Packing
    Polydisperse spheres of undeformed radius ``R_i`` (lognormal or bidisperse) at a
    volume fraction ``volume_fraction`` = sum(4/3 pi R_i^3) / V_box in a periodic box that
    is larger than the imaged window by ``packing_margin_um`` on every side. Starting from
    uniform random centres, a harmonic overlap energy
    ``E = sum_ij 0.5 (1 - d_ij / (R_i + R_j))^2`` is minimised with FIRE (the O'Hern
    quench), which leaves half overlaps ``xi = (R_i + R_j - d) / 2`` of ~0 to ~0.1 R.
Droplet shapes
    ``"volume_conserving"``: droplet i is its Laguerre (power) cell with weights R'_i^2,
    intersected with the ball of radius R'_i >= R_i about its centre; R'_i is solved by
    Newton iterations so that the droplet's volume is 4/3 pi R_i^3 (a liquid droplet keeps
    its volume when pressed). The faces optionally bulge into the larger droplet with the
    Laplace curvature 1/R'_small - 1/R'_large and the face/free-surface edges are rounded
    by a polynomial smooth maximum of the signed distances over ``edge_rounding_um``.
    ``"truncated_spheres"``: the sphere of radius R_i cut by the radical planes of its
    overlapping neighbours (flat faces, sharp edges, volume not conserved).
Facets
    A bright layer on each contact face, centred on the face's apex on the line of centres
    and lying on the (possibly curved) face; lateral profile ``facet_profile`` and a
    Gaussian normal profile of FWHM ``facet_thickness_um``. Lateral distances are chord
    distances ``s`` from the apex measured on the face surface; by Archimedes' theorem the
    face area within chord distance ``s`` of the apex is exactly ``pi s^2`` on a sphere as
    on a plane, so every area below is a true surface area.
Imaging
    The object (grey levels, optional depth attenuation) is point-sampled on a grid
    ``supersample`` times finer than the voxels, blurred by FFT with a Gaussian PSF or a
    Gaussian core with a wide Gaussian tail, binned to voxels, and given Poisson photon
    noise plus Gaussian read noise, then rounded and clipped to uint8.

Coordinates: z, y, x in micrometres; voxel (k, j, i) of the image has its centre at
(k dz, j dy, i dx), so the window covers [-d/2, (n - 1/2) d] along each axis.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numba import njit
from scipy import fft as sfft
from scipy import sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from . import StackError, stack_io
from . import __version__ as _VERSION

GENERATOR = "emulsion_fit.phantom"

#: Every option of :func:`render_phantom` with its default. Units are in the names.
PHANTOM_DEFAULTS = {
    "seed": 0,
    # window and packing
    "box_length_um": 32.0,
    "packing_margin_um": 6.0,
    "radius_distribution": "lognormal",
    "mean_radius_um": 3.0,
    "polydispersity": 0.15,
    "volume_fraction": 0.78,
    "centres_um": None,
    "radii_um": None,
    # droplet shapes
    "shape": "volume_conserving",
    "edge_rounding_um": 0.15,
    "curved_faces": True,
    # planted area law A_cal = a * A_true^b * eps
    "area_prefactor": 2.2,
    "area_exponent": 0.85,
    "area_scatter": 0.08,
    # facets and film
    "facet_profile": "uniform",
    "facet_grading_power": 1.0,
    "facet_edge_width_um": 0.2,
    "facet_thickness_um": 0.25,
    "film": False,
    "film_thickness_um": 0.15,
    # grey levels
    "background_grey": 35.0,
    "droplet_grey": 95.0,
    "facet_grey": 205.0,
    "depth_attenuation_per_um": 0.0,
    # optics and sampling
    "psf_model": "gaussian",
    "psf_sigma_um": (0.6, 0.2, 0.2),
    "psf_tail_fraction": 0.15,
    "psf_tail_width_factor": 2.5,
    "voxel_size_um": (0.3, 0.2, 0.2),
    "supersample": 3,
    # noise
    "noise": True,
    "photons_per_grey": 3.0,
    "read_noise_grey": 2.5,
}

#: The stack of the issue-9 bug report, as closely as this generator allows: truncated
#: spheres at radical planes, a uniform facet disc of the planted area one z-voxel thick,
#: grey levels 35 / 95 / 205, anisotropic Gaussian PSF, Poisson plus read noise, voxels
#: 0.3 x 0.2 x 0.2 um, A_cal = 2.2 A_mea^0.85, about 700 contacts inside a 32 um window.
ISSUE9_STACK = {
    "seed": 9,
    "box_length_um": 32.0,
    "shape": "truncated_spheres",
    # ~700 contacts in the window at the compression of a paper-like emulsion (a looser
    # packing reaches 700 only with overlaps of tens of nanometres, below any reconstruction)
    "volume_fraction": 0.78,
    "mean_radius_um": 3.4,
    "facet_profile": "uniform",
    "facet_thickness_um": 0.3,
    "psf_model": "gaussian",
    "psf_sigma_um": (0.6, 0.2, 0.2),
    "voxel_size_um": (0.3, 0.2, 0.2),
    "background_grey": 35.0,
    "droplet_grey": 95.0,
    "facet_grey": 205.0,
    "area_prefactor": 2.2,
    "area_exponent": 0.85,
    "film": False,
}

_CHOICES = {
    "radius_distribution": ("lognormal", "bidisperse"),
    "shape": ("volume_conserving", "truncated_spheres"),
    "facet_profile": ("uniform", "graded", "soft_edge"),
    "psf_model": ("gaussian", "widefield_tail"),
}
_RANGES = {  # inclusive [lo, hi]
    "box_length_um": (5.0, 100.0),
    "packing_margin_um": (0.0, 30.0),
    "mean_radius_um": (1.0, 10.0),
    "polydispersity": (0.0, 0.4),
    "volume_fraction": (0.6, 0.9),
    "edge_rounding_um": (0.0, 0.5),
    "area_prefactor": (0.01, 100.0),
    "area_exponent": (0.2, 3.0),
    "area_scatter": (0.0, 1.0),
    "facet_grading_power": (0.25, 4.0),
    "facet_edge_width_um": (0.02, 1.0),
    "facet_thickness_um": (0.1, 0.6),
    "film_thickness_um": (0.02, 0.4),
    "background_grey": (0.0, 255.0),
    "droplet_grey": (0.0, 255.0),
    "facet_grey": (0.0, 255.0),
    "depth_attenuation_per_um": (0.0, 0.2),
    "psf_tail_fraction": (0.0, 0.5),
    "psf_tail_width_factor": (1.2, 5.0),
    "photons_per_grey": (0.05, 1000.0),
    "read_noise_grey": (0.0, 50.0),
}
_TRIPLE_RANGES = {"psf_sigma_um": (0.02, 2.0), "voxel_size_um": (0.05, 1.0)}
_INT_RANGES = {"seed": (0, 2**63 - 1), "supersample": (1, 6)}
_BOOLS = ("curved_faces", "film", "noise")
_RADIUS_RANGE_UM = (0.3, 20.0)  # explicit droplets
_MAX_EXPLICIT = 20000

# constraint kinds of a droplet with respect to one of its faces
_PLANE, _IN_BALL, _OUT_BALL = 0, 1, 2
# columns of the per-constraint float table (coordinates relative to the droplet centre)
# 0-2 outward normal at the apex, 3-5 apex, 6-8 centre of the face sphere, 9 its radius,
# 10 film-hole chord radius (-1: no film on this face)
_NCOL = 11
_FILM_RAMP_UM = 0.1  # width over which the film opens at the edge of the facet
_NRAYS = 2000  # directions of the volume quadrature
_FACE_SAMPLES = 64  # per axis, Lambert-plane samples of a face
_PSF_TRUNC = 4.0  # the padding covers this many (tail) sigmas
# float32 object plus blur outputs and FFT chunks peak at ~5 bytes per sample: ~2.3 GB
_MAX_SAMPLES = 4.5e8
_FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))
_PROFILE_CODE = {"uniform": 0, "graded": 1, "soft_edge": 2}


# --------------------------------------------------------------------------- options


def _fail(msg):
    raise StackError("phantom: " + msg)


def _short(val):
    """One-line, bounded repr of a user value for error messages."""
    r = " ".join(repr(val).split())
    return r if len(r) <= 60 else r[:57] + "..."


def validate_options(options):
    """Merge ``options`` into :data:`PHANTOM_DEFAULTS` and check every value.

    Returns
    -------
    dict
        Complete, JSON-able options (tuples as lists, numpy scalars as Python numbers).

    Raises
    ------
    StackError
        One-line message naming the option and its allowed range.
    """
    unknown = sorted(set(options) - set(PHANTOM_DEFAULTS))
    if unknown:
        _fail(
            f"unknown option {unknown[0]!r}; allowed options are "
            + ", ".join(sorted(PHANTOM_DEFAULTS))
        )
    o = dict(PHANTOM_DEFAULTS)
    o.update(options)
    out = {}
    for key, val in o.items():
        if key in _CHOICES:
            if not isinstance(val, str) or val not in _CHOICES[key]:
                allowed = ", ".join(repr(c) for c in _CHOICES[key])
                _fail(f"{key}={_short(val)} is not allowed; allowed values are {allowed}")
            out[key] = str(val)
        elif key in _BOOLS:
            if not isinstance(val, (bool, np.bool_)):
                _fail(f"{key}={_short(val)} must be True or False")
            out[key] = bool(val)
        elif key in _INT_RANGES:
            lo, hi = _INT_RANGES[key]
            if isinstance(val, (bool, np.bool_)) or not isinstance(val, (int, np.integer)):
                _fail(f"{key}={_short(val)} must be an integer in [{lo}, {hi}]")
            if not lo <= int(val) <= hi:
                _fail(f"{key}={_short(val)} is out of range; allowed {lo} <= {key} <= {hi}")
            out[key] = int(val)
        elif key in _RANGES:
            lo, hi = _RANGES[key]
            try:
                v = float(val)
            except (TypeError, ValueError):
                v = float("nan")
            if isinstance(val, (bool, np.bool_)) or not (lo <= v <= hi):
                _fail(f"{key}={_short(val)} is out of range; allowed {lo} <= {key} <= {hi}")
            out[key] = v
        elif key in _TRIPLE_RANGES:
            lo, hi = _TRIPLE_RANGES[key]
            try:
                v = np.asarray(val, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                v = np.full(1, np.nan)
            if v.size != 3 or not np.all((v >= lo) & (v <= hi)):
                _fail(
                    f"{key}={_short(val)} must be three numbers (z, y, x) each in [{lo}, {hi}] um"
                )
            out[key] = [float(x) for x in v]
        elif key in ("centres_um", "radii_um"):
            out[key] = val  # checked together below
        else:  # pragma: no cover - every default has a rule
            raise AssertionError(key)
    c, r = out["centres_um"], out["radii_um"]
    if (c is None) != (r is None):
        _fail("centres_um and radii_um must be given together (explicit droplets) or not at all")
    if c is not None:
        try:
            ca = np.asarray(c, dtype=float)
            ra = np.asarray(r, dtype=float)
        except (TypeError, ValueError):
            _fail("centres_um must be an (M, 3) array and radii_um an (M,) array of numbers")
        if ca.ndim != 2 or ca.shape[1] != 3 or ra.shape != (ca.shape[0],):
            _fail(f"centres_um must be (M, 3) and radii_um (M,); got {ca.shape} and {ra.shape}")
        if not 1 <= ca.shape[0] <= _MAX_EXPLICIT or not np.all(np.isfinite(ca)):
            _fail(f"centres_um must hold 1 to {_MAX_EXPLICIT} finite (z, y, x) positions in um")
        lo, hi = _RADIUS_RANGE_UM
        if not np.all((ra >= lo) & (ra <= hi)):
            _fail(f"radii_um must lie in [{lo}, {hi}] um")
        out["centres_um"] = ca.tolist()
        out["radii_um"] = ra.tolist()
    return out


# --------------------------------------------------------------------------- packing


def _draw_radii(o, n, rng):
    """Draw ``n`` undeformed radii (um).

    Lognormal: mean ``mean_radius_um`` and std/mean ``polydispersity``, truncated to
    [0.5, 2] x mean by redrawing (a lognormal tail would put 10 um droplets in the box).
    Bidisperse: equal numbers of radii mean x (1 - p) and mean x (1 + p).
    """
    m, p = o["mean_radius_um"], o["polydispersity"]
    if o["radius_distribution"] == "bidisperse":
        r = np.where(np.arange(n) % 2 == 0, m * (1.0 - p), m * (1.0 + p))
        return rng.permutation(r)
    if p == 0:
        return np.full(n, m)
    s2 = math.log1p(p * p)
    mu = math.log(m) - 0.5 * s2
    r = rng.lognormal(mu, math.sqrt(s2), n)
    bad = (r < 0.5 * m) | (r > 2.0 * m)
    while np.any(bad):
        r[bad] = rng.lognormal(mu, math.sqrt(s2), int(bad.sum()))
        bad = (r < 0.5 * m) | (r > 2.0 * m)
    return r


def _min_image(dv, box):
    return dv - box * np.round(dv / box)


@njit(cache=True)
def _overlap_forces(x, rad, box, pi, pj, f):
    """Forces -dE/dx of E = sum 0.5 (1 - d/sigma)^2 over the listed pairs; returns E."""
    f[:] = 0.0
    e = 0.0
    for q in range(pi.shape[0]):
        i, j = pi[q], pj[q]
        d0 = x[j, 0] - x[i, 0]
        d1 = x[j, 1] - x[i, 1]
        d2 = x[j, 2] - x[i, 2]
        d0 -= box[0] * np.rint(d0 / box[0])
        d1 -= box[1] * np.rint(d1 / box[1])
        d2 -= box[2] * np.rint(d2 / box[2])
        dd = d0 * d0 + d1 * d1 + d2 * d2
        sig = rad[i] + rad[j]
        if dd >= sig * sig:
            continue
        d = math.sqrt(dd)
        ov = 1.0 - d / sig
        e += 0.5 * ov * ov
        c = ov / (sig * max(d, 1e-12))  # force on j along +dv
        f[j, 0] += c * d0
        f[j, 1] += c * d1
        f[j, 2] += c * d2
        f[i, 0] -= c * d0
        f[i, 1] -= c * d1
        f[i, 2] -= c * d2
    return e


@njit(cache=True)
def _fire_run(x, v, f, state, rad, box, pi, pj, xref, half_skin, ftol, max_steps, dt_max, max_move):
    """FIRE (Bitzek et al., PRL 97, 170201, 2006) until max|F| < ftol, the step budget is
    spent, or a droplet moved half a skin since the Verlet list was built.

    ``state`` = [dt, alpha, n_positive, steps done, energy]; returns 0 converged,
    1 list needs a rebuild, 2 out of steps.
    """
    n = x.shape[0]
    dt, alpha, npos, steps = state[0], state[1], state[2], state[3]
    e = _overlap_forces(x, rad, box, pi, pj, f)
    while steps < max_steps:
        fmax2 = 0.0
        pw = 0.0
        vv = 0.0
        ff = 0.0
        for i in range(n):
            for k in range(3):
                pw += f[i, k] * v[i, k]
                vv += v[i, k] * v[i, k]
                ff += f[i, k] * f[i, k]
            fmax2 = max(fmax2, f[i, 0] ** 2 + f[i, 1] ** 2 + f[i, 2] ** 2)
        if fmax2 < ftol * ftol:
            state[0], state[1], state[2], state[3], state[4] = dt, alpha, npos, steps, e
            return 0
        if pw > 0.0:
            mix = alpha * math.sqrt(vv / max(ff, 1e-300))
            for i in range(n):
                for k in range(3):
                    v[i, k] = (1.0 - alpha) * v[i, k] + mix * f[i, k]
            npos += 1
            if npos > 5:
                dt = min(dt * 1.1, dt_max)
                alpha *= 0.99
        else:
            npos = 0
            dt *= 0.5
            alpha = 0.1
            v[:] = 0.0
        moved2 = 0.0
        for i in range(n):
            s2 = 0.0
            for k in range(3):
                v[i, k] += dt * f[i, k]
                s2 += v[i, k] * v[i, k]
            step = dt * math.sqrt(s2)
            scale = 1.0 if step <= max_move else max_move / step  # no jumps from overlaps
            for k in range(3):
                x[i, k] += scale * dt * v[i, k]
            dz = 0.0
            for k in range(3):
                dz += (x[i, k] - xref[i, k]) ** 2
            moved2 = max(moved2, dz)
        steps += 1
        e = _overlap_forces(x, rad, box, pi, pj, f)
        if moved2 > half_skin * half_skin:
            state[0], state[1], state[2], state[3], state[4] = dt, alpha, npos, steps, e
            return 1
    state[0], state[1], state[2], state[3], state[4] = dt, alpha, npos, steps, e
    return 2


def _quench(x0, radii, box):
    """Minimise the harmonic overlap energy from ``x0`` with FIRE and Verlet lists.

    Stops when the largest force is below 1e-7 / (2 R_mean), i.e. the net overlap
    imbalance on any droplet is ~1e-7 of a diameter: far below a voxel.
    """
    x = x0.copy()
    v = np.zeros_like(x)
    f = np.zeros_like(x)
    s0 = 2.0 * float(np.mean(radii))
    skin = 0.3 * s0
    state = np.array([0.02 * s0, 0.1, 0.0, 0.0, 0.0])
    status, rebuilds = 1, 0
    while status == 1:
        x = np.mod(x, box)
        x[x >= box] = 0.0
        pi, pj, _ = _neighbour_pairs(x, radii, box, 2.0 * radii.max() + skin)
        rebuilds += 1
        status = _fire_run(
            x,
            v,
            f,
            state,
            radii,
            box,
            pi,
            pj,
            x.copy(),
            0.5 * skin,
            1e-7 / s0,
            200000,
            0.2 * s0,
            0.05 * s0,
        )
    x = np.mod(x, box)
    x[x >= box] = 0.0
    return x, {
        "packing_energy": float(state[4]),
        "packing_iterations": int(state[3]),
        "packing_converged": bool(status == 0),
        "packing_list_builds": rebuilds,
    }


def _pack(o, window_um, rng):
    """Quenched soft-sphere packing in a periodic box around the window.

    Returns
    -------
    centres : (N, 3) packing coordinates in [0, box)
    radii : (N,) undeformed radii, um
    box : (3,) periodic box edge lengths, um
    offset : (3,) packing coordinate of the window corner (the window is centred)
    info : dict
    """
    target = np.asarray(window_um) + 2.0 * o["packing_margin_um"]
    mean_v = 4.0 / 3.0 * math.pi * np.mean(_draw_radii(o, 4096, np.random.default_rng(0)) ** 3)
    n = max(2, int(round(o["volume_fraction"] * np.prod(target) / mean_v)))
    radii = _draw_radii(o, n, rng)
    # scale the box (not the radii) to reach the volume fraction exactly
    vol = 4.0 / 3.0 * math.pi * np.sum(radii**3)
    box = target * (vol / (o["volume_fraction"] * np.prod(target))) ** (1.0 / 3.0)
    reach = 2.0 * (1.1 * 2.0 * radii.max() + o["edge_rounding_um"])
    if np.any(box <= reach):
        _fail(
            f"periodic box {np.round(box, 2).tolist()} um is too small for droplets of radius "
            f"up to {radii.max():.2f} um; increase box_length_um or packing_margin_um"
        )
    x0 = rng.uniform(0.0, 1.0, (n, 3)) * box
    x, qinfo = _quench(x0, radii, box)
    info = {"n_droplets_periodic": n, "periodic_box_um": box.tolist(), **qinfo}
    offset = 0.5 * (box - np.asarray(window_um))
    return x, radii, box, offset, info


def _neighbour_pairs(centres, radii, box, cutoff):
    """Pairs i < j closer than ``cutoff``; ``vec`` = c_j - c_i (minimum image)."""
    if box is None:
        pairs = cKDTree(centres).query_pairs(cutoff, output_type="ndarray")
    else:
        pairs = cKDTree(centres, boxsize=box).query_pairs(cutoff, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # deterministic order
    i, j = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    dv = centres[j] - centres[i]
    if box is not None:
        dv = _min_image(dv, box)
    return i, j, dv


# --------------------------------------------------------------------------- faces


def _faces(i, j, vec, rp, o):
    """Geometry of the faces between overlapping balls of radius ``rp``.

    The face of a pair is the radical plane of the two balls (the Laguerre face for
    weights rp^2), or, with ``curved_faces``, the sphere through the same radical circle
    with the Laplace curvature 1/rp_small - 1/rp_large, bulging into the larger droplet
    (the smaller droplet has the higher Laplace pressure).

    Returns a dict of per-face arrays; the apex ``pt`` and the face-sphere centre ``cc``
    are relative to droplet i.
    """
    d = np.sqrt(np.einsum("ij,ij->i", vec, vec))
    n = vec / d[:, None]
    ri, rj = rp[i], rp[j]
    ai = (d * d + ri * ri - rj * rj) / (2.0 * d)
    rho2 = np.maximum(ri * ri - ai * ai, 1e-12)
    p0 = ai[:, None] * n
    nf = len(d)
    kind_i = np.full(nf, _PLANE, np.int64)
    pt = p0.copy()
    cc = np.zeros((nf, 3))
    rc = np.zeros(nf)
    s_rim = np.sqrt(rho2)
    if o["shape"] == "volume_conserving" and o["curved_faces"] and nf:
        rs, rl = np.minimum(ri, rj), np.maximum(ri, rj)
        with np.errstate(divide="ignore"):
            rcurv = np.where(rl > rs, rs * rl / np.maximum(rl - rs, 1e-300), np.inf)
        with np.errstate(invalid="ignore"):
            sag = rcurv - np.sqrt(np.maximum(rcurv * rcurv - rho2, 0.0))
        curved = np.isfinite(rcurv) & (sag > 1e-6) & (rcurv * rcurv > rho2)
        small_i = ri < rj
        sgn = np.where(small_i, 1.0, -1.0)  # bulge towards j if i is the smaller droplet
        base = np.sqrt(np.maximum(rcurv * rcurv - rho2, 0.0))
        cc_all = p0 - (sgn * base)[:, None] * n
        pt_all = p0 + (sgn * sag)[:, None] * n
        kind_i = np.where(curved, np.where(small_i, _IN_BALL, _OUT_BALL), _PLANE)
        pt = np.where(curved[:, None], pt_all, p0)
        cc = np.where(curved[:, None], cc_all, 0.0)
        rc = np.where(curved, rcurv, 0.0)
        s_rim = np.where(curved, np.sqrt(rho2 + sag * sag), s_rim)
    return {
        "i": i,
        "j": j,
        "vec": vec,
        "d": d,
        "n": n,
        "kind_i": kind_i,
        "pt": pt,
        "cc": cc,
        "rc": rc,
        "s_rim": s_rim,
    }


def _constraint_table(nd, fc, film_hole):
    """Per-droplet constraint lists (CSR) built from the faces ``fc``.

    Droplet i of a face sees g = phi(x) (positive towards j), droplet j sees -phi; both
    are written with an outward normal, apex and face sphere relative to their own centre
    so that every periodic copy of a droplet can share the same table.
    """
    nf = len(fc["d"])
    owner = np.concatenate([fc["i"], fc["j"]])
    kinds = np.concatenate(
        [fc["kind_i"], np.where(fc["kind_i"] == _PLANE, _PLANE, 3 - fc["kind_i"])]
    ).astype(np.int64)
    tab = np.zeros((2 * nf, _NCOL))
    tab[:nf, 0:3] = fc["n"]
    tab[nf:, 0:3] = -fc["n"]
    tab[:nf, 3:6] = fc["pt"]
    tab[nf:, 3:6] = fc["pt"] - fc["vec"]
    tab[:nf, 6:9] = fc["cc"]
    tab[nf:, 6:9] = fc["cc"] - fc["vec"]
    tab[:, 9] = np.concatenate([fc["rc"], fc["rc"]])
    tab[:, 10] = np.concatenate([film_hole, film_hole])
    face = np.concatenate([np.arange(nf), np.arange(nf)]).astype(np.int64)
    order = np.argsort(owner, kind="stable")
    offs = np.zeros(nd + 1, np.int64)
    offs[1:] = np.cumsum(np.bincount(owner, minlength=nd))
    return {
        "offs": offs,
        "kinds": kinds[order],
        "tab": np.ascontiguousarray(tab[order]),
        "face": face[order],
        "row_of_face_i": np.argsort(order)[:nf],
        "row_of_face_j": np.argsort(order)[nf:],
    }


# --------------------------------------------------------------------------- kernels


@njit(cache=True)
def _smax(a, b, k):
    """Polynomial smooth maximum; convex and non-decreasing in a and b, = max if |a-b|>=k."""
    if k <= 0.0:
        return a if a > b else b
    dab = a - b
    if dab >= k:
        return a
    if dab <= -k:
        return b
    h = (k - abs(dab)) / k
    return max(a, b) + 0.25 * h * h * k


@njit(cache=True)
def _g_hard(kind, tab, e, x0, x1, x2):
    """Signed distance past face ``e`` (>0 outside the droplet), unrounded, no film."""
    if kind == 0:
        return (
            (x0 - tab[e, 3]) * tab[e, 0]
            + (x1 - tab[e, 4]) * tab[e, 1]
            + (x2 - tab[e, 5]) * tab[e, 2]
        )
    r = math.sqrt((x0 - tab[e, 6]) ** 2 + (x1 - tab[e, 7]) ** 2 + (x2 - tab[e, 8]) ** 2)
    if kind == 1:
        return r - tab[e, 9]
    return tab[e, 9] - r


@njit(cache=True)
def _project(kind, tab, e, x0, x1, x2):
    """Projection of x on the face surface of ``e`` (plane: along the normal; sphere:
    radially from its centre)."""
    if kind == 0:
        h = _g_hard(kind, tab, e, x0, x1, x2)
        return x0 - h * tab[e, 0], x1 - h * tab[e, 1], x2 - h * tab[e, 2]
    v0, v1, v2 = x0 - tab[e, 6], x1 - tab[e, 7], x2 - tab[e, 8]
    r = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if r == 0.0:
        return tab[e, 3], tab[e, 4], tab[e, 5]
    q = tab[e, 9] / r
    return tab[e, 6] + q * v0, tab[e, 7] + q * v1, tab[e, 8] + q * v2


@njit(cache=True)
def _chord(kind, tab, e, x0, x1, x2):
    """Chord distance from the face apex to the projection of x on the face."""
    y0, y1, y2 = _project(kind, tab, e, x0, x1, x2)
    return math.sqrt((y0 - tab[e, 3]) ** 2 + (y1 - tab[e, 4]) ** 2 + (y2 - tab[e, 5]) ** 2)


@njit(cache=True)
def _shape_f(x0, x1, x2, rad, lo, hi, kinds, tab, k, half_film):
    """Implicit function of a droplet (< 0 inside) at x relative to its centre.

    f = smax(|x| - R', g_1, g_2, ...) where g_e is the signed distance past face e, pushed
    outwards by half the film thickness where the face is not bright.
    """
    f = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) - rad
    for e in range(lo, hi):
        g = _g_hard(kinds[e], tab, e, x0, x1, x2)
        if half_film > 0.0 and tab[e, 10] >= 0.0 and g + half_film > f - k:
            u = (_chord(kinds[e], tab, e, x0, x1, x2) - tab[e, 10]) / _FILM_RAMP_UM
            if u >= 1.0:
                g += half_film
            elif u > 0.0:
                g += half_film * u * u * (3.0 - 2.0 * u)
        if g > f - k:
            f = _smax(f, g, k)
    return f


@njit(cache=True)
def _ray_hit(kind, tab, e, u0, u1, u2):
    """Distance along the unit ray u from the droplet centre to the hard face ``e``."""
    if kind == 0:
        un = u0 * tab[e, 0] + u1 * tab[e, 1] + u2 * tab[e, 2]
        pn = tab[e, 3] * tab[e, 0] + tab[e, 4] * tab[e, 1] + tab[e, 5] * tab[e, 2]
        if un <= 1e-14:
            return np.inf
        return max(pn, 0.0) / un
    w0, w1, w2 = -tab[e, 6], -tab[e, 7], -tab[e, 8]
    b = u0 * w0 + u1 * w1 + u2 * w2
    c = w0 * w0 + w1 * w1 + w2 * w2 - tab[e, 9] * tab[e, 9]
    disc = b * b - c
    if kind == 1:  # centre inside the face ball: leave it
        return -b + math.sqrt(max(disc, 0.0))
    if disc < 0.0:
        return np.inf
    t = -b - math.sqrt(disc)
    return t if t > 0.0 else np.inf


@njit(cache=True)
def _first_root(u0, u1, u2, th, f_hi, rad, lo_e, hi_e, kinds, tab, k, half_film):
    """Root of the droplet function on the ray in (th - delta, th], where th is the hard
    (unrounded, film-free) surface and f(th) = f_hi > 0; Illinois regula falsi."""
    hi_t = th
    lo_t = max(0.0, th - (4.0 * k + 4.0 * half_film + 0.05))
    f_lo = _shape_f(lo_t * u0, lo_t * u1, lo_t * u2, rad, lo_e, hi_e, kinds, tab, k, half_film)
    if f_lo >= 0.0:  # grazing ray: fall back to the centre, which is inside
        lo_t = 0.0
        f_lo = _shape_f(0.0, 0.0, 0.0, rad, lo_e, hi_e, kinds, tab, k, half_film)
        if f_lo >= 0.0:
            return 0.0
    side = 0
    for _ in range(60):
        t = (lo_t * f_hi - hi_t * f_lo) / (f_hi - f_lo)
        ft = _shape_f(t * u0, t * u1, t * u2, rad, lo_e, hi_e, kinds, tab, k, half_film)
        if ft < 0.0:
            lo_t, f_lo = t, ft
            if side == -1:
                f_hi *= 0.5
            side = -1
        else:
            hi_t, f_hi = t, ft
            if side == 1:
                f_lo *= 0.5
            side = 1
        if hi_t - lo_t < 1e-7 or abs(ft) < 1e-10:
            break
    return t


@njit(cache=True)
def _ray_volumes(rp, offs, kinds, tab, k, half_film, dirs, vol, free, face_area):
    """Volume and free-surface area of every droplet by radial quadrature.

    Each droplet is star-shaped about its centre, so V = sum_k w_k t_k^3 / 3 over
    quasi-uniform directions with equal weights 4 pi / M, where t_k is the first root of
    the droplet's implicit function along direction k. The free-surface area and the area
    of every face (per constraint row, w t^2 / cos of the incidence) come from the rays
    that end on the hard sphere or face; they form the Newton Jacobian of the volumes.
    """
    face_area[:] = 0.0
    m = dirs.shape[0]
    w = 4.0 * math.pi / m
    for a in range(rp.shape[0]):
        lo_e, hi_e = offs[a], offs[a + 1]
        rad = rp[a]
        v = 0.0
        fr = 0.0
        for q in range(m):
            u0, u1, u2 = dirs[q, 0], dirs[q, 1], dirs[q, 2]
            th = rad
            active = -1
            for e in range(lo_e, hi_e):
                t = _ray_hit(kinds[e], tab, e, u0, u1, u2)
                if t < th:
                    th = t
                    active = e
            t = th
            if k > 0.0 or half_film > 0.0:
                f_hi = _shape_f(
                    th * u0, th * u1, th * u2, rad, lo_e, hi_e, kinds, tab, k, half_film
                )
                if f_hi > 1e-9:  # rounding or film moved the surface inwards: find it
                    t = _first_root(u0, u1, u2, th, f_hi, rad, lo_e, hi_e, kinds, tab, k, half_film)
            v += t * t * t / 3.0
            if active < 0:
                fr += rad * rad
            else:
                if kinds[active] == 0:
                    cs = u0 * tab[active, 0] + u1 * tab[active, 1] + u2 * tab[active, 2]
                else:
                    h0, h1, h2 = (
                        th * u0 - tab[active, 6],
                        th * u1 - tab[active, 7],
                        th * u2 - tab[active, 8],
                    )
                    cs = abs(u0 * h0 + u1 * h1 + u2 * h2) / tab[active, 9]
                face_area[active] += w * th * th / max(cs, 0.05)
        vol[a] = v * w
        free[a] = fr * w


@njit(cache=True)
def _in_face(y0, y1, y2, a, skip_face, rp, offs, kinds, tab, face):
    """True if the point (relative to droplet a) is inside a's hard shape, ignoring the
    constraint of face ``skip_face``."""
    if y0 * y0 + y1 * y1 + y2 * y2 > rp[a] * rp[a] * (1.0 + 1e-9):
        return False
    for e in range(offs[a], offs[a + 1]):
        if face[e] == skip_face:
            continue
        if _g_hard(kinds[e], tab, e, y0, y1, y2) > 1e-9:
            return False
    return True


@njit(cache=True)
def _on_shared_face(y0, y1, y2, a, b, f, fvec, rp, offs, kinds, tab, face):
    """The point (relative to droplet a) lies on face f as seen from a and from b."""
    if not _in_face(y0, y1, y2, a, f, rp, offs, kinds, tab, face):
        return False
    return _in_face(
        y0 - fvec[f, 0], y1 - fvec[f, 1], y2 - fvec[f, 2], b, f, rp, offs, kinds, tab, face
    )


@njit(cache=True)
def _face_point(kind, tab, e, xx, yy, b1, b2):
    """Lambert equal-area map: point of the face at Lambert-plane coordinates (xx, yy)."""
    s = math.sqrt(xx * xx + yy * yy)
    if kind == 0:
        return (
            tab[e, 3] + xx * b1[0] + yy * b2[0],
            tab[e, 4] + xx * b1[1] + yy * b2[1],
            tab[e, 5] + xx * b1[2] + yy * b2[2],
        )
    rc = tab[e, 9]
    m0, m1, m2 = (
        (tab[e, 3] - tab[e, 6]) / rc,
        (tab[e, 4] - tab[e, 7]) / rc,
        (tab[e, 5] - tab[e, 8]) / rc,
    )
    th = 2.0 * math.asin(min(1.0, s / (2.0 * rc)))
    ct = math.cos(th)
    st = math.sin(th) / s if s > 0.0 else 0.0
    return (
        tab[e, 6] + rc * (ct * m0 + st * (xx * b1[0] + yy * b2[0])),
        tab[e, 7] + rc * (ct * m1 + st * (xx * b1[1] + yy * b2[1])),
        tab[e, 8] + rc * (ct * m2 + st * (xx * b1[2] + yy * b2[2])),
    )


@njit(cache=True)
def _basis(n0, n1, n2):
    if abs(n0) < 0.9:
        t0, t1, t2 = 1.0, 0.0, 0.0
    else:
        t0, t1, t2 = 0.0, 1.0, 0.0
    d = t0 * n0 + t1 * n1 + t2 * n2
    b1 = np.array([t0 - d * n0, t1 - d * n1, t2 - d * n2])
    b1 /= math.sqrt(b1[0] ** 2 + b1[1] ** 2 + b1[2] ** 2)
    b2 = np.array([n1 * b1[2] - n2 * b1[1], n2 * b1[0] - n0 * b1[2], n0 * b1[1] - n1 * b1[0]])
    return b1, b2


@njit(cache=True)
def _face_areas(fa, fb, frow, fvec, s_lim, rp, offs, kinds, tab, face, ns, out):
    """Area of {points of face f within chord s_lim[f] of its apex where both droplets
    exist} (hard shapes), by equal-area sampling of the Lambert plane."""
    for f in range(fa.shape[0]):
        e = frow[f]
        a, b = fa[f], fb[f]
        r = s_lim[f]
        if r <= 0.0:
            out[f] = 0.0
            continue
        b1, b2 = _basis(tab[e, 0], tab[e, 1], tab[e, 2])
        h = 2.0 * r / ns
        cnt = 0
        n_disc = 0
        for p in range(ns):
            xx = -r + (p + 0.5) * h
            for q in range(ns):
                yy = -r + (q + 0.5) * h
                if xx * xx + yy * yy > r * r:
                    continue
                n_disc += 1
                y0, y1, y2 = _face_point(kinds[e], tab, e, xx, yy, b1, b2)
                if not _on_shared_face(y0, y1, y2, a, b, f, fvec, rp, offs, kinds, tab, face):
                    continue
                cnt += 1
        # normalised by the disc's own sample count: exact for an unclipped face
        out[f] = math.pi * r * r * cnt / max(n_disc, 1)


@njit(cache=True)
def _rasterise(
    obj,
    origin,
    hs,
    cen,
    pid,
    rp,
    offs,
    kinds,
    tab,
    k,
    half_film,
    value,
    win_lo,
    win_hi,
    n_all,
    n_win,
):
    """Point-sample droplet interiors (f < 0) onto ``obj``; count samples per droplet."""
    nz, ny, nx = obj.shape
    for a in range(cen.shape[0]):
        d = pid[a]
        rad = rp[d]
        lo_e, hi_e = offs[d], offs[d + 1]
        c0, c1, c2 = cen[a, 0], cen[a, 1], cen[a, 2]
        iz0 = max(0, int(math.ceil((c0 - rad - origin[0]) / hs[0])))
        iz1 = min(nz - 1, int(math.floor((c0 + rad - origin[0]) / hs[0])))
        for iz in range(iz0, iz1 + 1):
            x0 = origin[0] + iz * hs[0] - c0
            r1 = rad * rad - x0 * x0
            if r1 < 0.0:
                continue
            ry = math.sqrt(r1)
            iy0 = max(0, int(math.ceil((c1 - ry - origin[1]) / hs[1])))
            iy1 = min(ny - 1, int(math.floor((c1 + ry - origin[1]) / hs[1])))
            zin = win_lo[0] <= iz < win_hi[0]
            for iy in range(iy0, iy1 + 1):
                x1 = origin[1] + iy * hs[1] - c1
                r2 = r1 - x1 * x1
                if r2 < 0.0:
                    continue
                rx = math.sqrt(r2)
                ix0 = max(0, int(math.ceil((c2 - rx - origin[2]) / hs[2])))
                ix1 = min(nx - 1, int(math.floor((c2 + rx - origin[2]) / hs[2])))
                yin = zin and win_lo[1] <= iy < win_hi[1]
                for ix in range(ix0, ix1 + 1):
                    x2 = origin[2] + ix * hs[2] - c2
                    # <= : a sample exactly on a face between two droplets belongs to both
                    # (same value), not to neither (a spurious dark sheet on the face)
                    if _shape_f(x0, x1, x2, rad, lo_e, hi_e, kinds, tab, k, half_film) <= 0.0:
                        obj[iz, iy, ix] = value
                        n_all[a] += 1
                        if yin and win_lo[2] <= ix < win_hi[2]:
                            n_win[a] += 1


@njit(cache=True)
def _paint_facets(
    obj,
    origin,
    hs,
    fcen,
    fface,
    fa,
    fb,
    frow,
    fvec,
    s_sup,
    amp,
    sig_n,
    profile,
    power,
    sig_e,
    rp,
    offs,
    kinds,
    tab,
    face,
):
    """Add the bright facets: amp * L(s) * exp(-h^2 / 2 sig_n^2), with h the signed
    distance to the face surface and s the chord distance of the projection from the apex;
    only where the projection lies on the face (both droplets present)."""
    nz, ny, nx = obj.shape
    for q in range(fcen.shape[0]):
        f = fface[q]
        e = frow[f]
        kind = kinds[e]
        a, b = fa[f], fb[f]
        ss = s_sup[f]
        s_max = ss + 4.0 * sig_e if profile == 2 else ss
        if s_max <= 0.0:
            continue
        hn = 4.0 * sig_n
        sag = 0.0
        if kind != 0:
            sag = s_max * s_max / tab[e, 9]
        # centre of droplet a in grid coordinates = fcen - apex
        ca0, ca1, ca2 = fcen[q, 0] - tab[e, 3], fcen[q, 1] - tab[e, 4], fcen[q, 2] - tab[e, 5]
        lo_i = np.empty(3, np.int64)
        hi_i = np.empty(3, np.int64)
        dims = (nz, ny, nx)
        for ax in range(3):
            nk = tab[e, ax]
            ext = s_max * math.sqrt(max(0.0, 1.0 - nk * nk)) + (hn + sag) * abs(nk) + sag
            ext += hs[ax]
            lo_i[ax] = max(0, int(math.ceil((fcen[q, ax] - ext - origin[ax]) / hs[ax])))
            hi_i[ax] = min(dims[ax] - 1, int(math.floor((fcen[q, ax] + ext - origin[ax]) / hs[ax])))
        for iz in range(lo_i[0], hi_i[0] + 1):
            x0 = origin[0] + iz * hs[0] - ca0
            for iy in range(lo_i[1], hi_i[1] + 1):
                x1 = origin[1] + iy * hs[1] - ca1
                for ix in range(lo_i[2], hi_i[2] + 1):
                    x2 = origin[2] + ix * hs[2] - ca2
                    h = _g_hard(kind, tab, e, x0, x1, x2)
                    if abs(h) > hn:
                        continue
                    y0, y1, y2 = _project(kind, tab, e, x0, x1, x2)
                    s = math.sqrt(
                        (y0 - tab[e, 3]) ** 2 + (y1 - tab[e, 4]) ** 2 + (y2 - tab[e, 5]) ** 2
                    )
                    if s > s_max:
                        continue
                    if profile == 0:
                        lat = 1.0
                    elif profile == 1:
                        lat = (1.0 - (s / ss) ** 2) ** power if s < ss else 0.0
                    else:
                        lat = 0.5 * math.erfc((s - ss) / (math.sqrt(2.0) * sig_e))
                    val = lat * math.exp(-0.5 * (h / sig_n) ** 2)
                    if val < 1e-7:
                        continue
                    if not _on_shared_face(y0, y1, y2, a, b, f, fvec, rp, offs, kinds, tab, face):
                        continue
                    obj[iz, iy, ix] += amp * val


# --------------------------------------------------------------------------- scene


def _fibonacci_dirs(m):
    k = np.arange(m) + 0.5
    z = 1.0 - 2.0 * k / m
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.ascontiguousarray(np.stack([z, r * np.cos(phi), r * np.sin(phi)], axis=1))


def _newton_step(rp, radii, vol, target, free, rows, fc, ct):
    """Newton step on R' for V_i(R') = 4/3 pi R_i^3.

    dV_i/dR'_i = A_free,i + sum_f A_f R'_i / d_f and dV_i/dR'_j = -A_f R'_j / d_f, because
    the radical plane of a face moves by (R'_i dR'_i - R'_j dR'_j) / d. Steps are limited
    to 5 % of R and R' >= R (faces, rounding and film only remove volume from the ball).
    """
    nd = len(rp)
    i, j, d = fc["i"], fc["j"], fc["d"]
    af = 0.5 * (rows[ct["row_of_face_i"]] + rows[ct["row_of_face_j"]])
    diag = free + np.bincount(i, af * rp[i] / d, nd) + np.bincount(j, af * rp[j] / d, nd)
    diag = np.maximum(diag, 0.02 * 4.0 * math.pi * rp**2)
    jac = sparse.coo_matrix(
        (
            np.concatenate([diag, -af * rp[j] / d, -af * rp[i] / d]),
            (np.concatenate([np.arange(nd), i, j]), np.concatenate([np.arange(nd), j, i])),
        ),
        shape=(nd, nd),
    ).tocsc()
    try:
        step = spsolve(jac, target - vol)
        if not np.all(np.isfinite(step)):
            raise ValueError
    except (ValueError, RuntimeError):
        step = (target - vol) / diag
    step = np.clip(step, -0.05 * radii, 0.05 * radii)
    return np.maximum(rp + step, radii) - rp


def _solve_shapes(centres, radii, box, o, film_hole_fn=None, rp0=None):
    """Faces and free-surface radii R' of all droplets (periodic or explicit).

    For "volume_conserving", Newton iterations on all R'_i together (sparse Jacobian, see
    :func:`_newton_step`) make each droplet's volume 4/3 pi R_i^3 to 2e-4 relative; the
    faces move with R' because they are the radical faces of the R' balls. For
    "truncated_spheres" R' = R. ``film_hole_fn(faces)`` gives each face's film-hole chord
    radius (-1: no film). Raises StackError if the volumes cannot be conserved.
    """
    nd = len(radii)
    k = o["edge_rounding_um"] if o["shape"] == "volume_conserving" else 0.0
    half_film = 0.5 * o["film_thickness_um"] if o["film"] else 0.0
    cand_i, cand_j, cand_v = _neighbour_pairs(centres, radii, box, 2.0 * 1.2 * radii.max())
    cand_d = np.sqrt(np.einsum("ij,ij->i", cand_v, cand_v))
    keep = cand_d < 1.2 * (radii[cand_i] + radii[cand_j])
    cand_i, cand_j, cand_v, cand_d = cand_i[keep], cand_j[keep], cand_v[keep], cand_d[keep]
    rp = radii.copy() if rp0 is None else rp0.copy()
    target = 4.0 / 3.0 * math.pi * radii**3
    dirs = _fibonacci_dirs(_NRAYS)
    err = 0.0
    err_prev, rising = np.inf, 0
    n_iter = 0
    conserve = o["shape"] == "volume_conserving"
    for it in range(30 if conserve else 1):
        m = cand_d < rp[cand_i] + rp[cand_j]
        fc = _faces(cand_i[m], cand_j[m], cand_v[m], rp, o)
        hole = (
            film_hole_fn(fc)
            if film_hole_fn is not None
            else np.full(len(fc["d"]), 0.0 if o["film"] else -1.0)
        )
        ct = _constraint_table(nd, fc, hole)
        if not conserve:
            break
        vol = np.empty(nd)
        free = np.empty(nd)
        rows = np.empty(len(ct["kinds"]))
        _ray_volumes(rp, ct["offs"], ct["kinds"], ct["tab"], k, half_film, dirs, vol, free, rows)
        rel = vol / target - 1.0
        err = float(np.max(np.abs(rel)))
        n_iter = it
        if err < 2e-4:
            break
        # a growing error means the droplets do not fit (the film and the rounded edges
        # need room too): some grow only by squeezing others
        rising = rising + 1 if err > err_prev else 0
        err_prev = err
        if rising >= 3:
            break
        rp = rp + _newton_step(rp, radii, vol, target, free, rows, fc, ct)
    if conserve and err > 0.01:
        _fail(
            f"volume_fraction={o['volume_fraction']} with edge_rounding_um="
            f"{o['edge_rounding_um']} and film_thickness_um="
            f"{o['film_thickness_um'] if o['film'] else 0.0} leaves no room to conserve the "
            f"droplet volumes (error {100 * err:.1f} %); lower volume_fraction, "
            "edge_rounding_um or film_thickness_um"
        )
    return rp, fc, ct, hole, {"volume_error_max": err, "volume_iterations": n_iter + 1}


def _draw_eps(fc, radii, o, rng):
    """Scatter factors eps (ln eps ~ N(0, area_scatter)) of the contacts, keyed by pair.

    Drawn in the deterministic (i, j) order of the contacts only, so the draws do not
    depend on faces that exist merely because R' > R.
    """
    i, j, d = fc["i"], fc["j"], fc["d"]
    m = radii[i] + radii[j] > d
    z = rng.standard_normal(int(m.sum()))
    return {
        (int(a), int(b)): float(math.exp(o["area_scatter"] * zz)) for a, b, zz in zip(i[m], j[m], z)
    }


def _plant(fc, ct, radii, rp, o, eps_by_pair):
    """Contacts (R_i + R_j > d), face areas and the planted facet areas.

    A_true = (A_cal / (a eps))^(1/b), clipped to 0.9 of the face area.
    """
    nf = len(fc["d"])
    i, j, d = fc["i"], fc["j"], fc["d"]
    is_contact = radii[i] + radii[j] > d
    r_red = 2.0 * radii[i] * radii[j] / (radii[i] + radii[j])
    xi = 0.5 * (radii[i] + radii[j] - d)
    a_cal = np.where(is_contact, math.pi * r_red * xi, 0.0)
    eps = np.array([eps_by_pair.get((int(a), int(b)), 1.0) for a, b in zip(i, j)])
    a_plan = np.where(
        is_contact,
        (np.maximum(a_cal, 0.0) / (o["area_prefactor"] * eps)) ** (1.0 / o["area_exponent"]),
        0.0,
    )
    frow = ct["row_of_face_i"].astype(np.int64)
    face_area = np.zeros(nf)
    _face_areas(
        i,
        j,
        frow,
        np.ascontiguousarray(fc["vec"]),
        fc["s_rim"] * (1 + 1e-9),
        rp,
        ct["offs"],
        ct["kinds"],
        ct["tab"],
        ct["face"],
        _FACE_SAMPLES,
        face_area,
    )
    a_true = np.minimum(a_plan, 0.9 * face_area)
    clipped = is_contact & (a_plan > 0.9 * face_area)
    return {
        "is_contact": is_contact,
        "r_red": r_red,
        "xi": xi,
        "a_cal": a_cal,
        "eps": eps,
        "a_plan": a_plan,
        "a_true": a_true,
        "clipped": clipped,
        "face_area": face_area,
        "frow": frow,
    }


def _support_radius(a_true, o):
    """Chord radius of the facet: support radius (uniform, graded) or half-brightness
    radius (soft_edge), from A_true = pi s^2."""
    return np.sqrt(np.maximum(a_true, 0.0) / math.pi)


def _grid(o, sigma_max):
    """Supersampled render grid: window plus padding covering the PSF."""
    vox = np.asarray(o["voxel_size_um"])
    s = o["supersample"]
    n = np.maximum(4, np.rint(o["box_length_um"] / vox).astype(int))
    pad_lo = np.ceil(_PSF_TRUNC * sigma_max / vox).astype(int) + 1
    tot = n + 2 * pad_lo
    for ax in range(3):  # FFT-friendly lengths: extra padding goes to the far side
        while sfft.next_fast_len(int(s * tot[ax]), real=True) != s * tot[ax]:
            tot[ax] += 1
    n_samples = float(np.prod(s * tot.astype(float)))
    if n_samples > _MAX_SAMPLES:
        _fail(
            f"the supersampled grid would hold {n_samples:.3g} samples (~{5 * n_samples / 1e9:.1f}"
            f" GB); allowed <= {_MAX_SAMPLES:.3g}: reduce box_length_um or supersample, or "
            "increase voxel_size_um"
        )
    h = vox / s
    origin = (0.5 / s - pad_lo - 0.5) * vox  # position of supersampled point 0
    return {
        "n": n,
        "pad_lo": pad_lo,
        "tot": tot,
        "h": h,
        "origin": origin,
        "vox": vox,
        "shape": tuple(int(x) for x in s * tot),
        "grid_lo": origin - 0.5 * h,
        "grid_hi": origin + (s * tot - 0.5) * h,
        "win_lo": -0.5 * vox,
        "win_hi": (n - 0.5) * vox,
    }


def _sphere_box_hit(c, r, lo, hi):
    q = np.clip(c, lo, hi)
    return np.sum((c - q) ** 2, axis=-1) <= r**2


def _psf_components(o):
    """(weight, sigmas) of the PSF mixture, micrometres.

    "gaussian": one Gaussian of ``psf_sigma_um``. "widefield_tail": (1 - f) Gaussian core
    of ``psf_sigma_um`` plus f Gaussian of ``psf_tail_width_factor`` x the widths (out of
    focus light of a widefield-like system), f = ``psf_tail_fraction``; the tail keeps the
    blur separable and the PSF integral exactly 1.
    """
    sig = np.asarray(o["psf_sigma_um"])
    if o["psf_model"] == "gaussian" or o["psf_tail_fraction"] == 0:
        return [(1.0, sig)]
    f = o["psf_tail_fraction"]
    return [(1.0 - f, sig), (f, sig * o["psf_tail_width_factor"])]


def blur_and_bin(obj, h_um, components, s):
    """Convolve a supersampled object with a mixture of separable Gaussians and bin.

    Each Gaussian is applied as three 1-D circular FFT convolutions (scipy.fft), which is
    exactly the 3-D convolution with the product kernel; the kernels are sampled on the
    grid and normalised to unit sum, so the blur conserves the total brightness. Binning
    (mean of ``s`` samples per axis) follows each axis' convolution; both are linear and
    act on separate axes, so the order is exact and the memory shrinks after each axis.

    Parameters
    ----------
    obj : ndarray (Nz, Ny, Nx), float32
        Object sampled at spacing ``h_um``; each N divisible by ``s``.
    h_um : sequence of 3 float
        Sample spacing (z, y, x), um.
    components : list of (weight, sigmas_um)
    s : int
        Samples per voxel and axis.

    Returns
    -------
    ndarray (Nz/s, Ny/s, Nx/s), float32
    """
    out = None
    for wgt, sig in components:
        a = obj
        for ax in range(3):
            a = _conv_bin_axis(a, ax, float(sig[ax]) / float(h_um[ax]), s)
        out = a * np.float32(wgt) if out is None else out + a * np.float32(wgt)
    return out


def _conv_bin_axis(a, ax, sig_samples, s):
    n = a.shape[ax]
    idx = np.arange(n)
    dist = np.minimum(idx, n - idx).astype(float)
    ker = np.exp(-0.5 * (dist / max(sig_samples, 1e-6)) ** 2)
    ker /= ker.sum()
    tf = sfft.rfft(ker).real.astype(np.float32)  # the kernel is even: real transfer function
    shape_out = list(a.shape)
    shape_out[ax] = n // s
    out = np.empty(shape_out, np.float32)
    other = 1 if ax == 0 else 0  # chunk along another axis to bound the FFT temporaries
    step = max(1, int(8_000_000 // max(1, a.size // a.shape[other])))
    bshape = [1, 1, 1]
    bshape[ax] = len(tf)
    tfb = tf.reshape(bshape)
    for c0 in range(0, a.shape[other], step):
        sl = [slice(None)] * 3
        sl[other] = slice(c0, min(c0 + step, a.shape[other]))
        spec = sfft.rfft(a[tuple(sl)], axis=ax)
        spec *= tfb
        y = sfft.irfft(spec, n=n, axis=ax).astype(np.float32, copy=False)
        ysh = list(y.shape)
        ysh[ax : ax + 1] = [n // s, s]
        out[tuple(sl)] = y.reshape(ysh).mean(axis=ax + 1)
    return out


def _build_scene(o):
    """Packing, shapes, faces, planted areas and the rendered / truth droplet copies."""
    ss = np.random.SeedSequence(o["seed"])
    rng_pack, rng_area, rng_noise = (np.random.default_rng(c) for c in ss.spawn(3))
    comps = _psf_components(o)
    g = _grid(o, np.max([c[1] for c in comps], axis=0))
    window_um = g["n"] * g["vox"]
    info = {}
    if o["centres_um"] is None:
        x, radii, box, offset, info = _pack(o, window_um, rng_pack)
        # the window corner (window coordinate -d/2) sits at packing coordinate ``offset``
        off = offset + 0.5 * g["vox"]  # window coordinates = packing coordinates - off
        periodic = True
    else:
        x = np.asarray(o["centres_um"], float)
        radii = np.asarray(o["radii_um"], float)
        box, off, periodic = None, np.zeros(3), False
    # 1) shapes; with a film, first with the film over the whole face
    rp, fc, ct, hole, sinfo = _solve_shapes(x, radii, box, o)
    eps_by_pair = _draw_eps(fc, radii, o, rng_area)
    pl = _plant(fc, ct, radii, rp, o, eps_by_pair)
    if o["film"]:
        # 2) the film covers the face except the bright facet: re-solve R' with the holes
        s_prev = _support_radius(pl["a_true"], o)
        hole_by_pair = {(int(a), int(b)): s for a, b, s in zip(fc["i"], fc["j"], s_prev)}

        def holes(fcx):
            return np.array(
                [hole_by_pair.get((int(a), int(b)), 0.0) for a, b in zip(fcx["i"], fcx["j"])]
            )

        rp, fc, ct, hole, sinfo = _solve_shapes(x, radii, box, o, holes, rp0=rp)
        pl = _plant(fc, ct, radii, rp, o, eps_by_pair)
        # the holes follow the final facets (the film volume this moves, ~pi ds^2 t, is
        # far below the volume tolerance)
        ct["tab"][:, 10] = _support_radius(pl["a_true"], o)[ct["face"]]
    s_sup = _support_radius(pl["a_true"], o)
    frow = pl["frow"]
    area_rendered = np.zeros(len(fc["d"]))
    s_face = np.minimum(s_sup, fc["s_rim"])
    _face_areas(
        fc["i"],
        fc["j"],
        frow,
        np.ascontiguousarray(fc["vec"]),
        s_face,
        rp,
        ct["offs"],
        ct["kinds"],
        ct["tab"],
        ct["face"],
        _FACE_SAMPLES,
        area_rendered,
    )
    # 3) copies of the droplets in window coordinates
    shifts = (
        np.array(list(itertools.product((-1, 0, 1), repeat=3)), float)
        if periodic
        else np.zeros((1, 3))
    )
    nd = len(radii)
    reach = rp + (o["edge_rounding_um"] if o["shape"] == "volume_conserving" else 0.0)
    pos = x[None, :, :] - off[None, None, :]
    if periodic:
        pos = pos + shifts[:, None, :] * box[None, None, :]
    pid_all = np.tile(np.arange(nd), len(shifts))
    sh_all = np.repeat(np.arange(len(shifts)), nd)
    pos = pos.reshape(-1, 3)
    rend = _sphere_box_hit(pos, reach[pid_all], g["grid_lo"], g["grid_hi"])
    order = np.lexsort((sh_all[rend], pid_all[rend]))
    r_pid = pid_all[rend][order]
    r_sh = sh_all[rend][order]
    r_pos = pos[rend][order]
    in_win = _sphere_box_hit(r_pos, rp[r_pid], g["win_lo"], g["win_hi"])
    return {
        "o": o,
        "g": g,
        "comps": comps,
        "x": x,
        "radii": radii,
        "rp": rp,
        "box": box,
        "off": off,
        "periodic": periodic,
        "shifts": shifts,
        "fc": fc,
        "ct": ct,
        "pl": pl,
        "s_sup": s_sup,
        "area_rendered": area_rendered,
        "r_pid": r_pid,
        "r_sh": r_sh,
        "r_pos": r_pos,
        "in_win": in_win,
        "info": {**info, **sinfo},
        "rng_noise": rng_noise,
    }


def _truth(sc, n_all, n_win):
    """Ground truth in window coordinates (see :func:`render_phantom`)."""
    o, g, fc, pl = sc["o"], sc["g"], sc["fc"], sc["pl"]
    radii, rp = sc["radii"], sc["rp"]
    t_idx = np.nonzero(sc["in_win"])[0]
    t_pid = sc["r_pid"][t_idx]
    t_sh = sc["r_sh"][t_idx]
    t_pos = sc["r_pos"][t_idx]
    lookup = {(int(p), int(s)): q for q, (p, s) in enumerate(zip(t_pid, t_sh))}
    shifts = sc["shifts"]
    shift_index = {tuple(int(v) for v in s): q for q, s in enumerate(shifts)}
    by_pid = {}
    for q, p in enumerate(t_pid):
        by_pid.setdefault(int(p), []).append(q)
    rows = []
    extra = []
    for f in range(len(fc["d"])):
        a, b = int(fc["i"][f]), int(fc["j"][f])
        for qa in by_pid.get(a, ()):
            if sc["periodic"]:
                # image shift of b's copy: c_b = c_a + vec
                m = np.rint((t_pos[qa] + sc["off"] + fc["vec"][f] - sc["x"][b]) / sc["box"]).astype(
                    int
                )
                key = shift_index.get(tuple(m.tolist()))
                qb = lookup.get((b, key)) if key is not None else None
            else:
                qb = lookup.get((b, 0))
            if qb is None:
                continue
            (rows if pl["is_contact"][f] else extra).append((qa, qb, f))
    rows.sort()
    nt = len(t_idx)
    p_ = np.array([[min(r[0], r[1]), max(r[0], r[1])] for r in rows], np.int64).reshape(-1, 2)
    ff = np.array([r[2] for r in rows], np.int64)
    flip = np.array([r[0] > r[1] for r in rows], bool)
    qa = np.array([r[0] for r in rows], np.int64)
    apex = t_pos[qa] + fc["pt"][ff] if len(rows) else np.zeros((0, 3))
    nrm = fc["n"][ff] * np.where(flip, -1.0, 1.0)[:, None] if len(rows) else np.zeros((0, 3))
    in_window = np.all((apex >= g["win_lo"]) & (apex <= g["win_hi"]), axis=1)
    ex = np.array([[min(r[0], r[1]), max(r[0], r[1])] for r in extra], np.int64).reshape(-1, 2)
    ex = ex[np.lexsort((ex[:, 1], ex[:, 0]))] if len(ex) else ex
    dv = np.prod(g["h"])
    n_clip = int(np.sum(pl["clipped"][ff]))
    sig_n = o["facet_thickness_um"] / _FWHM
    attrs = {
        "generator": GENERATOR,
        "area_prefactor": o["area_prefactor"],
        "area_exponent": o["area_exponent"],
        "area_scatter": o["area_scatter"],
        "n_droplets": int(nt),
        "n_contacts": int(len(rows)),
        "n_contacts_in_window": int(np.sum(in_window)),
        "n_facets_clipped": n_clip,
        "n_faces_without_contact": int(len(ex)),
        "shape": o["shape"],
        "edge_rounding_um": o["edge_rounding_um"] if o["shape"] == "volume_conserving" else 0.0,
        "curved_faces": bool(o["curved_faces"] and o["shape"] == "volume_conserving"),
        "background_grey": o["background_grey"],
        "droplet_grey": o["droplet_grey"],
        "facet_grey": o["facet_grey"],
        "depth_attenuation_per_um": o["depth_attenuation_per_um"],
        "psf_model": o["psf_model"],
        "psf_sigma_um": list(o["psf_sigma_um"]),
        "psf_components": [[float(w), [float(v) for v in s]] for w, s in sc["comps"]],
        "facet_profile": o["facet_profile"],
        "facet_grading_power": o["facet_grading_power"],
        "facet_edge_width_um": o["facet_edge_width_um"],
        "facet_thickness_um": o["facet_thickness_um"],
        "facet_normal_profile": "gaussian",
        "facet_normal_integral_um": sig_n * math.sqrt(2.0 * math.pi),
        "facet_area_definition": {
            "uniform": "A_true = pi s_f^2, s_f the disc radius",
            "graded": "A_true = pi s_f^2, s_f the support radius of (1 - (s/s_f)^2)^p",
            "soft_edge": "A_true = pi s_h^2, s_h the half-brightness radius",
        }[o["facet_profile"]],
        "film": o["film"],
        "film_thickness_um": o["film_thickness_um"] if o["film"] else 0.0,
        "noise": o["noise"],
        "photons_per_grey": o["photons_per_grey"],
        "read_noise_grey": o["read_noise_grey"],
        "voxel_size_um": list(o["voxel_size_um"]),
        "supersample": o["supersample"],
        "voxel_centre_convention": "voxel (k, j, i) centre at (k dz, j dy, i dx) um",
        # the same as a number: voxel k's centre at (k + offset) d (the stack format's is 1/2)
        "voxel_centre_offset": 0.0,
        "window_lo_um": g["win_lo"].tolist(),
        "window_hi_um": g["win_hi"].tolist(),
        "render_grid_lo_um": g["grid_lo"].tolist(),
        "render_grid_hi_um": g["grid_hi"].tolist(),
        "sample_volume_um3": float(dv),
        "periodic": sc["periodic"],
        **{k: v for k, v in sc["info"].items()},
    }
    t_rend = t_idx  # indices into the rendered copies
    whole = np.all(
        (t_pos - rp[t_pid][:, None] >= g["grid_lo"] + g["h"])
        & (t_pos + rp[t_pid][:, None] <= g["grid_hi"] - g["h"]),
        axis=1,
    )
    return {
        "centres_um": t_pos,
        "radii_um": radii[t_pid],
        "sphere_radii_um": rp[t_pid],
        "periodic_index": t_pid.astype(np.int64),
        "volume_rendered_um3": n_all[t_rend] * dv,
        "volume_in_window_um3": n_win[t_rend] * dv,
        "whole_in_render_grid": whole,
        "contacts": p_,
        "reduced_radius_um": pl["r_red"][ff],
        "xi_um": pl["xi"][ff],
        "area_cal_um2": pl["a_cal"][ff],
        "area_true_um2": pl["a_true"][ff],
        "area_rendered_um2": sc["area_rendered"][ff],
        "scatter_factor": pl["eps"][ff],
        "facet_clipped": pl["clipped"][ff],
        "contact_points_um": apex,
        "contact_normals": nrm,
        "face_area_um2": pl["face_area"][ff],
        "contact_in_window": in_window,
        "faces_without_contact": ex,
        "attrs": attrs,
    }


# --------------------------------------------------------------------------- rendering


def _render_object_and_blur(sc):
    """Object on the supersampled grid, blurred and binned, cropped to the window."""
    o, g, fc, ct, pl = sc["o"], sc["g"], sc["fc"], sc["ct"], sc["pl"]
    s = o["supersample"]
    k = o["edge_rounding_um"] if o["shape"] == "volume_conserving" else 0.0
    half_film = 0.5 * o["film_thickness_um"] if o["film"] else 0.0
    obj = np.full(g["shape"], np.float32(o["background_grey"]), np.float32)
    nr = len(sc["r_pid"])
    n_all = np.zeros(nr, np.int64)
    n_win = np.zeros(nr, np.int64)
    win_lo = (g["pad_lo"] * s).astype(np.int64)
    win_hi = ((g["pad_lo"] + g["n"]) * s).astype(np.int64)
    _rasterise(
        obj,
        g["origin"],
        g["h"],
        np.ascontiguousarray(sc["r_pos"]),
        sc["r_pid"].astype(np.int64),
        sc["rp"],
        ct["offs"],
        ct["kinds"],
        ct["tab"],
        k,
        half_film,
        float(o["droplet_grey"]),
        win_lo,
        win_hi,
        n_all,
        n_win,
    )
    # facets: one per contact, painted about every rendered copy of its droplet i
    has = pl["is_contact"] & (sc["s_sup"] > 0)
    fidx = np.nonzero(has)[0]
    fi = fc["i"][fidx]
    order = np.argsort(fi, kind="stable")
    fidx, fi = fidx[order], fi[order]
    cen, ff = [], []
    for c in range(nr):
        p = sc["r_pid"][c]
        lo, hi = np.searchsorted(fi, p, "left"), np.searchsorted(fi, p, "right")
        if hi > lo:
            ff.append(fidx[lo:hi])
            cen.append(sc["r_pos"][c] + fc["pt"][fidx[lo:hi]])
    if ff:
        ff = np.concatenate(ff).astype(np.int64)
        cen = np.ascontiguousarray(np.concatenate(cen))
        _paint_facets(
            obj,
            g["origin"],
            g["h"],
            cen,
            ff,
            fc["i"],
            fc["j"],
            pl["frow"],
            np.ascontiguousarray(fc["vec"]),
            sc["s_sup"],
            float(o["facet_grey"] - o["droplet_grey"]),
            o["facet_thickness_um"] / _FWHM,
            _PROFILE_CODE[o["facet_profile"]],
            float(o["facet_grading_power"]),
            o["facet_edge_width_um"] / 2.5631031,
            sc["rp"],
            ct["offs"],
            ct["kinds"],
            ct["tab"],
            ct["face"],
        )
    if o["depth_attenuation_per_um"] > 0:
        # the signal from depth z (window coordinates) is attenuated by exp(-k z)
        z = g["origin"][0] + np.arange(obj.shape[0]) * g["h"][0]
        obj *= np.exp(-o["depth_attenuation_per_um"] * z).astype(np.float32)[:, None, None]
    vox = blur_and_bin(obj, g["h"], sc["comps"], s)
    del obj
    p0, n = g["pad_lo"], g["n"]
    img = np.ascontiguousarray(
        vox[p0[0] : p0[0] + n[0], p0[1] : p0[1] + n[1], p0[2] : p0[2] + n[2]]
    )
    return img, n_all, n_win


def _provenance(o):
    return {
        "generator": GENERATOR,
        "version": _VERSION,
        "seed": int(o["seed"]),
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in o.items()},
    }


def render_intensity(**options):
    """Render the noise-free, blurred and binned intensity (float32 grey levels).

    Same options as :func:`render_phantom`; the noise options are ignored.

    Returns
    -------
    image : ndarray (nz, ny, nx), float32
    truth : dict
    attrs : dict
    """
    o = validate_options(options)
    sc = _build_scene(o)
    img, n_all, n_win = _render_object_and_blur(sc)
    return img, _truth(sc, n_all, n_win), _provenance(o)


def render_phantom(**options):
    """Render a synthetic confocal stack of a compressed emulsion.

    Parameters
    ----------
    **options
        Any of :data:`PHANTOM_DEFAULTS` (units in the names); default [allowed]:

        ``seed`` 0 [0, 2^63): seeds packing, scatter and noise from separate streams.
        ``box_length_um`` 32 [5, 100]: window edge; n = round(L / voxel) voxels per axis.
        ``packing_margin_um`` 6 [0, 30]: the periodic packing box exceeds the window by
        this on every side (0: the window is the periodic box, plus its images).
        ``radius_distribution`` "lognormal" | "bidisperse" (1:1 numbers).
        ``mean_radius_um`` 3 [1, 10]; ``polydispersity`` 0.15 [0, 0.4] (std / mean;
        bidisperse: radii mean (1 -/+ p)). Lognormal radii are truncated to [0.5, 2] x mean.
        ``volume_fraction`` 0.78 [0.6, 0.9]: sum(4/3 pi R^3) / V_box of undeformed spheres.
        ``centres_um`` None, ``radii_um`` None: explicit droplets (M, 3) z, y, x and (M,)
        in window coordinates instead of a packing (no periodic images).
        ``shape`` "volume_conserving" | "truncated_spheres".
        ``edge_rounding_um`` 0.15 [0, 0.5]: width of the smooth maximum that rounds the
        face / free-surface edges (volume_conserving only).
        ``curved_faces`` True: Laplace-curved faces (volume_conserving only).
        ``area_prefactor`` 2.2 [0.01, 100], ``area_exponent`` 0.85 [0.2, 3],
        ``area_scatter`` 0.08 [0, 1]: the planted law A_cal = a eps A_true^b.
        ``facet_profile`` "uniform" | "graded" | "soft_edge";
        ``facet_grading_power`` 1 [0.25, 4]: p of (1 - (s/s_f)^2)^p;
        ``facet_edge_width_um`` 0.2 [0.02, 1]: 10-90 % width of the erfc edge;
        ``facet_thickness_um`` 0.25 [0.1, 0.6]: FWHM of the Gaussian normal profile.
        ``film`` False; ``film_thickness_um`` 0.15 [0.02, 0.4]: dark continuous-phase film
        on the face outside the bright facet.
        ``background_grey`` 35, ``droplet_grey`` 95, ``facet_grey`` 205 [0, 255]: object
        grey levels (facet_grey is the peak at the face centre, over droplet_grey).
        ``depth_attenuation_per_um`` 0 [0, 0.2]: object x exp(-k z), z from the first
        slice (background included).
        ``psf_model`` "gaussian" | "widefield_tail"; ``psf_sigma_um`` (0.6, 0.2, 0.2) each
        [0.02, 2]: core sigmas z, y, x; ``psf_tail_fraction`` 0.15 [0, 0.5] and
        ``psf_tail_width_factor`` 2.5 [1.2, 5]: weight and relative widths of the
        Gaussian tail (see :func:`_psf_components`).
        ``voxel_size_um`` (0.3, 0.2, 0.2) each [0.05, 1]; ``supersample`` 3 [1, 6]:
        point samples per voxel and axis (grids over 4.5e8 samples are refused).
        ``noise`` True; ``photons_per_grey`` 3 [0.05, 1000]; ``read_noise_grey`` 2.5
        [0, 50].

    Returns
    -------
    stack : emulsion_fit.stack_io.Stack
        uint8 image (z, y, x); ``psf_sigma_um`` holds the Gaussian core sigmas.
    truth : dict
        Per droplet (M droplets whose free-surface sphere meets the window, as explicit
        copies in window coordinates): ``centres_um`` (M, 3), ``radii_um`` (undeformed,
        volume-equivalent R), ``sphere_radii_um`` (free-surface R'), ``volume_rendered_um3``,
        ``volume_in_window_um3``, ``whole_in_render_grid``, ``periodic_index``.
        Per contact (P pairs i < j of those droplets with R_i + R_j > d): ``contacts``,
        ``reduced_radius_um`` 2 R_i R_j / (R_i + R_j), ``xi_um`` (R_i + R_j - d) / 2,
        ``area_cal_um2`` pi R xi, ``area_true_um2`` (planted facet area),
        ``area_rendered_um2`` (the part of it on the face), ``scatter_factor`` eps,
        ``facet_clipped``, ``contact_points_um`` (facet centre, the face apex),
        ``contact_normals`` (unit, i to j), ``face_area_um2``, ``contact_in_window``.
        ``faces_without_contact`` (K, 2): touching pairs with R_i + R_j <= d (R' > R).
        ``attrs``: the law, counts and every imaging parameter.
    attrs : dict
        Provenance: generator, version, seed and the options.

    Notes
    -----
    Planted law: A_true = (A_cal / (a eps))^(1/b), ln eps ~ N(0, area_scatter), clipped to
    0.9 of the face area. A_true is the support area pi s_f^2 for "uniform" and "graded"
    facets and pi s_half^2 at the half-brightness chord radius for "soft_edge".
    """
    o = validate_options(options)
    sc = _build_scene(o)
    img, n_all, n_win = _render_object_and_blur(sc)
    truth = _truth(sc, n_all, n_win)
    image = add_noise(img, o, sc["rng_noise"])
    attrs = _provenance(o)
    stack = stack_io.Stack(
        image, np.asarray(o["voxel_size_um"]), np.asarray(o["psf_sigma_um"]), attrs=dict(attrs)
    )
    return stack, truth, attrs


def add_noise(img, o, rng):
    """Poisson photon noise (``photons_per_grey`` photons per grey level) plus Gaussian
    read noise, then rounding and clipping to uint8 (255 saturates)."""
    if o["noise"]:
        ppg = o["photons_per_grey"]
        counts = rng.poisson(np.maximum(img, 0.0).astype(np.float64) * ppg)
        img = counts / ppg + rng.normal(0.0, o["read_noise_grey"], img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def write_phantom(path, **options):
    """Render with :func:`render_phantom` and write with :func:`stack_io.write_stack`.

    Returns
    -------
    (stack, truth, attrs)
    """
    stack, truth, attrs = render_phantom(**options)
    stack_io.write_stack(path, stack, truth, attrs)
    return stack, truth, attrs
