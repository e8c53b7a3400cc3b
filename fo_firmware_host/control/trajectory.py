"""Joint-space setpoints: a synchronised trapezoid generator and a streamed pass-through.

``SyncTrapezoid`` moves all axes from their current state (position *and*
velocity, so it may be re-targeted mid-motion) to a target so that every axis
arrives at the same time ``T``, within per-axis velocity and acceleration
limits. Each axis' profile is accelerate (``|a| = a_max``) -> cruise at
``v_peak`` -> decelerate to rest. ``T`` is the largest of the axes'
time-optimal durations; every other axis is slowed down by choosing a lower
``v_peak`` so that it covers its distance in exactly ``T`` (the distance
covered in a fixed time is monotone in ``v_peak``, found by bisection).

``StreamPassThrough`` is for setpoints that are already a trajectory (table
player, daemon stream): it passes the position through (clamped to the joint
range) and supplies the velocity and acceleration the controller's
feed-forward needs, by differencing when they are not given.

Pure: time comes in as an argument. Inside a move ``SyncTrapezoid.sample`` runs as one C
loop when the law's library is there (``control.kernel``: the same operations in the
same order, so the same bits; ``native=False`` or FO_NO_JIT=1: numpy).
"""

from __future__ import annotations

import ctypes

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control import kernel

FloatArray = NDArray[np.float64]


def _arr(x: FloatArray | float, n: int) -> FloatArray:
    return np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)).copy()


def optimal_duration(
    d: FloatArray, v0: FloatArray, vmax: FloatArray, amax: FloatArray
) -> FloatArray:
    """Time-optimal duration (s) to travel ``d`` from velocity ``v0`` and stop."""
    stop = v0 * np.abs(v0) / (2.0 * amax)
    s = np.where(d >= stop, 1.0, -1.0)  # direction of the peak velocity
    dd = s * d
    vv = s * v0
    vp = np.minimum(np.sqrt(np.maximum(amax * dd + 0.5 * vv * vv, 0.0)), vmax)
    t1 = np.abs(vp - vv) / amax
    t3 = vp / amax
    d13 = 0.5 * (vv + vp) * t1 + 0.5 * vp * t3
    tc = np.where(vp > 0.0, np.maximum(dd - d13, 0.0) / np.maximum(vp, 1e-300), 0.0)
    return t1 + tc + t3


