"""The calibration procedure: steps sequenced against a small abstract module interface.

The procedure never touches a link: it is written against :class:`ModuleIO`
(read samples at rest, drive axes with a per-cycle current law, stop all), which
the host link session implements for the real module and ``tests/`` implements
over an in-process ``hil_mock`` plant. Every step records its raw traces
(:class:`StepRecord`), then calls the pure fits on them; ``fit_recording`` reruns
exactly the same fits on a recording (``fo calibrate fit DIR``).

Steps (``all`` runs them in this order)::

    check      all axes at rest, a burst of AS5040 words judged per axis
    direction  per axis: a slow push each way (current ramped until it moves)
    zero       per axis: push to the + stop, then the - stop ("stops", each ending in a
               stiffness probe pinned on the stop), or the jig
    cable      per axis: motor-servoed reversal sweeps around joint 0
    verify     per axis: the control core holds 0 and steps +-0.1 rad with the result

Direction runs before the stop zero because the sweeps need the motor sign; the
pushes themselves are sign-agnostic (they servo the motor *speed magnitude*), so
no step drives blind. Safety: every command is clipped to ``current_limit_a``;
one axis moves at a time unless ``axes_at_once > 1``; any exception (SIGINT,
cancellation, a link fault) stops all motors before it propagates. An axis that
fails a step is skipped by the later steps and written as failed.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.file import AxisEntry, Calibration
from fo_firmware_host.calibration.fits import (
    COUNTS_PER_RAD,
    CableFit,
    DirectionFit,
    EncoderCheck,
    FitError,
    InconsistentDirection,
    NotEnoughData,
    ZeroFit,
    decode_words,
    fit_cable,
    fit_direction,
    fit_encoder_check,
    fit_zero_jig,
    fit_zero_stops,
    joint_angle,
    unwrap_motor,
)
from fo_firmware_host.calibration.record import Recorder, Recording, StepRecord, Trace
from fo_firmware_host.control.axis_model import AxisCalibration
from protocol import as5040

FloatArray = NDArray[np.float64]
STEPS = ("check", "direction", "zero", "cable", "verify")

_NOMINAL = AxisCalibration()
NOMINAL_NEWTON_PER_AMP = float(_NOMINAL.newton_per_amp[0])
NOMINAL_COUNTS_PER_RAD = float(_NOMINAL.motor_counts_per_rad[0])
NOMINAL_STIFFNESS = 150.0
"""Loop stiffness (N/rad) of the nominal cable, where the probe gave none."""


# ----------------------------------------------------------------------------- interface
@dataclass(frozen=True, eq=False)
class Row:
    """One cycle's feedback, all axes: what a current law sees."""

    t: float
    words: NDArray[np.uint16]
    motor_counts: NDArray[np.int64]
    current_a: FloatArray


CurrentLaw = Callable[[float, Row], FloatArray | None]
"""``law(t, row)``: currents (A) for the driven axes this cycle, or None to end the drive.

``t`` is module time since the drive started; ``row`` the latest feedback."""


