"""Counts <-> radians with wrap, drive conversion, invalid-sample gating."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.control.axis_model import (
    RAD_PER_COUNT,
    AxisCalibration,
    SampleGate,
    counts_to_rad,
    current_to_tension,
    rad_to_counts,
    tension_to_current,
)


def test_counts_to_rad_wraps_around_zero_offset() -> None:
    cal = AxisCalibration()
    cal.zero_offset_counts[:] = 1020.5
    counts = np.full(24, 3)  # 7 counts above the zero, across the 1023/0 wrap
    np.testing.assert_allclose(counts_to_rad(counts, cal), 7 * RAD_PER_COUNT)
    counts[:] = 1010
    np.testing.assert_allclose(counts_to_rad(counts, cal), -10 * RAD_PER_COUNT)
    cal.zero_offset_counts[:] = 0.0  # bin centre: count 0 means 0.5 counts above the zero
    np.testing.assert_allclose(counts_to_rad(np.zeros(24, int), cal), 0.5 * RAD_PER_COUNT)
    np.testing.assert_allclose(counts_to_rad(np.full(24, 1023), cal), -0.5 * RAD_PER_COUNT)


def test_direction() -> None:
    cal = AxisCalibration()
    cal.direction[::2] = -1.0
    q = counts_to_rad(cal.zero_offset_counts + 10, cal)
    assert np.all(q[::2] < 0) and np.all(q[1::2] > 0)


@pytest.mark.parametrize("zero", [0.0, 5.3, 511.0, 1000.9, 1023.99])
def test_round_trip(zero: float) -> None:
    cal = AxisCalibration()
    cal.zero_offset_counts[:] = zero
    cal.direction[1::3] = -1.0
    q = np.linspace(-0.436, 0.436, 24)
    counts = rad_to_counts(q, cal)
    assert np.all((counts >= 0) & (counts < 1024))
    assert np.max(np.abs(counts_to_rad(counts, cal) - q)) <= RAD_PER_COUNT / 2 + 1e-9
    every = np.arange(1024)
    for c in (every[:24], every[1000:1024]):
        np.testing.assert_array_equal(rad_to_counts(counts_to_rad(c, cal), cal), c)


def test_one_count_is_0_3516_deg() -> None:
    assert np.degrees(RAD_PER_COUNT) == pytest.approx(0.3516, abs=1e-4)


def test_drive_conversion_in_one_place() -> None:
    cal = AxisCalibration()
    i = tension_to_current(np.full(24, 2.0), cal)
    np.testing.assert_allclose(i, 2.0 * cal.capstan_radius_m / (cal.kt_nm_per_a * cal.gear_ratio))
    np.testing.assert_allclose(current_to_tension(i, cal), 2.0)


def test_validation_rejects_bad_calibration() -> None:
    cal = AxisCalibration()
    cal.zero_offset_counts[0] = 1024.0
    with pytest.raises(ValueError, match="zero_offset"):
        cal.validated()
    cal = AxisCalibration()
    cal.direction[0] = 0.5
    with pytest.raises(ValueError, match="direction"):
        cal.validated()


def test_invalid_samples_freeze_then_fault_only_that_axis() -> None:
    gate = SampleGate(max_invalid=4)
    valid = np.ones(24, dtype=bool)
    q, frozen = gate.update(np.full(24, 0.1), valid)
    assert not frozen.any()
    valid[9] = False
    for k in range(3):
        q, frozen = gate.update(np.full(24, 0.2 + k), valid)
        assert frozen[9] and frozen.sum() == 1
        assert q[9] == 0.1  # held at the last valid sample
        assert q[0] == 0.2 + k
        assert not gate.faulted.any()
    gate.update(np.full(24, 0.3), valid)
    assert gate.faulted[9] and gate.faulted.sum() == 1
    gate.update(np.full(24, 0.3), np.ones(24, dtype=bool))
    assert gate.faulted[9]  # latched
    gate.clear()
    assert not gate.faulted.any()


def test_intermittent_invalid_does_not_fault() -> None:
    gate = SampleGate(max_invalid=3)
    valid = np.ones(24, dtype=bool)
    for k in range(30):
        valid[2] = k % 3 != 0  # one in three bad, never three in a row
        gate.update(np.zeros(24), valid)
    assert not gate.faulted.any()
