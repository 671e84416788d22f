"""Study files (TOML): series of packings of one protocol, validated at the door.

A study names base scenes and, for each, the combinations to run: laws (droplet scenes:
``emulsion``, ``linear``) or friction coefficients (grain scenes), compression rates and
seeds. Every combination is a *series*: one compression from the gas, and packings branched
off it at target volume fractions, listed or located automatically around phi_c
(``targets = "auto"``). See ``docs/study.md`` for every field; every error names the file,
the table, the field and the allowed range in one line.
"""

from __future__ import annotations

import copy
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import tomli_w
import tomllib

from ..scene import Integrator, Scene, SceneError, _Table, parse_scene, read_input

FITTED = "fitted"  # law_file value: the law emulsion_fit fits from the study's stack


@dataclass(frozen=True)
class Ladder:
    """Packings above phi_c for the fits: phi = phi_c + delta, delta log-spaced."""

    delta_phi_min: float
    delta_phi_max: float
    count: int

    def deltas(self):
        if self.count == 1:
            return [self.delta_phi_min]
        ratio = (self.delta_phi_max / self.delta_phi_min) ** (1.0 / (self.count - 1))
        return [self.delta_phi_min * ratio**k for k in range(self.count)]


@dataclass(frozen=True)
class Series:
    """One compression and the packings branched off it.

    ``scene_toml`` is the full scene of the compression (target_phi = ``phi_max``); a
    packing's scene is the same text with its own target_phi (:meth:`scene_at`).
    """

    key: str
    group: str
    scene_data: dict
    base_dir: str
    targets: tuple[float, ...] | None  # None: auto
    phi_max: float
    law_file_fitted: bool
    integrator: Integrator

    def scene_toml(self, target_phi=None, law_file=None, compress_only=False) -> str:
        """Scene of the packing at ``target_phi`` (default: the series' compression to
        phi_max; ``compress_only`` drops its relaxation)."""
        data = copy.deepcopy(self.scene_data)
        data["protocol"]["target_phi"] = float(self.phi_max if target_phi is None else target_phi)
        if compress_only:
            data["protocol"].setdefault("relaxation", {})["max_steps"] = 0
        if law_file is not None:
            data["contact"]["law_file"] = str(law_file)
        return tomli_w.dumps(data)

    def scene_at(self, target_phi=None, law_file=None) -> Scene:
        text = self.scene_toml(target_phi, law_file)
        where = f"series {self.key} at phi = {target_phi if target_phi else self.phi_max:.6f}"
        return parse_scene(text, source=where, base_dir=self.base_dir)


@dataclass(frozen=True)
class Study:
    name: str
    source: str
    text: str
    phi_resolution: float
    path_phi_min: float
    scan_step: float
    max_undecided: int
    ladder: Ladder
    stack: str | None
    series: tuple[Series, ...]


def _rate_text(rate):
    return f"{rate:.3g}".replace("e-0", "e-").replace("+", "")


def load_study(path) -> Study:
    path = Path(path)
    return parse_study(read_input(path, "study"), source=str(path), base_dir=path.parent)


