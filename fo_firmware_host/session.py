"""One motor module as the host sees it: its boards, their states, and one control tick.

    session = await ModuleSession.open("emu://", boards=range(1, 7))
    await session.start()
    result = await session.cycle()                       # the first feedback
    while running:
        cmds = [make_command(n, currents[n]) for n in session.nodes()]
        result = await session.cycle(cmds)               # answer it, get the next

How it works. Nothing runs in the background: every record is handled
inside an awaited call (``cycle``, a parameter request, ``connect``), by
one synchronous dispatcher (``_handle``) that updates the host's view:

* **boards**: a :class:`BoardView` per node, moved along the same
  ``protocol.lifecycle`` table the firmware runs (BootUp = reset + boot
  done, our NMT commands = their events), corrected by each heartbeat (the
  board's report wins; a jump the table does not allow is logged). A BootUp
  or a falling uptime from a known board means it rebooted: its identity is
  checked again and the parameters this session wrote are restored. A
  board not heard for ``silence_timeout`` goes offline. Fault words are
  decoded into :class:`~protocol.schema.FaultBit` names and cleared only by
  :meth:`clear_faults`.
* **cycles** (moteus's make/cycle split): ``make_command`` builds a
  :class:`BoardCommand` (pure); ``cycle(commands)`` sends them (plus the
  SYNC when the host is the clock), waits for the next SYNC (or infers it
  from feedback when the SYNC copy was lost), collects every expected
  board's feedback for that SYNC until a deadline (the next SYNC at the
  latest) and returns a :class:`CycleResult` naming what was missing or
  late. Only these commands feed the boards' watchdogs.
* **parameters**: a request is a record plus a future keyed by
  (node, index, axis); the dispatcher resolves it from the ParamReply.

Every wait has a deadline on the link's clock (``link.now()``: simulated
time on a lockstep emulator). A lost link raises
:class:`~fo_firmware_host.errors.LinkLost` out of whatever call was waiting;
motion stops because the commands stop (the boards' watchdogs do the rest),
and :meth:`reconnect` brings the session back.
"""

from __future__ import annotations

import asyncio
import collections
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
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
from protocol import as5040, codec, lifecycle
from protocol.errors import LocalProtocolError, RemoteProtocolError
from protocol.ids import Record
from protocol.lifecycle import Event
from protocol.link_url import LinkSpec
from protocol.schema import (
    BOARD_AXIS,
    CLASSIC_AXES,
    PARAMETERS,
    PARAMETERS_BY_INDEX,
    PARAMETERS_BY_NAME,
    AxisMode,
    AxisModes,
    BoardState,
    BootUp,
    Command,
    CommandSetpoints,
    FaultBit,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    FeedbackCurrent,
    FeedbackMotor,
    Heartbeat,
    Message,
    Nmt,
    NmtCommand,
    ParamError,
    Parameter,
    ParamRead,
    ParamReply,
    ParamWrite,
    Sync,
)

#: firmware major versions this host drives (``firmware_version >> 4``).
SUPPORTED_FIRMWARE_MAJOR = frozenset({1})
#: states in which a board answers SYNC with feedback.
_REPORTING = frozenset({BoardState.PRE_OPERATIONAL, BoardState.OPERATIONAL, BoardState.FAULT})
_OK = ParamError.OK
_SLOW_DEFAULT = int(PARAMETERS_BY_NAME["slow_divider"].default)
#: the per-cycle records, encoded from field values (no message objects: codec.encoder)
_ENCODE_COMMAND = codec.encoder(Command)
_ENCODE_SETPOINTS = codec.encoder(CommandSetpoints)
#: the host's SYNC record of each counter value, encoded once (records are immutable)
_SYNC_RECORDS = tuple(codec.encode(Sync(node=0, counter=k)) for k in range(256))


def decode_faults(word: int) -> frozenset[FaultBit]:
    """The named bits of a fault word (bits the schema does not name count as INTERNAL)."""
    bits = {b for b in FaultBit if word >> int(b) & 1}
    if word & ~sum(1 << int(b) for b in FaultBit):
        bits.add(FaultBit.INTERNAL)
    return frozenset(bits)


def _newer(counter: int, than: int | None) -> bool:
    """Whether 8-bit SYNC ``counter`` comes after ``than`` (half the ring ahead)."""
    return than is None or 0 < (counter - than) & 0xFF < 0x80


