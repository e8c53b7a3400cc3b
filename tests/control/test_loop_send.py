"""The loop sends a tick's commands inside the tick: the caller's work between ticks
(telemetry, API, live shape) never adds to the host latency; an e-stop between two ticks
is on the wire before the next tick waits for its SYNC."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from fo_firmware_host.control.controller import AxisController
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.link.cframing import command_framer
from fo_firmware_host.module.values import CommandSeqs
from fo_firmware_host.session import CommandBlock, ModuleSession
from protocol.schema import AxisMode
from tests.control.test_closed_loop import emulated


async def test_each_tick_sends_its_commands_after_its_feedback_before_returning() -> None:
    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    try:
        loop = ControlLoop(session, AxisController(base_calibration(emulated(session).params)))
        await loop.start()
        events: list[str] = []
        feedback, send = session.next_feedback, session.send_commands

        async def logged_feedback():  # type: ignore[no-untyped-def]
            events.append("feedback")
            return await feedback()

        async def logged_send(commands=(), *, sync=True):  # type: ignore[no-untyped-def]
            events.append("send")
            return await send(commands, sync=sync)

        session.next_feedback = logged_feedback  # type: ignore[method-assign]
        session.send_commands = logged_send  # type: ignore[method-assign]
        for _ in range(10):
            events.clear()
            tick = await loop.tick(np.full(24, 0.02))
            # what the caller does next (telemetry, API, live shape) is after the send
            assert events == ["feedback", "send"]
            assert tick.latency_s is not None
            assert tick.latency_s == session.stats.feedback_to_command.samples()[-1]
        # both built straight from their values: every field there, in its place
        assert len(tick) == len(type(tick)._fields) and tick.degradations == 0
        result = await session.next_feedback()
        assert len(result) == len(type(result)._fields) and result.index > 0
    finally:
        await session.close()


def _recording_sends(session: ModuleSession) -> list[Any]:
    """What the loop hands ``session.send_commands`` from now on (still sent)."""
    sent: list[Any] = []
    orig = session.send_commands

    async def send(commands: Any = (), *, sync: bool = True) -> Any:
        sent.append(commands)
        return await orig(commands, sync=sync)

    session.send_commands = send  # type: ignore[method-assign]
    return sent


async def test_a_steady_tick_sends_the_laws_arrays_whole() -> None:
    """Every board takes commands: the tick's currents and OFF mask go to the session as
    one CommandBlock (no tuple per board), the currents the tick reports."""
    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    try:
        loop = ControlLoop(session, AxisController(base_calibration(emulated(session).params)))
        await loop.start()
        sent = _recording_sends(session)
        for _ in range(5):
            tick = await loop.tick(np.full(24, 0.05))
            block = sent.pop()
            assert isinstance(block, CommandBlock) and block.nodes == (1, 2, 3, 4, 5, 6)
            np.testing.assert_array_equal(block.setpoints, tick.current_a)
            assert block.off is None and np.count_nonzero(tick.current_a) == 24
    finally:
        await session.close()


async def test_a_safe_tick_sends_the_off_commands_as_one_block() -> None:
    """In the safe state with every board taking commands, a tick sends one CommandBlock:
    its tuples (made once) are the safe commands, the ones its arrays make, and a link
    frames the same bytes from its arrays as from those tuples."""
    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    try:
        loop = ControlLoop(session, AxisController(base_calibration(emulated(session).params)))
        await loop.start()
        loop.enter_safe()
        sent = _recording_sends(session)
        for _ in range(3):
            tick = await loop.tick()
            assert tick.safe
        block = sent[-1]
        assert isinstance(block, CommandBlock) and block.made is not None
        assert block.commands() == loop.safe_commands() == replace(block, made=None).commands()
        framer = command_framer()
        if framer is not None:
            seqs, again = CommandSeqs(), CommandSeqs()
            seqs.update({n: 7 for n in block.nodes})
            again.update(seqs)
            by_arrays = framer.frame(replace(block, made=None), seqs, 3)
            assert by_arrays is not None and by_arrays == framer.frame(block.commands(), again, 3)
    finally:
        await session.close()


async def test_estop_between_ticks_goes_out_before_the_next_sync() -> None:
    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    try:
        loop = ControlLoop(session, AxisController(base_calibration(emulated(session).params)))
        await loop.start()
        for _ in range(5):
            await loop.tick(np.full(24, 0.05))
        sent: list[tuple[int, bool]] = []  # (SYNCs seen so far, every motor OFF)
        orig = session.send_commands

        async def send(commands=(), *, sync=True):  # type: ignore[no-untyped-def]
            cmds = commands.commands() if isinstance(commands, CommandBlock) else list(commands)
            sent.append((session.stats.cycles,
                         all(m is AxisMode.OFF for c in cmds for m in c.modes)))
            return await orig(cmds, sync=sync)

        session.send_commands = send  # type: ignore[method-assign]
        cycles_at_estop = session.stats.cycles
        loop.enter_safe()
        await loop.tick(np.full(24, 0.05))
        assert sent[0] == (cycles_at_estop, True)  # OFF, before this tick's SYNC
        assert all(off for _, off in sent)
    finally:
        await session.close()


async def test_host_as_the_clock_sends_one_sync_per_tick_estop_included() -> None:
    session = await ModuleSession.open("emu://?seed=1&sync_hz=0", boards=range(1, 7))
    try:
        assert session.host_sync
        loop = ControlLoop(session, AxisController(base_calibration(emulated(session).params)))
        await loop.start()
        first = session.core.host_counter
        dts = set()
        for i in range(20):
            if i == 10:
                loop.enter_safe()  # its extra send carries no SYNC
            tick = await loop.tick(np.full(24, 0.02))
            assert not tick.missing_boards
            dts.add(tick.dt_s)
        assert (session.core.host_counter - first) % 256 == 20
        assert len(dts) == 1  # one SYNC period per tick: no SYNC skipped or sent twice
        assert tick.safe
    finally:
        await session.close()
