"""`dem export`: extended XYZ and LAMMPS dumps that round-trip exactly, contact lists whose
forces are the engine's."""

import json

import h5py
import numpy as np
import pandas as pd
import pytest

from dem import io, load_scene
from dem.cli import main
from dem.io_formats import (
    CONTACT_COLUMNS,
    FormatError,
    export,
    read_frame,
    read_lammps_dump,
    read_xyz,
)
from dem.protocol import Run

from .builders import GLASS, overlapping_packing, scene_text

READERS = {"xyz": read_xyz, "lammps-dump": read_lammps_dump}
SUFFIX = {"xyz": ".xyz", "lammps-dump": ".dump"}
FRICTION = 0.3


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    """Checkpoints of a short frictional compress-and-relax of 60 glass beads, stopped
    while still moving (budget exhausted), so that velocities, spins and tangential
    springs are all non-zero."""
    where = tmp_path_factory.mktemp("run")
    scene = where / "beads.toml"
    scene.write_text(
        scene_text(
            "hertz_mindlin",
            count=60,
            target_phi=0.66,
            rate=2e-3,
            max_steps=600,
            window=10**6,
            sample=100,
            checkpoint=400,
            seed=5,
            friction=FRICTION,
        )
    )
    run = Run.start(load_scene(scene))
    files = []

    def writer(r):
        files.append(where / f"step_{r.state.step:06d}.h5")
        io.write_run(files[-1], r)

    run.execute(writer=writer, progress=False)
    assert run.status == "budget_exhausted" and len(files) >= 3
    return scene, files


@pytest.fixture(scope="module")
def minimal_packing(tmp_path_factory):
    """A packing file with positions, radii and box only, as another code would write it."""
    x, r, box = overlapping_packing(120, 0.66, 31)
    path = tmp_path_factory.mktemp("packing") / "packing.h5"
    with h5py.File(path, "w") as f:
        f["position"] = x
        f["radius"] = r
        f.attrs["box_length"] = box
    return path


@pytest.mark.parametrize("fmt", ["xyz", "lammps-dump"])
def test_a_run_file_round_trips_exactly_through_the_format(tmp_path, run_files, fmt):
    """Positions, radii, velocities, forces, box, step and time come back as the very
    floats of the run file (17 significant digits), with the scene, law, seed and version
    that made them."""
    scene, files = run_files
    out = tmp_path / f"final{SUFFIX[fmt]}"
    assert main(["export", str(files[-1]), "-o", str(out)]) == 0
    (back,) = READERS[fmt](out)
    with h5py.File(files[-1]) as f:
        np.testing.assert_array_equal(back.position, f["position"][...])
        np.testing.assert_array_equal(back.radius, f["radius"][...])
        np.testing.assert_array_equal(back.velocity, f["state/velocity"][...])
        np.testing.assert_array_equal(back.force, f["state/force"][...])
        assert back.box_length == f.attrs["box_length"]
        assert back.step == f["state"].attrs["step"]
        assert back.time_s == back.step * f.attrs["time_step_s"]
        assert np.any(back.velocity != 0) and np.any(back.force != 0)
        p = back.provenance
        assert p["scene"] == str(scene) and p["law"] == "hertz_mindlin"
        assert p["seed"] == "5" and p["version"] == f.attrs["version"]
        assert p["friction"] == str(FRICTION) and p["source"] == str(files[-1])
        assert p["exported_by"].startswith("dem ")


@pytest.mark.parametrize("fmt", ["xyz", "lammps-dump"])
def test_several_files_make_a_trajectory_in_the_order_given(tmp_path, run_files, fmt):
    """The checkpoints of a run (or a study's path states) become the frames of one file,
    each with its own step, box and provenance."""
    _, files = run_files
    out = tmp_path / f"trajectory{SUFFIX[fmt]}"
    export(files, out)
    frames = READERS[fmt](out)
    assert len(frames) == len(files)
    for path, frame in zip(files, frames):
        expected = read_frame(path)
        assert frame.step == expected.step and frame.box_length == expected.box_length
        np.testing.assert_array_equal(frame.position, expected.position)
        assert frame.provenance["source"] == str(path)
    steps = [f.step for f in frames]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)


