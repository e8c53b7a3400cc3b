"""Signal helpers shared by the fits: circular statistics of AS5040 counts, unwrapping,
joint angle, smoothing and a centred derivative. Pure numpy, no fitting."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from protocol.as5040 import COUNTS, RAD_PER_COUNT

COUNTS_PER_RAD = COUNTS / (2.0 * math.pi)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def wrap_counts(delta: NDArray[np.floating] | float) -> FloatArray:
    """Fold a count difference to ``[-512, 512)``."""
    return np.asarray((np.asarray(delta, dtype=np.float64) + 512.0) % 1024.0 - 512.0)


def circular_mean_std(counts: NDArray[np.floating] | NDArray[np.integer]) -> tuple[float, float]:
    """Circular mean (0 <= m < 1024) and circular standard deviation of counts."""
    a = np.asarray(counts, dtype=np.float64) * RAD_PER_COUNT
    c, s = float(np.mean(np.cos(a))), float(np.mean(np.sin(a)))
    r = min(math.hypot(c, s), 1.0)
    mean = (math.atan2(s, c) * COUNTS_PER_RAD) % COUNTS
    std = math.sqrt(-2.0 * math.log(r)) * COUNTS_PER_RAD if r > 0 else math.inf
    return mean, std


def unwrap_counts(counts: NDArray[np.integer] | FloatArray) -> FloatArray:
    """AS5040 counts along time, unwrapped across 1023 -> 0 (continuous)."""
    return np.unwrap(np.asarray(counts, dtype=np.float64), period=float(COUNTS))


def unwrap_motor(counts: NDArray[np.integer]) -> FloatArray:
    """Motor counts along time, unwrapped across a 16-bit roll-over (harmless if none)."""
    return np.unwrap(np.asarray(counts, dtype=np.float64), period=65536.0)


def joint_angle(
    counts: NDArray[np.integer] | FloatArray, zero: float, direction: int
) -> FloatArray:
    """Joint angle (rad) of counts along time: continuous, the first sample folded near zero."""
    rel = unwrap_counts(counts) + 0.5 - zero
    if rel.size:
        rel = rel - (rel[0] - float(wrap_counts(rel[0])))
    return np.asarray(direction * rel * RAD_PER_COUNT)


def smooth(x: FloatArray, n: int) -> FloatArray:
    """Centred moving average over ``n`` samples (edges shrink the window)."""
    if n <= 1 or x.size == 0:
        return x.astype(np.float64)
    k = np.ones(n)
    num = np.convolve(x, k, mode="same")
    den = np.convolve(np.ones_like(x, dtype=np.float64), k, mode="same")
    return np.asarray(num / den)


def derivative(x: FloatArray, dt: float, half: int) -> FloatArray:
    """Centred difference over ``2 half`` samples (a smoothed velocity)."""
    n = x.size
    if n < 2:
        return np.zeros(n)
    idx = np.arange(n)
    hi = np.minimum(idx + half, n - 1)
    lo = np.maximum(idx - half, 0)
    return np.asarray((x[hi] - x[lo]) / ((hi - lo) * dt))


def runs(mask: BoolArray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of ``mask``."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
