"""Per-axis recalibration merged into an existing calibration file (pure: no I/O).

How it works. ``fo calibrate STEP --axes 5 -o FILE`` with an existing FILE runs the
step (and what it needs) on axis 5 only, then :func:`merge_axes` builds the new file
from the old one: every axis not named is kept as it was, every named axis takes
what the steps run measured, and :func:`changes` lists what that changed, by how
much. Which fields a step renews:

- ``cable`` and ``all``: the whole entry (that of :func:`build_calibration`, a
  failed axis with its reason and nominal values, as a full run writes it);
- ``zero``: zero offset, direction and motor sign (the cable fit is kept);
- ``direction``: direction and motor sign;
- ``check``: the encoder's quality figures only.

A step that fails a named axis writes it ``failed`` with its reason (the old values
kept beside it); a partial step that finds another direction or motor sign than the
file's also fails the axis (its cable fit was made the other way round: rerun
``cable``); a partial step never turns a failed axis into a good one (only ``cable``
and ``all`` measure what such an axis lacks). Refusals (:func:`check_mergeable`):
a file of another module (board serials) or of another axis count (axes out of
range are the tool's own check); each one line, before anything moves, the file
untouched.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from fo_firmware_host.calibration.file import AxisEntry, Calibration, check_matches
from fo_firmware_host.calibration.fits import DirectionFit, ZeroFit
from fo_firmware_host.calibration.procedure import AxisResults, build_calibration
from protocol.errors import FileFormatError

#: the steps whose run can be merged into a file, and the last step each runs
MERGE_STEPS = ("check", "direction", "zero", "cable", "all")

#: the values compared in :func:`changes` (quality figures are not values the loop uses)
COMPARED = (
    "status",
    "zero_offset_counts",
    "direction",
    "motor_sign",
    "motor_counts_per_rad",
    "backlash_rad",
    "coulomb_pos_n",
    "coulomb_neg_n",
    "viscous_pos_n_s_per_rad",
    "viscous_neg_n_s_per_rad",
)


@dataclass(frozen=True)
class Change:
    """One value of one axis that the merge changed."""

    axis: int
    key: str
    old: Any
    new: Any

    @property
    def delta(self) -> float | None:
        """new - old for numbers (zero offsets folded to the nearest turn), else None."""
        if isinstance(self.old, str) or isinstance(self.new, str):
            return None
        d = float(self.new) - float(self.old)
        if self.key == "zero_offset_counts":
            d = (d + 512.0) % 1024.0 - 512.0
        return d

    def to_json(self) -> dict[str, Any]:
        """The report's record of this change."""
        return {"axis": self.axis, "key": self.key, "old": self.old, "new": self.new,
                "delta": self.delta}


def check_mergeable(cal: Calibration, serials: Sequence[tuple[int, int]], n_axes: int) -> None:
    """Refuse (FileFormatError, one line) merging a run on this module into ``cal``."""
    check_matches(cal, serials)
    if len(cal.axes) != n_axes:
        raise FileFormatError(cal.source or "calibration",
                              f"axes: {len(cal.axes)} in the file, the module has {n_axes}")


def _partial(old: AxisEntry, r: AxisResults, step: str) -> AxisEntry:
    """``old`` with what a check / direction / zero run measured on its axis."""
    quality = dict(old.quality)
    if r.check is not None:
        quality.update(encoder_noise_counts=r.check.noise_counts,
                       parity_error_rate=r.check.parity_error_rate)
    fail = r.failure()
    new = old
    if isinstance(r.direction, DirectionFit):
        new = replace(new, direction=r.direction.direction, motor_sign=r.direction.motor_sign)
    if isinstance(r.zero, ZeroFit):
        z = r.zero
        new = replace(new, zero_offset_counts=z.offset_counts)
        quality.update(zero_noise_counts=z.noise_counts, stop_span_error_counts=z.span_error_counts)
    quality = {k: float(v) for k, v in quality.items() if math.isfinite(v)}
    new = replace(new, quality=quality)
    if fail is not None:
        return replace(new, status="failed", reason=str(fail))
    if old.status == "ok" and (new.direction, new.motor_sign) != (old.direction, old.motor_sign):
        return replace(new, status="failed",
                       reason=f"{step} found direction {new.direction:+d} / motor sign "
                       f"{new.motor_sign:+d}, the file's cable fit was made with "
                       f"{old.direction:+d} / {old.motor_sign:+d}: rerun cable on this axis")
    return new


def merge_axes(old: Calibration, results: Sequence[AxisResults], axes: Sequence[int],
               step: str, created: str, version: str) -> Calibration:
    """``old`` with the axes in ``axes`` renewed from ``results`` by ``step`` (see above)."""
    if step not in MERGE_STEPS:
        raise ValueError(f"step {step!r} does not calibrate (one of {', '.join(MERGE_STEPS)})")
    entries = list(old.axes)
    if step in ("cable", "all"):
        full = build_calibration(results, old.boards, created, version)
        for a in axes:
            entries[a] = full.axes[a]
    else:
        for a in axes:
            entries[a] = _partial(old.axes[a], results[a], step)
    return Calibration(old.boards, tuple(entries), version, created, old.version)


def changes(old: Calibration, new: Calibration, axes: Sequence[int]) -> list[Change]:
    """Every compared value of ``axes`` that differs between ``old`` and ``new``."""
    out = []
    for a in axes:
        before, after = old.axes[a], new.axes[a]
        for key in COMPARED:
            x, y = getattr(before, key), getattr(after, key)
            if x != y:
                out.append(Change(a, key, x, y))
        if before.reason != after.reason and after.status == "failed":
            out.append(Change(a, "reason", before.reason, after.reason))
    return out


__all__ = ["COMPARED", "MERGE_STEPS", "Change", "changes", "check_mergeable", "merge_axes"]
