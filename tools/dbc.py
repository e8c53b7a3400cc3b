"""`fo dbc`: the schema as a DBC file for third-party CAN tools, built through cantools' model.

What the file says (docs/link.md, "DBC for CAN tools"):

* one node per board (``board_1`` .. ``board_N``) and the ``host``; each
  message is exported once per board node (``Feedback_1`` .. ``Feedback_6``),
  since a DBC frame id is fixed; full-layout messages for ``--axes`` axes
  (their axis-count byte is the ``n_axes`` signal); per-axis fields become
  ``<field>_<axis>`` signals;
* CAN FD frames (over 8 bytes) are marked FD: ``BusType "CAN FD"`` on the
  database and ``VFrameFormat StandardCAN_FD`` on each FD message, with the
  length padded to a legal CAN FD length;
* each raw AS5040 word is split into ``angle_<axis>`` (10 bits, in degrees)
  and its status bits ``ocf_ cof_ lin_ mag_inc_ mag_dec_ parity_<axis>``;
* ``ParamRead``/``ParamWrite``/``ParamReply`` are multiplexed on the
  parameter ``index``: one value signal per parameter, with its real type
  (float, unsigned, bool) and unit;
* ``GenMsgCycleTime`` of the cyclic messages at ``--sync-hz`` and the
  schema's default heartbeat period and slow divider.
"""

from __future__ import annotations

import argparse
import struct
from collections import OrderedDict
from pathlib import Path

from cantools.database.can import Bus, Database, Message, Node, Signal
from cantools.database.can.formats.dbc import DbcSpecifics
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.conversion import BaseConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from fo_firmware_host.files import atomic_write
from protocol import as5040, codec, schema
from protocol.bus_timing import fd_length
from protocol.ids import make_id
from protocol.link_url import MAX_SYNC_HZ
from protocol.schema import CLASSIC_AXES, PARAMETERS, WIRE_TYPES, ParamType
from tools._args import MAX_AXES, count, finite, output_file

HOST = "host"
#: the AS5040 status bits below the 10-bit angle (bit 5 .. bit 0 of the word).
AS5040_FLAGS = ("ocf", "cof", "lin", "mag_inc", "mag_dec", "parity")
PARAM_MESSAGES = (schema.ParamRead, schema.ParamWrite, schema.ParamReply)
#: cyclic messages: their period in SYNC periods (a parameter name: that parameter's default).
CYCLES: dict[type[schema.Message], int | str] = {
    schema.Sync: 1, schema.Feedback: 1, schema.FeedbackAngles: 1, schema.Command: 1,
    schema.CommandSetpoints: 1, schema.FeedbackMotor: 1,
    schema.FeedbackCurrent: "slow_divider",
}


def board(node: int) -> str:
    """The DBC node name of board ``node``."""
    return f"board_{node}"


def _size(w: schema.WireField) -> int:
    return struct.calcsize(WIRE_TYPES[w.kind])


def _signal(name: str, start_byte: int, w: schema.WireField, receivers: list[str]) -> Signal:
    choices: OrderedDict[int, str | NamedSignalValue] | None = None
    if w.choices is not None:
        choices = OrderedDict((int(e), e.name) for e in w.choices)
    conversion = BaseConversion.factory(
        scale=w.scale, offset=0, choices=choices, is_float=w.kind == "f32"
    )
    return Signal(name, start_byte * 8, _size(w) * 8, byte_order="little_endian",
                  is_signed=w.kind.startswith("i"), conversion=conversion,
                  unit=w.unit or None, comment=w.doc, receivers=receivers)


def _as5040_signals(axis: int, start_byte: int, receivers: list[str]) -> list[Signal]:
    """One raw word as its angle (degrees) and its six status bits."""
    bit0 = start_byte * 8
    angle = Signal(f"angle_{axis}", bit0 + 6, 10, byte_order="little_endian",
                   conversion=BaseConversion.factory(scale=360 / as5040.COUNTS, offset=0),
                   unit="deg", minimum=0, maximum=360 - 360 / as5040.COUNTS,
                   comment="AS5040 angle D9..D0 (word bits 15..6)", receivers=receivers)
    flags = [Signal(f"{flag}_{axis}", bit0 + 5 - k, 1, byte_order="little_endian",
                    comment=f"AS5040 status bit {5 - k}", receivers=receivers)
             for k, flag in enumerate(AS5040_FLAGS)]
    return [angle, *flags]


def _param_signals(cls: type[schema.Message], receivers: list[str]) -> list[Signal]:
    """ParamRead/Write/Reply: ``index`` multiplexes one typed value signal per parameter."""
    signals: list[Signal] = []
    offset = 0
    value_byte = None
    for name, w in codec.LAYOUTS[cls].scalars:
        if name == "value":
            value_byte = offset
        elif name == "index":
            index = _signal(name, offset, w, receivers)
            index.is_multiplexer = True
            index.conversion = BaseConversion.factory(scale=1, offset=0, choices=OrderedDict(
                (p.index, p.name) for p in PARAMETERS))
            signals.append(index)
        else:
            signals.append(_signal(name, offset, w, receivers))
        offset += _size(w)
    if value_byte is None:
        return signals
    for p in PARAMETERS:
        is_float = p.type is ParamType.FLOAT
        choices: OrderedDict[int, str | NamedSignalValue] | None = None
        if p.type is ParamType.BOOL:
            choices = OrderedDict([(0, "false"), (1, "true")])
        signals.append(Signal(
            p.name, value_byte * 8, 32, byte_order="little_endian",
            conversion=BaseConversion.factory(scale=1, offset=0, choices=choices,
                                              is_float=is_float),
            unit=p.unit or None, comment=p.doc, receivers=receivers,
            minimum=p.minimum, maximum=p.maximum,
            multiplexer_ids=[p.index], multiplexer_signal="index"))
    return signals


