"""Raw capture of a calibration run: every sample kept, so the fits can be rerun later.

A *trace* is what the module reported, cycle by cycle, while one step ran: module
time, the raw AS5040 words, the motor encoder counts, the measured motor currents
(all axes, not only the driven one: a swapped encoder shows on another column) and
the currents the host commanded.

``--record DIR`` writes one ``.npz`` per step record plus ``index.json``::

    {"format": "fo-calibration-recording", "version": 1, "tool_version": "...",
     "created": "2024-01-01T00:00:00Z", "n_axes": 24,
     "boards": [{"node": 1, "serial": 4660}, ...],
     "config": {...procedure settings...},
     "steps": [{"file": "0001_check.npz", "step": "check", "label": "check",
                "axes": [], "meta": {...}, "n_samples": 200}, ...]}

The index is rewritten atomically after every step, so an aborted run leaves a
valid (shorter) recording. ``load_recording`` validates the index and every array
and refuses a bad directory with one :class:`FileFormatError` line.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.files import atomic_write
from protocol.errors import FileFormatError

RECORDING_FORMAT = "fo-calibration-recording"
RECORDING_VERSION = 1
INDEX_NAME = "index.json"

FloatArray = NDArray[np.float64]
MetaValue = float | int | str | bool | list[float] | list[int]
Meta = Mapping[str, MetaValue]

_ARRAYS = ("t", "words", "motor_counts", "current_a", "command_a")


@dataclass(frozen=True, eq=False)
class Trace:
    """Samples of one step: ``t`` (n,) module seconds; the rest (n, n_axes)."""

    t: FloatArray
    words: NDArray[np.uint16]
    motor_counts: NDArray[np.int64]
    current_a: FloatArray
    command_a: FloatArray

    def __post_init__(self) -> None:
        problem = trace_problem(self)
        if problem:
            raise ValueError(f"trace: {problem}")

    @property
    def n_samples(self) -> int:
        """Number of cycles recorded."""
        return int(self.t.shape[0])

    @property
    def n_axes(self) -> int:
        """Number of axes per sample."""
        return int(self.words.shape[1])

    @property
    def dt(self) -> float:
        """Median sample period (s); 0 for fewer than two samples."""
        return float(np.median(np.diff(self.t))) if self.n_samples > 1 else 0.0

    @property
    def duration(self) -> float:
        """Module time covered (s)."""
        return float(self.t[-1] - self.t[0]) + self.dt if self.n_samples else 0.0

    @staticmethod
    def from_rows(
        t: Sequence[float],
        words: Sequence[NDArray[np.uint16]],
        motor_counts: Sequence[NDArray[np.int64]],
        current_a: Sequence[FloatArray],
        command_a: Sequence[FloatArray],
    ) -> Trace:
        """Stack per-cycle rows into a trace."""
        return Trace(
            np.asarray(t, dtype=np.float64),
            np.asarray(words, dtype=np.uint16),
            np.asarray(motor_counts, dtype=np.int64),
            np.asarray(current_a, dtype=np.float64),
            np.asarray(command_a, dtype=np.float64),
        )

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The arrays by name (what the ``.npz`` holds)."""
        return {name: getattr(self, name) for name in _ARRAYS}


def trace_problem(trace: Trace) -> str:
    """Why a trace is malformed ('' when it is fine)."""
    t = trace.t
    if not isinstance(t, np.ndarray) or t.ndim != 1:
        return "t must be a 1-d array"
    n = t.shape[0]
    for name in _ARRAYS[1:]:
        arr = getattr(trace, name)
        if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[0] != n:
            return f"{name} must be an array of shape (n_samples={n}, n_axes)"
        if arr.shape[1] != trace.words.shape[1]:
            return f"{name} has {arr.shape[1]} axes, words {trace.words.shape[1]}"
    if trace.words.dtype != np.uint16:
        return "words must be uint16"
    if trace.motor_counts.dtype != np.int64:
        return "motor_counts must be int64"
    if n and not np.all(np.isfinite(t)):
        return "t has non-finite values"
    if n > 1 and np.any(np.diff(t) <= 0):
        return "t must increase"
    if not np.all(np.isfinite(trace.command_a)):
        return "command_a has non-finite values"
    return ""


@dataclass(frozen=True, eq=False)
class StepRecord:
    """One recorded step: which step, which axes were driven, its settings, the trace."""

    step: str
    label: str
    axes: tuple[int, ...]
    trace: Trace
    meta: Meta = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Recording:
    """A loaded recording directory."""

    path: Path
    n_axes: int
    boards: tuple[tuple[int, int], ...]
    config: Mapping[str, Any]
    steps: tuple[StepRecord, ...]
    tool_version: str
    created: str


def _json_meta(meta: Meta) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in meta.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"meta {key}: non-finite value")
        out[key] = value
    return out