class ModuleIO(Protocol):
    """What the procedure needs from a motor module (link session or emulator)."""

    @property
    def n_axes(self) -> int:
        """Axes of the module."""
        ...

    @property
    def dt(self) -> float:
        """Cycle period (s)."""
        ...

    @property
    def axes_per_board(self) -> int:
        """Axes each board drives (board ``n`` drives axes ``(n - 1) k .. n k - 1``)."""
        ...

    async def board_serials(self) -> list[tuple[int, int]]:
        """(node, serial number) of every board."""
        ...

    async def read_samples(self, n: int) -> Trace:
        """``n`` cycles with every motor at 0 A (motor counts unwrapped, int64)."""
        ...

    async def drive(self, axes: Sequence[int], law: CurrentLaw, seconds: float) -> Trace:
        """Run ``law`` on ``axes`` (others at 0 A) for at most ``seconds``; all columns recorded."""
        ...

    async def stop_all(self) -> None:
        """Every motor to 0 A at once."""
        ...


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class ProcedureConfig:
    """Settings of a calibration run (recorded with it)."""

    current_limit_a: float = 0.35
    """Hard clip of every command (A); 0.35 A is ~6.7 N, over the worst breakaway."""
    axes_at_once: int = 1
    """Axes driven together (1 = one at a time)."""
    check_samples: int = 200
    zero_method: str = "stops"
    """"stops" (automatic) or "jig" (FO on the flat jig, technician confirms)."""
    stop_angle_rad: float = 0.436
    push_speed_rad_s: float = 2.0
    """Joint-referred motor speed of the pushes to the stops."""
    push_rate_n_s: float = 40.0
    """How fast a push's force grows while the axis does not move (N/s)."""
    probe_force_n: tuple[float, float] = (1.0, 4.4)
    """Stiffness probe on each stop (zero step): the force is swept between these
    levels (N) with the joint pinned on the stop; both cables stay taut below
    ``2 T0`` (>= 5.1 N for the module's pretension), so the slope is the loop
    stiffness the sweeps' windup needs."""
    probe_rate_n_s: float = 30.0
    """How fast the probe's force changes (N/s): slow against the ~40 Hz motor mode."""
    probe_cycles: int = 1
    """Up-and-down ramps of the probe per stop (0: no probe)."""
    stop_compliance_rad_per_n: float = 1.2e-4
    """Give of a stop under the probe (joint rad per N of drum tension), in series
    with the cable: the design's 50 N m/rad stop at the 6 mm joint pulley."""
    direction_move_rad: float = 0.15
    """A direction push ends once the joint moved 5 counts, or the motor this far
    (joint-referred; more than the largest backlash, so a joint that does not follow
    is a fault)."""
    sweep_amplitude_rad: float = 0.15
    """Motor-side amplitude of the sweeps when the axis' friction is not known."""
    sweep_joint_travel_rad: float = 0.08
    """Joint travel wanted each way of the centre once the motor has taken up the
    lost motion: the motor amplitude is this plus ``sweep_lost_motion_rad`` plus
    the friction's windup and servo lag (``F (1/K + 1/kp)``, from the stop pushes'
    sliding force and the probe's stiffness), so a high-friction, wide-gap axis is
    swept as far as a light one."""
    sweep_lost_motion_rad: float = 0.035
    """Allowance for half the widest backlash (4 deg)."""
    sweep_amplitude_max_rad: float = 0.25
    sweep_speeds_rad_s: tuple[float, ...] = (0.5, 1.0)
    servo_kp_n_per_rad: float = 120.0
    servo_kd_n_s_per_rad: float = 0.6
    verify_step_rad: float = 0.1
    verify_hold_s: float = 0.15
    verify_tolerance_rad: float = 0.035
    """A gross-error check (wrong sign, runaway, limit cycle), not the loop's accuracy."""
    verify_gains: tuple[float, float, float] = (150.0, 1.0, 800.0)
    """(kp N/rad, kd N s/rad, ki N/(rad s)) of the control core during verify: softer
    than its defaults, which limit-cycle with one cycle of transport delay."""
    newton_per_amp: float = NOMINAL_NEWTON_PER_AMP
    nominal_counts_per_rad: float = NOMINAL_COUNTS_PER_RAD

    def to_json(self) -> dict[str, Any]:
        """Plain values, for the recording index."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> ProcedureConfig:
        """Inverse of ``to_json`` (unknown keys ignored)."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in doc:
                v = doc[f.name]
                kwargs[f.name] = tuple(v) if isinstance(v, list) else v
        return cls(**kwargs)


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class VerifyResult:
    """Closed-loop check with the new calibration."""

    axis: int
    passed: bool
    reason: str
    max_hold_error_rad: float
    """Largest mean error over the settled part of each setpoint (rad)."""


