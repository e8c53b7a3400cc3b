"""Sensorless joint-torque estimation: external bearing torques from the motor currents.

How it works
------------
Per axis, the joint sees the net cable tension ``dT`` the motor pulls (current times
the calibrated N/A, ``axis_model.current_to_tension``), less the sheath friction,
plus the external torque ``tau_ext / r_j``. Quasi-statically (the joints move slowly
under a hand; inertia terms are < 1 % of the signal at 2 Hz)

    tau_ext = -r_j (dT - Fc(v) - b v)

with the calibrated Coulomb ``Fc`` and viscous ``b`` friction, its direction from a
smooth sign of the *setpoint* velocity ``v`` (the motion the loop drives; the measured
one is one AS5040 count per cycle of noise, 6 rad/s, and would flip the friction
term at random). At rest the sheath friction is static and lies anywhere in
``[-Fc-, Fc+]``: the estimate takes the band's centre, so its error there is bounded
by the band (docs/compliance.md shows the figure). ``tare()`` removes the no-contact
bias (the tension the loop holds against stiction at the start pose, averaged over
the cycles since the last tare: the loop hunts at rest).

The measured current is low-passed (``tau_s``) against its ADC noise. Pure:
``update`` takes one cycle's samples and ``dt``; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.friction import FrictionFeedforward

FloatArray = NDArray[np.float64]

JOINT_RADIUS_M = 6e-3
"""Joint pulley radius (the design's 6 mm, docs/plant.md): N of cable tension -> N m."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Filter and friction-model settings of :class:`TorqueEstimator`."""

    tau_s: float = 0.01
    """Low-pass time constant of the measured current (s)."""
    v_smooth: float = 0.02
    """Velocity scale of the friction's smooth sign (rad/s)."""
    friction_scale: float = 1.0
    """Fraction of the calibrated friction taken off (0: none)."""
    bias_track_s: float = 3.0
    """Time constant (s) of :meth:`TorqueEstimator.track`, the bias following the tension
    while nothing touches (0: the tare's bias stays)."""
    joint_radius_m: float = JOINT_RADIUS_M


class TorqueEstimator:
    """Per-cycle estimate of the 24 external bearing torques (N m, +: towards +angle)."""

    def __init__(self, cal: AxisCalibration, config: EstimatorConfig = EstimatorConfig()
                 ) -> None:
        self.cal = cal
        self.config = config
        n = cal.kt_nm_per_a.shape[0]
        self.tension_n = np.zeros(n)
        self.bias_n = np.zeros(n)
        self.torque_nm = np.zeros(n)
        self._started = False
        self._sum_n = np.zeros(n)
        self._count = 0
        self._friction = FrictionFeedforward(cal, config.v_smooth, config.friction_scale)
        self._n_per_a = cal.newton_per_amp  # ``current_to_tension``'s factor, once

    def update(self, current_a: FloatArray, velocity_ref: FloatArray, dt: float) -> FloatArray:
        """Take one cycle's measured currents (A; NaN where none came: the last value
        stays) and the setpoint velocity (rad/s); the torque estimate (N m)."""
        cfg = self.config
        tension = np.asarray(current_a, dtype=np.float64) * self._n_per_a
        if not math.isfinite(float(tension.sum())):  # a board's sample missing: keep its last
            tension = np.where(np.isfinite(tension), tension, self.tension_n)
        if not self._started:
            self.tension_n = tension
            self._started = True
        else:
            k = min(1.0, dt / cfg.tau_s) if dt > 0 else 0.0
            self.tension_n = self.tension_n + k * (tension - self.tension_n)
        self._sum_n += self.tension_n
        self._count += 1
        friction = self._friction(velocity_ref)
        self.torque_nm = -cfg.joint_radius_m * (self.tension_n - self.bias_n - friction)
        return self.torque_nm

    def track(self, dt: float) -> None:
        """Nothing touches this cycle (the caller's judgement: no press over its contact
        threshold): the bias follows the tension, ``bias_track_s``. At rest the loop's
        tensions wander inside the sheath's static band for hundreds of ms after the
        tare (real time: 0.16 N rms of press on some node, 18 % of the cycles over the
        0.25 N contact threshold, measured); tracked at 3 s, 0.11 N and none over. A
        press rising slowly to the threshold loses what the bias followed meanwhile
        (a 0.2 Hz press of 0.6 N: ~0.04 N)."""
        tb = self.config.bias_track_s
        if tb > 0 and dt > 0:
            self.bias_n = self.bias_n + min(1.0, dt / tb) * (self.tension_n - self.bias_n)

    def tare(self, bias_n: FloatArray | None = None) -> None:
        """Take ``bias_n`` (N per axis; default: the mean tension since the last tare or
        the start) as the no-contact bias (call with nothing touching; :mod:`.tare` says
        when the joints rest). At rest the loop hunts inside its dead band and the tension
        moves 0.2-0.4 N rms per axis every 100 ms, so one cycle's value is a poor bias (it
        read as 0.2 N of false press on a node, seen): a mean, never one sample."""
        if bias_n is not None:
            self.bias_n = np.asarray(bias_n, float).copy()
        else:
            self.bias_n = self._sum_n / self._count if self._count else self.tension_n.copy()
        self._sum_n = np.zeros_like(self._sum_n)
        self._count = 0
        self.torque_nm = -self.config.joint_radius_m * (self.tension_n - self.bias_n)


__all__ = ["JOINT_RADIUS_M", "EstimatorConfig", "TorqueEstimator"]