class Recorder:
    """Writes step records into a directory as they come (``--record DIR``)."""

    def __init__(
        self,
        path: str | Path,
        n_axes: int,
        boards: Sequence[tuple[int, int]],
        *,
        tool_version: str,
        created: str,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        if (self.path / INDEX_NAME).exists():
            raise FileFormatError(self.path, "already holds a recording (choose an empty DIR)")
        self._head: dict[str, Any] = {
            "format": RECORDING_FORMAT,
            "version": RECORDING_VERSION,
            "tool_version": tool_version,
            "created": created,
            "n_axes": n_axes,
            "boards": [{"node": n, "serial": s} for n, s in boards],
            "config": dict(config or {}),
        }
        self._steps: list[dict[str, Any]] = []
        self._write_index()

    def add(self, record: StepRecord) -> Path:
        """Write one step's arrays and update the index; returns the ``.npz`` path."""
        name = f"{len(self._steps) + 1:04d}_{record.label}.npz"
        target = self.path / name
        with target.open("wb") as fh:
            tr = record.trace
            np.savez_compressed(
                fh,
                t=tr.t,
                words=tr.words,
                motor_counts=tr.motor_counts,
                current_a=tr.current_a,
                command_a=tr.command_a,
            )
        self._steps.append(
            {
                "file": name,
                "step": record.step,
                "label": record.label,
                "axes": list(record.axes),
                "meta": _json_meta(record.meta),
                "n_samples": record.trace.n_samples,
            }
        )
        self._write_index()
        return target

    def _write_index(self) -> None:
        doc = {**self._head, "steps": self._steps}
        atomic_write(self.path / INDEX_NAME, (json.dumps(doc, indent=1) + "\n").encode())


def _req(doc: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    value = doc.get(key)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ValueError(f"{where}{key}: missing or of the wrong type")
    return value


def load_recording(path: str | Path) -> Recording:
    """Load and validate a recording directory (refused with one FileFormatError line)."""
    root = Path(path)
    index = root / INDEX_NAME
    try:
        doc = json.loads(index.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FileFormatError(index, f"cannot read: {exc.strerror or exc}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(index, f"not valid JSON: {exc}") from exc
    try:
        return _parse_recording(root, doc)
    except ValueError as exc:
        raise FileFormatError(index, str(exc)) from exc


def _parse_recording(root: Path, doc: Any) -> Recording:
    if not isinstance(doc, dict):
        raise ValueError("top level must be an object")
    if doc.get("format") != RECORDING_FORMAT:
        raise ValueError(f"format: expected {RECORDING_FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != RECORDING_VERSION:
        raise ValueError(f"version: expected {RECORDING_VERSION}, got {doc.get('version')!r}")
    n_axes = _req(doc, "n_axes", int, "")
    if n_axes < 1:
        raise ValueError("n_axes: must be >= 1")
    boards = []
    for i, b in enumerate(_req(doc, "boards", list, "")):
        if not isinstance(b, dict):
            raise ValueError(f"boards[{i}]: expected an object")
        boards.append(
            (_req(b, "node", int, f"boards[{i}]."), _req(b, "serial", int, f"boards[{i}]."))
        )
    steps = []
    for i, entry in enumerate(_req(doc, "steps", list, "")):
        where = f"steps[{i}]."
        if not isinstance(entry, dict):
            raise ValueError(f"steps[{i}]: expected an object")
        name = _req(entry, "file", str, where)
        if "/" in name or "\\" in name or name.startswith("."):
            raise ValueError(f"{where}file: {name!r} must be a plain file name")
        axes = _req(entry, "axes", list, where)
        if not all(isinstance(a, int) and 0 <= a < n_axes for a in axes):
            raise ValueError(f"{where}axes: expected axis numbers 0..{n_axes - 1}")
        meta = _req(entry, "meta", dict, where)
        trace = _load_trace(root / name, f"{where}file {name}")
        if trace.n_axes != n_axes:
            raise ValueError(f"{where}file {name}: {trace.n_axes} axes, index says {n_axes}")
        if trace.n_samples != _req(entry, "n_samples", int, where):
            raise ValueError(f"{where}n_samples: does not match {name}")
        steps.append(
            StepRecord(
                _req(entry, "step", str, where),
                _req(entry, "label", str, where),
                tuple(axes),
                trace,
                meta,
            )
        )
    return Recording(
        root,
        n_axes,
        tuple(boards),
        _req(doc, "config", dict, ""),
        tuple(steps),
        _req(doc, "tool_version", str, ""),
        _req(doc, "created", str, ""),
    )


def _load_trace(path: Path, where: str) -> Trace:
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in _ARRAYS if k not in data.files]
            if missing:
                raise ValueError(f"{where}: missing array {missing[0]!r}")
            arrays = {k: data[k] for k in _ARRAYS}
    except OSError as exc:
        raise ValueError(f"{where}: cannot read ({exc})") from exc
    except (ValueError, EOFError) as exc:
        if str(exc).startswith(where):
            raise
        raise ValueError(f"{where}: not a valid .npz ({exc})") from exc
    try:
        return Trace(**arrays)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc
