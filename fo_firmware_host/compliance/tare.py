"""Tare at rest: the force estimator's no-contact bias, taken once the joints have settled.

How it works
------------
When a goto arrives the position loops keep working for about a second: the
integrators unwind against the sheath's stiction, and the motor tensions drift by up to
~2 N per axis in the first 0.1 s (measured on the emulated module, docs/compliance.md),
the size of a 0.4 N press's signal on its most loaded bearing. A bias taken then reads
that drift as a press, on some node. :class:`RestTare` averages the cable tension over
windows of ``window_s`` of loop time. The mesh rests once both hold on every axis:

* the last ``calm_windows`` window means each differ from the one before by at most
  ``drift_n`` (no step);
* the tension's rate of change, the least-squares slope through the last
  ``slope_windows`` window means, is at most ``rate_n_per_s`` (no ramp). A joint held
  off its target by stiction winds its integrator up at ~3 N/s until it breaks loose;
  between breakaways two window means in a row can each move by under 0.25 N while the
  ramp goes on (real time after a lifted 4 mm press, measured: the first check alone
  tared inside it and the ramp read as a 0.8 N press on node 7 within a second).

The last window's mean is then the bias (a mean over a window, not one low-passed
sample: the tension's cycle-to-cycle noise is ~0.4 N). After ``max_wait_s`` it takes the
last window all the same, and says so (``rested`` False). Pure: one cycle's tension and
``dt`` in, no clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TareConfig:
    """When the joints count as resting."""

    window_s: float = 0.1
    """Loop time averaged into one window mean (s)."""
    drift_n: float = 0.25
    """Largest change of a window mean from the one before, on any axis (N)."""
    calm_windows: int = 2
    """Window means in a row within ``drift_n`` of their predecessor."""
    rate_n_per_s: float = 1.0
    """Largest slope of the tension through the last ``slope_windows`` means (N/s)."""
    slope_windows: int = 6
    """Window means the slope is fitted through (0.6 s at 0.1 s windows)."""
    max_wait_s: float = 10.0
    """Tare after this long even if the tensions never settle (s). 10, not 5: in lockstep
    the wait after the goto ran 0-4.2 s over eight enable-to-render gaps, and past 5 s once
    on a loaded CI machine (the daemon's render then started on a drifting bias)."""


class RestTare:
    """Window means of the tension until they stop stepping and ramping; then the bias."""

    def __init__(self, config: TareConfig = TareConfig()) -> None:
        self.config = config
        self.waited_s = 0.0
        self.rested = False
        self.drift_n = float("nan")
        """The last window mean's largest change from the one before (N)."""
        self.rate_n_per_s = float("nan")
        """The largest slope through the last ``slope_windows`` window means (N/s)."""
        self._sum: FloatArray | None = None
        self._span_s = 0.0
        self._means: deque[FloatArray] = deque(maxlen=max(config.slope_windows, 2))
        self._calm = 0

    def _rate(self) -> float:
        """Largest least-squares slope (N/s) over the axes through the kept means."""
        n = len(self._means)
        t = (np.arange(n) - 0.5 * (n - 1)) * self.config.window_s
        return float(np.max(np.abs(t @ np.asarray(self._means)))) / float(t @ t)

    def update(self, tension_n: FloatArray, dt: float) -> FloatArray | None:
        """One cycle's tension (N per axis) over ``dt`` s; the bias once resting (or
        after ``max_wait_s``), else None."""
        cfg = self.config
        t = np.asarray(tension_n, dtype=np.float64)
        self._sum = t * dt if self._sum is None else self._sum + t * dt
        self._span_s += dt
        self.waited_s += dt
        if self._span_s < cfg.window_s:
            return None
        mean = self._sum / self._span_s
        self._sum, self._span_s = None, 0.0
        if self._means:
            self.drift_n = float(np.max(np.abs(mean - self._means[-1])))
            self._calm = self._calm + 1 if self.drift_n <= cfg.drift_n else 0
        self._means.append(mean)
        full = len(self._means) == self._means.maxlen
        self.rate_n_per_s = self._rate() if full else float("nan")
        self.rested = (self._calm >= cfg.calm_windows and full
                       and self.rate_n_per_s <= cfg.rate_n_per_s)
        return mean if self.rested or self.waited_s >= cfg.max_wait_s else None


__all__ = ["RestTare", "TareConfig"]
