"""Micromechanics and microstructure of one stored packing (paper Secs. III C and IV B).

A run file's ``/contacts`` group holds the contact network as the engine left it: pairs,
branch vectors, overlaps and forces. Everything here is measured from those stored contacts
alone, without re-running a contact law, so the analysis reads the packings of any engine
that writes the run format (see :mod:`dem.io`). The measurements themselves are the ones of
:mod:`dem.measure`; this module loads, assembles and adds the fits and peak positions the
paper reports: force distributions (Figs. 6, 8, 9), participation number (Eq. 11, Figs. 8c,
10), plasticity index (Eq. 12, Fig. 5), g(r) (Fig. 11) and contact-number distributions
(Figs. 12, 13).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .. import measure
from ..io import PackingFileError, read_packing
from ..packing import volume_fraction

#: Contacts with Sigma above this sit on the Coulomb cone: the capped tangential force is
#: mu F_n up to rounding, so Sigma = 1 only to ~1e-16.
NEAR_PLASTIC = 0.99  # "at Sigma = 1" within 1 %: see plasticity_statistics
PLASTIC_THRESHOLD = 1.0 - 1e-9

#: g(r) is measured up to this many mean diameters (or L/2 if smaller): enough for the first
#: peak, the sqrt(3) r0 subpeak and the 2 r0 peak of Fig. 11.
RDF_RANGE_DIAMETERS = 3.2


@dataclass(frozen=True)
class PackingRecord:
    """One packing as stored in a run file.

    Attributes
    ----------
    network : dem.measure.ContactNetwork
        The stored contacts, i < j, with their forces (N) and branch vectors (m).
    position : (N, 3) float
        Particle centres inside [0, box_length) (m).
    radius : (N,) float
        Radii (m).
    box_length : float
        Side of the periodic cube (m).
    friction : float
        Coulomb coefficient mu: 0 for frictionless laws, ``math.inf`` for the mu -> inf limit
        (Mindlin springs without a cut-off), nan when the file does not say and tangential
        forces are present.
    pressure_Pa : float
        Contact pressure recomputed from the stored contacts (Pa).
    phi : float
        Volume fraction, overlaps not subtracted (as in the paper).
    path : pathlib.Path
    summary : dict
        The engine's own summary (``summary_json``), for cross-checks; empty if absent.
    law : dict
        The contact law's description (``law_json``); empty if absent.
    """

    network: measure.ContactNetwork
    position: np.ndarray
    radius: np.ndarray
    box_length: float
    friction: float
    pressure_Pa: float
    phi: float
    path: Path
    summary: dict = field(default_factory=dict)
    law: dict = field(default_factory=dict)


def _json_attr(attrs, name):
    text = attrs.get(name, "")
    if isinstance(text, bytes):
        text = text.decode()
    return json.loads(text) if text else {}


def _friction(law: dict, tangential_force) -> float:
    # Hertz-Mindlin writes "friction" as a number or the string "inf"; the emulsion and
    # linear laws are frictionless and do not write it.
    if "friction" in law:
        return float(law["friction"])
    if law or not np.any(tangential_force):
        return 0.0
    return math.nan


def load_packing(path) -> PackingRecord:
    """Read a packing and its stored contact network from a dem run file (HDF5).

    Parameters
    ----------
    path : str or pathlib.Path
        A run file: root datasets ``position`` (N, 3) and ``radius`` (N,) in metres, root
        attribute ``box_length`` (m), group ``/contacts`` with ``i``, ``j`` (M,),
        ``branch_vector`` (M, 3) m, ``overlap`` (M,) m, ``normal_force`` (M,) N and
        ``tangential_force`` (M, 3) N; optional root attributes ``law_json`` and
        ``summary_json``.

    Returns
    -------
    PackingRecord

    Raises
    ------
    dem.io.PackingFileError
        If the file lacks a field or its contacts do not match its particles.

    Notes
    -----
    The effective radius of a contact is R = 2 R_i R_j / (R_i + R_j), as in
    :func:`dem.measure.contact_network`. No law is evaluated: forces are the stored ones.
    """
    path = Path(path)
    position, radius, box_length, _ = read_packing(path)
    with h5py.File(path, "r") as f:
        if "contacts" not in f:
            raise PackingFileError(f"{path}: missing group '/contacts' (the stored contact list)")
        c = f["contacts"]
        names = ("i", "j", "branch_vector", "overlap", "normal_force", "tangential_force")
        for name in names:
            if name not in c:
                raise PackingFileError(f"{path}: missing dataset '/contacts/{name}'")
        i, j = (np.asarray(c[k][...], np.int64).ravel() for k in ("i", "j"))
        branch = np.asarray(c["branch_vector"][...], float).reshape(-1, 3)
        overlap = np.asarray(c["overlap"][...], float).ravel()
        normal_force = np.asarray(c["normal_force"][...], float).ravel()
        tangential_force = np.asarray(c["tangential_force"][...], float).reshape(-1, 3)
        law = _json_attr(f.attrs, "law_json")
        summary = _json_attr(f.attrs, "summary_json")
    m = i.size
    if any(a.shape[0] != m for a in (j, branch, overlap, normal_force, tangential_force)):
        raise PackingFileError(f"{path}: the datasets of '/contacts' differ in length")
    n = radius.size
    if m and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n):
        raise PackingFileError(f"{path}: '/contacts' indexes particles outside 0..{n - 1}")
    network = measure.ContactNetwork(
        i=i,
        j=j,
        branch=branch,
        overlap=overlap,
        r_eff=2.0 * radius[i] * radius[j] / (radius[i] + radius[j]),
        normal_force=normal_force,
        tangential_force=tangential_force,
        n_particles=n,
    )
    return PackingRecord(
        network=network,
        position=position,
        radius=radius,
        box_length=box_length,
        friction=_friction(law, tangential_force),
        pressure_Pa=measure.pressure(network, box_length),
        phi=volume_fraction(radius, box_length),
        path=path,
        summary=summary,
        law=law,
    )


def _fit_or_none(fit_function, values):
    # The fits refuse samples too small to constrain them; a packing near jamming can have
    # only a handful of contacts, and its histogram is still worth reporting.
    try:
        return fit_function(values)
    except ValueError:
        return None


def force_statistics(network: measure.ContactNetwork, component="normal", bins=40):
    """P(f / <f>) of one force component and its fit P(f) = a f^lambda exp(-(1 + lambda) f).

    Parameters
    ----------
    network : dem.measure.ContactNetwork
    component : {"normal", "tangential"}
        Normal force F_n or the magnitude |F_t| of the tangential force.
    bins : int
        Histogram bins on [0, max f / <f>].

    Returns
    -------
    dict or None
        ``x`` (bin centres of f / <f>), ``p`` (density in f / <f>), ``mean_N`` (<f>, N),
        ``n_forces`` and ``fit`` (the fit's ``as_dict()`` with at least ``exponent``
        (lambda) and ``prefactor`` (a), and its curve ``x``, ``p``; None when there are too
        few forces). None when every force of the component is zero.

    Notes
    -----
    The fitted form is the Boltzmann-equation one the paper takes from Brujic et al. (its
    ref. [20], Sec. IV B 1); the fit is :func:`dem.analysis.fits.force_distribution_fit`.
    Its curve is returned in the histogram's units (f over the mean of all forces, zeros
    included), so the two can be drawn on one axis.
    """
    from . import fits

    x, p = measure.force_distribution(network, bins=bins, component=component)
    if x.size == 0:
        return None
    f = (
        network.normal_force
        if component == "normal"
        else np.linalg.norm(network.tangential_force, axis=1)
    )
    scaled = f / f.mean()
    fit = _fit_or_none(fits.force_distribution_fit, scaled)
    curve = None
    if fit is not None:
        # The fit drops zero forces (contacts without a tangential spring yet) and is a
        # density in f over the mean positive force; the histogram's f is over the mean of
        # all M forces. With q the positive fraction, f_hist = f_fit / q and the positive
        # forces carry weight q, so P_hist(f) = q^2 P_fit(q f).
        q = np.count_nonzero(f > 0) / f.size
        # f = 0 is left out: for lambda < 0 the fitted density diverges there
        grid = np.linspace(0.0, float(scaled.max()), 201)[1:]
        curve = {
            **fit.as_dict(),
            "exponent": float(fit.exponent),
            "prefactor": float(fit.prefactor),
            "x": grid,
            "p": q * q * np.asarray(fit.density(q * grid), float),
        }
    return {"x": x, "p": p, "mean_N": float(f.mean()), "n_forces": int(f.size), "fit": curve}


def plasticity_statistics(network: measure.ContactNetwork, friction, bins=20):
    """Distribution of the plasticity index Sigma = F_t / (mu F_n) (paper Eq. 12, Fig. 5).

    Parameters
    ----------
    network : dem.measure.ContactNetwork
    friction : float
        Coulomb coefficient mu; Sigma is defined only for 0 < mu < inf.
    bins : int
        Histogram bins on [0, 1].

    Returns
    -------
    dict or None
        ``x`` (bin centres), ``p`` (density in Sigma), ``fraction_at_one`` (fraction of
        contacts on the Coulomb cone, Sigma > 1 - 1e-9), ``fraction_near_one`` (Sigma >=
        0.99) and ``n_contacts``. None for frictionless packings, mu = inf, or no contacts.

    Notes
    -----
    A contact that slid during the compression sits on the cone only while it slides: the
    constant-volume relaxation that follows changes F_n a little and leaves it just inside
    (in quick-preset packings ~13 % of contacts have Sigma >= 0.99 but < 1 % Sigma = 1 to
    round-off). The paper's P(Sigma = 1) is read off a histogram bin, so the report uses
    ``fraction_near_one``; both are given.
    """
    sigma = measure.plasticity_index(network, friction)
    if sigma.size == 0:
        return None
    # Contacts on the cone have Sigma = 1 only up to rounding; clip so they fall in the
    # last bin rather than outside the histogram.
    p, edges = np.histogram(np.clip(sigma, 0.0, 1.0), bins=bins, range=(0.0, 1.0), density=True)
    return {
        "x": 0.5 * (edges[1:] + edges[:-1]),
        "p": p,
        "fraction_at_one": float(np.mean(sigma > PLASTIC_THRESHOLD)),
        "fraction_near_one": float(np.mean(sigma >= NEAR_PLASTIC)),
        "n_contacts": int(sigma.size),
    }


def floater_fraction(network: measure.ContactNetwork) -> float:
    """Fraction of particles with no contact (paper Sec. IV B 2: ~12 % of grains at 47 kPa)."""
    if network.n_particles == 0:
        return math.nan
    return measure.coordination_number(network)[1] / network.n_particles


def contact_number_statistics(network: measure.ContactNetwork):
    """P(z) over particles with at least one contact, and its Gaussian fit (Figs. 12, 13).

    Returns
    -------
    dict
        ``z`` (0, 1, ..., z_max), ``p`` (fraction of non-floaters with z contacts, so
        p[0] = 0), ``mean`` (mean z of non-floaters) and ``fit`` (the Gaussian fit's
        ``as_dict()`` with at least ``mean``, ``sd``, ``n``, and its curve ``z``, ``p``;
        None when the fit is impossible or has zero width).
    """
    from . import fits

    p = measure.contact_number_distribution(network, exclude_floaters=True)
    z = network.contacts_per_particle
    z = z[z > 0]
    fit = _fit_or_none(fits.gaussian_fit, z.astype(float)) if z.size else None
    curve = None
    if fit is not None and fit.sd > 0:
        grid = np.linspace(max(0.0, z.min() - 2.0), z.max() + 2.0, 121)
        curve = {
            **fit.as_dict(),
            "mean": float(fit.mean),
            "sd": float(fit.sd),
            "n": int(fit.n),
            "z": grid,
            "p": np.asarray(fit.density(grid), float),
        }
    return {
        "z": np.arange(p.size),
        "p": p,
        "mean": float(z.mean()) if z.size else math.nan,
        "fit": curve,
    }


def first_peak(r, g) -> float:
    """Position of the first peak of g(r): the maximum of the first run of bins with g > 1.

    Taking the first run rather than the global maximum keeps an ordered packing's second
    shell (a simple cubic lattice has g(a) = g(sqrt(2) a)) from being read as r0. nan if g
    never exceeds 1.
    """
    g = np.asarray(g)
    above = np.flatnonzero(g > 1.0)
    if above.size == 0:
        return math.nan
    start = above[0]
    below = np.flatnonzero(g[start:] <= 1.0)
    stop = start + (below[0] if below.size else g.size - start)
    return float(r[start + np.argmax(g[start:stop])])


def radial_distribution_peaks(position, radius, box_length, bins=200):
    """g(r) against r / D with the peak positions of paper Fig. 11.

    Parameters
    ----------
    position : (N, 3) float, m
    radius : (N,) float, m
    box_length : float, m
    bins : int

    Returns
    -------
    dict
        ``r_over_D`` and ``g`` (bin centres in mean diameters D, and g(r)), ``diameter_m``
        (D), ``r0_over_D`` (first peak), ``sqrt3_r0_over_D`` and ``two_r0_over_D`` (where
        the paper finds the split second peak: sqrt(3) r0 and 2 r0).

    Notes
    -----
    The range is min(3.2 D, L/2), just under L/2 since the minimum image stops there.
    """
    diameter = 2.0 * float(np.mean(radius))
    r_max = min(RDF_RANGE_DIAMETERS * diameter, 0.5 * box_length * (1.0 - 1e-9))
    r, g = measure.radial_distribution(position, box_length, r_max, bins=bins)
    x = r / diameter
    r0 = first_peak(x, g)
    return {
        "r_over_D": x,
        "g": g,
        "diameter_m": diameter,
        "r0_over_D": r0,
        "sqrt3_r0_over_D": math.sqrt(3.0) * r0,
        "two_r0_over_D": 2.0 * r0,
    }


def json_ready(value):
    """A copy that ``json.dumps`` writes as strict JSON: numpy types to Python ones, arrays
    to lists, nan and inf to null (the one missing value strict JSON has)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _friction_text(mu):
    # as law_json writes it: strict JSON has no infinity
    return "inf" if math.isinf(mu) else (None if math.isnan(mu) else float(mu))


