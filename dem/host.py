"""The machine a run or bench ran on (recorded beside every rate: ratios depend on the host)."""

from __future__ import annotations

import platform
from pathlib import Path


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo``), printed beside every bench: the same
    bench gave 1.66x LAMMPS on one 2-core host and 1.41x on another of the same kind."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"
