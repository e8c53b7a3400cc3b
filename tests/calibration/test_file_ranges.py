"""A calibration file that passes its CRC is still refused outside plausible physical ranges."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import pytest

from fo_firmware_host.calibration.file import _crc, read_calibration, to_json
from protocol.errors import FileFormatError
from tests.calibration.test_file import sample_cal


def _write_with_crc(path: Path, axis: int, key: str, value: object) -> None:
    """The issue's attack: edit one value and recompute the CRC, so only validation is left."""
    doc = to_json(sample_cal())
    target = doc["axes"][axis]
    (target["drive"] if key in target["drive"] else target)[key] = value
    body = {k: v for k, v in doc.items() if k != "crc32"}
    text = json.dumps(body)  # NaN/inf go out as JSON's NaN/Infinity, as an editor could
    with contextlib.suppress(ValueError):  # no CRC of a non-finite body: keep the old one
        doc["crc32"] = _crc(body)
    path.write_text(text[:-1] + f', "crc32": "{doc["crc32"]}"}}')


@pytest.mark.parametrize(
    ("axis", "key", "value"),
    [
        (3, "gear_ratio", 0.0),
        (3, "gear_ratio", -19.0),
        (5, "joint_limit_rad", 0.0),
        (5, "joint_limit_rad", 7.0),
        (0, "kt_nm_per_a", 1e9),
        (1, "capstan_radius_m", 0.0),
        (2, "tension_max_n", 1e308),
        (4, "pretension_n", float("nan")),
        (6, "gear_ratio", float("inf")),
        (8, "motor_counts_per_rad", float("-inf")),
        (9, "backlash_rad", float("nan")),
    ],
)
def test_implausible_value_refused_naming_file_axis_and_key(
        tmp_path: Path, axis: int, key: str, value: float) -> None:
    path = tmp_path / "module.focal"
    _write_with_crc(path, axis, key, value)
    with pytest.raises(FileFormatError) as info:
        read_calibration(path)
    text = str(info.value)
    assert "\n" not in text
    assert str(path) in text and f"axes[{axis}]" in text and key in text


def test_the_edit_helper_keeps_a_plausible_file_valid(tmp_path: Path) -> None:
    path = tmp_path / "module.focal"
    _write_with_crc(path, 3, "gear_ratio", 21.0)
    assert read_calibration(path).axes[3].drive.gear_ratio == 21.0
