"""Synthetic confocal stacks of compressed emulsions with a planted area law.

Geometry. A relaxed polydisperse packing (``packing.make_packing``) in a periodic cube is
imaged through the window [0, L)^3, so droplets at the faces are cut by the border exactly as
in a confocal stack of a larger sample. The packing's radii R_i are the undeformed radii. With
``droplet_volume="conserved"`` (default) each droplet is drawn as the sphere of radius
R'_i >= R_i cut by the radical plane of every contact, R'_i chosen so that the cut sphere holds
4/3 pi R_i^3 (``packing.volume_conserving_radii``): a liquid droplet keeps its volume, so its
free surface bulges as its faces flatten (R' - R is 10-70 nm at phi = 0.80). With
``"truncated"`` R' = R and the droplet loses its lens caps (``truth/volume_ratio``,
typically 0.97-0.995); the paper's sphere reconstruction is exact for those.
``truth/radii_um`` holds R, ``truth/sphere_radii_um`` R'.

Plant. For each contact with R = 2 R1 R2/(R1 + R2) and half overlap xi = (R1 + R2 - d)/2,
both from the undeformed radii, A_cal = pi R xi (paper Eq. 6) and the facet area is set to

    A_true = (A_cal / (a * eps))^(1/b),    ln eps ~ Normal(0, scatter),

so that A_cal = a A_true^b eps (Eq. 7 with multiplicative scatter). The facet is a bright
disc of area A_true and thickness ``facet_thickness_um`` centred on the contact axis in the
radical plane of the drawn spheres. Physical consistency: the disc must fit inside their
intersection circle, area A_geo = pi r_c^2 >= 2 pi R xi = 2 A_cal; for the paper's plant
A_true < A_geo for any A_cal above 1e-4 um^2, and facets that would exceed 0.95 A_geo are
clipped there (counted in ``truth.attrs['n_facets_clipped']``).

Imaging. Grey levels: background 30, droplets 90, facets 210 (paper, Sec. II B), a Gaussian
PSF with per-axis sigma, voxel averaging (2x supersampling), Poisson photon noise with
``photons_per_grey`` photons per grey level plus Gaussian read noise, rounding and clipping to
8 bits (values above 255 saturate).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import StackError, __version__
from .packing import (
    make_packing,
    overlapping_pairs,
    truncated_volumes,
    volume_conserving_radii,
    window_copies,
)
from .reconstruction import render_image_model
from .stack_io import Stack

DEFAULTS = dict(
    box_length_um=20.0,
    volume_fraction=0.80,
    mean_radius_um=3.4,
    polydispersity=0.10,
    area_prefactor=2.67,
    area_exponent=0.78,
    area_scatter=0.10,
    voxel_size_um=(0.4, 0.2, 0.2),
    psf_sigma_um=(0.5, 0.17, 0.17),
    background_grey=30.0,
    droplet_grey=90.0,
    facet_grey=210.0,
    facet_thickness_um=0.4,
    photons_per_grey=4.0,
    read_noise_grey=2.0,
    supersample=2,
    droplet_volume="conserved",
    seed=0,
)

#: ``droplet_volume`` choices: drawn spheres inflated to keep each droplet's volume, or the
#: undeformed spheres cut by the radical planes (the only generator before this option).
DROPLET_VOLUMES = ("conserved", "truncated")


def contact_geometry(c1, c2, r1, r2):
    """Radical-plane point, unit normal (1 -> 2) and intersection-circle radius of two spheres.

    Parameters
    ----------
    c1, c2 : ndarray, shape (P, 3)
    r1, r2 : ndarray, shape (P,)

    Returns
    -------
    points_um : ndarray, shape (P, 3)
    normals : ndarray, shape (P, 3)
    circle_radius_um : ndarray, shape (P,)
        0 where the spheres do not intersect.
    """
    d_vec = c2 - c1
    d = np.linalg.norm(d_vec, axis=1)
    n = d_vec / np.maximum(d, 1e-12)[:, None]
    h1 = (d**2 + r1**2 - r2**2) / (2 * np.maximum(d, 1e-12))
    rc2 = r1**2 - h1**2
    return c1 + h1[:, None] * n, n, np.sqrt(np.clip(rc2, 0, None))


def plant_areas(reduced_radius_um, xi_um, area_prefactor, area_exponent, area_scatter, rng):
    """A_true = (pi R xi / (a eps))^(1/b) with ln eps ~ N(0, scatter). Returns (A_true, eps)."""
    eps = (
        np.exp(rng.normal(0.0, area_scatter, size=np.shape(xi_um)))
        if area_scatter > 0
        else np.ones(np.shape(xi_um))
    )
    a_cal = np.pi * reduced_radius_um * xi_um
    return (a_cal / (area_prefactor * eps)) ** (1.0 / area_exponent), eps


def synthesize(centres_um=None, radii_um=None, shape=None, **options):
    """Make a synthetic stack and its ground truth.

    Parameters
    ----------
    centres_um, radii_um : ndarray, optional
        Explicit droplets (z, y, x in um) imaged in a window of ``shape`` voxels; if omitted a
        packing is generated (``box_length_um``, ``volume_fraction``, ``mean_radius_um``,
        ``polydispersity``) and imaged through its periodic window.
    shape : tuple of 3 int, optional
        Only with explicit droplets.
    **options
        See :data:`DEFAULTS`.

    Returns
    -------
    stack : Stack
    truth : dict
        ``centres_um``, ``radii_um``, ``source_index``, ``contacts``, ``reduced_radius_um``,
        ``xi_um``, ``area_cal_um2``, ``area_true_um2``, ``facet_radius_um``,
        ``intersection_area_um2``, ``volume_ratio`` and ``attrs`` (plant, options).
    attrs : dict
        File-level provenance.
    """
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise StackError(f"synthesize: unknown options {sorted(unknown)}")
    opt = dict(DEFAULTS)
    opt.update({k: v for k, v in options.items() if v is not None})
    b = float(opt["area_exponent"])
    if not (0.3 <= b <= 2.0):
        raise StackError(f"synth: area_exponent={b} outside [0.3, 2.0]")
    if opt["area_prefactor"] <= 0:
        raise StackError(f"synth: area_prefactor={opt['area_prefactor']} must be > 0")
    if opt["droplet_volume"] not in DROPLET_VOLUMES:
        raise StackError(
            f"synth: droplet_volume={opt['droplet_volume']!r}; allowed {list(DROPLET_VOLUMES)}"
        )
    conserved = opt["droplet_volume"] == "conserved"
    voxel = np.asarray(opt["voxel_size_um"], float)
    psf = np.asarray(opt["psf_sigma_um"], float)
    rng = np.random.default_rng(opt["seed"])
    info = {}
    if centres_um is None:
        L = float(opt["box_length_um"])
        pc, pr, info = make_packing(
            L,
            opt["volume_fraction"],
            opt["mean_radius_um"],
            opt["polydispersity"],
            seed=opt["seed"],
        )
        shape = tuple(int(round(L / d)) for d in voxel)
        margin = 4 * psf.max() + 2 * voxel.max()
        spr = volume_conserving_radii(pc, pr, L) if conserved else pr
        centres, sphere_radii, source, _ = window_copies(pc, spr, L, margin)
        radii = pr[source]
        # on the periodic packing: a copy at the window's edge has neighbours outside it
        volume = truncated_volumes(pc, spr, L)[source]
        # the same physical contact seen through two periodic copies gets the same scatter
        n_src = len(pr)
        tree = cKDTree(pc, boxsize=L)
        src_pairs = tree.query_pairs(2 * pr.max(), output_type="ndarray")
        eps_lookup = {}
        if src_pairs.size:
            src_pairs = np.sort(src_pairs, axis=1)
            draws = (
                rng.normal(0.0, opt["area_scatter"], len(src_pairs))
                if opt["area_scatter"] > 0
                else np.zeros(len(src_pairs))
            )
            eps_lookup = {
                (int(i) * n_src + int(j)): float(e) for (i, j), e in zip(src_pairs, draws)
            }
    else:
        centres = np.asarray(centres_um, float).reshape(-1, 3)
        radii = np.asarray(radii_um, float).reshape(-1)
        sphere_radii = volume_conserving_radii(centres, radii) if conserved else radii
        volume = truncated_volumes(centres, sphere_radii)
        source = np.arange(len(radii))
        n_src = len(radii)
        eps_lookup = None
        if shape is None:
            raise StackError("synthesize: explicit droplets need a shape")
        shape = tuple(int(s) for s in shape)

    pairs, reduced, xi = overlapping_pairs(centres, radii)
    if eps_lookup is not None:
        keys = [
            int(min(source[i], source[j])) * n_src + int(max(source[i], source[j]))
            for i, j in pairs
        ]
        eps = np.exp(np.array([eps_lookup.get(k, 0.0) for k in keys]))
    else:
        eps = (
            np.exp(rng.normal(0.0, opt["area_scatter"], len(pairs)))
            if opt["area_scatter"] > 0
            else np.ones(len(pairs))
        )
    area_cal = np.pi * reduced * xi
    area_true = (area_cal / (opt["area_prefactor"] * eps)) ** (1.0 / b)
    if len(pairs):
        pi, pj = pairs[:, 0], pairs[:, 1]
        points, normals, rc = contact_geometry(
            centres[pi], centres[pj], sphere_radii[pi], sphere_radii[pj]
        )
    else:
        points, normals, rc = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    area_geo = np.pi * rc**2
    clipped = area_true > 0.95 * area_geo
    area_true = np.where(clipped, 0.95 * area_geo, area_true)
    facet_r = np.sqrt(area_true / np.pi)
    volume_ratio = volume / (4 / 3 * np.pi * radii**3)

    clean = render_image_model(
        shape,
        voxel,
        psf,
        centres,
        sphere_radii,
        opt["background_grey"],
        opt["droplet_grey"],
        opt["facet_grey"],
        dict(
            points_um=points,
            normals=normals,
            radii_um=facet_r,
            thickness_um=opt["facet_thickness_um"],
        ),
        supersample=opt["supersample"],
    )
    ppg = float(opt["photons_per_grey"])
    if ppg > 0:
        noisy = rng.poisson(np.clip(clean, 0, None) * ppg).astype(np.float32) / ppg
    else:
        noisy = clean.copy()
    if opt["read_noise_grey"] > 0:
        noisy += rng.normal(0.0, opt["read_noise_grey"], noisy.shape).astype(np.float32)
    image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    stack = Stack(image, voxel, psf)
    json_opt = {k: (list(v) if isinstance(v, (tuple, np.ndarray)) else v) for k, v in opt.items()}
    truth = dict(
        centres_um=centres,
        radii_um=radii,
        sphere_radii_um=sphere_radii,
        source_index=source,
        contacts=pairs.astype(np.int64),
        reduced_radius_um=reduced,
        xi_um=xi,
        area_cal_um2=area_cal,
        area_true_um2=area_true,
        scatter_factor=eps,
        facet_radius_um=facet_r,
        intersection_area_um2=area_geo,
        volume_ratio=volume_ratio,
        attrs=dict(
            area_prefactor=float(opt["area_prefactor"]),
            area_exponent=b,
            area_scatter=float(opt["area_scatter"]),
            n_facets_clipped=int(clipped.sum()),
            droplet_volume=opt["droplet_volume"],
            facet_thickness_um=float(opt["facet_thickness_um"]),
            facet_grey=float(opt["facet_grey"]),
            droplet_grey=float(opt["droplet_grey"]),
            background_grey=float(opt["background_grey"]),
            packing=info,
            n_droplets=int(len(radii)),
            n_contacts=int(len(pairs)),
        ),
    )
    attrs = dict(
        generator="emulsion_fit.synth", version=__version__, seed=int(opt["seed"]), options=json_opt
    )
    return stack, truth, attrs
