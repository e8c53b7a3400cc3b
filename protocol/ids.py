"""CAN identifiers and the record that carries a message on any link.

The 11-bit id is ``function << 7 | node`` (CANopen-like): the upper 4 bits
say what the message is, the lower 7 bits which board (1..127, 0 = broadcast),
so standard CAN tools can filter by board.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.errors import LocalProtocolError

MAX_NODE = 127
BROADCAST_NODE = 0


def make_id(function: int, node: int) -> int:
    """The 11-bit CAN id of ``function`` (0..15) sent to or from ``node`` (0..127)."""
    if not 0 <= function <= 0xF:
        raise LocalProtocolError(f"function code {function} outside 0..15")
    if not 0 <= node <= MAX_NODE:
        raise LocalProtocolError(f"node {node} outside 0..{MAX_NODE}")
    return function << 7 | node


def split_id(can_id: int) -> tuple[int, int]:
    """``(function, node)`` of an 11-bit CAN id."""
    return (can_id >> 7) & 0xF, can_id & 0x7F


@dataclass(frozen=True, slots=True)
class Record:
    """A CAN-shaped record: 11-bit id and 0..64 data bytes (more than 8 = CAN FD)."""

    can_id: int
    data: bytes

    @property
    def function(self) -> int:
        """Function code (upper 4 bits of the id)."""
        return (self.can_id >> 7) & 0xF

    @property
    def node(self) -> int:
        """Board node id (lower 7 bits of the id)."""
        return self.can_id & 0x7F
