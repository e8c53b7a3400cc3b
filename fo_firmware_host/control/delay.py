"""Transport delay: the law's gains scheduled on the measured sample-to-command delay.

How it works. The serial law (kp 300, kd 4 on the joint-referred motor angle, the gap
take-up) is tuned at the lockstep delay (~0.27 ms from the sample to its command
landing). Every 0.5 ms more of it and the motor, free in the cable's backlash and
stiffly coupled (kp 300 on top of the cable's 150 N/rad) out of it, limit-cycles at
70..95 Hz on the tension envelope (docs/control.md, "Transport delay"). What keeps the
margin is lower gains as the delay grows, ``kd * (tau + h)`` constant (``h`` the fixed
lags the tuning already had), with ``kp``, ``ki`` and the gap take-up following so the
joint loop keeps its damping (kd cut alone overshoots a step by 23..60 %)::

    f   = min(1, (tuned_s + h) / (tau + h))
    kd' = kd f     kp' = kp f**kp_exp     ki' = ki f**ki_exp     k_gap' = k_gap f

The delay is measured, not configured: ``tau = sync_to_send + round_trip``. Per tick the
loop reports the time from the SYNC's arrival to its commands leaving (link clock: the
board's batching and the host's latency); once at start it times a parameter read
(the link both ways: the SYNC's trip up and the commands' trip down, which no tick can
see). A high envelope of the per-tick part (mean plus ``dev_k`` mean absolute
deviations, both exponential over ``window`` ticks) feeds the schedule, which changes
the gains (bumplessly, by the caller) only when ``f`` moved by more than ``step``.

Pure: no I/O, no clock; the times come in as arguments.
"""

from __future__ import annotations

from dataclasses import dataclass

from fo_firmware_host.control.pid import PIDGains


@dataclass(frozen=True)
class DelayConfig:
    """Where the base gains were tuned and how the schedule follows the delay."""

    tuned_s: float = 0.00027
    """Delay (s, as measured here) at which the base gains were tuned: lockstep emu://."""
    hold_s: float = 0.0003
    """Fixed lags already in the tuning (s): the held command, the current loop, the
    derivative filter."""
    kp_exp: float = 0.8
    """``kp`` follows ``f ** kp_exp``."""
    ki_exp: float = 0.15
    """``ki`` follows ``f ** ki_exp``."""
    window: int = 200
    """Ticks of the estimate's exponential memory."""
    dev_k: float = 3.0
    """Mean absolute deviations above the mean the estimate takes (a high envelope)."""
    step: float = 0.05
    """Change of ``f`` that re-schedules the gains (hysteresis)."""


def delay_factor(cfg: DelayConfig, delay_s: float) -> float:
    """The schedule's ``f`` for a sample-to-command delay (1 up to the tuned delay)."""
    return min(1.0, (cfg.tuned_s + cfg.hold_s) / (max(delay_s, 0.0) + cfg.hold_s))


def scheduled_gains(base: PIDGains, cfg: DelayConfig, f: float) -> PIDGains:
    """``base`` with the schedule's factor ``f`` applied (kd, kp, ki)."""
    if f >= 1.0:
        return base
    return base.with_(kd=base.kd * f, kp=base.kp * f**cfg.kp_exp, ki=base.ki * f**cfg.ki_exp)


class DelaySchedule:
    """Measured delay in, the schedule's new factor out when it moved (else None)."""

    def __init__(self, cfg: DelayConfig) -> None:
        self.cfg = cfg
        self.round_trip_s = 0.0
        """The link both ways (s), timed once by the caller."""
        self.mean: float | None = None
        self.dev = 0.0
        self.factor = 1.0
        """The factor of the gains in force."""

    @property
    def delay_s(self) -> float:
        """The delay estimate (s): round trip plus the high envelope of the per-tick part."""
        env = 0.0 if self.mean is None else self.mean + self.cfg.dev_k * self.dev
        return self.round_trip_s + env

    def observe(self, sync_to_send_s: float) -> float | None:
        """One tick's SYNC arrival -> commands sent (s); the new factor if it moved."""
        if self.mean is None:
            self.mean = sync_to_send_s
        else:
            a = 1.0 / self.cfg.window
            self.dev += a * (abs(sync_to_send_s - self.mean) - self.dev)
            self.mean += a * (sync_to_send_s - self.mean)
        # (delay_s, inline: a property is a Python call)
        f = delay_factor(self.cfg, self.round_trip_s + (self.mean + self.cfg.dev_k * self.dev))
        if abs(f - self.factor) <= self.cfg.step and not (f == 1.0 < self.factor):
            return None
        self.factor = f
        return f
