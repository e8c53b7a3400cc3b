"""The serial edge's framing compiled: C twins of ``protocol.framing.encode_frames`` and
``protocol.framing.Deframer.feed``, frame for frame and counter for counter.

How it works
------------
:data:`SOURCE` is a small CPython extension module (``_fo_wire``), built by
``hil_mock.plant_native``'s helper (gcc, cached by a hash of the source, the flags and the
interpreter's ABI, written atomically) and loaded as an extension, so a call costs what a
built-in's does (a ctypes call costs ~7 k instructions, about what the framing of a SYNC's
seven frames in Python costs). Three functions:

* ``encode(frames, seq)``: the ``(t, Record)`` list a wake-up hands to the link, framed
  as ``encode_frames`` does (header, CRC-16/CCITT-FALSE table-driven, COBS, delimiters)
  into one bytes object, and the sequence number after them; ``None`` for anything it
  does not take as given (not a list of pairs, an id or length out of range, data not
  ``bytes``): the caller then runs ``encode_frames``, which names the error.
* ``deframe(state, data, record_type, stats, names)``: ``Deframer._feed`` in one C loop
  over a read: split at the delimiters, the bounded buffer of a partial frame and the
  *discarding* state after an overflow, COBS decode, the checks in the same order (size,
  CRC, version, length), the sequence gaps and repeats; ``Record(can_id, data)`` per valid
  frame (made as its ``__init__`` makes it, without the call). The counters live in
  ``state`` (a ``bytearray`` holding the C struct), and the ones a call moved are written
  into ``stats`` under ``names`` (:data:`protocol.framing.COUNTERS`, same order).
* ``split(record_type, ids, data, stride)``: the records of one packed block, one per id
  (the quiet SYNC's feedback, ``MotorModule._boards_sample``), made as ``deframe``'s are.
* ``write_at(fd, data, deadline, spin)``: the held SYNC's wait and write (:func:`writer`):
  with the GIL released, ``clock_nanosleep`` (``TIMER_ABSTIME``, CLOCK_MONOTONIC) to
  ``spin`` s before ``deadline``, the rest spun on the clock, then one ``write``; so no
  other thread of the process (the event loop, a control answer being encoded) can hold
  the write back by holding the GIL when the sleep ends.

The frame checks, CRC and COBS are ``protocol.framing_c.CORE`` (the host's compiled
deframer builds the same C). ``protocol/`` stays pure Python and is the fallback:
:func:`encoder` and :func:`make_deframer` give the compiled twins when the module loads, else
``encode_frames`` and ``Deframer`` (``FO_NO_JIT=1``, no gcc or no Python headers, a failed
build): the same bytes, records and counters (``tests/hil_mock/test_framing_native.py``
runs both side by side on hostile streams).
"""

from __future__ import annotations

import sysconfig
from collections.abc import Callable
from functools import lru_cache
from types import ModuleType
from typing import Final

from hil_mock import plant_native
from protocol import framing, framing_c
from protocol.framing import COUNTERS, Deframer
from protocol.ids import Record

_N: Final = len(COUNTERS)
#: the state struct's int64 fields after the counters: buffered bytes, discarding,
#: expected sequence number, last sequence number (-1: none yet)
_BUF_LEN, _DISCARDING, _EXPECTED, _LAST_SEQ = range(_N, _N + 4)

