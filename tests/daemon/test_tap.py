"""The daemon's tap (daemon/tap.py): its frames to tap clients and a rotating log.

The log files are opened with python-can's own readers; the socket's lines with
python-can's candump reader and `fo monitor --daemon`. Lockstep (`emu://`, in
process) and real time (a daemon process over a pty to a separate `fo emulate`).
"""

from __future__ import annotations

import asyncio
import io
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import pytest

from fo_firmware_host.daemon.config import TapSettings, load_config
from fo_firmware_host.daemon.tap import FrameTap, candump_line, parse_candump_line
from fo_firmware_host.emulated import (
    daemon_config,
    emulator_process,
    stop_process,
)
from protocol import codec
from protocol.errors import FileFormatError
from protocol.ids import Record
from tests.calibration.test_realtime import ROOT
from tests.daemon.service_harness import ok, running, sim_sleep
from tests.daemon.test_realtime_pty import _daemon_config, _wait

pytestmark = pytest.mark.timeout(150)


def test_candump_lines_are_what_python_can_reads() -> None:
    frames = [(1.5, Record(0x181, bytes(range(8))), True), (2.25, Record(0x201, b""), False),
              (3.0, Record(0x182, bytes(range(21))), True)]  # CAN FD: padded to 24 bytes
    text = "".join(candump_line(t, r.can_id, r.data, rx) for t, r, rx in frames)
    msgs = list(can.io.CanutilsLogReader(io.StringIO(text)))
    assert [(m.timestamp, m.arbitration_id, m.is_rx, m.is_fd) for m in msgs] == [
        (1.5, 0x181, True, False), (2.25, 0x201, False, False), (3.0, 0x182, True, True)]
    assert bytes(msgs[2].data) == bytes(range(21)) + bytes(3)
    back = [parse_candump_line(line) for line in text.splitlines()]
    assert back[0] == frames[0] and back[1] == frames[1]
    assert back[2] is not None and back[2][1].data[:21] == bytes(range(21))
    assert parse_candump_line("garbage") is None and parse_candump_line("(1) fo 12#zz R") is None


def test_a_full_queue_drops_and_counts_instead_of_waiting() -> None:
    tap = FrameTap(queue_frames=4)
    for i in range(10):
        tap(float(i), Record(0x181, b"\x00"), True)  # the writer is not running: 6 lost
    tap.start().close()  # the writer drains what is left, and counts
    assert (tap.frames, tap.dropped) == (10, 6)


def _log_frames(paths: list[Path]) -> list[can.Message]:
    out: list[can.Message] = []
    for p in paths:
        out.extend(can.LogReader(str(p)))
    return out


@pytest.mark.parametrize("suffix", [".log", ".blf"])
async def test_daemon_keeps_a_rotating_log_python_can_reads(tmp_path: Path, suffix: str) -> None:
    tap = TapSettings(log=tmp_path / "logs" / f"frames{suffix}", log_max_bytes=100_000)
    cfg = daemon_config(tmp_path, tap=tap)
    async with running(tmp_path, cfg=cfg) as (daemon, c):
        await ok(c, op="enable")
        await sim_sleep(daemon, 1.0, timeout=90.0)  # python-can's writer: slow at load ~10
        st = await ok(c, op="status")
    assert st["tap"]["frames"] > 10_000 and st["tap"]["dropped"] == 0
    files = sorted((tmp_path / "logs").iterdir())
    assert len(files) >= 2, files  # rotated
    msgs = _log_frames(files)
    assert len(msgs) >= st["tap"]["frames"] * 0.99  # those after the status: logged too
    kinds = Counter((type(codec.decode(Record(m.arbitration_id, bytes(m.data)))).__name__,
                     m.is_rx) for m in msgs[:5000])
    assert kinds[("Feedback", True)] and kinds[("Command", False)] and kinds[("Sync", True)]
    if suffix == ".log":  # in time order within each file
        for f in files:
            stamps = [m.timestamp for m in can.LogReader(str(f))]
            assert stamps == sorted(stamps), f


async def test_tap_socket_streams_both_directions(tmp_path: Path) -> None:
    sock_path = tmp_path / "tap.sock"
    cfg = daemon_config(tmp_path, tap=TapSettings(socket=sock_path))
    async with running(tmp_path, cfg=cfg) as (_, c):
        reader, writer = await asyncio.open_unix_connection(str(sock_path))
        await ok(c, op="enable")
        lines = []
        for _ in range(2000):
            lines.append(await asyncio.wait_for(reader.readline(), 10))
        writer.close()
        st = await ok(c, op="status")
    parsed = [parse_candump_line(x.decode()) for x in lines]
    assert all(p is not None for p in parsed)
    directions = Counter(p[2] for p in parsed if p is not None)
    assert directions[True] and directions[False]
    assert st["tap"]["socket"] == str(sock_path)
    assert not sock_path.exists()  # removed at shutdown


def test_config_refuses_a_log_python_can_does_not_rotate(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text('version = 1\n[tap]\nlog = "frames.txt"\n')
    with pytest.raises(FileFormatError, match=r"tap\.log: 'frames\.txt': use a \.log"):
        load_config(path)
    path.write_text('version = 1\n[tap]\nlog = "f.blf"\nlog_max_bytes = 1000000\n')
    tap = load_config(path).tap
    assert tap is not None and tap.log == tmp_path / "f.blf" and tap.socket is None


def test_fo_monitor_daemon_in_real_time_over_a_pty(tmp_path: Path) -> None:
    sock = tmp_path / "fo.sock"
    tap_sock = tmp_path / "tap.sock"
    with emulator_process(1, realtime=True) as link:
        proc = _daemon_config(tmp_path, link, "[tap]\nlog = \"frames.log\"\n")
        try:
            _wait(sock, proc, {"idle"}, 60)
            mon = subprocess.run(
                [sys.executable, "-m", "tools.cli", "monitor", "--daemon", str(tap_sock),
                 "--count", "300", "--json", "--log", str(tmp_path / "seen.asc")],
                cwd=ROOT, capture_output=True, text=True, timeout=60)
        finally:
            stop_process(proc, timeout=30)
    assert mon.returncode == 0, mon.stderr
    entries = [json.loads(x) for x in mon.stdout.splitlines()]
    summary = entries.pop()["summary"]
    assert summary["shown"] == 300 and len(entries) == 300
    assert {"Sync", "Feedback", "Command"} <= {e["type"] for e in entries}
    assert len(list(can.LogReader(str(tmp_path / "seen.asc")))) == 300
    assert len(list(can.LogReader(str(tmp_path / "frames.log")))) > 300  # the daemon's own log
    assert proc.returncode == 0


def test_fo_monitor_daemon_without_a_tap_is_one_line(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main

    assert main(["monitor", "--daemon", str(tmp_path / "tap.sock")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--daemon: no tap at" in err[0] and "[tap]" in err[0]
