"""bench/control.py ``--board-delay``: board n's commands land where the schedule puts
them after the SYNC they answer (a bus's per-board delay, on the serial link), and every
run through the wire reports where each board's commands landed. Lockstep, bounded."""

from __future__ import annotations

import numpy as np
import pytest

import bench.control as bc
from fo_firmware_host.control.controller import AxisController, ControllerConfig
from fo_firmware_host.emulated import base_calibration
from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.plant_params import load_plant
from protocol import bus_timing

#: early per-board commands on a node-major bus (docs/control.md, "The bus schedule's delay")
SCHEDULE_S = (0.445e-3, 0.85e-3, 1.255e-3, 1.66e-3, 2.065e-3, 2.47e-3)


async def _landing(monkeypatch: pytest.MonkeyPatch, delays: tuple[float, ...] | None,
                   link: str = "serial") -> list[float]:
    monkeypatch.setattr(bc, "SYNC_HZ", 1000.0 / 3.0)
    monkeypatch.setattr(bc, "LINK", link)
    monkeypatch.setattr(bc, "BOARD_DELAY_S", delays)
    cal = base_calibration(load_plant(seed=0))
    loop = await bc.WireLoop.open(0, AxisController(cal, ControllerConfig.classic_host()))
    try:
        await loop.run(bc.sine_ref, 0.3)
    finally:
        await loop.close()
    landed: list[float] = loop.envelope["command_landing_ms_by_board"]
    return landed


async def test_each_boards_commands_land_on_the_schedule(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    bridge = await _landing(monkeypatch, None)
    assert len(bridge) == 6 and all(0.1 < ms < 0.5 for ms in bridge), bridge  # the bridge's own
    assert bridge == sorted(bridge)  # one after the other, board 1 first
    held = await _landing(monkeypatch, SCHEDULE_S)
    np.testing.assert_allclose(held, np.array(SCHEDULE_S) * 1e3, atol=0.002)


async def test_classic_can_lands_board_n_after_13_plus_n_frames(monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    """The schedule docs/link.md states: every feedback frame and the cycle's current frame
    win arbitration over the commands, which then go one by one (40 us of firmware first)."""
    frame_ms = bus_timing.classic_time_s(8, 1e6) * 1e3
    landed = await _landing(monkeypatch, None, "classic")
    want = [ModuleConfig.firmware_latency_s * 1e3 + (13 + n) * frame_ms for n in range(1, 7)]
    np.testing.assert_allclose(landed, want, atol=0.002)


def test_the_hold_is_for_the_serial_link_only() -> None:
    module = MotorModule(ModuleConfig(link=LinkKind.CLASSIC))
    with pytest.raises(ValueError, match="serial"):
        bc.hold_commands(module, SCHEDULE_S)
