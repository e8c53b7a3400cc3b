"""Per-cycle telemetry: a ring in shared memory to a writer process, a rotating set of .npy chunks.

How it works: the control loop calls :meth:`TelemetryWriter.append` (or
``reserve`` / fill / ``commit``) once per cycle; it copies the values into a
preallocated ring (:class:`RecordRing`, kept in the loop's own types: no
per-field casts in the loop) in a mapping shared with a writer process, and
returns at once (no lock, no system call, never blocks). The writer process
builds the fixed-dtype rows of what is queued in one go (the casts, and the
encoder words' verdicts), so none of that work, and no thread, holds the
loop's GIL. When the ring is full (a slow or dead writer) the record is
dropped and counted: :attr:`TelemetryWriter.dropped`, the status reply, the
writer's log and the run's summary file all report it, and the ``cycle``
counter in the records shows where the gap is. The writer wakes every
``flush_interval_s``, appends the queued rows to the current chunk and
rewrites that chunk's header with the new row count, so every chunk on disk
is always a valid ``.npy`` file. After ``chunk_records`` rows the chunk is
fsynced and a new one begins; the oldest chunks are deleted once the set
exceeds ``max_bytes``. :meth:`TelemetryWriter.close` (and the daemon's
death, even by SIGKILL: the writer sees its pipe close) drains everything,
fsyncs and writes ``<prefix>-<run>.json`` (records, dropped, chunks).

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
import mmap
import os
import re
import select
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, BinaryIO, Final

import numpy as np

from fo_firmware_host import fastcopy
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
    (casts to the record dtype, verdicts from the encoder words), for the writer process
    or a reader of the newest record. The values are those the record dtype holds
    either way (the same casts, done per column instead of per record). The columns are
    views of one buffer (:meth:`nbytes` long; a shared mapping for the writer process).
    An input of the column's own type (the loop's arrays: float64, int64 words, uint8
    status; the board fault words as a list) is copied into the buffer as raw bytes (a
    memoryview slice, a struct): numpy's assignment of the five per-axis rows as one
    tuple discovered the sequence first, the record's largest cost (~45k instructions a
    tick, ``bench/tick_cost.py --record``); any other input (another dtype, a scalar to
    broadcast, a list of rows) takes numpy's assignment, which converts it. Where
    ``fo_firmware_host.fastcopy`` loads, the per-axis rows, the words, the status and the
    force, all arrays of their columns' types, go in one call of it (a buffer export per
    array cost ~1-2 k instructions); any other input: the copies above."""

    def __init__(self, size: int, n_axes: int = 24, n_boards: int = 6,
                 buffer: Any = None) -> None:
        self.size = size
        self.dtype = record_dtype(n_axes, n_boards)
        buf = buffer if buffer is not None else bytearray(self.nbytes(size, n_axes, n_boards))
        views: list[np.ndarray] = []
        raw: list[memoryview[Any]] = []
        offset = 0
        whole = memoryview(buf).cast("B")
        for shape, dtype in self._layout(size, n_axes, n_boards):
            views.append(np.ndarray(shape, dtype, buf, offset))
            fmt: Any = views[-1].data.format  # numpy's own (int64: "l" on Linux)
            raw.append(whole[offset:offset + views[-1].nbytes].cast(fmt))
            offset += views[-1].nbytes
        (self._scalars, self._axes, self._force, self._encoder, self._board_faults,
         self._status) = views
        # the same columns as flat memoryviews of their own format (raw copies, put)
        self._raw_axes, self._raw_force, self._raw_encoder, self._raw_status = (
            raw[1], raw[2], raw[3], raw[5])
        self._n = n_axes
        self._faults_at = offset - views[-1].nbytes - views[-2].nbytes
        self._faults_row = 2 * n_boards
        self._pack_faults = struct.Struct(f"={n_boards}H").pack_into
        # the scalars packed straight into their row (first in the buffer): ~0.5 us where a
        # row assigned from a tuple of Python numbers took ~4
        self._buf = buf
        self._pack_scalars = struct.Struct(f"={len(_SCALARS)}d").pack_into
        self._scalar_row = len(_SCALARS) * 8
        self._no_current = np.full(n_axes, np.nan)
        self._no_force = np.full(3, np.nan)
        writable = not memoryview(buf).readonly
        self._fast = fastcopy.load() if writable else None
        if self._fast is not None:
            rows = views[1]
            self._arrays = fastcopy.spec(
                size, *((rows[0, j], rows.strides[0]) for j in range(len(_PER_AXIS))),
                *((col[0], col.strides[0]) for col in (views[3], views[5], views[2])))

    @staticmethod
    def _layout(size: int, n_axes: int, n_boards: int
                ) -> tuple[tuple[tuple[int, ...], type[np.generic]], ...]:
        # widest items first: every column starts aligned to its item size
        return (((size, len(_SCALARS)), np.float64), ((size, len(_PER_AXIS), n_axes), np.float64),
                ((size, 3), np.float64), ((size, n_axes), np.int64),
                ((size, n_boards), np.uint16), ((size, n_axes), np.uint8))

    @classmethod
    def nbytes(cls, size: int, n_axes: int = 24, n_boards: int = 6) -> int:
        """The buffer length a ring of ``size`` slots needs."""
        return sum(int(np.prod(shape)) * np.dtype(dtype).itemsize
                   for shape, dtype in cls._layout(size, n_axes, n_boards))

    def put(self, slot: int, time: float, cycle: int, setpoint: Any, angle: Any,
            tension: Any, current: Any, encoder: Any, status: Any, late: bool = False,
            state: int = 0, faults: int = 0, missing: int = 0,
            latency_us: float = float("nan"), divider: int = 1, degradations: int = 0,
            board_faults: Any = 0, measured_current: Any = None, contact_node: int = 0,
            contact_force: Any = None, press: float = float("nan"),
            indent: float = float("nan")) -> None:
        """One cycle's values into ``slot`` (arrays copied; the verdicts are the words').
        The loop passes them by position, in this order (keywords cost a look-up each)."""
        buf = self._buf
        self._pack_scalars(buf, slot * self._scalar_row, time, cycle, late, state,
                           faults, missing, latency_us, divider, degradations, contact_node,
                           press, indent)
        measured: Any = self._no_current if measured_current is None else measured_current
        force: Any = self._no_force if contact_force is None else contact_force
        try:
            self._pack_faults(buf, self._faults_at + slot * self._faults_row, *board_faults)
        except (TypeError, struct.error):
            self._board_faults[slot] = board_faults
        fast = self._fast
        if fast is not None and fast.put(self._arrays, slot, setpoint, angle, tension, current,
                                         measured, encoder, status, force):
            return
        n = self._n
        at = slot * n
        try:  # raw copies where each input is of its column's type (the class docstring)
            axes, k = self._raw_axes, 5 * at
            axes[k:k + n] = setpoint
            axes[k + n:k + 2 * n] = angle
            axes[k + 2 * n:k + 3 * n] = tension
            axes[k + 3 * n:k + 4 * n] = current
            axes[k + 4 * n:k + 5 * n] = measured
        except (TypeError, ValueError):
            self._axes[slot] = (setpoint, angle, tension, current, measured)
        try:
            self._raw_encoder[at:at + n] = encoder
        except (TypeError, ValueError):
            self._encoder[slot] = encoder
        try:
            self._raw_status[at:at + n] = status
        except (TypeError, ValueError):
            self._status[slot] = status
        try:
            self._raw_force[3 * slot:3 * slot + 3] = force
        except (TypeError, ValueError):
            self._force[slot] = force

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


