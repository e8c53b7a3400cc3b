"""The daemon's API protocol: JSON-RPC 2.0, parsed into typed requests (pure, no I/O).

How it works: a client sends one JSON-RPC 2.0 request object per message (a
line on the Unix socket and TCP, a text frame on the WebSocket; docs/daemon.md),
``{"jsonrpc": "2.0", "method": ..., "params": {fields}, "id": ...}``;
:func:`parse_request` turns it into one frozen request dataclass (see
:data:`OPS`) or raises :class:`ApiError` with a stable :class:`ErrorCode` and
a one-line message. The daemon answers every request that has an ``id`` with
exactly one message (a request without ``id`` is a notification: served,
never answered)::

    {"jsonrpc": "2.0", "id": 7, "result": {...}}
    {"jsonrpc": "2.0", "id": 7, "error": {"code": -32602, "message": "...",
                                          "data": {"code": "outside-limits"}}}

``error.code`` is the JSON-RPC integer (:data:`RPC_CODES`), ``error.data.code``
the daemon's own :class:`ErrorCode`. Telemetry reaches subscribers as the
notification ``{"jsonrpc": "2.0", "method": "telemetry", "params": {"seq": n,
"data": {...}}}`` (``seq`` counts the events of the subscription's rate, the same
bytes for every subscriber at that rate: a gap means this client missed events
because it read too slowly).

What is refused here, before anything reaches the daemon: lines that are not
one UTF-8 JSON object, duplicate keys, unknown ops, missing or unknown
fields, wrong types (``true`` is not a number), NaN and infinities (the
literals ``NaN``/``Infinity`` and overflowing numbers like ``1e999``), values
out of range, and joint targets outside :class:`RequestLimits`. The daemon
checks table entries it resolves by name with the same
:func:`check_joint_targets`, so nothing outside the joint limits and no NaN
reaches a motor.

Motion ownership (:class:`MotionOwnership`): the client whose motion request
was accepted owns the motion while it runs; another client's motion request
is refused with ``busy`` unless it carries ``"takeover": true``. Stopping
(disable, estop) is never owned: any client may stop the display.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Final, Generic, TypeVar

from fo_firmware_host import strict_json
from fo_firmware_host.errors import HostError
from fo_firmware_host.strict_json import jsonable
from fo_firmware_host.table_spec import KINDS

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

MAX_LINE: Final = 65_536
"""Longest request line in bytes (the server closes a client that exceeds it)."""
MAX_ID_LEN: Final = 64
MAX_NAME_LEN: Final = 200
MAX_DURATION_S: Final = 600.0
MAX_DWELL_S: Final = 3600.0
MAX_PLAY_SHAPES: Final = 1000
MAX_SUBSCRIBE_HZ: Final = 100.0
GAIN_RANGES: Final[dict[str, tuple[float, float]]] = {
    "kp": (0.0, 1e5),  # N/rad
    "ki": (0.0, 1e7),  # N/(rad s)
    "kd": (0.0, 1e3),  # N s/rad
}
SURFACE_PARAM_MAX: Final = 1e4
"""|A|, |B| (1/m) and |rho| (1/m) accepted in a surface target."""

RequestId = int | str | None


class ErrorCode(enum.Enum):
    """Stable error codes of the API (the ``code`` of an error reply)."""

    MALFORMED = "malformed"
    """Not one UTF-8 JSON object per line, a duplicate key, or a line too long."""
    INVALID_REQUEST = "invalid-request"
    """A JSON object that is not a JSON-RPC 2.0 request (jsonrpc, method, params, id)."""
    UNKNOWN_OP = "unknown-op"
    MISSING_FIELD = "missing-field"
    UNKNOWN_FIELD = "unknown-field"
    CONFLICTING_FIELDS = "conflicting-fields"
    """Fields that exclude each other (e.g. two targets in one goto-shape)."""
    BAD_TYPE = "bad-type"
    NOT_FINITE = "not-finite"
    """NaN or an infinity where a number is expected."""
    OUT_OF_RANGE = "out-of-range"
    OUTSIDE_LIMITS = "outside-limits"
    """A joint target outside the joint limits."""
    BAD_STATE = "bad-state"
    """Not allowed in the daemon's current state (e.g. enable while in fault)."""
    BUSY = "busy"
    """Another client owns the running motion (send ``takeover``)."""
    NOT_FOUND = "not-found"
    """No such table, shape or table entry."""
    UNAUTHORIZED = "unauthorized"
    """A TCP client that has not sent the right token."""
    RATE_LIMITED = "rate-limited"
    """stream-shapes faster than the configured rate."""
    OVERLOADED = "overloaded"
    """The daemon cannot keep up with this client."""
    INTERNAL = "internal"


