"""Joint lookup tables (``.fot``): solved shapes the daemon streams to the boards.

How it works
------------
A ``.fot`` file is one self-describing binary blob, all little-endian::

    offset  size  field
    0       8     magic  b"\\x89FOT\\r\\n\\x1a\\n"  (PNG-style: catches text-mode
                  mangling and truncated downloads at the first bytes)
    8       2     u16 format version (FORMAT_VERSION)
    10      2     u16 flags (0)
    12      4     u32 length H of the JSON header
    16      8     u64 total file length (a truncated file says so plainly)
    24      H     UTF-8 JSON header, padded with spaces to a multiple of 8
    ...           data blocks: one C-order array per column, each 8-aligned
    end-4   4     u32 CRC-32 (zlib) of every byte before it

The JSON header holds the geometry constants the table was solved for, the
schema (link order, axis order, node order, units), one small dict per entry
(shape spec, solver status and mode, active limits, size of its multiplier
vector) and the list of columns (name, dtype, shape, offset, nbytes). The
numbers themselves (joint values, node points and normals, errors, costs) are
raw float64 columns of shape (n, ...), so they round-trip bit for bit; the
solver's constraint multipliers ``lam_g`` (warm re-solve state, length
depending on the solver mode) are one ragged column, cut by those sizes.

Why not ``.npz``: a zip's CRCs cover each member separately but not the whole
file, object arrays invite pickle on load, and a C/C++ reader (firmware tools,
the daemon's successors) would need a zip and npy parser. This layout is a
fixed 24-byte prefix, JSON, and arrays at known offsets: readable with a few
lines in any language, mmap-able, and checked end to end by one CRC.

Reading checks, in order: size, magic, declared length (truncation), CRC,
format version, header and column layout, geometry and schema. Any failure
raises :class:`protocol.errors.FileFormatError` with one line naming the file.
The fixed prefix and the trailing CRC stay the same in every future version.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import struct
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fo_firmware_host.files import atomic_write
from fo_firmware_host.kinematics.solution import FloatArray, IKSolution
from fo_firmware_host.table_spec import ShapeSpec
from protocol.errors import FileFormatError

MAGIC = b"\x89FOT\r\n\x1a\n"
FORMAT_VERSION = 1
SUFFIX = ".fot"
_PREFIX = struct.Struct("<8sHHIQ")
_CRC = struct.Struct("<I")

#: Links in docs/kinematics.md order, directed inner -> outer (1-based node ids).
LINKS: tuple[tuple[int, int], ...] = (
    (1, 2), (1, 4), (1, 6), (1, 8), (2, 3), (2, 9),
    (4, 3), (4, 5), (6, 5), (6, 7), (8, 7), (8, 9),
)

# (column, dtype, shape of one entry) for every array stored per entry.
_COLUMNS: tuple[tuple[str, str, tuple[int, ...]], ...] = (
    ("alpha", "<f8", (12,)),
    ("beta", "<f8", (12,)),
    ("tau", "<f8", (12,)),
    ("l", "<f8", (12,)),
    ("yaw", "<f8", ()),
    ("nodes", "<f8", (9, 3)),
    ("normals", "<f8", (9, 3)),
    ("d", "<f8", (8,)),
    ("a", "<f8", (8,)),
    ("F", "<f8", ()),
    ("Fp", "<f8", ()),
    ("Fo", "<f8", ()),
    ("ko", "<f8", ()),
    ("kp", "<f8", ()),
    ("loop_residual_m", "<f8", ()),
    ("time_s", "<f8", ()),
    ("iterations", "<i8", ()),
    ("converged", "|u1", ()),
)
_SCALARS = ("yaw", "F", "Fp", "Fo", "ko", "kp", "loop_residual_m", "time_s")


def schema() -> dict[str, Any]:
    """The axis/joint schema this build writes and expects (link order from the mesh)."""
    from fo_firmware_host.kinematics.mesh import design1

    links = [f"{i + 1}->{j + 1}" for i, j in design1(1).links.tolist()]
    return {
        "mesh": "design1(s=1)",
        "links": links,
        "axes": [f"{name}.{joint}" for name in links for joint in ("alpha", "beta")],
        "nodes": list(range(1, 10)),
        "error_nodes": list(range(2, 10)),
        "units": {"angles": "rad", "lengths": "m", "curvature": "1/m"},
        "columns": [c for c, _, _ in _COLUMNS],
    }


def current_geometry() -> dict[str, float]:
    """The constants of `kinematics.geometry.DEFAULT_GEOMETRY`, as a flat dict."""
    from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY

    return geometry_constants(DEFAULT_GEOMETRY)


def geometry_constants(source: Any) -> dict[str, float]:
    """The numeric constants of a `Geometry` (or a mapping of them), sorted by name."""
    if isinstance(source, Mapping):
        raw = dict(source)
    elif hasattr(source, "as_dict"):
        raw = source.as_dict()
    elif dataclasses.is_dataclass(source) and not isinstance(source, type):
        raw = dataclasses.asdict(source)
    else:
        raise TypeError(f"not a geometry: {source!r}")
    return {str(k): float(v) for k, v in sorted(raw.items())}


@dataclass(frozen=True)
class TableEntry:
    """One solved shape: the spec it was solved for and the solver's result."""

    shape: ShapeSpec
    solution: IKSolution

    @property
    def name(self) -> str:
        """The shape's name (unique within a table)."""
        return self.shape.name

    @property
    def ok(self) -> bool:
        """True if the solver converged (the daemon should play only these)."""
        return self.solution.converged


