"""The compress-and-relax protocol: jamming, the steadiness verdict, restarts, blow-ups."""

import math

import h5py
import numpy as np
import pytest

from dem import io, parse_scene
from dem.protocol import BlowUp, Run, relaxation_verdict

from .builders import scene_text


def run_scene(text, path=None):
    run = Run.start(parse_scene(text))
    status = run.execute(writer=(lambda r: io.write_run(path, r)) if path else None, progress=False)
    return run, status


@pytest.mark.parametrize("law", ["emulsion", "linear"])
def test_above_jamming_pressure_holds_below_it_vanishes(law):
    """Fig. 3: above phi_c a steady non-zero pressure, below it the pressure decays to zero."""
    jammed, status = run_scene(scene_text(law, target_phi=0.72, max_overlap=0.2))
    assert status == "steady"
    p = np.asarray(jammed.timeseries["pressure_Pa"])[np.asarray(jammed.timeseries["stage"]) == 1]
    assert p[-1] > 1e-3 * 9.8e-3 / 1e-6 and abs(p[-1] / p[-4] - 1) < 0.01
    assert jammed.summary()["coordination_number"] > 6.0  # above isostatic Z_c = 6

    loose, status = run_scene(scene_text(law, target_phi=0.55))
    assert status == "zero_pressure"
    assert loose.summary()["pressure_Pa"] <= loose.zero_pressure_Pa


def test_verdict_reads_the_trend_not_two_end_points():
    steps = np.arange(0, 10001, 500)
    creeping = 100.0 * (1 - 1e-6 * steps)  # 1 % per window of 1e4 steps
    assert relaxation_verdict(steps, creeping, 10000, 1e-3, 0.0)[0] is None
    assert relaxation_verdict(steps, creeping, 10000, 2e-2, 0.0)[0] == "steady"
    noisy = 100.0 + np.where(steps % 1000 == 0, 1.0, -1.0)  # oscillates, no trend
    verdict, drift = relaxation_verdict(steps, noisy, 10000, 1e-3, 0.0)
    assert verdict == "steady" and drift < 1e-3
    assert relaxation_verdict(steps[:5], creeping[:5], 10000, 1.0, 0.0) == (
        None,
        pytest.approx(math.nan, nan_ok=True),
    )
    assert (
        relaxation_verdict(steps, np.zeros_like(creeping), 10000, 1e-3, 0.0)[0] == "zero_pressure"
    )
    # an unbalanced packing is not steady, however flat its pressure
    assert (
        relaxation_verdict(steps, np.full(steps.size, 5.0), 10000, 1e-3, 0.0, 0.5, 1e-2)[0] is None
    )


@pytest.mark.parametrize(
    "law,method", [("hertz_mindlin", "damped"), ("emulsion", "damped"), ("emulsion", "fire")]
)
def test_resume_after_a_kill_reproduces_the_uninterrupted_run(tmp_path, law, method):
    """pitfalls: a restart must carry forces, spins and every tangential spring; the
    resumed run must match the uninterrupted one bit for bit, friction on (and a FIRE
    relaxation, whose adaptive step restarts at every checkpoint)."""
    text = scene_text(
        law,
        count=80,
        target_phi=0.66 if law == "hertz_mindlin" else 0.72,
        max_steps=4000,
        window=10**6,
        sample=250,
        checkpoint=1000,
        relaxation_extra=f'method = "{method}"',
    )
    whole, _ = run_scene(text, tmp_path / "whole.h5")

    class Killed(Exception):
        pass

    written = []

    def killing_writer(r):
        io.write_run(tmp_path / "killed.h5", r)
        written.append(r.state.step)
        if len(written) == 3:
            raise Killed

    run = Run.start(parse_scene(text))
    with pytest.raises(Killed):
        run.execute(writer=killing_writer, progress=False)
    assert written[-1] > 0
    resumed = io.resume(tmp_path / "killed.h5")
    assert resumed.state.step == written[-1]
    if law == "hertz_mindlin":
        assert len(resumed.state.spring_pairs) > 50
    resumed.execute(writer=lambda r: io.write_run(tmp_path / "killed.h5", r), progress=False)
    with h5py.File(tmp_path / "whole.h5") as a, h5py.File(tmp_path / "killed.h5") as b:
        for name in (
            "position",
            "state/velocity",
            "state/force",
            "timeseries/pressure_Pa",
            "timeseries/step",
        ):
            np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)
        if law == "hertz_mindlin":
            np.testing.assert_array_equal(a["state/spring"][...], b["state/spring"][...])
            np.testing.assert_array_equal(
                a["state/angular_velocity"][...], b["state/angular_velocity"][...]
            )


def test_fire_relaxation_reaches_force_balance_in_fewer_steps_than_damping():
    """FIRE (frictionless laws) relaxes the same compressed packing to an unbalanced force
    ratio near round-off, where the paper's damped dynamics stops at the tolerance."""
    out = {}
    for method in ("damped", "fire"):
        text = scene_text(
            "emulsion",
            count=200,
            target_phi=0.70,
            max_steps=60000,
            window=3000,
            relaxation_extra=f'method = "{method}"',
        )
        run, status = run_scene(text)
        assert status == "steady"
        ts = run.timeseries
        relaxing = np.asarray(ts["stage"]) == 1
        steps = np.asarray(ts["step"])[relaxing]
        out[method] = (steps[-1] - steps[0], ts["unbalanced_force_ratio"][-1], run.summary())
    assert out["fire"][0] < out["damped"][0]
    assert out["fire"][1] < 1e-9 < out["damped"][1]
    # one packing, two minima of its energy landscape: the same pressure to within the
    # spread of minima at this N (measured 4-13 % at N = 500; zero would be suspicious)
    p = {m: out[m][2]["pressure_Pa"] for m in out}
    assert abs(p["fire"] / p["damped"] - 1) < 0.3