def micromechanics(record, bins=40, plasticity_bins=20, rdf_bins=200) -> dict:
    """All micromechanical and microstructural measurements of one packing, JSON-ready.

    Parameters
    ----------
    record : PackingRecord or str or pathlib.Path
        A loaded packing, or a run file to load with :func:`load_packing`.
    bins : int
        Bins of the force distributions.
    plasticity_bins : int
        Bins of P(Sigma) on [0, 1].
    rdf_bins : int
        Bins of g(r).

    Returns
    -------
    dict
        ``path``, ``n_particles``, ``n_contacts``, ``friction`` (number, "inf" or None),
        ``pressure_Pa`` (from the stored contacts), ``phi``, ``coordination_number``
        (floaters excluded), ``coordination_number_rattlers_removed``, ``floater_fraction``,
        ``participation_number`` (Gamma, Eq. 11), ``normal_force`` and ``tangential_force``
        (:func:`force_statistics`; the tangential one None when frictionless),
        ``plasticity_index`` (:func:`plasticity_statistics`), ``contact_numbers``
        (:func:`contact_number_statistics`) and ``radial_distribution``
        (:func:`radial_distribution_peaks`). Arrays are lists; nan is None.
    """
    if not isinstance(record, PackingRecord):
        record = load_packing(record)
    net = record.network
    z, _ = measure.coordination_number(net)
    z_rattler_free, _ = measure.rattler_free_coordination_number(net)
    frictional = record.friction != 0.0 and bool(np.any(net.tangential_force))
    out = {
        "path": str(record.path),
        "n_particles": net.n_particles,
        "n_contacts": net.n_contacts,
        "friction": _friction_text(record.friction),
        "pressure_Pa": record.pressure_Pa,
        "phi": record.phi,
        "coordination_number": z,
        "coordination_number_rattlers_removed": z_rattler_free,
        "floater_fraction": floater_fraction(net),
        "participation_number": measure.participation_number(net),
        "normal_force": force_statistics(net, "normal", bins),
        "tangential_force": force_statistics(net, "tangential", bins) if frictional else None,
        "plasticity_index": plasticity_statistics(net, record.friction, plasticity_bins),
        "contact_numbers": contact_number_statistics(net),
        "radial_distribution": radial_distribution_peaks(
            record.position, record.radius, record.box_length, rdf_bins
        ),
    }
    return json_ready(out)
