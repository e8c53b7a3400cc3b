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
* **Motor counts** come as 16-bit counters; they are unwrapped here to int64,
  continuously over the whole session (across steps, so a trace never starts
  with a jump), from the first sample on.
* **Classic CAN** carries the motor counts and currents only every
  ``slow_divider``-th SYNC. Decision: the law runs at the *slow rate*. It is
  called once per full sample (every board has brought fresh motor counts:
  a slow frame that arrives one SYNC late still completes the set; currents
  are folded in as they come), its command is re-sent on the SYNCs in
  between (they feed the watchdogs), and :attr:`dt` is ``slow_divider`` SYNC periods, so
  the laws' integrators and the fits see a module with a slower but true
  cycle. Holding the last counts and calling the law every SYNC was rejected:
  stair-stepped motor counts wreck the speed estimates of the pushes and the
  D term of the sweep servo, and the recorded traces would hold repeated
  values the fits would take for stiction. ``read_samples`` (motors at 0 A)
  keeps every SYNC's words with the last counts and currents held. Pass
  ``slow_divider=`` to :meth:`SessionIO.open` to lower the divider on the
  boards (parameter write) where the bus carries it.
* **Missing feedback.** A board that misses a SYNC is tolerated for
  ``max_missing`` SYNCs in a row: the law is not called and the last command
  is held (nothing is recorded: a trace holds only real samples). One more
  and every motor is stopped and :class:`FeedbackMissing` raised.
* **Board faults.** A board in FAULT, with a stopping fault bit (watchdog,
  over-current, stuck motor, brown-out, internal), rebooted or offline: every
  motor is stopped, then :class:`BoardFaulted` raised, naming the board and
  the bits. ENCODER_INVALID is only a warning (a magnet-less axis raises it,
  and the fits name that axis ``MagnetMissing`` while the others go on); the
  warnings seen are kept in :attr:`warnings` for the report.
* **Abort.** :attr:`abort` (an :class:`AbortSwitch`: SIGINT, an abort key) is
  looked at every SYNC; when set, every motor is stopped at once and
  :class:`CalibrationAborted` raised. ``stop_all`` puts off-commands on the
  wire immediately (not at the next SYNC) and never raises.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.procedure import CurrentLaw, Row
from fo_firmware_host.calibration.record import Trace
from fo_firmware_host.errors import BoardError, BoardMissing, HostError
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


def _s16(values: Sequence[int]) -> NDArray[np.int64]:
    return (np.asarray(values, dtype=np.int64) + 0x8000) % 0x10000 - 0x8000