@dataclass
class AxisResults:
    """What each step found for one axis."""

    axis: int
    check: EncoderCheck | None = None
    direction: DirectionFit | FitError | None = None
    zero: ZeroFit | FitError | None = None
    cable: CableFit | FitError | None = None
    verify: VerifyResult | FitError | None = None

    def failure(self) -> FitError | None:
        """The first error any step returned (None: the axis is fine so far)."""
        if self.check is not None and self.check.error is not None:
            return self.check.error
        for r in (self.direction, self.zero, self.cable, self.verify):
            if isinstance(r, FitError):
                return r
        if isinstance(self.verify, VerifyResult) and not self.verify.passed:
            return FitError(self.axis, f"verify failed: {self.verify.reason}")
        return None

    @property
    def ok(self) -> bool:
        """No step failed."""
        return self.failure() is None


@dataclass
class Run:
    """A calibration run: config, per-axis results, the records, the module time used."""

    config: ProcedureConfig
    axes: list[AxisResults]
    records: list[StepRecord] = field(default_factory=list)
    module_time_s: float = 0.0
    step_time_s: dict[str, float] = field(default_factory=dict)


# ----------------------------------------------------------------------------- laws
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
        force = np.clip(self.m_i + 2.0 * np.minimum(err, 0.0), 0.0, self.limit)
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
    lag = slide_force_n * (1.0 / k + 1.0 / cfg.servo_kp_n_per_rad)
    a = cfg.sweep_joint_travel_rad + cfg.sweep_lost_motion_rad + lag
    return float(min(a, cfg.sweep_amplitude_max_rad))


def _sweep_profile(
    cfg: ProcedureConfig, dt: float, amplitude: float | None = None
) -> tuple[FloatArray, FloatArray]:
    """Reference (offset from centre, velocity) of the reversal sweeps, smooth corners."""
    a = cfg.sweep_amplitude_rad if amplitude is None else amplitude
    pos, vel = [0.0], [0.0]
    corner = 0.05  # s of velocity blend at each reversal
    for v in cfg.sweep_speeds_rad_s:
        for target in (a, -a):
            p = pos[-1]
            direction = 1.0 if target > p else -1.0
            v_now = vel[-1]
            while (target - p) * direction > 0:
                v_now += (direction * v - v_now) * min(1.0, dt / corner)
                step = v_now * dt
                if (target - p - step) * direction < 0:
                    step = target - p
                p += step
                pos.append(p)
                vel.append(v_now)
            vel[-1] = 0.0
    # back to the centre, slowly
    p = pos[-1]
    v0 = min(cfg.sweep_speeds_rad_s)
    while abs(p) > 1e-9:
        step = math.copysign(min(abs(p), v0 * dt), -p)
        p += step
        pos.append(p)
        vel.append(step / dt)
    settle = round(0.1 / dt)
    pos += [0.0] * settle
    vel += [0.0] * settle
    return np.asarray(pos), np.asarray(vel)


