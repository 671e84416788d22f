"""The whole analysis of one stack: detection -> annealing -> contacts -> fit -> law.

``fit_stack`` runs the paper's procedure (Sec. II B) twice on the same image: with the
detected droplets ("before annealing", Fig. 2 inset) and with the annealed droplets
(Fig. 2 main panel, keeping contacts whose droplets moved and changed radius by less than
``change_tolerance`` of their radius), and returns both fits.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import numpy as np

from . import StackError, __version__, diagnostics
from .annealing import anneal, clipped_levels, polish_exact, radius_bias_um, weight_map
from .calibration import calibrate_facet_sheet, estimate_noise_model, estimate_psf
from .contacts import Contacts, measure_contacts
from .detection import detect_droplets, estimate_grey_levels
from .fit import fit_power_law
from .lawfile import law_from_fit
from .packing import overlapping_pairs, volume_equivalent_radii
from .reconstruction import film_slab_areas_um2, render_facets, render_image_model, render_rim

#: facet model the areas are first measured with when the stack's calibration is estimated
FACET_GREY_START = 210.0
FACET_THICKNESS_START_UM = 0.4
#: significance (A_mea / sigma) of the facets the sheet calibration rests on, and the one it
#: falls back on, in any round, when too few of those are resolved (dim facets)
STRICT_SIGNIFICANCE = 20.0
FALLBACK_SIGNIFICANCE = 10.0

#: ``matched``: plain integral, then the matched filter; ``integral``: plain integral only
AREA_ESTIMATORS = ("matched", "integral")

DEFAULT_OPTIONS = dict(
    n_sweeps=40,
    temperature_start=10.0,
    temperature_end=0.05,
    change_tolerance=0.05,
    min_significance=5.0,
    facet_grey=None,
    facet_thickness_um=None,
    psf_sigma_um=None,
    area_estimator="matched",
    # rounds of the matched filter's update; under strong axial blur 2 are not converged
    # (docs/emulsion_fit.md, "Border caps held": b +0.044 over the true areas' on a
    # sigma_z 0.69 um stack, +0.012 after 24), each round one facet render per measurement
    matched_rounds=2,
    film="auto",
    radius_definition="volume",
    method="effective_variance",
    min_xi_um=0.05,
    deming_ratio=1.0,
    n_bootstrap=1000,
    level=0.95,
    min_radius_um=1.0,
    max_radius_um=15.0,
    min_separation_um=2.0,
    min_contacts=10,
    seed=0,
    polish_iterations=3,
    facet_rounds=1,
    correct_radius_bias=True,
    # off by default: on film stacks the rim takes the film's darkness (docs/emulsion_fit.md)
    rim="off",
)


@dataclass
class StackFit:
    """Everything ``fit_stack`` found (see the attributes' names)."""

    options: dict
    initial_centres_um: np.ndarray
    initial_radii_um: np.ndarray
    annealed_centres_um: np.ndarray
    annealed_radii_um: np.ndarray
    contacts_before: Contacts
    contacts_after: Contacts
    selected_before: np.ndarray
    selected_after: np.ndarray
    fit_before: object
    fit_after: object
    anneal_result: object
    levels: object
    radius_bias_um: float
    cost_before: float
    cost_after: float
    polish_history: list = field(default_factory=list)
    wall_time_s: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


#: what "undeformed radius" R means in xi = (R1 + R2 - d) / 2: the fitted sphere's radius (the
#: paper's reconstruction), or the radius of the ball with the reconstructed droplet's volume
RADIUS_DEFINITIONS = ("sphere", "volume")


def _overlap_with_radii(contacts, centres, radii):
    """``contacts`` with R, xi and A_cal = pi R xi recomputed from ``radii`` (same pairs)."""
    out = dataclasses.replace(contacts)
    if len(contacts.pairs) == 0:
        return out
    i, j = contacts.pairs[:, 0], contacts.pairs[:, 1]
    d = np.linalg.norm(centres[j] - centres[i], axis=1)
    with np.errstate(invalid="ignore"):  # NaN radii (no volume) give NaN xi: never selected
        out.reduced_radius_um = 2 * radii[i] * radii[j] / (radii[i] + radii[j])
    out.xi_um = (radii[i] + radii[j] - d) / 2
    out.area_cal_um2 = np.pi * out.reduced_radius_um * out.xi_um
    return out


def _volume_radii(centres, radii, contacts, rim_um, film_um):
    """Volume-equivalent radii of the droplets, less their contact lines' rounding over
    ``rim_um`` and the film ``film_um`` thick on their faces outside the facets (half of each
    face's slab, :func:`~.reconstruction.film_slab_areas_um2`, to either droplet)."""
    removed = None
    if film_um > 0 and len(contacts.pairs):
        slab, _, _ = film_slab_areas_um2(centres, radii, contacts.pairs, film_um)
        half = 0.5 * film_um * np.clip(slab - np.clip(contacts.area_mea_um2, 0, None), 0, None)
        removed = np.zeros(len(radii))
        np.add.at(removed, contacts.pairs[:, 0], half)
        np.add.at(removed, contacts.pairs[:, 1], half)
    return volume_equivalent_radii(centres, radii, rim_um=rim_um, removed_um3=removed)


def _applied_film_um(film):
    """Thickness (um) of the film a measurement put into the model; 0 if none."""
    return film["thickness_um"] if film.get("applied") else 0.0


def _select(contacts, opt, extra=None):
    """Contacts that enter the fit.

    With the default ``effective_variance`` estimator the selection is on the regressor only
    (xi >= ``min_xi_um``: the reconstruction's xi error is a few nm), plus the cylinder inside
    the image and no saturated voxel; faint or even negative A_mea stay in, so that the
    selection cannot bias b. The log-log estimators need A_mea > 0 and use
    ``min_significance`` instead.
    """
    keep = (contacts.xi_um > 0) & contacts.inside & ~contacts.saturated
    if opt["method"] == "effective_variance":
        keep &= contacts.xi_um >= opt["min_xi_um"]
    else:
        keep &= contacts.area_mea_um2 > 0
        keep &= contacts.significance >= opt["min_significance"]
    if extra is not None:
        keep &= extra
    return keep


def _sigma_xi(contacts, cov):
    """Standard error of xi from the droplets' covariances (None: 0)."""
    if cov is None or len(contacts.pairs) == 0:
        return np.zeros(len(contacts.pairs))
    i, j = contacts.pairs[:, 0], contacts.pairs[:, 1]
    n = contacts.normals
    var = (
        cov[i, 3, 3]
        + cov[j, 3, 3]
        + np.einsum("pa,pab,pb->p", n, cov[i, :3, :3], n)
        + np.einsum("pa,pab,pb->p", n, cov[j, :3, :3], n)
    ) / 4
    return np.sqrt(np.clip(var, 0, None))


#: the polish with a film in the model runs this many times ``polish_iterations``
FILM_POLISH_ITERATIONS = 3
#: a film is polished with, and taken off the volume radii, only where it takes away at
#: least this share of the squared residual in the contacts' cylinders: a film that is there
#: darkens every face (0.33-0.39 on the grid's uniform-facet film rows, 0.08-0.15 under
#: soft-edged and graded facets, but 0.013 on one soft-edged row); one that reads rounded
#: contact lines' or a PSF error's darkness takes 0.002-0.04 (measured), and polishing with
#: it cost b up to +0.15
FILM_POLISH_MIN_EXPLAINED = 0.05
#: film template: continuous phase of this thickness on the faces outside the facets (um)
FILM_NOMINAL_THICKNESS_UM = 0.1
#: smallest film put into the model, in units of the nominal thickness (5 nm)
FILM_MIN_NOMINAL = 0.05
#: rounding width the first template of a contact line's rim is drawn with (um); the estimate
#: scales it by the square root of the fitted amplitude (the rim's volume goes as k^2)
RIM_START_UM = 0.1


def _film_template(stack, centres, radii, contacts, contrast, thickness_um, renders=None):
    """Unit film template, in grey levels per nominal film (``FILM_NOMINAL_THICKNESS_UM``),
    for a film of thickness ``thickness_um`` on the faces outside the facets: the slab cut
    from the spheres' union (:func:`~.reconstruction.film_slab_areas_um2`) less the facet,
    darkened by the droplet contrast."""
    slab, pts, nrm = film_slab_areas_um2(centres, radii, contacts.pairs, thickness_um)
    args = (stack.shape, stack.voxel_size_um, stack.psf_sigma_um, pts, nrm)
    face = _rendered(
        renders,
        ("film", float(thickness_um), contacts.pairs.tobytes())
        + _droplets_key(stack, centres, radii),
        lambda: render_facets(*args, slab, FILM_NOMINAL_THICKNESS_UM),
    )
    facet = render_facets(*args, np.clip(contacts.area_mea_um2, 0, None), FILM_NOMINAL_THICKNESS_UM)
    return (-contrast * np.clip(face - facet, 0, None)).astype(np.float32)


def _film_step(stack, contacts, residual, unit, noise):
    """Darkness of the film the residual image still holds, in nominal films: per contact,
    the residual projected on the film template; the median over the contacts whose face
    carries most of the template is the estimate, its standard error from their spread.
    Returns (darkness, standard error)."""
    from .contacts import match_facets

    rt, tt = match_facets(stack, contacts, residual, unit)
    use = contacts.inside & (tt > 0)
    if use.sum() == 0:
        return 0.0, np.inf
    if use.sum() < 10:
        # too few for a spread: the pooled projection and its noise error
        return float(rt[use].sum() / tt[use].sum()), noise / np.sqrt(tt[use].sum())
    use &= tt > np.median(tt[use])
    beta = rt[use] / tt[use]
    med = float(np.median(beta))
    se = float(1.2533 * 1.4826 * np.median(np.abs(beta - med)) / np.sqrt(len(beta)))
    return med, se


def _rim_step(stack, contacts, residual, unit, swell, noise):
    """Rounding the residual image still holds, in units of the rim template ``unit``: per
    contact, the residual projected on the rim and on ``swell`` (both droplets' spheres grown
    alike) together, so that a radius error of a few nm, which darkens or lightens the same
    crease, is not read as a rim; the median over the contacts whose face carries most of the
    rim, and its standard error from their spread. Returns (step, standard error)."""
    from .contacts import match_facets

    r1, t11 = match_facets(stack, contacts, residual, unit)
    r2, t22 = match_facets(stack, contacts, residual, swell)
    t12, _ = match_facets(stack, contacts, unit, swell)
    det = t11 * t22 - t12**2
    use = contacts.inside & (t11 > 0) & (det > 1e-6 * t11 * t22)
    if use.sum() == 0:
        return 0.0, np.inf
    if use.sum() < 10:
        # too few for a spread: the pooled projection and its noise error
        T = np.array([[t11[use].sum(), t12[use].sum()], [t12[use].sum(), t22[use].sum()]])
        beta = np.linalg.solve(T, [r1[use].sum(), r2[use].sum()])[0]
        return float(beta), float(noise * np.sqrt(np.linalg.inv(T)[0, 0]))
    use &= t11 > np.median(t11[use])
    beta = (t22[use] * r1[use] - t12[use] * r2[use]) / det[use]
    med = float(np.median(beta))
    se = float(1.2533 * 1.4826 * np.median(np.abs(beta - med)) / np.sqrt(len(beta)))
    return med, se


def _droplets_key(stack, centres, radii):
    """What a render of the droplets alone depends on, as a dictionary key."""
    return (
        tuple(stack.shape),
        tuple(np.asarray(stack.voxel_size_um, float)),
        tuple(np.asarray(stack.psf_sigma_um, float)),
        np.asarray(centres, float).tobytes(),
        np.asarray(radii, float).tobytes(),
    )


def _rendered(renders, key, build):
    """``build()``, kept in the dictionary ``renders`` under ``key`` (None: not kept). A fit
    measures the same droplets up to a dozen times; their renders are built once, read-only."""
    if renders is None:
        return build()
    if key not in renders:
        out = build()
        out.flags.writeable = False
        renders[key] = out
    return renders[key]


def _measure(
    stack,
    centres,
    radii,
    weight,
    noise,
    facet_grey,
    facet_thickness_um,
    rounds=2,
    levels_margin_um=2.0,
    inner_occupancy=0.8,
    matched_rounds=2,
    min_template_area_um2=0.05,
    film=None,
    renders=None,
    rim=None,
):
    """Facet areas against the exact sphere-union model (2x supersampled).

    1. Grey levels by least squares on ``weight`` voxels outside every contact's integration
       cylinder and ``levels_margin_um`` from the border (1 grey on the droplet level is
       ~0.3 um^2 per facet in a plain integral).
    2. Plain integral A_k = int_cyl_k (I - M) dV / S over voxels deep inside the union
       (occupancy > ``inner_occupancy``); then ``rounds`` times: all positive facets F into the
       model, capture fraction of the mask from F, A_k <- A_k + int (I - M - F) / (S capture).
    3. ``matched_rounds`` matched-filter updates, A_k <- A_k (1 + sum r F / sum F^2) over the
       cylinder with r = I - M - F: the facet's own blurred profile weights the voxels, so the
       droplet surfaces crossing the cylinder (where nm radius errors leave residuals) hardly
       count, and the noise is ~3x lower than the plain integral's. Standard errors follow.
    4. With ``rim`` {"mode": "auto"}: the rounding of the contact lines (a darker band about
       each face, ``render_rim``) estimated from the residual and, if there, kept in the model;
       its width goes to ``rim["k_um"]`` and is where the next call starts. Then the film
       (``film``), with the rim in the model.
    """
    from .contacts import facet_cylinder_mask
    from .synth import contact_geometry

    key = _droplets_key(stack, centres, radii)
    occ = _rendered(
        renders,
        ("spheres",) + key,
        lambda: render_image_model(
            stack.shape, stack.voxel_size_um, stack.psf_sigma_um, centres, radii, 0.0, 1.0
        ),
    )
    cylinders = _rendered(
        renders, ("cylinders",) + key, lambda: facet_cylinder_mask(stack, centres, radii)
    )
    w = weight.astype(bool) & ~cylinders
    # droplets cut by the border are reconstructed worst: fit the levels away from it
    margin = np.floor(levels_margin_um / np.asarray(stack.voxel_size_um)).astype(int)
    if np.all(2 * margin < np.asarray(stack.shape) - 4):
        inner = np.zeros(stack.shape, bool)
        inner[
            margin[0] : stack.shape[0] - margin[0],
            margin[1] : stack.shape[1] - margin[1],
            margin[2] : stack.shape[2] - margin[2],
        ] = True
        if (w & inner).sum() >= 1000:
            w &= inner
    if w.sum() < 100:
        w = weight.astype(bool)
    # a spurious droplet's background voxels would lower the droplet level, which the
    # integrals over the cylinders (tens of um^3 each) read as area: leave out the outliers
    A = np.vstack([np.ones(int(w.sum())), occ[w]]).T
    bg, contrast = clipped_levels(A, stack.image[w].astype(np.float64), noise)
    sheet = (facet_grey - (bg + contrast)) * facet_thickness_um
    if sheet <= 0:
        raise StackError(
            f"{stack.path or '<memory>'}: facet_grey={facet_grey} must exceed the "
            f"droplet grey level {bg + contrast:.1f}"
        )
    model = (bg + contrast * occ).astype(np.float32)
    image_model = model
    # integrate only deep inside the union (occ > inner_occupancy): there a radius error of a
    # few nm does not change the model, whereas on the droplet surfaces that cross a cylinder it
    # changes the integral by contrast * dR * surface ~ 0.1 um^2 per 5 nm
    inner = occ > inner_occupancy

    def areas(model):
        image_model = model
        con = measure_contacts(stack, centres, radii, model, noise, sheet, mask=inner)
        con_full = measure_contacts(stack, centres, radii, model, noise, sheet)
        con.inside = con_full.inside
        for k in range(rounds + matched_rounds):
            # every positive facet goes into the model: an unmodelled faint one leaks into its
            # neighbours' cylinders
            ok = con.area_mea_um2 > 0
            matched = k >= rounds
            if not ok.any() and not matched:
                break
            fp = con.pairs if matched else con.pairs[ok]
            pts, nrm, _ = contact_geometry(
                centres[fp[:, 0]], centres[fp[:, 1]], radii[fp[:, 0]], radii[fp[:, 1]]
            )
            # the matched filter needs a template for every contact: faint ones get a small disc
            a_model = (
                np.clip(con.area_mea_um2, min_template_area_um2, None)
                if matched
                else con.area_mea_um2[ok]
            )
            fac = render_facets(
                stack.shape,
                stack.voxel_size_um,
                stack.psf_sigma_um,
                pts,
                nrm,
                a_model,
                facet_thickness_um,
            )
            fac_grey = ((facet_grey - bg - contrast) * fac).astype(np.float32)
            if matched:
                from .contacts import match_facets

                resid = stack.image.astype(np.float32) - model - fac_grey
                rt, tt = match_facets(stack, con, resid, fac_grey)
                # a template outside the image (tt ~ 0) carries no information: keep that area
                seen = tt > 1.0
                tt = np.where(seen, tt, 1.0)
                con.area_mea_um2 = np.where(seen, a_model * (1.0 + rt / tt), con.area_mea_um2)
                con.area_sigma_um2 = np.where(seen, a_model * noise / np.sqrt(tt), np.inf)
                image_model = model + fac_grey
                continue
            # fraction of each facet's blurred signal that the inner mask keeps (model facets)
            zero = np.zeros(stack.shape, np.float32)
            f_in = measure_contacts(
                stack, centres, radii, zero - fac_grey, 1.0, sheet, pairs=con.pairs, mask=inner
            ).area_mea_um2
            f_all = measure_contacts(
                stack, centres, radii, zero - fac_grey, 1.0, sheet, pairs=con.pairs
            ).area_mea_um2
            capture = np.where(
                f_all > 1e-6, np.clip(f_in / np.maximum(f_all, 1e-12), 0.3, 1.0), 1.0
            )
            upd = measure_contacts(
                stack, centres, radii, model + fac_grey, noise, sheet, pairs=con.pairs, mask=inner
            )
            prev = np.where(ok, con.area_mea_um2, 0.0)
            con.area_mea_um2 = prev + upd.area_mea_um2 / capture
            con.area_sigma_um2 = upd.area_sigma_um2 / capture
            image_model = model + fac_grey
        return con, image_model

    rim = {"mode": "off", "k_um": 0.0} if rim is None else rim
    k = float(rim.get("k_um", 0.0))
    grid = (stack.shape, stack.voxel_size_um, stack.psf_sigma_um)

    def with_rim(k_um):
        """The droplet model with contact lines rounded over ``k_um``."""
        if k_um <= 0:
            return model
        return model + _rendered(
            renders,
            ("rim", float(k_um)) + key,
            lambda: (
                -contrast
                * render_rim(*grid, centres, radii, overlapping_pairs(centres, radii)[0], k_um)
            ),
        )

    def swell():
        """The droplets' model grown by 10 nm, less the model."""
        grown = _rendered(
            renders,
            ("spheres",) + _droplets_key(stack, centres, radii + 0.01),
            lambda: render_image_model(*grid, centres, radii + 0.01, 0.0, 1.0),
        )
        return contrast * (grown - occ)

    con, image_model = areas(with_rim(k))
    if rim.get("mode") == "auto" and len(con.pairs):
        # the rim takes a volume ~ k^2 from the union's crease: the residual's projection on
        # the rim at the current k (at RIM_START_UM while none is modelled) rescales k by the
        # square root of what the image holds
        for _ in range(4):
            k_t = k if k > 0 else RIM_START_UM
            resid = stack.image.astype(np.float32) - image_model
            step, se = _rim_step(stack, con, resid, with_rim(k_t) - model, swell(), noise)
            if k == 0 and not step > 3 * se:
                # none seen: the widest rounding within 3 standard errors of the image
                rim.update(k_upper_um=float(k_t * np.sqrt(max(step, 0.0) + 3 * se)))
                break
            scale = np.sqrt(max(step + (k > 0), 0.0))
            k_new = k_t * scale
            rim.update(se_um=float(0.5 * k_t * se / max(scale, 1e-3)))
            if abs(k_new - k) < 0.03 * k_new:
                break
            k = float(k_new)
            con, image_model = areas(with_rim(k))
        if k > 0:
            rim.pop("k_upper_um", None)
        rim.update(k_um=k, applied=bool(k > 0))
    model = with_rim(k)
    if film is not None and film.get("mode") == "auto" and len(con.pairs):
        # a dark film of continuous phase on the faces around the facets: estimate its
        # darkness from the image, and only if it is there put it into the model
        total = 0.0

        def template(darkness):
            return _film_template(
                stack, centres, radii, con, contrast, darkness * FILM_NOMINAL_THICKNESS_UM, renders
            )

        def rss(image_model):
            return float(np.sum((stack.image[cylinders] - image_model[cylinders]) ** 2))

        rss_without = rss(image_model)
        without = con, image_model
        # each step is a projection with the facets held: a few alternations converge
        for _ in range(4):
            resid = stack.image.astype(np.float32) - image_model
            step, se = _film_step(stack, con, resid, template(total), noise)
            if film.get("darkness") is None:
                film.update(darkness=0.0, se=se)
            if not (step > 3 * se and total + step > FILM_MIN_NOMINAL):
                break
            total += step
            con, image_model = areas(model + total * template(total))
        # share of the squared residual in the contacts' cylinders the film takes away
        explained = 1.0 - rss(image_model) / rss_without if rss_without > 0 else 0.0
        if total > 0 and explained <= 0:
            # each step lowered the residual with the facets held, yet with the areas
            # measured again the fit is worse: the film template is taking up a misfit of
            # the facets' (on three synth grid rows, which have no film, under strong axial
            # blur: 0.011-0.045 um read, b 0.02-0.044 too high; with 6 matched rounds none)
            con, image_model = without
        film.update(
            darkness=float(total),
            se=float(se),
            applied=bool(total > 0 and explained > 0),
            thickness_um=float(total * FILM_NOMINAL_THICKNESS_UM),
            explained=explained,
        )
    return con, (float(bg), float(contrast)), image_model


def _calibrate_psf(stack, levels, centres_um, radii_um, opt):
    """The PSF given (``psf_sigma_um``), stated by the file, or else estimated from the
    droplets' free surfaces (and then estimated anyway, as a check).

    Returns the stack carrying that PSF, the calibration record, and the droplets to start
    the annealing from (refined by the edge fit when the PSF was estimated).
    """
    stated = stack.attrs.get("psf_sigma_um_source", "default")
    noise = estimate_noise_model(stack, levels)
    record = dict(
        noise_model=dict(gain=noise.gain, offset_grey2=noise.offset, n_voxels=noise.n_voxels),
        psf_stated_um=[float(v) for v in stack.psf_sigma_um],
        psf_stated_source=stated,
    )
    # a PSF the user gives, or the file states, is used; the estimate is then only a check
    given = opt["psf_sigma_um"] is not None or stated == "file"
    if given:
        if opt["psf_sigma_um"] is not None:
            stack = dataclasses.replace(stack, psf_sigma_um=np.asarray(opt["psf_sigma_um"], float))
        record.update(
            psf_source="given" if opt["psf_sigma_um"] is not None else "file",
            psf_sigma_um=[float(v) for v in stack.psf_sigma_um],
        )
        if opt["psf_sigma_um"] is not None:
            record["psf_given_um"] = record["psf_sigma_um"]
    from .annealing import model_sum, unexplained_mask

    weight = weight_map(stack, levels).astype(bool)
    S = model_sum(stack.shape, centres_um, radii_um, stack.voxel_size_um, stack.psf_sigma_um)
    bg, contrast = levels.background, levels.droplet - levels.background
    weight &= ~unexplained_mask(S, stack.image, bg, contrast)
    try:
        est = estimate_psf(
            stack,
            centres_um,
            radii_um,
            levels,
            weight,
            noise,
            initial_sigma_um=stack.psf_sigma_um,
            seed=opt["seed"],
            # checking a given PSF takes one fit on the edges it selects: the check warns
            # at 15 % mismatches, further rounds move the estimate by ~1 %
            **({"max_rounds": 1} if given else {}),
        )
    except StackError:
        if not given:
            raise
        # a given PSF is only checked against the image: no free surface, no check
        record["psf_fit"] = None
        return stack, record, centres_um, radii_um
    record["psf_fit"] = est.summary()
    if given:
        return stack, record, centres_um, radii_um
    record.update(psf_source="estimated", psf_sigma_um=est.summary()["psf_sigma_um"])
    stack = dataclasses.replace(stack, psf_sigma_um=est.psf_sigma_um)
    return stack, record, est.centres_um, est.radii_um


def _facet_start(opt):
    """Facet grey level and thickness to measure with: given, or the start of the calibration."""
    grey = opt["facet_grey"] if opt["facet_grey"] is not None else FACET_GREY_START
    thickness = (
        opt["facet_thickness_um"]
        if opt["facet_thickness_um"] is not None
        else FACET_THICKNESS_START_UM
    )
    return float(grey), float(thickness)


def _measure_calibrated(
    stack, centres, radii, weight, facet_grey, measure, record, estimate, rounds=5, tolerance=0.02
):
    """``_measure`` with the facet grey level calibrated on the result and measured again,
    until the sheet brightness changes by less than ``tolerance`` (the templates' sizes
    depend on the areas, so one calibration is not yet self-consistent)."""
    film = record.setdefault("film", {})
    film["mode"] = measure["film_mode"]
    rim = record.setdefault("rim", {"mode": "off", "k_um": 0.0})
    kw = dict({k: v for k, v in measure.items() if k != "film_mode"}, rim=rim)
    con, levels, model = _measure(
        stack, centres, radii, weight, facet_grey=facet_grey, film=film, **kw
    )
    if not estimate:
        return con, levels, model, facet_grey
    history = record.setdefault("facet_sheet_history_grey_um", [])
    thickness = measure["facet_thickness_um"]
    # the wide grid of trial areas until the sheet brightness is within 15 %, then the fine one
    fine = record.get("facet_source") == "estimated"
    for _ in range(rounds):
        droplet = levels[0] + levels[1]
        new = _calibrate_facets(stack, con, model, levels, facet_grey, thickness, record, fine=fine)
        change = (new - droplet) / (facet_grey - droplet) - 1
        facet_grey = new
        history.append(float((facet_grey - droplet) * thickness))
        con, levels, model = _measure(
            stack, centres, radii, weight, facet_grey=facet_grey, film=film, **kw
        )
        if abs(change) < tolerance and fine:
            break
        fine = abs(change) < 0.15
    return con, levels, model, facet_grey


def _calibrate_facets(
    stack, contacts, image_model, levels, facet_grey, thickness, record, fine=True
):
    """Sheet brightness from the resolved facets; the facet grey level that gives it at the
    template thickness (only their product S enters the areas). Records it in ``record``."""
    droplet = levels[0] + levels[1]
    sheet0 = (facet_grey - droplet) * thickness
    from .calibration import AREA_SCALES, AREA_SCALES_FINE

    args = (stack, contacts, image_model, facet_grey - droplet, thickness, sheet0)
    scales = AREA_SCALES_FINE if fine else AREA_SCALES
    # a sheet assumed too bright makes every facet look small: be lenient at first
    min_resolution = 1.5 if fine else 1.0
    significance = STRICT_SIGNIFICANCE
    cal = calibrate_facet_sheet(
        *args, scales=scales, min_resolution=min_resolution, min_significance=significance
    )
    if cal is None:
        # dim facets: too few bracketed among those >= 20 sigma. The estimate rests on more,
        # noisier shapes (>= 10 sigma), in the fine rounds as in the first
        significance = FALLBACK_SIGNIFICANCE
        cal = calibrate_facet_sheet(
            *args, scales=scales, min_resolution=min_resolution, min_significance=significance
        )
    record.setdefault("facet_min_significance_history", []).append(
        significance if cal is not None else None
    )
    if cal is None and record.get("facet_source") == "estimated":
        return facet_grey  # keep the estimate of the previous round
    record["facet"] = cal.summary() if cal is not None else "not enough resolved facets"
    record["facet_source"] = "estimated" if cal is not None else "assumed"
    if cal is None:
        return facet_grey
    return droplet + cal.sheet_grey_um / thickness


def _rim_check(
    stack, centres, radii, weight, measure, contacts, selected, fit, radius, fit_kw, film_um
):
    """The rounding of the contact lines that the image shows, measured on the final droplets
    and left out of the law, and b with it modelled (:func:`diagnostics.rim_split`).

    ``measure`` holds ``_measure``'s keywords (its ``rim`` is replaced); ``contacts``,
    ``selected`` and ``fit`` are the law's, with the ``radius`` definition it used and the
    film (``film_um``) its volume radii were taken with. Returns
    the split, or ``k_um`` = 0 and ``k_upper_um`` when no rounding is seen.
    """
    rim = {"mode": "auto", "k_um": 0.0}
    areas, _, _ = _measure(stack, centres, radii, weight, **dict(measure, rim=rim))
    if not rim["applied"]:
        return dict(k_um=0.0, k_upper_um=rim.get("k_upper_um"), difference=0.0, sigmas=0.0)
    rounded = dataclasses.replace(
        contacts, area_mea_um2=areas.area_mea_um2, area_sigma_um2=areas.area_sigma_um2
    )
    if radius == "volume":
        rounded = _overlap_with_radii(
            rounded, centres, _volume_radii(centres, radii, rounded, rim["k_um"], film_um)
        )
    return diagnostics.rim_split(rounded, selected, fit, rim, fit_kw)


def _model_checks(
    stack,
    contacts,
    selected,
    image_model,
    weight,
    centres,
    radii,
    calibration,
    fit_kw,
    split,
    rim_check=None,
):
    """The numbers of ``diagnostics`` and the warnings they raise (``fit_kw``: the checks'
    fit keywords; ``split``: the other area estimator's law, :func:`diagnostics.estimator_split`;
    ``rim_check``: the law with the contact lines' rounding modelled,
    :func:`diagnostics.rim_split`)."""
    from .calibration import NoiseModel
    from .contacts import facet_cylinder_mask

    nm = calibration["noise_model"]
    noise = NoiseModel(nm["gain"], nm["offset_grey2"], nm["n_voxels"])
    bg, drop = calibration["grey_levels"]
    inner = image_model > bg + 0.5 * (drop - bg)
    cylinders = facet_cylinder_mask(stack, centres, radii)
    checks = dict(
        contact_residual_ratio=diagnostics.contact_residual_ratio(
            stack, image_model, noise, weight.astype(bool), cylinders, inner
        ),
        orientation_split=diagnostics.orientation_split(contacts, selected, fit_kw),
        facet_median_significance=float(np.median(contacts.significance[selected])),
        estimator_split=split,
        rim_split=rim_check,
    )
    warnings = diagnostics.calibration_warnings(calibration) + diagnostics.result_warnings(checks)
    return checks, warnings


def _matched_rounds(opt, estimator):
    """Matched-filter rounds of an area measurement with ``estimator`` (none for the integral)."""
    return opt["matched_rounds"] if estimator == "matched" else 0


def fit_stack(stack, progress=True, **options):
    """Run the pipeline on a stack.

    Parameters
    ----------
    stack : Stack
    progress : bool
    **options
        See :data:`DEFAULT_OPTIONS`.

    Returns
    -------
    StackFit

    Raises
    ------
    StackError
        Constant image, no droplets, fewer than ``min_contacts`` usable contacts, etc.
    """
    unknown = set(options) - set(DEFAULT_OPTIONS)
    if unknown:
        raise StackError(f"fit: unknown options {sorted(unknown)}")
    opt = dict(DEFAULT_OPTIONS)
    opt.update({k: v for k, v in options.items() if v is not None})
    where = stack.path or "<memory>"
    if not (0 < opt["change_tolerance"] <= 1):
        raise StackError(f"{where}: change_tolerance={opt['change_tolerance']} must be in (0, 1]")
    if opt["film"] not in ("auto", "off"):
        raise StackError(f"{where}: film={opt['film']!r}; allowed ['auto', 'off']")
    if opt["rim"] not in ("auto", "off"):
        raise StackError(f"{where}: rim={opt['rim']!r}; allowed ['auto', 'off']")
    if opt["radius_definition"] not in RADIUS_DEFINITIONS:
        raise StackError(
            f"{where}: radius_definition={opt['radius_definition']!r}; allowed "
            f"{list(RADIUS_DEFINITIONS)}"
        )
    if not (isinstance(opt["matched_rounds"], (int, np.integer)) and opt["matched_rounds"] >= 1):
        raise StackError(
            f"{where}: matched_rounds={opt['matched_rounds']!r} must be an integer >= 1"
        )
    if opt["area_estimator"] not in AREA_ESTIMATORS:
        raise StackError(
            f"{where}: area_estimator={opt['area_estimator']!r}; allowed {list(AREA_ESTIMATORS)}"
        )
    times = {}
    t = time.perf_counter()
    levels = estimate_grey_levels(stack)
    if levels.saturated_fraction > 0.05:
        raise StackError(
            f"{where}: {100 * levels.saturated_fraction:.1f} % of voxels are saturated "
            "(255); allowed <= 5 %; re-acquire with a lower gain"
        )
    drops = detect_droplets(
        stack, levels, opt["min_radius_um"], opt["max_radius_um"], opt["min_separation_um"]
    )
    times["detection_s"] = time.perf_counter() - t
    c0, r0 = drops.centres_um, drops.radii_um
    n_drop = len(r0)
    if n_drop < 2:
        raise StackError(
            f"{where}: {n_drop} droplet detected; a contact needs two, no law can be fitted"
        )

    t = time.perf_counter()
    stack, calibration, c_start, r_start = _calibrate_psf(stack, levels, c0, r0, opt)
    times["psf_s"] = time.perf_counter() - t

    facet_grey, thickness = _facet_start(opt)
    calibration["rim"] = {"mode": opt["rim"], "k_um": 0.0}
    estimate_facets = opt["facet_grey"] is None
    measure = dict(
        renders={},
        noise=levels.noise,
        facet_thickness_um=thickness,
        matched_rounds=_matched_rounds(opt, opt["area_estimator"]),
        film_mode=opt["film"],
    )
    res = anneal(
        stack,
        c_start,
        r_start,
        levels,
        n_sweeps=opt["n_sweeps"],
        temperature_start=opt["temperature_start"],
        temperature_end=opt["temperature_end"],
        seed=opt["seed"],
        progress=progress,
    )
    times["annealing_s"] = res.wall_time_s
    # Gauss-Newton polish against the exact forward model, first spheres only, then with the
    # measured facets in the model (their blurred tails otherwise pull the droplets together)
    t = time.perf_counter()
    polish_hist = []
    c1, r1 = res.centres_um, res.radii_um

    def polish_with_facets(centres, radii, pairs, areas, n_iterations, film_um=0.0):
        """The polish with the measured facets (and a film ``film_um`` thick) in the model,
        at the current facet grey level and rim."""
        return polish_exact(
            stack,
            centres,
            radii,
            res.weight,
            n_iterations=n_iterations,
            facet_pairs=pairs,
            facet_areas_um2=areas,
            facet_grey=facet_grey,
            facet_thickness_um=thickness,
            return_covariance=True,
            rim_um=calibration["rim"]["k_um"],
            noise_grey=levels.noise,
            film_um=film_um,
        )

    cov = None
    bias = 0.0
    if opt["polish_iterations"] > 0:
        c1, r1, h = polish_exact(
            stack,
            c1,
            r1,
            res.weight,
            n_iterations=opt["polish_iterations"],
            noise_grey=levels.noise,
        )
        polish_hist += h
        # The film is judged on the final droplets only: before this polish the facets'
        # blurred tails have pulled the droplets together, so the gaps beside the facets read
        # dark (a film of ~0.27 nominal on a stack that has none), and the facets given to
        # the polish need their areas, not the film, which the polish does not model.
        for _ in range(opt["facet_rounds"]):
            prov, lv, image_model, facet_grey = _measure_calibrated(
                stack,
                c1,
                r1,
                res.weight,
                facet_grey,
                dict(measure, film_mode="off"),
                calibration,
                estimate_facets,
            )
            ok = prov.area_mea_um2 > 0
            c1, r1, h, cov = polish_with_facets(
                c1, r1, prov.pairs[ok], prov.area_mea_um2[ok], opt["polish_iterations"]
            )
            polish_hist += h
    elif opt["correct_radius_bias"]:
        bias = radius_bias_um(stack.voxel_size_um, stack.psf_sigma_um, float(np.median(r1)))
        r1 = r1 - bias
    times["polish_s"] = time.perf_counter() - t
    t = time.perf_counter()
    after, levels_after, image_model, facet_grey = _measure_calibrated(
        stack, c1, r1, res.weight, facet_grey, measure, calibration, estimate_facets
    )
    times["contacts_after_s"] = time.perf_counter() - t
    film = calibration["film"]
    film_um = _applied_film_um(film)
    if film.get("explained", 0.0) < FILM_POLISH_MIN_EXPLAINED:
        film_um = 0.0  # darkness of something else (rounded contact lines, a PSF error)
    if film_um > 0 and opt["polish_iterations"] > 0:
        # the film darkens every face, and the polish, which had not seen it, shrank the
        # spheres (0.05 um on a 0.15 um film): polish again with it in the model, measure
        # again. Three times the iterations: 3 left 0.011 um of that, 9 0.006 (measured)
        t = time.perf_counter()
        c1, r1, h, cov = polish_with_facets(
            c1,
            r1,
            after.pairs,
            np.clip(after.area_mea_um2, 0, None),
            FILM_POLISH_ITERATIONS * opt["polish_iterations"],
            film_um,
        )
        polish_hist += h
        film["polished_with_um"] = film_um
        times["polish_s"] += time.perf_counter() - t
        t = time.perf_counter()
        after, levels_after, image_model, facet_grey = _measure_calibrated(
            stack, c1, r1, res.weight, facet_grey, measure, calibration, estimate_facets
        )
        film_um = _applied_film_um(film)
        times["contacts_after_s"] += time.perf_counter() - t
    t = time.perf_counter()
    if not estimate_facets:
        # a given facet grey level is checked against the resolved facets, not replaced
        _calibrate_facets(
            stack, after, image_model, levels_after, facet_grey, thickness, calibration
        )
        calibration["facet_source"] = "given"
    calibration["grey_levels"] = [levels_after[0], levels_after[0] + levels_after[1]]
    calibration["facet_grey"] = float(facet_grey)
    calibration["facet_thickness_um"] = float(thickness)
    times["contacts_after_s"] += time.perf_counter() - t
    t = time.perf_counter()
    # the detected droplets measured with the same imaging calibration (paper, Fig. 2 inset)
    w0 = weight_map(stack, levels)
    # the measurements after the final one hold its calibration: the rim's width stays
    final = dict(
        {k: v for k, v in measure.items() if k != "film_mode"},
        facet_grey=facet_grey,
        film={"mode": opt["film"]},
        rim=dict(calibration["rim"], mode="off"),
    )
    before, _lv, _m = _measure(stack, c0, r0, w0, **final)
    rim_um = calibration["rim"]["k_um"]
    if opt["radius_definition"] == "volume":
        after = _overlap_with_radii(after, c1, _volume_radii(c1, r1, after, rim_um, film_um))
        before = _overlap_with_radii(before, c0, _volume_radii(c0, r0, before, rim_um, film_um))
    sel_before = _select(before, opt)
    times["contacts_before_s"] = time.perf_counter() - t
    dr = np.abs(r1 - r0) / r0
    dx = np.linalg.norm(c1 - c0, axis=1) / r0
    stable = (dr < opt["change_tolerance"]) & (dx < opt["change_tolerance"])
    stable_pair = (
        stable[after.pairs[:, 0]] & stable[after.pairs[:, 1]]
        if len(after.pairs)
        else np.zeros(0, bool)
    )
    sigma_xi = _sigma_xi(after, cov)
    sel_after = _select(after, opt, stable_pair)
    counts = dict(
        droplets=int(n_drop),
        droplets_cut_by_border=int(drops.cut_by_border.sum()),
        candidates_before=int(len(before.pairs)),
        selected_before=int(sel_before.sum()),
        candidates_after=int(len(after.pairs)),
        selected_after=int(sel_after.sum()),
        rejected_changed=int((~stable_pair).sum()),
        rejected_border=int((~after.inside).sum()),
        rejected_saturated=int(after.saturated.sum()),
        rejected_small_xi=int((after.xi_um < opt["min_xi_um"]).sum()),
        rejected_faint=int((after.significance < opt["min_significance"]).sum())
        if opt["method"] != "effective_variance"
        else 0,
    )
    if sel_after.sum() < opt["min_contacts"]:
        raise StackError(
            f"{where}: {int(sel_after.sum())} usable contacts after annealing "
            f"(of {len(after.pairs)} overlapping pairs; {counts['rejected_small_xi']} with "
            f"xi < {opt['min_xi_um']} um, {counts['rejected_faint']} faint, "
            f"{counts['rejected_border']} at the border, {counts['rejected_saturated']} "
            f"saturated); need min_contacts={opt['min_contacts']}; no law written"
        )
    fit_kw = dict(
        method=opt["method"],
        deming_ratio=opt["deming_ratio"],
        n_bootstrap=opt["n_bootstrap"],
        level=opt["level"],
        seed=opt["seed"],
    )
    sigma_cal = after.area_cal_um2 * sigma_xi / np.maximum(after.xi_um, 1e-9)
    after.area_cal_sigma_um2 = sigma_cal
    fit_after = fit_power_law(
        after.area_mea_um2[sel_after],
        after.area_cal_um2[sel_after],
        after.area_sigma_um2[sel_after],
        sigma_area_cal_um2=sigma_cal[sel_after],
        **fit_kw,
    )
    t = time.perf_counter()
    # the checks' fits need no more bootstrap samples than their thresholds resolve
    check_kw = dict(fit_kw, n_bootstrap=min(fit_kw["n_bootstrap"], 300))
    # the other area estimator on the same droplets and contacts (a model check)
    other_estimator = "integral" if opt["area_estimator"] == "matched" else "matched"
    areas_other, _, _ = _measure(
        stack,
        c1,
        r1,
        res.weight,
        **dict(final, matched_rounds=_matched_rounds(opt, other_estimator)),
    )
    split = diagnostics.estimator_split(
        dataclasses.replace(
            after, area_mea_um2=areas_other.area_mea_um2, area_sigma_um2=areas_other.area_sigma_um2
        ),
        sel_after,
        fit_after,
        opt["area_estimator"],
        other_estimator,
        check_kw,
    )
    rim_check = None
    if opt["rim"] == "off":
        rim_check = _rim_check(
            stack,
            c1,
            r1,
            res.weight,
            final,
            after,
            sel_after,
            fit_after,
            opt["radius_definition"],
            check_kw,
            film_um,
        )
    checks, warnings = _model_checks(
        stack,
        after,
        sel_after,
        image_model,
        res.weight,
        c1,
        r1,
        calibration,
        check_kw,
        split,
        rim_check,
    )
    systematic = diagnostics.interval_with_systematic(fit_after, checks, warnings)
    if systematic is not None:
        checks["ci_area_exponent_with_systematic"], checks["systematic_from"] = systematic
    # the image cannot tell a volume-conserving droplet from a truncated sphere: what the law
    # would be under the other meaning of "undeformed radius"
    other = "volume" if opt["radius_definition"] == "sphere" else "sphere"
    alt = _overlap_with_radii(
        after, c1, _volume_radii(c1, r1, after, rim_um, film_um) if other == "volume" else r1
    )
    checks["radius_definition"] = diagnostics.radius_definition_split(
        alt, _select(alt, opt, stable_pair), fit_after, opt["radius_definition"], check_kw
    )
    times["checks_s"] = time.perf_counter() - t
    fit_before = None
    if sel_before.sum() >= 5:
        try:  # the comparison must not cost the law: a degenerate fit before annealing is None
            fit_before = fit_power_law(
                before.area_mea_um2[sel_before],
                before.area_cal_um2[sel_before],
                before.area_sigma_um2[sel_before],
                **fit_kw,
            )
        except (StackError, ValueError):
            fit_before = None
    cost_before = float(res.cost_history[0])
    cost_after = float(res.cost_history[-1])
    return StackFit(
        opt,
        c0,
        r0,
        c1,
        r1,
        before,
        after,
        sel_before,
        sel_after,
        fit_before,
        fit_after,
        res,
        levels,
        bias,
        cost_before,
        cost_after,
        polish_hist,
        times,
        counts,
        calibration,
        checks,
        warnings,
    )


def law_dict(result, input_file, input_sha256):
    """The law file of a :class:`StackFit` (docs/law_file.md) with a ``fit_report`` extra."""
    fa, fb = result.fit_after, result.fit_before
    report = dict(
        counts=result.counts,
        after_annealing=fa.as_dict(),
        before_annealing=fb.as_dict() if fb is not None else None,
        image_cost_before=result.cost_before,
        image_cost_after=result.cost_after,
        radius_bias_correction_um=result.radius_bias_um,
        polish_residual_sum_of_squares=result.polish_history,
        grey_levels=dict(
            background=result.anneal_result.background_grey,
            droplet=result.anneal_result.background_grey + result.anneal_result.contrast_grey,
            noise=result.levels.noise,
        ),
        wall_time_s=result.wall_time_s,
        calibration=result.calibration,
        checks=result.checks,
        warnings=result.warnings,
    )
    if fb is not None:
        report["annealing_effect"] = dict(
            exponent_change=fa.area_exponent - fb.area_exponent,
            prefactor_ratio=fa.area_prefactor / fb.area_prefactor,
            residual_rms_ratio=fa.residual_rms / fb.residual_rms if fb.residual_rms > 0 else None,
            ci_width_ratio=(
                float(np.diff(fa.ci_area_exponent)[0] / np.diff(fb.ci_area_exponent)[0])
                if np.diff(fb.ci_area_exponent)[0] > 0
                else None
            ),
        )
    opts = {
        k: (v if not isinstance(v, np.generic) else v.item()) for k, v in result.options.items()
    }
    return law_from_fit(
        fa.area_prefactor,
        fa.area_exponent,
        fa.n_contacts,
        fa.ci_area_prefactor,
        fa.ci_area_exponent,
        fa.level,
        dict(input_file=input_file, input_sha256=input_sha256, options=opts),
        length_unit_m=1e-6,
        ci_force_prefactor=fa.ci_force_prefactor,
        ci_force_exponent=fa.ci_force_exponent,
        extra={"fit_report": json.loads(json.dumps(report, default=_jsonable))},
    )


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def write_results(path, result, provenance):
    """Per-droplet and per-contact results beside the law file (HDF5)."""
    import h5py

    with h5py.File(path, "w") as f:
        f.attrs["provenance"] = json.dumps(provenance, default=_jsonable)
        f.attrs["version"] = __version__
        f.attrs["counts"] = json.dumps(result.counts)
        f.attrs["radius_bias_um"] = result.radius_bias_um
        g = f.create_group("droplets")
        g["initial_centres_um"] = result.initial_centres_um
        g["initial_radii_um"] = result.initial_radii_um
        g["annealed_centres_um"] = result.annealed_centres_um
        g["annealed_radii_um"] = result.annealed_radii_um
        for tag, con, sel in (
            ("before", result.contacts_before, result.selected_before),
            ("after", result.contacts_after, result.selected_after),
        ):
            h = f.create_group(f"contacts_{tag}")
            for k in (
                "pairs",
                "reduced_radius_um",
                "xi_um",
                "area_cal_um2",
                "area_mea_um2",
                "area_sigma_um2",
                "inside",
                "saturated",
            ):
                h[k] = getattr(con, k)
            if con.area_cal_sigma_um2 is not None:
                h["area_cal_sigma_um2"] = con.area_cal_sigma_um2
            h["selected"] = sel
        a = f.create_group("annealing")
        a["cost_history"] = result.anneal_result.cost_history
        a["temperature"] = result.anneal_result.temperature
        a["acceptance"] = result.anneal_result.acceptance
        a.attrs["background_grey"] = result.anneal_result.background_grey
        a.attrs["contrast_grey"] = result.anneal_result.contrast_grey
        a.attrs["options"] = json.dumps(result.anneal_result.options)
        for tag, fr in (("fit_after", result.fit_after), ("fit_before", result.fit_before)):
            if fr is not None:
                f.attrs[tag] = json.dumps(fr.as_dict(), default=_jsonable)


def read_results(path):
    import h5py

    from . import StackError as _E

    try:
        with h5py.File(path, "r") as f:
            out = {"attrs": {k: f.attrs[k] for k in f.attrs}}
            for g in f.values():
                for k, v in g.items():
                    out[f"{g.name.strip('/')}/{k}"] = v[...]
            out["annealing/attrs"] = dict(f["annealing"].attrs)
    except OSError as exc:
        raise _E(f"{path}: cannot read fit results ({exc})") from None
    return out
