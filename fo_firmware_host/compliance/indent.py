"""The indentation reference: the dent the encoders see, and the correction that makes it
the object's.

How it works
------------
The position loop holds each axis only to within its integrator's one-count dead band
(a P spring inside it), so under a press the node sits deeper than the dent commanded
(0.03-0.11 mm at 0.3-0.4 N on an edge node, docs/compliance.md), and before a press it
rests wherever the last motion left it inside that band (0.01-0.15 mm off the rigid
target). That is not a linear spring in series with the object (its deflection stops
growing at about one count per axis), so no fixed ``K_struct`` compensates it; it is
measured instead. The pressed node's indentation as the encoders see it, from where
the node rested when the renderer was tared (the object's surface is where the node
really was, not the rigid target), is

    x = -n . J_n (a_f - a_rest)

with ``a_f`` the measured angles low-passed over ``tau_s`` (the AS5040's transition
noise, about a third of a count rms, dithers the count: the mean resolves well below
a count). The commanded dent is corrected by an integrator towards the object's own
``delta``:

    corr += (delta - x) dt / ti,   |corr| <= max_m,   dent sent = delta + corr

reset to 0 whenever no node is followed. The integrator is no faster than the object
itself: ``ti`` is at least ``object_ratio`` times the object's time constant ``c / k``.
Against a finger that holds the node where it is (the measured ``x`` cannot follow) the
correction is a second integrator in the force loop "object -> dent -> position loop
(PI) -> press", and with the object's lag it is stable only while ``ti > c / k - Kp /
Ki`` (Routh, ``Kp``, ``Ki`` the position loop's stiffness at the node and its integral
rate): for any loop gain once ``ti > c / k``. At the fixed 100 ms it held in lockstep,
but the serial law's delay schedule lowers ``kp`` (0.44x at the real-time link's ~1 ms)
and the coupled loop limit-cycled at 1-2 Hz (the press 0.06-0.9 N, the dent +-0.3 mm;
docs/compliance.md, round 7). Pure: :meth:`IndentLoop.observe` takes one
cycle's measured angles, :meth:`IndentLoop.dent` the object's indentation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.compliance.statics import NodeStatics

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class IndentConfig:
    """Filter, integrator and bound of :class:`IndentLoop`."""

    tau_s: float = 0.02
    """Low-pass time constant of the measured angles (s)."""
    ti_s: float = 0.1
    """Shortest integrator time constant of the dent correction (s)."""
    object_ratio: float = 2.0
    """The integrator time constant is at least this many of the object's ``c / k``."""
    max_m: float = 0.3e-3
    """Largest correction (m): about one count on each axis of an edge node's dent."""


class IndentLoop:
    """The measured indentation of the followed node and the dent to command for it."""

    def __init__(self, statics: NodeStatics, config: IndentConfig = IndentConfig(),
                 object_tau_s: float = 0.0) -> None:
        self.statics = statics
        self.config = config
        self.ti_s = max(config.ti_s, config.object_ratio * object_tau_s)
        """The correction's integrator time constant (s): see the module's docstring."""
        # -n_n^T J_n per node: a node's inward motion per actuated angle (one dot a cycle)
        self._inward: FloatArray = -np.einsum(
            "nk,nka->na", statics.normals, statics.jacobian.reshape(-1, 3,
                                                                     statics.jacobian.shape[1]))
        self.filtered: FloatArray | None = None
        self.rest: FloatArray | None = None
        self.correction_m = 0.0

    def observe(self, measured_rad: FloatArray, dt: float) -> None:
        """One cycle's measured angles (rad; NaN where none came: the last value stays)."""
        a = np.asarray(measured_rad, dtype=np.float64)
        whole = math.isfinite(float(a.sum()))
        if self.filtered is None:
            if whole:
                self.filtered = a.copy()
            return
        k = min(1.0, dt / self.config.tau_s) if dt > 0 else 0.0
        step = self.filtered + k * (a - self.filtered)
        self.filtered = step if whole else np.where(np.isfinite(a), step, self.filtered)

    def tare(self) -> None:
        """Nothing touches now: where the nodes rest is the object's surface."""
        if self.filtered is not None:
            self.rest = self.filtered.copy()

    def indent_m(self, node: int) -> float:
        """``node``'s indentation (m, inwards) from its rest, as the encoders see it."""
        if self.filtered is None:
            return float("nan")
        rest = self.rest if self.rest is not None else self.filtered
        return float(self._inward[node] @ (self.filtered - rest))

    def dent(self, node: int | None, delta_m: float, dt: float) -> float:
        """The dent (m) to command on ``node`` so that its measured indentation becomes
        the object's ``delta_m`` (None or no measurement yet: ``delta_m`` itself)."""
        if node is None or delta_m <= 0.0:
            self.correction_m = 0.0
            return max(delta_m, 0.0)
        measured = self.indent_m(node)
        if np.isfinite(measured) and dt > 0:
            c = self.correction_m + (delta_m - measured) * dt / self.ti_s
            self.correction_m = min(max(c, -self.config.max_m), self.config.max_m)
        return max(delta_m + self.correction_m, 0.0)


__all__ = ["IndentConfig", "IndentLoop"]
