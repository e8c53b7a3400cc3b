"""Telemetry: round trip, one-line load, rotation, retention, drops counted, flush on close,
a dead writer, a killed daemon."""

from __future__ import annotations

import json
import math
import threading
import types
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host import fastcopy
from fo_firmware_host.control.loop import LoopTick
from fo_firmware_host.daemon import telemetry as tm
from fo_firmware_host.daemon.config import ModuleLayout
from fo_firmware_host.daemon.figures import TickRecorder
from fo_firmware_host.daemon.state import FaultFlag, State
from fo_firmware_host.session import BoardView
from protocol import as5040
from protocol.errors import FileFormatError

N = 24


def append(w: tm.TelemetryWriter, i: int) -> bool:
    return w.append(
        time=1000.0 + i * 1e-3, cycle=i, late=i % 7 == 0, state=tm.STATE_CODE[State.ENABLED],
        faults=i & 3, latency_us=100.0 + i % 10,
        setpoint=np.full(N, i * 1e-4), angle=np.full(N, i * 1e-4 - 1e-5),
        tension=np.arange(N, dtype=float), current=np.full(N, 0.1),
        encoder=np.full(N, as5040.encode(i % 1024), np.uint16),
        status=np.zeros(N, np.uint8),
    )


def test_round_trip_every_cycle_present(tmp_path: Path) -> None:
    w = tm.TelemetryWriter(tmp_path, chunk_records=1000, queue_records=8192,
                           flush_interval_s=0.05).start()
    for i in range(5000):
        assert append(w, i)
    summary = w.close()
    assert (summary.records, summary.dropped, summary.chunks) == (5000, 0, 5)

    t = tm.load_telemetry(tmp_path)  # the one line a user writes
    assert t.shape == (5000,) and t.dtype == tm.record_dtype(N)
    assert np.array_equal(t["cycle"], np.arange(5000))
    assert t["angle"].shape == (5000, N)
    assert t["setpoint"][1234, 5] == pytest.approx(0.1234, rel=1e-6)
    assert t["late"].sum() == len(range(0, 5000, 7))
    assert tm.STATE_CODES[t["state"][0]] is State.ENABLED
    assert as5040.decode(int(t["encoder"][77, 0])).counts == 77
    assert t["board_faults"].shape == (5000, 6) and np.isnan(t["measured_current"]).all()
    # not rendering: no contact, no estimate
    assert not t["contact_node"].any() and np.isnan(t["press"]).all()
    assert t["contact_force"].shape == (5000, 3) and np.isnan(t["contact_force"]).all()
    # every chunk is a plain .npy file
    files = tm.chunks(tmp_path)
    assert len(files) == 5 and all(np.load(f).shape == (1000,) for f in files)
    meta = json.loads((tmp_path / f"{summary.run}.json").read_text())
    assert meta["records"] == 5000 and meta["dropped"] == 0
    # pandas-ready columns
    cols = tm.flat_columns(t)
    assert "angle_23" in cols and cols["angle_23"].shape == (5000,)
    assert tm.runs(tmp_path) == [summary.run]
    assert tm.load_telemetry(tmp_path, run="latest").shape == (5000,)


def test_drops_are_counted_when_the_queue_is_full(tmp_path: Path) -> None:
    w = tm.TelemetryWriter(tmp_path, queue_records=64, flush_interval_s=60.0)
    # not started: nothing drains, so the queue fills deterministically
    w.directory.mkdir(exist_ok=True)
    accepted = [append(w, i) for i in range(100)]
    assert sum(accepted) == 64 and w.dropped == 36 and w.queued == 64
    w.start()
    assert w.flush(timeout=10.0)
    assert append(w, 100)  # room again
    summary = w.close()
    assert summary.dropped == 36 and summary.records == 65
    t = tm.load_telemetry(tmp_path)
    assert list(t["cycle"]) == [*range(64), 100]  # the gap is visible in the cycle counter


