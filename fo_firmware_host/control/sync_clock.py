"""SYNC time from the counter: ``t_k = t_0 + k P``, never an arrival time.

How it works (docs/control.md, "Jitter"). The loop counts SYNC periods from the
counter (``k``, unwrapped). Frames reach the host late by a delay that is never
negative and usually near its minimum; one read often carries several cycles.
So the time of SYNC ``k`` is the line *under* the arrival times, fitted on the
least-delayed arrivals:

- the arrivals are cut into windows of ``window`` periods; in each, the SYNC
  that arrived earliest relative to the line (smallest ``a - k P``) is kept;
- when a window closes, ``P`` is the slope from the first window's point (for
  the first window: from the first SYNC) to the latest one: a baseline that
  grows with the run, so ``P`` converges to the module's own period, clock
  drift included; the line then passes through the latest point;
- in between, an arrival below the line lowers it (a delay cannot be negative).

A configured period (the session was told the SYNC rate) is kept as it is; only
the offset is fitted. Pure: arrival times come in as values.
"""

from __future__ import annotations


class SyncClock:
    """Time of each SYNC from its counter (see the module doc)."""

    def __init__(self, period_s: float, t_first: float, *, fixed_period: bool = False,
                 window: int = 32) -> None:
        if not period_s > 0.0 or window < 1:
            raise ValueError("period must be > 0 and window >= 1")
        self.period_s = period_s
        self.fixed_period = fixed_period
        self.window = window
        self.k = 0
        self._offset = t_first
        self._start = (0, t_first)
        self._first: tuple[int, float] | None = None  # the first window's earliest (k, a)
        self._best: tuple[int, float] = (0, t_first)  # this window's earliest
        self._window_end = window

    def advance(self, periods: int, arrival_s: float) -> float:
        """``periods`` SYNC periods since the last call, the SYNC's arrival (link clock);
        returns the SYNC's time."""
        self.k += periods
        k, p = self.k, self.period_s
        if arrival_s - k * p < self._best[1] - self._best[0] * p or self._best[0] <= \
                self._window_end - self.window:
            self._best = (k, arrival_s)
        if arrival_s - k * p < self._offset:
            self._offset = arrival_s - k * p
        if k >= self._window_end:
            bk, ba = self._best
            fk, fa = self._start if self._first is None else self._first
            if not self.fixed_period and bk > fk:  # the first window: from the first SYNC
                self.period_s = (ba - fa) / (bk - fk)
            if self._first is None:
                self._first = self._best
            self._offset = ba - bk * self.period_s
            self._window_end = k + self.window
        return self._offset + k * self.period_s

    @property
    def now(self) -> float:
        """The time of the last SYNC counted."""
        return self._offset + self.k * self.period_s


__all__ = ["SyncClock"]
