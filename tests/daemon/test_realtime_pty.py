"""`fo daemon` in real time over a pty to a separate `fo emulate` process.

The user flows a lab sees: idle, enable, goto, e-stop, clear; and a board that
reboots mid-run is seen as a fault, and one `clear-fault` brings the module
back (it once faulted again after every clear over a pty, never in lockstep).
Faults meant to come mid-run are injected through the emulator's control socket
(``fo emulate --control``) once the daemon is running, never at a module time: the
daemon's start-up on a loaded machine once took longer than the 8 s a timed reset
waited, and the board rebooted before the daemon connected.
Both processes ask for SCHED_FIFO (`--realtime`, as a lab would run them; refused
gracefully where not allowed). Waits are bounded and generous: a loaded 2-core
machine runs late, and these tests judge states, not timings.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.daemon.client import ApiClient, ClientError
from fo_firmware_host.daemon.workers import die_with_parent
from fo_firmware_host.emulated import (
    data_dir,
    emulator_process,
    shipped_calibration,
    stop_process,
)
from hil_mock.control import ControlClient

pytestmark = pytest.mark.timeout(150)
SEED = 1  # the shipped calibration's module


def _spawn(tmp_path: Path, *args: str) -> subprocess.Popen[bytes]:
    """`fo daemon ARGS` (no live shape or corrections, real-time set-up), logging to
    ``tmp_path/daemon.log``; it dies with the test process (a killed run leaves none)."""
    with (tmp_path / "daemon.log").open("w") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "daemon", *args,
             "--shape-hz", "0", "--no-correction", "--realtime"],
            stdout=log, stderr=subprocess.STDOUT, preexec_fn=die_with_parent)


def _daemon(tmp_path: Path, link: str) -> subprocess.Popen[bytes]:
    return _spawn(tmp_path, "--link", link, "--socket", str(tmp_path / "fo.sock"),
                  "--tables", str(data_dir()), "--table", "demo_shapes.fot",
                  "--calibration", str(shipped_calibration(SEED)), "--no-telemetry")


def _daemon_config(tmp_path: Path, link: str, extra: str) -> subprocess.Popen[bytes]:
    """A daemon process on a config file: the shipped calibration and table, the socket
    ``tmp_path/fo.sock``, telemetry off, then ``extra`` (more TOML sections)."""
    config = tmp_path / "daemon.toml"
    config.write_text(
        f"version = 1\nlink = {json.dumps(link)}\n"
        f"calibration = {json.dumps(str(shipped_calibration()))}\n"
        f"tables = {json.dumps(str(data_dir()))}\ntable = \"demo_shapes.fot\"\n"
        f"[api]\nsocket = {json.dumps(str(tmp_path / 'fo.sock'))}\n"
        f"[telemetry]\nenabled = false\n{extra}")
    return _spawn(tmp_path, "--config", str(config))


def _status(sock: Path) -> dict[str, Any] | None:
    try:
        with ApiClient(sock, timeout=10.0).connect() as client:
            return client.request("status")
    except (OSError, ClientError):  # not listening yet (ClientError: connection refused)
        return None


def _wait(sock: Path, proc: subprocess.Popen[bytes], want: set[str], timeout: float
          ) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    seen = None
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"fo daemon exited with {proc.returncode}"
        st = _status(sock) if sock.exists() else None
        if st is not None:
            seen = st
            if st["state"] in want:
                return st
        time.sleep(0.1)
    raise AssertionError(f"daemon not {sorted(want)} within {timeout} s; last status "
                         f"{seen and (seen['state'], seen.get('reason'))}")


def _request(sock: Path, op: str, **params: Any) -> dict[str, Any]:
    with ApiClient(sock, timeout=10.0).connect() as client:
        return client.request(op, **params)


def control_option(tmp_path: Path) -> tuple[Path, list[str]]:
    """The emulator's control socket in ``tmp_path`` and the option that opens it."""
    path = tmp_path / "emu.sock"
    return path, ["--control", str(path)]


def inject(path: Path, spec: str) -> None:
    """A fault now (``reset=3``, ``magnet_loss=5``) through a running emulator's control
    socket."""
    with ControlClient(path, timeout=10.0) as client:
        answer = client.request(spec)
    assert answer.get("ok") and answer.get("injected"), answer


def test_enable_goto_estop_clear_over_a_pty(tmp_path: Path) -> None:
    sock = tmp_path / "fo.sock"
    with emulator_process(SEED, realtime=True) as link:
        proc = _daemon(tmp_path, link)
        try:
            _wait(sock, proc, {"idle"}, 60)
            _request(sock, "enable")
            _wait(sock, proc, {"enabled"}, 20)
            _request(sock, "goto-shape", shape="bowl", duration_s=1.0)
            time.sleep(1.5)
            _request(sock, "estop")
            st = _wait(sock, proc, {"estop"}, 10)
            assert st["state"] == "estop"
            _request(sock, "clear-fault")
            _wait(sock, proc, {"idle"}, 30)
        finally:
            stop_process(proc, timeout=30)
    assert proc.returncode == 0, (tmp_path / "daemon.log").read_text()[-2000:]


def test_board_reset_is_a_fault_and_one_clear_recovers_over_a_pty(tmp_path: Path) -> None:
    sock = tmp_path / "fo.sock"
    ctl, option = control_option(tmp_path)
    with emulator_process(SEED, realtime=True, extra=option) as link:
        proc = _daemon(tmp_path, link)
        try:
            _wait(sock, proc, {"idle"}, 60)
            _request(sock, "enable")
            _wait(sock, proc, {"enabled"}, 20)
            time.sleep(0.5)  # driving
            inject(ctl, "reset=3")
            st = _wait(sock, proc, {"fault"}, 20)
            assert "board 3" in str(st.get("reason")), st.get("reason")
            _request(sock, "clear-fault")
            _wait(sock, proc, {"idle"}, 30)
            _request(sock, "enable")
            _wait(sock, proc, {"enabled"}, 20)
            time.sleep(1.0)  # driving again, board 3 included: no new fault
            st = _wait(sock, proc, {"enabled"}, 5)
            boards = {b["node"]: b for b in st["module"]["boards"]}
            assert boards[3]["state"] == "operational", boards[3]
            assert all(not b["faults"] for b in boards.values()), boards
        finally:
            stop_process(proc, timeout=30)
