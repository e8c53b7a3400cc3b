"""What the daemon reports: status figures and the per-cycle telemetry record.

How it works: the figures come from the stats classes themselves
(``LinkStats.as_dict``, ``Histogram.summary``) over the newest
:data:`RECENT` samples, so a status request costs tens of microseconds
between two cycles instead of the milliseconds a full-ring percentile takes.
:class:`TickRecorder` turns each loop tick into one telemetry record (to the
writer process's ring when telemetry is on, and kept as the newest record for the
telemetry events). :class:`RateWindow` gives the loop rate over the last
second of ticks. :class:`StatusReport` builds the ``status`` reply and the
module figures of the telemetry events from the daemon's parts; its costly
part (percentiles, board list, table) is cached for :data:`STATUS_CACHE_S`.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from fo_firmware_host.control.loop import LoopStats, LoopTick
from fo_firmware_host.daemon.telemetry import STATE_CODE, RecordRing, TelemetryWriter
from fo_firmware_host.link import LinkStats
from fo_firmware_host.session import BoardView

from .config import ModuleLayout
from .state import FaultFlag, State

if TYPE_CHECKING:
    from fo_firmware_host.compliance.render import RenderState

    from .service import Daemon

RECENT = 2048
"""Samples the status percentiles look at (the newest ~2 s at 1 kHz)."""
STATUS_CACHE_S = 0.5
"""The costly parts of a status reply (percentiles, boards, table) are this fresh."""
_NAN = float("nan")
LINK_ERRORS = ("crc_errors", "decode_errors", "axis_count_errors", "rx_overflows", "tx_errors",
               "timeouts", "missing_feedback")


def link_figures(stats: LinkStats) -> dict[str, Any]:
    """The link's counters and recent latency summaries."""
    return stats.as_dict(last=RECENT)


def link_errors(stats: LinkStats) -> int:
    """Sum of the link's error counters (no latency summaries: cheap for every telemetry event;
    :func:`link_figures` takes a millisecond)."""
    return sum(int(getattr(stats, k)) for k in LINK_ERRORS)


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
        self._ring = RecordRing(1, layout.n_axes, layout.boards)
        self._any = False
        self._first = layout.first_node
        self._nodes = tuple(layout.nodes)
        self._state: tuple[State, int] | None = None
        """The last state and its code (an enum's hash is a Python call: ~1.5 k
        instructions a record)"""
        self._faults: tuple[tuple[int, int, int], tuple[int, ...]] | None = None
        """The board fault words and what they were read at: the board views' change
        count (``BoardView.changes`` counts every write of a fault word), the mapping and
        its size"""

    def record(self, tick: LoopTick, boards: Mapping[int, BoardView], state: State,
               faults: FaultFlag, render: RenderState | None = None) -> None:
        """One record for ``tick`` (``render``: the compliant render's cycle, if any); with
        no writer it is kept for :meth:`last_record`."""
        tel = self.telemetry
        ring, slot = (self._ring, 0) if tel is None else (tel.ring, tel.reserve())
        if slot is not None:  # None: the writer's queue is full (it counted the drop)
            missing = 0
            for node in tick.missing_boards:
                missing |= 1 << (node - self._first)
            latency = tick.latency_s
            known = self._state
            if known is None or known[0] is not state:
                known = self._state = (state, STATE_CODE[state])
            at = (BoardView.changes, id(boards), len(boards))
            words = self._faults
            if words is None or words[0] != at:
                words = self._faults = (at, tuple(
                    boards[n].fault_word if n in boards else 0 for n in self._nodes))
            # by position, in put's order (keywords cost a look-up each); the render's
            # fields inline (a dict of them, merged into the call, cost ~1 us)
            ring.put(
                slot, time.time(), tick.cycle, tick.setpoint_rad, tick.measured_rad,
                tick.tension_n, tick.current_a, tick.words, tick.status, tick.late, known[1],
                int(faults), missing, _NAN if latency is None else latency * 1e6,
                tick.divider, tick.degradations, words[1], tick.measured_current_a,
                (render.node or 0) if render is not None else 0,
                render.force_n if render is not None else None,
                render.press_n if render is not None else _NAN,
                render.indent_m if render is not None else _NAN)
            if tel is not None:
                tel.commit()
        self._any = True
        self.rate.add(tick.t, tick.cycle)

    def last_record(self) -> np.void | None:
        """The newest record as a telemetry row (None before the first tick)."""
        if self.telemetry is not None:
            return self.telemetry.last_record()
        return self._ring.rows(0, 1)[0] if self._any else None


