"""`fo ctl` and the blocking client against a real server with a fake handler."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest
from rich.console import Console

from fo_firmware_host.daemon.api import ApiError, ErrorCode
from fo_firmware_host.daemon.client import ApiClient, ClientError
from fo_firmware_host.daemon.config import ApiSettings
from fo_firmware_host.daemon.server import ApiServer
from tests.daemon.conftest import LIMITS, FakeHandler
from tools import cli, ctl


def run_cli(argv: list[str]) -> int:
    return cli.main(argv)


def test_parser_has_every_request() -> None:
    parser = cli.build_parser()
    for argv in (["ctl", "status"], ["ctl", "enable"], ["ctl", "disable"], ["ctl", "estop"],
                 ["ctl", "clear-fault"], ["ctl", "load-table", "t.fot"],
                 ["ctl", "goto-shape", "bowl", "--duration", "2"],
                 ["ctl", "goto", "--angles", ",".join(["0"] * 24)],
                 ["ctl", "goto-shape", "--surface", "paraboloid:A=4,B=2"],
                 ["ctl", "play", "a", "b", "--loop"], ["ctl", "stream-shapes", "-"],
                 ["ctl", "set-gains", "--kp", "300"], ["ctl", "subscribe", "--count", "1"],
                 ["ctl", "watch"]):
        args = parser.parse_args(argv)
        assert callable(args.func)
    args = parser.parse_args(["ctl", "--socket", "/a", "status"])
    assert args.socket == Path("/a") and not args.json
    args = parser.parse_args(["ctl", "status", "--socket", "/b", "--json"])
    assert args.socket == Path("/b") and args.json
    assert parser.parse_args(["ctl", "goto", "--surface", "sphere:rho=3"]).surface == {
        "kind": "sphere", "rho": 3.0}


def test_stream_targets() -> None:
    lines = ["bowl", "# comment", "", "0.1, 0.2 0.3", "dome  # trailing"]
    assert list(ctl.stream_targets(lines)) == [
        {"shape": "bowl"}, {"angles": [0.1, 0.2, 0.3]}, {"shape": "dome"}]


def test_render_watch() -> None:
    console = Console(record=True, width=140)
    console.print(ctl.render_watch(None, where="/x.sock"))
    data = {"state": "fault", "reason": "board 3 silent", "loop_hz": 1000.0, "late_cycles": 2,
            "link_errors": 1, "cycle": 77, "faults": 2, "fault_names": ["BOARD_SILENT"],
            "board_faults": [0, 0, 1, 0, 0, 0], "missing_boards": 4,
            "axes": {"setpoint": [0.1] * 24, "angle": [0.09] * 24, "error": [0.01] * 24,
                     "tension": [1.0] * 24, "current": [0.05] * 24,
                     "verdict": ["ok"] * 23 + ["parity"], "status": [0] * 23 + [2]}}
    console.print(ctl.render_watch(data, stale_s=3.0))
    text = console.export_text()
    assert "waiting for telemetry" in text
    for fragment in ("FAULT", "board 3 silent", "1000.0 Hz", "late cycles: 2", "parity",
                     "no telemetry for 3 s", "+5.73",
                     "BOARD_SILENT", "board faults: 2:0x1", "missing boards: 0x4"):
        assert fragment in text


def test_client_unreachable(tmp_path: Path) -> None:
    with pytest.raises(ClientError, match="cannot connect"):
        ApiClient(tmp_path / "none.sock", timeout=1.0).connect()
    assert run_cli(["ctl", "--socket", str(tmp_path / "none.sock"), "status"]) == 2


async def test_ctl_against_server(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    handler = FakeHandler()
    settings = ApiSettings(socket=tmp_path / "fo.sock")
    sock = str(settings.socket)
    async with ApiServer(handler, settings, LIMITS) as server:
        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "status", "--json"])
        out = json.loads(capsys.readouterr().out)
        assert rc == 0 and out["ok"] and out["result"]["state"] == "idle"

        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "status"])
        assert rc == 0 and "state: idle (test)" in capsys.readouterr().out

        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "--json", "load-table",
                                               "missing.fot"])
        out = json.loads(capsys.readouterr().out)
        assert rc == 2 and out["error"]["code"] == "not-found"

        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "goto-shape",
                                               "--angles", ",".join(["0.5"] * 24)])
        assert rc == 2 and "outside-limits" in capsys.readouterr().err

        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "play", "a", "b",
                                               "--dwell", "0.5"])
        assert rc == 0
        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "set-gains",
                                               "--kp", "300", "--axes", "1,2"])
        assert rc == 0
        played = [r for _, r in handler.requests if type(r).__name__ in ("Play", "SetGains")]
        assert [type(r).__name__ for r in played] == ["Play", "SetGains"]

        targets = tmp_path / "targets.txt"
        targets.write_text("bowl\n" + ",".join(["0.01"] * 24) + "\n")
        rc = await asyncio.to_thread(run_cli, ["ctl", "--socket", sock, "--json",
                                               "stream-shapes", str(targets), "--rate", "100"])
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 0 and out["sent"] == 2

        def client_session() -> list[dict[str, object]]:
            with ApiClient(sock, timeout=5.0) as client:
                assert client.request("enable") == {"state": "enabled"}
                with pytest.raises(ApiError) as info:
                    client.request("enable")
                assert info.value.code is ErrorCode.BAD_STATE
                client.request("subscribe", rate_hz=100)
                return list(client.events(timeout=1.0))[:3]

        async def feed() -> None:
            for i in range(200):
                server.publish(i * 0.01, lambda: {"state": "enabled"})
                await asyncio.sleep(0.005)

        feeder = asyncio.create_task(feed())
        events = await asyncio.to_thread(client_session)
        feeder.cancel()
        assert events and all(e["method"] == "telemetry" for e in events)
