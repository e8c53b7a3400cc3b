"""The plant's substep loop (and the SYNC's feedback packing) compiled with gcc, cached on
disk, called as a CPython extension (through ctypes where it cannot be built).

How it works
------------
:data:`SOURCE` is the C twin of the numpy loop in :meth:`hil_mock.plant.Plant.step`:
the same operations in the same order per axis, in IEEE double precision, with
``-ffp-contract=off`` (no fused multiply-add) and no fast-math, and ``max``/``min``
written as the comparisons numpy's ``maximum``/``minimum`` make for numbers, so both
give the same bits (``tests/hil_mock/test_plant.py`` steps them side by side). One
call steps every axis: about a microsecond instead of ~60 numpy calls on 24-element
arrays (``docs/emulator.md``, "Measured"). ``fo_feedback_pack`` is the C twin of
:meth:`hil_mock.firmware.FeedbackBlock.pack`'s numpy (tested side by side too);
``fo_sync_readout`` is the read-out and the packing in one call (the module's SYNC).

The library is named by a hash of the source and the flags (a changed source is a new
file, never a stale one). It is built on first use: gcc writes a temporary file inside
the cache directory, which is renamed onto the final name (atomic: two processes
building at once each write a whole library, the last rename wins). Cache directory:
``$FO_CACHE_DIR/hil_mock``, else ``$XDG_CACHE_HOME/formable-object/hil_mock``, else
``~/.cache/formable-object/hil_mock``. ``FO_NO_JIT=1``, no gcc, or a failed build:
:func:`load` returns None and the plant steps with numpy (same results, slower).
``FO_NO_BUILD=1``: the cached library is used when it is there, never built.

The same C is built twice over: as the extension ``_fo_plant`` (:data:`EXT_SOURCE`: the
functions and a ``METH_FASTCALL`` wrapper each, the interpreter's headers and ABI in the
flags), whose calls cost what a built-in's does, and as a plain library for ctypes, the
fallback where the extension cannot be built (no Python headers): a ctypes call costs
~12 k instructions, so the module's two a SYNC (the step and the read-out) were ~6 % of a
held real-time SYNC. Both take the arguments :attr:`Compiled.arguments` made once
(Python ints and floats for the extension, ctypes objects for the library): the same
functions, flags and bits either way.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sysconfig
import tempfile
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")
#: rows of the per-axis constant table the kernel reads (``Plant._kernel_table``).
CONSTANT_ROWS = ("keep_i", "avg_i", "emf_r", "vs_r", "gkF", "g_m", "keep_vu", "fg", "g_j",
                 "keep_vz", "gK", "inv_den", "k1", "k2", "s1", "s2", "hb", "k", "T0", "cc2",
                 "zl", "fast", "limit")
#: rows of the state block: current, cable at the drum and its speed, cable at the joint
#: and its speed.
STATE_ROWS = ("i", "u", "vu", "z", "vz")

#: rows of the sensor constant table (``Plant._sensor_table``).
SENSOR_ROWS = ("enc_offset", "enc_gain", "sigma_counts", "current_noise", "inv_lsb", "lsb",
               "motor_cpr_per_m")

SOURCE = r"""
/* Plant substeps and SYNC read-outs for n axes: see hil_mock/plant.py (Plant.step,
   Plant.sample) for the physics and the sensors. */
#include <math.h>
#include <stdint.h>
#define MAX(a, b) ((b) > (a) ? (b) : (a))
#define MIN(a, b) ((b) < (a) ? (b) : (a))

