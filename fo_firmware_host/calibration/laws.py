"""The current laws the calibration steps drive with, one per kind of motion.

How they work: a law is called once per cycle with the new :class:`Row` and returns
the currents (A) for the driven axes, or ``None`` when its motion is done. Each is
pure state over the rows it has seen: :class:`Push` servoes the motor speed
magnitude with a force growing from 0 (sign-agnostic), :class:`Sweep` runs the
reversal sweeps of the cable step, :class:`Hold` holds a joint setpoint through
the control core (verify). Every output is clipped to the run's current limit.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.config import NOMINAL_STIFFNESS, ProcedureConfig, Row
from fo_firmware_host.calibration.fits import (
    COUNTS_PER_RAD,
)
from fo_firmware_host.control.axis_model import AxisCalibration
from protocol import as5040

FloatArray = NDArray[np.float64]


def _counts(row: Row, axes: Sequence[int]) -> FloatArray:
    return as5040.counts_of(row.words[list(axes)]).astype(np.float64)


class Push:
    """Sign-agnostic slow push: servo the motor *speed magnitude*, force grows from 0.

    ``until="moved"`` ends (after a short coast at 0 A) once the motor has moved
    ``move_rad``; ``until="stall"`` ends ``hold`` cycles after the axis stalled at
    the force limit (a stop), still pushing so the trace ends at rest on the stop.
    """

    def __init__(
        self,
        n: int,
        sign: float,
        cfg: ProcedureConfig,
        dt: float,
        until: str,
        speed: float | None = None,
    ) -> None:
        self.sign = np.full(n, float(sign))
        self.limit = cfg.current_limit_a * cfg.newton_per_amp
        self.speed = speed if speed is not None else cfg.push_speed_rad_s
        self.rate = cfg.push_rate_n_s
        self.overspeed = cfg.push_overspeed_n_s_per_rad
        self.r0 = cfg.nominal_counts_per_rad
        self.move = cfg.direction_move_rad
        self.napa = cfg.newton_per_amp
        self.dt = dt
        self.until = until
        self.hold = max(1, round(0.06 / dt))
        self.lag = max(1, round(0.01 / dt))
        self.m_i = np.zeros(n)
        self.hist: list[NDArray[np.int64]] = []
        self.start: NDArray[np.int64] | None = None
        self.done = np.zeros(n, dtype=bool)
        self.after = np.zeros(n, dtype=np.int64)
        self.still = np.zeros(n, dtype=np.int64)
        self.axes: list[int] = []
        self.msign = np.zeros(n)
        self.c0: FloatArray | None = None
        self.joint_counts = 5.0
        self.probe = (
            stiffness_probe_profile(cfg, dt) if until == "stall" else np.zeros(0, dtype=np.float64)
        )

    def bind(self, axes: Sequence[int]) -> Push:
        """Remember which columns are driven."""
        self.axes = list(axes)
        return self

    def __call__(self, t: float, row: Row) -> FloatArray | None:
        mc = row.motor_counts[self.axes].astype(np.int64)
        if self.start is None:
            self.start = mc.copy()
        self.hist.append(mc)
        if len(self.hist) > self.lag + 1:
            self.hist.pop(0)
        travel = mc - self.start
        # the motor's sign is learnt from its first real motion (sign-agnostic push)
        self.msign = np.where(
            (self.msign == 0) & (np.abs(travel) > 0.005 * self.r0), np.sign(travel), self.msign
        )
        vel = (mc - self.hist[0]) / (self.r0 * self.dt * max(1, len(self.hist) - 1))
        speed = np.where(self.msign == 0, np.abs(vel), self.msign * vel)
        err = self.speed - speed
        gain = np.clip(err / self.speed, -2.0, 1.0)
        self.m_i = np.clip(self.m_i + self.rate * self.dt * gain, 0.0, self.limit)
        force = np.clip(self.m_i + self.overspeed * np.minimum(err, 0.0), 0.0, self.limit)
        moved = np.abs(travel) / self.r0
        counts = _counts(row, self.axes)
        if self.c0 is None:
            self.c0 = counts
        joint = np.abs((counts - self.c0 + 512.0) % 1024.0 - 512.0)
        if self.until == "moved":
            self.done |= (moved >= self.move) | (joint >= self.joint_counts)
        else:
            stalled = (speed < 0.05 * self.speed) & (self.m_i >= 0.95 * self.limit)
            self.still = np.where(stalled, self.still + 1, 0)
            self.done |= self.still >= max(1, round(0.08 / self.dt))
        self.after = np.where(self.done, self.after + 1, 0)
        if np.all(self.after > self.hold + self.probe.size):
            return None
        if self.until == "moved":
            force = np.where(self.done, 0.0, force)
        elif self.probe.size:
            # pinned on the stop: the stiffness probe, then held at its last level
            k = np.clip(self.after - 1, 0, self.probe.size - 1)
            force = np.where(self.done, self.probe[k], force)
        return np.asarray(self.sign * force / self.napa)


def stiffness_probe_profile(cfg: ProcedureConfig, dt: float) -> FloatArray:
    """Force (N) of the stiffness probe on a stop, one value per cycle.

    From the stall force (the clip) down to the low level, then ``probe_cycles``
    times up to the high level and down again (the push then holds the low level:
    the joint stays pinned on the stop). Empty when ``probe_cycles`` is 0.
    """
    limit = cfg.current_limit_a * cfg.newton_per_amp
    lo, hi = cfg.probe_force_n
    if cfg.probe_cycles <= 0 or not 0.0 < lo < hi < limit:
        return np.zeros(0, dtype=np.float64)
    step = cfg.probe_rate_n_s * dt
    points = [limit, lo] + [hi, lo] * cfg.probe_cycles
    out: list[FloatArray] = []
    for a, b in itertools.pairwise(points):
        n = max(1, math.ceil(abs(b - a) / step))
        out.append(np.linspace(a, b, n + 1)[1:])
    return np.concatenate(out)


def sweep_amplitude(
    cfg: ProcedureConfig, slide_force_n: float, stiffness_n_per_rad: float
) -> float:
    """Motor-side sweep amplitude (rad) for an axis sliding at ``slide_force_n``.

    The motor must take up half the gap, the cable's windup ``F/K`` and the servo's
    lag ``F/kp`` before the joint moves, then move it ``sweep_joint_travel_rad``.
    NaN inputs (unknown friction): ``sweep_amplitude_rad``.
    """
    k = stiffness_n_per_rad if math.isfinite(stiffness_n_per_rad) else NOMINAL_STIFFNESS
    if not (math.isfinite(slide_force_n) and slide_force_n > 0 and k > 0):
        return cfg.sweep_amplitude_rad
    servo_share = 1.0 - cfg.servo_friction_ff  # what the feedforward leaves to the P term
    lag = slide_force_n * (1.0 / k + servo_share / cfg.servo_kp_n_per_rad)
    a = cfg.sweep_joint_travel_rad + cfg.sweep_lost_motion_rad + lag
    return float(min(a, cfg.sweep_amplitude_max_rad))


def velocity_filter_alpha(dt: float) -> float:
    """Per-cycle weight of the sweep servo's motor-speed filter: a time constant of 2.8 ms
    whatever the cycle (0.3 at 1 kHz), so a slower link does not add filter lag."""
    return 1.0 - 0.7 ** (dt / 1e-3)


class Sweep:
    """Motor-side PD servo (joint-referred motor angle) through reversal sweeps.

    First it brings the joint to angle 0 (using the zero found so far), then sweeps
    around the motor position that put it there: one leg each way per speed of
    ``sweep_speeds_rad_s``, then back to the centre. A leg reverses once its motor
    offset reached the amplitude *and* the joint has travelled
    ``sweep_joint_travel_rad`` that way (each axis on its own), or at
    ``sweep_amplitude_max_rad``: a soft, delayed servo (classic CAN in real time, where a
    command acts two SYNCs after its sample) lags the joint's breakaway by more than
    the amplitude allows for, and reversing on the motor alone left the joint stuck
    or slipping once per leg (no sliding phase to fit). ``slide_force`` and
    ``stiffness`` (per axis, from the zero step) size the amplitude
    (:func:`sweep_amplitude`; the group's largest); without them it is
    ``sweep_amplitude_rad``. ``servo_friction_ff`` of ``slide_force`` is fed forward in
    the legs' direction (classic CAN's soft servo, ``config.CLASSIC_SERVO``); the approach
    to 0 runs on the P term and its walking reference alone.
    """

    corner_s = 0.05
    """Time constant of the reference speed's blend into each leg (s)."""
    settle_s = 0.1
    """Held at the centre after the last leg (s)."""
    approach_timeout_s = 1.5

    def __init__(
        self,
        cfg: ProcedureConfig,
        dt: float,
        axes: Sequence[int],
        zero: Sequence[float],
        direction: Sequence[int],
        motor_sign: Sequence[int],
        slide_force: Sequence[float] | None = None,
        stiffness: Sequence[float] | None = None,
    ) -> None:
        self.axes = list(axes)
        self.cfg = cfg
        self.dt = dt
        self.zero = np.asarray(zero, dtype=np.float64)
        self.direction = np.asarray(direction, dtype=np.float64)
        self.msign = np.asarray(motor_sign, dtype=np.float64)
        amp = cfg.sweep_amplitude_rad
        if slide_force is not None:
            ks = list(stiffness) if stiffness is not None else [math.nan] * len(slide_force)
            amp = max(sweep_amplitude(cfg, f, k) for f, k in zip(slide_force, ks, strict=True))
        self.amplitude = amp
        self.far = max(amp, cfg.sweep_amplitude_max_rad)
        ff = np.asarray(slide_force if slide_force is not None else [math.nan] * len(self.axes),
                        dtype=np.float64)
        self.ff = cfg.servo_friction_ff * np.where(np.isfinite(ff), ff, 0.0)
        self.alpha = velocity_filter_alpha(dt)
        speeds = cfg.sweep_speeds_rad_s
        self.leg_sign = np.array([s for _ in speeds for s in (1.0, -1.0)])
        self.leg_speed = np.array([v for v in speeds for _ in (1.0, -1.0)])
        n = len(self.axes)
        self.leg = np.zeros(n, dtype=np.int64)
        self.offset = np.zeros(n)
        self.v_ref = np.zeros(n)
        self.settle_left = np.full(n, max(1, round(self.settle_s / dt)))
        self.centre: FloatArray | None = None
        self.approach: FloatArray | None = None
        self.vf = np.zeros(n)
        self.prev: FloatArray | None = None
        self.limit = cfg.current_limit_a * cfg.newton_per_amp
        self.approach_speed = min(speeds)
        self.settle = np.zeros(n)

    @property
    def max_seconds(self) -> float:
        """The longest the sweep can take (every leg out to ``sweep_amplitude_max_rad``)."""
        legs = sum(2.0 * (2.0 * self.far / v + self.corner_s) for v in self.cfg.sweep_speeds_rad_s)
        back = self.far / self.approach_speed + self.settle_s
        return self.approach_timeout_s + legs + back

    def _qm(self, row: Row) -> FloatArray:
        mc = row.motor_counts[self.axes].astype(np.float64)
        return np.asarray(self.msign * mc / self.cfg.nominal_counts_per_rad)

    def _step(self, q: FloatArray) -> FloatArray | None:
        """Advance every axis' reference offset one cycle; its speed (None: all done)."""
        n_legs = self.leg_sign.size
        legs = self.leg < n_legs
        i = np.minimum(self.leg, n_legs - 1)
        sign, speed = self.leg_sign[i], self.leg_speed[i]
        self.v_ref += (sign * speed - self.v_ref) * min(1.0, self.dt / self.corner_s)
        out = np.clip(self.offset + self.v_ref * self.dt, -self.far, self.far)
        reached = (sign * out >= self.amplitude) & (sign * q >= self.cfg.sweep_joint_travel_rad)
        reached |= sign * out >= self.far
        # back to the centre, slowly, then held there
        home = np.clip(-self.offset, -self.approach_speed * self.dt, self.approach_speed * self.dt)
        at_home = ~legs & (self.offset == 0.0)
        self.settle_left = np.where(at_home, self.settle_left - 1, self.settle_left)
        if np.all(self.settle_left < 0):
            return None
        v = np.where(legs, (out - self.offset) / self.dt, home / self.dt)
        self.offset = np.where(legs, out, self.offset + home)
        self.leg = np.where(legs & reached, self.leg + 1, self.leg)
        self.v_ref = np.where(legs & reached, 0.0, self.v_ref)
        return np.asarray(v)

    def __call__(self, t: float, row: Row) -> FloatArray | None:
        qm = self._qm(row)
        c = _counts(row, self.axes) + 0.5 - self.zero
        q = self.direction * ((c + 512.0) % 1024.0 - 512.0) / COUNTS_PER_RAD
        if self.prev is None:
            self.prev = qm
            self.approach = qm.copy()
        assert self.approach is not None
        self.vf += (np.clip((qm - self.prev) / self.dt, -50, 50) - self.vf) * self.alpha
        self.prev = qm
        if self.centre is None:
            # bring the joint to 0: the motor reference walks while the joint is off 0
            # (integrating: it keeps going until the servo's pull breaks the joint free)
            step = 2.0 * self.approach_speed * self.dt
            gap = np.clip(-q * self.dt / 0.05, -step, step)
            self.approach = self.approach + gap
            ref, vref = self.approach, gap / self.dt
            ahead = np.zeros_like(vref)
            self.settle = np.where(np.abs(q) < 0.01, self.settle + 1, 0)
            if np.all(self.settle >= 5) or t > self.approach_timeout_s:
                # the motor where the joint is at 0, not the reference that pulled it there
                # (ahead of it by the friction over kp: a soft servo's sweep went off-centre)
                self.centre = qm.copy()
        else:
            v = self._step(q)
            if v is None:
                return None
            ref, vref = self.centre + self.offset, v
            ahead = np.clip(vref / self.approach_speed, -1.0, 1.0)
        force = self.cfg.servo_kp_n_per_rad * (ref - qm) + self.cfg.servo_kd_n_s_per_rad * (
            vref - self.vf
        )
        # the sliding friction ahead of the legs' motion (faded in and out with the
        # reference's speed): a soft servo then tracks without the large lag its P term
        # alone would need. Not while it brings the joint to 0: that reference's speed is
        # the joint's own error (-q / 50 ms), so the feedforward was a joint-angle loop of
        # ~100 N/rad through the gap and the delay, which limit-cycled across a wide gap
        # at ~50 Hz until the approach timed out (classic CAN, 3 ms of delay)
        force += self.ff * ahead
        force = np.clip(force, -self.limit, self.limit)
        return np.asarray(self.msign * force / self.cfg.newton_per_amp)


