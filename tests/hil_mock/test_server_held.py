"""The held tick thread's SYNC boundary: where control requests run, and the write itself."""

from __future__ import annotations

import asyncio
import ctypes
import os
import threading
import time
from collections.abc import Callable

import pytest

from fo_firmware_host.realtime import fifo_while
from hil_mock import framing_native
from hil_mock.faults import FaultInjector
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import RealTimeDriver, SerialEdge, open_pty
from protocol.framing import Deframer
from protocol.schema import Feedback, Sync

_SYNC_ID = Sync.FUNCTION << 7
_BOARD2 = Feedback.FUNCTION << 7 | 2


def _by_sync(ids: list[int]) -> list[set[int]]:
    """The frames' ids grouped by SYNC: group k holds what came with the k-th SYNC (1-based
    count: group 0 is what came before the first)."""
    groups: list[set[int]] = [set()]
    for can_id in ids:
        if can_id == _SYNC_ID:
            groups.append(set())
        groups[-1].add(can_id)
    return groups


class _PtyHost:
    """The far end of the edge's pty: every frame's id, in order (a reader thread)."""

    def __init__(self, slave: int) -> None:
        self.ids: list[int] = []
        self._slave = slave
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        deframer = Deframer()
        while not self._stop.is_set():
            try:
                data = os.read(self._slave, 65536)
            except OSError:
                return
            self.ids += [record.can_id for record in deframer.feed(data)]

    def close(self) -> None:
        self._stop.set()


@pytest.mark.parametrize("edge", ["pty edge", "driver only"])
async def test_requests_run_right_after_a_syncs_write_and_act_from_the_next_sync(
        edge: str) -> None:
    """Held, a request (``RealTimeDriver.call``: a control socket's fault, ``finger``,
    ``truth``) runs in the tick thread right after a SYNC's frames were written (in wall
    time too: no request can hold a write back), at the module's clock of that write
    instant (the SYNC plus ``batch_s``), so it sees no SYNC whose frames are not out: a
    board silenced then still answered that SYNC, and no later one. Over the pty the
    write is the compiled ``write_at`` where it loads (its wait and write without the
    GIL)."""
    module = MotorModule(ModuleConfig(boards=2))
    injector = FaultInjector(module)
    injector.install()
    written: list[list[int]] = []  # driver only: each hand-over's ids, in order
    host: _PtyHost | None = None
    if edge == "pty edge":
        master, slave, _ = open_pty()
        serial_edge = SerialEdge(master, lambda send: RealTimeDriver(module, send, hold=True))
        driver = serial_edge.driver
        host = _PtyHost(slave)
        assert driver.reads_at_wakeup and driver.send_at is None  # set when the edge starts
        start: Callable[[asyncio.AbstractEventLoop], None] = serial_edge.start
        stop: Callable[[], None] = serial_edge.stop
    else:
        driver = RealTimeDriver(module, lambda frames: written.append(
            [record.can_id for _, record in frames]), hold=True)
        start, stop = driver.start, driver.stop
    period = 1.0 / module.config.sync_hz
    #: (module.t, SYNCs so far, wall clock past the module's) at each request
    seen: list[tuple[float, int, float]] = []

    def look() -> None:
        seen.append((module.t, module.stats.syncs, time.monotonic() - driver.t0 - module.t))

    with fifo_while(20):  # as `fo emulate --realtime` runs it (or the wake-ups lag under load)
        start(asyncio.get_running_loop())
        try:
            if edge == "pty edge":
                assert driver.send_at is not None
            deadline = time.monotonic() + 20.0
            while module.stats.syncs < 300 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)  # booted, every board answering SYNC
            for _ in range(10):
                await asyncio.wait_for(driver.call(look), 10.0)
            silenced = await asyncio.wait_for(driver.call(lambda: (
                injector.inject("silence=2", now=True), module.stats.syncs)[1]), 10.0)
            while module.stats.syncs < silenced + 20 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.05)  # the pty's last frames reach the reader
        finally:
            stop()
            if host is not None:
                host.close()
                os.close(master)
                os.close(slave)
    assert driver.error is None
    exact = prompt = 0
    for t, syncs, lag in seen:  # at a write instant: SYNC number ``syncs`` (at syncs * period)
        instant = syncs * period + driver.batch_s
        assert t >= instant - 1e-9 and t < instant + period  # after that SYNC's write
        exact += abs(t - instant) < 1e-9  # unless that wake-up came after its instant
        # in wall time right after the write, not at the next wake-up (READ_LEAD_S before
        # the next SYNC: never under period - batch_s - READ_LEAD_S = 650 us after it)
        prompt += lag < period - driver.batch_s - driver.READ_LEAD_S - 150e-6
    assert exact >= 5 and prompt >= 3, seen
    ids = host.ids if host is not None else [i for frames in written for i in frames]
    groups = _by_sync(ids)
    assert len(groups) > silenced + 10
    assert _BOARD2 in groups[silenced]  # the SYNC written before the request: answered
    assert all(_BOARD2 not in group for group in groups[silenced + 1:])


