"""Serial framing: round trips, golden frames, and the deframer on hostile input."""

from __future__ import annotations

import json
import random
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import framing
from protocol.framing import Deframer, encode_frame
from protocol.ids import Record

GOLDEN = Path(__file__).parent.parent / "data" / "golden_frames.json"

records = st.builds(
    Record, st.integers(0, 0x7FF), st.binary(min_size=0, max_size=64)
)


def test_crc_algorithm_and_check_value() -> None:
    assert framing.CRC_NAME == "crc-ccitt-false"
    assert framing.crc16(b"123456789") == framing.CRC_CHECK == 0x29B1


def test_golden_frames() -> None:
    golden = json.loads(GOLDEN.read_text())
    expected = {
        "sync_seq0": (Record(0x080, b"\xc8"), 0),
        "feedback_seq255": (
            Record(0x181, bytes.fromhex("070434122180ffff0000ffff02000080ff7ff40106ff0000d204")),
            255,
        ),
        "empty_seq1": (Record(0x7FF, b""), 1),
    }
    for name, (record, seq) in expected.items():
        assert encode_frame(record, seq).hex() == golden[name]
        assert Deframer().feed(bytes.fromhex(golden[name])) == [record]


@given(st.lists(records, max_size=20))
def test_deframe_of_frames_is_identity(batch: list[Record]) -> None:
    wire = b"".join(encode_frame(r, i & 0xFF) for i, r in enumerate(batch))
    deframer = Deframer()
    assert deframer.feed(wire) == batch
    assert deframer.stats["frames"] == len(batch)
    bad = {k: v for k, v in deframer.stats.items() if k not in ("frames", "bytes")}
    assert not any(bad.values()), bad


@given(st.lists(records, min_size=1, max_size=5), st.data())
def test_frames_split_at_every_boundary(batch: list[Record], data: st.DataObject) -> None:
    wire = b"".join(encode_frame(r, i) for i, r in enumerate(batch))
    cut = data.draw(st.integers(0, len(wire)))
    deframer = Deframer()
    assert deframer.feed(wire[:cut]) + deframer.feed(wire[cut:]) == batch


def test_byte_by_byte_feed() -> None:
    batch = [Record(0x100 + i, bytes(range(i))) for i in range(20)]
    wire = b"".join(encode_frame(r, i) for i, r in enumerate(batch))
    deframer = Deframer()
    out = []
    for i in range(len(wire)):
        out += deframer.feed(wire[i : i + 1])
    assert out == batch


@settings(max_examples=200)
@given(st.binary(max_size=2000))
def test_random_bytes_never_raise(noise: bytes) -> None:
    deframer = Deframer()
    deframer.feed(noise)
    assert deframer.stats["bytes"] == len(noise)


def test_valid_frames_buried_in_garbage_are_all_recovered() -> None:
    rng = random.Random(1)
    batch = [Record(rng.randrange(0x800), rng.randbytes(rng.randrange(65))) for _ in range(300)]
    wire = bytearray()
    for i, record in enumerate(batch):
        garbage = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(0, 40)))
        wire += garbage + b"\x00" + encode_frame(record, i & 0xFF)
    deframer = Deframer()
    out = []
    for start in range(0, len(wire), 37):
        out += deframer.feed(bytes(wire[start : start + 37]))
    assert out == batch


