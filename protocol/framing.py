"""Serial framing of records for the USB link to the motor-module bridge.

How it works. One record travels as

    COBS( version | seq | can_id | len | data | crc ) 0x00

(the byte table and a worked example are in docs/protocol.md, "Serial framing")

* ``version``: 1 byte, ``VERSION << 4`` (0x10; the lower nibble is ignored);
* ``seq``: 1 byte sequence number, +1 per frame, counted by each sender;
* ``can_id``: 2 bytes little-endian, the 11-bit id;
* ``len``: 1 byte, 0..64, the number of data bytes that follow;
* ``crc``: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no
  final xor; check value 0x29B1 for b"123456789"; crcmod's predefined name
  ``crc-ccitt-false``, not its ``crc-ccitt``), big-endian, over every byte
  before it.

COBS removes every zero from the frame, so 0x00 marks frame ends only.

The :class:`Deframer` is a streaming state machine with two states:
*collecting* (bytes go to a buffer bounded by the longest valid frame) and
*discarding* (the buffer overflowed: drop everything up to the next 0x00).
At each 0x00 the buffered frame is decoded and checked in order (COBS,
minimum length, CRC, version, length field); a failure is counted under
its reason and the frame dropped. It never raises on any input, and it
resynchronises at the next delimiter.

:meth:`Deframer.feed_runs` returns the same frames, except that consecutive
valid frames with the same function code and data length (a SYNC period's
Feedback of every board, the steady state) come as one :class:`FrameRun`: their
decoded bytes back to back, no object per frame, for a reader that takes them
whole (``numpy.frombuffer`` on :func:`frame_dtype`; the host's module core).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final, cast

import crcmod.predefined
import numpy as np
from cobs import cobs

from protocol.errors import LocalProtocolError
from protocol.ids import Record
from protocol.schema import MAX_DATA

#: protocol version carried in every frame header.
VERSION: Final = 1
#: the CRC algorithm and its check value (CRC of b"123456789").
CRC_NAME: Final = "crc-ccitt-false"
CRC_CHECK: Final = 0x29B1
crc16 = crcmod.predefined.mkCrcFun(CRC_NAME)
# crc16 is crcmod's Python wrapper ``crcfun(data, crc=init, table=t, fun=f)`` around its C
# function ``f`` (pure Python if the extension is not built): the encoder calls ``f`` itself.
_CRC_INIT, _CRC_TABLE, _crc16_c = crc16.__defaults__

_HEAD = struct.Struct("<BBHB")  # version<<4, seq, can_id, len
_CRC = struct.Struct(">H")
_CRC_SIZE: Final = _CRC.size
_VERSION_BYTE: Final = VERSION << 4
#: bytes of the header before a frame's data
HEAD_SIZE: Final = _HEAD.size
MIN_FRAME: Final = _HEAD.size + _CRC.size  # a record with no data
MAX_FRAME: Final = MIN_FRAME + MAX_DATA
#: longest COBS encoding of a valid frame (one overhead byte per 254).
MAX_ENCODED: Final = MAX_FRAME + MAX_FRAME // 254 + 1
DELIMITER: Final = b"\x00"


def encode_frame(record: Record, seq: int) -> bytes:
    """The bytes on the wire for ``record`` with sequence number ``seq`` (0..255)."""
    return encode_frames((record,), seq)[0]


def encode_frames(records: Iterable[Record], seq: int) -> tuple[bytes, int]:
    """The bytes on the wire for ``records`` in order, numbered from ``seq`` (0..255), and
    the sequence number after them; LocalProtocolError (nothing returned) if one does not
    fit. One pass for a whole send (the host's tick of commands)."""
    if not 0 <= seq <= 0xFF:
        raise LocalProtocolError(f"sequence number {seq} outside 0..255")
    parts = []
    pack, crc, encode = _HEAD.pack, _crc16_c, cobs.encode
    init, table = _CRC_INIT, _CRC_TABLE
    for record in records:
        can_id, data = record.can_id, record.data
        if not 0 <= can_id <= 0x7FF:
            raise LocalProtocolError(f"CAN id 0x{can_id:X} is not an 11-bit id")
        n = len(data)
        if n > MAX_DATA:
            raise LocalProtocolError(f"record of {n} bytes, over {MAX_DATA}")
        body = pack(_VERSION_BYTE, seq, can_id, n) + data
        parts.append(encode(body + crc(body, init, table).to_bytes(2, "big")))
        seq = (seq + 1) & 0xFF
    parts.append(b"")
    return DELIMITER.join(parts), seq


#: the counters of a Deframer, all starting at 0.
COUNTERS: Final = (
    "frames",  # valid frames returned
    "bytes",  # bytes fed
    "crc_errors",  # CRC mismatch
    "cobs_errors",  # not a valid COBS encoding
    "truncated",  # shorter than the minimum, or shorter than its length field says
    "oversize",  # no delimiter within MAX_ENCODED bytes
    "bad_version",  # header version is not ours
    "bad_length",  # length field over 64 or longer than the frame holds
    "seq_gaps",  # frames missing according to the sequence numbers
    "seq_repeats",  # a sequence number went backwards (duplicate or reordered frame)
)


@dataclass(frozen=True, slots=True)
class FrameRun:
    """``count`` consecutive valid frames of one read with the same function code and
    ``length`` data bytes: each frame decoded (header, data, CRC) and all back to back
    in ``frames``. Exactly the records :meth:`records` returns, as one object."""

    function: int
    length: int
    count: int
    frames: bytes

    def records(self) -> list[Record]:
        """The run's records, in order (what :meth:`Deframer.feed` returns for them)."""
        frames, size = self.frames, MIN_FRAME + self.length
        end = HEAD_SIZE + self.length
        return [Record(frames[k + 2] | frames[k + 3] << 8, frames[k + HEAD_SIZE:k + end])
                for k in range(0, len(frames), size)]


def frame_dtype(payload: np.dtype[Any]) -> np.dtype[Any]:
    """The numpy dtype of one frame of a :class:`FrameRun` whose data is ``payload``
    (``protocol.codec.payload_dtype``): header fields, ``data``, ``crc``."""
    return np.dtype([("version", "u1"), ("seq", "u1"), ("can_id", "<u2"), ("length", "u1"),
                     ("data", payload), ("crc", ">u2")])


class Deframer:
    """Streaming deframer: ``feed(bytes) -> [Record]``, counting and skipping bad frames.

    ``joined``: the stream was joined while running (a serial port opened on a live
    bridge): what comes before the first delimiter may be the tail of a frame sent before
    anyone listened. It is decoded if it is a whole frame; if not, it is skipped without
    counting an error (its bytes are counted)."""

    def __init__(self, *, joined: bool = False) -> None:
        self._buffer = bytearray()
        self._discarding = False
        self._joining = joined
        self._expected_seq: int | None = None
        self.last_seq: int | None = None
        self.stats: dict[str, int] = dict.fromkeys(COUNTERS, 0)

    def reset(self) -> None:
        """Forget any partial frame and the sequence (e.g. after the port reopened)."""
        self._buffer.clear()
        self._discarding = False
        self._expected_seq = None

    def feed(self, data: bytes) -> list[Record]:
        """Consume ``data``; return the valid records completed by it, in order.

        One pass over a whole read: split at the delimiters, then per frame the C
        paths of cobs and crcmod and one header unpack (no call per frame)."""
        return cast(list[Record], self._feed(data, False))

    def feed_runs(self, data: bytes) -> list[Record | FrameRun]:
        """:meth:`feed`, with every run of two or more consecutive frames of the same
        function code and data length as one :class:`FrameRun` (same counters)."""
        return self._feed(data, True)

    def _feed(self, data: bytes, runs: bool) -> list[Record | FrameRun]:
        if self._joining:
            return self._join(data, runs)
        stats = self.stats
        stats["bytes"] += len(data)
        *complete, rest = data.split(DELIMITER)
        records: list[Record | FrameRun] = []
        run: list[bytes] = []  # frames of the run being gathered (runs only)
        run_key = run_id = -1  # its function << 8 | length, its first frame's CAN id
        if complete:
            buffer = self._buffer
            decode, crc, head = cobs.decode, _crc16_c, _HEAD.unpack_from
            init, table = _CRC_INIT, _CRC_TABLE
            expected = self._expected_seq
            frames = 0
            for chunk in complete:
                if self._discarding:
                    self._discarding = False
                    continue
                if buffer:
                    buffer += chunk
                    chunk = bytes(buffer)
                    buffer.clear()
                n = len(chunk)
                if n > MAX_ENCODED:
                    stats["oversize"] += 1
                    continue
                if not n:
                    continue
                try:
                    frame = decode(chunk)
                except cobs.DecodeError:
                    stats["cobs_errors"] += 1
                    continue
                size = len(frame) - _CRC_SIZE
                if size < HEAD_SIZE:
                    stats["truncated"] += 1
                    continue
                if crc(frame, init, table):  # over a frame ending in its own CRC: 0 (no xor)
                    stats["crc_errors"] += 1
                    continue
                header, seq, can_id, length = head(frame)
                if header >> 4 != VERSION:
                    stats["bad_version"] += 1
                    continue
                if length > MAX_DATA or can_id > 0x7FF or size != HEAD_SIZE + length:
                    stats["truncated" if size < HEAD_SIZE + length else "bad_length"] += 1
                    continue
                if expected is not None and seq != expected:
                    jump = (seq - expected) & 0xFF
                    if jump < 0x80:
                        stats["seq_gaps"] += jump
                    else:
                        stats["seq_repeats"] += 1
                expected = (seq + 1) & 0xFF
                self.last_seq = seq
                frames += 1
                if not runs:
                    records.append(Record(can_id, frame[HEAD_SIZE:size]))
                    continue
                key = (can_id >> 7) << 8 | length
                if key == run_key:
                    run.append(frame)
                    continue
                if run:
                    records.append(_run_or_record(run, run_key, run_id))
                run, run_key, run_id = [frame], key, can_id
            if run:
                records.append(_run_or_record(run, run_key, run_id))
            self._expected_seq = expected
            stats["frames"] += frames
        if rest and not self._discarding:
            self._buffer += rest
            if len(self._buffer) > MAX_ENCODED:
                stats["oversize"] += 1
                self._buffer.clear()
                self._discarding = True
        return records

    def _join(self, data: bytes, runs: bool) -> list[Record | FrameRun]:
        """Up to the first delimiter of a joined stream: fed with its errors uncounted."""
        end = data.find(DELIMITER)
        head, rest = (data, b"") if end < 0 else (data[:end + 1], data[end + 1:])
        self._joining = False
        counted, self.stats = self.stats, dict.fromkeys(COUNTERS, 0)
        try:
            records = self._feed(head, runs)
        finally:
            scratch, self.stats = self.stats, counted
        counted["bytes"] += scratch["bytes"]
        counted["frames"] += scratch["frames"]
        if end < 0:
            self._joining = True
            return records
        return records + self._feed(rest, runs) if rest else records


def _run_or_record(frames: list[bytes], key: int, can_id: int) -> Record | FrameRun:
    """One gathered run: a Record if it holds one frame, else a FrameRun."""
    length = key & 0xFF
    if len(frames) == 1:
        return Record(can_id, frames[0][HEAD_SIZE:HEAD_SIZE + length])
    return FrameRun(key >> 8, length, len(frames), b"".join(frames))
