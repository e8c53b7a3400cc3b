"""Strict JSON out of the stack's values: the one place NaN and infinity become ``null``.

Python's ``json`` writes ``NaN`` and ``Infinity`` by default, which no strict
parser (``jq``, JavaScript, Go) accepts. Every ``--json`` output, the daemon's
API and the benches go through :func:`dumps`, which first maps a value with
:func:`jsonable` (numpy scalars and arrays to Python values, enums to their
value, non-finite floats to ``None``) and then refuses anything non-finite left.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Callable, Mapping
from typing import Any


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays as Python values and non-finite floats as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, enum.Enum):
        return jsonable(value.value)
    tolist: Callable[[], Any] | None = getattr(value, "tolist", None)  # numpy arrays and scalars
    if tolist is not None:
        return jsonable(tolist())
    return str(value)


def dumps(value: Any, **kwargs: Any) -> str:
    """``json.dumps`` of ``jsonable(value)``, strict (``allow_nan=False``); kwargs go to json."""
    return json.dumps(jsonable(value), allow_nan=False, **kwargs)
