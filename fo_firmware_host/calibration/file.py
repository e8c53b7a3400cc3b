"""The calibration file: what ``fo calibrate`` writes and the daemon loads.

JSON, not TOML: the file is written and read by programs (floats round-trip
exactly with ``repr``; per-axis records nest naturally; the same stdlib codec
serves the reports and the recording index), and a technician does not hand-edit
it: a CRC-32 over the canonical body refuses edited or damaged files. Layout::

    {"format": "fo-calibration", "version": 1, "tool_version": "0.1.0",
     "created": "2024-05-01T12:00:00Z",
     "boards": [{"node": 1, "serial": 4660}, ...],
     "axes": [{"axis": 0, "status": "ok", "reason": "",
               "zero_offset_counts": 512.3, "direction": 1, "motor_sign": 1,
               "motor_counts_per_rad": 3712.0, "motor_zero_counts": 0.0,
               "backlash_rad": 0.035, "coulomb_pos_n": 1.6, "coulomb_neg_n": 1.6,
               "viscous_pos_n_s_per_rad": 0.0, "viscous_neg_n_s_per_rad": 0.0,
               "drive": {"kt_nm_per_a": 0.01, ...},
               "quality": {"zero_noise_counts": 0.3, ...}}, ...],
     "crc32": "0x1234abcd"}

A failed axis keeps ``status = "failed"`` and its reason; its values are the
nominal defaults, and :func:`to_axis_calibration` gives those to the controller
(use :attr:`Calibration.usable` to keep it disabled).
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from fo_firmware_host.control.axis_model import N_AXES, AxisCalibration
from fo_firmware_host.files import atomic_write
from protocol.errors import FileFormatError

CAL_FORMAT = "fo-calibration"
CAL_VERSION = 1

_NOMINAL = AxisCalibration()


@dataclass(frozen=True)
class Drive:
    """Design constants of one axis' drive (nominal unless measured)."""

    kt_nm_per_a: float = float(_NOMINAL.kt_nm_per_a[0])
    gear_ratio: float = float(_NOMINAL.gear_ratio[0])
    capstan_radius_m: float = float(_NOMINAL.capstan_radius_m[0])
    pretension_n: float = float(_NOMINAL.pretension_n[0])
    tension_floor_n: float = float(_NOMINAL.tension_floor_n[0])
    tension_max_n: float = float(_NOMINAL.tension_max_n[0])
    joint_limit_rad: float = float(_NOMINAL.joint_limit_rad[0])


@dataclass(frozen=True)
class AxisEntry:
    """One axis of the file."""

    axis: int
    status: str = "ok"
    """"ok" or "failed"."""
    reason: str = ""
    zero_offset_counts: float = float(_NOMINAL.zero_offset_counts[0])
    direction: int = 1
    motor_sign: int = 1
    motor_counts_per_rad: float = abs(float(_NOMINAL.motor_counts_per_rad[0]))
    motor_zero_counts: float = 0.0
    backlash_rad: float = 0.0
    coulomb_pos_n: float = 0.0
    coulomb_neg_n: float = 0.0
    viscous_pos_n_s_per_rad: float = 0.0
    viscous_neg_n_s_per_rad: float = 0.0
    drive: Drive = field(default_factory=Drive)
    quality: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Calibration:
    """A whole module's calibration."""

    boards: tuple[tuple[int, int], ...]
    """(node, serial number) of every board, in node order."""
    axes: tuple[AxisEntry, ...]
    tool_version: str
    created: str
    """ISO 8601 UTC time of the run."""
    version: int = CAL_VERSION
    source: str = ""
    """Where it was read from ('' if built in memory)."""

    @property
    def usable(self) -> np.ndarray:
        """Boolean mask: axes whose calibration succeeded."""
        return np.array([a.status == "ok" for a in self.axes], dtype=bool)


# ----------------------------------------------------------------------------- write
def to_json(cal: Calibration) -> dict[str, Any]:
    """The file's JSON document (with its CRC)."""
    body = {
        "format": CAL_FORMAT,
        "version": cal.version,
        "tool_version": cal.tool_version,
        "created": cal.created,
        "boards": [{"node": n, "serial": s} for n, s in cal.boards],
        "axes": [
            {
                **{k: v for k, v in asdict(a).items() if k not in ("drive", "quality")},
                "drive": asdict(a.drive),
                "quality": dict(a.quality),
            }
            for a in cal.axes
        ],
    }
    return {**body, "crc32": _crc(body)}


def _crc(body: Mapping[str, Any]) -> str:
    canon = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return f"0x{zlib.crc32(canon.encode()):08x}"


