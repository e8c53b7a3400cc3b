"""Degraded mode: an axis whose joint encoder failed runs on its motor encoder.

How it works. :meth:`DegradedAxes.substitute` is a pure substitution applied where the
loop takes its measurement, before the controller sees it: joint counts, their AS5040
verdicts and the motor counts in; joint counts and verdicts out (all axes at once).

- **Learning** (joint good, axis not degraded; every :data:`LEARN_EVERY`-th cycle while
  every joint is good, and the cycle before a failure): the motor angle
  ``m = (motor - ref) / counts_per_rad`` must hold the joint within the cable loop's
  lost motion, ``|q - m| <= b / 2`` (``b`` the calibrated backlash). ``ref`` moves only
  when the joint shows it outside that band (a set-membership estimate, the backlash
  play operator inverted), so a reversal's lost motion does not drag it; the
  joint's place in the gap (``j``) is the last reading.
- **Substitution** (joint sample invalid, or the axis degraded, and ``ref`` learned):
  the joint angle is what the play model gives from the motor,
  ``j = clip(j, m - b/2, m + b/2)``, turned into fractional counts through the
  calibrated zero and direction (what ``counts_to_rad`` inverts) and marked valid.
- **Degraded**: after ``after`` substituted samples in a row (the sample gate's
  ``max_invalid``: where it would have faulted the axis) the axis is degraded,
  latched until :meth:`clear`: its joint encoder is not listened to even when it
  reads valid again (a flaky encoder is not trusted).
- Without ``ref`` (the joint not seen since the motor counts started) nothing is
  substituted: the gate freezes and faults as without degraded mode. A board that
  rebooted restarts its motor counts: :meth:`forget` drops its axes' ``ref``.

Motor differences are folded into 16 bits (the boards' motor counters), so the
loop's unwrapping restarting at a clear-fault does not move ``ref``. Expected
accuracy of a degraded axis (:meth:`expected_error_rad`): half the backlash (where
the joint sits in the gap is the model's guess) plus one AS5040 count (``ref``'s
quantisation); cable windup under load comes on top (bench/render.py measures it).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import (
    RAD_PER_COUNT,
    AxisCalibration,
    counts_to_rad,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Counts = NDArray[np.int64] | FloatArray
"""Joint or motor counts: integers from the boards, floats where extrapolated or made here."""
_WRAP = 65536.0
LEARN_EVERY = 4
"""Healthy cycles per learning step (the last one is learnt when a joint fails): the
reference moves only at reversals, and a 1 kHz loop saves ~3/4 of its cost."""


class DegradedAxes:
    """Per-axis motor-encoder substitute for failed joint encoders (see the module doc)."""

    def __init__(self, cal: AxisCalibration, after: int = 5) -> None:
        n = cal.zero_offset_counts.shape[0]
        self.cal = cal
        self.after = after
        self.half_gap = cal.backlash_rad / 2.0
        self.ref = np.zeros(n)
        """Motor count at joint angle 0 with the loop centred in its gap (where learned)."""
        self.learned = np.zeros(n, dtype=bool)
        self.joint = np.zeros(n)
        """The joint angle of the play model (the last reading while learning)."""
        self.run = np.zeros(n, dtype=np.int64)
        self.degraded = np.zeros(n, dtype=bool)
        """Latched: the axis runs on its motor encoder."""
        self.substituted = np.zeros(n, dtype=bool)
        """This cycle's substituted axes."""
        self._announced = np.zeros(n, dtype=bool)
        self._any_degraded = False
        self._any_run = False
        self._all_learned = False
        self._tick = 0
        self._last: tuple[Counts, Counts] | None = None

    def _motor_rad(self, motor: Counts) -> FloatArray:
        d = (np.asarray(motor, dtype=np.float64) - self.ref + _WRAP / 2) % _WRAP - _WRAP / 2
        return d / self.cal.motor_counts_per_rad

    def substitute(self, counts: Counts, valid: BoolArray,
                   motor: Counts
                   ) -> tuple[Counts, BoolArray]:
        """This cycle's (counts, valid) with failed joints replaced by the motor model."""
        if not self._any_degraded and valid.all():  # the common case: learning only
            self._last = (counts, motor)  # the loop's arrays are new each cycle: no copy
            self._tick += 1
            if self._tick >= LEARN_EVERY or not self._all_learned:
                self._tick = 0
                self._learn(counts, motor, None)
            if self._any_run:
                self.run[:] = 0
                self.substituted[:] = False
                self._any_run = False
            return counts, valid
        if self._last is not None:  # the last all-good cycle, not learnt yet
            self._learn(*self._last, None)
            self._last = None
        good = valid & ~self.degraded
        self._learn(counts, motor, good)
        use = ~good & self.learned
        self.substituted = use
        self.run = np.where(use, self.run + 1, 0)
        self._any_run = True
        self.degraded |= self.run >= self.after
        self._any_degraded = bool(self.degraded.any())
        if not use.any():
            return counts, valid
        m = self._motor_rad(motor)
        self.joint = np.where(use, np.clip(self.joint, m - self.half_gap, m + self.half_gap),
                              self.joint)
        cal = self.cal
        synth = (cal.zero_offset_counts + cal.direction * self.joint / RAD_PER_COUNT - 0.5) % 1024
        return np.where(use, synth, counts), valid | use

    def _learn(self, counts: Counts,
               motor: Counts, good: BoolArray | None) -> None:
        """The reference and the play state from a sample (``good`` None: every axis)."""
        q = counts_to_rad(counts, self.cal)
        cpr = self.cal.motor_counts_per_rad
        motor_f = np.asarray(motor, dtype=np.float64)
        if not self._all_learned:  # centred in the gap: off by b/2 at most until it moves
            first = ~self.learned if good is None else good & ~self.learned
            self.ref = np.where(first, motor_f - q * cpr, self.ref)
            self.learned |= first
            self._all_learned = bool(self.learned.all())
        d = q - (motor_f - self.ref) / cpr  # within a fold: ref follows the motor when good
        # outside [m - b/2, m + b/2]: move ref just enough to put the joint on the band's edge
        over = (np.clip(d, -self.half_gap, self.half_gap) - d) * cpr
        if good is None:
            self.ref = self.ref + over
            self.joint = q
        else:
            self.ref = np.where(good, self.ref + over, self.ref)
            self.joint = np.where(good, q, self.joint)

    def expected_error_rad(self) -> FloatArray:
        """Per axis, the accuracy to expect when degraded (rad; see the module doc)."""
        return self.half_gap + RAD_PER_COUNT

    def announce(self) -> list[tuple[int, float]]:
        """The axes degraded since the last call, with their expected error (rad)."""
        new = self.degraded & ~self._announced
        self._announced |= new
        err = self.expected_error_rad()
        return [(int(a), float(err[a])) for a in np.flatnonzero(new)]

    def as_dict(self) -> dict[str, object]:
        """The degraded axes and their expected accuracy (status, the demo)."""
        err = self.expected_error_rad()
        axes = [int(a) for a in np.flatnonzero(self.degraded)]
        return {"axes": axes, "expected_error_rad": [float(err[a]) for a in axes]}

    def forget(self, nodes: Iterable[int], axes_per_board: int) -> None:
        """Drop the learned reference of the axes of ``nodes`` (rebooted: new motor counts)."""
        board = np.arange(self.learned.shape[0]) // axes_per_board + 1
        self.learned &= ~np.isin(board, list(nodes))
        self._all_learned = bool(self.learned.all())
        self._last = None

    @property
    def any_degraded(self) -> bool:
        """True while at least one axis runs on its motor encoder."""
        return self._any_degraded

    def clear(self) -> None:
        """Clear the latched degraded flags (the next failure is judged afresh)."""
        self.degraded[:] = False
        self._announced[:] = False
        self._any_degraded = False
        self.run[:] = 0


__all__ = ["DegradedAxes"]
