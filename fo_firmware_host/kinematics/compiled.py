"""Native (gcc) compilation of casadi functions, cached on disk: the solver's instant start.

How it works
------------
A library is named by a *key*: a hash of everything its code depends on (the
package and casadi versions, the source of the kinematics modules that build
the expressions, and what the caller adds: geometry, mesh, surface family, mode, solver
options, compiler flags). Building generates the C code with casadi into a temporary
directory; compiling it into the cache (atomic rename, one gcc per CPU, stale keys never
loaded) is the host's generic part, ``fo_firmware_host.native``.

Loaded libraries are called through ctypes (:class:`NativeFunction`, about
1 us per call instead of casadi's ~50 us Python call), or handed to casadi
(``nlpsol`` of a library, ``external``).

Cache directory: ``$FO_CACHE_DIR``, else ``$XDG_CACHE_HOME/formable-object/casadi``,
else ``~/.cache/formable-object/casadi``. ``FO_NO_JIT=1`` (or no gcc) disables
compilation: the callers then fall back to casadi's virtual machine (same
results, slower start and slower calls). ``FO_NO_BUILD=1`` uses the cache when it
is there and never builds it (the daemon's workers). See docs/kinematics.md.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.metadata
import json
import os
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from fo_firmware_host import native

FloatArray = NDArray[np.float64]
CFLAGS: tuple[str, ...] = ("-fPIC", "-shared", "-O1")
#: Meshes up to this many nodes are compiled (the 9-node FO); larger research meshes run on
#: casadi's VM: their libraries take many minutes to compile.
NATIVE_MAX_NODES = 9


def available(n_nodes: int = 0) -> bool:
    """Whether a C compiler is on the path, compilation is not disabled (FO_NO_JIT=1) and a
    mesh of ``n_nodes`` is small enough to be compiled."""
    return native.available() and n_nodes <= NATIVE_MAX_NODES


#: The modules whose source determines the generated code (the expressions).
CODE_MODULES = ("geometry.py", "mesh.py", "problem.py", "surfaces.py", "symbolic.py")


@lru_cache(maxsize=1)
def source_digest() -> str:
    """Hash of the source of :data:`CODE_MODULES`, the package and casadi versions."""
    try:
        version = importlib.metadata.version("formable-object")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree
        version = "source"
    h = hashlib.sha256(f"{version}|{ca.CasadiMeta.version()}|{' '.join(CFLAGS)}".encode())
    for name in CODE_MODULES:
        h.update(name.encode())
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()


def key(*parts: Any) -> str:
    """A short digest of ``parts`` (JSON-able) and :func:`source_digest`."""
    text = json.dumps(parts, sort_keys=True, default=str) + source_digest()
    return hashlib.sha256(text.encode()).hexdigest()[:20]


cache_dir = native.cache_dir
library_path = native.library_path
Writer = native.Writer


def build(jobs: Sequence[tuple[Path, Writer]], *, what: str = "") -> float:
    """Build the missing libraries of ``jobs`` in parallel; returns the seconds it took (0 if none).

    Says on stderr that it builds and how long it took. Raises ``RuntimeError``
    with gcc's first error line when a compilation fails.
    """
    return native.build(jobs, CFLAGS, what=f"the compiled solver for {what or 'casadi functions'}",
                        no_build_hint="; any `fo solve` builds it")


def write_functions(functions: Sequence[Any]) -> Writer:
    """A writer of one C file holding the casadi ``functions`` (their own names)."""

    def write(path: Path) -> None:
        cg = ca.CodeGenerator(path.name, {"with_header": False})
        for fn in functions:
            cg.add(fn)
        _generate_in(path.parent, lambda: cg.generate())

    return write


def write_nlp(solver: Any) -> Writer:
    """A writer of the NLP functions of an IPOPT ``solver`` (what ``nlpsol`` of a library
    loads)."""

    def write(path: Path) -> None:
        _generate_in(path.parent, lambda: solver.generate_dependencies(path.name))

    return write


def _generate_in(directory: Path, generate: Callable[[], Any]) -> None:
    """Run ``generate`` inside ``directory`` (casadi writes to the working directory)."""
    cwd = os.getcwd()
    os.chdir(directory)
    try:
        generate()
    finally:
        os.chdir(cwd)


_P = ctypes.POINTER(ctypes.c_double)
_I = ctypes.POINTER(ctypes.c_longlong)


def _pattern(ptr: Any) -> tuple[int, int, NDArray[np.int64], NDArray[np.int64]]:
    """(nrow, ncol, colind, row) of a casadi sparsity array (dense ones come compressed)."""
    nrow, ncol = int(ptr[0]), int(ptr[1])
    if ptr[2] == 1:  # compressed dense pattern {nrow, ncol, 1}
        colind = np.arange(ncol + 1, dtype=np.int64) * nrow
        row = np.tile(np.arange(nrow, dtype=np.int64), ncol)
        return nrow, ncol, colind, row
    colind = np.array([ptr[2 + k] for k in range(ncol + 1)], dtype=np.int64)
    nnz = int(colind[-1])
    row = np.array([ptr[3 + ncol + k] for k in range(nnz)], dtype=np.int64)
    return nrow, ncol, colind, row


class NativeFunction:
    """A compiled casadi function called through ctypes with preallocated buffers.

    ``f(*inputs)`` copies the inputs (dense vectors) into its buffers, runs the
    native code and returns the list of output buffers (nonzeros, casadi's
    column-major order): read them before the next call. :meth:`dense` gives an
    output as a dense matrix. Not thread-safe: one instance per thread.
    """

    def __init__(self, path: Path | str, name: str) -> None:
        lib = ctypes.CDLL(str(path))
        self.name = name
        self._fn = getattr(lib, name)
        self._fn.restype = ctypes.c_int
        for suffix, restype in (("n_in", ctypes.c_longlong), ("n_out", ctypes.c_longlong),
                                ("sparsity_in", _I), ("sparsity_out", _I)):
            getattr(lib, f"{name}_{suffix}").restype = restype
        n_in, n_out = int(getattr(lib, f"{name}_n_in")()), int(getattr(lib, f"{name}_n_out")())
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{name}_work")(*[ctypes.byref(s) for s in sizes])
        sz_arg, sz_res, sz_iw, sz_w = (max(int(s.value), 1) for s in sizes)
        self.in_patterns = [_pattern(getattr(lib, f"{name}_sparsity_in")(i)) for i in range(n_in)]
        self.out_patterns = [_pattern(getattr(lib, f"{name}_sparsity_out")(i))
                             for i in range(n_out)]
        self.inputs = [np.zeros(int(p[2][-1])) for p in self.in_patterns]
        self.outputs = [np.zeros(int(p[2][-1])) for p in self.out_patterns]
        self._iw = np.zeros(sz_iw, dtype=np.int64)
        self._w = np.zeros(sz_w)
        ptrs_in = [b.ctypes.data_as(_P) for b in self.inputs]
        ptrs_out = [b.ctypes.data_as(_P) for b in self.outputs]
        self._arg = (_P * max(sz_arg, n_in))(*ptrs_in)
        self._res = (_P * max(sz_res, n_out))(*ptrs_out)
        self._iw_p, self._w_p = self._iw.ctypes.data_as(_I), self._w.ctypes.data_as(_P)
        self._lib = lib  # keep the library loaded
        self._dense: dict[int, tuple[FloatArray, NDArray[np.int64]]] = {}

    def __call__(self, *args: Any) -> list[FloatArray]:
        for buf, a in zip(self.inputs, args, strict=True):
            buf[:] = a
        if self._fn(self._arg, self._res, self._iw_p, self._w_p, 0):
            raise RuntimeError(f"native {self.name} failed")
        return self.outputs

    def dense(self, i: int) -> FloatArray:
        """Output ``i`` of the last call as a dense (nrow, ncol) array (a reused buffer)."""
        if i not in self._dense:
            nrow, ncol, colind, row = self.out_patterns[i]
            col = np.repeat(np.arange(ncol), np.diff(colind))
            self._dense[i] = (np.zeros((nrow, ncol)), row * ncol + col)
        out, flat = self._dense[i]
        out.reshape(-1)[flat] = self.outputs[i]
        return out


def load_functions(path: Path, names: Sequence[str]) -> dict[str, NativeFunction]:
    """The named functions of one cached library."""
    return {n: NativeFunction(path, n) for n in names}