class SessionIO:
    """:class:`~fo_firmware_host.calibration.procedure.ModuleIO` over a ``ModuleSession``."""

    def __init__(self, session: ModuleSession, *, max_missing: int = 3,
                 abort: AbortSwitch | None = None) -> None:
        nodes = sorted(session.expected or session.nodes())
        if not nodes:
            raise BoardMissing(0, "no boards answered")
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
        self.slow_divider = int(div)
        self._words = np.zeros(self._n, dtype=np.uint16)
        self._raw16 = np.zeros(self._n, dtype=np.int64)
        self._motor = np.zeros(self._n, dtype=np.int64)
        self._current = np.zeros(self._n)
        self._seen_motor = False
        self._unwrapping: set[int] = set()
        self._fresh: set[int] = set()
        self._missing_run = dict.fromkeys(nodes, 0)
        self._operational = False
        self._restore_limits: list[tuple[int, int, float]] = []
        self.closed = False

    # ------------------------------------------------------------ opening / closing
    @classmethod
    async def open(cls, url: str, *, connect_timeout: float = 1.0,
                   board_current_limit_a: float | None = None,
                   slow_divider: int | None = None, clear_faults: bool = False,
                   abort: AbortSwitch | None = None, max_missing: int = 3,
                   **session_options: Any) -> SessionIO:
        """Open ``url``, connect, check the boards, leave them PRE_OPERATIONAL.

        ``board_current_limit_a``: written to every axis' ``current_limit_a`` as a second
        line behind the procedure's own clip (the earlier values are restored by
        :meth:`close`). ``slow_divider``: classic CAN only, written to every board.
        ``clear_faults``: clear latched faults first (otherwise a board in FAULT is
        refused with :class:`BoardFaulted`)."""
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
            if slow_divider is not None and session.classic:
                for n in nodes:
                    await session.write_param(n, "slow_divider", slow_divider)
            io = cls(session, abort=abort, max_missing=max_missing)
            if board_current_limit_a is not None:
                for n in nodes:
                    for a in range(io.k):
                        before = await session.read_param(n, "current_limit_a", a)
                        await session.write_param(n, "current_limit_a", board_current_limit_a,
                                                  a)
                        io._restore_limits.append((n, a, before))
            await io._prime()
        except BaseException:
            await session.link.close()
            raise
        return io

    async def _prime(self) -> None:
        """Listen until a full sample came (motor counts known): the unwrapping starts there."""
        for _ in range(4 * self.slow_divider + self.max_missing + 2):
            result = await self.session.cycle()
            problem = self._judge(result)
            if problem is not None:
                raise problem
            if self._take(result) and self._seen_motor:
                return
        raise FeedbackMissing(min(self.nodes), "no complete feedback after connecting")

    async def close(self) -> None:
        """Motors off, boards back to PRE_OPERATIONAL, board limits restored, link closed."""
        if self.closed:
            return
        self.closed = True
        try:
            await self.stop_all()
            await self._idle()
            for n, a, value in self._restore_limits:
                await self.session.write_param(n, "current_limit_a", value, a)
        except FOError as exc:  # the link may be gone: the watchdogs do the rest
            log.warning("calibration close: %s", exc)
        finally:
            await self.session.link.close()

    # ------------------------------------------------------------ ModuleIO
    @property
    def n_axes(self) -> int:
        """Axes of the module (axes per board x highest node)."""
        return self._n

    @property
    def dt(self) -> float:
        """Period of the law's cycle (s): the SYNC period, times slow_divider on classic CAN."""
        return self._sync_dt * self.slow_divider

    @property
    def warnings(self) -> set[tuple[int, str]]:
        """(node, fault bit name) of every non-stopping fault seen."""
        return self.stats.warnings

    async def board_serials(self) -> list[tuple[int, int]]:
        """(node, serial) of every board, from their BootUp announcements."""
        return [(n, int(self.session.boards[n].serial_number or 0)) for n in self.nodes]

    async def read_samples(self, n: int) -> Trace:
        """``n`` SYNCs with the boards PRE_OPERATIONAL (motors off): every SYNC's words kept,
        motor counts and currents held between classic CAN's slow SYNCs."""
        await self._idle()
        rows: list[tuple[float, NDArray[np.uint16], NDArray[np.int64], FloatArray]] = []
        zeros = np.zeros(self._n)
        while len(rows) < n:
            result = await self._cycle(())
            if result is None:
                continue
            rows.append((result.t_sync, self._words.copy(), self._motor.copy(),
                         self._current.copy()))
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
                if t0 is None:
                    t0 = result.t_sync
                row = Row(result.t_sync, self._words.copy(), self._motor.copy(),
                          self._current.copy())
                self.stats.law_calls += 1
                out = law(result.t_sync - t0, row)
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
        except FOError as exc:
            log.warning("stop_all: %s (the boards' watchdogs stop the motors)", exc)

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
            await self.session.start(self.nodes)
            self._operational = True

    async def _idle(self) -> None:
        if self._operational:
            self._operational = False
            await self.session.enter_pre_operational(self.nodes)

    async def _cycle(self, commands: Iterable[BoardCommand]) -> CycleResult | None:
        """One SYNC: abort check, send, judge; the result if it brought a full sample."""
        if self.abort.requested:
            await self.stop_all()
            raise CalibrationAborted(f"calibration {self.abort.reason or 'aborted'}: "
                                     "every motor stopped")
        result = await self.session.cycle(commands if self._operational else ())
        self.stats.syncs += 1
        problem = self._judge(result)
        if problem is not None:
            await self.stop_all()
            raise problem
        full = self._take(result)
        if result.missing or (self._operational and not full):
            return None
        return result

    def _judge(self, result: CycleResult) -> FOError | None:
        """The named error of a board fault or of too much missing feedback (None: fine)."""
        boards = self.session.boards
        for n in self.nodes:
            view = boards.get(n)
            bits = result.faults.get(n, frozenset())
            stopping = bits & STOPPING_FAULTS
            for b in bits - STOPPING_FAULTS:
                self.stats.warnings.add((n, b.name))
            why = ""
            if n in result.rebooted:
                why = "rebooted"
            elif n in result.offline:
                why = "went offline"
            elif stopping:
                why = "latched " + ", ".join(sorted(b.name for b in stopping))
            elif view is not None and view.state is BoardState.FAULT:
                why = "in FAULT (" + (", ".join(sorted(b.name for b in bits)) or "no bits") + ")"
            if why:
                label = view.label() if view is not None else f"board {n}"
                return BoardFaulted(n, f"{label} {why}; every motor stopped")
            if n in result.missing:
                self.stats.missing += 1
                self._missing_run[n] += 1
                if self._missing_run[n] > self.max_missing:
                    return FeedbackMissing(n, f"no feedback for {self._missing_run[n]} SYNCs "
                                              "in a row; every motor stopped")
            else:
                self._missing_run[n] = 0
        return None

    def _take(self, result: CycleResult) -> bool:
        """Fold a result into the latest sample; True once every board has brought fresh
        motor counts since the last full sample (every SYNC on CAN FD and serial; on
        classic CAN a slow frame that arrived one SYNC late still completes the set)."""
        for n, fb in result.feedback.items():
            sl = self._slices.get(n)
            if sl is None:
                continue
            self._words[sl] = fb.words[: self.k]
            if fb.currents is not None:
                self._current[sl] = fb.currents[: self.k]
            if fb.motor_counts is None:
                continue
            raw = _s16(fb.motor_counts[: self.k])
            if n in self._unwrapping:
                delta = (raw - self._raw16[sl] + 0x8000) % 0x10000 - 0x8000
                self._motor[sl] += delta
            else:
                self._motor[sl] = raw
                self._unwrapping.add(n)
            self._raw16[sl] = raw
            self._fresh.add(n)
        if self._fresh.issuperset(self.nodes):
            self._fresh.clear()
            self._seen_motor = True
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
