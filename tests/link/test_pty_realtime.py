"""The session in real time over a pty to a separate `fo emulate` process.

A host that does not read for longer than half the 8-bit SYNC ring (128 ms at 1 kHz:
fits running, a clear-fault waiting for heartbeats) must take the next SYNC as new:
the counter alone would call it older than the last cycle's, dropping every SYNC
and feedback for up to another 128 ms. After a board reset, clear-fault then brings
the board back (issue 19: it did not over a pty). Bounded waits; tolerant of a
loaded machine (SCHED_FIFO asked for, refused gracefully).
"""

from __future__ import annotations

import asyncio
import itertools
import time

from fo_firmware_host.session import ModuleSession, make_off
from protocol.schema import BoardState
from tests.calibration.emulated import emulator_process, realtime_priority


async def _cycles(session: ModuleSession, n: int, operational: bool) -> list:
    out = []
    for _ in range(n):
        cmds = [make_off(b, 4) for b in session.nodes()] if operational else []
        out.append(await session.cycle(cmds))
    return out


async def _pause_then_cycle() -> None:
    realtime_priority(0)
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
                assert all(r.complete for r in results[-100:]), pause
                assert all(b.index > a.index for a, b in itertools.pairwise(results))
        finally:
            await session.close()


def test_sync_after_a_long_pause_is_taken_as_new() -> None:
    asyncio.run(asyncio.wait_for(_pause_then_cycle(), 60))


async def _reset_and_clear() -> None:
    realtime_priority(0)
    with emulator_process(1, "reset=3@1.5", realtime=True) as url:
        session = await ModuleSession.open(url, boards=range(1, 7))
        try:
            await session.start()
            rebooted = False
            for _ in range(4000):  # the reset comes at 1.5 s of module time
                result = (await _cycles(session, 1, operational=True))[0]
                if 3 in result.rebooted:
                    rebooted = True
                    break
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


def test_board_reset_then_restart_over_a_pty() -> None:
    asyncio.run(asyncio.wait_for(_reset_and_clear(), 60))
