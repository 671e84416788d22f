"""Scores of a fit against the ground truth of a synthetic stack (reads ``truth/``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .fit import fit_power_law


def match_droplets(centres_um, radii_um, true_centres_um, true_radii_um, tolerance=0.5):
    """Match detected to true droplets: mutual nearest neighbours closer than tolerance * R_true.

    Returns
    -------
    index : ndarray of int, shape (N_detected,)
        True droplet of each detected one, -1 if unmatched.
    """
    idx = -np.ones(len(radii_um), int)
    if len(radii_um) == 0 or len(true_radii_um) == 0:
        return idx
    d, j = cKDTree(true_centres_um).query(centres_um)
    d2, i2 = cKDTree(centres_um).query(true_centres_um)
    for i in range(len(radii_um)):
        if d[i] < tolerance * true_radii_um[j[i]] and i2[j[i]] == i:
            idx[i] = j[i]
    return idx


def match_contacts(pairs, droplet_match, true_pairs):
    """True contact index of each detected pair (-1 if the pair is not a true contact)."""
    lookup = {(int(a), int(b)): k for k, (a, b) in enumerate(np.sort(true_pairs, axis=1))}
    out = -np.ones(len(pairs), int)
    for k, (i, j) in enumerate(pairs):
        a, b = droplet_match[i], droplet_match[j]
        if a >= 0 and b >= 0:
            out[k] = lookup.get((min(a, b), max(a, b)), -1)
    return out


def score(results, truth, extent_um):
    """Detection, reconstruction, area and law errors against the truth.

    Parameters
    ----------
    results : dict
        From ``pipeline.read_results``.
    truth : dict
        From ``stack_io.read_truth``.
    extent_um : ndarray, shape (3,)
        Image size; only true droplets whose centre is inside count for recall.

    Returns
    -------
    dict
    """
    # fitted spheres are compared with the drawn ones (older stacks drew the undeformed R)
    tc, tr = truth["centres_um"], truth.get("sphere_radii_um", truth["radii_um"])
    # a generator may centre voxel k at (k + offset) d (the phantom: offset 0); the fit uses the
    # stack format's (k + 1/2) d
    attrs = truth.get("attrs", {})
    offset = float(attrs.get("voxel_centre_offset", 0.5))
    if offset != 0.5:
        tc = tc + (0.5 - offset) * np.asarray(attrs["voxel_size_um"], float)
    inside = np.all((tc >= 0) & (tc < extent_um), axis=1)
    out = {}
    for stage in ("initial", "annealed"):
        c = results[f"droplets/{stage}_centres_um"]
        r = results[f"droplets/{stage}_radii_um"]
        m = match_droplets(c, r, tc, tr)
        det_inside = np.all((c >= 0) & (c < extent_um), axis=1)
        matched = m >= 0
        whole = matched & np.all(
            (tc[np.maximum(m, 0)] > tr[np.maximum(m, 0), None])
            & (tc[np.maximum(m, 0)] < extent_um - tr[np.maximum(m, 0), None]),
            axis=1,
        )
        err_c = np.linalg.norm(c[matched] - tc[m[matched]], axis=1)
        err_r = r[matched] - tr[m[matched]]
        errw_c = np.linalg.norm(c[whole] - tc[m[whole]], axis=1)
        errw_r = r[whole] - tr[m[whole]]
        out[stage] = dict(
            recall=float(
                len(set(m[matched & det_inside]) & set(np.nonzero(inside)[0]))
                / max(inside.sum(), 1)
            ),
            precision=float(np.mean(matched[det_inside])) if det_inside.any() else float("nan"),
            centre_rms_um=float(np.sqrt(np.mean(err_c**2))) if matched.any() else float("nan"),
            radius_bias_um=float(np.mean(err_r)) if matched.any() else float("nan"),
            radius_rms_um=float(np.sqrt(np.mean(err_r**2))) if matched.any() else float("nan"),
            whole_droplets=int(whole.sum()),
            whole_centre_rms_um=float(np.sqrt(np.mean(errw_c**2))) if whole.any() else float("nan"),
            whole_radius_rms_um=float(np.sqrt(np.mean(errw_r**2))) if whole.any() else float("nan"),
        )
        out[stage]["_match"] = m
    plant = attrs
    for tag, stage in (("before", "initial"), ("after", "annealed")):
        pairs = results[f"contacts_{tag}/pairs"]
        sel = results[f"contacts_{tag}/selected"].astype(bool)
        cm = match_contacts(pairs, out[stage]["_match"], truth["contacts"])
        good = sel & (cm >= 0)
        A_m = results[f"contacts_{tag}/area_mea_um2"]
        A_c = results[f"contacts_{tag}/area_cal_um2"]
        xi = results[f"contacts_{tag}/xi_um"]
        s = dict(
            selected=int(sel.sum()),
            selected_true_contacts=int(good.sum()),
            selected_false_contacts=int((sel & (cm < 0)).sum()),
        )
        if good.any():
            At = truth["area_true_um2"][cm[good]]
            Act = truth["area_cal_um2"][cm[good]]
            pos = A_m[good] > 0
            lm = np.log(A_m[good][pos] / At[pos])
            s.update(
                area_mea_bias_um2=float(np.mean(A_m[good] - At)),
                area_mea_rms_um2=float(np.sqrt(np.mean((A_m[good] - At) ** 2))),
                area_mea_log_bias=float(np.mean(lm)) if pos.any() else float("nan"),
                area_mea_log_rms=float(np.sqrt(np.mean(lm**2))) if pos.any() else float("nan"),
                area_cal_log_bias=float(np.mean(np.log(A_c[good] / Act))),
                area_cal_log_rms=float(np.sqrt(np.mean(np.log(A_c[good] / Act) ** 2))),
                xi_bias_um=float(np.mean(xi[good] - truth["xi_um"][cm[good]])),
                xi_rms_um=float(np.sqrt(np.mean((xi[good] - truth["xi_um"][cm[good]]) ** 2))),
            )
            if good.sum() >= 5:
                ref = fit_power_law(At, Act, n_bootstrap=200)
                s["fit_on_true_areas_of_selected"] = dict(a=ref.area_prefactor, b=ref.area_exponent)
        out[f"contacts_{tag}"] = s
    for stage in ("initial", "annealed"):
        out[stage].pop("_match")
    out["plant"] = dict(
        a=float(plant["area_prefactor"]),
        b=float(plant["area_exponent"]),
        scatter=float(plant["area_scatter"]),
    )
    return out