@pytest.mark.parametrize("fmt", ["xyz", "lammps-dump"])
def test_a_minimal_packing_file_exports_positions_and_radii_only(tmp_path, minimal_packing, fmt):
    out = tmp_path / f"packing{SUFFIX[fmt]}"
    export([minimal_packing], out)
    (back,) = READERS[fmt](out)
    position, radius, box, _ = io.read_packing(minimal_packing)
    np.testing.assert_array_equal(back.position, position)
    np.testing.assert_array_equal(back.radius, radius)
    assert back.box_length == box and back.velocity is None and back.force is None
    assert back.provenance["scene"] == "none" and back.provenance["seed"] == "none"


def test_the_xyz_file_reads_the_same_in_ase(tmp_path, run_files):
    """ASE's extended XYZ reader, written independently of ours, sees the same periodic
    cube, positions, radii, velocities, forces and provenance."""
    ase_io = pytest.importorskip("ase.io")
    _, files = run_files
    out = tmp_path / "final.xyz"
    export(files, out)
    atoms = ase_io.read(out, format="extxyz", index=":")
    assert len(atoms) == len(files)
    for a, path in zip(atoms, files):
        expected = read_frame(path)
        assert np.all(a.pbc)
        np.testing.assert_array_equal(a.cell.array, expected.box_length * np.eye(3))
        np.testing.assert_array_equal(a.positions, expected.position)
        np.testing.assert_array_equal(a.arrays["radius"], expected.radius)
        np.testing.assert_array_equal(a.arrays["velo"], expected.velocity)
        np.testing.assert_array_equal(a.arrays["force"], expected.force)
        assert a.info["law"] == "hertz_mindlin" and int(a.info["seed"]) == 5
        assert a.info["step"] == expected.step


def test_contact_forces_sum_to_the_engines_force_on_each_particle(tmp_path, run_files):
    """Newton's third law over the contact list: adding F_ij to i and -F_ij to j gives,
    particle by particle, the net force the engine integrated (its own kernel, summed in
    another order); the normal force is Hertz's closed form, the tangential one within the
    Coulomb cone, and the virial of the list is the stored pressure."""
    scene, files = run_files
    out = tmp_path / "contacts.csv"
    assert main(["export", str(files[-1]), "-o", str(out)]) == 0
    table = pd.read_csv(out)
    assert list(table.columns) == list(CONTACT_COLUMNS)
    i, j = table.i.to_numpy(), table.j.to_numpy()
    force = table[["force_x_N", "force_y_N", "force_z_N"]].to_numpy()
    with h5py.File(files[-1]) as f:
        engine_force = f["state/force"][...]
        radius = f["radius"][...]
        box = f.attrs["box_length"]
        pressure = json.loads(f.attrs["summary_json"])["pressure_Pa"]
        np.testing.assert_array_equal(i, f["contacts/i"][...])
        np.testing.assert_array_equal(j, f["contacts/j"][...])
    assert np.all(i < j) and len(table) > 100
    net = np.zeros_like(engine_force)
    np.add.at(net, i, force)
    np.add.at(net, j, -force)
    scale = np.abs(force).max()
    np.testing.assert_allclose(net, engine_force, rtol=0, atol=1e-12 * scale)
    # Hertz, Eq. 1: F_n = (2/3) k_n R^1/2 xi^3/2 with k_n = 4G/(1 - nu)
    k_n = 4 * GLASS["shear_modulus"] / (1 - GLASS["poisson_ratio"])
    xi, r_eff = table.overlap_m.to_numpy(), table.effective_radius_m.to_numpy()
    np.testing.assert_allclose(
        table.normal_force_N, 2 / 3 * k_n * np.sqrt(r_eff) * xi**1.5, rtol=1e-13
    )
    branch = table[["branch_x_m", "branch_y_m", "branch_z_m"]].to_numpy()
    distance = np.linalg.norm(branch, axis=1)
    np.testing.assert_allclose(xi, 0.5 * (radius[i] + radius[j] - distance), rtol=1e-9)
    tangential = table[["tangential_force_x_N", "tangential_force_y_N", "tangential_force_z_N"]]
    ft = np.linalg.norm(tangential.to_numpy(), axis=1)
    assert np.all(ft > 0) and np.all(ft <= FRICTION * table.normal_force_N * (1 + 1e-12))
    np.testing.assert_allclose(
        np.einsum("ka,ka->k", tangential.to_numpy(), branch), 0, atol=1e-9 * scale * distance.max()
    )
    virial = np.einsum("ka,ka->", branch, force) / (3 * box**3)
    assert virial == pytest.approx(pressure, rel=1e-12)
    meta = json.loads(out.with_name("contacts.csv.json").read_text())
    assert meta["scene"] == str(scene) and meta["seed"] == "5"
    assert meta["contact_law"]["friction"] == FRICTION


