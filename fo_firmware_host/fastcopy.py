"""A tick's array copies and compiled calls without ctypes: a small CPython extension.

How it works
------------
:data:`SOURCE` is an extension module of five functions. ``put(spec, slot, *arrays)``:
``spec`` (:func:`spec`, made once) holds the slots' count, then four int64 per array: the
destination's address, its step per ``slot`` (bytes), the item count and the
destination's numpy type number (float64, int64 or uint8). A slot out of range: False.
Every array is checked first: an ndarray, aligned and
C-contiguous, in native byte order, of that count and of the destination's type (or int64
into float64, converted as numpy's cast converts it); then each is copied (``memcpy``)
to ``address + slot * step``. Any other input: False and nothing copied (the caller's
Python path copies it, and converts or raises as it does). A numpy buffer export
(a ``memoryview`` slice assignment) or slice assignment costs ~1-2 k instructions an
array; an array here costs tens (``bench/tick_cost.py``).

The destinations must stay alive and in place while ``put`` may write them: the caller
keeps the arrays (or buffer) whose addresses it put in its spec.

``copies(*arrays)`` returns a tuple of new copies of ``arrays``, each what its
``ndarray.copy()`` gives (a new C-contiguous ndarray of its type and shape, its bytes
copied), when every one is an ndarray (not a subclass), aligned, C-contiguous, in
native byte order and of a type whose items hold no references (not an object array's:
their bytes copied would be references not taken); else None, nothing made, and the
caller copies them itself. A
``copy()`` call costs ~1.9 k instructions on 24 values (the method call, its arguments'
parsing, numpy's general assignment); one array here, a few hundred.

``clamp(x, lo, hi)`` returns ``np.minimum(np.maximum(x, lo), hi)`` as a new array, bit
for bit (numpy's choices: NaN propagates, of two equal operands the second), when all
three are plain 1-d float64 ndarrays of one size (C-contiguous, aligned, native byte
order); else None and the caller runs numpy's. Two ufunc calls on 24 values cost ~7.6 k
instructions; this, about one array's making.

``finite(x)`` is True when ``x`` is a plain 1-d float64 ndarray (as ``clamp`` takes)
whose every value is finite, else False (the caller then asks numpy's ``isfinite``,
which judges any input): where ``np.isfinite`` and a count took ~4.3 k instructions.

``call(function, *args)`` calls a C function of the host's compiled parts (its address:
:func:`address`) with one to seven pointer arguments, each an address (an int) or a
bytes object's data, and returns its int64 result: what a ``ctypes.PyDLL`` call of it
does (the GIL held throughout), without ctypes' conversion of each argument and its
call set-up per call (~1.5 k instructions). The functions it calls return int64 (0
where there is no result) and take pointers only.

Built on first use into the host's cache (``fo_firmware_host.native``, keyed by the
source, the flags and the Python and numpy versions) and imported from there;
FO_NO_JIT=1, no gcc, no Python or numpy headers, a failed build: :func:`load` is None
and the callers copy in Python.
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import importlib.util
import sys
import sysconfig
from functools import cache
from pathlib import Path
from typing import Any, Final

import numpy as np

from fo_firmware_host import native

NAME: Final = "fo_fastcopy"
SOURCE: Final = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>
#include <string.h>

/* put(spec: bytes, slot: int, *arrays) -> bool: see fo_firmware_host/fastcopy.py */
static PyObject *put(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs < 2 || !PyBytes_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError, "put(spec: bytes, slot: int, *arrays)");
        return NULL;
    }
    Py_ssize_t n = nargs - 2;
    if (PyBytes_GET_SIZE(args[0]) != (1 + n * 4) * (Py_ssize_t)sizeof(int64_t)) {
        PyErr_SetString(PyExc_ValueError, "put: the spec does not match the arrays");
        return NULL;
    }
    Py_ssize_t slot = PyLong_AsSsize_t(args[1]);
    if (slot == -1 && PyErr_Occurred()) return NULL;
    const char *raw = PyBytes_AS_STRING(args[0]);
    int64_t slots;
    memcpy(&slots, raw, sizeof slots);
    raw += sizeof slots;
    if (slot < 0 || slot >= slots) Py_RETURN_FALSE;
    for (Py_ssize_t i = 0; i < n; i++) {
        int64_t e[4];
        memcpy(e, raw + 32 * i, sizeof e);
        PyObject *o = args[2 + i];
        if (!PyArray_Check(o)) Py_RETURN_FALSE;
        PyArrayObject *a = (PyArrayObject *)o;
        int t = PyArray_TYPE(a);
        if (!PyArray_ISCARRAY_RO(a) || !PyArray_ISNOTSWAPPED(a) || PyArray_SIZE(a) != e[2]
                || !(t == e[3] || (e[3] == NPY_FLOAT64 && t == NPY_INT64)))
            Py_RETURN_FALSE;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        int64_t e[4];
        memcpy(e, raw + 32 * i, sizeof e);
        PyArrayObject *a = (PyArrayObject *)args[2 + i];
        char *dst = (char *)(intptr_t)e[0] + slot * e[1];
        if (PyArray_TYPE(a) == e[3]) {  /* (memmove: a buffer may be its own source) */
            memmove(dst, PyArray_DATA(a), (size_t)PyArray_NBYTES(a));
        } else {  /* int64 into float64: numpy's cast (a C conversion) */
            const int64_t *src = (const int64_t *)PyArray_DATA(a);
            double *out = (double *)dst;
            for (int64_t k = 0; k < e[2]; k++) out[k] = (double)src[k];
        }
    }
    Py_RETURN_TRUE;
}

/* copies(*arrays) -> tuple | None: see fo_firmware_host/fastcopy.py */
static PyObject *copies(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    for (Py_ssize_t i = 0; i < nargs; i++) {
        if (!PyArray_CheckExact(args[i])) Py_RETURN_NONE;
        PyArrayObject *a = (PyArrayObject *)args[i];
        /* (items holding references, an object array's: memcpy would not take them) */
        if (!PyArray_ISCARRAY_RO(a) || !PyArray_ISNOTSWAPPED(a)
                || PyDataType_REFCHK(PyArray_DESCR(a)))
            Py_RETURN_NONE;
    }
    PyObject *out = PyTuple_New(nargs);
    if (out == NULL) return NULL;
    for (Py_ssize_t i = 0; i < nargs; i++) {
        PyArrayObject *a = (PyArrayObject *)args[i];
        PyObject *c = PyArray_NewLikeArray(a, NPY_CORDER, NULL, 0);
        if (c == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        memcpy(PyArray_DATA((PyArrayObject *)c), PyArray_DATA(a), (size_t)PyArray_NBYTES(a));
        PyTuple_SET_ITEM(out, i, c);
    }
    return out;
}

/* clamp(x, lo, hi) -> ndarray | None: see fo_firmware_host/fastcopy.py */
/* numpy's maximum/minimum: NaN propagates, equal operands (signed zeros) give b */
#define MAX(a, b) (((a) > (b) || (a) != (a)) ? (a) : (b))
#define MIN(a, b) (((a) < (b) || (a) != (a)) ? (a) : (b))

static int plain_doubles(PyObject *o, npy_intp n)
{
    if (!PyArray_CheckExact(o)) return 0;
    PyArrayObject *a = (PyArrayObject *)o;
    return PyArray_ISCARRAY_RO(a) && PyArray_ISNOTSWAPPED(a) && PyArray_TYPE(a) == NPY_FLOAT64
        && PyArray_NDIM(a) == 1 && PyArray_SIZE(a) == n;
}

static PyObject *clamp(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "clamp(x, lo, hi)");
        return NULL;
    }
    if (!PyArray_CheckExact(args[0])) Py_RETURN_NONE;
    npy_intp n = PyArray_SIZE((PyArrayObject *)args[0]);
    if (!plain_doubles(args[0], n) || !plain_doubles(args[1], n) || !plain_doubles(args[2], n))
        Py_RETURN_NONE;
    PyArrayObject *x = (PyArrayObject *)args[0];
    PyObject *out = PyArray_NewLikeArray(x, NPY_CORDER, NULL, 0);
    if (out == NULL) return NULL;
    const double *v = (const double *)PyArray_DATA(x);
    const double *lo = (const double *)PyArray_DATA((PyArrayObject *)args[1]);
    const double *hi = (const double *)PyArray_DATA((PyArrayObject *)args[2]);
    double *o = (double *)PyArray_DATA((PyArrayObject *)out);
    for (npy_intp i = 0; i < n; i++) {
        double m = MAX(v[i], lo[i]);
        o[i] = MIN(m, hi[i]);
    }
    return out;
}

/* finite(x) -> bool: see fo_firmware_host/fastcopy.py */
static PyObject *finite_all(PyObject *self, PyObject *arg)
{
    (void)self;
    if (!PyArray_CheckExact(arg)) Py_RETURN_FALSE;
    PyArrayObject *x = (PyArrayObject *)arg;
    npy_intp n = PyArray_SIZE(x);
    if (!plain_doubles(arg, n)) Py_RETURN_FALSE;
    const double *v = (const double *)PyArray_DATA(x);
    for (npy_intp i = 0; i < n; i++)
        if (!isfinite(v[i])) Py_RETURN_FALSE;
    Py_RETURN_TRUE;
}

/* call(function: int, *args) -> int: see fo_firmware_host/fastcopy.py */
typedef int64_t (*fn1)(void *);
typedef int64_t (*fn2)(void *, void *);
typedef int64_t (*fn3)(void *, void *, void *);
typedef int64_t (*fn4)(void *, void *, void *, void *);
typedef int64_t (*fn5)(void *, void *, void *, void *, void *);
typedef int64_t (*fn6)(void *, void *, void *, void *, void *, void *);
typedef int64_t (*fn7)(void *, void *, void *, void *, void *, void *, void *);

static PyObject *call(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs < 2 || nargs > 8 || !PyLong_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError, "call(function: int, *args: int | bytes), 1 to 7 args");
        return NULL;
    }
    void *fn = PyLong_AsVoidPtr(args[0]), *p[7];
    if (fn == NULL) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "call: a NULL function");
        return NULL;
    }
    for (Py_ssize_t i = 1; i < nargs; i++) {
        PyObject *o = args[i];
        if (PyBytes_CheckExact(o)) {
            p[i - 1] = PyBytes_AS_STRING(o);
        } else if (PyLong_CheckExact(o)) {
            p[i - 1] = PyLong_AsVoidPtr(o);
            if (p[i - 1] == NULL && PyErr_Occurred()) return NULL;
        } else {
            PyErr_SetString(PyExc_TypeError, "call: an argument is an address (int) or bytes");
            return NULL;
        }
    }
    int64_t r = 0;
    switch (nargs - 1) {
    case 1: r = ((fn1)fn)(p[0]); break;
    case 2: r = ((fn2)fn)(p[0], p[1]); break;
    case 3: r = ((fn3)fn)(p[0], p[1], p[2]); break;
    case 4: r = ((fn4)fn)(p[0], p[1], p[2], p[3]); break;
    case 5: r = ((fn5)fn)(p[0], p[1], p[2], p[3], p[4]); break;
    case 6: r = ((fn6)fn)(p[0], p[1], p[2], p[3], p[4], p[5]); break;
    default: r = ((fn7)fn)(p[0], p[1], p[2], p[3], p[4], p[5], p[6]); break;
    }
    return PyLong_FromLongLong(r);
}

static PyMethodDef methods[] = {
    {"put", (PyCFunction)(void (*)(void))put, METH_FASTCALL, "arrays into fixed buffers"},
    {"call", (PyCFunction)(void (*)(void))call, METH_FASTCALL, "a C function of addresses"},
    {"copies", (PyCFunction)(void (*)(void))copies, METH_FASTCALL, "new copies of arrays"},
    {"clamp", (PyCFunction)(void (*)(void))clamp, METH_FASTCALL, "minimum(maximum(x, lo), hi)"},
    {"finite", finite_all, METH_O, "a plain float64 array, every value finite"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "fo_fastcopy", NULL, -1, methods};

PyMODINIT_FUNC PyInit_fo_fastcopy(void)
{
    import_array();
    return PyModule_Create(&module);
}
"""
CFLAGS: Final = ("-O2", "-fPIC", "-shared")
#: the destination types ``put`` takes (int64 is also taken into float64)
TYPES: Final = (np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.uint8))


