"""The daemon's start-up check: the encoders at rest, and the calibration against them.

How it works. At connect (and again after each clear-fault), with every motor off, the
daemon takes :data:`CHECK_CYCLES` SYNCs of raw AS5040 words (:func:`look`, the thin
async edge) and :func:`judge` (pure: words and calibration in, findings out) goes
over each axis:

- the encoder (``calibration.fits.encoder.fit_encoder_check``, the thresholds of
  ``fo calibrate check``): parity, OCF, COF, MagINC+MagDEC (field out of range), LIN,
  noise. A failure **refuses** the module (no joint reading: nothing to run on, and no
  reference for the motor encoder either: degraded mode needs the joint seen once);
  a flag seen in some samples but under the threshold **warns**;
- the calibration against the reading: the joint angle at rest through the file's
  zero and direction must lie within the joint's travel (its limit plus
  :data:`MARGIN_RAD`: the stops give a little). Outside it **refuses**: the zero no
  longer fits (a magnet or encoder moved, a swapped cable, another module's file with
  the right serials); within :data:`EDGE_RAD` of the travel's end it **warns** (a joint
  resting on its stop is unusual with the motors off). Without a calibration file (the
  nominal values) nothing was calibrated to disagree with: outside the travel warns.

One line per axis (:attr:`Finding.line`), naming board and axis; the daemon logs the
warnings and faults CHECK_FAILED with the refusals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.fits.encoder import EncoderCheck, fit_encoder_check
from fo_firmware_host.control.axis_model import AxisCalibration, counts_to_rad

if TYPE_CHECKING:
    from fo_firmware_host.control.loop import ControlLoop

CHECK_CYCLES = 100
"""SYNCs looked at (0.1 s at 1 kHz): enough for the rates of fit_encoder_check."""
REST_LOOKS = 10
"""Windows of CHECK_CYCLES looked at before a refusal stands: after an e-stop from motion
the joints still settle with the motors off, which reads as encoder noise at first."""
MARGIN_RAD = math.radians(2.0)
"""How far past its limit a joint may read at rest before the zero is judged wrong."""
EDGE_RAD = math.radians(1.0)
"""Within this of its travel's end a joint at rest is worth a warning."""
_WARN_FLAGS = (("parity_error_rate", "parity errors"), ("ocf_missing_rate", "OCF=0"),
               ("cof_rate", "COF"), ("field_out_of_range_rate", "field out of range"),
               ("lin_rate", "LIN (field at the edge)"))


@dataclass(frozen=True)
class Finding:
    """One axis' verdict: ``refuse`` (the module is not driven) or ``warn``."""

    axis: int
    board: int
    board_axis: int
    severity: str
    text: str

    @property
    def line(self) -> str:
        """The one line logged and reported."""
        return f"axis {self.axis} (board {self.board} axis {self.board_axis}): {self.text}"


@dataclass(frozen=True)
class StartupReport:
    """What :func:`judge` found, and the figures it judged on."""

    findings: tuple[Finding, ...]
    rest_rad: tuple[float, ...]
    """Each axis' joint angle at rest through the calibration (NaN: no valid reading)."""
    cycles: int

    @property
    def refusals(self) -> list[Finding]:
        """The findings that keep the module from being driven."""
        return [f for f in self.findings if f.severity == "refuse"]

    @property
    def warnings(self) -> list[Finding]:
        """The findings that are only reported."""
        return [f for f in self.findings if f.severity == "warn"]

    def as_dict(self) -> dict[str, Any]:
        """For the daemon's status."""
        return {"cycles": self.cycles, "refused": [f.line for f in self.refusals],
                "warnings": [f.line for f in self.warnings],
                "rest_rad": [None if math.isnan(x) else x for x in self.rest_rad]}


def _encoder_findings(c: EncoderCheck) -> tuple[str, str] | None:
    if c.error is not None:
        return "refuse", f"joint encoder {c.reason}"
    seen = [f"{name} in {getattr(c, key):.1%}" for key, name in _WARN_FLAGS if getattr(c, key) > 0]
    if seen:
        return "warn", "joint encoder: " + ", ".join(seen) + " of the samples at rest"
    return None


def judge(words: NDArray[np.integer], cal: AxisCalibration, axes_per_board: int,
          driven: NDArray[np.bool_] | None = None, *, calibrated: bool = True
          ) -> StartupReport:
    """Judge ``words`` (cycles x axes, raw AS5040 words at rest) against ``cal``.

    ``calibrated`` False (the daemon runs on the nominal values, no file): an angle
    outside the travel only warns, since nothing was calibrated to disagree with."""
    words = np.atleast_2d(np.asarray(words))
    checks = fit_encoder_check(words)
    findings: list[Finding] = []
    means = np.array([c.mean_counts if c.error is None else np.nan for c in checks])
    rest = counts_to_rad(means, cal)  # NaN where the encoder gave nothing to trust
    for a, check in enumerate(checks):
        if driven is not None and not driven[a]:
            continue
        where = (a, a // axes_per_board + 1, a % axes_per_board)
        verdict = _encoder_findings(check)
        if verdict is not None:
            findings.append(Finding(*where, *verdict))
        q = float(rest[a])
        if math.isnan(q):
            continue
        lim = float(cal.joint_limit_rad[a])
        deg = math.degrees(q)
        if abs(q) > lim + MARGIN_RAD and not calibrated:
            findings.append(Finding(*where, "warn", f"reads {deg:+.1f} deg at rest through the "
                                    "nominal zero (no calibration file): calibrate the module"))
        elif abs(q) > lim + MARGIN_RAD:
            findings.append(Finding(*where, "refuse", f"reads {deg:+.1f} deg at rest, outside "
                                    f"its travel of +-{math.degrees(lim):.1f} deg: the "
                                    "calibration's zero does not fit this module (encoder or "
                                    "magnet moved, cable swapped?); recalibrate its zero"))
        elif abs(q) > lim - EDGE_RAD:
            findings.append(Finding(*where, "warn", f"reads {deg:+.1f} deg at rest, at the end "
                                    f"of its travel (+-{math.degrees(lim):.1f} deg)"))
    findings.sort(key=lambda f: (f.severity != "refuse", f.axis))
    return StartupReport(tuple(findings), tuple(float(x) for x in rest), int(words.shape[0]))


async def look(loop: ControlLoop, cycles: int = CHECK_CYCLES, *, calibrated: bool = True,
               looks: int = REST_LOOKS) -> StartupReport:
    """``cycles`` SYNCs of the (safe, motors off) loop's words, judged against its calibration;
    a window with refusals is looked at again, up to ``looks`` windows, so that joints still
    settling (after an e-stop from motion) are judged once at rest. A lasting fault is
    refused after ``looks`` windows."""
    words = np.empty((cycles, loop.n_axes), dtype=np.int64)
    for _ in range(looks):
        for i in range(cycles):
            words[i] = (await loop.tick()).words
        report = judge(words, loop.controller.cal, loop.axes_per_board, loop.driven,
                       calibrated=calibrated)
        if not report.refusals:
            break
    return report


__all__ = ["CHECK_CYCLES", "EDGE_RAD", "MARGIN_RAD", "REST_LOOKS", "Finding", "StartupReport",
           "judge", "look"]
