"""The one schema of the wire: every message, its id, fields, types, scaling and units.

How it works: each message is a frozen dataclass whose fields carry wire
metadata (:func:`wire` for a scalar, :func:`per_axis` for one value per axis).
The function code (the upper 4 bits of the 11-bit id) and direction are class
attributes. Everything else is derived from these classes: the byte layouts
and the codec (``protocol.codec``), the schema fingerprint, the parameter
table, the DBC export (``fo dbc``) and the reference page ``docs/protocol.md``.

Two layouts share one schema:

* **full** (CAN FD and the serial bridge, up to 64 data bytes): one
  ``Feedback`` and one ``Command`` record per board and cycle, carrying every
  axis of the board (a leading axis-count byte, then the per-axis fields).
* **classic** (CAN 2.0, 8 data bytes): the fast path is one
  ``FeedbackAngles`` frame (4 raw AS5040 words), one ``FeedbackMotor`` frame
  (4 motor counts: the control law differentiates them every cycle) and one
  ``CommandSetpoints`` frame per board and cycle, 19 frames for a 24-axis
  cycle with the SYNC (the bus budget: docs/link.md); the measured currents
  (``FeedbackCurrent``) are sent every ``slow_divider``-th SYNC, staggered by
  node (:func:`slow_due`), and the axis modes (``AxisModes``) on change. Axes in
  ``AxisMode.POSITION`` run the board's own PD loop at its physics tick: the host
  sends, in turn, one ``CommandSetpoints`` (the feed-forward currents) or one
  ``CommandReference`` (the joint-angle references) per board and cycle, so the
  cycle keeps its 19 frames.

All multi-byte fields are little-endian. Scaled fields are stored as
integers: physical value = raw * scale.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any, ClassVar

# ---------------------------------------------------------------- metadata

#: struct codes of the wire types.
WIRE_TYPES: dict[str, str] = {
    "u8": "B",
    "i8": "b",
    "u16": "H",
    "i16": "h",
    "u32": "I",
    "i32": "i",
    "f32": "f",
}


@dataclass(frozen=True)
class WireField:
    """How one dataclass field travels: its type, scaling, unit and doc."""

    kind: str
    scale: float = 1.0
    unit: str = ""
    doc: str = ""
    per_axis: bool = False
    choices: type[enum.IntEnum] | None = None

    def __post_init__(self) -> None:
        if self.kind not in WIRE_TYPES:
            raise ValueError(f"unknown wire type {self.kind!r}")


def wire(
    kind: str,
    doc: str,
    *,
    scale: float = 1.0,
    unit: str = "",
    choices: type[enum.IntEnum] | None = None,
) -> Any:
    """A scalar wire field (used as the default of a dataclass field)."""
    meta = WireField(kind, scale, unit, doc, per_axis=False, choices=choices)
    return field(metadata={"wire": meta})


def per_axis(
    kind: str,
    doc: str,
    *,
    scale: float = 1.0,
    unit: str = "",
    choices: type[enum.IntEnum] | None = None,
) -> Any:
    """A per-axis wire field: a tuple with one value per axis of the board."""
    meta = WireField(kind, scale, unit, doc, per_axis=True, choices=choices)
    return field(metadata={"wire": meta})


class Direction(enum.Enum):
    """Who sends a message."""

    HOST_TO_BOARD = "host -> board"
    BOARD_TO_HOST = "board -> host"


class Layout(enum.Enum):
    """Which links a message belongs to."""

    ANY = "any"  # fits 8 bytes: classic CAN, CAN FD and serial
    FULL = "full"  # CAN FD and serial: variable axis count, up to 64 bytes
    CLASSIC = "classic"  # classic CAN fast/slow split, exactly 4 axis slots


#: axis slots of every classic-layout per-axis message.
CLASSIC_AXES = 4
#: SYNC rate of a 6-board module on classic CAN at 1 Mbit/s (Hz): a 3 ms cycle holds the
#: 2.6 ms of frames at worst-case stuffing plus the host's turnaround (docs/link.md,
#: "Bus budget").
CLASSIC_SYNC_HZ = 1000.0 / 3.0


def slow_due(counter: int, node: int, divider: int) -> bool:
    """Classic CAN: board ``node`` sends its slow frame (``FeedbackCurrent``) with SYNC
    ``counter`` (8-bit). Every ``divider``-th SYNC, staggered by node, so that the boards'
    slow frames fall on different SYNCs and no cycle carries more than
    ``ceil(boards / divider)`` of them (docs/link.md, "Bus budget")."""
    return (counter - node) % divider == 0
#: largest data field of a record (CAN FD).
MAX_DATA = 64


# ---------------------------------------------------------------- enums


class NmtCommand(enum.IntEnum):
    """Module control commands (CANopen NMT codes, plus clear-fault)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET = 0x81
    CLEAR_FAULT = 0x83


