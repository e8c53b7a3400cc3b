"""Step "check": a burst of AS5040 words per axis, taken at rest, judged.

Each axis gets the rate of every status flag, its validity rate, and the
circular mean and noise of its valid counts; the first threshold it fails (in
the order of :func:`fit_encoder_check`) names its error. Counts and validity
come from ``protocol.as5040``'s array API; the per-flag rates from its
per-word :func:`~protocol.as5040.decode`, once per distinct word.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.fits.failures import (
    EncoderFault,
    FitError,
    MagnetMissing,
    NotEnoughData,
)
from fo_firmware_host.calibration.fits.signals import BoolArray, IntArray, circular_mean_std
from protocol import as5040


@dataclass(frozen=True, eq=False)
class Words:
    """AS5040 words decoded into arrays shaped like the input: counts, validity, flags."""

    counts: IntArray
    valid: BoolArray
    parity_ok: BoolArray
    ocf: BoolArray
    cof: BoolArray
    lin: BoolArray
    mag_inc: BoolArray
    mag_dec: BoolArray


def decode_words(words: NDArray[np.integer]) -> Words:
    """Decode raw words: ``as5040.counts_of``/``valid_of``, flags from ``as5040.decode``."""
    arr = np.asarray(words)
    uniq, inverse = np.unique(arr.astype(np.int64) & 0xFFFF, return_inverse=True)
    samples = [as5040.decode(int(w)) for w in uniq]
    inv = inverse.reshape(arr.shape)

    def flag(name: str) -> BoolArray:
        return np.asarray([getattr(s, name) for s in samples], dtype=np.bool_)[inv]

    return Words(
        counts=as5040.counts_of(arr),
        valid=as5040.valid_of(arr),
        parity_ok=flag("parity_ok"),
        ocf=flag("ocf"),
        cof=flag("cof"),
        lin=flag("lin"),
        mag_inc=flag("mag_inc"),
        mag_dec=flag("mag_dec"),
    )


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

        def rate(m: BoolArray, a: int = a) -> float:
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
