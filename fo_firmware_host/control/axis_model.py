"""Axis model: per-axis calibration, sensor and drive unit conversions, sample gating.

Units, in one place (every other control module works in these):

- joint angle ``rad``, joint velocity ``rad/s``;
- control effort ``N``: the *differential* cable tension of the pull-pull loop,
  ``dT = T_pull - T_release`` (positive drives the joint towards +angle);
- motor current ``A``: what the board takes as its per-axis setpoint.

Drive conversion (the only place it lives)::

    dT [N] = I [A] * kt [N*m/A] * gear_ratio / capstan_radius [m]
    I  [A] = dT [N] * capstan_radius / (kt * gear_ratio)

AS5040 counts (10 bit, 1 count = 2*pi/1024 rad = 0.3516 deg) map to joint
radians around the axis' zero offset with the 0/1023 wrap folded to
``[-512, 512)`` counts, i.e. the joint may sit anywhere within half a turn of
its zero. ``direction`` (+1/-1) is the sign between encoder and joint angle.
The motor encoder reports signed, unwrapped counts; ``motor_counts_per_rad``
is counts per joint radian (motor encoder resolution times the gear and
capstan/joint pulley ratio, signed).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import partial

import numpy as np
from numpy.typing import NDArray

N_AXES = 24
AS5040_COUNTS = 1024
RAD_PER_COUNT = 2.0 * np.pi / AS5040_COUNTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def _full(value: float) -> FloatArray:
    return np.full(N_AXES, value, dtype=np.float64)


@dataclass
class AxisCalibration:
    """Per-axis calibration, one array of ``N_AXES`` per field.

    Defaults are the nominal design (16 mm DC motor, k_t 10 mN m/A, 19:1 gear,
    10 mm drum, 6 mm joint pulley, 2048 cpr motor encoder, 3 N pretension:
    the class values of ``hil_mock/data/default_plant.toml``); friction and
    backlash default to 0 (uncompensated) until calibrated.

    The calibration tool writes a file that fills these; ``validated()`` checks
    shapes and ranges.
    """

    zero_offset_counts: FloatArray = field(default_factory=partial(_full, 512.0))
    """Raw AS5040 angle (counts, fractional, 0 <= x < 1024) at joint angle 0."""
    direction: FloatArray = field(default_factory=partial(_full, 1.0))
    """+1 or -1: sign from encoder counts to joint angle."""
    motor_counts_per_rad: FloatArray = field(
        default_factory=partial(_full, 2048.0 / (2.0 * np.pi) * 19.0 * 0.006 / 0.010)
    )
    """Motor encoder counts per joint radian (cpr/2pi * gear * r_joint/r_drum, signed)."""
    motor_zero_counts: FloatArray = field(default_factory=partial(_full, 0.0))
    """Motor encoder count at joint angle 0 with the cable loop centred in its backlash."""
    backlash_rad: FloatArray = field(default_factory=partial(_full, 0.0))
    """Full lost motion of the cable loop on reversal, joint-referred (rad)."""
    coulomb_pos_n: FloatArray = field(default_factory=partial(_full, 0.0))
    """Coulomb (sheath) friction moving towards +angle (N of differential tension)."""
    coulomb_neg_n: FloatArray = field(default_factory=partial(_full, 0.0))
    """Coulomb friction moving towards -angle (N, given as a positive magnitude)."""
    viscous_pos_n_s_per_rad: FloatArray = field(default_factory=partial(_full, 0.0))
    """Viscous friction moving towards +angle (N per rad/s)."""
    viscous_neg_n_s_per_rad: FloatArray = field(default_factory=partial(_full, 0.0))
    """Viscous friction moving towards -angle (N per rad/s)."""
    inertia_n_s2_per_rad: FloatArray = field(default_factory=partial(_full, 0.0))
    """Joint-referred inertia incl. reflected motor inertia (N per rad/s^2), for feed-forward."""
    kt_nm_per_a: FloatArray = field(default_factory=partial(_full, 0.010))
    """Motor torque constant (N*m/A)."""
    gear_ratio: FloatArray = field(default_factory=partial(_full, 19.0))
    """Gearbox ratio (motor turns per capstan turn)."""
    capstan_radius_m: FloatArray = field(default_factory=partial(_full, 0.010))
    """Radius of the motor-side capstan the cable loop wraps (m)."""
    pretension_n: FloatArray = field(default_factory=partial(_full, 3.0))
    """Pretension of the loop at rest (N, each cable)."""
    tension_floor_n: FloatArray = field(default_factory=partial(_full, 0.5))
    """Minimum tension either cable may carry (keeps both taut)."""
    tension_max_n: FloatArray = field(default_factory=partial(_full, 10.0))
    """Maximum tension either cable may carry (the paper's 10 N counterforce)."""
    joint_limit_rad: FloatArray = field(default_factory=partial(_full, 0.436))
    """Symmetric joint range |q| <= limit (docs/kinematics.md)."""

    def validated(self) -> AxisCalibration:
        """Return self after checking every field's shape and the physical ranges."""
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, np.ndarray) or value.shape != (N_AXES,):
                raise ValueError(f"calibration field {f.name}: expected an array of {N_AXES}")
        if np.any((self.zero_offset_counts < 0) | (self.zero_offset_counts >= AS5040_COUNTS)):
            raise ValueError("calibration zero_offset_counts: outside 0..1023")
        if np.any(np.abs(self.direction) != 1.0):
            raise ValueError("calibration direction: must be +1 or -1")
        if np.any(self.tension_floor_n < 0) or np.any(self.tension_floor_n >= self.pretension_n):
            raise ValueError("calibration tension_floor_n: must be in [0, pretension)")
        if np.any(self.tension_max_n <= self.pretension_n):
            raise ValueError("calibration tension_max_n: must exceed pretension")
        if np.any(self.kt_nm_per_a <= 0) or np.any(self.capstan_radius_m <= 0):
            raise ValueError("calibration kt/capstan radius: must be positive")
        return self

    @property
    def newton_per_amp(self) -> FloatArray:
        """Differential tension per amp of motor current (N/A)."""
        return self.kt_nm_per_a * self.gear_ratio / self.capstan_radius_m


