"""Looking at recorded telemetry: a summary, flat columns for other tools, a picture.

How it works: the daemon writes one structured row per cycle
(``daemon.telemetry.record_dtype``). :func:`summarize` turns a run's rows into
plain numbers (time span, records, drops, faults, per-axis tracking error and
tension statistics over the cycles the axis was driven). :func:`flat_table`
spreads the per-axis fields into scalar columns (``angle_0 .. angle_23``) and
names the states, so pandas, polars and DuckDB read :func:`export`'s file
directly (Parquet through pyarrow, the ``parquet`` extra, or CSV with no
dependency). :func:`plot` draws angles, setpoints, tensions and errors over
time with faults marked (matplotlib, the ``plot`` extra). See docs/technician.md.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.daemon.telemetry import STATE_CODES, flat_columns
from fo_firmware_host.extras import requires_extra
from fo_firmware_host.files import atomic_write
from protocol.errors import FileFormatError

_OFF = int(AxisStatus.OFF)
EXPORT_SUFFIXES = (".parquet", ".csv")


def _stats(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"mean": None, "rms": None, "max_abs": None}
    return {"mean": float(v.mean()), "rms": float(np.sqrt(np.mean(v * v))),
            "max_abs": float(np.abs(v).max())}


def summarize(records: np.ndarray, *, dropped: int | None = None) -> dict[str, Any]:
    """A run's rows as plain numbers. ``dropped``: what the writer counted (its summary
    file); the cycle gaps seen in the rows are reported beside it."""
    n = len(records)
    out: dict[str, Any] = {"records": n, "dropped_by_writer": dropped}
    if n == 0:
        return {**out, "start_unix_s": None, "end_unix_s": None, "span_s": 0.0,
                "cycle_gaps": 0, "late_cycles": 0, "fault_cycles": 0, "states": {},
                "axes": []}
    cycles = records["cycle"].astype(np.int64)
    t = records["time"]
    states = {STATE_CODES[code].value: int(count)
              for code, count in zip(*np.unique(records["state"], return_counts=True),
                                     strict=True) if code < len(STATE_CODES)}
    driven = (records["status"] & _OFF) == 0
    error = (records["angle"] - records["setpoint"]).astype(np.float64)
    axes = []
    for axis in range(records["angle"].shape[1]):
        on = driven[:, axis]
        axes.append({
            "axis": axis, "driven_cycles": int(on.sum()),
            "error_rad": _stats(error[on, axis]),
            "tension_n": {**_stats(records["tension"][on, axis].astype(np.float64)),
                          "max": float(records["tension"][on, axis].max()) if on.any() else None},
            "measured_current_a": _stats(records["measured_current"][on, axis]
                                         .astype(np.float64)),
        })
    return {**out, "start_unix_s": float(t[0]), "end_unix_s": float(t[-1]),
            "span_s": float(t[-1] - t[0]),
            "cycle_gaps": int(np.sum(np.maximum(np.diff(cycles) - 1, 0))),
            "late_cycles": int(records["late"].sum()),
            "fault_cycles": int(np.count_nonzero(records["faults"])),
            "states": states, "axes": axes}


def flat_table(records: np.ndarray) -> dict[str, np.ndarray]:
    """Scalar columns: per-axis fields as ``name_k``, ``state`` as its name."""
    cols = flat_columns(records)
    names = np.array([s.value for s in STATE_CODES])
    cols["state"] = names[np.minimum(records["state"], len(names) - 1)]
    return cols


def _csv_bytes(cols: dict[str, np.ndarray]) -> bytes:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(cols)
    writer.writerows(zip(*(c.tolist() for c in cols.values()), strict=True))
    return text.getvalue().encode()


def _parquet_bytes(cols: dict[str, np.ndarray]) -> bytes:
    with requires_extra("parquet"):
        import pyarrow as pa
        import pyarrow.parquet as pq
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(cols), sink)
    return bytes(sink.getvalue().to_pybytes())


def export(records: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write the rows as a flat table (``.parquet`` or ``.csv``, by suffix), atomically."""
    target = Path(path)
    if target.suffix not in EXPORT_SUFFIXES:
        raise FileFormatError(target, f"export to {' or '.join(EXPORT_SUFFIXES)}, "
                                      f"not {target.suffix or 'no suffix'!r}")
    cols = flat_table(records)
    data = _parquet_bytes(cols) if target.suffix == ".parquet" else _csv_bytes(cols)
    return atomic_write(target, data)


def plot(records: np.ndarray, path: str | os.PathLike[str], axes: list[int] | None = None
         ) -> Path:
    """Angles and setpoints, tensions, tracking errors over time, faults shaded (PNG)."""
    with requires_extra("plot"):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    if len(records) == 0:
        raise FileFormatError(path, "no telemetry records to plot")
    chosen = axes if axes is not None else list(range(records["angle"].shape[1]))
    t = records["time"] - records["time"][0]
    fig, (ax_q, ax_t, ax_e) = plt.subplots(3, 1, sharex=True, figsize=(10, 8))
    for k in chosen:
        line, = ax_q.plot(t, records["angle"][:, k], lw=0.8)
        ax_q.plot(t, records["setpoint"][:, k], lw=0.8, ls="--", color=line.get_color())
        ax_t.plot(t, records["tension"][:, k], lw=0.8)
        ax_e.plot(t, 1e3 * (records["angle"][:, k] - records["setpoint"][:, k]), lw=0.8)
    faulted = records["faults"] != 0
    for ax in (ax_q, ax_t, ax_e):
        if faulted.any():
            ax.fill_between(t, 0, 1, where=faulted, transform=ax.get_xaxis_transform(),
                            color="red", alpha=0.15, lw=0, label="fault")
        ax.grid(alpha=0.3)
    ax_q.set_ylabel("angle (rad)\nsolid: measured, dashed: setpoint")
    ax_t.set_ylabel("tension (N)")
    ax_e.set_ylabel("tracking error (mrad)")
    ax_e.set_xlabel("time since the first record (s)")
    if faulted.any():
        ax_q.legend(loc="upper right")
    fig.suptitle(f"telemetry: {len(records)} records, axes {chosen[0]}..{chosen[-1]}"
                 if len(chosen) > 1 else f"telemetry: {len(records)} records, axis {chosen[0]}")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return atomic_write(path, buf.getvalue())
