"""The pure cores: torque estimator, admittance, renderer (no emulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fo_firmware_host.compliance.admittance import Admittance, ObjectSpec
from fo_firmware_host.compliance.estimator import JOINT_RADIUS_M, TorqueEstimator
from fo_firmware_host.compliance.render import CompliantRenderer
from fo_firmware_host.compliance.statics import NodeStatics
from fo_firmware_host.compliance.tare import RestTare, TareConfig
from fo_firmware_host.control.axis_model import AxisCalibration, tension_to_current

N = 24
NO_SAT = np.zeros(N, dtype=bool)


def test_estimator_reads_the_load_the_motor_holds() -> None:
    cal = AxisCalibration()
    est = TorqueEstimator(cal)
    load = np.linspace(-0.02, 0.02, N)  # N m pushing the joints
    current = tension_to_current(-load / JOINT_RADIUS_M, cal)  # what holds them at rest
    for _ in range(200):
        tau = est.update(current, np.zeros(N), 1e-3)
    assert np.allclose(tau, load, atol=1e-9)


def test_estimator_tare_and_missing_samples() -> None:
    cal = AxisCalibration()
    est = TorqueEstimator(cal)
    bias = np.full(N, 0.05)
    for _ in range(100):
        est.update(bias, np.zeros(N), 1e-3)
    est.tare()
    current = bias.copy()
    current[3] = np.nan  # this board's sample did not come: its last value stays
    tau = est.update(current, np.zeros(N), 1e-3)
    assert np.allclose(tau, 0.0, atol=1e-12)


def test_tare_waits_for_the_tensions_to_rest_and_takes_their_mean() -> None:
    tare = RestTare(TareConfig(window_s=0.1, drift_n=0.25, calm_windows=2))
    rng = np.random.default_rng(0)
    bias = None
    t = 0.0
    while bias is None:  # an integrator unwinding: 2 N decaying with tau 0.3 s, noise
        settle = 2.0 * np.exp(-t / 0.3)
        bias = tare.update(np.full(N, 1.0 + settle) + 0.4 * rng.standard_normal(N), 1e-3)
        t += 1e-3
    assert tare.rested
    assert t > 0.6  # a tare 0.1 s after arrival would have kept ~1.4 N of the drift
    assert np.abs(bias - 1.0).max() < 0.35


def test_tare_gives_up_waiting_after_max_wait() -> None:
    tare = RestTare(TareConfig(window_s=0.1, max_wait_s=1.0))
    bias = None
    t = 0.0
    while bias is None:  # a limit cycle: never at rest
        bias = tare.update(np.full(N, np.sin(2 * np.pi * 2.0 * t)), 1e-3)
        t += 1e-3
    assert not tare.rested and 1.0 <= t < 1.15


def test_estimator_takes_off_the_friction_of_the_motion() -> None:
    cal = AxisCalibration()
    cal.coulomb_pos_n[:] = 1.5
    cal.coulomb_neg_n[:] = 1.0
    est = TorqueEstimator(cal)
    v = np.where(np.arange(N) % 2 == 0, 1.0, -1.0)  # well above the smooth-sign scale
    friction = np.where(v > 0, 1.5, -1.0)  # what the drive spends on the sheath
    for _ in range(200):
        tau = est.update(tension_to_current(friction, cal), v, 1e-3)
    assert np.abs(tau).max() < 1e-3 * JOINT_RADIUS_M * 10


def test_admittance_settles_at_force_over_stiffness() -> None:
    adm = Admittance(ObjectSpec(300.0, 30.0, min_damping_n_s_per_m=30.0))  # tau 0.1 s
    for _ in range(2000):
        adm.step(0.6, 1e-3)
    assert adm.delta == pytest.approx(0.6 / 300.0, rel=1e-3)  # 10 time constants
    assert adm.stored_j <= adm.energy_in_j + 1e-12  # passive: stores no more than it took
    for _ in range(2000):
        adm.relax(1e-3)
    assert adm.delta < 1e-6


def test_admittance_never_pulls_and_is_bounded() -> None:
    adm = Admittance(ObjectSpec(100.0, max_indent_m=0.005))
    adm.step(-3.0, 0.01)
    assert adm.delta == 0.0
    for _ in range(100):
        adm.step(50.0, 1.0)  # a huge step is still exact and bounded
    assert adm.delta == 0.005


def test_admittance_refuses_a_bad_stiffness() -> None:
    with pytest.raises(ValueError, match="stiffness"):
        Admittance(ObjectSpec(math.nan))


def _renderer(dome: tuple[np.ndarray, NodeStatics], k: float = 300.0) -> CompliantRenderer:
    rigid, st = dome
    return CompliantRenderer(rigid, st, ObjectSpec(k, min_damping_n_s_per_m=30.0),
                             AxisCalibration())


def _press_current(st: NodeStatics, node: int, force_n: float) -> np.ndarray:
    tau = st.torques(node, -force_n * st.normals[node])
    return tension_to_current(-tau / JOINT_RADIUS_M, AxisCalibration())


def test_renderer_yields_under_a_press(dome: tuple[np.ndarray, NodeStatics]) -> None:
    rigid, st = dome
    r = _renderer(dome)
    current = _press_current(st, 2, 0.6)
    for _ in range(1000):
        target = r.step(current, NO_SAT, 1e-3)
    assert r.state.node == 2 and r.state.press_n == pytest.approx(0.6, rel=0.01)
    assert r.admittance.delta == pytest.approx(0.6 / 300.0, rel=0.01)
    moved = (st.node_jacobian(2) @ (target - rigid)) @ st.normals[2]
    assert moved == pytest.approx(-0.6 / 300.0, rel=0.1)  # the node goes in by delta


def test_renderer_falls_back_to_the_rigid_shape_on_a_fault(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    rigid, st = dome
    r = _renderer(dome)
    current = _press_current(st, 2, 0.6)
    for _ in range(300):
        r.step(current, NO_SAT, 1e-3)
    assert r.admittance.delta > 0.0
    for _ in range(60):  # most axes on the tension envelope: the estimate is not trusted
        r.step(current, np.ones(N, dtype=bool), 1e-3)
    assert "envelope" in r.fault
    for _ in range(3000):
        target = r.step(current, NO_SAT, 1e-3)
    assert r.fault  # latched
    assert np.abs(target - rigid).max() < 1e-5
    r.clear()
    r.step(current, NO_SAT, 1e-3)
    assert not r.fault and r.admittance.delta > 0.0
