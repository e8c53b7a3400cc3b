"""Per-cycle telemetry: a bounded queue to a writer thread, a rotating set of .npy chunks.

How it works: the control loop calls :meth:`TelemetryWriter.append` once per
cycle; it copies the values into a preallocated ring (:class:`RecordRing`, kept in
the loop's own types: no per-field casts in the loop) and returns at once (never
blocks). The writer thread builds the fixed-dtype rows of what is queued in one go
(the casts, and the encoder words' verdicts). When the ring is full the
record is dropped and counted: :attr:`TelemetryWriter.dropped`, the status
reply, the writer's log and the run's summary file all report it, and the
``cycle`` counter in the records shows where the gap is. A writer thread
wakes every ``flush_interval_s``, appends the queued rows to the current
chunk and rewrites that chunk's header with the new row count, so every
chunk on disk is always a valid ``.npy`` file (a crash loses at most the
last interval). After ``chunk_records`` rows the chunk is fsynced and a new
one begins; the oldest chunks are deleted once the set exceeds
``max_bytes``. :meth:`close` drains everything, fsyncs and writes
``<prefix>-<run>.json`` (records, dropped, chunks).

Why .npy chunks: numpy reads them with no extra dependency, structured
dtypes keep per-axis fields as (n, 24) blocks, a fixed-size header makes
in-place appends possible, and a user loads a whole set in one line::

    from fo_firmware_host.daemon.telemetry import load_telemetry
    t = load_telemetry("telemetry")        # structured array, one row per cycle
    t["angle"][:, 5]                       # axis 5's measured angle, rad
    # pandas: pd.DataFrame(flat_columns(load_telemetry("telemetry")))

Fields (see :func:`record_dtype`): time (unix s), cycle (loop counter), late
(command missed the next SYNC), state (:data:`STATE_CODES`), faults
(:class:`~fo_firmware_host.daemon.state.FaultFlag` bits), missing (bit k:
board k gave no feedback this cycle), latency_us (last feedback -> command
sent), divider (the law ran every ``divider``-th SYNC: the overrun policy's
rate, docs/control.md "Pacing"), degradations (times the policy halved the
rate so far), board_faults (each board's latched fault word); per axis setpoint,
angle (rad), tension (N, commanded), current (A, commanded),
measured_current (A, NaN when not reported this cycle), encoder (raw AS5040
word), verdict (:data:`protocol.as5040.VERDICTS` index, 0 = valid) and status
(``AxisStatus`` bits); the compliant render's sensorless estimate
(docs/compliance.md), each cycle it renders: contact_node (the node the object yields at,
1..8, 0 = no contact or not rendering: the renderer's followed pick, not the contact
solver's flickering one), contact_force (N, base frame, the force fitted on that node),
press (N, the press the object yields to) and indent (m); NaN when not rendering.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, BinaryIO, Final

import numpy as np

from fo_firmware_host.daemon.state import FaultFlag, State
from fo_firmware_host.files import atomic_write
from protocol.as5040 import VERDICTS, verdicts_of
from protocol.errors import FileFormatError

log = logging.getLogger("fo.daemon.telemetry")

#: ``state`` field code -> daemon state.
STATE_CODES: Final[tuple[State, ...]] = tuple(State)
STATE_CODE: Final[dict[State, int]] = {s: i for i, s in enumerate(STATE_CODES)}
#: ``verdict`` field code -> AS5040 verdict (0 = valid).

SUFFIX: Final = ".npy"
_MAGIC: Final = b"\x93NUMPY\x01\x00"
_CHUNK_RE: Final = re.compile(r"^(?P<run>.+)-(?P<seq>\d{6})\.npy$")


def record_dtype(n_axes: int = 24, n_boards: int = 6) -> np.dtype[Any]:
    """The fixed dtype of one cycle's record."""
    return np.dtype([
        ("time", "<f8"),
        ("cycle", "<u8"),
        ("late", "?"),
        ("state", "u1"),
        ("faults", "<u4"),
        ("missing", "<u8"),
        ("latency_us", "<f4"),
        ("divider", "u1"),
        ("degradations", "<u4"),
        ("board_faults", "<u2", (n_boards,)),
        ("setpoint", "<f4", (n_axes,)),
        ("angle", "<f4", (n_axes,)),
        ("tension", "<f4", (n_axes,)),
        ("current", "<f4", (n_axes,)),
        ("measured_current", "<f4", (n_axes,)),
        ("encoder", "<u2", (n_axes,)),
        ("verdict", "u1", (n_axes,)),
        ("status", "u1", (n_axes,)),
        ("contact_node", "u1"),
        ("contact_force", "<f4", (3,)),
        ("press", "<f4"),
        ("indent", "<f4"),
    ])