def test_flush_on_close_and_live_chunk_is_valid(tmp_path: Path) -> None:
    w = tm.TelemetryWriter(tmp_path, chunk_records=10_000, flush_interval_s=60.0).start()
    for i in range(123):
        append(w, i)
    assert w.flush(timeout=10.0)
    # while running, the open chunk is already a valid .npy with every row so far
    (live,) = tm.chunks(tmp_path)
    assert np.load(live).shape == (123,)
    for i in range(123, 200):
        append(w, i)
    w.close()  # drains what the flush interval would not have written yet
    assert tm.load_telemetry(tmp_path).shape == (200,)
    assert w.close() is w.summary  # idempotent


def test_retention_deletes_oldest_chunks(tmp_path: Path) -> None:
    itemsize = tm.record_dtype(N).itemsize
    w = tm.TelemetryWriter(tmp_path, chunk_records=100, max_bytes=int(3.5 * 100 * itemsize),
                           flush_interval_s=0.05).start()
    for i in range(1000):
        assert append(w, i)
    summary = w.close()
    t = tm.load_telemetry(tmp_path)
    assert summary.deleted_chunks >= 6
    assert t["cycle"][-1] == 999 and np.all(np.diff(t["cycle"]) == 1)
    assert len(tm.chunks(tmp_path)) <= 4


def test_truncated_chunk_yields_its_complete_rows(tmp_path: Path) -> None:
    w = tm.TelemetryWriter(tmp_path, flush_interval_s=0.05).start()
    for i in range(50):
        append(w, i)
    w.close()
    (path,) = tm.chunks(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - tm.record_dtype(N).itemsize * 10 - 7])
    assert tm.header_count(path) == 50
    t = tm.load_telemetry(tmp_path)
    assert list(t["cycle"]) == list(range(39))


