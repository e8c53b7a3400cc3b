"""`fo daemon` as a process: SIGTERM ramps down (exit 0), SIGUSR1 e-stops, SIGKILL orphans none."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.daemon.client import ApiClient, ClientError
from fo_firmware_host.daemon.state import State
from fo_firmware_host.daemon.telemetry import STATE_CODE, load_telemetry
from fo_firmware_host.emulated import data_dir, shipped_calibration

pytestmark = pytest.mark.timeout(90)
OFF = int(AxisStatus.OFF)


def _wait_state(sock: Path, proc: subprocess.Popen[bytes], want: str, timeout: float = 40.0
                ) -> ApiClient:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"fo daemon exited with {proc.returncode}"
        if sock.exists():
            try:
                client = ApiClient(sock, timeout=10.0).connect()
                if client.request("status")["state"] == want:
                    return client
                client.close()
            except (OSError, ClientError):  # not listening yet (ClientError: connection refused)
                pass
        time.sleep(0.1)
    raise AssertionError(f"daemon not {want} within {timeout} s")


def _daemon(tmp_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    """`fo daemon` on the lockstep emulated module (``--no-telemetry`` unless ``extra``
    names a directory); its output in ``tmp_path/daemon.log``."""
    if "--telemetry" not in extra:
        extra = ("--no-telemetry", *extra)
    with (tmp_path / "daemon.log").open("w") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "daemon", "--link", "emu://?seed=1",
             "--socket", str(tmp_path / "fo.sock"), "--tables", str(data_dir()),
             "--table", "demo_shapes.fot", "--calibration", str(shipped_calibration(1)),
             *extra], stdout=log, stderr=subprocess.STDOUT)


def test_sigterm_flushes_telemetry_and_leaves_motors_off(tmp_path: Path) -> None:
    sock, tel = tmp_path / "fo.sock", tmp_path / "telemetry"
    proc = _daemon(tmp_path, "--telemetry", str(tel), "--shape-hz", "0", "--no-correction")
    try:
        client = _wait_state(sock, proc, "idle")
        client.request("enable")
        client.request("goto-shape", shape="bowl", duration_s=5.0)  # still moving at SIGTERM
        time.sleep(0.5)
        st = client.request("status")
        assert st["state"] == "enabled" and st["motion"]["moving"]
        client.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert not sock.exists()  # the server closed and removed its socket
    summaries = list(tel.glob("fo-*.json"))
    assert len(summaries) == 1
    summary = json.loads(summaries[0].read_text())
    t = load_telemetry(tel)
    assert summary["dropped"] == 0 and summary["records"] == len(t) > 100
    assert np.all(np.diff(t["cycle"].astype(np.int64)) == 1)
    tail = t[-3:]  # the last cycles on the wire: every motor off
    assert np.all(tail["status"] & OFF) and np.all(tail["current"] == 0)
    driving = t["state"] == STATE_CODE[State.ENABLED]
    assert driving.any() and np.any(t["current"][driving] != 0)
    # the ramp: the setpoint came to rest before the motors went off
    last_on = np.flatnonzero(driving)[-1]
    v = np.diff(t["setpoint"][last_on - 2:last_on + 1].astype(np.float64), axis=0)
    assert np.max(np.abs(v)) < 1e-4
    text = (tmp_path / "daemon.log").read_text()
    assert "stopped" in text and "Traceback" not in text


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int(_stat(int(entry.name))[1])
            except (OSError, IndexError, ValueError):
                continue
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        kids = {c for c, pp in parents.items() if pp == p}
        todo.extend(kids - out)
        out |= kids
    return out


def _stat(pid: int) -> list[str]:
    """State and parent of ``pid`` (fields 3 and 4 of /proc/PID/stat)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[:2]


def _alive(pid: int) -> bool:
    try:
        return _stat(pid)[0] != "Z"
    except (OSError, IndexError):
        return False


def test_sigusr1_is_an_estop(tmp_path: Path) -> None:
    proc = _daemon(tmp_path, "--shape-hz", "0", "--no-correction")
    try:
        client = _wait_state(tmp_path / "fo.sock", proc, "idle")
        client.request("enable")
        assert client.request("status")["state"] == "enabled"
        proc.send_signal(signal.SIGUSR1)
        deadline = time.monotonic() + 10.0
        while client.request("status")["state"] != "estop" and time.monotonic() < deadline:
            time.sleep(0.05)
        st = client.request("status")
        assert st["state"] == "estop" and "SIGUSR1" in st["reason"]
        client.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_sigkill_leaves_no_child_behind(tmp_path: Path) -> None:
    proc = _daemon(tmp_path, "--shape-hz", "25")  # live shape and re-solver workers
    try:
        _wait_state(tmp_path / "fo.sock", proc, "idle").close()
        children = _descendants(proc.pid)
        assert len(children) >= 2, children  # the two workers (and the resource tracker)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 20.0
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [c for c in children if _alive(c)]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