void fo_plant_step(long n, long n_sub, double h, const double *K, double *S,
                   const double *cmd, const double *freev, const double *fext)
{
    for (long a = 0; a < n; a++) {
        const double keep_i = K[0 * n + a], avg_i = K[1 * n + a], emf_r = K[2 * n + a],
            vs_r = K[3 * n + a], gkF = K[4 * n + a], g_m = K[5 * n + a],
            keep_vu = K[6 * n + a], fg = K[7 * n + a], g_j = K[8 * n + a],
            keep_vz = K[9 * n + a], gK = K[10 * n + a], inv_den = K[11 * n + a],
            k1 = K[12 * n + a], k2 = K[13 * n + a], s1 = K[14 * n + a], s2 = K[15 * n + a],
            hb = K[16 * n + a], k = K[17 * n + a], T0 = K[18 * n + a], cc2 = K[19 * n + a],
            zl = K[20 * n + a], fast = K[21 * n + a], lim = K[22 * n + a];
        const double c = MIN(MAX(cmd[a], -lim), lim);
        const double fr = freev[a], gfext = g_j * fext[a];
        double i = S[a], u = S[n + a], vu = S[2 * n + a], z = S[3 * n + a], vz = S[4 * n + a];
        for (long s = 0; s < n_sub; s++) {
            double tgt = c;
            if ((vu < 0 ? -vu : vu) >= fast) {  /* the supply clamp against the back-EMF */
                const double e = vu * emf_r;
                tgt = MIN(MAX(c, -vs_r - e), vs_r - e);
            }
            const double di = i - tgt;
            const double i_mean = tgt + di * avg_i;
            i = tgt + di * keep_i;
            const double x = u - z;
            const double xe = x - MIN(MAX(x, -hb), hb);
            const double kx = k * xe;
            double ta = T0 + kx, tb = T0 - kx;
            if (ta < 0.0) ta = 0.0;
            if (tb < 0.0) tb = 0.0;
            double dtn = ta - tb;
            if (xe != 0.0) dtn = dtn + cc2 * (vu - vz);
            const double au = vu * keep_vu + gkF * i_mean - g_m * dtn;
            vu = (au - MIN(MAX(au, -fg), fg)) * fr;
            double v0 = vz * keep_vz + gfext + g_j * dtn;
            int hit = 0;
            if ((z < 0 ? -z : z) + h * (v0 < 0 ? -v0 : v0) > zl) {
                const double zp = z + h * v0;
                const double beyond = zp - MIN(MAX(zp, -zl), zl);
                if (beyond != 0.0) {
                    hit = 1;
                    v0 = v0 - gK * (z - (beyond > 0.0 ? zl : -zl));
                }
            }
            double vk = v0 - MIN(MAX(v0, ta * -k2 + tb * -k1), ta * k1 + tb * k2);
            if (vz == 0.0 && ta * -s2 + tb * -s1 <= v0 && v0 <= ta * s1 + tb * s2) vk = 0.0;
            vz = hit ? vk * inv_den : vk;
            u = u + h * vu;
            z = z + h * vz;
        }
        S[a] = i; S[n + a] = u; S[2 * n + a] = vu; S[3 * n + a] = z; S[4 * n + a] = vz;
    }
}

/* AS5040 words, motor counts and measured currents (no magnet loss, no parity fault,
   every axis quantised): noise[0..n) the encoders', noise[n..2n) the currents'. */
void fo_plant_sample(long n, const double *C, const double *S, const double *slip,
                     const double *u0, const uint16_t *status, const uint16_t *angle_word,
                     const double *noise, uint16_t *words, int64_t *counts, double *current,
                     double *peak)
{
    /* peak[0]: the largest |current| read (NaN if any reading is NaN: numpy's max) */
    double m = 0.0;
    int nan_seen = 0;
    for (long a = 0; a < n; a++) {
        const double raw = C[a] + S[3 * n + a] * C[n + a] + C[2 * n + a] * noise[a];
        words[a] = angle_word[(int64_t)floor(raw) & 0x3FF] ^ status[a];
        const double i = nearbyint((S[a] + C[3 * n + a] * noise[n + a]) * C[4 * n + a])
            * C[5 * n + a];
        current[a] = i;
        if (isnan(i))
            nan_seen = 1;
        else if (fabs(i) > m)
            m = fabs(i);
        counts[a] = (int64_t)floor((S[n + a] + slip[a] - u0[a]) * C[6 * n + a]);
    }
    peak[0] = nan_seen ? NAN : m;
}

/* The Feedback records' data of every board at one SYNC (hil_mock.firmware.FeedbackBlock):
   per board the 16-bit header, then its axes' words, motor counts (wrapped to 16 bits) and
   currents (clamped to +-32 A, scaled, rounded half to even; a NaN gives 0, as numpy's casts
   through int64 do on x86-64). */
void fo_feedback_pack(long boards, long axes, long head, double scale, const uint16_t *words,
                      const int64_t *counts, const double *current, uint16_t *out)
{
    for (long b = 0; b < boards; b++) {
        uint16_t *o = out + b * (1 + 3 * axes);
        o[0] = (uint16_t)head;
        for (long a = 0; a < axes; a++) {
            const long k = b * axes + a;
            o[1 + a] = words[k];
            o[1 + axes + a] = (uint16_t)counts[k];
            const double c = nearbyint(MIN(MAX(current[k], -32.0), 32.0) * scale);
            o[1 + 2 * axes + a] = isnan(c) ? 0 : (uint16_t)(int64_t)c;
        }
    }
}

/* One SYNC's read-out and its feedback packing in one call (a ctypes call costs more than
   either): fo_plant_sample, then fo_feedback_pack of the readings it wrote. */
