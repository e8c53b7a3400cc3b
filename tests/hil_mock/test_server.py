"""The real-time edges: timerfd clock, `fo emulate` over a pty (another process), python-can."""

from __future__ import annotations

import asyncio
import functools
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import serial

from fo_firmware_host.realtime import fifo_while
from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import (
    DriverStats,
    EmulatorError,
    EmulatorThread,
    Frames,
    InProcessLink,
    RealTimeDriver,
    Sleeper,
    TimerFd,
    serve_serial,
)
from protocol import codec
from protocol.errors import FOError
from protocol.framing import Deframer, encode_frame
from protocol.ids import Record
from protocol.link_url import CanLink, parse_link
from protocol.schema import (
    AxisMode,
    AxisModes,
    BoardState,
    BootUp,
    Command,
    CommandSetpoints,
    Feedback,
    FeedbackAngles,
    Heartbeat,
    Message,
    Nmt,
    NmtCommand,
    Sync,
)
from tests.hil_mock._emulate import emulate
from tools.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_timerfd_fires_at_an_absolute_deadline() -> None:
    timer = TimerFd()
    try:
        start = time.monotonic()
        timer.arm(start + 0.02)
        assert timer.read() == 0
        ready, _, _ = select.select([timer.fileno()], [], [], 2.0)
        assert ready
        assert timer.read() == 1
        assert 0.019 <= time.monotonic() - start < 1.0
        timer.arm(time.monotonic() - 1.0)  # a deadline in the past fires at once
        assert select.select([timer.fileno()], [], [], 1.0)[0]
    finally:
        timer.close()


@pytest.mark.parametrize("spin_s", [0.0, 5e-5, 0.01])
def test_sleeper_returns_at_an_absolute_deadline_not_before(spin_s: float) -> None:
    sleeper = Sleeper(spin_s)  # a spun tail (longer than the sleep, too) changes nothing
    for _ in range(20):
        deadline = time.monotonic() + 0.002
        sleeper.until(deadline)
        assert time.monotonic() >= deadline
    start = time.monotonic()
    sleeper.until(start - 1.0)  # passed: at once
    assert time.monotonic() - start < 0.5


def test_sync_lateness_percentiles_from_the_buckets() -> None:
    stats = DriverStats()
    assert stats.sync_lateness() is None
    for late in [5e-6] * 98 + [0.00042, 1.0]:  # one past the last bucket
        stats.add_sync_late(late)
    stats.add_sync_late(-1e-7)  # a hair early (float rounding): the first bucket
    got = stats.sync_lateness()
    assert got is not None and got["n"] == 101
    assert got["p50_us"] == pytest.approx(10.0)
    assert got["p99_us"] == pytest.approx(430.0)  # 100th of 101: the 0.42 ms one
    assert got["p999_us"] == pytest.approx(20_000.0)  # the overflow bucket's edge
    assert got["max_us"] == pytest.approx(1e6)


@pytest.mark.parametrize("hold", [True, False])
async def test_sync_frames_go_out_at_their_instant_when_held(hold: bool) -> None:
    """Held: a thread of its own wakes once per SYNC, before it, advances the module exactly
    ``batch_s`` past it and writes then, never before, no timer set; not held: the event
    loop advances to whenever it woke, its timer set once per wake-up."""
    module = MotorModule(ModuleConfig(boards=2))
    period = 1.0 / module.config.sync_hz
    #: (wall clock, the clock base then, module.t, frames, thread): a stall (a wake-up over
    #: STALL_S late, a loaded machine) moves the base on, so each write is judged by its own
    sent: list[tuple[float, float, float, Frames, str]] = []
    driver = RealTimeDriver(module, lambda frames: sent.append(
        (time.monotonic(), driver.t0, module.t, frames, threading.current_thread().name)),
        hold=hold)
    with fifo_while(20):  # as `fo emulate --realtime` runs it (or the wake-ups lag under load)
        driver.start(asyncio.get_running_loop())
        try:
            await asyncio.sleep(0.2)
        finally:
            driver.stop()
    with_sync = [(wall, t0, t, frames) for wall, t0, t, frames, _ in sent
                 if any(record.can_id == Sync.FUNCTION << 7 for _, record in frames)]
    assert len(with_sync) > 50  # generous: 1 kHz for 0.2 s
    assert {thread for *_, thread in sent} == {"hil_mock-tick" if hold else "MainThread"}
    exact = 0
    for wall, t0, t, frames in with_sync:
        sync_t = next(when for when, record in frames if record.can_id == Sync.FUNCTION << 7)
        due = round(sync_t / period) * period + driver.batch_s  # the SYNC, then batch_s
        assert t >= due - 1e-9 and wall >= t0 + due - 1e-9  # never before its instant
        exact += t == pytest.approx(due, abs=1e-9)
    # held: advanced to the instant itself (unless the wake-up came later than it)
    assert (exact > 0) is hold
    late = driver.stats.sync_lateness()
    assert late is not None and late["n"] >= len(with_sync) - 1
    stats = driver.stats
    if hold:  # one wake-up per SYNC (the first write's SYNC and the last advance's aside)
        assert stats.timer_sets == 0
        assert abs(stats.wakeups - module.stats.syncs) <= 2, (stats.wakeups, module.stats.syncs)
    else:  # a one-shot timer set after every wake-up
        assert stats.timer_sets >= stats.wakeups