_INVALID_PARAMS: Final = -32602
RPC_CODES: Final[dict[ErrorCode, int]] = {
    ErrorCode.MALFORMED: -32700,  # JSON-RPC "parse error"
    ErrorCode.INVALID_REQUEST: -32600,
    ErrorCode.UNKNOWN_OP: -32601,  # "method not found"
    ErrorCode.MISSING_FIELD: _INVALID_PARAMS,
    ErrorCode.UNKNOWN_FIELD: _INVALID_PARAMS,
    ErrorCode.CONFLICTING_FIELDS: _INVALID_PARAMS,
    ErrorCode.BAD_TYPE: _INVALID_PARAMS,
    ErrorCode.NOT_FINITE: _INVALID_PARAMS,
    ErrorCode.OUT_OF_RANGE: _INVALID_PARAMS,
    ErrorCode.OUTSIDE_LIMITS: _INVALID_PARAMS,
    ErrorCode.INTERNAL: -32603,
    ErrorCode.BAD_STATE: -32000,  # the daemon's own, in JSON-RPC's server-error range
    ErrorCode.BUSY: -32001,
    ErrorCode.NOT_FOUND: -32002,
    ErrorCode.UNAUTHORIZED: -32003,
    ErrorCode.RATE_LIMITED: -32004,
    ErrorCode.OVERLOADED: -32005,
}
"""The JSON-RPC ``error.code`` of each :class:`ErrorCode` (``error.data.code`` names it)."""


class ApiError(HostError):
    """A request refused with a code and a one-line message."""

    def __init__(self, code: ErrorCode, message: str, request_id: RequestId = None) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id

    def reply(self) -> dict[str, Any]:
        """The error reply object."""
        return error_reply(self.request_id, self.code, self.message)


# ---------------------------------------------------------------------------- requests
#
# Each request class carries its own field parser (``parse``) and is named once
# in :data:`OPS`; the daemon registers one handler per class in a
# :class:`Handlers` table (the server answers :data:`SERVER_OPS` itself), so a
# new request is one class here plus one handler there.


@dataclass(frozen=True, kw_only=True)
class Request:
    """Base of every request: ``id`` is echoed in the reply."""

    id: RequestId = None
    wants_reply: bool = field(default=True, compare=False, repr=False)
    """False for a JSON-RPC notification (no ``id`` member): served, never answered."""

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> Request:
        """The request from its fields (a request without fields by default)."""
        return cls(id=f.rid)


@dataclass(frozen=True, kw_only=True)
class Status(Request):
    """The daemon's state, reason, module, loop figures and loaded table."""


@dataclass(frozen=True, kw_only=True)
class Enable(Request):
    """IDLE -> ENABLED: hold the current pose (bumpless)."""


@dataclass(frozen=True, kw_only=True)
class Disable(Request):
    """ENABLED -> IDLE: ramp the motors off; stops any motion."""


@dataclass(frozen=True, kw_only=True)
class Estop(Request):
    """Motors off at once (on the wire within 2 cycles); latched until clear-fault."""


@dataclass(frozen=True, kw_only=True)
class ClearFault(Request):
    """FAULT/ESTOP -> CHECKING -> IDLE (never back to ENABLED by itself)."""


@dataclass(frozen=True, kw_only=True)
class Auth(Request):
    """First request on a TCP connection: the configured token."""

    token: str = field(repr=False)

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> Auth:
        token = f.take("token", required=True)
        if not isinstance(token, str):
            raise f.fail(ErrorCode.BAD_TYPE, "token", f"expected a string, got {_kind(token)}")
        return cls(id=f.rid, token=token)


@dataclass(frozen=True, kw_only=True)
class LoadTable(Request):
    """Load a table file (a file name inside the configured table directory)."""

    table: str

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> LoadTable:
        name = f.string("table", required=True)
        assert name is not None
        if "/" in name or "\\" in name or name in (".", "..") or "\x00" in name:
            raise f.fail(ErrorCode.OUT_OF_RANGE, "table",
                         f"{name!r} must be a file name inside the table directory")
        return cls(id=f.rid, table=name)


@dataclass(frozen=True)
class SurfaceTarget:
    """A wanted surface, resolved by the daemon from the loaded table's grid."""

    kind: str
    params: tuple[tuple[str, float], ...]

    def as_dict(self) -> dict[str, float]:
        return dict(self.params)


