"""Optional native compilation of casadi functions, cached on disk by the hash of their C code.

casadi's SX virtual machine evaluates the KKT function of the warm re-solve in
~0.7 ms; compiled with ``gcc -O1`` it takes ~0.1 ms, which is what brings the
re-solve under 2 ms. Compiling costs ~20 s once per function and machine, so it
never happens implicitly: :func:`precompile` does it (the daemon and the bench
call it at start-up), :func:`load` only picks up what is already cached.
Cache directory: ``$FO_CACHE_DIR`` or ``~/.cache/formable-object/casadi``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import casadi as ca


def cache_dir() -> Path:
    """Where compiled functions live."""
    root = os.environ.get("FO_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "formable-object" / "casadi"


def _generated(name: str, generate: Callable[[str], Any]) -> tuple[str, str]:
    """The C code ``generate(name)`` writes (casadi writes to the working directory) and its
    hash."""
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            generate(name)
        finally:
            os.chdir(cwd)
        code = (Path(tmp) / name).read_text()
    return code, hashlib.sha256(code.encode()).hexdigest()[:20]


def _source(fn: Any) -> tuple[str, str]:
    return _generated(f"{fn.name()}.c", fn.generate)


def _path(fn: Any, digest: str) -> Path:
    return cache_dir() / f"{fn.name()}_{digest}.so"


def available() -> bool:
    """Whether a C compiler is on the path and compilation is not disabled (FO_NO_JIT=1)."""
    return shutil.which("gcc") is not None and os.environ.get("FO_NO_JIT", "") != "1"


def load(fn: Any) -> Any:
    """The compiled twin of ``fn`` if cached, else ``fn`` itself."""
    if os.environ.get("FO_NO_JIT", "") == "1":
        return fn
    _, digest = _source(fn)
    path = _path(fn, digest)
    return ca.external(fn.name(), str(path)) if path.exists() else fn


def precompile(fn: Any, opt: str = "-O1") -> Any:
    """Compile ``fn`` (if not cached) and return the compiled twin; ``fn`` when impossible."""
    if not available():
        return fn
    code, digest = _source(fn)
    path = _path(fn, digest)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        out = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / f"{fn.name()}.c"
            src.write_text(code)
            cmd = ["gcc", "-fPIC", "-shared", opt, str(src), "-o", str(out)]
            subprocess.run(cmd, check=True, capture_output=True)
        os.replace(out, path)  # atomic: a half-written library is never loaded
    return ca.external(fn.name(), str(path))


def _nlp_source(solver: Any) -> tuple[str, str]:
    return _generated(f"{solver.name()}_nlp.c", solver.generate_dependencies)


def nlp_library(solver: Any, build: bool, opt: str = "-O1") -> str | None:
    """Path of the compiled NLP functions of ``solver``: built if ``build``, else only if cached."""
    if os.environ.get("FO_NO_JIT", "") == "1" or (build and not available()):
        return None
    code, digest = _nlp_source(solver)
    path = cache_dir() / f"{solver.name()}_nlp_{digest}.so"
    if not path.exists():
        if not build:
            return None
        path.parent.mkdir(parents=True, exist_ok=True)
        out = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "nlp.c"
            src.write_text(code)
            cmd = ["gcc", "-fPIC", "-shared", opt, str(src), "-o", str(out)]
            subprocess.run(cmd, check=True, capture_output=True)
        os.replace(out, path)
    return str(path)