def write_calibration(path: str | Path, cal: Calibration, *, dry_run: bool = False) -> bytes:
    """Validate and write ``cal`` atomically, keeping the earlier file as ``path~``.

    Returns the bytes (written or, with ``dry_run``, that would have been).
    """
    problem = _validate_doc(to_json(cal))
    if problem:
        raise ValueError(f"calibration not written: {problem}")
    data = (json.dumps(to_json(cal), indent=1, allow_nan=False) + "\n").encode()
    if not dry_run:
        atomic_write(path, data, backup=True)
    return data


# ----------------------------------------------------------------------------- read
def read_calibration(path: str | Path) -> Calibration:
    """Load and validate a calibration file; refuse it with one FileFormatError line."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FileFormatError(p, f"cannot read: {exc.strerror or exc}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(p, f"not valid JSON ({exc})") from exc
    problem = _validate_doc(doc)
    if problem:
        raise FileFormatError(p, problem)
    body = {k: v for k, v in doc.items() if k != "crc32"}
    if doc.get("crc32") != _crc(body):
        raise FileFormatError(p, "crc32: does not match the content (edited or damaged)")
    return _from_doc(doc, str(p))


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


_AXIS_NUMBERS: dict[str, tuple[float, float]] = {
    "zero_offset_counts": (0.0, 1024.0),
    "motor_counts_per_rad": (1e-6, 1e9),
    "motor_zero_counts": (-1e12, 1e12),
    "backlash_rad": (0.0, 0.5),
    "coulomb_pos_n": (0.0, 100.0),
    "coulomb_neg_n": (0.0, 100.0),
    "viscous_pos_n_s_per_rad": (0.0, 1e3),
    "viscous_neg_n_s_per_rad": (0.0, 1e3),
}
#: plausible physical ranges [lo, hi] of the drive constants (those of the plant model,
#: docs/plant.md); a file that passes its CRC is still refused outside them
_DRIVE_NUMBERS: dict[str, tuple[float, float]] = {
    "kt_nm_per_a": (1e-4, 1.0),
    "gear_ratio": (1.0, 1000.0),
    "capstan_radius_m": (5e-4, 0.1),
    "pretension_n": (0.0, 1000.0),
    "tension_floor_n": (0.0, 1000.0),
    "tension_max_n": (0.0, 1000.0),
    "joint_limit_rad": (0.01, math.pi / 2),
}
_DRIVE_KEYS = tuple(f.name for f in fields(Drive))
assert set(_DRIVE_KEYS) == set(_DRIVE_NUMBERS)


def _validate_doc(doc: Any) -> str:
    """Why a document is not a valid calibration ('' if it is); names the key."""
    if not isinstance(doc, dict):
        return "top level: expected an object"
    if doc.get("format") != CAL_FORMAT:
        return f"format: expected {CAL_FORMAT!r}, got {doc.get('format')!r}"
    if doc.get("version") != CAL_VERSION:
        return f"version: expected {CAL_VERSION}, got {doc.get('version')!r}"
    for key in ("tool_version", "created"):
        if not isinstance(doc.get(key), str) or not doc[key]:
            return f"{key}: missing or not a string"
    boards = doc.get("boards")
    if not isinstance(boards, list) or not boards:
        return "boards: expected a list of {node, serial}"
    nodes = []
    for i, b in enumerate(boards):
        if not isinstance(b, dict) or set(b) != {"node", "serial"}:
            return f"boards[{i}]: expected {{node, serial}}"
        if not all(isinstance(b[k], int) and not isinstance(b[k], bool) for k in b):
            return f"boards[{i}]: node and serial must be integers"
        if not 1 <= b["node"] <= 127 or b["serial"] < 0:
            return f"boards[{i}]: node must be 1..127, serial >= 0"
        nodes.append(b["node"])
    if len(set(nodes)) != len(nodes):
        return "boards: duplicate node"
    axes = doc.get("axes")
    if not isinstance(axes, list) or not axes:
        return "axes: expected a list"
    for i, a in enumerate(axes):
        where = f"axes[{i}]"
        if not isinstance(a, dict):
            return f"{where}: expected an object"
        if a.get("axis") != i:
            return f"{where}.axis: expected {i}, got {a.get('axis')!r}"
        if a.get("status") not in ("ok", "failed"):
            return f"{where}.status: expected 'ok' or 'failed'"
        if not isinstance(a.get("reason"), str):
            return f"{where}.reason: expected a string"
        for key, (lo, hi) in _AXIS_NUMBERS.items():
            v: Any = a.get(key)
            if not _is_num(v) or not lo <= v < hi:
                return f"{where}.{key}: {v!r} is not a number in [{lo:g}, {hi:g})"
        for key in ("direction", "motor_sign"):
            if a.get(key) not in (1, -1) or isinstance(a.get(key), bool):
                return f"{where}.{key}: must be 1 or -1"
        drive = a.get("drive")
        if not isinstance(drive, dict) or set(drive) != set(_DRIVE_KEYS):
            return f"{where}.drive: expected the keys {', '.join(_DRIVE_KEYS)}"
        for key, (lo, hi) in _DRIVE_NUMBERS.items():
            v = drive[key]
            if not _is_num(v) or not lo <= v <= hi:
                return f"{where}.drive.{key}: {v!r} is not a number in [{lo:g}, {hi:g}]"
        if not drive["tension_floor_n"] < drive["pretension_n"] < drive["tension_max_n"]:
            return f"{where}.drive: need tension_floor_n < pretension_n < tension_max_n"
        quality = a.get("quality")
        if not isinstance(quality, dict) or not all(
            isinstance(k, str) and _is_num(v) for k, v in quality.items()
        ):
            return f"{where}.quality: expected {{name: finite number}}"
        extra = set(a) - {f.name for f in fields(AxisEntry)}
        if extra:
            return f"{where}: unknown key {sorted(extra)[0]!r}"
    extra = set(doc) - {"format", "version", "tool_version", "created", "boards", "axes", "crc32"}
    if extra:
        return f"unknown key {sorted(extra)[0]!r}"
    return ""


def _from_doc(doc: Mapping[str, Any], source: str) -> Calibration:
    axes = []
    for a in doc["axes"]:
        kw = {k: v for k, v in a.items() if k not in ("drive", "quality")}
        axes.append(AxisEntry(**kw, drive=Drive(**a["drive"]), quality=dict(a["quality"])))
    return Calibration(
        boards=tuple((b["node"], b["serial"]) for b in doc["boards"]),
        axes=tuple(axes),
        tool_version=doc["tool_version"],
        created=doc["created"],
        version=doc["version"],
        source=source,
    )


# ----------------------------------------------------------------------------- use
def check_matches(cal: Calibration, serials: Sequence[tuple[int, int]] | Mapping[int, int]) -> None:
    """Refuse (FileFormatError, one line) a calibration made for another module."""
    connected = dict(serials.items() if isinstance(serials, Mapping) else serials)
    mine = dict(cal.boards)
    if connected == mine:
        return
    where = cal.source or "calibration"
    for node in sorted(set(mine) | set(connected)):
        if mine.get(node) != connected.get(node):
            have = "absent" if node not in connected else f"serial {connected[node]}"
            want = "absent" if node not in mine else f"serial {mine[node]}"
            raise FileFormatError(
                where,
                f"made for another module: board {node} is {have}, the file expects {want}",
            )


def to_axis_calibration(cal: Calibration) -> AxisCalibration:
    """The controller's per-axis arrays (``control.axis_model.AxisCalibration``)."""
    if len(cal.axes) != N_AXES:
        raise FileFormatError(
            cal.source or "calibration",
            f"axes: {len(cal.axes)} in the file, the controller needs {N_AXES}",
        )

    def arr(get: Any) -> np.ndarray:
        return np.array([float(get(a)) for a in cal.axes], dtype=np.float64)

    out = AxisCalibration(
        zero_offset_counts=arr(lambda a: a.zero_offset_counts),
        direction=arr(lambda a: a.direction),
        motor_counts_per_rad=arr(lambda a: a.motor_sign * a.motor_counts_per_rad),
        motor_zero_counts=arr(lambda a: a.motor_zero_counts),
        backlash_rad=arr(lambda a: a.backlash_rad),
        coulomb_pos_n=arr(lambda a: a.coulomb_pos_n),
        coulomb_neg_n=arr(lambda a: a.coulomb_neg_n),
        viscous_pos_n_s_per_rad=arr(lambda a: a.viscous_pos_n_s_per_rad),
        viscous_neg_n_s_per_rad=arr(lambda a: a.viscous_neg_n_s_per_rad),
        kt_nm_per_a=arr(lambda a: a.drive.kt_nm_per_a),
        gear_ratio=arr(lambda a: a.drive.gear_ratio),
        capstan_radius_m=arr(lambda a: a.drive.capstan_radius_m),
        pretension_n=arr(lambda a: a.drive.pretension_n),
        tension_floor_n=arr(lambda a: a.drive.tension_floor_n),
        tension_max_n=arr(lambda a: a.drive.tension_max_n),
        joint_limit_rad=arr(lambda a: a.drive.joint_limit_rad),
    )
    try:
        return out.validated()
    except ValueError as exc:
        raise FileFormatError(cal.source or "calibration", str(exc)) from exc
