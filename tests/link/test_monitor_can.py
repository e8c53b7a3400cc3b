"""`fo monitor` for other CAN tools: logs they accept, the live per-id table, the virtual hint."""

from __future__ import annotations

import importlib.util
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from protocol import codec
from protocol.bus_timing import FD_LENGTHS
from protocol.ids import Record
from protocol.schema import FeedbackAngles, Sync
from tools._top import LiveTop, TopModel
from tools.cli import main
from tools.dbc import dbc_text
from tools.monitor import Filter, Printer, monitor

DB = cantools.database.load_string(dbc_text(), database_format="dbc")


@pytest.mark.parametrize("suffix", [".asc", ".log", ".blf"])
def test_fd_logs_hold_legal_lengths_that_cantools_decodes(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"fd{suffix}"
    assert main(["monitor", "emu://?link=fd&realtime=0", "--count", "80", "--log", str(path),
                 "--json"]) == 0
    frames = list(can.LogReader(str(path)))
    fd = [m for m in frames if m.is_fd]
    assert len(frames) >= 80 and fd
    assert all(len(m.data) in FD_LENGTHS for m in frames)
    for m in fd:  # the 26-byte Feedback, padded to 32, decodes with our DBC and our codec
        assert len(m.data) == 32
        decoded = DB.decode_message(m.arbitration_id, bytes(m.data))
        assert 0 <= decoded["angle_0"] < 360
        codec.decode(Record(m.arbitration_id, bytes(m.data)))


def test_formats_that_cannot_hold_the_bus_are_refused(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    trc = tmp_path / "fd.trc"
    assert main(["monitor", "emu://?link=fd&realtime=0", "--count", "5", "--log", str(trc)]) == 2
    assert not trc.exists()
    assert main(["monitor", "emu://?realtime=0", "--count", "5", "--log",
                 str(tmp_path / "x.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "cannot hold the CAN FD frames" in err[0] and "x.txt" in err[1]
    classic = tmp_path / "classic.trc"  # classic CAN fits a .trc
    assert main(["monitor", "emu://?link=classic&realtime=0", "--count", "20", "--log",
                 str(classic)]) == 0
    assert len(list(can.LogReader(str(classic)))) >= 20


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is not None, reason="asammdf installed")
def test_mf4_without_asammdf_is_one_line(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["monitor", "emu://?realtime=0", "--count", "5", "--log",
                 str(tmp_path / "x.mf4")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "asammdf" in err[0]


async def test_a_silent_virtual_bus_points_to_slcan(capsys: pytest.CaptureFixture[str]) -> None:
    printer = Printer(io.StringIO(), as_json=True, keep=Filter(None, None))
    summary = await monitor("can://virtual/fo-nobody-here", printer, duration=2.3)
    assert summary["shown"] == 0
    err = capsys.readouterr().err
    assert "exists only inside one process" in err and "fo emulate --slcan" in err


# ---------------------------------------------------------------- --top


def sync(k: int) -> Record:
    return codec.encode(Sync(node=0, counter=k & 0xFF))


def test_top_model_rates_values_counters() -> None:
    model = TopModel(window_s=1.0)
    t = 0.0
    for k in range(300):  # 100 Hz SYNC for 3 s, with one counter jump
        model.add(t, sync(k if k < 200 else k + 5))
        if k % 2 == 0:  # board 2's angles at 50 Hz
            model.add(t, codec.encode(FeedbackAngles(node=2, words=(0x8020,) * 4)))
        t += 0.01
    model.add(t, Record(0x202, b"\x01"))  # a short FeedbackAngles: undecodable
    rows = {r.can_id: r for r in model.rows(t)}
    assert set(rows) == {0x080, 0x202}
    s, a = rows[0x080], rows[0x202]
    assert s.name == "Sync" and s.count == 300 and s.gaps == 1
    assert s.rate_hz == pytest.approx(100, rel=0.03) and a.rate_hz == pytest.approx(51, rel=0.05)
    assert s.value == "counter=48"  # (299 + 5) & 0xFF
    assert a.errors == 1 and a.name == "??" and a.length == 1
    later = {r.can_id: r for r in model.rows(t + 5.0)}  # silence: the rate falls to 0
    assert later[0x080].rate_hz == 0 and later[0x080].age_s == pytest.approx(5.01, abs=0.02)


def test_top_runs_on_a_link(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["monitor", "emu://?link=classic&realtime=0&sync_hz=200", "--top",
                 "--duration", "1.0", "--json"]) == 0
    out = capsys.readouterr().out
    assert "FeedbackAngles" in out and "rate Hz" in out  # the rich table
    summary = json.loads(out.strip().splitlines()[-1])["summary"]
    rows = {r["id"]: r for r in summary["top"]}
    assert rows[0x080]["rate_hz"] == pytest.approx(200, rel=0.05)
    assert all(rows[0x200 | n]["type"] == "FeedbackAngles" for n in range(1, 7))
    assert sum(r["count"] for r in rows.values()) == summary["shown"]


def test_live_top_filters_like_the_line_view() -> None:
    out = io.StringIO()
    top = LiveTop(out, keep=Filter([3], None))
    with top:
        for n in (1, 3):
            top(0.0, codec.encode(FeedbackAngles(node=n, words=(0,) * 4)))
        top.idle(1.0)
    assert [r.node for r in top.model.rows(1.0)] == [3] and top.shown == 1
    assert "0x203" in out.getvalue() and "0x201" not in out.getvalue()


def test_fo_emulate_says_virtual_is_in_process_only() -> None:
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-m", "tools.cli", "emulate", "--can", "virtual/fo-x",
                           "--duration", "0.3"], capture_output=True, text=True, cwd=root,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(root)})
    assert done.returncode == 0, done.stderr
    assert "only inside this process" in done.stderr and "--slcan" in done.stderr
