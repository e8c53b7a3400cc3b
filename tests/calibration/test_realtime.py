"""`fo calibrate` in real time: over a pty to a separate `fo emulate` process, and on
``emu://?realtime=1``, against ground truth (short runs: two axes of two boards at once).

Real time on a shared 2-core machine is noisy: the runs ask for SCHED_FIFO (refused
gracefully where not allowed) and the assertions are the calibration targets, not
timings. Every wait is bounded (subprocess timeouts).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from fo_firmware_host.calibration.file import read_calibration
from fo_firmware_host.emulated import emulator_process
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json
from tests.calibration._truth import assert_within_targets

ROOT = Path(__file__).resolve().parents[2]
SEED = 5
AXES = (0, 5)  # boards 1 and 2, driven at once


def calibrate(tmp: Path, link: str, *steps: str) -> tuple[int, dict[str, Any], str]:
    """`fo calibrate STEP --realtime` in its own process: (exit code, report, stderr)."""
    out = tmp / "cal.json"
    argv = [sys.executable, "-m", "tools.cli", "calibrate", *steps, "--yes", "--quiet", "--json",
            "--realtime", "--link", link, "--axes", ",".join(map(str, AXES)),
            "--parallel", "2", "-o", str(out)]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines = proc.stdout.strip().splitlines()
    report = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}
    return proc.returncode, report, proc.stderr


def test_all_over_a_pty_to_fo_emulate_within_targets(tmp_path: Path) -> None:
    with emulator_process(SEED, realtime=True) as link:
        rc, report, err = calibrate(tmp_path, link, "all")
    assert rc == 0, err[-2000:]
    assert [v["axis"] for v in report["axes"] if v["passed"]] == list(AXES)
    cal = read_calibration(tmp_path / "cal.json")
    truth = truth_json(load_plant(None, SEED, len(cal.axes)))["axes"]
    for a in AXES:
        assert_within_targets(truth[a], cal.axes[a])


def test_check_and_direction_on_emu_realtime(tmp_path: Path) -> None:
    rc, report, err = calibrate(tmp_path, f"emu://?seed={SEED}&realtime=1", "direction")
    assert rc == 0, err[-2000:]
    truth = truth_json(load_plant(None, SEED, 24))["axes"]
    verdicts = {v["axis"]: v for v in report["axes"]}
    for a in AXES:
        assert verdicts[a]["passed"], verdicts[a]
        assert verdicts[a]["direction"] == truth[a]["direction"], (a, verdicts[a])