@dataclass(frozen=True, kw_only=True)
class MotionRequest(Request):
    """A request that moves the display (owned; see :class:`MotionOwnership`)."""

    takeover: bool = False


@dataclass(frozen=True, kw_only=True)
class GotoShape(MotionRequest):
    """Move to one target, all axes arriving together, within the velocity/acceleration limits.

    Exactly one of ``shape`` (entry name in the loaded table), ``entry``
    (its index), ``angles`` (24 joint angles, rad, axis order) or
    ``surface``. ``duration_s`` None: as fast as the limits allow; a shorter
    duration than the limits allow is stretched (the reply says by how much).
    """

    shape: str | None = None
    entry: int | None = None
    angles: tuple[float, ...] | None = None
    surface: SurfaceTarget | None = None
    duration_s: float | None = None

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> GotoShape:
        takeover = f.boolean("takeover", False)
        shape = f.string("shape")
        entry = f.integer("entry", 0, 1_000_000)
        angles = _angles(f, limits)
        surface = _surface(f)
        _one_target(f, shape=shape, entry=entry, angles=angles, surface=surface)
        duration = f.number("duration_s", 0.0, MAX_DURATION_S)
        return cls(id=f.rid, takeover=takeover, shape=shape, entry=entry, angles=angles,
                   surface=surface, duration_s=duration)


@dataclass(frozen=True, kw_only=True)
class Play(MotionRequest):
    """Play table entries in order, ``dwell_s`` at each, optionally looping.

    The play outlives the client that asked for it (like ``goto-shape``); a
    new motion, disable or e-stop ends it.
    """

    shapes: tuple[str, ...]
    dwell_s: float = 1.0
    duration_s: float | None = None
    loop: bool = False

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> Play:
        takeover = f.boolean("takeover", False)
        raw = f.array("shapes", required=True, max_len=MAX_PLAY_SHAPES)
        assert raw is not None
        if not raw:
            raise f.fail(ErrorCode.OUT_OF_RANGE, "shapes", "must name at least one shape")
        names = []
        for i, v in enumerate(raw):
            if not isinstance(v, str) or not v or len(v) > MAX_NAME_LEN:
                raise f.fail(ErrorCode.BAD_TYPE, f"shapes[{i}]",
                             f"expected a shape name, got {_kind(v)}")
            names.append(v)
        dwell = f.number("dwell_s", 0.0, MAX_DWELL_S, default=1.0)
        duration = f.number("duration_s", 0.0, MAX_DURATION_S)
        loop = f.boolean("loop", False)
        assert dwell is not None
        return cls(id=f.rid, takeover=takeover, shapes=tuple(names), dwell_s=dwell,
                   duration_s=duration, loop=loop)


@dataclass(frozen=True, kw_only=True)
class StreamShapes(MotionRequest):
    """One target of a stream (send up to the configured rate, 100 Hz).

    The daemon tracks the newest target through its velocity/acceleration
    limits; the stream ends (the display holds) when the owner stops sending
    for a while, disconnects, or another motion takes over.
    """

    shape: str | None = None
    angles: tuple[float, ...] | None = None
    surface: SurfaceTarget | None = None

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> StreamShapes:
        takeover = f.boolean("takeover", False)
        shape, angles, surface = _shape_target(f, limits)
        return cls(id=f.rid, takeover=takeover, shape=shape, angles=angles, surface=surface)


MAX_STIFFNESS_N_PER_M = 1e5
MAX_DAMPING_N_S_PER_M = 1e4


@dataclass(frozen=True, kw_only=True)
class Render(MotionRequest):
    """Go to a shape and render it compliant: under the hand (the force estimated from the
    motor currents) it yields like an object of ``stiffness_n_per_m`` and
    ``damping_n_s_per_m`` (docs/compliance.md). One of ``shape``, ``surface`` or
    ``angles`` as in ``goto-shape``; any other motion request ends it.
    """

    shape: str | None = None
    angles: tuple[float, ...] | None = None
    surface: SurfaceTarget | None = None
    stiffness_n_per_m: float
    damping_n_s_per_m: float = 0.0

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> Render:
        takeover = f.boolean("takeover", False)
        shape, angles, surface = _shape_target(f, limits)
        k = f.number("stiffness_n_per_m", 0.0, MAX_STIFFNESS_N_PER_M, required=True,
                     lo_open=True)
        c = f.number("damping_n_s_per_m", 0.0, MAX_DAMPING_N_S_PER_M, default=0.0)
        assert k is not None and c is not None
        return cls(id=f.rid, takeover=takeover, shape=shape, angles=angles, surface=surface,
                   stiffness_n_per_m=k, damping_n_s_per_m=c)


