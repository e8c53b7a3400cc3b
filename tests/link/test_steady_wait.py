"""The serial link's steady wait (a ``select`` while the event loop is idle): cycles run
either way, and the event loop's timers, threads' callbacks and sockets still run."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import threading
import time
from collections.abc import Callable

import pytest

from fo_firmware_host.link import open_link
from fo_firmware_host.link.serial_link import SerialAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.module import ModuleConfig
from hil_mock.server import EmulatorThread, open_pty
from protocol import framing
from protocol.ids import Record
from tests.link.conftest import hold, relax_watchdog

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="no pseudo-terminals")

CFG = ModuleConfig(sync_hz=200)
SYNC_TIMEOUT = 0.25  # the emulator shares this process (tests/link/test_pty.py)


async def _started(url: str) -> ModuleSession:
    s = await ModuleSession.open(url, boards=range(1, 7), sync_timeout=SYNC_TIMEOUT)
    await relax_watchdog(s)
    await s.start()
    await s.cycle()
    return s


@pytest.mark.parametrize("steady", [True, False])
async def test_cycles_run_with_the_steady_wait_on_and_off(steady: bool) -> None:
    with EmulatorThread(CFG, "serial") as emu:
        s = await _started(emu.url)
        try:
            link = s.link
            assert isinstance(link, SerialAdapter)
            assert link._loop_parts is not None  # asyncio's selector loop: the wait can block
            link.blocking_wait = steady
            awaited = 0  # waits that went to the inbox's await (the event loop)
            get_item = link.inbox.get_item

            async def counted(deadline: float) -> object:
                nonlocal awaited
                awaited += 1
                return await get_item(deadline)

            link.inbox.get_item = counted  # type: ignore[method-assign]
            complete = 0
            for _ in range(100):
                complete += (await s.cycle(hold(s))).complete
            assert complete >= 50  # real time on a shared machine
            assert s.stats.crc_errors == 0
            # on: the waits are the select's (this loop has no other work: nothing ends
            # them, 0 seen); off: about one a cycle (100 seen; fewer where a late cycle
            # found its records read with the last one's)
            assert awaited < 20 if steady else awaited >= 50, awaited
        finally:
            await s.close()


#: cycles a callback may wait once due: it runs at the next wake-up (a SYNC at the latest)
PROMPT = 3


class Cycles:
    """The session's cycle count, and when (in cycles) things were due and ran."""

    def __init__(self) -> None:
        self.count = 0
        self.due: dict[str, int] = {}
        self.ran: dict[str, int] = {}

    def mark_due(self, what: str) -> None:
        self.due[what] = self.count

    def mark_ran(self, what: str) -> None:
        self.ran.setdefault(what, self.count)

    async def run(self, s: ModuleSession, want: set[str],
                  at_10: Callable[[], object] | None = None) -> None:
        """Cycle (nothing else awaits meanwhile) until every one of ``want`` ran (1 s at
        most; they are due after 50 ms); ``at_10`` is called after the 10th cycle."""
        while self.count < 200 and not set(self.ran) >= want:
            await s.cycle(hold(s))
            self.count += 1
            if self.count == 10 and at_10 is not None:
                at_10()

    def waited(self, what: str) -> int:
        """Cycles between ``what`` being due and running."""
        return self.ran[what] - self.due[what]


async def test_a_timer_runs_during_steady_waits() -> None:
    """A timer due mid-wait ends the blocking part: it runs at once while the session
    cycles (a thread notes the cycle when it is due)."""
    loop = asyncio.get_running_loop()
    c = Cycles()
    with EmulatorThread(CFG, "serial") as emu:
        s = await _started(emu.url)
        try:
            loop.call_later(0.05, c.mark_ran, "timer")
            due = threading.Timer(0.05, c.mark_due, ("timer",))
            due.start()
            await c.run(s, {"timer"})
        finally:
            await s.close()
    due.join(10)  # a loaded machine may run the thread after the loop's timer
    assert "timer" in c.ran and c.waited("timer") <= PROMPT, (c.due, c.ran)


