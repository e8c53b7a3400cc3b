"""Pure fits of recorded calibration samples: arrays in, frozen results (or named errors) out.

Nothing here raises on bad data: a fit returns a result with its quality figures,
or a :class:`FitError` value naming what went wrong (``NoMotion``,
``MagnetMissing``, ``StopNotFound``, ``InconsistentSweeps``, ...), so one faulty
axis never stops the others. Units: joint angles in rad, AS5040 angles in counts
(0..1023, fractional allowed), tension in N of differential cable tension (the
measured motor current times the nominal N/A), motor angles in motor encoder
counts.

Conventions (the same as ``control/axis_model``): the AS5040 truncates, so count
``c`` stands for raw angle ``c + 0.5``; the zero offset is the raw angle at joint
angle 0; ``direction`` maps counts to joint angle; positive current pulls the
joint towards +angle (the wiring convention every fit relies on: a motor wired
the other way shows as a joint that moves against the push).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.record import Trace
from protocol import as5040

COUNTS = 1024
RAD_PER_COUNT = 2.0 * math.pi / COUNTS
COUNTS_PER_RAD = COUNTS / (2.0 * math.pi)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


# ----------------------------------------------------------------------------- errors
@dataclass(frozen=True)
class FitError:
    """A fit that could not give a result: the axis and one line of why."""

    axis: int
    detail: str

    @property
    def kind(self) -> str:
        """The error's name (``"NoMotion"``, ...)."""
        return type(self).__name__

    def __str__(self) -> str:
        return f"axis {self.axis}: {self.kind}: {self.detail}"


@dataclass(frozen=True)
class NoMotion(FitError):
    """The axis did not move when driven (stuck motor, broken cable, no power)."""


@dataclass(frozen=True)
class MagnetMissing(FitError):
    """The AS5040 sees no usable field (COF, or MagINC and MagDEC together)."""


@dataclass(frozen=True)
class EncoderFault(FitError):
    """The AS5040 words are unusable for another reason (parity, OCF, noise)."""


@dataclass(frozen=True)
class StopNotFound(FitError):
    """A push did not end on a mechanical stop where one should be."""


@dataclass(frozen=True)
class InconsistentSweeps(FitError):
    """Repeated measurements disagree more than the fit can trust."""


@dataclass(frozen=True)
class InconsistentDirection(FitError):
    """The two pushes, or two steps, disagree on the direction."""


@dataclass(frozen=True)
class SwappedEncoder(FitError):
    """Driving this axis moved another axis' encoder (wiring swapped)."""

    moved_axis: int = -1


@dataclass(frozen=True)
class NotEnoughData(FitError):
    """Too few (valid) samples to fit."""


# ----------------------------------------------------------------------------- words
@dataclass(frozen=True, eq=False)
class Words:
    """Decoded AS5040 words, arrays shaped like the input."""

    counts: IntArray
    valid: BoolArray
    parity_ok: BoolArray
    ocf: BoolArray
    cof: BoolArray
    lin: BoolArray
    mag_inc: BoolArray
    mag_dec: BoolArray


def decode_words(words: NDArray[np.integer]) -> Words:
    """Decode raw words with ``protocol.as5040.decode`` (once per distinct word)."""
    arr = np.asarray(words).astype(np.int64) & 0xFFFF
    uniq, inverse = np.unique(arr, return_inverse=True)
    samples = [as5040.decode(int(w)) for w in uniq]
    inv = inverse.reshape(arr.shape)

    def col(values: list[int] | list[bool], dtype: type) -> NDArray[np.generic]:
        return np.asarray(values, dtype=dtype)[inv]

    return Words(
        counts=col([s.counts for s in samples], np.int64).astype(np.int64),
        valid=col([s.valid for s in samples], np.bool_).astype(np.bool_),
        parity_ok=col([s.parity_ok for s in samples], np.bool_).astype(np.bool_),
        ocf=col([s.ocf for s in samples], np.bool_).astype(np.bool_),
        cof=col([s.cof for s in samples], np.bool_).astype(np.bool_),
        lin=col([s.lin for s in samples], np.bool_).astype(np.bool_),
        mag_inc=col([s.mag_inc for s in samples], np.bool_).astype(np.bool_),
        mag_dec=col([s.mag_dec for s in samples], np.bool_).astype(np.bool_),
    )