# ---------------------------------------------------------------------------- .npy header


def _header(dtype: np.dtype[Any], count: int) -> bytes:
    """A version 1.0 .npy header of a fixed length (any count up to 2**63 fits)."""
    descr = repr(np.lib.format.dtype_to_descr(dtype))

    def text(n: int) -> str:
        return f"{{'descr': {descr}, 'fortran_order': False, 'shape': ({n},), }}"

    longest = len(text(2**63)) + 1  # + newline
    total = -(-(len(_MAGIC) + 2 + longest) // 64) * 64
    body = text(count).ljust(total - len(_MAGIC) - 2 - 1) + "\n"
    if len(body) >= 65536:
        raise ValueError("telemetry dtype too large for a .npy 1.0 header")
    return _MAGIC + len(body).to_bytes(2, "little") + body.encode("latin1")


def _read_header(fh: BinaryIO, path: Path) -> tuple[np.dtype[Any], int, int]:
    """(dtype, row count, data offset) of a .npy file of 1-d structured rows."""
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    except (ValueError, SyntaxError, OSError) as exc:
        raise FileFormatError(path, f"not a telemetry chunk: {exc}") from None
    if len(shape) != 1 or fortran or dtype.names is None:
        raise FileFormatError(path, "not a telemetry chunk (expected 1-d structured rows)")
    return dtype, int(shape[0]), fh.tell()


def read_chunk(path: str | os.PathLike[str]) -> np.ndarray:
    """One chunk's rows; a chunk cut short (crash, full disk) yields the complete rows it has."""
    p = Path(path)
    with open(p, "rb") as fh:
        dtype, count, offset = _read_header(fh, p)
        size = os.fstat(fh.fileno()).st_size
        have = max(0, (size - offset) // dtype.itemsize)
        if have < count:
            log.warning("%s: header says %d rows, file holds %d", p, count, have)
        return np.fromfile(fh, dtype=dtype, count=min(count, have))


def chunks(directory: str | os.PathLike[str], run: str | None = None) -> list[Path]:
    """Chunk files in time order (all runs, or one run)."""
    d = Path(directory)
    out = []
    for p in sorted(d.glob(f"*{SUFFIX}")):
        m = _CHUNK_RE.match(p.name)
        if m and (run is None or m["run"] == run):
            out.append(p)
    return out


def runs(directory: str | os.PathLike[str]) -> list[str]:
    """Run names (one per daemon start) in time order."""
    seen: dict[str, None] = {}
    for p in chunks(directory):
        m = _CHUNK_RE.match(p.name)
        assert m is not None
        seen[m["run"]] = None
    return list(seen)


def load_telemetry(directory: str | os.PathLike[str], run: str | None = None) -> np.ndarray:
    """Every recorded cycle in ``directory``, one structured array (``run="latest"``: last run)."""
    if run == "latest":
        names = runs(directory)
        run = names[-1] if names else ""
    files = chunks(directory, run)
    if not files:
        if not Path(directory).is_dir():
            raise FileFormatError(directory, "no such telemetry directory")
        return np.zeros(0, record_dtype())
    parts = [read_chunk(p) for p in files]
    dtypes = {a.dtype for a in parts}
    if len(dtypes) != 1:
        raise FileFormatError(directory, "chunks of different record layouts; load one run")
    return np.concatenate(parts)


def flat_columns(records: np.ndarray) -> dict[str, np.ndarray]:
    """Columns for ``pandas.DataFrame``: per-axis fields become ``angle_0 .. angle_23``."""
    out: dict[str, np.ndarray] = {}
    assert records.dtype.names is not None
    for name in records.dtype.names:
        col = records[name]
        if col.ndim == 1:
            out[name] = col
        else:
            for i in range(col.shape[1]):
                out[f"{name}_{i}"] = col[:, i]
    return out


def event_data(record: np.void | None, module: Mapping[str, Any]) -> dict[str, Any]:
    """The ``data`` of a telemetry event (what `fo ctl watch` shows) from the last record.

    ``module`` carries the module-level figures the loop knows: ``state``,
    ``reason``, ``loop_hz``, ``late_cycles``, ``link_errors``,
    ``telemetry_dropped`` and anything else worth showing.
    """
    data: dict[str, Any] = dict(module)
    if record is None:
        return data
    sp = record["setpoint"].astype(np.float64)
    q = record["angle"].astype(np.float64)
    data.update(
        time=float(record["time"]),
        cycle=int(record["cycle"]),
        late=bool(record["late"]),
        faults=int(record["faults"]),
        fault_names=[f.name for f in FaultFlag if f and int(record["faults"]) & f],
        missing_boards=int(record["missing"]),
        board_faults=record["board_faults"].astype(int).tolist(),
        latency_us=float(record["latency_us"]),
        axes={
            "setpoint": sp.tolist(),
            "angle": q.tolist(),
            "error": (sp - q).tolist(),
            "tension": record["tension"].astype(np.float64).tolist(),
            "current": record["current"].astype(np.float64).tolist(),
            "measured_current": record["measured_current"].astype(np.float64).tolist(),
            "verdict": [VERDICTS[int(v)].name.lower() if v < len(VERDICTS) else int(v)
                        for v in record["verdict"]],
            "status": record["status"].astype(int).tolist(),
        },
    )
    data.setdefault("state", STATE_CODES[int(record["state"])].value
                    if record["state"] < len(STATE_CODES) else int(record["state"]))
    return data


# ---------------------------------------------------------------------------- writer


@dataclass
class TelemetrySummary:
    """What a run recorded (also written to ``<prefix>-<run>.json``)."""

    run: str
    records: int
    dropped: int
    chunks: int
    deleted_chunks: int
    n_axes: int
    n_boards: int
    started: float
    ended: float


class _Chunk:
    def __init__(self, path: Path, dtype: np.dtype[Any]) -> None:
        self.path = path
        self.dtype = dtype
        self.count = 0
        self.fh = open(path, "xb")  # noqa: SIM115 - kept open across writes
        self.fh.write(_header(dtype, 0))

    def append(self, rows: np.ndarray) -> None:
        self.fh.seek(0, os.SEEK_END)
        self.fh.write(rows.tobytes())
        self.count += len(rows)
        self.fh.seek(0)
        self.fh.write(_header(self.dtype, self.count))
        self.fh.flush()

    def close(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()


_SCALARS: Final = ("time", "cycle", "late", "state", "faults", "missing", "latency_us",
                   "divider", "degradations", "contact_node", "press", "indent")
_PER_AXIS: Final = ("setpoint", "angle", "tension", "current", "measured_current")


class RecordRing:
    """A ring of records kept in the producer's own types, rows built when read.

    How it works: :meth:`put` copies one cycle's values into preallocated columns of the
    types the loop hands over (float64 scalars and per-axis blocks, int64 encoder words,
    uint8 status, board fault words): a few same-type copies, no per-field casts, no
    verdict. :meth:`rows` builds the telemetry records of a range of slots in one go
    (casts to the record dtype, verdicts from the encoder words), for the writer thread
    or a reader of the newest record. The values are those the record dtype holds
    either way (the same casts, done per column instead of per record)."""

    def __init__(self, size: int, n_axes: int = 24, n_boards: int = 6) -> None:
        self.size = size
        self.dtype = record_dtype(n_axes, n_boards)
        self._scalars = np.zeros((size, len(_SCALARS)))
        self._axes = np.zeros((size, len(_PER_AXIS), n_axes))
        self._encoder = np.zeros((size, n_axes), np.int64)
        self._status = np.zeros((size, n_axes), np.uint8)
        self._board_faults = np.zeros((size, n_boards), np.uint16)
        self._force = np.zeros((size, 3))
        self._no_current = np.full(n_axes, np.nan)
        self._no_force = np.full(3, np.nan)

    def put(self, slot: int, *, time: float, cycle: int, setpoint: Any, angle: Any,
            tension: Any, current: Any, encoder: Any, status: Any, late: bool = False,
            state: int = 0, faults: int = 0, missing: int = 0,
            latency_us: float = float("nan"), divider: int = 1, degradations: int = 0,
            board_faults: Any = 0, measured_current: Any = None, contact_node: int = 0,
            contact_force: Any = None, press: float = float("nan"),
            indent: float = float("nan")) -> None:
        """One cycle's values into ``slot`` (arrays copied; the verdicts are the words')."""
        self._scalars[slot] = (time, cycle, late, state, faults, missing, latency_us,
                               divider, degradations, contact_node, press, indent)
        self._axes[slot] = (setpoint, angle, tension, current,
                            self._no_current if measured_current is None else measured_current)
        self._encoder[slot] = encoder
        self._status[slot] = status
        self._board_faults[slot] = board_faults
        self._force[slot] = self._no_force if contact_force is None else contact_force

    def rows(self, start: int, n: int) -> np.ndarray:
        """The records of slots ``start .. start + n - 1`` (a new array of the record dtype)."""
        end = start + n
        out = np.zeros(n, self.dtype)
        scalars, axes = self._scalars[start:end], self._axes[start:end]
        for i, name in enumerate(_SCALARS):
            out[name] = scalars[:, i]
        for i, name in enumerate(_PER_AXIS):
            out[name] = axes[:, i]
        words = self._encoder[start:end]
        out["encoder"] = words
        out["verdict"] = verdicts_of(words)
        out["status"] = self._status[start:end]
        out["board_faults"] = self._board_faults[start:end]
        out["contact_force"] = self._force[start:end]
        return out


class TelemetryWriter:
    """Bounded, non-blocking per-cycle recorder writing a rotating .npy chunk set."""

    def __init__(self, directory: str | os.PathLike[str], *, n_axes: int = 24,
                 n_boards: int = 6, chunk_records: int = 60_000, max_bytes: int = 2_000_000_000,
                 queue_records: int = 16_384, flush_interval_s: float = 0.25,
                 prefix: str = "fo") -> None:
        if chunk_records < 1 or queue_records < 1:
            raise ValueError("chunk_records and queue_records must be positive")
        self.directory = Path(directory)
        self.n_axes = n_axes
        self.n_boards = n_boards
        self.dtype = record_dtype(n_axes, n_boards)
        self.chunk_records = chunk_records
        self.max_bytes = max_bytes
        self.flush_interval_s = flush_interval_s
        self.prefix = prefix
        self.ring = RecordRing(queue_records, n_axes, n_boards)
        self._head = 0  # records accepted (producer)
        self._tail = 0  # records written (consumer)
        self._dropped = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._progress = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._chunk: _Chunk | None = None
        self._seq = 0
        self._chunks = 0
        self._deleted = 0
        self._error: BaseException | None = None
        self.started = time.time()
        self.run = ""
        self.summary: TelemetrySummary | None = None

    # ------------------------------------------------------------------ producer side

    def start(self) -> TelemetryWriter:
        """Create the directory, pick the run name and start the writer thread."""
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(self.started))
        run, n = f"{self.prefix}-{stamp}", 1
        while chunks(self.directory, run) or (self.directory / f"{run}.json").exists():
            n += 1
            run = f"{self.prefix}-{stamp}.{n}"
        self.run = run
        self._thread = threading.Thread(target=self._main, name="fo-telemetry", daemon=True)
        self._thread.start()
        log.info("telemetry to %s (run %s)", self.directory, run)
        return self

    def append(self, **fields: Any) -> bool:
        """Queue one cycle's record (the fields of :meth:`RecordRing.put`); False (and
        counted in :attr:`dropped`) if the queue is full.

        Call from one thread (the loop's). Arrays are copied; the caller may reuse them.
        """
        slot = self.reserve()
        if slot is None:
            return False
        self.ring.put(slot, **fields)
        self.commit()
        return True

    def reserve(self) -> int | None:
        """The :attr:`ring` slot of the next record (fill it, then :meth:`commit`), or None
        (and counted in :attr:`dropped`) if the queue is full. From the loop's thread."""
        with self._lock:
            if self._head - self._tail >= self.ring.size:
                self._dropped += 1
                return None
            return self._head % self.ring.size

    def commit(self) -> None:
        """The reserved slot is filled: queue it for the writer."""
        with self._lock:
            self._head += 1

    def last_record(self) -> np.void | None:
        """A copy of the newest accepted record (for telemetry events), or None."""
        head = self._head
        if head == 0:
            return None
        return self.ring.rows((head - 1) % self.ring.size, 1)[0]

    @property
    def dropped(self) -> int:
        """Records dropped because the queue was full."""
        return self._dropped

    @property
    def written(self) -> int:
        """Records on disk (in the page cache at least)."""
        return self._tail

    @property
    def queued(self) -> int:
        """Records waiting for the writer."""
        return self._head - self._tail

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait (bounded) until every record accepted so far is written; True if it was."""
        target = self._head
        deadline = time.monotonic() + timeout
        self._wake.set()
        with self._progress:
            while self._tail < target and self._error is None:
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None or not self._thread.is_alive():
                    break
                self._progress.wait(min(left, 0.1))
        return self._tail >= target

    def close(self, timeout: float = 10.0) -> TelemetrySummary:
        """Drain the queue, fsync, write the run summary; safe to call twice."""
        if self.summary is not None:
            return self.summary
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("telemetry writer did not finish within %.1f s", timeout)
        summary = TelemetrySummary(self.run, self._tail, self._dropped, self._chunks,
                                   self._deleted, self.n_axes, self.n_boards, self.started,
                                   time.time())
        self.summary = summary
        if self.run:
            atomic_write(self.directory / f"{self.run}.json",
                         (json.dumps(asdict(summary), indent=2) + "\n").encode())
        level = logging.WARNING if summary.dropped else logging.INFO
        log.log(level, "telemetry run %s: %d records, %d dropped, %d chunks", summary.run,
                summary.records, summary.dropped, summary.chunks)
        if self._error is not None:
            log.error("telemetry writer failed: %s", self._error)
        return summary

    def __enter__(self) -> TelemetryWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread

    def _main(self) -> None:
        reported = 0
        try:
            while True:
                self._wake.wait(self.flush_interval_s)
                self._wake.clear()
                stop = self._stop
                self._drain()
                if self._dropped != reported:
                    log.warning("telemetry queue full: %d records dropped so far", self._dropped)
                    reported = self._dropped
                if stop:
                    break
        except BaseException as exc:  # keep the loop running; report at close
            self._error = exc
            log.exception("telemetry writer stopped")
        finally:
            if self._chunk is not None:
                try:
                    self._chunk.close()
                except OSError as exc:
                    log.error("telemetry: closing %s: %s", self._chunk.path, exc)
                self._chunk = None
            with self._progress:
                self._progress.notify_all()

    def _drain(self) -> None:
        with self._lock:
            tail, head = self._tail, self._head
        cap = self.ring.size
        while tail < head:
            chunk = self._chunk or self._new_chunk()
            room = self.chunk_records - chunk.count
            start = tail % cap
            n = min(head - tail, room, cap - start)
            chunk.append(self.ring.rows(start, n))
            tail += n
            with self._lock:
                self._tail = tail
            if chunk.count >= self.chunk_records:
                chunk.close()
                self._chunk = None
                self._retain()
        with self._progress:
            self._progress.notify_all()

    def _new_chunk(self) -> _Chunk:
        self._seq += 1
        self._chunks += 1
        self._chunk = _Chunk(self.directory / f"{self.run}-{self._seq:06d}{SUFFIX}", self.dtype)
        return self._chunk

    def _retain(self) -> None:
        files = chunks(self.directory)
        sizes = {p: p.stat().st_size for p in files}
        total = sum(sizes.values())
        current = self._chunk.path if self._chunk is not None else None
        for p in files:
            if total <= self.max_bytes:
                break
            if p == current:
                continue
            p.unlink(missing_ok=True)
            total -= sizes[p]
            self._deleted += 1
            log.info("telemetry: deleted %s (set over %d bytes)", p.name, self.max_bytes)


def header_count(path: str | os.PathLike[str]) -> int:
    """The row count a chunk's header states (cheap; for tools)."""
    p = Path(path)
    with open(p, "rb") as fh:
        _dtype, count, _offset = _read_header(fh, p)
    return count


__all__ = [
    "STATE_CODE",
    "STATE_CODES",
    "RecordRing",
    "TelemetrySummary",
    "TelemetryWriter",
    "chunks",
    "event_data",
    "flat_columns",
    "header_count",
    "load_telemetry",
    "read_chunk",
    "record_dtype",
    "runs",
]
