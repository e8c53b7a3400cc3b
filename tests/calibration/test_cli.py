"""`fo calibrate` end to end through the real wire (``emu://``, lockstep) against ground truth.

A full 24-axis ``all`` through the wire takes ~3 min of wall time here, so the tests
calibrate a subset (``--axes``: one healthy axis per seed plus the two faulty ones;
on seed 6 the high-friction, wide-gap axis 9 that once failed the sweep); the bench
(``bench/calibrate.py``) runs every axis of several seeds.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import threading
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json
from tests.calibration._truth import assert_within_targets
from tools.calibrate import parse_axes
from tools.cli import main

HEALTHY = {5: (0,), 6: (9,)}
FAULTS = "faults=magnet_loss=4@0,stuck=13@0"


def fo(*argv: str) -> tuple[int, str, str]:
    """Run `fo` in-process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module", params=[5, 6])
def calibrated(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
               ) -> dict[str, Any]:
    seed = request.param
    tmp = tmp_path_factory.mktemp(f"cli{seed}")
    url = f"emu://?seed={seed}&{FAULTS}"
    axes = ",".join(str(a) for a in sorted({*HEALTHY[seed], 4, 13}))
    rc, out, err = fo("calibrate", "all", "--yes", "--json", "--link", url, "--axes", axes,
                      "--record", str(tmp / "rec"), "-o", str(tmp / "cal.json"))
    report = json.loads(out.strip().splitlines()[-1])
    return {"seed": seed, "url": url, "tmp": tmp, "rc": rc, "err": err, "report": report,
            "axes": axes}


def test_all_calibrates_within_targets_and_flags_faulty_axes(calibrated: dict) -> None:
    report, seed = calibrated["report"], calibrated["seed"]
    assert calibrated["rc"] == 1  # some axis failed: named in the table
    verdicts = {v["axis"]: v for v in report["axes"]}
    assert sorted(verdicts) == parse_axes(calibrated["axes"])
    assert verdicts[4]["error"] == "MagnetMissing" and verdicts[4]["failed_step"] == "check"
    assert verdicts[13]["error"] == "NoMotion" and verdicts[13]["failed_step"] == "direction"
    assert all(verdicts[a]["passed"] for a in HEALTHY[seed]), report["axes"]
    assert "MagnetMissing" in calibrated["err"] and "pass" in calibrated["err"]
    assert report["device"] and report["created"] and report["boards"]
    cal = read_calibration(calibrated["tmp"] / "cal.json")
    truth = truth_json(load_plant(None, seed, 24))["axes"]
    for a in HEALTHY[seed]:
        assert_within_targets(truth[a], cal.axes[a])
    assert not cal.usable[4] and not cal.usable[13] and not cal.usable[2]
    assert "MagnetMissing" in cal.axes[4].reason
    to_axis_calibration(cal)  # the controller accepts it
    reports = list(calibrated["tmp"].glob("fo-calibrate-*.json"))
    assert len(reports) == 1 and json.loads(reports[0].read_text())["axes"] == report["axes"]


def test_fit_dir_reproduces_the_file(calibrated: dict) -> None:
    tmp = calibrated["tmp"]
    rc, out, _ = fo("calibrate", "fit", str(tmp / "rec"), "-o", str(tmp / "refit.json"),
                    "--json", "--quiet")
    assert rc == 1
    assert (tmp / "refit.json").read_bytes() == (tmp / "cal.json").read_bytes()
    refit = json.loads(out.strip().splitlines()[-1])
    assert refit["axes"] == calibrated["report"]["axes"]


def test_verify_accepts_own_file_and_refuses_another_module(calibrated: dict) -> None:
    tmp, seed = calibrated["tmp"], calibrated["seed"]
    if seed != 5:
        pytest.skip("once is enough")
    # same module (same seed: the same serials and plant): the closed-loop check passes
    rc, out, err = fo("calibrate", "verify", "--yes", "--quiet", "--json", "--link",
                      calibrated["url"], "--axes", "0", "-o", str(tmp / "cal.json"))
    assert rc == 0, err
    assert all(v["passed"] for v in json.loads(out.strip().splitlines()[-1])["axes"])
    rc, out, err = fo("calibrate", "verify", "--yes", "--link", "emu://?seed=7",
                      "-o", str(tmp / "cal.json"))
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "made for another module" in lines[0], err


def test_dry_run_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    rc, stdout, err = fo("calibrate", "all", "--yes", "--dry-run", "--json", "--link",
                         f"emu://?seed=5&{FAULTS}", "--axes", "13", "-o", str(out))
    assert rc == 1 and "dry-run: nothing written" in err
    assert json.loads(stdout.strip().splitlines()[-1])["written"] is False
    assert list(tmp_path.iterdir()) == []


def test_refuses_without_confirmation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    rc, _, err = fo("calibrate", "zero", "--link", "emu://?seed=5", "-o", str(tmp_path / "c"))
    assert rc == 2 and "use --yes" in err.strip().splitlines()[-1]
    monkeypatch.setattr("sys.stdin", io.StringIO("n\n"))
    rc, _, err = fo("calibrate", "zero", "--link", "emu://?seed=5", "-o", str(tmp_path / "c"))
    assert rc == 2 and "nothing moved" in err


def test_sigint_stops_motors_and_exits_with_one_line(tmp_path: Path) -> None:
    """A real SIGINT during the run: every motor stopped, exit 2, one line; the handler
    found before the run is back after it (Python's, or SIG_IGN where the test run was
    started in the background of a shell without job control)."""
    before = signal.getsignal(signal.SIGINT)
    timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        rc, _, err = fo("calibrate", "all", "--yes", "--quiet", "--link", "emu://?seed=5",
                          "--axes", "0-3", "-o", str(tmp_path / "cal.json"))
    finally:
        timer.cancel()
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted (SIGINT): every motor stopped" in lines[0], err
    assert not (tmp_path / "cal.json").exists()
    assert signal.getsignal(signal.SIGINT) is before


def test_parse_axes() -> None:
    import argparse

    assert parse_axes("0,3,8-11") == [0, 3, 8, 9, 10, 11]
    with pytest.raises(argparse.ArgumentTypeError):
        parse_axes("3-1")
