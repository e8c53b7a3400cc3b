"""Frames for the deframer tests (the host's compiled one, the emulator's): any header."""

from __future__ import annotations

import struct

from cobs import cobs

from protocol import framing


def raw_frame(version: int, seq: int, can_id: int, length: int, data: bytes) -> bytes:
    """A frame with any header (its CRC right): wrong versions, lengths and ids."""
    body = struct.pack("<BBHB", version, seq, can_id, length) + data
    return cobs.encode(body + framing.crc16(body).to_bytes(2, "big")) + b"\x00"
