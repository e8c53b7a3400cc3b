"""atomic_write: FILE is always the old or the new complete content, nothing is lost.

The writer is killed (a forked child that ``os._exit``s) or fails (an injected
EIO) at every file-system call it makes, and the directory is inspected after.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from fo_firmware_host import files
from fo_firmware_host.files import WriteError, atomic_write

OLD, OLD_BACKUP, NEW = b"old complete content\n", b"older backup\n", b"new result " * 1000
#: the os calls atomic_write makes after the temporary file is created
CALLS = ("fchmod", "fsync", "link", "replace")


@contextmanager
def _hooked(on_call: Callable[[int, str], None]) -> Iterator[list[str]]:
    """Call ``on_call(k, name)`` before the k-th (0-based) os call of CALLS."""
    seen: list[str] = []
    originals = {name: getattr(os, name) for name in CALLS}

    def wrap(name: str) -> Callable[..., object]:
        def call(*args: object, **kwargs: object) -> object:
            on_call(len(seen), name)
            seen.append(name)
            return originals[name](*args, **kwargs)
        return call

    for name in CALLS:
        setattr(os, name, wrap(name))
    try:
        yield seen
    finally:
        for name, fn in originals.items():
            setattr(os, name, fn)


def _setup(tmp_path: Path) -> Path:
    target = tmp_path / "module.focal"
    target.write_bytes(OLD)
    target.chmod(0o640)
    target.with_name(target.name + "~").write_bytes(OLD_BACKUP)
    return target


def _contents(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in directory.iterdir() if p.is_file()}


def _n_calls(tmp_path: Path) -> int:
    (tmp_path / "count").mkdir()
    target = _setup(tmp_path / "count")
    with _hooked(lambda k, name: None) as seen:
        atomic_write(target, NEW, backup=True)
    return len(seen)


def test_a_write_makes_the_calls_the_kill_test_covers(tmp_path: Path) -> None:
    target = _setup(tmp_path)
    with _hooked(lambda k, name: None) as seen:
        atomic_write(target, NEW, backup=True)
    assert seen.count("replace") == 2 and "link" in seen and seen.count("fsync") >= 2
    assert target.read_bytes() == NEW
    assert target.with_name(target.name + "~").read_bytes() == OLD
    assert stat.S_IMODE(target.stat().st_mode) == 0o640  # the old file's mode


def test_killed_at_every_call_file_is_old_or_new_and_old_is_kept(tmp_path: Path) -> None:
    n = _n_calls(tmp_path)
    assert n >= 5
    for k in range(n + 1):  # k == n: killed right after the last call
        case = tmp_path / f"kill{k}"
        case.mkdir()
        target = _setup(case)
        pid = os.fork()
        if pid == 0:  # the writer: dies at its k-th call
            def die(i: int, name: str, k: int = k) -> None:
                if i == k:
                    os._exit(137)
            try:
                with _hooked(die):
                    atomic_write(target, NEW, backup=True)
            finally:
                os._exit(137 if k == n else 1)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 137, f"writer not killed at call {k}"
        seen = _contents(case)
        assert seen[target.name] in (OLD, NEW), f"killed at call {k}: FILE is neither"
        backup = seen.get(target.name + "~")
        assert backup in (OLD_BACKUP, OLD), f"killed at call {k}: FILE~ is {backup!r:.40}"
        assert OLD in (seen[target.name], backup), f"killed at call {k}: the old file is lost"
        assert stat.S_IMODE(target.stat().st_mode) == 0o640


@pytest.mark.parametrize("k", range(6))
def test_an_io_error_at_any_call_keeps_file_and_new_data(tmp_path: Path, k: int) -> None:
    target = _setup(tmp_path)
    failed: list[str] = []

    def fail(i: int, name: str) -> None:
        if i == k:
            failed.append(name)
            raise OSError(errno.EIO, os.strerror(errno.EIO))

    try:
        with _hooked(fail):
            atomic_write(target, NEW, backup=True)
    except WriteError as exc:
        message = str(exc)
        assert "\n" not in message and str(target) in message
        if exc.kept is not None:  # the complete new data survives, and the error says where
            assert target.read_bytes() == OLD
            assert exc.kept.read_bytes() == NEW and str(exc.kept) in message
        elif "not synced" in message:  # in place; only the directory's fsync failed
            assert failed == ["fsync"] and target.read_bytes() == NEW
        else:  # failed while the temporary file was written: nothing to keep, nothing left
            assert failed[0] in ("fchmod", "fsync") and k <= 1
            assert _contents(tmp_path) == {target.name: OLD, target.name + "~": OLD_BACKUP}
    else:  # a failed hard link falls back to a copy: the write still succeeds
        assert failed == ["link"]
        assert target.read_bytes() == NEW
        assert target.with_name(target.name + "~").read_bytes() == OLD


def test_new_file_is_0644_and_directory_target_refused(tmp_path: Path) -> None:
    out = atomic_write(tmp_path / "new.dbc", b"x")
    assert stat.S_IMODE(out.stat().st_mode) == files.NEW_FILE_MODE == 0o644
    (tmp_path / "dir").mkdir()
    with pytest.raises(WriteError, match="is a directory"):
        atomic_write(tmp_path / "dir", b"x", backup=True)
    assert (tmp_path / "dir").is_dir() and not (tmp_path / "dir~").exists()
    with pytest.raises(WriteError, match="not a regular file"):
        atomic_write("/dev/null", b"x")