async def test_held_driver_reads_the_host_in_the_syncs_wake_up_in_time_for_it() -> None:
    """Held, the host's bytes are read at the tick thread's wake-up (``pull``, no wake-up of
    their own) and count from the module's clock, the last SYNC's write instant: a command
    read at a SYNC's wake-up was taken before that SYNC and its physics tick (at 1 kHz a
    command anywhere between two ticks moves the plant alike). ``call`` runs in the tick
    thread right after a SYNC's write (the next wake-up reads what it queued), and its
    exception reaches the caller."""
    module = MotorModule(ModuleConfig(boards=2))
    driver = RealTimeDriver(module, lambda frames: None, hold=True)
    inbox: list[list[Record]] = []
    reads: list[tuple[float, float]] = []  # (the module's clock, its next SYNC) at each read

    def pull() -> None:
        if inbox:
            reads.append((module.t, module.next_sync))
            driver.receive(inbox.pop())

    driver.pull = pull
    assert driver.reads_at_wakeup
    checked = 0

    def post(record: Record) -> None:
        assert threading.current_thread().name == "hil_mock-tick"
        inbox.append([record])  # read by the next wake-up

    with fifo_while(20):
        driver.start(asyncio.get_running_loop())
        try:
            with pytest.raises(ZeroDivisionError):
                await driver.call(lambda: 1 / 0)
            start = codec.encode(Nmt(node=0, command=NmtCommand.START, target=0))
            deadline = time.monotonic() + 20.0
            while checked < 20 and time.monotonic() < deadline:
                state = await driver.call(lambda: module.boards[0].state)
                if state is BoardState.PRE_OPERATIONAL:
                    await driver.call(functools.partial(post, start))
                if state is not BoardState.OPERATIONAL:
                    await asyncio.sleep(0.003)
                    continue
                seq = checked + 1
                command = codec.encode(Command(node=1, seq=seq, modes=(AxisMode.CURRENT,) * 4,
                                               setpoints=(0.05 * seq,) * 4))
                await driver.call(functools.partial(post, command))
                await driver.call(lambda: None)  # a wake-up that read it or later, one more
                taken, drive, now = await driver.call(lambda: (
                    module.boards[0]._last_command_at, module.boards[0].drive.tolist(),
                    module.t))
                assert not inbox
                clock, before = reads[-1]
                if before - clock < driver.batch_s:  # a wake-up so late it was not held
                    continue
                # taken before the SYNC (and the physics tick at it) whose wake-up read it,
                # and driven once that wake-up is over
                assert taken < before <= now
                assert drive == pytest.approx([0.05 * seq] * 4)
                checked += 1
        finally:
            driver.stop()
    assert checked == 20
    assert driver.error is None


