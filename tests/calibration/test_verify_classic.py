"""verify over classic CAN with a few ms more command delay than its law's tuning."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from fo_firmware_host.calibration.file import write_calibration
from fo_firmware_host.emulated import calibration_from_truth
from hil_mock.module import serial_numbers
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json


def test_verify_on_classic_can_holds_at_a_longer_command_delay(tmp_path: Path) -> None:
    """Lockstep, every command held 3.5 ms on its way down (it lands two or three SYNCs
    after its sample, as behind a slow adapter): with the classic law's own gains and its
    stall push, seed 5's axes 13 and 17 limit-cycled through verify's holds (hold error
    7.2 and 6.2 deg against the 2 deg tolerance) with a perfect calibration."""
    seed, axes = 5, (13, 17)
    path = tmp_path / "cal.json"
    write_calibration(path, calibration_from_truth(truth_json(load_plant(None, seed)),
                                                   serial_numbers(seed, 6)))
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "calibrate", "verify", "--yes", "--quiet",
         "--json", "--link", f"emu://?seed={seed}&link=classic&faults=delay.down=0.0035",
         "--axes", ",".join(map(str, axes)), "-o", str(path)],
        capture_output=True, text=True, timeout=300.0, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    held = {a["axis"]: a["verify_hold_error_rad"] for a in report["axes"] if a["axis"] in axes}
    assert set(held) == set(axes) and max(held.values()) < 0.035, held