def parse_study(text, source="<study>", base_dir=".") -> Study:
    """Validate study TOML ``text``; base scenes are read relative to ``base_dir``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{source}: not valid TOML ({err})") from None
    for key in data:
        if key not in ("study", "series"):
            raise SceneError(
                f"{source}: [{key}]: unknown table; the tables are [study], [study.ladder], "
                "[[series]]"
            )
    base_dir = Path(base_dir)
    st = _Table(data, "study", source)
    name = st.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        st.fail("name", name, "must be a non-empty string")
    resolution = st.number("phi_resolution", 0.0, 0.1, 1e-3)
    path_phi_min = st.number("path_phi_min", 0.0, 0.95, 0.5)
    scan_step = st.number("scan_step", 0.0, 0.1, 0.01)
    max_undecided = st.number("max_undecided", 0, 1000, 4, integer=True, lo_open=False)
    stack = st.get("stack")
    if stack is not None and not isinstance(stack, str):
        st.fail("stack", stack, "must be the path of a confocal stack (HDF5 or TIFF)")
    stack_path = str((base_dir / stack).resolve()) if stack else None
    ld = _Table(st.data, "ladder", source)
    ld.name = "study.ladder"
    st.used.add("ladder")
    st.finish()
    dmin = ld.number("delta_phi_min", 0.0, 0.2, 1e-3)
    ladder = Ladder(
        dmin,
        ld.number("delta_phi_max", dmin, 0.3, 0.08, lo_open=False),
        ld.number("count", 1, 100, 6, integer=True, lo_open=False),
    )
    ld.finish()

    blocks = data.get("series")
    if not isinstance(blocks, list) or not blocks:
        raise SceneError(f"{source}: [[series]]: at least one series table is required")
    series, keys = [], set()
    for k, block in enumerate(blocks):
        for rank, s in _expand(block, k, source, base_dir, stack_path):
            if s.key in keys:
                raise SceneError(f"{source}: [[series]] {s.key}: listed twice")
            keys.add(s.key)
            series.append((rank, s))
    # seed-major order (the runner starts series in this order): a study cut short has
    # every law and rate of its first seed before any of the second
    series = [s for _, s in sorted(series, key=lambda item: item[0])]
    # the per-step rate means another physical rate when the time step (a fraction of the
    # contact time) or max_overlap (where the contact time is taken) changes: one study,
    # one of each, so that its rates compare
    first = series[0]
    for s in series[1:]:
        for key in ("time_step_fraction", "max_overlap"):
            a, b = getattr(first.integrator, key), getattr(s.integrator, key)
            if a != b:
                raise SceneError(
                    f"{source}: [[series]] {s.key}: [integrator] {key} = {b!r} differs from "
                    f"{a!r} of {first.key}; a study holds it fixed so that its per-step rates "
                    "compare"
                )
    return Study(
        name,
        source,
        text,
        resolution,
        path_phi_min,
        scan_step,
        max_undecided,
        ladder,
        stack_path,
        tuple(series),
    )


def _list(table, key, default):
    value = table.get(key, default)
    return value if isinstance(value, list) else [value]


def _expand(block, k, source, base_dir, stack):
    """The series of one [[series]] table: every law or friction x rate x seed."""
    t = _Table({"series": block}, "series", source)
    t.name = f"series {k + 1}"
    name = t.get("name", f"series{k + 1}")
    scene_file = t.get("scene")
    if not isinstance(scene_file, str):
        t.fail("scene", scene_file, "is required: the path of a base scene file (TOML)")
    scene_path = (base_dir / scene_file).resolve()
    try:
        scene_data = tomllib.loads(scene_path.read_text())
    except FileNotFoundError:
        t.fail("scene", scene_file, f"not found ({scene_path})")
    except tomllib.TOMLDecodeError as err:
        t.fail("scene", scene_file, f"not valid TOML ({err})")
    base = parse_scene(scene_path.read_text(), str(scene_path), scene_path.parent)
    law_file = t.get("law_file")
    fitted = law_file == FITTED
    if fitted and stack is None:
        t.fail("law_file", law_file, 'needs [study] stack = "STACK.h5" to fit the law from')
    if law_file is not None and not fitted:
        law_file = str((base_dir / law_file).resolve())
    elif base.contact.law_file is not None:
        law_file = str((scene_path.parent / base.contact.law_file).resolve())

    frictional = base.contact.law == "hertz_mindlin"
    if frictional:
        variants = [("hertz_mindlin", mu) for mu in _list(t, "friction", base.contact.friction)]
        if t.get("laws") is not None:
            t.fail("laws", t.get("laws"), "grain scenes vary friction, not laws")
    else:
        names = _list(t, "laws", base.contact.law)
        for law in names:
            if law not in ("emulsion", "linear"):
                t.fail("laws", names, "droplet scenes take 'emulsion' and 'linear'")
        variants = [(law, 0.0) for law in names]
        if t.get("friction") is not None:
            t.fail("friction", t.get("friction"), "droplets are frictionless")
    rates = _list(
        t, "compression_rates_diameter_per_step", base.protocol.compression_rate_diameter_per_step
    )
    for rate in rates:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= 1e-2:
            t.fail("compression_rates_diameter_per_step", rates, "each must be in (0, 1e-2]")
    seeds = _list(t, "seeds", base.run.seed)
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            t.fail("seeds", seeds, "each must be an integer >= 0")
    phi_max = t.number("phi_max", base.protocol.initial_phi, 0.95, base.protocol.target_phi)
    targets = t.get("targets", "auto")
    if targets == "auto":
        targets = None
    elif (
        isinstance(targets, list)
        and targets
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in targets)
    ):
        if not all(base.protocol.initial_phi < x <= phi_max for x in targets):
            t.fail("targets", targets, f"each must lie in (initial_phi, phi_max = {phi_max:g}]")
        targets = tuple(sorted(float(x) for x in targets))
    else:
        t.fail("targets", targets, '"auto" or a list of volume fractions')
    if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
        t.fail("name", name, "letters, digits, '-' and '_' only (it names folders)")
    t.finish()

    out = []
    for (law, mu), rate, seed in itertools.product(variants, rates, seeds):
        rank = seeds.index(seed)
        data = copy.deepcopy(scene_data)
        contact = data.setdefault("contact", {})
        contact["law"] = law
        if frictional:
            contact["friction"] = mu if not (isinstance(mu, float) and math.isinf(mu)) else "inf"
        elif law == "emulsion":
            contact["law_file"] = law_file if not fitted else "<fitted>"
        else:
            contact.pop("law_file", None)
        data["protocol"]["compression_rate_diameter_per_step"] = float(rate)
        data["protocol"].pop("compression_rate_m_per_s", None)
        data["protocol"]["target_phi"] = float(phi_max)
        data.setdefault("run", {})["seed"] = int(seed)
        label = law if not frictional else f"mu{mu}"
        key = f"{name}-{label}-rate{_rate_text(rate)}-seed{seed}"
        s = Series(
            key,
            f"{name}-{label}-rate{_rate_text(rate)}",
            data,
            str(scene_path.parent),
            targets,
            phi_max,
            fitted and law == "emulsion",
            base.integrator,
        )
        if not s.law_file_fitted:
            try:
                s.scene_at()
            except SceneError as err:
                raise SceneError(f"{source}: [[series]] {key}: {err}") from None
        out.append((rank, s))
    return out