def test_write_at_never_writes_before_its_deadline_and_reports_errors() -> None:
    """The compiled wait and write: the bytes arrive whole, never before the deadline (its
    clock is ``time.monotonic``'s), a passed deadline writes at once; a bad descriptor is
    ``(-1, EBADF, t)``, not an exception."""
    write_at = framing_native.writer()
    if write_at is None:
        pytest.skip("framing_native not compiled here")
    read, write = os.pipe()
    try:
        for spin in (0.0, 20e-6, 0.01):
            deadline = time.monotonic() + 0.002
            n, err, before = write_at(write, b"abc\x00", deadline, spin)
            assert (n, err) == (4, 0) and before >= deadline
            assert time.monotonic() >= deadline
            assert os.read(read, 16) == b"abc\x00"
        start = time.monotonic()
        assert write_at(write, b"x", start - 1.0, 0.0)[:2] == (1, 0)
        assert time.monotonic() - start < 0.5
    finally:
        os.close(read)
        os.close(write)
    n, err, _ = write_at(write, b"x", 0.0, 0.0)  # closed now
    assert n == -1 and err == 9  # EBADF
    with pytest.raises(ValueError):
        write_at(-1, b"x", 0.0, 0.0)


async def test_a_host_that_stops_reading_gets_whole_frames_once_it_reads_again() -> None:
    """Held, a host that does not read for a while fills the pty: the compiled write then
    takes what fits (EAGAIN: none), the rest waits in the edge's bounded buffer and goes
    out before newer frames at the next SYNC's instant; the tick thread never fails and,
    once the host reads again, every frame it gets is whole (no CRC error, no torn
    frame) and SYNCs keep coming."""
    module = MotorModule(ModuleConfig(boards=2))
    master, slave, _ = open_pty()
    edge = SerialEdge(master, lambda send: RealTimeDriver(module, send, hold=True))
    deframer = Deframer()
    try:
        with fifo_while(20):
            edge.start(asyncio.get_running_loop())
            try:
                deadline = time.monotonic() + 20.0
                while not edge._pending and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)  # nobody reads: the pty fills
                assert edge._pending, "the pty never filled"
                syncs = module.stats.syncs
                got: list[int] = []
                while time.monotonic() < deadline and (
                        module.stats.syncs < syncs + 200 or _SYNC_ID not in got[-20:]):
                    data = await asyncio.to_thread(os.read, slave, 65536)
                    got += [record.can_id for record in deframer.feed(data)]
            finally:
                edge.stop()
    finally:
        os.close(master)
        os.close(slave)
    assert edge.driver.error is None
    assert deframer.stats["crc_errors"] == 0 and got.count(_SYNC_ID) > 100
    assert _SYNC_ID in got[-20:]  # still SYNCing after the backlog


async def test_the_tick_threads_sleeps_have_no_timer_slack() -> None:
    """The tick thread sets its timer slack to 1 ns: at a normal priority (the user tuning,
    no real-time policy) the kernel's default of 50 us would let each of a SYNC's two
    sleeps end up to that much late."""
    libc = ctypes.CDLL(None, use_errno=True)
    get_slack = 30  # PR_GET_TIMERSLACK
    assert libc.prctl(get_slack, 0, 0, 0, 0) > 1  # this thread: the default
    driver = RealTimeDriver(MotorModule(ModuleConfig(boards=1)), lambda frames: None,
                            hold=True)
    driver.start(asyncio.get_running_loop())
    try:
        slack = await asyncio.wait_for(driver.call(lambda: libc.prctl(get_slack, 0, 0, 0, 0)),
                                       10.0)
    finally:
        driver.stop()
    assert slack == 1
