"""`fo dbc`: the schema as a DBC file, built through cantools' database model.

Each message is exported once per board node (``Feedback_1`` .. ``Feedback_6``),
since a DBC frame id is fixed; full-layout messages are exported for 4 axes
(their axis-count byte is the ``n_axes`` signal). Per-axis fields become
``<field>_<axis>`` signals.
"""

from __future__ import annotations

import argparse
import struct
from collections import OrderedDict
from pathlib import Path

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from fo_firmware_host.files import atomic_write
from protocol import codec, schema
from protocol.bus_timing import fd_length
from protocol.ids import make_id
from protocol.schema import CLASSIC_AXES, WIRE_TYPES
from tools._args import MAX_AXES, count, output_file

HOST, BOARD = "host", "board"


def _signal(name: str, start_byte: int, w: schema.WireField) -> Signal:
    length = struct.calcsize(WIRE_TYPES[w.kind]) * 8
    choices: OrderedDict[int, str | NamedSignalValue] | None = None
    if w.choices is not None:
        choices = OrderedDict((int(e), e.name) for e in w.choices)
    conversion = BaseConversion.factory(
        scale=w.scale, offset=0, choices=choices, is_float=w.kind == "f32"
    )
    return Signal(
        name,
        start_byte * 8,
        length,
        byte_order="little_endian",
        is_signed=w.kind.startswith("i"),
        conversion=conversion,
        unit=w.unit or None,
        comment=w.doc,
    )


def _signals(cls: type[schema.Message], n_axes: int) -> tuple[list[Signal], int]:
    layout = codec.LAYOUTS[cls]
    signals: list[Signal] = []
    offset = 0
    for name, w in layout.scalars:
        signals.append(_signal(name, offset, w))
        offset += struct.calcsize(WIRE_TYPES[w.kind])
    if layout.variable_axes:
        signals.append(_signal("n_axes", offset, schema.WireField("u8", doc="axes carried")))
        offset += 1
    for name, w in layout.axes_fields:
        size = struct.calcsize(WIRE_TYPES[w.kind])
        for axis in range(n_axes):
            signals.append(_signal(f"{name}_{axis}", offset, w))
            offset += size
    return signals, offset


def build_database(boards: int = 6, axes: int = CLASSIC_AXES) -> Database:
    """The cantools database of every message for nodes 1..boards."""
    messages: list[Message] = []
    for cls in schema.MESSAGES:
        nodes = [0] if cls.BROADCAST else range(1, boards + 1)
        n_axes = axes if codec.LAYOUTS[cls].variable_axes else CLASSIC_AXES
        for node in nodes:
            signals, size = _signals(cls, n_axes)
            is_fd = size > 8
            sender = HOST if cls.DIRECTION is schema.Direction.HOST_TO_BOARD else BOARD
            messages.append(
                Message(
                    frame_id=make_id(cls.FUNCTION, node),
                    name=cls.__name__ if cls.BROADCAST else f"{cls.__name__}_{node}",
                    length=fd_length(size) if is_fd else size,
                    signals=signals,
                    comment=(cls.__doc__ or "").strip().splitlines()[0],
                    senders=[sender],
                    is_fd=is_fd,
                )
            )
    return Database(
        messages=messages, nodes=[Node(HOST), Node(BOARD)], version=f"0x{codec.FINGERPRINT:08X}"
    )


def dbc_text(boards: int = 6, axes: int = CLASSIC_AXES) -> str:
    """The DBC file's text."""
    return build_database(boards, axes).as_dbc_string()


def _run(args: argparse.Namespace) -> int:
    text = dbc_text(args.boards, args.axes)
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
    parser.set_defaults(func=_run)