# ----------------------------------------------------------------------------- circular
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


# ----------------------------------------------------------------------------- check
@dataclass(frozen=True)
class EncoderLimits:
    """Pass/fail thresholds of the encoder check."""

    max_parity_rate: float = 0.01
    max_invalid_rate: float = 0.02
    max_lin_rate: float = 0.5
    max_noise_counts: float = 1.5
    min_samples: int = 20


@dataclass(frozen=True)
class EncoderCheck:
    """One axis' burst of AS5040 words at rest, judged (``error`` None = pass)."""

    axis: int
    n: int
    parity_error_rate: float
    ocf_missing_rate: float
    cof_rate: float
    lin_rate: float
    mag_inc_rate: float
    mag_dec_rate: float
    field_out_of_range_rate: float
    invalid_rate: float
    mean_counts: float
    noise_counts: float
    error: FitError | None

    @property
    def passed(self) -> bool:
        """True when the encoder can be trusted."""
        return self.error is None

    @property
    def reason(self) -> str:
        """'ok' or the error's one line."""
        return "ok" if self.error is None else f"{self.error.kind}: {self.error.detail}"


def fit_encoder_check(
    words: NDArray[np.integer], limits: EncoderLimits | None = None
) -> list[EncoderCheck]:
    """Judge a burst of words (n, n_axes) taken at rest: one EncoderCheck per axis."""
    lim = limits or EncoderLimits()
    d = decode_words(np.atleast_2d(words))
    n = d.counts.shape[0]
    out = []
    for a in range(d.counts.shape[1]):

        def rate(m, a=a):
            return float(np.mean(m[:, a])) if n else 0.0

        field_bad = d.mag_inc[:, a] & d.mag_dec[:, a]
        good = d.valid[:, a]
        mean, noise = (math.nan, math.nan)
        if good.any():
            mean, noise = circular_mean_std(d.counts[good, a])
        figures = dict(
            parity_error_rate=rate(~d.parity_ok),
            ocf_missing_rate=rate(~d.ocf),
            cof_rate=rate(d.cof),
            lin_rate=rate(d.lin),
            mag_inc_rate=rate(d.mag_inc),
            mag_dec_rate=rate(d.mag_dec),
            field_out_of_range_rate=float(np.mean(field_bad)) if n else 0.0,
            invalid_rate=1.0 - float(np.mean(good)) if n else 1.0,
        )
        error: FitError | None = None
        if n < lim.min_samples:
            error = NotEnoughData(a, f"{n} samples, need {lim.min_samples}")
        elif figures["cof_rate"] > 0.5 or figures["field_out_of_range_rate"] > 0.5:
            error = MagnetMissing(
                a,
                f"field out of range in {figures['field_out_of_range_rate']:.0%} of samples, "
                f"COF in {figures['cof_rate']:.0%}",
            )
        elif figures["parity_error_rate"] > lim.max_parity_rate:
            error = EncoderFault(a, f"parity errors in {figures['parity_error_rate']:.1%}")
        elif figures["ocf_missing_rate"] > lim.max_invalid_rate:
            error = EncoderFault(a, f"OCF=0 in {figures['ocf_missing_rate']:.1%}")
        elif figures["invalid_rate"] > lim.max_invalid_rate:
            error = EncoderFault(a, f"invalid words in {figures['invalid_rate']:.1%}")
        elif figures["lin_rate"] > lim.max_lin_rate:
            error = MagnetMissing(
                a, f"field at the edge of range (LIN) in {figures['lin_rate']:.0%}"
            )
        elif noise > lim.max_noise_counts:
            error = EncoderFault(a, f"noise {noise:.2f} counts rms at rest")
        out.append(EncoderCheck(a, n, **figures, mean_counts=mean, noise_counts=noise, error=error))
    return out


# ----------------------------------------------------------------------------- zero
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
    d = decode_words(trace.words)
    good = d.valid[:, axis]
    if good.sum() < 20:
        return math.nan
    joint = unwrap_counts(d.counts[good, axis]) * RAD_PER_COUNT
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
    d = decode_words(trace.words[k0:k1])
    good = d.valid[:, axis]
    if good.mean() < 0.9:
        return nan
    pinned = unwrap_counts(d.counts[good, axis])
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


