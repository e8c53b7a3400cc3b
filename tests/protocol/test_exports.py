"""The derived artefacts: the DBC (checked by cantools as an independent decoder) and docs."""

from __future__ import annotations

from pathlib import Path

import cantools
from hypothesis import given, settings

from protocol import codec, reference, schema
from protocol.bus_timing import fd_length
from tests.protocol.strategies import any_message
from tools.dbc import dbc_text

DOCS = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
DB = cantools.database.load_string(dbc_text(boards=127, axes=4), database_format="dbc")


@settings(max_examples=300)
@given(any_message)
def test_cantools_decodes_our_frames_to_the_same_values(message: schema.Message) -> None:
    layout = codec.LAYOUTS[type(message)]
    if layout.variable_axes and len(getattr(message, layout.axes_fields[0][0])) != 4:
        return  # the DBC describes 4-axis boards
    record = codec.encode(message)
    frame = DB.get_message_by_frame_id(record.can_id)
    data = record.data + bytes(fd_length(len(record.data)) - len(record.data))
    decoded = frame.decode(data, decode_choices=False, scaling=True)
    for name, w in schema.wire_fields(type(message)):
        values = getattr(message, name) if w.per_axis else (getattr(message, name),)
        keys = [f"{name}_{i}" for i in range(len(values))] if w.per_axis else [name]
        for key, value in zip(keys, values, strict=True):
            assert abs(float(decoded[key]) - float(value)) <= 1e-6 * max(1.0, abs(value)), key


def test_docs_page_is_current() -> None:
    assert DOCS.read_text() == reference.render(), "run: fo protocol --docs docs/protocol.md"


def test_classic_budget_matches_design() -> None:
    rows = {name: (frames, hz) for name, frames, _, hz in reference.budget_rows()}
    frames, hz = rows["classic CAN 1 Mbit/s, fast path only"]
    assert frames == 13  # one SYNC, one feedback and one command frame per board
    assert 540 <= hz <= 600  # docs/protocol.md, bus budget: ~570 Hz at 100 % load
