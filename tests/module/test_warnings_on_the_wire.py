"""One verdict, two users: a latched warning (SEQUENCE, COMMAND_INVALID) lets the control
loop and calibration run on; a stopping fault (WATCHDOG, MOTOR_STUCK) stops both.

Through the wire on ``emu://`` (lockstep). The warnings are raised by real frames the
firmware judges: a command whose sequence number jumps, one with 3 setpoints for 4 axes.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest

from fo_firmware_host.calibration.session_io import BoardFaulted, SessionIO
from fo_firmware_host.control.controller import AxisController
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.session import CommandBlock, ModuleSession
from protocol import codec
from protocol.ids import Record
from protocol.schema import AxisMode, BoardState, Command, FaultBit

WARNINGS: dict[FaultBit, Record] = {
    FaultBit.SEQUENCE: codec.encode(Command(node=2, seq=123, modes=(AxisMode.OFF,) * 4,
                                            setpoints=(0.0,) * 4)),
    FaultBit.COMMAND_INVALID: codec.encode(Command(node=2, seq=0, modes=(AxisMode.OFF,) * 3,
                                                   setpoints=(0.0,) * 3)),
}


def before_cycle(session: ModuleSession, after: int, action: Callable[[], Awaitable[Any]]
                 ) -> None:
    """Run ``action`` once, before the ``after``-th send that carries commands (the loop
    sends with ``send_commands``, calibration with ``cycle``)."""
    real_cycle, real_send = session.cycle, session.send_commands
    count = 0

    async def due(commands: Any) -> None:
        nonlocal count
        count += bool(commands)
        if count == after:
            await action()

    async def cycle(commands: Any = ()) -> Any:
        commands = list(commands)
        await due(commands)
        return await real_cycle(commands)

    async def send(commands: Any = (), *, sync: bool = True) -> Any:
        if not isinstance(commands, CommandBlock):  # the loop's arrays pass whole
            commands = list(commands)
        await due(commands)
        return await real_send(commands, sync=sync)

    session.cycle = cycle  # type: ignore[method-assign]
    session.send_commands = send  # type: ignore[method-assign]


def inject_once(session: ModuleSession, record: Record, after: int) -> None:
    """Put ``record`` on the wire before the ``after``-th commanding cycle."""
    before_cycle(session, after, lambda: session.link.send([record]))


def starve_once(session: ModuleSession, after: int, cycles: int = 80) -> None:
    """Before the ``after``-th commanding cycle, send nothing for ``cycles`` SYNCs (the
    host went silent: the boards' watchdogs trip)."""
    real = session.cycle

    async def silent() -> None:
        for _ in range(cycles):
            await real(())

    before_cycle(session, after, silent)


async def make_loop() -> ControlLoop:
    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    assert isinstance(session.link, EmuAdapter)
    return ControlLoop(session, AxisController(base_calibration(session.link.module.params)))


@pytest.mark.parametrize("bit", list(WARNINGS))
async def test_a_latched_warning_does_not_stop_the_loop(bit: FaultBit) -> None:
    loop = await make_loop()
    await loop.start()
    inject_once(loop.session, WARNINGS[bit], after=20)
    for _ in range(200):
        tick = await loop.tick()
    assert bit in tick.board_faults[2]  # latched and reported ...
    assert not loop.faulted_boards and not tick.safe  # ... and the module runs on
    assert loop.session.boards[2].state is BoardState.OPERATIONAL
    await loop.session.close()


async def test_a_stopping_fault_stops_the_loop() -> None:
    loop = await make_loop()
    await loop.start()
    starve_once(loop.session, after=20)
    for _ in range(40):
        tick = await loop.tick()
    assert tick.safe and loop.faulted_boards == {1, 2, 3, 4, 5, 6}
    assert FaultBit.WATCHDOG in tick.board_faults[1]
    await loop.session.close()


@pytest.mark.parametrize("bit", list(WARNINGS))
async def test_a_latched_warning_does_not_stop_calibration(bit: FaultBit) -> None:
    io = await SessionIO.open("emu://?seed=3")
    inject_once(io.session, WARNINGS[bit], after=20)
    trace = await io.drive([4], lambda t, row: np.array([0.05]), 0.3)
    assert trace.n_samples >= 290  # ran its whole time
    assert (2, bit.name) in io.warnings
    await io.close()


async def test_a_stopping_fault_stops_calibration() -> None:
    io = await SessionIO.open("emu://?seed=3")
    starve_once(io.session, after=20)
    with pytest.raises(BoardFaulted, match="latched WATCHDOG"):
        await io.drive([4], lambda t, row: np.array([0.05]), 0.3)
    await io.close()
