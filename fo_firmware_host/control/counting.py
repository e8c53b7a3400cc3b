"""numpy's count of nonzero values, called without its Python wrapper.

``np.count_nonzero(a)`` is a Python function (the array-function dispatcher's
relay, then the keyword handling) around numpy's C count: on 24 booleans ~3 k
instructions a call, ~0.8 k of them the count itself (callgrind). The control loop
asks four times a tick; :func:`count_nonzero` here is numpy's C function itself
(``numpy._core.multiarray``, numpy 2), the same count for any array; on numpy 1 the
public function.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

count_nonzero: Callable[[Any], np.intp]
try:
    from numpy._core.multiarray import count_nonzero
except ImportError:  # numpy 1.x: the public function (the same counts)
    count_nonzero = np.count_nonzero

__all__ = ["count_nonzero"]
