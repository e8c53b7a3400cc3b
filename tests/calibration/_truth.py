"""Compare calibration results with the emulated plant's ground truth."""

from __future__ import annotations

import math
from typing import Any

from fo_firmware_host.calibration.fits import wrap_counts


def errors(
    truth: dict[str, Any], zero: float, direction: int, backlash: float, coulomb: float
) -> dict[str, float]:
    """Zero error (counts), direction ok (1/0), backlash and Coulomb relative errors."""
    return {
        "zero_counts": float(wrap_counts(zero - truth["zero_offset_counts"])),
        "direction_ok": float(direction == truth["direction"]),
        "backlash_rel": backlash / math.radians(truth["backlash_deg"]) - 1.0,
        "coulomb_rel": coulomb / truth["sliding_tension_N"] - 1.0,
    }


def assert_within_targets(truth: dict[str, Any], entry: Any) -> None:
    """A calibrated axis (a calibration file's ``AxisEntry``) against its truth: zero within
    1 count, direction right, backlash within 15 %, Coulomb (mean of +/-) within 20 %."""
    got = errors(truth, entry.zero_offset_counts, entry.direction, entry.backlash_rad,
                 0.5 * (entry.coulomb_pos_n + entry.coulomb_neg_n))
    assert abs(got["zero_counts"]) <= 1.0, got
    assert got["direction_ok"] == 1.0, got
    assert abs(got["backlash_rel"]) <= 0.15, got
    assert abs(got["coulomb_rel"]) <= 0.20, got