# the shared counters (uint64) before the ring: the loop writes HEAD (records accepted)
# and DROPPED, the writer process TAIL (records written), CHUNKS and DELETED
_HEAD, _TAIL, _DROPPED, _CHUNKS, _DELETED = range(5)
_CONTROL_BYTES: Final = 64
WRITER_NICE: Final = 10
"""Niceness of the writer process: background work beside the loop (needs ~1 % of a core)."""


@dataclass(frozen=True)
class _Run:
    """What the writer process needs to know of its run (JSON on its command line)."""

    directory: str
    run: str
    n_axes: int
    n_boards: int
    size: int
    chunk_records: int
    max_bytes: int
    flush_interval_s: float
    started: float
    fd: int
    """The shared mapping's memfd (passed to the process at the same number)."""


_ROOT: Final = str(Path(__file__).resolve().parents[2])
"""The directory that holds ``fo_firmware_host`` (the writer process imports it from there)."""
_BOOT: Final = ("import sys; sys.path.insert(0, sys.argv[1]); "
                "from fo_firmware_host.daemon.telemetry import _writer_main; _writer_main()")


def _map(fd: int, size: int) -> mmap.mmap:
    return mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)


def _control(buf: mmap.mmap) -> np.ndarray:
    return np.ndarray((5,), "<u8", buf, 0)


