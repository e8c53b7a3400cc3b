"""The breakaway ramp (control.breakaway): pure state machine, driven cycle by cycle."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.control.axis_model import RAD_PER_COUNT, AxisCalibration
from fo_firmware_host.control.breakaway import BreakawayConfig, BreakawayRamp
from fo_firmware_host.control.controller import AxisController, ControllerConfig

N = 24
DT = 0.003
FC = 2.0
CFG = BreakawayConfig()
ZERO = np.zeros(N)
NONE = np.zeros(N, dtype=bool)


def _cal() -> AxisCalibration:
    cal = AxisCalibration()
    cal.coulomb_pos_n[:] = FC
    cal.coulomb_neg_n[:] = FC
    return cal


def _signed(counts: float) -> np.ndarray:
    """Half the axes short by ``counts`` above their setpoint, half below."""
    e = np.full(N, counts * RAD_PER_COUNT)
    e[N // 2:] *= -1.0
    return e


def _run(ramp: BreakawayRamp, error: np.ndarray, cycles: int, velocity: np.ndarray = ZERO,
         setpoint_vel: np.ndarray = ZERO, frozen: np.ndarray = NONE) -> list[np.ndarray]:
    cal = _cal()
    return [ramp.update(error, velocity, ZERO, setpoint_vel, frozen, cal, DT).copy()
            for _ in range(cycles)]


def test_a_stalled_axis_gets_a_push_that_climbs_to_the_cap_towards_its_error() -> None:
    e = _signed(3.0)
    pushes = np.array(_run(BreakawayRamp(N, CFG), e, 40))
    mag = pushes * np.sign(e)
    first = np.argmax(mag[:, 0] > 0.0)
    assert first * DT >= CFG.t_quiet - 1e-9  # waits for the stall, then starts at once
    np.testing.assert_allclose(mag[first], CFG.start * FC)
    steps = np.diff(mag[first:, 0])
    assert np.all(steps >= -1e-12)
    np.testing.assert_allclose(steps[0], CFG.rate * FC * DT)
    np.testing.assert_allclose(mag[-1], CFG.cap * FC)


def test_no_push_grows_while_the_joint_slides_towards_its_setpoint() -> None:
    e = _signed(3.0)
    ramp = BreakawayRamp(N, CFG)
    before = _run(ramp, e, 5)[-1]
    sliding = 2.0 * CFG.v_move * np.sign(e)  # 8 ms ahead: still 3 counts - 2.3 counts out
    after = _run(ramp, e, 5, velocity=sliding)[-1]
    assert np.all(np.abs(before) > 0.0)
    np.testing.assert_allclose(after, before)


def test_inside_the_band_it_never_pushes_and_the_pid_sees_the_averaged_angle() -> None:
    # a joint resting 0.7 count short: its reading flickers between 0.2 and 1.2 counts
    ramp = BreakawayRamp(N, CFG)
    cal = _cal()
    setpoint = np.full(N, 0.1)
    for k in range(200):
        e = _signed(1.2 if k % 2 else 0.2)
        push = ramp.update(e, ZERO, ZERO, ZERO, NONE, cal, DT)
        assert not np.any(push)
    assert np.all(ramp.hold)
    seen = setpoint - ramp.loop_angle(setpoint - e, setpoint)
    np.testing.assert_allclose(np.abs(seen), 0.7 * RAD_PER_COUNT, atol=0.15 * RAD_PER_COUNT)
    moving = BreakawayRamp(N, CFG)
    moving.update(e, ZERO, ZERO, np.full(N, 0.1), NONE, cal, DT)
    assert not np.any(moving.hold)  # a moving setpoint: the raw angle
    np.testing.assert_array_equal(moving.loop_angle(setpoint - e, setpoint), setpoint - e)


def test_the_push_is_released_when_the_setpoint_moves_or_the_reading_crosses_it() -> None:
    e = _signed(3.0)
    for release in ({"setpoint_vel": np.full(N, 0.1)}, {}):
        ramp = BreakawayRamp(N, CFG)
        built = _run(ramp, e, 10)[-1]
        err = e if release else -0.5 * e  # crossed over: the reading is past the setpoint
        left = _run(ramp, err, 10, **release)[-1]
        assert np.all(np.abs(built) > FC)
        assert np.all(np.abs(left) < 0.01 * np.abs(built))


def test_frozen_axes_keep_their_push() -> None:
    e = _signed(3.0)
    ramp = BreakawayRamp(N, CFG)
    built = _run(ramp, e, 6)[-1]
    frozen = np.zeros(N, dtype=bool)
    frozen[::2] = True
    after = _run(ramp, e, 4, frozen=frozen)[-1]
    np.testing.assert_allclose(after[frozen], built[frozen])
    assert np.all(np.abs(after[~frozen]) > np.abs(built[~frozen]))


def test_only_the_classic_law_runs_it() -> None:
    assert ControllerConfig().breakaway is None  # serial / FD law unchanged
    assert AxisController(_cal(), ControllerConfig()).breakaway is None
    assert AxisController(_cal(), ControllerConfig.classic_host()).breakaway is not None
