"""The DBC for third-party CAN tools, reloaded by cantools and canmatrix."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings

from protocol import as5040, codec, schema
from protocol.bus_timing import fd_length
from tests.protocol.strategies import any_message
from tools.cli import main
from tools.dbc import AS5040_FLAGS, PARAM_MESSAGES, build_database, dbc_text

DB = cantools.database.load_string(dbc_text(boards=6, axes=4), database_format="dbc")


def expected_signals(message: schema.Message) -> dict[str, float]:
    """What a DBC decoder should read from ``message``'s frame, by signal name."""
    out: dict[str, float] = {}
    for name, w in schema.wire_fields(type(message)):
        value = getattr(message, name)
        if type(message) in PARAM_MESSAGES and name == "value":
            param = schema.PARAMETERS_BY_INDEX.get(message.index)  # type: ignore[attr-defined]
            if param is not None:  # a float's bits as the float; integers and bools raw
                float_param = param.type is schema.ParamType.FLOAT
                out[param.name] = codec.param_from_raw(param, value) if float_param else value
        elif name == "words":
            for axis, word in enumerate(value):
                out[f"angle_{axis}"] = (word >> 6) * 360 / as5040.COUNTS
                for k, flag in enumerate(AS5040_FLAGS):
                    out[f"{flag}_{axis}"] = (word >> (5 - k)) & 1
        elif w.per_axis:
            out.update({f"{name}_{axis}": float(v) for axis, v in enumerate(value)})
        else:
            out[name] = float(value)
    return out


@settings(max_examples=300)
@given(any_message)
def test_cantools_decodes_our_frames_to_the_same_values(message: schema.Message) -> None:
    layout = codec.LAYOUTS[type(message)]
    if layout.variable_axes and len(getattr(message, layout.axes_fields[0][0])) != 4:
        return  # the DBC describes 4-axis boards
    if type(message) in PARAM_MESSAGES and message.index not in schema.PARAMETERS_BY_INDEX:  # type: ignore[attr-defined]
        return  # no value signal for an unknown index (a decoder refuses the multiplexer id)
    if not message.BROADCAST:  # every board's messages are alike: map nodes onto boards 1..6
        message = dataclasses.replace(message, node=1 + (message.node - 1) % 6)
    record = codec.encode(message)
    frame = DB.get_message_by_frame_id(record.can_id)
    data = record.data + bytes(fd_length(len(record.data)) - len(record.data))
    decoded = frame.decode(data, decode_choices=False, scaling=True)
    for key, value in expected_signals(message).items():
        got = float(decoded[key])
        if math.isnan(value):  # a float parameter's raw bits can be a NaN
            assert math.isnan(got), key
        else:
            assert got == value or abs(got - value) <= 1e-6 * max(1.0, abs(value)), key


def test_fd_frames_keep_their_format_and_length_through_a_file(tmp_path: Path) -> None:
    built = build_database()
    path = tmp_path / "fo.dbc"
    assert main(["dbc", "-o", str(path)]) == 0
    loaded = cantools.database.load_file(str(path))
    assert loaded.dbc is not None and loaded.dbc.attributes["BusType"].value == "CAN FD"
    assert len(loaded.messages) == len(built.messages)
    for want in built.messages:
        got = loaded.get_message_by_name(want.name)
        assert (got.frame_id, got.is_fd, got.length) == (want.frame_id, want.is_fd, want.length)
    feedback = loaded.get_message_by_name("Feedback_1")
    assert feedback.is_fd and feedback.length == 32
    assert feedback.dbc.attributes["VFrameFormat"].value == 14  # StandardCAN_FD
    assert loaded.get_message_by_name("Command_3").length == 16
    assert not loaded.get_message_by_name("FeedbackAngles_1").is_fd


def test_parameters_read_as_their_type_and_unit() -> None:
    limit = schema.PARAMETERS_BY_NAME["current_limit_a"]
    record = codec.encode(schema.ParamWrite(node=2, index=limit.index, axis=1,
                                            value=codec.param_to_raw(limit, 1.0)))
    assert DB.decode_message(record.can_id, record.data) == {
        "index": "current_limit_a", "axis": 1, "current_limit_a": 1.0}
    assert DB.get_message_by_name("ParamWrite_2").get_signal_by_name("current_limit_a").unit == "A"
    enable = schema.PARAMETERS_BY_NAME["axis_enable"]
    record = codec.encode(schema.ParamReply(node=2, index=enable.index, axis=0,
                                            error=schema.ParamError(0), value=1))
    assert DB.decode_message(record.can_id, record.data)["axis_enable"] == "true"


def test_angles_in_degrees_cycle_times_and_one_node_per_board() -> None:
    word = as5040.encode(512)  # half a turn, a valid word
    record = codec.encode(schema.FeedbackAngles(node=4, words=(word,) * 4))
    decoded = DB.decode_message(record.can_id, record.data)
    assert decoded["angle_0"] == pytest.approx(180.0) and decoded["ocf_0"] == 1
    db = build_database(boards=6)
    assert [n.name for n in db.nodes] == ["host"] + [f"board_{n}" for n in range(1, 7)]
    assert db.get_message_by_name("FeedbackAngles_5").senders == ["board_5"]
    cycles = {m.name: m.cycle_time for m in db.messages}
    assert cycles["Sync"] == 1 and cycles["FeedbackMotor_1"] == 1
    assert cycles["FeedbackCurrent_1"] == 8
    assert cycles["Heartbeat_1"] == 100 and cycles["ParamWrite_1"] is None
    assert build_database(sync_hz=500).get_message_by_name("Sync").cycle_time == 2


def test_canmatrix_reads_the_file(tmp_path: Path) -> None:
    formats = pytest.importorskip("canmatrix.formats")
    path = tmp_path / "fo.dbc"
    path.write_text(dbc_text())
    matrix = next(iter(formats.loadp(str(path)).values()))
    feedback = matrix.frame_by_name("Feedback_1")
    assert feedback.is_fd and feedback.size == 32 and feedback.cycle_time == 1
    assert feedback.transmitters == ["board_1"]
    assert not matrix.frame_by_name("FeedbackAngles_1").is_fd
    assert {e.name for e in matrix.ecus} == {"host"} | {f"board_{n}" for n in range(1, 7)}
    write = matrix.frame_by_name("ParamWrite_1")
    limit = next(s for s in write.signals if s.name == "current_limit_a")
    assert limit.is_float and limit.unit == "A"
    assert limit.multiplex == schema.PARAMETERS_BY_NAME["current_limit_a"].index