def _flags() -> tuple[str, ...] | None:
    include = sysconfig.get_paths().get("include")
    if not include or not (Path(include) / "Python.h").exists():
        return None
    return (*CFLAGS, f"-I{include}", f"-I{np.get_include()}")


@cache
def load() -> Any | None:
    """The extension module (built on first use), or None: copy in Python."""
    flags = _flags()
    if flags is None:
        return None
    path = native.built_source(NAME, SOURCE, flags, "the array copies", sys.version,
                               np.__version__)
    if path is None:
        return None
    try:
        loader = importlib.machinery.ExtensionFileLoader(NAME, str(path))
        found = importlib.util.spec_from_file_location(NAME, path, loader=loader)
        assert found is not None
        module = importlib.util.module_from_spec(found)
        loader.exec_module(module)
    except (ImportError, OSError) as exc:
        print(f"fo: the array copies: cannot load {path}: {exc}; copying in Python",
              file=sys.stderr, flush=True)
        return None
    return module


def address(obj: Any) -> int:
    """The address of a ctypes function or object, for :func:`load`'s ``call``."""
    if isinstance(obj, ctypes._CFuncPtr):  # type: ignore[attr-defined]
        value = ctypes.cast(obj, ctypes.c_void_p).value
        assert value is not None
        return value
    return ctypes.addressof(obj)


def spec(slots: int, *destinations: tuple[np.ndarray, int]) -> bytes:
    """``put``'s spec of ``slots`` slots of ``destinations``: per array, (an ndarray, the
    first slot it writes, and the step per slot in bytes); each a writable C-contiguous
    array of a :data:`TYPES` type, its size the item count. The caller checks that the
    ``slots`` slots fit in the buffer the arrays are views of."""
    rows: list[int] = [slots]
    for dst, step in destinations:
        if dst.dtype not in TYPES or not dst.flags.c_contiguous or not dst.flags.writeable:
            raise ValueError(f"fastcopy: a destination of {dst.dtype}, {dst.flags}")
        rows += [dst.ctypes.data, step, dst.size, dst.dtype.num]
    return np.array(rows, dtype=np.int64).tobytes()


__all__ = ["address", "load", "spec"]
