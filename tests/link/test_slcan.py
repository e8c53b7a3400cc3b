"""The SLCAN adapter: its pure codec, and python-can's own slcan interface reaching
``fo emulate --slcan`` in another process over a real pty."""

from __future__ import annotations

import fcntl
import json
import os
import select
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest

from fo_firmware_host.errors import LinkLost, LinkTimeout
from fo_firmware_host.link import open_link
from fo_firmware_host.link.can_link import serial_channel
from fo_firmware_host.link.slcan_reader import records_of
from fo_firmware_host.session import ModuleSession
from hil_mock.slcan import (
    BELL,
    FLAG_BUS_ERROR,
    OK,
    SlcanAdapter,
    UsbPipe,
    btr_bitrate,
    frame_line,
    parse_frame,
)
from protocol import codec
from protocol.errors import FOError
from protocol.ids import Record
from protocol.link_url import parse_link
from tests.link.conftest import hold, relax_watchdog

ROOT = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------- the pure adapter


def opened(**kwargs: int | None) -> SlcanAdapter:
    adapter = SlcanAdapter(**kwargs)  # type: ignore[arg-type]
    assert adapter.feed(b"C\rS8\rO\r") == (OK * 3, [])
    return adapter


def test_set_up_commands_follow_the_lawicel_states() -> None:
    adapter = SlcanAdapter()
    assert adapter.feed(b"O\r") == (BELL, [])  # no bit rate yet
    assert adapter.feed(b"t1232AABB\r") == (BELL, [])  # closed
    assert adapter.feed(b"S8\rO\r") == (OK + OK, [])
    assert adapter.on_bus
    assert adapter.feed(b"S6\r") == (BELL, [])  # set-up refused while open
    assert adapter.feed(b"O\r") == (BELL, [])
    assert adapter.feed(b"V\rN\rv\r")[0] == b"V1013\rNFO01\rv0100\r"
    assert adapter.feed(b"C\rs0014\r") == (OK + OK, [])  # BTR 00/14 at 8 MHz = 1 Mbit/s
    assert adapter.bitrate == 1_000_000 == btr_bitrate(0x00, 0x14)
    assert btr_bitrate(0x01, 0x1C) == 250_000


def test_frames_both_ways_and_bad_lines() -> None:
    adapter = opened()
    reply, frames = adapter.feed(b"t1234DEADBEEF\rT123456782AABB\rr1230\r")
    assert reply == b"z\rZ\rz\r"
    assert frames == [Record(0x123, bytes.fromhex("DEADBEEF"))]
    assert adapter.stats.foreign == 2  # extended and remote: acknowledged, not on our bus
    for bad in (b"t12", b"t1239" + b"00" * 9, b"t12340011", b"tXYZ0", b"t8001", b"q"):
        assert adapter.feed(bad + b"\r") == (BELL, []), bad
    assert adapter.feed(b"t" + b"0" * 300 + b"\rt0010\r") == (BELL + b"z\r", [Record(1, b"")])
    assert adapter.feed(b"b1234" + b"00" * 4 + b"\r") == (BELL, [])  # FD on a classic bus
    assert adapter.to_host(Record(0x181, bytes(range(8))), 0.0) == b"t18180001020304050607\r"
    adapter.feed(b"Z1\r")
    assert adapter.to_host(Record(0x181, b"\x01"), 61.234) == b"t181101" + b"04D2" + b"\r"


def test_fd_frames_are_padded_to_a_legal_length() -> None:
    adapter = opened(bus_data_bitrate=5_000_000)
    line = adapter.to_host(Record(0x181, bytes(26)), 0.0)
    assert line[:5] == b"b181D" and len(line) == 5 + 64 + 1  # DLC 13 = 32 bytes
    frame = parse_frame(line[:-1].decode())
    assert frame is not None and frame.fd and len(frame.data) == 32
    assert frame_line(Record(0x181, bytes(64))).startswith(b"b181F")
    reply, frames = adapter.feed(b"d2019" + b"11" * 12 + b"\r")
    assert reply == b"z\r" and frames == [Record(0x201, b"\x11" * 12)]


def test_a_wrong_bit_rate_passes_nothing_and_raises_bus_error_flags() -> None:
    adapter = SlcanAdapter(bus_bitrate=1_000_000)
    adapter.feed(b"S6\rO\r")  # 500 kbit/s on a 1 Mbit/s bus
    assert not adapter.on_bus
    assert adapter.to_host(Record(0x181, b"\x00"), 0.0) == b""
    assert adapter.feed(b"t0010\r") == (b"z\r", [])
    flags = adapter.feed(b"F\r")[0]
    assert flags.startswith(b"F") and int(flags[1:3], 16) & FLAG_BUS_ERROR
    assert adapter.stats.unheard == 1 and adapter.stats.not_forwarded == 1


