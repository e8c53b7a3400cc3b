"""The module core: the host's view of one motor module, fed records, with no I/O and no clock.

    core = ModuleCore(stats, classic=False)
    core.receive(t, record)                # every record the link delivered, with its time
    if core.has_sync():
        cycle = core.open_cycle()          # the newest SYNC; older ones count as skipped
        ...receive more until core.cycle_done(cycle) or a deadline...
        result = core.close_cycle(cycle, now)

How it works (h11's shape: the caller owns the I/O and the clock, the core only
takes values and returns values; docs/link.md, "Session"):

* **receive** decodes a record and dispatches it by message type. A run of Feedback
  frames (``protocol.framing.FrameRun``: one read's Feedback of every board) that is
  well-formed, for one open SYNC slot, from distinct online boards (the steady
  state) is kept whole as a :class:`FeedbackBlock` (its frames, no object per record);
  any other run is taken record by record (the same counters,
  events and errors). Heartbeats and
  BootUps move each :class:`BoardView` along ``protocol.lifecycle`` (the board's
  report wins; a jump the table does not allow is an event). A BootUp or a falling
  uptime from a known board means it rebooted: it is marked for re-initialisation
  (parameters this session wrote are restored with the next commands, classic axis
  modes re-sent). Fault words are decoded into
  :class:`FaultBit` names.
* **SYNC slots**: a SYNC (or feedback naming a SYNC counter not seen: the SYNC copy
  was lost) opens a slot that collects every board's feedback frames for it. The
  8-bit counter is unwrapped into ``index`` (SYNCs since the start): a SYNC record
  is always ahead of the newest one (the link keeps order; after a pause of the
  host, nearest-way-round would call it older and drop it), feedback the nearest
  way round. A cycle takes the newest slot; the caller collects until
  :meth:`cycle_done` or its deadline; the slot becomes a :class:`CycleResult`.
  Feedback from a board heard but not identified yet is held in its slot until the
  board's BootUp admits it: a board that boots answers the SYNC due with its BootUp,
  and on the boards' bus that feedback wins arbitration (0x181.. before 0x681..).
* **SYNC period**: configured, or measured as arrival time elapsed over SYNCs
  counted, summed over every gap too short to hide a counter wrap (a long
  baseline: bursts of records that share one read average out).
* **parameters**: :meth:`expect` registers a (node, index, axis) key; the matching
  ParamReply is kept for :meth:`reply`. A refused reply nobody waits for (a restore
  write) is an event.
* **commands**: :meth:`encode_commands` numbers them per board and adds classic
  CAN's AxisModes when they change.
"""

from __future__ import annotations

import collections
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from fo_firmware_host.link import LinkStats
from fo_firmware_host.module.values import (
    COMMAND_RAW_PER_AMP,
    BoardCommand,
    BoardFeedback,
    BoardView,
    CommandSeqs,
    CycleResult,
    FeedbackBlock,
    SessionEvent,
    decode_faults,
)
from protocol import codec, framing, lifecycle
from protocol.errors import RemoteProtocolError
from protocol.framing import FrameRun
from protocol.ids import MAX_NODE, Record
from protocol.lifecycle import Event
from protocol.schema import (
    BOARD_AXIS,
    CLASSIC_AXES,
    MAX_DATA,
    PARAMETERS_BY_INDEX,
    AxisMode,
    AxisModes,
    BoardState,
    BootUp,
    Command,
    CommandReference,
    CommandSetpoints,
    FaultBit,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    FeedbackCurrent,
    FeedbackMotor,
    Heartbeat,
    Message,
    ParamError,
    ParamReply,
    ParamWrite,
    Sync,
    slow_due,
)

#: firmware major versions this host drives (``firmware_version >> 4``).
SUPPORTED_FIRMWARE_MAJOR = frozenset({1})
#: states in which a board answers SYNC with feedback.
REPORTING = frozenset({BoardState.PRE_OPERATIONAL, BoardState.OPERATIONAL, BoardState.FAULT})
_OK = ParamError.OK
#: the per-cycle records, encoded from field values (no message objects: codec.encoder)
_ENCODE_COMMAND = codec.encoder(Command)
_ENCODE_SETPOINTS = codec.encoder(CommandSetpoints)
_ENCODE_REFERENCE = codec.encoder(CommandReference)
#: a reference's wire steps per count and its 16-bit wrap (a reference 1023.99 counts
#: rounds to 0, not to 1024, which does not fit)
_REFERENCE_STEPS = round(1.0 / dict(codec.LAYOUTS[CommandReference].axes_fields)[
    "references"].scale)
