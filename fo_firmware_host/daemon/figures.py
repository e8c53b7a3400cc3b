"""What the daemon reports: status figures and the per-cycle telemetry record.

How it works: the figures come from the stats classes themselves
(``LinkStats.as_dict``, ``Histogram.summary``) over the newest
:data:`RECENT` samples, so a status request costs tens of microseconds
between two cycles instead of the milliseconds a full-ring percentile takes.
:class:`TickRecorder` turns each loop tick into one telemetry record (to the
writer thread when telemetry is on, and kept as the newest record for the
telemetry events). :class:`RateWindow` gives the loop rate over the last
second of ticks. See docs/daemon.md ("Status").
"""

from __future__ import annotations

import collections
import dataclasses
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from fo_firmware_host.control.loop import LoopStats, LoopTick
from fo_firmware_host.daemon.telemetry import STATE_CODE, TelemetryWriter, record_dtype
from fo_firmware_host.link import LinkStats
from fo_firmware_host.session import BoardView
from protocol import as5040

from .config import ModuleLayout
from .state import FaultFlag, State

RECENT = 2048
"""Samples the status percentiles look at (the newest ~2 s at 1 kHz)."""
LINK_ERRORS = ("crc_errors", "decode_errors", "rx_overflows", "tx_errors", "timeouts",
               "missing_feedback")


def link_figures(stats: LinkStats) -> dict[str, Any]:
    """The link's counters and recent latency summaries."""
    return stats.as_dict(last=RECENT)


def link_errors(figures: Mapping[str, Any]) -> int:
    """Sum of the error counters of :func:`link_figures`."""
    return sum(int(figures.get(k, 0)) for k in LINK_ERRORS)


def loop_figures(stats: LoopStats) -> dict[str, Any]:
    """The loop's counters (``LoopStats``) and recent latency/compute summaries."""
    out: dict[str, Any] = {f.name: getattr(stats, f.name) for f in dataclasses.fields(stats)
                           if isinstance(getattr(stats, f.name), int)}
    out["latency"] = stats.latency.summary(RECENT)
    out["compute"] = stats.compute.summary(RECENT)
    return out


def board_list(boards: Mapping[int, BoardView]) -> list[dict[str, Any]]:
    """One entry per board: node, serial, state, online, latched fault bits."""
    return [{"node": n, "serial": v.serial_number,
             "state": v.state.name.lower() if v.state is not None else None,
             "online": v.online, "faults": sorted(b.name for b in v.faults)}
            for n, v in sorted(boards.items())]


class RateWindow:
    """Loop rate (Hz) over the newest ~1000 ticks."""

    def __init__(self, size: int = 1001) -> None:
        self._window: collections.deque[tuple[float, int]] = collections.deque(maxlen=size)

    def add(self, t: float, cycle: int) -> None:
        self._window.append((t, cycle))

    def hz(self) -> float | None:
        w = self._window
        if len(w) < 2 or w[-1][0] <= w[0][0]:
            return None
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])


class TickRecorder:
    """Loop ticks -> telemetry records (the writer's, or the newest one kept here)."""

    def __init__(self, layout: ModuleLayout, telemetry: TelemetryWriter | None) -> None:
        self.layout = layout
        self.telemetry = telemetry
        self.rate = RateWindow()
        self._record: dict[str, Any] | None = None

    def record(self, tick: LoopTick, boards: Mapping[int, BoardView], state: State,
               faults: FaultFlag) -> None:
        """One record for ``tick``."""
        missing = 0
        for node in tick.missing_boards:
            missing |= 1 << (node - self.layout.first_node)
        board_faults = np.array([boards[n].fault_word if n in boards else 0
                                 for n in self.layout.nodes], np.uint16)
        words = tick.words
        latency = tick.latency_s
        rec: dict[str, Any] = {
            "time": time.time(), "cycle": tick.cycle, "setpoint": tick.setpoint_rad,
            "angle": tick.measured_rad, "tension": tick.tension_n, "current": tick.current_a,
            "encoder": words, "verdict": as5040.verdicts_of(words), "status": tick.status,
            "late": tick.late, "state": STATE_CODE[state], "faults": int(faults),
            "missing": missing,
            "latency_us": float("nan") if latency is None else latency * 1e6,
            "board_faults": board_faults,
        }
        self._record = rec
        self.rate.add(tick.t, tick.cycle)
        if self.telemetry is not None:
            self.telemetry.append(**rec)

    def last_record(self) -> np.void | None:
        """The newest record as a telemetry row (None before the first tick)."""
        if self.telemetry is not None:
            return self.telemetry.last_record()
        if self._record is None:
            return None
        row = np.zeros(1, record_dtype(self.layout.n_axes, self.layout.boards))
        for key, value in self._record.items():
            row[key] = value
        return row[0]


__all__ = ["RECENT", "RateWindow", "TickRecorder", "board_list", "link_errors",
           "link_figures", "loop_figures"]
