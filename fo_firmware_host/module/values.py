"""The values the module core takes and gives: commands, feedback, cycle results, board views.

All pure and immutable except :class:`BoardView`, the core's live view of one board
(docs/link.md, "Session").
"""

from __future__ import annotations

import array
import functools
import math
import operator
from collections.abc import Iterator, Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, cast

import numpy as np
from numpy.typing import NDArray

from protocol import as5040, codec, framing
from protocol.errors import LocalProtocolError
from protocol.ids import MAX_NODE
from protocol.schema import (
    PARAMETERS_BY_NAME,
    AxisMode,
    BoardState,
    Command,
    FaultBit,
    Feedback,
)

_SLOW_DEFAULT = int(PARAMETERS_BY_NAME["slow_divider"].default)
_NAMED_BITS = sum(1 << int(b) for b in FaultBit)


@functools.lru_cache(maxsize=256)
def decode_faults(word: int) -> frozenset[FaultBit]:
    """The named bits of a fault word (bits the schema does not name count as INTERNAL).

    Cached: the module core asks for every board with a latched word every cycle."""
    bits = {b for b in FaultBit if word >> int(b) & 1}
    if word & ~_NAMED_BITS:
        bits.add(FaultBit.INTERNAL)
    return frozenset(bits)


# ---------------------------------------------------------------- commands


class BoardCommand(NamedTuple):
    """One board's part of a control tick: a mode and a current setpoint (A) per axis
    (a named tuple: the loop makes one per board and cycle). ``references``: classic CAN's
    board loop (axes in POSITION mode), the joint-angle references in raw AS5040 counts;
    the setpoints are then the loop's feed-forward currents."""

    node: int
    setpoints: tuple[float, ...]
    modes: tuple[AxisMode, ...]
    references: tuple[float, ...] | None = None


@dataclass(slots=True)  # (not frozen: a frozen one's init took ~8.5 k instructions a tick)
class CommandBlock:
    """One tick's Commands as the law's arrays (the loop's steady state): boards ``nodes``
    in order, each of the same number of axes, their setpoints (A) back to back
    (float64, ``len(nodes)`` times the axes), ``off`` the axes OFF (None: every axis
    CURRENT). A link frames it straight from the arrays; :meth:`commands` is the same
    tick as :class:`BoardCommand` tuples (the record path), ``made`` when the caller
    holds them already (the loop's OFF commands). ``references`` (raw AS5040 counts):
    the axes not OFF run the board loop (POSITION mode, classic CAN), the setpoints are
    its feed-forward. ``len`` is the boards. A value: made whole, never changed after."""

    nodes: tuple[int, ...]
    setpoints: NDArray[np.float64]
    off: NDArray[np.bool_] | None = None
    made: tuple[BoardCommand, ...] | None = None
    references: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.nodes)

    def commands(self) -> list[BoardCommand]:
        """The tick as one :class:`BoardCommand` per board."""
        if self.made is not None:
            return list(self.made)
        k = len(self.setpoints) // max(len(self.nodes), 1)
        amps, off = self.setpoints.tolist(), self.off
        refs = None if self.references is None else self.references.tolist()
        mode = AxisMode.CURRENT if refs is None else AxisMode.POSITION
        on = (mode,) * k
        out = []
        for b, node in enumerate(self.nodes):
            sl = slice(b * k, (b + 1) * k)
            modes = on
            if off is not None and off[sl].any():
                modes = tuple(AxisMode.OFF if o else mode for o in off[sl])
            out.append(BoardCommand(node, tuple(amps[sl]), modes,
                                    None if refs is None else tuple(refs[sl])))
        return out