# ----------------------------------------------------------------------------- direction
@dataclass(frozen=True)
class DirectionFit:
    """Signs from a small push each way: encoder direction and motor-vs-joint sign."""

    axis: int
    direction: int
    """+1/-1: sign from AS5040 counts to joint angle (joint + = where + current pulls)."""
    motor_sign: int
    """+1/-1: sign from motor counts to joint angle."""
    joint_moved_counts: tuple[float, float]
    """AS5040 motion during the + and the - push (counts, signed)."""
    motor_moved_counts: tuple[float, float]
    """Motor encoder motion during the + and the - push (counts, signed)."""
    motor_counts_per_rad: float
    """Rough |motor counts / joint rad| from the pushes (the cable fit refines it)."""
    crosstalk_counts: float
    """Largest motion seen on any other axis' encoder (counts)."""


def _moved(trace: Trace, d: Words, axis: int) -> tuple[float, float, bool]:
    """(joint counts moved, motor counts moved, joint valid) over a push, signed."""
    good = d.valid[:, axis]
    joint = 0.0
    if good.sum() >= 2:
        c = unwrap_counts(d.counts[good, axis])
        joint = float(np.median(c[-10:]) - np.median(c[:10]))
    # the motor's largest excursion, not its end: once a push ends, the cable's windup
    # springs the unpowered motor back (by more than the push moved it, on a stiff
    # high-friction axis), which would read as motion the wrong way
    mc = unwrap_motor(trace.motor_counts[:, axis])
    travel = mc - mc[0] if mc.size else np.zeros(1)
    motor = float(travel[int(np.argmax(np.abs(travel)))])
    return joint, motor, bool(good.mean() > 0.8) if good.size else False


def fit_direction(
    push_pos: Trace,
    push_neg: Trace,
    axis: int,
    min_joint_counts: float = 3.0,
    min_motor_counts: float = 20.0,
) -> DirectionFit | FitError:
    """Direction and motor sign from a + push then a - push of ``axis``.

    Every undriven axis' encoder is watched (a column with no command in the
    trace): if one of them moves more than the driven axis' own, the encoders are
    swapped (``SwappedEncoder``).
    """
    joints, motors, cross = [], [], []
    for trace in (push_pos, push_neg):
        d = decode_words(trace.words)
        j, m, ok = _moved(trace, d, axis)
        if not ok:
            return MagnetMissing(axis, "invalid AS5040 words during the push")
        joints.append(j)
        motors.append(m)
        others = []
        driven = np.any(trace.command_a != 0.0, axis=0)  # driven axes move on their own
        for k in range(trace.n_axes):
            if k == axis or driven[k]:
                continue
            jk, _, okk = _moved(trace, d, k)
            others.append((abs(jk) if okk else 0.0, k))
        cross.append(max(others) if others else (0.0, -1))
    big_cross = max(cross)
    if big_cross[0] >= min_joint_counts and big_cross[0] > max(abs(j) for j in joints):
        return SwappedEncoder(
            axis,
            f"driving it moved axis {big_cross[1]}'s encoder by {big_cross[0]:.0f} counts",
            moved_axis=big_cross[1],
        )
    if max(abs(m) for m in motors) < min_motor_counts:
        return NoMotion(axis, "motor encoder did not move at the push current (stuck motor?)")
    if max(abs(j) for j in joints) < min_joint_counts:
        return NoMotion(axis, "motor turned but the joint did not move (cable or joint jammed)")
    # the joint may sit on a stop for one of the pushes: use the push that moved most
    use = 0 if abs(joints[0]) >= abs(joints[1]) else 1
    push_sign = 1 if use == 0 else -1
    direction = int(np.sign(joints[use]) * push_sign)
    motor_sign = int(np.sign(motors[use]) * push_sign)
    other = 1 - use
    if abs(joints[other]) >= min_joint_counts and np.sign(joints[other]) == np.sign(joints[use]):
        return InconsistentDirection(axis, "the + and - pushes moved the joint the same way")
    if abs(joints[use]) < min_joint_counts or motor_sign == 0:
        return NoMotion(axis, "too little motion to tell the direction")
    ratio = abs(motors[use]) / (abs(joints[use]) * RAD_PER_COUNT)
    return DirectionFit(
        axis,
        direction,
        motor_sign,
        (joints[0], joints[1]),
        (motors[0], motors[1]),
        float(ratio),
        float(big_cross[0]),
    )