class Sweep:
    """Motor-side PD servo (joint-referred motor angle) through a precomputed reference.

    First it brings the joint to angle 0 (using the zero found so far), then runs the
    reversal sweeps around the motor position that put it there. ``slide_force`` and
    ``stiffness`` (per axis, from the zero step) size the amplitude
    (:func:`sweep_amplitude`; the group's largest); without them it is
    ``sweep_amplitude_rad``.
    """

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
        self.ref, self.vref = _sweep_profile(cfg, dt, amp)
        self.k = -1
        self.centre: FloatArray | None = None
        self.approach: FloatArray | None = None
        self.vf = np.zeros(len(self.axes))
        self.prev: FloatArray | None = None
        self.limit = cfg.current_limit_a * cfg.newton_per_amp
        self.approach_speed = min(cfg.sweep_speeds_rad_s)
        self.approach_timeout = 1.5
        self.settle = np.zeros(len(self.axes))

    def _qm(self, row: Row) -> FloatArray:
        mc = row.motor_counts[self.axes].astype(np.float64)
        return np.asarray(self.msign * mc / self.cfg.nominal_counts_per_rad)

    def __call__(self, t: float, row: Row) -> FloatArray | None:
        qm = self._qm(row)
        c = _counts(row, self.axes) + 0.5 - self.zero
        q = self.direction * ((c + 512.0) % 1024.0 - 512.0) / COUNTS_PER_RAD
        if self.prev is None:
            self.prev = qm
            self.approach = qm.copy()
        assert self.approach is not None
        self.vf += (np.clip((qm - self.prev) / self.dt, -50, 50) - self.vf) * 0.3
        self.prev = qm
        if self.centre is None:
            # bring the joint to 0: the motor reference walks while the joint is off 0
            # (integrating: it keeps going until the servo's pull breaks the joint free)
            step = 2.0 * self.approach_speed * self.dt
            gap = np.clip(-q * self.dt / 0.05, -step, step)
            self.approach = self.approach + gap
            ref, vref = self.approach, gap / self.dt
            self.settle = np.where(np.abs(q) < 0.01, self.settle + 1, 0)
            if np.all(self.settle >= 5) or t > self.approach_timeout:
                self.centre = self.approach.copy()
        else:
            self.k += 1
            if self.k >= self.ref.size:
                return None
            ref = self.centre + self.ref[self.k]
            vref = np.full(len(self.axes), self.vref[self.k])
        force = self.cfg.servo_kp_n_per_rad * (ref - qm) + self.cfg.servo_kd_n_s_per_rad * (
            vref - self.vf
        )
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
        from fo_firmware_host.control.controller import (
            DEFAULT_GAINS,
            AxisController,
            ControllerConfig,
        )

        self.axes = list(axes)
        self.dt = dt
        kp, kd, ki = cfg.verify_gains
        gains = DEFAULT_GAINS.with_(kp=kp, kd=kd, ki=ki)
        self.ctl = AxisController(cal, ControllerConfig(gains=gains))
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


# ----------------------------------------------------------------------------- pure fits per step
def _records(records: Iterable[StepRecord], step: str) -> list[StepRecord]:
    return [r for r in records if r.step == step]


def fit_check_records(records: Sequence[StepRecord], axes: list[AxisResults]) -> None:
    """Encoder check from the ``check`` record."""
    for rec in _records(records, "check"):
        for chk in fit_encoder_check(rec.trace.words):
            axes[chk.axis].check = chk


def fit_direction_records(records: Sequence[StepRecord], axes: list[AxisResults]) -> None:
    """Direction from each axis' +/- pushes."""
    pushes = _pairs(_records(records, "direction"))
    for axis, (pos, neg) in pushes.items():
        if pos is None or neg is None:
            axes[axis].direction = NotEnoughData(axis, "push missing from the recording")
            continue
        axes[axis].direction = fit_direction(pos.trace, neg.trace, axis)


def _pairs(records: Sequence[StepRecord]) -> dict[int, tuple[StepRecord | None, StepRecord | None]]:
    out: dict[int, tuple[StepRecord | None, StepRecord | None]] = {}
    for rec in records:
        for axis in rec.axes:
            pos, neg = out.get(axis, (None, None))
            if float(rec.meta.get("push", 0)) > 0:  # type: ignore[arg-type]
                pos = rec
            else:
                neg = rec
            out[axis] = (pos, neg)
    return out


def fit_zero_records(
    records: Sequence[StepRecord], axes: list[AxisResults], cfg: ProcedureConfig
) -> None:
    """Zero from the jig record or from each axis' two stop pushes."""
    recs = _records(records, "zero")
    for rec in recs:
        if rec.meta.get("method") == "jig":
            for a, z in enumerate(fit_zero_jig(rec.trace.words)):
                if axes[a].failure() is None:
                    axes[a].zero = z
    for axis, (pos, neg) in _pairs([r for r in recs if r.meta.get("method") == "stops"]).items():
        if pos is None or neg is None:
            axes[axis].zero = NotEnoughData(axis, "stop push missing from the recording")
            continue
        z = fit_zero_stops(
            pos.trace,
            neg.trace,
            axis,
            cfg.stop_angle_rad,
            newton_per_amp=cfg.newton_per_amp,
            nominal_counts_per_rad=cfg.nominal_counts_per_rad,
            probe_low_n=cfg.probe_force_n[0] if cfg.probe_cycles > 0 else math.nan,
            stop_compliance_rad_per_n=cfg.stop_compliance_rad_per_n,
        )
        d = axes[axis].direction
        if isinstance(z, ZeroFit) and isinstance(d, DirectionFit) and z.direction != d.direction:
            z = InconsistentDirection(axis, "the stops and the direction pushes disagree")
        axes[axis].zero = z