def test_every_single_bit_flip_is_detected() -> None:
    samples = [
        Record(0x181, bytes(range(26))),
        Record(0x080, b"\x05"),
        Record(0x7FF, b""),
        Record(0x383, bytes(14)),
        Record(0x123, b"\x00" * 64),
        Record(0x456, bytes([0xFF]) * 64),
    ]
    for record in samples:
        frame = encode_frame(record, 17)
        for bit in range(len(frame) * 8):
            flipped = bytearray(frame)
            flipped[bit // 8] ^= 1 << (bit % 8)
            deframer = Deframer()
            out = deframer.feed(bytes(flipped) + b"\x00")
            assert out == [], (record, bit, out)
            rejected = sum(v for k, v in deframer.stats.items() if k not in ("frames", "bytes"))
            assert rejected >= 1, (record, bit)


def test_oversize_is_counted_and_followed_by_resync() -> None:
    deframer = Deframer()
    good = Record(0x181, b"abc")
    out = deframer.feed(b"\x01" * 500 + b"\x00" + encode_frame(good, 0))
    assert out == [good]
    assert deframer.stats["oversize"] == 1


def test_counters_match_what_was_injected() -> None:
    rng = random.Random(7)
    deframer = Deframer()
    wire = bytearray()
    expected = {"crc_errors": 0, "truncated": 0, "seq_gaps": 0, "frames": 0}
    seq = 0
    for _ in range(1000):
        frame = bytearray(encode_frame(Record(rng.randrange(0x800), rng.randbytes(8)), seq))
        seq = (seq + 1) & 0xFF
        roll = rng.random()
        if roll < 0.05:  # drop: the next good frame sees a sequence gap
            expected["seq_gaps"] += 1
            continue
        if roll < 0.10:  # corrupt one data byte so no zero appears: CRC catches it
            index = rng.randrange(1, len(frame) - 1)
            frame[index] = (frame[index] % 255) + 1 if frame[index] != 0xFF else 0x01
            if frame == bytearray(encode_frame(Record(0, b""), 0)):
                continue
            expected["crc_errors"] += 1
            expected["seq_gaps"] += 1
        elif roll < 0.15:  # cut short before its checksum
            frame = frame[:3] + b"\x00"
            expected["truncated"] += 1
            expected["seq_gaps"] += 1
        else:
            expected["frames"] += 1
        wire += frame
    wire += encode_frame(Record(0x001, b"end"), seq)  # a last good frame reveals trailing losses
    expected["frames"] += 1
    deframer.feed(bytes(wire))
    observed = {k: deframer.stats[k] for k in expected}
    # a corrupted COBS code byte may be caught as a COBS error or truncation instead of CRC
    caught = observed["crc_errors"] + deframer.stats["cobs_errors"] + observed["truncated"]
    caught += deframer.stats["bad_length"] + deframer.stats["bad_version"]
    assert observed["frames"] == expected["frames"]
    assert caught == expected["crc_errors"] + expected["truncated"]
    assert observed["seq_gaps"] == expected["seq_gaps"]


def test_duplicates_count_as_repeats_not_gaps() -> None:
    frame = encode_frame(Record(0x100, b"x"), 9)
    deframer = Deframer()
    assert len(deframer.feed(frame + frame)) == 2
    assert deframer.stats["seq_repeats"] == 1
    assert deframer.stats["seq_gaps"] == 0


def test_crc_and_cobs_run_their_c_code() -> None:
    """The deframer's per-frame work is in C: crcmod's extension and cobs's."""
    import sys
    import types

    from cobs import cobs

    assert sys.modules["crcmod.crcmod"]._usingExtension
    assert isinstance(cobs.decode, types.BuiltinFunctionType)


@given(st.lists(records, max_size=8), st.integers(0, 0xFF))
def test_encode_frames_is_encode_frame_of_each(batch: list[Record], seq: int) -> None:
    data, after = framing.encode_frames(batch, seq)
    assert data == b"".join(encode_frame(r, (seq + i) & 0xFF) for i, r in enumerate(batch))
    assert after == (seq + len(batch)) & 0xFF
    assert Deframer().feed(data) == batch


def test_a_joined_stream_skips_a_partial_first_frame_without_an_error() -> None:
    """A port opened on a live bridge starts wherever the bridge is: the tail of a frame
    sent before anyone listened is no error (under load `fo monitor` over a pty counted
    one CRC error in 5 of 6 runs); a whole first frame is kept; later damage counts."""
    frames = [encode_frame(Record(0x181 + i, bytes(range(i, i + 8))), i) for i in range(4)]
    wire = b"".join(frames)
    errors = ("crc_errors", "cobs_errors", "truncated", "bad_length", "bad_version",
              "oversize", "seq_gaps")
    plain_errors = 0
    for cut in range(len(frames[0])):
        joined, plain = Deframer(joined=True), Deframer()
        got = [r for i in range(cut, len(wire), 5) for r in joined.feed(wire[i:i + 5])]
        plain.feed(wire[cut:])
        plain_errors += sum(plain.stats[k] for k in errors)
        assert [r.can_id for r in got] == ([0x181] if cut == 0 else []) + [0x182, 0x183, 0x184]
        assert all(joined.stats[k] == 0 for k in errors), (cut, joined.stats)
        assert joined.stats["bytes"] == len(wire) - cut
        assert joined.stats["frames"] == len(got)
    # without joined=True every tail counts (not cut 0, the whole frame, nor the lone 0x00)
    assert plain_errors == len(frames[0]) - 2
    joined = Deframer(joined=True)
    joined.feed(wire[3:])
    bad = bytearray(frames[1])
    bad[2] ^= 0x40
    assert joined.feed(bytes(bad)) == [] and joined.stats["crc_errors"] == 1