def tension_to_current(tension_n: FloatArray, cal: AxisCalibration) -> FloatArray:
    """Differential cable tension (N) -> motor current setpoint (A)."""
    return tension_n / cal.newton_per_amp


def current_to_tension(current_a: FloatArray, cal: AxisCalibration) -> FloatArray:
    """Motor current (A) -> differential cable tension (N)."""
    return current_a * cal.newton_per_amp


def counts_to_rad(counts: NDArray[np.integer] | FloatArray, cal: AxisCalibration) -> FloatArray:
    """AS5040 counts (0..1023) -> joint angle (rad) at the centre of the count's bin.

    The chip truncates: count ``c`` covers raw angles ``[c, c + 1)``, so its best
    estimate is ``c + 0.5``; the wrap is folded to within half a turn of the zero.
    """
    delta = (np.asarray(counts) + (0.5 + 512.0) - cal.zero_offset_counts) % 1024.0 - 512.0
    return cal.direction * delta * RAD_PER_COUNT


def rad_to_counts(angle_rad: FloatArray, cal: AxisCalibration) -> IntArray:
    """Joint angle (rad) -> the AS5040 count the chip reads there (0..1023)."""
    raw = cal.zero_offset_counts + cal.direction * np.asarray(angle_rad) / RAD_PER_COUNT
    return np.floor(raw).astype(np.int64) % AS5040_COUNTS


def motor_counts_to_rad(
    motor_counts: NDArray[np.integer] | FloatArray, cal: AxisCalibration
) -> FloatArray:
    """Motor encoder counts (unwrapped) -> joint-referred motor angle (rad)."""
    # integer counts: the subtraction converts them to float64 itself (no extra pass)
    return (np.asarray(motor_counts) - cal.motor_zero_counts) / cal.motor_counts_per_rad


class SampleGate:
    """Judges each cycle's joint samples: holds the last valid one, faults after a run.

    An invalid sample (the AS5040 verdict is passed in as a boolean mask)
    *freezes* its axis: the angle is held at the last valid value and the
    controller must not integrate on it. ``max_invalid`` invalid samples in a
    row *fault* the axis; the fault latches until :meth:`clear`.
    """

    def __init__(self, max_invalid: int = 5, n_axes: int = N_AXES) -> None:
        self.max_invalid = max_invalid
        self.held = np.zeros(n_axes)
        self.has_sample = np.zeros(n_axes, dtype=bool)
        self.invalid_run = np.zeros(n_axes, dtype=np.int64)
        self.faulted = np.zeros(n_axes, dtype=bool)
        self._any_run = False
        self._all_sampled = False
        self._none = np.zeros(n_axes, dtype=bool)
        self._none.flags.writeable = False
        self.all_valid = False
        """The last :meth:`update` had every sample valid (its ``frozen`` was all False)."""

    def update(self, angle_rad: FloatArray, valid: BoolArray) -> tuple[FloatArray, BoolArray]:
        """Return ``(angle, frozen)``: the angle to use, and which axes are frozen this cycle
        (a read-only array)."""
        valid = np.asarray(valid, dtype=bool)
        # the common case: a handful of numpy calls fewer (count_nonzero ~0.5 us, all() ~2.5)
        self.all_valid = np.count_nonzero(valid) == valid.size
        if self.all_valid:
            return self.take_all(np.array(angle_rad, dtype=np.float64)), self._none
        # a new array each cycle (never mutated): what we return stays what it was
        self.held = np.where(valid, angle_rad, self.held)
        self.has_sample |= valid
        self.invalid_run = np.where(valid, 0, self.invalid_run + 1)
        self._any_run = True
        self.faulted |= self.invalid_run >= self.max_invalid
        return self.held, ~valid

    def take_all(self, angle_rad: FloatArray) -> FloatArray:
        """:meth:`update` of a cycle whose samples are all valid: the angle, a new float64
        array the caller made (kept as the held angle, returned)."""
        self.all_valid = True
        self.held = angle_rad
        if self._any_run:
            self.invalid_run[:] = 0
            self._any_run = False
        if not self._all_sampled:
            self.has_sample[:] = True
            self._all_sampled = True
        return self.held

    def clear(self, axes: BoolArray | None = None) -> None:
        """Clear latched faults (all axes, or where ``axes`` is True)."""
        mask = np.ones_like(self.faulted) if axes is None else np.asarray(axes, dtype=bool)
        self.faulted &= ~mask
        self.invalid_run[mask] = 0