def test_a_minimal_packing_gets_its_contacts_from_the_scene_given(
    tmp_path, minimal_packing, capsys
):
    """Without stored springs the tangential forces are zero, as for `dem measure`; the
    virial of the list is the pressure `dem measure` prints, and the contacts its count."""
    scene = tmp_path / "glass.toml"
    scene.write_text(scene_text("hertz_mindlin", friction=0.0))
    out = tmp_path / "contacts.csv"
    assert main(["export", str(minimal_packing), "-o", str(out), "--scene", str(scene)]) == 0
    table = pd.read_csv(out)
    assert (table.filter(like="tangential").to_numpy() == 0).all()
    _, _, box, _ = io.read_packing(minimal_packing)
    branch = table[["branch_x_m", "branch_y_m", "branch_z_m"]].to_numpy()
    force = table[["force_x_N", "force_y_N", "force_z_N"]].to_numpy()
    virial = np.einsum("ka,ka->", branch, force) / (3 * box**3)
    capsys.readouterr()
    assert main(["measure", str(minimal_packing), "--scene", str(scene), "--json"]) == 0
    measured = json.loads(capsys.readouterr().out)
    assert virial == pytest.approx(measured["pressure_Pa"], rel=1e-12) and virial > 0
    assert len(table) == measured["n_contacts"]
    meta = json.loads(out.with_name("contacts.csv.json").read_text())
    assert meta["scene"] == str(scene) and meta["seed"] == "none"


def test_format_follows_the_suffix_and_format_overrides_it(tmp_path, run_files):
    _, files = run_files
    out = tmp_path / "state.txt"
    assert main(["export", str(files[-1]), "-o", str(out), "--format", "lammps-dump"]) == 0
    assert out.read_text().startswith("ITEM: UNITS\nsi\n")
    assert len(read_lammps_dump(out)) == 1
    assert main(["export", str(files[-1]), "-o", str(tmp_path / "s.lammpstrj")]) == 0
    assert (tmp_path / "s.lammpstrj.json").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["missing.h5", "-o", "out.xyz"], "missing.h5: cannot open packing file"),
        (["{run}", "-o", "out.txt"], "out.txt: cannot tell the format from the suffix '.txt'"),
        (["{minimal}", "-o", "out.csv"], "{minimal} has no stored scene: give --scene"),
        (["{run}", "{run}", "-o", "out.csv"], "a contact list holds one packing; 2 files given"),
        (["{minimal}", "{run}", "-o", "out.xyz"], "some inputs are minimal packing files"),
        (["{run}", "-o", "nowhere/out.xyz"], "directory nowhere does not exist"),
    ],
)
def test_bad_exports_fail_with_one_line_and_status_2(
    tmp_path, run_files, minimal_packing, capsys, monkeypatch, argv, message
):
    monkeypatch.chdir(tmp_path)
    names = {"run": run_files[1][-1], "minimal": minimal_packing}
    argv = [a.format(**names) for a in argv]
    message = message.format(**names)
    assert main(["export", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("dem export: error: ")
    assert message in err


def test_readers_refuse_files_in_other_units_or_cut_short(tmp_path, run_files):
    _, files = run_files
    dump = tmp_path / "final.dump"
    export(files[-1:], dump)
    text = dump.read_text()
    dump.write_text(text.replace("ITEM: UNITS\nsi\n", "ITEM: UNITS\nlj\n"))
    with pytest.raises(FormatError, match=r"final.dump: ITEM: UNITS is 'lj'"):
        read_lammps_dump(dump)
    dump.write_text(text[: len(text) // 2].rsplit("\n", 3)[0])
    with pytest.raises(FormatError, match=r"final.dump:\d+: frame of 60 atoms is cut short"):
        read_lammps_dump(dump)
    xyz = tmp_path / "final.xyz"
    export(files[-1:], xyz)
    text = xyz.read_text()
    xyz.write_text(text.replace('units="SI:', 'units="metal:'))
    with pytest.raises(FormatError, match=r"final.xyz:2: units='metal"):
        read_xyz(xyz)
    xyz.write_text("\n".join(text.splitlines()[:30]))
    with pytest.raises(FormatError, match=r"final.xyz:1: frame of 60 particles is cut short"):
        read_xyz(xyz)