# ---------------------------------------------------------------- pure commands


@dataclass(frozen=True, slots=True)
class BoardCommand:
    """One board's part of a control tick: a mode and a current setpoint (A) per axis."""

    node: int
    setpoints: tuple[float, ...]
    modes: tuple[AxisMode, ...]


def make_command(node: int, setpoints: Sequence[float],
                 modes: Sequence[AxisMode] | AxisMode = AxisMode.CURRENT) -> BoardCommand:
    """A command for board ``node`` (pure: nothing is sent)."""
    sp = tuple(map(float, setpoints))
    md = (modes,) * len(sp) if isinstance(modes, AxisMode) else tuple(modes)
    if len(md) != len(sp):
        raise LocalProtocolError(f"board {node}: {len(md)} modes for {len(sp)} setpoints")
    return BoardCommand(node, sp, md)


def make_off(node: int, n_axes: int) -> BoardCommand:
    """A command that keeps board ``node``'s motors unpowered (still feeds the watchdog)."""
    return BoardCommand(node, (0.0,) * n_axes, (AxisMode.OFF,) * n_axes)


# ---------------------------------------------------------------- results


@dataclass(frozen=True, slots=True)
class BoardFeedback:
    """One board's feedback for one SYNC (classic CAN: counts/currents only on slow cycles)."""

    node: int
    sync: int
    t: float  # arrival of the last frame, link clock
    words: tuple[int, ...]
    motor_counts: tuple[int, ...] | None
    currents: tuple[float, ...] | None

    def samples(self) -> tuple[as5040.Sample, ...]:
        """The AS5040 words decoded and judged."""
        return tuple(as5040.decode(w) for w in self.words)

    def valid(self) -> tuple[bool, ...]:
        """Per axis: whether the AS5040 sample can be trusted."""
        return tuple(as5040.is_valid(w) for w in self.words)


@dataclass(frozen=True, slots=True)
class CycleResult:
    """What one control tick brought back.

    ``feedback`` holds every board that answered this SYNC; ``missing`` the
    expected boards that did not by the deadline; ``late`` boards whose
    feedback for an earlier SYNC came after its deadline (during this
    cycle); ``offline`` boards silent for too long; ``rebooted`` boards that
    restarted since the last cycle (re-initialised, now PRE_OPERATIONAL);
    ``faults`` the latched fault bits of every board that has any.
    ``latency_s`` is last feedback of the previous cycle -> this call's
    commands sent; ``sync_to_feedback_s`` this SYNC -> its last feedback.
    """

    sync: int
    t_sync: float
    feedback: Mapping[int, BoardFeedback]
    missing: frozenset[int]
    late: frozenset[int]
    offline: frozenset[int]
    rebooted: frozenset[int]
    faults: Mapping[int, frozenset[FaultBit]]
    sync_inferred: bool
    skipped: int  # SYNCs between the previous cycle's and this one
    latency_s: float | None
    sync_to_feedback_s: float | None

    @property
    def complete(self) -> bool:
        """Every expected board answered in time."""
        return not self.missing


@dataclass
class BoardView:
    """The host's view of one board."""

    node: int
    serial_number: int | None = None
    firmware_version: int | None = None
    axis_count: int | None = None
    fingerprint: int | None = None
    state: BoardState | None = None
    fault_word: int = 0
    uptime_ms: int | None = None
    last_heard: float = -math.inf
    online: bool = False
    refused: str | None = None
    reboots: int = 0
    slow_divider: int = _SLOW_DEFAULT

    @property
    def faults(self) -> frozenset[FaultBit]:
        """Latched fault bits, by name."""
        return decode_faults(self.fault_word)

    @property
    def identified(self) -> bool:
        """A BootUp was seen and accepted."""
        return self.fingerprint is not None and self.refused is None

    @property
    def usable(self) -> bool:
        """Online, identified and not refused: the session drives it."""
        return self.online and self.identified

    def label(self) -> str:
        """``board 3 (serial 4711)``."""
        serial = f" (serial {self.serial_number})" if self.serial_number is not None else ""
        return f"board {self.node}{serial}"


@dataclass(frozen=True, slots=True)
class SessionEvent:
    """Something the session noticed (board found, refused, lost, rebooted, fault, ...)."""

    t: float
    node: int
    kind: str
    text: str


