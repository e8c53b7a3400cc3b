"""SessionIO: the procedure's ModuleIO over a live ModuleSession on ``emu://`` (lockstep)."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from fo_firmware_host.calibration.config import Row
from fo_firmware_host.calibration.session_io import (
    BoardFaulted,
    CalibrationAborted,
    FeedbackMissing,
    SessionIO,
)
from protocol.schema import AxisMode


def run(coro: Any) -> Any:
    return asyncio.run(coro)


async def _open(url: str, **kw: Any) -> SessionIO:
    return await SessionIO.open(url, **kw)


def test_drive_one_law_call_per_sync_and_stop_on_the_wire() -> None:
    async def go() -> None:
        io = await _open("emu://?seed=3", board_current_limit_a=0.5)
        sent: list[list[Any]] = []
        real = io.session.send_commands

        async def spy(cmds: Any = ()) -> Any:
            cmds = list(cmds)
            sent.append(cmds)
            return await real(cmds)

        io.session.send_commands = spy  # type: ignore[method-assign,assignment]
        calls: list[float] = []

        def law(t: float, row: Row) -> np.ndarray | None:
            calls.append(t)
            assert row.motor_counts.dtype == np.int64
            return np.array([0.05]) if len(calls) < 50 else None

        trace = await io.drive([2], law, 1.0)
        assert len(calls) == 50 and trace.n_samples == 49
        assert np.allclose(np.diff(trace.t), io.dt)
        assert np.all(trace.command_a[:, 2] == 0.05) and np.all(trace.command_a[:, 3] == 0)
        # stop_all put off-commands for every board on the wire at once
        assert sent and all(c.modes == (AxisMode.OFF,) * 4 for c in sent[-1])
        assert {c.node for c in sent[-1]} == set(io.nodes)
        assert io.stats.syncs >= 50
        rest = await io.read_samples(30)
        assert rest.n_samples == 30 and not rest.command_a.any()
        lim = await io.session.read_param(1, "current_limit_a", 0)
        assert lim == pytest.approx(0.5, abs=1e-3)
        await io.close()

    run(go())


def test_abort_stops_every_motor_and_names_it() -> None:
    async def go() -> None:
        io = await _open("emu://?seed=3")
        stops0 = io.stats.stops

        def law(t: float, row: Row) -> np.ndarray:
            if t > 0.02:
                io.abort.request("interrupted (SIGINT)")
            return np.array([0.1])

        with pytest.raises(CalibrationAborted, match=r"interrupted .SIGINT.: every motor stopped"):
            await io.drive([0], law, 1.0)
        assert io.stats.stops > stops0
        module = io.session.link.module  # type: ignore[attr-defined]
        # the off-commands reached the boards: nothing is driven
        await io.session.cycle()
        assert not np.any(np.concatenate([b.currents_out() for b in module.boards]))
        await io.close()

    run(go())


def test_board_faults_and_silence_are_named_errors() -> None:
    async def go(url: str, exc: type[Exception], match: str, stuck: bool = False) -> None:
        io = await _open(url, board_current_limit_a=0.1 if stuck else None)
        if stuck:
            await io.session.write_param(1, "stuck_timeout_ms", 50, 0)
        with pytest.raises(exc, match=match):
            await io.drive([0], lambda t, row: np.array([0.1]), 1.0)
        assert io.stats.stops >= 1
        await io.close()

    run(go("emu://?seed=3&faults=stuck=0@0", BoardFaulted, "board 1 .*latched MOTOR_STUCK",
           stuck=True))
    # commands held 80 ms on their way down: a watchdog, with how late the board saw them
    # and how long the host itself went between cycles (here none: the link was late)
    run(go("emu://?seed=3&faults=delay.down=0.08@0.3", BoardFaulted,
           r"latched WATCHDOG \(WATCHDOG \(detail 5\d\); the host's longest gap "
           r"between SYNC cycles \d+\.\d ms\)"))
    # a rebooting board first falls silent: missing feedback, named, before its BootUp
    run(go("emu://?seed=3&faults=reset=2@0.4", FeedbackMissing, "board 2: no feedback"))
    run(go("emu://?seed=3&faults=silence=3@0.4-0.6", FeedbackMissing,
           "board 3: no feedback for 4 SYNCs"))


def test_classic_can_runs_the_law_every_sync_currents_held() -> None:
    async def go() -> None:
        io = await _open("emu://?seed=3&link=classic&sync_hz=50")
        assert io.classic and io.slow_divider == 8
        assert io.dt == pytest.approx(1 / 50, rel=0.01)
        calls: list[Row] = []

        def law(t: float, row: Row) -> np.ndarray:
            calls.append(row)
            return np.array([0.0])

        trace = await io.drive([0], law, 0.4)
        assert 18 <= len(calls) <= 21
        assert np.allclose(np.diff(trace.t), io.dt, rtol=0.05)
        held = np.diff(trace.current_a[:, 0]) == 0.0  # board 1's currents: every 8th SYNC
        assert held.sum() >= 0.75 * len(held) - 1
        rest = await io.read_samples(16)  # at rest: every SYNC
        assert rest.n_samples == 16
        await io.close()

    run(go())
