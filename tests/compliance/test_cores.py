"""The pure cores: torque estimator, admittance, renderer (no emulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fo_firmware_host.compliance.admittance import Admittance, ObjectSpec
from fo_firmware_host.compliance.contact import ContactSolver
from fo_firmware_host.compliance.estimator import (
    JOINT_RADIUS_M,
    EstimatorConfig,
    TorqueEstimator,
)
from fo_firmware_host.compliance.indent import IndentConfig, IndentLoop
from fo_firmware_host.compliance.render import CompliantRenderer, RenderConfig, dent_steps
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


def test_tare_waits_out_a_ramp_whose_windows_each_move_little() -> None:
    """A joint held off its target by stiction winds its integrator up: its tension
    ramps at ~2 N/s, 0.2 N per 0.1 s window, under the step check's 0.25 N: a tare in
    it read the ramp as a press within a second (real time, after a lifted press)."""
    tare = RestTare(TareConfig(max_wait_s=2.0))
    rng = np.random.default_rng(1)
    bias = None
    t = 0.0
    while bias is None:
        tension = np.full(N, 1.0) + 0.05 * rng.standard_normal(N)
        tension[5] += 2.0 * t  # one axis winding up
        bias = tare.update(tension, 1e-3)
        t += 1e-3
    assert not tare.rested and t >= 2.0  # never at rest: taken at max_wait, and says so
    assert tare.rate_n_per_s == pytest.approx(2.0, rel=0.1)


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


def test_admittance_is_unbiased_under_a_noisy_press() -> None:
    """The real-time press estimate is noisy (0.3-0.5 N per cycle around a 0.4 N press);
    clipping each cycle's force at 0 before the spring made the object yield to the
    noise's positive half: ~15 % too deep, read as 15-20 % too soft (measured)."""
    adm = Admittance(ObjectSpec(300.0))  # the 150 N s/m floor: tau 0.5 s
    rng = np.random.default_rng(3)
    deltas = []
    for i in range(20_000):
        adm.step(0.3 + 0.4 * float(rng.standard_normal()), 1e-3)
        if i >= 5000:
            deltas.append(adm.delta)
    assert float(np.mean(deltas)) == pytest.approx(0.3 / 300.0, rel=0.05)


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