def fit_cable_records(
    records: Sequence[StepRecord], axes: list[AxisResults], cfg: ProcedureConfig
) -> None:
    """Cable fit of each axis' sweep record."""
    for rec in _records(records, "cable"):
        for axis in rec.axes:
            z, d = axes[axis].zero, axes[axis].direction
            if not isinstance(z, ZeroFit) or not isinstance(d, DirectionFit):
                continue
            axes[axis].cable = fit_cable(
                rec.trace,
                axis,
                z.offset_counts,
                d.direction,
                d.motor_sign,
                cfg.newton_per_amp,
                cfg.nominal_counts_per_rad,
                z.stiffness_n_per_rad,
                drive_friction_n=z.gear_friction_n,
            )


def fit_verify(
    trace: Trace, axis: int, zero: float, direction: int, cfg: ProcedureConfig
) -> VerifyResult | FitError:
    """Judge a verify trace: mean error over the settled half of each hold."""
    d = decode_words(trace.words)
    good = d.valid[:, axis]
    if good.mean() < 0.95:
        return FitError(axis, "invalid AS5040 words during verify")
    t = trace.t - trace.t[0]
    q = joint_angle(d.counts[:, axis], zero, direction)
    worst = 0.0
    sched = verify_schedule(cfg)
    for (start, sp), (end, _) in itertools.pairwise(sched):
        sel = good & (t >= start + 0.5 * (end - start)) & (t < end)
        if sel.sum() < 5:
            return NotEnoughData(axis, "verify trace too short")
        worst = max(worst, abs(float(np.mean(q[sel])) - sp))
    ok = worst <= cfg.verify_tolerance_rad
    reason = "ok" if ok else f"hold error {math.degrees(worst):.2f} deg"
    return VerifyResult(axis, ok, reason, worst)


def fit_verify_records(
    records: Sequence[StepRecord], axes: list[AxisResults], cfg: ProcedureConfig
) -> None:
    """Verify result of each axis' verify record."""
    for rec in _records(records, "verify"):
        for axis in rec.axes:
            z, d = axes[axis].zero, axes[axis].direction
            if isinstance(z, ZeroFit) and isinstance(d, DirectionFit):
                axes[axis].verify = fit_verify(rec.trace, axis, z.offset_counts, d.direction, cfg)


def fit_records(
    records: Sequence[StepRecord], n_axes: int, cfg: ProcedureConfig, steps: Sequence[str] = STEPS
) -> list[AxisResults]:
    """Every fit, in step order, from records alone (pure: what ``fit DIR`` runs)."""
    axes = [AxisResults(a) for a in range(n_axes)]
    if "check" in steps:
        fit_check_records(records, axes)
    if "direction" in steps:
        fit_direction_records(records, axes)
    if "zero" in steps:
        fit_zero_records(records, axes, cfg)
    if "cable" in steps:
        fit_cable_records(records, axes, cfg)
    if "verify" in steps:
        fit_verify_records(records, axes, cfg)
    return axes


def fit_recording(rec: Recording) -> list[AxisResults]:
    """Rerun every fit of a loaded recording with its own settings."""
    return fit_records(rec.steps, rec.n_axes, ProcedureConfig.from_json(dict(rec.config)))