void fo_sync_readout(long n, const double *C, const double *S, const double *slip,
                     const double *u0, const uint16_t *status, const uint16_t *angle_word,
                     const double *noise, uint16_t *words, int64_t *counts, double *current,
                     double *peak, long boards, long axes, long head, double scale,
                     uint16_t *out)
{
    fo_plant_sample(n, C, S, slip, u0, status, angle_word, noise, words, counts, current,
                    peak);
    fo_feedback_pack(boards, axes, head, scale, words, counts, current, out);
}
"""

#: the extension: the C above with a wrapper per function taking its arguments as Python
#: ints (``l``: a C long; ``p``: an address) and floats (``d``), checked by type and count
EXT_SOURCE = "#define PY_SSIZE_T_CLEAN\n#include <Python.h>\n" + SOURCE + r"""
typedef union { long l; double d; void *p; } arg_t;

static int parse(PyObject *const *args, Py_ssize_t nargs, const char *sig, arg_t *out) {
    Py_ssize_t n = (Py_ssize_t)strlen(sig);
    if (nargs != n) {
        PyErr_Format(PyExc_TypeError, "%zd arguments given, %zd taken", nargs, n);
        return -1;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *v = args[k];
        if (sig[k] == 'd') {
            if (!PyFloat_CheckExact(v)) goto bad;
            out[k].d = PyFloat_AS_DOUBLE(v);
        } else {
            if (!PyLong_CheckExact(v)) goto bad;
            if (sig[k] == 'l') out[k].l = PyLong_AsLong(v);
            else out[k].p = PyLong_AsVoidPtr(v);
            if (PyErr_Occurred()) return -1;
        }
        continue;
    bad:
        PyErr_Format(PyExc_TypeError, "argument %zd: %s expected", k,
                     sig[k] == 'd' ? "float" : "int");
        return -1;
    }
    return 0;
}

static PyObject *step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    arg_t a[8];
    if (parse(args, nargs, "lldppppp", a) < 0) return NULL;
    fo_plant_step(a[0].l, a[1].l, a[2].d, a[3].p, a[4].p, a[5].p, a[6].p, a[7].p);
    Py_RETURN_NONE;
}

static PyObject *sample(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    arg_t a[12];
    if (parse(args, nargs, "lppppppppppp", a) < 0) return NULL;
    fo_plant_sample(a[0].l, a[1].p, a[2].p, a[3].p, a[4].p, a[5].p, a[6].p, a[7].p, a[8].p,
                    a[9].p, a[10].p, a[11].p);
    Py_RETURN_NONE;
}

static PyObject *pack(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    arg_t a[8];
    if (parse(args, nargs, "llldpppp", a) < 0) return NULL;
    fo_feedback_pack(a[0].l, a[1].l, a[2].l, a[3].d, a[4].p, a[5].p, a[6].p, a[7].p);
    Py_RETURN_NONE;
}

