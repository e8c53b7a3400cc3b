"""Per-axis ground-truth parameters of the emulated plant, loaded from a TOML plant file.

How it works: the built-in ``data/default_plant.toml`` is always read first; a user
plant file is layered on top of it (its ``[defaults]`` keys replace the built-in
ones, its ``[spread]`` keys replace or, with ``false``, remove a spread, and its
``[axis.N]`` tables fix single axes). With a seed, every key that has a spread gets
one seeded draw per axis (from a stream of its own per field, so a seed always
gives the same module and fixing one key leaves the others' draws alone);
``[axis.N]`` values are applied last. Values in the file carry their unit in the
key name; ``PlantParams`` holds SI arrays (rad, m, kg, N, A, s).

Spread forms: ``key = [lo, hi]`` (uniform per axis), ``key = {rel = 0.1}``
(uniform within +-10 % of the default), ``enc_direction = "random"`` (+1 or -1).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.errors import FileFormatError

FloatArray = NDArray[np.float64]

PLANT_FILE_VERSION = 1
DEFAULT_PLANT_FILE = "default_plant.toml"


@dataclass(frozen=True)
class Field:
    """One plant-file key: its SI attribute, unit scale and accepted range (file units)."""

    key: str
    attr: str
    scale: float
    lo: float
    hi: float
    integer: bool = False


_DEG = math.pi / 180.0

# Order matters: seeded draws are taken in this order.
FIELDS: tuple[Field, ...] = (
    # motor, driver and gearbox
    Field("motor_kt_Nm_per_A", "kt", 1.0, 1e-4, 1.0),
    Field("motor_resistance_ohm", "resistance", 1.0, 0.05, 500.0),
    Field("supply_V", "supply_v", 1.0, 1.0, 100.0),
    Field("rotor_inertia_gcm2", "rotor_inertia", 1e-7, 1e-3, 1e3),
    Field("motor_viscous_Nms_per_rad", "motor_viscous", 1.0, 0.0, 1e-3),
    Field("gear_ratio", "gear_ratio", 1.0, 1.0, 1000.0),
    Field("gear_friction_mNm", "gear_friction", 1e-3, 0.0, 1e3),
    Field("current_limit_A", "current_limit", 1.0, 0.01, 50.0),
    Field("current_bw_Hz", "current_bw", 1.0, 10.0, 1e5),
    Field("capstan_radius_mm", "capstan_radius", 1e-3, 0.5, 100.0),
    Field("motor_encoder_cpr", "motor_cpr", 1.0, 1.0, 1 << 24, integer=True),
    Field("current_noise_mA", "current_noise", 1e-3, 0.0, 1e3),
    Field("current_lsb_mA", "current_lsb", 1e-3, 0.0, 1e3),
    # Bowden cable loop
    Field("joint_radius_mm", "joint_radius", 1e-3, 0.5, 100.0),
    Field("cable_stiffness_N_per_m", "cable_stiffness", 1.0, 10.0, 1e7),
    Field("cable_damping_Ns_per_m", "cable_damping", 1.0, 0.0, 1e4),
    Field("pretension_N", "pretension", 1.0, 0.0, 1e3),
    Field("backlash_deg", "backlash", _DEG, 0.0, 30.0),
    Field("friction_frac", "friction_frac", 1.0, 0.0, 0.9),
    Field("stiction_ratio", "stiction_ratio", 1.0, 1.0, 3.0),
    Field("sheath_viscous_Ns_per_m", "sheath_viscous", 1.0, 0.0, 1e4),
    # joint
    Field("joint_inertia_kgm2", "joint_inertia", 1.0, 1e-9, 1.0),
    Field("joint_damping_Nms_per_rad", "joint_damping", 1.0, 0.0, 10.0),
    Field("joint_limit_rad", "joint_limit", 1.0, 0.01, math.pi),
    Field("stop_stiffness_Nm_per_rad", "stop_stiffness", 1.0, 1e-3, 1e6),
    Field("stop_damping_Nms_per_rad", "stop_damping", 1.0, 0.0, 1e3),
    Field("initial_angle_deg", "initial_angle", _DEG, -180.0, 180.0),
    # joint encoder (AS5040)
    Field("enc_zero_offset_counts", "enc_offset", 1.0, 0.0, 1024.0),
    Field("enc_direction", "enc_direction", 1.0, -1.0, 1.0, integer=True),
    Field("enc_noise_deg", "enc_noise", _DEG, 0.0, 10.0),
    Field("field_mT", "field_mT", 1.0, 0.0, 300.0),
)
FIELD_BY_KEY: dict[str, Field] = {f.key: f for f in FIELDS}


@dataclass(frozen=True)
class PlantParams:
    """Ground truth of one motor module: one float64 array of length ``n_axes`` per field.

    All SI: kt [N m/A], resistance [ohm], supply_v [V], rotor_inertia [kg m^2] (motor
    shaft, incl. gearbox), motor_viscous [N m s/rad] (motor shaft), gear_ratio [-],
    gear_friction [N m] (Coulomb, gearbox output), current_limit [A], current_bw [Hz],
    capstan_radius [m], motor_cpr [counts/rev, quadrature], current_noise [A rms],
    current_lsb [A], joint_radius [m], cable_stiffness [N/m per cable], cable_damping
    [N s/m], pretension [N], backlash [rad at the joint, full lost motion],
    friction_frac [-] (1 - exp(-mu*theta_wrap), kinetic), stiction_ratio [-]
    (mu_static/mu_kinetic), sheath_viscous [N s/m], joint_inertia [kg m^2],
    joint_damping [N m s/rad], joint_limit [rad], stop_stiffness [N m/rad],
    stop_damping [N m s/rad], initial_angle [rad], enc_offset [counts at joint angle 0],
    enc_direction [+1/-1], enc_noise [rad rms], field_mT [mT].
    """

    kt: FloatArray
    resistance: FloatArray
    supply_v: FloatArray
    rotor_inertia: FloatArray
    motor_viscous: FloatArray
    gear_ratio: FloatArray
    gear_friction: FloatArray
    current_limit: FloatArray
    current_bw: FloatArray
    capstan_radius: FloatArray
    motor_cpr: FloatArray
    current_noise: FloatArray
    current_lsb: FloatArray
    joint_radius: FloatArray
    cable_stiffness: FloatArray
    cable_damping: FloatArray
    pretension: FloatArray
    backlash: FloatArray
    friction_frac: FloatArray
    stiction_ratio: FloatArray
    sheath_viscous: FloatArray
    joint_inertia: FloatArray
    joint_damping: FloatArray
    joint_limit: FloatArray
    stop_stiffness: FloatArray
    stop_damping: FloatArray
    initial_angle: FloatArray
    enc_offset: FloatArray
    enc_direction: FloatArray
    enc_noise: FloatArray
    field_mT: FloatArray

    @property
    def n_axes(self) -> int:
        """Number of axes."""
        return int(self.kt.shape[0])

    def with_values(self, axes: int | list[int] | None = None, **si_values: float) -> PlantParams:
        """A copy with the given SI attributes set on ``axes`` (None: all axes)."""
        changes: dict[str, FloatArray] = {}
        for attr, value in si_values.items():
            if attr not in _ATTRS:
                raise TypeError(f"PlantParams has no field {attr!r}")
            arr = getattr(self, attr).copy()
            if axes is None:
                arr[:] = value
            else:
                arr[axes] = value
            changes[attr] = arr
        return dataclasses.replace(self, **changes)

    def axis_dict(self, axis: int) -> dict[str, float]:
        """One axis as ``{file key: value in file units}``."""
        return {f.key: float(getattr(self, f.attr)[axis]) / f.scale for f in FIELDS}


_ATTRS = {f.name for f in dataclasses.fields(PlantParams)}
assert {f.attr for f in FIELDS} == _ATTRS


def _default_path() -> Path:
    return Path(str(resources.files("hil_mock") / "data" / DEFAULT_PLANT_FILE))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise FileFormatError(path, f"cannot read plant file: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(path, f"not valid TOML: {exc}") from exc


def _number(path: Path, where: str, value: object, field: Field, bound: bool = False) -> float:
    """Validate one value in file units; raise a one-line FileFormatError naming the key.

    ``bound``: the value is a spread limit (only the accepted range is checked).
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FileFormatError(path, f"{where}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or not field.lo <= v <= field.hi:
        raise FileFormatError(
            path, f"{where} = {value!r} is outside the accepted range {field.lo:g}..{field.hi:g}"
        )
    if bound:
        return v
    if field.key == "enc_direction" and v not in (-1.0, 1.0):
        raise FileFormatError(path, f"{where} = {value!r}: must be 1 or -1")
    if field.integer and v != round(v):
        raise FileFormatError(path, f"{where} = {value!r}: must be an integer")
    if field.key == "enc_zero_offset_counts" and v >= 1024.0:
        raise FileFormatError(path, f"{where} = {value!r}: must be below 1024")
    return v


def _field(path: Path, where: str, key: str) -> Field:
    field = FIELD_BY_KEY.get(key)
    if field is None:
        raise FileFormatError(path, f"{where}: unknown key {key!r}")
    return field


Spread = tuple[str, float, float]  # ("abs", lo, hi) | ("rel", r, 0) | ("dir", 0, 0)


def _parse_spread(path: Path, key: str, value: object) -> Spread | None:
    where = f"spread.{key}"
    field = _field(path, "spread", key)
    if value is False:
        return None
    if field.key == "enc_direction":
        if value != "random":
            raise FileFormatError(path, f'{where}: only "random" (or false) is accepted')
        return ("dir", 0.0, 0.0)
    if isinstance(value, list):
        if len(value) != 2:
            raise FileFormatError(path, f"{where}: expected [lo, hi], got {value!r}")
        lo = _number(path, where, value[0], field, bound=True)
        hi = _number(path, where, value[1], field, bound=True)
        if hi < lo:
            raise FileFormatError(path, f"{where}: lo > hi in {value!r}")
        return ("abs", lo, hi)
    if isinstance(value, dict):
        if set(value) != {"rel"}:
            raise FileFormatError(path, f"{where}: expected {{rel = fraction}}, got {value!r}")
        rel = value["rel"]
        if isinstance(rel, bool) or not isinstance(rel, int | float) or not 0 <= rel < 1:
            raise FileFormatError(path, f"{where}.rel = {rel!r}: must be in 0..1")
        return ("rel", float(rel), 0.0)
    raise FileFormatError(path, f"{where}: expected [lo, hi], {{rel = x}} or false, got {value!r}")


class _Layered:
    """Accumulates defaults, spreads and per-axis fixes from one or two plant files."""

    def __init__(self) -> None:
        self.defaults: dict[str, float] = {}
        self.spread: dict[str, Spread | None] = {}
        self.axes: dict[int, dict[str, tuple[float, Path]]] = {}

    def add(self, path: Path, doc: dict[str, Any], n_axes: int) -> None:
        version = doc.get("version")
        if version != PLANT_FILE_VERSION:
            raise FileFormatError(path, f"version: expected {PLANT_FILE_VERSION}, got {version!r}")
        for top, body in doc.items():
            if top == "version":
                continue
            if top not in ("defaults", "spread", "axis"):
                raise FileFormatError(path, f"unknown table or key {top!r}")
            if not isinstance(body, dict):
                raise FileFormatError(path, f"{top}: expected a table")
        for key, value in doc.get("defaults", {}).items():
            field = _field(path, "defaults", key)
            self.defaults[key] = _number(path, f"defaults.{key}", value, field)
        for key, value in doc.get("spread", {}).items():
            self.spread[key] = _parse_spread(path, key, value)
        for name, table in doc.get("axis", {}).items():
            if not name.isdigit():
                raise FileFormatError(path, f"axis.{name}: axis index must be an integer")
            axis = int(name)
            if axis >= n_axes:
                raise FileFormatError(
                    path, f"axis.{name}: no such axis (module has {n_axes}, 0..{n_axes - 1})"
                )
            if not isinstance(table, dict):
                raise FileFormatError(path, f"axis.{name}: expected a table")
            fixes = self.axes.setdefault(axis, {})
            for key, value in table.items():
                field = _field(path, f"axis.{name}", key)
                fixes[key] = (_number(path, f"axis.{name}.{key}", value, field), path)


def load_plant(
    path: str | Path | None = None, seed: int | None = 0, n_axes: int = 24
) -> PlantParams:
    """Load ground truth: built-in defaults, then ``path`` on top; seeded spread per axis.

    ``seed=None`` gives the nominal module (defaults and axis fixes, no spread); any
    integer seed gives a reproducible "module the host has never seen".
    """
    if n_axes < 1:
        raise ValueError("n_axes must be >= 1")
    layers = _Layered()
    default = _default_path()
    layers.add(default, _read_toml(default), n_axes)
    if path is not None:
        user = Path(path)
        layers.add(user, _read_toml(user), n_axes)
    missing = [f.key for f in FIELDS if f.key not in layers.defaults]
    if missing:
        raise FileFormatError(default, f"defaults: missing key {missing[0]!r}")

    values: dict[str, FloatArray] = {}
    for index, f in enumerate(FIELDS):
        base = layers.defaults[f.key]
        arr = np.full(n_axes, base, dtype=np.float64)
        spread = layers.spread.get(f.key)
        if seed is not None and spread is not None:
            # one independent stream per field: removing one spread keeps the others
            rng = np.random.default_rng([seed, index])
            kind, a, b = spread
            if kind == "dir":
                arr = rng.choice(np.array([-1.0, 1.0]), size=n_axes)
            elif kind == "abs":
                arr = rng.uniform(a, b, size=n_axes)
            else:
                arr = base * rng.uniform(1.0 - a, 1.0 + a, size=n_axes)
            if f.key == "enc_zero_offset_counts":
                arr = np.mod(arr, 1024.0)
            elif f.integer:
                arr = np.round(arr)
            arr = np.clip(arr, f.lo, f.hi)
        values[f.attr] = arr
    for axis, fixes in layers.axes.items():
        for key, (value, _src) in fixes.items():
            values[FIELD_BY_KEY[key].attr][axis] = value
    for f in FIELDS:
        values[f.attr] = values[f.attr] * f.scale
    return PlantParams(**values)
