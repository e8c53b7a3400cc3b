"""Friction feed-forward: Coulomb + viscous, direction dependent, smooth through zero.

From the *setpoint* velocity (never the measured one: feeding measured
velocity back through a sign function is what makes friction compensation
chatter), per axis::

    s     = tanh(v / v_smooth)                        smooth sign, s(0) = 0
    Fc    = Fc+ * (1 + s) / 2 + Fc- * (1 - s) / 2     direction-dependent Coulomb
    u_ff  = Fc * s + (b+ if v > 0 else b-) * v

``u_ff`` is in N of differential cable tension (see ``axis_model``). It is
continuous in ``v`` (zero at rest) and its slope at zero is ``Fc / v_smooth``:
``v_smooth`` trades compensation near reversal against sensitivity to a
noisy or jittery setpoint.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import AxisCalibration

FloatArray = NDArray[np.float64]


def smooth_sign(v: FloatArray, v_smooth: FloatArray | float) -> FloatArray:
    """tanh(v / v_smooth): -1..1, zero and smooth at v = 0."""
    return np.tanh(np.asarray(v) / v_smooth)


class FrictionFeedforward:
    """:func:`friction_feedforward` for one calibration, its per-axis constants computed
    once (the controller calls it every cycle; the same products, so the same bits)."""

    def __init__(self, cal: AxisCalibration, v_smooth: FloatArray | float = 0.02,
                 scale: FloatArray | float = 1.0) -> None:
        self.v_smooth = v_smooth
        self.scale = scale
        self._unit = np.isscalar(scale) and scale == 1.0  # 1.0 * x is x: skip the product
        # halves of the Coulomb sum and difference: 0.5 * (a + s b) == 0.5 a + s (0.5 b) bit
        # for bit (scaling by a power of two is exact), one numpy call fewer per cycle
        self._c_mean = 0.5 * (cal.coulomb_pos_n + cal.coulomb_neg_n)
        self._c_half_diff = 0.5 * (cal.coulomb_pos_n - cal.coulomb_neg_n)
        self._b_pos = cal.viscous_pos_n_s_per_rad
        self._b_neg = cal.viscous_neg_n_s_per_rad

    def __call__(self, velocity: FloatArray) -> FloatArray:
        """Feed-forward (N) cancelling the friction expected at ``velocity`` (rad/s)."""
        v = np.asarray(velocity, dtype=np.float64)
        s = smooth_sign(v, self.v_smooth)
        fc = self._c_mean + s * self._c_half_diff
        b = np.where(v > 0.0, self._b_pos, self._b_neg)
        u = fc * s + b * v
        return u if self._unit else self.scale * u


def friction_feedforward(
    velocity: FloatArray,
    cal: AxisCalibration,
    v_smooth: FloatArray | float = 0.02,
    scale: FloatArray | float = 1.0,
) -> FloatArray:
    """Feed-forward (N) cancelling the friction expected at ``velocity`` (rad/s)."""
    return FrictionFeedforward(cal, v_smooth, scale)(velocity)


def stall_compensation(
    error: FloatArray,
    setpoint_vel: FloatArray,
    cal: AxisCalibration,
    kp: FloatArray | float,
    *,
    e_lo: float,
    e_hi: float,
    v_rest: float,
    scale: float = 1.0,
) -> FloatArray:
    """Coulomb friction (N) pushed towards the error while the setpoint is at rest.

    A low-gain loop stalls where ``kp * e`` meets the Coulomb force, many counts short
    (classic CAN: kp 30 N/rad against 1..3 N is 5..17 counts); this term carries it to
    the last counts: it tops ``kp * e`` up to ``scale * Fc(sign e) * ramp(|e|; e_lo..e_hi)``
    towards the error (0 below ``e_lo``, where the integrator finishes, so no stick-slip
    from a sign flip at the setpoint; nothing where ``kp * e`` is already larger, so no
    extra drive in a fast approach), faded out as ``1 - |v_ref| / v_rest`` while the
    setpoint moves (the velocity feed-forward covers that). ``error`` in rad,
    velocities in rad/s.
    """
    e = np.asarray(error, dtype=np.float64)
    fc = np.where(e > 0.0, cal.coulomb_pos_n, cal.coulomb_neg_n)
    ramp = np.clip((np.abs(e) - e_lo) / (e_hi - e_lo), 0.0, 1.0)
    rest = np.maximum(0.0, 1.0 - np.abs(setpoint_vel) / v_rest)
    push = np.maximum(0.0, scale * fc * ramp - np.abs(kp * e))
    return np.sign(e) * push * rest
