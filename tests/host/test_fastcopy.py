"""``fo_firmware_host.fastcopy``: ``put`` copies exactly the arrays it can copy as raw bytes
(or converts int64 into float64 as numpy does) and leaves everything untouched for any
other input; ``call`` calls a compiled function as ctypes does."""

from __future__ import annotations

import ctypes
import os

import numpy as np
import pytest

from fo_firmware_host import fastcopy, native
from fo_firmware_host.link import cframing
from fo_firmware_host.module.arrays import _COUNTS, _VALID
from fo_firmware_host.module.values import feedback_frame_dtype

fast = fastcopy.load()
#: gcc, the Python and numpy headers and building allowed: the extension must load here (a
#: failed build is one line on stderr and the callers' numpy paths: a skip would hide it)
BUILDABLE = (native.available() and fastcopy._flags() is not None
             and os.environ.get("FO_NO_BUILD", "") != "1")
pytestmark = pytest.mark.skipif(fast is None and not BUILDABLE,
                                reason="no extension here (FO_NO_JIT=1, no gcc or headers)")


def test_the_extension_loads_where_it_can_be_built() -> None:
    assert fast is not None, "fastcopy did not build or load (its stderr line says why)"


def _ring() -> tuple[np.ndarray, np.ndarray, np.ndarray, bytes]:
    floats = np.zeros((4, 2, 5))
    words = np.zeros((4, 5), np.int64)
    status = np.zeros((4, 5), np.uint8)
    spec = fastcopy.spec(4, (floats[0, 0], floats.strides[0]), (floats[0, 1], floats.strides[0]),
                         (words[0], words.strides[0]), (status[0], status.strides[0]))
    return floats, words, status, spec


def test_put_copies_arrays_of_the_destinations_types_into_their_slot() -> None:
    assert fast is not None
    floats, words, status, spec = _ring()
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=5), rng.normal(size=5)
    w = rng.integers(-2**62, 2**62, 5)
    s = rng.integers(0, 256, 5, np.uint8)
    assert fast.put(spec, 2, a, b, w, s) is True
    assert floats[2, 0].tobytes() == a.tobytes() and floats[2, 1].tobytes() == b.tobytes()
    assert words[2].tobytes() == w.tobytes() and status[2].tobytes() == s.tobytes()
    assert not floats[[0, 1, 3]].any() and not words[[0, 1, 3]].any()
    for slot in (-1, 4):  # out of range: nothing copied
        assert fast.put(spec, slot, a, b, w, s) is False
    # int64 into float64: numpy's cast, value for value (beyond 2**53 too)
    big = np.array([2**53 + 1, -2**63, 2**63 - 1, 7, -3], np.int64)
    assert fast.put(spec, 1, big, b, w, s)
    assert floats[1, 0].tobytes() == big.astype(np.float64).tobytes()


@pytest.mark.parametrize("bad", [
    np.zeros(5, np.float32), np.zeros(6), np.zeros(10)[::2], np.zeros(5).astype(">f8"),
    [0.0] * 5, np.zeros((1, 5))[:, :4], np.float64(1.0),
])
def test_put_copies_nothing_for_any_other_input(bad: object) -> None:
    assert fast is not None
    floats, words, status, spec = _ring()
    ok = np.ones(5)
    assert fast.put(spec, 0, ok, bad, np.ones(5, np.int64), np.ones(5, np.uint8)) is False
    assert fast.put(spec, 0, bad, ok, np.ones(5, np.int64), np.ones(5, np.uint8)) is False
    assert not floats.any() and not words.any() and not status.any()
    with pytest.raises(ValueError):
        fast.put(spec, 0, ok, ok)  # the spec names four arrays


