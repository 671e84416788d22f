"""`dem study --scheduler`: a Dask cluster runs the same study as the local process pool."""

import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest

from dem.cli import main
from dem.study import executors
from dem.study.runner import run_study
from dem.study.studyfile import load_study

from .builders import tiny_study

try:
    import distributed
except ImportError:  # CI installs the test extra, which has it: there the test must run
    if os.environ.get("CI"):
        raise
    pytest.skip(
        "dask.distributed is not installed (pip install -e '.[test]')", allow_module_level=True
    )


def _table(frame: pd.DataFrame, out: Path) -> pd.DataFrame:
    """The index with run files relative to the study directory, in a fixed row order
    (rows are appended as jobs finish, which depends on the workers)."""
    frame = frame.copy()
    frame["run_file"] = [str(Path(p).relative_to(out)) for p in frame.run_file]
    return frame.sort_values(["series", "target_phi"]).reset_index(drop=True)


def _assert_same_run_file(a_path, b_path):
    """Every dataset and every attribute equal, bit for bit, except the creation time."""
    with h5py.File(a_path) as a, h5py.File(b_path) as b:
        names_a, names_b = [], []
        a.visit(names_a.append)
        b.visit(names_b.append)
        assert names_a == names_b, a_path
        for obj_a, obj_b in [(a, b)] + [(a[n], b[n]) for n in names_a]:
            attrs_a = {k: v for k, v in obj_a.attrs.items() if k != "created"}
            attrs_b = {k: v for k, v in obj_b.attrs.items() if k != "created"}
            assert attrs_a.keys() == attrs_b.keys(), f"{a_path}:{obj_a.name}"
            for k in attrs_a:
                np.testing.assert_array_equal(
                    attrs_a[k], attrs_b[k], err_msg=f"{a_path}:{obj_a.name} {k}"
                )
            if isinstance(obj_a, h5py.Dataset):
                assert obj_a.dtype == obj_b.dtype, f"{a_path}:{obj_a.name}"
                np.testing.assert_array_equal(obj_a[...], obj_b[...], err_msg=obj_a.name)


def _kill_a_busy_worker(client, out, killed, deadline_s=120):
    """SIGKILL the process of a worker while it relaxes a packing whose run file holds a
    checkpoint, so that the retry resumes it from there; ``killed`` gets the job's key."""
    deadline = time.time() + deadline_s
    while time.time() < deadline:
        checkpointed = [float(p.stem[len("phi_") :]) for p in out.rglob("phi_*.h5")]
        for worker, keys in client.processing().items():
            # job keys are the runner's labels, "SERIES phi=0.63000 <id>"
            running = [
                k
                for k in keys
                if "phi=" in k
                and any(
                    abs(float(k.split("phi=")[1].split()[0]) - phi) < 1e-5 for phi in checkpointed
                )
            ]
            if running:
                pid = client.run(os.getpid, workers=[worker])[worker]
                os.kill(pid, signal.SIGKILL)
                killed.extend(running)
                return
        time.sleep(0.02)


def test_a_dask_cluster_gives_the_process_pools_index_and_run_files(tmp_path):
    """Two Dask worker processes, one of them killed mid-study, give the index table of a
    local run and bit-identical run files (datasets and attributes compared, since the
    files differ in their creation time); run again, the study runs nothing anew."""
    study = load_study(tiny_study(tmp_path))
    local_dir, dask_dir = tmp_path / "local", tmp_path / "dask"
    local = run_study(study, local_dir, workers=1, progress=False)
    with (
        distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.CRITICAL,
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        killed = []
        killer = threading.Thread(target=_kill_a_busy_worker, args=(client, dask_dir, killed))
        killer.start()
        remote = run_study(study, dask_dir, progress=False, scheduler=cluster.scheduler_address)
        killer.join()
        assert killed, "no worker was lost while it ran a packing: the retry went untested"
        info = json.loads((dask_dir / "study_info.json").read_text())
        assert info["executor"] == "dask" and info["workers"] == 2

        assert len(local["index"]) >= 8
        pd.testing.assert_frame_equal(
            _table(remote["index"], dask_dir), _table(local["index"], local_dir)
        )
        pd.testing.assert_frame_equal(remote["series"], local["series"])
        on_disk = pd.read_csv(dask_dir / "index.csv")
        pd.testing.assert_frame_equal(
            _table(on_disk, dask_dir), _table(pd.read_csv(local_dir / "index.csv"), local_dir)
        )
        files = sorted(p.relative_to(local_dir) for p in local_dir.rglob("*.h5"))
        assert files == sorted(p.relative_to(dask_dir) for p in dask_dir.rglob("*.h5"))
        for name in files:
            _assert_same_run_file(local_dir / name, dask_dir / name)

        written = {p: p.stat().st_mtime_ns for p in dask_dir.rglob("*.h5")}
        again = run_study(study, dask_dir, progress=False, scheduler=cluster.scheduler_address)
        assert {p: p.stat().st_mtime_ns for p in dask_dir.rglob("*.h5")} == written
        pd.testing.assert_frame_equal(
            _table(again["index"], dask_dir), _table(local["index"], local_dir)
        )


def test_scheduler_without_dask_or_with_workers_is_refused_in_one_line(
    tmp_path, capsys, monkeypatch
):
    study = str(tiny_study(tmp_path))
    out = str(tmp_path / "out")
    argv = ["study", study, "-o", out, "--scheduler", "tcp://127.0.0.1:9"]
    assert main(argv + ["--workers", "2"]) == 2
    assert "--workers sizes the local process pool" in capsys.readouterr().err
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)  # as if not installed
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--scheduler needs dask.distributed: pip install 'jamming[cluster]'" in err


def test_an_unreachable_scheduler_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", "1s")
    argv = ["study", str(tiny_study(tmp_path)), "-o", str(tmp_path / "out")]
    assert main(argv + ["--scheduler", "tcp://127.0.0.1:9", "-q"]) == 2
    errors = [e for e in capsys.readouterr().err.splitlines() if "error" in e]
    assert len(errors) == 1
    assert errors[0].startswith("dem study: error: --scheduler tcp://127.0.0.1:9: cannot connect")
