"""`fo demo`: the whole system on the emulated motor module.

Until the daemon lands this shows the wire: the schema table and one
decoded 24-axis exchange through the real serial framing.
"""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.table import Table

from protocol import as5040, codec, schema
from protocol.framing import Deframer, encode_frame


def _exchange() -> Table:
    table = Table(title="one SYNC cycle of a 6-board module, framed and deframed")
    for column in ("id", "message", "decoded"):
        table.add_column(column)
    deframer = Deframer()
    wire = bytearray()
    messages: list[schema.Message] = [schema.Sync(node=0, counter=1)]
    for node in range(1, 7):
        words = tuple(as5040.encode((100 * node + 7 * a) % 1024) for a in range(4))
        messages.append(
            schema.Feedback(node=node, sync=1, words=words, motor_counts=(0, 10, -10, 5),
                            currents=(0.12, -0.05, 0.0, 0.3))
        )
        messages.append(
            schema.Command(node=node, seq=1, modes=(schema.AxisMode.CURRENT,) * 4,
                           setpoints=(0.1, 0.0, -0.1, 0.2))
        )
    for seq, message in enumerate(messages):
        wire += encode_frame(codec.encode(message), seq)
    for record in deframer.feed(bytes(wire)):
        message = codec.decode(record)
        text = str(message)
        if isinstance(message, schema.Feedback):
            angles = [as5040.decode(w) for w in message.words]
            text = "angles " + ", ".join(
                f"{s.counts}{'' if s.valid else '!'}" for s in angles
            ) + f"; currents {message.currents}"
        table.add_row(f"0x{record.can_id:03X}", type(message).__name__, text)
    return table


def _run(args: argparse.Namespace) -> int:
    console = Console()
    console.print(f"schema fingerprint 0x{codec.FINGERPRINT:08X}")
    console.print(_exchange())
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo demo`."""
    parser = subparsers.add_parser("demo", help="run the whole system on the emulated module")
    parser.set_defaults(func=_run)
