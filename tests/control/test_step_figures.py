"""bench/control.py's step scoring per axis (``--per-axis``): the lists agree with the
worst-axis figures the targets are judged on."""

from __future__ import annotations

import numpy as np

from bench.control import step_figures
from fo_firmware_host.control.axis_model import RAD_PER_COUNT

DT = 0.003


def test_per_axis_settling_agrees_with_the_worst_axis_and_marks_the_unsettled() -> None:
    n = round(2.6 / DT)
    ts = np.arange(1, n + 1) * DT
    q = np.full((n, 3), 0.2)
    q[:33, 0] = 0.0  # axis 0 reaches the band after 33 samples (99 ms), then rests
    q[:100, 1] = 0.2 - 3 * RAD_PER_COUNT  # axis 1: 300 ms, 0.5 count short after
    q[100:, 1] = 0.2 - 0.5 * RAD_PER_COUNT
    q[::2, 2] = 0.2 + 1.5 * RAD_PER_COUNT  # axis 2 hunts out of the band to the end
    q[-1, 2] = 0.2 + 1.5 * RAD_PER_COUNT
    figs = step_figures(ts, q, DT, per_axis=True)
    settle = figs["step_settling_ms_axes"]
    assert settle[:2] == [99.0, 300.0] and settle[2] is None
    assert figs["step_unsettled_axes"] == 1
    np.testing.assert_allclose(figs["step_final_error_counts_axes"], [0.0, -0.5, 1.5])
    assert figs["step_hunting_amplitude_counts_axes"][2] == 0.75
    alone = step_figures(ts, q[:, :2], DT, per_axis=True)
    assert alone["step_settling_ms"] == max(alone["step_settling_ms_axes"]) == 300.0
    assert "step_settling_ms_axes" not in step_figures(ts, q, DT)  # only when asked