class StatusReport:
    """The ``status`` reply and the module figures of telemetry events, from a daemon."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self._cache: tuple[float, Any, dict[str, Any]] | None = None

    def forget(self) -> None:
        """Drop the cached part (the table changed)."""
        self._cache = None

    def status(self) -> dict[str, Any]:
        """State, reason, limits, module, loop figures, pacing (the overrun policy's
        divider and counts), table, motion, live shape, grant."""
        d = self.daemon
        out: dict[str, Any] = d.state_result()
        out["link"] = d.cfg.link
        out["calibration"] = d.calibration_source
        out["time"] = d.now
        out["limits"] = {"joint_rad": d.motion.joint_limit.tolist(),
                         "velocity_rad_s": d.cfg.limits.velocity_rad_s,
                         "acceleration_rad_s2": d.cfg.limits.acceleration_rad_s2,
                         "tension_max_n": float(np.max(d.axis_cal.tension_max_n))}
        now = time.monotonic()
        cached = self._cache
        if cached is not None and now - cached[0] < STATUS_CACHE_S and cached[1] is d.session:
            out.update(cached[2])
        else:
            heavy = self._heavy()
            out.update(heavy)
            self._cache = (now, d.session, heavy)
        out["estop_latency_cycles"] = list(d.estop_latency_cycles[-10:])
        out["links_lost"] = d.links_lost
        out["startup_check"] = d.startup.as_dict() if d.startup is not None else None
        out["tap"] = d.tap.as_dict() if d.tap is not None else None
        degraded = d.loop.degraded if d.loop is not None else None
        out["degraded"] = {"policy": d.cfg.control.degraded,
                           **(degraded.as_dict() if degraded is not None else {"axes": []})}
        out["motion"] = d.motion.player.describe(d.now)
        out["render"] = d.render.as_dict()
        out["settle"] = d.live.settle.as_dict()
        report = d.live.report
        out["shape"] = report.as_dict() if report is not None else None
        out["shape_hz"] = d.live.shape_hz
        loop = d.loop
        out["pacing"] = loop.pacing.status.as_dict() if loop is not None else None
        grant = d.realtime_grant
        out["realtime"] = grant.as_dict() if grant is not None else None
        tel = d.telemetry
        if tel is not None:
            out["telemetry"] = {"run": tel.run, "records": tel.written, "queued": tel.queued,
                                "dropped": tel.dropped, "writer_alive": tel.alive}
        return out

    def _heavy(self) -> dict[str, Any]:
        d = self.daemon
        loop, session = d.loop, d.session
        out: dict[str, Any] = {}
        if session is not None:
            out["module"] = {"boards": board_list(session.boards),
                             "link": link_figures(session.stats)}
        if loop is not None:
            out["loop"] = {**loop_figures(loop.stats), "loop_hz": d.recorder.rate.hz(),
                           "late_run": d.supervisor.late_run,
                           "sections_us": d.sections.as_dict(),
                           "faulted_boards": sorted(loop.faulted_boards), "safe": loop.safe}
        index = d.motion.index
        out["table"] = index.summary() if index is not None else None
        return out

    def module(self) -> dict[str, Any]:
        """The module-level figures of a telemetry event (what `fo ctl watch` shows)."""
        d = self.daemon
        loop, session = d.loop, d.session
        out: dict[str, Any] = {
            "state": d.sm.state.value, "reason": d.sm.reason,
            "loop_hz": d.recorder.rate.hz(),
            "late_cycles": loop.stats.late if loop is not None else 0,
            "link_errors": link_errors(session.stats) if session else 0,
            "telemetry_dropped": d.telemetry.dropped if d.telemetry is not None else 0,
            "motion": d.motion.player.describe(d.now),
            "degraded_axes": (np.flatnonzero(loop.degraded.degraded).tolist()
                              if loop is not None and loop.degraded is not None else []),
            "render": d.render.as_dict(),
        }
        report = d.live.report
        if report is not None:
            out["shape"] = {k: v for k, v in report.as_dict().items()
                            if k not in ("nodes_mm", "joints")}
        return out


__all__ = ["RECENT", "STATUS_CACHE_S", "RateWindow", "StatusReport", "TickRecorder",
           "board_list", "link_errors", "link_figures", "loop_figures"]
