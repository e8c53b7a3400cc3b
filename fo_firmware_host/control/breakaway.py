"""Breakaway ramp: finds the force that unsticks a stalled joint at rest, per axis.

How it works
------------
A low-gain loop (classic CAN: kp 30 N/rad) stalls where ``kp e`` meets the sheath's
static friction, several counts short; its integrator, fed a one-count error, takes
100..500 ms to build the 1..3 N of breakaway, and on the way integrates the reading's
one-count flicker into late slips (stick-slip hunting). While the setpoint rests
(``|v_ref| < v_rest``) this state machine takes over the last counts:

- **averages**: the measured error low-passed over ``tau_avg`` (``e_avg``) and over
  ``tau_start`` (``e_slow``). The 10-bit reading is dithered by the encoder's noise, so
  its average resolves the true error below a count (the bench scores +-1 count of the
  true angle);
- **ramp** (``active``): starts once both averages are past ``e_start`` (hysteresis: it
  goes on while ``e_avg`` is past ``e_on``, and stops at once if the reading crosses the
  setpoint). After ``t_quiet`` without progress (a new low of ``|e|`` by ``progress``)
  and with the motor slower than ``v_move``, the push first tops the loop's own force
  (``core``, last cycle's PID output) up to ``start`` x the calibrated Coulomb force of
  the error's direction, then grows by ``rate`` x that force per second, up to ``cap`` x
  it. It stops growing while the joint moves, so the joint unsticks just above its
  breakaway rather than at a guessed multiple of it; it is released (decay
  ``tau_release``) once the error, extrapolated ``t_lead`` ahead at the sliding speed,
  is inside ``e_on`` (the command acts a few ms late on classic CAN);
- **hold**: at rest inside ``e_start`` with no ramp, the PID is given the averaged
  angle (``loop_angle``), so neither its P term nor its integrator (dead band one count)
  acts on the flicker: the joint stays where friction holds it.

Axes whose sample is invalid keep their push. Pure: no I/O, no clock (``dt`` comes in).
Units: rad, rad/s, N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import RAD_PER_COUNT, AxisCalibration

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class BreakawayConfig:
    """Parameters of :class:`BreakawayRamp` (forces relative to the calibrated Coulomb)."""

    e_on: float = 0.5 * RAD_PER_COUNT
    """Averaged error (rad) beyond which a resting axis counts as short of its setpoint."""
    e_start: float = 1.0 * RAD_PER_COUNT
    """Averaged error (rad) beyond which a resting axis starts a ramp (it goes on until
    the error is inside ``e_on``)."""
    tau_avg: float = 0.012
    """Time constant (s) of the error average."""
    tau_start: float = 0.04
    """Time constant (s) of the slower average a ramp's start also needs past ``e_start``
    (the fast one wanders by +-0.3 count on an axis at rest on a count's edge)."""
    rate: float = 50.0
    """Ramp rate, Coulomb forces per second."""
    start: float = 0.6
    """Level a ramp starts from (a fresh stall or a reversal), Coulomb forces."""
    cap: float = 2.0
    """Largest push, Coulomb forces."""
    progress: float = 0.5 * RAD_PER_COUNT
    """A new low of the measured |e| by this much (rad) counts as progress."""
    t_quiet: float = 0.006
    """No ramping this long (s) after progress."""
    tau_release: float = 0.006
    """Decay time constant (s) of the push once released."""
    v_move: float = 0.6
    """Motor speed (joint-referred rad/s) towards the setpoint above which the joint
    counts as sliding (the cable's stretch under the ramp alone is ~0.3 rad/s)."""
    t_lead: float = 0.008
    """The push is released once the error, extrapolated this far (s) at that speed,
    is inside ``e_on`` (the command acts a few ms late)."""
    v_rest: float = 0.001
    """Setpoint speed (rad/s) above which the axis is tracking, not resting."""


class BreakawayRamp:
    """The per-axis breakaway push (N), one :meth:`update` per cycle."""

    def __init__(self, n_axes: int, config: BreakawayConfig) -> None:
        self.config = config
        self.push = np.zeros(n_axes)
        self.e_avg = np.zeros(n_axes)
        self.e_slow = np.zeros(n_axes)
        self.active = np.zeros(n_axes, dtype=bool)
        self.hold = np.zeros(n_axes, dtype=bool)
        self._best = np.full(n_axes, np.inf)
        self._quiet = np.zeros(n_axes)
        self._started = False
        self._dt = -1.0  # the factors of this interval are computed at the first update
        self._k_avg = self._k_slow = self._keep = 0.0

    def reset(self) -> None:
        """Forget the state (a restart)."""
        n = self.push.shape[0]
        self.push = np.zeros(n)
        self.active = np.zeros(n, dtype=bool)
        self.hold = np.zeros(n, dtype=bool)
        self._best = np.full(n, np.inf)
        self._quiet = np.zeros(n)
        self._started = False

    @property
    def started(self) -> bool:
        """Whether the averages are running (the first update after a reset starts them)."""
        return self._started

    def interval(self, dt: float) -> tuple[float, float, float]:
        """The averages' and the release's factors for the interval ``dt`` (cached):
        ``(k_avg, k_slow, keep)``."""
        if dt != self._dt:
            c = self.config
            self._dt = dt
            self._k_avg = -math.expm1(-dt / c.tau_avg)
            self._k_slow = -math.expm1(-dt / c.tau_start)
            self._keep = math.exp(-dt / c.tau_release)
        return self._k_avg, self._k_slow, self._keep

    def update(self, error: FloatArray, velocity: FloatArray, core: FloatArray,
               setpoint_vel: FloatArray, frozen: BoolArray, cal: AxisCalibration,
               dt: float) -> FloatArray:
        """This cycle's push (N) for the measured ``error`` (rad), the axis' ``velocity``
        (rad/s, the filtered joint-referred motor speed) and ``core``, the loop's own
        force of the last cycle (N: PID without feed-forward); ``frozen`` axes (invalid
        sample) keep their push."""
        c = self.config
        self.interval(dt)
        if not self._started:
            self.e_avg = np.array(error, dtype=np.float64)
            self.e_slow = self.e_avg.copy()
            self._started = True
        else:
            self.e_avg = self.e_avg + self._k_avg * (error - self.e_avg)
            self.e_slow = self.e_slow + self._k_slow * (error - self.e_slow)
        ae = np.abs(error)
        rest = np.abs(setpoint_vel) < c.v_rest
        if not np.count_nonzero(rest):  # tracking (the common case): only the release
            self.active = self.hold = rest
            self._best = ae
            self._quiet = np.zeros(self.push.shape[0])
            return self._release(self.push, rest, frozen)
        ea = self.e_avg
        aea = np.abs(ea)
        sgn = np.sign(ea)
        towards = error * sgn  # > 0: the reading is short of the setpoint, on ea's side
        closing = velocity * sgn
        sliding = closing > c.v_move
        # hysteresis: a ramp starts when both averages are past e_start, goes on past e_on
        short = np.where(self.active, aea > c.e_on,
                         (aea > c.e_start) & (np.abs(self.e_slow) > c.e_start))
        need = (short & (towards > c.e_on) & rest
                & ~(sliding & (towards - c.t_lead * closing < c.e_on)))
        self.active = need
        self.hold = rest & ~need & (aea < c.e_start)
        progress = ae < self._best - c.progress
        self._best = np.where(need & ~progress, self._best, ae)
        self._quiet = np.where(progress | ~need, 0.0, self._quiet + dt)
        before = self.push
        if not np.count_nonzero(need):
            return self._release(before, need, frozen)
        fc = np.where(sgn > 0.0, cal.coulomb_pos_n, cal.coulomb_neg_n)
        p = self.push
        stalled = need & (self._quiet >= c.t_quiet) & (np.abs(velocity) < c.v_move)
        # a new stall, or a reversal: the push tops the loop's own force up to ``start``
        fresh = stalled & ((p + core) * sgn < c.start * fc)
        p = np.where(fresh, sgn * np.maximum(c.start * fc - core * sgn, 0.0), p)
        ramp = stalled & ~fresh
        p = np.where(ramp, sgn * np.minimum(np.abs(p) + c.rate * fc * dt, c.cap * fc), p)
        return self._release(before, need, frozen, p)

    def _release(self, before: FloatArray, need: BoolArray, frozen: BoolArray,
                 p: FloatArray | None = None) -> FloatArray:
        """The push ``p`` (default: as it was) decayed where it is not needed; frozen axes
        keep theirs from ``before`` this cycle."""
        p = before if p is None else p
        if p is before and not np.count_nonzero(p):
            return p  # nothing to release
        p = np.where(need, p, p * self._keep)
        if np.count_nonzero(frozen):
            p = np.where(frozen, before, p)
        self.push = p
        return p

    def loop_angle(self, angle: FloatArray, setpoint: FloatArray) -> FloatArray:
        """The angle the PID sees: the averaged one (``setpoint - e_avg``) where the axis
        rests inside the band, so neither P nor the integrator's dead band acts on the
        reading's one-count flicker; ``angle`` elsewhere."""
        return np.where(self.hold, setpoint - self.e_avg, angle)
