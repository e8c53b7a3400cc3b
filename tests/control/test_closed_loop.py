"""Closed loop through the wire: ControlLoop -> ModuleSession -> emu:// (lockstep) -> firmware.

Everything runs in simulated time (the emulated module only advances while the
host waits), so no assertion depends on the wall clock and every wait is a
bounded number of SYNC cycles. Ground truth comes from the emulated plant.
"""

from __future__ import annotations

from collections.abc import AsyncIterator

import numpy as np
import pytest

from fo_firmware_host.control.axis_model import RAD_PER_COUNT
from fo_firmware_host.control.controller import AxisController, AxisStatus
from fo_firmware_host.control.loop import ControlLoop, LoopTick
from fo_firmware_host.control.supervision import differential_limit
from fo_firmware_host.control.trajectory import SyncTrapezoid
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.module import MotorModule
from protocol.schema import AxisMode, BoardState, FaultBit

N = 24
FAULTED, OFF, STALE = int(AxisStatus.FAULTED), int(AxisStatus.OFF), int(AxisStatus.STALE)


def emulated(session: ModuleSession) -> MotorModule:
    assert isinstance(session.link, EmuAdapter)
    return session.link.module


async def make_loop(url: str = "emu://?seed=1", **kw: int) -> ControlLoop:
    session = await ModuleSession.open(url, boards=range(1, 7))
    cal = base_calibration(emulated(session).params)
    return ControlLoop(session, AxisController(cal), **kw)


@pytest.fixture
async def loop() -> AsyncIterator[ControlLoop]:
    lp = await make_loop()
    yield lp
    await lp.session.close()


async def run(lp: ControlLoop, cycles: int, setpoint: np.ndarray | None = None) -> list[LoopTick]:
    return [await lp.tick(setpoint) for _ in range(cycles)]


def board_axes(node: int) -> slice:
    return slice(4 * (node - 1), 4 * node)


async def test_start_is_bumpless(loop: ControlLoop) -> None:
    await loop.start()
    assert np.array_equal(loop.setpoint_rad, loop.measured_rad)
    assert np.abs(loop.measured_rad - emulated(loop.session).plant.joint_angle).max() \
        <= RAD_PER_COUNT
    ticks = await run(loop, 200)  # hold: the joints must not move off their start
    assert np.abs(ticks[-1].measured_rad - ticks[0].setpoint_rad).max() <= 2 * RAD_PER_COUNT
    assert all(not t.late and not t.missing_boards and not t.status.any() for t in ticks)


async def test_step_settles_command_in_envelope(loop: ControlLoop) -> None:
    plant = emulated(loop.session).plant
    cal = loop.controller.cal
    limit = differential_limit(cal)
    await loop.start()
    target = np.full(N, 0.2)
    worst_cmd, hi_cable = -np.inf, 0.0
    for _ in range(800):
        tick = await loop.tick(target)  # a raw step: the command saturates at first
        worst_cmd = max(worst_cmd, float(np.max(np.abs(tick.tension_n) - limit)))
        hi_cable = max(hi_cable, float(np.max(plant.cable_tensions())))
    assert worst_cmd <= 1e-9  # the command never leaves the envelope
    assert hi_cable <= float(cal.tension_max_n.min())
    err = np.abs(plant.joint_angle - 0.2)
    assert err.max() <= 1.5 * RAD_PER_COUNT, np.round(err / RAD_PER_COUNT, 2)
    assert not (tick.status & FAULTED).any()
    assert loop.stats.cycles == 800 and loop.stats.late == 0 and loop.stats.stale == 0


async def test_cable_tensions_stay_in_limits_along_trajectories(loop: ControlLoop) -> None:
    """Ground truth: both cables of every loop stay in [floor, max] while moving.

    Fed through the trajectory generator (as the daemon does). A raw setpoint step
    saturates the command from one bound to the other and the motor's inertia then
    slackens a cable for a few ms (measured: ~6 cycles at 0 N on a 0.2 rad step);
    the command itself never leaves the envelope (test above).
    """
    plant = emulated(loop.session).plant
    cal = loop.controller.cal
    await loop.start()
    traj = SyncTrapezoid(2.0, 20.0, loop.measured_rad, limit=cal.joint_limit_rad)
    rng = np.random.default_rng(5)
    lo_cable, hi_cable, k = np.inf, 0.0, 0
    for _ in range(4):
        T = traj.move_to(rng.uniform(-0.35, 0.35, N), k * 0.001)
        for _ in range(round(T / 0.001) + 100):
            r, v, a = traj.sample(k * 0.001)
            await loop.tick(r, v, a)
            k += 1
            ta, tb = plant.cable_tensions()
            lo_cable = min(lo_cable, float(min(ta.min(), tb.min())))
            hi_cable = max(hi_cable, float(max(ta.max(), tb.max())))
    assert lo_cable >= float(cal.tension_floor_n.max()), lo_cable
    assert hi_cable <= float(cal.tension_max_n.min()), hi_cable
    assert np.abs(plant.joint_angle - traj.target).max() <= 2 * RAD_PER_COUNT