_REFERENCE_WRAP = 1024 * _REFERENCE_STEPS
#: a Command's id of node 0, its setpoints' raw units per A (the generated encoder's factor)
_COMMAND_ID = Command.FUNCTION << 7
_RAW_PER_AMP = COMMAND_RAW_PER_AMP.__mul__
#: a Command's whole data of k axes as one Struct, by k (those that fit in a record)
_COMMAND_STRUCTS = {k: codec.LAYOUTS[Command].record_struct(k) for k in range(1, 65)
                    if codec.LAYOUTS[Command].size(k) <= MAX_DATA}
#: the per-cycle records the host receives, decoded to field tuples (no message objects)
_DECODE_SYNC = codec.decoder(Sync)
_DECODE_FEEDBACK = codec.decoder(Feedback)
_DECODE_HEARTBEAT = codec.decoder(Heartbeat)
_DECODE_ANGLES = codec.decoder(FeedbackAngles)
_DECODE_MOTOR = codec.decoder(FeedbackMotor)
_DECODE_CURRENT = codec.decoder(FeedbackCurrent)
#: the host's SYNC record of each counter value, encoded once (records are immutable)
_SYNC_RECORDS = tuple(codec.encode(Sync(node=0, counter=k)) for k in range(256))
#: SYNC slots kept open at most (older ones are dropped: their cycle is over)
_MAX_SLOTS = 8
#: gaps between SYNCs longer than this may hide whole rings of the 8-bit counter (at
#: 0.4 ms per SYNC or more): they do not measure the period
_SHORT_GAP_S = 0.1

ParamKey = tuple[int, int, int]
_NONE: frozenset[int] = frozenset()
#: a Feedback record: bytes before the per-axis fields (sync, axis count), bytes per axis
_FEEDBACK_HEAD = codec.LAYOUTS[Feedback].head.size
_FEEDBACK_AXIS = codec.LAYOUTS[Feedback].axis_bytes
#: the node id of a CAN id's low byte
_NODE_OF_LOW_BYTE = bytes(b & 0x7F for b in range(256))


@dataclass(slots=True)
class _Partial:
    """Classic CAN: the feedback frames of one board for one SYNC, as they arrive (a
    full-layout Feedback is one frame: it is kept as its :class:`BoardFeedback`)."""

    t: float
    words: tuple[int, ...] | None = None
    motor_counts: tuple[int, ...] | None = None
    currents: tuple[float, ...] | None = None


@dataclass(slots=True)
class _SyncSlot:
    """A SYNC counter seen (or inferred) and the feedback collected for it."""

    counter: int
    t: float
    index: int
    inferred: bool = False
    boards: dict[int, _Partial | BoardFeedback] = field(default_factory=dict)
    #: the feedback of a whole run of Feedback frames (then ``boards`` is empty)
    block: FeedbackBlock | None = None
    #: feedback of boards heard but not identified yet, until their BootUp admits it
    held: dict[int, _Partial | BoardFeedback] | None = None

    def unblock(self) -> None:
        """The block's boards into ``boards`` (more feedback came for this SYNC)."""
        if self.block is not None:
            self.boards.update(self.block.items())
            self.block = None


class _BoardSets(NamedTuple):
    """The boards by what a cycle asks of them (:meth:`ModuleCore.board_sets`)."""

    expected: tuple[BoardView, ...]
    """Usable, reporting and expected: the boards a cycle waits for, in the core's order."""
    expected_nodes: frozenset[int]
    """Their node ids."""
    identified: frozenset[int]
    offline: frozenset[int]
    """Identified boards gone silent."""
    faulty: tuple[BoardView, ...]
    """Boards with a latched fault word."""
    operational: frozenset[int]
    """Identified and OPERATIONAL: the boards that take commands."""


@dataclass(frozen=True, slots=True)
class OpenCycle:
    """A cycle being collected: its SYNC slot, the boards expected, the SYNCs skipped."""

    slot: _SyncSlot
    expected: tuple[BoardView, ...]
    skipped: int
    nodes: frozenset[int]
    """The expected boards' node ids."""