class TelemetryWriter:
    """Bounded, non-blocking per-cycle recorder; a writer process writes the rotating
    .npy chunk set from a ring in shared memory.

    How it works: the ring (:class:`RecordRing`) and five counters live in one shared
    mapping (a memfd, passed to the writer process at :meth:`start`). The loop's side is a
    single producer: :meth:`reserve` finds the next slot free when fewer than ``size``
    records are queued (``HEAD - TAIL``; the tail it read last is kept, so a free ring
    costs no shared read), the caller fills it, :meth:`commit` publishes it by storing
    ``HEAD``; a full ring drops the record and counts it (``DROPPED``). No lock, no system
    call, no thread in the loop's process: the writer process reads ``HEAD``, builds the
    rows of the new slots and appends them, then stores ``TAIL`` (the slots are free once
    it did). The order of those stores is what makes it safe: x86-64 keeps a core's
    stores in order and a load is not moved past a later store (TSO); a weakly ordered
    CPU would need fences. A dead or stalled writer leaves ``TAIL`` where it was: the ring
    fills and every further record is dropped and counted, nothing blocks or raises in the
    loop. The process's stdin carries only ``flush`` and ``stop``; when it closes (the
    daemon died, even by SIGKILL) or SIGTERM comes, the writer drains the ring, fsyncs and
    writes the run's summary before it exits, so a crash loses nothing queued.
    """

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
        size = _CONTROL_BYTES + RecordRing.nbytes(queue_records, n_axes, n_boards)
        self._fd = os.memfd_create("fo-telemetry", os.MFD_CLOEXEC)
        os.ftruncate(self._fd, size)
        self._buf = _map(self._fd, size)
        self._ctrl = _control(self._buf)
        self.ring = RecordRing(queue_records, n_axes, n_boards,
                               memoryview(self._buf)[_CONTROL_BYTES:])
        self._head = 0  # records accepted (the loop's copy of HEAD)
        self._tail = 0  # TAIL as last read
        self._dropped = 0
        self._closed = False
        self._commands: int | None = None  # the write end of the writer's stdin
        self.process: subprocess.Popen[bytes] | None = None
        self.started = time.time()
        self.run = ""
        self.summary: TelemetrySummary | None = None

    # ------------------------------------------------------------------ producer side

    def start(self) -> TelemetryWriter:
        """Create the directory, pick the run name and start the writer process."""
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(self.started))
        run, n = f"{self.prefix}-{stamp}", 1
        while chunks(self.directory, run) or (self.directory / f"{run}.json").exists():
            n += 1
            run = f"{self.prefix}-{stamp}.{n}"
        self.run = run
        spec = _Run(str(self.directory), run, self.n_axes, self.n_boards, self.ring.size,
                    self.chunk_records, self.max_bytes, self.flush_interval_s, self.started,
                    self._fd)
        # a process of its own, not multiprocessing's spawn: that would run the caller's
        # __main__ again in the child (every script would need the __main__ guard)
        read_end, self._commands = os.pipe()  # ours is close-on-exec: EOF when we die
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-c", _BOOT, _ROOT, json.dumps(asdict(spec))],
                stdin=read_end, pass_fds=(self._fd,))
        finally:
            os.close(read_end)
        self._close_fd()  # the writer has its own; the mapping stays
        log.info("telemetry to %s (run %s, writer process %d)", self.directory, run,
                 self.process.pid)
        return self

    def append(self, **fields: Any) -> bool:
        """Queue one cycle's record (the fields of :meth:`RecordRing.put`); False (and
        counted in :attr:`dropped`) if the queue is full.

        Call from one thread at a time. Arrays are copied; the caller may reuse them.
        """
        slot = self.reserve()
        if slot is None:
            return False
        self.ring.put(slot, **fields)
        self.commit()
        return True

    def reserve(self) -> int | None:
        """The :attr:`ring` slot of the next record (fill it, then :meth:`commit`), or None
        (and counted in :attr:`dropped`) if the queue is full."""
        head, size = self._head, self.ring.size
        if head - self._tail >= size:
            self._tail = int(self._ctrl[_TAIL])
            if self._closed:
                return None
            if head - self._tail >= size:
                self._dropped += 1
                self._ctrl[_DROPPED] = self._dropped
                return None
        return head % size

    def commit(self) -> None:
        """The reserved slot is filled: queue it for the writer."""
        self._head += 1
        self._ctrl[_HEAD] = self._head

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
        return int(self._ctrl[_TAIL])

    @property
    def queued(self) -> int:
        """Records waiting for the writer."""
        return self._head - self.written

    @property
    def alive(self) -> bool:
        """The writer process runs (False before :meth:`start` and once it is gone)."""
        return self.process is not None and self.process.poll() is None

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait (bounded) until every record accepted so far is written; True if it was."""
        target = self._head
        if self.written >= target:
            return True
        if not self._tell("flush"):
            return False
        deadline = time.monotonic() + timeout
        while self.written < target and self.alive and time.monotonic() < deadline:
            time.sleep(0.002)
        return self.written >= target

    def close(self, timeout: float = 10.0) -> TelemetrySummary:
        """Drain the queue, fsync, write the run summary; safe to call twice."""
        if self.summary is not None:
            return self.summary
        self._closed = True
        process = self.process
        if process is not None:
            self._tell("stop")
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                log.error("telemetry writer did not finish within %.1f s", timeout)
                process.kill()
                process.wait()
            if process.returncode:
                log.error("telemetry writer failed (exit code %s): %d records written",
                          process.returncode, self.written)
            assert self._commands is not None
            os.close(self._commands)
        self._close_fd()
        summary = _summary(self._ctrl, self.run, self.n_axes, self.n_boards, self.started)
        self.summary = summary
        if self.run and not (self.directory / f"{self.run}.json").exists():
            _save_summary(self.directory, summary)  # the writer died before it wrote it
        level = logging.WARNING if summary.dropped else logging.INFO
        log.log(level, "telemetry run %s: %d records, %d dropped, %d chunks", summary.run,
                summary.records, summary.dropped, summary.chunks)
        return summary

    def _close_fd(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def _tell(self, what: str) -> bool:
        if self._commands is None or not self.alive:
            return False
        try:
            os.write(self._commands, what.encode() + b"\n")
        except OSError:  # gone since (EPIPE)
            return False
        return True

    def __enter__(self) -> TelemetryWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _summary(ctrl: np.ndarray, run: str, n_axes: int, n_boards: int,
             started: float) -> TelemetrySummary:
    return TelemetrySummary(run, int(ctrl[_TAIL]), int(ctrl[_DROPPED]), int(ctrl[_CHUNKS]),
                            int(ctrl[_DELETED]), n_axes, n_boards, started, time.time())


def _save_summary(directory: Path, summary: TelemetrySummary) -> None:
    atomic_write(directory / f"{summary.run}.json",
                 (json.dumps(asdict(summary), indent=2) + "\n").encode())


# ---------------------------------------------------------------------------- writer process


class _ChunkSet:
    """The writer process's files: the current chunk, rotation and retention."""

    def __init__(self, spec: _Run, ctrl: np.ndarray) -> None:
        self.directory = Path(spec.directory)
        self.spec = spec
        self.ctrl = ctrl
        self.dtype = record_dtype(spec.n_axes, spec.n_boards)
        self.chunk: _Chunk | None = None
        self.seq = 0

    def append(self, rows: np.ndarray) -> None:
        """Rows into the current chunk (a new one when it is full)."""
        while len(rows):
            chunk = self.chunk or self._new_chunk()
            part, rows = rows[:self.spec.chunk_records - chunk.count], \
                rows[self.spec.chunk_records - chunk.count:]
            chunk.append(part)
            if chunk.count >= self.spec.chunk_records:
                chunk.close()
                self.chunk = None
                self._retain()

    def close(self) -> None:
        if self.chunk is not None:
            self.chunk.close()
            self.chunk = None

    def _new_chunk(self) -> _Chunk:
        self.seq += 1
        self.ctrl[_CHUNKS] = self.seq
        name = f"{self.spec.run}-{self.seq:06d}{SUFFIX}"
        self.chunk = _Chunk(self.directory / name, self.dtype)
        return self.chunk

    def _retain(self) -> None:
        files = chunks(self.directory)
        sizes = {p: p.stat().st_size for p in files}
        total = sum(sizes.values())
        current = self.chunk.path if self.chunk is not None else None
        for p in files:
            if total <= self.spec.max_bytes:
                break
            if p == current:
                continue
            p.unlink(missing_ok=True)
            total -= sizes[p]
            self.ctrl[_DELETED] += 1
            log.info("telemetry: deleted %s (set over %d bytes)", p.name, self.spec.max_bytes)