@dataclass(frozen=True, kw_only=True)
class SetGains(MotionRequest):
    """Change PID gains (scalars for all axes, or one value per axis), bumplessly."""

    kp: float | tuple[float, ...] | None = None
    ki: float | tuple[float, ...] | None = None
    kd: float | tuple[float, ...] | None = None
    axes: tuple[int, ...] | None = None
    """Restrict to these axes (None: all)."""

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> SetGains:
        takeover = f.boolean("takeover", False)
        n = limits.n_axes
        kp, ki, kd = (_gain(f, g, n) for g in ("kp", "ki", "kd"))
        if kp is None and ki is None and kd is None:
            raise ApiError(ErrorCode.MISSING_FIELD, "set-gains: give at least one of kp, ki, kd",
                           f.rid)
        raw_axes = f.array("axes", max_len=n)
        axes = None
        if raw_axes is not None:
            if not raw_axes:
                raise f.fail(ErrorCode.OUT_OF_RANGE, "axes", "must list at least one axis")
            axes = tuple(f.check_integer(f"axes[{i}]", a, 0, n - 1) for i, a in enumerate(raw_axes))
            if len(set(axes)) != len(axes):
                raise f.fail(ErrorCode.OUT_OF_RANGE, "axes", "lists an axis twice")
            if any(isinstance(g, tuple) for g in (kp, ki, kd)):
                raise f.fail(ErrorCode.CONFLICTING_FIELDS, "axes",
                             "per-axis gain lists already name every axis")
        return cls(id=f.rid, takeover=takeover, kp=kp, ki=ki, kd=kd, axes=axes)


@dataclass(frozen=True, kw_only=True)
class Subscribe(Request):
    """Stream telemetry events to this client at ``rate_hz`` (<= 100)."""

    rate_hz: float = 20.0

    @classmethod
    def parse(cls, f: _Fields, limits: RequestLimits) -> Subscribe:
        rate = f.number("rate_hz", 0.0, MAX_SUBSCRIBE_HZ, default=20.0, lo_open=True)
        assert rate is not None
        return cls(id=f.rid, rate_hz=rate)


@dataclass(frozen=True, kw_only=True)
class Unsubscribe(Request):
    """Stop this client's telemetry stream."""


@dataclass(frozen=True, kw_only=True)
class View(Request):
    """What the 3D view draws: wanted surface, predicted and measured node poses, shape list."""


AnyRequest = (
    Status | Enable | Disable | Estop | ClearFault | Auth | LoadTable | GotoShape | Play
    | StreamShapes | Render | SetGains | Subscribe | Unsubscribe | View
)

#: op name -> request class.
OPS: Final[dict[str, type[Request]]] = {
    "status": Status,
    "enable": Enable,
    "disable": Disable,
    "estop": Estop,
    "clear-fault": ClearFault,
    "auth": Auth,
    "load-table": LoadTable,
    "goto-shape": GotoShape,
    "play": Play,
    "stream-shapes": StreamShapes,
    "render": Render,
    "set-gains": SetGains,
    "subscribe": Subscribe,
    "unsubscribe": Unsubscribe,
    "view": View,
}
OP_OF: Final[dict[type[Request], str]] = {cls: op for op, cls in OPS.items()}
SERVER_OPS: Final[frozenset[type[Request]]] = frozenset({Auth, Subscribe, Unsubscribe})
"""Requests the API server answers itself; the daemon handles every other op."""

Ctx = TypeVar("Ctx")
R = TypeVar("R", bound=Request)
Reply = Awaitable[Mapping[str, Any]]
Handler = Callable[[Ctx, Any, Any], Reply]