async def test_a_cancelled_call_is_not_run_and_the_tick_thread_goes_on() -> None:
    """A caller that gives up on ``call`` (cancelled: a control client's task at shutdown,
    a ``wait_for`` timeout) leaves its request unrun, and the tick thread SYNCing: the
    thread must not die on the cancelled future."""
    module = MotorModule(ModuleConfig(boards=2))
    driver = RealTimeDriver(module, lambda frames: None, hold=True)
    gate, entered = threading.Event(), threading.Event()
    ran: list[int] = []

    def block() -> None:  # holds the tick thread in a wake-up while the victim is queued
        entered.set()
        gate.wait(10.0)

    driver.start(asyncio.get_running_loop())
    try:
        blocker = asyncio.ensure_future(driver.call(block))
        assert await asyncio.to_thread(entered.wait, 10.0)
        victim = asyncio.ensure_future(driver.call(lambda: ran.append(1)))
        await asyncio.sleep(0)  # queued, for the next wake-up
        victim.cancel()
        with pytest.raises(asyncio.CancelledError):
            await victim
        gate.set()
        await asyncio.wait_for(blocker, 10.0)
        before = await asyncio.wait_for(driver.call(lambda: module.stats.syncs), 10.0)
        for _ in range(3):  # later wake-ups still run requests, and SYNCs go on
            await asyncio.wait_for(driver.call(lambda: None), 10.0)
        after = await asyncio.wait_for(driver.call(lambda: module.stats.syncs), 10.0)
    finally:
        gate.set()
        driver.stop()
    assert driver.error is None
    assert ran == [] and after > before


def _failing(module: MotorModule, after: int) -> MotorModule:
    """``module`` whose advance raises from its ``after``-th call on (in the tick thread)."""
    advance, calls = module.advance, 0

    def failing(t: float) -> Frames:
        nonlocal calls
        calls += 1
        if calls > after:
            raise RuntimeError("the plant blew up")
        return advance(t)

    module.advance = failing  # type: ignore[method-assign]
    return module


async def test_a_failed_tick_thread_ends_the_server_with_its_error() -> None:
    """An exception in the tick thread (here the module's advance) stops the SYNCs: a
    request made then raises at once instead of waiting for a wake-up that never comes,
    and ``serve_serial`` ends with the error at its next check (no hang)."""
    driver = RealTimeDriver(_failing(MotorModule(ModuleConfig(boards=2)), 50), lambda f: None,
                            hold=True)
    driver.start(asyncio.get_running_loop())
    try:
        deadline = time.monotonic() + 30.0
        while driver.error is None and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        with pytest.raises(EmulatorError, match="the plant blew up"):
            await asyncio.wait_for(driver.call(lambda: None), 5.0)
    finally:
        driver.stop()
    served = serve_serial(_failing(MotorModule(ModuleConfig(boards=2)), 50),
                          stop=asyncio.Event(), hold=True)
    with pytest.raises(EmulatorError, match="the plant blew up"):
        await asyncio.wait_for(served, 30.0)


async def test_a_stall_of_the_process_moves_the_clock_on_instead_of_replaying_it() -> None:
    """A real module's time goes on while the emulator's process is stopped, and the host's
    commands reach it meanwhile: an 80 ms stall of this process (the host's loop and the
    module's alike) is not replayed, so the boards' 50 ms watchdog does not trip (it did
    before: the stalled time was advanced with the host's commands all after it)."""
    module = MotorModule(ModuleConfig(boards=1))
    link = InProcessLink(module)
    begin = time.monotonic()
    await link.start()
    seq = 0
    stalled_at = None
    try:
        deadline = begin + 30.0
        while time.monotonic() < deadline and (stalled_at is None or module.t < stalled_at + 0.1):
            item = await link.recv(0.1)
            if item is None or item[1].can_id != Sync.FUNCTION << 7:
                continue
            if module.boards[0].state is BoardState.PRE_OPERATIONAL:
                link.send(codec.encode(Nmt(node=0, command=NmtCommand.START, target=0)))
            link.send(codec.encode(Command(node=1, seq=seq, modes=(AxisMode.CURRENT,) * 4,
                                           setpoints=(0.0,) * 4)))
            seq = (seq + 1) & 0xFF
            if stalled_at is None and module.boards[0].state is BoardState.OPERATIONAL and \
                    module.t > 0.1:
                stalled_at = module.t
                time.sleep(0.08)  # the whole process stops (as SIGSTOP would)
        wall = time.monotonic() - begin
    finally:
        link.close()
    assert stalled_at is not None
    assert module.boards[0].fault_word == 0, module.boards[0].fault_word
    assert module.boards[0].state is BoardState.OPERATIONAL
    stats = link.driver.stats
    assert stats.stalls >= 1 and stats.stalled_s >= 0.06
    assert module.t <= wall - 0.06  # the module's clock moved on: the stall is not in it


