"""The composed controller against a small in-test joint model (not hil_mock)."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.control.axis_model import (
    RAD_PER_COUNT,
    AxisCalibration,
    counts_to_rad,
    current_to_tension,
    rad_to_counts,
)
from fo_firmware_host.control.controller import AxisController, AxisStatus, ControllerConfig
from fo_firmware_host.control.pid import PIDGains
from fo_firmware_host.control.supervision import differential_limit

N = 24
DT = 0.001
GAINS = PIDGains(kp=60.0, ki=300.0, kd=0.6, tf=0.002, tt=0.02, vel_weight=1.0)


class ToyJoint:
    """Rigid joint: inertia, viscous and smoothed Coulomb friction, force in N."""

    def __init__(self) -> None:
        self.q = np.zeros(N)
        self.v = np.zeros(N)

    def step(self, force: np.ndarray) -> None:
        friction = 0.3 * np.tanh(self.v / 0.01) + 0.05 * self.v
        acc = (force - friction) / 0.003
        self.v = self.v + acc * DT
        self.q = self.q + self.v * DT


def _cal() -> AxisCalibration:
    cal = AxisCalibration()
    cal.zero_offset_counts[:] = np.arange(N) * 97 % 1024  # some wrap near 1023/0
    cal.direction[::3] = -1.0
    return cal


def _run(ctrl: AxisController, steps: int, target: np.ndarray, bad_axis: int | None = None):
    plant = ToyJoint()
    cal = ctrl.cal
    errs, tensions, statuses = [], [], []
    for k in range(steps):
        counts = rad_to_counts(plant.q, cal)
        valid = np.ones(N, dtype=bool)
        if bad_axis is not None and k >= steps // 2:
            valid[bad_axis] = False
            counts[bad_axis] = 0  # garbage
        out = ctrl.update(counts, valid, None, target, np.zeros(N), DT)
        plant.step(current_to_tension(out.current_a, cal))
        errs.append(target - plant.q)
        tensions.append(out.tension_n)
        statuses.append(out.status)
    return np.array(errs), np.array(tensions), np.array(statuses)


def test_step_settles_within_one_count_and_tension_within_limits() -> None:
    ctrl = AxisController(_cal(), ControllerConfig(gains=GAINS))
    errs, tensions, _ = _run(ctrl, 1500, np.full(N, 0.2))
    assert np.all(np.abs(errs[-200:]) <= 1.5 * RAD_PER_COUNT)
    limit = differential_limit(ctrl.cal)
    assert np.all(np.abs(tensions) <= limit + 1e-9)
    assert np.any(np.abs(tensions) >= limit - 1e-9)  # the step did hit the envelope


def test_invalid_encoder_faults_its_axis_only() -> None:
    ctrl = AxisController(_cal(), ControllerConfig(gains=GAINS, max_invalid=5))
    errs, tensions, statuses = _run(ctrl, 1500, np.full(N, 0.1), bad_axis=7)
    half = 750
    assert statuses[half, 7] & AxisStatus.FROZEN
    assert not statuses[half + 3, 7] & AxisStatus.FAULTED
    assert statuses[half + 4, 7] & AxisStatus.FAULTED
    assert np.all(tensions[half + 4 :, 7] == 0.0)  # safe: no drive on the faulted axis
    others = np.delete(np.arange(N), 7)
    assert not np.any(statuses[:, others] & (AxisStatus.FAULTED | AxisStatus.FROZEN))
    assert np.all(np.abs(errs[-100:, others]) <= 1.5 * RAD_PER_COUNT)
    ctrl.clear_faults()
    assert not ctrl.gate.faulted.any()


def test_status_reports_long_saturation() -> None:
    ctrl = AxisController(_cal(), ControllerConfig(gains=GAINS, max_saturated_s=0.05))
    counts = rad_to_counts(np.zeros(N), ctrl.cal)
    target = np.zeros(N)
    target[2] = 0.4  # plant never moves: sits on the limit
    status = np.zeros(N, dtype=np.uint8)
    for _ in range(100):
        status = ctrl.update(counts, np.ones(N, bool), None, target, np.zeros(N), DT).status
    assert status[2] & AxisStatus.SATURATED_LONG
    assert status[3] == AxisStatus.OK


def test_plain_config_keeps_gains_and_drops_compensation() -> None:
    plain = ControllerConfig.plain(GAINS)
    assert plain.gains.kp == GAINS.kp and plain.gains.vel_weight == 0.0
    assert plain.friction_scale == 0.0 and plain.inertia_scale == 0.0


def test_classic_law_pushes_a_stalled_axis_past_friction_and_serial_does_not() -> None:
    cal = _cal()
    cal.coulomb_pos_n[:] = cal.coulomb_neg_n[:] = 2.0
    target = np.zeros(N)
    target[:12] = 8 * RAD_PER_COUNT  # 8 counts short (kp 30: 1.5 N, under the 2 N)
    target[12:] = -8 * RAD_PER_COUNT
    counts = rad_to_counts(np.zeros(N), cal)
    zero = np.zeros(N)

    def first_tension(cfg: ControllerConfig, setpoint_vel: np.ndarray = zero) -> np.ndarray:
        ctrl = AxisController(cal, cfg)
        return ctrl.update(counts, np.ones(N, bool), zero, target, setpoint_vel, 0.003).tension_n

    assert ControllerConfig().stall_scale == 0.0  # serial / FD law unchanged
    classic = ControllerConfig.classic_host()
    pushed = first_tension(classic)
    np.testing.assert_allclose(pushed, 1.5 * 2.0 * np.sign(target), rtol=1e-6)
    no_push = first_tension(ControllerConfig(gains=classic.gains, backlash=classic.backlash))
    assert np.all(np.abs(no_push) < 1.6)
    # a moving setpoint: the velocity feed-forward's job (and the D term's), no push
    moving = first_tension(classic, np.full(N, 0.1) * np.sign(target))
    ff = 2.0 * np.tanh(0.1 / classic.friction_v_smooth) + float(classic.gains.kd) * 0.1
    np.testing.assert_allclose(moving - no_push, np.sign(target) * ff, rtol=1e-6)


def test_classic_stall_push_tops_up_the_scheduled_p_term_not_the_base_one() -> None:
    """Past the tuned delay the schedule lowers kp (30 -> 30 f**0.8) and the push's
    target (1.5 Fc -> 1.5 f Fc): the push tops the P term in force up to that target.
    Against the base kp (1.5 N at 8 counts) it would add nothing and leave the axis
    ~0.6 N short of it."""
    cal = _cal()
    cal.coulomb_pos_n[:] = cal.coulomb_neg_n[:] = 2.0
    target = np.zeros(N)
    target[:12] = 8 * RAD_PER_COUNT
    target[12:] = -8 * RAD_PER_COUNT
    zero = np.zeros(N)
    ctrl = AxisController(cal, ControllerConfig.classic_host())
    assert ctrl.delay is not None
    dc = ctrl.delay.cfg
    ctrl.delay.round_trip_s = 0.002
    ctrl.observe_delay(2 * (dc.tuned_s + dc.hold_s) - dc.hold_s - 0.002)  # f = 1/2
    f = ctrl.delay.factor
    assert f == pytest.approx(0.5)
    out = ctrl.update(rad_to_counts(zero, cal), np.ones(N, bool), zero, target, zero, 0.003)
    np.testing.assert_allclose(out.tension_n, 1.5 * f * 2.0 * np.sign(target), rtol=1e-6)


def test_angle_of_gives_counts_to_rad_bits() -> None:
    """The count table's lookup (the safe cycle's, the numpy law's) is counts_to_rad on
    every count an AS5040 word holds; float stand-ins are computed."""
    cal = AxisCalibration()
    cal.zero_offset_counts[:] = np.linspace(3.0, 1000.3, cal.zero_offset_counts.size)
    cal.direction[::3] = -1.0
    ctrl = AxisController(cal)
    every = (np.arange(1024)[:, None] + np.arange(24)[None, :] * 37) % 1024
    for counts in (*every, every[5].astype(np.float64) + 0.25):
        assert ctrl.angle_of(counts).tobytes() == counts_to_rad(counts, ctrl.cal).tobytes()
