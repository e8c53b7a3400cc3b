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
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.config import (
    CurrentLaw,
    ModuleIO,
    ProcedureConfig,
    Row,
)
from fo_firmware_host.calibration.file import AxisEntry, Calibration
from fo_firmware_host.calibration.fits import (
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
from fo_firmware_host.calibration.laws import Hold, Push, Sweep, verify_schedule
from fo_firmware_host.calibration.record import Recorder, Recording, StepRecord, Trace
from fo_firmware_host.control.axis_model import AxisCalibration

FloatArray = NDArray[np.float64]
STEPS = ("check", "direction", "zero", "cable", "verify")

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
            seconds = law.max_seconds + 2.0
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
    "STEPS",
    "AxisResults",
    "Procedure",
    "ProcedureConfig",
    "Run",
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
