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