class Handlers(Generic[Ctx]):
    """One handler per request class: the daemon's side of :data:`OPS` (one switch).

        HANDLERS = Handlers[Daemon]()

        @HANDLERS.serves(Status)
        async def status(daemon, client, request): ...
    """

    def __init__(self) -> None:
        self._table: dict[type[Request], Handler[Ctx]] = {}

    def serves(self, cls: type[R]
               ) -> Callable[[Callable[[Ctx, Any, R], Reply]], Callable[[Ctx, Any, R], Reply]]:
        """Register the decorated coroutine function as the handler of ``cls``."""
        if cls not in OP_OF:
            raise ValueError(f"{cls.__name__} is not a request of OPS")

        def register(fn: Callable[[Ctx, Any, R], Reply]) -> Callable[[Ctx, Any, R], Reply]:
            if cls in self._table:
                raise ValueError(f"{cls.__name__} has a handler already")
            self._table[cls] = fn
            return fn

        return register

    def missing(self) -> set[str]:
        """Ops that neither the server nor a registered handler answers."""
        return {op for op, cls in OPS.items() if cls not in self._table and cls not in SERVER_OPS}

    async def serve(self, ctx: Ctx, client: Any, request: Request) -> Mapping[str, Any]:
        """Run the handler of ``request``'s class (``unknown-op`` if none)."""
        fn = self._table.get(type(request))
        if fn is None:
            raise ApiError(ErrorCode.UNKNOWN_OP,
                           f"{OP_OF.get(type(request), type(request).__name__)} is not served "
                           "here", request.id)
        return await fn(ctx, client, request)


# ---------------------------------------------------------------------------- limits


@dataclass(frozen=True)
class RequestLimits:
    """What a request may ask for: per-axis joint limits (rad) and the module size."""

    joint_lo: tuple[float, ...]
    joint_hi: tuple[float, ...]

    @classmethod
    def symmetric(cls, limit_rad: float | Sequence[float], n_axes: int = 24) -> RequestLimits:
        """|q| <= limit for every axis (a scalar or one value per axis)."""
        lim = [float(limit_rad)] * n_axes if isinstance(limit_rad, (int, float)) else [
            float(x) for x in limit_rad
        ]
        if len(lim) != n_axes or any(not math.isfinite(x) or x <= 0 for x in lim):
            raise ValueError(f"joint limits must be {n_axes} positive finite numbers")
        return cls(tuple(-x for x in lim), tuple(lim))

    @property
    def n_axes(self) -> int:
        return len(self.joint_hi)


def check_joint_targets(values: Sequence[float] | NDArray[np.floating], limits: RequestLimits,
                        request_id: RequestId = None, what: str = "angles") -> tuple[float, ...]:
    """``values`` as floats if they are finite and inside the limits; else :class:`ApiError`."""
    if len(values) != limits.n_axes:
        raise ApiError(ErrorCode.OUT_OF_RANGE,
                       f"{what}: expected {limits.n_axes} joint angles, got {len(values)}",
                       request_id)
    out = []
    for axis, (v, lo, hi) in enumerate(zip(values, limits.joint_lo, limits.joint_hi, strict=True)):
        x = float(v)
        if not math.isfinite(x):
            raise ApiError(ErrorCode.NOT_FINITE, f"{what}[{axis}]: {x} is not finite", request_id)
        if not lo <= x <= hi:
            raise ApiError(ErrorCode.OUTSIDE_LIMITS,
                           f"{what}[{axis}]: {x:.6g} rad outside the joint limits "
                           f"[{lo:.6g}, {hi:.6g}]", request_id)
        out.append(x)
    return tuple(out)


# ---------------------------------------------------------------------------- parsing


class _Refuse(ValueError):
    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code


def _no_constant(name: str) -> Any:
    raise _Refuse(ErrorCode.NOT_FINITE, f"{name} is not allowed (numbers must be finite)")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _Refuse(ErrorCode.MALFORMED, f"duplicate key {k!r}")
        out[k] = v
    return out


