"""``ModuleIO`` over a live ``ModuleSession``: the calibration procedure on the wire.

    io = await SessionIO.open("emu://?seed=5")         # or serial://..., can://...
    run = await Procedure(io, cfg).all()
    await io.close()

How it works. The procedure's current laws are pure callables; this adapter
paces them by the module's SYNC (docs/link.md, "Session"): one ``session.cycle``
per SYNC, which sends the commands computed from the previous feedback and
returns the next one, and at most one law call per SYNC. Nothing runs in the
background.

* **Board states.** Between steps (while the fits run, or the technician
  reads a prompt) the boards wait in PRE_OPERATIONAL: motors off, feedback
  on, no watchdog to starve. ``drive`` starts them (NMT START), runs the law,
  sends off-commands and returns them to PRE_OPERATIONAL; ``read_samples``
  listens in PRE_OPERATIONAL and sends nothing (a board that is not
  OPERATIONAL ignores commands and would see a gap in their sequence numbers).
* **Samples** are decoded by the module core's stage
  (``fo_firmware_host.module.arrays``): words held per board, motor counts
  unwrapped from 16 bits to int64 continuously over the whole session (across
  steps, so a trace never starts with a jump), and every sample stamped with
  the module's own time: SYNC index x SYNC period, never its arrival time (over
  a pty one read often carries several cycles, which would share a time stamp).
  On a real-time link the period is measured over at least ``prime_s`` of
  SYNCs before anything moves, then fixed for the run.
* **Classic CAN** carries the motor counts every SYNC (as CAN FD and serial do)
  and the measured currents only every ``slow_divider``-th SYNC, staggered by
  board (``protocol.schema.slow_due``). The law runs every SYNC, as on the other
  links (``dt`` is the SYNC period); each board's last currents are held until its
  next slow frame. The currents only enter the records (the laws servo on the
  motor counts), so the traces hold them stair-stepped at the slow rate.
* **Missing feedback.** A board that misses a SYNC is tolerated for
  ``max_missing`` SYNCs in a row: the law is not called and the last command
  is held (nothing is recorded: a trace holds only real samples). One more
  and every motor is stopped and :class:`FeedbackMissing` raised.
* **Board faults** (the core's verdict, ``fo_firmware_host.module.health``). A
  board in FAULT, with a stopping fault bit (watchdog, over-current, stuck
  motor, brown-out, internal), rebooted or offline: every motor is stopped,
  then :class:`BoardFaulted` raised, naming the board and the bits. Warning
  bits (ENCODER_INVALID, COMMAND_INVALID, SEQUENCE) do not stop the run (a
  magnet-less axis raises ENCODER_INVALID, and the fits name that axis
  ``MagnetMissing`` while the others go on); the warnings seen are kept in
  :attr:`warnings` for the report.
* **Abort.** :attr:`abort` (an :class:`AbortSwitch`: SIGINT, an abort key) is
  looked at every SYNC; when set, every motor is stopped at once and
  :class:`CalibrationAborted` raised. ``stop_all`` puts off-commands on the
  wire immediately (not at the next SYNC) and never raises.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.config import CurrentLaw, Row
from fo_firmware_host.calibration.record import Trace
from fo_firmware_host.errors import BoardError, BoardMissing, HostError, LinkLost
from fo_firmware_host.module.arrays import FeedbackArrays
from fo_firmware_host.module.health import Health, board_health
from fo_firmware_host.realtime import GcGuard
from fo_firmware_host.session import (
    BoardCommand,
    CycleResult,
    ModuleSession,
    make_command,
    make_off,
)
from protocol.errors import FOError
from protocol.schema import STOPPING_FAULTS, BoardState

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]



class FeedbackMissing(BoardError):
    """A board's feedback did not arrive for more SYNCs in a row than allowed."""


class BoardFaulted(BoardError):
    """A board latched a stopping fault, went to FAULT, rebooted or went offline."""


class CalibrationAborted(HostError):
    """The technician aborted the run (SIGINT or the abort key); every motor was stopped."""


@dataclass
class AbortSwitch:
    """Set from a signal handler or a key reader; the IO looks at it every SYNC."""

    requested: bool = False
    reason: str = ""

    def request(self, reason: str = "aborted") -> None:
        """Ask the run to stop (idempotent: the first reason wins)."""
        if not self.requested:
            self.reason = reason
        self.requested = True


@dataclass
class IOStats:
    """What the adapter counted."""

    syncs: int = 0
    law_calls: int = 0
    missing: int = 0
    """Board-SYNCs whose feedback did not arrive."""
    stops: int = 0
    warnings: set[tuple[int, str]] = field(default_factory=set)
    longest_gap_s: float = 0.0
    """The host's longest wait between two SYNC cycles while the boards ran (wall clock):
    what a board's watchdog fault is read against."""


