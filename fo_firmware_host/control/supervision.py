"""Tension supervision: keep both cables of every loop taut and below the maximum.

A pull-pull loop with pretension ``T0`` driven by one motor carries, for a
differential command ``dT``, the cable tensions ``T0 + dT/2`` and
``T0 - dT/2``. Requiring both to stay in ``[T_floor, T_max]`` bounds the
command symmetrically::

    |dT| <= 2 * min(T0 - T_floor, T_max - T0)

(with the defaults 3 N, 0.5 N, 10 N: |dT| <= 5 N). An axis whose command sits on
that bound for longer than ``max_saturated_s`` in a row is reported
(``saturated_long``); the command is still clipped, never passed through.

``StuckDetector`` finds a seized motor from what the host already has: tracking
error, its own tension command and the motor encoder (docs/control.md, "Seized
motor"). A free motor follows its command: a change of ``dF`` in the drive
force moves it by at least the cable stretch ``dF / k_loop`` (~7 mrad per N
here) whatever the joint does, held or not (only the gearbox's ~0.2 N of
stiction is absorbed without motion). So per axis, from the last moment the
motor moved (by ``motion_rad``) the detector keeps the range the command
(low-passed over ``command_tau_s``, about the cable mode's response) has
covered since; an axis is **stuck** once, for ``confirm_s`` in a row, the
motor has not moved although that range spans ``min_swing_n`` and the joint
lags its setpoint by more than ``min_error_rad``. (A single reference command
instead of the range misfired: taken while a chattering command was at one
bound, or while the motor still coasted, it "swung" without the drive force
changing.) A user holding a joint, a joint on its stop or a motor in the
backlash gap all move the motor when the command changes, and are not
reported; a command pinned on the envelope since before the seizure is
(``saturated_long``) instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import RAD_PER_COUNT, AxisCalibration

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
        self._neg_limit = -self.limit
        self._on_bound = self.limit * (1.0 - 1e-9)
        self._timing = False  # some saturation timer is running (not all 0)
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
        clipped = np.minimum(np.maximum(command_n, self._neg_limit), self.limit)
        # a command on the bound counts as saturated (the PID clips before us)
        self.saturated = saturated = np.abs(clipped) >= self._on_bound
        if np.count_nonzero(saturated):
            self.saturated_s = np.where(saturated, self.saturated_s + dt, 0.0)
            self.saturated_long = self.saturated_s > self.max_saturated_s
            self._timing = True
        elif self._timing:  # every timer back to 0 (none runs while nothing saturates)
            self.saturated_s = np.zeros_like(self.limit)
            self.saturated_long = saturated
            self._timing = False
        return clipped


@dataclass(frozen=True)
class StuckConfig:
    """Thresholds of the seized-motor detector (joint-referred units)."""

    min_error_rad: float = 4 * RAD_PER_COUNT
    """Tracking error above which a motionless motor is suspect (4 AS5040 counts)."""
    min_swing_n: float = 1.5
    """Command change, since the motor last moved, that a free motor must follow (N)."""
    motion_rad: float = 0.0006
    """Motor motion (joint-referred) that counts as moving (~2 counts of a 3716/rad encoder).
    Small on purpose: a motor coasting to rest must still count as moving."""
    confirm_s: float = 0.1
    """How long the condition must hold in a row."""
    every: int = 4
    """Judge every ``every``-th sample (with the summed interval): a seizure takes
    ``confirm_s``, so 4 ms steps lose nothing and keep the 1 kHz cycle cheap."""
    command_tau_s: float = 0.005
    """Low-pass of the command judged, ~the cable mode's response time: a one-sample
    spike of the command does not move the motor, a sustained change does."""


class StuckDetector:
    """Latches the axes whose motor does not follow the command (see the module doc)."""

    def __init__(self, n_axes: int, config: StuckConfig | None = None) -> None:
        self.config = config or StuckConfig()
        self.stuck = np.zeros(n_axes, dtype=bool)
        """Latched until :meth:`clear`."""
        self.suspect_s = np.zeros(n_axes)
        self._motor_ref: FloatArray | None = None
        self._lo = np.zeros(n_axes)  # the command's range since the motor last moved
        self._command_f = np.zeros(n_axes)
        self._hi = np.zeros(n_axes)
        self._skipped = 0
        self._dt = 0.0

    def due(self, dt: float) -> bool:
        """One sample's true interval: True when this sample is to be judged (every
        ``every``-th: the caller then calls :meth:`judge`, with the intervals summed)."""
        self._dt += dt
        self._skipped += 1
        return self._skipped >= self.config.every

    def judge(self, motor_rad: FloatArray, command_n: FloatArray, error_rad: FloatArray,
              watch: BoolArray) -> BoolArray:
        """The sample :meth:`due` picked: joint-referred motor angle, the command applied,
        setpoint - joint angle; ``watch`` marks the axes to judge (driven, not faulted).
        Returns the latched mask."""
        cfg = self.config
        dt, a = self.take_interval()
        if self._motor_ref is None:
            self._motor_ref = motor_rad.copy()
            self._lo, self._hi = command_n.copy(), command_n.copy()
            self._command_f = command_n.copy()
            return self.stuck
        command_n = self._command_f = self._command_f + a * (command_n - self._command_f)
        moved = (np.abs(motor_rad - self._motor_ref) > cfg.motion_rad) | ~watch
        if np.count_nonzero(moved):
            self._motor_ref = np.where(moved, motor_rad, self._motor_ref)
        self._lo = np.where(moved, command_n, np.minimum(self._lo, command_n))
        self._hi = np.where(moved, command_n, np.maximum(self._hi, command_n))
        suspect = (~moved & (np.abs(error_rad) > cfg.min_error_rad)
                   & (self._hi - self._lo >= cfg.min_swing_n))
        self.suspect_s = np.where(suspect, self.suspect_s + dt, 0.0)
        self.stuck |= self.suspect_s >= cfg.confirm_s
        return self.stuck

    @property
    def referenced(self) -> bool:
        """Whether a first judged sample set the references (else the next one does)."""
        return self._motor_ref is not None

    def take_interval(self) -> tuple[float, float]:
        """The judged sample's summed interval and the command filter's factor for it
        (the counter restarts)."""
        dt, self._dt, self._skipped = self._dt, 0.0, 0
        return dt, 1.0 - np.exp(-dt / self.config.command_tau_s)

    def reset(self) -> None:
        """Forget the references (a restart), not the latched axes."""
        self._motor_ref = None
        self.suspect_s[:] = 0.0
        self._skipped, self._dt = 0, 0.0

    def clear(self, axes: BoolArray | None = None) -> None:
        """Clear latched axes (all by default)."""
        mask = np.ones(self.stuck.shape, dtype=bool) if axes is None else axes
        self.stuck &= ~mask
        self.suspect_s[mask] = 0.0
