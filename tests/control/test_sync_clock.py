"""SYNC time from the counter: the line under the arrival times."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.control.sync_clock import SyncClock

P = 0.001


def _arrivals(n: int, rng: np.random.Generator, period: float = P) -> list[tuple[int, float]]:
    """(periods since the last, arrival) with positive delays, bursts and skipped SYNCs."""
    out, k = [], 0
    for _ in range(n):
        step = 2 if rng.random() < 0.01 else 1
        k += step
        delay = 20e-6 + rng.exponential(30e-6)
        if rng.random() < 0.05:
            delay += rng.uniform(0.001, 0.003)  # a stall: frames arrive in a burst
        out.append((step, 1.0 + k * period + delay))
    return out


def test_time_follows_the_counter_not_the_arrivals() -> None:
    rng = np.random.default_rng(3)
    clock = SyncClock(0.94e-3, 1.0, window=32)  # a period estimate 6 % off, as seen after stalls
    k, worst = 0, 0.0
    for step, arrival in _arrivals(3000, rng):
        k += step
        t = clock.advance(step, arrival)
        if k > 200:
            worst = max(worst, abs(t - (1.0 + k * P)))
    assert clock.period_s == pytest.approx(P, rel=2e-4)
    assert worst < 100e-6  # arrivals jitter by up to 3 ms


def test_drifting_module_clock_is_tracked() -> None:
    rng = np.random.default_rng(4)
    period = P * (1 + 80e-6)  # the bridge's crystal 80 ppm fast
    clock = SyncClock(P, 1.0)
    k = 0
    for step, arrival in _arrivals(20000, rng, period):
        k += step
        t = clock.advance(step, arrival)
    assert clock.period_s == pytest.approx(period, rel=5e-6)
    assert abs(t - (1.0 + k * period)) < 100e-6


def test_fixed_period_keeps_its_period() -> None:
    clock = SyncClock(P, 0.0, fixed_period=True)
    for k in range(1, 200):
        clock.advance(1, k * P * 1.01)
    assert clock.period_s == P
