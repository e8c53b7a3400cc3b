"""The schema codec: round trips, golden bytes, refusals and the fingerprint."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import given

from protocol import codec, schema
from protocol.errors import LocalProtocolError, RemoteProtocolError
from protocol.ids import Record, make_id, split_id
from tests.protocol.strategies import any_message

GOLDEN = Path(__file__).parent.parent / "data" / "golden_messages.json"


def _close(a: object, b: object) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-9)  # type: ignore[arg-type]
    return a == b


@given(any_message)
def test_every_message_round_trips(message: schema.Message) -> None:
    decoded = codec.decode(codec.encode(message))
    assert type(decoded) is type(message)
    for name in message.__dataclass_fields__:
        assert _close(getattr(decoded, name), getattr(message, name)), name


@given(any_message)
def test_records_fit_their_layout(message: schema.Message) -> None:
    record = codec.encode(message)
    limit = 64 if type(message).LAYOUT is schema.Layout.FULL else 8
    assert len(record.data) <= limit
    assert split_id(record.can_id) == (type(message).FUNCTION, message.node)


def test_function_codes_are_unique_and_ids_11_bit() -> None:
    functions = [cls.FUNCTION for cls in schema.MESSAGES]
    assert len(set(functions)) == len(functions)
    assert make_id(0xF, 127) == 0x7FF
    with pytest.raises(LocalProtocolError):
        make_id(16, 1)
    with pytest.raises(LocalProtocolError):
        make_id(1, 128)


def _golden_messages() -> dict[str, schema.Message]:
    S = schema
    return {
        "sync": S.Sync(node=0, counter=200),
        "nmt_start_all": S.Nmt(node=0, command=S.NmtCommand.START, target=0),
        "bootup": S.BootUp(node=2, fingerprint=0x12345678, serial_number=4711,
                           firmware_version=0x12, axis_count=4),
        "heartbeat": S.Heartbeat(node=6, state=S.BoardState.FAULT, fault_word=0b101,
                                 uptime_ms=123456, cmd_seq=9),
        "feedback": S.Feedback(node=1, sync=7, words=(0x1234, 0x8021, 0xFFFF, 0),
                               motor_counts=(-1, 2, -32768, 32767),
                               currents=(0.5, -0.25, 0.0, 1.234)),
        "command": S.Command(node=3, seq=255, modes=(S.AxisMode.CURRENT, S.AxisMode.OFF) * 2,
                             setpoints=(0.1, -0.1, 0.0, 2.5)),
        "angles": S.FeedbackAngles(node=4, words=(1, 2, 3, 4)),
        "param_reply": S.ParamReply(node=5, index=0x10, axis=2, error=S.ParamError.OUT_OF_RANGE,
                                    value=0x3FC00000),
    }


def test_golden_bytes() -> None:
    golden = json.loads(GOLDEN.read_text())
    messages = _golden_messages()
    assert set(golden) == set(messages)
    for name, message in messages.items():
        record = codec.encode(message)
        assert f"{record.can_id:03X}" == golden[name]["id"], name
        assert record.data.hex() == golden[name]["data"], name
        stored = Record(int(golden[name]["id"], 16), bytes.fromhex(golden[name]["data"]))
        assert codec.decode(stored) == codec.decode(record)


def test_values_that_do_not_fit_are_refused_locally() -> None:
    S = schema
    bad = [
        S.Command(node=1, seq=0, modes=(S.AxisMode.OFF,) * 4, setpoints=(40.0, 0, 0, 0)),
        S.Command(node=1, seq=0, modes=(S.AxisMode.OFF,) * 4, setpoints=(math.nan, 0, 0, 0)),
        S.Command(node=1, seq=256, modes=(S.AxisMode.OFF,) * 4, setpoints=(0, 0, 0, 0)),
        S.Command(node=1, seq=0, modes=(S.AxisMode.OFF,) * 3, setpoints=(0, 0, 0, 0)),
        S.CommandSetpoints(node=1, setpoints=(0.0,) * 3),
        S.Sync(node=1, counter=0),
        S.Heartbeat(node=0, state=S.BoardState.BOOTING, fault_word=0, uptime_ms=0, cmd_seq=0),
        S.Feedback(node=1, sync=0, words=(0,) * 11, motor_counts=(0,) * 11, currents=(0.0,) * 11),
    ]
    for message in bad:
        with pytest.raises(LocalProtocolError):
            codec.encode(message)


def test_invalid_records_are_refused_as_remote_errors() -> None:
    feedback = codec.encode(_golden_messages()["feedback"])
    bad = [
        Record(feedback.can_id, feedback.data[:-1]),  # truncated
        Record(feedback.can_id, feedback.data[:1]),  # no axis count
        Record(feedback.can_id, feedback.data[:1] + b"\x00" + feedback.data[2:]),  # zero axes
        Record(0xF << 7 | 1, b""),  # function 15 is unused
        Record(make_id(schema.Sync.FUNCTION, 3), b"\x01"),  # sync to a node
        Record(make_id(schema.Command.FUNCTION, 1), b"\x00\x01\x07\x00\x00"),  # mode 7
    ]
    for record in bad:
        with pytest.raises(RemoteProtocolError):
            codec.decode(record)


def test_fingerprint_follows_the_schema(monkeypatch: pytest.MonkeyPatch) -> None:
    before = codec.FINGERPRINT
    assert before == codec._fingerprint()
    changed = schema.WireField("i16", scale=0.002, unit="A", per_axis=True)
    original = schema.wire_fields

    def altered(cls: type[schema.Message]) -> list[tuple[str, schema.WireField]]:
        fields = original(cls)
        if cls is schema.Feedback:
            return [(n, changed if n == "currents" else w) for n, w in fields]
        return fields

    monkeypatch.setattr(schema, "wire_fields", altered)
    assert codec._fingerprint() != before


def test_parameter_values_round_trip_and_ranges() -> None:
    limit = schema.PARAMETERS_BY_NAME["current_limit_a"]
    assert codec.param_from_raw(limit, codec.param_to_raw(limit, 1.25)) == 1.25
    timeout = schema.PARAMETERS_BY_NAME["watchdog_timeout_ms"]
    assert codec.param_from_raw(timeout, codec.param_to_raw(timeout, 50)) == 50
    with pytest.raises(LocalProtocolError):
        codec.param_to_raw(limit, 3.5)
    with pytest.raises(LocalProtocolError):
        codec.param_to_raw(limit, math.inf)


@given(any_message)
def test_decoder_gives_the_fields_decode_gives(message: schema.Message) -> None:
    record = codec.encode(message)
    decoded = codec.decode(record)
    fields = codec.decoder(type(message))(record)
    names = ["node", *(n for n, _ in schema.wire_fields(type(message)))]
    assert fields == tuple(getattr(decoded, n) for n in names)


def test_decoder_refuses_what_decode_refuses_with_the_same_error() -> None:
    feedback = codec.encode(_golden_messages()["feedback"])
    decode_feedback = codec.decoder(schema.Feedback)
    bad = [Record(feedback.can_id, feedback.data[:-1]),  # a length no axis count gives
           Record(feedback.can_id & ~0x7F, feedback.data)]  # feedback from node 0
    for record in bad:
        with pytest.raises(RemoteProtocolError) as expected:
            codec.decode(record)
        with pytest.raises(RemoteProtocolError) as got:
            decode_feedback(record)
        assert str(got.value) == str(expected.value)
    with pytest.raises(RemoteProtocolError, match="is not a Feedback"):
        decode_feedback(codec.encode(schema.Sync(node=0, counter=1)))
