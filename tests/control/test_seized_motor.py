"""A seized motor is found by the host, named, and stops the module (emu:// lockstep).

The emulated board's own stuck detection needs more current than the host commands
(docs/control.md, "Seized motor"), so these runs show the host's detector alone.
"""

from __future__ import annotations

import numpy as np

from bench.control import sine_ref
from fo_firmware_host.control.controller import AxisController, AxisStatus
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.module import MotorModule

STUCK = int(AxisStatus.STUCK)


async def _loop(url: str) -> tuple[ControlLoop, MotorModule]:
    session = await ModuleSession.open(url, boards=range(1, 7))
    assert isinstance(session.link, EmuAdapter)
    module = session.link.module
    loop = ControlLoop(session, AxisController(base_calibration(module.params)))
    await loop.start()
    return loop, module


async def _play(loop: ControlLoop, seconds: float, scale: float = 1.0) -> list[int]:
    """The sine on every axis; returns the cycles at which the loop was safe."""
    t0, safe = loop.session.link.now(), []
    tau = 0.0
    for _ in range(round(seconds * 1000)):
        r, v = sine_ref(tau)
        tick = await loop.tick(scale * r, scale * v)
        tau = tick.t - t0
        if tick.safe:
            safe.append(tick.cycle)
    return safe


async def test_seized_motor_is_named_and_stops_the_module() -> None:
    loop, module = await _loop("emu://?seed=1&faults=stuck=7@1.0")
    try:
        t_fault = module.t + 1.0
        safe = await _play(loop, 1.6)
        assert safe, "the seized motor went unreported"
        first = module.t - (len(safe) - 1) * 0.001  # when the module went safe
        assert t_fault < first < t_fault + 0.4, (t_fault, first)
        assert loop.fault is not None and loop.fault.startswith("axis 7 (board 2 axis 3)")
        stuck = np.flatnonzero(loop.controller.stuck.stuck)
        assert stuck.tolist() == [7]
        assert not any(b.drive.any() for b in module.boards)  # every motor off on the wire
        await loop.clear_faults()  # latched until cleared; cleared, the motor still seized
        assert loop.fault is None and not loop.controller.stuck.stuck.any()
    finally:
        await loop.session.close()


async def test_a_free_module_is_never_reported() -> None:
    """Tracking, a step and a joint held hard by hand: the motors follow, no STUCK."""
    loop, module = await _loop("emu://?seed=1")
    try:
        assert not await _play(loop, 1.5)
        target = np.full(24, 0.2)  # a raw step: the command saturates, the motors move
        for _ in range(400):
            tick = await loop.tick(target)
            assert not tick.safe
        torque = np.zeros(24)
        torque[7] = 0.2  # N m on the joint: more than the motor can push at 5 N
        module.plant.set_external_torque(torque)
        for _ in range(600):
            tick = await loop.tick(np.zeros(24))
            assert not tick.safe and not tick.status[7] & STUCK
        assert loop.fault is None and not loop.controller.stuck.stuck.any()
    finally:
        await loop.session.close()
