"""Does the image model explain the stack? Checks that warn instead of a confident wrong law.

A tight bootstrap interval only says the contacts agree with each other; it cannot see a bias
that every contact shares (a wrong PSF, a facet that is not the disc the estimator assumes, a
film of continuous phase around it). Each check below compares two things that must agree
when the model holds, and each warning names what it saw and what it may bias:

``psf_edge_misfit``
    Reduced chi^2 of the edge fit (``calibration.estimate_psf``) with the measured noise
    model: spheres blurred by a Gaussian do not explain the droplet edges.
``psf_stated_mismatch`` / ``psf_given_mismatch``
    The PSF the file states, or the user gave, differs from the estimate.
``facet_calibration_missing`` / ``facet_shape_spread`` / ``facet_given_mismatch``
    No laterally resolved facet to calibrate the sheet brightness (a rests on the assumed
    one); resolved facets whose extent and integrated brightness disagree from facet to
    facet (they are not uniform discs); a given facet grey level the image contradicts.
``contact_residual``
    Mean squared normalised residual in the contacts' cylinders, over that in the rest of the
    droplets: structure around contacts the facet model does not explain.
``facets_unresolved``
    The median significance (A_mea over its noise) of the fitted contacts is low: the facets
    are not seen above the noise (facets below a voxel, a dim facet phase), so A_mea is
    noise and the fitted exponent measures nothing. The selection keeps faint contacts on
    purpose (selecting on A_mea would bias b), so only this check can say so. Measured: 1.9
    on a stack whose facets average 0.3 voxel in area, 20-30 on stacks of either generator.
``estimator_split``
    b from the other area estimator (the plain integral when the matched filter is used, and
    the reverse) on the same droplets and contacts disagrees beyond both intervals. The
    matched filter weights the voxels by the disc template, the integral does not: a facet
    that is not the template's disc (graded, curved, a film around it) biases them
    differently, while on the model both read the facet's area. Measured on 32 um stacks:
    b 1.042 against 0.281 (phantom, uniform facets with a film; plant 0.941) and 0.808
    against 1.422 (soft-edged facets with a film; plant 0.726), both missed by every other
    check; 0.793 against 0.741 on issue 9's phantom stack (plant 0.85), 1.7 sigma, silent.
``orientation_split``
    b from facets facing z (|n_z| > 1/2) and from facets facing the image plane disagree
    beyond their intervals. An imaging error is anisotropic (the PSF is 3x longer along z),
    so it biases the two groups differently; physics does not know the optical axis.

Recorded but not a warning, because no image can decide it: ``radius_definition``, b with xi
from the other meaning of the undeformed radius (the fitted sphere's radius, as the paper's
reconstruction, or the radius of the ball with the reconstructed droplet's volume). A droplet
that kept its volume (its free surface bulges as its faces flatten) and a sphere cut by its
faces make the same image; their R differ by ~10-20 nm, which small overlaps feel (b moved by
0.08 on stacks of both generators, measured). Which one is right is physics, not imaging:
liquid droplets keep their volume.
"""

from __future__ import annotations

import numpy as np

#: thresholds of the checks (see the module notes); measured on stacks of two generators
THRESHOLDS = dict(
    psf_edge_reduced_chi2=2.0,
    psf_relative_mismatch=0.15,
    facet_log_ratio_spread=0.3,
    facet_relative_mismatch=0.15,
    contact_residual_ratio=1.5,
    orientation_split_sigmas=3.0,
    facet_median_significance=3.0,
    estimator_split_sigmas=3.0,
    rim_split_sigmas=3.0,
)


def _warn(out, code, message):
    out.append(dict(code=code, message=message))


