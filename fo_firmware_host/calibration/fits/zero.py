"""Step "zero": the joint's zero offset, from the flat jig or from the two mechanical stops.

The zero offset is the raw AS5040 angle (fractional counts, 0 <= x < 1024) at
joint angle 0; count ``c`` stands for raw angle ``c + 0.5`` (the chip
truncates). From the stops it is the circular midpoint of the two resting
readings, and the pushes also give the direction, the loop stiffness (the
probe, :mod:`.stiffness`) and the sliding force that sizes the sweeps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.fits.encoder import Words, decode_words
from fo_firmware_host.calibration.fits.failures import (
    EncoderFault,
    FitError,
    MagnetMissing,
    NoMotion,
    NotEnoughData,
    StopNotFound,
)
from fo_firmware_host.calibration.fits.signals import (
    COUNTS,
    COUNTS_PER_RAD,
    IntArray,
    circular_mean_std,
    derivative,
    unwrap_counts,
    unwrap_motor,
    wrap_counts,
)
from fo_firmware_host.calibration.fits.stiffness import probe_fit, stop_stiffness
from fo_firmware_host.calibration.record import Trace


@dataclass(frozen=True)
class ZeroFit:
    """A zero offset: raw counts at joint angle 0 (fractional, 0 <= x < 1024)."""

    axis: int
    method: str
    """"jig" or "stops"."""
    offset_counts: float
    noise_counts: float
    n: int
    direction: int = 0
    """+1/-1 from the stops (0: the jig gives no direction)."""
    span_error_counts: float = 0.0
    """Stops: measured stop-to-stop span minus the expected one (counts)."""
    stiffness_n_per_rad: float = math.nan
    """Stops: loop stiffness from the probe on the stops (N/rad; NaN: none)."""
    slide_force_n: float = math.nan
    """Stops: median push force while the joint slid towards the stops (N; NaN: none):
    sheath + gearbox friction at the push speed, which sizes the sweeps."""
    gear_friction_n: float = math.nan
    """Stops: the gearbox's Coulomb friction from the probe (N; NaN: none)."""


def _valid_counts(d: Words, axis: int, min_valid: float = 0.8) -> IntArray | FitError:
    good = d.valid[:, axis]
    if d.counts.shape[0] == 0:
        return NotEnoughData(axis, "no samples")
    if np.mean(good) < min_valid:
        bad_field = np.mean(d.cof[:, axis] | (d.mag_inc[:, axis] & d.mag_dec[:, axis]))
        if bad_field > 0.5:
            return MagnetMissing(axis, f"{1 - np.mean(good):.0%} of words invalid (no field)")
        return EncoderFault(axis, f"{1 - np.mean(good):.0%} of words invalid")
    return np.asarray(d.counts[good, axis], dtype=np.int64)


def fit_zero_jig(
    words: NDArray[np.integer], max_noise_counts: float = 1.5
) -> list[ZeroFit | FitError]:
    """Zero of every axis from words (n, n_axes) read with the FO on the flat jig."""
    d = decode_words(np.atleast_2d(words))
    out: list[ZeroFit | FitError] = []
    for a in range(d.counts.shape[1]):
        counts = _valid_counts(d, a)
        if isinstance(counts, FitError):
            out.append(counts)
            continue
        mean, noise = circular_mean_std(counts)
        if noise > max_noise_counts:
            out.append(NoMotion(a, f"joint not at rest on the jig ({noise:.2f} counts rms)"))
            continue
        out.append(ZeroFit(a, "jig", (mean + 0.5) % COUNTS, noise, int(counts.size)))
    return out


