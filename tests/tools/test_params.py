"""`fo params`: typed values, host-side refusals, board refusals and a save that survives reset,
in simulated time (emu://) and in real time over a pty to a separate `fo emulate` process."""

from __future__ import annotations

import argparse
import json
import select
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from fo_firmware_host.errors import ParamRefused
from fo_firmware_host.session import ModuleSession
from hil_mock.firmware import BoardFirmware, BoardIdentity
from protocol import codec
from protocol.errors import LocalProtocolError
from protocol.schema import BOARD_AXIS, PARAMETERS_BY_NAME, ParamError, ParamRead, ParamWrite
from tests.link.conftest import emu_session
from tools import params
from tools.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _args(action: str, name: str = "", value: str = "", board: int | None = None,
          axis: int | None = None, save: bool = False) -> argparse.Namespace:
    return argparse.Namespace(action=action, name=name, value=value, board=board, axis=axis,
                              save=save, timeout=0.2)


def test_firmware_keeps_the_saved_set_across_power_on() -> None:
    board = BoardFirmware(BoardIdentity(node=1, serial_number=7))
    board.power_on(0.0)
    board.tick(0.1)  # boot done: PRE_OPERATIONAL
    limit = PARAMETERS_BY_NAME["current_limit_a"]
    store = PARAMETERS_BY_NAME["store_parameters"]

    def write(index: int, axis: int, raw: int) -> ParamError:
        (reply,) = board.handle(ParamWrite(node=1, index=index, axis=axis, value=raw), 0.2)
        return reply.error

    assert write(limit.index, 2, codec.param_to_raw(limit, 0.5)) is ParamError.OK
    assert write(store.index, BOARD_AXIS, 1) is ParamError.OK
    assert write(limit.index, 2, codec.param_to_raw(limit, 0.7)) is ParamError.OK  # not saved
    board.power_on(1.0)
    board.tick(1.1)
    assert board.axis_params["current_limit_a"].tolist() == [1.0, 1.0, 0.5, 1.0]
    (reply,) = board.handle(ParamRead(node=1, index=store.index, axis=BOARD_AXIS), 1.2)
    assert reply.value == 1
    assert write(store.index, BOARD_AXIS, 0) is ParamError.OK  # forget: defaults at next boot
    board.power_on(2.0)
    board.tick(2.1)
    assert board.axis_params["current_limit_a"].tolist() == [1.0] * 4


async def test_set_then_get_in_simulated_time() -> None:
    s = await emu_session("emu://?boards=2")
    try:
        got = await params.run(s, _args("set", "current_limit_a", "0.8", board=2, axis=1))
        assert [(r.node, r.axes, r.values) for r in got] == [(2, (1,), (pytest.approx(0.8),))]
        got = await params.run(s, _args("set", "watchdog_timeout_ms", "200"))  # every board
        assert [r.values for r in got] == [(200.0,), (200.0,)]
        got = await params.run(s, _args("get", "current_limit_a", board=2))
    finally:
        await s.close()
    assert got[0].axes == (0, 1, 2, 3) and got[0].values == pytest.approx((1.0, 0.8, 1.0, 1.0))


async def test_saved_values_survive_reset_seen_by_a_new_session() -> None:
    from hil_mock.module import ModuleConfig, MotorModule

    module = MotorModule(ModuleConfig(boards=2))
    s = await emu_session(module=module)
    await params.run(s, _args("set", "watchdog_timeout_ms", "300", board=1))
    await params.run(s, _args("set", "watchdog_timeout_ms", "400", board=2))
    await params.run(s, _args("save", board=1))
    await s.reset()
    await s.close()
    fresh = await emu_session(module=module)
    try:
        got = await params.run(fresh, _args("get", "watchdog_timeout_ms"))
    finally:
        await fresh.close()
    assert [(r.node, r.values) for r in got] == [(1, (300.0,)), (2, (50.0,))]


async def test_refusals_name_the_parameter_board_and_axis() -> None:
    s = await emu_session("emu://?boards=2")
    try:
        with pytest.raises(ParamRefused, match=r"board 1: parameter serial_number refused: "
                                               r"READ_ONLY"):
            await params.run(s, _args("set", "serial_number", "5", board=1))
        await s.start()
        with pytest.raises(ParamRefused, match="WRONG_STATE"):  # no flash write while moving
            await params.run(s, _args("save", board=2))
        with pytest.raises(LocalProtocolError, match=r"board 2: axis 7 outside 0\.\.3"):
            await params.run(s, _args("get", "current_limit_a", board=2, axis=7))
    finally:
        await s.close()


@pytest.mark.parametrize(("argv", "message"), [
    (["get", "emu://", "nope"], "unknown parameter 'nope' (known: watchdog_timeout_ms"),
    (["set", "emu://", "current_limit_a", "3.5"], "'3.5' outside 0..3 A"),
    (["set", "emu://", "watchdog_timeout_ms", "1.5"], "'1.5' is not an integer"),
    (["set", "emu://", "current_limit_a", "nan"], "'nan' outside 0..3 A"),
    (["set", "emu://", "axis_enable", "maybe"], "'maybe' is not a boolean"),
    (["list", "emu://?boards=2", "--board", "5"], "board 5 is not on this link (boards: 1, 2)"),
])
def test_bad_input_is_one_line(argv: list[str], message: str,
                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["params", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_list_json_is_typed(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["params", "list", "emu://?boards=1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    by_name = {p["name"]: p for p in out["parameters"]}
    assert by_name["axis_enable"]["value"] == [True] * 4
    assert by_name["watchdog_timeout_ms"] == {
        **by_name["watchdog_timeout_ms"], "value": 50, "unit": "ms", "minimum": 5,
        "maximum": 1000, "writable": True, "axes": None}
    assert by_name["fingerprint"]["value"] == codec.FINGERPRINT
    assert not by_name["serial_number"]["writable"]


# ---------------------------------------------------------------- real time, over a pty


@pytest.fixture
def emulator() -> Iterator[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--json", "--boards", "2"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "fo emulate printed nothing in time"
        yield json.loads(proc.stdout.readline())["link"]
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)


def _fo(*argv: str) -> subprocess.CompletedProcess[str]:
    """`fo params` in its own process; a long connect timeout for a loaded machine."""
    return subprocess.run([sys.executable, "-m", "tools.cli", "params", *argv, "--timeout", "10"],
                          cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


async def test_params_over_a_pty_in_real_time(emulator: str) -> None:
    done = _fo("set", emulator, "current_limit_a", "1.25", "--board", "2", "--axis", "3",
               "--save", "--json")
    assert done.returncode == 0, done.stderr
    (reading,) = json.loads(done.stdout)["parameters"]
    assert (reading["board"], reading["axes"], reading["value"]) == (2, [3], [1.25])
    refused = _fo("set", emulator, "firmware_version", "3", "--board", "1")
    assert refused.returncode == 2
    assert refused.stderr.strip() == ("fo params: error: board 1: parameter firmware_version "
                                      "refused: READ_ONLY")
    s = await ModuleSession.open(emulator, connect_timeout=10.0, require_all=False)
    try:
        await s.reset([2])  # NMT reset: the board reboots with its saved set
    finally:
        await s.close()
    done = _fo("get", emulator, "current_limit_a", "--board", "2", "--json")
    assert done.returncode == 0, done.stderr
    (reading,) = json.loads(done.stdout)["parameters"]
    assert reading["value"] == [1.0, 1.0, 1.0, 1.25]