@dataclass
class _Partial:
    """Feedback frames of one board for one SYNC, as they arrive."""

    t: float
    words: tuple[int, ...] | None = None
    motor_counts: tuple[int, ...] | None = None
    currents: tuple[float, ...] | None = None


@dataclass
class _SyncSlot:
    """A SYNC counter seen (or inferred) and the feedback collected for it."""

    counter: int
    t: float
    inferred: bool = False
    boards: dict[int, _Partial] = field(default_factory=dict)


# ---------------------------------------------------------------- the session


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
        self.expected: frozenset[int] | None = frozenset(boards) if boards is not None else None
        self.axes_per_board = axes_per_board
        self.silence_timeout = silence_timeout
        self.host_sync = host_sync
        self._sync_period: float | None = 1.0 / sync_hz if sync_hz else None
        self._sync_configured = bool(sync_hz)
        self._sync_timeout = sync_timeout
        self._feedback_timeout = feedback_timeout
        self.boards: dict[int, BoardView] = {}
        self.events: collections.deque[SessionEvent] = collections.deque(maxlen=1000)
        self.on_event: Callable[[SessionEvent], None] | None = None
        self._slots: collections.OrderedDict[int, _SyncSlot] = collections.OrderedDict()
        self._consumed: int | None = None
        self._host_counter = 0
        self._sync_times: collections.deque[float] = collections.deque(maxlen=33)
        self._seq: dict[int, int] = {}
        self._modes_sent: dict[int, tuple[AxisMode, ...]] = {}
        self._written: dict[tuple[int, int, int], int] = {}
        self._pending: dict[tuple[int, int, int], asyncio.Future[ParamReply]] = {}
        self._late: set[int] = set()
        self._rebooted: set[int] = set()
        self._restore: set[int] = set()
        self._last_feedback_t: float | None = None
        self._last_latency: float | None = None
        self._behind = False
        self._lock = asyncio.Lock()
        self._handlers: dict[type[Message], Callable[[float, Any], None]] = {
            Sync: self._on_sync,
            Feedback: self._on_feedback,
            FeedbackAngles: self._on_angles,
            FeedbackMotor: self._on_motor,
            FeedbackCurrent: self._on_current,
            Heartbeat: self._on_heartbeat,
            BootUp: self._on_bootup,
            FaultEvent: self._on_fault_event,
            ParamReply: self._on_param_reply,
        }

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
        return self._sync_period

    def nodes(self) -> list[int]:
        """Usable boards, in node order."""
        return sorted(n for n, b in self.boards.items() if b.usable)

    def _event(self, t: float, node: int, kind: str, text: str) -> None:
        event = SessionEvent(t, node, kind, text)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _view(self, node: int) -> BoardView:
        view = self.boards.get(node)
        if view is None:
            view = self.boards[node] = BoardView(node)
        return view

    def _usable(self, node: int) -> BoardView:
        view = self.boards.get(node)
        if view is None or not view.identified:
            reason = view.refused if view is not None and view.refused else "not connected"
            raise BoardStateError(node, reason)
        return view

    # ------------------------------------------------------------ pumping
    def _drain(self) -> None:
        link, handle = self.link, self._handle
        while (item := link.recv_nowait()) is not None:
            handle(*item)

    async def _pump_until(self, done: Callable[[], bool], deadline: float) -> bool:
        """Handle records until ``done()`` or ``deadline`` (link clock); return ``done()``."""
        link, handle = self.link, self._handle
        while not done():
            item = await link.recv(deadline)
            if item is None:
                return done()
            handle(*item)
        return True

    def _check_silence(self, now: float) -> None:
        for view in self.boards.values():
            if view.online and now - view.last_heard > self.silence_timeout:
                view.online = False
                self._event(now, view.node, "lost",
                            f"{view.label()}: silent for {self.silence_timeout * 1000:.0f} ms")

    # ------------------------------------------------------------ dispatch
    def _handle(self, t: float, record: Record) -> None:
        try:
            message = codec.decode(record)
        except RemoteProtocolError:
            self.link.stats.decode_errors += 1
            return
        handler = self._handlers.get(type(message))
        if handler is not None:
            handler(t, message)

    def _heard(self, t: float, node: int) -> BoardView:
        view = self._view(node)
        view.last_heard = t
        if not view.online:
            view.online = True
            if view.identified:
                self._event(t, node, "back", f"{view.label()}: heard again")
        return view

    def _on_sync(self, t: float, msg: Sync) -> None:
        if not self._sync_configured:  # measured over a window: bursts average out
            times = self._sync_times
            times.append(t)
            if len(times) >= 5 and times[-1] > times[0]:
                self._sync_period = (times[-1] - times[0]) / (len(times) - 1)
        self._slot(msg.counter, t, inferred=False)

    def _slot(self, counter: int, t: float, *, inferred: bool) -> _SyncSlot | None:
        """The slot of SYNC ``counter`` (made if new); None if it is already consumed."""
        slot = self._slots.get(counter)
        if slot is not None:
            if slot.inferred and not inferred:  # the real SYNC came after its feedback
                slot.t, slot.inferred = min(t, slot.t), False
            return slot
        if not _newer(counter, self._consumed):
            return None
        slot = self._slots[counter] = _SyncSlot(counter, t, inferred)
        while len(self._slots) > 8:
            self._slots.popitem(last=False)
        return slot

    def _partial(self, t: float, node: int, counter: int | None) -> _Partial | None:
        view = self._heard(t, node)
        if not view.identified:
            return None
        if counter is None:  # classic: belongs to the newest SYNC seen
            if not self._slots:
                self._late.add(node)
                self.link.stats.late_feedback += 1
                return None
            slot = next(reversed(self._slots.values()))
        else:
            found = self._slot(counter, t, inferred=True)
            if found is None:  # its cycle is over
                self._late.add(node)
                self.link.stats.late_feedback += 1
                return None
            slot = found
        part = slot.boards.get(node)
        if part is None:
            part = slot.boards[node] = _Partial(t)
        part.t = t
        return part

    def _on_feedback(self, t: float, msg: Feedback) -> None:
        part = self._partial(t, msg.node, msg.sync)
        if part is not None:
            part.words, part.motor_counts, part.currents = msg.words, msg.motor_counts, msg.currents

    def _on_angles(self, t: float, msg: FeedbackAngles) -> None:
        part = self._partial(t, msg.node, None)
        if part is not None:
            part.words = msg.words

    def _on_motor(self, t: float, msg: FeedbackMotor) -> None:
        part = self._partial(t, msg.node, None)
        if part is not None:
            part.motor_counts = msg.motor_counts

    def _on_current(self, t: float, msg: FeedbackCurrent) -> None:
        part = self._partial(t, msg.node, None)
        if part is not None:
            part.currents = msg.currents

    def _on_bootup(self, t: float, msg: BootUp) -> None:
        view = self._heard(t, msg.node)
        known = view.fingerprint is not None or view.refused is not None
        changed = known and (view.serial_number != msg.serial_number)
        view.serial_number, view.firmware_version = msg.serial_number, msg.firmware_version
        view.axis_count, view.fingerprint = msg.axis_count, msg.fingerprint
        view.uptime_ms, view.fault_word = 0, 0
        view.state = lifecycle.next_state(lifecycle.next_state(
            view.state or BoardState.BOOTING, Event.RESET), Event.BOOT_DONE)
        view.refused = self._refusal(view)
        if view.refused is not None:
            self._event(t, msg.node, "refused", f"board {msg.node}: {view.refused}")
            return
        if known:
            view.reboots += 1
            self._rebooted.add(msg.node)
            self._restore.add(msg.node)
            self._modes_sent.pop(msg.node, None)
            what = "replaced by another board" if changed else "rebooted"
            self._event(t, msg.node, "rebooted", f"{view.label()}: {what}; re-initialising")
        else:
            self._event(t, msg.node, "found",
                        f"{view.label()}: firmware {msg.firmware_version >> 4}."
                        f"{msg.firmware_version & 0xF}, {msg.axis_count} axes")

    def _refusal(self, view: BoardView) -> str | None:
        """Why this host cannot drive the board (naming its serial number), or None."""
        label = f"serial {view.serial_number}"
        if view.fingerprint != codec.FINGERPRINT:
            return (f"{label}: schema fingerprint 0x{view.fingerprint or 0:08X} differs from the"
                    f" host's 0x{codec.FINGERPRINT:08X} (firmware and host built from different"
                    " schemas)")
        major = (view.firmware_version or 0) >> 4
        if major not in SUPPORTED_FIRMWARE_MAJOR:
            return (f"{label}: firmware major version {major} not supported (host drives"
                    f" {sorted(SUPPORTED_FIRMWARE_MAJOR)})")
        if self.axes_per_board is not None and view.axis_count != self.axes_per_board:
            return f"{label}: {view.axis_count} axes, the host expects {self.axes_per_board}"
        if self.link.classic and view.axis_count != CLASSIC_AXES:
            return f"{label}: {view.axis_count} axes cannot use the classic CAN layout"
        return None

    def _on_heartbeat(self, t: float, msg: Heartbeat) -> None:
        view = self._heard(t, msg.node)
        if not view.identified:
            view.state, view.fault_word = msg.state, msg.fault_word
            return
        if view.uptime_ms is not None and msg.uptime_ms + 50 < view.uptime_ms:
            # uptime went back and its BootUp was lost: a reboot all the same
            view.reboots += 1
            self._rebooted.add(msg.node)
            self._restore.add(msg.node)
            self._modes_sent.pop(msg.node, None)
            self._event(t, msg.node, "rebooted", f"{view.label()}: uptime fell, rebooted")
        elif view.state is not None and msg.state is not view.state and not any(
            lifecycle.try_next(view.state, e) is msg.state for e in Event
        ):
            self._event(t, msg.node, "state",
                        f"{view.label()}: {view.state.name} -> {msg.state.name} is not a"
                        " lifecycle transition")
        view.uptime_ms = msg.uptime_ms
        new_bits = decode_faults(msg.fault_word & ~view.fault_word)
        if new_bits:
            self._event(t, msg.node, "fault", f"{view.label()}: fault "
                        + ", ".join(sorted(b.name for b in new_bits)))
        view.state, view.fault_word = msg.state, msg.fault_word

    def _on_fault_event(self, t: float, msg: FaultEvent) -> None:
        view = self._heard(t, msg.node)
        try:
            name = FaultBit(msg.bit).name
        except ValueError:
            name = f"bit {msg.bit}"
        axis = "" if msg.axis == BOARD_AXIS else f" axis {msg.axis}"
        self._event(t, msg.node, "fault", f"{view.label()}{axis}: {name} (detail {msg.detail})")
        view.fault_word = msg.fault_word

    def _on_param_reply(self, t: float, msg: ParamReply) -> None:
        view = self._heard(t, msg.node)
        future = self._pending.pop((msg.node, msg.index, msg.axis), None)
        if future is not None and not future.done():
            future.set_result(msg)
            return
        if msg.error is not _OK:  # a restore write (nobody waits for it) was refused
            param = PARAMETERS_BY_INDEX.get(msg.index)
            name = param.name if param else f"0x{msg.index:02X}"
            self._event(t, msg.node, "param", f"{view.label()}: restoring {name} refused:"
                        f" {msg.error.name}")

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
                    self._view(n).state = BoardState.BOOTING

                def announced() -> bool:
                    return all(self.boards[n].fingerprint is not None for n in unknown)

                await self._pump_until(announced, deadline)
            if self.host_sync is None:
                self.host_sync = not self._slots and self._consumed is None
            self._restore.clear()
            self._rebooted.clear()
            self._check_silence(link.now())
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
        self.boards.clear()
        self._slots.clear()
        self._consumed = None
        self._modes_sent.clear()
        self._last_feedback_t = None
        for future in self._pending.values():
            future.cancel()
        self._pending.clear()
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
                   until: Callable[[BoardView], bool] | None, timeout: float) -> None:
        targets = sorted(nodes) if nodes is not None else self.nodes()
        for n in targets:
            self._usable(n)
        everyone = nodes is None
        records = [codec.encode(Nmt(node=0, command=command, target=0 if everyone else n))
                   for n in ([0] if everyone else targets)]
        async with self._lock:
            await self.link.send(records)
            # the view moves when the board's heartbeat confirms the new state, not before
            if until is None:
                return
            deadline = self.link.now() + timeout
            views = [self.boards[n] for n in targets]

            def confirmed() -> bool:
                return all(until(v) for v in views)

            retries = 0 if command is NmtCommand.RESET else 3  # a lost NMT is sent again
            ok = False
            for attempt in range(retries + 1):
                step = deadline if attempt == retries else \
                    self.link.now() + timeout / (retries + 1)
                ok = await self._pump_until(confirmed, step)
                if ok:
                    break
                if attempt < retries:
                    await self.link.send(records)
            if not ok:
                bad = next(v for v in views if not until(v))
                state = bad.state.name if bad.state is not None else "unknown"
                raise BoardTimeout(bad.node, f"{command.name} not confirmed within"
                                   f" {timeout * 1000:.0f} ms (state {state})")

    async def start(self, nodes: Iterable[int] | None = None, timeout: float = 0.3) -> None:
        """NMT START; wait until the boards report OPERATIONAL. The watchdog runs from now:
        call :meth:`cycle` at once."""
        await self._nmt(NmtCommand.START, nodes,
                        lambda v: v.state is BoardState.OPERATIONAL, timeout)

    async def stop(self, nodes: Iterable[int] | None = None, timeout: float = 0.3) -> None:
        """NMT STOP: motors off, no feedback until started again."""
        await self._nmt(NmtCommand.STOP, nodes, lambda v: v.state is BoardState.STOPPED, timeout)

    async def enter_pre_operational(self, nodes: Iterable[int] | None = None,
                                    timeout: float = 0.3) -> None:
        """NMT ENTER_PRE_OPERATIONAL: motors off, feedback goes on."""
        await self._nmt(NmtCommand.ENTER_PRE_OPERATIONAL, nodes,
                        lambda v: v.state is BoardState.PRE_OPERATIONAL, timeout)

    async def clear_faults(self, nodes: Iterable[int] | None = None, timeout: float = 0.3
                           ) -> None:
        """NMT CLEAR_FAULT (the only way a latched fault is cleared): FAULT -> PRE_OPERATIONAL."""
        await self._nmt(NmtCommand.CLEAR_FAULT, nodes,
                        lambda v: v.fault_word == 0 and v.state is not BoardState.FAULT, timeout)

    async def reset(self, nodes: Iterable[int] | None = None, timeout: float = 0.3) -> None:
        """NMT RESET: the boards reboot and announce themselves again (re-initialised)."""
        targets = sorted(nodes) if nodes is not None else self.nodes()
        before = {n: self.boards[n].reboots for n in targets}
        await self._nmt(NmtCommand.RESET, targets,
                        lambda v: v.reboots > before[v.node], timeout)

    # ------------------------------------------------------------ cycle
    def _encode_commands(self, commands: Iterable[BoardCommand]) -> list[Record]:
        records: list[Record] = []
        classic = self.link.classic
        for cmd in commands:
            node = cmd.node
            if node not in self.boards or not self.boards[node].identified:
                self._usable(node)
            if classic:
                if self._modes_sent.get(node) != cmd.modes:
                    records.append(codec.encode(AxisModes(node=node, modes=cmd.modes)))
                    self._modes_sent[node] = cmd.modes
                records.append(_ENCODE_SETPOINTS(node, cmd.setpoints))
            else:
                seq = self._seq.get(node, 0)
                self._seq[node] = (seq + 1) & 0xFF
                records.append(_ENCODE_COMMAND(node, seq, cmd.modes, cmd.setpoints))
        return records

    def _restore_records(self) -> list[Record]:
        records = [codec.encode(ParamWrite(node=n, index=i, axis=a, value=raw))
                   for (n, i, a), raw in self._written.items() if n in self._restore]
        self._restore.clear()
        return records

    async def send_commands(self, commands: Iterable[BoardCommand] = ()) -> float | None:
        """Send one tick of commands (and the SYNC when the host is the clock); return the
        latency from the last feedback to now (None before any feedback)."""
        async with self._lock:
            return await self._send_commands(commands)

    async def _send_commands(self, commands: Iterable[BoardCommand]) -> float | None:
        self._drain()
        if self._consumed is not None and not self._behind and any(
                not s.inferred for s in self._slots.values()):
            self.link.stats.late_commands += 1  # the next SYNC came before our commands
        records = self._encode_commands(commands)
        if self._restore:
            records += self._restore_records()
        if self.host_sync:
            counter = self._host_counter
            self._host_counter = (counter + 1) & 0xFF
            records.append(_SYNC_RECORDS[counter])
        if records:
            await self.link.send(records)
        now = self.link.now()
        if self.host_sync:
            self._slot(counter, now, inferred=False)
        latency = None
        if self._last_feedback_t is not None and records:
            latency = now - self._last_feedback_t
            self.link.stats.feedback_to_command.add(latency)
            self._last_feedback_t = None
        self._last_latency = latency
        return latency

    def _expected_now(self) -> list[BoardView]:
        expected = self.expected
        return [v for v in self.boards.values() if v.usable and v.state in _REPORTING
                and (expected is None or v.node in expected)]

    async def next_feedback(self) -> CycleResult:
        """Wait for the next SYNC and collect every expected board's feedback for it."""
        async with self._lock:
            return await self._next_feedback()

    async def _next_feedback(self) -> CycleResult:
        link, stats = self.link, self.link.stats
        period = self._sync_period or 0.001
        sync_timeout = self._sync_timeout or max(5 * period, 0.02)
        # 1. the next SYNC (or feedback that proves one happened)
        if not self._slots:
            deadline = link.now() + sync_timeout
            if not await self._pump_until(lambda: bool(self._slots), deadline):
                stats.timeouts += 1
                self._check_silence(link.now())
                raise LinkTimeout(f"{link.url}: no SYNC from the module within"
                                  f" {sync_timeout * 1000:.1f} ms")
        # fallen behind (or the first cycle): take the newest SYNC, drop the older ones
        skipped = len(self._slots) - 1 if self._consumed is not None else 0
        counter, slot = self._slots.popitem(last=True)
        self._slots.clear()
        if self._consumed is not None:
            skipped = max(skipped, ((counter - self._consumed) & 0xFF) - 1)
        stats.sync_missed += skipped
        self._consumed = counter
        self._slots[counter] = slot  # keep collecting into it
        # 2. every expected board's feedback, until the deadline or the next SYNC
        views = self._expected_now()
        classic = link.classic
        boards = slot.boards

        def done() -> bool:
            if len(self._slots) > 1:
                return True
            for v in views:
                part = boards.get(v.node)
                if part is None or part.words is None:
                    return False
                if classic and counter % v.slow_divider == 0 and (
                        part.motor_counts is None or part.currents is None):
                    return False
            return True

        # the next SYNC ends the collection anyway; unknown period: a generous bound
        fb_timeout = self._feedback_timeout or (
            max(0.8 * self._sync_period, 0.0005) if self._sync_period else 0.01)
        if not done():
            complete = await self._pump_until(done, slot.t + fb_timeout)
            if not complete:
                stats.timeouts += 1
        del self._slots[counter]
        self._behind = bool(self._slots)  # collection ended by the next SYNC
        # 3. the result
        feedback = {n: BoardFeedback(n, counter, p.t, p.words, p.motor_counts, p.currents)
                    for n, p in boards.items() if p.words is not None}
        missing = frozenset(v.node for v in views if v.node not in feedback)
        stats.missing_feedback += len(missing)
        stats.cycles += 1
        sync_to_fb = None
        if feedback:
            last = max(f.t for f in feedback.values())
            self._last_feedback_t = last
            if not slot.inferred:
                sync_to_fb = last - slot.t
                stats.sync_to_feedback.add(sync_to_fb)
        self._check_silence(link.now())
        late, self._late = frozenset(self._late), set()
        rebooted, self._rebooted = frozenset(self._rebooted), set()
        return CycleResult(
            sync=counter, t_sync=slot.t, feedback=feedback, missing=missing, late=late,
            offline=frozenset(n for n, v in self.boards.items()
                              if not v.online and v.identified),
            rebooted=rebooted,
            faults={n: v.faults for n, v in self.boards.items() if v.fault_word},
            sync_inferred=slot.inferred, skipped=skipped, latency_s=self._last_latency,
            sync_to_feedback_s=sync_to_fb)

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
        future: asyncio.Future[ParamReply] = asyncio.get_running_loop().create_future()
        self._pending[key] = future
        async with self._lock:
            try:
                await self.link.send([codec.encode(message)])
                deadline = self.link.now() + timeout
                if not await self._pump_until(future.done, deadline):
                    self.link.stats.timeouts += 1
                    axis = message.axis if message.axis != BOARD_AXIS else None
                    raise BoardTimeout(node, f"no reply to {what} within {timeout * 1000:.0f} ms",
                                       axis=axis)
            finally:
                if self._pending.get(key) is future:
                    del self._pending[key]
        return future.result()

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
        self._written[(node, param.index, ax)] = reply.value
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
    "BoardCommand",
    "BoardFeedback",
    "BoardView",
    "CycleResult",
    "LinkLost",
    "ModuleSession",
    "SessionEvent",
    "decode_faults",
    "make_command",
    "make_off",
]
