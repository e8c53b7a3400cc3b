"""Per-axis recalibration merged into an existing file (`fo calibrate STEP --axes N -o FILE`).

The file is the shipped seed-1 calibration (24 good axes, made from the truth of
``emu://?seed=1``); a run on one axis must renew that axis, keep the other 23 as they
were, keep the old file as ``FILE~``, name what changed, and leave a file the daemon
accepts. Simulated time (``emu://``, in process) and real time (over a pty to a
separate `fo emulate` process). Refusals leave the file byte for byte as it was.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration
from fo_firmware_host.calibration.fits import DirectionFit
from fo_firmware_host.calibration.merge import changes, merge_axes
from fo_firmware_host.calibration.procedure import AxisResults
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.emulated import (
    DEMO_SEED,
    daemon_config,
    emulator_process,
    shipped_calibration,
)
from tests.calibration.test_cli import fo
from tests.calibration.test_realtime import ROOT

AXIS = 5


@pytest.fixture
def cal_file(tmp_path: Path) -> Path:
    out = tmp_path / "module.cal.json"
    shutil.copyfile(shipped_calibration(), out)
    return out


def merged(rc_out_err: tuple[int, str, str]) -> dict[str, Any]:
    rc, out, err = rc_out_err
    assert out.strip(), err[-2000:]
    report: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    report["rc"] = rc
    return report


def assert_others_kept(before: Path, after: Path, renewed: set[int]) -> None:
    old, new = read_calibration(before), read_calibration(after)
    assert old.boards == new.boards
    for a, (x, y) in enumerate(zip(old.axes, new.axes, strict=True)):
        if a not in renewed:
            assert x == y, a


def test_cable_on_one_axis_renews_it_and_keeps_the_rest(cal_file: Path, tmp_path: Path) -> None:
    original = cal_file.read_bytes()
    report = merged(fo("calibrate", "cable", "--yes", "--json", "--link",
                       f"emu://?seed={DEMO_SEED}", "--axes", str(AXIS), "-o", str(cal_file)))
    assert report["rc"] == 0 and report["merged"] and report["written"]
    backup = cal_file.with_name(cal_file.name + "~")
    assert backup.read_bytes() == original  # the usual backup
    assert_others_kept(backup, cal_file, {AXIS})
    new = read_calibration(cal_file)
    old = read_calibration(backup)
    assert new.axes[AXIS] != old.axes[AXIS]  # measured again, not copied
    assert new.axes[AXIS].status == "ok"
    keys = {c["key"]: c for c in report["changes"]}
    assert {c["axis"] for c in report["changes"]} == {AXIS}
    assert "backlash_rad" in keys
    c = keys["backlash_rad"]
    assert c["new"] == new.axes[AXIS].backlash_rad and c["old"] == old.axes[AXIS].backlash_rad
    assert c["delta"] == pytest.approx(c["new"] - c["old"])
    # the same module and calibration: the new values stay close to the truth-made ones
    assert abs(keys["zero_offset_counts"]["delta"]) < 1.0
    assert abs(c["delta"]) < 0.15 * c["old"]
    # the daemon takes the merged file (it refuses a file with any failed axis)
    daemon = Daemon(daemon_config(tmp_path, calibration=cal_file))
    daemon._load_calibration()
    assert daemon.calibration_source == str(cal_file)


def test_check_fails_an_axis_without_its_magnet_and_keeps_the_rest(cal_file: Path) -> None:
    report = merged(fo("calibrate", "check", "--yes", "--json", "--quiet", "--link",
                       f"emu://?seed={DEMO_SEED}&faults=magnet_loss={AXIS}@0",
                       "--axes", str(AXIS), "-o", str(cal_file)))
    assert report["rc"] == 1 and report["merged"]
    backup = cal_file.with_name(cal_file.name + "~")
    assert_others_kept(backup, cal_file, {AXIS})
    entry = read_calibration(cal_file).axes[AXIS]
    old = read_calibration(backup).axes[AXIS]
    assert entry.status == "failed" and "MagnetMissing" in entry.reason
    assert entry.backlash_rad == old.backlash_rad  # the old values stay beside the verdict
    first = report["changes"][0]
    assert (first["key"], first["old"], first["new"]) == ("status", "ok", "failed")


def test_a_partial_step_never_revives_a_failed_axis_and_a_new_direction_fails_it(
        cal_file: Path) -> None:
    old = read_calibration(cal_file)
    results = [AxisResults(a) for a in range(len(old.axes))]
    flipped = -old.axes[AXIS].direction
    results[AXIS].direction = DirectionFit(AXIS, flipped, old.axes[AXIS].motor_sign, (5.0, -5.0),
                                           (50.0, -50.0), 3700.0, 0.0)
    new = merge_axes(old, results, [AXIS], "direction", "2026-01-01T00:00:00Z", "test")
    assert new.axes[AXIS].status == "failed" and "rerun cable" in new.axes[AXIS].reason
    assert new.axes[AXIS].direction == flipped
    assert [c.key for c in changes(old, new, [AXIS])] == ["status", "direction", "reason"]
    results[AXIS].direction = DirectionFit(AXIS, flipped, old.axes[AXIS].motor_sign, (5.0, -5.0),
                                           (50.0, -50.0), 3700.0, 0.0)
    again = merge_axes(new, results, [AXIS], "direction", "2026-01-01T00:00:01Z", "test")
    assert again.axes[AXIS].status == "failed"  # direction alone lacks the cable fit
    to_axis_calibration(again)  # still a valid file


@pytest.mark.parametrize("link, axes, expect", [
    (f"emu://?seed={DEMO_SEED + 1}", str(AXIS), "made for another module"),
    (f"emu://?seed={DEMO_SEED}", "24", "--axes: the module has axes 0..23"),
])
def test_refusals_are_one_line_and_leave_the_file(cal_file: Path, link: str, axes: str,
                                                  expect: str) -> None:
    before = sorted(p.name for p in cal_file.parent.iterdir())
    original = cal_file.read_bytes()
    rc, _, err = fo("calibrate", "zero", "--yes", "--link", link, "--axes", axes,
                      "-o", str(cal_file))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and expect in err, err
    assert cal_file.read_bytes() == original
    assert sorted(p.name for p in cal_file.parent.iterdir()) == before  # no backup, no report


def test_a_corrupt_file_is_refused_before_connecting(cal_file: Path) -> None:
    doc = json.loads(cal_file.read_text())
    doc["axes"][3]["backlash_rad"] = 0.01  # an edit: the CRC no longer matches
    cal_file.write_text(json.dumps(doc))
    original = cal_file.read_bytes()
    rc, _, err = fo("calibrate", "cable", "--yes", "--link", "serial:///nonexistent",
                    "--axes", str(AXIS), "-o", str(cal_file))
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "--output: cannot merge" in err and "crc32" in err, err
    assert cal_file.read_bytes() == original


def test_check_merges_in_real_time_over_a_pty(cal_file: Path) -> None:
    with emulator_process(DEMO_SEED, f"magnet_loss={AXIS}@0", realtime=True) as link:
        proc = subprocess.run(
            [sys.executable, "-m", "tools.cli", "calibrate", "check", "--yes", "--quiet",
             "--json", "--realtime", "--link", link, "--axes", f"{AXIS},{AXIS + 1}",
             "-o", str(cal_file)],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
            env={**os.environ, "PYTHONPATH": str(ROOT)})
    report = merged((proc.returncode, proc.stdout, proc.stderr))
    assert report["rc"] == 1 and report["merged"], proc.stderr[-2000:]
    assert_others_kept(cal_file.with_name(cal_file.name + "~"), cal_file, {AXIS, AXIS + 1})
    new = read_calibration(cal_file)
    assert new.axes[AXIS].status == "failed" and new.axes[AXIS + 1].status == "ok"
    assert {c["axis"] for c in report["changes"]} == {AXIS}