def decode_line(line: bytes | str) -> dict[str, Any]:
    """One JSON object from one line; :class:`ApiError` (malformed / not-finite) otherwise."""
    if len(line) > MAX_LINE:
        raise ApiError(ErrorCode.MALFORMED, f"line longer than {MAX_LINE} bytes")
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError:
            raise ApiError(ErrorCode.MALFORMED, "line is not UTF-8") from None
    try:
        obj = json.loads(line, parse_constant=_no_constant, object_pairs_hook=_no_duplicates)
    except _Refuse as exc:
        raise ApiError(exc.code, str(exc)) from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ApiError(ErrorCode.MALFORMED, f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ApiError(ErrorCode.MALFORMED, f"expected a JSON object, got {type(obj).__name__}")
    return obj


class _Fields:
    """The fields of one request object, consumed one by one; leftovers are refused."""

    def __init__(self, obj: dict[str, Any], rid: RequestId, op: str) -> None:
        self.obj, self.rid, self.op = obj, rid, op

    def fail(self, code: ErrorCode, name: str, message: str) -> ApiError:
        return ApiError(code, f"{self.op}.{name}: {message}", self.rid)

    def take(self, name: str, required: bool = False) -> Any:
        if name not in self.obj:
            if required:
                raise ApiError(ErrorCode.MISSING_FIELD, f"{self.op}: missing field {name!r}",
                               self.rid)
            return None
        value = self.obj.pop(name)
        if value is None and required:
            raise self.fail(ErrorCode.BAD_TYPE, name, "must not be null")
        return value

    def number(self, name: str, lo: float, hi: float, *, required: bool = False,
               default: float | None = None, lo_open: bool = False) -> float | None:
        value = self.take(name, required)
        if value is None:
            return default
        return self.check_number(name, value, lo, hi, lo_open=lo_open)

    def check_number(self, name: str, value: Any, lo: float, hi: float, *,
                     lo_open: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(ErrorCode.BAD_TYPE, name, f"expected a number, got {_kind(value)}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(ErrorCode.NOT_FINITE, name, f"{x} is not finite")
        if (x <= lo if lo_open else x < lo) or x > hi:
            opening = "(" if lo_open else "["
            raise self.fail(ErrorCode.OUT_OF_RANGE, name, f"{x:g} outside {opening}{lo:g}, {hi:g}]")
        return x

    def integer(self, name: str, lo: int, hi: int, *, required: bool = False) -> int | None:
        value = self.take(name, required)
        if value is None:
            return None
        return self.check_integer(name, value, lo, hi)

    def check_integer(self, name: str, value: Any, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(ErrorCode.BAD_TYPE, name, f"expected an integer, got {_kind(value)}")
        if not lo <= value <= hi:
            raise self.fail(ErrorCode.OUT_OF_RANGE, name, f"{value} outside [{lo}, {hi}]")
        return value

    def string(self, name: str, *, required: bool = False) -> str | None:
        value = self.take(name, required)
        if value is None:
            return None
        if not isinstance(value, str):
            raise self.fail(ErrorCode.BAD_TYPE, name, f"expected a string, got {_kind(value)}")
        if not value or len(value) > MAX_NAME_LEN:
            raise self.fail(ErrorCode.OUT_OF_RANGE, name,
                            f"length {len(value)} outside [1, {MAX_NAME_LEN}]")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.take(name)
        if value is None:
            return default
        if not isinstance(value, bool):
            raise self.fail(ErrorCode.BAD_TYPE, name, f"expected true or false, got {_kind(value)}")
        return value

    def array(self, name: str, *, required: bool = False, max_len: int = 1000) -> list[Any] | None:
        value = self.take(name, required)
        if value is None:
            return None
        if not isinstance(value, list):
            raise self.fail(ErrorCode.BAD_TYPE, name, f"expected a list, got {_kind(value)}")
        if len(value) > max_len:
            raise self.fail(ErrorCode.OUT_OF_RANGE, name, f"{len(value)} items, at most {max_len}")
        return value

    def done(self) -> None:
        if self.obj:
            extra = sorted(self.obj)[0]
            raise ApiError(ErrorCode.UNKNOWN_FIELD, f"{self.op}: unknown field {extra!r}", self.rid)


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    names: dict[type, str] = {dict: "an object", list: "a list", str: "a string"}
    return names.get(type(value), repr(value))


def _angles(f: _Fields, limits: RequestLimits) -> tuple[float, ...] | None:
    raw = f.array("angles", max_len=limits.n_axes)
    if raw is None:
        return None
    for i, v in enumerate(raw):
        f.check_number(f"angles[{i}]", v, -math.inf, math.inf)
    return check_joint_targets(raw, limits, f.rid, f"{f.op}.angles")


def _surface(f: _Fields) -> SurfaceTarget | None:
    raw = f.take("surface")
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise f.fail(ErrorCode.BAD_TYPE, "surface", f"expected an object, got {_kind(raw)}")
    raw = dict(raw)
    kind = raw.pop("kind", None)
    if kind not in KINDS:
        raise f.fail(ErrorCode.OUT_OF_RANGE, "surface.kind",
                     f"expected one of {', '.join(KINDS)}, got {kind!r}")
    params = []
    for name in KINDS[kind]:
        if name not in raw:
            raise ApiError(ErrorCode.MISSING_FIELD, f"{f.op}.surface: {kind} needs {name!r}",
                           f.rid)
        x = f.check_number(f"surface.{name}", raw.pop(name), -SURFACE_PARAM_MAX, SURFACE_PARAM_MAX)
        params.append((name, x))
    if raw:
        raise ApiError(ErrorCode.UNKNOWN_FIELD,
                       f"{f.op}.surface: unknown field {sorted(raw)[0]!r}", f.rid)
    return SurfaceTarget(kind, tuple(params))


def _shape_target(f: _Fields, limits: RequestLimits
                  ) -> tuple[str | None, tuple[float, ...] | None, SurfaceTarget | None]:
    """Exactly one of ``shape``, ``angles`` or ``surface`` (stream-shapes, render)."""
    shape, angles, surface = f.string("shape"), _angles(f, limits), _surface(f)
    _one_target(f, shape=shape, angles=angles, surface=surface)
    return shape, angles, surface


def _one_target(f: _Fields, **targets: Any) -> None:
    given = [k for k, v in targets.items() if v is not None]
    if len(given) != 1:
        names = " | ".join(targets)
        what = "none" if not given else " and ".join(given)
        code = ErrorCode.MISSING_FIELD if not given else ErrorCode.CONFLICTING_FIELDS
        raise ApiError(code, f"{f.op}: give exactly one of {names} (got {what})", f.rid)


def _gain(f: _Fields, name: str, n_axes: int) -> float | tuple[float, ...] | None:
    lo, hi = GAIN_RANGES[name]
    value = f.take(name)
    if value is None:
        return None
    if isinstance(value, list):
        if len(value) != n_axes:
            raise f.fail(ErrorCode.OUT_OF_RANGE, name,
                         f"expected {n_axes} values, got {len(value)}")
        return tuple(f.check_number(f"{name}[{i}]", v, lo, hi) for i, v in enumerate(value))
    return f.check_number(name, value, lo, hi)


def parse_request(message: bytes | str | Mapping[str, Any], limits: RequestLimits
                  ) -> AnyRequest:
    """One typed request from one JSON-RPC message (or its object); :class:`ApiError` if not."""
    obj = dict(message) if isinstance(message, Mapping) else decode_line(message)
    notification = "id" not in obj
    rid = obj.pop("id", None)
    if rid is not None and (
        isinstance(rid, bool)
        or not isinstance(rid, (int, str))
        or (isinstance(rid, str) and len(rid) > MAX_ID_LEN)
        or (isinstance(rid, int) and abs(rid) >= 2**53)
    ):
        raise ApiError(ErrorCode.INVALID_REQUEST,
                       f"id must be an integer or a string of <= {MAX_ID_LEN} characters")
    if obj.pop("jsonrpc", None) != "2.0":
        raise ApiError(ErrorCode.INVALID_REQUEST, 'expected "jsonrpc": "2.0"', rid)
    op = obj.pop("method", None)
    if op is None:
        raise ApiError(ErrorCode.INVALID_REQUEST, "missing member 'method'", rid)
    if not isinstance(op, str):
        raise ApiError(ErrorCode.INVALID_REQUEST, f"method must be a string, got {_kind(op)}",
                       rid)
    params = obj.pop("params", {})
    if not isinstance(params, dict):
        raise ApiError(ErrorCode.INVALID_REQUEST,
                       f"params must be an object (named fields), got {_kind(params)}", rid)
    if obj:
        raise ApiError(ErrorCode.INVALID_REQUEST,
                       f"unknown member {sorted(obj)[0]!r} (fields go in params)", rid)
    cls = OPS.get(op)
    if cls is None:
        raise ApiError(ErrorCode.UNKNOWN_OP,
                       f"unknown method {op[:40]!r} (one of {', '.join(OPS)})", rid)
    f = _Fields(dict(params), rid, op)
    request = cls.parse(f, limits)
    f.done()
    if notification:
        request = replace(request, wants_reply=False)
    return request  # type: ignore[return-value]


def request_to_json(request: Request) -> dict[str, Any]:
    """The JSON-RPC object of a request (what a client sends; inverse of :func:`parse_request`)."""
    params: dict[str, Any] = {}
    for fl in fields(request):
        value = getattr(request, fl.name)
        if fl.name in ("id", "wants_reply") or value is None or (
            fl.name == "takeover" and value is False
        ):
            continue
        if isinstance(value, SurfaceTarget):
            value = {"kind": value.kind, **value.as_dict()}
        elif isinstance(value, tuple):
            value = list(value)
        params[fl.name] = value
    out = rpc_request(OP_OF[type(request)], params)
    if request.wants_reply:
        out["id"] = request.id
    return out


# ---------------------------------------------------------------------------- messages


def rpc_request(method: str, params: Mapping[str, Any] | None = None,
                request_id: RequestId = None) -> dict[str, Any]:
    """A JSON-RPC request object; without ``request_id`` a notification (no reply)."""
    out: dict[str, Any] = {"jsonrpc": "2.0", "method": method}
    if params:
        out["params"] = dict(params)
    if request_id is not None:
        out["id"] = request_id
    return out


def ok_reply(request_id: RequestId, result: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The success reply object."""
    return {"jsonrpc": "2.0", "id": request_id, "result": dict(result or {})}


def error_reply(request_id: RequestId, code: ErrorCode, message: str) -> dict[str, Any]:
    """The error reply object (JSON-RPC integer ``code``; ours in ``data.code``)."""
    return {"jsonrpc": "2.0", "id": request_id,
            "error": {"code": RPC_CODES[code], "message": message, "data": {"code": code.value}}}


def error_code_of(reply: Mapping[str, Any]) -> ErrorCode | None:
    """The :class:`ErrorCode` of an error reply (``internal`` if unreadable); None for a result."""
    err = reply.get("error")
    if err is None:
        return None
    data = err.get("data") if isinstance(err, dict) else None
    try:
        return ErrorCode(data.get("code") if isinstance(data, dict) else None)
    except ValueError:
        return ErrorCode.INTERNAL


def notification(method: str, **params: Any) -> dict[str, Any]:
    """An event from the daemon: a JSON-RPC notification (no ``id``)."""
    return {"jsonrpc": "2.0", "method": method, "params": params}


def telemetry_event(seq: int, data: Mapping[str, Any]) -> dict[str, Any]:
    """A telemetry event object (``seq`` counts the events of its rate: a gap is a miss)."""
    return notification("telemetry", seq=seq, data=data)


def encode_text(obj: Mapping[str, Any]) -> str:
    """One message as compact strict JSON (NaN/inf become null), no newline (a WebSocket frame)."""
    return strict_json.dumps(obj, separators=(",", ":"))


def encode_message(obj: Mapping[str, Any]) -> bytes:
    """One JSON line (strict JSON: NaN/inf become null)."""
    return encode_text(obj).encode() + b"\n"


# ---------------------------------------------------------------------------- ownership, rate


class MotionOwnership:
    """Who owns the running motion; a pure record the server consults before dispatching."""

    def __init__(self) -> None:
        self.owner: int | None = None

    def check(self, client: int, request: Request, motion_active: bool) -> None:
        """Raise ``busy`` if ``request`` would seize another client's running motion."""
        if not isinstance(request, MotionRequest):
            return
        if motion_active and self.owner is not None and self.owner != client and not (
            request.takeover
        ):
            raise ApiError(ErrorCode.BUSY,
                           f"client {self.owner} owns the running motion; send "
                           f'"takeover": true to take it over', request.id)

    def granted(self, client: int, request: Request) -> int | None:
        """Record that ``client``'s motion request was accepted; return the previous owner."""
        if not isinstance(request, MotionRequest) or isinstance(request, SetGains):
            return None
        previous, self.owner = self.owner, client
        return previous if previous != client else None

    def release(self, client: int) -> bool:
        """``client`` is gone: it no longer owns anything. True if it was the owner."""
        if self.owner == client:
            self.owner = None
            return True
        return False


class RateLimiter:
    """Token bucket: ``rate_hz`` sustained, ``burst`` back to back (jitter tolerant)."""

    def __init__(self, rate_hz: float, burst: float = 10.0) -> None:
        self.rate = rate_hz
        self.burst = burst
        self.tokens = burst
        self.last: float | None = None

    def allow(self, now: float) -> bool:
        """True if a request at time ``now`` (s, monotonic) is within the rate."""
        if self.last is not None:
            self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


__all__ = [
    "MAX_LINE",
    "OPS",
    "RPC_CODES",
    "SERVER_OPS",
    "AnyRequest",
    "ApiError",
    "Auth",
    "ClearFault",
    "Disable",
    "Enable",
    "ErrorCode",
    "Estop",
    "GotoShape",
    "Handlers",
    "LoadTable",
    "MotionOwnership",
    "MotionRequest",
    "Play",
    "RateLimiter",
    "Render",
    "Request",
    "RequestLimits",
    "SetGains",
    "Status",
    "StreamShapes",
    "Subscribe",
    "SurfaceTarget",
    "Unsubscribe",
    "View",
    "check_joint_targets",
    "decode_line",
    "encode_message",
    "encode_text",
    "error_code_of",
    "error_reply",
    "jsonable",
    "notification",
    "ok_reply",
    "parse_request",
    "request_to_json",
    "rpc_request",
    "telemetry_event",
]