def axis_calibration(axes: Sequence[AxisResults], cfg: ProcedureConfig) -> AxisCalibration:
    """An AxisCalibration from the results so far (nominal values where missing)."""
    cal = AxisCalibration()
    for r in axes:
        a = r.axis
        if a >= cal.zero_offset_counts.shape[0]:
            continue
        if isinstance(r.zero, ZeroFit):
            cal.zero_offset_counts[a] = r.zero.offset_counts
        if isinstance(r.direction, DirectionFit):
            cal.direction[a] = r.direction.direction
            cal.motor_counts_per_rad[a] = r.direction.motor_sign * cfg.nominal_counts_per_rad
        if isinstance(r.cable, CableFit) and isinstance(r.direction, DirectionFit):
            c = r.cable
            cal.motor_counts_per_rad[a] = r.direction.motor_sign * c.motor_counts_per_rad
            cal.motor_zero_counts[a] = c.motor_zero_counts
            cal.backlash_rad[a] = c.backlash_rad
            cal.coulomb_pos_n[a] = c.coulomb_pos_n
            cal.coulomb_neg_n[a] = c.coulomb_neg_n
            cal.viscous_pos_n_s_per_rad[a] = c.viscous_pos_n_s_per_rad
            cal.viscous_neg_n_s_per_rad[a] = c.viscous_neg_n_s_per_rad
    return cal


# ----------------------------------------------------------------------------- the async steps
Progress = Callable[[str, int, int], None]
"""``progress(step, done, total)``."""