# ------------------------------------------------------------ pyserial in another process


class Client:
    """A tiny host over pyserial: deframes, decodes, counts."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, timeout=0.05)
        self.deframer = Deframer()
        self.seq = 0
        self.cmd_seq = 0

    def read(self, seconds: float, on_sync: bool = False) -> list[Message]:
        end = time.monotonic() + seconds
        out: list[Message] = []
        while time.monotonic() < end:
            for record in self.deframer.feed(self.port.read(8192)):
                message = codec.decode(record)
                out.append(message)
                if on_sync and isinstance(message, Sync):
                    self.commands(0.4)
        return out

    def send(self, *messages: Message) -> None:
        wire = b""
        for m in messages:
            wire += encode_frame(codec.encode(m), self.seq)
            self.seq = (self.seq + 1) & 0xFF
        self.port.write(wire)

    def commands(self, amps: float) -> None:
        self.send(*(Command(node=n, seq=self.cmd_seq, modes=(AxisMode.CURRENT,) * 4,
                            setpoints=(amps,) * 4) for n in range(1, 7)))
        self.cmd_seq = (self.cmd_seq + 1) & 0xFF


@pytest.fixture
def emulator(tmp_path: Path):
    truth = tmp_path / "truth.json"
    with emulate("--seed", "5", "--truth", str(truth), "--realtime") as info:
        yield info, truth


def test_pyserial_client_in_another_process(emulator) -> None:
    """Both sides real-time (the emulator ``--realtime``, this client SCHED_FIFO): at load 18
    without, no heartbeat said OPERATIONAL within the client's 0.6 s."""
    with fifo_while():
        _pyserial_client(*emulator)


def _pyserial_client(info: dict, truth: Path) -> None:
    assert info["boards"] == 6 and info["axes"] == 4 and info["seed"] == 5
    assert len(set(info["serials"])) == 6
    link = parse_link(info["link"])
    client = Client(link.path)  # type: ignore[union-attr]
    got = client.read(0.5)
    kinds = Counter(type(m).__name__ for m in got)
    assert kinds["Sync"] > 100 and kinds["Feedback"] > 600 and kinds["Heartbeat"] >= 6
    boots = [m for m in got if isinstance(m, BootUp)]
    for boot in boots:  # the boots may be over before we opened the port
        assert boot.fingerprint == codec.FINGERPRINT
    assert client.deframer.stats["crc_errors"] == 0
    first = {m.node: m.motor_counts for m in got if isinstance(m, Feedback)}

    client.send(Nmt(node=0, command=NmtCommand.START, target=0))
    got = client.read(0.6, on_sync=True)
    # every board went OPERATIONAL (on a loaded machine a late client may trip a watchdog
    # afterwards, which is the board doing its job: do not assert the last state)
    running = {m.node for m in got if isinstance(m, Heartbeat)
               and m.state is BoardState.OPERATIONAL}
    assert running == {1, 2, 3, 4, 5, 6}
    last = {m.node: m.motor_counts for m in got if isinstance(m, Feedback)}
    moved = [abs(a - b) for n in first for a, b in zip(last[n], first[n], strict=True)]
    assert min(moved) > 50  # every motor turned
    client.port.close()
    doc = json.loads(truth.read_text())
    assert doc["n_axes"] == 24 and len(doc["axes"]) == 24


# ------------------------------------------------------------ in-process servers


def test_emulator_thread_serial_with_corrupt_bytes() -> None:
    config = ModuleConfig(boards=2)
    with EmulatorThread(config, faults="corrupt.up=0.05") as emu:
        path = parse_link(emu.url).path  # type: ignore[union-attr]
        port = serial.Serial(path, timeout=0.05)
        deframer = Deframer()
        records: list[Record] = []
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            records += deframer.feed(port.read(8192))
        port.close()
        counts = emu.call(lambda m: emu.injector.counts["corrupt"])  # type: ignore[union-attr]
    bad = sum(deframer.stats[k] for k in ("crc_errors", "cobs_errors", "truncated",
                                          "bad_length"))
    assert len(records) > 300
    assert counts > 0 and bad > 0


