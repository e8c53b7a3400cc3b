"""bench/control.py's step scoring per axis (``--per-axis``): the lists agree with the
worst-axis figures the targets are judged on; a real-time record (skipped SYNCs) held onto
the lockstep grid scores as the same record taken at every SYNC; the emulator's truth, polled
on its own clock, put onto the host's SYNCs."""

from __future__ import annotations

import numpy as np

from bench.control import centred_mean, hold_on_grid, step_figures, truth_on_grid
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


def test_a_record_with_skipped_syncs_is_held_onto_every_sync() -> None:
    n = round(2.6 / DT)
    full = np.full((n + 1, 2), 0.2)  # SYNC 0 (the step's) .. n
    full[:38, 0] = 0.2 - 2 * RAD_PER_COUNT  # axis 0 into the band at SYNC 38 (114 ms)
    full[:20, 1] = 0.0
    index = np.array([k for k in range(n + 1) if k % 7 not in (3, 4)])  # 2 of 7 skipped
    held = hold_on_grid(index, full[index], n)
    assert held.shape == (n, 2)
    np.testing.assert_array_equal(held[index[1:] - 1], full[index[1:]])  # sampled: as taken
    np.testing.assert_array_equal(held[2], full[2])  # SYNC 3 skipped: SYNC 2's angle held
    np.testing.assert_array_equal(held[3], full[2])  # SYNC 4 too
    np.testing.assert_array_equal(held[4], full[5])
    ts = np.arange(1, n + 1) * DT
    # axis 0 enters the band at SYNC 38, skipped as is 39: seen at 40, the last SYNC out
    # 39 (117 ms) against 37 (111 ms) when every SYNC is sampled
    assert step_figures(ts, full[1:], DT)["step_settling_ms"] == 37 * DT * 1e3
    assert step_figures(ts, held, DT)["step_settling_ms"] == 39 * DT * 1e3


def test_the_centred_mean_spreads_a_flicker_without_lag() -> None:
    q = np.full((50, 2), 0.2)
    q[20, 0] += 5 * RAD_PER_COUNT  # one sample 5 counts out
    q[30:, 1] = 0.3  # a step at row 30
    m = centred_mean(q, 5)
    assert m.shape == q.shape
    np.testing.assert_allclose(m[18:23, 0], 0.2 + RAD_PER_COUNT)  # 1 count over 5 rows
    np.testing.assert_allclose(m[[17, 23], 0], 0.2)
    np.testing.assert_allclose(m[:, 1][[27, 28, 29, 30, 31, 32]],
                               [0.2, 0.22, 0.24, 0.26, 0.28, 0.3])  # centred on row 30
    np.testing.assert_allclose(m[[0, -1], 1], [0.2, 0.3])  # the ends repeated


def test_polled_truth_lands_on_the_hosts_syncs_by_the_shortest_round_trip() -> None:
    """Answers stamped with the module's clock (100 s behind the host's), each taken between
    its request and its arrival: the shortest round trip fixes the offset, so the angles
    land on the SYNC grid as taken (within that trip), and the gaps are reported."""
    offset, period, t_step = 100.0, DT, 500.0
    rows = []
    for k in range(400):  # every 4 ms from 0.1 s before the step, 30 ms late from the 200th
        sent = t_step - 0.1 + 0.004 * k + (0.03 if k >= 200 else 0.0)
        trip = 0.0004 if k == 50 else 0.002 + 0.001 * (k % 3)
        taken = sent + 0.5 * trip  # the module's time of the answer, on the host's clock
        angle = 0.0 if taken < t_step + 0.05 else 0.2  # "arrives" 50 ms after the step
        rows.append((sent, sent + trip, taken - offset, [angle, -angle]))
    n = round(1.4 / period)
    q, gaps = truth_on_grid(rows, t_step, period, n)
    t = t_step + np.arange(1, n + 1) * period
    first = int(np.argmax(q[:, 0] > 0.1))
    assert 0.05 <= t[first] - t_step <= 0.05 + 0.004 + 0.0015  # one poll late at most
    np.testing.assert_array_equal(q[:, 1], -q[:, 0])
    assert np.count_nonzero(gaps > 0.01) == 1 and gaps.max() >= 0.03
