"""Hypothesis strategies for every schema message."""

from __future__ import annotations

import dataclasses
from typing import Any

from hypothesis import strategies as st

from protocol import codec, schema
from protocol.schema import CLASSIC_AXES, WireField

_INT_RANGES = {
    "u8": (0, 0xFF),
    "i8": (-0x80, 0x7F),
    "u16": (0, 0xFFFF),
    "i16": (-0x8000, 0x7FFF),
    "u32": (0, 0xFFFFFFFF),
    "i32": (-0x80000000, 0x7FFFFFFF),
}


def value(w: WireField) -> st.SearchStrategy[Any]:
    """Values that fit field ``w`` exactly (scaled fields on their grid)."""
    if w.choices is not None:
        return st.sampled_from(list(w.choices))
    if w.kind == "f32":
        return st.floats(width=32, allow_nan=False, allow_infinity=False)
    lo, hi = _INT_RANGES[w.kind]
    raw = st.integers(lo, hi)
    if w.scale != 1.0:
        return raw.map(lambda r: r * w.scale)
    return raw


@st.composite
def message(draw: st.DrawFn, cls: type[schema.Message]) -> schema.Message:
    layout = codec.LAYOUTS[cls]
    n_axes = draw(st.integers(1, codec.MAX_FULL_AXES)) if layout.variable_axes else CLASSIC_AXES
    node = 0 if cls.BROADCAST else draw(st.integers(1, 127))
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        w = f.metadata.get("wire")
        if w is None:
            continue
        if w.per_axis:
            kwargs[f.name] = tuple(draw(value(w)) for _ in range(n_axes))
        else:
            kwargs[f.name] = draw(value(w))
    return cls(node=node, **kwargs)


any_message = st.sampled_from(schema.MESSAGES).flatmap(message)
