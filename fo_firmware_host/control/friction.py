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


def friction_feedforward(
    velocity: FloatArray,
    cal: AxisCalibration,
    v_smooth: FloatArray | float = 0.02,
    scale: FloatArray | float = 1.0,
) -> FloatArray:
    """Feed-forward (N) cancelling the friction expected at ``velocity`` (rad/s)."""
    v = np.asarray(velocity, dtype=np.float64)
    s = smooth_sign(v, v_smooth)
    fc = 0.5 * (
        (cal.coulomb_pos_n + cal.coulomb_neg_n) + s * (cal.coulomb_pos_n - cal.coulomb_neg_n)
    )
    b = np.where(v > 0.0, cal.viscous_pos_n_s_per_rad, cal.viscous_neg_n_s_per_rad)
    return scale * (fc * s + b * v)
