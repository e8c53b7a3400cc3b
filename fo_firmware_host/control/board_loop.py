"""Classic CAN's board loop: what the host sends a board that runs the P and D terms itself.

How it works. On classic CAN a sample reaches the motors 1.9..2.6 ms after it was taken
and the host's cycle is 3 ms (docs/control.md, "Classic CAN"): too slow for the P and D
terms. So there the boards run them (``AxisMode.POSITION``, ``hil_mock.firmware``'s board
loop, at their 1 ms physics tick from their own encoders) and the host keeps the slow
terms. The host still runs the whole law as its estimate of the board's output (its
integrator's back-calculation needs the saturation); of it the board gets:

* at enable, the gains in its own units (:func:`board_parameters`): kp in A per AS5040
  count of ``reference - reading`` (signed by the encoder's direction), kd in A per
  motor-encoder count/s (signed by the motor counts' direction), the velocity filter,
  and the clamp: the tension envelope as a current;
* every cycle, the reference in raw AS5040 counts (:func:`reference_counts`) and the
  feed-forward ``I + u_ff + kd w v_ref`` as a current (:func:`feedforward_n`, in N):
  the integrator, friction and inertia feed-forward and the D term's reference velocity.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import AS5040_COUNTS, RAD_PER_COUNT, AxisCalibration
from fo_firmware_host.control.pid import PIDGains

FloatArray = NDArray[np.float64]


def board_parameters(cal: AxisCalibration, gains: PIDGains, lo: FloatArray, hi: FloatArray
                     ) -> dict[str, FloatArray]:
    """The per-axis board parameters of the loop ``gains`` (kp N/rad, kd N s/rad on the
    joint-referred motor angle, tf s) and the tension envelope ``[lo, hi]`` (N), by
    parameter name (``protocol.schema.PARAMETERS``)."""
    n_per_a = cal.newton_per_amp
    n = cal.zero_offset_counts.shape[0]
    g = gains.broadcast(n)
    return {
        "position_kp_a_per_count": g.kp * cal.direction * RAD_PER_COUNT / n_per_a,
        "position_kd_a_s_per_count": g.kd / (cal.motor_counts_per_rad * n_per_a),
        "position_filter_s": np.asarray(g.tf, dtype=np.float64),
        "position_current_max_a": np.minimum(-lo, hi) / n_per_a,
    }


def reference_counts(setpoint_rad: FloatArray, cal: AxisCalibration) -> FloatArray:
    """Joint angles (rad) as raw AS5040 counts, fractional, ``0 <= x < 1024`` (the inverse of
    ``axis_model.counts_to_rad``, whose reading ``c`` stands for ``c + 0.5``)."""
    raw = cal.zero_offset_counts + cal.direction * setpoint_rad / RAD_PER_COUNT
    out: FloatArray = raw % AS5040_COUNTS
    return out


def feedforward_n(integral: FloatArray, u_ff: FloatArray, gains: PIDGains,
                  setpoint_vel: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """The board's feed-forward (N): the host's integrator, its feed-forward and the D
    term's reference velocity, within the envelope."""
    out: FloatArray = np.minimum(np.maximum(
        integral + u_ff + gains.kd * gains.vel_weight * setpoint_vel, lo), hi)
    return out


__all__ = ["board_parameters", "feedforward_n", "reference_counts"]
