"""docs/protocol.md is exact enough: a decoder written from the page alone reads our frames."""

from __future__ import annotations

import re
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import codec, framing, reference
from protocol.ids import Record
from tests.protocol import _spec_decoder as spec

DOCS = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
records = st.builds(Record, st.integers(0, 0x7FF), st.binary(max_size=64))


def test_crc_check_value_from_the_page() -> None:
    assert spec.crc16_ccitt_false(b"123456789") == 0x29B1
    assert "check value 0x29B1" in DOCS.read_text()


@settings(max_examples=300)
@given(st.lists(st.tuples(records, st.integers(0, 255)), max_size=5))
def test_spec_decoder_reads_frames_of_the_codec(frames: list[tuple[Record, int]]) -> None:
    wire = b"".join(framing.encode_frame(r, seq) for r, seq in frames)
    assert spec.decode_stream(wire) == [spec.Frame(seq, r.can_id, r.data) for r, seq in frames]


@settings(max_examples=300)
@given(records, st.integers(0, 255), st.data())
def test_spec_decoder_refuses_what_the_deframer_refuses(record: Record, seq: int,
                                                        data: st.DataObject) -> None:
    wire = bytearray(framing.encode_frame(record, seq))
    at = data.draw(st.integers(0, len(wire) - 2), label="corrupted byte")
    wire[at] = data.draw(st.integers(1, 255).filter(lambda b: b != wire[at]), label="new value")
    ours = framing.Deframer().feed(bytes(wire))
    theirs = spec.decode_stream(bytes(wire))
    assert [(f.can_id, f.data) for f in theirs] == [(r.can_id, r.data) for r in ours]


def _row(text: str, what: str) -> bytes:
    match = re.search(rf"^\| `([0-9A-F ]+)` \| {what}", text, re.MULTILINE)
    assert match, f"no {what!r} row in the worked example"
    return bytes.fromhex(match.group(1))


def test_the_worked_example_on_the_page_decodes() -> None:
    text = DOCS.read_text()
    wire, frame, data = _row(text, "on the wire"), _row(text, "the frame"), _row(text, "data")
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    assert spec.cobs_decode(wire[:-1]) == frame
    decoded = spec.decode_stream(wire)
    example = codec.encode(reference.EXAMPLE_MESSAGE)
    assert decoded == [spec.Frame(reference.EXAMPLE_SEQ, example.can_id, data)]
    assert codec.decode(Record(decoded[0].can_id, decoded[0].data)) == reference.EXAMPLE_MESSAGE
