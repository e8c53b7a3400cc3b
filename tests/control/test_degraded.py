"""Degraded mode: a failed joint encoder replaced by the motor encoder (control/degraded.py).

Pure (the substitution against a made-up cable with backlash), and in the daemon on the
lockstep emulated module: with ``degraded = "allow"`` a joint whose magnet goes mid-run
keeps its shape on the motor encoder, reported degraded in status and telemetry; with
the default ``"stop"`` the same fault stops the module; a stuck motor stops it either way.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from fo_firmware_host.control.axis_model import AxisCalibration, counts_to_rad, rad_to_counts
from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.control.degraded import DegradedAxes
from fo_firmware_host.daemon.config import ControlSettings, DaemonConfig
from fo_firmware_host.emulated import (
    daemon_config,
    emulator_process,
    stop_process,
)
from hil_mock.truth import Truth
from tests.daemon.service_harness import ok, running, sim_sleep, wait_until
from tests.daemon.test_realtime_pty import (
    _daemon_config,
    _request,
    _wait,
    control_option,
    inject,
)

AXIS = 5
CPR = 3716.0


def cable(backlash: float) -> AxisCalibration:
    n = 24
    return AxisCalibration(backlash_rad=np.full(n, backlash),
                           motor_counts_per_rad=np.full(n, -CPR),
                           zero_offset_counts=np.full(n, 300.25))


def play(motor_rad: np.ndarray, half: float, start: float = 0.0) -> np.ndarray:
    """The joint a motor drags through a gap of 2*half (the backlash the model assumes)."""
    j, out = start, []
    for m in motor_rad:
        j = min(max(j, m - half), m + half)
        out.append(j)
    return np.array(out)


def test_substitution_follows_the_motor_through_the_backlash() -> None:
    b = math.radians(2.7)
    cal = cable(b)
    deg = DegradedAxes(cal, after=5)
    t = np.linspace(0.0, 4.0, 4001)
    motor_rad = 0.2 * np.sin(2 * np.pi * 0.5 * t)
    joint = play(motor_rad, b / 2)
    errors = []
    for i, (m, q) in enumerate(zip(motor_rad, joint, strict=True)):
        qa = np.full(24, q)
        counts = rad_to_counts(qa, cal)
        motor = np.full(24, 20000.0) + m * -CPR  # an arbitrary motor count origin
        valid = np.ones(24, dtype=bool)
        if i >= 1500:  # axis 5's encoder fails after 1.5 s (its last reading is good)
            valid[AXIS] = False
        c, v = deg.substitute(counts, valid, motor)
        assert v.all()
        errors.append(float(counts_to_rad(c, cal)[AXIS] - q))
    assert deg.degraded.tolist() == [a == AXIS for a in range(24)]
    late = np.abs(np.array(errors[1500:]))
    # the model is the plant here: the error is the learned reference's quantisation
    assert late.max() < float(deg.expected_error_rad()[AXIS])
    assert late.max() < math.radians(0.5)
    # substituted samples stay substituted even when the encoder reads valid again
    c, v = deg.substitute(rad_to_counts(np.full(24, 0.3), cal), np.ones(24, dtype=bool),
                          np.full(24, 20000.0))
    assert abs(counts_to_rad(c, cal)[AXIS] - 0.3) > 0.1 and deg.substituted[AXIS]
    deg.clear()
    assert not deg.degraded.any()


def test_no_reference_no_substitution() -> None:
    cal = cable(0.04)
    deg = DegradedAxes(cal)
    valid = np.ones(24, dtype=bool)
    valid[AXIS] = False  # never seen valid: nothing to run on
    counts = np.full(24, 300)
    c, v = deg.substitute(counts, valid, np.zeros(24))
    assert not v[AXIS] and c[AXIS] == 300 and not deg.learned[AXIS]
    deg.substitute(counts, np.ones(24, dtype=bool), np.zeros(24))
    assert deg.learned.all()
    deg.forget([2], 4)  # board 2 rebooted: its motor counts start anew
    assert deg.learned.tolist() == [not 4 <= a < 8 for a in range(24)]


def _cfg(tmp: Path, link: str, policy: str) -> DaemonConfig:
    return daemon_config(tmp, link, control=dataclasses.replace(ControlSettings(),
                                                                degraded=policy))


async def test_daemon_runs_a_lost_magnet_degraded_when_allowed(tmp_path: Path) -> None:
    link = f"emu://?seed=1&faults=magnet_loss={AXIS}@1.0"
    async with running(tmp_path, cfg=_cfg(tmp_path, link, "allow")) as (daemon, c):
        await ok(c, op="enable")
        r = await ok(c, op="goto-shape", shape="bowl")
        await sim_sleep(daemon, max(1.5, r["duration_s"] + 0.8), timeout=90)
        assert daemon.sm.state.value == "enabled", daemon.sm.reason
        st = await ok(c, op="status")
        assert st["degraded"]["policy"] == "allow" and st["degraded"]["axes"] == [AXIS]
        expected = st["degraded"]["expected_error_rad"][0]
        tick = daemon.last_tick
        assert tick is not None and tick.status[AXIS] & AxisStatus.DEGRADED
        assert not any(tick.status[a] & AxisStatus.DEGRADED for a in range(24) if a != AXIS)
        plant = daemon.session.link.module.plant  # type: ignore[union-attr]
        true = Truth(plant).joint_angles()
        err = abs(float(true[AXIS] - tick.setpoint_rad[AXIS]))
        assert err < 2 * expected + math.radians(0.5), (math.degrees(err), expected)
        rec = daemon.recorder.last_record()
        assert int(rec["status"][AXIS]) & int(AxisStatus.DEGRADED)


async def test_daemon_stops_on_a_lost_magnet_by_default(tmp_path: Path) -> None:
    link = f"emu://?seed=1&faults=magnet_loss={AXIS}@1.0"
    async with running(tmp_path, link=link) as (daemon, c):
        await ok(c, op="enable")
        await wait_until(lambda: daemon.sm.state.value == "fault", what="a fault")
        st = await ok(c, op="status")
        assert st["degraded"] == {"policy": "stop", "axes": []}


async def test_a_stuck_motor_stops_even_when_degraded_is_allowed(tmp_path: Path) -> None:
    link = f"emu://?seed=1&faults=magnet_loss={AXIS}@0.3,stuck=9@0.3"
    async with running(tmp_path, cfg=_cfg(tmp_path, link, "allow")) as (daemon, c):
        await ok(c, op="enable")
        await sim_sleep(daemon, 0.5)  # axis 5 degraded, axis 9's motor seized
        assert daemon.sm.state.value == "enabled", daemon.sm.reason
        angles = [0.0] * 24
        angles[9] = 0.3
        await ok(c, op="goto-shape", angles=angles)  # axis 9 is asked to move: it cannot
        await wait_until(lambda: daemon.sm.state.value == "fault", what="a fault")
        assert "axis 9" in daemon.sm.reason and "stuck" in daemon.sm.reason


def test_lost_magnet_runs_degraded_in_real_time_over_a_pty(tmp_path: Path) -> None:
    sock = tmp_path / "fo.sock"
    ctl, option = control_option(tmp_path)
    with emulator_process(1, realtime=True, extra=option) as link:
        proc = _daemon_config(tmp_path, link, "[control]\ndegraded = \"allow\"\n")
        try:
            _wait(sock, proc, {"idle"}, 60)
            _request(sock, "enable")
            _wait(sock, proc, {"enabled"}, 20)
            _request(sock, "goto-shape", shape="bowl", duration_s=1.0)
            time.sleep(0.5)  # moving
            inject(ctl, f"magnet_loss={AXIS}")  # mid-run, whenever the daemon started
            deadline = time.monotonic() + 20
            st = _request(sock, "status")
            while time.monotonic() < deadline and not st["degraded"]["axes"]:
                assert st["state"] == "enabled", st["reason"]
                time.sleep(0.2)
                st = _request(sock, "status")
            assert st["degraded"]["axes"] == [AXIS], st["degraded"]
            time.sleep(1.0)
            assert _request(sock, "status")["state"] == "enabled"
        finally:
            stop_process(proc, timeout=30)
    text = (tmp_path / "daemon.log").read_text()
    assert proc.returncode == 0, text[-2000:]
    assert f"axis {AXIS}: joint encoder failed, the axis runs degraded" in text
