"""`all` end to end on the in-process plant, against ground truth; recording and refit."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import pytest

from fo_firmware_host.calibration import fits
from fo_firmware_host.calibration.file import (
    read_calibration,
    to_axis_calibration,
    write_calibration,
)
from fo_firmware_host.calibration.procedure import (
    Procedure,
    ProcedureConfig,
    build_calibration,
    fit_recording,
)
from fo_firmware_host.calibration.record import Recorder, load_recording
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json
from protocol.errors import FileFormatError
from tests.calibration._truth import errors
from tests.calibration.plant_io import PlantIO

FAULTY = {4: "magnet", 13: "stuck"}


def hardest_axes(seed: int, n_small: int = 2, n_heavy: int = 2) -> list[int]:
    """The faulty axes plus the seed's hardest healthy ones for the cable fits: the
    smallest gaps (the windup dwarfs them, so the stiffness error shows most) and the
    largest breakaway x gap (the sweep must take up the most lost motion); axis 0 as
    an ordinary one. A full 24-axis ``all`` of every seed runs in bench/calibrate.py."""
    truth = truth_json(load_plant(None, seed, 24))["axes"]
    healthy = [a for a in range(24) if a not in FAULTY]
    small = sorted(healthy, key=lambda a: truth[a]["backlash_deg"])[:n_small]
    heavy = sorted(
        (a for a in healthy if a not in small),
        key=lambda a: -truth[a]["backlash_deg"] * truth[a]["breakaway_tension_N"],
    )[:n_heavy]
    return sorted({0, *FAULTY, *small, *heavy})


def run_all(
    seed: int, cfg: ProcedureConfig, record: Path | None = None, axes: list[int] | None = None
) -> tuple:
    io = PlantIO.seeded(seed)
    io.plant.magnet_loss(4)
    io.plant.stuck_motor(13)
    boards = asyncio.run(io.board_serials())
    rec = None
    if record is not None:
        rec = Recorder(
            record,
            io.n_axes,
            boards,
            tool_version="test",
            created="2024-01-01T00:00:00Z",
            config=cfg.to_json(),
        )
    proc = Procedure(io, cfg, rec)
    run = asyncio.run(proc.all(axes))
    return io, run, boards


@pytest.fixture(scope="module", params=[5, 6])
def calibrated(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``all`` on a fresh module (one axis at a time), axis 4 magnet lost, 13 stuck, on
    the seed's hardest axes (``hardest_axes``)."""
    seed = request.param
    tmp = tmp_path_factory.mktemp(f"seed{seed}")
    cfg = ProcedureConfig()
    axes = hardest_axes(seed)
    io, run, boards = run_all(seed, cfg, tmp / "rec", axes)
    truth = truth_json(io.plant.params)["axes"]
    rows = {}
    for r in run.axes:
        if r.axis in FAULTY or r.axis not in axes or not isinstance(r.cable, fits.CableFit):
            continue
        assert isinstance(r.zero, fits.ZeroFit) and isinstance(r.direction, fits.DirectionFit)
        rows[r.axis] = errors(
            truth[r.axis],
            r.zero.offset_counts,
            r.direction.direction,
            r.cable.backlash_rad,
            0.5 * (r.cable.coulomb_pos_n + r.cable.coulomb_neg_n),
        )
    worst = {
        k: max((abs(e[k]) for e in rows.values()), default=math.nan)
        for k in ("zero_counts", "backlash_rel", "coulomb_rel")
    }
    print(
        f"\nseed {seed} axes {axes}: module time {run.module_time_s:.1f} s "
        f"{ {k: round(v, 1) for k, v in run.step_time_s.items()} }; worst |zero| "
        f"{worst['zero_counts']:.2f} counts, backlash {worst['backlash_rel']:.1%}, "
        f"Coulomb {worst['coulomb_rel']:.1%}; failed: "
        f"{[str(r.failure()) for r in run.axes if r.failure() is not None]}"
    )
    return {
        "seed": seed,
        "io": io,
        "run": run,
        "boards": boards,
        "cfg": cfg,
        "axes": axes,
        "rows": rows,
        "tmp": tmp,
    }


def test_all_faults_named_others_calibrated(calibrated: dict) -> None:
    run, io, cfg, axes = calibrated["run"], calibrated["io"], calibrated["cfg"], calibrated["axes"]
    assert isinstance(run.axes[4].failure(), fits.MagnetMissing)
    assert isinstance(run.axes[13].failure(), fits.NoMotion)
    assert io.peak_current_a <= cfg.current_limit_a + 1e-9
    assert io.stops >= 1
    # module time per axis driven, scaled to the 24-axis run (the bench measures it)
    per_axis = (run.module_time_s - run.step_time_s["check"]) / (len(axes) - len(FAULTY))
    assert run.step_time_s["check"] + 22 * per_axis < 180.0
    bad = [str(r.failure()) for r in run.axes if r.axis not in FAULTY and not r.ok]
    assert not bad


def test_all_zero_and_direction_within_targets(calibrated: dict) -> None:
    rows = calibrated["rows"]
    assert len(rows) == len(calibrated["axes"]) - len(FAULTY)
    assert all(e["direction_ok"] == 1.0 for e in rows.values())
    assert max(abs(e["zero_counts"]) for e in rows.values()) <= 1.0
    run = calibrated["run"]
    for a in rows:  # the motor sign too (the sweeps drive by it)
        assert run.axes[a].direction.motor_sign == 1


def test_all_coulomb_within_target(calibrated: dict) -> None:
    assert max(abs(e["coulomb_rel"]) for e in calibrated["rows"].values()) <= 0.20


def test_all_backlash_within_target(calibrated: dict) -> None:
    worst = {
        a: e["backlash_rel"] for a, e in calibrated["rows"].items() if abs(e["backlash_rel"]) > 0.15
    }
    assert not worst, worst


def test_all_file_and_refit(calibrated: dict) -> None:
    run, boards, tmp = calibrated["run"], calibrated["boards"], calibrated["tmp"]
    cal = build_calibration(run.axes, boards, "2024-01-01T00:00:00Z", "test")
    path = tmp / "module.cal.json"
    write_calibration(path, cal)
    back = read_calibration(path)
    assert not back.usable[4] and not back.usable[13]
    assert back.usable.sum() == len(calibrated["axes"]) - len(FAULTY)
    ac = to_axis_calibration(back)
    assert math.isclose(ac.zero_offset_counts[0], run.axes[0].zero.offset_counts)
    refit = fit_recording(load_recording(tmp / "rec"))
    for a, b in zip(refit, run.axes, strict=True):
        assert (a.failure() is None) == (b.failure() is None)
        assert a.cable == b.cable and a.zero == b.zero and a.direction == b.direction


def test_recording_refused_when_damaged(tmp_path: Path) -> None:
    io = PlantIO.seeded(7)
    rec = Recorder(
        tmp_path,
        24,
        asyncio.run(io.board_serials()),
        tool_version="t",
        created="2024-01-01T00:00:00Z",
    )
    proc = Procedure(io, ProcedureConfig(), rec)
    asyncio.run(proc.check())
    assert len(load_recording(tmp_path).steps) == 1
    index = tmp_path / "index.json"
    doc = json.loads(index.read_text())
    doc["steps"][0]["n_samples"] = 5
    index.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="n_samples"):
        load_recording(tmp_path)
    doc["steps"][0]["file"] = "../x.npz"
    index.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="plain file name"):
        load_recording(tmp_path)
    (tmp_path / "index.json").write_text("{")
    with pytest.raises(FileFormatError, match="not valid JSON"):
        load_recording(tmp_path)
