"""The law file (docs/law_file.md): contract between ``emulsion_fit`` and ``dem``.

From Princen's f = (sigma/R) A_mea (paper Eq. 5), A_cal = pi R xi (Eq. 6) and the fit
A_cal = a A_mea^b (Eq. 7):

    f = c sigma l (R/l)^(n-1) (xi/l)^n,   c = (pi/a)^(1/b),  n = 1/b,

with l = ``length_unit_m`` the length unit of the fit (1e-6 m for areas in um^2).
"""

from __future__ import annotations

import datetime as _dt
import json
import math

import numpy as np

from . import StackError, __version__

FORMAT = "jamming-law"
FORMAT_VERSION = 1
LAW = "emulsion_power"
#: dem rejects files with a force exponent outside this range
FORCE_EXPONENT_RANGE = (0.5, 3.0)
REL_TOL = 1e-6


def derived_force_parameters(area_prefactor, area_exponent):
    """(c, n, n - 1) from (a, b): c = (pi/a)^(1/b), n = 1/b."""
    a, b = float(area_prefactor), float(area_exponent)
    n = 1.0 / b
    return (math.pi / a) ** n, n, n - 1.0


def law_from_fit(
    area_prefactor,
    area_exponent,
    n_contacts,
    ci_area_prefactor,
    ci_area_exponent,
    level,
    provenance,
    length_unit_m=1e-6,
    ci_force_prefactor=None,
    ci_force_exponent=None,
    extra=None,
):
    """Assemble a law-file dictionary from a fit.

    Parameters
    ----------
    area_prefactor, area_exponent : float
        a and b of A_cal = a A_mea^b, areas in units of ``length_unit_m``^2.
    n_contacts : int
    ci_area_prefactor, ci_area_exponent : (float, float)
        Confidence intervals at ``level``.
    level : float
    provenance : dict
        ``input_file``, ``input_sha256``, ``options``; ``version`` and ``created`` are added.
    length_unit_m : float
    ci_force_prefactor, ci_force_exponent : (float, float), optional
        From the bootstrap samples; if absent they are mapped from the (a, b) intervals.
    extra : dict, optional
        Additional fields (e.g. the fit before annealing); ``dem`` ignores them.
    """
    c, n, n1 = derived_force_parameters(area_prefactor, area_exponent)
    if ci_force_exponent is None:
        ci_force_exponent = sorted(1.0 / np.asarray(ci_area_exponent, float))
    if ci_force_prefactor is None:
        corners = [
            derived_force_parameters(aa, bb)[0]
            for aa in ci_area_prefactor
            for bb in ci_area_exponent
        ]
        ci_force_prefactor = [min(corners), max(corners)]
    prov = {"input_file": None, "input_sha256": None, "options": {}}
    prov.update(provenance)
    prov["version"] = __version__
    prov["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    law = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "law": LAW,
        "area_prefactor": float(area_prefactor),
        "area_exponent": float(area_exponent),
        "force_prefactor": float(c),
        "force_exponent": float(n),
        "radius_exponent": float(n1),
        "length_unit_m": float(length_unit_m),
        "confidence_intervals": {
            "level": float(level),
            "area_prefactor": [float(v) for v in ci_area_prefactor],
            "area_exponent": [float(v) for v in ci_area_exponent],
            "force_prefactor": [float(v) for v in ci_force_prefactor],
            "force_exponent": [float(v) for v in ci_force_exponent],
        },
        "n_contacts": int(n_contacts),
        "provenance": prov,
    }
    if extra:
        law.update(extra)
    validate_law(law, "<new law>")
    return law


def validate_law(law, where="<law>"):
    """Check a law dictionary against docs/law_file.md; raise :class:`StackError` if not."""

    def bad(field, msg):
        raise StackError(f"{where}: field '{field}' {msg}")

    if law.get("format") != FORMAT:
        bad("format", f"must be {FORMAT!r}, got {law.get('format')!r}")
    if law.get("format_version") != FORMAT_VERSION:
        bad("format_version", f"must be {FORMAT_VERSION}, got {law.get('format_version')!r}")
    if law.get("law") != LAW:
        bad("law", f"must be {LAW!r}, got {law.get('law')!r}")
    for k in (
        "area_prefactor",
        "area_exponent",
        "force_prefactor",
        "force_exponent",
        "radius_exponent",
        "length_unit_m",
    ):
        v = law.get(k)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            bad(k, f"must be a finite number, got {v!r}")
    if law["area_prefactor"] <= 0:
        bad("area_prefactor", f"must be > 0, got {law['area_prefactor']}")
    if law["area_exponent"] <= 0:
        bad("area_exponent", f"must be > 0, got {law['area_exponent']}")
    if law["length_unit_m"] <= 0:
        bad("length_unit_m", f"must be > 0, got {law['length_unit_m']}")
    c, n, n1 = derived_force_parameters(law["area_prefactor"], law["area_exponent"])
    for k, ref in (("force_prefactor", c), ("force_exponent", n), ("radius_exponent", n1)):
        if abs(law[k] - ref) > REL_TOL * max(abs(ref), 1.0):
            bad(k, f"= {law[k]} disagrees with area_prefactor/area_exponent (expected {ref})")
    lo, hi = FORCE_EXPONENT_RANGE
    if not (lo <= law["force_exponent"] <= hi):
        bad(
            "force_exponent",
            f"= {law['force_exponent']:.4g} outside the allowed range [{lo}, {hi}]",
        )
    ci = law.get("confidence_intervals")
    if not isinstance(ci, dict):
        bad("confidence_intervals", "must be an object")
    for k in ("area_prefactor", "area_exponent", "force_prefactor", "force_exponent"):
        iv = ci.get(k)
        if not (isinstance(iv, (list, tuple)) and len(iv) == 2):
            bad(f"confidence_intervals.{k}", f"must be [lo, hi], got {iv!r}")
    n_c = law.get("n_contacts")
    if not isinstance(n_c, int) or n_c < 0:
        bad("n_contacts", f"must be a non-negative integer, got {n_c!r}")
    if not isinstance(law.get("provenance"), dict):
        bad("provenance", "must be an object")
    return law


def write_law(path, law):
    validate_law(law, path)
    with open(path, "w") as fh:
        json.dump(law, fh, indent=2)
        fh.write("\n")


def read_law(path):
    try:
        with open(path) as fh:
            law = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise StackError(f"{path}: cannot read law file ({exc})") from None
    return validate_law(law, path)


def force_N(law, sigma_N_per_m, reduced_radius_m, xi_m):
    """Normal force of the law file, f = c sigma l (R/l)^(n-1) (xi/l)^n, zero for xi <= 0.

    Parameters
    ----------
    law : dict
    sigma_N_per_m : float
        Interfacial tension.
    reduced_radius_m, xi_m : float or ndarray
        R = 2 R1 R2/(R1 + R2) and half overlap, metres.
    """
    unit = law["length_unit_m"]
    xi = np.asarray(xi_m, float)
    pos = np.clip(xi, 0, None)
    f = (
        law["force_prefactor"]
        * sigma_N_per_m
        * unit
        * (np.asarray(reduced_radius_m) / unit) ** law["radius_exponent"]
        * (pos / unit) ** law["force_exponent"]
    )
    return np.where(xi > 0, f, 0.0)
