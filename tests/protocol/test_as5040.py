"""AS5040 word codec and verdicts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import as5040
from protocol.as5040 import Reason


@given(
    st.integers(0, 1023),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)
def test_round_trip(counts: int, ocf: bool, cof: bool, lin: bool, inc: bool, dec: bool) -> None:
    word = as5040.encode(counts, ocf=ocf, cof=cof, lin=lin, mag_inc=inc, mag_dec=dec)
    sample = as5040.decode(word)
    assert (sample.counts, sample.ocf, sample.cof, sample.lin) == (counts, ocf, cof, lin)
    assert (sample.mag_inc, sample.mag_dec, sample.parity_ok) == (inc, dec, True)
    assert bin(word).count("1") % 2 == 0
    assert sample.valid == (ocf and not cof and not (inc and dec))


def test_known_words() -> None:
    # counts 512 with OCF: 0x8000 | 0x20, two bits set, so the parity bit stays 0
    assert as5040.encode(512) == 0x8020
    assert as5040.decode(0x8020).counts == 512
    # counts 3 with OCF: 0xC0 | 0x20, three bits set, so the parity bit is 1
    assert as5040.encode(3) == 0x00E1
    assert as5040.decode(0x00E0).reason is Reason.PARITY


def test_verdict_reasons_in_order() -> None:
    assert as5040.decode(as5040.encode(3, parity_error=True)).reason is Reason.PARITY
    assert as5040.decode(as5040.encode(3, ocf=False)).reason is Reason.OFFSET_UNFINISHED
    assert as5040.decode(as5040.encode(3, cof=True)).reason is Reason.CORDIC_OVERFLOW
    both = as5040.encode(3, mag_inc=True, mag_dec=True)
    assert as5040.decode(both).reason is Reason.FIELD_OUT_OF_RANGE
    assert as5040.decode(as5040.encode(3, lin=True, mag_inc=True)).valid


def test_every_single_bit_flip_breaks_parity() -> None:
    word = as5040.encode(700)
    for bit in range(16):
        assert as5040.decode(word ^ (1 << bit)).reason is Reason.PARITY


def test_fast_check_agrees_with_decode_on_every_word() -> None:
    assert all(as5040.is_valid(w) == as5040.decode(w).valid for w in range(1 << 16))


def test_counts_out_of_range_refused() -> None:
    with pytest.raises(ValueError):
        as5040.encode(1024)


def test_array_api_matches_the_per_word_rule_on_every_word() -> None:
    words = np.arange(0x10000, dtype=np.uint32).astype(np.uint16)
    ref_valid = np.array([as5040.is_valid(int(w)) for w in words])
    ref_codes = np.array([as5040.VERDICTS.index(as5040.decode(int(w)).reason) for w in words])
    assert np.array_equal(as5040.valid_of(words), ref_valid)
    assert np.array_equal(as5040.verdicts_of(words), ref_codes)
    assert np.array_equal(as5040.counts_of(words), words.astype(np.int64) >> 6)


def test_encode_words_matches_encode() -> None:
    rng = np.random.default_rng(3)
    counts = rng.integers(0, 1024, 500)
    bits = rng.integers(0, 2, (5, 500)).astype(bool)
    words = as5040.encode_words(counts, *bits)
    for i in range(500):
        ocf, cof, lin, inc, dec = (bool(b[i]) for b in bits)
        assert int(words[i]) == as5040.encode(int(counts[i]), ocf=ocf, cof=cof, lin=lin,
                                              mag_inc=inc, mag_dec=dec)