static PyObject *readout(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    arg_t a[17];
    if (parse(args, nargs, "lpppppppppppllldp", a) < 0) return NULL;
    fo_sync_readout(a[0].l, a[1].p, a[2].p, a[3].p, a[4].p, a[5].p, a[6].p, a[7].p, a[8].p,
                    a[9].p, a[10].p, a[11].p, a[12].l, a[13].l, a[14].l, a[15].d, a[16].p);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))step, METH_FASTCALL, "fo_plant_step"},
    {"sample", (PyCFunction)(void (*)(void))sample, METH_FASTCALL, "fo_plant_sample"},
    {"pack", (PyCFunction)(void (*)(void))pack, METH_FASTCALL, "fo_feedback_pack"},
    {"readout", (PyCFunction)(void (*)(void))readout, METH_FASTCALL, "fo_sync_readout"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fo_plant", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fo_plant(void) { return PyModule_Create(&module); }
"""
#: the extension's flags: the library's, and the interpreter's headers and ABI (so also
#: its name: an extension is built for one interpreter)
EXT_CFLAGS = (*CFLAGS, f"-I{sysconfig.get_paths()['include']}",
              f"-DFO_ABI={sysconfig.get_config_var('SOABI')}")

#: ``step(n, n_sub, h, constants_ptr, state_ptr, cmd_ptr, free_ptr, fext_ptr)``, each as
#: :attr:`Compiled.arguments` makes it
Kernel = Callable[..., None]
#: ``sample(n, sensors_ptr, state_ptr, slip_ptr, u0_ptr, status_ptr, angle_word_ptr,
#: noise_ptr, words_ptr, counts_ptr, current_ptr, peak_ptr)``
Sampler = Callable[..., None]
#: ``pack(boards, axes, head, scale, words_ptr, counts_ptr, current_ptr, out_ptr)``
Packer = Callable[..., None]
#: ``readout(*sample arguments, boards, axes, head, scale, out_ptr)``: ``sample``, then
#: ``pack`` of the readings it wrote, in one call
Readout = Callable[..., None]


def ctypes_arguments(*values: Any) -> tuple[Any, ...]:
    """Ready-made arguments of a library function called through ctypes without
    ``argtypes``: a Python int as a C long, a float as a double, an array (numpy's) as its
    data's address."""
    out: list[Any] = []
    for value in values:
        if isinstance(value, float):
            out.append(ctypes.c_double(value))
        elif isinstance(value, int):
            out.append(ctypes.c_long(value))
        else:
            out.append(ctypes.c_void_p(int(value.ctypes.data)))
    return tuple(out)


def extension_arguments(*values: Any) -> tuple[Any, ...]:
    """Ready-made arguments of an extension function: a float (a subclass too, numpy's
    float64: the extension takes exact floats and ints) as a Python float, an int (or bool)
    as a Python int, an array (numpy's) as its data's address (an int)."""
    return tuple(float(value) if isinstance(value, float) else int(value)
                 if isinstance(value, int) else int(value.ctypes.data) for value in values)


class Compiled(NamedTuple):
    """The compiled functions: the plant's step and read-out, the feedback packer, and the
    read-out and packer in one call; ``arguments(*values)`` makes their arguments (ints,
    floats and numpy arrays, whose memory must outlive them)."""

    step: Kernel
    sample: Sampler
    pack: Packer
    readout: Readout
    arguments: Callable[..., tuple[Any, ...]]


def cache_dir() -> Path:
    """Where the compiled kernel lives (FO_CACHE_DIR, XDG_CACHE_HOME, ~/.cache)."""
    root = os.environ.get("FO_CACHE_DIR")
    if root:
        return Path(root) / "hil_mock"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "formable-object" / "hil_mock"


def library_path(stem: str = "plant", source: str = SOURCE,
                 flags: tuple[str, ...] = CFLAGS) -> Path:
    """A library's file: ``stem`` and a hash of its source and flags."""
    key = hashlib.sha256((source + " ".join(flags)).encode()).hexdigest()[:16]
    return cache_dir() / f"{stem}_{key}.so"


def build(path: Path, source: str = SOURCE, flags: tuple[str, ...] = CFLAGS) -> None:
    """Compile ``source`` to ``path`` (atomically); OSError or CalledProcessError on
    failure."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "source.c"
        src.write_text(source)
        fd, out = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        os.close(fd)
        try:
            subprocess.run(["gcc", *flags, str(src), "-o", out, "-lm"], check=True,
                           capture_output=True, timeout=120)
            os.replace(out, path)
        finally:
            Path(out).unlink(missing_ok=True)


def extension_module(name: str, path: Path) -> ModuleType | None:
    """The CPython extension ``name`` built at ``path``, imported; None if it will not load."""
    try:
        loader = importlib.machinery.ExtensionFileLoader(name, str(path))
        spec = importlib.util.spec_from_file_location(name, path, loader=loader)
        assert spec is not None
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
    except ImportError:
        return None
    return module


def built(stem: str, source: str, flags: tuple[str, ...]) -> Path | None:
    """The cached library of ``source`` (built on first use), or None: ``FO_NO_JIT=1``, or
    not cached and ``FO_NO_BUILD=1``, no gcc or a failed build (see top)."""
    if os.environ.get("FO_NO_JIT", "") == "1":
        return None
    path = library_path(stem, source, flags)
    if not path.exists():
        if os.environ.get("FO_NO_BUILD", "") == "1" or shutil.which("gcc") is None:
            return None
        try:
            build(path, source, flags)
        except (OSError, subprocess.SubprocessError):
            return None
    return path


@lru_cache(maxsize=2)
def load(extension: bool = True) -> Compiled | None:
    """The compiled functions, built on first use: the extension (unless not ``extension``),
    else the library through ctypes; None where neither can be had (see top)."""
    path = built("plantx", EXT_SOURCE, EXT_CFLAGS) if extension else None
    ext = None if path is None else extension_module("_fo_plant", path)
    if ext is not None:
        return Compiled(ext.step, ext.sample, ext.pack, ext.readout, extension_arguments)
    path = built("plant", SOURCE, CFLAGS)
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError:
        return None
    # called every tick or SYNC with fixed buffers: no ``argtypes`` (their conversions cost
    # more than the C), the callers pass ready-made ctypes objects (``arguments``)
    step = lib.fo_plant_step
    step.restype = None
    sample = lib.fo_plant_sample
    sample.restype = None
    pack = lib.fo_feedback_pack
    pack.restype = None
    readout = lib.fo_sync_readout
    readout.restype = None
    return Compiled(step, sample, pack, readout, ctypes_arguments)