class CommandSeqs(MutableMapping[int, int]):
    """The next Command sequence number of each board, by node id (a board absent: none
    sent yet). Node ids 0..127 live in one flat ``array`` (-1: absent), which a compiled
    framer reads and advances in place at its address (``cframing.CommandFramer``); any
    other key (a node the encoder then refuses) in a dict beside it. A node is a key by
    its value, as in a dict: a numpy integer is the int's slot."""

    __slots__ = ("_other", "array")

    def __init__(self) -> None:
        self.array = array.array("q", [-1]) * (MAX_NODE + 1)
        self._other: dict[int, int] = {}

    @staticmethod
    def _slot(node: object) -> int | None:
        """The array index of ``node`` (an integer of any type, 0..127), else None."""
        if type(node) is not int:
            try:
                node = operator.index(node)  # type: ignore[arg-type]
            except TypeError:
                return None
        assert isinstance(node, int)
        return node if 0 <= node <= MAX_NODE else None

    def get(self, node: int, default: Any = None) -> Any:
        """The node's number, or ``default`` (the encoders' hot path: no KeyError)."""
        if type(node) is int and 0 <= node <= MAX_NODE:
            seq = self.array[node]
            return default if seq < 0 else seq
        slot = self._slot(node)
        if slot is not None:
            seq = self.array[slot]
            return default if seq < 0 else seq
        return self._other.get(node, default)

    def __getitem__(self, node: int) -> int:
        seq = self.get(node)
        if seq is None:
            raise KeyError(node)
        return int(seq)

    def __setitem__(self, node: int, seq: int) -> None:
        slot = self._slot(node)
        if slot is not None:
            self.array[slot] = seq
        else:
            self._other[node] = seq

    def __delitem__(self, node: int) -> None:
        if self.get(node) is None:
            raise KeyError(node)
        slot = self._slot(node)
        if slot is not None:
            self.array[slot] = -1
        else:
            del self._other[node]

    def __iter__(self) -> Iterator[int]:
        yield from (node for node, seq in enumerate(self.array) if seq >= 0)
        yield from self._other

    def __len__(self) -> int:
        return sum(seq >= 0 for seq in self.array) + len(self._other)

    def clear(self) -> None:
        self.array[:] = array.array("q", [-1]) * (MAX_NODE + 1)
        self._other.clear()


#: what a tick sends: one command per board, or the law's arrays
TickCommands = Sequence[BoardCommand] | CommandBlock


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


class BoardFeedback(NamedTuple):
    """One board's feedback for one SYNC (classic CAN: counts/currents only on slow cycles).

    A named tuple, not a frozen dataclass: the core makes one per board and cycle, and a
    tuple is built in one call (a frozen dataclass's ``__init__`` sets each field apart)."""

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


#: a Feedback's A per raw current unit (what the record path multiplies by)
FEEDBACK_CURRENT_SCALE = float(dict(codec.LAYOUTS[Feedback].axes_fields)["currents"].scale)
#: a Command's raw setpoint units per A (what the record path multiplies by, then rounds)
COMMAND_RAW_PER_AMP = 1.0 / dict(codec.LAYOUTS[Command].axes_fields)["setpoints"].scale


@functools.lru_cache(maxsize=8)
def feedback_frame_dtype(n_axes: int) -> np.dtype[Any]:
    """The numpy dtype of one framed Feedback record of ``n_axes`` axes."""
    return framing.frame_dtype(codec.payload_dtype(Feedback, n_axes))