@pytest.mark.parametrize("where", ["thread", "task"])
async def test_a_callback_made_ready_runs_during_steady_waits(where: str) -> None:
    """A callback made ready (a thread's ``call_soon_threadsafe``, or ``call_soon`` in the
    cycling task itself, which wakes no selector) ends the blocking part: it runs at once
    while the session cycles."""
    loop = asyncio.get_running_loop()
    c = Cycles()

    def call() -> None:
        c.mark_due(where)
        if where == "thread":
            loop.call_soon_threadsafe(c.mark_ran, where)
        else:
            loop.call_soon(c.mark_ran, where)

    with EmulatorThread(CFG, "serial") as emu:
        s = await _started(emu.url)
        try:
            if where == "thread":
                threading.Timer(0.05, call).start()
            await c.run(s, {where}, at_10=call if where == "task" else None)
        finally:
            await s.close()
    assert where in c.ran and c.waited(where) <= PROMPT, (c.due, c.ran)


async def test_a_socket_is_served_during_steady_waits() -> None:
    """A socket turning readable wakes the loop's selector, which ends the blocking part:
    its reader runs at once while the session cycles."""
    loop = asyncio.get_running_loop()
    c = Cycles()
    a, b = socket.socketpair()
    a.setblocking(False)
    loop.add_reader(a, lambda: (a.recv(16), c.mark_ran("socket")))

    def send() -> None:
        c.mark_due("socket")
        b.send(b"x")

    with EmulatorThread(CFG, "serial") as emu:
        s = await _started(emu.url)
        try:
            threading.Timer(0.05, send).start()
            await c.run(s, {"socket"})
        finally:
            await s.close()
            loop.remove_reader(a)
            a.close()
            b.close()
    assert "socket" in c.ran and c.waited("socket") <= PROMPT, (c.due, c.ran)


async def test_a_socket_is_served_while_the_port_is_never_empty() -> None:
    """A host behind its data (the port readable at every wait, as under a sustained
    overload): a socket made ready still runs at the next read of the port, as with the
    await (the loop's selector is readable for the port itself too, so that alone cannot
    say the loop has nothing else to do)."""
    loop = asyncio.get_running_loop()
    master, slave, path = open_pty()
    link = await open_link(f"serial://{path}")
    assert isinstance(link, SerialAdapter) and link._loop_parts is not None
    stop = threading.Event()

    def feed() -> None:  # a record a millisecond, faster than the host below takes them
        seq = 0
        while not stop.is_set():
            data, seq = framing.encode_frames([Record(0x181, bytes(8))], seq)
            with contextlib.suppress(BlockingIOError):
                os.write(master, data)
            time.sleep(0.001)

    a, b = socket.socketpair()
    a.setblocking(False)
    ran: list[int] = []
    reads = 0  # the port's reads so far (a read: the wait found the inbox empty)
    loop.add_reader(a, lambda: (a.recv(16), ran.append(reads)))
    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    due = -1
    try:
        bytes_rx, t_end = 0, time.monotonic() + 10
        while not ran and (due < 0 or reads < due + 6) and time.monotonic() < t_end:
            assert await link.recv_item(loop.time() + 10.0) is not None
            if link.stats.bytes_rx != bytes_rx:
                bytes_rx, reads = link.stats.bytes_rx, reads + 1
            if reads == 3 and due < 0:
                due = reads
                b.send(b"x")
            time.sleep(0.002)  # the host's work on a record, slower than they come
    finally:
        stop.set()
        feeder.join(10)
        loop.remove_reader(a)
        a.close()
        b.close()
        await link.close()
        os.close(master)
        os.close(slave)
    assert ran and ran[0] <= due + 1, (due, reads, ran)


async def test_a_port_past_selects_descriptor_limit_still_waits() -> None:
    """A port whose descriptor is past ``select``'s limit (FD_SETSIZE, 1024: a daemon with
    many files open, a reopen late in its life) awaits instead of the steady wait, whose
    ``select`` would raise ValueError out of every receive."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 1200:
        pytest.skip(f"a soft limit of {soft} descriptors keeps every one under 1024")
    null = os.open(os.devnull, os.O_RDONLY)
    held = [os.dup(null) for _ in range(max(0, 1030 - null))]
    master, slave, path = open_pty()
    try:
        link = await open_link(f"serial://{path}")
        try:
            assert isinstance(link, SerialAdapter) and link._fd >= 1024
            os.write(master, framing.encode_frames([Record(0x181, bytes(8))], 0)[0])
            item = await link.recv_item(asyncio.get_running_loop().time() + 10.0)
            assert item is not None and item[1] == Record(0x181, bytes(8))
            assert await link.recv_item(asyncio.get_running_loop().time() + 0.05) is None
        finally:
            await link.close()
    finally:
        os.close(master)
        os.close(slave)
        for fd in held:
            os.close(fd)
        os.close(null)
