"""Encode messages to records and decode records to messages, from the schema alone.

How it works: at import, every message class of ``protocol.schema`` is
compiled into a :class:`Layout`: a ``struct`` format for its scalar fields,
followed by the per-axis fields field-major (all axes of the first per-axis
field, then all of the second, ...). Full-layout messages carry an axis-count
byte right after the scalars; classic messages always carry exactly 4 axis
slots. ``encode`` scales and range-checks (a value that does not fit raises
:class:`LocalProtocolError`); ``decode`` checks length, node and enum values
(a bad record raises :class:`RemoteProtocolError`). The fingerprint is a
CRC-32 of the canonical description of all messages and parameters.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import schema
from protocol.errors import LocalProtocolError, RemoteProtocolError
from protocol.ids import BROADCAST_NODE, MAX_NODE, Record
from protocol.schema import (
    CLASSIC_AXES,
    MAX_DATA,
    MESSAGES,
    WIRE_TYPES,
    Layout,
    Message,
    Parameter,
    ParamType,
    WireField,
)


@dataclass(frozen=True)
class MessageLayout:
    """The compiled byte layout of one message class."""

    cls: type[Message]
    scalars: tuple[tuple[str, WireField], ...]
    axes_fields: tuple[tuple[str, WireField], ...]
    head: struct.Struct  # scalar fields (plus the axis-count byte for full layout)
    variable_axes: bool

    @property
    def axis_bytes(self) -> int:
        """Bytes one axis adds."""
        return sum(struct.calcsize(WIRE_TYPES[w.kind]) for _, w in self.axes_fields)

    def size(self, n_axes: int) -> int:
        """Data length of this message for a board of ``n_axes`` axes."""
        return self.head.size + (self.axis_bytes * n_axes if self.axes_fields else 0)

    def axes_struct(self, n_axes: int) -> struct.Struct:
        """Struct of the per-axis block for ``n_axes`` axes."""
        fmt = "<" + "".join(f"{n_axes}{WIRE_TYPES[w.kind]}" for _, w in self.axes_fields)
        return struct.Struct(fmt)

    def record_struct(self, n_axes: int) -> struct.Struct:
        """The head and the per-axis block of ``n_axes`` axes as one Struct (raw values)."""
        return struct.Struct(self.head.format + self.axes_struct(n_axes).format[1:])


def _compile(cls: type[Message]) -> MessageLayout:
    fields = schema.wire_fields(cls)
    scalars = tuple((n, w) for n, w in fields if not w.per_axis)
    axes_fields = tuple((n, w) for n, w in fields if w.per_axis)
    variable = bool(axes_fields) and cls.LAYOUT is Layout.FULL
    fmt = "<" + "".join(WIRE_TYPES[w.kind] for _, w in scalars) + ("B" if variable else "")
    layout = MessageLayout(cls, scalars, axes_fields, struct.Struct(fmt), variable)
    fixed_axes = CLASSIC_AXES if axes_fields and not variable else 0
    if layout.size(fixed_axes) > (8 if cls.LAYOUT is not Layout.FULL else MAX_DATA):
        raise AssertionError(f"{cls.__name__} does not fit its layout")
    return layout


LAYOUTS: dict[type[Message], MessageLayout] = {cls: _compile(cls) for cls in MESSAGES}
BY_FUNCTION: dict[int, MessageLayout] = {cls.FUNCTION: LAYOUTS[cls] for cls in MESSAGES}
#: most axes a full-layout message can carry in 64 bytes.
MAX_FULL_AXES = min(
    (MAX_DATA - lay.head.size) // lay.axis_bytes for lay in LAYOUTS.values() if lay.variable_axes
)


def _generate(layout: MessageLayout) -> tuple[Any, Any, Any, Any]:
    """Generate the encode and decode functions of one message class (like dataclasses does).

    Generated code is what makes a 24-axis cycle cheap: one struct call each
    way and no per-field dispatch.
    """
    cls = layout.cls
    axes_structs = {n: layout.axes_struct(n) for n in range(1, MAX_DATA + 1)}
    env: dict[str, Any] = {
        "cls": cls,
        "new": object.__new__,
        "head": layout.head,
        "axes": axes_structs.__getitem__,
    }
    # enc(m) packs a message's fields; pack(<fields>) the same from the field values
    params = [n for n, _ in layout.scalars] + [n for n, _ in layout.axes_fields]
    lines = []
    for head_line, prefix in (("def enc(m):", "m."), (f"def pack({', '.join(params)}):", "")):
        lines.append(head_line)
        pack_args = [_raw_expr(f"{prefix}{n}", w) for n, w in layout.scalars]
        if layout.variable_axes:
            pack_args.append("n")
        axis_args = []
        for n, w in layout.axes_fields:
            if w.kind != "f32" and w.scale != 1.0:
                axis_args.append(f"*[round(v * {1.0 / w.scale!r}) for v in {prefix}{n}]")
            else:
                axis_args.append(f"*{prefix}{n}")
        if layout.axes_fields:
            first = layout.axes_fields[0][0]
            lines.append(f"    n = len({prefix}{first})")
            others = [f"len({prefix}{n}) != n" for n, _ in layout.axes_fields[1:]]
            if not layout.variable_axes:
                others.append(f"n != {CLASSIC_AXES}")
            if others:
                lines.append(f"    if {' or '.join(others)}:")
                lines.append("        raise ValueError('per-axis fields of the wrong length')")
            lines.append(f"    return head.pack({', '.join(pack_args)})"
                         f" + axes(n).pack({', '.join(axis_args)})")
        else:
            lines.append(f"    return head.pack({', '.join(pack_args)})")

    lines.append("def dec(node, data):")
    names = [n for n, _ in layout.scalars] + (["n_axes"] if layout.variable_axes else [])
    targets = ", ".join(names) + ("," if len(names) == 1 else "")
    lines.append(f"    ({targets}) = head.unpack_from(data)")
    kwargs = [f"{n}={_value_expr(n, w, env)}" for n, w in layout.scalars]
    if layout.axes_fields:
        if not layout.variable_axes:
            lines.append(f"    n_axes = {CLASSIC_AXES}")
        size = f"{layout.head.size} + n_axes * {layout.axis_bytes}"
        lines.append(f"    if n_axes < 1 or len(data) < {size}:")
        lines.append("        raise IndexError(n_axes)")
        lines.append(f"    f = axes(n_axes).unpack_from(data, {layout.head.size})")
        for k, (n, w) in enumerate(layout.axes_fields):
            column = f"f[{k} * n_axes:{k + 1} * n_axes]"
            if w.choices is not None:
                env[f"lookup_{n}"] = {int(e): e for e in w.choices}.__getitem__
                kwargs.append(f"{n}=tuple(map(lookup_{n}, {column}))")
            elif w.scale != 1.0:
                # float.__mul__ mapped in C: the same products as r * scale, no listcomp frame
                env[f"scale_{n}"] = float(w.scale).__mul__
                kwargs.append(f"{n}=tuple(map(scale_{n}, {column}))")
            else:
                kwargs.append(f"{n}={column}")
    # the fields are already checked: fill the frozen instance without __init__'s setattr calls
    entries = ", ".join(f"{k.split('=', 1)[0]!r}: {k.split('=', 1)[1]}" for k in kwargs)
    body = lines[lines.index("def dec(node, data):") + 1:]
    lines.append("    message = new(cls)")
    lines.append(f"    message.__dict__.update({{'node': node, {entries}}})")
    lines.append("    return message")
    # unpack(node, data): the same fields as a tuple (node first), no message object
    lines.append("def unpack(node, data):")
    lines += body
    values = ", ".join(k.split("=", 1)[1] for k in kwargs)
    lines.append(f"    return (node, {values})")
    exec("\n".join(lines), env)
    return env["enc"], env["dec"], env["pack"], env["unpack"]


def _raw_expr(expr: str, w: WireField) -> str:
    if w.kind != "f32" and w.scale != 1.0:
        return f"round({expr} * {1.0 / w.scale!r})"
    return expr


def _value_expr(name: str, w: WireField, env: dict[str, Any]) -> str:
    if w.choices is not None:
        env[f"choices_{name}"] = w.choices
        return f"choices_{name}({name})"
    if w.scale != 1.0:
        return f"{name} * {w.scale!r}"
    return name


_CODE: dict[type[Message], tuple[Any, Any, Any, Any]] = {
    cls: _generate(lay) for cls, lay in LAYOUTS.items()
}
_DECODE_BY_FUNCTION: dict[int, tuple[type[Message], Any]] = {
    cls.FUNCTION: (cls, _CODE[cls][1]) for cls in MESSAGES
}


#: per class, what ``encode`` needs in one lookup: (enc, id of node 0, broadcast).
_ENCODE: dict[type[Message], tuple[Any, int, bool]] = {
    cls: (code[0], cls.FUNCTION << 7, cls.BROADCAST) for cls, code in _CODE.items()
}


def encode(message: Message) -> Record:
    """The record carrying ``message``; raises LocalProtocolError if a value does not fit."""
    cls = type(message)
    entry = _ENCODE.get(cls)
    if entry is None:
        raise LocalProtocolError(f"{cls.__name__} is not a schema message")
    enc, base, broadcast = entry
    node = message.node
    if broadcast:
        if node != BROADCAST_NODE:
            raise LocalProtocolError(f"{cls.__name__} is broadcast: node must be 0")
    elif not 1 <= node <= MAX_NODE:
        raise LocalProtocolError(f"{cls.__name__}: node {node} outside 1..{MAX_NODE}")
    try:
        data = enc(message)
    except (struct.error, ValueError, OverflowError, TypeError, KeyError) as exc:
        names = [n for n, _ in LAYOUTS[cls].scalars + LAYOUTS[cls].axes_fields]
        raise _unfit(cls.__name__, node, names, [getattr(message, n) for n in names],
                     exc) from None
    if len(data) > MAX_DATA:
        raise LocalProtocolError(f"{cls.__name__} for node {node}: {len(data)} bytes, over 64")
    return Record(base | node, data)


def _unfit(name: str, node: int, names: list[str], values: Sequence[Any],
           exc: Exception) -> LocalProtocolError:
    """The error of a message that did not encode, naming a non-finite field (and axis).

    Only on the error path: the hot path pays nothing (``round`` already refuses
    NaN and infinity).
    """
    for field, value in zip(names, values, strict=False):
        per_axis = not isinstance(value, str) and hasattr(value, "__len__")
        for axis, v in enumerate(value if per_axis else (value,)):
            try:
                finite = math.isfinite(v)
            except TypeError:
                continue
            if not finite:
                where = f"{field}[{axis}] (axis {axis} of the board)" if per_axis else field
                return LocalProtocolError(f"{name} for board {node}: {where} = {v} is not finite")
    return LocalProtocolError(f"{name} for board {node}: a value does not fit ({exc})")


def encoder(cls: type[Message]) -> Callable[..., Record]:
    """A function ``(node, *fields) -> Record`` encoding ``cls`` straight from field values.

    ``encoder(Feedback)(node, sync, words, motor_counts, currents)`` returns what
    ``encode(Feedback(node=node, sync=sync, ...))`` returns, with the same checks and
    errors, without building the message object first (fields in declaration order;
    per-axis fields as any sequences). For hot paths: the emulated boards' feedback
    and the host's commands, once per board and cycle.
    """
    code = _CODE.get(cls)
    if code is None:
        raise LocalProtocolError(f"{cls.__name__} is not a schema message")
    pack = code[2]
    name, base, broadcast = cls.__name__, cls.FUNCTION << 7, cls.BROADCAST
    names = [n for n, _ in LAYOUTS[cls].scalars + LAYOUTS[cls].axes_fields]

    def encode_fields(node: int, *fields: Any) -> Record:
        if broadcast:
            if node != BROADCAST_NODE:
                raise LocalProtocolError(f"{name} is broadcast: node must be 0")
        elif not 1 <= node <= MAX_NODE:
            raise LocalProtocolError(f"{name}: node {node} outside 1..{MAX_NODE}")
        try:
            data = pack(*fields)
        except (struct.error, ValueError, OverflowError, TypeError, KeyError) as exc:
            raise _unfit(name, node, names, fields, exc) from None
        if len(data) > MAX_DATA:
            raise LocalProtocolError(f"{name} for node {node}: {len(data)} bytes, over 64")
        return Record(base | node, data)

    encode_fields.__name__ = f"encode_{name}"
    return encode_fields


def decode(record: Record) -> Message:
    """The message in ``record``; raises RemoteProtocolError if it is not a valid one."""
    can_id = record.can_id
    entry = _DECODE_BY_FUNCTION.get((can_id >> 7) & 0xF)
    if entry is None or not 0 <= can_id <= 0x7FF:
        raise RemoteProtocolError(f"unknown message id 0x{can_id:03X}")
    cls, dec = entry
    return _checked(cls, dec, can_id, record.data)


def _checked(cls: type[Message], dec: Callable[[int, bytes], Any], can_id: int,
             data: bytes) -> Any:
    """``dec(node, data)`` for a record of ``cls``, its errors as RemoteProtocolError."""
    node = can_id & 0x7F
    if (node == BROADCAST_NODE) != cls.BROADCAST:
        raise RemoteProtocolError(f"{cls.__name__} with node {node} (id 0x{can_id:03X})")
    try:
        return dec(node, data)
    except (struct.error, IndexError):
        raise RemoteProtocolError(
            f"{cls.__name__} from node {node}: {len(data)} bytes is not a valid length"
        ) from None
    except (ValueError, KeyError) as exc:  # an enum value the schema does not know
        raise RemoteProtocolError(
            f"{cls.__name__} from node {node}: {exc} is not a valid value"
        ) from None


def decoder(cls: type[Message]) -> Callable[[Record], tuple[Any, ...]]:
    """A function ``record -> (node, *fields)`` decoding a record of ``cls`` to its field
    values, with ``decode``'s checks and errors, without building the message object
    (fields in declaration order; per-axis fields as tuples). For hot paths: the host's
    SYNC and feedback, once per board and cycle. A record of another class raises."""
    unpack = _CODE[cls][3]
    function, broadcast = cls.FUNCTION, cls.BROADCAST

    def decode_fields(record: Record) -> tuple[Any, ...]:
        can_id = record.can_id
        if can_id >> 7 != function:
            raise RemoteProtocolError(f"id 0x{can_id:03X} is not a {cls.__name__}")
        node = can_id & 0x7F
        if (node == BROADCAST_NODE) == broadcast:
            try:
                return unpack(node, record.data)
            except (struct.error, IndexError, ValueError, KeyError):
                pass
        return _checked(cls, unpack, can_id, record.data)  # raises the error of decode

    decode_fields.__name__ = f"decode_{cls.__name__}"
    return decode_fields


#: the numpy type of each wire type (little-endian, as the struct formats)
_NUMPY_TYPES = {"u8": "u1", "i8": "i1", "u16": "<u2", "i16": "<i2", "u32": "<u4", "i32": "<i4",
                "f32": "<f4"}


def payload_dtype(cls: type[Message], n_axes: int) -> np.dtype[Any]:
    """The numpy dtype of the data of a ``cls`` record for ``n_axes`` axes: its wire
    fields, raw (unscaled), a full layout's axis-count byte as ``n_axes``, per-axis
    fields as ``(n_axes,)`` arrays. For a reader that takes many records at once
    (``numpy.frombuffer``), which checks itself what ``decode`` would (length, axis
    count, node)."""
    layout = LAYOUTS[cls]
    fields: list[Any] = [(n, _NUMPY_TYPES[w.kind]) for n, w in layout.scalars]
    if layout.variable_axes:
        fields.append(("n_axes", "u1"))
    fields += [(n, _NUMPY_TYPES[w.kind], (n_axes,)) for n, w in layout.axes_fields]
    dtype = np.dtype(fields)
    assert dtype.itemsize == layout.size(n_axes)
    return dtype


# ---------------------------------------------------------------- parameters


def param_to_raw(param: Parameter, value: float) -> int:
    """The raw 32-bit word of a typed parameter value; LocalProtocolError if out of range."""
    if not math.isfinite(value) or not param.minimum <= value <= param.maximum:
        raise LocalProtocolError(
            f"parameter {param.name}: {value!r} outside {param.minimum:g}..{param.maximum:g}"
        )
    if param.type is ParamType.FLOAT:
        return int.from_bytes(struct.pack("<f", value), "little")
    return int(value)


def param_from_raw(param: Parameter, raw: int) -> float:
    """The typed value of a raw 32-bit parameter word."""
    if param.type is ParamType.FLOAT:
        return float(struct.unpack("<f", raw.to_bytes(4, "little"))[0])
    if param.type is ParamType.BOOL:
        return float(bool(raw))
    return float(raw)


# ---------------------------------------------------------------- fingerprint


def describe() -> dict[str, Any]:
    """A canonical, JSON-able description of every message and parameter."""
    messages = []
    for cls in MESSAGES:
        fields = [
            {
                "name": n,
                "kind": w.kind,
                "scale": w.scale,
                "unit": w.unit,
                "per_axis": w.per_axis,
                "choices": {e.name: int(e) for e in w.choices} if w.choices else None,
            }
            for n, w in schema.wire_fields(cls)
        ]
        messages.append(
            {
                "name": cls.__name__,
                "function": cls.FUNCTION,
                "direction": cls.DIRECTION.value,
                "layout": cls.LAYOUT.value,
                "broadcast": cls.BROADCAST,
                "fields": fields,
            }
        )
    params = [
        {
            "index": p.index,
            "name": p.name,
            "type": p.type.value,
            "default": p.default,
            "min": p.minimum,
            "max": p.maximum,
            "per_axis": p.per_axis,
            "writable": p.writable,
        }
        for p in schema.PARAMETERS
    ]
    fault_bits = {b.name: int(b) for b in schema.FaultBit}
    return {"messages": messages, "parameters": params, "fault_bits": fault_bits}


def _fingerprint() -> int:
    canonical = json.dumps(describe(), sort_keys=True, separators=(",", ":")).encode()
    return zlib.crc32(canonical)


#: CRC-32 of the canonical schema description; changes whenever any message changes.
FINGERPRINT: int = _fingerprint()
