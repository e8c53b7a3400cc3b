"""The lab's deployment: sd_notify over a real AF_UNIX datagram socket (alone and from a running
daemon), journald priority prefixes, the unit checked by systemd-analyze, the example config,
and `fo ctl subscribe | head` without a traceback."""

from __future__ import annotations

import asyncio
import configparser
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from fo_firmware_host.daemon.config import ApiSettings, load_config
from fo_firmware_host.daemon.server import ApiServer
from fo_firmware_host.systemd import JournalFormatter, Notifier, stderr_is_journal
from tests.daemon.conftest import LIMITS, FakeHandler
from tests.daemon.service_harness import running, sim_sleep

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "fo_firmware_host" / "data"
UNIT = DATA / "fo-daemon.service"


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    """A bound AF_UNIX datagram socket standing in for systemd's notify socket."""
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5.0)
    try:
        yield path, sock
    finally:
        sock.close()


def _received(sock: socket.socket, idle: float = 0.2, first: float = 0.2) -> list[str]:
    """Datagrams until none came for ``idle`` s (``first`` s for the first one)."""
    out: list[str] = []
    while True:
        sock.settimeout(idle if out else first)
        try:
            out.append(sock.recv(4096).decode())
        except TimeoutError:
            return out


def test_ready_once_and_watchdog_rate_limited(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    now = [100.0]
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, clock=lambda: now[0])
    assert n.enabled and n.ping_interval == 1.0
    n.watchdog()  # before READY: systemd's watchdog is not armed yet
    n.ready("idle")
    n.ready("idle")  # once only
    for _ in range(50):  # 50 cycles within 0.49 s: one ping
        n.watchdog()
        now[0] += 0.01
    now[0] += 1.0
    n.watchdog()
    n.stopping()
    n.close()
    assert _received(sock) == ["READY=1\nSTATUS=idle", "WATCHDOG=1", "WATCHDOG=1", "STOPPING=1"]


def test_abstract_socket_and_no_systemd() -> None:
    name = f"fo-test-{id(object())}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        n.ready()
        assert _received(sock) == ["READY=1"]
    finally:
        sock.close()
    quiet = Notifier({})
    assert not quiet.enabled and quiet.ping_interval is None and not quiet.send("READY=1")
    other = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert other.ping_interval is None  # the watchdog is meant for another process


def test_a_dead_socket_turns_notifications_off(tmp_path: Path,
                                               caplog: pytest.LogCaptureFixture) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody")})
    assert not n.send("READY=1") and not n.send("WATCHDOG=1")
    assert len([r for r in caplog.records if "sd_notify" in r.getMessage()]) == 1


async def test_daemon_notifies_ready_and_pings_from_its_loop(
        tmp_path: Path, notify_socket: tuple[str, socket.socket],
        monkeypatch: pytest.MonkeyPatch) -> None:
    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # a ping at most every 50 ms
    # read while the daemon runs, as systemd does (a datagram queue holds only ~10)
    reader = asyncio.create_task(asyncio.to_thread(_received, sock, 2.0, 30.0))
    async with running(tmp_path) as (daemon, _client):
        await sim_sleep(daemon, 0.5)
    got = await asyncio.wait_for(reader, 60.0)
    assert got[0] == "READY=1\nSTATUS=idle" and got[-1] == "STOPPING=1"
    assert got.count("WATCHDOG=1") >= 2 and set(got[1:-1]) == {"WATCHDOG=1"}


