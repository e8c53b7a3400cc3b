"""Ground-truth access for tests and benchmarks (never through the wire the host uses).

``Truth(plant)`` reads the true joint angles, the true encoder offsets and directions,
the plant parameters and the plant fault log; ``truth_json(params)`` is the per-axis
ground truth ``fo emulate --truth FILE`` writes at start (``write_truth_json`` writes
it atomically). When the virtual fingertip was used, the file is written again at exit
with a ``"finger"`` section: its recorded track (``Fingertip.track_json``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil_mock.plant import FaultEvent, Plant
from hil_mock.plant_params import PlantParams

TRUTH_VERSION = 1

__all__ = ["TRUTH_VERSION", "FaultEvent", "Truth", "truth_json", "write_truth_json"]


def _breakaway(params: PlantParams, static: bool) -> NDArray[np.float64]:
    s = -np.log1p(-params.friction_frac) * (params.stiction_ratio if static else 1.0)
    return np.asarray(2.0 * params.pretension * np.tanh(s), dtype=np.float64)


def truth_json(params: PlantParams) -> dict[str, Any]:
    """Per-axis ground truth as a JSON-ready dict (summary keys first, then every field)."""
    tension_per_A = params.kt * params.gear_ratio / params.capstan_radius
    brk_s = _breakaway(params, static=True)
    brk_k = _breakaway(params, static=False)
    axes: list[dict[str, Any]] = []
    for a in range(params.n_axes):
        entry: dict[str, Any] = {
            "axis": a,
            "zero_offset_counts": float(params.enc_offset[a]),
            "direction": int(params.enc_direction[a]),
            "backlash_deg": math.degrees(float(params.backlash[a])),
            "friction_frac": float(params.friction_frac[a]),
            "stiction_ratio": float(params.stiction_ratio[a]),
            "breakaway_tension_N": float(brk_s[a]),
            "sliding_tension_N": float(brk_k[a]),
            "pretension_N": float(params.pretension[a]),
            "tension_per_A_N": float(tension_per_A[a]),
            "joint_stiffness_Nm_per_rad": float(
                2.0 * params.cable_stiffness[a] * params.joint_radius[a] ** 2
            ),
            "params": params.axis_dict(a),
        }
        axes.append(entry)
    return {
        "version": TRUTH_VERSION,
        "n_axes": params.n_axes,
        "axes": axes,
    }


def write_truth_json(path: str | Path, params: PlantParams,
                     finger: dict[str, Any] | None = None) -> None:
    """Write ``truth_json(params)`` (plus the fingertip's track as ``"finger"``, if given)
    to ``path`` atomically (write, fsync, rename)."""
    target = Path(path)
    doc = truth_json(params)
    if finger is not None:
        doc["finger"] = finger
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=1, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class Truth:
    """Read-only view of a running plant's ground truth, plus its fault log."""

    def __init__(self, plant: Plant) -> None:
        self._plant = plant
        self._listeners: list[Callable[[FaultEvent], None]] = []
        previous = plant.on_fault

        def forward(event: FaultEvent) -> None:
            if previous is not None:
                previous(event)
            for listener in self._listeners:
                listener(event)

        plant.on_fault = forward

    @property
    def params(self) -> PlantParams:
        """The plant's true parameters."""
        return self._plant.params

    @property
    def t(self) -> float:
        """Simulated time of the plant [s]."""
        return self._plant.t

    def joint_angles(self) -> NDArray[np.float64]:
        """True joint angles [rad]."""
        return self._plant.joint_angle

    def motor_angles(self) -> NDArray[np.float64]:
        """True motor shaft angles [rad]."""
        return self._plant.motor_angle

    def offsets_counts(self) -> NDArray[np.float64]:
        """True AS5040 zero offsets [counts read at joint angle 0]."""
        return self._plant.params.enc_offset.copy()

    def directions(self) -> NDArray[np.int64]:
        """True AS5040 directions (+1/-1)."""
        return self._plant.params.enc_direction.astype(np.int64)

    def net_tension(self) -> NDArray[np.float64]:
        """True net cable tension at the drums [N]."""
        return self._plant.net_tension()

    def fault_log(self) -> list[FaultEvent]:
        """Every plant fault injected so far, in order."""
        return list(self._plant.fault_log)

    def on_fault(self, listener: Callable[[FaultEvent], None]) -> None:
        """Call ``listener`` for each plant fault from now on (the fault log hook)."""
        self._listeners.append(listener)

    def to_json(self) -> dict[str, Any]:
        """``truth_json`` of the plant's parameters."""
        return truth_json(self._plant.params)
