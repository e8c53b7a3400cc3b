"""Every user flow over CAN: `fo calibrate`, the daemon and `fo monitor` over classic CAN
behind `fo emulate --slcan` in another process, in real time; `fo monitor` over a
serial pty to a separate `fo emulate --serial` (issue 12.7).

Real time across processes on a shared 2-core machine: the runs ask for SCHED_FIFO
where they can, assertions are targets and counts with margins, never timings, and
every wait is bounded.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from fo_firmware_host.calibration.file import read_calibration
from fo_firmware_host.daemon.workers import die_with_parent
from fo_firmware_host.emulated import (
    data_dir,
    emulator_process,
    shipped_calibration,
    start_emulator,
    stop_process,
)
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json
from protocol.schema import CLASSIC_SYNC_HZ
from tests.calibration._truth import assert_within_targets
from tests.daemon.test_realtime_pty import _request, _wait
from tools.dbc import build_database

ROOT = Path(__file__).resolve().parents[2]
SEED = 5
AXES = (0, 5)  # boards 1 and 2, driven at once
DAEMON_SEED = 1  # the shipped calibration's module


def fo(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    """`fo ARGS` in its own process."""
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def last_json(text: str) -> dict[str, Any]:
    lines = text.strip().splitlines()
    return json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}


def test_calibrate_all_over_slcan_within_targets(tmp_path: Path) -> None:
    """The whole procedure over classic CAN in real time, behind `fo emulate --slcan` in
    another process, at the module's own SYNC rate (no rate given anywhere), two axes of
    two boards at once: every target met (zero 1 count, direction, backlash 15 %, Coulomb
    20 %) and verify passed. Commands land two SYNCs after their sample there (one more
    than in lockstep); all 24 axes are measured by ``bench/calibrate.py --slcan``."""
    out = tmp_path / "cal.json"
    with emulator_process(SEED, realtime=True, link="slcan") as link:
        assert link.startswith("can://slcan/")
        done = fo("calibrate", "all", "--yes", "--quiet", "--json", "--realtime", "--link",
                  link, "--axes", ",".join(map(str, AXES)), "--parallel", "2", "-o", str(out))
    report = last_json(done.stdout)
    verdicts = {v["axis"]: v for v in report.get("axes", [])}
    assert done.returncode == 0, (done.stderr[-2000:], [
        (a, v["failed_step"], v["error"], v["reason"]) for a, v in verdicts.items()])
    assert report["sync_hz"] == pytest.approx(CLASSIC_SYNC_HZ, rel=0.02)  # read, not assumed
    cal = read_calibration(out)
    truth = truth_json(load_plant(None, SEED, len(cal.axes)))["axes"]
    for a in AXES:
        assert_within_targets(truth[a], cal.axes[a])


def test_calibrate_all_on_classic_can_lockstep_within_targets(tmp_path: Path) -> None:
    """The whole procedure on the classic layout and bus timing, simulated time, the SYNC
    rate the link's own (``emu://?link=classic``: 333 Hz, read by the tool). Seed 0's axes
    0, 6 and 7 failed the cable step when its servo was tuned for 1 kHz. With every
    command held 3 ms on its way down (it lands after the next SYNC, as over slcan in real
    time) seed 5's axes 3 and 19 failed ("no sliding phase": the sweeps reversed before
    the joint broke free, then it stick-slipped), and their pushes never stalled on a
    stop (no stiffness probe). Seed 6's axes 9 and 19 at that delay: axis 9 failed verify
    (its sweep's approach to 0 limit-cycled across its 3.7 deg gap: the friction
    feedforward ran on the joint's error) and axis 19's 0.57 deg backlash read -17 % (the
    gearbox friction left in the tension while the motor crept)."""
    delayed = "&faults=delay.down=0.003"
    cases = ((SEED, AXES, ""), (0, (0, 6, 7), ""), (SEED, (3, 19), delayed), (6, (9, 19), delayed))
    for i, (seed, axes, faults) in enumerate(cases):
        out = tmp_path / f"cal{i}.json"
        done = fo("calibrate", "all", "--yes", "--quiet", "--json", "--link",
                  f"emu://?seed={seed}&link=classic{faults}", "--axes",
                  ",".join(map(str, axes)), "--parallel", "3", "-o", str(out))
        assert done.returncode == 0, done.stderr[-2000:]
        assert last_json(done.stdout)["sync_hz"] == pytest.approx(CLASSIC_SYNC_HZ, rel=0.01)
        cal = read_calibration(out)
        truth = truth_json(load_plant(None, seed, len(cal.axes)))["axes"]
        for a in axes:
            assert_within_targets(truth[a], cal.axes[a])


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_monitor_over_slcan_writes_logs_python_can_and_cantools_decode(
        tmp_path: Path, suffix: str) -> None:
    log = tmp_path / f"bus{suffix}"
    with emulator_process(SEED, realtime=True, link="slcan", sync_hz=100.0) as link:
        done = fo("monitor", link, "--json", "--duration", "1.5", "--log", str(log),
                  timeout=120.0)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = last_json(done.stdout)["summary"]
    assert summary["recorded"] >= 100 and summary["link"]["decode_errors"] == 0
    frames = [m for m in can.LogReader(str(log)) if not m.is_error_frame]
    assert len(frames) == summary["recorded"]  # every frame the monitor saw is in the log
    db = cantools.database.Database()
    db.add_dbc_string(build_database(boards=6).as_dbc_string())
    names: set[str] = set()
    for m in frames:
        assert not m.is_fd and m.dlc <= 8  # classic CAN on the wire
        message = db.get_message_by_frame_id(m.arbitration_id)
        decoded = message.decode(bytes(m.data))
        names.add(message.name)
        if message.name == "FeedbackAngles_1":
            assert 0.0 <= decoded["angle_0"] < 360.0  # degrees, not raw words
    assert {"Sync", "FeedbackAngles_1", "FeedbackMotor_6", "Heartbeat_3"} <= names


def test_monitor_over_a_serial_pty_to_fo_emulate() -> None:
    """Issue 12.7: every frame decoded, none dropped (loose counts: a loaded machine; the
    emulator real-time: at load 18 without, 41 SYNCs came in the 2 s)."""
    with emulator_process(SEED, realtime=True, sync_hz=200.0) as link:
        done = fo("monitor", link, "--json", "--duration", "2", timeout=120.0)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = last_json(done.stdout)["summary"]
    by_type = summary["by_type"]
    assert by_type.get("Sync", 0) >= 100 and by_type.get("Feedback", 0) >= 6 * 100
    stats = summary["link"]
    assert stats["crc_errors"] == 0 and stats["decode_errors"] == 0
    assert stats["seq_gaps"] == 0 and stats["rx_overflows"] == 0
    assert summary["per_s"] > 0 and summary["seconds"] >= 1.5


def test_daemon_over_slcan_enable_goto_estop_clear(tmp_path: Path) -> None:
    """`fo daemon` on classic CAN (the classic law, 333 Hz) behind `fo emulate --slcan`: no
    `[control]` in its file, the rate and silence come from the link's kind."""
    sock = tmp_path / "fo.sock"
    with emulator_process(DAEMON_SEED, realtime=True, link="slcan",
                          sync_hz=CLASSIC_SYNC_HZ) as link:
        cfg = tmp_path / "daemon.toml"
        cfg.write_text(
            "version = 1\n"
            f"link = {json.dumps(link)}\n"
            f"calibration = {json.dumps(str(shipped_calibration(DAEMON_SEED)))}\n"
            f"tables = {json.dumps(str(data_dir()))}\n"
            'table = "demo_shapes.fot"\n\n'
            f"[api]\nsocket = {json.dumps(str(sock))}\n")
        with (tmp_path / "daemon.log").open("w") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "tools.cli", "daemon", "--config", str(cfg),
                 "--no-telemetry", "--shape-hz", "0", "--no-correction", "--realtime"],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=die_with_parent)
        try:
            _wait(sock, proc, {"idle"}, 60)
            _request(sock, "enable")
            _wait(sock, proc, {"enabled"}, 20)
            _request(sock, "goto-shape", shape="bowl", duration_s=1.0)
            time.sleep(1.5)
            _request(sock, "estop")
            assert _wait(sock, proc, {"estop"}, 10)["state"] == "estop"
            _request(sock, "clear-fault")
            _wait(sock, proc, {"idle"}, 30)
        finally:
            stop_process(proc, timeout=30)
    assert proc.returncode == 0, (tmp_path / "daemon.log").read_text()[-2000:]