def test_journal_priority_prefixes(tmp_path: Path) -> None:
    fmt = JournalFormatter("%(levelname)s %(name)s: %(message)s")

    def line(level: int) -> str:
        return fmt.format(logging.LogRecord("fo.daemon", level, __file__, 1, "m", None, None))

    assert line(logging.ERROR) == "<3>ERROR fo.daemon: m"
    assert line(logging.WARNING).startswith("<4>") and line(logging.INFO).startswith("<6>")
    assert line(logging.DEBUG).startswith("<7>") and line(logging.CRITICAL).startswith("<2>")
    with open(tmp_path / "stream", "w") as fh:
        st = os.fstat(fh.fileno())
        assert stderr_is_journal(fh, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        assert not stderr_is_journal(fh, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
        assert not stderr_is_journal(fh, {})


def test_daemon_logs_with_priorities_when_stderr_is_the_journal(tmp_path: Path) -> None:
    """The daemon's own logging set-up, in a child whose stderr is a file named by
    JOURNAL_STREAM (as journald's stream socket is)."""
    code = ("import logging, os, sys\n"
            "st = os.fstat(2); os.environ['JOURNAL_STREAM'] = f'{st.st_dev}:{st.st_ino}'\n"
            "from tools import daemon\n"
            "daemon.setup_logging(False)\n"
            "logging.getLogger('fo.daemon').warning('careful')\n"
            "logging.getLogger('fo.daemon').error('broken')\n")
    err = tmp_path / "err"
    with open(err, "w") as fh:
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, stderr=fh, timeout=60, check=True)
    assert err.read_text().splitlines() == ["<4>WARNING fo.daemon: careful",
                                            "<3>ERROR fo.daemon: broken"]


# ---------------------------------------------------------------- the unit and the config


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string(UNIT.read_text())
    return parser


def test_unit_sections() -> None:
    unit = _unit()
    assert {"StartLimitIntervalSec", "StartLimitBurst"} <= set(unit["Unit"])
    assert "StartLimitIntervalSec" not in unit["Service"]
    service = unit["Service"]
    assert service["Type"] == "notify" and service["WatchdogSec"] and service["User"] == "fo"
    assert "CAP_SYS_NICE" in service["CapabilityBoundingSet"]
    assert "CAP_IPC_LOCK" in service["CapabilityBoundingSet"]
    assert "-o root -g fo" in UNIT.read_text() and "install -m 0640" in UNIT.read_text()


def _runnable_unit(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at an executable that exists on this machine."""
    text = UNIT.read_text().replace("/opt/fo/.venv/bin/fo", shutil.which("true") or "/bin/true")
    path = tmp_path / "fo-daemon.service"
    path.write_text(text)
    return path


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    done = subprocess.run(["systemd-analyze", "verify", str(_runnable_unit(tmp_path))],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and not done.stderr.strip(), done.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_unit_security_exposure_is_low(tmp_path: Path) -> None:
    done = subprocess.run(["systemd-analyze", "security", "--offline=yes",
                           str(_runnable_unit(tmp_path))], capture_output=True, text=True,
                          timeout=60)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", done.stdout)
    assert match, done.stdout[-500:] + done.stderr
    assert float(match.group(1)) < 4.0  # 7.7 EXPOSED before; systemd calls < 4 "OK"


def test_example_config_names_what_the_loader_and_calibration_reader_take() -> None:
    cfg = load_config(DATA / "daemon.example.toml")
    assert cfg.calibration is not None and cfg.calibration.suffix == ".json"
    assert "calibration.json" in UNIT.read_text()


# ---------------------------------------------------------------- fo ctl subscribe | head


async def test_subscribe_into_head_ends_quietly(tmp_path: Path) -> None:
    settings = ApiSettings(socket=tmp_path / "fo.sock")
    async with ApiServer(FakeHandler(), settings, LIMITS) as server:
        proc = await asyncio.create_subprocess_shell(
            f"{sys.executable} -m tools.cli ctl --socket {settings.socket} subscribe "
            "--rate 100 | head -n 2", cwd=ROOT, stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE)

        async def feed() -> None:
            for i in range(3000):  # the client exits once head is gone; bounded anyway
                server.publish(i * 0.01, lambda: {"state": "idle"})
                await asyncio.sleep(0.005)

        feeder = asyncio.create_task(feed())
        try:
            out, err = await asyncio.wait_for(proc.communicate(), 30.0)
        finally:
            feeder.cancel()
    assert len(out.decode().splitlines()) == 2
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()