class ModuleCore:
    """The host's view of one motor module: fed ``receive(t, record)``, asked for cycles."""

    def __init__(self, stats: LinkStats, *, classic: bool = False,
                 expected: Iterable[int] | None = None, axes_per_board: int | None = None,
                 silence_timeout: float = 0.35, sync_period: float | None = None) -> None:
        self.stats = stats
        self.classic = classic
        self.expected: frozenset[int] | None = frozenset(expected) if expected is not None \
            else None
        self.axes_per_board = axes_per_board
        self.silence_timeout = silence_timeout
        self.sync_configured = bool(sync_period)
        self.sync_period: float | None = sync_period or None
        self.boards: dict[int, BoardView] = {}
        self.events: collections.deque[SessionEvent] = collections.deque(maxlen=1000)
        self.on_event: Callable[[SessionEvent], None] | None = None
        self.host_counter = 0
        self._slots: collections.OrderedDict[int, _SyncSlot] = collections.OrderedDict()
        self._consumed: int | None = None  # index of the last SYNC a cycle took
        self._behind = False
        self._last: tuple[int, int, float] | None = None  # newest (counter, index, t)
        self._last_sync: tuple[int, float] | None = None  # (index, t) of the newest SYNC
        self._period_sum = [0, 0.0]  # SYNCs counted, seconds elapsed (short gaps only)
        self._after_gap = False
        self._seq = CommandSeqs()
        self._modes_sent: dict[int, tuple[AxisMode, ...]] = {}
        #: classic CAN's board loop: the boards whose next command frame is the references
        self._reference_turn: set[int] = set()
        self._written: dict[ParamKey, int] = {}
        self._waiting: dict[ParamKey, ParamReply | None] = {}
        self._late: set[int] = set()
        self._rebooted: set[int] = set()
        self._restore: set[int] = set()
        self._last_feedback_t: float | None = None
        self._last_latency: float | None = None
        self._sets_key: tuple[int, frozenset[int] | None, int] | None = None
        self._sets = _BoardSets((), frozenset(), frozenset(), frozenset(), (), frozenset())
        self._plan_of: _BoardSets | None = None
        self._plan: tuple[tuple[int, ...], int] | None = None
        #: by function code, the records decoded to field tuples: (decoder, handler)
        self._fast: dict[int, tuple[Callable[[Record], tuple[Any, ...]],
                                    Callable[..., None]]] = {
            Sync.FUNCTION: (_DECODE_SYNC, self._on_sync),
            Feedback.FUNCTION: (_DECODE_FEEDBACK, self._on_feedback),
            Heartbeat.FUNCTION: (_DECODE_HEARTBEAT, self._on_beat),
            # classic CAN's feedback, two or three frames per board and SYNC
            FeedbackAngles.FUNCTION: (_DECODE_ANGLES, self._on_angles),
            FeedbackMotor.FUNCTION: (_DECODE_MOTOR, self._on_motor),
            FeedbackCurrent.FUNCTION: (_DECODE_CURRENT, self._on_current),
        }
        self._handlers: dict[type[Message], Callable[[float, Any], None]] = {
            BootUp: self._on_bootup,
            FaultEvent: self._on_fault_event,
            ParamReply: self._on_param_reply,
        }

    # ------------------------------------------------------------ views
    def nodes(self) -> list[int]:
        """Usable boards, in node order."""
        return sorted(n for n, b in self.boards.items() if b.usable)

    def view(self, node: int) -> BoardView:
        """The view of ``node`` (made if new)."""
        view = self.boards.get(node)
        if view is None:
            view = self.boards[node] = BoardView(node)
        return view

    @property
    def seen_sync(self) -> bool:
        """A SYNC (or feedback naming one) has been seen."""
        return bool(self._slots) or self._consumed is not None

    def forget(self) -> None:
        """Forget every board and SYNC (after the link was reopened)."""
        self.boards.clear()
        self._slots.clear()
        self._consumed = None
        self._last = None
        self._modes_sent.clear()
        self._seq.clear()
        self._waiting.clear()
        self._last_feedback_t = None

    def settle(self) -> None:
        """End of discovery: what happened so far is not a reboot to report or restore."""
        self._restore.clear()
        self._rebooted.clear()

    def _event(self, t: float, node: int, kind: str, text: str) -> None:
        event = SessionEvent(t, node, kind, text)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def check_silence(self, now: float) -> None:
        """Boards not heard for ``silence_timeout`` go offline (an event each)."""
        for view in self.boards.values():
            if view.online and now - view.last_heard > self.silence_timeout:
                view.online = False
                self._event(now, view.node, "lost",
                            f"{view.label()}: silent for {self.silence_timeout * 1000:.0f} ms")

    # ------------------------------------------------------------ receive
    def receive(self, t: float, record: Record | FrameRun) -> None:
        """Take one record (or a run of them) that arrived at ``t`` (link clock)."""
        if type(record) is FrameRun:
            if record.function != Feedback.FUNCTION or not self._feedback_run(t, record):
                for each in record.records():
                    self.receive(t, each)
            return
        assert isinstance(record, Record)
        fast = self._fast.get(record.can_id >> 7)
        try:
            if fast is not None:  # SYNC, feedback, Heartbeat: field tuples, no message objects
                fast[1](t, *fast[0](record))
                return
            message = codec.decode(record)
        except RemoteProtocolError:
            self.stats.decode_errors += 1
            return
        handler = self._handlers.get(type(message))
        if handler is not None:
            handler(t, message)

    def _feedback_run(self, t: float, run: FrameRun) -> bool:
        """Keep ``run`` (Feedback frames) as the block of its SYNC slot if it is the steady
        state: what each record would do then, at once (False: nothing done). The state:
        full layout, one axis count that fills the records exactly, one SYNC counter with
        an open, recent slot holding nothing yet, distinct boards, each online and
        identified (``_on_feedback``'s common case for every record)."""
        n_axes, extra = divmod(run.length - _FEEDBACK_HEAD, _FEEDBACK_AXIS)
        frames, count, size = run.frames, run.count, framing.MIN_FRAME + run.length
        head = framing.HEAD_SIZE  # the data's first byte in a frame: sync, then axis count
        sync = frames[head]
        if (self.classic or extra or n_axes < 1 or frames[head::size].count(sync) != count
                or frames[head + 1::size].count(n_axes) != count):
            return False
        slot = self._slots.get(sync)
        if slot is None or slot.boards or slot.block is not None or t - slot.t > _SHORT_GAP_S:
            return False
        nodes = tuple(frames[2::size].translate(_NODE_OF_LOW_BYTE))
        boards = self.boards
        views = [boards.get(node) for node in nodes]
        for view in views:
            if (view is None or not view.online or view.fingerprint is None
                    or view.refused is not None or view.axis_count != n_axes):
                return False
        if len(set(nodes)) != count:
            return False
        for view in views:
            assert view is not None
            view.last_heard = t
            if view.axes_wrong:  # (a view's every write is a call: BoardView.changes)
                view.axes_wrong = False
        slot.block = FeedbackBlock(nodes, sync, t, frames, n_axes)
        return True

    def _heard(self, t: float, node: int) -> BoardView:
        view = self.view(node)
        view.last_heard = t
        if not view.online:
            view.online = True
            if view.identified:
                self._event(t, node, "back", f"{view.label()}: heard again")
        return view

    def _on_sync(self, t: float, node: int, counter: int) -> None:
        self._slot(counter, t, inferred=False)

    def _index(self, counter: int, *, inferred: bool) -> int:
        """``counter`` unwrapped against the newest SYNC seen. A SYNC record comes after
        every SYNC before it (the link keeps order), so it is that many steps *ahead* on
        the ring, however long the host did not read or how many were lost on the way
        (fewer than 256); feedback naming a counter may be for a slightly older SYNC,
        so it is taken the nearest way round."""
        if self._last is None:
            return 0
        last_counter, last_index, _ = self._last
        if inferred:
            return last_index + ((counter - last_counter + 0x80) & 0xFF) - 0x80
        return last_index + ((counter - last_counter) & 0xFF)

    def _slot(self, counter: int, t: float, *, inferred: bool) -> _SyncSlot | None:
        """The slot of SYNC ``counter`` (made if new); None if it is already consumed."""
        slot = self._slots.get(counter)
        if slot is not None and t - slot.t > _SHORT_GAP_S:  # a whole ring ago: a new SYNC
            del self._slots[counter]
            slot = None
        if slot is not None:
            if slot.inferred and not inferred:  # the real SYNC came after its feedback
                slot.t, slot.inferred = min(t, slot.t), False
                self._measure(slot.index, slot.t)
            return slot
        index = self._index(counter, inferred=inferred)
        if self._consumed is not None and index <= self._consumed:
            return None
        if self._last is None or index > self._last[1]:
            self._last = (counter, index, t)
        slot = self._slots[counter] = _SyncSlot(counter, t, index, inferred)
        if not inferred:
            self._measure(index, t)
        while len(self._slots) > _MAX_SLOTS:
            self._slots.popitem(last=False)
        return slot

    def _measure(self, index: int, t: float) -> None:
        """Add the SYNC at (``index``, ``t``) to the period estimate: arrival time over SYNCs
        counted, summed over consecutive SYNCs (a long baseline: a late read's gap and
        the burst it then brings balance out). Not counted: a gap long enough to hide
        whole rings, the burst of queued SYNCs that follows it (up to the first one that
        took real time), and a jump of the counter that took no time (SYNCs lost inside
        a burst)."""
        if self.sync_configured:
            return
        last = self._last_sync
        self._last_sync = (index, t)
        if last is None or index <= last[0]:
            return
        step, dt = index - last[0], t - last[1]
        if dt > _SHORT_GAP_S:
            self._after_gap = True
            return
        quick = dt < 0.5 * (self.sync_period or 0.0005) * step
        if self._after_gap:
            if quick:
                return
            self._after_gap = False
        if quick and step > 1:
            return
        self._period_sum[0] += step
        self._period_sum[1] += dt
        if self._period_sum[0] >= 4 and self._period_sum[1] > 0:
            self.sync_period = self._period_sum[1] / self._period_sum[0]

    def _store_of(self, t: float, node: int, counter: int | None
                  ) -> dict[int, _Partial | BoardFeedback] | None:
        """Where a board's feedback naming ``counter`` (classic: None, the newest SYNC)
        goes: its slot's boards; for a board heard but not identified yet, the open slot's
        held feedback (its BootUp may come next: on the boards' bus a SYNC's feedback wins
        arbitration over the BootUps due with it; :meth:`_admit` takes it in). None:
        dropped (a refused board, no open slot, or the slot's cycle is over: late)."""
        view = self._heard(t, node)
        slots = self._slots
        # classic: belongs to the newest SYNC seen
        newest = next(reversed(slots.values())) if counter is None and slots else None
        if not view.identified:
            slot = newest if counter is None else slots.get(counter)
            if view.refused is not None or slot is None or t - slot.t > _SHORT_GAP_S:
                return None
            if slot.held is None:
                slot.held = {}
            return slot.held
        found = newest if counter is None else self._slot(counter, t, inferred=True)
        if found is None:  # its cycle is over
            self._late.add(node)
            self.stats.late_feedback += 1
            return None
        found.unblock()
        return found.boards

    def _admit(self, t: float, view: BoardView) -> None:
        """``view`` was just identified: its feedback held in the open slots joins them
        (of another axis count than its BootUp's: dropped and counted)."""
        for slot in self._slots.values():
            part = slot.held.pop(view.node, None) if slot.held else None
            if part is None:
                continue
            if part.words is not None and len(part.words) != view.axis_count:
                self._wrong_axes(t, view, len(part.words))
                continue
            slot.unblock()
            slot.boards[view.node] = part

    def _partial(self, t: float, node: int) -> _Partial | None:
        store = self._store_of(t, node, None)
        if store is None:
            return None
        part = store.get(node)
        if not isinstance(part, _Partial):
            part = store[node] = _Partial(t)
        part.t = t
        return part

    def _on_feedback(self, t: float, node: int, sync: int, words: tuple[int, ...],
                     motor_counts: tuple[int, ...], currents: tuple[float, ...]) -> None:
        view = self.boards.get(node)
        slot = self._slots.get(sync)
        if (view is not None and view.online and view.fingerprint is not None
                and view.refused is None and slot is not None and t - slot.t <= _SHORT_GAP_S
                and len(words) == view.axis_count):
            # the common case, what _store_of does for it: an online board, an open slot
            view.last_heard = t
            slot.unblock()
            slot.boards[node] = BoardFeedback(node, sync, t, words, motor_counts, currents)
            if view.axes_wrong:
                view.axes_wrong = False
            return
        if view is not None and view.axis_count is not None and len(words) != view.axis_count:
            self._wrong_axes(t, view, len(words))
            return
        store = self._store_of(t, node, sync)
        if store is not None:
            store[node] = BoardFeedback(node, sync, t, words, motor_counts, currents)

    def _wrong_axes(self, t: float, view: BoardView, n_axes: int) -> None:
        """Feedback of ``n_axes`` axes from a board whose BootUp said otherwise: dropped
        and counted (the board is missing from the cycle), named once per episode."""
        self._heard(t, view.node)
        self.stats.axis_count_errors += 1
        if not view.axes_wrong:
            view.axes_wrong = True
            self._event(t, view.node, "axes", f"{view.label()}: feedback of {n_axes} axes, its"
                        f" BootUp said {view.axis_count} (dropped)")

    def _on_angles(self, t: float, node: int, words: tuple[int, ...]) -> None:
        part = self._partial(t, node)
        if part is not None:
            part.words = words

    def _on_motor(self, t: float, node: int, motor_counts: tuple[int, ...]) -> None:
        part = self._partial(t, node)
        if part is not None:
            part.motor_counts = motor_counts

    def _on_current(self, t: float, node: int, currents: tuple[float, ...]) -> None:
        part = self._partial(t, node)
        if part is not None:
            part.currents = currents

    def _rebooted_board(self, t: float, view: BoardView, what: str) -> None:
        view.reboots += 1
        self._rebooted.add(view.node)
        self._restore.add(view.node)
        self._modes_sent.pop(view.node, None)
        self._event(t, view.node, "rebooted", f"{view.label()}: {what}")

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
            what = "replaced by another board" if changed else "rebooted"
            self._rebooted_board(t, view, f"{what}; re-initialising")
        else:
            self._event(t, msg.node, "found",
                        f"{view.label()}: firmware {msg.firmware_version >> 4}."
                        f"{msg.firmware_version & 0xF}, {msg.axis_count} axes")
            self._admit(t, view)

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
        if self.classic and view.axis_count != CLASSIC_AXES:
            return f"{label}: {view.axis_count} axes cannot use the classic CAN layout"
        return None

    def _on_beat(self, t: float, node: int, state: BoardState, fault_word: int,
                 uptime_ms: int, cmd_seq: int) -> None:
        """A heartbeat as field values (each board's on a SYNC of its own, once in 100,
        just before that tick's commands go out): the steady case, an online identified board
        reporting the state and fault word it had and an uptime gone on, at once (what
        :meth:`_on_heartbeat` does for it); any other through :meth:`_on_heartbeat`."""
        view = self.boards.get(node)
        if (view is not None and view.online and state is view.state
                and fault_word == view.fault_word and view.identified
                and view.uptime_ms is not None and uptime_ms + 50 >= view.uptime_ms):
            view.last_heard = t
            view.uptime_ms = uptime_ms
            return
        self._on_heartbeat(t, Heartbeat(node=node, state=state, fault_word=fault_word,
                                        uptime_ms=uptime_ms, cmd_seq=cmd_seq))

    def _on_heartbeat(self, t: float, msg: Heartbeat) -> None:
        view = self._heard(t, msg.node)
        if not view.identified:
            view.state, view.fault_word = msg.state, msg.fault_word
            return
        if view.uptime_ms is not None and msg.uptime_ms + 50 < view.uptime_ms:
            # uptime went back and its BootUp was lost: a reboot all the same
            self._rebooted_board(t, view, "uptime fell, rebooted")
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
        key = (msg.node, msg.index, msg.axis)
        if key in self._waiting and self._waiting[key] is None:
            self._waiting[key] = msg
            return
        if msg.error is not _OK:  # a restore write (nobody waits for it) was refused
            param = PARAMETERS_BY_INDEX.get(msg.index)
            name = param.name if param else f"0x{msg.index:02X}"
            self._event(t, msg.node, "param", f"{view.label()}: restoring {name} refused:"
                        f" {msg.error.name}")

    # ------------------------------------------------------------ parameters
    def expect(self, key: ParamKey) -> None:
        """Wait for the reply to the request ``key`` = (node, index, axis)."""
        self._waiting[key] = None

    def reply(self, key: ParamKey) -> ParamReply | None:
        """The reply to ``key`` once it came (the key is then forgotten)."""
        reply = self._waiting.get(key)
        if reply is not None:
            del self._waiting[key]
        return reply

    def give_up(self, key: ParamKey) -> None:
        """Stop waiting for ``key`` (timed out)."""
        self._waiting.pop(key, None)

    def written(self, key: ParamKey, raw: int) -> None:
        """A parameter this session set: restored after the board reboots."""
        self._written[key] = raw

    # ------------------------------------------------------------ commands
    def commands_late(self) -> bool:
        """A SYNC newer than the last cycle's came before the commands answering it."""
        return bool(self._slots) and self._consumed is not None and not self._behind and any(
            not s.inferred for s in self._slots.values())

    def encode_commands(self, commands: Iterable[BoardCommand]) -> list[Record]:
        """The records of one tick's commands (plus restore writes after a reboot); the
        caller checks first that every board was identified."""
        records: list[Record] = []
        classic, seqs = self.classic, self._seq
        for cmd in commands:
            node = cmd.node
            if classic:
                if self._modes_sent.get(node) != cmd.modes:
                    records.append(codec.encode(AxisModes(node=node, modes=cmd.modes)))
                    self._modes_sent[node] = cmd.modes
                    self._reference_turn.discard(node)  # feed-forward first, then references
                if cmd.references is None:
                    records.append(_ENCODE_SETPOINTS(node, cmd.setpoints))
                elif node in self._reference_turn:  # the board loop: one frame a cycle, in turn
                    self._reference_turn.discard(node)
                    records.append(_ENCODE_REFERENCE(node, [
                        round(r * _REFERENCE_STEPS) % _REFERENCE_WRAP / _REFERENCE_STEPS
                        for r in cmd.references]))
                else:
                    self._reference_turn.add(node)
                    records.append(_ENCODE_SETPOINTS(node, cmd.setpoints))
            else:
                seq = seqs.get(node, 0)
                seqs[node] = (seq + 1) & 0xFF
                records.append(self._command(node, seq, cmd.modes, cmd.setpoints))
        if self._restore:
            records += [codec.encode(ParamWrite(node=n, index=i, axis=a, value=raw))
                        for (n, i, a), raw in self._written.items() if n in self._restore]
            self._restore.clear()
        return records

    def wire_seqs(self) -> CommandSeqs | None:
        """The Command sequence numbers by node, for a link that frames a tick's Commands
        straight from their values (``Link.send_commands``), when the tick is only those
        Commands (not classic CAN, no restore writes due); None: :meth:`encode_commands`."""
        return None if self.classic or self._restore else self._seq

    @staticmethod
    def _command(node: int, seq: int, modes: tuple[AxisMode, ...],
                 setpoints: tuple[float, ...]) -> Record:
        """One Command record: what ``_ENCODE_COMMAND`` returns, in one struct call; any
        value that does not fit (or a node out of range) goes to it for its error."""
        packer = _COMMAND_STRUCTS.get(len(setpoints))
        if packer is not None and 1 <= node <= MAX_NODE and len(modes) == len(setpoints):
            try:
                return Record(_COMMAND_ID | node, packer.pack(
                    seq, len(setpoints), *modes, *map(round, map(_RAW_PER_AMP, setpoints))))
            except (struct.error, ValueError, OverflowError, TypeError):
                pass
        return _ENCODE_COMMAND(node, seq, modes, setpoints)

    def host_sync(self, t: float) -> Record:
        """The next SYNC record when the host is the clock (its slot opens at ``t``)."""
        counter = self.host_counter
        self.host_counter = (counter + 1) & 0xFF
        self._slot(counter, t, inferred=False)
        return _SYNC_RECORDS[counter]

    def sent(self, now: float) -> float | None:
        """Commands went out at ``now``: the latency from the last feedback (None: none)."""
        latency = None
        if self._last_feedback_t is not None:
            latency = now - self._last_feedback_t
            self.stats.feedback_to_command.add(latency)
            self._last_feedback_t = None
        self._last_latency = latency
        return latency

    def nothing_sent(self) -> None:
        """A tick without records (no latency to report for the next result)."""
        self._last_latency = None

    # ------------------------------------------------------------ board sets
    def board_sets(self) -> _BoardSets:
        """The boards by what a cycle asks of them, made again only after a board's
        state changed (``BoardView.changes``), a board was added or ``expected`` set."""
        boards, expected = self.boards, self.expected
        key = (BoardView.changes, expected, len(boards))
        if key != self._sets_key:
            views = boards.values()
            waited = tuple(v for v in views if v.usable and v.state in REPORTING
                           and (expected is None or v.node in expected))
            self._sets = _BoardSets(
                expected=waited, expected_nodes=frozenset(v.node for v in waited),
                identified=frozenset(n for n, v in boards.items() if v.identified),
                offline=frozenset(n for n, v in boards.items()
                                  if not v.online and v.identified),
                faulty=tuple(v for v in views if v.fault_word),
                operational=frozenset(n for n, v in boards.items() if v.identified
                                      and v.state is BoardState.OPERATIONAL))
            self._sets_key = key
        return self._sets

    # ------------------------------------------------------------ cycles
    def has_sync(self) -> bool:
        """A SYNC slot is open (a cycle can begin)."""
        return bool(self._slots)

    def open_cycle(self) -> OpenCycle:
        """Begin the cycle of the newest SYNC (the older open ones count as skipped)."""
        skipped = len(self._slots) - 1 if self._consumed is not None else 0
        counter, slot = self._slots.popitem(last=True)
        self._slots.clear()
        if self._consumed is not None:
            skipped = max(skipped, slot.index - self._consumed - 1)
        self.stats.sync_missed += skipped
        self._consumed = slot.index
        self._slots[counter] = slot  # keep collecting into it
        sets = self.board_sets()
        return OpenCycle(slot, sets.expected, skipped, sets.expected_nodes)

    def cycle_done(self, cycle: OpenCycle) -> bool:
        """Every expected board's feedback is in, or the next SYNC came."""
        if len(self._slots) > 1:
            return True
        block = cycle.slot.block
        if block is not None:
            return cycle.nodes.issubset(block.nodes)
        boards, counter, classic = cycle.slot.boards, cycle.slot.counter, self.classic
        if len(boards) < len(cycle.expected):  # some expected board has not answered
            return False
        for v in cycle.expected:
            part = boards.get(v.node)
            if part is None or part.words is None:
                return False
            if classic and (part.motor_counts is None or (
                    slow_due(counter, v.node, v.slow_divider) and part.currents is None)):
                return False
        return True

    def steady_plan(self) -> tuple[tuple[int, ...], int] | None:
        """The boards and axis count of the steady cycle's read (:meth:`steady_cycle`):
        every expected board (two or more), in node order, each online and identified
        with one axis count, not classic CAN; None: no steady cycle (the general path).
        Kept with the board sets (made again when a board's state changes)."""
        sets = self.board_sets()
        if self._plan_of is not sets:
            self._plan_of, self._plan = sets, None
            views = sorted(sets.expected, key=lambda v: v.node)
            counts = {v.axis_count for v in views}
            if (not self.classic and len(views) >= 2 and len(counts) == 1
                    and all(v.online and v.identified for v in views)):
                count = counts.pop()
                if count is not None and count >= 1:
                    self._plan = (tuple(v.node for v in views), count)
        return self._plan

    def steady_cycle(self, t: float, counter: int, nodes: tuple[int, ...], n_axes: int,
                     frames: bytes, now: float) -> CycleResult | None:
        """One read of the steady cycle, SYNC ``counter`` and the Feedback ``frames`` of
        ``nodes`` (:meth:`steady_plan`'s) for it, all arrived at ``t``: what
        ``receive`` of its SYNC, :meth:`open_cycle`, ``receive`` of its run and
        :meth:`close_cycle` at ``now`` do for it, at once. None when that would not be
        the steady cycle (a slot already open, a SYNC already consumed, the plan changed):
        nothing changed, the caller hands the read's records to :meth:`receive`."""
        sets = self.board_sets()
        plan = self._plan if self._plan_of is sets else self.steady_plan()
        if self._slots or plan is None or plan[0] != nodes or plan[1] != n_axes:
            return None
        index = self._index(counter, inferred=False)
        consumed = self._consumed
        if consumed is not None and index <= consumed:
            return None
        # receive(SYNC): its slot (_slot)
        if self._last is None or index > self._last[1]:
            self._last = (counter, index, t)
        self._measure(index, t)
        # open_cycle
        skipped = 0 if consumed is None else max(0, index - consumed - 1)
        stats = self.stats
        stats.sync_missed += skipped
        self._consumed = index  # (the board sets are those above: no view changed since)
        # receive(run): _feedback_run's steady state
        boards = self.boards
        for node in nodes:
            view = boards[node]
            # not a state field: BoardView.__setattr__ would count nothing (a call saved)
            view.__dict__["last_heard"] = t
            if view.axes_wrong:
                view.axes_wrong = False
        block = FeedbackBlock(nodes, counter, t, frames, n_axes)
        # close_cycle
        self._behind = False
        missing = sets.expected_nodes.difference(nodes)
        stats.missing_feedback += len(missing)
        stats.cycles += 1
        self._last_feedback_t = t
        stats.sync_to_feedback.add(0.0)
        # (every board of the read was heard at t: only the others can have gone silent)
        heard = len(boards) == len(nodes) and now - t <= self.silence_timeout
        return self._result(now, counter, t, block, missing, False, skipped, 0.0, index,
                            sets if heard else None)

    def feedback_deadline(self, cycle: OpenCycle, timeout: float | None) -> float:
        """When to stop collecting (0.8 SYNC period after the SYNC, or ``timeout``)."""
        period = self.sync_period
        fb_timeout = timeout or (max(0.8 * period, 0.0005) if period else 0.01)
        return cycle.slot.t + fb_timeout

    def close_cycle(self, cycle: OpenCycle, now: float) -> CycleResult:
        """The result of ``cycle`` as collected by ``now`` (link clock)."""
        stats, slot = self.stats, cycle.slot
        counter = slot.counter
        self._slots.pop(counter, None)
        self._behind = bool(self._slots)  # collection ended by the next SYNC
        feedback: FeedbackBlock | dict[int, BoardFeedback]
        if slot.block is not None:
            feedback, last = slot.block, slot.block.t
        else:
            feedback = {n: p if isinstance(p, BoardFeedback) else
                        BoardFeedback(n, counter, p.t, p.words, p.motor_counts, p.currents)
                        for n, p in slot.boards.items() if p.words is not None}
            last = max(f.t for f in feedback.values()) if feedback else 0.0
        missing = cycle.nodes.difference(feedback)
        stats.missing_feedback += len(missing)
        stats.cycles += 1
        sync_to_fb = None
        if feedback:
            self._last_feedback_t = last
            if not slot.inferred:
                sync_to_fb = last - slot.t
                stats.sync_to_feedback.add(sync_to_fb)
        return self._result(now, counter, slot.t, feedback, missing, slot.inferred,
                            cycle.skipped, sync_to_fb, slot.index)

    def _result(self, now: float, counter: int, t_sync: float,
                feedback: FeedbackBlock | dict[int, BoardFeedback], missing: frozenset[int],
                inferred: bool, skipped: int, sync_to_fb: float | None, index: int,
                heard: _BoardSets | None = None) -> CycleResult:
        """A closed cycle's result: the silence check at ``now`` (``heard``: every board was
        heard within the silence timeout, none to check, and the board sets are these),
        then the reboots and late boards seen since the last result, and the board sets as
        they are."""
        if heard is None:
            self.check_silence(now)
        late = rebooted = _NONE
        if self._late:
            late, self._late = frozenset(self._late), set()
        if self._rebooted:
            rebooted, self._rebooted = frozenset(self._rebooted), set()
        sets = self.board_sets() if heard is None else heard
        # every field, in order, straight into the tuple: the named tuple's Python
        # ``__new__`` costs ~2.5 k instructions more (callgrind)
        return tuple.__new__(CycleResult, (
            counter, t_sync, feedback, missing, late, sets.offline, rebooted,
            {v.node: v.faults for v in sets.faulty} if sets.faulty else {}, inferred, skipped,
            self._last_latency, sync_to_fb, index))


__all__ = ["REPORTING", "SUPPORTED_FIRMWARE_MAJOR", "ModuleCore", "OpenCycle"]
