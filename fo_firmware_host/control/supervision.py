"""Tension supervision: keep both cables of every loop taut and below the maximum.

A pull-pull loop with pretension ``T0`` driven by one motor carries, for a
differential command ``dT``, the cable tensions ``T0 + dT/2`` and
``T0 - dT/2``. Requiring both to stay in ``[T_floor, T_max]`` bounds the
command symmetrically::

    |dT| <= 2 * min(T0 - T_floor, T_max - T0)

(with the defaults 3 N, 0.5 N, 10 N: |dT| <= 5 N). An axis whose command sits on
that bound for longer than ``max_saturated_s`` in a row is reported
(``saturated_long``); the command is still clipped, never passed through.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import AxisCalibration

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def differential_limit(cal: AxisCalibration) -> FloatArray:
    """Largest |dT| (N) that keeps both cables within [floor, max]."""
    return 2.0 * np.minimum(
        cal.pretension_n - cal.tension_floor_n, cal.tension_max_n - cal.pretension_n
    )


def cable_tensions(dt_n: FloatArray, cal: AxisCalibration) -> tuple[FloatArray, FloatArray]:
    """Tensions (N) of the (+angle, -angle) pulling cables for a differential command."""
    return cal.pretension_n + 0.5 * dt_n, cal.pretension_n - 0.5 * dt_n


class TensionSupervisor:
    """Clips commands to the tension envelope and times how long each axis sits on it."""

    def __init__(self, cal: AxisCalibration, max_saturated_s: float = 0.25) -> None:
        self.limit = differential_limit(cal)
        self._on_bound = self.limit * (1.0 - 1e-9)
        self.max_saturated_s = max_saturated_s
        self.saturated_s = np.zeros_like(self.limit)
        self.saturated = np.zeros(self.limit.shape, dtype=bool)
        self.saturated_long = np.zeros(self.limit.shape, dtype=bool)

    @property
    def lo(self) -> FloatArray:
        """Lower bound on the differential command (N)."""
        return -self.limit

    @property
    def hi(self) -> FloatArray:
        """Upper bound on the differential command (N)."""
        return self.limit

    def apply(self, command_n: FloatArray, dt: float) -> FloatArray:
        """Clip ``command_n`` to the envelope and update the saturation timers."""
        clipped = np.minimum(np.maximum(command_n, -self.limit), self.limit)
        # a command on the bound counts as saturated (the PID clips before us)
        self.saturated = np.abs(clipped) >= self._on_bound
        self.saturated_s = np.where(self.saturated, self.saturated_s + dt, 0.0)
        self.saturated_long = self.saturated_s > self.max_saturated_s
        return clipped
