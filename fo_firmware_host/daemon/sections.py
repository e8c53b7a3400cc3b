"""Where the daemon's cycle spends its time: wall time per part, summed (docs/daemon.md).

    sections = CycleSections()
    sections.start()                 # top of the cycle
    ...; sections.lap("motion")      # after each part, in the order of SECTIONS
    sections.as_dict()               # {"motion": mean us per cycle, ...}

How it works: one ``perf_counter_ns`` per lap (~0.4 us), the time since the
previous lap added to that part's sum; ``as_dict`` divides by the cycles
counted. ``tick`` is the control loop's await: it holds the wait for the SYNC
(idle time), the session pump (read, deframe, decode, the module core) and
the law; the law's own share is the loop's ``compute`` histogram. Every
other part runs with the commands already on the wire (the loop sends them
inside ``tick``), so none of it adds to the host latency.
"""

from __future__ import annotations

import time
from typing import Final

SECTIONS: Final = ("intents", "motion", "tick", "supervise", "telemetry", "publish",
                   "live_shape", "api")
"""The daemon cycle's parts, in the order they run (:meth:`Daemon._cycle`)."""


class CycleSections:
    """Summed wall time of each part of the daemon's cycle."""

    def __init__(self) -> None:
        self.total_ns = dict.fromkeys(SECTIONS, 0)
        self.cycles = 0
        self._last = 0

    def start(self) -> None:
        """The top of a cycle."""
        self.cycles += 1
        self._last = time.perf_counter_ns()

    def lap(self, name: str) -> None:
        """Part ``name`` ended now."""
        now = time.perf_counter_ns()
        self.total_ns[name] += now - self._last
        self._last = now

    def reset(self) -> None:
        """Forget the sums (a bench's measuring window starts)."""
        self.total_ns = dict.fromkeys(SECTIONS, 0)
        self.cycles = 0

    def as_dict(self) -> dict[str, float]:
        """Mean microseconds per cycle of each part (0 before the first cycle)."""
        n = max(self.cycles, 1)
        return {name: round(ns / n / 1e3, 2) for name, ns in self.total_ns.items()}


__all__ = ["SECTIONS", "CycleSections"]