# ----------------------------------------------------------------------------- cable
@dataclass(frozen=True)
class CableFit:
    """Backlash, stiffness, friction of one cable loop from slow reversal sweeps.

    Tensions are differential cable tension (N) from the measured current times
    ``newton_per_amp``; the gearbox's own Coulomb friction (``drive_friction_n``,
    found while the motor crosses the backlash gap with no cable load) is taken
    out, so ``coulomb_*`` and ``breakaway_*`` are the cable/sheath's.
    """

    axis: int
    motor_counts_per_rad: float
    """|motor counts per joint rad| (the loaded-cable slope)."""
    motor_zero_counts: float
    """Motor count at joint angle 0 with the loop centred in its backlash."""
    backlash_rad: float
    backlash_spread_rad: float
    stiffness_n_per_rad: float
    """Loop stiffness once the backlash is taken up (N of tension per rad of deflection)."""
    coulomb_pos_n: float
    coulomb_neg_n: float
    coulomb_spread_n: float
    breakaway_pos_n: float
    breakaway_neg_n: float
    breakaway_spread_n: float
    viscous_pos_n_s_per_rad: float
    viscous_neg_n_s_per_rad: float
    drive_friction_n: float
    reversals: int
    residual_rad: float
    """RMS residual of the loaded-cable model (rad of joint angle)."""


