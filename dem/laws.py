"""Contact laws: normal force F_n(xi, R), stiffness, elastic energy and the Mindlin spring.

Every normal law here has the form F_n = K (R xi)^(n-1) xi, with xi = (R1+R2-d)/2 the
half-overlap and R = 2 R1 R2 / (R1+R2) (paper Sec. II):

- Hertz (Eq. 1): n = 3/2, K = (2/3) k_n, k_n = 4G/(1-nu);
- emulsion (Eq. 8, from a law file): f = c sigma l (R/l)^(n-1) (xi/l)^n, so K = c sigma l^(2-2n);
- linear: f = 4 pi sigma xi, so n = 1, K = 4 pi sigma.

The Mindlin tangential law (Eq. 2) dF_t = k_t (R xi)^(1/2) ds with k_t = 8G/(2-nu) and 2s
the relative tangential displacement u of the centres reads dF_t = (k_t/2) (R xi)^(1/2) du;
``shear_prefactor`` is k_t/2 = 4G/(2-nu) (what LAMMPS gran/hertz/history calls kt).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._kernels.forces import HERTZ, LINEAR, POWER
from ._kernels.vector_math import NO_TABLE, power_table

# Velocity Verlet is stable while omega_max dt < 2. For a particle with Z contacts of
# stiffness k, Gershgorin bounds omega_max^2 by 2 Z k / m; with the kissing number Z = 12
# that gives dt < 2 / sqrt(24) sqrt(m / k), whatever the packing.
STABILITY_LIMIT_FRACTION = 2.0 / math.sqrt(24.0)
# Two spheres in tangential contact move with an effective inverse mass of 1/m + a^2/I =
# 7/(2m) per sphere against 1/m in the normal direction: the tangential mode is 3.5 times
# stiffer per unit spring.
ROTATIONAL_STIFFENING = 3.5


class LawFileError(ValueError):
    """A law file is missing, malformed or out of range."""


@dataclass(frozen=True)
class ContactLaw:
    """A normal law F = K (R xi)^(n-1) xi plus, for frictional scenes, a Mindlin spring.

    Parameters
    ----------
    name : str
        ``"hertz_mindlin"``, ``"emulsion"`` or ``"linear"``.
    prefactor : float
        K (N m^(1-2n)), so that F is in newtons for R and xi in metres.
    exponent : float
        n, the force exponent.
    friction : float
        Coulomb coefficient mu; 0 for a frictionless law, ``inf`` for no cap.
    shear_prefactor : float
        k_t / 2 = 4G/(2-nu) (Pa), the tangential spring per unit relative slip divided by
        sqrt(R xi); 0 for frictionless laws.
    pressure_scale_Pa : float
        The material's modulus scale (G for grains, sigma / R for droplets), used for
        default thresholds such as "zero pressure".
    description : dict
        What to record in output files.
    """

    name: str
    prefactor: float
    exponent: float
    friction: float = 0.0
    shear_prefactor: float = 0.0
    pressure_scale_Pa: float = 1.0
    description: dict = field(default_factory=dict, compare=False)

    @property
    def frictional(self) -> bool:
        """True when the scene needs tangential springs, torques and rotations."""
        return self.friction > 0.0 and self.shear_prefactor > 0.0

    @property
    def kernel_parameters(self) -> tuple:
        """(K, n, kind, k_t / 2, mu, power table): the law as the force kernels take it; the
        table of (R xi)^(n-1) is that of a general exponent (a placeholder otherwise)."""
        return (
            float(self.prefactor),
            float(self.exponent),
            self.kind,
            float(self.shear_prefactor),
            float(self.friction),
            power_table(self.exponent - 1.0) if self.kind == POWER else NO_TABLE,
        )

    @property
    def kind(self) -> int:
        """Kernel code of the exponent: linear, square root (Hertz) or general power."""
        if self.exponent == 1.0:
            return LINEAR
        if self.exponent == 1.5:
            return HERTZ
        return POWER

    def normal_force(self, overlap, r_eff):
        """F_n (N) for half-overlaps ``overlap`` (m) and reduced radii ``r_eff`` (m)."""
        overlap = np.maximum(np.asarray(overlap, float), 0.0)
        return self.prefactor * (np.asarray(r_eff) * overlap) ** (self.exponent - 1.0) * overlap

    def normal_stiffness(self, overlap, r_eff):
        """dF_n/d(delta) (N/m) with delta = 2 xi the full overlap of the centres."""
        return 0.5 * self.exponent * self.prefactor * (r_eff * overlap) ** (self.exponent - 1.0)

    def tangential_stiffness(self, overlap, r_eff):
        """dF_t/du (N/m) for the relative tangential slip u of the contact point."""
        return self.shear_prefactor * np.sqrt(r_eff * overlap)

    def elastic_energy(self, overlap, r_eff):
        """Energy stored in the normal spring (J): the integral of F_n over delta = 2 xi."""
        overlap = np.maximum(np.asarray(overlap, float), 0.0)
        return 2.0 * self.normal_force(overlap, r_eff) * overlap / (self.exponent + 1.0)

    def contact_time(self, mass, radius, max_overlap):
        """sqrt(m / k) (s): the time a wave takes to cross one particle.

        In a chain of masses m joined by springs k the sound speed is d sqrt(k/m) for a
        spacing d, so a particle is crossed in sqrt(m/k). k is the stiffest contact mode of
        the lightest particle at the largest overlap the run allows (``max_overlap``
        times the smallest radius): normal, or tangential with rotation (3.5 k_t).
        """
        r = float(np.min(radius))
        m = float(np.min(mass))
        xi = max_overlap * r
        k = float(self.normal_stiffness(xi, r))
        if self.frictional:
            k = max(k, ROTATIONAL_STIFFENING * float(self.tangential_stiffness(xi, r)))
        return math.sqrt(m / k)


def hertz_mindlin(shear_modulus, poisson_ratio, friction):
    """Hertz normal (Eq. 1) plus Mindlin tangential (Eqs. 2-3) with Coulomb cap mu (Eq. 4)."""
    k_n = 4.0 * shear_modulus / (1.0 - poisson_ratio)
    return ContactLaw(
        name="hertz_mindlin",
        prefactor=2.0 / 3.0 * k_n,
        exponent=1.5,
        friction=float(friction),
        shear_prefactor=4.0 * shear_modulus / (2.0 - poisson_ratio) if friction > 0 else 0.0,
        pressure_scale_Pa=shear_modulus,
        description={
            "law": "hertz_mindlin",
            "shear_modulus_Pa": shear_modulus,
            "poisson_ratio": poisson_ratio,
            "friction": _friction_text(friction),
            "k_n_Pa": k_n,
            "k_t_Pa": 8.0 * shear_modulus / (2.0 - poisson_ratio),
        },
    )


def linear(surface_tension, mean_radius):
    """f = 4 pi sigma xi (paper Sec. II B), frictionless."""
    return ContactLaw(
        name="linear",
        prefactor=4.0 * math.pi * surface_tension,
        exponent=1.0,
        pressure_scale_Pa=surface_tension / mean_radius,
        description={
            "law": "linear",
            "surface_tension_N_per_m": surface_tension,
            "formula": "f = 4 pi sigma xi",
        },
    )


def emulsion(law_file_data, surface_tension, mean_radius):
    """f = c sigma l (R/l)^(n-1) (xi/l)^n from a law file (docs/law_file.md), frictionless."""
    c = law_file_data["force_prefactor"]
    n = law_file_data["force_exponent"]
    ell = law_file_data["length_unit_m"]
    return ContactLaw(
        name="emulsion",
        prefactor=c * surface_tension * ell ** (2.0 - 2.0 * n),
        exponent=n,
        pressure_scale_Pa=surface_tension / mean_radius,
        description={
            "law": "emulsion",
            "surface_tension_N_per_m": surface_tension,
            "force_prefactor": c,
            "force_exponent": n,
            "length_unit_m": ell,
            "law_file": law_file_data,
        },
    )


def _friction_text(mu):
    return "inf" if math.isinf(mu) else float(mu)


def read_law_file(path) -> dict:
    """Read and check a law file written by ``emulsion-fit fit`` (docs/law_file.md).

    Raises
    ------
    LawFileError
        With the file, the field and the allowed range in one line.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise LawFileError(f"{path}: law file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LawFileError(f"{path}: not a JSON law file ({err})") from None
    return check_law_data(data, str(path))


def check_law_data(data, where="law file") -> dict:
    """Validate the fields of a law file's content; return it unchanged."""
    if not isinstance(data, dict) or data.get("format") != "jamming-law":
        raise LawFileError(f"{where}: field 'format' must be 'jamming-law'")
    for name, lo, hi in (
        ("area_prefactor", 0.0, math.inf),
        ("area_exponent", 1 / 3, 2.0),
        ("force_prefactor", 0.0, math.inf),
        ("force_exponent", 0.5, 3.0),
        ("length_unit_m", 0.0, 1.0),
    ):
        value = data.get(name)
        if (
            not isinstance(value, (int, float))
            or not (lo < value <= hi)
            or not math.isfinite(value)
        ):
            raise LawFileError(
                f"{where}: field '{name}' = {value!r} must be a number in ({lo:g}, {hi:g}]"
            )
    a, b = data["area_prefactor"], data["area_exponent"]
    expected = {
        "force_prefactor": (math.pi / a) ** (1.0 / b),
        "force_exponent": 1.0 / b,
        "radius_exponent": 1.0 / b - 1.0,
    }
    for name, value in expected.items():
        got = data.get(name)
        if not isinstance(got, (int, float)) or abs(got - value) > 1e-6 * max(1.0, abs(value)):
            raise LawFileError(
                f"{where}: field '{name}' = {got!r} disagrees with area_prefactor "
                f"and area_exponent, which give {value:.9g}"
            )
    return data
