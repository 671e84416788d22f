"""The bench's tiled packings (``dem bench --n`` up to 10^6): copies in equilibrium."""

import numpy as np
import pytest

from dem import bench, measure
from dem.engine import Engine
from dem.peers.lammps import find_lammps


def test_tiling_picks_the_largest_repeat_of_a_tile_of_at_least_2000():
    assert bench.tiling(10_000) == (10_000, 1)
    assert bench.tiling(128_000) == (2000, 4)
    assert bench.tiling(1_000_000) == (8000, 5)
    with pytest.raises(ValueError, match="--n 100003"):
        bench.tiling(100_003)


def test_a_tiled_frictional_packing_is_the_settled_one_repeated(tmp_path, monkeypatch):
    """Evaluated afresh, the 2 x 2 x 2 copy of a settled Hertz-Mindlin packing has the
    copied forces, torques and springs: a spring mapped to the wrong partner or with the
    wrong sign would change its particles' forces by the spring itself (~1e-1 of F_n)."""
    monkeypatch.setenv("JAMMING_CACHE", str(tmp_path))
    x, rad, box = bench.dense_packing(300)
    law, r, density = bench.bench_law("hertz_mindlin")
    case = bench._settle("hertz_mindlin", law, r, density, x, rad, box, 1, 0.1, tiles=2)
    copy = case["settled"]
    assert copy.n_particles == 2400 and copy.box_length == pytest.approx(2 * box * r)
    engine = Engine(copy.copy(), law, case["dt"], 0.0, case["skin"], 1, compute_forces=True)
    # positions shifted by whole boxes round to a coarser grid: overlaps change by
    # eps L ~ 1e-14 R, forces by ~1e-10 of the largest
    scale = np.abs(copy.force).max()
    assert np.abs(engine.state.force - copy.force).max() < 1e-8 * scale
    assert np.abs(engine.state.torque - copy.torque).max() < 1e-8 * np.abs(copy.torque).max()
    pairs, _ = engine.springs()
    assert len(pairs) == len(copy.spring_pairs) > 0
    network = measure.contact_network(copy.position, copy.radius, copy.box_length, law)
    assert 2 * network.n_contacts / copy.n_particles == pytest.approx(
        case["contacts_per_particle"], rel=1e-12
    )


@pytest.mark.skipif(find_lammps() is None, reason="LAMMPS (lmp) not installed")
def test_bench_against_lammps_interleaves_the_repeats(tmp_path, monkeypatch):
    """Each repeat times our engine and then LAMMPS; the ratio is of the two best runs."""
    monkeypatch.setenv("JAMMING_CACHE", str(tmp_path))
    res = bench.run_bench(300, ("frictionless_hertz",), 50, (1,), lammps=True, repeat=2)
    (entry,) = res["results"]
    peer = entry["lammps"]
    assert len(entry["wall_s_all"]) == len(peer["loop_time_s_all"]) == 2
    assert peer["pair_style"] == "table" and peer["ranks"] == 1
    assert peer["dem_over_lammps"] == pytest.approx(
        entry["particle_steps_per_s"] / peer["particle_steps_per_s"], rel=1e-12
    )
    assert peer["loop_time_s"] == min(peer["loop_time_s_all"])
