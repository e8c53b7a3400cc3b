"""Overrun policy: lower the loop rate before faulting (docs/control.md, "Pacing").

How it works. The loop runs its law every ``divider``-th SYNC (1 = every SYNC).
After each tick it tells :meth:`Pacing.observe` whether that tick was late (its
commands went out after the next SYNC, or more SYNCs passed than intended) and
the command gap the boards saw (SYNC periods between law runs, from the SYNC
counter). A small state machine decides::

    late ticks among the last `window` >= degrade_share * window
        and divider < max_divider           -> divider *= 2      (degradation)
        and divider == max_divider          -> fault "cannot keep up"
    late share over the last `recover_s` <= recover_share
        and divider > 1                     -> divider //= 2     (recovery)
    command gap > watchdog_s - min_margin_s -> fault "watchdog margin"

The window restarts at every change, so each rate is judged on its own ticks.
A fault is latched until :meth:`Pacing.reset`; every change is counted and the
whole state is one frozen :class:`PacingStatus` (status and telemetry).

Pure: no I/O, no clock; time comes in as ``gap_s``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class PacingConfig:
    """Thresholds of the overrun policy."""

    max_divider: int = 2
    """Lowest rate: the law every ``max_divider``-th SYNC (a power of two). The tuned law
    is stable at half rate with its gain schedule, not at a quarter (docs/control.md)."""
    window: int = 100
    """Ticks over which the late share is judged (0.1 s at the full rate). A stall makes
    about one late tick per 1 to 3 ms of it while the loop catches up (a 40 ms one of the
    emulator process over a pty: 10 of 20 ticks, which halved a 20-tick window's rate):
    jitter, not overload; an overloaded loop is late on every tick."""
    degrade_share: float = 0.5
    """Share of ``window`` that, once that many ticks of it were late, halves the rate (or
    faults at the lowest)."""
    recover_s: float = 2.0
    """Span over which a lower rate is judged for recovery."""
    recover_share: float = 0.1
    """Late share over ``recover_s`` at or below which the rate doubles again."""
    watchdog_s: float = 0.05
    """The boards' watchdog timeout."""
    min_margin_s: float = 0.025
    """Fault when a command gap leaves less than this of the watchdog."""

    def __post_init__(self) -> None:
        d = self.max_divider
        if d < 1 or d & (d - 1):
            raise ValueError(f"max_divider {d} is not a power of two >= 1")
        if self.window < 1 or not 0.0 < self.degrade_share <= 1.0:
            raise ValueError("window must be >= 1 and degrade_share in (0, 1]")
        if not 0.0 <= self.min_margin_s < self.watchdog_s:
            raise ValueError("min_margin_s must lie in [0, watchdog_s)")


@dataclass(frozen=True)
class PacingStatus:
    """What the policy decided and counted (for status and telemetry)."""

    divider: int
    """The law runs every ``divider``-th SYNC."""
    degradations: int
    """Times the rate was halved."""
    recoveries: int
    """Times the rate was doubled back."""
    late_share: float
    """Late ticks in the current window, as a share of it."""
    min_margin_s: float
    """Smallest watchdog margin seen (watchdog - longest command gap)."""
    fault: str | None
    """Why the policy gave up (latched), or None."""

    def as_dict(self) -> dict[str, object]:
        """Plain values for JSON."""
        return {"divider": self.divider, "degradations": self.degradations,
                "recoveries": self.recoveries, "late_share": self.late_share,
                "min_margin_s": self.min_margin_s, "fault": self.fault}


class Pacing:
    """Decides the loop's SYNC divider from lateness and the watchdog margin."""

    def __init__(self, config: PacingConfig | None = None) -> None:
        self.config = config or PacingConfig()
        self.divider = 1
        self.degradations = 0
        self.recoveries = 0
        self.fault: str | None = None
        self.min_margin_s = self.config.watchdog_s
        self._late: deque[bool] = deque(maxlen=self.config.window)
        self._late_n = 0  # late ticks in the window
        self._span_s = 0.0  # recovery: time, ticks and late ticks at this rate
        self._span_ticks = 0
        self._span_late = 0

    def observe(self, late: bool, gap_s: float) -> int:
        """One tick: was it late, and how long the boards went between commands (s).
        Returns the divider for the next tick."""
        cfg = self.config
        margin = cfg.watchdog_s - gap_s
        self.min_margin_s = min(self.min_margin_s, margin)
        if self.fault is not None:
            return self.divider
        if margin < cfg.min_margin_s:
            self.fault = (f"loop overrun: {gap_s * 1e3:.1f} ms between commands leaves"
                          f" {margin * 1e3:.1f} ms of the {cfg.watchdog_s * 1e3:.0f} ms watchdog")
            return self.divider
        window = self._late
        if len(window) == window.maxlen:
            self._late_n -= window[0]
        window.append(late)
        self._late_n += late
        self._span_s += gap_s
        self._span_ticks += 1
        self._span_late += late
        if self._late_n >= cfg.degrade_share * cfg.window:
            if self.divider >= cfg.max_divider:
                self.fault = (f"loop overrun: {self._late_n} of {len(window)} ticks late at"
                              f" 1/{self.divider} of the SYNC rate")
                return self.divider
            self.divider *= 2
            self.degradations += 1
            self._restart_window()
        elif self._span_s >= cfg.recover_s:
            if self.divider > 1 and self._span_late <= cfg.recover_share * self._span_ticks:
                self.divider //= 2
                self.recoveries += 1
                self._restart_window()
            else:
                self._span_s, self._span_ticks, self._span_late = 0.0, 0, 0
        return self.divider

    def _restart_window(self) -> None:
        self._late.clear()
        self._late_n = 0
        self._span_s, self._span_ticks, self._span_late = 0.0, 0, 0

    def reset(self) -> None:
        """Clear a latched fault and go back to the full rate (counters are kept)."""
        self.fault = None
        self.divider = 1
        self._restart_window()
        self.min_margin_s = self.config.watchdog_s

    @property
    def status(self) -> PacingStatus:
        """The current decision and counters."""
        window = self._late
        share = self._late_n / len(window) if window else 0.0
        return PacingStatus(self.divider, self.degradations, self.recoveries, share,
                            self.min_margin_s, self.fault)


__all__ = ["Pacing", "PacingConfig", "PacingStatus"]