def test_call_is_the_ctypes_call() -> None:
    """The feedback fold called through ``call`` and through ctypes: the same arrays."""
    assert fast is not None
    driven = np.ones(24, bool)
    driven[5] = False
    via_call, via_ctypes = (cframing.feedback_fold(6, 4, _VALID, _COUNTS, driven)
                            for _ in range(2))
    assert via_call is not None and via_ctypes is not None
    via_ctypes._fast = None
    rng = np.random.default_rng(2)
    size = 6 * feedback_frame_dtype(4).itemsize
    for _ in range(50):
        frames = rng.bytes(size)
        via_call(frames)
        via_ctypes(frames)
        for name in ("words", "valid", "counts", "raw", "motor", "rate", "currents"):
            a, b = getattr(via_call, name), getattr(via_ctypes, name)
            assert a.tobytes() == b.tobytes(), name
    with pytest.raises(TypeError):  # refused before the call
        fast.call(fastcopy.address(via_call._fold), 1.5)
    buf = (ctypes.c_int64 * 2)()
    assert fastcopy.address(buf) == ctypes.addressof(buf)


def test_copies_are_what_ndarray_copy_gives() -> None:
    assert fast is not None
    rng = np.random.default_rng(2)
    frozen = rng.random(24) < 0.5
    frozen.setflags(write=False)
    arrays = [rng.normal(size=24), rng.integers(-2**62, 2**62, 24), frozen,
              rng.integers(0, 256, (4, 6), np.uint8), np.zeros(0), np.array(3.5)]
    copies = fast.copies(*arrays)
    assert type(copies) is tuple and len(copies) == len(arrays)
    for src, got in zip(arrays, copies, strict=True):
        want = src.copy()
        assert type(got) is np.ndarray and got is not src and not np.shares_memory(got, src)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert got.tobytes() == want.tobytes()
        assert got.flags.c_contiguous and got.flags.writeable and got.flags.owndata
    assert fast.copies() == ()


@pytest.mark.parametrize("bad", [
    np.arange(10.0)[::2], np.zeros((3, 4)).T, np.zeros(4).astype(">f8"), [1.0, 2.0],
    np.ma.masked_array(np.zeros(3)), 1.0,
    # items that are references: their bytes copied would be references not taken
    np.full(3, None), np.zeros(2, [("a", "f8"), ("b", "O")]),
    np.array(["a", "b"], dtype=np.dtypes.StringDType()),
])
def test_copies_none_for_any_other_input(bad: object) -> None:
    assert fast is not None
    assert fast.copies(np.zeros(3), bad) is None


def test_clamp_is_numpys_minimum_of_maximum_bit_for_bit() -> None:
    assert fast is not None
    rng = np.random.default_rng(3)
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1.0, -1.0, 0.5, -0.5])
    n = special.size ** 2
    lim = np.concatenate([np.abs(rng.normal(size=n - 4)), [0.0, -0.0, np.inf, np.nan]])
    for x, lo, hi in [(rng.normal(size=n), -lim, lim),
                      (np.repeat(special, special.size), np.tile(special, special.size),
                       np.abs(np.tile(special, special.size))),
                      (lim.copy(), -lim, lim), (-lim, -lim, lim), (np.zeros(0),) * 3]:
        got = fast.clamp(x, lo, hi)
        want = np.minimum(np.maximum(x, lo), hi)
        assert type(got) is np.ndarray and got is not x and got.dtype == np.float64
        assert got.tobytes() == want.tobytes()


@pytest.mark.parametrize("bad", [
    np.arange(10.0)[::2], np.zeros(5, np.float32), np.zeros(5, np.int64), np.zeros((1, 5)),
    np.zeros(4), np.zeros(5).astype(">f8"), [0.0] * 5, np.ma.masked_array(np.zeros(5)),
])
def test_clamp_none_for_any_other_input(bad: object) -> None:
    assert fast is not None
    lim = np.ones(5)
    assert fast.clamp(bad, -lim, lim) is None
    assert fast.clamp(np.zeros(5), bad, lim) is None
    assert fast.clamp(np.zeros(5), -lim, bad) is None


def test_finite_is_true_only_for_plain_float64_arrays_of_finite_values() -> None:
    assert fast is not None
    x = np.random.default_rng(4).normal(size=24)
    assert fast.finite(x) is True and fast.finite(np.zeros(0)) is True
    for bad in (np.nan, np.inf, -np.inf):
        for i in (0, 11, 23):
            y = x.copy()
            y[i] = bad
            assert fast.finite(y) is False
    for other in (x[::2], x.astype(np.float32), x.reshape(4, 6), x.astype(">f8"), list(x),
                  np.ma.masked_array(x), 1.0):
        assert fast.finite(other) is False
