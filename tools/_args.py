"""Argument types shared by the `fo` subcommands: numbers and paths checked at parse time.

Every number a command takes is finite and in range, and every path is checked
before any work starts (an hour of solving is never lost to a bad ``-o``).
Each type is a callable for ``add_argument(type=...)`` that returns the value
or raises ``argparse.ArgumentTypeError`` with a short reason; argparse names
the option, and :class:`OneLineParser` prints it as one line::

    fo solve shape: error: argument --sphere: 'nan' is not a finite number

Path checks probe the file system the way the write will use it (a temporary
file that vanishes on close), so they hold for root too.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from protocol.errors import LinkURLError
from protocol.link_url import parse_link
from protocol.schema import PARAMETERS_BY_NAME

#: longest Unix socket path (sun_path is 108 bytes with its NUL)
MAX_SOCKET_PATH = 107
MAX_AXES = int(PARAMETERS_BY_NAME["axis_count"].maximum)
"""Most axes one board can have (the ``axis_count`` parameter's range)."""
MAX_CURVATURE = 1e4
"""Largest |curvature| (1/m) of a target surface, as the daemon's API accepts."""
MAX_WEIGHT = 1e6
"""Largest weight of a term in the solver's cost."""
MAX_SECONDS = 1e7
"""Longest duration a command runs for (about 4 months: longer is a typo)."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (exit 2), no usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def finite(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
           or_zero: bool = False) -> Callable[[str], float]:
    """A float type: finite, in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``), or exactly 0
    with ``or_zero`` (an option where 0 means off)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if or_zero and value == 0:
            return 0.0
        if lo > value or value > hi or (lo_open and value == lo):
            zero = "0 or " if or_zero else ""
            raise argparse.ArgumentTypeError(
                f"{text} is outside {zero}{'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return value

    parse.__name__ = "number"
    return parse


def count(lo: int = 0, hi: int | None = None) -> Callable[[str], int]:
    """An integer type in ``lo..hi`` (no upper bound with ``hi=None``)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo or (hi is not None and value > hi):
            span = f"{lo}..{hi}" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"{text} is outside {span}")
        return value

    parse.__name__ = "integer"
    return parse


def _path(text: str) -> Path:
    if not text:
        raise argparse.ArgumentTypeError("empty path")
    return Path(text)


def _probe_dir(path: Path, directory: Path) -> None:
    """Raise unless a file can be created in ``directory`` (tried, then gone)."""
    try:
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(
            f"{path}: cannot write in {directory} ({exc.strerror or exc})") from None


def output_file(text: str) -> Path:
    """A file to (re)write: not a directory or device, in an existing writable directory."""
    path = _path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a directory (expected a file name)")
    if path.exists() and not path.is_file():
        raise argparse.ArgumentTypeError(f"{path} is not a regular file")
    parent = path.absolute().parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise argparse.ArgumentTypeError(f"{path}: directory {parent} {what}")
    _probe_dir(path, parent)
    return path


def output_dir(text: str) -> Path:
    """A directory to write into: existing and writable, or creatable."""
    path = _path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} exists and is not a directory")
    nearest = next(p for p in (path.absolute(), *path.absolute().parents) if p.exists())
    if not nearest.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: {nearest} is not a directory")
    _probe_dir(path, nearest)
    return path


def _readable(text: str) -> Path:
    path = _path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a directory (expected a file)")
    try:  # non-blocking: a named pipe with no writer yet must not hang the check
        os.close(os.open(path, os.O_RDONLY | os.O_NONBLOCK))
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{path}: {exc.strerror or exc}") from None
    return path


def input_file(text: str) -> Path:
    """An existing readable regular file (not a pipe or device, which could block the read)."""
    path = _readable(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{path} is not a regular file")
    return path


def input_stream(text: str) -> Path | None:
    """A readable file or pipe (``<(command)``, a FIFO), or None for ``-`` (standard input)."""
    return None if text == "-" else _readable(text)


def input_dir(text: str) -> Path:
    """An existing readable directory."""
    path = _path(text)
    if not path.is_dir():
        what = "is not a directory" if path.exists() else "does not exist"
        raise argparse.ArgumentTypeError(f"{path} {what}")
    if not os.access(path, os.R_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{path}: cannot read the directory")
    return path


def link_url(text: str) -> str:
    """A link URL that :func:`protocol.link_url.parse_link` accepts (returned as given)."""
    try:
        parse_link(text)
    except LinkURLError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def socket_path(text: str) -> Path:
    """A Unix socket to create: short enough, not a directory, in a creatable place."""
    path = _path(text)
    if len(os.fsencode(path.absolute())) > MAX_SOCKET_PATH:
        raise argparse.ArgumentTypeError(
            f"{path}: longer than a Unix socket path may be ({MAX_SOCKET_PATH} bytes)")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a directory (expected a socket path)")
    parent = path.absolute().parent
    output_dir(str(parent))
    return path


