"""Step "direction": encoder direction and motor sign from a small push each way.

``direction`` maps AS5040 counts to joint angle (joint + is where + current
pulls: the wiring convention every fit relies on), ``motor_sign`` maps motor
counts to joint angle. Every undriven axis' encoder is watched, to catch
swapped encoder wiring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fo_firmware_host.calibration.fits.failures import (
    FitError,
    InconsistentDirection,
    MagnetMissing,
    NoMotion,
    SwappedEncoder,
)
from fo_firmware_host.calibration.fits.signals import RAD_PER_COUNT, unwrap_counts, unwrap_motor
from fo_firmware_host.calibration.record import Trace
from protocol import as5040


@dataclass(frozen=True)
class DirectionFit:
    """Signs from a small push each way: encoder direction and motor-vs-joint sign."""

    axis: int
    direction: int
    """+1/-1: sign from AS5040 counts to joint angle (joint + = where + current pulls)."""
    motor_sign: int
    """+1/-1: sign from motor counts to joint angle."""
    joint_moved_counts: tuple[float, float]
    """AS5040 motion during the + and the - push (counts, signed)."""
    motor_moved_counts: tuple[float, float]
    """Motor encoder motion during the + and the - push (counts, signed)."""
    motor_counts_per_rad: float
    """Rough |motor counts / joint rad| from the pushes (the cable fit refines it)."""
    crosstalk_counts: float
    """Largest motion seen on any other axis' encoder (counts)."""


def _moved(trace: Trace, axis: int) -> tuple[float, float, bool]:
    """(joint counts moved, motor counts moved, joint valid) over a push, signed."""
    words = trace.words[:, axis]
    good = as5040.valid_of(words)
    joint = 0.0
    if good.sum() >= 2:
        c = unwrap_counts(as5040.counts_of(words[good]))
        joint = float(np.median(c[-10:]) - np.median(c[:10]))
    # the motor's largest excursion, not its end: once a push ends, the cable's windup
    # springs the unpowered motor back (by more than the push moved it, on a stiff
    # high-friction axis), which would read as motion the wrong way
    mc = unwrap_motor(trace.motor_counts[:, axis])
    travel = mc - mc[0] if mc.size else np.zeros(1)
    motor = float(travel[int(np.argmax(np.abs(travel)))])
    return joint, motor, bool(good.mean() > 0.8) if good.size else False


def fit_direction(
    push_pos: Trace,
    push_neg: Trace,
    axis: int,
    min_joint_counts: float = 3.0,
    min_motor_counts: float = 20.0,
) -> DirectionFit | FitError:
    """Direction and motor sign from a + push then a - push of ``axis``.

    Every undriven axis' encoder is watched (a column with no command in the
    trace): if one of them moves more than the driven axis' own, the encoders are
    swapped (``SwappedEncoder``).
    """
    joints, motors, cross = [], [], []
    for trace in (push_pos, push_neg):
        j, m, ok = _moved(trace, axis)
        if not ok:
            return MagnetMissing(axis, "invalid AS5040 words during the push")
        joints.append(j)
        motors.append(m)
        others = []
        driven = np.any(trace.command_a != 0.0, axis=0)  # driven axes move on their own
        for k in range(trace.n_axes):
            if k == axis or driven[k]:
                continue
            jk, _, okk = _moved(trace, k)
            others.append((abs(jk) if okk else 0.0, k))
        cross.append(max(others) if others else (0.0, -1))
    big_cross = max(cross)
    if big_cross[0] >= min_joint_counts and big_cross[0] > max(abs(j) for j in joints):
        return SwappedEncoder(
            axis,
            f"driving it moved axis {big_cross[1]}'s encoder by {big_cross[0]:.0f} counts",
            moved_axis=big_cross[1],
        )
    if max(abs(m) for m in motors) < min_motor_counts:
        return NoMotion(axis, "motor encoder did not move at the push current (stuck motor?)")
    if max(abs(j) for j in joints) < min_joint_counts:
        return NoMotion(axis, "motor turned but the joint did not move (cable or joint jammed)")
    # the joint may sit on a stop for one of the pushes: use the push that moved most
    use = 0 if abs(joints[0]) >= abs(joints[1]) else 1
    push_sign = 1 if use == 0 else -1
    direction = int(np.sign(joints[use]) * push_sign)
    motor_sign = int(np.sign(motors[use]) * push_sign)
    other = 1 - use
    if abs(joints[other]) >= min_joint_counts and np.sign(joints[other]) == np.sign(joints[use]):
        return InconsistentDirection(axis, "the + and - pushes moved the joint the same way")
    if abs(joints[use]) < min_joint_counts or motor_sign == 0:
        return NoMotion(axis, "too little motion to tell the direction")
    ratio = abs(motors[use]) / (abs(joints[use]) * RAD_PER_COUNT)
    return DirectionFit(
        axis,
        direction,
        motor_sign,
        (joints[0], joints[1]),
        (motors[0], motors[1]),
        float(ratio),
        float(big_cross[0]),
    )
