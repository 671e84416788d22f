"""Numba kernels of the engine.

They take plain, already validated arrays, do one thing each and are not public API: the
Python modules one level up build and check their inputs.

Numba's on-disk cache checks only the file that defines a cached function, not those of the
kernels it calls and compiles into itself: after an edit of ``forces.py`` the cached
``integrate.advance`` would go on running the old pair loop. The kernels are therefore cached
in a directory named after a digest of all their sources (under ``$NUMBA_CACHE_DIR`` if set,
else ``~/.cache/jamming/numba``), so that any edit or upgrade recompiles them all once.

The OpenMP threading layer is preferred to TBB when both are present (and the user has not
chosen): its static schedule runs chunk c on the same thread every step, so a chunk's
particles stay in one core's cache, measured 4-5 % faster on two cores (``dem bench``).
"""

import hashlib
import os
from pathlib import Path

import numba


def _source_keyed_cache_dir() -> str:
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted(here.glob("*.py")):
        digest.update(path.read_bytes())
    digest.update(numba.__version__.encode())
    root = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("JAMMING_CACHE")
        or os.path.join(
            os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "jamming"
        ),
        "numba",
    )
    return os.path.join(root, f"dem-kernels-{digest.hexdigest()[:16]}")


# Read by numba when each cached kernel is decorated, i.e. when the submodules are imported.
numba.config.CACHE_DIR = _source_keyed_cache_dir()

if not {"NUMBA_THREADING_LAYER", "NUMBA_THREADING_LAYER_PRIORITY"} & set(os.environ):
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