def calibration_warnings(calibration, thresholds=THRESHOLDS):
    """Warnings from the PSF and facet calibration records of ``pipeline.fit_stack``."""
    out = []
    fit = calibration.get("psf_fit")
    if fit is not None:
        chi2 = fit["reduced_chi2"]
        if chi2 > thresholds["psf_edge_reduced_chi2"]:
            _warn(
                out,
                "psf_edge_misfit",
                f"droplet edges are not spheres blurred by a Gaussian (reduced chi^2 "
                f"{chi2:.2f} > {thresholds['psf_edge_reduced_chi2']}): PSF and radii may be biased",
            )
        est = np.asarray(fit["psf_sigma_um"])
        se = np.asarray(fit["psf_sigma_se_um"])
        for key, code in (
            ("psf_stated_um", "psf_stated_mismatch"),
            ("psf_given_um", "psf_given_mismatch"),
        ):
            other = calibration.get(key)
            if other is None or (
                key == "psf_stated_um" and calibration.get("psf_stated_source") == "default"
            ):
                continue
            other = np.asarray(other)
            rel = np.abs(other / est - 1)
            if np.any((rel > thresholds["psf_relative_mismatch"]) & (np.abs(other - est) > 3 * se)):
                _warn(
                    out,
                    code,
                    f"PSF {'stated by the file' if key == 'psf_stated_um' else 'given'} "
                    f"{np.round(other, 3).tolist()} um differs from the estimate "
                    f"{np.round(est, 3).tolist()} um by up to {100 * rel.max():.0f} %",
                )
    facet = calibration.get("facet")
    if not isinstance(facet, dict):
        if calibration.get("facet_source") != "given":
            _warn(
                out,
                "facet_calibration_missing",
                "no laterally resolved facet to measure the facet brightness: a rests on the "
                f"assumed facet grey {calibration.get('facet_grey')} and thickness "
                f"{calibration.get('facet_thickness_um')} um",
            )
        return out
    if facet["log_ratio_spread"] > thresholds["facet_log_ratio_spread"]:
        _warn(
            out,
            "facet_shape_spread",
            f"resolved facets' extent and brightness disagree (spread of ln ratio "
            f"{facet['log_ratio_spread']:.2f} > {thresholds['facet_log_ratio_spread']}): facets "
            "are not uniform discs, a is uncertain",
        )
    if calibration.get("facet_source") == "given":
        rel = facet["sheet_grey_um"] / facet["assumed_sheet_grey_um"] - 1
        if (
            abs(rel) > thresholds["facet_relative_mismatch"]
            and abs(facet["sheet_grey_um"] - facet["assumed_sheet_grey_um"])
            > 3 * facet["sheet_se_grey_um"]
        ):
            _warn(
                out,
                "facet_given_mismatch",
                f"the given facet grey and thickness imply a sheet brightness "
                f"{facet['assumed_sheet_grey_um']:.1f} grey um; the resolved facets show "
                f"{facet['sheet_grey_um']:.1f} +- {facet['sheet_se_grey_um']:.1f} "
                f"({100 * rel:+.0f} %): a is off by about that factor to the power b",
            )
    return out


def contact_residual_ratio(stack, image_model, noise_model, weight, cylinders, inner):
    """Mean squared normalised residual inside the contacts' cylinders over that elsewhere
    inside the droplets (both on weighted, unsaturated voxels).

    Parameters
    ----------
    stack : Stack
    image_model : ndarray, float32
        Spheres and facets (grey levels).
    noise_model : calibration.NoiseModel
    weight : ndarray of bool
    cylinders : ndarray of bool
        Voxels in any contact's integration cylinder.
    inner : ndarray of bool
        Voxels inside the droplets.
    """
    ok = weight & (stack.image < 255) & inner
    r = stack.image.astype(np.float32) - image_model
    z2 = r * r / noise_model.sigma(image_model) ** 2
    a, b = ok & cylinders, ok & ~cylinders
    if a.sum() < 100 or b.sum() < 100:
        return float("nan")
    return float(z2[a].mean() / z2[b].mean())


