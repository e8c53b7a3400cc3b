"""Files a user keeps: written atomically, never half-written, never lost.

How it works (:func:`atomic_write`), so that ``FILE`` is at every instant
either its old complete content or the new one:

1. the new data goes to a temporary file beside ``FILE``, with ``FILE``'s mode
   (0644 for a new file), and is fsynced;
2. with ``backup``, the old ``FILE`` is hard-linked (or, where links are not
   allowed, copied and fsynced) to a temporary name that is renamed over
   ``FILE~``: ``FILE`` itself stays in place;
3. one rename puts the new file over ``FILE``; the directory is fsynced.

Killed at any point, ``FILE`` is old or new, and ``FILE~`` (if asked for) is
absent, old backup or the old ``FILE``. When a step after 1 fails (an I/O
error, a full disk), the complete new data is kept in its temporary file and
the :class:`WriteError` says where. See docs/design-notes.md ("Files").
"""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from pathlib import Path

from fo_firmware_host.errors import HostError

NEW_FILE_MODE = 0o644
"""Mode of a file that did not exist before (an existing file keeps its own)."""


class WriteError(HostError, OSError):
    """A file could not be written; ``kept`` is where the new data is, if anywhere."""

    def __init__(self, path: Path, reason: str, kept: Path | None = None) -> None:
        where = f"; the new data is kept in {kept}" if kept is not None else ""
        HostError.__init__(self, f"{path}: cannot write: {reason}{where}")
        self.path = path
        self.kept = kept


def check_target(path: Path) -> None:
    """Refuse (WriteError) a path that cannot be replaced by a regular file."""
    if path.is_dir():
        raise WriteError(path, "is a directory")
    if path.exists() and not path.is_file():
        raise WriteError(path, "is not a regular file")


def atomic_write(path: str | os.PathLike[str], data: bytes, *, backup: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; with ``backup`` keep the old file as ``path~``."""
    target = Path(path)
    check_target(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = stat.S_IMODE(target.stat().st_mode)
    except FileNotFoundError:
        mode = NEW_FILE_MODE
    tmp = _write_temp(target, data, mode)
    try:
        if backup and target.exists():
            _backup(target)
        os.replace(tmp, target)
    except OSError as exc:
        raise WriteError(target, exc.strerror or str(exc), tmp) from exc
    try:
        _fsync_dir(target.parent)
    except OSError as exc:
        raise WriteError(target, f"written, but not synced to disk ({exc.strerror})") from exc
    return target


def _write_temp(target: Path, data: bytes, mode: int) -> Path:
    """A complete, fsynced temporary copy of ``data`` beside ``target`` (removed if not)."""
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fchmod(handle.fileno(), mode)
            os.fsync(handle.fileno())
    except BaseException as exc:
        Path(name).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise WriteError(target, exc.strerror or str(exc)) from exc
        raise
    return Path(name)


def _backup(target: Path) -> None:
    """Make ``target~`` the current ``target`` without moving ``target``."""
    backup = target.with_name(target.name + "~")
    staging = target.with_name(f".{target.name}.{os.getpid()}.bak")
    staging.unlink(missing_ok=True)
    try:
        os.link(target, staging)
    except OSError:  # no hard links here (some file systems): a synced copy
        shutil.copy2(target, staging)
        fd = os.open(staging, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    try:
        os.replace(staging, backup)
    except BaseException:
        staging.unlink(missing_ok=True)
        raise


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