SOURCE: Final = "#define PY_SSIZE_T_CLEAN\n#include <Python.h>\n" + framing_c.CORE + """
#include <errno.h>
#include <time.h>
#include <unistd.h>

typedef struct {
    int64_t counters[N_COUNTERS];
    int64_t buf_len;
    int64_t discarding;
    int64_t expected;   /* -1: none yet */
    int64_t last_seq;   /* -1: none yet */
    uint8_t buf[MAX_ENC + 8];
} state_t;

static PyObject *s_can_id, *s_data;

static PyObject *encode(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) { PyErr_SetString(PyExc_TypeError, "encode(frames, seq)"); return NULL; }
    PyObject *frames = args[0];
    long seq = PyLong_AsLong(args[1]);
    if (seq == -1 && PyErr_Occurred()) return NULL;
    if (!PyList_Check(frames) || seq < 0 || seq > 255) Py_RETURN_NONE;
    Py_ssize_t count = PyList_GET_SIZE(frames);
    PyObject *out = PyBytes_FromStringAndSize(NULL, count * (MAX_ENC + 1));
    if (!out) return NULL;
    uint8_t *o = (uint8_t *)PyBytes_AS_STRING(out);
    uint8_t body[HEAD + MAX_DATA + 2];
    Py_ssize_t used = 0;
    for (Py_ssize_t f = 0; f < count; f++) {
        PyObject *item = PyList_GET_ITEM(frames, f);
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) != 2) goto python;
        PyObject *record = PyTuple_GET_ITEM(item, 1);
        PyObject *id = PyObject_GetAttr(record, s_can_id);
        if (!id) goto python;
        long can_id = PyLong_Check(id) ? PyLong_AsLong(id) : -1;
        Py_DECREF(id);
        if (can_id < 0 || can_id > 0x7FF) goto python;
        PyObject *data = PyObject_GetAttr(record, s_data);
        if (!data) goto python;
        if (!PyBytes_CheckExact(data) || PyBytes_GET_SIZE(data) > MAX_DATA) {
            Py_DECREF(data);
            goto python;
        }
        Py_ssize_t n = PyBytes_GET_SIZE(data);
        body[0] = VERSION << 4; body[1] = (uint8_t)seq;
        body[2] = (uint8_t)(can_id & 0xFF); body[3] = (uint8_t)(can_id >> 8);
        body[4] = (uint8_t)n;
        memcpy(body + HEAD, PyBytes_AS_STRING(data), (size_t)n);
        Py_DECREF(data);
        uint16_t crc = crc16(body, HEAD + n);
        body[HEAD + n] = (uint8_t)(crc >> 8); body[HEAD + n + 1] = (uint8_t)(crc & 0xFF);
        used += cobs_encode(body, HEAD + n + 2, o + used);
        seq = (seq + 1) & 0xFF;
    }
    if (_PyBytes_Resize(&out, used) < 0) return NULL;
    return Py_BuildValue("(Nl)", out, seq);
python:  /* anything not as given: encode_frames decides (and names the error) */
    PyErr_Clear();
    Py_DECREF(out);
    Py_RETURN_NONE;
}

/* Record(can_id, data): a frozen slots dataclass without __post_init__ is made as its
   __init__ makes it (object.__new__, then each slot set past its frozen __setattr__),
   through its slots' descriptors; any other type is called. */
static PyTypeObject *r_type;
static PyObject *r_can_id, *r_data;

static PyObject *make_record(PyObject *type, PyObject *id, PyObject *data) {
    if ((PyTypeObject *)type != r_type) {
        Py_CLEAR(r_can_id); Py_CLEAR(r_data); r_type = NULL;
        PyObject *a = PyObject_GetAttr(type, s_can_id), *b = PyObject_GetAttr(type, s_data);
        PyObject *post = PyObject_GetAttrString(type, "__post_init__");
        if (!post) PyErr_Clear();
        if (a && b && !post && PyType_Check(type) && Py_IS_TYPE(a, &PyMemberDescr_Type) &&
                Py_IS_TYPE(b, &PyMemberDescr_Type) &&
                ((PyTypeObject *)type)->tp_new == PyBaseObject_Type.tp_new) {
            r_can_id = a; r_data = b; r_type = (PyTypeObject *)type;
        } else {
            Py_XDECREF(a); Py_XDECREF(b); Py_XDECREF(post);
            PyErr_Clear();
            return PyObject_CallFunctionObjArgs(type, id, data, NULL);
        }
    }
    PyObject *record = r_type->tp_alloc(r_type, 0);
    if (!record) return NULL;
    if (Py_TYPE(r_can_id)->tp_descr_set(r_can_id, record, id) < 0 ||
            Py_TYPE(r_data)->tp_descr_set(r_data, record, data) < 0) {
        Py_DECREF(record);
        return NULL;
    }
    return record;
}

/* One delimited chunk (a partial frame prepended by the caller), checked as
   Deframer._feed does; a new Record, Py_None (counted and skipped) or NULL (an error). */
static PyObject *one_frame(state_t *s, const uint8_t *chunk, Py_ssize_t n,
                           PyObject *record_type) {
    uint8_t frame[MAX_ENC];
    if (check_frame(chunk, n, frame, s->counters, &s->expected, &s->last_seq) < 0)
        Py_RETURN_NONE;
    int64_t can_id = frame[2] | (frame[3] << 8), length = frame[4];
    s->counters[FRAMES]++;
    PyObject *id = PyLong_FromLongLong(can_id);
    if (!id) return NULL;
    PyObject *data = PyBytes_FromStringAndSize((const char *)frame + HEAD, length);
    if (!data) { Py_DECREF(id); return NULL; }
    PyObject *record = make_record(record_type, id, data);
    Py_DECREF(id);
    Py_DECREF(data);
    return record;
}

static PyObject *deframe(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5 || !PyByteArray_Check(args[0]) || !PyDict_Check(args[3]) ||
            !PyTuple_Check(args[4]) || PyTuple_GET_SIZE(args[4]) != N_COUNTERS ||
            PyByteArray_GET_SIZE(args[0]) != (Py_ssize_t)sizeof(state_t)) {
        PyErr_SetString(PyExc_TypeError, "deframe(state, data, record_type, stats, names)");
        return NULL;
    }
    state_t *s = (state_t *)PyByteArray_AS_STRING(args[0]);
    PyObject *record_type = args[2], *stats = args[3], *names = args[4];
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0) return NULL;
    const uint8_t *data = (const uint8_t *)view.buf;
    Py_ssize_t n = view.len, start = 0;
    int64_t before[N_COUNTERS];
    memcpy(before, s->counters, sizeof(before));
    PyObject *records = PyList_New(0);
    if (!records) goto fail;
    s->counters[BYTES] += n;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (data[i]) continue;
        const uint8_t *chunk = data + start;
        Py_ssize_t len = i - start;
        start = i + 1;
        if (s->discarding) { s->discarding = 0; continue; }
        if (s->buf_len) {
            /* the partial frame and this chunk; over MAX_ENC is oversize whatever it holds */
            if (s->buf_len + len <= MAX_ENC) {
                memcpy(s->buf + s->buf_len, chunk, (size_t)len);
                chunk = s->buf;
            } else {
                chunk = NULL;
            }
            len += s->buf_len;
            s->buf_len = 0;
        }
        if (!chunk) { s->counters[OVERSIZE]++; continue; }
        PyObject *record = one_frame(s, chunk, len, record_type);
        if (!record) goto fail;
        if (record != Py_None && PyList_Append(records, record) < 0) {
            Py_DECREF(record);
            goto fail;
        }
        Py_DECREF(record);
    }
    Py_ssize_t rest = n - start;
    if (rest && !s->discarding) {
        if (s->buf_len + rest > MAX_ENC) {
            s->counters[OVERSIZE]++;
            s->buf_len = 0;
            s->discarding = 1;
        } else {
            memcpy(s->buf + s->buf_len, data + start, (size_t)rest);
            s->buf_len += rest;
        }
    }
    PyBuffer_Release(&view);
    for (int k = 0; k < N_COUNTERS; k++) {
        if (s->counters[k] == before[k]) continue;
        PyObject *value = PyLong_FromLongLong(s->counters[k]);
        if (!value || PyDict_SetItem(stats, PyTuple_GET_ITEM(names, k), value) < 0) {
            Py_XDECREF(value);
            Py_DECREF(records);
            return NULL;
        }
        Py_DECREF(value);
    }
    return records;
fail:
    PyBuffer_Release(&view);
    Py_XDECREF(records);
    return NULL;
}

/* split(record_type, ids, data, stride): Record(ids[k], data[k * stride:(k + 1) * stride])
   for each k, as a list (the boards' feedback records of a SYNC from one packed block). */
static PyObject *split(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4 || !PyTuple_Check(args[1]) || !PyBytes_Check(args[2]) ||
            !PyLong_Check(args[3])) {
        PyErr_SetString(PyExc_TypeError, "split(record_type, ids, data, stride)");
        return NULL;
    }
    Py_ssize_t n = PyTuple_GET_SIZE(args[1]), stride = PyLong_AsSsize_t(args[3]);
    if (stride < 0 || n * stride != PyBytes_GET_SIZE(args[2])) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "split: data is not len(ids) * stride bytes");
        return NULL;
    }
    const char *data = PyBytes_AS_STRING(args[2]);
    PyObject *records = PyList_New(n);
    if (!records) return NULL;
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *chunk = PyBytes_FromStringAndSize(data + k * stride, stride);
        if (!chunk) { Py_DECREF(records); return NULL; }
        PyObject *record = make_record(args[0], PyTuple_GET_ITEM(args[1], k), chunk);
        Py_DECREF(chunk);
        if (!record) { Py_DECREF(records); return NULL; }
        PyList_SET_ITEM(records, k, record);
    }
    return records;
}

static double monotonic(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

/* write_at(fd, data, deadline, spin): with the GIL released, sleep (clock_nanosleep,
   TIMER_ABSTIME, CLOCK_MONOTONIC: time.monotonic's clock) to spin s before deadline, spin
   to deadline, write(fd, data) once; (bytes written or -1, errno or 0, the clock just
   before the write). Never writes before deadline. */
static PyObject *write_at(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "write_at(fd, data, deadline, spin)");
        return NULL;
    }
    long fd = PyLong_AsLong(args[0]);
    double deadline = PyFloat_AsDouble(args[2]), spin = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    if (fd < 0 || fd > INT_MAX) {
        PyErr_SetString(PyExc_ValueError, "write_at: not a file descriptor");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0) return NULL;
    ssize_t n;
    int err = 0;
    double before;
    Py_BEGIN_ALLOW_THREADS
    double wake = deadline - spin;
    if (wake > monotonic()) {
        struct timespec ts;
        ts.tv_sec = (time_t)wake;
        ts.tv_nsec = (long)((wake - (double)ts.tv_sec) * 1e9);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
    }
    while ((before = monotonic()) < deadline) {}
    n = write((int)fd, view.buf, (size_t)view.len);
    if (n < 0) err = errno;
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&view);
    return Py_BuildValue("(nid)", (Py_ssize_t)n, err, before);
}

static PyObject *state_size(PyObject *self, PyObject *unused) {
    return PyLong_FromSsize_t((Py_ssize_t)sizeof(state_t));
}

static PyMethodDef methods[] = {
    {"encode", (PyCFunction)(void (*)(void))encode, METH_FASTCALL, "encode(frames, seq)"},
    {"deframe", (PyCFunction)(void (*)(void))deframe, METH_FASTCALL,
     "deframe(state, data, record_type, stats, names)"},
    {"split", (PyCFunction)(void (*)(void))split, METH_FASTCALL,
     "split(record_type, ids, data, stride)"},
    {"write_at", (PyCFunction)(void (*)(void))write_at, METH_FASTCALL,
     "write_at(fd, data, deadline, spin)"},
    {"state_size", state_size, METH_NOARGS, "bytes of a deframer's state"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fo_wire", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fo_wire(void) {
    make_table();
    s_can_id = PyUnicode_InternFromString("can_id");
    s_data = PyUnicode_InternFromString("data");
    if (!s_can_id || !s_data) return NULL;
    return PyModule_Create(&module);
}
"""

