"""The verdict of a relaxed packing and its row in a study's index table.

Both are computed from the run file alone, so that ``dem analyze`` rebuilds the index of a
study from its run files, whichever engine wrote them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np

from ..protocol import rotational_energy_change
from ..scene import PAPER_DIAMETERS_PER_STEP_PER_M_PER_S

# A relaxation ends steady (the pressure trend and the unbalanced force and torque under
# their tolerances), at zero pressure (below jamming), or with its budget spent: the last
# is *undecided*, whatever its numbers, since near phi_c the approach to either state is
# critically slow (pitfalls). Undecided states are listed and kept out of every fit.
VERDICTS = {
    "steady": "jammed",
    "zero_pressure": "unjammed",
    "budget_exhausted": "undecided",
    "blow-up": "failed",
    "running": "running",
}


def verdict_of(status: str) -> str:
    """``jammed``, ``unjammed``, ``undecided``, ``failed`` or ``running``."""
    return VERDICTS.get(status, "failed")


def _flatten(prefix, value, out):
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else k, v, out)
    elif not isinstance(value, (list, tuple)):
        out[prefix] = value


def packing_row(path) -> dict:
    """The index row of one run file: scene, verdict, drift and measurements (SI units)."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        a = f.attrs
        scene = json.loads(a["scene_json"])
        law = json.loads(a["law_json"])
        summary = json.loads(a["summary_json"])
        ts = f["timeseries"]
        stage = ts["stage"][...]
        steps = ts["step"][...]
        relax_steps = int(steps[-1] - steps[stage == 1][0]) if np.any(stage == 1) else 0
        last = {
            k: float(ts[k][-1])
            for k in (
                "unbalanced_force_ratio",
                "unbalanced_torque_ratio",
                "rotational_kinetic_energy_J",
                "elastic_energy_J",
            )
        }
        window = steps >= steps[-1] - scene["protocol"]["relaxation"]["window_steps"]
        window &= stage == 1
        rotational = ts["rotational_kinetic_energy_J"][...]
        elastic = ts["elastic_energy_J"][...]
        time_step = float(a["time_step_s"])
        fraction = time_step / float(a["contact_time_s"])
        drift = float(a["relaxation_drift"])
        status = str(a["status"])
        series = str(a.get("study_series", ""))
        role = str(a.get("study_role", ""))
    protocol = scene["protocol"]
    rate = protocol["compression_rate_diameter_per_step"]
    diameter = 2.0 * scene["particles"]["radius_mean_m"]
    friction = law.get("friction", 0.0)
    row = {
        "series": series,
        "role": role,
        "law": law["law"],
        "friction": math.inf if friction == "inf" else float(friction),
        "seed": scene["run"]["seed"],
        "n_particles": scene["particles"]["count"],
        "target_phi": protocol["target_phi"],
        "phi": summary["phi"],
        "verdict": verdict_of(status),
        "status": status,
        "relaxation_drift": drift,
        "relaxation_steps": relax_steps,
        "pressure_Pa": summary["pressure_Pa"],
        "coordination_number": summary["coordination_number"],
        "coordination_number_rattlers_removed": summary["coordination_number_rattlers_removed"],
        "n_contacts": summary["n_contacts"],
        "n_floaters": summary["n_floaters"],
        "n_rattlers": summary["n_rattlers"],
        "rattler_min_contacts": summary.get("rattler_min_contacts", 4),
        "participation_number": summary["participation_number"],
        "fraction_plastic_contacts": summary.get("fraction_plastic_contacts", math.nan),
        "unbalanced_force_ratio": last["unbalanced_force_ratio"],
        "unbalanced_torque_ratio": last["unbalanced_torque_ratio"],
        "rotational_energy_fraction": last["rotational_kinetic_energy_J"] / last["elastic_energy_J"]
        if last["elastic_energy_J"] > 0
        else 0.0,
        "rotational_energy_change": rotational_energy_change(rotational[window], elastic[window]),
        "compression_rate_diameter_per_step": rate,
        "compression_rate_diameter_per_contact_time": rate / fraction,
        "compression_speed_m_per_s": rate * diameter / time_step,
        "paper_rate_m_per_s": rate / PAPER_DIAMETERS_PER_STEP_PER_M_PER_S[law["law"]]
        if law["law"] in PAPER_DIAMETERS_PER_STEP_PER_M_PER_S
        else math.nan,
        "run_file": str(path),
    }
    flat = {}
    tables = ("particles", "contact", "protocol", "integrator", "run")
    _flatten("", {k: v for k, v in scene.items() if k in tables}, flat)
    row.update({f"scene.{k}": v for k, v in flat.items()})
    return row