def _signals(cls: type[schema.Message], n_axes: int, receivers: list[str]
             ) -> tuple[list[Signal], int]:
    layout = codec.LAYOUTS[cls]
    if cls in PARAM_MESSAGES:
        return _param_signals(cls, receivers), layout.size(0)
    signals: list[Signal] = []
    offset = 0
    for name, w in layout.scalars:
        signals.append(_signal(name, offset, w, receivers))
        offset += _size(w)
    if layout.variable_axes:
        signals.append(_signal("n_axes", offset, schema.WireField("u8", doc="axes carried"),
                               receivers))
        offset += 1
    for name, w in layout.axes_fields:
        for axis in range(n_axes):
            if name == "words":
                signals += _as5040_signals(axis, offset, receivers)
            else:
                signals.append(_signal(f"{name}_{axis}", offset, w, receivers))
            offset += _size(w)
    return signals, offset


def cycle_ms(cls: type[schema.Message], sync_hz: float) -> int | None:
    """``GenMsgCycleTime`` of a message (None: sent on events)."""
    if cls is schema.Heartbeat:
        return int(schema.PARAMETERS_BY_NAME["heartbeat_period_ms"].default)
    periods = CYCLES.get(cls)
    if periods is None or sync_hz <= 0:
        return None
    if isinstance(periods, str):
        periods = int(schema.PARAMETERS_BY_NAME[periods].default)
    return max(1, round(periods * 1000 / sync_hz))


def _attributes(fd: bool) -> DbcSpecifics:
    bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
    return DbcSpecifics(
        attribute_definitions=OrderedDict(BusType=bus_type),
        attributes=OrderedDict(BusType=DbcAttribute("CAN FD" if fd else "CAN", bus_type)))


def build_database(boards: int = 6, axes: int = CLASSIC_AXES, sync_hz: float = 1000.0
                   ) -> Database:
    """The cantools database of every message for nodes 1..boards."""
    messages: list[Message] = []
    every_board = [board(n) for n in range(1, boards + 1)]
    for cls in schema.MESSAGES:
        nodes = [0] if cls.BROADCAST else range(1, boards + 1)
        n_axes = axes if codec.LAYOUTS[cls].variable_axes else CLASSIC_AXES
        to_board = cls.DIRECTION is schema.Direction.HOST_TO_BOARD
        for node in nodes:
            receivers = (every_board if node == 0 else [board(node)]) if to_board else [HOST]
            signals, size = _signals(cls, n_axes, receivers)
            is_fd = size > 8
            messages.append(Message(
                frame_id=make_id(cls.FUNCTION, node),
                name=cls.__name__ if cls.BROADCAST else f"{cls.__name__}_{node}",
                length=fd_length(size) if is_fd else size,
                signals=signals,
                comment=(cls.__doc__ or "").strip().splitlines()[0],
                senders=[HOST if to_board else board(node)],
                cycle_time=cycle_ms(cls, sync_hz),
                is_fd=is_fd,
                bus_name="fo",
            ))
    any_fd = any(m.is_fd for m in messages)
    return Database(
        messages=messages,
        nodes=[Node(HOST, comment="the host (fo daemon, fo calibrate)"),
               *(Node(board(n), comment=f"motor-driver board, node id {n}")
                 for n in range(1, boards + 1))],
        buses=[Bus("fo", baudrate=1_000_000, fd_baudrate=5_000_000 if any_fd else None)],
        version=f"0x{codec.FINGERPRINT:08X}",
        dbc_specifics=_attributes(any_fd),
    )


def dbc_text(boards: int = 6, axes: int = CLASSIC_AXES, sync_hz: float = 1000.0) -> str:
    """The DBC file's text."""
    return build_database(boards, axes, sync_hz).as_dbc_string()


def _run(args: argparse.Namespace) -> int:
    text = dbc_text(args.boards, args.axes, args.sync_hz)
    if args.output:
        atomic_write(Path(args.output), text.encode())
        print(f"wrote {args.output} ({len(text.splitlines())} lines)")
    else:
        print(text)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo dbc`."""
    parser = subparsers.add_parser("dbc", help="export the wire schema as a DBC file")
    parser.add_argument("-o", "--output", type=output_file, help="write to FILE (default: stdout)")
    parser.add_argument("--boards", type=count(1, 127), default=6,
                        help="board nodes to export (default 6)")
    parser.add_argument("--axes", type=count(1, MAX_AXES), default=4,
                        help="axes per full-layout message")
    parser.add_argument("--sync-hz", type=finite(1, MAX_SYNC_HZ), default=1000.0,
                        help="SYNC rate the cycle times assume (default 1000)")
    parser.set_defaults(func=_run)