def test_usb_pipe_is_a_fifo_at_full_speed() -> None:
    pipe = UsbPipe(1.2e6)
    assert pipe.push(0.0, 120) == pytest.approx(100e-6)
    assert pipe.push(0.0, 120) == pytest.approx(200e-6)  # queued behind the first
    assert pipe.push(1.0, 12) == pytest.approx(1.0 + 10e-6)


def test_the_url_channel_is_a_device_path() -> None:
    spec = parse_link("can://slcan/dev/pts/7?bitrate=1000000")
    assert serial_channel(spec.channel) == "/dev/pts/7"  # type: ignore[union-attr]
    assert serial_channel("COM8") == "COM8"
    assert serial_channel("socket://localhost:7") == "socket://localhost:7"


# ---------------------------------------------------------------- the host's reader


def test_the_hosts_reader_parses_python_cans_line_formats() -> None:
    """Standard frames (classic and FD, with or without a time stamp) as records; extended
    and remote frames counted, not passed on; replies skipped; a broken frame counted."""
    lines = ["t1234DEADBEEF\r", "t18110104D2\r", "z\r", "\r", "\a", "V1013\r",
             "T123456782AABB\r", "r1230\r", "d2019" + "11" * 12 + "\r",
             "b181D" + "00" * 32 + "\r", "t12", "t1232ZZ00\r", "t0010\r"]
    records, other, bad = records_of(lines)
    assert records == [Record(0x123, bytes.fromhex("DEADBEEF")), Record(0x181, b"\x01"),
                       Record(0x201, b"\x11" * 12), Record(0x181, bytes(32)), Record(1, b"")]
    assert (other, bad) == (2, 2)


def _wait_queued(fd: int, n: int, timeout: float = 5.0) -> None:
    """Wait, without yielding to the event loop, until ``n`` bytes are readable on the
    pty ``fd`` (the kernel's worker delivers a write in pieces)."""
    end = time.monotonic() + timeout
    while struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0" * 4))[0] < n:
        assert time.monotonic() < end, f"fewer than {n} bytes reached the pty"
        time.sleep(0.001)


async def test_a_read_of_many_lines_is_queued_at_once(tmp_path: Path) -> None:
    """What an adapter wrote in one go (here 40 feedback lines and a SYNC) reaches the
    link's inbox from one read: every frame, in order, with one arrival time."""
    import pty

    master, slave = pty.openpty()
    try:
        link = await open_link(f"can://slcan{os.ttyname(slave)}?bitrate=1000000")
        try:
            os.read(master, 1024)  # python-can's set-up commands (C, S8, O)
            frames = [Record(0x080, b"\x07")] + [Record(0x180 + n % 6 + 1, bytes([n] * 8))
                                                 for n in range(40)]
            data = b"".join(frame_line(f) for f in frames) + b"t18"  # and a part
            os.write(master, data)
            _wait_queued(slave, len(data))  # all of it readable before the loop reads
            got = []
            while len(got) < len(frames):
                item = await link.recv(link.now() + 2.0)
                assert item is not None, f"{len(got)} of {len(frames)} frames"
                got.append(item)
            assert [r for _, r in got] == frames and len({t for t, _ in got}) == 1
            os.write(master, b"1100\r")  # the rest of the part line
            item = await link.recv(link.now() + 2.0)
            assert item is not None and item[1] == Record(0x181, b"\x00")
            assert link.stats.frames_rx == len(frames) + 1 and link.stats.decode_errors == 0
        finally:
            await link.close()
    finally:
        os.close(master)
        os.close(slave)


async def test_a_port_without_a_descriptor_is_read_by_python_cans_reader() -> None:
    """A pyserial URL whose port has no file descriptor (``loop://``: what is written
    comes back) cannot be watched by the event loop: the link opens with python-can's
    own reader thread instead, and a frame sent comes back as a record."""
    link = await open_link("can://slcan/loop://?bitrate=1000000")
    try:
        await link.send([Record(0x181, b"\x01\x02")])
        got = []
        end = link.now() + 5.0
        while not got and link.now() < end:
            item = await link.recv(link.now() + 0.5)
            if item is not None:
                got.append(item[1])
        assert got == [Record(0x181, b"\x01\x02")]
    finally:
        await link.close()


# ---------------------------------------------------------------- across processes


