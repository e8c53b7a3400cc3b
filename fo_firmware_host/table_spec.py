"""Shape specs: what `fo solve table` solves, read from a TOML spec file.

A spec file lists shapes, as explicit lists or as grids (every combination of
the listed values). Units: paraboloid A, B in 1/m (z = A x^2 + B y^2 + h/2),
sphere and cylinder curvature rho in 1/m (rho > 0 a bowl, rho < 0 a dome),
weights ko, kp dimensionless (eq. 13)::

    version = 1                      # spec format version (required)
    description = "free text"        # optional

    [defaults]                       # optional; used where a block omits them
    ko = [0.01, 0.1]                 # a number or a list (every value is solved)
    kp = 1.0

    [[paraboloid]]                   # a grid: every A with every B ...
    A = [4.0, 8.0]
    B = [2.0, -2.0]

    [[paraboloid]]                   # ... or explicit (A, B) pairs
    AB = [[4.0, 2.0], [4.0, 4.0]]
    ko = 0.1                         # per-block weights override [defaults]

    [[sphere]]                       # a list of curvatures ...
    rho = [-3.0, 3.0]
    ko = 0.05

    [[cylinder]]                     # ... or an evenly spaced range (inclusive)
    rho = { start = 0.0, stop = 25.0, num = 11 }

    [[shape]]                        # a named shape (the daemon plays it by name)
    name = "bowl"
    kind = "sphere"
    rho = 3.0
    ko = 0.05

Shapes from grids get a generated name such as ``paraboloid_A4_B2_ko0.01_kp1``.
Every error names the file and the key, e.g.
``shapes.toml: paraboloid[1].A: expected a number or a list of numbers``.
"""

from __future__ import annotations

import itertools
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.errors import FileFormatError

SPEC_VERSION = 1

#: Parameters of each surface kind, in the order they are stored.
KINDS: dict[str, tuple[str, ...]] = {
    "paraboloid": ("A", "B"),
    "sphere": ("rho",),
    "cylinder": ("rho",),
}

_WEIGHTS = ("ko", "kp")


