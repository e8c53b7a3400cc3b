"""bench/soak.py's per-tick figures: the heartbeat phase at classic CAN's 3 ms SYNC as at 1 ms."""

from __future__ import annotations

import numpy as np
import pytest

from bench.soak import heartbeat_figures


@pytest.mark.parametrize("period", [1e-3, 3e-3])
def test_late_ticks_where_heartbeats_are_read_are_found_at_any_sync_rate(period: float) -> None:
    """Every late tick is the one that read the boards' 100 ms heartbeat: all of them fall
    at the heartbeat's phase (at 3 ms a heartbeat comes every 33.3 SYNCs, so a phase counted
    in SYNCs mod 100 would spread them over three phases and find a third)."""
    t = 10.0 + np.arange(round(5.0 / period)) * period
    uptime = (np.floor((t - 10.0) / 0.1 + 1e-9) * 100).astype(np.int64)
    beat = np.flatnonzero(np.diff(uptime) != 0) + 1
    late = np.zeros(len(t), dtype=bool)
    late[beat] = True
    latency = np.where(late, 900e-6, 200e-6)
    out = heartbeat_figures(t, late, latency, uptime, period)
    assert out["late"] == len(beat) == 49
    assert out["late_share_at_heartbeat"] == 1.0
