"""Backlash compensation: the cable loop's lost motion on reversal.

Model: the joint-referred motor angle ``qm`` and the joint angle ``q`` differ
by the loop deflection ``delta = qm - q``. Inside ``|delta| < b/2`` (``b`` the
full lost motion) the loop transmits nothing; the motor must cross the gap
before a reversed force reaches the joint, and the joint loop loses authority
for that time.

Two compensations, both smooth (no sign functions of noisy signals, no steps):

1. **Inverse dead zone on the motor side** (motor encoder available). The side
   the loop should bear on is the smooth sign of the force the controller
   demands, ``sigma = tanh(u / u_smooth)``. While the motor has not yet
   reached that side of the gap, an extra force drives it across::

       gap  = clip(b/2 - sigma_sgn * delta, 0, b)     how far from the bearing side
       u_bl = k_gap * sigma * gap

   Once the loop bears (``delta`` beyond ``b/2`` on the demanded side, as it is
   whenever it transmits load) ``gap = 0`` and the term vanishes, so it cannot
   fight the joint loop. At rest the demanded force is small, ``|sigma|`` is
   small and the term with it: nothing to chatter.

2. **Model-based pre-load on direction change** (no motor encoder). The
   setpoint velocity's smooth sign ``s = tanh(v / v_smooth)`` is compared with
   a first-order lagged copy of itself; their difference is a smooth pulse on
   each reversal (zero at rest and in steady motion)::

       u_bl = preload_n * (s - s_lag)       s_lag' = (s - s_lag) / tau  (exact for any dt)

   ``preload_n * 2 * tau`` is the impulse that carries the motor across the
   gap (size it from ``b`` and the reflected motor inertia).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BacklashParams:
    """Tuning of the compensation (scalars or per-axis arrays)."""

    k_gap_n_per_rad: FloatArray | float = 0.0
    """Gain of the gap-crossing force (N per rad of gap still to cross)."""
    u_smooth_n: FloatArray | float = 0.2
    """Force scale of the smooth demanded-direction sign (N)."""
    preload_n: FloatArray | float = 0.0
    """Height of the reversal pulse when no motor encoder is used (N)."""
    preload_tau_s: FloatArray | float = 0.01
    """Decay time of the reversal pulse (s)."""
    v_smooth: FloatArray | float = 0.02
    """Velocity scale of the smooth setpoint-direction sign (rad/s)."""


class BacklashCompensator:
    """Extra force (N) per axis that takes up the cable loop's lost motion."""

    def __init__(self, backlash_rad: FloatArray, params: BacklashParams) -> None:
        self.half = 0.5 * np.asarray(backlash_rad, dtype=np.float64)
        self.full = 2.0 * self.half
        self.params = params
        self.s_lag = np.zeros_like(self.half)
        self._dt = -1.0
        self._a: FloatArray | float = 0.0
        #: a pre-load is set: the reversal pulse's lag is tracked on every cycle (without
        #: one the pulse adds 0 N, and the motor path does not use it: not computed there)
        self._preload_on = bool(np.any(params.preload_n))

    def update(
        self,
        demand_n: FloatArray,
        joint_rad: FloatArray,
        motor_rad: FloatArray | None,
        setpoint_vel: FloatArray,
        dt: float,
    ) -> FloatArray:
        """Compensation force for this cycle.

        ``demand_n`` is the force the joint loop wants (feed-forward plus the
        last PID output); ``motor_rad`` the joint-referred motor angle, or
        ``None`` to use the pre-load instead.
        """
        p = self.params
        if motor_rad is not None and not self._preload_on:
            return self._take_up(demand_n, joint_rad, motor_rad)
        s = np.tanh(np.asarray(setpoint_vel) / p.v_smooth)
        if dt != self._dt:  # exact for any dt; cached, dt rarely changes
            self._dt = dt
            self._a = 1.0 - np.exp(-dt / np.asarray(p.preload_tau_s))
        a = self._a
        pulse = s - self.s_lag
        self.s_lag = self.s_lag + a * pulse
        if motor_rad is None:
            return p.preload_n * pulse
        return self._take_up(demand_n, joint_rad, motor_rad)

    def _take_up(self, demand_n: FloatArray, joint_rad: FloatArray, motor_rad: FloatArray
                 ) -> FloatArray:
        """The inverse dead zone's gap-crossing force (motor encoder available)."""
        p = self.params
        sigma = np.tanh(np.asarray(demand_n) / p.u_smooth_n)
        delta = motor_rad - joint_rad
        # clip(half - sign(sigma) * delta, 0, 2 half); minimum/maximum: np.clip costs more
        toward = delta * np.copysign(1.0, sigma)
        gap = np.minimum(np.maximum(self.half - toward, 0.0), self.full)
        return p.k_gap_n_per_rad * sigma * gap