class BoardState(enum.IntEnum):
    """The lifecycle states a board reports (see ``protocol.lifecycle``)."""

    BOOTING = 0
    PRE_OPERATIONAL = 1
    OPERATIONAL = 2
    STOPPED = 3
    FAULT = 4


class AxisMode(enum.IntEnum):
    """What an axis does with its setpoint."""

    OFF = 0  # motor unpowered: the safe state
    CURRENT = 1  # setpoint is a motor current, A
    POSITION = 2  # classic CAN: the board's own PD loop on a reference (CommandReference),
    #               the setpoint its feed-forward current, A (docs/control.md, "Board loop")


class FaultBit(enum.IntEnum):
    """Bits of the latched fault word a board reports in its heartbeat."""

    WATCHDOG = 0  # no valid command within the watchdog timeout
    OVER_CURRENT = 1  # measured motor current above the current limit
    ENCODER_INVALID = 2  # AS5040 read failed (parity, field, CORDIC)
    MOTOR_STUCK = 3  # current applied, motor encoder not moving
    BROWN_OUT = 4  # supply dipped; board restarted its power stage
    COMMAND_INVALID = 5  # command out of range or for a disabled axis
    SEQUENCE = 6  # command sequence counter jumped
    INTERNAL = 15  # anything else


#: faults that stop a board's motors and latch it in FAULT until an explicit clear.
STOPPING_FAULTS: frozenset[FaultBit] = frozenset(
    {FaultBit.WATCHDOG, FaultBit.OVER_CURRENT, FaultBit.MOTOR_STUCK, FaultBit.BROWN_OUT,
     FaultBit.INTERNAL}
)
#: faults that latch their bit until a clear while motion goes on (the board keeps running).
WARNING_FAULTS: frozenset[FaultBit] = frozenset(FaultBit) - STOPPING_FAULTS


class ParamError(enum.IntEnum):
    """Error codes in a parameter reply."""

    OK = 0
    UNKNOWN_PARAMETER = 1
    OUT_OF_RANGE = 2
    READ_ONLY = 3
    BAD_AXIS = 4
    WRONG_STATE = 5


class ParamType(enum.Enum):
    """How a parameter's 32-bit value is read."""

    FLOAT = "f32"
    UINT = "u32"
    BOOL = "bool"


#: the ``axis`` value that addresses the board rather than one axis.
BOARD_AXIS = 0xFF


# ---------------------------------------------------------------- messages


@dataclass(frozen=True)
class Message:
    """Base of every message: ``node`` is the board (1..127, 0 = broadcast)."""

    FUNCTION: ClassVar[int]
    DIRECTION: ClassVar[Direction]
    LAYOUT: ClassVar[Layout] = Layout.ANY
    BROADCAST: ClassVar[bool] = False  # sent to node 0 only

    node: int


@dataclass(frozen=True)
class Nmt(Message):
    """Module control: start, stop, pre-operational, reset or clear fault."""

    FUNCTION = 0x0
    DIRECTION = Direction.HOST_TO_BOARD
    BROADCAST = True
    command: NmtCommand = wire("u8", "NMT command", choices=NmtCommand)
    target: int = wire("u8", "board addressed (0 = every board)")


@dataclass(frozen=True)
class Sync(Message):
    """The cycle clock: every board samples its encoders on SYNC and answers."""

    FUNCTION = 0x1
    DIRECTION = Direction.HOST_TO_BOARD
    BROADCAST = True
    counter: int = wire("u8", "cycle counter, wraps at 256")


@dataclass(frozen=True)
class FaultEvent(Message):
    """Sent once when a fault latches (like a CANopen EMCY)."""

    FUNCTION = 0x2
    DIRECTION = Direction.BOARD_TO_HOST
    fault_word: int = wire("u16", "latched fault word after the event (FaultBit)")
    axis: int = wire("u8", "axis concerned (255 = the board)")
    bit: int = wire("u8", "FaultBit that was raised", choices=FaultBit)
    detail: int = wire("i32", "fault-specific detail (e.g. current in mA)")


@dataclass(frozen=True)
class Feedback(Message):
    """Every axis of a board, sampled on SYNC (full layout)."""

    FUNCTION = 0x3
    DIRECTION = Direction.BOARD_TO_HOST
    LAYOUT = Layout.FULL
    sync: int = wire("u8", "SYNC counter this answers")
    words: tuple[int, ...] = per_axis("u16", "raw AS5040 word (decode with protocol.as5040)")
    motor_counts: tuple[int, ...] = per_axis("i16", "motor-side encoder count, wraps", unit="count")
    currents: tuple[float, ...] = per_axis("i16", "measured motor current", scale=0.001, unit="A")