def test_calibrate_over_a_bad_adapter_is_one_line_and_stops() -> None:
    """Must hold (issue 14): no such port, a bit rate the bus does not run at, and the
    adapter unplugged mid-run each end `fo calibrate` with exit 2 and one line; the
    unplugged run stops mid-motion (the boards' watchdogs stop the motors)."""
    missing = fo("calibrate", "check", "--yes", "--link",
                 "can://slcan/dev/pts/nonexistent?bitrate=1000000", timeout=60.0)
    lines = missing.stderr.strip().splitlines()
    assert missing.returncode == 2 and len(lines) == 1, missing.stderr
    assert "cannot open the bus" in lines[0]
    with emulator_process(SEED, realtime=True, link="slcan") as link:
        wrong = fo("calibrate", "check", "--yes", "--link",
                   link.replace("bitrate=1000000", "bitrate=500000"), timeout=60.0)
    lines = wrong.stderr.strip().splitlines()
    assert wrong.returncode == 2 and len(lines) == 1, wrong.stderr
    assert "no boards answered" in lines[0] and "bit rate" in lines[0]
    with tempfile.TemporaryDirectory() as tmp:
        truth = Path(tmp) / "truth.json"
        emu, info = start_emulator(SEED, truth, Path(tmp) / "emulate.log", link="slcan",
                                   extra=["--realtime"])
        run = None
        try:
            run = subprocess.Popen(
                [sys.executable, "-m", "tools.cli", "calibrate", "all", "--yes", "--quiet",
                 "--realtime", "--link", str(info["link"]), "--axes", "0", "-o",
                 str(Path(tmp) / "cal.json")], cwd=ROOT, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                preexec_fn=die_with_parent)
            time.sleep(4.0)  # connected and moving (the run takes ~10 s of module time)
            assert run.poll() is None, run.communicate()[1][-2000:]
            emu.kill()  # the adapter is pulled out
            _, err = run.communicate(timeout=30)
        finally:
            stop_process(emu)
            stop_process(run)  # still running only when the test failed
        assert not (Path(tmp) / "cal.json").exists()  # nothing half-written
    lines = err.strip().splitlines()
    assert run.returncode == 2, err
    assert len(lines) == 1 and lines[0].startswith("fo calibrate: error:"), err