@dataclass(frozen=True)
class Table:
    """A lookup table: solved shapes for one geometry and schema."""

    entries: tuple[TableEntry, ...]
    geometry: Mapping[str, float]
    schema: Mapping[str, Any] = field(default_factory=schema)
    meta: Mapping[str, Any] = field(default_factory=dict)
    version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        names = [e.name for e in self.entries]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise ValueError(f"duplicate shape name {dup!r} in table")
        object.__setattr__(self, "_by_name", {n: i for i, n in enumerate(names)})

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[TableEntry]:
        return iter(self.entries)

    def __getitem__(self, key: int | str) -> TableEntry:
        if isinstance(key, str):
            index: dict[str, int] = getattr(self, "_by_name")  # noqa: B009
            if key not in index:
                raise KeyError(f"no shape named {key!r} in table")
            return self.entries[index[key]]
        return self.entries[key]

    def names(self) -> list[str]:
        """Shape names in table order."""
        return [e.name for e in self.entries]

    def get(self, name: str) -> TableEntry | None:
        """The entry named ``name``, or None."""
        try:
            return self[name]
        except KeyError:
            return None

    def select(self, kind: str | None = None, *, ko: float | None = None,
               kp: float | None = None, tol: float = 1e-9, **params: float) -> list[TableEntry]:
        """Entries matching every given field (numbers compared within ``tol``)."""
        def close(x: float, y: float) -> bool:
            return math.isclose(x, y, rel_tol=tol, abs_tol=tol)

        out = []
        for e in self.entries:
            s = e.shape
            p = s.param_dict
            if kind is not None and s.kind != kind:
                continue
            if ko is not None and not close(s.ko, ko):
                continue
            if kp is not None and not close(s.kp, kp):
                continue
            if any(k not in p or not close(p[k], v) for k, v in params.items()):
                continue
            out.append(e)
        return out

    def find(self, kind: str, *, ko: float | None = None, kp: float | None = None,
             tol: float = 1e-9, **params: float) -> TableEntry:
        """The one entry at these grid parameters, e.g. ``find("paraboloid", A=4, B=2, ko=0.1)``."""
        hits = self.select(kind, ko=ko, kp=kp, tol=tol, **params)
        if len(hits) != 1:
            what = ", ".join(f"{k}={v:g}" for k, v in
                             {**params, **({"ko": ko} if ko is not None else {}),
                              **({"kp": kp} if kp is not None else {})}.items())
            raise KeyError(f"{len(hits)} {kind} entries match {what or 'no parameters'}")
        return hits[0]

    def actuated(self) -> FloatArray:
        """(n, 24) actuated angles in axis order, rad."""
        return np.array([e.solution.actuated for e in self.entries]).reshape(len(self), 24)


def failed_solution(ko: float, kp: float, reason: str, time_s: float = 0.0) -> IKSolution:
    """An IKSolution that records a shape the solver could not handle (NaN values)."""
    nan = math.nan
    return IKSolution(
        alpha=np.full(12, nan), beta=np.full(12, nan), tau=np.full(12, nan),
        l=np.full(12, nan), yaw=nan, nodes=np.full((9, 3), nan),
        normals=np.full((9, 3), nan), d=np.full(8, nan), a=np.full(8, nan),
        F=nan, Fp=nan, Fo=nan, ko=ko, kp=kp, loop_residual_m=nan, converged=False,
        status=f"error: {reason}", time_s=time_s, iterations=0,
    )


