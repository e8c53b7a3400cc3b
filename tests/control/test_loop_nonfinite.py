"""A NaN or infinite current never reaches the wire: the loop goes safe and names the axes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from fo_firmware_host.control.controller import AxisController
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.session import ModuleSession
from tests.control.test_closed_loop import emulated


async def test_nonfinite_current_stops_safely_naming_the_axis() -> None:
    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    try:
        cal = base_calibration(emulated(session).params)
        gear = cal.gear_ratio.copy()
        gear[5] = 0.0  # what a bad file did: current = tension / 0
        with np.errstate(divide="ignore", invalid="ignore"):  # 1 / 0, then 0 * inf: axis 5
            loop = ControlLoop(session, AxisController(replace(cal, gear_ratio=gear)))
            await loop.start()
            ticks = [await loop.tick(np.full(24, 0.05)) for _ in range(20)]
        assert loop.safe and list(loop.nonfinite_axes) == [5]
        assert all(np.isfinite(t.current_a).all() for t in ticks)
        assert not ticks[-1].current_a.any()  # every motor off
        assert np.abs(emulated(session).plant.current).max() < 0.01  # A: the drive is off
    finally:
        await session.close()