def _drain(ctrl: np.ndarray, ring: RecordRing, files: _ChunkSet) -> None:
    """Write every slot the loop committed, then free them (``TAIL``)."""
    tail, head, cap = int(ctrl[_TAIL]), int(ctrl[_HEAD]), ring.size
    while tail < head:
        start = tail % cap
        n = min(head - tail, cap - start)
        files.append(ring.rows(start, n))
        tail += n
        ctrl[_TAIL] = tail


def _writer_main() -> None:
    """The writer process (``sys.argv``: the package's root, the run as JSON; stdin: the
    daemon's ``flush`` / ``stop`` lines): drain every ``flush_interval_s`` or when asked,
    until ``stop``, the end of stdin (the daemon is gone) or SIGTERM; then drain, fsync,
    write the summary, exit."""
    spec = _Run(**json.loads(sys.argv[2]))
    logging.basicConfig(level=logging.WARNING, format="fo-telemetry: %(message)s")
    os.nice(WRITER_NICE)
    stopping = False

    def on_term(_sig: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's ^C: the daemon stops us
    buf = _map(spec.fd, _CONTROL_BYTES + RecordRing.nbytes(spec.size, spec.n_axes,
                                                            spec.n_boards))
    os.close(spec.fd)
    ctrl = _control(buf)
    ring = RecordRing(spec.size, spec.n_axes, spec.n_boards, memoryview(buf)[_CONTROL_BYTES:])
    files = _ChunkSet(spec, ctrl)
    commands = select.poll()
    commands.register(0, select.POLLIN)
    reported = 0
    try:
        while not stopping:
            if commands.poll(spec.flush_interval_s * 1e3):
                said = os.read(0, 4096)
                stopping = not said or b"stop" in said  # b"": the daemon is gone
            _drain(ctrl, ring, files)
            dropped = int(ctrl[_DROPPED])
            if dropped != reported:
                log.warning("telemetry queue full: %d records dropped so far", dropped)
                reported = dropped
    finally:
        try:
            _drain(ctrl, ring, files)
        finally:
            files.close()
            _save_summary(files.directory,
                          _summary(ctrl, spec.run, spec.n_axes, spec.n_boards, spec.started))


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