def test_fire_relaxation_of_a_frictional_scene_is_refused():
    from dem.scene import SceneError

    text = scene_text("hertz_mindlin", relaxation_extra='method = "fire"')
    with pytest.raises(SceneError, match=r"relaxation\] method.*frictionless law"):
        parse_scene(text)
    with pytest.raises(SceneError, match="must be one of 'damped', 'fire'"):
        parse_scene(scene_text("emulsion", relaxation_extra='method = "cg"'))
    parse_scene(scene_text("hertz_mindlin", friction=0.0, relaxation_extra='method = "fire"'))


def test_blow_up_stops_with_a_diagnosis_and_keeps_the_last_good_state(tmp_path):
    """Compressing far past the overlap the time step was made for trips the detector."""
    text = scene_text("emulsion", target_phi=0.95, rate=2e-3, max_overlap=0.05, sample=100)
    run = Run.start(parse_scene(text))
    with pytest.raises(BlowUp, match=r"exceeds \[integrator\] max_overlap = 0.05") as err:
        run.execute(writer=lambda r: io.write_run(tmp_path / "out.h5", r), progress=False)
    with h5py.File(tmp_path / "out.h5") as f:
        assert f.attrs["status"] == "blow-up"
        assert "kept the last good state" in f.attrs["diagnosis"]
        assert f["timeseries/max_overlap_fraction"][-1] <= 0.05
        assert f["state"].attrs["step"] == err.value.last_good[0].step
    assert io.resume(tmp_path / "out.h5").status == "blow-up"


def test_energy_growth_at_constant_volume_is_a_blow_up():
    """The relaxation detector flags mechanical energy that grows with no work done."""
    run = Run.start(parse_scene(scene_text("linear", target_phi=0.7)))
    row = {
        "stage": 1,
        "kinetic_energy_J": 1.0,
        "elastic_energy_J": 1.0,
        "max_overlap_fraction": 0.01,
    }
    run.state.stage = "relax"
    assert run._check(dict(row, kinetic_energy_J=3.0), row).startswith("mechanical energy grew")
    assert run._check(dict(row, kinetic_energy_J=0.5), row) is None


def test_output_records_scene_law_seed_version_and_units(tmp_path):
    text = scene_text("linear", target_phi=0.7, max_steps=2000)
    run, status = run_scene(text, tmp_path / "out.h5")
    with h5py.File(tmp_path / "out.h5") as f:
        a = f.attrs
        assert a["scene_toml"] == text and a["seed"] == 11 and a["version"]
        assert "4 pi sigma xi" in a["law_json"] and a["status"] == status
        assert (
            f["position"].attrs["unit"] == "m" and f["timeseries/pressure_Pa"].attrs["unit"] == "Pa"
        )
        assert f["contacts/normal_force"].shape[0] == run.summary()["n_contacts"]


def test_sigkill_then_resume_matches_the_uninterrupted_run(tmp_path):
    """A real kill -9 of `dem run`, at whatever moment, loses at most one checkpoint
    interval, and `dem run --resume` then ends exactly where an uninterrupted run ends."""
    import os
    import signal
    import subprocess
    import sys
    import time

    scene = tmp_path / "scene.toml"
    scene.write_text(
        scene_text(
            "hertz_mindlin",
            count=150,
            target_phi=0.66,
            max_steps=30000,
            window=10**6,
            sample=250,
            checkpoint=500,
        )
    )
    cmd = [sys.executable, "-m", "dem.cli", "run", str(scene), "-q"]
    subprocess.run(cmd + ["-o", str(tmp_path / "whole.h5")], check=True, capture_output=True)
    victim = subprocess.Popen(
        cmd + ["-o", str(tmp_path / "killed.h5")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    step = 0
    while time.time() < deadline and victim.poll() is None:
        try:
            with h5py.File(tmp_path / "killed.h5", "r") as f:
                step = int(f["state"].attrs["step"])
        except (OSError, KeyError):
            pass
        if step >= 3000:
            os.kill(victim.pid, signal.SIGKILL)
            break
        time.sleep(0.05)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    with h5py.File(tmp_path / "killed.h5", "r") as f:
        assert f.attrs["status"] == "running" and f["state"].attrs["step"] >= 3000
    subprocess.run(
        [sys.executable, "-m", "dem.cli", "run", "--resume", str(tmp_path / "killed.h5"), "-q"],
        check=True,
        capture_output=True,
    )
    with h5py.File(tmp_path / "whole.h5") as a, h5py.File(tmp_path / "killed.h5") as b:
        assert a.attrs["status"] == b.attrs["status"]
        for name in ("position", "state/velocity", "state/spring", "timeseries/pressure_Pa"):
            np.testing.assert_array_equal(a[name][...], b[name][...], err_msg=name)
