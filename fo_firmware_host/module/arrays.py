"""Cycle results into per-axis arrays: the one decoding stage of the loop and of calibration.

    arrays = FeedbackArrays(nodes=[1, 2, 3, 4, 5, 6], axes_per_board=4, n_axes=24,
                            period=session.sync_period)
    arrays.take(result)            # every CycleResult, in order
    arrays.words, arrays.valid, arrays.motor, arrays.stale, arrays.t

How it works. Board ``n`` (node id, 1-based) fills axes ``(n - 1) k .. n k - 1``.
A board without feedback this cycle keeps its last words (held) and its
``stale`` count (cycles in a row) grows; it drops to 0 when it answers.
Validity is ``protocol.as5040.valid_of`` of the words (tabulated once for all
65536 words), False on axes no board drives. Motor counts come as 16-bit
counters: they are unwrapped into int64 from a first sample of every driven
axis on (``have_motor``); between fresh counts (a frame was late) ``motor_age``
counts the cycles since the last ones and ``motor_rate`` is the counts per cycle
between the last two, so a consumer can extrapolate. Currents (``currents=True``)
are held per board between the frames that bring them (classic CAN: every
``slow_divider``-th SYNC, staggered by board).
A cycle whose feedback is one :class:`FeedbackBlock` of every board in order
(the steady state on a serial link) is copied from its arrays whole; once the motor
counts run (every axis fresh last cycle too) such a block's frames are folded by one C
call (``link.cframing.FeedbackFold``: words, validity, counts, motor step and rate,
currents), which :meth:`counts` and :meth:`currents_of` then return as they are
(FO_NO_JIT=1, no gcc: the numpy path, the same values).
The time stamp ``t`` is the module's own: the SYNC index (the 8-bit counter
unwrapped by the core) times the SYNC period, never the arrival time (one
read often carries several cycles; docs/link.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.link import cframing
from fo_firmware_host.module.values import BoardFeedback, CycleResult, FeedbackBlock
from protocol import as5040

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: ``protocol.as5040``'s verdict and counts of every 16-bit word, looked up by the
#: int64 words held here (the array API's own conversions cost ~5 us a call per cycle)
_ALL_WORDS = np.arange(0x10000, dtype=np.int64)
_VALID = as5040.valid_of(_ALL_WORDS)
_COUNTS = as5040.counts_of(_ALL_WORDS)


def unwrap16(previous: IntArray, raw: IntArray) -> IntArray:
    """The signed step from 16-bit counter ``previous`` to ``raw`` (shortest way round)."""
    return ((raw - previous + 0x8000) & 0xFFFF) - 0x8000


class FeedbackArrays:
    """Per-axis arrays of the latest feedback, updated in place by :meth:`take`."""

    def __init__(self, nodes: Sequence[int], axes_per_board: int, n_axes: int, period: float,
                 *, currents: bool = False, native: bool = True) -> None:
        """``currents``: also hold the measured currents (calibration records them);
        ``native`` False: never the C fold (the numpy path it must match)."""
        k = axes_per_board
        self.nodes = list(nodes)
        self.axes_per_board = k
        self.n_axes = n_axes
        self.period = period
        self.slices = [slice((node - 1) * k, node * k) for node in self.nodes]
        #: axes some board drives
        self.driven = np.zeros(n_axes, dtype=bool)
        for sl in self.slices:
            self.driven[sl] = True
        #: boards 1..n drive every axis, in order: a cycle's values concatenate
        self.contiguous = self.nodes == list(range(1, len(self.nodes) + 1)) and \
            len(self.nodes) * k == n_axes
        self._node_order = tuple(self.nodes) if self.contiguous else None
        self._currents = currents
        self.t = 0.0
        self.index = 0
        self.words = np.zeros(n_axes, dtype=np.int64)
        self.valid = np.zeros(n_axes, dtype=bool)
        self.stale = [0] * len(self.nodes)
        self.current = np.zeros(n_axes)
        self.motor = np.zeros(n_axes, dtype=np.int64)
        self.motor_rate = np.zeros(n_axes)
        self.motor_age = np.zeros(n_axes, dtype=np.int64)
        self.motor_all_fresh = False
        self.have_motor = False
        self._raw = np.zeros(n_axes, dtype=np.int64)
        self._seen = np.zeros(n_axes, dtype=bool)
        self._fold = cframing.feedback_fold(len(self.nodes), k, _VALID, _COUNTS, self.driven) \
            if native and self.contiguous else None
        if self._fold is not None:
            self.words = self._fold.words  # rewritten in place by either path
        self._counts: IntArray | None = None
        """The counts the fold gave this cycle (None: look them up)"""
        self._folded: tuple[FeedbackBlock, FloatArray] | None = None
        """The block the fold took last and its currents"""
        self.folded = 0
        """Cycles the C fold took (the steady state; 0 without it)"""

    def stamp(self, result: CycleResult) -> float:
        """Module time of ``result`` (s): its SYNC index times the period."""
        return result.index * self.period

    def counts(self) -> IntArray:
        """Angle counts (0..1023) of the words held."""
        counts = self._counts
        return _COUNTS[self.words] if counts is None else counts

    def reset(self) -> None:
        """No board stale; the motor unwrapping starts again from the next first samples."""
        self.stale[:] = [0] * len(self.stale)
        self.have_motor = self.motor_all_fresh = False
        self._seen[:] = False

    def take(self, result: CycleResult) -> None:
        """Fold one cycle's feedback into the arrays."""
        self.index = result.index
        self.t = result.index * self.period
        fb = result.feedback
        words, stale = self.words, self.stale
        self._counts = self._folded = None
        fold = self._fold
        if type(fb) is FeedbackBlock and fb.nodes == self._node_order:
            if fold is not None and self.motor_all_fresh:
                self._take_folded(fold, fb)
                return
            words[:] = fb.words.reshape(-1)
            if self._currents:
                self.current[:] = fb.currents().reshape(-1)
            self._merge_motor(fb.motor_counts.reshape(-1).astype(np.int64), None)
            stale[:] = [0] * len(stale)
        elif self.contiguous and len(fb) == len(self.nodes):
            ordered = [fb[n] for n in self.nodes]
            words[:] = [w for f in ordered for w in f.words]
            if self._currents:
                if all(f.currents is not None for f in ordered):
                    self.current[:] = [c for f in ordered for c in f.currents or ()]
                else:  # classic CAN: each board's currents on its own slow SYNCs
                    for board, sl in zip(ordered, self.slices, strict=True):
                        if board.currents is not None:
                            self.current[sl] = board.currents
            if all(f.motor_counts is not None for f in ordered):
                self._merge_motor(np.array([c for f in ordered for c in f.motor_counts or ()]),
                                  None)
            else:
                self._merge_boards_motor(fb)
            for i in range(len(stale)):
                stale[i] = 0
        else:
            for i, (node, sl) in enumerate(zip(self.nodes, self.slices, strict=True)):
                f = fb.get(node)
                if f is None:
                    stale[i] += 1
                    continue
                stale[i] = 0
                words[sl] = f.words
                if self._currents and f.currents is not None:
                    self.current[sl] = f.currents
            self._merge_boards_motor(fb)
        self.valid = _VALID[words] & self.driven

    def _take_folded(self, fold: cframing.FeedbackFold, block: FeedbackBlock) -> None:
        """The steady cycle in one C call: every board, in order, every axis fresh last
        cycle too (the motor step is the rate; ``motor_age`` stays 0)."""
        if self._raw is not fold.raw:  # the numpy path ran since: start from its counts
            fold.raw[:] = self._raw
            fold.motor[:] = self.motor
        fold(block.frames)
        self._raw = fold.raw
        # the arrays handed on stay as they were: copies
        self.motor, self.valid, self._counts, currents = fold.copies()
        self.motor_rate = fold.rate  # (only read, and replaced whole, until the next fold)
        if self._currents:
            self.current[:] = currents
        self._folded = (block, currents)
        self.folded += 1
        self.stale[:] = [0] * len(self.stale)

    def currents_of(self, result: CycleResult) -> FloatArray:
        """The motor currents (A) ``result`` brought, per axis (NaN where none came)."""
        fb = result.feedback
        folded = self._folded
        if folded is not None and folded[0] is fb:
            return folded[1]
        if type(fb) is FeedbackBlock and fb.nodes == self._node_order:
            return fb.currents().reshape(-1)
        if self.contiguous and len(fb) == len(self.nodes):  # every board answered
            ordered = [fb[n].currents for n in self.nodes]
            if all(c is not None for c in ordered):
                return np.array([c for board in ordered for c in board or ()])
        out = np.full(self.n_axes, np.nan)
        for node, sl in zip(self.nodes, self.slices, strict=True):
            f = fb.get(node)
            if f is not None and f.currents is not None:
                out[sl] = f.currents
        return out

    def _merge_boards_motor(self, fb: Mapping[int, BoardFeedback]) -> None:
        fresh = np.zeros(self.n_axes, dtype=bool)
        raw = self._raw.copy()
        for node, sl in zip(self.nodes, self.slices, strict=True):
            f = fb.get(node)
            if f is not None and f.motor_counts is not None:
                raw[sl] = f.motor_counts
                fresh[sl] = True
        self._merge_motor(raw, fresh)

    def _merge_motor(self, raw: IntArray, fresh: BoolArray | None) -> None:
        """Motor counts (16-bit, wrapping) -> unwrapped, with a per-axis rate for the
        cycles where none come. ``fresh`` None: every axis got new counts."""
        if fresh is not None and not fresh.any():
            self.motor_age += 1
            self.motor_all_fresh = False
            return
        if not self.have_motor:  # gather a first sample of every axis
            got = np.ones(self.n_axes, dtype=bool) if fresh is None else fresh
            first = got & ~self._seen
            self.motor = np.where(first, raw, self.motor)
            self._raw = np.where(first, raw, self._raw)
            self._seen |= got
            if not self._seen[self.driven].all():
                return
            self.motor_rate = np.zeros(self.n_axes)
            self.motor_age = np.zeros(self.n_axes, dtype=np.int64)
            self.have_motor = True
        step = unwrap16(self._raw, raw)
        self.motor = self.motor + step  # step is 0 where not fresh
        if fresh is None:
            if self.motor_all_fresh:  # the common case: one cycle since the last counts
                self.motor_rate = step.astype(np.float64)
            else:
                self.motor_rate = step / (self.motor_age + 1)
                self.motor_age = np.zeros(self.n_axes, dtype=np.int64)
            self.motor_all_fresh = True
        else:
            self.motor_rate = np.where(fresh, step / (self.motor_age + 1), self.motor_rate)
            self.motor_age = np.where(fresh, 0, self.motor_age + 1)
            self.motor_all_fresh = bool(fresh.all())
        self._raw = raw


__all__ = ["FeedbackArrays", "unwrap16"]