def make_table(results: Sequence[tuple[ShapeSpec, IKSolution]],
               geometry: Mapping[str, float] | None = None,
               meta: Mapping[str, Any] | None = None) -> Table:
    """A Table from solved (spec, solution) pairs, for ``geometry`` (default: current)."""
    geom = dict(geometry) if geometry is not None else current_geometry()
    entries = tuple(TableEntry(s, sol) for s, sol in results)
    return Table(entries, geom, schema(), dict(meta or {}))


# --------------------------------------------------------------------------- encoding


def _pad8(n: int) -> int:
    return (-n) % 8


def encode_table(table: Table) -> bytes:
    """The bytes of a ``.fot`` file for ``table``."""
    n = len(table)
    columns: list[tuple[str, np.ndarray]] = []
    for name, dtype, shape in _COLUMNS:
        values = [getattr(e.solution, name) for e in table.entries]
        arr = np.asarray(values, dtype=np.dtype(dtype)).reshape((n, *shape))
        columns.append((name, np.ascontiguousarray(arr)))
    lam = [e.solution.lam_g for e in table.entries]
    flat = [np.asarray(x, dtype="<f8").reshape(-1) for x in lam if x is not None]
    columns.append(("lam_g", np.concatenate(flat) if flat else np.zeros(0, dtype="<f8")))
    layout = []
    offset = 0
    for name, arr in columns:
        layout.append({"name": name, "dtype": arr.dtype.str, "shape": list(arr.shape),
                       "offset": offset, "nbytes": arr.nbytes})
        offset += arr.nbytes + _pad8(arr.nbytes)
    header = {
        "format": "fo-table",
        "version": FORMAT_VERSION,
        "created": table.meta.get("created")
        or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "geometry": dict(table.geometry),
        "schema": dict(table.schema),
        "meta": {k: v for k, v in table.meta.items() if k != "created"},
        "count": n,
        "entries": [
            {**e.shape.to_json(), "status": str(e.solution.status), "mode": str(e.solution.mode),
             "active_limits": [str(x) for x in e.solution.active_limits],
             "lam_g_size": -1 if e.solution.lam_g is None else int(np.size(e.solution.lam_g))}
            for e in table.entries
        ],
        "columns": layout,
    }
    hjson = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    hjson += b" " * _pad8(len(hjson))
    total = _PREFIX.size + len(hjson) + offset + _CRC.size
    parts = [_PREFIX.pack(MAGIC, FORMAT_VERSION, 0, len(hjson), total), hjson]
    for _, arr in columns:
        parts.append(arr.tobytes())
        parts.append(b"\0" * _pad8(arr.nbytes))
    body = b"".join(parts)
    return body + _CRC.pack(zlib.crc32(body))


def write_table(path: str | os.PathLike[str], table: Table) -> Path:
    """Write ``table`` to ``path`` atomically (write, fsync, rename)."""
    return atomic_write(path, encode_table(table))


def decode_table(data: bytes, path: object = "<table>", *,
                 geometry: Mapping[str, float] | None = None,
                 check_geometry: bool = True) -> Table:
    """Parse and check ``.fot`` bytes; ``path`` names the file in errors."""
    def bad(reason: str) -> FileFormatError:
        return FileFormatError(path, reason)

    if len(data) < _PREFIX.size + _CRC.size or data[:8] != MAGIC:
        if data[:8] == MAGIC[:len(data[:8])] and len(data) < _PREFIX.size + _CRC.size:
            raise bad(f"truncated table ({len(data)} bytes)")
        raise bad("not an FO table file (bad magic)")
    _, version, _flags, hlen, total = _PREFIX.unpack_from(data)
    if len(data) != total:
        if len(data) < total:
            raise bad(f"truncated table ({len(data)} of {total} bytes)")
        raise bad(f"corrupt table: {len(data) - total} trailing bytes after the declared end")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[:-_CRC.size]) != crc:
        raise bad("corrupt table: CRC-32 mismatch")
    if version != FORMAT_VERSION:
        newer = "newer" if version > FORMAT_VERSION else "older"
        raise bad(f"table format version {version} is {newer} than this build reads "
                  f"({FORMAT_VERSION}); re-solve it with `fo solve table`")
    try:
        header = json.loads(data[_PREFIX.size:_PREFIX.size + hlen].decode())
        table = _from_header(header, data, _PREFIX.size + hlen, len(data) - _CRC.size)
    except FileFormatError:
        raise
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise bad(f"malformed table header: {exc}") from exc

    if table.schema.get("axes") != schema()["axes"]:
        raise bad("table uses another axis order than this build; re-solve it")
    if check_geometry:
        want = dict(geometry) if geometry is not None else current_geometry()
        diff = _geometry_diff(table.geometry, want)
        if diff:
            raise bad(f"table was solved for another geometry ({diff}); re-solve it")
    return table


