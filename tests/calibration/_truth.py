"""Compare calibration results with the emulated plant's ground truth."""

from __future__ import annotations

from typing import Any

from fo_firmware_host.emulated import truth_errors as errors


def assert_within_targets(truth: dict[str, Any], entry: Any) -> None:
    """A calibrated axis (a calibration file's ``AxisEntry``) against its truth: zero within
    1 count, direction right, backlash within 15 %, Coulomb (mean of +/-) within 20 %."""
    got = errors(truth, entry.zero_offset_counts, entry.direction, entry.backlash_rad,
                 0.5 * (entry.coulomb_pos_n + entry.coulomb_neg_n))
    assert abs(got["zero_counts"]) <= 1.0, got
    assert got["direction_ok"] == 1.0, got
    assert abs(got["backlash_rel"]) <= 0.15, got
    assert abs(got["coulomb_rel"]) <= 0.20, got


__all__ = ["assert_within_targets", "errors"]
