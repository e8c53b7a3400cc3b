"""`fo demo --json`: one summary object; a fault is reported in it and in the exit code.

Lockstep (``--lockstep``: simulated time) and the shipped calibration keep these short;
the measured calibration is covered by test_measured_calibration.py.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.emulated import fo_command

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(300)


def demo(tmp_path: Path, *extra: str) -> tuple[int, dict[str, Any], str]:
    run = subprocess.run(fo_command("demo", "--lockstep", "--shipped-calibration", "--json",
                                    "--shapes", "bowl", "--out", str(tmp_path), *extra),
                         cwd=REPO, capture_output=True, text=True, timeout=280, check=False)
    lines = run.stdout.strip().splitlines()
    assert len(lines) == 1, run.stdout + run.stderr
    return run.returncode, json.loads(lines[0]), run.stderr


def test_demo_json_summary(tmp_path: Path) -> None:
    rc, summary, err = demo(tmp_path)
    assert rc == 0, (summary, err)
    assert summary["calibration"] == "shipped" and summary["faults"] == []
    assert summary["ok"] and summary["wall_s"] > 0 and 0 <= summary["late_fraction"] <= 1
    names = [s["name"] for s in summary["shapes"]]
    assert names == ["bowl", "sphere rho=2.25 (interpolated)"]
    bowl = summary["shapes"][0]
    assert set(bowl) >= {"name", "node_err_mm", "normal_err_deg", "settle_s"}
    assert bowl["node_err_mm"] < 1.0 and bowl["normal_err_deg"] < 1.0
    assert summary["daemon_exit"] == 0


def test_demo_reports_a_fault_and_fails(tmp_path: Path) -> None:
    # board 3 silent from 0.3 s of module time on: the daemon faults, the demo must not clear it
    rc, summary, _ = demo(tmp_path, "--faults", "silence=3@0.3-60")
    assert rc == 1 and not summary["ok"]
    assert summary["faults"] and "board 3" in summary["faults"][0], summary["faults"]
    log = (tmp_path / "daemon.log").read_text()
    assert "clear-fault" not in log  # nobody cleared it