def _geometry_diff(have: Mapping[str, float], want: Mapping[str, float]) -> str:
    out = []
    for key in sorted(set(have) | set(want)):
        if key not in have:
            out.append(f"{key} missing")
        elif key not in want:
            out.append(f"{key} unknown here")
        elif not math.isclose(have[key], want[key], rel_tol=1e-12, abs_tol=1e-15):
            out.append(f"{key}={have[key]:g}, here {want[key]:g}")
    return "; ".join(out[:4]) + ("; ..." if len(out) > 4 else "")


def _from_header(header: dict[str, Any], data: bytes, start: int, end: int) -> Table:
    if header.get("format") != "fo-table" or header.get("version") != FORMAT_VERSION:
        raise ValueError("header format/version do not match the prefix")
    n = int(header["count"])
    entries_meta = header["entries"]
    if len(entries_meta) != n:
        raise ValueError(f"{len(entries_meta)} entry records for count {n}")
    by_name = {c["name"]: c for c in header["columns"]}
    cols: dict[str, np.ndarray] = {}
    for name, dtype, shape in _COLUMNS:
        c = by_name[name]
        want_shape = [n, *shape]
        if c["dtype"] != np.dtype(dtype).str or list(c["shape"]) != want_shape:
            raise ValueError(f"column {name} is {c['dtype']}{c['shape']}, "
                             f"expected {np.dtype(dtype).str}{want_shape}")
        lo = start + int(c["offset"])
        nbytes = int(np.prod(want_shape)) * np.dtype(dtype).itemsize
        if int(c["nbytes"]) != nbytes or lo < start or lo + nbytes > end:
            raise ValueError(f"column {name} lies outside the data section")
        cols[name] = np.frombuffer(data, dtype=dtype, count=nbytes // np.dtype(dtype).itemsize,
                                   offset=lo).reshape(want_shape)
    sizes = [int(em["lam_g_size"]) for em in entries_meta]
    c = by_name["lam_g"]
    total = sum(max(k, 0) for k in sizes)
    lo = start + int(c["offset"])
    if (c["dtype"] != "<f8" or list(c["shape"]) != [total] or int(c["nbytes"]) != 8 * total
            or lo < start or lo + 8 * total > end or min(sizes, default=0) < -1):
        raise ValueError("column lam_g does not match the entry records")
    lam_all = np.frombuffer(data, dtype="<f8", count=total, offset=lo)
    entries = []
    pos = 0
    for i, em in enumerate(entries_meta):
        spec = ShapeSpec.from_json(em)
        kw: dict[str, Any] = {}
        for name, _, _ in _COLUMNS:
            v = cols[name][i]
            if name in _SCALARS:
                kw[name] = float(v)
            elif name == "iterations":
                kw[name] = int(v)
            elif name == "converged":
                kw[name] = bool(v)
            else:
                kw[name] = np.array(v, dtype=np.float64)
        lam_g = None
        if sizes[i] >= 0:
            lam_g = np.array(lam_all[pos:pos + sizes[i]], dtype=np.float64)
            pos += sizes[i]
        sol = IKSolution(status=str(em["status"]), mode=str(em["mode"]), lam_g=lam_g,
                         active_limits=tuple(str(x) for x in em["active_limits"]), **kw)
        entries.append(TableEntry(spec, sol))
    meta = dict(header.get("meta", {}))
    meta["created"] = header.get("created", "")
    geometry = {str(k): float(v) for k, v in dict(header["geometry"]).items()}
    return Table(tuple(entries), geometry, dict(header["schema"]), meta, FORMAT_VERSION)


def read_table(path: str | os.PathLike[str], *, geometry: Mapping[str, float] | None = None,
               check_geometry: bool = True) -> Table:
    """Read a ``.fot`` file, refusing a corrupt, foreign-version or foreign-geometry table.

    ``geometry`` defaults to the current `kinematics.geometry` constants;
    ``check_geometry=False`` only for inspection tools.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise FileFormatError(p, f"cannot read table: {exc.strerror or exc}") from exc
    return decode_table(data, p, geometry=geometry, check_geometry=check_geometry)
