"""Loop stiffness of a cable loop, measured with the joint pinned on a mechanical stop.

Two estimators: :func:`probe_fit` (the stiffness probe at the end of each stop
push: slow force ramps between two levels, fitted on the moving samples; it
also gives the gearbox friction) and :func:`stop_stiffness` (the force ramp as
the joint lands on the stop; older recordings without a probe). Both are in N
of differential cable tension per rad of joint-referred motor travel.
"""

from __future__ import annotations

import math

import numpy as np

from fo_firmware_host.calibration.fits.signals import (
    RAD_PER_COUNT,
    derivative,
    unwrap_counts,
    unwrap_motor,
)
from fo_firmware_host.calibration.record import Trace
from protocol import as5040


def stop_stiffness(
    trace: Trace,
    axis: int,
    newton_per_amp: float,
    nominal_counts_per_rad: float,
    force_range: tuple[float, float] = (2.0, 4.5),
    settle_s: float = 0.04,
) -> float:
    """Loop stiffness (N/rad) from the force ramp while the joint rests on a stop (NaN: none).

    On the stop the joint cannot move, so the push force grows with the
    joint-referred motor travel by ``K``. Both variables are noisy (current noise;
    the gearbox sticks and slips), so the slope is the reduced-major-axis one,
    ``std(F) / std(travel)``, which neither regression direction's attenuation
    biases. Only ``settle_s`` after the joint arrived (the impact is not static) and
    below ``2 T0`` (one cable slack halves the stiffness).
    """
    words = trace.words[:, axis]
    good = as5040.valid_of(words)
    if good.sum() < 20:
        return math.nan
    joint = unwrap_counts(as5040.counts_of(words[good])) * RAD_PER_COUNT
    motor = unwrap_motor(trace.motor_counts[good, axis]) / nominal_counts_per_rad
    force = trace.current_a[good, axis] * newton_per_amp
    j_s = np.sign(joint[-1] - joint[0]) or 1.0
    m_s = np.sign(motor[-1] - motor[0]) or 1.0
    f_s = np.sign(np.median(trace.command_a[:, axis])) or 1.0
    pj, pm, pf = j_s * (joint - joint[-1]), m_s * motor, f_s * force
    away = np.abs(pj) > 1.5 * RAD_PER_COUNT
    first = int(np.flatnonzero(away)[-1]) + 1 if away.any() else 0
    first += round(settle_s / max(trace.dt, 1e-6))
    sel = np.zeros(pj.size, dtype=bool)
    sel[first:] = True
    sel &= (pf > force_range[0]) & (pf < force_range[1])
    if sel.sum() < 15 or np.ptp(pf[sel]) < 0.3 * (force_range[1] - force_range[0]):
        return math.nan
    if np.corrcoef(pm[sel], pf[sel])[0, 1] <= 0.5:
        return math.nan
    return float(np.std(pf[sel]) / np.std(pm[sel]))


def probe_stiffness(
    trace: Trace,
    axis: int,
    newton_per_amp: float,
    nominal_counts_per_rad: float,
    probe_low_n: float,
    stop_compliance_rad_per_n: float = 0.0,
    tolerance_n: float = 0.03,
) -> float:
    """Loop stiffness (N/rad) from the stiffness probe on a stop (NaN: no probe in the trace)."""
    return probe_fit(
        trace,
        axis,
        newton_per_amp,
        nominal_counts_per_rad,
        probe_low_n,
        stop_compliance_rad_per_n,
        tolerance_n,
    )[0]


def probe_fit(
    trace: Trace,
    axis: int,
    newton_per_amp: float,
    nominal_counts_per_rad: float,
    probe_low_n: float,
    stop_compliance_rad_per_n: float = 0.0,
    tolerance_n: float = 0.03,
) -> tuple[float, float]:
    """(loop stiffness N/rad, gearbox friction N) from the probe on a stop (NaN, NaN: none).

    With the joint pinned on the stop, the push force is swept slowly between a low
    and a high level (both cables taut): whole up-and-down ramps, from the first to
    the last time the command sits at the low level after the stall. The motor side
    obeys ``F = K x + c + F_g sgn(v)`` while it moves (``x`` the joint-referred
    motor travel, ``F_g`` the gearbox's Coulomb friction); while it sticks, ``F``
    may lie anywhere in ``K x + c +- F_g``, so those samples are left out and the
    moving ones fitted by ordinary least squares (the motor encoder resolves
    0.04 N of stretch; the force noise is in the regressand, where it does not bias
    the slope; the selection is by the motor's motion and the command's timing,
    never by the noisy force). The stop itself yields a little
    (``stop_compliance_rad_per_n`` of joint angle per N of drum tension, in
    series with the cable): it is taken out. The ``sgn(v)`` coefficient is the
    gearbox friction ``F_g``, measured here with hundreds of moving samples (the
    sweeps' gap crossings are short, and the motor accelerates in them).
    """
    nan = (math.nan, math.nan)
    fc = np.abs(trace.command_a[:, axis]) * newton_per_amp
    at_low = np.flatnonzero(np.abs(fc - probe_low_n) <= tolerance_n)
    if at_low.size < 2:
        return nan
    # the probe starts from the stall force (the top of the trace's command)
    stalled = np.flatnonzero(fc[: at_low[-1]] >= float(np.max(fc)) - tolerance_n)
    if stalled.size == 0:
        return nan
    at_low = at_low[at_low > stalled[-1]]
    if at_low.size < 2 or at_low[-1] - at_low[0] < 20:
        return nan
    k0, k1 = int(at_low[0]), int(at_low[-1]) + 1
    words = trace.words[k0:k1, axis]
    good = as5040.valid_of(words)
    if good.mean() < 0.9:
        return nan
    pinned = unwrap_counts(as5040.counts_of(words[good]))
    if np.percentile(pinned, 99) - np.percentile(pinned, 1) > 2.0:
        return nan  # the joint left the stop (flicker of the chip is +-1 count)
    f_s = np.sign(np.median(trace.command_a[k0:k1, axis])) or 1.0
    m = unwrap_motor(trace.motor_counts[:, axis]) / nominal_counts_per_rad
    m_s = np.sign(np.corrcoef(m[k0:k1], fc[k0:k1])[0, 1]) or 1.0
    half = max(1, round(0.001 / max(trace.dt, 1e-6)))
    v = derivative(m_s * m, trace.dt, half)[k0:k1]
    x = m_s * (m[k0:k1] - m[k0])
    force = f_s * trace.current_a[k0:k1, axis] * newton_per_amp
    moving = np.abs(v) > 0.5 / (nominal_counts_per_rad * 2 * half * trace.dt)
    if moving.sum() < 20 or np.ptp(x[moving]) <= 0:
        return nan
    if np.corrcoef(x[moving], force[moving])[0, 1] < 0.9:
        return nan
    a = np.column_stack([x, np.ones_like(x), np.sign(v)])[moving]
    coef, *_ = np.linalg.lstsq(a, force[moving], rcond=None)
    k, friction = float(coef[0]), float(coef[2])
    if not k > 0 or k * stop_compliance_rad_per_n >= 0.5:
        return nan
    return k / (1.0 - k * stop_compliance_rad_per_n), friction