class SessionIO:
    """:class:`~fo_firmware_host.calibration.config.ModuleIO` over a ``ModuleSession``."""

    def __init__(self, session: ModuleSession, *, max_missing: int = 3,
                 abort: AbortSwitch | None = None, prime_s: float = 0.5) -> None:
        nodes = sorted(session.expected or session.nodes())
        if not nodes:
            raise BoardMissing(0, "no boards answered (is the module on, and a CAN adapter at "
                                  "the bus's bit rate?)")
        counts = {session.boards[n].axis_count for n in nodes if n in session.boards}
        counts.discard(None)
        if len(counts) > 1:
            raise BoardError(nodes[0], f"boards have different axis counts {sorted(counts)}")  # type: ignore[type-var]
        k = int(next(iter(counts), None) or session.axes_per_board or 4)
        self.session = session
        self.nodes = nodes
        self.k = k
        self._n = k * max(nodes)
        self._slices = {n: slice((n - 1) * k, n * k) for n in nodes}
        self.max_missing = max_missing
        self.abort = abort or AbortSwitch()
        self.stats = IOStats()
        self.classic = bool(session.classic)
        period = session.sync_period or 0.001
        self._sync_dt = float(period)
        div = max(session.boards[n].slow_divider for n in nodes) if self.classic else 1
        self.slow_divider = int(div)  # SYNCs between a board's currents (classic CAN)
        # a simulated clock stamps arrivals exactly: the core's first estimate (4 SYNCs) is
        # the period; a real-time link is measured over ``prime_s``
        self._measure_period = not (session.core.sync_configured or session.link.lockstep)
        self._prime_s = prime_s
        self.arrays = FeedbackArrays(nodes, k, self._n, self._sync_dt, currents=True)
        self._fresh: set[int] = set()
        self._operational = False
        self._last_cycle: float | None = None
        #: (node, parameter, axis, value) to write back on close
        self._restore: list[tuple[int, str, int | None, float]] = []
        self.gc_guard: GcGuard | None = None
        self.closed = False
        self._quiet = False  # closing after an error: no second line (close)

    # ------------------------------------------------------------ opening / closing
    @classmethod
    async def open(cls, url: str, *, connect_timeout: float = 1.0,
                   board_current_limit_a: float | None = None,
                   slow_divider: int | None = None, clear_faults: bool = False,
                   abort: AbortSwitch | None = None, max_missing: int = 3,
                   gc_guard: GcGuard | None = None, **session_options: Any) -> SessionIO:
        """Open ``url``, connect, check the boards, leave them PRE_OPERATIONAL.

        ``board_current_limit_a``: written to every axis' ``current_limit_a`` as a second
        line behind the procedure's own clip (the earlier values are restored by
        :meth:`close`). ``slow_divider``: classic CAN only, written to every board (and
        restored by :meth:`close`).
        ``clear_faults``: clear latched faults first (otherwise a board in FAULT is
        refused with :class:`BoardFaulted`). ``gc_guard``: collects garbage between steps
        (boards idle), never inside one."""
        # a real-time link may pause a few tens of ms on a busy machine: the boards'
        # watchdogs (50 ms) judge that; no SYNC for 0.1 s means the link is gone
        session_options.setdefault("sync_timeout", 0.1)
        session = await ModuleSession.open(url, connect_timeout=connect_timeout,
                                           **session_options)
        try:
            nodes = session.nodes()
            faulted = {n: session.boards[n] for n in nodes
                       if session.boards[n].state is BoardState.FAULT
                       or session.boards[n].faults & STOPPING_FAULTS}
            if faulted and clear_faults:
                await session.clear_faults(sorted(faulted))
            elif faulted:
                n, view = next(iter(faulted.items()))
                bits = ", ".join(sorted(b.name for b in view.faults)) or "FAULT state"
                raise BoardFaulted(n, f"{view.label()} is faulted ({bits}): clear the faults "
                                      "first (--clear-faults)")
            await session.enter_pre_operational(nodes)
            restore: list[tuple[int, str, int | None, float]] = []
            if slow_divider is not None and session.classic:
                for n in nodes:
                    restore.append((n, "slow_divider", None,
                                    await session.read_param(n, "slow_divider")))
                    await session.write_param(n, "slow_divider", slow_divider)
            io = cls(session, abort=abort, max_missing=max_missing)
            io._restore = restore
            io.gc_guard = gc_guard
            if board_current_limit_a is not None:
                for n in nodes:
                    for a in range(io.k):
                        before = await session.read_param(n, "current_limit_a", a)
                        await session.write_param(n, "current_limit_a", board_current_limit_a,
                                                  a)
                        io._restore.append((n, "current_limit_a", a, before))
            await io._prime()
        except BaseException:
            await session.link.close()
            raise
        return io

    async def _prime(self) -> None:
        """Listen until a full sample came (motor counts known: the unwrapping starts there)
        and, unless configured, the SYNC period was measured (over ``prime_s`` in real
        time); fix it. The law's cycle is the module's SYNC period, never assumed."""
        first: int | None = None
        span = math.ceil(self._prime_s / self._sync_dt) if self._measure_period else 0
        full = False
        for _ in range(4 * self.slow_divider + self.max_missing + 8 + span):
            result = await self.session.cycle()
            full = (self._take(result) and self.arrays.have_motor) or full
            problem = self._judge(result)
            if problem is not None:
                raise problem
            first = result.index if first is None else first
            waited = result.index - first
            if full and waited >= span and (self.session.sync_period or waited >= 8):
                break
        if not full:
            raise FeedbackMissing(min(self.nodes), "no complete feedback after connecting")
        self._sync_dt = self.arrays.period = float(self.session.sync_period or self._sync_dt)

    async def close(self, *, after_error: bool = False) -> None:
        """Motors off, boards back to PRE_OPERATIONAL, board limits restored, link closed.

        ``after_error``: the run is ending with an error the user is shown; what closing
        then meets (the same dead link, a faulted board) is logged at debug level only,
        so the user sees one line."""
        if self.closed:
            return
        self.closed = True
        self._quiet = after_error
        try:
            await self.stop_all()
            await self._idle()
            for n, name, a, value in self._restore:
                await self.session.write_param(n, name, value, a)
        except FOError as exc:  # the link may be gone: the watchdogs do the rest
            log.log(logging.DEBUG if after_error else logging.WARNING,
                    "calibration close: %s", exc)
        finally:
            await self.session.link.close()

    # ------------------------------------------------------------ ModuleIO
    @property
    def n_axes(self) -> int:
        """Axes of the module (axes per board x highest node)."""
        return self._n

    @property
    def axes_per_board(self) -> int:
        """Axes each board drives."""
        return self.k

    @property
    def dt(self) -> float:
        """Period of the law's cycle (s): the SYNC period."""
        return self._sync_dt

    @property
    def warnings(self) -> set[tuple[int, str]]:
        """(node, fault bit name) of every non-stopping fault seen."""
        return self.stats.warnings

    async def board_serials(self) -> list[tuple[int, int]]:
        """(node, serial) of every board, from their BootUp announcements."""
        return [(n, int(self.session.boards[n].serial_number or 0)) for n in self.nodes]

    async def read_samples(self, n: int) -> Trace:
        """``n`` SYNCs with the boards PRE_OPERATIONAL (motors off): every SYNC's words and motor
        counts kept, currents held between classic CAN's slow SYNCs."""
        await self._idle()
        rows: list[tuple[float, NDArray[np.uint16], NDArray[np.int64], FloatArray]] = []
        zeros = np.zeros(self._n)
        while len(rows) < n:
            result = await self._cycle(())
            if result is None:
                continue
            arrays = self.arrays
            rows.append((arrays.t, arrays.words.astype(np.uint16), arrays.motor.copy(),
                         arrays.current.copy()))
        return Trace.from_rows([r[0] for r in rows], [r[1] for r in rows],
                               [r[2] for r in rows], [r[3] for r in rows], [zeros] * len(rows))

    async def drive(self, axes: Sequence[int], law: CurrentLaw, seconds: float) -> Trace:
        """Run ``law`` on ``axes`` (the others at 0 A) for at most ``seconds`` of module time."""
        cols = list(axes)
        await self._operate()
        t_rows: list[float] = []
        words: list[NDArray[np.uint16]] = []
        motor: list[NDArray[np.int64]] = []
        amps: list[FloatArray] = []
        cmds: list[FloatArray] = []
        command = np.zeros(self._n)
        pending = self._commands(command)
        t0: float | None = None
        max_syncs = max(1, math.ceil(seconds / self._sync_dt - 1e-9))
        try:
            for _ in range(max_syncs):
                result = await self._cycle(pending)
                if result is None:  # a board missed this SYNC, or a classic fast SYNC
                    continue
                arrays = self.arrays
                if t0 is None:
                    t0 = arrays.t
                row = Row(arrays.t, arrays.words.astype(np.uint16), arrays.motor.copy(),
                          arrays.current.copy())
                self.stats.law_calls += 1
                out = law(arrays.t - t0, row)
                if out is None:
                    break
                command = np.zeros(self._n)
                command[cols] = out
                t_rows.append(row.t)
                words.append(row.words)
                motor.append(row.motor_counts)
                amps.append(row.current_a)
                cmds.append(command)
                pending = self._commands(command)
        except BaseException:
            await self.stop_all()
            raise
        await self.stop_all()
        await self._idle()
        return Trace.from_rows(t_rows, words, motor, amps, cmds)

    async def stop_all(self) -> None:
        """Off-commands to every OPERATIONAL board, on the wire now; never raises."""
        self.stats.stops += 1
        try:
            offs = self._offs()
            if offs:
                await self.session.send_commands(offs)
        except FOError as exc:  # a lost link is the error the run ends with: said once
            quiet = self._quiet or isinstance(exc, LinkLost)
            log.log(logging.DEBUG if quiet else logging.WARNING,
                    "stop_all: %s (the boards' watchdogs stop the motors)", exc)

    # ------------------------------------------------------------ internals
    def _offs(self) -> list[BoardCommand]:
        boards = self.session.boards
        return [make_off(n, self.k) for n in self.nodes
                if n in boards and boards[n].state is BoardState.OPERATIONAL]

    def _commands(self, current: FloatArray) -> list[BoardCommand]:
        values = current.tolist()
        return [make_command(n, values[sl]) for n, sl in self._slices.items()]

    async def _operate(self) -> None:
        if not self._operational:
            # the boards' watchdog runs from the START: fed until every board confirms
            await self.session.start(self.nodes,
                                     feed=[make_off(n, self.k) for n in self.nodes])
            self._operational = True

    async def _idle(self) -> None:
        if self._operational:
            self._operational = False
            self._last_cycle = None
            await self.session.enter_pre_operational(self.nodes)
            if self.gc_guard is not None:
                self.gc_guard.idle()

    async def _cycle(self, commands: Iterable[BoardCommand]) -> CycleResult | None:
        """One SYNC: abort check, send, judge; the result if it brought a full sample."""
        if self.abort.requested:
            await self.stop_all()
            raise CalibrationAborted(f"calibration {self.abort.reason or 'aborted'}: "
                                     "every motor stopped")
        result = await self.session.cycle(commands if self._operational else ())
        self.stats.syncs += 1
        self._note_gap()
        full = self._take(result)
        problem = self._judge(result)
        if problem is not None:
            await self.stop_all()
            raise problem
        if result.missing or (self._operational and not full):
            return None
        return result

    def _note_gap(self) -> None:
        """The wall-clock gap since the previous cycle of a drive (boards operational)."""
        now = time.monotonic()
        if self._operational and self._last_cycle is not None:
            self.stats.longest_gap_s = max(self.stats.longest_gap_s, now - self._last_cycle)
        self._last_cycle = now if self._operational else None

    def _fault_said(self, node: int) -> str:
        """What ``node`` said of its latest fault (its FaultEvent: a WATCHDOG's detail is
        the ms since its last command) and the host's longest gap between cycles, so a
        watchdog tells whether the host or the link and module were late."""
        said = next((e.text.split(": ", 1)[-1] for e in reversed(self.session.events)
                     if e.node == node and e.kind == "fault"), None)
        gap = f"the host's longest gap between SYNC cycles {self.stats.longest_gap_s * 1e3:.1f} ms"
        return f" ({said}; {gap})" if said else f" ({gap})"

    def _judge(self, result: CycleResult) -> FOError | None:
        """The named error of a board fault or of too much missing feedback (None: fine)."""
        boards, stale = self.session.boards, self.arrays.stale
        self.stats.missing += len(result.missing)
        for i, n in enumerate(self.nodes):
            view = boards.get(n)
            verdict = board_health(result, view, n, stale=stale[i], max_stale=self.max_missing)
            for b in verdict.warnings:
                self.stats.warnings.add((n, b.name))
            if not verdict.stops:
                continue
            if verdict.health is Health.SILENT and n not in result.offline and \
                    view is not None and view.usable:
                return FeedbackMissing(n, f"{verdict.reason}; every motor stopped")
            label = view.label() if view is not None else f"board {n}"
            return BoardFaulted(n, f"{label} {verdict.reason}{self._fault_said(n)}; "
                                   "every motor stopped")
        return None

    def _take(self, result: CycleResult) -> bool:
        """Fold a result into the latest sample; True once every board has brought fresh
        motor counts since the last full sample (every SYNC; a frame that arrived one
        SYNC late still completes the set)."""
        self.arrays.take(result)
        self._fresh.update(n for n, fb in result.feedback.items() if fb.motor_counts is not None)
        if self._fresh.issuperset(self.nodes):
            self._fresh.clear()
            return True
        return False


__all__ = [
    "STOPPING_FAULTS",
    "AbortSwitch",
    "BoardFaulted",
    "CalibrationAborted",
    "FeedbackMissing",
    "IOStats",
    "SessionIO",
]