def orientation_split(contacts, selected, fit_kw, min_contacts=30):
    """b and a fitted separately on facets facing z and facets facing the image plane.

    Returns a dict (``b_z``, ``b_plane``, intervals, ``n_z``, ``n_plane``, ``sigmas``: the
    difference of the two b over the quadrature sum of their half-intervals at 95 %) or None
    when a group has fewer than ``min_contacts``.
    """
    from . import StackError
    from .fit import fit_power_law

    nz = np.abs(contacts.normals[:, 0])
    out = {}
    fits = {}
    for tag, m in (("z", nz > 0.5), ("plane", nz <= 0.5)):
        sel = selected & m
        out[f"n_{tag}"] = int(sel.sum())
        if sel.sum() < min_contacts:
            return None
        sc = None if contacts.area_cal_sigma_um2 is None else contacts.area_cal_sigma_um2[sel]
        try:
            fits[tag] = fit_power_law(
                contacts.area_mea_um2[sel],
                contacts.area_cal_um2[sel],
                contacts.area_sigma_um2[sel],
                sigma_area_cal_um2=sc,
                **fit_kw,
            )
        except StackError:
            return None
    for tag, f in fits.items():
        out[f"b_{tag}"] = f.area_exponent
        out[f"ci_b_{tag}"] = list(f.ci_area_exponent)
        out[f"a_{tag}"] = f.area_prefactor
    half = [np.diff(f.ci_area_exponent)[0] / 2 for f in fits.values()]
    diff = fits["z"].area_exponent - fits["plane"].area_exponent
    out["difference"] = float(diff)
    out["sigmas"] = float(abs(diff) / max(np.hypot(*half) / 1.96, 1e-12))
    return out


def _fit_or_none(contacts, selected, fit_kw):
    """The law of ``contacts[selected]``, or None when it cannot be fitted."""
    from . import StackError
    from .fit import fit_power_law

    if selected.sum() < 10:
        return None
    sc = contacts.area_cal_sigma_um2
    try:
        return fit_power_law(
            contacts.area_mea_um2[selected],
            contacts.area_cal_um2[selected],
            contacts.area_sigma_um2[selected],
            sigma_area_cal_um2=None if sc is None else sc[selected],
            **fit_kw,
        )
    except (StackError, ValueError):  # a degenerate fit must not cost the law
        return None


def _reading_split(contacts_other, selected, fit, fit_kw):
    """b and a from another reading of the same contacts' areas (or radii), against ``fit``:
    ``b_other``, ``a_other``, ``ci_b_other``, ``difference`` = b_other - b and ``sigmas``,
    the difference over both intervals' standard errors in quadrature; None when the other
    fit fails. The two share their contacts, so treating their errors as independent
    overstates the difference's error: the check is conservative."""
    from scipy.stats import norm

    f = _fit_or_none(contacts_other, selected, fit_kw)
    if f is None:
        return None
    z = norm.ppf(0.5 + fit.level / 2)
    se = [(ci[1] - ci[0]) / (2 * z) for ci in (fit.ci_area_exponent, f.ci_area_exponent)]
    difference = float(f.area_exponent - fit.area_exponent)
    return dict(
        b_other=f.area_exponent,
        a_other=f.area_prefactor,
        ci_b_other=list(f.ci_area_exponent),
        difference=difference,
        sigmas=float(abs(difference) / max(np.hypot(*se), 1e-12)),
    )


def estimator_split(contacts_other, selected, fit, estimator, other, fit_kw):
    """b with the areas of the ``other`` estimator on the same contacts, against ``fit``.

    Returns the dict of :func:`_reading_split` with ``estimator`` and ``other``, or None.
    """
    out = _reading_split(contacts_other, selected, fit, fit_kw)
    return None if out is None else dict(out, estimator=estimator, other=other)


def rim_split(contacts_rounded, selected, fit, rim, fit_kw):
    """b with the rounding of the contact lines that the image shows modelled, against
    ``fit``, whose model has the sphere union's sharp creases.

    ``rim`` is the record of the rounding estimated on the fit's droplets (``k_um``,
    ``se_um``); ``contacts_rounded`` holds the same contacts' areas measured with that rim in
    the model (and their volume radii less its volume). The rim's missing band reads as
    negative facet area of about the same size on small facets as on large ones, so a
    rounding the model lacks lowers b. Returns the dict of :func:`_reading_split` with
    ``k_um`` and ``se_um``, or None.
    """
    out = _reading_split(contacts_rounded, selected, fit, fit_kw)
    if out is None:
        return None
    return dict(out, k_um=float(rim["k_um"]), se_um=float(rim.get("se_um", np.nan)))