class Hold:
    """The control core (``AxisController``) with the new calibration: hold 0, step +-."""

    def __init__(
        self,
        cfg: ProcedureConfig,
        dt: float,
        axes: Sequence[int],
        cal: AxisCalibration,
        n_axes: int,
    ) -> None:
        from fo_firmware_host.control.controller import AxisController, ControllerConfig

        self.axes = list(axes)
        self.dt = dt
        kp, kd, ki = cfg.verify_gains
        # classic CAN: no stall push. Inside 1.5..4 counts it tops kp e up to 1.5 Coulomb
        # forces, a stiffness of ~100 N/rad (3x kp) there, which a few ms more of command
        # delay than the law's tuning turns into a limit cycle (CLASSIC_VERIFY_GAINS);
        # verify checks gross errors (2 deg), the breakaway ramp does the last counts
        base = (replace(ControllerConfig.classic_host(), stall_scale=0.0) if cfg.classic_can
                else ControllerConfig())
        law = replace(base, gains=base.gains.with_(kp=kp, kd=kd, ki=ki))
        self.ctl = AxisController(cal, law)
        mask = np.zeros(n_axes, dtype=bool)
        mask[self.axes] = True
        self.ctl.set_enabled(mask)
        self.n_axes = n_axes
        self.schedule = verify_schedule(cfg)
        self.limit = cfg.current_limit_a
        self.t_prev: float | None = None

    def __call__(self, t: float, row: Row) -> FloatArray | None:
        sp = verify_setpoint(self.schedule, t)
        if sp is None:
            return None
        # the time since the last call: a SYNC skipped on a busy real-time link counts
        dt = self.dt if self.t_prev is None else max(self.dt, row.t - self.t_prev)
        self.t_prev = row.t
        setp = np.zeros(self.n_axes)
        setp[self.axes] = sp
        out = self.ctl.update(as5040.counts_of(row.words), as5040.valid_of(row.words),
                              row.motor_counts, setp, np.zeros(self.n_axes), dt)
        return np.asarray(np.clip(out.current_a[self.axes], -self.limit, self.limit))


def verify_schedule(cfg: ProcedureConfig) -> list[tuple[float, float]]:
    """(start time, setpoint rad) of the verify holds; the last entry is the end time."""
    s, h = cfg.verify_step_rad, cfg.verify_hold_s
    points = [0.0, s, 0.0, -s, 0.0]
    return [(i * h, p) for i, p in enumerate(points)] + [(len(points) * h, math.nan)]


def verify_setpoint(schedule: list[tuple[float, float]], t: float) -> float | None:
    """The setpoint at time ``t`` of the schedule (None after its end)."""
    value: float | None = None
    for start, sp in schedule:
        if t >= start:
            value = None if math.isnan(sp) else sp
    return value
