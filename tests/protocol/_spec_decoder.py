"""A serial-frame decoder written from docs/protocol.md ("Serial framing") alone.

It imports nothing of ``protocol``: it is what an outsider would write from the
page's byte table, CRC parameters and COBS description, to check that the page
is exact enough to interoperate with the real codec.
"""

from __future__ import annotations

from typing import NamedTuple

VERSION = 1
MIN_FRAME = 7  # version, seq, can_id (2), len, crc (2)
MAX_DATA = 64


class Frame(NamedTuple):
    seq: int
    can_id: int
    data: bytes


def crc16_ccitt_false(data: bytes) -> int:
    """Poly 0x1021, init 0xFFFF, not reflected, no final xor (bit by bit)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def cobs_decode(data: bytes) -> bytes | None:
    """Read a code byte c, copy c - 1 bytes, then a 0x00 unless c = 0xFF or at the end."""
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        run = data[i + 1 : i + code]
        if code == 0 or len(run) != code - 1 or 0 in run:
            return None
        out += run
        i += code
        if code != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


def decode_piece(piece: bytes) -> Frame | None:
    """One piece between 0x00 delimiters, checked in the page's order; None if refused."""
    frame = cobs_decode(piece)
    if frame is None or len(frame) < MIN_FRAME:
        return None
    if crc16_ccitt_false(frame[:-2]) != int.from_bytes(frame[-2:], "big"):
        return None
    if frame[0] >> 4 != VERSION:
        return None
    length = frame[4]
    if length > MAX_DATA or length != len(frame) - MIN_FRAME:
        return None
    return Frame(frame[1], frame[2] | frame[3] << 8, frame[5 : 5 + length])


def decode_stream(stream: bytes) -> list[Frame]:
    """Every valid frame of a byte stream (the part after the last 0x00 is left out)."""
    *pieces, _rest = stream.split(b"\x00")
    return [f for f in map(decode_piece, filter(None, pieces)) if f is not None]