def _can_bus(channel: str):
    can = pytest.importorskip("can")
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def _can_messages(bus, seconds: float) -> list[Message]:
    out: list[Message] = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(timeout=min(left, 0.1))
        if msg is not None:
            out.append(codec.decode(Record(msg.arbitration_id, bytes(msg.data))))
    return out


def test_python_can_virtual_classic_answers() -> None:
    import can

    channel = f"fo-{uuid.uuid4().hex[:8]}"
    client = _can_bus(channel)
    config = ModuleConfig(boards=2, link=LinkKind.CLASSIC, sync_hz=200.0)
    try:  # SCHED_FIFO (the emulator thread inherits it): the host here feeds a watchdog
        with fifo_while(), EmulatorThread(config, CanLink("virtual", channel)) as emu:
            assert emu.url.startswith("can://virtual/")
            got = _can_messages(client, 0.3)
            assert any(isinstance(m, Sync) for m in got)
            assert any(isinstance(m, FeedbackAngles) for m in got)
            for m in (Nmt(node=0, command=NmtCommand.START, target=0),
                      AxisModes(node=1, modes=(AxisMode.CURRENT,) * 4)):
                r = codec.encode(m)
                client.send(can.Message(arbitration_id=r.can_id, data=r.data,
                                        is_extended_id=False))
            setpoints = codec.encode(CommandSetpoints(node=1, setpoints=(0.3,) * 4))
            # until the board drives them (a fixed 0.3 s once ended with 0 A at load 15:
            # the emulator thread had not run); every 5 ms, inside the 50 ms watchdog
            end = time.monotonic() + 10.0
            currents: list[float] = []
            while time.monotonic() < end and currents != pytest.approx([0.3] * 4):
                client.send(can.Message(arbitration_id=setpoints.can_id,
                                        data=setpoints.data, is_extended_id=False))
                time.sleep(0.005)
                currents = emu.call(lambda m: m.boards[0].currents_out().tolist())
            states = emu.call(lambda m: [b.state for b in m.boards])
        assert currents == pytest.approx([0.3] * 4)
        assert states[0] is BoardState.OPERATIONAL
    finally:
        client.shutdown()


def test_python_can_virtual_fd_sends_fd_frames() -> None:
    channel = f"fo-{uuid.uuid4().hex[:8]}"
    client = _can_bus(channel)
    config = ModuleConfig(boards=2, link=LinkKind.FD, sync_hz=200.0)
    try:
        with EmulatorThread(config, CanLink("virtual", channel, fd=True)):
            end = time.monotonic() + 30.0  # bounded: a loaded machine gives the thread less
            fd_frames = 0
            while time.monotonic() < end and fd_frames <= 10:
                msg = client.recv(timeout=0.1)
                if msg is not None and msg.is_fd:
                    fd_frames += 1
                    fb = codec.decode(Record(msg.arbitration_id, bytes(msg.data)))
                    assert isinstance(fb, Feedback) and len(fb.words) == 4
        assert fd_frames > 10
    finally:
        client.shutdown()


async def test_in_process_link_real_time() -> None:
    """SYNCs at 1 kHz of module time, never ahead of the wall clock; an NMT is taken.

    Bounded waits, no rate against the wall clock: a loaded machine gives this process a
    share of a CPU (at load 13 it read 18 SYNCs in 0.2 s, once 84 in 20 s: each ``recv``
    waits a loop turn that also runs the driver's catch-up). bench/emulator.py measures
    the rate."""
    module = MotorModule(ModuleConfig(boards=1))
    link = InProcessLink(module)
    begin = time.monotonic()
    await link.start()
    try:
        got: list[tuple[float, Message]] = []
        syncs: list[float] = []
        deadline = begin + 30.0
        while len(syncs) < 50 and time.monotonic() < deadline:
            item = await link.recv(0.1)
            if item is not None:
                got.append((item[0], codec.decode(item[1])))
                if isinstance(got[-1][1], Sync):
                    syncs.append(item[0])
        assert len(syncs) == 50, len(syncs)
        assert syncs[-1] <= time.monotonic() - begin  # real time: never ahead of the clock
        assert np.allclose(np.diff(syncs), 0.001)  # none skipped, none doubled
        assert any(isinstance(m, BootUp) for _, m in got)
        link.send(codec.encode(Nmt(node=0, command=NmtCommand.START, target=0)))
        deadline = time.monotonic() + 10.0
        while module.boards[0].state is not BoardState.OPERATIONAL and \
                time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        assert module.boards[0].state is BoardState.OPERATIONAL
    finally:
        link.close()