def _groups(axes: Sequence[int], size: int, per_board: int) -> list[list[int]]:
    """Groups of at most ``size`` axes driven together, at most one axis per board (the
    boards' drivers share the work, two joints of one link never move at once); axis
    ``j`` of every board goes together where it can."""
    size = max(1, size)
    if size == 1:
        return [[a] for a in axes]
    left = sorted(axes, key=lambda a: (a % per_board, a))
    out: list[list[int]] = []
    while left:
        group: list[int] = []
        boards: set[int] = set()
        for a in left:
            if len(group) < size and a // per_board not in boards:
                group.append(a)
                boards.add(a // per_board)
        left = [a for a in left if a not in group]
        out.append(group)
    return out


class Procedure:
    """Runs steps on a ModuleIO, keeping records and results in ``self.run``."""

    def __init__(
        self,
        io: ModuleIO,
        cfg: ProcedureConfig | None = None,
        recorder: Recorder | None = None,
        progress: Progress | None = None,
    ) -> None:
        self.io = io
        self.cfg = cfg or ProcedureConfig()
        self.recorder = recorder
        self.progress = progress
        self.run = Run(self.cfg, [AxisResults(a) for a in range(io.n_axes)])

    def _keep(self, record: StepRecord) -> None:
        self.run.records.append(record)
        self.run.module_time_s += record.trace.duration
        self.run.step_time_s[record.step] = (
            self.run.step_time_s.get(record.step, 0.0) + record.trace.duration
        )
        if self.recorder is not None:
            self.recorder.add(record)

    def _tick(self, step: str, done: int, total: int) -> None:
        if self.progress is not None:
            self.progress(step, done, total)

    def usable(self, axes: Sequence[int] | None = None) -> list[int]:
        """Axes with no failure so far (of ``axes``, default all)."""
        pick = range(self.io.n_axes) if axes is None else axes
        return [a for a in pick if self.run.axes[a].ok]

    async def _drive(self, axes: Sequence[int], law: CurrentLaw, seconds: float) -> Trace:
        limit = self.cfg.current_limit_a

        def limited(t: float, row: Row) -> FloatArray | None:
            out = law(t, row)
            return None if out is None else np.clip(out, -limit, limit)

        try:
            return await self.io.drive(axes, limited, seconds)
        except BaseException:
            await self.io.stop_all()
            raise

    async def check(self) -> list[EncoderCheck]:
        """All axes at rest: the AS5040 burst judged."""
        trace = await self.io.read_samples(self.cfg.check_samples)
        self._keep(StepRecord("check", "check", (), trace, {}))
        fit_check_records(self.run.records[-1:], self.run.axes)
        self._tick("check", 1, 1)
        return [r.check for r in self.run.axes if r.check is not None]

    async def direction(self, axes: Sequence[int] | None = None) -> None:
        """Small push each way per axis group."""
        todo = self.usable(axes)
        recs: list[StepRecord] = []
        for i, group in enumerate(_groups(todo, self.cfg.axes_at_once, self.io.axes_per_board)):
            for sign, tag in ((1.0, "pos"), (-1.0, "neg")):
                law = Push(len(group), sign, self.cfg, self.io.dt, "moved").bind(group)
                trace = await self._drive(group, law, 1.0)
                rec = StepRecord(
                    "direction",
                    f"direction_{tag}_{group[0]:02d}",
                    tuple(group),
                    trace,
                    {"push": sign},
                )
                self._keep(rec)
                recs.append(rec)
            self._tick("direction", i + 1, len(todo))
        fit_direction_records(recs, self.run.axes)

    async def zero(self, axes: Sequence[int] | None = None, method: str | None = None) -> None:
        """Zero per axis: from the stops (pushes) or the jig (one burst, all axes)."""
        method = method or self.cfg.zero_method
        todo = self.usable(axes)
        recs: list[StepRecord] = []
        if method == "jig":
            trace = await self.io.read_samples(self.cfg.check_samples)
            rec = StepRecord("zero", "zero_jig", tuple(todo), trace, {"method": "jig"})
            self._keep(rec)
            recs.append(rec)
        else:
            seconds = 2.0 * self.cfg.stop_angle_rad / self.cfg.push_speed_rad_s + 1.5
            for i, group in enumerate(_groups(todo, self.cfg.axes_at_once, self.io.axes_per_board)):
                for sign, tag in ((1.0, "pos"), (-1.0, "neg")):
                    law = Push(len(group), sign, self.cfg, self.io.dt, "stall").bind(group)
                    trace = await self._drive(group, law, seconds)
                    rec = StepRecord(
                        "zero",
                        f"stop_{tag}_{group[0]:02d}",
                        tuple(group),
                        trace,
                        {"push": sign, "method": "stops"},
                    )
                    self._keep(rec)
                    recs.append(rec)
                self._tick("zero", i + 1, len(todo))
        fit_zero_records(recs, self.run.axes, self.cfg)
        if method == "jig":
            for a in range(self.io.n_axes):
                if a not in todo:
                    self.run.axes[a].zero = None if self.run.axes[a].ok else self.run.axes[a].zero

    async def cable(self, axes: Sequence[int] | None = None) -> None:
        """Reversal sweeps per axis group (needs zero and direction)."""
        todo = [
            a
            for a in self.usable(axes)
            if isinstance(self.run.axes[a].zero, ZeroFit)
            and isinstance(self.run.axes[a].direction, DirectionFit)
        ]
        recs: list[StepRecord] = []
        for i, group in enumerate(_groups(todo, self.cfg.axes_at_once, self.io.axes_per_board)):
            res = [self.run.axes[a] for a in group]
            law = Sweep(
                self.cfg,
                self.io.dt,
                group,
                [r.zero.offset_counts for r in res if isinstance(r.zero, ZeroFit)],
                [r.direction.direction for r in res if isinstance(r.direction, DirectionFit)],
                [r.direction.motor_sign for r in res if isinstance(r.direction, DirectionFit)],
                [r.zero.slide_force_n for r in res if isinstance(r.zero, ZeroFit)],
                [r.zero.stiffness_n_per_rad for r in res if isinstance(r.zero, ZeroFit)],
            )
            seconds = law.ref.size * self.io.dt + 2.0
            trace = await self._drive(group, law, seconds)
            rec = StepRecord("cable", f"cable_{group[0]:02d}", tuple(group), trace, {})
            self._keep(rec)
            recs.append(rec)
            self._tick("cable", i + 1, len(todo))
        fit_cable_records(recs, self.run.axes, self.cfg)

    async def verify(self, axes: Sequence[int] | None = None) -> None:
        """Closed loop with the new calibration: hold 0, small steps."""
        todo = [a for a in self.usable(axes) if isinstance(self.run.axes[a].cable, CableFit)]
        cal = axis_calibration(self.run.axes, self.cfg)
        recs: list[StepRecord] = []
        for i, group in enumerate(_groups(todo, self.cfg.axes_at_once, self.io.axes_per_board)):
            law = Hold(self.cfg, self.io.dt, group, cal, self.io.n_axes)
            seconds = verify_schedule(self.cfg)[-1][0] + 0.5
            trace = await self._drive(group, law, seconds)
            rec = StepRecord("verify", f"verify_{group[0]:02d}", tuple(group), trace, {})
            self._keep(rec)
            recs.append(rec)
            self._tick("verify", i + 1, len(todo))
        fit_verify_records(recs, self.run.axes, self.cfg)

    async def all(self, axes: Sequence[int] | None = None) -> Run:
        """check, direction, zero, cable, verify; always ends with every motor at 0 A."""
        try:
            await self.check()
            await self.direction(axes)
            await self.zero(axes)
            await self.cable(axes)
            await self.verify(axes)
        finally:
            await self.io.stop_all()
        return self.run


def with_config(cfg: ProcedureConfig, **changes: Any) -> ProcedureConfig:
    """A copy of ``cfg`` with some settings changed."""
    return replace(cfg, **changes)


__all__ = [
    "NOMINAL_COUNTS_PER_RAD",
    "NOMINAL_NEWTON_PER_AMP",
    "STEPS",
    "AxisResults",
    "CurrentLaw",
    "Hold",
    "ModuleIO",
    "Procedure",
    "ProcedureConfig",
    "Push",
    "Row",
    "Run",
    "Sweep",
    "VerifyResult",
    "axis_calibration",
    "build_calibration",
    "fit_recording",
    "fit_records",
    "fit_verify",
    "unwrap_motor",
]


def tool_version() -> str:
    """The installed package version ('0+unknown' when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("formable-object")
    except PackageNotFoundError:
        return "0+unknown"


def build_calibration(
    axes: Sequence[AxisResults],
    boards: Sequence[tuple[int, int]],
    created: str,
    version: str | None = None,
) -> Calibration:
    """The calibration file's content from per-axis results (failed axes keep nominal values)."""
    entries = []
    for r in axes:
        fail = r.failure()
        if fail is not None or not isinstance(r.cable, CableFit):
            reason = str(fail) if fail is not None else "not calibrated (cable step missing)"
            entries.append(AxisEntry(r.axis, status="failed", reason=reason))
            continue
        assert isinstance(r.zero, ZeroFit) and isinstance(r.direction, DirectionFit)
        c, z = r.cable, r.zero
        quality = {
            "zero_noise_counts": z.noise_counts,
            "stop_span_error_counts": z.span_error_counts,
            "backlash_spread_rad": c.backlash_spread_rad,
            "coulomb_spread_n": c.coulomb_spread_n,
            "breakaway_pos_n": c.breakaway_pos_n,
            "breakaway_neg_n": c.breakaway_neg_n,
            "breakaway_spread_n": c.breakaway_spread_n,
            "stiffness_n_per_rad": c.stiffness_n_per_rad,
            "drive_friction_n": c.drive_friction_n,
            "reversals": float(c.reversals),
            "residual_rad": c.residual_rad,
        }
        if r.check is not None:
            quality["encoder_noise_counts"] = r.check.noise_counts
            quality["parity_error_rate"] = r.check.parity_error_rate
        if isinstance(r.verify, VerifyResult):
            quality["verify_hold_error_rad"] = r.verify.max_hold_error_rad
        entries.append(
            AxisEntry(
                r.axis,
                zero_offset_counts=z.offset_counts,
                direction=r.direction.direction,
                motor_sign=r.direction.motor_sign,
                motor_counts_per_rad=c.motor_counts_per_rad,
                motor_zero_counts=c.motor_zero_counts,
                backlash_rad=c.backlash_rad,
                coulomb_pos_n=c.coulomb_pos_n,
                coulomb_neg_n=c.coulomb_neg_n,
                viscous_pos_n_s_per_rad=c.viscous_pos_n_s_per_rad,
                viscous_neg_n_s_per_rad=c.viscous_neg_n_s_per_rad,
                quality={k: float(v) for k, v in quality.items() if math.isfinite(v)},
            )
        )
    return Calibration(tuple(boards), tuple(entries), version or tool_version(), created)
