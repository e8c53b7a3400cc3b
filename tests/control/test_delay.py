"""The transport-delay schedule (control.delay): the pure law, and the loop under a link delay.

The closed-loop cases run in lockstep on ``emu://`` with the fault grammar's link delay on
every frame (simulated time: no wall-clock assertion).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fo_firmware_host.calibration.file import to_axis_calibration
from fo_firmware_host.control.controller import (
    DEFAULT_GAINS,
    AxisController,
    AxisStatus,
    ControllerConfig,
)
from fo_firmware_host.control.delay import (
    DelayConfig,
    DelaySchedule,
    delay_factor,
    scheduled_gains,
)
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.emulated import base_calibration, calibration_from_truth
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.module import serial_numbers
from hil_mock.truth import truth_json

CFG = DelayConfig()
SAT = int(AxisStatus.SATURATED)


def test_factor_is_one_up_to_the_tuned_delay_then_keeps_kd_times_delay() -> None:
    assert delay_factor(CFG, 0.0) == 1.0
    assert delay_factor(CFG, CFG.tuned_s) == 1.0
    for tau in (0.0008, 0.0015, 0.003):
        f = delay_factor(CFG, tau)
        assert f < 1.0
        assert f * (tau + CFG.hold_s) == pytest.approx(CFG.tuned_s + CFG.hold_s)


def test_scheduled_gains_scale_kd_kp_ki_only() -> None:
    assert scheduled_gains(DEFAULT_GAINS, CFG, 1.0) is DEFAULT_GAINS
    g = scheduled_gains(DEFAULT_GAINS, CFG, 0.25)
    assert g.kd == pytest.approx(4.0 * 0.25)
    assert g.kp == pytest.approx(300.0 * 0.25**CFG.kp_exp)
    assert g.ki == pytest.approx(2000.0 * 0.25**CFG.ki_exp)
    assert (g.tf, g.tt, g.vel_weight) == (DEFAULT_GAINS.tf, DEFAULT_GAINS.tt,
                                          DEFAULT_GAINS.vel_weight)


def test_schedule_changes_once_per_move_and_comes_back() -> None:
    sch = DelaySchedule(replace(CFG, window=10))
    sch.round_trip_s = 0.002
    changes = [sch.observe(0.0002) for _ in range(50)]
    moved = [f for f in changes if f is not None]
    assert moved and moved[0] < 1.0
    assert all(f is None for f in changes[-20:])  # steady delay: no gain churn
    assert sch.delay_s == pytest.approx(0.0022, abs=1e-5)
    sch.round_trip_s = 0.0
    back = [f for f in (sch.observe(0.0002) for _ in range(50)) if f is not None]
    assert back[-1] == 1.0 and sch.factor == 1.0


async def _sine_saturation(delay_s: float, config: ControllerConfig) -> tuple[float, float]:
    """(share of axis-cycles on the tension envelope over 1.5 s of the bench's sine, the
    schedule's factor at the end)."""
    faults = f"&faults=delay={delay_s:g}" if delay_s else ""
    session = await ModuleSession.open(f"emu://?seed=0{faults}", boards=range(1, 7))
    try:
        assert isinstance(session.link, EmuAdapter)
        ctrl = AxisController(base_calibration(session.link.module.params), config)
        loop = ControlLoop(session, ctrl)
        await loop.start()
        w, sat, n = 2 * np.pi * 0.5, 0, 0
        for k in range(2000):
            t = k * 0.001
            tick = await loop.tick(np.full(24, 0.3 * np.sin(w * t)),
                                   np.full(24, 0.3 * w * np.cos(w * t)))
            if k >= 500:
                sat += np.count_nonzero(tick.status & SAT)
                n += 24
        await loop.stop()
        return sat / n, 1.0 if ctrl.delay is None else ctrl.delay.factor
    finally:
        await session.close()


async def test_link_delay_limit_cycle_is_gone_with_the_schedule() -> None:
    """1 ms each way: the fixed law rides the tension envelope, the scheduled one does not;
    without delay the schedule stays out of the way."""
    fixed, _ = await _sine_saturation(0.001, ControllerConfig(delay=None))
    ours, f = await _sine_saturation(0.001, ControllerConfig())
    assert fixed > 0.3
    assert ours < 0.02
    assert 0.15 < f < 0.4  # the round trip (2 ms) was measured, not assumed
    _, f0 = await _sine_saturation(0.0, ControllerConfig())
    assert f0 == 1.0


async def _classic_sine(down_s: float, config: ControllerConfig) -> tuple[float, float]:
    """(largest joint error, deg, of the bench's sine over 2 s after 2 s, true angles;
    the schedule's factor at the end) on classic CAN with every command held ``down_s``
    more on its way down (lockstep)."""
    faults = f"&faults=delay.down={down_s:g}" if down_s else ""
    session = await ModuleSession.open(f"emu://?seed=0&link=classic{faults}",
                                       boards=range(1, 7))
    try:
        assert isinstance(session.link, EmuAdapter)
        module = session.link.module
        cal = to_axis_calibration(calibration_from_truth(truth_json(module.params),
                                                         serial_numbers(0, 6)))
        ctrl = AxisController(cal, config)
        loop = ControlLoop(session, ctrl)
        await loop.start()
        w, worst, t = 2 * np.pi * 0.5, 0.0, 0.0
        while t < 4.0:
            tick = await loop.tick(np.full(24, 0.3 * np.sin(w * t)),
                                   np.full(24, 0.3 * w * np.cos(w * t)))
            t += tick.dt_s
            if t >= 2.0:
                err = module.plant.joint_angle - 0.3 * np.sin(w * t)
                worst = max(worst, float(np.max(np.abs(err))))
        await loop.stop()
        return np.degrees(worst), 1.0 if ctrl.delay is None else ctrl.delay.factor
    finally:
        await session.close()


async def test_classic_law_keeps_its_margin_at_a_longer_delay() -> None:
    """Classic CAN with 2 ms more on the way down (about what slcan adds in real time):
    the classic law's fixed gains and stall push limit-cycle (6..12 deg), the scheduled
    ones follow the measured delay; at classic CAN's own delay the schedule stays off."""
    fixed, _ = await _classic_sine(0.002, replace(ControllerConfig.classic_host(), delay=None))
    ours, f = await _classic_sine(0.002, ControllerConfig.classic_host())
    assert fixed > 4.0
    assert ours < 0.6 * fixed
    assert 0.5 < f < 0.85  # the round trip (+2 ms) was measured, not assumed
    _, f0 = await _classic_sine(0.0, ControllerConfig.classic_host())
    assert f0 == 1.0
