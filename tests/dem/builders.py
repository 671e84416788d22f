"""Shared builders for the dem tests: small packings and engines in SI units."""

import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from dem import laws
from dem.engine import Engine, at_rest
from dem.packing import box_length_for, random_gas

GLASS = dict(shear_modulus=29e9, poisson_ratio=0.2)
R_GRAIN = 1e-4
RHO_GRAIN = 2000.0


@lru_cache(maxsize=None)
def _compressed(n, phi, seed, polydispersity):
    rng = np.random.default_rng(seed)
    r = 1.0 + polydispersity * rng.uniform(-1, 1, n)
    x, r, box = random_gas(r, 0.3, seed)
    law = laws.linear(1.0 / (4 * math.pi), 1.0)
    e = engine_for(x, r, box, law, damping=0.5, density=1.0)
    target = box_length_for(r, phi)
    steps = int((box - target) / 1e-3) + 1
    e.advance(steps, (target - box) / steps)
    e.advance(500)
    return e.state.position.copy(), e.state.radius.copy(), e.state.box_length


def overlapping_packing(n=120, phi=0.66, seed=3, polydispersity=0.1, radius=R_GRAIN):
    """A packing at phi > phi_c with overlaps of a few per cent, made by compressing a gas
    with the linear law and damping; lengths scaled to ``radius``."""
    x, r, box = _compressed(n, phi, seed, polydispersity)
    return x * radius, r * radius, box * radius


def engine_for(
    position,
    radius,
    box,
    law,
    *,
    fraction=0.1,
    damping=0.0,
    skin_fraction=0.1,
    density=RHO_GRAIN,
    threads=1,
    chunks=0,
    max_overlap=0.1,
    velocity=None,
    angular_velocity=None,
):
    state = at_rest(position.copy(), radius.copy(), density, box, law.frictional)
    if velocity is not None:
        state.velocity[:] = velocity
    if angular_velocity is not None:
        state.angular_velocity[:] = angular_velocity
    t = law.contact_time(state.mass, state.radius, max_overlap)
    return Engine(
        state,
        law,
        fraction * t,
        damping / t,
        skin_fraction * 2 * radius.mean(),
        threads,
        chunks=chunks,
    )


PAPER_LAW_FILE = (
    Path(__file__).resolve().parents[2] / "fixtures" / "laws" / "zhang_makse_2005_eq8.json"
)
SCENES = Path(__file__).resolve().parents[2] / "dem" / "data"


def paper_emulsion_law():
    return laws.emulsion(laws.read_law_file(PAPER_LAW_FILE), 9.8e-3, 1e-6)


def scene_text(
    law="emulsion",
    count=80,
    target_phi=0.75,
    rate=1e-3,
    max_steps=20000,
    window=3000,
    tolerance=2e-3,
    sample=250,
    checkpoint=1000,
    seed=11,
    friction=0.3,
    max_overlap=0.2,
    damping=0.1,
    fraction=0.1,
    relaxation_extra="",
):
    """TOML of a small scene of the paper's droplets (``emulsion``, ``linear``) or beads."""
    if law == "hertz_mindlin":
        particles = "radius_m = 1e-4\ndensity_kg_per_m3 = 2000.0"
        contact = (
            f'law = "hertz_mindlin"\nshear_modulus_Pa = 29e9\npoisson_ratio = 0.2\n'
            f"friction = {friction if friction != float('inf') else chr(34) + 'inf' + chr(34)}"
        )
    else:
        particles = "radius_mean_m = 1e-6\npolydispersity = 0.1\ndensity_kg_per_m3 = 1000.0"
        contact = f'law = "{law}"\nsurface_tension_N_per_m = 9.8e-3'
        if law == "emulsion":
            contact += f'\nlaw_file = "{PAPER_LAW_FILE}"'
    return f"""
[particles]
count = {count}
{particles}
[contact]
{contact}
[protocol]
initial_phi = 0.25
target_phi = {target_phi}
compression_rate_diameter_per_step = {rate}
[protocol.relaxation]
max_steps = {max_steps}
window_steps = {window}
pressure_tolerance = {tolerance}
{relaxation_extra}
[integrator]
time_step_fraction = {fraction}
damping = {damping}
max_overlap = {max_overlap}
[run]
seed = {seed}
sample_interval_steps = {sample}
checkpoint_interval_steps = {checkpoint}
threads = 1
"""


# A study small enough for tests: one emulsion series located by scan, bisection and ladder
STUDY = """
[study]
name = "tiny"
phi_resolution = 4e-3
path_phi_min = 0.45
scan_step = 0.02
[study.ladder]
delta_phi_min = 2e-3
delta_phi_max = 0.03
count = 2
[[series]]
name = "em"
scene = "scene.toml"
laws = ["emulsion"]
compression_rates_diameter_per_step = [1e-3]
seeds = [3]
phi_max = 0.72
"""


def tiny_study(tmp_path):
    """The study file of one auto series of 100 droplets (about 15 packings, 10 s on one
    core) and its scene, written into ``tmp_path``."""
    text = scene_text(
        "emulsion",
        count=100,
        target_phi=0.72,
        rate=1e-3,
        max_steps=16000,
        window=3000,
        tolerance=2e-3,
        sample=250,
        checkpoint=1000,
        seed=3,
    )
    (tmp_path / "scene.toml").write_text(text)
    (tmp_path / "study.toml").write_text(STUDY)
    return tmp_path / "study.toml"