def _distance(
    vp: FloatArray, v0: FloatArray, amax: FloatArray, T: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    t1 = np.abs(vp - v0) / amax
    t3 = np.abs(vp) / amax
    tc = np.maximum(T - t1 - t3, 0.0)
    return 0.5 * (v0 + vp) * t1 + vp * tc + 0.5 * vp * t3, t1, tc, t3


class SyncTrapezoid:
    """Synchronised trapezoidal moves for all axes; re-targetable at any time."""

    def __init__(
        self,
        vmax: FloatArray | float,
        amax: FloatArray | float,
        position: FloatArray,
        limit: FloatArray | float = np.inf,
        *,
        native: bool = True,
    ) -> None:
        """``native=False`` samples with numpy alone (the C loop's reference)."""
        p = np.asarray(position, dtype=np.float64)
        self.n = p.shape[0]
        self.vmax = _arr(vmax, self.n)
        self.amax = _arr(amax, self.n)
        self.limit = _arr(limit, self.n)
        self.t0 = 0.0
        self.p0 = p.copy()
        self.v0 = np.zeros(self.n)
        self.target = p.copy()
        self.duration = 0.0
        self.vp = np.zeros(self.n)
        self.t1 = np.zeros(self.n)
        self.tc = np.zeros(self.n)
        self.t3 = np.zeros(self.n)
        lib = kernel.load() if native else None
        self._c = None if lib is None else lib.fo_trap_sample
        if self._c is not None:
            self._c.restype = None
            self._c.argtypes = (ctypes.c_void_p, ctypes.c_long, ctypes.c_double)
        self._out = np.zeros((3, self.n))
        self._phases()

    def _phases(self) -> None:
        """The move's per-axis constants that :meth:`sample` uses (computed once a move)."""
        self._a1 = np.sign(self.vp - self.v0) * self.amax
        self._a3 = -np.sign(self.vp) * self.amax
        self._half_a1, self._half_a3 = 0.5 * self._a1, 0.5 * self._a3
        self._t12 = self.t1 + self.tc
        if self._c is not None:  # the C loop's arguments, kept alive with the move
            self._kept = [np.ascontiguousarray(x, dtype=np.float64) for x in (
                self.p0, self.v0, self.vp, self.t1, self.tc, self.t3, self._a1, self._a3,
                self._half_a1, self._half_a3, self._t12)]
            self._args = (ctypes.c_void_p * 12)(*[x.ctypes.data for x in self._kept],
                                                self._out.ctypes.data)

    def move_to(self, target: FloatArray, now: float) -> float:
        """Start a move from the state at ``now`` to ``target``; returns its duration (s)."""
        p, v, _ = self.sample(now)
        target = np.clip(np.asarray(target, dtype=np.float64), -self.limit, self.limit)
        d = target - p
        a = self.amax
        T = float(np.max(optimal_duration(d, v, self.vmax, a), initial=0.0))
        # bisection on v_peak inside the feasible interval |vp - v0| + |vp| <= a T
        lo = np.maximum((v - a * T) / 2.0, -np.maximum(self.vmax, np.abs(v)))
        hi = np.minimum((v + a * T) / 2.0, np.maximum(self.vmax, np.abs(v)))
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            dist = _distance(mid, v, a, T)[0]
            below = dist < d
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        vp = 0.5 * (lo + hi)
        _, t1, tc, t3 = _distance(vp, v, a, T)
        self.t0, self.p0, self.v0, self.target = now, p, v, target
        self.vp, self.t1, self.tc, self.t3, self.duration = vp, t1, tc, t3, T
        self._phases()
        return T

    def done(self, now: float) -> bool:
        """True once the current move has ended."""
        return now - self.t0 >= self.duration

    def sample(self, now: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Setpoint ``(position rad, velocity rad/s, acceleration rad/s^2)`` at ``now``."""
        pos, vel, acc = self.sample_block(now)
        return pos, vel, acc

    def sample_block(self, now: float) -> FloatArray:
        """:meth:`sample` as the rows of one new (3, n) array (one check covers all three)."""
        tau = now - self.t0
        if tau >= self.duration:
            out = np.zeros((3, self.n))
            out[0] = self.target
            return out
        if self._c is not None:
            self._c(self._args, self.n, tau)
            return self._out.copy()
        # the same operations in the same order as the textbook form, the move's constants
        # hoisted (_phases) and np.clip written as minimum(maximum()): the same bits
        a1, a3, t1, t3, vp = self._a1, self._a3, self.t1, self.t3, self.vp
        tau1 = np.minimum(tau, t1)
        past1 = tau - t1
        tau2 = np.minimum(np.maximum(past1, 0.0), self.tc)
        tau3 = np.minimum(np.maximum(past1 - self.tc, 0.0), t3)
        pos = self.p0 + self.v0 * tau1 + self._half_a1 * tau1**2 + vp * tau2
        pos = pos + vp * tau3 + self._half_a3 * tau3**2
        first = tau < t1
        vel = np.where(first, self.v0 + a1 * tau1, vp + a3 * tau3)
        acc = np.where(first, a1, np.where(tau < self._t12, 0.0, np.where(tau3 < t3, a3, 0.0)))
        return np.stack((pos, vel, acc))


class StreamPassThrough:
    """Streamed setpoints passed through, with velocity/acceleration for the feed-forward."""

    def __init__(
        self,
        vmax: FloatArray | float,
        amax: FloatArray | float,
        n_axes: int = 24,
        limit: FloatArray | float = np.inf,
    ) -> None:
        self.vmax = _arr(vmax, n_axes)
        self.amax = _arr(amax, n_axes)
        self.limit = _arr(limit, n_axes)
        self.prev: FloatArray | None = None
        self.vel = np.zeros(n_axes)

    def update(
        self, setpoint: FloatArray, dt: float, velocity: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``(position, velocity, acceleration)`` for this cycle's streamed setpoint.

        The position is passed through (clamped to the joint range); the
        velocity and acceleration used for feed-forward are clipped to the
        limits so that a jump in the stream cannot command a huge feed-forward.
        """
        p = np.clip(np.asarray(setpoint, dtype=np.float64), -self.limit, self.limit)
        if velocity is None:
            velocity = np.zeros_like(p) if self.prev is None else (p - self.prev) / dt
        v = np.clip(velocity, -self.vmax, self.vmax)
        acc = np.clip((v - self.vel) / dt, -self.amax, self.amax)
        self.prev, self.vel = p, v
        return p, v, acc
