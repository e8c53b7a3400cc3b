"""`fo monitor`: live view on the three links, recordings python-can reads back, replay."""

from __future__ import annotations

import io
import json
from pathlib import Path

import can
import pytest

from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig
from hil_mock.server import EmulatorThread
from protocol.link_url import CanLink
from tools.cli import main
from tools.monitor import Filter, Printer, Recorder, monitor


def printer(*, as_json: bool = True, boards: list[int] | None = None,
            types: list[str] | None = None) -> tuple[Printer, io.StringIO]:
    out = io.StringIO()
    return Printer(out, as_json=as_json, keep=Filter(boards, types)), out


@pytest.mark.parametrize("suffix", [".asc", ".log", ".blf"])
async def test_recordings_open_in_python_can(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    p, out = printer()
    summary = await monitor("emu://?realtime=0", p, count=60, log=str(path))
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    assert len(lines) == 60 and summary["shown"] == 60
    frames = list(can.LogReader(str(path)))
    assert len(frames) == summary["recorded"] >= 60
    shown = [(e["id"]) for e in lines]
    assert [m.arbitration_id for m in frames][: len(shown)] == shown
    assert any(m.is_fd for m in frames) and all(not m.is_extended_id for m in frames)


def test_replay_decodes_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run.log"
    assert main(["monitor", "emu://?realtime=0", "--count", "40", "--log", str(path)]) == 0
    capsys.readouterr()
    assert main(["monitor", "--replay", str(path), "--json", "--type", "feedback",
                 "--board", "2"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    entries, summary = lines[:-1], lines[-1]["summary"]
    assert entries and all(e["type"] == "Feedback" and e["node"] == 2 for e in entries)
    assert summary["shown"] == len(entries)
    assert len(entries[0]["words"]) == 4


def test_recorder_flushes_every_frame(tmp_path: Path) -> None:
    from protocol.ids import Record

    path = tmp_path / "live.log"
    rec = Recorder(str(path))
    for k in range(10):
        rec(1000.0 + k * 0.001, Record(0x180 + 1, bytes([k] * 8)))
    # not closed (a killed monitor): everything written so far is on disk
    assert len(list(can.LogReader(str(path)))) == 10
    rec.close()


def test_errors_are_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["monitor", "--replay", str(tmp_path / "missing.asc")]) == 2
    assert main(["monitor", "emu://", "--type", "nonsense"]) == 2
    assert main(["monitor", "ftp://x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("fo monitor: error:") for line in err)


async def test_monitor_over_pty_and_virtual_can() -> None:
    with EmulatorThread(ModuleConfig(sync_hz=200), "serial") as emu:
        p, out = printer(types=["heartbeat", "sync"])
        summary = await monitor(emu.url, p, count=20, duration=5.0)
        assert summary["shown"] == 20 and summary["link"]["crc_errors"] == 0
    cfg = ModuleConfig(sync_hz=200, link=LinkKind.CLASSIC)
    with EmulatorThread(cfg, CanLink("virtual", "fo-monitor-test")) as emu:
        p, out = printer(as_json=False, boards=[3])
        summary = await monitor(emu.url, p, count=10, duration=5.0)
        assert summary["shown"] == 10
        assert all("node   3" in line for line in out.getvalue().splitlines())
