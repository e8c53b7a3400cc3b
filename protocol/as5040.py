"""The AS5040 magnetic encoder's 16-bit SSI word: codec and verdict.

Layout, MSB first: angle D9..D0 in bits 15..6, then OCF (b5), COF (b4),
LIN (b3), MagINC (b2), MagDEC (b1) and even parity (b0: the XOR of all 16
bits is 0). A sample is valid when parity holds, OCF = 1 (offset
compensation finished), COF = 0 (no CORDIC overflow) and not both MagINC
and MagDEC (which together mean the field is out of range). LIN alone is a
warning (the field is at the edge of its linear range); MagINC or MagDEC
alone only says the magnet moves. The boards forward the raw word; the host
decodes and judges it here.

Two forms of the same rule: per word (:func:`decode`, :func:`is_valid`) and
per array of words (:func:`encode_words`, :func:`counts_of`, :func:`valid_of`,
:func:`verdicts_of`, lookup tables over all 65,536 words built once at import).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

COUNTS = 1024
#: joint radians per count.
RAD_PER_COUNT = 2 * 3.141592653589793 / COUNTS


class Reason(enum.Enum):
    """Why a sample is (in)valid; checked in this order."""

    OK = "ok"
    PARITY = "parity error"
    OFFSET_UNFINISHED = "offset compensation unfinished (OCF=0)"
    CORDIC_OVERFLOW = "CORDIC overflow (COF=1)"
    FIELD_OUT_OF_RANGE = "magnetic field out of range (MagINC and MagDEC)"


@dataclass(frozen=True, slots=True)
class Sample:
    """A decoded AS5040 word."""

    counts: int
    ocf: bool
    cof: bool
    lin: bool
    mag_inc: bool
    mag_dec: bool
    parity_ok: bool
    reason: Reason

    @property
    def valid(self) -> bool:
        """True when the angle can be trusted."""
        return self.reason is Reason.OK


def _parity(value: int) -> int:
    return value.bit_count() & 1


def encode(
    counts: int,
    *,
    ocf: bool = True,
    cof: bool = False,
    lin: bool = False,
    mag_inc: bool = False,
    mag_dec: bool = False,
    parity_error: bool = False,
) -> int:
    """The 16-bit word for ``counts`` (0..1023) and status bits, with correct parity."""
    if not 0 <= counts < COUNTS:
        raise ValueError(f"AS5040 counts {counts} outside 0..{COUNTS - 1}")
    word = counts << 6 | ocf << 5 | cof << 4 | lin << 3 | mag_inc << 2 | mag_dec << 1
    return word | (_parity(word) ^ parity_error)


def decode(word: int) -> Sample:
    """Decode and judge a raw 16-bit word."""
    word &= 0xFFFF
    ocf = bool(word & 0x20)
    cof = bool(word & 0x10)
    mag_inc = bool(word & 0x04)
    mag_dec = bool(word & 0x02)
    parity_ok = _parity(word) == 0
    if not parity_ok:
        reason = Reason.PARITY
    elif not ocf:
        reason = Reason.OFFSET_UNFINISHED
    elif cof:
        reason = Reason.CORDIC_OVERFLOW
    elif mag_inc and mag_dec:
        reason = Reason.FIELD_OUT_OF_RANGE
    else:
        reason = Reason.OK
    return Sample(word >> 6, ocf, cof, bool(word & 0x08), mag_inc, mag_dec, parity_ok, reason)


def is_valid(word: int) -> bool:
    """Fast check of a raw word's verdict (same rule as :func:`decode`)."""
    word &= 0xFFFF
    return (word.bit_count() & 1) == 0 and (word & 0x36) in (0x20, 0x24, 0x22)


#: verdict codes used by the array API, in :class:`Reason` order (code 0 is OK).
VERDICTS: tuple[Reason, ...] = tuple(Reason)

Words = NDArray[np.uint16]


def encode_words(
    counts: NDArray[np.integer],
    ocf: NDArray[np.bool_],
    cof: NDArray[np.bool_],
    lin: NDArray[np.bool_],
    mag_inc: NDArray[np.bool_],
    mag_dec: NDArray[np.bool_],
) -> Words:
    """Raw words (with even parity) for arrays of counts (wrapped to 0..1023) and status bits."""
    word = (counts.astype(np.uint16) & np.uint16(0x3FF)) << np.uint16(6)
    word |= ocf.astype(np.uint16) << np.uint16(5)
    word |= cof.astype(np.uint16) << np.uint16(4)
    word |= lin.astype(np.uint16) << np.uint16(3)
    word |= mag_inc.astype(np.uint16) << np.uint16(2)
    word |= mag_dec.astype(np.uint16) << np.uint16(1)
    word |= (np.bitwise_count(word) & np.uint8(1)).astype(np.uint16)
    return word


def _verdict_table() -> NDArray[np.uint8]:
    w = np.arange(0x10000, dtype=np.uint32).astype(np.uint16)
    code = np.zeros(w.shape, np.uint8)
    code[(w & 0x06) == 0x06] = VERDICTS.index(Reason.FIELD_OUT_OF_RANGE)
    code[(w & 0x10) != 0] = VERDICTS.index(Reason.CORDIC_OVERFLOW)
    code[(w & 0x20) == 0] = VERDICTS.index(Reason.OFFSET_UNFINISHED)
    code[(np.bitwise_count(w) & 1) != 0] = VERDICTS.index(Reason.PARITY)
    return code


_VERDICT_LUT = _verdict_table()
_VALID_LUT = _VERDICT_LUT == 0
_VERDICT_LUT.setflags(write=False)
_VALID_LUT.setflags(write=False)


def counts_of(words: NDArray[np.integer]) -> NDArray[np.int64]:
    """The angle counts (0..1023) of each raw word."""
    return (np.asarray(words).astype(np.int64) & 0xFFFF) >> 6


def valid_of(words: NDArray[np.integer]) -> NDArray[np.bool_]:
    """True where a raw word's sample can be trusted (same rule as :func:`decode`)."""
    return _VALID_LUT[np.asarray(words).astype(np.uint16)]


def verdicts_of(words: NDArray[np.integer]) -> NDArray[np.uint8]:
    """The :data:`VERDICTS` code of each raw word."""
    return _VERDICT_LUT[np.asarray(words).astype(np.uint16)]
