"""Scene files (TOML): everything a run needs, validated at the door.

A scene names the particles, the contact law, the protocol (random gas at phi_0, isotropic
compression at a constant rate to phi, constant-volume relaxation until the pressure is
steady), the integrator and the run's seed and output cadence. See ``docs/scene.md`` for
every field, its unit, default and allowed range. Every error names the file, the field and
the allowed range in one line.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import tomllib

from . import laws

# The paper's own mapping of its compression rates (Sec. IV A): 2e1 m/s is 1e-7 particle
# diameter per MD step for the grains and 1.5e-3 m/s is 6.7e-8 for the droplets, the
# other rates proportional. The m/s values imply time steps (1e-12 s, 8.9e-11 s) far
# below any sound-crossing time, so the per-step strain is the defining quantity and m/s
# is accepted only through this table.
PAPER_DIAMETERS_PER_STEP_PER_M_PER_S = {
    "hertz_mindlin": 1e-7 / 2e1,
    "emulsion": 6.7e-8 / 1.5e-3,
    "linear": 6.7e-8 / 1.5e-3,
}
# Random sequential addition of spheres saturates at phi = 0.384; beyond ~0.35 placement
# slows without bound.
MAX_INITIAL_PHI = 0.35

#: how the constant-volume relaxation is integrated: damped molecular dynamics (the paper's
#: protocol) or FIRE (frictionless laws only; dem/minimise.py)
RELAXATION_METHODS = ("damped", "fire")


class SceneError(ValueError):
    """A scene file is missing a field or has one out of range."""


@dataclass(frozen=True)
class Particles:
    count: int
    radius_mean_m: float
    polydispersity: float
    distribution: str
    density_kg_per_m3: float


@dataclass(frozen=True)
class Contact:
    law: str
    shear_modulus_Pa: float | None = None
    poisson_ratio: float | None = None
    friction: float = 0.0
    surface_tension_N_per_m: float | None = None
    law_file: str | None = None


@dataclass(frozen=True)
class Relaxation:
    method: str
    max_steps: int
    window_steps: int
    pressure_tolerance: float
    unbalanced_force_tolerance: float
    rotational_energy_tolerance: float
    zero_pressure_Pa: float | None


@dataclass(frozen=True)
class Protocol:
    initial_phi: float
    target_phi: float
    compression_rate_diameter_per_step: float
    compression_rate_m_per_s: float | None
    relaxation: Relaxation
    gas_compression_rate_diameter_per_step: float | None = None
    gas_phi: float | None = None


@dataclass(frozen=True)
class Integrator:
    time_step_fraction: float
    damping: float
    max_overlap: float
    skin: float


@dataclass(frozen=True)
class Run:
    seed: int
    sample_interval_steps: int
    checkpoint_interval_steps: int
    threads: int


@dataclass(frozen=True)
class Scene:
    """A validated scene. ``text`` is the TOML it came from, ``law_data`` the law file read."""

    particles: Particles
    contact: Contact
    protocol: Protocol
    integrator: Integrator
    run: Run
    source: str
    text: str
    law_data: dict | None = None

    def contact_law(self) -> laws.ContactLaw:
        """The law the engine integrates, built from the contact table."""
        c = self.contact
        if c.law == "hertz_mindlin":
            return laws.hertz_mindlin(c.shear_modulus_Pa, c.poisson_ratio, c.friction)
        if c.law == "linear":
            return laws.linear(c.surface_tension_N_per_m, self.particles.radius_mean_m)
        return laws.emulsion(self.law_data, c.surface_tension_N_per_m, self.particles.radius_mean_m)

    def as_dict(self) -> dict:
        """Plain-data form (for output metadata)."""
        d = asdict(self)
        d.pop("text")
        return d


class _Table:
    """Reads one TOML table and reports errors as 'file: [table] field = value: rule'."""

    def __init__(self, data, name, source):
        self.name = name
        self.source = source
        raw = data.get(name, {})
        if not isinstance(raw, dict):
            self.fail(None, raw, "must be a table")
        self.data = dict(raw)
        self.used = set()

    def fail(self, key, value, rule):
        where = f"[{self.name}]" + (f" {key} = {value!r}" if key else "")
        raise SceneError(f"{self.source}: {where}: {rule}")

    def get(self, key, default=None):
        self.used.add(key)
        return self.data.get(key, default)

    def number(
        self,
        key,
        lo,
        hi,
        default=None,
        *,
        integer=False,
        lo_open=True,
        hi_open=False,
        allow_inf=False,
    ):
        value = self.get(key, default)
        lo_b = "(" if lo_open else "["
        hi_b = ")" if hi_open else "]"
        rule = f"must be {'an integer' if integer else 'a number'} in {lo_b}{lo:g}, {hi:g}{hi_b}"
        if value is None:
            self.fail(key, value, f"is required; it {rule}")
        if allow_inf and value in ("inf", "infinity", math.inf):
            return math.inf
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or (integer and not isinstance(value, int))
            or not math.isfinite(value)
        ):
            self.fail(key, value, rule + (' or "inf"' if allow_inf else ""))
        bad_lo = value <= lo if lo_open else value < lo
        bad_hi = value >= hi if hi_open else value > hi
        if bad_lo or bad_hi:
            self.fail(key, value, rule + (' or "inf"' if allow_inf else ""))
        return int(value) if integer else float(value)

    def choice(self, key, options, default=None):
        value = self.get(key, default)
        if value not in options:
            self.fail(key, value, "must be one of " + ", ".join(repr(o) for o in options))
        return value

    def finish(self):
        unknown = set(self.data) - self.used
        for key in sorted(unknown):
            if not isinstance(self.data[key], dict):
                self.fail(key, self.data[key], "unknown field (see docs/scene.md)")


def read_input(path, what) -> str:
    """The text of an input file; a missing one is a one-line :class:`SceneError`."""
    try:
        return Path(path).read_text()
    except FileNotFoundError:
        raise SceneError(f"{path}: {what} file not found") from None


def load_scene(path) -> Scene:
    """Read and validate a scene file; a law file it names is read relative to it."""
    path = Path(path)
    return parse_scene(read_input(path, "scene"), source=str(path), base_dir=path.parent)


def parse_scene(text, source="<scene>", base_dir=".", law_data=None) -> Scene:
    """Validate scene TOML ``text``. ``law_data`` replaces reading the law file (on resume)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{source}: not valid TOML ({err})") from None
    for key in data:
        if key not in ("particles", "contact", "protocol", "integrator", "run"):
            raise SceneError(
                f"{source}: [{key}]: unknown table; the tables are [particles], "
                "[contact], [protocol], [protocol.relaxation], [integrator], [run]"
            )

    p = _Table(data, "particles", source)
    count = p.number("count", 2, 10_000_000, integer=True, lo_open=False)
    if p.get("radius_m") is not None:
        radius = p.number("radius_m", 0.0, 1.0)
        distribution, poly = "monodisperse", 0.0
        if p.get("radius_mean_m") is not None:
            p.fail(
                "radius_mean_m", p.get("radius_mean_m"), "give radius_m or radius_mean_m, not both"
            )
    else:
        radius = p.number("radius_mean_m", 0.0, 1.0)
        distribution = p.choice(
            "distribution", ("monodisperse", "gaussian", "lognormal", "uniform"), "gaussian"
        )
        poly = p.number("polydispersity", 0.0, 0.3, 0.0, lo_open=False)
    density = p.number("density_kg_per_m3", 0.0, 1e5)
    p.finish()
    particles = Particles(count, radius, poly, distribution, density)

    c = _Table(data, "contact", source)
    law = c.choice("law", ("hertz_mindlin", "emulsion", "linear"))
    law_data = law_data
    if law == "hertz_mindlin":
        contact = Contact(
            law=law,
            shear_modulus_Pa=c.number("shear_modulus_Pa", 0.0, 1e13),
            poisson_ratio=c.number("poisson_ratio", -1.0, 0.5, hi_open=True),
            friction=c.number("friction", 0.0, 1e3, lo_open=False, allow_inf=True),
        )
    else:
        tension = c.number("surface_tension_N_per_m", 0.0, 10.0)
        law_file = None
        if law == "emulsion":
            law_file = c.get("law_file")
            if not isinstance(law_file, str):
                c.fail(
                    "law_file",
                    law_file,
                    "is required: the path of a law file written by "
                    "'emulsion-fit fit' (relative to the scene file)",
                )
            if law_data is None:
                try:
                    law_data = laws.read_law_file(Path(base_dir) / law_file)
                except laws.LawFileError as err:
                    raise SceneError(f"{source}: [contact] law_file: {err}") from None
            else:
                law_data = laws.check_law_data(law_data, f"{source}: law stored with the run")
        if c.get("friction", 0.0) != 0.0:
            c.fail("friction", c.get("friction"), "droplets are frictionless: only 0 is allowed")
        contact = Contact(law=law, surface_tension_N_per_m=tension, law_file=law_file)
    c.finish()

    pr = _Table(data, "protocol", source)
    initial_phi = pr.number("initial_phi", 0.0, MAX_INITIAL_PHI, 0.2)
    target_phi = pr.number("target_phi", initial_phi, 0.95)
    per_step = pr.get("compression_rate_diameter_per_step")
    m_per_s = pr.get("compression_rate_m_per_s")
    if (per_step is None) == (m_per_s is None):
        pr.fail(
            "compression_rate_diameter_per_step",
            per_step,
            "give exactly one of compression_rate_diameter_per_step and compression_rate_m_per_s",
        )
    if m_per_s is not None:
        m_per_s = pr.number("compression_rate_m_per_s", 0.0, 1e9)
        per_step = m_per_s * PAPER_DIAMETERS_PER_STEP_PER_M_PER_S[law]
        if per_step > 1e-2:
            pr.fail(
                "compression_rate_m_per_s",
                m_per_s,
                f"maps to {per_step:g} diameter per step (paper Sec. IV A); at most 1e-2 allowed",
            )
    else:
        per_step = pr.number("compression_rate_diameter_per_step", 0.0, 1e-2)
    gas_rate = pr.get("gas_compression_rate_diameter_per_step")
    gas_phi = None
    if gas_rate is not None:
        gas_rate = pr.number(
            "gas_compression_rate_diameter_per_step", per_step, 1e-2, lo_open=False
        )
        gas_phi = pr.number("gas_phi", initial_phi, 0.6)
    elif pr.get("gas_phi") is not None:
        pr.fail("gas_phi", pr.get("gas_phi"), "needs gas_compression_rate_diameter_per_step")
    rx = _Table(pr.data, "relaxation", source)
    rx.name = "protocol.relaxation"
    pr.used.add("relaxation")
    pr.finish()
    method = rx.choice("method", RELAXATION_METHODS, "damped")
    if method == "fire" and contact.law == "hertz_mindlin" and contact.friction != 0.0:
        rx.fail(
            "method",
            method,
            f"needs a frictionless law (friction = {contact.friction:g}): tangential springs "
            "depend on the path, so there is no energy to minimise; allowed 'damped'",
        )
    relaxation = Relaxation(
        method=method,
        max_steps=rx.number("max_steps", 0, 1e12, 500_000, integer=True, lo_open=False),
        window_steps=rx.number("window_steps", 1, 1e10, 20_000, integer=True, lo_open=False),
        pressure_tolerance=rx.number("pressure_tolerance", 0.0, 1.0, 1e-3),
        unbalanced_force_tolerance=rx.number("unbalanced_force_tolerance", 0.0, math.inf, 1e-2),
        rotational_energy_tolerance=rx.number("rotational_energy_tolerance", 0.0, math.inf, 1e-3),
        zero_pressure_Pa=None  # default: a fraction of the law's modulus scale, see protocol
        if rx.get("zero_pressure_Pa") is None
        else rx.number("zero_pressure_Pa", 0.0, 1e12, lo_open=False),
    )
    rx.finish()
    protocol = Protocol(initial_phi, target_phi, per_step, m_per_s, relaxation, gas_rate, gas_phi)

    ig = _Table(data, "integrator", source)
    fraction = ig.get("time_step_fraction", 0.1)
    if (
        isinstance(fraction, (int, float))
        and not isinstance(fraction, bool)
        and fraction > laws.STABILITY_LIMIT_FRACTION
    ):
        ig.fail(
            "time_step_fraction",
            fraction,
            f"is beyond the stability limit {laws.STABILITY_LIMIT_FRACTION:.3f} of velocity "
            "Verlet (2/sqrt(2 Z) sound-crossing times for Z = 12 contacts); allowed range "
            f"(0, {laws.STABILITY_LIMIT_FRACTION:.3f}]",
        )
    integrator = Integrator(
        time_step_fraction=ig.number("time_step_fraction", 0.0, laws.STABILITY_LIMIT_FRACTION, 0.1),
        damping=ig.number("damping", 0.0, 10.0, 0.02, lo_open=False),
        max_overlap=ig.number("max_overlap", 0.0, 0.5, 0.1),
        skin=ig.number("skin", 0.0, 2.0, 0.1),
    )
    ig.finish()

    r = _Table(data, "run", source)
    sample = r.number("sample_interval_steps", 1, 1e9, 1000, integer=True, lo_open=False)
    run = Run(
        seed=r.number("seed", 0, 2**63 - 1, 0, integer=True, lo_open=False),
        sample_interval_steps=sample,
        checkpoint_interval_steps=r.number(
            "checkpoint_interval_steps", 1, 1e12, 100 * sample, integer=True, lo_open=False
        ),
        threads=r.number("threads", 0, 1024, 0, integer=True, lo_open=False),
    )
    if run.checkpoint_interval_steps % run.sample_interval_steps:
        r.fail(
            "checkpoint_interval_steps",
            run.checkpoint_interval_steps,
            f"must be a multiple of sample_interval_steps = {run.sample_interval_steps}",
        )
    r.finish()
    return Scene(particles, contact, protocol, integrator, run, source, text, law_data)