def _readline(proc: subprocess.Popen[str], timeout: float) -> str:
    """The next stdout line of ``proc`` (bounded: a loaded machine starts Python slowly)."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if not ready:
        raise AssertionError(f"{' '.join(map(str, proc.args))} printed nothing in {timeout} s")
    return proc.stdout.readline()


@contextmanager
def emulator(*args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``fo emulate --slcan --json ARGS`` in its own process; (process, link URL)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--slcan", "--json", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        line = _readline(proc, 60.0)
        yield proc, json.loads(line)["link"]
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_python_can_slcan_reaches_the_emulator() -> None:
    with emulator("--sync-hz", "100") as (_, url):
        assert url.startswith("can://slcan/dev/pts/") and "bitrate=1000000" in url
        path = serial_channel(url.split("slcan/", 1)[1].split("?")[0])
        bus = can.Bus(interface="slcan", channel=path, bitrate=1_000_000, sleep_after_open=0)
        try:
            assert bus.get_version(2.0) == (10, 13)  # type: ignore[attr-defined]
            assert bus.get_serial_number(2.0) == "0000"  # type: ignore[attr-defined]
            ids = set()
            end = time.monotonic() + 3.0
            while time.monotonic() < end and not {0x080, 0x201, 0x206} <= ids:
                msg = bus.recv(0.2)
                if msg is not None:
                    assert not msg.is_fd and msg.dlc <= 8
                    ids.add(msg.arbitration_id)
                    codec.decode(Record(msg.arbitration_id, bytes(msg.data)))
            assert {0x080, 0x201, 0x206} <= ids  # SYNC and feedback of boards 1 and 6
        finally:
            bus.shutdown()


@pytest.mark.parametrize("fd", [False, True])
async def test_a_session_runs_over_slcan(fd: bool) -> None:
    with emulator("--sync-hz", "100", *(["--fd"] if fd else [])) as (_, url):
        assert ("fd=1" in url) is fd
        s = await ModuleSession.open(url, boards=range(1, 7), connect_timeout=3.0)
        try:
            assert s.classic is not fd
            await relax_watchdog(s)
            await s.start()
            await s.cycle()
            complete = stalls = 0
            for _ in range(60):
                try:
                    complete += (await s.cycle(hold(s))).complete
                except LinkTimeout:  # a loaded machine can stall either process for a while
                    stalls += 1
            assert complete >= 30 and stalls <= 5  # loose: a loaded machine delays some cycles
            assert s.stats.decode_errors == 0
        finally:
            await s.close()


# ---------------------------------------------------------------- bad adapters


def fo(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_no_such_port_is_one_line() -> None:
    done = fo("monitor", "can://slcan/dev/pts/nonexistent?bitrate=1000000", "--duration", "1")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot open the bus" in lines[0], done.stderr


async def test_an_unplugged_adapter_is_link_lost() -> None:
    with emulator("--sync-hz", "100") as (proc, url):
        link = await open_link(url)
        try:
            assert await link.recv(link.now() + 2.0) is not None
            proc.kill()  # the adapter is pulled out: its pty goes away
            proc.wait(5)
            with pytest.raises(LinkLost) as info:
                end = link.now() + 5.0
                while link.now() < end:
                    await link.recv(link.now() + 0.1)
            assert "\n" not in str(info.value)
        finally:
            await link.close()


def test_an_unplugged_adapter_stops_fo_monitor_with_one_line() -> None:
    with emulator("--sync-hz", "100") as (proc, url):
        watcher = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "monitor", url, "--duration", "30"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            for _ in range(10):  # it sees traffic before the adapter goes
                _readline(watcher, 60.0)
            proc.kill()  # the adapter is pulled out
            _, err = watcher.communicate(timeout=20)
        finally:
            if watcher.poll() is None:
                watcher.kill()
                watcher.wait(5)
    assert watcher.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fo monitor: error:"), err


async def test_a_wrong_bit_rate_hears_no_board() -> None:
    with emulator("--sync-hz", "100") as (_, url):
        wrong = url.replace("bitrate=1000000", "bitrate=500000")
        with pytest.raises(FOError) as info:
            await ModuleSession.open(wrong, boards=range(1, 7), connect_timeout=1.0)
        assert "not heard" in str(info.value) and "\n" not in str(info.value)
        done = fo("monitor", wrong, "--duration", "2.5")
        assert done.returncode == 0 and done.stdout == ""
        assert "bit rate" in done.stderr  # the silence is explained
        unknown = fo("monitor", url.replace("bitrate=1000000", "bitrate=300000"))
        lines = unknown.stderr.strip().splitlines()  # no S code for it: python-can refuses
        assert unknown.returncode == 2 and len(lines) == 1 and "Invalid bitrate" in lines[0]
        fd = fo("monitor", url + "&fd=1&data_bitrate=4000000")  # python-can knows Y2 and Y5
        lines = fd.stderr.strip().splitlines()
        assert fd.returncode == 2 and len(lines) == 1 and "Invalid data bitrate" in lines[0]
