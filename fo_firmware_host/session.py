"""One motor module as the host sees it: its boards, their states, and one control tick.

    session = await ModuleSession.open("emu://", boards=range(1, 7))
    await session.start()
    result = await session.cycle()                       # the first feedback
    while running:
        cmds = [make_command(n, currents[n]) for n in session.nodes()]
        result = await session.cycle(cmds)               # answer it, get the next

How it works. The session is a thin pump around the pure
:class:`~fo_firmware_host.module.core.ModuleCore` (h11's shape): it owns the
link, the lock and the deadlines; the core owns the view (boards, lifecycle,
SYNC slots, parameter replies, command numbering). Nothing runs in the
background: every record is handed to ``core.receive`` inside an awaited call
(``cycle``, a parameter request, ``connect``). ``make_command`` builds a
:class:`BoardCommand` (pure); ``cycle(commands)`` sends them (plus the SYNC
when the host is the clock), waits for the next SYNC (or feedback that proves
one happened), collects every expected board's feedback until a deadline (the
next SYNC at the latest) and returns a :class:`CycleResult`. Only these
commands feed the boards' watchdogs (and, while an NMT START or CLEAR_FAULT
waits for its confirmation, the caller's ``feed``: the same OFF commands a
cycle would send).

Every wait has a deadline on the link's clock (``link.now()``: simulated
time on a lockstep emulator). A lost link raises
:class:`~fo_firmware_host.errors.LinkLost` out of whatever call was waiting;
motion stops because the commands stop (the boards' watchdogs do the rest),
and :meth:`reconnect` brings the session back (docs/link.md).
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from fo_firmware_host.errors import (
    BoardMissing,
    BoardRefused,
    BoardSchemaMismatch,
    BoardStateError,
    BoardTimeout,
    LinkLost,
    LinkTimeout,
    ParamRefused,
)
from fo_firmware_host.link import Link, LinkStats, open_link
from fo_firmware_host.link.cframing import SteadyReceiver
from fo_firmware_host.module.core import SUPPORTED_FIRMWARE_MAJOR, ModuleCore
from fo_firmware_host.module.values import (
    BoardCommand,
    BoardFeedback,
    BoardView,
    CommandBlock,
    CycleResult,
    SessionEvent,
    TickCommands,
    decode_faults,
    make_command,
    make_off,
)
from protocol import codec
from protocol.errors import LocalProtocolError
from protocol.ids import Record
from protocol.link_url import LinkSpec
from protocol.schema import (
    BOARD_AXIS,
    PARAMETERS,
    PARAMETERS_BY_INDEX,
    PARAMETERS_BY_NAME,
    BoardState,
    Nmt,
    NmtCommand,
    ParamError,
    Parameter,
    ParamRead,
    ParamReply,
    ParamWrite,
)

_OK = ParamError.OK
#: a parameter request is sent again this many times when no reply comes in its share of
#: the timeout (a frame lost on the link, a board busy in a reboot)
_PARAM_RETRIES = 2


class ModuleSession:
    """The host's session with one motor module over one :class:`Link`."""

    def __init__(self, link: Link, *, boards: Iterable[int] | None = None,
                 axes_per_board: int | None = None, silence_timeout: float = 0.35,
                 sync_timeout: float | None = None, feedback_timeout: float | None = None,
                 host_sync: bool | None = None, sync_hz: float | None = None) -> None:
        """``boards``: the node ids expected (None: whatever answers). ``host_sync``: the
        host sends SYNC (None: decided at connect, by whether the module sends any).
        ``sync_hz``: the module's SYNC rate (None: measured)."""
        self.link = link
        self.core = ModuleCore(link.stats, classic=link.classic, expected=boards,
                               axes_per_board=axes_per_board, silence_timeout=silence_timeout,
                               sync_period=1.0 / sync_hz if sync_hz else None)
        self.host_sync = host_sync
        self._sync_timeout = sync_timeout
        self._feedback_timeout = feedback_timeout
        self._lock = asyncio.Lock()
        #: the steady cycle in one C call where the link has it (False: always the
        #: general path, the reference it matches)
        self.steady = True
        #: cycles the steady path took
        self.steady_cycles = 0
        self._receiver: SteadyReceiver | None = None
        self._receiver_plan: tuple[tuple[int, ...], int] | None = None
        #: the board sets and node tuple of the last block checked (every board identified)
        self._checked: tuple[object, tuple[int, ...]] | None = None

    # ------------------------------------------------------------ opening
    @classmethod
    async def open(cls, url: str | LinkSpec, *, connect_timeout: float = 1.0,
                   require_all: bool = True, link_options: Mapping[str, Any] | None = None,
                   **options: Any) -> ModuleSession:
        """Open the link ``url`` names, then :meth:`connect`."""
        link = await open_link(url, **dict(link_options or {}))
        session = cls(link, **options)
        try:
            await session.connect(connect_timeout, require_all=require_all)
        except BaseException:
            await link.close()
            raise
        return session

    @property
    def stats(self) -> LinkStats:
        """The link's and this session's counters."""
        return self.link.stats

    @property
    def classic(self) -> bool:
        """The boards use the classic CAN layout."""
        return self.link.classic

    @property
    def sync_period(self) -> float | None:
        """The SYNC period (s): configured, or measured from SYNC arrivals."""
        return self.core.sync_period

    @property
    def boards(self) -> dict[int, BoardView]:
        """The view of every board heard, by node."""
        return self.core.boards

    @property
    def expected(self) -> frozenset[int] | None:
        """The node ids expected (None: whatever answers)."""
        return self.core.expected

    @property
    def axes_per_board(self) -> int | None:
        """Axes every board must have (None: any)."""
        return self.core.axes_per_board

    @property
    def events(self) -> Any:
        """The last 1000 :class:`SessionEvent` (a deque)."""
        return self.core.events

    @property
    def on_event(self) -> Callable[[SessionEvent], None] | None:
        """Called with every new :class:`SessionEvent`."""
        return self.core.on_event

    @on_event.setter
    def on_event(self, callback: Callable[[SessionEvent], None] | None) -> None:
        self.core.on_event = callback

    def nodes(self) -> list[int]:
        """Usable boards, in node order."""
        return self.core.nodes()

    def _usable(self, node: int) -> BoardView:
        view = self.core.boards.get(node)
        if view is None or not view.identified:
            reason = view.refused if view is not None and view.refused else "not connected"
            raise BoardStateError(node, reason)
        return view

    # ------------------------------------------------------------ pumping
    def _drain(self) -> None:
        link, receive = self.link, self.core.receive
        while (item := link.recv_item_nowait()) is not None:
            receive(*item)

    async def _pump_until(self, done: Callable[[], bool], deadline: float) -> bool:
        """Hand records (and runs) to the core until ``done()`` or ``deadline`` (link
        clock)."""
        link, receive, nowait = self.link, self.core.receive, self.link.recv_item_nowait
        while not done():
            item = nowait()  # what one read brought, without an await per record
            if item is None:
                item = await link.recv_item(deadline)
                if item is None:
                    return done()
            receive(*item)
        return True

    # ------------------------------------------------------------ connect
    async def connect(self, timeout: float = 1.0, *, require_all: bool = True
                      ) -> dict[int, BoardView]:
        """Find the boards: BootUps and heartbeats; a board heard only by heartbeat is asked
        to re-announce (NMT reset). Checks fingerprint, firmware and axes. With
        ``require_all`` a missing or refused expected board raises
        (:class:`BoardMissing`, :class:`BoardRefused`); otherwise they are left out."""
        async with self._lock:
            link = self.link
            now = link.now()
            deadline = now + timeout
            listen_until = now + min(timeout / 2, 0.15)
            expected = self.expected

            def complete() -> bool:
                return expected is not None and all(
                    n in self.boards and self.boards[n].fingerprint is not None for n in expected)

            await self._pump_until(complete, listen_until)
            if not complete():
                await self._pump_until(lambda: False, listen_until)
            unknown = [n for n, b in self.boards.items() if b.fingerprint is None]
            if expected is not None:
                unknown += [n for n in expected if n not in self.boards]
            if unknown:
                await link.send([codec.encode(Nmt(node=0, command=NmtCommand.RESET, target=n))
                                 for n in sorted(set(unknown))])
                for n in unknown:
                    self.core.view(n).state = BoardState.BOOTING

                def announced() -> bool:
                    return all(self.boards[n].fingerprint is not None for n in unknown)

                await self._pump_until(announced, deadline)
            if self.host_sync is None:
                self.host_sync = not self.core.seen_sync
            self.core.settle()
            self.core.check_silence(link.now())
        if require_all:
            self._require(expected)
        return dict(self.boards)

    def _require(self, expected: frozenset[int] | None) -> None:
        for node in sorted(expected or self.boards):
            view = self.boards.get(node)
            if view is None or not view.online or view.fingerprint is None:
                raise BoardMissing(node, "expected but not heard (no BootUp or heartbeat)")
            if view.refused is not None:
                cls = BoardSchemaMismatch if "fingerprint" in view.refused else BoardRefused
                raise cls(node, view.refused)

    async def reconnect(self, timeout: float = 5.0, *, require_all: bool = True
                        ) -> dict[int, BoardView]:
        """After LinkLost: reopen the link (serial: wait for the port to return), forget
        the old view and connect again."""
        await self.link.reopen(timeout)
        self.core.forget()
        return await self.connect(min(timeout, 1.0), require_all=require_all)

    async def close(self) -> None:
        """Close the link."""
        await self.link.close()

    async def __aenter__(self) -> ModuleSession:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------ NMT
    async def _nmt(self, command: NmtCommand, nodes: Iterable[int] | None,
                   until: Callable[[BoardView], bool] | None, timeout: float,
                   feed: Iterable[BoardCommand] = ()) -> None:
        targets = sorted(nodes) if nodes is not None else self.nodes()
        for n in targets:
            self._usable(n)
        everyone = nodes is None
        records = [codec.encode(Nmt(node=0, command=command, target=0 if everyone else n))
                   for n in ([0] if everyone else targets)]
        feed = list(feed)
        for cmd in feed:
            self._usable(cmd.node)
        async with self._lock:
            await self.link.send(records + self.core.encode_commands(feed))
            # the view moves when the board's heartbeat confirms the new state, not before
            if until is None:
                return
            views = [self.boards[n] for n in targets]

            def confirmed() -> bool:
                return all(until(v) for v in views)

            retries = 0 if command is NmtCommand.RESET else 3  # a lost NMT is sent again
            if not await self._await_resending(records, confirmed, timeout, retries, feed):
                bad = next(v for v in views if not until(v))
                state = bad.state.name if bad.state is not None else "unknown"
                raise BoardTimeout(bad.node, f"{command.name} not confirmed within"
                                   f" {timeout * 1000:.0f} ms (state {state})")

    async def _await_resending(self, records: list[Record], done: Callable[[], bool],
                               timeout: float, retries: int,
                               feed: list[BoardCommand] | None = None) -> bool:
        """Wait up to ``timeout`` for ``done``; ``records`` (sent already) go out again
        after each of the ``retries + 1`` equal shares that ends without it (a lost
        frame). ``feed``: as for :meth:`_pump_feeding`."""
        deadline = self.link.now() + timeout
        for attempt in range(retries + 1):
            step = deadline if attempt == retries else self.link.now() + timeout / (retries + 1)
            if await self._pump_feeding(done, step, feed or []):
                return True
            if attempt < retries:
                await self.link.send(records)
        return False

    async def _pump_feeding(self, done: Callable[[], bool], deadline: float,
                            feed: list[BoardCommand]) -> bool:
        """:meth:`_pump_until`, sending ``feed`` once per SYNC period meanwhile (none: one
        wait)."""
        if not feed:
            return await self._pump_until(done, deadline)
        period = self.core.sync_period or 0.001
        while True:
            step = min(deadline, self.link.now() + period)
            if await self._pump_until(done, step):
                return True
            if step >= deadline:
                return False
            await self.link.send(self.core.encode_commands(feed))

    async def start(self, nodes: Iterable[int] | None = None, timeout: float = 0.3, *,
                    feed: Iterable[BoardCommand] = ()) -> None:
        """NMT START; wait until the boards report OPERATIONAL. A board's watchdog runs
        from the START it takes, and the confirmation is a round trip (through two loaded
        processes on one PC: 118 ms measured, the watchdog allows 50): ``feed`` (motors OFF,
        the boards being started and any other one that runs) goes out with the START and
        once per SYNC period until every board confirmed; a board not started yet ignores
        it. Call :meth:`cycle` at once after."""
        await self._nmt(NmtCommand.START, nodes,
                        lambda v: v.state is BoardState.OPERATIONAL, timeout, feed)

    async def stop(self, nodes: Iterable[int] | None = None, timeout: float = 0.3) -> None:
        """NMT STOP: motors off, no feedback until started again."""
        await self._nmt(NmtCommand.STOP, nodes, lambda v: v.state is BoardState.STOPPED, timeout)

    async def enter_pre_operational(self, nodes: Iterable[int] | None = None,
                                    timeout: float = 0.3) -> None:
        """NMT ENTER_PRE_OPERATIONAL: motors off, feedback goes on."""
        await self._nmt(NmtCommand.ENTER_PRE_OPERATIONAL, nodes,
                        lambda v: v.state is BoardState.PRE_OPERATIONAL, timeout)

    async def clear_faults(self, nodes: Iterable[int] | None = None, timeout: float = 0.3,
                           *, feed: Iterable[BoardCommand] = ()) -> None:
        """NMT CLEAR_FAULT (the only way a latched fault is cleared): FAULT -> PRE_OPERATIONAL.
        ``feed``: as for :meth:`start` (the boards that run meanwhile)."""
        await self._nmt(NmtCommand.CLEAR_FAULT, nodes,
                        lambda v: v.fault_word == 0 and v.state is not BoardState.FAULT, timeout,
                        feed)

    async def reset(self, nodes: Iterable[int] | None = None, timeout: float = 0.3) -> None:
        """NMT RESET: the boards reboot and announce themselves again (re-initialised)."""
        targets = sorted(nodes) if nodes is not None else self.nodes()
        before = {n: self.boards[n].reboots for n in targets}
        await self._nmt(NmtCommand.RESET, targets,
                        lambda v: v.reboots > before[v.node], timeout)

    # ------------------------------------------------------------ cycle
    async def send_commands(self, commands: Iterable[BoardCommand] | CommandBlock = (), *,
                            sync: bool = True) -> float | None:
        """Send one tick of commands (and the SYNC when the host is the clock, unless
        ``sync`` is False: an extra send inside a cycle, such as an e-stop's); return the
        latency from the last feedback to now (None before any feedback). A
        :class:`CommandBlock` goes to the link as arrays where it can frame them."""
        if not self._lock_free():
            async with self._lock:
                return await self._send_commands(commands, sync=sync)
        # the lock is free: a tick the link frames needs no await, so nothing can come
        # between (taking the lock is what the record path's await needs)
        tick = self._tick(commands)
        if self._framed(tick, sync):
            return self.core.sent(self.link.now())
        async with self._lock:
            return await self._send_records(tick, sync)

    def _lock_free(self) -> bool:
        """Nobody holds or waits for the session's lock (taking it would not yield): the
        lock-free paths may run. A task woken by its release, not yet run, still waits
        (asyncio's ``Lock`` keeps it in ``_waiters`` until then): it goes first."""
        lock = self._lock
        return not lock.locked() and not getattr(lock, "_waiters", None)

    async def _send_commands(self, commands: Iterable[BoardCommand] | CommandBlock, *,
                             sync: bool = True) -> float | None:
        tick = self._tick(commands)
        if self._framed(tick, sync):
            return self.core.sent(self.link.now())
        return await self._send_records(tick, sync)

    def _tick(self, commands: Iterable[BoardCommand] | CommandBlock) -> TickCommands:
        """A tick's commands checked (every board identified), after what the link
        delivered meanwhile; a late one counted."""
        self._drain()
        core = self.core
        if core.commands_late():
            self.link.stats.late_commands += 1  # the next SYNC came before our commands
        tick: TickCommands = commands if isinstance(commands, CommandBlock) else list(commands)
        sets = core.board_sets()
        nodes = tick.nodes if isinstance(tick, CommandBlock) else None
        if nodes is None or self._checked != (sets, nodes):
            identified = sets.identified
            for node in nodes if nodes is not None else (c.node for c in tick):  # type: ignore[union-attr]
                if node not in identified:
                    self._usable(node)
            if nodes is not None:
                self._checked = (sets, nodes)
        return tick

    def _framed(self, tick: TickCommands, sync: bool) -> bool:
        """``tick`` framed and written by the link itself (``Link.send_commands``)."""
        seqs = None if self.host_sync and sync else self.core.wire_seqs()
        return seqs is not None and len(tick) > 0 and self.link.send_commands(tick, seqs)

    async def _send_records(self, tick: TickCommands, sync: bool) -> float | None:
        """``tick`` as records (plus the SYNC when the host is the clock)."""
        core = self.core
        records = core.encode_commands(tick.commands() if isinstance(tick, CommandBlock)
                                       else tick)
        if self.host_sync and sync:
            records.append(core.host_sync(self.link.now()))
        if not records:
            core.nothing_sent()
            return None
        await self.link.send(records)
        return core.sent(self.link.now())

    async def next_feedback(self) -> CycleResult:
        """Wait for the next SYNC and collect every expected board's feedback for it."""
        if not self._lock_free():
            async with self._lock:
                return await self._next_feedback()
        # the lock is free: the steady cycle needs no await, so nothing can come between
        deadline = self._sync_deadline()
        if deadline is not None and self.steady:
            result = self._steady_cycle(deadline)
            if result is not None:
                return result
        async with self._lock:
            return await self._next_feedback(deadline, steady=False)

    def _sync_wait_s(self) -> float:
        """How long a wait for the next SYNC lasts."""
        return self._sync_timeout or max(5 * (self.core.sync_period or 0.001), 0.02)

    def _sync_deadline(self) -> float | None:
        """When the wait for the next SYNC ends (None: one is here already)."""
        if self.core.has_sync():
            return None
        return self.link.now() + self._sync_wait_s()

    async def _next_feedback(self, deadline: float | None = None, *, steady: bool = True
                             ) -> CycleResult:
        """:meth:`next_feedback` (``deadline``: the SYNC's, taken already; ``steady``
        False: the steady cycle was tried already)."""
        link, core = self.link, self.core
        # 1. the next SYNC (or feedback that proves one happened)
        if steady:
            deadline = self._sync_deadline()
            if deadline is not None and self.steady:
                result = self._steady_cycle(deadline)
                if result is not None:
                    return result
        if deadline is not None and not await self._pump_until(core.has_sync, deadline):
            link.stats.timeouts += 1
            core.check_silence(link.now())
            raise LinkTimeout(f"{link.url}: no SYNC from the module within"
                              f" {self._sync_wait_s() * 1000:.1f} ms")
        # 2. every expected board's feedback, until the deadline or the next SYNC
        cycle = core.open_cycle()
        if not core.cycle_done(cycle):
            deadline = core.feedback_deadline(cycle, self._feedback_timeout)
            if not await self._pump_until(functools.partial(core.cycle_done, cycle), deadline):
                link.stats.timeouts += 1
        return core.close_cycle(cycle, link.now())

    def _steady_cycle(self, deadline: float) -> CycleResult | None:
        """The steady cycle (docs/link.md, "The steady cycle in C"): the link's next read
        taken in one C call as one SYNC and the Feedback of every expected board (what
        follows them queued), and the core's bookkeeping of it at once. None: the general
        path goes on from where this left off (a read not taken is in the inbox; one taken
        that the core does not see as steady is queued there as its records)."""
        core, link = self.core, self.link
        plan = core.steady_plan()
        if plan is None:
            return None
        receiver = self._receiver
        if plan is not self._receiver_plan:  # (the core keeps one plan until boards change)
            receiver = self._receiver = link.steady_receiver(*plan)
            self._receiver_plan = plan
            if receiver is None:
                self.steady = False  # this link has no compiled read
                return None
        assert receiver is not None
        got = link.recv_steady(deadline, receiver)
        if got is None:
            return None
        t, counter = got
        frames = receiver.frames()
        # now: the read's time (taken after it, microseconds before the take's end)
        result = core.steady_cycle(t, counter, plan[0], plan[1], frames, t)
        if result is None:  # the inbox counts their frames
            link.inbox.put_many(t, receiver.records(counter, frames))
        else:
            link.stats.frames_rx += receiver.frames_per_read
            self.steady_cycles += 1
            # what came after the Feedback (a heartbeat): queued, as the general path
            # leaves it once the cycle is complete (the next send's drain takes it)
            after = receiver.after()
            if after:
                link.inbox.put_many(t, after)
        return result

    async def cycle(self, commands: Iterable[BoardCommand] = ()) -> CycleResult:
        """One control tick: send ``commands`` (the answer to the previous result), then wait
        for the next SYNC and return its feedback. Raises LinkLost if the link died,
        LinkTimeout if no SYNC came."""
        async with self._lock:
            await self._send_commands(commands)
            return await self._next_feedback()

    # ------------------------------------------------------------ parameters
    @staticmethod
    def _param(name: str | int | Parameter) -> Parameter:
        if isinstance(name, Parameter):
            return name
        param = PARAMETERS_BY_INDEX.get(name) if isinstance(name, int) else \
            PARAMETERS_BY_NAME.get(name)
        if param is None:
            raise LocalProtocolError(f"unknown parameter {name!r}")
        return param

    @staticmethod
    def _axis(node: int, param: Parameter, axis: int | None) -> int:
        if param.per_axis:
            if axis is None:
                raise LocalProtocolError(f"board {node}: parameter {param.name} needs an axis")
            return axis
        if axis is not None and axis != BOARD_AXIS:
            raise LocalProtocolError(f"board {node}: parameter {param.name} is per board")
        return BOARD_AXIS

    async def _request(self, message: ParamRead | ParamWrite, what: str, timeout: float
                       ) -> ParamReply:
        node = message.node
        self._usable(node)
        key = (node, message.index, message.axis)
        core = self.core
        async with self._lock:
            core.expect(key)
            reply: ParamReply | None = None

            def answered() -> bool:
                nonlocal reply
                reply = core.reply(key)
                return reply is not None

            try:
                # a lost request or reply is sent again (reads and writes are idempotent)
                frame = [codec.encode(message)]
                await self.link.send(frame)
                if not await self._await_resending(frame, answered, timeout, _PARAM_RETRIES):
                    self.link.stats.timeouts += 1
                    axis = message.axis if message.axis != BOARD_AXIS else None
                    raise BoardTimeout(node, f"no reply to {what} within {timeout * 1000:.0f} ms",
                                       axis=axis)
            finally:
                core.give_up(key)
        assert reply is not None
        return reply

    def _value(self, reply: ParamReply, param: Parameter) -> float:
        if reply.error is not _OK:
            axis = reply.axis if reply.axis != BOARD_AXIS else None
            raise ParamRefused(reply.node, param.name, reply.error, axis=axis)
        value = codec.param_from_raw(param, reply.value)
        if param.name == "slow_divider":
            self.boards[reply.node].slow_divider = max(1, int(value))
        return value

    async def read_param(self, node: int, name: str | int | Parameter, axis: int | None = None,
                         *, timeout: float = 0.2) -> float:
        """A parameter's value on board ``node`` (``axis`` for per-axis ones)."""
        param = self._param(name)
        ax = self._axis(node, param, axis)
        reply = await self._request(ParamRead(node=node, index=param.index, axis=ax),
                                    f"reading {param.name}", timeout)
        return self._value(reply, param)

    async def write_param(self, node: int, name: str | int | Parameter, value: float,
                          axis: int | None = None, *, timeout: float = 0.2) -> float:
        """Set a parameter; return the value now in force. Raises ParamRefused naming the
        board, axis and parameter with the board's error code. Written values are restored
        after the board reboots."""
        param = self._param(name)
        ax = self._axis(node, param, axis)
        raw = codec.param_to_raw(param, value)
        reply = await self._request(ParamWrite(node=node, index=param.index, axis=ax, value=raw),
                                    f"writing {param.name}", timeout)
        result = self._value(reply, param)
        self.core.written((node, param.index, ax), reply.value)
        return result

    async def list_params(self, node: int, *, timeout: float = 0.2
                          ) -> dict[str, float | list[float]]:
        """Every parameter of board ``node`` (per-axis ones as a list, one value per axis)."""
        view = self._usable(node)
        out: dict[str, float | list[float]] = {}
        for param in PARAMETERS:
            if param.per_axis:
                out[param.name] = [await self.read_param(node, param, a, timeout=timeout)
                                   for a in range(view.axis_count or 0)]
            else:
                out[param.name] = await self.read_param(node, param, timeout=timeout)
        return out


__all__ = [
    "SUPPORTED_FIRMWARE_MAJOR",
    "BoardCommand",
    "BoardFeedback",
    "BoardView",
    "CommandBlock",
    "CycleResult",
    "LinkLost",
    "ModuleSession",
    "SessionEvent",
    "decode_faults",
    "make_command",
    "make_off",
]
