"""API protocol: every request parsed, every refusal with its code, ownership, rate limit."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ApiError, ErrorCode
from tests.daemon.conftest import rpc

LIMITS = api.RequestLimits.symmetric(0.436)
ZERO = [0.0] * 24
RPC_GOTO = '{"jsonrpc": "2.0", "method": "goto-shape", "params": '


def parse(obj: Any) -> api.Request:
    line = obj if isinstance(obj, (str, bytes)) else json.dumps(obj)
    return api.parse_request(line, LIMITS)


def refused(obj: Any) -> ApiError:
    with pytest.raises(ApiError) as info:
        parse(obj)
    return info.value


@pytest.mark.parametrize(
    ("obj", "expected"),
    [
        (rpc("status"), api.Status()),
        (rpc("status", {}, id=3), api.Status(id=3)),
        (rpc("enable", {}, id="a"), api.Enable(id="a")),
        (rpc("disable"), api.Disable()),
        (rpc("estop"), api.Estop()),
        (rpc("clear-fault"), api.ClearFault()),
        (rpc("auth", {"token": "t"}), api.Auth(token="t")),
        (rpc("load-table", {"table": "paper.fot"}), api.LoadTable(table="paper.fot")),
        (rpc("goto-shape", {"shape": "bowl"}), api.GotoShape(shape="bowl")),
        (rpc("goto-shape", {"entry": 3, "duration_s": 2}), api.GotoShape(entry=3, duration_s=2.0)),
        (rpc("goto-shape", {"angles": ZERO, "takeover": True}),
         api.GotoShape(angles=tuple(ZERO), takeover=True)),
        (rpc("goto-shape", {"surface": {"kind": "sphere", "rho": -3}}),
         api.GotoShape(surface=api.SurfaceTarget("sphere", (("rho", -3.0),)))),
        (rpc("goto-shape", {"surface": {"kind": "paraboloid", "B": 2, "A": 4}}),
         api.GotoShape(surface=api.SurfaceTarget("paraboloid", (("A", 4.0), ("B", 2.0))))),
        (rpc("play", {"shapes": ["a", "b"]}), api.Play(shapes=("a", "b"))),
        (rpc("play", {"shapes": ["a"], "dwell_s": 0, "duration_s": 1.5, "loop": True}),
         api.Play(shapes=("a",), dwell_s=0.0, duration_s=1.5, loop=True)),
        (rpc("stream-shapes", {"angles": [0.1] * 24}),
         api.StreamShapes(angles=(0.1,) * 24)),
        (rpc("stream-shapes", {"shape": "x"}), api.StreamShapes(shape="x")),
        (rpc("stream-shapes", {"surface": {"kind": "cylinder", "rho": 5}}),
         api.StreamShapes(surface=api.SurfaceTarget("cylinder", (("rho", 5.0),)))),
        (rpc("set-gains", {"kp": 300}), api.SetGains(kp=300.0)),
        (rpc("set-gains", {"ki": [1.0] * 24, "kd": 2}),
         api.SetGains(ki=(1.0,) * 24, kd=2.0)),
        (rpc("set-gains", {"kp": 10, "axes": [0, 5]}), api.SetGains(kp=10.0, axes=(0, 5))),
        (rpc("subscribe"), api.Subscribe(rate_hz=20.0)),
        (rpc("subscribe", {"rate_hz": 100}), api.Subscribe(rate_hz=100.0)),
        (rpc("unsubscribe"), api.Unsubscribe()),
        (rpc("view"), api.View()),
    ],
)
def test_parsed(obj: dict[str, Any], expected: api.Request) -> None:
    got = parse(obj)
    assert got == expected
    assert type(got) is type(expected)
    # the client-side encoder is the inverse of the parser
    assert parse(api.request_to_json(got)) == got if not isinstance(got, api.Auth) else True


def test_every_op_is_covered() -> None:
    assert set(api.OPS) == {"status", "enable", "disable", "estop", "clear-fault", "auth",
                            "load-table", "goto-shape", "play", "stream-shapes", "render",
                            "set-gains", "subscribe", "unsubscribe", "view"}


@pytest.mark.parametrize(
    ("line", "code"),
    [
        ("{", ErrorCode.MALFORMED),
        ("", ErrorCode.MALFORMED),
        ("[1, 2]", ErrorCode.MALFORMED),
        ('"status"', ErrorCode.MALFORMED),
        (b"\xff\xfe", ErrorCode.MALFORMED),
        ('{"jsonrpc": "2.0", "method": "status", "method": "estop"}', ErrorCode.MALFORMED),
        ("x" * (api.MAX_LINE + 1), ErrorCode.MALFORMED),
        (RPC_GOTO + '{"angles": [NaN' + ", 0" * 23 + "]}}", ErrorCode.NOT_FINITE),
        (RPC_GOTO + '{"angles": [Infinity' + ", 0" * 23 + "]}}", ErrorCode.NOT_FINITE),
        (RPC_GOTO + '{"angles": [-Infinity' + ", 0" * 23 + "]}}", ErrorCode.NOT_FINITE),
        (RPC_GOTO + '{"angles": [1e999' + ", 0" * 23 + "]}}", ErrorCode.NOT_FINITE),
        (RPC_GOTO + '{"shape": "a", "duration_s": 1e999}}', ErrorCode.NOT_FINITE),
        ('{"jsonrpc": "2.0", "method": "set-gains", "params": {"kp": NaN}}', ErrorCode.NOT_FINITE),
        ('{"jsonrpc": "2.0", "method": "subscribe", "params": {"rate_hz": -Infinity}}',
         ErrorCode.NOT_FINITE),
    ],
)
def test_malformed_and_non_finite_lines(line: str | bytes, code: ErrorCode) -> None:
    assert refused(line).code is code


def angles_with(axis: int, value: Any) -> list[Any]:
    a: list[Any] = [0.0] * 24
    a[axis] = value
    return a


@pytest.mark.parametrize(
    ("obj", "code", "fragment"),
    [
        ({}, ErrorCode.INVALID_REQUEST, '"jsonrpc": "2.0"'),
        ({"jsonrpc": "1.0", "method": "status"}, ErrorCode.INVALID_REQUEST, '"jsonrpc": "2.0"'),
        ({"jsonrpc": "2.0"}, ErrorCode.INVALID_REQUEST, "'method'"),
        ({"op": "status"}, ErrorCode.INVALID_REQUEST, '"jsonrpc": "2.0"'),
        (rpc(3), ErrorCode.INVALID_REQUEST, "method must be a string"),
        ({**rpc("status"), "params": [1]}, ErrorCode.INVALID_REQUEST, "params must be an object"),
        ({**rpc("status"), "shape": "a"}, ErrorCode.INVALID_REQUEST, "'shape' (fields go in"),
        (rpc("fly"), ErrorCode.UNKNOWN_OP, "unknown method 'fly'"),
        (rpc("status", {}, id=True), ErrorCode.INVALID_REQUEST, "id must be"),
        (rpc("status", {}, id=[1]), ErrorCode.INVALID_REQUEST, "id must be"),
        (rpc("status", {}, id="x" * 65), ErrorCode.INVALID_REQUEST, "id must be"),
        (rpc("status", {"verbose": True}), ErrorCode.UNKNOWN_FIELD, "unknown field 'verbose'"),
        (rpc("estop", {"takeover": True}), ErrorCode.UNKNOWN_FIELD, "'takeover'"),
        (rpc("auth"), ErrorCode.MISSING_FIELD, "'token'"),
        (rpc("auth", {"token": 5}), ErrorCode.BAD_TYPE, "token"),
        (rpc("load-table"), ErrorCode.MISSING_FIELD, "'table'"),
        (rpc("load-table", {"table": "../etc/passwd"}), ErrorCode.OUT_OF_RANGE, "file name"),
        (rpc("load-table", {"table": "/etc/passwd"}), ErrorCode.OUT_OF_RANGE, "file name"),
        (rpc("load-table", {"table": ".."}), ErrorCode.OUT_OF_RANGE, "file name"),
        (rpc("load-table", {"table": ""}), ErrorCode.OUT_OF_RANGE, "length 0"),
        (rpc("load-table", {"table": 7}), ErrorCode.BAD_TYPE, "expected a string"),
        (rpc("goto-shape"), ErrorCode.MISSING_FIELD, "exactly one of"),
        (rpc("goto-shape", {"shape": None}), ErrorCode.MISSING_FIELD, "exactly one of"),
        (rpc("goto-shape", {"shape": "a", "entry": 1}), ErrorCode.CONFLICTING_FIELDS,
         "got shape and entry"),
        (rpc("goto-shape", {"shape": "a", "speed": 1}), ErrorCode.UNKNOWN_FIELD, "'speed'"),
        (rpc("goto-shape", {"entry": -1}), ErrorCode.OUT_OF_RANGE, "entry"),
        (rpc("goto-shape", {"entry": 1.5}), ErrorCode.BAD_TYPE, "expected an integer"),
        (rpc("goto-shape", {"entry": True}), ErrorCode.BAD_TYPE, "expected an integer"),
        (rpc("goto-shape", {"shape": "a", "duration_s": -1}), ErrorCode.OUT_OF_RANGE,
         "duration_s"),
        (rpc("goto-shape", {"shape": "a", "duration_s": 601}), ErrorCode.OUT_OF_RANGE,
         "duration_s"),
        (rpc("goto-shape", {"shape": "a", "duration_s": "2"}), ErrorCode.BAD_TYPE,
         "expected a number"),
        (rpc("goto-shape", {"shape": "a", "takeover": 1}), ErrorCode.BAD_TYPE, "true or false"),
        (rpc("goto-shape", {"angles": [0.0] * 23}), ErrorCode.OUT_OF_RANGE,
         "expected 24 joint angles, got 23"),
        (rpc("goto-shape", {"angles": [0.0] * 25}), ErrorCode.OUT_OF_RANGE, "at most 24"),
        (rpc("goto-shape", {"angles": "0,0"}), ErrorCode.BAD_TYPE, "expected a list"),
        (rpc("goto-shape", {"angles": angles_with(5, 0.437)}), ErrorCode.OUTSIDE_LIMITS,
         "angles[5]: 0.437 rad outside the joint limits"),
        (rpc("goto-shape", {"angles": angles_with(23, -0.5)}), ErrorCode.OUTSIDE_LIMITS,
         "angles[23]"),
        (rpc("goto-shape", {"angles": angles_with(0, 1e300)}), ErrorCode.OUTSIDE_LIMITS,
         "angles[0]"),
        (rpc("goto-shape", {"angles": angles_with(2, None)}), ErrorCode.BAD_TYPE, "angles[2]"),
        (rpc("goto-shape", {"angles": angles_with(2, "0")}), ErrorCode.BAD_TYPE, "angles[2]"),
        (rpc("goto-shape", {"angles": angles_with(2, False)}), ErrorCode.BAD_TYPE, "angles[2]"),
        (rpc("goto-shape", {"surface": "sphere"}), ErrorCode.BAD_TYPE, "expected an object"),
        (rpc("goto-shape", {"surface": {"kind": "torus"}}), ErrorCode.OUT_OF_RANGE,
         "surface.kind"),
        (rpc("goto-shape", {"surface": {"kind": "sphere"}}), ErrorCode.MISSING_FIELD, "'rho'"),
        (rpc("goto-shape", {"surface": {"kind": "sphere", "rho": 1, "A": 2}}),
         ErrorCode.UNKNOWN_FIELD, "'A'"),
        (rpc("goto-shape", {"surface": {"kind": "sphere", "rho": 1e5}}),
         ErrorCode.OUT_OF_RANGE, "surface.rho"),
        (rpc("play"), ErrorCode.MISSING_FIELD, "'shapes'"),
        (rpc("play", {"shapes": []}), ErrorCode.OUT_OF_RANGE, "at least one"),
        (rpc("play", {"shapes": ["a", 3]}), ErrorCode.BAD_TYPE, "shapes[1]"),
        (rpc("play", {"shapes": ["a"] * 1001}), ErrorCode.OUT_OF_RANGE, "at most 1000"),
        (rpc("play", {"shapes": ["a"], "dwell_s": -0.1}), ErrorCode.OUT_OF_RANGE, "dwell_s"),
        (rpc("play", {"shapes": ["a"], "loop": "yes"}), ErrorCode.BAD_TYPE, "loop"),
        (rpc("stream-shapes"), ErrorCode.MISSING_FIELD, "exactly one of"),
        (rpc("stream-shapes", {"angles": angles_with(7, 0.44)}), ErrorCode.OUTSIDE_LIMITS,
         "angles[7]"),
        (rpc("stream-shapes", {"shape": "a", "duration_s": 1}), ErrorCode.UNKNOWN_FIELD,
         "'duration_s'"),
        (rpc("set-gains"), ErrorCode.MISSING_FIELD, "at least one of kp, ki, kd"),
        (rpc("set-gains", {"kp": -1}), ErrorCode.OUT_OF_RANGE, "kp"),
        (rpc("set-gains", {"kd": 1e4}), ErrorCode.OUT_OF_RANGE, "kd"),
        (rpc("set-gains", {"kp": [1.0] * 23}), ErrorCode.OUT_OF_RANGE, "expected 24 values"),
        (rpc("set-gains", {"ki": [1.0] * 23 + [-1.0]}), ErrorCode.OUT_OF_RANGE, "ki[23]"),
        (rpc("set-gains", {"kp": 1, "axes": [24]}), ErrorCode.OUT_OF_RANGE, "axes[0]"),
        (rpc("set-gains", {"kp": 1, "axes": [1, 1]}), ErrorCode.OUT_OF_RANGE, "twice"),
        (rpc("set-gains", {"kp": 1, "axes": []}), ErrorCode.OUT_OF_RANGE, "at least one"),
        (rpc("set-gains", {"kp": [1.0] * 24, "axes": [1]}), ErrorCode.CONFLICTING_FIELDS,
         "axes"),
        (rpc("subscribe", {"rate_hz": 0}), ErrorCode.OUT_OF_RANGE, "rate_hz"),
        (rpc("subscribe", {"rate_hz": 101}), ErrorCode.OUT_OF_RANGE, "rate_hz"),
    ],
)
def test_refused_with_code(obj: dict[str, Any], code: ErrorCode, fragment: str) -> None:
    obj = {**obj, "id": obj.get("id", 42)}
    err = refused(obj)
    assert err.code is code, err
    assert fragment in err.message
    reply = err.reply()
    assert ("result" in reply) is False and reply["error"]["data"]["code"] == code.value
    if not isinstance(obj.get("id"), (bool, list)) and obj["id"] == 42:
        assert reply["id"] == 42  # the id is echoed whenever it was readable


def test_per_axis_limits() -> None:
    limits = api.RequestLimits.symmetric([0.1] * 12 + [0.3] * 12)
    ok = api.check_joint_targets([0.1] * 12 + [0.3] * 12, limits)
    assert ok[0] == 0.1
    with pytest.raises(ApiError) as info:
        api.check_joint_targets([0.2] * 24, limits)
    assert info.value.code is ErrorCode.OUTSIDE_LIMITS and "[0]" in info.value.message
    with pytest.raises(ApiError) as info:
        api.check_joint_targets(np.full(24, np.nan), limits)
    assert info.value.code is ErrorCode.NOT_FINITE
    with pytest.raises(ValueError):
        api.RequestLimits.symmetric([0.1] * 23)


def test_encode_message_is_strict_json() -> None:
    line = api.encode_message({"a": math.nan, "b": np.float32(1.5), "c": np.arange(3),
                               "d": (math.inf, 1), "e": ErrorCode.BUSY})
    assert line.endswith(b"\n")
    assert json.loads(line) == {"a": None, "b": 1.5, "c": [0, 1, 2], "d": [None, 1],
                                "e": "busy"}


def test_motion_ownership() -> None:
    own = api.MotionOwnership()
    goto = api.GotoShape(shape="a", id=1)
    own.check(1, goto, motion_active=False)
    assert own.granted(1, goto) is None and own.owner == 1
    own.check(1, goto, motion_active=True)  # the owner may re-target
    own.check(2, api.Status(), motion_active=True)  # non-motion requests are free
    own.check(2, api.Estop(), motion_active=True)
    own.check(2, api.Disable(), motion_active=True)
    for request in (api.GotoShape(shape="b", id=9), api.Play(shapes=("a",)),
                    api.StreamShapes(shape="a"), api.SetGains(kp=1.0)):
        with pytest.raises(ApiError) as info:
            own.check(2, request, motion_active=True)
        assert info.value.code is ErrorCode.BUSY and "takeover" in info.value.message
    assert info.value.request_id is None
    own.check(2, goto, motion_active=False)  # motion finished: free to claim
    take = api.StreamShapes(shape="b", takeover=True)
    own.check(2, take, motion_active=True)
    assert own.granted(2, take) == 1 and own.owner == 2
    assert own.granted(2, api.SetGains(kp=1.0)) is None and own.owner == 2
    assert not own.release(1)
    assert own.release(2) and own.owner is None


def test_rate_limiter_allows_jitter_refuses_flood() -> None:
    rl = api.RateLimiter(100.0, burst=10.0)
    t = 0.0
    # 100 Hz with +-4 ms jitter: all allowed
    for i in range(1000):
        t = i * 0.01 + (0.004 if i % 2 else -0.004)
        assert rl.allow(t)
    # a flood at 1 kHz: about 100/s get through
    allowed = sum(rl.allow(t + 1 + i * 0.001) for i in range(1000))
    assert 95 <= allowed <= 115


def test_notification_is_served_without_reply_and_codes_are_json_rpc() -> None:
    note = parse({"jsonrpc": "2.0", "method": "stream-shapes", "params": {"shape": "a"}})
    assert note == api.StreamShapes(shape="a") and not note.wants_reply
    assert "id" not in api.request_to_json(note)
    null_id = parse({"jsonrpc": "2.0", "method": "status", "id": None})
    assert null_id.wants_reply and api.request_to_json(null_id)["id"] is None
    assert parse({"jsonrpc": "2.0", "method": "status", "id": 1}) == api.Status(id=1)
    # every code has a JSON-RPC integer: the reserved ones where JSON-RPC names the case
    assert set(api.RPC_CODES) == set(ErrorCode)
    assert api.RPC_CODES[ErrorCode.MALFORMED] == -32700
    assert api.RPC_CODES[ErrorCode.UNKNOWN_OP] == -32601
    assert api.RPC_CODES[ErrorCode.OUTSIDE_LIMITS] == -32602
    own = [c for c in api.RPC_CODES.values() if -32099 <= c <= -32000]
    assert len(own) == len(set(own))  # the daemon's own codes are told apart by number
    reply = api.error_reply(3, ErrorCode.BUSY, "x")
    assert api.error_code_of(reply) is ErrorCode.BUSY
    assert api.error_code_of(api.ok_reply(3, {})) is None