class FeedbackBlock(Mapping[int, BoardFeedback]):
    """The Feedback of several boards for one SYNC, all arrived at ``t``: a run's decoded
    ``frames`` (one per board, in arrival order ``nodes``, ``n_axes`` each), what the
    module core keeps instead of one :class:`BoardFeedback` each. ``words``,
    ``motor_counts``, ``currents_raw`` (raw wire values, ``current_scale`` A per count)
    are array views of them (one row per board), made when first asked for (the steady
    cycle folds the frames in C instead). As a mapping it is the ``{node: BoardFeedback}``
    those records would have made, each built when first asked for."""

    __slots__ = ("_data", "_made", "frames", "n_axes", "nodes", "sync", "t")

    current_scale = FEEDBACK_CURRENT_SCALE

    def __init__(self, nodes: tuple[int, ...], sync: int, t: float, frames: bytes,
                 n_axes: int) -> None:
        self.nodes, self.sync, self.t, self.frames, self.n_axes = nodes, sync, t, frames, n_axes
        self._made: dict[int, BoardFeedback] = {}
        self._data: Any = None

    def _field(self, name: str) -> Any:
        if self._data is None:
            self._data = np.frombuffer(self.frames, feedback_frame_dtype(self.n_axes))["data"]
        return self._data[name]

    @property
    def words(self) -> NDArray[np.uint16]:
        """Encoder words, one row per board."""
        return cast(NDArray[np.uint16], self._field("words"))

    @property
    def motor_counts(self) -> NDArray[np.int16]:
        """Motor counters (16-bit), one row per board."""
        return cast(NDArray[np.int16], self._field("motor_counts"))

    @property
    def currents_raw(self) -> NDArray[np.int16]:
        """Measured currents in raw units, one row per board."""
        return cast(NDArray[np.int16], self._field("currents"))

    def currents(self) -> NDArray[np.float64]:
        """Measured currents (A), one row per board: the same floats as the records'."""
        return self.currents_raw.astype(np.float64) * self.current_scale

    def __getitem__(self, node: int) -> BoardFeedback:
        made = self._made.get(node)
        if made is None:
            if node not in self.nodes:
                raise KeyError(node)
            i = self.nodes.index(node)
            made = self._made[node] = BoardFeedback(
                node, self.sync, self.t, tuple(self.words[i].tolist()),
                tuple(self.motor_counts[i].tolist()),
                tuple(map(self.current_scale.__mul__, self.currents_raw[i].tolist())))
        return made

    def __contains__(self, node: object) -> bool:
        return node in self.nodes

    def __iter__(self) -> Iterator[int]:
        return iter(self.nodes)

    def __len__(self) -> int:
        return len(self.nodes)


class CycleResult(NamedTuple):
    """What one control tick brought back (a named tuple: one per cycle, built in one call
    where a frozen dataclass set each of its 13 fields apart).

    ``feedback`` holds every board that answered this SYNC; ``missing`` the
    expected boards that did not by the deadline; ``late`` boards whose
    feedback for an earlier SYNC came after its deadline (during this
    cycle); ``offline`` boards silent for too long; ``rebooted`` boards that
    restarted since the last cycle (re-initialised, now PRE_OPERATIONAL);
    ``faults`` the latched fault bits of every board that has any.
    ``latency_s`` is last feedback of the previous cycle -> this call's
    commands sent; ``sync_to_feedback_s`` this SYNC -> its last feedback.
    ``t_sync`` is when the SYNC *arrived* (several can arrive in one read);
    ``index`` counts SYNCs since the session began (the 8-bit counter
    unwrapped): ``index * period`` is the module's own time stamp of the sample.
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
    index: int = 0  # type: ignore[assignment]  # (a field: it hides tuple.index)

    @property
    def complete(self) -> bool:
        """Every expected board answered in time."""
        return not self.missing


#: the :class:`BoardView` fields the per-cycle board sets are made from (usable, reporting,
#: operational, faulty): a write that changes one of them counts a change (``BoardView.changes``).
_STATE_FIELDS = frozenset({"axis_count", "fingerprint", "state", "fault_word", "online",
                           "refused"})
_UNSET = object()


@dataclass
class BoardView:
    """The host's view of one board.

    ``BoardView.changes`` (class-wide) counts the writes that change a field of
    ``_STATE_FIELDS`` on any view: the module core and the control loop keep the
    per-cycle board sets (expected, sendable, offline, faulty) until it moves, instead of
    testing every board every cycle; a board's ``last_heard`` (written every cycle) is
    not counted."""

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
    axes_wrong: bool = False
    """Its feedback's axis count differs from its BootUp's (named once, until right)."""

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

    changes: ClassVar[int] = 0

    def __setattr__(self, name: str, value: Any) -> None:
        attrs = self.__dict__
        if name in _STATE_FIELDS and attrs.get(name, _UNSET) != value:
            BoardView.changes += 1  # (a heartbeat rewrites the same state ten times a second)
        attrs[name] = value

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