#: an extension is built for one interpreter: its ABI and headers go into the flags (and
#: so into the library's name)
CFLAGS: Final = ("-O2", "-fPIC", "-shared", f"-I{sysconfig.get_paths()['include']}",
                 f"-DFO_ABI={sysconfig.get_config_var('SOABI')}")

Frames = list[tuple[float, Record]]
#: ``(frames, seq) -> (wire bytes, sequence number after them)``
Encoder = Callable[[Frames, int], tuple[bytes, int]]
#: ``(fd, data, deadline, spin_s) -> (bytes written or -1, errno or 0, the clock just before
#: the write)``
WriteAt = Callable[[int, bytes, float, float], tuple[int, int, float]]


@lru_cache(maxsize=1)
def load() -> ModuleType | None:
    """The compiled module (built on first use), or None: run ``protocol.framing``."""
    path = plant_native.built("wire", SOURCE, CFLAGS)
    return None if path is None else plant_native.extension_module("_fo_wire", path)


class CDeframer:
    """``protocol.framing.Deframer.feed`` in C: the same records, counters (``stats``, the
    same dict of :data:`~protocol.framing.COUNTERS`) and ``last_seq``."""

    def __init__(self, wire: ModuleType) -> None:
        self._deframe = wire.deframe
        self._state = bytearray(wire.state_size())
        self._fields = memoryview(self._state).cast("q")
        self._fields[_EXPECTED] = self._fields[_LAST_SEQ] = -1
        self.stats: dict[str, int] = dict.fromkeys(COUNTERS, 0)

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the newest valid frame (None before any)."""
        seq = self._fields[_LAST_SEQ]
        return None if seq < 0 else seq

    def reset(self) -> None:
        """Forget any partial frame and the sequence (e.g. after the port reopened)."""
        fields = self._fields
        fields[_BUF_LEN] = fields[_DISCARDING] = 0
        fields[_EXPECTED] = -1

    def feed(self, data: bytes) -> list[Record]:
        """Consume ``data``; return the valid records completed by it, in order."""
        records: list[Record] = self._deframe(self._state, data, Record, self.stats, COUNTERS)
        return records


def make_deframer() -> Deframer | CDeframer:
    """The compiled deframer if the module loads, else ``protocol.framing.Deframer``."""
    wire = load()
    return Deframer() if wire is None else CDeframer(wire)


def encoder() -> Encoder:
    """``encode(frames, seq)``: the compiled framing of the ``(t, Record)`` list, with
    ``protocol.framing.encode_frames`` where it declines (or where it is not compiled)."""
    wire = load()

    def python(frames: Frames, seq: int) -> tuple[bytes, int]:
        return framing.encode_frames([record for _, record in frames], seq)

    if wire is None:
        return python
    compiled = wire.encode

    def encode(frames: Frames, seq: int) -> tuple[bytes, int]:
        out: tuple[bytes, int] | None = compiled(frames, seq)
        return python(frames, seq) if out is None else out

    return encode


def writer() -> WriteAt | None:
    """``write_at(fd, data, deadline, spin_s)``: sleep to ``deadline`` (``time.monotonic()``
    s; its last ``spin_s`` spun) and write ``data`` to ``fd`` once, all with the GIL
    released; None where the module is not compiled (the caller sleeps and writes in
    Python)."""
    wire = load()
    return None if wire is None else wire.write_at


def splitter(ids: tuple[int, ...], stride: int) -> Callable[[bytes], list[Record]]:
    """``split(data)``: ``Record(ids[k], data[k * stride:(k + 1) * stride])`` for each k
    (the boards' records of one packed feedback block), made in C where the module loads;
    ``data`` not ``bytes`` (TypeError) or not ``len(ids) * stride`` of them (ValueError):
    refused, either way."""
    wire = load()
    if wire is None:
        slices = [slice(k * stride, (k + 1) * stride) for k in range(len(ids))]
        size = len(ids) * stride

        def split(data: bytes) -> list[Record]:
            if type(data) is not bytes:
                raise TypeError("split: data is not bytes")
            if len(data) != size:
                raise ValueError("split: data is not len(ids) * stride bytes")
            return list(map(Record, ids, map(data.__getitem__, slices)))

        return split
    compiled = wire.split
    return lambda data: compiled(Record, ids, data, stride)


__all__ = ["CDeframer", "Encoder", "WriteAt", "encoder", "load", "make_deframer", "splitter",
           "writer"]
