"""The calibration file: round trip, refusals, dry run, backup, controller arrays."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.calibration.file import (
    AxisEntry,
    Calibration,
    check_matches,
    read_calibration,
    to_axis_calibration,
    to_json,
    write_calibration,
)
from protocol.errors import FileFormatError

BOARDS = ((1, 101), (2, 202), (3, 303), (4, 404), (5, 505), (6, 606))


def sample_cal(n: int = 24) -> Calibration:
    axes = [
        AxisEntry(
            a,
            zero_offset_counts=(a * 97.3) % 1024,
            direction=-1 if a % 3 else 1,
            motor_counts_per_rad=3712.5,
            motor_zero_counts=-12.25 * a,
            backlash_rad=0.01 + 0.001 * a,
            coulomb_pos_n=1.5,
            coulomb_neg_n=1.4,
            viscous_pos_n_s_per_rad=0.02,
            quality={"zero_noise_counts": 0.3},
        )
        for a in range(n)
    ]
    axes[7] = AxisEntry(7, status="failed", reason="axis 7: MagnetMissing: no field")
    return Calibration(BOARDS, tuple(axes), "0.1.0", "2024-05-01T12:00:00Z")


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "module.cal.json"
    cal = sample_cal()
    write_calibration(path, cal)
    back = read_calibration(path)
    assert back.axes == cal.axes and back.boards == cal.boards
    assert back.source == str(path)
    assert list(back.usable).count(False) == 1 and not back.usable[7]


def test_to_axis_calibration_fills_the_controller_arrays(tmp_path: Path) -> None:
    cal = sample_cal()
    ac = to_axis_calibration(cal)
    assert np.allclose(ac.zero_offset_counts[:3], [0.0, 97.3, 194.6])
    assert ac.direction[1] == -1 and ac.direction[0] == 1
    assert ac.motor_counts_per_rad[0] == 3712.5
    assert ac.backlash_rad[5] == pytest.approx(0.015)
    with pytest.raises(FileFormatError, match="needs 24"):
        to_axis_calibration(sample_cal(8))


def test_dry_run_writes_nothing_and_backup_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "module.cal.json"
    data = write_calibration(path, sample_cal(), dry_run=True)
    assert not path.exists() and list(tmp_path.iterdir()) == []
    assert json.loads(data)["format"] == "fo-calibration"
    write_calibration(path, sample_cal())
    first = path.read_bytes()
    cal2 = sample_cal()
    cal2 = Calibration(cal2.boards, cal2.axes, "0.1.0", "2024-05-02T08:00:00Z")
    write_calibration(path, cal2)
    assert (tmp_path / "module.cal.json~").read_bytes() == first
    assert read_calibration(path).created == "2024-05-02T08:00:00Z"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(version=2), "version"),
        (lambda d: d["axes"][3].update(direction=0), "axes[3].direction"),
        (lambda d: d["axes"][2].update(zero_offset_counts=1024.0), "axes[2].zero_offset_counts"),
        (lambda d: d["axes"][1].pop("backlash_rad"), "axes[1].backlash_rad"),
        (lambda d: d["boards"][0].update(serial="x"), "boards[0]"),
        (lambda d: d["axes"][0].update(coulomb_pos_n=1.6), "crc32"),
    ],
)
def test_bad_files_refused_with_one_line(tmp_path: Path, edit, message: str) -> None:
    path = tmp_path / "c.json"
    doc = to_json(sample_cal())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError) as info:
        read_calibration(path)
    text = str(info.value)
    assert "\n" not in text and str(path) in text and message in text


def test_truncated_file_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    write_calibration(path, sample_cal())
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(FileFormatError, match="not valid JSON"):
        read_calibration(path)


def test_serial_mismatch_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    write_calibration(path, sample_cal())
    cal = read_calibration(path)
    check_matches(cal, list(BOARDS))
    check_matches(cal, dict(BOARDS))
    other = [*BOARDS[:2], (3, 999), *BOARDS[3:]]
    with pytest.raises(FileFormatError, match="board 3 is serial 999, the file expects serial 303"):
        check_matches(cal, other)
    with pytest.raises(FileFormatError, match="board 6 is absent"):
        check_matches(cal, list(BOARDS[:5]))
