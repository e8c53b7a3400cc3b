"""The daemon's start-up check: encoders at rest and the calibration against them.

Pure (:func:`judge` on made-up words), in the daemon on the lockstep emulated module
(a lost magnet, a calibration whose zero no longer fits), and in real time over a
pty to a separate `fo emulate` process.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.calibration.file import read_calibration, write_calibration
from fo_firmware_host.control.axis_model import AxisCalibration, rad_to_counts
from fo_firmware_host.daemon.startup_check import judge
from fo_firmware_host.emulated import (
    daemon_config,
    emulator_process,
    shipped_calibration,
    stop_process,
)
from protocol import as5040
from tests.daemon.service_harness import error, ok, running
from tests.daemon.test_realtime_pty import _daemon, _request, _wait

pytestmark = pytest.mark.timeout(150)


def words_at(angles_rad: np.ndarray, cal: AxisCalibration, cycles: int = 100) -> np.ndarray:
    counts = rad_to_counts(angles_rad, cal)
    w = np.array([as5040.encode(int(c)) for c in counts], dtype=np.int64)
    return np.tile(w, (cycles, 1))


def test_judge_passes_a_healthy_module_at_rest() -> None:
    cal = AxisCalibration()
    report = judge(words_at(np.zeros(24), cal), cal, 4)
    assert report.findings == () and report.cycles == 100
    assert max(abs(x) for x in report.rest_rad) < math.radians(0.5)


def test_judge_refuses_a_bad_encoder_and_a_zero_that_does_not_fit_one_line_each() -> None:
    cal = AxisCalibration()
    angles = np.zeros(24)
    angles[7] = math.radians(40.0)  # beyond the 25 deg travel: the zero is off
    angles[9] = float(cal.joint_limit_rad[9]) - math.radians(0.3)  # resting on its stop
    words = words_at(angles, cal)
    words[:, 5] = as5040.encode(100, mag_inc=True, mag_dec=True)  # magnet gone
    words[:3, 2] ^= 1  # parity errors in 3 % of the samples: over the 1 % limit, refused
    words[:1, 11] ^= 1  # one in 100: a warning
    report = judge(words, cal, 4)
    refused = {f.axis: f.line for f in report.refusals}
    warned = {f.axis: f.line for f in report.warnings}
    assert sorted(refused) == [2, 5, 7] and sorted(warned) == [9, 11]
    assert refused[5].startswith("axis 5 (board 2 axis 1): joint encoder MagnetMissing")
    assert "deg at rest, outside its travel of +-25.0 deg" in refused[7]
    assert "recalibrate its zero" in refused[7]
    assert "parity errors in 1.0%" in warned[11]
    assert all("\n" not in line for line in [*refused.values(), *warned.values()])
    assert math.isnan(report.rest_rad[5])


async def test_daemon_refuses_a_lost_magnet_at_connect(tmp_path: Path) -> None:
    async with running(tmp_path, link="emu://?seed=1&faults=magnet_loss=5@0") as (_, c):
        st = await ok(c, op="status")
        assert st["state"] == "fault" and "CHECK_FAILED" in st["faults"]
        assert "axis 5 (board 2 axis 1): joint encoder MagnetMissing" in st["reason"]
        assert st["startup_check"]["refused"][0].startswith("axis 5 ")
        assert await error(c, op="enable") is not None  # nothing moves
        await ok(c, op="clear-fault")  # still no magnet: checked again, refused again
        st = await ok(c, op="status")
        assert st["state"] == "fault" and "axis 5" in st["reason"]


async def test_daemon_refuses_a_calibration_whose_zero_moved(tmp_path: Path) -> None:
    cal = read_calibration(shipped_calibration())
    axes = list(cal.axes)
    axes[7] = replace(axes[7], zero_offset_counts=(axes[7].zero_offset_counts + 120.0) % 1024)
    moved = tmp_path / "moved.cal.json"
    write_calibration(moved, replace(cal, axes=tuple(axes)))
    cfg = daemon_config(tmp_path, calibration=moved)
    async with running(tmp_path, cfg=cfg) as (_, c):
        st = await ok(c, op="status")
        assert st["state"] == "fault", st["reason"]
        assert st["reason"].startswith("check failed: axis 7 (board 2 axis 3): reads")
        assert len(st["startup_check"]["refused"]) == 1


async def test_daemon_reports_a_clean_check_in_status(tmp_path: Path) -> None:
    async with running(tmp_path) as (_, c):
        st = await ok(c, op="status")
        assert st["state"] == "idle"
        assert st["startup_check"]["refused"] == [] and st["startup_check"]["cycles"] == 100
        rest = st["startup_check"]["rest_rad"]
        assert len(rest) == 24 and max(abs(x) for x in rest) < math.radians(5.0)


def test_lost_magnet_refused_in_real_time_over_a_pty(tmp_path: Path) -> None:
    sock = tmp_path / "fo.sock"
    with emulator_process(1, "magnet_loss=13@0", realtime=True) as link:
        proc = _daemon(tmp_path, link)
        try:
            st = _wait(sock, proc, {"fault", "idle"}, 60)
            assert st["state"] == "fault", st["reason"]
            assert "axis 13 (board 4 axis 1): joint encoder" in st["reason"]
            assert json.dumps(_request(sock, "status")["startup_check"]).count("axis 13") == 1
        finally:
            stop_process(proc, timeout=30)
    text = (tmp_path / "daemon.log").read_text()
    lines = [ln for ln in text.splitlines() if "start-up check" in ln]
    assert len(lines) == 1 and "axis 13" in lines[0], text[-2000:]


def test_without_a_calibration_file_a_far_joint_only_warns() -> None:
    cal = AxisCalibration()
    angles = np.zeros(24)
    angles[7] = math.radians(40.0)
    report = judge(words_at(angles, cal), cal, 4, calibrated=False)
    assert report.refusals == [] and [f.axis for f in report.warnings] == [7]
    assert "nominal zero (no calibration file)" in report.warnings[0].line