@dataclass(frozen=True)
class FeedbackAngles(Message):
    """Classic CAN fast feedback: the 4 raw AS5040 words, every SYNC."""

    FUNCTION = 0x4
    DIRECTION = Direction.BOARD_TO_HOST
    LAYOUT = Layout.CLASSIC
    words: tuple[int, ...] = per_axis("u16", "raw AS5040 word (decode with protocol.as5040)")


@dataclass(frozen=True)
class FeedbackMotor(Message):
    """Classic CAN fast feedback: the 4 motor-side encoder counts, every SYNC."""

    FUNCTION = 0x5
    DIRECTION = Direction.BOARD_TO_HOST
    LAYOUT = Layout.CLASSIC
    motor_counts: tuple[int, ...] = per_axis("i16", "motor-side encoder count, wraps", unit="count")


@dataclass(frozen=True)
class FeedbackCurrent(Message):
    """Classic CAN slow feedback: measured motor currents, every slow_divider SYNCs."""

    FUNCTION = 0x6
    DIRECTION = Direction.BOARD_TO_HOST
    LAYOUT = Layout.CLASSIC
    currents: tuple[float, ...] = per_axis("i16", "measured motor current", scale=0.001, unit="A")


@dataclass(frozen=True)
class Command(Message):
    """One control tick for every axis of a board (full layout); feeds the watchdog."""

    FUNCTION = 0x7
    DIRECTION = Direction.HOST_TO_BOARD
    LAYOUT = Layout.FULL
    seq: int = wire("u8", "command counter, +1 each command")
    modes: tuple[AxisMode, ...] = per_axis("u8", "axis mode", choices=AxisMode)
    setpoints: tuple[float, ...] = per_axis("i16", "motor current setpoint", scale=0.001, unit="A")


@dataclass(frozen=True)
class CommandSetpoints(Message):
    """Classic CAN command: 4 current setpoints; feeds the watchdog."""

    FUNCTION = 0x8
    DIRECTION = Direction.HOST_TO_BOARD
    LAYOUT = Layout.CLASSIC
    setpoints: tuple[float, ...] = per_axis("i16", "motor current setpoint", scale=0.001, unit="A")


@dataclass(frozen=True)
class AxisModes(Message):
    """Classic CAN: the 4 axis modes, sent on change (does not feed the watchdog)."""

    FUNCTION = 0x9
    DIRECTION = Direction.HOST_TO_BOARD
    LAYOUT = Layout.CLASSIC
    modes: tuple[AxisMode, ...] = per_axis("u8", "axis mode", choices=AxisMode)


@dataclass(frozen=True)
class CommandReference(Message):
    """Classic CAN, axes in POSITION mode: 4 joint-angle references for the board's own
    loop, in raw AS5040 counts with 1/64-count resolution; feeds the watchdog."""

    FUNCTION = 0xF
    DIRECTION = Direction.HOST_TO_BOARD
    LAYOUT = Layout.CLASSIC
    references: tuple[float, ...] = per_axis(
        "u16", "joint-angle reference (raw AS5040 angle, 0 <= x < 1024)", scale=1.0 / 64,
        unit="count")


@dataclass(frozen=True)
class ParamRead(Message):
    """Ask a board for one parameter."""

    FUNCTION = 0xA
    DIRECTION = Direction.HOST_TO_BOARD
    index: int = wire("u16", "parameter index (see PARAMETERS)")
    axis: int = wire("u8", "axis (255 = the board)")


@dataclass(frozen=True)
class ParamWrite(Message):
    """Set one parameter; the board answers with a ParamReply."""

    FUNCTION = 0xB
    DIRECTION = Direction.HOST_TO_BOARD
    index: int = wire("u16", "parameter index (see PARAMETERS)")
    axis: int = wire("u8", "axis (255 = the board)")
    value: int = wire("u32", "raw 32-bit value (f32 bits for float parameters)")


@dataclass(frozen=True)
class ParamReply(Message):
    """A board's answer to a read or write: the value now in force, or an error."""

    FUNCTION = 0xC
    DIRECTION = Direction.BOARD_TO_HOST
    index: int = wire("u16", "parameter index")
    axis: int = wire("u8", "axis (255 = the board)")
    error: ParamError = wire("u8", "error code", choices=ParamError)
    value: int = wire("u32", "raw 32-bit value in force")


@dataclass(frozen=True)
class BootUp(Message):
    """A board announces itself after reset; the host checks the fingerprint."""

    FUNCTION = 0xD
    DIRECTION = Direction.BOARD_TO_HOST
    fingerprint: int = wire("u32", "schema fingerprint the firmware was built with")
    serial_number: int = wire("u16", "board serial number")
    firmware_version: int = wire("u8", "firmware version, major << 4 | minor")
    axis_count: int = wire("u8", "axes this board drives")


