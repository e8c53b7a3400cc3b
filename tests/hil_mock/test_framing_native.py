"""The serial edge's compiled framing is ``protocol.framing``'s, byte for byte: the
deframer gives exactly ``Deframer.feed``'s records, counters and ``last_seq`` after every
read of hostile streams cut at random points; the encoder exactly ``encode_frames``'
bytes and sequence number, and where a record does not fit, its error."""

from __future__ import annotations

import random

import pytest
from cobs import cobs

from hil_mock import framing_native
from protocol import framing
from protocol.errors import LocalProtocolError
from protocol.framing import MAX_ENCODED, Deframer, encode_frames
from protocol.ids import Record
from tests.wire_frames import raw_frame

WIRE = framing_native.load()
needs_wire = pytest.mark.skipif(WIRE is None, reason="no compiled framing (FO_NO_JIT or no gcc)")


def hostile_stream(rng: random.Random, frames: int) -> bytes:
    """Valid frames mixed with every kind of bad one, gaps, repeats and garbage."""
    parts: list[bytes] = []
    seq = rng.randrange(256)
    for _ in range(frames):
        kind = rng.random()
        data = rng.randbytes(rng.choice((0, 1, 8, 14, 26, 64)))
        can_id = rng.randrange(0x800)
        if kind < 0.45:
            parts.append(framing.encode_frame(Record(can_id, data), seq))
        elif kind < 0.52:  # a flipped bit (CRC, COBS or header)
            wire = bytearray(framing.encode_frame(Record(can_id, data), seq))
            k = rng.randrange(len(wire) - 1)
            wire[k] ^= 1 << rng.randrange(8)
            parts.append(bytes(wire))
        elif kind < 0.58:  # truncated
            wire = framing.encode_frame(Record(can_id, data), seq)
            parts.append(wire[:rng.randrange(1, len(wire) - 1)] + b"\x00")
        elif kind < 0.63:  # wrong version, length field, id
            version = rng.choice((0x00, 0x20, 0xF0, 0x1F))
            length = rng.choice((len(data), len(data) + 1, 65, 255, max(0, len(data) - 1)))
            parts.append(raw_frame(version, seq, rng.choice((can_id, 0x800, 0xFFFF)), length,
                                   data))
        elif kind < 0.68:  # oversize: no delimiter for a long while
            parts.append(bytes(rng.randrange(1, 256) for _ in range(rng.randint(60, 300))))
        elif kind < 0.73:  # garbage, empty frames
            parts.append(rng.randbytes(rng.randint(1, 20)) + b"\x00" * rng.randint(0, 3))
        elif kind < 0.78:  # a repeat or a gap (either side of the half-way jump)
            seq = (seq + rng.choice((-3, -1, 1, 2, 40, 126, 127, 128, 129))) & 0xFF
            parts.append(framing.encode_frame(Record(can_id, data), seq))
        elif kind < 0.82:  # a frame of valid COBS but under the minimum size
            parts.append(cobs.encode(rng.randbytes(rng.randint(0, 6))) + b"\x00")
        else:  # a SYNC period's commands, as the host sends them
            wire, _ = encode_frames([Record(0x200 | n, rng.randbytes(14)) for n in range(1, 7)],
                                    seq)
            parts.append(wire)
            seq = (seq + 5) & 0xFF
        seq = (seq + 1) & 0xFF
    return b"".join(parts)


def feed_both(stream: bytes, rng: random.Random) -> tuple[Deframer, framing_native.CDeframer]:
    """Both deframers fed ``stream`` in the same random cuts, compared after every read."""
    assert WIRE is not None
    python, compiled = Deframer(), framing_native.CDeframer(WIRE)
    at = 0
    while at < len(stream):
        n = rng.choice((1, 2, 7, 40, 73, 74, 200, 1000))
        chunk = stream[at:at + n]
        at += n
        assert compiled.feed(chunk) == python.feed(chunk)
        assert compiled.stats == python.stats
        assert compiled.last_seq == python.last_seq
    return python, compiled


@needs_wire
@pytest.mark.parametrize("seed", range(40))
def test_the_compiled_deframer_is_the_protocols_on_hostile_streams(seed: int) -> None:
    rng = random.Random(seed)
    python, _ = feed_both(hostile_stream(rng, 300), rng)
    assert python.stats["frames"] > 50  # a stream of mostly frames, not only noise


@needs_wire
def test_every_counter_is_exercised_across_the_streams() -> None:
    totals = dict.fromkeys(framing.COUNTERS, 0)
    for seed in range(40):
        rng = random.Random(seed)
        python, _ = feed_both(hostile_stream(rng, 300), rng)
        for name, value in python.stats.items():
            totals[name] += value
    assert all(totals.values()), totals