async def test_invalid_encoder_faults_that_axis_only(loop: ControlLoop) -> None:
    module = emulated(loop.session)
    await loop.start()
    await run(loop, 50)
    module.plant.magnet_loss(axes=[5])
    target = np.full(N, 0.1)
    ticks = await run(loop, 600, target)
    first = next(i for i, t in enumerate(ticks) if t.status[5] & FAULTED)
    assert first <= loop.controller.config.max_invalid + 1  # a few cycles, not many
    assert all(t.status[5] & AxisStatus.FROZEN for t in ticks[:first])
    last = ticks[-1]
    assert not last.valid[5] and last.current_a[5] == 0.0
    others = np.arange(N) != 5
    assert not (last.status[others] & (FAULTED | OFF)).any() and not last.safe
    # the board drives the faulted axis off, its neighbours on
    board = module.board(2)
    assert board.modes[1] == int(AxisMode.OFF) and board.drive[1] == 0.0
    assert all(board.modes[a] == int(AxisMode.CURRENT) for a in (0, 2, 3))
    # the firmware's own warning is reported, and stops nothing
    assert FaultBit.ENCODER_INVALID in last.board_faults.get(2, frozenset())
    assert loop.session.boards[2].state is BoardState.OPERATIONAL
    err = np.abs(module.plant.joint_angle - 0.1)[others]
    assert err.max() <= 1.5 * RAD_PER_COUNT


async def test_silent_board_drops_module_to_safe_state(loop: ControlLoop) -> None:
    module = emulated(loop.session)
    await loop.start()
    await run(loop, 50, np.full(N, 0.05))
    module.board(3).power_off()
    ticks = await run(loop, loop.max_stale_cycles + 1)
    for t in ticks[:-1]:  # reuse the last sample: board 3 stale, still driven
        assert t.missing_boards == {3} and not t.safe
        assert (t.status[board_axes(3)] & STALE).all()
        assert not (t.status & (FAULTED | OFF)).any()
    safe = ticks[-1]  # one more: board 3 faulted, the module safe
    assert safe.safe and (safe.status & OFF).all() and not safe.current_a.any()
    assert (safe.status[board_axes(3)] & FAULTED).all()
    assert not (np.delete(safe.status, np.r_[board_axes(3)]) & FAULTED).any()
    assert loop.faulted_boards == {3} and loop.stats.safe_entries == 1
    ticks = await run(loop, 100)  # OFF commands keep the healthy boards' watchdogs fed
    for node in (1, 2, 4, 5, 6):
        board = module.board(node)
        assert board.state is BoardState.OPERATIONAL and not board.fault_word
        assert set(board.modes) == {int(AxisMode.OFF)} and not board.drive.any()
    assert all(t.safe for t in ticks)
    # the board comes back (reboots); clearing restarts it, the loop holds where it is
    module.board(3).power_on(module.t)
    await run(loop, 60)
    assert loop.session.boards[3].state is BoardState.PRE_OPERATIONAL
    await loop.clear_faults()
    held = loop.setpoint_rad.copy()
    ticks = await run(loop, 300)
    assert not ticks[-1].safe and not ticks[-1].status.any()
    assert np.abs(module.plant.joint_angle - held).max() <= 2 * RAD_PER_COUNT


async def test_host_that_stops_ticking_trips_the_watchdog(loop: ControlLoop) -> None:
    module = emulated(loop.session)
    await loop.start()
    await run(loop, 50, np.full(N, 0.05))
    # the host keeps listening but stops commanding (a stalled control task)
    for _ in range(80):
        await loop.session.next_feedback()
    assert all(b.state is BoardState.FAULT for b in module.boards)
    assert all(b.fault_word >> int(FaultBit.WATCHDOG) & 1 for b in module.boards)
    assert not any(b.drive.any() for b in module.boards)  # the boards dropped the motors
    tick = await loop.tick()
    assert tick.safe and loop.faulted_boards == set(range(1, 7))
    assert all(FaultBit.WATCHDOG in tick.board_faults[n] for n in range(1, 7))
    ticks = await run(loop, 20)  # latched until asked
    assert all(t.safe for t in ticks) and all(b.state is BoardState.FAULT for b in module.boards)
    await loop.clear_faults()
    ticks = await run(loop, 100)
    assert not ticks[-1].safe and not ticks[-1].board_faults
    assert all(b.state is BoardState.OPERATIONAL for b in module.boards)


async def test_stop_turns_motors_off_then_stops_boards(loop: ControlLoop) -> None:
    module = emulated(loop.session)
    await loop.start()
    await run(loop, 100, np.full(N, 0.1))
    assert module.plant.current.any()
    await loop.stop()
    module.advance(module.t + 0.005)  # lockstep: the frames reach the boards as time moves
    assert not any(b.drive.any() for b in module.boards)
    assert all(b.state is BoardState.STOPPED for b in module.boards)
    assert not any(b.drive.any() for b in module.boards)
