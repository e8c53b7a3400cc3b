"""The per-axis verdicts and the JSON report of a calibration run (pure: no I/O).

``axis_verdict`` names, per axis, whether it passed, which step failed and why;
``run_report`` is the JSON document ``fo calibrate --json`` prints and keeps as
``fo-calibrate-<serials>-<time>.json`` (one per device and time, moteus style).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from fo_firmware_host.calibration.fits import CableFit, DirectionFit, FitError, ZeroFit
from fo_firmware_host.calibration.procedure import AxisResults, Run, VerifyResult

REPORT_FORMAT = "fo-calibration-report"
REPORT_VERSION = 1


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def failed_step(r: AxisResults) -> str:
    """The step that failed this axis ('' when none did)."""
    if r.check is not None and r.check.error is not None:
        return "check"
    for step in ("direction", "zero", "cable", "verify"):
        value = getattr(r, step)
        if isinstance(value, FitError) or (isinstance(value, VerifyResult) and not value.passed):
            return step
    return ""


def axis_verdict(r: AxisResults) -> dict[str, Any]:
    """One axis: pass/fail, the failed step and the reason, and what was measured."""
    fail = r.failure()
    out: dict[str, Any] = {
        "axis": r.axis,
        "passed": fail is None,
        "failed_step": failed_step(r),
        "error": fail.kind if fail is not None else "",
        "reason": fail.detail if fail is not None else "ok",
    }
    if r.check is not None:
        out["encoder_noise_counts"] = _num(r.check.noise_counts)
        out["parity_error_rate"] = _num(r.check.parity_error_rate)
    if isinstance(r.direction, DirectionFit):
        out["direction"] = r.direction.direction
        out["motor_sign"] = r.direction.motor_sign
    if isinstance(r.zero, ZeroFit):
        out["zero_offset_counts"] = _num(r.zero.offset_counts)
        out["zero_method"] = r.zero.method
        out["stop_stiffness_n_per_rad"] = _num(r.zero.stiffness_n_per_rad)
        out["slide_force_n"] = _num(r.zero.slide_force_n)
    if isinstance(r.cable, CableFit):
        c = r.cable
        out.update(
            backlash_rad=_num(c.backlash_rad),
            backlash_spread_rad=_num(c.backlash_spread_rad),
            coulomb_pos_n=_num(c.coulomb_pos_n),
            coulomb_neg_n=_num(c.coulomb_neg_n),
            coulomb_spread_n=_num(c.coulomb_spread_n),
            breakaway_pos_n=_num(c.breakaway_pos_n),
            breakaway_neg_n=_num(c.breakaway_neg_n),
            viscous_pos_n_s_per_rad=_num(c.viscous_pos_n_s_per_rad),
            viscous_neg_n_s_per_rad=_num(c.viscous_neg_n_s_per_rad),
            stiffness_n_per_rad=_num(c.stiffness_n_per_rad),
        )
    if isinstance(r.verify, VerifyResult):
        out["verify_hold_error_rad"] = _num(r.verify.max_hold_error_rad)
    return out


def device_id(boards: Iterable[tuple[int, int]]) -> str:
    """The module's name in report file names: its board serials, in node order."""
    return "-".join(str(s) for _, s in sorted(boards)) or "unknown"


def report_name(boards: Iterable[tuple[int, int]], created: str) -> str:
    """``fo-calibrate-<serials>-<YYYYmmddTHHMMSSZ>.json``."""
    stamp = re.sub(r"[^0-9TZ]", "", created)
    return f"fo-calibrate-{device_id(boards)}-{stamp}.json"


def run_report(
    command: str,
    run: Run,
    axes: Sequence[int],
    boards: Sequence[tuple[int, int]],
    *,
    link: str,
    created: str,
    tool_version: str,
    calibration_file: str | None,
    written: bool,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON report of a run over ``axes``."""
    verdicts = [axis_verdict(run.axes[a]) for a in axes]
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "command": command,
        "tool_version": tool_version,
        "created": created,
        "link": link,
        "device": device_id(boards),
        "boards": [{"node": n, "serial": s} for n, s in boards],
        "config": run.config.to_json(),
        "module_time_s": run.module_time_s,
        "step_time_s": dict(run.step_time_s),
        "axes_passed": sum(v["passed"] for v in verdicts),
        "axes_failed": [v["axis"] for v in verdicts if not v["passed"]],
        "calibration_file": calibration_file,
        "written": written,
        "axes": verdicts,
        **dict(extra or {}),
    }


__all__ = [
    "REPORT_FORMAT",
    "REPORT_VERSION",
    "axis_verdict",
    "device_id",
    "failed_step",
    "report_name",
    "run_report",
]
