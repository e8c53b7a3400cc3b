"""PID over all axes at once (numpy arrays, one element per axis).

Law, per axis, at each sample k (e = r - y, ``dt`` the true interval since the last
sample: SYNC periods counted by the loop, never arrival times)::

    v_f  = a * v_f + (1 - a) * (y_k - y_{k-1}) / dt     a = exp(-dt / tf)
    u*   = kp' * e + I + kd' * (w * r_dot - v_f) + u_ff    (gains scheduled by dt, below)
    u    = clip(u*, lo, hi, u_prev -+ max_step)
    I   += ki * e * dt  [only where |e| > i_deadband, not frozen, and not (|e| > i_zone
                         while the axis closes the error faster than i_zone_speed)]
           + (1 - exp(-dt / tt)) * (u - u*)                  (back-calculation)

- **Variable dt** (docs/control.md, "Jitter"). Every term uses the true interval:
  the derivative filter is the exact discretisation of ``tf`` for that interval
  (the velocity is a difference over ``dt``), the integrator integrates ``dt``,
  the back-calculation relaxes by ``1 - exp(-dt/tt)`` (never more than the whole
  excess, however long the gap). Past ``full_rate_dt`` the gains are scheduled
  with ``f = full_rate_dt / dt``: ``kd' = kd f`` (its command is a force held
  until the next sample, and the impulse ``kd v dt`` it gives the motor's
  inertia must stay below what reverses it, ``kd dt / m < 2``: at 1 kHz the
  tuned kd is at ~1.9 of that), ``kp' = kp (1 + 2 f) / 3`` and ``ki' = ki f``
  (measured at half rate: docs/control.md, "Pacing").
- **Derivative on measurement**, first-order filtered (``tf``): a setpoint step
  never reaches the D term. The setpoint *velocity* ``r_dot`` (given by the
  trajectory generator, never differentiated here) enters with weight ``w``
  (``vel_weight``; 0 gives the plain derivative-on-measurement PID).
- **Anti-windup: back-calculation**, not conditional integration. The
  saturation that matters is applied to the *sum* of PID and feed-forward
  against per-cycle tension limits that move with the calibration; feeding
  the applied output back makes the integrator track whatever limit actually
  bit, with a tunable unwind time ``tt``, and leaves it untouched when no limit
  is hit. Conditional integration would freeze the integrator at whatever
  value it had when saturation began, which is wrong once the limit or the
  feed-forward changes. The integrator is also hard-clamped to ``[lo, hi]``.
  A small *conditional* part remains on purpose: no integration inside the
  error dead band ``i_deadband`` (sub-count errors cannot be measured, and
  integrating them against Coulomb friction is what makes a stick-slip limit
  cycle), and none on frozen axes (invalid sample).
- **Rate limit** (``max_step``, given per sample by the caller as a rate times
  the true ``dt``): the output moves at most that far from the last one; the
  back-calculation sees it like any other limit.
- **Bumpless**: while an axis is disabled its output is the manual value and
  the integrator is back-solved so that enabling continues from it; a gain
  change re-solves the integrator so the output does not jump.
- **Speed**: one 24-axis update of this numpy PID costs ~14 us (``python bench/control.py
  --pid-only``, 2026-12-23, load average ~7; a Python loop over floats: ~28 us). The
  whole law's common path runs compiled (``control.kernel``, the same bits), so this is
  its reference and the fallback (FO_NO_JIT=1, no gcc), kept readable as array
  expressions.

Pure: no I/O, no clock; time comes in as ``dt``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class PIDGains:
    """Gains per axis (arrays, or scalars broadcast to all axes). Effort unit: N."""

    kp: FloatArray | float
    """Proportional gain (N/rad)."""
    ki: FloatArray | float
    """Integral gain (N/(rad*s))."""
    kd: FloatArray | float
    """Derivative gain (N*s/rad)."""
    tf: FloatArray | float = 0.002
    """Derivative filter time constant (s)."""
    tt: FloatArray | float = 0.02
    """Back-calculation tracking time constant (s)."""
    vel_weight: FloatArray | float = 0.0
    """Weight of the setpoint velocity in the D term (0: pure derivative on measurement)."""
    i_deadband: FloatArray | float = 0.0
    """No integration while |error| <= this (rad)."""
    i_zone: FloatArray | float = np.inf
    """No integration while |error| > this (rad) and the axis closes it faster than
    ``i_zone_speed``: a step's transient is for the P and D terms (an integrator wound up
    by it would overshoot); an axis that stalls out there (friction) integrates."""
    i_zone_speed: FloatArray | float = 0.05
    """Rate (rad/s) of the D term's signal towards the setpoint above which an axis outside
    ``i_zone`` counts as closing the error on its own."""
    full_rate_dt: FloatArray | float = np.inf
    """Sample interval (s) up to which the gains act in full. Longer ones (``f = it / dt``
    < 1) schedule the gains: ``kd * f``, ``kp * (1 + 2 f) / 3``, ``ki * f``."""

    def broadcast(self, n: int) -> PIDGains:
        """The same gains as float arrays of length ``n``."""
        return PIDGains(
            **{
                k: np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()
                for k, v in self.__dict__.items()
            }
        )

    def with_(self, **changes: FloatArray | float) -> PIDGains:
        """A copy with some gains changed."""
        return replace(self, **changes)


class PID:
    """Vectorised PID with filtered derivative on measurement and back-calculation."""

    def __init__(self, gains: PIDGains, n_axes: int = 24) -> None:
        self.n = n_axes
        self.gains = gains.broadcast(n_axes)
        self._cache_flags()
        self.integral = np.zeros(n_axes)
        self.vel_f = np.zeros(n_axes)
        self.y_prev = np.zeros(n_axes)
        self.started = np.zeros(n_axes, dtype=bool)
        self.enabled = np.ones(n_axes, dtype=bool)
        self.manual = np.zeros(n_axes)
        self.saturated = np.zeros(n_axes, dtype=bool)
        self.output = np.zeros(n_axes)
        self._e = np.zeros(n_axes)
        self._rdot = np.zeros(n_axes)
        self._zeros = np.zeros(n_axes)
        self._all_started = False
        self._all_enabled = True
        self._dt = -1.0  # no interval yet: _a, _b are computed at the first update
        self._a = self._a_rate = self._b = self._zeros
        self._ki_dt: FloatArray = self._zeros

    # -- configuration ---------------------------------------------------------------

    def set_gains(self, gains: PIDGains) -> None:
        """Change gains bumplessly: the integrator absorbs the jump of the P and D terms."""
        new = gains.broadcast(self.n)
        old = self.gains
        before = old.kp * self._e + old.kd * (old.vel_weight * self._rdot - self.vel_f)
        after = new.kp * self._e + new.kd * (new.vel_weight * self._rdot - self.vel_f)
        self.integral = np.where(self.started, self.integral + before - after, self.integral)
        self.gains = new
        self._dt = -1.0  # the cached factors depend on tf, tt, ki
        self._cache_flags()

    def _cache_flags(self) -> None:
        """What the gains let :meth:`update` skip (the same bits: ``1.0 * x`` is ``x``)."""
        g = self.gains
        self._full_rate_dt_min = float(np.min(g.full_rate_dt))
        self._i_zone_on = bool(np.isfinite(g.i_zone).any())
        self._unit_weight = bool(np.all(g.vel_weight == 1.0))

    def set_enabled(self, enabled: BoolArray, manual: FloatArray | float = 0.0) -> None:
        """Enable/disable axes; disabled axes output ``manual`` and track it bumplessly."""
        self.enabled = np.asarray(enabled, dtype=bool).copy()
        self._all_enabled = bool(self.enabled.all())
        self.manual = np.broadcast_to(np.asarray(manual, dtype=np.float64), (self.n,)).copy()

    def reset(self, axes: BoolArray | None = None) -> None:
        """Forget the state (integrator, derivative filter) of some or all axes."""
        mask = np.ones(self.n, dtype=bool) if axes is None else np.asarray(axes, dtype=bool)
        self.integral[mask] = 0.0
        self.vel_f[mask] = 0.0
        self.started[mask] = False
        self._all_started = bool(self.started.all())

    # -- the law -----------------------------------------------------------------------

    def interval(self, dt: float) -> None:
        """The derivative filter's and the tracking's factors for the interval ``dt``
        (computed when it changes, cached)."""
        if dt != self._dt:
            g = self.gains
            a = np.exp(-dt / g.tf)
            factors = (a, (1.0 - a) / dt, 1.0 - np.exp(-dt / g.tt), np.asarray(g.ki * dt))
            if self._dt > 0.0:  # the same gains: in place (the compiled law holds the arrays;
                # the SYNC clock refines the period every 32 SYNCs, and a rebind costs ~300 us)
                for kept, value in zip((self._a, self._a_rate, self._b, self._ki_dt), factors,
                                       strict=True):
                    np.copyto(kept, value)
            else:
                self._a, self._a_rate, self._b, self._ki_dt = factors
            self._dt = dt

    def plain_step(self, dt: float) -> bool:
        """Whether a sample of interval ``dt`` takes the plain step: every axis started and
        enabled, unit velocity weight, gains not scheduled (what the compiled law
        computes: ``control.kernel``)."""
        return (self._all_started and self._all_enabled and self._unit_weight
                and dt <= self._full_rate_dt_min)

    def update(
        self,
        setpoint: FloatArray,
        measurement: FloatArray,
        dt: float,
        *,
        setpoint_vel: FloatArray | None = None,
        feedforward: FloatArray | None = None,
        lo: FloatArray | float = -np.inf,
        hi: FloatArray | float = np.inf,
        freeze: BoolArray | None = None,
        rate_source: FloatArray | None = None,
        max_step: FloatArray | float | None = None,
    ) -> FloatArray:
        """One sample for all axes; returns the saturated output (effort units).

        ``freeze`` marks axes whose measurement is not to be trusted this cycle
        (held sample): their integrator and derivative filter do not move.
        ``rate_source`` is the signal the D term differentiates when it is not
        ``measurement`` itself (e.g. the joint-referred motor angle, which
        resolves 20x finer than the joint encoder); same units (rad).
        ``max_step`` bounds ``|u - u_prev|`` for this sample (a rate limit times ``dt``).
        """
        g = self.gains
        y = measurement if rate_source is None else rate_source
        if not self._all_started:  # first sample: no derivative kick
            self.y_prev = np.where(self.started, self.y_prev, y)
            self.started[:] = True
            self._all_started = True
        self.interval(dt)
        a = self._a
        vel_f = a * self.vel_f + self._a_rate * (y - self.y_prev)
        frz = np.zeros(self.n, dtype=bool) if freeze is None else freeze
        frozen = bool(np.count_nonzero(frz))
        if frozen:
            vel_f = np.where(frz, self.vel_f, vel_f)
        self.vel_f = vel_f
        self.y_prev = y
        e = setpoint - measurement
        rdot = self._zeros if setpoint_vel is None else setpoint_vel
        kp, kd, ki_dt = g.kp, g.kd, self._ki_dt
        if dt > self._full_rate_dt_min:
            f = np.minimum(1.0, g.full_rate_dt / dt)
            kp, kd, ki_dt = kp * (1.0 + 2.0 * f) / 3.0, kd * f, (g.ki * f) * dt
        pd = kp * e + kd * ((rdot if self._unit_weight else g.vel_weight * rdot) - vel_f)
        if feedforward is not None:
            pd = pd + feedforward
        u_star = pd + self.integral
        u = np.minimum(np.maximum(u_star, lo), hi)
        if max_step is not None:
            u = np.minimum(np.maximum(u, self.output - max_step), self.output + max_step)
        if not self._all_enabled:
            u = np.where(self.enabled, u, self.manual)
        # integrator: conditional dead band and freeze, then back-calculation
        abs_e = np.abs(e)
        grow = abs_e > g.i_deadband
        if self._i_zone_on:  # far out and closing fast: the integrator waits
            grow &= ~((abs_e > g.i_zone) & (np.copysign(vel_f, e) > g.i_zone_speed))
        di = ki_dt * e * grow
        if frozen:
            di = np.where(frz, 0.0, di)
        integral = self.integral + di + self._b * (u - u_star)
        integral = np.minimum(np.maximum(integral, lo), hi)
        if not self._all_enabled:
            # disabled axes: back-solve so that enabling continues from the manual output
            integral = np.where(self.enabled, integral, self.manual - pd)
            self.saturated = self.enabled & (u != u_star)
        else:
            self.saturated = u != u_star
        self.integral = integral
        self.output = u
        self._e = e
        self._rdot = rdot
        return u
