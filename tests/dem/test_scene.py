"""Scene validation: every bad field gives one line naming the file, field and range."""

import math

import pytest

from dem import SceneError, load_scene, parse_scene
from dem.packing import PlacementError, random_gas

from .builders import PAPER_LAW_FILE, SCENES

GRANULAR = """
[particles]
count = 100
radius_m = 1e-4
density_kg_per_m3 = 2000.0
[contact]
law = "hertz_mindlin"
shear_modulus_Pa = 29e9
poisson_ratio = 0.2
friction = 0.3
[protocol]
target_phi = 0.64
compression_rate_diameter_per_step = 1e-4
"""


def scene_with(text, **replace):
    for old, new in replace.items():
        text = text.replace(old, new)
    return text


def test_bundled_scenes_are_valid():
    for name in ("emulsion_small.toml", "granular_small.toml"):
        scene = load_scene(SCENES / name)
        assert scene.particles.count == 500


def test_defaults_and_friction_inf():
    s = parse_scene(GRANULAR.replace("friction = 0.3", 'friction = "inf"'))
    assert math.isinf(s.contact.friction) and s.contact_law().frictional
    assert s.protocol.initial_phi == 0.2 and s.integrator.time_step_fraction == 0.1


def test_paper_rate_in_m_per_s_maps_to_diameters_per_step():
    """Sec. IV A: 2e1 m/s is 1e-7 diameter per step for the grains."""
    s = parse_scene(
        GRANULAR.replace(
            "compression_rate_diameter_per_step = 1e-4", "compression_rate_m_per_s = 2e1"
        )
    )
    assert s.protocol.compression_rate_diameter_per_step == pytest.approx(1e-7)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            {"[protocol]": "[integrator]\ntime_step_fraction = 0.5\n[protocol]"},
            r"<scene>: \[integrator\] time_step_fraction = 0.5: "
            r"is beyond the stability limit 0.408",
        ),
        (
            {"target_phi": "initial_phi = 0.45\ntarget_phi"},
            r"\[protocol\] initial_phi = 0.45: must be a number in \(0, 0.35\]",
        ),
        (
            {"poisson_ratio = 0.2": "poisson_ratio = 0.5"},
            r"\[contact\] poisson_ratio = 0.5: must be a number in \(-1, 0.5\)",
        ),
        (
            {"friction = 0.3": "friction = -1"},
            r"\[contact\] friction = -1: must be a number in \[0, 1000\]",
        ),
        (
            {"count = 100": "count = 1"},
            r"\[particles\] count = 1: must be an integer in \[2, 1e\+07\]",
        ),
        ({"count = 100": "count = 2.5"}, r"count = 2.5: must be an integer"),
        ({"shear_modulus_Pa = 29e9\n": ""}, r"\[contact\] shear_modulus_Pa = None: is required"),
        ({'law = "hertz_mindlin"': 'law = "hooke"'}, r"\[contact\] law = 'hooke': must be one of"),
        (
            {"radius_m = 1e-4": "radius_m = 1e-4\nradius_mena_m = 1"},
            r"radius_mena_m = 1: unknown field",
        ),
        (
            {"compression_rate_diameter_per_step = 1e-4": "compression_rate_m_per_s = 1e9"},
            r"compression_rate_m_per_s = 1000000000.0: maps to 5 diameter per step",
        ),
        ({"compression_rate_diameter_per_step = 1e-4": ""}, r"give exactly one of"),
        ({"[protocol]": "[protocol]\nbogus = 1"}, r"\[protocol\] bogus = 1: unknown field"),
        ({"[particles]": "[particle]\n[particles]"}, r"\[particle\]: unknown table"),
        (
            {"target_phi = 0.64": "target_phi = 0.1"},
            r"target_phi = 0.1: must be a number in \(0.2, 0.95\]",
        ),
    ],
)
def test_bad_fields_are_named_with_their_range(change, message):
    with pytest.raises(SceneError, match=message) as err:
        parse_scene(scene_with(GRANULAR, **change))
    assert "\n" not in str(err.value)


def test_emulsion_scene_needs_a_valid_law_file(tmp_path):
    text = f"""
[particles]
count = 100
radius_m = 1e-6
density_kg_per_m3 = 1000.0
[contact]
law = "emulsion"
surface_tension_N_per_m = 9.8e-3
law_file = "{PAPER_LAW_FILE}"
[protocol]
target_phi = 0.7
compression_rate_diameter_per_step = 1e-4
"""
    assert parse_scene(text).law_data["area_exponent"] == 0.78
    with pytest.raises(
        SceneError, match=r"\[contact\] law_file: .*missing.json: law file not found"
    ):
        parse_scene(text.replace(str(PAPER_LAW_FILE), str(tmp_path / "missing.json")))
    with pytest.raises(SceneError, match=r"\[contact\] friction = 0.3: droplets are frictionless"):
        parse_scene(text.replace('law = "emulsion"', 'law = "emulsion"\nfriction = 0.3'))
    with pytest.raises(SceneError, match=r"law_file = None: is required"):
        parse_scene(text.replace(f'law_file = "{PAPER_LAW_FILE}"\n', ""))


def test_too_few_particles_for_the_minimum_image():
    from dem.protocol import initial_state

    with pytest.raises(SceneError, match=r"\[particles\] count = 8: too few particles"):
        initial_state(parse_scene(GRANULAR.replace("count = 100", "count = 8")))


def test_gas_that_cannot_be_placed_is_reported():
    """Random sequential addition saturates at phi = 0.384: 0.5 must fail, with a reason."""
    import numpy as np

    with pytest.raises(PlacementError, match="could place only .* at initial_phi = 0.5"):
        random_gas(np.ones(200), 0.5, 1)


def test_cli_reports_bad_scene_in_one_line_and_exits_2(tmp_path, capsys):
    from dem.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(scene_with(GRANULAR, **{"poisson_ratio = 0.2": "poisson_ratio = 2"}))
    assert main(["run", str(bad), "-o", str(tmp_path / "out.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.toml: [contact] poisson_ratio = 2" in err[0]
    assert not (tmp_path / "out.h5").exists()
