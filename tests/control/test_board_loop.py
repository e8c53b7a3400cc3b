"""Classic CAN's board loop, host side: the references and gains in the boards' units, the
commands (feed-forward and references in turn), the kernel and numpy alike, and the loop
through the wire (emu:// lockstep, classic layout and bus timing)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fo_firmware_host.control import kernel
from fo_firmware_host.control.axis_model import RAD_PER_COUNT, AxisCalibration, counts_to_rad
from fo_firmware_host.control.board_loop import board_parameters, reference_counts
from fo_firmware_host.control.controller import AxisController, ControllerConfig
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.control.supervision import differential_limit
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.link import LinkStats
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.module.core import ModuleCore
from fo_firmware_host.module.values import CommandBlock
from fo_firmware_host.session import ModuleSession
from hil_mock.plant import Plant
from hil_mock.plant_params import load_plant
from protocol import as5040, codec
from protocol.schema import AxisMode, AxisModes, CommandReference, CommandSetpoints

N = 24


def _cal(seed: int) -> AxisCalibration:
    cal = base_calibration(load_plant(seed=seed))
    rng = np.random.default_rng(seed)
    cal.direction[:] = rng.choice([-1.0, 1.0], N)
    cal.motor_counts_per_rad[:] *= rng.choice([-1.0, 1.0], N)
    cal.zero_offset_counts[:] = rng.uniform(0.0, 1024.0, N)  # some near the wrap
    cal.coulomb_pos_n[:] = rng.uniform(0.5, 1.5, N)
    cal.coulomb_neg_n[:] = rng.uniform(0.5, 1.5, N)
    return cal.validated()


def test_a_reference_reads_back_as_its_setpoint() -> None:
    cal = _cal(3)
    r = np.random.default_rng(0).uniform(-0.43, 0.43, N)
    ref = reference_counts(r, cal)
    assert np.all((ref >= 0.0) & (ref < 1024.0))
    # the reading c stands for c + 0.5: a joint exactly on its reference reads ref - 0.5
    assert np.allclose(counts_to_rad(ref - 0.5, cal), r, atol=1e-12)


def test_the_board_parameters_are_the_hosts_p_and_d_terms_in_board_units() -> None:
    cal = _cal(4)
    cfg = ControllerConfig.classic()
    lo, hi = -differential_limit(cal), differential_limit(cal)
    params = board_parameters(cal, cfg.gains, lo, hi)
    rng = np.random.default_rng(1)
    r, q = rng.uniform(-0.4, 0.4, N), rng.uniform(-0.4, 0.4, N)
    count = reference_counts(q, cal) - 0.5  # the raw reading of the joint at q
    e_counts = (reference_counts(r, cal) - (count + 0.5) + 512.0) % 1024.0 - 512.0
    n_per_a = cal.newton_per_amp
    p_board = params["position_kp_a_per_count"] * e_counts * n_per_a
    assert np.allclose(p_board, float(cfg.gains.kp) * (r - q), rtol=1e-9)
    rate_rad = rng.uniform(-2.0, 2.0, N)  # joint-referred motor velocity
    d_board = params["position_kd_a_s_per_count"] * rate_rad * cal.motor_counts_per_rad
    assert np.allclose(d_board * n_per_a, float(cfg.gains.kd) * rate_rad, rtol=1e-9)
    assert np.allclose(params["position_current_max_a"] * n_per_a, hi)


@pytest.mark.skipif(kernel.load() is None,
                    reason="no compiled law here (no gcc, or FO_NO_JIT=1)")
@pytest.mark.parametrize("seed", [0, 2])
def test_the_board_loops_commands_compiled_and_numpy_alike(seed: int) -> None:
    """The classic law's commands (feed-forward currents, references) from the kernel and
    from numpy, driving the plant at 3 ms as a host-side law would (a stand-in: what is
    compared is the host's arithmetic, bit for bit)."""
    cal = _cal(seed)
    cfg = ControllerConfig.classic()
    fast, ref = AxisController(cal, cfg), AxisController(cal, cfg, native=False)
    assert fast.kernel is not None and ref.kernel is None
    plant = Plant(load_plant(seed=seed), seed=seed)
    phase = np.linspace(0.0, np.pi, N)
    for k in range(600):
        s = plant.sample()
        counts, valid = as5040.counts_of(s.as5040_word), as5040.valid_of(s.as5040_word)
        x = 2 * np.pi * k * 0.003 + phase
        r, v, a = 0.2 * np.sin(x), 0.4 * np.pi * np.cos(x), -0.8 * np.pi**2 * np.sin(x)
        if k == 300:
            for c in (fast, ref):
                c.observe_delay(0.002)
        out = fast.update(counts, valid, s.motor_counts, r, v, 0.003, a)
        want = ref.update(counts, valid, s.motor_counts, r, v, 0.003, a)
        assert out.reference_counts is not None and want.reference_counts is not None
        for name in ("current_a", "tension_n", "status", "angle_rad", "reference_counts"):
            assert getattr(out, name).tobytes() == getattr(want, name).tobytes(), (k, name)
        plant.step(np.clip(out.tension_n / cal.newton_per_amp, -0.5, 0.5), 0.003)
    assert fast.kernel.ticks > 500


def test_the_core_sends_feedforward_and_references_in_turn() -> None:
    core = ModuleCore(LinkStats(), classic=True)
    amps = np.array([0.1, -0.2, 0.0, 0.05, 0.3, 0.0, 0.0, -0.1])
    refs = np.array([10.0, 1023.999, 512.25, 0.0, 100.5, 200.0, 300.0, 400.0])
    block = CommandBlock((1, 2), amps, references=refs)
    decoded = [[codec.decode(r) for r in core.encode_commands(block.commands())]
               for _ in range(3)]
    position = (AxisMode.POSITION,) * 4
    assert decoded[0][:2] == [AxisModes(node=1, modes=position),
                              CommandSetpoints(node=1, setpoints=(0.1, -0.2, 0.0, 0.05))]
    assert [type(m) for m in decoded[0]] == [AxisModes, CommandSetpoints] * 2
    assert decoded[1] == [CommandReference(node=1, references=(10.0, 0.0, 512.25, 0.0)),
                          CommandReference(node=2, references=(100.5, 200.0, 300.0, 400.0))]
    assert [type(m) for m in decoded[2]] == [CommandSetpoints] * 2  # one frame a cycle
    off = np.zeros(8, dtype=bool)
    off[0] = True  # a mode change: AxisModes, then the feed-forward first again
    again = [codec.decode(r) for r in core.encode_commands(
        CommandBlock((1, 2), amps, off, references=refs).commands())]
    assert again[0] == AxisModes(node=1, modes=(AxisMode.OFF, *position[1:]))
    assert isinstance(again[1], CommandSetpoints)


async def test_the_board_loop_is_refused_off_classic_can() -> None:
    session = await ModuleSession.open("emu://?seed=0", boards=range(1, 7))
    try:
        with pytest.raises(ValueError, match="classic CAN only"):
            ControlLoop(session, AxisController(AxisCalibration(), ControllerConfig.classic()))
    finally:
        await session.close()


async def test_a_classic_step_settles_with_the_board_loop() -> None:
    """Through the wire: the gains written at enable, a raw step held, every joint within
    1.5 counts of it after 1.2 s, the commands inside the envelope, no fault."""
    session = await ModuleSession.open("emu://?seed=1&link=classic", boards=range(1, 7))
    try:
        assert isinstance(session.link, EmuAdapter)
        module = session.link.module
        cal = base_calibration(module.params)
        loop = ControlLoop(session, AxisController(cal, ControllerConfig.classic()))
        await loop.start()
        want = loop.controller.board_parameters()["position_kp_a_per_count"]
        got = np.concatenate([b.axis_params["position_kp_a_per_count"] for b in module.boards])
        assert np.allclose(got, want, rtol=1e-6)
        target = loop.measured_rad + np.where(np.arange(N) % 2 == 0, 0.1, -0.1)
        limit = differential_limit(cal)
        for _ in range(400):
            tick = await loop.tick(target)
            assert not tick.safe and not tick.board_faults
            assert np.all(np.abs(tick.current_a * cal.newton_per_amp) <= limit + 1e-9)
        assert all(b.modes == [int(AxisMode.POSITION)] * 4 for b in module.boards)
        err = np.abs(module.plant.joint_angle - target) / RAD_PER_COUNT
        assert err.max() <= 1.5, np.round(err, 2)
        await loop.stop()
    finally:
        await session.close()


async def test_a_nonfinite_reference_stops_safely_as_a_nonfinite_current_does() -> None:
    """A NaN setpoint on an axis whose current is 0 (its encoder lost: faulted, OFF) makes a
    NaN reference while every current is finite: it never reaches the wire (the encoder
    of a reference cannot take it); the loop goes safe naming the axis, as for a current."""
    session = await ModuleSession.open("emu://?seed=1&link=classic&faults=magnet_loss=5@0.3",
                                       boards=range(1, 7))
    try:
        assert isinstance(session.link, EmuAdapter)
        module = session.link.module
        loop = ControlLoop(session, AxisController(base_calibration(module.params),
                                                   ControllerConfig.classic()))
        await loop.start()
        hold = loop.measured_rad.copy()
        for _ in range(1000):  # the magnet goes at 0.3 s; the gate faults the axis soon after
            await loop.tick(hold)
            if loop.controller.gate.faulted[5]:
                break
        assert loop.controller.gate.faulted[5] and not loop.safe
        setpoint = hold.copy()
        setpoint[5] = np.nan
        ticks = [await loop.tick(setpoint) for _ in range(5)]
        assert loop.safe and list(loop.nonfinite_axes) == [5]
        assert not ticks[-1].current_a.any()
        assert all(b.modes == [int(AxisMode.OFF)] * 4 for b in module.boards)
    finally:
        await session.close()


def test_the_board_loops_p_and_d_gains_are_not_changed_at_run_time() -> None:
    """The boards run kp, kd and tf (written at enable: ``board_parameters``): a run-time
    ``set_gains`` that changes them would leave the boards on the old ones and the host's
    estimate of their output on the new, so it is refused and changes nothing; ki (the
    host's integrator) is taken."""
    cal = _cal(1)
    ctrl = AxisController(cal, ControllerConfig.classic())
    before = ctrl.pid.gains.broadcast(N)
    for change in ({"kp": before.kp * 0.5}, {"kd": before.kd + 1.0}, {"tf": before.tf * 2}):
        with pytest.raises(ValueError, match="board loop"):
            ctrl.set_gains(before.with_(**change))
        assert np.array_equal(ctrl.pid.gains.broadcast(N).kp, before.kp)
        assert np.array_equal(ctrl.pid.gains.broadcast(N).kd, before.kd)
    ctrl.set_gains(before.with_(ki=before.ki * 0.5))
    assert np.array_equal(ctrl.pid.gains.broadcast(N).ki, before.ki * 0.5)
    serial = AxisController(cal, ControllerConfig())  # the host's own law: anything goes
    serial.set_gains(serial.pid.gains.with_(kp=100.0))
    assert np.all(serial.pid.gains.broadcast(N).kp == 100.0)


def test_a_joint_stalled_past_the_band_is_integrated_out_through_the_flicker() -> None:
    """At rest 1.3 counts short (kp: 2.8 N a count against the 5 N envelope), the readings
    flicker between 1 and 2 counts short: the host's integrator must grow at the true error
    (the law sees the averaged reading near the setpoint, ``BOARD_LOOP_HOLD``), not lose
    what it gained whenever a 2-count reading saturates its estimate of the boards' output
    (the serial law's 10 ms back-calculation on the raw reading: it hardly grows)."""
    cal = base_calibration(load_plant(seed=0))
    setpoint = np.full(N, 0.1)
    short = reference_counts(setpoint, cal) - cal.direction * 1.3  # raw counts, 1.3 short
    rng = np.random.default_rng(3)
    readings = [np.floor(short + rng.normal(0.0, 0.35, N)).astype(np.int64) % 1024
                for _ in range(40)]
    zero_v, motor = np.zeros(N), np.zeros(N, dtype=np.int64)
    old = ControllerConfig.classic()
    old = replace(old, breakaway=None, gains=old.gains.with_(tt=0.01))
    grown = {}
    for name, cfg in (("shipped", ControllerConfig.classic()), ("raw, tt 10 ms", old)):
        ctrl = AxisController(cal, cfg)
        valid = np.ones(N, dtype=bool)
        for counts in readings:
            ctrl.update(counts, valid, motor, setpoint, zero_v, 0.003)
        grown[name] = ctrl.pid.integral.copy()
    # 40 cycles of ki e dt at 1.3 counts: ~2.4 N; the raw law keeps well under half of it
    ideal = 40 * 0.003 * float(old.gains.ki) * 1.3 * RAD_PER_COUNT
    assert np.all(grown["shipped"] > 0.6 * ideal), np.round(grown["shipped"], 2)
    assert np.median(grown["raw, tt 10 ms"]) < 0.4 * ideal, np.round(grown["raw, tt 10 ms"], 2)


async def test_the_worst_axis_of_a_classic_step_settles_within_150_ms() -> None:
    """Seed 5 (its worst axis took 234 ms before the hold and the slower back-calculation):
    from rest, the bench's 0.2 rad step; every joint's true angle within +-1 count of it
    from 150 ms on, for 1 s."""
    session = await ModuleSession.open("emu://?seed=5&link=classic", boards=range(1, 7))
    try:
        assert isinstance(session.link, EmuAdapter)
        module = session.link.module
        loop = ControlLoop(session, AxisController(base_calibration(module.params),
                                                   ControllerConfig.classic()))
        await loop.start()
        zero, target = np.zeros(N), np.full(N, 0.2)
        for _ in range(167):  # 0.5 s at rest
            await loop.tick(zero)
        worst, t = np.zeros(N), 0.0
        while t < 1.15:
            tick = await loop.tick(target)
            t += tick.dt_s
            assert not tick.safe and not tick.board_faults
            if t >= 0.15:
                err = np.abs(module.plant.joint_angle - target) / RAD_PER_COUNT
                worst = np.maximum(worst, err)
        assert worst.max() <= 1.0, np.round(worst, 2)
        await loop.stop()
    finally:
        await session.close()