def _settled_counts(d: Words, axis: int, window: int) -> tuple[float, float, int] | FitError:
    """Circular mean/std of the last ``window`` valid counts of a push."""
    counts = _valid_counts(d, axis)
    if isinstance(counts, FitError):
        return counts
    tail = counts[-window:]
    if tail.size < max(5, window // 4):
        return NotEnoughData(axis, "too few samples at the end of the push")
    mean, std = circular_mean_std(tail)
    return mean, std, int(tail.size)


def fit_zero_stops(
    push_pos: Trace,
    push_neg: Trace,
    axis: int,
    stop_angle_rad: float = 0.436,
    window: int = 50,
    span_tolerance: float = 0.1,
    newton_per_amp: float = 19.0,
    nominal_counts_per_rad: float = 3716.0,
    probe_low_n: float = math.nan,
    stop_compliance_rad_per_n: float = 0.0,
) -> ZeroFit | FitError:
    """Zero and direction from pushes against the + and - stops (known at +-stop_angle).

    Zero is the circular midpoint of the two resting readings; the direction is the
    sign of (+ stop reading - - stop reading), i.e. which way the counts go when the
    joint is pushed towards +; the span must match ``2 stop_angle`` within
    ``span_tolerance`` (relative), else the joint stalled short of a stop.
    """
    ends = []
    slides: list[float] = []
    for trace in (push_pos, push_neg):
        d = decode_words(trace.words)
        settled = _settled_counts(d, axis, window)
        if isinstance(settled, FitError):
            return settled
        mean, std, _ = settled
        if std > 1.5:
            return StopNotFound(axis, f"joint still moving at the end of a push ({std:.1f} counts)")
        mc = unwrap_motor(trace.motor_counts[:, axis])
        if (
            mc.size > 1
            and np.ptp(mc) == 0
            and np.ptp(unwrap_counts(d.counts[d.valid[:, axis], axis])) <= 2
        ):
            return NoMotion(
                axis, "neither the motor nor the joint moved when pushed (stuck motor?)"
            )
        ends.append((mean, std))
        slides.append(_slide_force(trace, d, axis, newton_per_amp))
    (m_pos, s_pos), (m_neg, s_neg) = ends
    span = float(wrap_counts(m_pos - m_neg))
    expected = 2.0 * stop_angle_rad * COUNTS_PER_RAD
    if abs(abs(span) - expected) > span_tolerance * expected:
        return StopNotFound(
            axis,
            f"stop-to-stop span {abs(span):.1f} counts, expected {expected:.1f} (stalled short?)",
        )
    direction = 1 if span > 0 else -1
    offset = (m_neg + 0.5 + 0.5 * span) % COUNTS
    probes = [
        probe_fit(
            t, axis, newton_per_amp, nominal_counts_per_rad, probe_low_n, stop_compliance_rad_per_n
        )
        if math.isfinite(probe_low_n)
        else (math.nan, math.nan)
        for t in (push_pos, push_neg)
    ]
    stiff = [k for k, _ in probes]
    gear = [g for _, g in probes if math.isfinite(g)]
    finite = [k for k in stiff if math.isfinite(k)]
    if not finite:  # no probe (older recordings): the ramp onto the stops
        stiff = [
            stop_stiffness(t, axis, newton_per_amp, nominal_counts_per_rad)
            for t in (push_pos, push_neg)
        ]
        finite = [k for k in stiff if math.isfinite(k)]
    return ZeroFit(
        axis,
        "stops",
        float(offset),
        float(math.hypot(s_pos, s_neg) / 2.0),
        2 * window,
        direction=direction,
        span_error_counts=abs(span) - expected,
        stiffness_n_per_rad=float(np.mean(finite)) if finite else math.nan,
        slide_force_n=float(np.nanmean(slides)) if np.isfinite(slides).any() else math.nan,
        gear_friction_n=float(np.mean(gear)) if gear else math.nan,
    )


def _slide_force(trace: Trace, d: Words, axis: int, newton_per_amp: float) -> float:
    """Median |force| while the joint slides at more than half its top speed (NaN: never)."""
    good = d.valid[:, axis]
    if good.sum() < 20:
        return math.nan
    idx = np.flatnonzero(good)
    joint = np.interp(np.arange(trace.n_samples), idx, unwrap_counts(d.counts[good, axis]))
    v = np.abs(derivative(joint, trace.dt, max(1, round(0.01 / max(trace.dt, 1e-6)))))
    top = float(np.percentile(v, 90))
    sel = good & (v > 0.5 * top)
    if top <= 0 or sel.sum() < 10:
        return math.nan
    return float(np.median(np.abs(trace.current_a[sel, axis]))) * newton_per_amp
