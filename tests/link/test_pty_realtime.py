"""The session in real time over a pty to a separate `fo emulate` process.

A host that does not read for longer than half the 8-bit SYNC ring (128 ms at 1 kHz:
fits running, a clear-fault waiting for heartbeats) catches up: the queued cycles are
skipped, the SYNC index keeps increasing, the newest cycles come complete (that a
SYNC after lost records is taken as new whatever its counter is a core test,
tests/module/test_core.py). A board reset (injected through the emulator's control
socket once the session runs), then NMT start, brings the board back.
Bounded waits; tolerant of a loaded machine (SCHED_FIFO asked for, refused
gracefully).
"""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path

from fo_firmware_host.emulated import emulator_process
from fo_firmware_host.realtime import fifo_while
from fo_firmware_host.session import ModuleSession, make_off
from protocol.schema import BoardState
from tests.daemon.test_realtime_pty import control_option, inject


async def _cycles(session: ModuleSession, n: int, operational: bool) -> list:
    out = []
    for _ in range(n):
        cmds = [make_off(b, 4) for b in session.nodes()] if operational else []
        out.append(await session.cycle(cmds))
    return out


async def _pause_then_cycle() -> None:
    with emulator_process(3, realtime=True) as url:
        session = await ModuleSession.open(url, boards=range(1, 7))
        try:
            await _cycles(session, 50, operational=False)
            for pause in (0.2, 0.35, 0.6):  # longer than 128 SYNCs, and than 256
                time.sleep(pause)  # the host does not read at all
                t0 = time.monotonic()
                results = await _cycles(session, 1000, operational=False)
                assert time.monotonic() - t0 < 10.0
                # it catches up (the backlog drains through the pty) and runs complete
                # (a loaded machine still misses the odd cycle)
                assert sum(r.complete for r in results[-100:]) >= 80, pause
                assert all(b.index > a.index for a, b in itertools.pairwise(results))
        finally:
            await session.close()


def test_session_catches_up_after_a_long_pause() -> None:
    with fifo_while():
        asyncio.run(asyncio.wait_for(_pause_then_cycle(), 60))


async def _reset_and_clear(tmp_path: Path) -> None:
    ctl, option = control_option(tmp_path)
    with emulator_process(1, realtime=True, extra=option) as url:
        session = await ModuleSession.open(url, boards=range(1, 7))
        try:
            await session.start()
            await _cycles(session, 100, operational=True)
            # now, through the control socket (a reset at a module time once came while
            # the session was still opening on a loaded machine); cycles go on meanwhile
            injected = asyncio.ensure_future(asyncio.to_thread(inject, ctl, "reset=3"))
            rebooted = False
            for _ in range(10000):
                result = (await _cycles(session, 1, operational=True))[0]
                if 3 in result.rebooted:
                    rebooted = True
                    break
            await injected
            assert rebooted and session.boards[3].state is BoardState.PRE_OPERATIONAL
            await session.enter_pre_operational([1, 2, 4, 5, 6])  # the others wait, unfed
            time.sleep(0.3)  # a clear-fault request takes its time: nothing is read
            await session.start()
            results = await _cycles(session, 200, operational=True)
            assert all(v.state is BoardState.OPERATIONAL for v in session.boards.values())
            assert not results[-1].rebooted and not results[-1].faults
            assert sum(3 in r.feedback for r in results) >= 150
        finally:
            await session.close()


def test_board_reset_then_restart_over_a_pty(tmp_path: Path) -> None:
    with fifo_while():
        asyncio.run(asyncio.wait_for(_reset_and_clear(tmp_path), 60))
