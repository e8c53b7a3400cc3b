"""`fo telemetry` on what a real daemon run recorded (lockstep emulator): summary, measured
currents, a Parquet/CSV export read back by pyarrow, the picture, and one-line refusals."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fo_firmware_host.daemon.state import State
from fo_firmware_host.daemon.telemetry import STATE_CODE, load_telemetry
from tests.daemon.service_harness import ok, running, sim_sleep
from tools.cli import main


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A daemon run: idle, enabled towards a shape, e-stop; its telemetry directory."""
    import asyncio

    tmp = tmp_path_factory.mktemp("run")

    async def record() -> None:
        async with running(tmp) as (daemon, c):
            assert (await ok(c, op="enable"))["state"] == "enabled"
            await ok(c, op="goto-shape", shape="saddle")
            await sim_sleep(daemon, 0.3)
            await ok(c, op="estop")
            await sim_sleep(daemon, 0.05)

    asyncio.run(record())
    return tmp / "telemetry"


def test_measured_current_is_recorded(recorded: Path) -> None:
    t = load_telemetry(recorded, run="latest")
    driving = t[t["state"] == STATE_CODE[State.ENABLED]]
    measured = driving["measured_current"]
    assert np.isfinite(measured).all()  # the feedback carries currents every cycle (FD)
    # the boards measure what was commanded the cycle before, give or take the plant's noise
    assert np.corrcoef(measured[1:].ravel(), driving["current"][:-1].ravel())[0, 1] > 0.8


def test_summary_json(recorded: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["telemetry", str(recorded), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    t = load_telemetry(recorded, run="latest")
    assert s["records"] == len(t) > 300 and s["dropped_by_writer"] == 0 and s["cycle_gaps"] == 0
    assert s["span_s"] == pytest.approx(float(t["time"][-1] - t["time"][0]))
    assert s["states"]["enabled"] > 0 and s["states"]["estop"] > 0
    assert len(s["axes"]) == 24
    axis = s["axes"][5]
    on = (t["state"] == STATE_CODE[State.ENABLED])
    err = (t["angle"][on, 5] - t["setpoint"][on, 5]).astype(np.float64)
    assert axis["driven_cycles"] >= on.sum()
    assert axis["error_rad"]["max_abs"] >= np.abs(err).max() - 1e-6
    assert axis["tension_n"]["max"] > 0 and axis["measured_current_a"]["rms"] > 0


def test_summary_text_and_axes(recorded: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["telemetry", str(recorded), "--axes", "2-3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "records over" in out[0] and "cycle gaps 0" in out[0]
    head = next(i for i, line in enumerate(out) if line.split()[:1] == ["axis"])
    rows = [line.split() for line in out[head + 1:]]
    assert [r[0] for r in rows] == ["2", "3"]


def test_export_parquet_and_csv_read_back(recorded: Path, tmp_path: Path) -> None:
    t = load_telemetry(recorded, run="latest")
    assert main(["telemetry", str(recorded), "--export", str(tmp_path / "run.parquet")]) == 0
    table = pq.read_table(tmp_path / "run.parquet")
    assert table.num_rows == len(t)
    assert {"time", "cycle", "state", "angle_0", "angle_23", "measured_current_7",
            "board_faults_5"} <= set(table.column_names)
    np.testing.assert_array_equal(table.column("angle_7").to_numpy(), t["angle"][:, 7])
    assert set(table.column("state").to_pylist()) >= {"enabled", "estop"}
    assert main(["telemetry", str(recorded), "--export", str(tmp_path / "run.csv")]) == 0
    with open(tmp_path / "run.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(t)
    assert float(rows[10]["setpoint_3"]) == pytest.approx(float(t["setpoint"][10, 3]))


def test_plot_writes_a_png(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.png"
    assert main(["telemetry", str(recorded), "--plot", str(out), "--axes", "0-3"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


@pytest.mark.parametrize(("argv", "message"), [
    (["/nonexistent/tele"], "/nonexistent/tele does not exist"),
    (["{dir}", "--run", "nope"], "no run 'nope' (runs: "),
    (["{dir}", "--export", "{tmp}/x.xlsx"], "export to .parquet or .csv, not '.xlsx'"),
    (["{dir}", "--axes", "30"], "--axes: the records have axes 0..23"),
])
def test_bad_input_is_one_line(recorded: Path, tmp_path: Path, argv: list[str], message: str,
                               capsys: pytest.CaptureFixture[str]) -> None:
    argv = [a.format(dir=recorded, tmp=tmp_path) for a in argv]
    assert main(["telemetry", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "x.xlsx").exists()