@dataclass(frozen=True)
class CableLimits:
    """Acceptance of a cable fit."""

    max_backlash_spread: float = 0.35
    """Relative spread of the per-reversal backlash (above: InconsistentSweeps)."""
    max_coulomb_spread: float = 0.3
    """Relative spread of the per-sweep Coulomb estimates."""
    ratio_tolerance: float = 0.25
    """Allowed relative deviation of the motor/joint ratio from nominal."""
    min_reversals: int = 2


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of ``mask``."""
    m = np.concatenate(([False], mask, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _held_sign(v: FloatArray, threshold: float) -> FloatArray:
    """sign(v) where |v| > threshold, the last such sign carried through slower spells."""
    sign = np.sign(v) * (np.abs(v) > threshold)
    idx = np.where(sign != 0, np.arange(sign.size), 0)
    np.maximum.accumulate(idx, out=idx)
    return np.asarray(sign[idx])


def _lstsq(x: FloatArray, y: FloatArray) -> FloatArray:
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return np.asarray(coef)


def fit_cable(
    trace: Trace,
    axis: int,
    zero_counts: float,
    direction: int,
    motor_sign: int,
    newton_per_amp: float,
    nominal_counts_per_rad: float,
    stiffness_n_per_rad: float = math.nan,
    limits: CableLimits | None = None,
    drive_friction_n: float = math.nan,
) -> CableFit | FitError:
    """Fit backlash, stiffness and friction from motor-servoed reversal sweeps of ``axis``.

    Each reversal: while the joint rests (static friction holds it) the motor
    crosses the gap; the motor-side force vs joint-referred motor travel is a dead
    zone whose width is the backlash and whose flanks are the loop stiffness
    (``_dead_zone``; motor encoder only: 20x finer than the joint's, and the joint
    encoder's flicker never enters). Inside the gap only the gearbox friction is
    felt (``drive_friction_n``; removed from every tension below). Then over the
    loaded samples ``motor = m0 + R (q + s b/2 + T/K)`` gives the ratio ``R`` and the
    centre ``m0``; the sliding phases give ``|T| = Fc + b_v |v|`` per direction, and
    the peak tension before each breakaway the static friction.

    ``stiffness_n_per_rad`` and ``drive_friction_n`` (the stiffness probe's, from the
    zero step) replace the sweeps' own estimates when given: the hysteresis of a
    sweep is the backlash plus the windup ``(T_up - T_down)/K``, so an error ``dK``
    or ``dF_g`` moves the backlash by ``~2 T dK/K^2`` or ``2 dF_g/K``, which for a
    0.5 deg gap is several % per % of ``K`` or per 0.01 N of ``F_g``; the gap
    crossings (a few dozen samples of an accelerating motor) read ``F_g`` up to
    0.07 N high, the probe within 0.02 N.
    """
    lim = limits or CableLimits()
    dt = trace.dt
    d = decode_words(trace.words)
    good = d.valid[:, axis]
    if trace.n_samples < 200 or dt <= 0:
        return NotEnoughData(axis, f"{trace.n_samples} samples")
    if good.mean() < 0.95:
        return MagnetMissing(axis, f"{1 - good.mean():.0%} invalid AS5040 words during the sweeps")
    idx = np.arange(trace.n_samples)
    counts = np.interp(idx, idx[good], unwrap_counts(d.counts[good, axis]))
    q = joint_angle(counts, zero_counts, direction)
    mc = unwrap_motor(trace.motor_counts[:, axis]) * motor_sign
    pm = mc / nominal_counts_per_rad
    force = trace.current_a[:, axis] * newton_per_amp * motor_sign
    if np.ptp(pm) < 0.05:
        return NoMotion(axis, "motor did not move during the sweeps")
    if np.ptp(q) < 0.05:
        return NoMotion(axis, f"joint swept only {np.ptp(q):.3f} rad")
    win = max(3, round(0.01 / dt))
    vm = derivative(pm, dt, win)
    derivative(q, dt, 2 * win)
    v_move = 0.2 * float(np.percentile(np.abs(vm), 90))

    # loaded cable, bearing on side s = sign(T):  motor = m0 + R q + s R b/2 + (R/K) T.
    # K comes from the stops when known (the sweeps' short ramps hold little of it);
    # the gearbox friction is measured in the gap (motor moving, cable slack) and
    # removed from T, then the fit is repeated.
    known_k = math.isfinite(stiffness_n_per_rad) and stiffness_n_per_rad > 0
    known_f = math.isfinite(drive_friction_n)
    drive_friction = drive_friction_n if known_f else 0.0
    scale = float(np.percentile(np.abs(smooth(force, 2 * win)), 90))
    coef = np.zeros(4)
    loaded = np.zeros(trace.n_samples, dtype=bool)
    for _ in range(2):
        tension = force - drive_friction * np.tanh(vm / max(v_move, 1e-6))
        t_s = smooth(tension, 2 * win)
        loaded = np.abs(t_s) > 0.35 * scale
        s = np.sign(t_s)
        if loaded.sum() < 50:
            return NotEnoughData(axis, "too few loaded-cable samples")
        ones = np.ones(int(loaded.sum()))
        if known_k:
            c_k = nominal_counts_per_rad / stiffness_n_per_rad
            x = np.column_stack([ones, q[loaded], s[loaded]])
            coef = np.append(_lstsq(x, (mc - c_k * t_s)[loaded]), c_k)
        else:
            x = np.column_stack([ones, q[loaded], s[loaded], t_s[loaded]])
            coef = _lstsq(x, mc[loaded])
        m0, ratio, half_b, comp = coef
        if ratio <= 0:
            return InconsistentSweeps(axis, "motor and joint moved against each other")
        defl = (mc - m0 - ratio * q) / ratio
        gap = (np.abs(defl) < 0.6 * abs(half_b / ratio)) & (np.abs(vm) > v_move) & ~loaded
        if not known_f and gap.sum() >= 10:
            drive_friction = float(np.median(force[gap] * np.sign(vm[gap])))
    m0, ratio, half_b, comp = coef
    backlash = float(2.0 * half_b / ratio)
    stiffness = float(ratio / comp) if comp > 0 else math.inf
    tension = force - drive_friction * np.tanh(vm / max(v_move, 1e-6))
    t_s = smooth(tension, 2 * win)
    s = np.sign(t_s)
    model = m0 + ratio * q + half_b * s + comp * t_s
    resid = float(np.sqrt(np.mean(((mc - model)[loaded] / ratio) ** 2)))
    offsets: list[tuple[float, float]] = []
    for a, b in _runs(loaded):
        if b - a >= 20:
            off = float(np.mean(mc[a:b] - m0 - ratio * q[a:b] - comp * t_s[a:b]) / ratio)
            offsets.append((float(np.sign(np.median(s[a:b]))), off))
    per_rev = [abs(o2 - o1) for (s1, o1), (s2, o2) in itertools.pairwise(offsets) if s1 != s2]
    if len(per_rev) < lim.min_reversals:
        return NotEnoughData(axis, f"{len(per_rev)} reversals seen, need {lim.min_reversals}")
    b_spread = float(np.std(per_rev))
    if backlash < 0 or b_spread > lim.max_backlash_spread * backlash + 0.1 * RAD_PER_COUNT:
        return InconsistentSweeps(
            axis,
            f"backlash per reversal spreads {math.degrees(b_spread):.2f} deg "
            f"around {math.degrees(backlash):.2f} deg",
        )
    if abs(ratio / nominal_counts_per_rad - 1.0) > lim.ratio_tolerance:
        return InconsistentSweeps(
            axis, f"motor/joint ratio {ratio:.0f} counts/rad, nominal {nominal_counts_per_rad:.0f}"
        )
    windows: list[tuple[int, int, int]] = []  # (start, breakaway, side) for the peaks
    for a, b in _runs(loaded):
        side = int(np.sign(np.median(s[a:b])))
        went = np.flatnonzero(side * (q[a:b] - q[a]) > 2.5 * RAD_PER_COUNT)
        if went.size and went[0] >= 2:
            go = a + int(went[0])
            windows.append((a, a + int(np.argmax(side * force[a:go])) + 1, side))

    # friction: sliding phases (joint moving with the motor, cable bearing that way)
    vj_slow = derivative(q, dt, 4 * win)  # through stick-slip
    sliding = (
        loaded
        & (np.abs(vm) > v_move)
        & (np.abs(vj_slow) > 0.5 * np.abs(vm))
        & (np.sign(vj_slow) == s)
    )
    phases: dict[int, list[tuple[float, float]]] = {1: [], -1: []}
    for a, b in _runs(sliding):
        if b - a < 3 * win:
            continue
        a2 = a + (b - a) // 4  # skip the slip after breakaway
        side = int(np.sign(np.median(s[a2:b])))
        phases[side].append(
            (float(np.mean(np.abs(vj_slow[a2:b]))), float(np.mean(np.abs(tension[a2:b]))))
        )
    fc: dict[int, float] = {}
    visc: dict[int, float] = {}
    spreads: list[float] = []
    for side, pts in phases.items():
        if not pts:
            return NotEnoughData(axis, f"no sliding phase towards {'+' if side > 0 else '-'}")
        v = np.array([p[0] for p in pts])
        f = np.array([p[1] for p in pts])
        slope, icpt = np.polyfit(v, f, 1) if np.ptp(v) > 0.2 * np.mean(v) else (0.0, np.mean(f))
        if slope < 0:
            slope, icpt = 0.0, float(np.mean(f))
        visc[side] = float(slope)
        fc[side] = float(icpt)
        spreads.extend(f - (fc[side] + visc[side] * v))
    c_spread = float(np.std(spreads)) if len(spreads) > 1 else 0.0
    if c_spread > lim.max_coulomb_spread * min(fc.values()):
        return InconsistentSweeps(axis, f"Coulomb friction spreads {c_spread:.2f} N between sweeps")

    # breakaway: peak tension towards the new side before the joint slides
    t_peak = smooth(tension, 3)
    peaks: dict[int, list[float]] = {1: [], -1: []}
    for a, end, side in windows:
        peaks[side].append(float(np.max(side * t_peak[a : end + win])))
    brk = {k: float(np.median(v)) if v else fc[k] for k, v in peaks.items()}
    all_peaks = [p - brk[k] for k, v in peaks.items() for p in v]
    return CableFit(
        axis=axis,
        motor_counts_per_rad=float(ratio),
        motor_zero_counts=float(m0 * motor_sign),
        backlash_rad=backlash,
        backlash_spread_rad=b_spread,
        stiffness_n_per_rad=stiffness,
        coulomb_pos_n=fc[1],
        coulomb_neg_n=fc[-1],
        coulomb_spread_n=c_spread,
        breakaway_pos_n=brk[1],
        breakaway_neg_n=brk[-1],
        breakaway_spread_n=float(np.std(all_peaks)) if len(all_peaks) > 1 else 0.0,
        viscous_pos_n_s_per_rad=visc[1],
        viscous_neg_n_s_per_rad=visc[-1],
        drive_friction_n=drive_friction,
        reversals=len(per_rev),
        residual_rad=resid,
    )


def summarize(results: Sequence[object]) -> str:
    """One line: how many results are fits and which errors occurred."""
    errors = [r for r in results if isinstance(r, FitError)]
    return f"{len(results) - len(errors)} ok, {len(errors)} failed" + (
        ": " + "; ".join(str(e) for e in errors) if errors else ""
    )