def test_two_runs_and_bad_files(tmp_path: Path) -> None:
    for _ in range(2):
        with tm.TelemetryWriter(tmp_path, flush_interval_s=0.05) as w:
            for i in range(10):
                append(w, i)
    assert len(tm.runs(tmp_path)) == 2
    assert tm.load_telemetry(tmp_path).shape == (20,)
    assert tm.load_telemetry(tmp_path, run="latest").shape == (10,)
    (tmp_path / "junk-000001.npy").write_bytes(b"not numpy")
    with pytest.raises(FileFormatError, match="not a telemetry chunk"):
        tm.load_telemetry(tmp_path)
    with pytest.raises(FileFormatError, match="no such telemetry directory"):
        tm.load_telemetry(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert tm.load_telemetry(empty).shape == (0,)


def test_append_from_another_thread_while_writing(tmp_path: Path) -> None:
    w = tm.TelemetryWriter(tmp_path, chunk_records=500, queue_records=256,
                           flush_interval_s=0.01).start()
    results: list[bool] = []

    def produce() -> None:
        for i in range(3000):
            results.append(append(w, i))

    t = threading.Thread(target=produce)
    t.start()
    t.join(30.0)
    summary = w.close()
    assert not t.is_alive()
    ok = sum(results)
    assert summary.records == ok and summary.dropped == 3000 - ok
    data = tm.load_telemetry(tmp_path)
    assert len(data) == ok and np.all(np.diff(data["cycle"].astype(np.int64)) > 0)


def test_verdicts_match_the_protocol_codec() -> None:
    words = np.arange(65536)
    ref = np.array([as5040.VERDICTS.index(as5040.decode(int(w)).reason) for w in words])
    assert np.array_equal(as5040.verdicts_of(words), ref)


def test_event_data_and_last_record(tmp_path: Path) -> None:
    w = tm.TelemetryWriter(tmp_path)
    assert w.last_record() is None
    assert tm.event_data(None, {"state": "idle"}) == {"state": "idle"}
    append(w, 5)
    rec = w.last_record()
    assert rec is not None and int(rec["cycle"]) == 5
    data = tm.event_data(rec, {"loop_hz": 999.5, "late_cycles": 2})
    assert data["state"] == "enabled" and data["cycle"] == 5 and data["loop_hz"] == 999.5
    assert data["fault_names"] == ["LINK_LOST"]  # faults = 5 & 3 = 1
    assert data["board_faults"] == [0] * 6 and data["missing_boards"] == 0
    assert all(math.isnan(x) for x in data["axes"]["measured_current"])
    assert data["axes"]["verdict"][0] == "ok"
    assert data["axes"]["error"][0] == pytest.approx(1e-5, rel=1e-3)
    assert len(data["axes"]["tension"]) == N


def test_tick_recorder_keeps_the_row_the_writer_would_write(tmp_path: Path) -> None:
    """``TickRecorder`` without a writer keeps the newest tick as the same row a writer
    holds (missing boards as bits from the first node, board fault words, verdicts of the
    words, NaN where not rendering or no current was measured)."""
    layout = ModuleLayout(first_node=3)
    words = np.full(N, as5040.encode(100), np.int64)
    words[7] = 0  # not a valid AS5040 word: a verdict other than ok
    tick = LoopTick(0.5, 42, np.full(N, 0.1), np.full(N, 0.2), np.full(N, 1.5),
                    np.full(N, 0.05), np.zeros(N, np.uint8), np.ones(N, bool),
                    frozenset({4, 8}), {}, True, words, 2e-4, np.full(N, math.nan))
    boards = {5: BoardView(5, fault_word=0x21)}
    alone = TickRecorder(layout, None)
    assert alone.last_record() is None
    writer = tm.TelemetryWriter(tmp_path)
    written = TickRecorder(layout, writer)
    for rec in (alone, written):
        rec.record(tick, boards, State.ENABLED, FaultFlag.OVERRUN)
    a, b = alone.last_record(), written.last_record()
    assert a is not None and b is not None
    for name in tm.record_dtype(N, 6).names or ():
        if name != "time":
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert int(a["cycle"]) == 42 and bool(a["late"])
    assert int(a["missing"]) == 0b100010  # nodes 4 and 8 of 3..8
    assert list(a["board_faults"]) == [0, 0, 0x21, 0, 0, 0]
    assert a["verdict"][0] == 0 and a["verdict"][7] != 0
    assert a["latency_us"] == pytest.approx(200.0)
    assert math.isnan(float(a["press"])) and np.isnan(a["contact_force"]).all()


def test_the_rings_raw_copies_give_the_rows_numpys_assignment_gives() -> None:
    """``RecordRing.put`` copies inputs of the columns' own types in one ``fastcopy`` call
    (where it loads), else as raw bytes; any other input goes through numpy's assignment.
    All three give the same rows, value for value, for the loop's arrays and for lists,
    other dtypes, scalars and strided views."""
    rng = np.random.default_rng(4)
    fast, raw, ref = (tm.RecordRing(8, N, 6) for _ in range(3))
    raw._fast = ref._fast = None
    for name in ("_raw_axes", "_raw_force", "_raw_encoder", "_raw_status", "_pack_faults"):
        setattr(ref, name, None)  # every put of ref takes numpy's assignment
    taken = []
    if fast._fast is not None:
        module = fast._fast
        fast._fast = types.SimpleNamespace(
            put=lambda *args: taken.append(module.put(*args)) or taken[-1])
    wide = rng.normal(size=2 * N)
    inputs = [
        {"encoder": rng.integers(0, 65536, N), "status": rng.integers(0, 256, N, np.uint8),
         "board_faults": [0, 3, 0, 0x8000, 0, 1], "measured_current": rng.normal(size=N),
         "contact_force": rng.normal(size=3)},  # the loop's types
        {"encoder": rng.integers(0, 65536, N).astype(np.uint16), "status": [1] * N,
         "board_faults": np.arange(6, dtype=np.uint16), "contact_force": [1.0, 2.0, 3.0]},
        {"encoder": list(range(N)), "status": np.ones(N, bool), "board_faults": 7},
        {"encoder": np.arange(N, dtype=np.int32), "status": np.arange(N, dtype=np.int64),
         "board_faults": (1, 2, 3, 4, 5, 6), "measured_current": wide[::2]},
        {"encoder": rng.integers(0, 65536, N), "status": rng.integers(0, 256, N, np.uint8),
         "board_faults": (1, 0, 0, 0, 0, 2), "measured_current": rng.normal(size=N),
         "angle": rng.normal(size=N), "current": rng.normal(size=N)},  # the loop's, all
    ]
    for slot, extra in enumerate(inputs):
        setpoint = rng.normal(size=N)
        values = {"time": 1.5 + slot, "cycle": slot, "setpoint": setpoint,
                  "angle": setpoint.astype(np.float32) if slot == 1 else wide[1::2],
                  "tension": [0.5] * N if slot == 2 else rng.normal(size=N),
                  "current": list(rng.normal(size=N)), **extra}
        for ring in (fast, raw, ref):
            ring.put(slot, **values)
    a, b, c = (ring.rows(0, len(inputs)) for ring in (fast, raw, ref))
    for name in a.dtype.names or ():
        np.testing.assert_array_equal(a[name], c[name], err_msg=name)
        np.testing.assert_array_equal(b[name], c[name], err_msg=name)
    if fastcopy.load() is not None:  # the loop's types in one call, the others not
        assert taken == [False, False, False, False, True]
    assert list(a["board_faults"][0]) == [0, 3, 0, 0x8000, 0, 1]
    assert np.array_equal(a["angle"][3], wide[1::2].astype(np.float32))


def test_a_dead_writer_drops_and_counts_never_raises(tmp_path: Path) -> None:
    """The writer process killed mid-run: the loop's side fills the ring, then drops and
    counts every record without blocking or raising; close still leaves a summary and
    readable chunks."""
    w = tm.TelemetryWriter(tmp_path, queue_records=32, flush_interval_s=0.01).start()
    for i in range(10):
        assert append(w, i)
    assert w.flush(timeout=30.0) and w.written == 10
    assert w.process is not None
    w.process.kill()
    w.process.wait(10.0)
    assert not w.alive
    accepted = [append(w, i) for i in range(10, 100)]
    assert sum(accepted) == 32 and w.dropped == 58  # the ring's room, then drops
    assert not w.flush(timeout=0.5)
    summary = w.close()
    assert (summary.records, summary.dropped) == (10, 58)
    meta = json.loads((tmp_path / f"{summary.run}.json").read_text())
    assert meta["records"] == 10 and meta["dropped"] == 58
    assert list(tm.load_telemetry(tmp_path)["cycle"]) == list(range(10))


_KILLED_PRODUCER = """
import os, signal, sys, time
import numpy as np
from fo_firmware_host.daemon import telemetry as tm
w = tm.TelemetryWriter(sys.argv[1], chunk_records=700, flush_interval_s=60.0).start()
for i in range(2000):
    w.append(time=float(i), cycle=i, setpoint=np.zeros(24), angle=np.zeros(24),
             tension=np.zeros(24), current=np.zeros(24), encoder=np.zeros(24, np.int64),
             status=np.zeros(24, np.uint8))
print(w.run, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_writer_keeps_what_a_killed_daemon_queued(tmp_path: Path) -> None:
    """SIGKILL of the producer (no close, no atexit): the writer sees its pipe close,
    writes every queued record (flush interval far away), fsyncs and leaves the summary."""
    import subprocess
    import sys
    import time

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-c", _KILLED_PRODUCER, str(tmp_path)], cwd=root,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    run = proc.stdout.strip()
    summary = tmp_path / f"{run}.json"
    deadline = time.monotonic() + 60.0
    while not summary.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    meta = json.loads(summary.read_text())
    assert (meta["records"], meta["dropped"], meta["chunks"]) == (2000, 0, 3)
    t = tm.load_telemetry(tmp_path, run=run)
    assert np.array_equal(t["cycle"], np.arange(2000))