def test_renderer_holds_a_press_below_the_detection_threshold(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """Once a node is followed, a press that dips under the 0.25 N detection threshold
    still dents it (each dip used to relax the object: it rendered stiffer)."""
    _, st = dome
    r = _renderer(dome)
    for _ in range(1000):
        r.step(_press_current(st, 1, 0.6), NO_SAT, 1e-3)
    weak = _press_current(st, 1, 0.18)  # under the threshold, over the 0.1 N release
    for _ in range(2000):
        r.step(weak, NO_SAT, 1e-3)
    assert r.state.node == 1 and r.state.contact.node is None
    assert r.admittance.delta == pytest.approx(0.18 / 300.0, rel=0.02)
    for _ in range(3000):  # let go: the object returns to rest and follows nothing
        r.step(_press_current(st, 1, 0.0), NO_SAT, 1e-3)
    assert r.admittance.delta < 1e-6 and r.state.node is None


def test_renderer_follows_a_neighbour_only_when_it_clearly_explains_the_press(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    _, st = dome
    r = _renderer(dome)
    own, other = _press_current(st, 1, 0.6), _press_current(st, 3, 0.6)
    for _ in range(200):
        r.step(own, NO_SAT, 1e-3)
    assert r.state.node == 1
    blend = 0.45 * own + 0.55 * other  # the neighbour fits a little better: not enough
    for _ in range(200):
        r.step(blend, NO_SAT, 1e-3)
    assert r.state.contact.node == 3 and r.state.node == 1
    # what telemetry records is the followed node's: the force fitted on node 1, its press
    assert -float(r.state.force_n @ st.normals[1]) == pytest.approx(r.state.press_n)
    assert not np.allclose(r.state.force_n, r.state.contact.force_n)
    for _ in range(r.config.switch_cycles + 1):  # the finger has moved over to node 3
        r.step(other, NO_SAT, 1e-3)
    assert r.state.node == 3


def test_renderer_does_not_move_a_deep_dent_to_a_neighbour(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """A 3 mm dent on node 1 under the finger stays followed while a neighbour wins the
    fit and node 1 reads no press for a while (a bounce of the contact)."""
    _, st = dome
    r = _renderer(dome, k=100.0)
    for _ in range(2000):
        r.step(_press_current(st, 1, 0.3), NO_SAT, 1e-3)
    assert r.state.node == 1 and r.admittance.delta > 2.5e-3
    other = _press_current(st, 5, 0.3)
    for _ in range(10 * r.config.switch_cycles):
        r.step(other, NO_SAT, 1e-3)
        assert r.state.node == 1
    assert r.state.contact.node == 5 and r.admittance.delta > r.config.switch_max_m


def test_renderer_never_moves_a_dent_to_another_node_whole(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """A shallow dent on node 1, then another node wins the fit while node 1 reads no
    press: node 1 keeps its dent, relaxing at the object's own rate (moved whole, a dent
    springs the node back), and resumes from it when followed again."""
    rigid, st = dome
    r = _renderer(dome, k=500.0)
    for _ in range(1000):
        r.step(_press_current(st, 1, 0.4), NO_SAT, 1e-3)
    before = r.admittance.delta
    assert r.state.node == 1 and 0.5e-3 < before <= r.config.switch_max_m

    def node_in(target: np.ndarray, node: int) -> float:
        return -float((st.node_jacobian(node) @ (target - rigid)) @ st.normals[node])

    other = _press_current(st, 5, 0.3)
    for _ in range(200):
        target = r.step(other, NO_SAT, 1e-3)
        if r.state.node == 5:
            break
    assert r.state.node == 5
    assert r.kept[1] >= 0.3 * before and node_in(target, 1) >= 0.5 * r.kept[1]  # kept
    kept = float(r.kept[1])
    for _ in range(100):
        target = r.step(other, NO_SAT, 1e-3)
    relaxed = math.exp(-500.0 * 0.1 / r.spec.damping)  # the object's own rate, 100 ms
    assert r.kept[1] == pytest.approx(kept * relaxed, rel=1e-9)
    assert node_in(target, 1) >= 0.5 * r.kept[1]
    kept = float(r.kept[1])
    for _ in range(200):
        r.step(_press_current(st, 1, 0.4), NO_SAT, 1e-3)
        if r.state.node == 1:
            break
    assert r.state.node == 1 and r.admittance.delta >= 0.7 * kept  # resumed, no jump
    assert r.kept[1] == 0.0 and r.kept[5] > 0.0  # node 5 keeps its own


def test_estimator_bias_tracks_the_tension_only_while_untouched(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """After the tare the loop's tensions wander: the untouched renderer's bias follows
    them (no contact is read), a followed press freezes it."""
    _, st = dome
    r = _renderer(dome)
    rest = np.full(N, 0.02)  # A
    for _ in range(200):
        r.untouched(rest, np.zeros(N), 1e-3)
    r.tare()
    wander = rest + _press_current(st, 5, 0.3) * np.linspace(0.0, 1.0, 3000)[:, None]
    for cur in wander:  # a press-like wander that grows over 3 s, slower than the tracker
        r.step(cur, NO_SAT, 1e-3)
        assert r.state.node is None
    pressed = wander[-1] + _press_current(st, 1, 0.6)
    for _ in range(50):  # the press comes through the current's 10 ms low-pass
        r.step(pressed, NO_SAT, 1e-3)
    assert r.state.node == 1
    bias = r.estimator.bias_n.copy()
    for _ in range(500):
        r.step(pressed, NO_SAT, 1e-3)
    assert r.state.node == 1 and np.array_equal(r.estimator.bias_n, bias)
    assert r.state.press_n == pytest.approx(0.6, abs=0.05)  # the wander followed, not the press
    off = _renderer(dome)
    off.estimator = TorqueEstimator(AxisCalibration(), EstimatorConfig(bias_track_s=0.0))
    for _ in range(200):
        off.untouched(rest, np.zeros(N), 1e-3)
    off.tare()
    seen = set()
    for cur in wander:
        off.step(cur, NO_SAT, 1e-3)
        seen.add(off.state.node)
    assert 5 in seen  # without the tracker the same wander reads as a press on node 5


def test_indent_loop_makes_the_measured_dent_the_objects(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """A node that rests 0.1 mm in and sits 0.05 mm deeper than commanded under load
    (the position loop's dead band) is indented by exactly the object's delta."""
    rigid, st = dome
    dents = dent_steps(st, 0.012, tuple(range(1, 9)))
    loop = IndentLoop(st)
    rest, sag = 0.1e-3, 0.05e-3
    loop.observe(rigid + dents[1] * rest, 1e-3)
    loop.tare()
    delta = 0.4e-3
    for _ in range(3000):
        d = loop.dent(1, delta, 1e-3)
        loop.observe(rigid + dents[1] * (rest + d + sag), 1e-3)
    assert loop.indent_m(1) == pytest.approx(delta, abs=1e-7)
    assert loop.correction_m == pytest.approx(-sag, abs=1e-7)
    assert loop.dent(None, delta, 1e-3) == delta and loop.correction_m == 0.0  # let go


def test_indent_loop_correction_is_bounded(dome: tuple[np.ndarray, NodeStatics]) -> None:
    rigid, st = dome
    loop = IndentLoop(st, IndentConfig(max_m=0.2e-3))
    loop.observe(rigid, 1e-3)
    loop.tare()
    for _ in range(3000):  # the node does not move at all (held by the finger)
        d = loop.dent(1, 1e-3, 1e-3)
        loop.observe(rigid, 1e-3)
    assert d == pytest.approx(1.2e-3)


def _pinned_press(dome: tuple[np.ndarray, NodeStatics], k: float, config: IndentConfig
                  ) -> np.ndarray:
    """The press a finger that holds node 1 still (at ``0.4 / k`` in) feels, cycle by cycle
    over 6 s, from a PI position loop at the node (``KP_NODE``, ``KI_NODE``: the
    stiffness and integral rate node 1 sees from the serial law's gains scheduled for
    the real-time link's ~1 ms delay, kp 0.44x) driven by the renderer's targets one
    cycle late."""
    rigid, st = dome
    r = CompliantRenderer(rigid, st, ObjectSpec(k), AxisCalibration(),
                          RenderConfig(indent=config))
    for _ in range(200):
        r.untouched(_press_current(st, 1, 0.0), rigid, 1e-3)
    r.tare()
    held = 0.4 / k
    pinned = rigid + r.dents[1] * held  # what the encoders read: the finger holds it
    sent, integral, press = rigid, 0.0, []
    for _ in range(6000):
        error = held - float(-(st.node_jacobian(1) @ (sent - rigid)) @ st.normals[1])
        integral += KI_NODE * error * 1e-3
        force = max(KP_NODE * error + integral, 0.0)
        sent = r.step(_press_current(st, 1, force), NO_SAT, 1e-3, pinned)
        press.append(force)
    return np.array(press[-2000:])


KP_NODE, KI_NODE = 785.0, 10100.0
"""N/m and N/(m s) at node 1: the rigid mesh's ~1770 N/m at kp 300, kp 133 and ki 1718
(of 2000) once the delay schedule acts (docs/compliance.md, round 7)."""


@pytest.mark.parametrize("k", [100.0, 300.0])
def test_indent_correction_does_not_limit_cycle_against_a_holding_finger(
        dome: tuple[np.ndarray, NodeStatics], k: float) -> None:
    """The finger holds the node: the dent correction cannot make the measured dent the
    object's, and integrating faster than the object settles (the old fixed 100 ms)
    limit-cycled with the position loop's integrator (this model: the press swung
    0.4 / 0.2 N std at 100 / 300 N/m; real time: 0.06-0.9 N at 1-2 Hz). Integrating
    at twice the object's ``c / k`` it settles on the object's press."""
    press = _pinned_press(dome, k, IndentConfig())
    assert float(np.std(press)) < 0.01
    assert float(np.mean(press)) == pytest.approx(0.4, abs=0.01)
    fast = _pinned_press(dome, k, IndentConfig(object_ratio=0.0))  # 100 ms whatever k
    assert float(np.std(fast)) > 0.1  # the model does show the old limit cycle


def test_renderer_puts_a_wrong_first_pick_right(dome: tuple[np.ndarray, NodeStatics]) -> None:
    """A first contact read on the wrong node (a drifting estimate) gives way to the
    node really pressed once the followed one shows no press of its own, even when
    the torques are too noisy for the residual margin."""
    _, st = dome
    r = _renderer(dome)
    for _ in range(5):
        r.step(_press_current(st, 7, 0.3), NO_SAT, 1e-3)
    assert r.state.node == 7
    noise = np.random.default_rng(17).normal(0.0, 4e-3, N)  # N m, friction-sized
    tau = st.torques(1, -0.6 * st.normals[1]) + noise
    s = r.solver
    assert s.solve(tau).node == 1 and s.residual(1, tau) > r.config.switch_ratio * s.residual(
        7, tau)  # the margin alone would keep node 7
    assert -(s.node_force(7, tau) @ st.normals[7]) < r.config.contact_threshold_n
    pressed = tension_to_current(-tau / JOINT_RADIUS_M, AxisCalibration())
    for _ in range(200):
        r.step(pressed, NO_SAT, 1e-3)
    assert r.state.node == 1


def test_estimator_tare_takes_the_mean_tension_of_the_untouched_cycles() -> None:
    """The loop hunts at rest: the bias is the untouched cycles' mean, not the last."""
    cal = AxisCalibration()
    est = TorqueEstimator(cal)
    hunt = 0.3 * np.sign(np.sin(np.arange(400) * 2 * np.pi / 50))  # N, a 50 ms limit cycle
    for h in hunt[:-5]:
        est.update(tension_to_current(np.full(N, 1.0 + h), cal), np.zeros(N), 1e-3)
    est.tare()
    assert np.allclose(est.bias_n, 1.0, atol=0.02)


def test_contact_fit_of_all_nodes_is_each_nodes_least_squares(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """The stacked one-product fit gives every node's own least-squares force, press and
    residual (the renderer's per-cycle path), and the pick is the smallest residual."""
    _, st = dome
    s = ContactSolver(st, 0.25)
    tau = st.torques(3, -0.5 * st.normals[3]) + np.random.default_rng(3).normal(0, 2e-3, N)
    fits = s.fit(tau)
    for i, n in enumerate(s.nodes):
        jt = st.node_jacobian(n).T
        f, *_ = np.linalg.lstsq(jt, tau, rcond=None)
        assert np.allclose(fits.forces_n[i], f, atol=1e-9)
        assert fits.press_n[i] == pytest.approx(-(f @ st.normals[n]), abs=1e-9)
        assert fits.residual_nm[i] == pytest.approx(np.linalg.norm(jt @ f - tau) / np.sqrt(N),
                                                    rel=1e-9)
    c = s.pick(fits)
    assert c.node == 3 and c.residual_nm == pytest.approx(float(fits.residual_nm.min()))
    assert s.solve(np.zeros(N)).node is None  # nothing pressed