def radius_definition_split(contacts_other, selected_other, fit, definition, fit_kw):
    """b and a with xi from the other meaning of the undeformed radius (``pipeline``'s
    ``radius_definition``: the fitted sphere's radius or the volume-equivalent one).

    Returns a dict (``definition``, ``other``, ``b_other``, ``a_other``, ``ci_b_other``,
    ``difference`` = b_other - b, ``n_other``) or None when the other fit fails.
    """
    f = _fit_or_none(contacts_other, selected_other, fit_kw)
    if f is None:
        return None
    return dict(
        definition=definition,
        other="volume" if definition == "sphere" else "sphere",
        b_other=f.area_exponent,
        a_other=f.area_prefactor,
        ci_b_other=list(f.ci_area_exponent),
        difference=float(f.area_exponent - fit.area_exponent),
        n_other=int(selected_other.sum()),
    )


#: the checks whose disagreement, when they warn, is a systematic error of b
SYSTEMATIC_SPLITS = ("orientation_split", "estimator_split", "rim_split")


def interval_with_systematic(fit, checks, warnings):
    """The interval of b widened by the systematic errors the splits that warned have shown.

    Each warned split (:data:`SYSTEMATIC_SPLITS`) compares two readings of b that agree when
    the model holds; half their difference is taken as a systematic half-width and added to
    the interval's half-width in quadrature (taken as independent of the sampling error).
    Returns ``([low, high], names of the splits)``, or None when no split
    warned (the interval stands as it is).
    """
    warned = {w["code"] for w in warnings}
    splits = [c for c in SYSTEMATIC_SPLITS if c in warned and checks.get(c) is not None]
    if not splits:
        return None
    half = np.diff(fit.ci_area_exponent)[0] / 2
    total = float(np.sqrt(half**2 + sum((checks[c]["difference"] / 2) ** 2 for c in splits)))
    return [fit.area_exponent - total, fit.area_exponent + total], splits


#: what each split's warning says, in the order the warnings are given: two readings of b
#: that agree when the image model holds, apart by more than their threshold in sigmas
_SPLIT_MESSAGES = {
    "estimator_split": lambda est: (
        f"b from the {est['other']} area estimator ({est['b_other']:.3f}) and from the "
        f"{est['estimator']} one ({est['b_other'] - est['difference']:.3f}) on the same "
        f"contacts differ by {est['sigmas']:.1f} sigma: the facets are not the discs the "
        "matched filter assumes (graded, curved, a film around them); b is biased"
    ),
    "rim_split": lambda rim: (
        f"the contact lines look rounded over {rim['k_um']:.3f} um (or a film darkens the "
        f"faces' edges), which the model's sharp creases read as missing facet area: with "
        f"the rounding modelled b is {rim['b_other']:.3f} ({rim['difference']:+.3f}, "
        f"{rim['sigmas']:.1f} sigma); b is biased (--rim auto models it, if the stack has "
        "no film)"
    ),
    "orientation_split": lambda split: (
        f"b from facets facing z ({split['b_z']:.3f}, {split['n_z']} contacts) and facing "
        f"the image plane ({split['b_plane']:.3f}, {split['n_plane']}) differ by "
        f"{split['sigmas']:.1f} sigma: the imaging model is wrong along one axis, b is "
        "biased by about half the difference"
    ),
}


def result_warnings(checks, thresholds=THRESHOLDS):
    """Warnings from the residual, facet-significance, estimator, rim and orientation checks."""
    out = []
    significance = checks.get("facet_median_significance")
    if significance is not None and significance < thresholds["facet_median_significance"]:
        _warn(
            out,
            "facets_unresolved",
            f"the fitted contacts' facets are barely above the noise (median A_mea / sigma "
            f"{significance:.1f} < {thresholds['facet_median_significance']}): facets below "
            "the resolution or too dim; A_mea is noise and b is not measured",
        )
    ratio = checks.get("contact_residual_ratio")
    if ratio is not None and np.isfinite(ratio) and ratio > thresholds["contact_residual_ratio"]:
        _warn(
            out,
            "contact_residual",
            f"the image around contacts is not explained by the facet model (residual "
            f"{ratio:.2f}x that inside droplets > {thresholds['contact_residual_ratio']}): "
            "facets are not the estimator's discs (graded, curved, a film around them)",
        )
    for code, message in _SPLIT_MESSAGES.items():
        split = checks.get(code)
        if split is not None and split["sigmas"] > thresholds[f"{code}_sigmas"]:
            _warn(out, code, message(split))
    return out
