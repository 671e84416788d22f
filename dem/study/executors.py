"""Where a study's jobs run: local worker processes, or an existing Dask cluster.

The runner (:mod:`dem.study.runner`) decides which runs to do, where their files go, what a
resumed study still has to run and what goes in the index; an executor only runs the jobs
it is handed and says when they finish. Both executors mirror :mod:`concurrent.futures`:
``submit(fn, spec, label)`` returns a future with ``result()``, ``wait_any(futures)`` returns the
finished ones, and ``slots`` is how many jobs to keep in flight (the runner queues the rest,
earliest series first, so that an interrupted study leaves whole series).

Each executor also hands every job a *guard*, called before each checkpoint is written,
that stops a job whose study is gone: a resumed study may run the same packing, and two
processes writing one run file would tear it.
"""

from __future__ import annotations

import multiprocessing
import os
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..host import cpu_model

# A job whose code raised (a file system that hiccuped under a worker, say) is run again
# up to this many times; it resumes from its last checkpoint, so a retry costs at most one
# checkpoint interval. A worker that is lost is another matter: the scheduler runs its jobs
# elsewhere by itself (dask config distributed.scheduler.allowed-failures, default 3).
RETRIES = 2

# how long the runner waits on the cluster before it looks again for new workers (s)
CLUSTER_POLL_S = 5.0
# how long to try to reach the scheduler before giving up
CONNECT_TIMEOUT = "30s"


class ClusterError(RuntimeError):
    """The Dask cluster cannot be used (dask missing, scheduler unreachable, workers
    running another version of dem)."""


class Superseded(RuntimeError):
    """A job of a study that another invocation of ``dem study`` has taken over."""


@dataclass(frozen=True)
class ParentGuard:
    """Ends a local worker whose study process died (``kill -9`` of the main process
    leaves the workers running): they are its children, so its death changes their parent."""

    study_pid: int

    def __call__(self):
        if os.getppid() != self.study_pid:
            os._exit(1)


@dataclass(frozen=True)
class InvocationGuard:
    """Stops a cluster job once a later ``dem study`` invocation has started on the same
    directory: a Dask worker keeps running the jobs of a client that went away, and the new
    invocation submits the unfinished ones again."""

    token_file: str
    token: str

    def __call__(self):
        try:
            current = Path(self.token_file).read_text()
        except OSError:
            current = None
        if current != self.token:
            raise Superseded(f"{self.token_file}: another dem study invocation took over")


def _spawn_pool(workers, threads_per_worker):
    # children inherit the environment: numba reads its thread count at import
    previous = os.environ.get("NUMBA_NUM_THREADS")
    os.environ["NUMBA_NUM_THREADS"] = str(threads_per_worker)
    try:
        return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    finally:
        if previous is None:
            os.environ.pop("NUMBA_NUM_THREADS")
        else:
            os.environ["NUMBA_NUM_THREADS"] = previous


class ProcessPool:
    """Worker processes on this machine, started with ``spawn`` (numba's OpenMP layer is
    not fork-safe), each with ``cores // workers`` threads.

    Parameters
    ----------
    workers : int
        Number of processes; 0 for one per core.
    """

    def __init__(self, workers=0):
        cores = os.cpu_count() or 1
        self.workers = workers or cores
        self.threads_per_worker = max(1, cores // self.workers)
        self._pool = _spawn_pool(self.workers, self.threads_per_worker)
        self._guard = ParentGuard(os.getpid())

    @property
    def slots(self) -> int:
        return self.workers

    def submit(self, fn, spec, label=""):
        return self._pool.submit(fn, {**spec, "guard": self._guard})

    def wait_any(self, futures):
        return wait(futures, return_when=FIRST_COMPLETED).done

    def close(self):
        self._pool.shutdown(cancel_futures=True)

    def describe(self) -> dict:
        return {
            "executor": "process pool",
            "workers": self.workers,
            "threads_per_worker": self.threads_per_worker,
            "cpu": cpu_model(),
        }


def require_distributed():
    """``dask.distributed``, imported only when a study is sent to a cluster."""
    try:
        import distributed
    except ImportError:
        raise ClusterError(
            "--scheduler needs dask.distributed: pip install 'jamming[cluster]'"
        ) from None
    return distributed


def _worker_version():
    from dem import __version__ as version

    return version


class DaskCluster:
    """The workers of an existing ``dask.distributed`` cluster.

    Every worker must run this version of dem and see the study directory and the study's
    scenes and law files at the same paths as this process (a shared file system).

    Parameters
    ----------
    address : str
        The scheduler, e.g. ``tcp://10.0.0.1:8786``.
    out : Path
        The study directory (absolute); holds the invocation token of the guard.
    """

    def __init__(self, address, out: Path):
        distributed = self._distributed = require_distributed()
        self.address = address
        try:
            self.client = distributed.Client(address, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as err:
            raise ClusterError(f"--scheduler {address}: cannot connect ({err})") from None
        try:
            versions = self.client.run(_worker_version)
        except Exception as err:  # noqa: BLE001 - whatever a worker without dem raises
            self.client.close()
            raise ClusterError(
                f"--scheduler {address}: the workers cannot run dem ({type(err).__name__}: "
                f"{err}); install jamming on every worker"
            ) from None
        other = {w: v for w, v in versions.items() if v != __version__}
        if other:
            self.client.close()
            raise ClusterError(
                f"--scheduler {address}: workers {sorted(other)} run dem "
                f"{sorted(set(other.values()))}, this is dem {__version__}"
            )
        token_file = out / ".invocation"
        token = uuid.uuid4().hex
        token_file.write_text(token)
        self._guard = InvocationGuard(str(token_file), token)

    @property
    def slots(self) -> int:
        # the cluster may grow or shrink while the study runs; never fewer than one job, so
        # that a study started before its workers waits for them
        return max(1, sum(self.client.nthreads().values()))

    def submit(self, fn, spec, label=""):
        # the key names the job on the dashboard; unique, since a study may run a job again
        key = f"{label} {uuid.uuid4().hex[:8]}"
        return self.client.submit(fn, {**spec, "guard": self._guard}, key=key, retries=RETRIES)

    def wait_any(self, futures):
        try:
            return self._distributed.wait(
                futures, timeout=CLUSTER_POLL_S, return_when="FIRST_COMPLETED"
            ).done
        except (TimeoutError, self._distributed.TimeoutError):  # look for workers that joined
            return set()

    def close(self):
        self.client.close()

    def describe(self) -> dict:
        threads = sorted(set(self.client.nthreads().values()))
        return {
            "executor": "dask",
            "scheduler": self.address,
            "workers": len(self.client.nthreads()),
            "threads_per_worker": threads[0] if len(threads) == 1 else str(threads),
            "cpu": f"the Dask cluster at {self.address}",
        }
