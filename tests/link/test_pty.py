"""The session over a pty-served emulator (real time): cycles, garbage at start, pty reopened."""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from fo_firmware_host.errors import LinkLost
from fo_firmware_host.link import Link, open_link
from fo_firmware_host.session import ModuleSession
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import EmulatorThread, open_pty, serve_serial
from protocol.schema import BoardState
from tests.link.conftest import hold, relax_watchdog

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="no pseudo-terminals")

CFG = ModuleConfig(sync_hz=200)
#: the session's SYNC timeout here: the emulator shares this process, so a pause of the
#: process on a loaded machine stops both, and the session's own limit (5 periods, 25 ms)
#: then fires before the emulator's overdue SYNC is read (a module in its own process
#: goes on meanwhile).
SYNC_TIMEOUT = 0.25


async def run_cycles(s: ModuleSession, n: int) -> int:
    """Run ``n`` cycles; return how many were complete."""
    complete = 0
    for _ in range(n):
        result = await s.cycle(hold(s))
        complete += result.complete
    return complete


async def test_session_over_a_pty() -> None:
    with EmulatorThread(CFG, "serial") as emu:
        s = await ModuleSession.open(emu.url, boards=range(1, 7), sync_timeout=SYNC_TIMEOUT)
        try:
            assert s.nodes() == [1, 2, 3, 4, 5, 6]
            await relax_watchdog(s)
            await s.start()
            await s.cycle()
            assert await run_cycles(s, 200) >= 100  # real time on a shared machine
            assert all(v.state is BoardState.OPERATIONAL for v in s.boards.values())
            assert s.stats.crc_errors == 0
        finally:
            await s.close()


@contextlib.asynccontextmanager
async def served(module: MotorModule, link_path: Path) -> AsyncIterator[None]:
    """Serve ``module`` on a new pty reachable as ``link_path`` (a symlink) in this loop."""
    master, slave, path = open_pty()
    with contextlib.suppress(FileNotFoundError):
        link_path.unlink()
    link_path.symlink_to(path)
    stop = asyncio.Event()
    task = asyncio.create_task(serve_serial(module, stop=stop, pty=(master, slave, path)))
    try:
        yield
    finally:
        stop.set()
        await asyncio.wait_for(task, 5)
        os.close(master)
        os.close(slave)


async def test_garbage_on_the_line_at_start(tmp_path: Path) -> None:
    module = MotorModule(CFG)
    port = tmp_path / "port"
    master, slave, path = open_pty()
    port.symlink_to(path)
    stop = asyncio.Event()
    s = ModuleSession(await _open(f"serial://{port}"), boards=range(1, 7))
    os.write(master, bytes(range(1, 256)) * 4 + b"\x00\x17\x42\x00" + os.urandom(300))
    task = asyncio.create_task(serve_serial(module, stop=stop, pty=(master, slave, path)))
    try:
        await s.connect(2.0)
        await relax_watchdog(s)
        await s.start()
        await s.cycle()
        assert await run_cycles(s, 50) >= 20
        framing = s.stats.framing()
        assert sum(framing[k] for k in ("crc_errors", "cobs_errors", "truncated", "oversize",
                                        "bad_length", "bad_version")) >= 1
        assert s.stats.decode_errors == 0
    finally:
        await s.close()
        stop.set()
        await asyncio.wait_for(task, 5)
        os.close(master)
        os.close(slave)


async def _open(url: str) -> Link:
    return await open_link(url)


async def test_pty_closed_and_reopened(tmp_path: Path) -> None:
    module = MotorModule(CFG)
    port = tmp_path / "port"
    s: ModuleSession | None = None
    try:
        async with served(module, port):
            s = await ModuleSession.open(f"serial://{port}", boards=range(1, 7),
                                         sync_timeout=SYNC_TIMEOUT)
            await relax_watchdog(s)
            await s.start()
            await s.cycle()
            assert await run_cycles(s, 30) >= 10
        with pytest.raises(LinkLost):  # the port went away under the running loop
            for _ in range(100):
                await s.cycle(hold(s))
        async with served(module, port):
            await s.reconnect(timeout=5.0)
            assert s.nodes() == [1, 2, 3, 4, 5, 6]
            await relax_watchdog(s)
            await s.start()
            await s.cycle()
            assert await run_cycles(s, 30) >= 10
            assert s.stats.reconnects == 1
    finally:
        if s is not None:
            await s.close()
