"""The LAMMPS deck of ``dem export-lammps``, read as text: no LAMMPS needed.

The references are written here from the paper's laws and docs/scene.md (Hertz
F_n = (2/3) k_n R^1/2 xi^3/2 with k_n = 4G/(1-nu), Mindlin k_t = 8G/(2-nu), t_c = sqrt(m/k),
damping -gamma m v with gamma = damping / t_c), and from LAMMPS' documented conventions
(pair granular: F_n = kn delta sqrt(delta Reff), delta = 2 xi, Reff = R/2; F_t increments
kt sqrt(delta Reff) du; fix viscous: F = -gamma_LAMMPS v; fix langevin: F = -m v / damp).
"""

import math
import re

import numpy as np
import pytest

from dem.cli import main
from dem.peers.lammps import LAMMPS_MAX_XMU, power_table_grid
from dem.peers.lammps_engine import LammpsUnsupported, export_deck, power_table_error
from dem.protocol import Run, compression_plan, initial_state
from dem.scene import load_scene

from .builders import PAPER_LAW_FILE, scene_text

G, NU, RHO, R = 29e9, 0.2, 2000.0, 1e-4


def write_scene(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def deck_lines(deck):
    return [line for line in deck.text.splitlines() if line and not line.startswith("#")]


def number_after(lines, prefix):
    (line,) = [x for x in lines if x.startswith(prefix)]
    return float(line[len(prefix) :].split()[0])


@pytest.fixture(scope="module")
def beads(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("beads")
    text = scene_text("hertz_mindlin", count=150, target_phi=0.66, rate=2e-3, checkpoint=500)
    scene = load_scene(write_scene(tmp, text))
    return scene, export_deck(scene, tmp / "deck")


def test_units_si_and_the_hertz_mindlin_coefficients(beads):
    """kn = k_n / 3 and kt = k_t / 2 (delta = 2 xi, a = sqrt(R xi)), mu = 0.3, no damping."""
    _, deck = beads
    lines = deck_lines(deck)
    assert "units si" in lines and "atom_style sphere" in lines and "boundary p p p" in lines
    assert "pair_style granular" in lines
    (coeff,) = [x for x in lines if x.startswith("pair_coeff")]
    m = re.fullmatch(
        r"pair_coeff \* \* hertz (\S+) 0\.0 tangential mindlin/force (\S+) 0\.0 (\S+) "
        r"damping viscoelastic",
        coeff,
    )
    assert m, coeff
    k_n, k_t = 4 * G / (1 - NU), 8 * G / (2 - NU)
    assert float(m.group(1)) == pytest.approx(k_n / 3, rel=1e-15)
    assert float(m.group(2)) == pytest.approx(k_t / 2, rel=1e-15)
    assert float(m.group(3)) == 0.3
    assert "fix integrate all nve/sphere" in lines


def test_time_step_damping_and_skin_from_the_contact_time(beads):
    """t_c = sqrt(m / k), k the stiffer of dF_n/d(delta) and 3.5 k_t sqrt(R xi) at
    xi = max_overlap R (docs/scene.md); dt = 0.1 t_c; gamma = 0.1 / t_c, as fix viscous'
    gamma m for equal masses."""
    scene, deck = beads
    lines = deck_lines(deck)
    mass = RHO * 4 / 3 * math.pi * R**3
    xi = scene.integrator.max_overlap * R
    k_normal = 0.5 * 1.5 * (2 / 3) * (4 * G / (1 - NU)) * math.sqrt(R * xi)
    k_tangential = 3.5 * (4 * G / (2 - NU)) * math.sqrt(R * xi)
    t_c = math.sqrt(mass / max(k_normal, k_tangential))
    assert number_after(lines, "timestep ") == pytest.approx(0.1 * t_c, rel=1e-12)
    assert number_after(lines, "fix damping all viscous ") == pytest.approx(
        0.1 / t_c * mass, rel=1e-12
    )
    assert number_after(lines, "neighbor ") == pytest.approx(0.1 * 2 * R, rel=1e-12)


def test_the_data_file_holds_our_gas(beads):
    """Atom i+1 is particle i of initial_state(scene), diameters and positions to the bit."""
    scene, deck = beads
    state = initial_state(scene)
    text = (deck.directory / "data.lmp").read_text().splitlines()
    start = text.index("Atoms # sphere") + 2
    data = np.loadtxt(text[start : start + state.n_particles])
    np.testing.assert_array_equal(data[:, 0], np.arange(1, state.n_particles + 1))
    np.testing.assert_array_equal(data[:, 2], 2 * state.radius)
    np.testing.assert_array_equal(data[:, 3], RHO)
    np.testing.assert_array_equal(data[:, 4:7], state.position)
    assert f"0.0 {state.box_length!r} xlo xhi" in text


def test_the_compression_blocks_follow_the_plan(beads):
    """Runs of the compression sum to the plan's steps, each block ends on the plan's box
    (L0 + k x step), at checkpoint multiples, and the last lands on target phi."""
    scene, deck = beads
    state = initial_state(scene)
    plan = compression_plan(scene, state.radius, state.box_length)
    assert deck.n_compress_steps == Run.start(scene).n_compress == plan.n_steps
    text = deck.text
    compression = text[text.index("label block_0") : text.index("label relax\n")]
    runs = [int(x) for x in re.findall(r"^run (\d+)$", compression, re.M)]
    boxes = [float(x) for x in re.findall(r"deform 1 x final 0\.0 (\S+) y", compression)]
    assert sum(runs) == plan.n_steps and len(runs) == len(boxes)
    ((count, box_step),) = plan.segments
    ends = np.cumsum(runs)
    for end, box in zip(ends[:-1], boxes[:-1]):
        assert end % scene.run.checkpoint_interval_steps == 0 or end == count
        assert box == pytest.approx(plan.initial_box_length_m + end * box_step, rel=1e-14)
    assert boxes[-1] == plan.target_box_length_m and runs[-1] == 1
    assert compression.count("write_restart") == len(runs)


def test_infinite_friction_maps_to_the_largest_xmu_and_says_so(tmp_path, capsys):
    path = write_scene(tmp_path, scene_text("hertz_mindlin", count=150, friction=math.inf))
    assert main(["export-lammps", str(path), "-o", str(tmp_path / "deck")]) == 0
    out = capsys.readouterr().out
    assert f'friction = "inf" runs as xmu = {LAMMPS_MAX_XMU:g}' in out
    text = (tmp_path / "deck" / "in.lammps").read_text()
    assert f'#  - friction = "inf" runs as xmu = {LAMMPS_MAX_XMU:g}' in text
    (coeff,) = [x for x in text.splitlines() if x.startswith("pair_coeff")]
    assert coeff.split()[10] == repr(LAMMPS_MAX_XMU)
    for name in ("in.lammps", "data.lmp", "deck.json"):
        assert str(tmp_path / "deck" / name) in out


def test_frictionless_hertz_has_no_tangential_history(tmp_path):
    scene = load_scene(write_scene(tmp_path, scene_text("hertz_mindlin", count=150, friction=0)))
    deck = export_deck(scene, tmp_path / "deck")
    assert "tangential linear_nohistory 0.0 0.0" in deck.text
    assert not deck.frictional and "contacts.dump" not in deck.text


def test_linear_law_is_hooke_exactly(tmp_path):
    """f = 4 pi sigma xi = kn delta with delta = 2 xi: kn = 2 pi sigma; any polydispersity."""
    scene = load_scene(write_scene(tmp_path, scene_text("linear", count=150)))
    deck = export_deck(scene, tmp_path / "deck")
    (coeff,) = [x for x in deck_lines(deck) if x.startswith("pair_coeff")]
    assert coeff.split()[3] == "hooke"
    assert float(coeff.split()[4]) == pytest.approx(2 * math.pi * 9.8e-3, rel=1e-15)
    assert deck.table_error is None


def test_unequal_masses_are_damped_by_langevin_at_zero_temperature(tmp_path):
    """fix viscous has one coefficient per atom type; -gamma m v for every mass is
    Langevin's drag -m v / damp with damp = 1 / gamma, and at T = 0 no random force."""
    text = scene_text("linear", count=150, damping=0.2)
    scene = load_scene(write_scene(tmp_path, text))
    deck = export_deck(scene, tmp_path / "deck")
    (line,) = [x for x in deck_lines(deck) if x.startswith("fix damping")]
    words = line.split()
    assert words[3:6] == ["langevin", "0.0", "0.0"]
    assert float(words[6]) == pytest.approx(1.0 / deck.damping_rate_per_s, rel=1e-15)
    assert deck.damping_rate_per_s == pytest.approx(0.2 / deck.contact_time_s, rel=1e-15)


def test_polydisperse_emulsion_is_refused_in_one_line(tmp_path, capsys):
    path = write_scene(tmp_path, scene_text("emulsion", count=150))
    with pytest.raises(LammpsUnsupported, match=r"\[particles\] polydispersity = 0\.1"):
        export_deck(load_scene(path), tmp_path / "deck")
    assert main(["export-lammps", str(path), "-o", str(tmp_path / "deck")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "allowed: 0" in err


def monodisperse_emulsion(count=150):
    text = scene_text("emulsion", count=count, target_phi=0.75, rate=2e-3)
    return text.replace("polydispersity = 0.1", "polydispersity = 0.0")


def test_monodisperse_emulsion_runs_as_a_table_with_its_error_stated(tmp_path, capsys):
    path = write_scene(tmp_path, monodisperse_emulsion())
    assert main(["export-lammps", str(path), "-o", str(tmp_path / "deck")]) == 0
    out = capsys.readouterr().out
    assert "runs as pair_style table linear 50000" in out and "relative error" in out
    deck = export_deck(load_scene(path), tmp_path / "deck")
    assert "pair_style table linear 50000" in deck.text
    assert "fix integrate all nve" in deck.text.splitlines()
    assert (tmp_path / "deck" / "power.table").exists()
    error = deck.table_error
    # measured 5.9e-7 and 6.6e-9 at max_overlap = 0.2 (the scene's)
    assert error["max_relative_error_xi_ge_1e-3R"] < 1e-6
    assert error["max_relative_error_xi_ge_1e-2R"] < 1e-8
    assert error["max_relative_error_first_interval"] > 0.01  # stated, never hidden
    assert f"{error['max_relative_error_xi_ge_1e-3R']:.2e}" in out


def test_table_error_falls_as_the_square_of_the_grid_step():
    """Linear interpolation: error ~ h^2 f'' / 8 away from contact, so twice the points
    give a quarter of the error at a fixed overlap range."""
    coarse = power_table_error(1e-6, 3.0e2, 1.282, 5000, 0.2)
    fine = power_table_error(1e-6, 3.0e2, 1.282, 10000, 0.2)
    ratio = coarse["max_relative_error_xi_ge_1e-2R"] / fine["max_relative_error_xi_ge_1e-2R"]
    assert ratio == pytest.approx(4.0, rel=0.05)
    # and the grid is the one LAMMPS builds (uniform in r^2)
    r = power_table_grid(1e-6, 5000, 0.2)
    np.testing.assert_allclose(np.diff(r**2), np.diff(r**2)[0], rtol=1e-6)


def test_relaxation_checks_the_scene_tolerances(beads):
    scene, deck = beads
    rx = scene.protocol.relaxation
    text = deck.text
    assert f"fix pressure_window all vector {scene.run.sample_interval_steps}" in text
    assert f"$(v_drift) < {rx.pressure_tolerance!r}" in text
    assert f"$(v_unbalanced_force_ratio) < {rx.unbalanced_force_tolerance!r}" in text
    assert f"variable relax_left equal {deck.n_compress_steps + rx.max_steps}-step" in text
    assert PAPER_LAW_FILE.exists()  # the emulsion tests above read it


def test_ranks_belong_to_the_lammps_engine(tmp_path, capsys):
    path = write_scene(tmp_path, scene_text("hertz_mindlin", count=150))
    assert main(["run", str(path), "-o", str(tmp_path / "o.h5"), "--ranks", "2"]) == 2
    assert "--engine lammps" in capsys.readouterr().err
