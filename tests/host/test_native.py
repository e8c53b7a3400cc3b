"""The host's C cache: a source built once, loaded with ctypes, None where it cannot be."""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from pathlib import Path

import pytest

from fo_firmware_host import native

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler (or FO_NO_JIT=1)")

TWICE = "double fo_test_twice(double x) { return 2.0 * x; }\n"
FLAGS = ("-O2", "-fPIC", "-shared")


@pytest.fixture(autouse=True)
def _fresh(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[None]:
    monkeypatch.setenv("FO_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("FO_NO_BUILD", raising=False)
    native.load_source.cache_clear()
    yield
    native.load_source.cache_clear()


def test_builds_once_then_loads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lib = native.load_source("fo_test", TWICE, FLAGS, "a test library")
    assert lib is not None
    fn = lib.fo_test_twice
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_double]
    assert fn(1.25) == 2.5
    assert "building a test library" in capsys.readouterr().err
    [built] = list(tmp_path.iterdir())  # the library, no temporary left
    native.load_source.cache_clear()
    assert native.load_source("fo_test", TWICE, FLAGS, "a test library") is not None
    assert capsys.readouterr().err == ""  # cached: nothing built, nothing said
    # another source is another key: never the stale library
    assert native.load_source("fo_test", TWICE + "\n", FLAGS, "a test library") is not None
    assert len(list(tmp_path.iterdir())) == 2 and built.exists()


def test_none_where_it_cannot_be_had(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert native.load_source("fo_bad", "this is not C", FLAGS, "a broken library") is None
    err = capsys.readouterr().err
    assert "gcc failed building a broken library" in err and "running without it" in err
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setenv("FO_NO_BUILD", "1")
    assert native.load_source("fo_test", TWICE, FLAGS, "a test library") is None
    monkeypatch.delenv("FO_NO_BUILD")
    monkeypatch.setenv("FO_NO_JIT", "1")
    assert not native.available()
    assert native.load_source("fo_test", TWICE, FLAGS, "a test library") is None
    assert list(tmp_path.iterdir()) == []