# ------------------------------------------------------------ the command line


def test_emulate_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["emulate", "--serial", "--faults", "drop=2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "'drop=2'" in err
    assert main(["emulate", "--can", "virtual"]) == 2
    assert "INTERFACE/CHANNEL" in capsys.readouterr().err
    assert main(["emulate", "--serial", "--plant", "/nonexistent/plant.toml"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_emulate_for_a_duration_in_process(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    truth = tmp_path / "t.json"
    assert main(["emulate", "--serial", "--json", "--boards", "2", "--duration", "0.2",
                 "--truth", str(truth), "--stats"]) == 0
    captured = capsys.readouterr()
    info = json.loads(captured.out.splitlines()[0])
    assert info["link"].startswith("serial:///dev/")
    assert json.loads(truth.read_text())["n_axes"] == 8
    stats = json.loads(captured.err.strip().splitlines()[-1])["stats"]
    assert stats["syncs"] > 50


def test_server_errors_are_fo_errors() -> None:
    assert issubclass(EmulatorError, FOError)
    with pytest.raises(EmulatorError):
        EmulatorThread(ModuleConfig(boards=1), link="bogus").start(timeout=5)


@pytest.mark.skipif(not os.path.exists("/sys/class/net/vcan0"), reason="no SocketCAN vcan0")
def test_socketcan_vcan0() -> None:  # pragma: no cover - CI has no SocketCAN
    with EmulatorThread(ModuleConfig(boards=1, link=LinkKind.CLASSIC),
                        CanLink("socketcan", "vcan0")) as emu:
        assert emu.url.startswith("can://socketcan/vcan0")


def test_emulate_realtime_refusal_is_one_warning_and_serving_goes_on() -> None:
    """A CPU the machine does not have: refused with one stderr line, the rest granted
    (or refused line by line), and the emulator serves and exits 0."""
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--json", "--boards", "1",
         "--realtime", "--cpus", str(os.cpu_count() or 1), "--duration", "0.5"],  # past the last
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.splitlines()[0])
    grant = info["realtime"]
    warnings = [line for line in proc.stderr.splitlines() if "warning" in line]
    assert len(warnings) == len(grant["refused"]) >= 1
    assert any("CPU affinity" in line for line in warnings)
    assert grant["gc_frozen"] is True


def test_emulate_realtime_says_what_it_got_and_holds_the_sync_when_granted() -> None:
    """Without --json: one line of what --realtime got; --stats: the SYNC write lateness,
    held to its instant exactly when the real-time policy was granted."""
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--boards", "1",
         "--realtime", "--duration", "0.5", "--stats"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    setup = [line for line in proc.stdout.splitlines() if line.startswith("real-time set-up:")]
    assert len(setup) == 1 and "GC out of the loop" in setup[0]
    stats = json.loads(proc.stderr.strip().splitlines()[-1])["stats"]
    assert stats["sync_hold"] is ("scheduler fifo:20" in setup[0])
    assert stats["sync_write_late"]["n"] > 100


def test_a_stopped_fo_emulate_counts_the_stall_and_does_not_replay_it() -> None:
    """SIGSTOP a real-time `fo emulate` for 150 ms: its --stats count a stall of at least
    that long, and its module emitted that many SYNCs fewer than the wall clock's run."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--json", "--boards", "1",
         "--realtime", "--duration", "1.5", "--stats"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert select.select([proc.stdout], [], [], 60.0)[0], "fo emulate printed nothing"
        proc.stdout.readline()
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.15)
        os.kill(proc.pid, signal.SIGCONT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    stats = json.loads(err.strip().splitlines()[-1])["stats"]
    assert stats["stalls"] >= 1 and stats["stalled_ms"] >= 140, stats
    # served 1.5 s of wall clock: the stalled time is missing from the module's (~1350 SYNCs
    # and the start-up's few; replayed, it had 1500 less the start-up's)
    assert stats["syncs"] <= 1500 - 100, stats