@needs_wire
def test_every_single_bit_flip_of_a_commands_read_counts_the_same() -> None:
    assert WIRE is not None
    wire, _ = encode_frames([Record(0x200 | n, bytes(range(n, n + 14))) for n in range(1, 7)],
                            17)
    for bit in range(8 * len(wire)):
        hit = bytearray(wire)
        hit[bit // 8] ^= 1 << (bit % 8)
        python, compiled = Deframer(), framing_native.CDeframer(WIRE)
        for read in (bytes(hit), wire):
            assert compiled.feed(read) == python.feed(read)
            assert compiled.stats == python.stats
            assert compiled.last_seq == python.last_seq


@needs_wire
def test_overflow_discards_to_the_next_delimiter_and_reset_forgets_the_sequence() -> None:
    assert WIRE is not None
    good = framing.encode_frame(Record(0x181, b"\x01\x02"), 9)
    stream = [b"\x05" * (MAX_ENCODED - 1), b"\x05" * 5, b"\x07\x00", good,
              b"\x03" * MAX_ENCODED, b"\x00", b"\x03" * (MAX_ENCODED + 1), b"\x00",
              good]
    python, compiled = Deframer(), framing_native.CDeframer(WIRE)
    for read in stream:
        assert compiled.feed(read) == python.feed(read)
        assert compiled.stats == python.stats
    assert python.stats["oversize"] == 2
    assert python.stats["seq_repeats"] == 1
    for d in (python, compiled):
        d.feed(b"\x05\x05")  # a partial frame, then the port reopens
        d.reset()
    again = framing.encode_frame(Record(0x181, b"\x03"), 200)
    assert compiled.feed(again) == python.feed(again) == [Record(0x181, b"\x03")]
    assert compiled.stats == python.stats  # no gap counted across the reset
    assert compiled.last_seq == python.last_seq == 200


@needs_wire
def test_the_compiled_encoder_gives_the_protocols_bytes_or_its_error() -> None:
    encode = framing_native.encoder()
    rng = random.Random(5)
    for _ in range(2000):
        records = [Record(rng.randrange(0x800), rng.randbytes(rng.randint(0, 64)))
                   for _ in range(rng.randint(0, 9))]
        seq = rng.randrange(256)
        frames = [(rng.random(), r) for r in records]
        assert encode(frames, seq) == encode_frames(records, seq)
    for bad in (Record(0x800, b""), Record(-1, b""), Record(0x100, bytes(65))):
        frames = [(0.0, Record(0x80, b"\x01")), (0.0, bad)]
        with pytest.raises(LocalProtocolError) as compiled:
            encode(frames, 3)
        with pytest.raises(LocalProtocolError) as python:
            encode_frames([r for _, r in frames], 3)
        assert str(compiled.value) == str(python.value)
    with pytest.raises(LocalProtocolError, match=r"outside 0\.\.255"):
        encode([], 256)
    # data not bytes, an id not an int: declined by the C, decided by the protocol's encoder
    odd = [(0.0, Record(0x81, bytearray(b"\x01\x02"))), (0.0, Record(True, b"\x03"))]  # type: ignore[arg-type]
    assert encode(odd, 0) == encode_frames([r for _, r in odd], 0)


@needs_wire
def test_the_compiled_splitter_gives_one_record_per_id_or_refuses() -> None:
    rng = random.Random(5)
    for boards, stride in ((6, 26), (1, 14), (3, 0), (0, 26)):
        ids = tuple(rng.randrange(0x800) for _ in range(boards))
        data = rng.randbytes(boards * stride)
        got = framing_native.splitter(ids, stride)(data)
        assert got == [Record(i, data[k * stride:(k + 1) * stride]) for k, i in enumerate(ids)]
        assert all(type(r) is Record and type(r.data) is bytes for r in got)
    split = framing_native.splitter((0x181, 0x182), 26)
    with pytest.raises(ValueError, match="len\\(ids\\) \\* stride"):
        split(bytes(51))  # a block of the wrong size: nothing half-split
    with pytest.raises(TypeError):
        split(bytearray(52))  # type: ignore[arg-type]


def test_without_the_compiled_module_the_protocols_framing_runs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FO_NO_JIT", "1")
    framing_native.load.cache_clear()
    try:
        assert framing_native.load() is None
        assert type(framing_native.make_deframer()) is Deframer
        records = [Record(0x80, b"\x01"), Record(0x181, bytes(26))]
        assert framing_native.encoder()([(0.0, r) for r in records], 4) == \
            encode_frames(records, 4)
        split = framing_native.splitter((0x181, 0x182), 2)
        assert split(b"abcd") == [Record(0x181, b"ab"), Record(0x182, b"cd")]
        with pytest.raises(ValueError, match="len\\(ids\\) \\* stride"):
            split(b"abc")  # refused as the compiled splitter refuses it: nothing half-split
        with pytest.raises(TypeError):
            split(bytearray(4))  # type: ignore[arg-type]
    finally:
        framing_native.load.cache_clear()