@dataclass(frozen=True)
class ShapeSpec:
    """One wanted surface and the weights to solve it with (eq. 13)."""

    kind: str
    params: tuple[tuple[str, float], ...]
    ko: float
    kp: float = 1.0
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown surface kind {self.kind!r}")
        if tuple(k for k, _ in self.params) != KINDS[self.kind]:
            raise ValueError(f"{self.kind} takes parameters {KINDS[self.kind]}")
        if not self.name:
            object.__setattr__(self, "name", default_name(self.kind, self.params, self.ko, self.kp))

    @classmethod
    def make(cls, kind: str, ko: float, kp: float = 1.0, name: str = "",
             **params: float) -> ShapeSpec:
        """Build from keyword parameters, e.g. ``ShapeSpec.make("sphere", 0.05, rho=3.0)``."""
        names = KINDS.get(kind)
        if names is None:
            raise ValueError(f"unknown surface kind {kind!r}")
        if set(params) != set(names):
            raise ValueError(f"{kind} takes parameters {names}, got {tuple(params)}")
        ordered = tuple((k, float(params[k])) for k in names)
        return cls(kind, ordered, float(ko), float(kp), name)

    @property
    def param_dict(self) -> dict[str, float]:
        """The surface parameters as a dict."""
        return dict(self.params)

    def surface(self) -> Any:
        """The surface object of `fo_firmware_host.kinematics.surfaces` for this spec."""
        from fo_firmware_host.kinematics.surfaces import Cylinder, Paraboloid, Sphere

        p = self.param_dict
        if self.kind == "paraboloid":
            return Paraboloid(p["A"], p["B"])
        if self.kind == "sphere":
            return Sphere(p["rho"])
        return Cylinder(p["rho"])

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (the table header stores this)."""
        return {"name": self.name, "kind": self.kind, "params": self.param_dict,
                "ko": self.ko, "kp": self.kp}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> ShapeSpec:
        """Inverse of :meth:`to_json`; raises ValueError/KeyError/TypeError if malformed."""
        return cls.make(str(obj["kind"]), float(obj["ko"]), float(obj["kp"]), str(obj["name"]),
                        **{str(k): float(v) for k, v in dict(obj["params"]).items()})


def _num(x: float) -> str:
    return format(x, "g")


def default_name(kind: str, params: Sequence[tuple[str, float]], ko: float, kp: float) -> str:
    """The generated name of a grid shape: ``sphere_rho-3_ko0.05_kp1``."""
    parts = [kind, *(f"{k}{_num(v)}" for k, v in params), f"ko{_num(ko)}", f"kp{_num(kp)}"]
    return "_".join(parts)


@dataclass(frozen=True)
class Spec:
    """A parsed spec file: the shapes in file order."""

    shapes: tuple[ShapeSpec, ...]
    description: str = ""
    source: str = ""


class _Ctx:
    """Error reporting bound to one file."""

    def __init__(self, path: object) -> None:
        self.path = path

    def fail(self, key: str, reason: str) -> FileFormatError:
        return FileFormatError(self.path, f"{key}: {reason}" if key else reason)

    def number(self, key: str, value: object) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number, got {value!r}")
        out = float(value)
        if not math.isfinite(out):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        return out

    def numbers(self, key: str, value: object) -> list[float]:
        """A number, a non-empty list of numbers, or a {start, stop, num} range."""
        if isinstance(value, dict):
            extra = set(value) - {"start", "stop", "num"}
            if extra or len(value) != 3:
                raise self.fail(key, "a range needs exactly the keys start, stop, num")
            start = self.number(f"{key}.start", value["start"])
            stop = self.number(f"{key}.stop", value["stop"])
            num = value["num"]
            if isinstance(num, bool) or not isinstance(num, int) or num < 1:
                raise self.fail(f"{key}.num", f"expected an integer >= 1, got {num!r}")
            if num == 1:
                return [start]
            return [start + (stop - start) * i / (num - 1) for i in range(num)]
        if isinstance(value, list):
            if not value:
                raise self.fail(key, "empty list")
            return [self.number(f"{key}[{i}]", v) for i, v in enumerate(value)]
        if isinstance(value, int | float) and not isinstance(value, bool):
            return [self.number(key, value)]
        raise self.fail(key, f"expected a number or a list of numbers, got {value!r}")

    def weights(self, key: str, block: Mapping[str, Any], defaults: Mapping[str, list[float]]
                ) -> tuple[list[float], list[float]]:
        out: list[list[float]] = []
        for w in _WEIGHTS:
            if w in block:
                vals = self.numbers(f"{key}.{w}", block[w])
            elif w in defaults:
                vals = defaults[w]
            elif w == "kp":
                vals = [1.0]
            else:
                raise self.fail(key, "no ko given (set it here or in [defaults])")
            for v in vals:
                if v < 0:
                    raise self.fail(f"{key}.{w}", f"weights must be >= 0, got {_num(v)}")
            out.append(vals)
        return out[0], out[1]


def parse_spec(data: Mapping[str, Any], path: object = "<spec>") -> Spec:
    """Validate a decoded TOML document and expand it into shapes."""
    ctx = _Ctx(path)
    known = {"version", "description", "defaults", "shape", *KINDS}
    for key in data:
        if key not in known:
            raise ctx.fail(key, f"unknown key (expected one of {', '.join(sorted(known))})")
    if "version" not in data:
        raise ctx.fail("version", f"missing (this reads spec version {SPEC_VERSION})")
    if data["version"] != SPEC_VERSION:
        raise ctx.fail("version", f"unsupported spec version {data['version']!r} "
                                  f"(this reads {SPEC_VERSION})")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ctx.fail("description", "expected a string")

    defaults: dict[str, list[float]] = {}
    raw_defaults = data.get("defaults", {})
    if not isinstance(raw_defaults, dict):
        raise ctx.fail("defaults", "expected a table")
    for key, value in raw_defaults.items():
        if key not in _WEIGHTS:
            raise ctx.fail(f"defaults.{key}", "unknown key (expected ko or kp)")
        defaults[key] = ctx.numbers(f"defaults.{key}", value)

    shapes: list[ShapeSpec] = []
    for kind, names in KINDS.items():
        for i, block in enumerate(_blocks(ctx, data, kind)):
            key = f"{kind}[{i}]"
            shapes.extend(_grid_block(ctx, key, kind, names, block, defaults))
    for i, block in enumerate(_blocks(ctx, data, "shape")):
        shapes.extend(_named_block(ctx, f"shape[{i}]", block, defaults))

    if not shapes:
        raise ctx.fail("", "the spec lists no shapes")
    seen: dict[str, int] = {}
    for i, s in enumerate(shapes):
        if s.name in seen:
            raise ctx.fail("", f"shape name {s.name!r} appears twice")
        seen[s.name] = i
    return Spec(tuple(shapes), description, str(path))


def _blocks(ctx: _Ctx, data: Mapping[str, Any], key: str) -> list[dict[str, Any]]:
    raw = data.get(key, [])
    if not isinstance(raw, list) or not all(isinstance(b, dict) for b in raw):
        raise ctx.fail(key, f"expected an array of tables ([[{key}]])")
    return raw


def _grid_block(ctx: _Ctx, key: str, kind: str, names: tuple[str, ...],
                block: Mapping[str, Any], defaults: Mapping[str, list[float]]) -> list[ShapeSpec]:
    pair_key = "".join(names) if len(names) > 1 else ""
    allowed = {*names, *_WEIGHTS, *([pair_key] if pair_key else [])}
    for k in block:
        if k not in allowed:
            raise ctx.fail(f"{key}.{k}", _unknown(allowed))
    ko, kp = ctx.weights(key, block, defaults)
    combos: list[tuple[float, ...]]
    if pair_key and pair_key in block:
        if any(n in block for n in names):
            raise ctx.fail(key, f"give either {pair_key} or {' and '.join(names)}, not both")
        rows = block[pair_key]
        if not isinstance(rows, list) or not rows:
            raise ctx.fail(f"{key}.{pair_key}", f"expected a list of [{', '.join(names)}] lists")
        combos = []
        for j, row in enumerate(rows):
            if not isinstance(row, list) or len(row) != len(names):
                raise ctx.fail(f"{key}.{pair_key}[{j}]", f"expected [{', '.join(names)}]")
            combos.append(tuple(ctx.number(f"{key}.{pair_key}[{j}]", v) for v in row))
    else:
        missing = [n for n in names if n not in block]
        if missing:
            raise ctx.fail(key, f"missing {', '.join(missing)}")
        combos = list(itertools.product(*(ctx.numbers(f"{key}.{n}", block[n]) for n in names)))
    return [ShapeSpec(kind, tuple(zip(names, c, strict=True)), o, p)
            for c in combos for o in ko for p in kp]


def _named_block(ctx: _Ctx, key: str, block: Mapping[str, Any],
                 defaults: Mapping[str, list[float]]) -> list[ShapeSpec]:
    name = block.get("name")
    if not isinstance(name, str) or not name or not name.isprintable() or name != name.strip():
        raise ctx.fail(f"{key}.name", "expected a non-empty name")
    kind = block.get("kind")
    if kind not in KINDS:
        raise ctx.fail(f"{key}.kind", f"expected one of {', '.join(KINDS)}, got {kind!r}")
    names = KINDS[kind]
    allowed = {"name", "kind", *names, *_WEIGHTS}
    for k in block:
        if k not in allowed:
            raise ctx.fail(f"{key}.{k}", _unknown(allowed))
    missing = [n for n in names if n not in block]
    if missing:
        raise ctx.fail(key, f"missing {', '.join(missing)}")
    params = tuple((n, ctx.number(f"{key}.{n}", block[n])) for n in names)
    ko, kp = ctx.weights(key, block, defaults)
    if len(ko) * len(kp) == 1:
        return [ShapeSpec(kind, params, ko[0], kp[0], name)]
    return [ShapeSpec(kind, params, o, p, f"{name}_ko{_num(o)}_kp{_num(p)}")
            for o in ko for p in kp]


def _unknown(allowed: set[str]) -> str:
    return f"unknown key (expected one of {', '.join(sorted(allowed))})"


def shipped_spec(name: str = "paper_shapes") -> Path:
    """Path of a spec shipped in `fo_firmware_host/data` ("paper_shapes", "curvature_sweep")."""
    from importlib.resources import files

    path = Path(str(files("fo_firmware_host.data") / f"{name}.toml"))
    if not path.is_file():
        raise FileNotFoundError(f"no shipped spec named {name!r}")
    return path


def load_spec(path: str | os.PathLike[str]) -> Spec:
    """Read and validate a TOML spec file; errors are FileFormatError naming the file and key."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise FileFormatError(p, f"cannot read: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise FileFormatError(p, "not UTF-8 text") from exc
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(p, f"invalid TOML: {exc}") from exc
    return parse_spec(data, p)
