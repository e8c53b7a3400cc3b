"""bench/machine.py: the machine's floor figures (stalls, wake-up lateness, speed)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench.machine import PERIOD_S, speed_us, stall_figures, wake_figures

BENCH = Path(__file__).resolve().parents[2] / "bench" / "machine.py"


def test_stall_gaps_are_counted_per_second_over_each_threshold() -> None:
    """Five gaps in 2 s spun: each counted once over every threshold it passes."""
    out = stall_figures(np.array([25.0, 60.0, 150.0, 250.0, 1500.0]), 2.0)
    assert [out[f"over_{g}_us_per_s"] for g in (20, 50, 100, 200, 1000)] == [
        2.5, 2.0, 1.5, 1.0, 0.5]
    assert out["max_us"] == 1500.0
    assert out["lost_fraction"] == pytest.approx(1985e-6 / 2.0)
    assert stall_figures(np.array([]), 1.0)["max_us"] == 0.0


def test_wake_lateness_share_over_50_us() -> None:
    late = np.concatenate([np.full(990, 10.0), np.full(10, 400.0)])
    out = wake_figures(late)
    assert out["wakeups"] == 1000
    assert out["late_p50_us"] == 10.0 and out["late_max_us"] == 400.0
    assert out["over_50_us_fraction"] == pytest.approx(0.01)
    assert out["over_period_per_min"] == 0.0
    late[:3] = 1500.0  # three wake-ups a whole period late in 1000 periods (1 s)
    assert wake_figures(late)["over_period_per_min"] == 180.0


def test_speed_is_a_positive_median() -> None:
    assert speed_us(rounds=3) > 0.0


def test_a_wake_case_runs_in_its_own_process_and_says_what_was_refused() -> None:
    """One child case: at most one wake-up a period (the warm-up's 100 left out), never
    early, and a refusal (not root) named rather than a failure."""
    out = subprocess.run([sys.executable, str(BENCH), "--case", "wake", "--cpus", "0",
                          "--seconds", "0.4"], capture_output=True, text=True, timeout=60,
                         check=True)
    figures = json.loads(out.stdout)
    assert figures["case"] == "wake" and figures["cpu"] == 0
    assert 0 < figures["wakeups"] <= round(0.4 / PERIOD_S) - 100
    assert figures["late_p50_us"] >= 0.0
    assert isinstance(figures["refused"], list)


def test_period_jitter_is_the_change_of_lateness_between_wake_ups() -> None:
    """A steady lateness is no jitter; one wake-up 300 us later than the others makes two
    periods 300 us off (the one into it and the one out of it)."""
    steady = wake_figures(np.full(1000, 40.0))
    assert steady["jitter_p99_us"] == 0.0
    late = np.full(1000, 40.0)
    late[::50] = 340.0  # 20 wake-ups: 40 of 999 periods off by 300 us
    assert wake_figures(late)["jitter_p99_us"] == 300.0


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_wake_case_reports_the_same_figures() -> None:
    out = subprocess.run([sys.executable, str(BENCH), "--case", "wake, C", "--cpus", "0",
                          "--seconds", "0.4"], capture_output=True, text=True, timeout=60,
                         check=True)
    figures = json.loads(out.stdout)
    assert figures["wakeups"] == round(0.4 / PERIOD_S) - 100
    assert 0.0 <= figures["late_p50_us"] <= figures["late_max_us"]