@dataclass(frozen=True)
class Heartbeat(Message):
    """Periodic board status: state, latched fault word and uptime."""

    FUNCTION = 0xE
    DIRECTION = Direction.BOARD_TO_HOST
    state: BoardState = wire("u8", "lifecycle state", choices=BoardState)
    fault_word: int = wire("u16", "latched fault word (FaultBit)")
    uptime_ms: int = wire("u32", "time since boot", unit="ms")
    cmd_seq: int = wire("u8", "last command counter received")


#: every message class, in function-code order.
MESSAGES: tuple[type[Message], ...] = (
    Nmt,
    Sync,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    FeedbackMotor,
    FeedbackCurrent,
    Command,
    CommandSetpoints,
    AxisModes,
    ParamRead,
    ParamWrite,
    ParamReply,
    BootUp,
    Heartbeat,
    CommandReference,
)


def wire_fields(cls: type[Message]) -> list[tuple[str, WireField]]:
    """The wire fields of a message class, in declaration order (``node`` excluded)."""
    return [(f.name, f.metadata["wire"]) for f in dataclasses.fields(cls) if "wire" in f.metadata]


# ---------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Parameter:
    """A board parameter: index, type, range, default and whether it is per axis."""

    index: int
    name: str
    type: ParamType
    default: float
    minimum: float
    maximum: float
    unit: str
    doc: str
    per_axis: bool = False
    writable: bool = True


PARAMETERS: tuple[Parameter, ...] = (
    Parameter(0x01, "watchdog_timeout_ms", ParamType.UINT, 50, 5, 1000, "ms",
              "no valid command for this long: motors off, WATCHDOG latched"),
    Parameter(0x02, "heartbeat_period_ms", ParamType.UINT, 100, 10, 5000, "ms",
              "period of the heartbeat message"),
    Parameter(0x03, "slow_divider", ParamType.UINT, 8, 1, 255, "SYNC",
              "classic CAN: measured currents every N-th SYNC"),
    Parameter(0x10, "current_limit_a", ParamType.FLOAT, 1.0, 0.0, 3.0, "A",
              "motor current limit; measured current above it latches OVER_CURRENT",
              per_axis=True),
    Parameter(0x11, "axis_enable", ParamType.BOOL, 1, 0, 1, "",
              "a disabled axis refuses commands other than OFF", per_axis=True),
    Parameter(0x12, "stuck_timeout_ms", ParamType.UINT, 1000, 10, 5000, "ms",
              "current above 80 % of the limit with no motor motion this long: MOTOR_STUCK",
              per_axis=True),
    Parameter(0x13, "position_kp_a_per_count", ParamType.FLOAT, 0.0, -1.0, 1.0, "A/count",
              "POSITION mode: current per count of joint error (reference - reading), signed "
              "by the encoder's direction", per_axis=True),
    Parameter(0x14, "position_kd_a_s_per_count", ParamType.FLOAT, 0.0, -0.01, 0.01,
              "A s/count", "POSITION mode: current per motor-encoder count/s, subtracted "
              "(the D term on the motor's filtered velocity)", per_axis=True),
    Parameter(0x15, "position_filter_s", ParamType.FLOAT, 0.002, 0.0, 0.1, "s",
              "POSITION mode: time constant of the motor velocity's first-order filter",
              per_axis=True),
    Parameter(0x16, "position_current_max_a", ParamType.FLOAT, 0.5, 0.0, 3.0, "A",
              "POSITION mode: the loop's output clamp (+-, and never above current_limit_a)",
              per_axis=True),
    Parameter(0x20, "serial_number", ParamType.UINT, 0, 0, 65535, "",
              "board serial number", writable=False),
    Parameter(0x21, "firmware_version", ParamType.UINT, 0, 0, 255, "",
              "firmware version, major << 4 | minor", writable=False),
    Parameter(0x22, "fingerprint", ParamType.UINT, 0, 0, 2**32 - 1, "",
              "schema fingerprint", writable=False),
    Parameter(0x23, "axis_count", ParamType.UINT, 4, 1, 10, "",
              "axes this board drives", writable=False),
    Parameter(0x30, "store_parameters", ParamType.BOOL, 0, 0, 1, "",
              "write 1: the writable values now in force survive reset and power-on; "
              "write 0: forget them (defaults at the next boot); reads 1 while a saved "
              "set is in force (like CANopen 0x1010)"),
)

PARAMETERS_BY_INDEX: dict[int, Parameter] = {p.index: p for p in PARAMETERS}
PARAMETERS_BY_NAME: dict[str, Parameter] = {p.name: p for p in PARAMETERS}
