"""The host's C compilation: gcc into a hashed on-disk cache, loaded with ctypes.

How it works
------------
A library is a file of the cache directory named by a stem and a *key* (a hash of what
its code depends on: the caller's parts, the C source, the compiler flags). A stale
library simply has another name and is never loaded; the new one is built on first use.
gcc writes a temporary file *inside the cache directory*, which is then renamed onto its
final name (``os.replace``, atomic): two processes building at once each write a
complete library and the last rename wins; no reader ever sees half a file. Several
libraries build in parallel (one gcc per CPU).

Users: the solver's casadi functions (``kinematics.compiled``) and the control law's
kernel (``control.kernel``). Cache directory: ``$FO_CACHE_DIR``, else
``$XDG_CACHE_HOME/formable-object/casadi``, else ``~/.cache/formable-object/casadi``
(the name is the solver's, kept so existing caches stay valid). ``FO_NO_JIT=1`` or no
gcc: nothing is compiled and the callers run their fallbacks (the same results, slower).
``FO_NO_BUILD=1``: a cached library is used when it is there, never built.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from functools import cache
from pathlib import Path
from typing import Any

Writer = Callable[[Path], None]
"""Writes the C code of one library to the given file."""


def cache_dir() -> Path:
    """Where compiled libraries live (FO_CACHE_DIR, XDG_CACHE_HOME, ~/.cache)."""
    root = os.environ.get("FO_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "formable-object" / "casadi"


def available() -> bool:
    """Whether a C compiler is on the path and compilation is not disabled (FO_NO_JIT=1)."""
    return shutil.which("gcc") is not None and os.environ.get("FO_NO_JIT", "") != "1"


def digest(*parts: Any) -> str:
    """A short hash of ``parts`` (JSON-able; other objects by their ``str``)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def library_path(stem: str, key: str) -> Path:
    """Cache path of the library ``stem`` with key ``key``."""
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in stem)
    return cache_dir() / f"{safe}_{key}.so"


def build(jobs: Sequence[tuple[Path, Writer]], flags: Sequence[str], *, what: str,
          no_build_hint: str = "") -> float:
    """Build the missing libraries of ``jobs`` with ``gcc flags``, in parallel; returns the
    seconds it took (0 if none were missing).

    Says on stderr that it builds ``what`` and how long it took. Raises ``RuntimeError``
    with gcc's first error line when a compilation fails, or when one is missing under
    ``FO_NO_BUILD=1`` (the message ends with ``no_build_hint``).
    """
    todo = [(path, write) for path, write in jobs if not path.exists()]
    if not todo:
        return 0.0
    if os.environ.get("FO_NO_BUILD", "") == "1":
        raise RuntimeError(f"{what} is not built yet (FO_NO_BUILD=1 here{no_build_hint})")
    t0 = time.perf_counter()
    print(f"fo: building {what} ({len(todo)} libraries) in {cache_dir()} ...",
          file=sys.stderr, flush=True)
    cache_dir().mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cmds: list[tuple[Path, Path, list[str]]] = []
        for k, (path, write) in enumerate(todo):
            src = Path(tmp) / f"lib{k}.c"
            write(src)
            out = path.with_name(f".{path.name}.{os.getpid()}.{k}.tmp")
            cmds.append((path, out, ["gcc", *flags, str(src), "-o", str(out)]))
        _run_parallel(cmds, what)
    took = time.perf_counter() - t0
    print(f"fo: built in {took:.1f} s (cached for the next run)", file=sys.stderr, flush=True)
    return took


def _run_parallel(cmds: list[tuple[Path, Path, list[str]]], what: str) -> None:
    width = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    pending = list(cmds)
    running: list[tuple[Path, Path, subprocess.Popen[bytes]]] = []
    failed = ""
    while pending or running:
        while pending and len(running) < width:
            path, out, cmd = pending.pop(0)
            running.append((path, out, subprocess.Popen(cmd, stderr=subprocess.PIPE)))
        path, out, proc = running.pop(0)
        _, err = proc.communicate()
        if proc.returncode != 0:
            failed = failed or (err.decode(errors="replace").strip().splitlines() or ["?"])[0]
            out.unlink(missing_ok=True)
        else:
            os.replace(out, path)  # atomic: a half-written library is never loaded
    if failed:
        raise RuntimeError(f"gcc failed building {what}: {failed}")


def built_source(stem: str, source: str, flags: tuple[str, ...], what: str,
                 *key: Any) -> Path | None:
    """The cache path of the library compiled from the C ``source`` with ``flags`` (and
    keyed by ``key`` too), built on first use; None with FO_NO_JIT=1, without gcc, under
    FO_NO_BUILD=1 with nothing cached, or when the build fails (one line on stderr says
    why: the caller then runs its fallback)."""
    if os.environ.get("FO_NO_JIT", "") == "1":
        return None
    path = library_path(stem, digest(stem, source, flags, *key))
    if not path.exists():
        if os.environ.get("FO_NO_BUILD", "") == "1" or shutil.which("gcc") is None:
            return None

        def write(p: Path) -> None:
            p.write_text(source)

        try:
            build([(path, write)], flags, what=what)
        except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
            print(f"fo: {what}: {exc}; running without it", file=sys.stderr, flush=True)
            return None
    return path


@cache
def load_source(stem: str, source: str, flags: tuple[str, ...], what: str) -> ctypes.CDLL | None:
    """The library of :func:`built_source`, loaded with ctypes; None where it is not built
    or does not load (one line on stderr says why)."""
    path = built_source(stem, source, flags, what)
    if path is None:
        return None
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        print(f"fo: {what}: cannot load {path}: {exc}; running without it", file=sys.stderr,
              flush=True)
        return None


def holding_gil(lib: ctypes.CDLL) -> ctypes.PyDLL:
    """``lib`` again, its functions called without releasing the GIL: for calls of
    microseconds on a hot path, where a release would let another thread (an emulator in
    a thread, say) take the GIL and hold it up to the switch interval (5 ms) before the
    caller gets it back."""
    return ctypes.PyDLL(lib._name, handle=lib._handle)
