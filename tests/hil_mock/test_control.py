"""Steering an emulator while it runs: the control commands (lockstep) and `fo emulate
--control PATH` in another process, driven through its socket and `fo emulate-ctl`."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import serial

from hil_mock.control import Control, ControlClient, ControlError
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
from protocol import as5040, codec
from protocol.framing import Deframer
from protocol.link_url import parse_link
from protocol.schema import BootUp, Feedback, Message
from tests.hil_mock._emulate import emulate

ROOT = Path(__file__).resolve().parents[2]
START = 0.03


def started(boards: int = 3) -> tuple[MotorModule, Lockstep, Control]:
    module = MotorModule(ModuleConfig(boards=boards, seed=4))
    host = ScriptedHost(module, 0.1)
    step = Lockstep(module)
    step.run_until(START)
    host.start()
    step.step(0.02)
    return module, step, Control(module)


def feedback_nodes(out: list[tuple[float, Message]]) -> set[int]:
    return {m.node for _, m in out if isinstance(m, Feedback)}


def then(step: Lockstep, seconds: float) -> list[tuple[float, Message]]:
    """What reaches the host over ``seconds``, after the frames already on the wire."""
    step.step(0.002)
    return step.messages(seconds)


# ------------------------------------------------------------ the commands (lockstep)


def test_link_fault_then_clear() -> None:
    _module, step, control = started()
    answer = control.handle("drop.up=1")
    assert answer["ok"] and answer["injected"] == ["drop.up=1"]
    assert feedback_nodes(then(step, 0.02)) == set()
    assert control.handle("clear")["ok"]
    assert feedback_nodes(then(step, 0.02)) == {1, 2, 3}


def test_board_faults_without_a_time_start_now_and_last_until_clear() -> None:
    _module, step, control = started()
    assert control.handle("silence=2")["ok"]
    assert feedback_nodes(then(step, 0.3)) == {1, 3}  # no end: silent until cleared
    assert control.handle("fault reset=3")["ok"]  # the explicit form
    boots = [m.node for _, m in step.messages(0.05) if isinstance(m, BootUp)]
    assert boots == [3]
    control.handle("clear")
    assert 2 in feedback_nodes(then(step, 0.02))


def test_plant_fault_now_and_truth_reports_it() -> None:
    module, step, control = started()
    assert control.handle("magnet_loss=5")["ok"]
    out = then(step, 0.02)
    words = [m.words[1] for _, m in out if isinstance(m, Feedback) and m.node == 2]
    assert words and not any(as5040.is_valid(w) for w in words)  # axis 5 = board 2, axis 1
    truth = control.handle("truth")
    assert truth["ok"] and truth["t"] == pytest.approx(module.t)
    assert truth["joint_angle_rad"] == pytest.approx(module.plant.joint_angle.tolist())
    assert [b["state"] for b in truth["boards"]] == ["OPERATIONAL"] * 3
    assert truth["faults"]["magnet_loss"] == 1
    json.dumps(truth, allow_nan=False)  # strict JSON
    log = control.handle("log 1")["log"]
    assert [r["kind"] for r in log] == ["magnet_loss"]


def test_scheduled_faults_lapse_on_clear() -> None:
    _module, step, control = started()
    control.handle("reset=2@0.05")
    control.handle("clear")
    assert not [m for _, m in step.messages(0.1) if isinstance(m, BootUp)]


@pytest.mark.parametrize(("line", "error"), [
    ("", "empty request"),
    ("bogus", "unknown command 'bogus'"),
    ("drop=2", "'drop=2': probability 2 outside 0..1"),
    ("reset=9", "no board 9"),
    ("fault", "needs a spec"),
    ("log x", "log takes a count"),
])
def test_bad_requests_get_one_line_errors(line: str, error: str) -> None:
    _, _, control = started()
    answer = control.handle(line)
    assert answer["ok"] is False and error in answer["error"] and "\n" not in answer["error"]


def test_a_new_command_is_one_handler() -> None:
    _module, _step, control = started()

    def press(ctl: Control, arg: str) -> dict[str, Any]:
        ctl.module.plant.set_external_torque(float(arg))
        return {"torque_Nm": float(arg)}

    control.register("press", press, "press NM: push every joint")
    assert control.handle("press 0.01") == {"ok": True, "torque_Nm": 0.01}
    assert "press" in control.handle("help")["commands"]
    assert control.handle("press x")["ok"] is False  # ValueError: one line


# ------------------------------------------------------------ another process


@pytest.fixture(params=["asyncio tick", "tick thread"])
def controlled(tmp_path: Path, request: pytest.FixtureRequest):
    """A controlled `fo emulate`; "tick thread": `--realtime`, its SYNCs held in a thread of
    their own, which then runs every request (``RealTimeDriver.call``)."""
    sock = tmp_path / "emu.sock"
    realtime = ("--realtime",) if request.param == "tick thread" else ()
    with emulate("--boards", "3", "--control", str(sock), *realtime) as info:
        yield info, sock
    assert not sock.exists()  # removed at exit


def _boot_from(port: serial.Serial, node: int, timeout: float) -> bool:
    deframer = Deframer()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for record in deframer.feed(port.read(8192)):
            message = codec.decode(record)
            if isinstance(message, BootUp) and message.node == node:
                return True
    return False


def test_fo_emulate_control_socket_in_another_process(controlled) -> None:
    info, sock = controlled
    assert info["control"] == str(sock)
    port = serial.Serial(parse_link(info["link"]).path, timeout=0.05)  # type: ignore[union-attr]
    try:
        with ControlClient(sock, timeout=30.0) as client:
            truth = client.request("truth")
            assert truth["ok"] and len(truth["joint_angle_rad"]) == 12
            assert client.request("reset=3") == {"ok": True, "t": pytest.approx(
                truth["t"], abs=60.0), "injected": ["reset=3"]}
            assert _boot_from(port, 3, timeout=30.0)  # the host side sees the reboot
            assert client.request("clear")["ok"]
            assert client.request("stuck=99")["ok"] is False
    finally:
        port.close()


def test_fo_emulate_ctl_command(controlled) -> None:
    _, sock = controlled
    ok = subprocess.run([sys.executable, "-m", "tools.cli", "emulate-ctl", str(sock),
                         "drop.up=0.1", "--json", "--timeout", "30"], cwd=ROOT,
                        capture_output=True, text=True, timeout=90)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout) == {"ok": True, "t": pytest.approx(0, abs=600),
                                     "injected": ["drop.up=0.1"]}
    bad = subprocess.run([sys.executable, "-m", "tools.cli", "emulate-ctl", str(sock),
                          "drop=2", "--timeout", "30"], cwd=ROOT, capture_output=True,
                         text=True, timeout=90)
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "drop=2" in bad.stderr


def test_client_without_an_emulator_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ControlError, match=r"nothing\.sock"):
        ControlClient(tmp_path / "nothing.sock", timeout=1.0).request("truth")
