/* The boards' supervision of one SYNC's readings, all boards in one call: the C twin of
   hil_mock.firmware.BoardFirmware._supervise (a CPython extension, _fo_supervise; built and
   loaded by hil_mock/supervision_native.py).

   How it works. supervise(boards, words, counts, currents, now, setup) reads every board's
   supervision state where the Python reference keeps it (the board's own attributes: the
   lists _invalid_run, _last_motor, setpoints, _swing_lo, _swing_hi, modes, _over_current,
   _stuck_since, _limits, _stuck_s and the scalars state, powered, _invalid_any,
   _supervising, _limit_min) and the module's readings (numpy buffers: uint16 words, int64
   motor counts, float64 currents, board after board), and runs _supervise's steps on them
   in the same order with the same arithmetic (IEEE doubles, no fused multiply-add): the
   encoder-invalid runs, the new last motor counts, the holding-still return, then per axis
   the over-current count and the stuck motor's swing window and timer. It writes what
   _supervise writes (list items set to the very objects Python would store: the setpoint's
   float, now's float, small ints) and returns the fault events _supervise would raise, as
   (kind, axis, detail) with kind 0 encoder invalid, 1 over-current, 2 motor stuck, for the
   caller to raise in order through the board (BoardFirmware.raise_found): the latching,
   the lifecycle move and its heartbeat stay in Python. Boards are independent, so all
   boards first, then the raising, gives what each board's _supervise gives in turn.

   Two passes: the first checks every board's state is of the kinds the Python code makes
   (exact lists of the axis count, floats, ints, None, True / False, no NaN setpoint, finite
   currents); if anything is not, nothing is touched and False is returned (the caller runs
   the Python reference). Then the second pass runs. Returns None when every board answered
   the SYNC and none raised anything (the usual case), else a list per board: None (the
   board does not answer SYNC: powered off, booting or stopped) or its event tuples. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#define MAX_AXES 64

enum { L_RUN, L_LAST, L_SETPOINTS, L_LO, L_HI, L_MODES, L_OVER, L_SINCE, L_LIMITS, L_STUCK_S,
       N_LISTS };
enum { A_STATE = N_LISTS, A_POWERED, A_INVALID_ANY, A_SUPERVISING, A_LIMIT_MIN, N_ATTRS };
static const char *const ATTR_NAMES[N_ATTRS] = {
    "_invalid_run", "_last_motor", "setpoints", "_swing_lo", "_swing_hi", "modes",
    "_over_current", "_stuck_since", "_limits", "_stuck_s",
    "state", "powered", "_invalid_any", "_supervising", "_limit_min"};
static PyObject *names[N_ATTRS];

enum { KIND_ENCODER, KIND_OVER_CURRENT, KIND_STUCK };

/* setup: the constants of hil_mock.firmware, passed once per call as one tuple */
typedef struct {
    const uint8_t *valid;              /* 65536 bytes: 1 where a word is valid */
    PyObject *operational, *booting, *stopped;
    long encoder_samples, over_samples, current_mode;
    double over_margin, stuck_share, swing;
} setup_t;

typedef struct {
    PyObject *a[N_ATTRS];  /* new references */
} board_t;

typedef struct {
    int kind;
    Py_ssize_t axis;
    long long detail;
} event_t;

static void release(board_t *b, Py_ssize_t count) {
    for (Py_ssize_t k = 0; k < count; k++)
        for (int i = 0; i < N_ATTRS; i++) Py_CLEAR(b[k].a[i]);
}

static int float_list(PyObject *list, Py_ssize_t n, int no_nan) {
    if (!PyList_CheckExact(list) || PyList_GET_SIZE(list) != n) return 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(list, i);
        if (!PyFloat_CheckExact(v) || (no_nan && isnan(PyFloat_AS_DOUBLE(v)))) return 0;
    }
    return 1;
}

static int int_list(PyObject *list, Py_ssize_t n) {
    if (!PyList_CheckExact(list) || PyList_GET_SIZE(list) != n) return 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(list, i);
        if (!PyLong_CheckExact(v)) return 0;
        int overflow;
        PyLong_AsLongLongAndOverflow(v, &overflow);
        if (overflow) return 0;
    }
    return 1;
}

static int since_list(PyObject *list, Py_ssize_t n) {
    if (!PyList_CheckExact(list) || PyList_GET_SIZE(list) != n) return 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(list, i);
        if (v != Py_None && !PyFloat_CheckExact(v)) return 0;
    }
    return 1;
}

static int is_bool(PyObject *v) { return v == Py_True || v == Py_False; }

/* first pass: the board's attributes, checked; 0 where the kernel does not take them */
static int load_board(PyObject *board, Py_ssize_t n, board_t *b) {
    for (int i = 0; i < N_ATTRS; i++) {
        b->a[i] = PyObject_GetAttr(board, names[i]);
        if (!b->a[i]) { PyErr_Clear(); return 0; }
    }
    return float_list(b->a[L_SETPOINTS], n, 1) && float_list(b->a[L_LO], n, 1)
        && float_list(b->a[L_HI], n, 1) && float_list(b->a[L_LIMITS], n, 0)
        && float_list(b->a[L_STUCK_S], n, 0) && int_list(b->a[L_RUN], n)
        && int_list(b->a[L_LAST], n) && int_list(b->a[L_MODES], n)
        && int_list(b->a[L_OVER], n) && since_list(b->a[L_SINCE], n)
        && is_bool(b->a[A_POWERED]) && is_bool(b->a[A_INVALID_ANY])
        && is_bool(b->a[A_SUPERVISING]) && PyFloat_CheckExact(b->a[A_LIMIT_MIN]);
}

static double item_d(PyObject *list, Py_ssize_t i) {
    return PyFloat_AS_DOUBLE(PyList_GET_ITEM(list, i));
}

static long long item_ll(PyObject *list, Py_ssize_t i) {
    return PyLong_AsLongLong(PyList_GET_ITEM(list, i));
}

/* list[i] = value (a new reference to value is stored, the old item released) */
static void store(PyObject *list, Py_ssize_t i, PyObject *value) {
    PyObject *old = PyList_GET_ITEM(list, i);
    Py_INCREF(value);
    PyList_SET_ITEM(list, i, value);
    Py_DECREF(old);
}

/* list[i] = an int (new); -1 on failure */
static int store_int(PyObject *list, Py_ssize_t i, long long value) {
    PyObject *v = PyLong_FromLongLong(value);
    if (!v) return -1;
    store(list, i, v);
    Py_DECREF(v);
    return 0;
}

/* second pass: BoardFirmware._supervise of one board (it answers SYNC); the events found go
   to ev, their count is returned (-1 on a Python error) */
static int supervise_board(PyObject *board, board_t *b, Py_ssize_t n, const uint16_t *words,
                           const int64_t *counts, const double *currents, PyObject *now,
                           const setup_t *s, event_t *ev) {
    int found = 0;
    PyObject *runs = b->a[L_RUN];
    int all_valid = 1;
    for (Py_ssize_t a = 0; a < n; a++) all_valid &= s->valid[words[a]];
    if (b->a[A_INVALID_ANY] == Py_True || !all_valid) {
        int any = 0;
        for (Py_ssize_t a = 0; a < n; a++) {
            if (s->valid[words[a]]) {
                if (store_int(runs, a, 0) < 0) return -1;
                continue;
            }
            long long run = item_ll(runs, a) + 1;
            if (store_int(runs, a, run) < 0) return -1;
            any |= run != 0;
            if (run >= s->encoder_samples) ev[found++] = (event_t){KIND_ENCODER, a, 0};
        }
        if (PyObject_SetAttr(board, names[A_INVALID_ANY], any ? Py_True : Py_False) < 0)
            return -1;
    }
    PyObject *last = b->a[L_LAST];  /* the old list stays alive: b holds a reference */
    PyObject *motor = PyList_New(n);
    if (!motor) return -1;
    for (Py_ssize_t a = 0; a < n; a++) {
        PyObject *v = PyLong_FromLongLong(counts[a]);
        if (!v) { Py_DECREF(motor); return -1; }
        PyList_SET_ITEM(motor, a, v);
    }
    int stored = PyObject_SetAttr(board, names[L_LAST], motor);
    Py_DECREF(motor);
    if (stored < 0) return -1;
    if (b->a[A_STATE] != s->operational) return found;

    PyObject *setpoints = b->a[L_SETPOINTS], *lo = b->a[L_LO], *hi = b->a[L_HI];
    int same = b->a[A_SUPERVISING] == Py_False;
    for (Py_ssize_t a = 0; same && a < n; a++)
        same = counts[a] == item_ll(last, a) && item_d(setpoints, a) == item_d(lo, a)
            && item_d(setpoints, a) == item_d(hi, a);
    if (same) {  /* max(map(abs, currents)) <= STUCK_SHARE * _limit_min (finite currents) */
        double peak = fabs(currents[0]);
        for (Py_ssize_t a = 1; a < n; a++)
            if (fabs(currents[a]) > peak) peak = fabs(currents[a]);
        if (peak <= s->stuck_share * PyFloat_AS_DOUBLE(b->a[A_LIMIT_MIN]))
            return found;  /* holding still at a steady setpoint */
    }
    PyObject *limits = b->a[L_LIMITS], *stuck_s = b->a[L_STUCK_S], *modes = b->a[L_MODES],
        *since_all = b->a[L_SINCE], *over = b->a[L_OVER];
    int supervising = 0;
    const double now_s = PyFloat_AS_DOUBLE(now);
    for (Py_ssize_t a = 0; a < n; a++) {
        const double amps = currents[a], limit = item_d(limits, a);
        if (fabs(amps) > limit * s->over_margin) {
            supervising = 1;
            long long count = item_ll(over, a) + 1;
            if (store_int(over, a, count) < 0) return -1;
            if (count >= s->over_samples)
                ev[found++] = (event_t){KIND_OVER_CURRENT, a, (long long)(amps * 1000.0)};
        } else if (store_int(over, a, 0) < 0) {
            return -1;
        }
        PyObject *sp_obj = PyList_GET_ITEM(setpoints, a);
        const double sp = PyFloat_AS_DOUBLE(sp_obj);
        if (counts[a] != item_ll(last, a) || item_ll(modes, a) != s->current_mode
            || (-s->swing < sp && sp < s->swing)) {  /* moved, or not driven: a new window */
            store(lo, a, sp_obj);
            store(hi, a, sp_obj);
            store(since_all, a, Py_None);
            continue;
        }
        if (sp < item_d(lo, a))
            store(lo, a, sp_obj);
        else if (sp > item_d(hi, a))
            store(hi, a, sp_obj);
        if (!(item_d(hi, a) - item_d(lo, a) > s->swing
              || fabs(amps) > s->stuck_share * limit)) {
            store(since_all, a, Py_None);
            continue;
        }
        supervising = 1;
        PyObject *since = PyList_GET_ITEM(since_all, a);
        if (since == Py_None)
            store(since_all, a, now);
        else if (now_s - PyFloat_AS_DOUBLE(since) >= item_d(stuck_s, a))
            ev[found++] = (event_t){KIND_STUCK, a, 0};
    }
    if (PyObject_SetAttr(board, names[A_SUPERVISING], supervising ? Py_True : Py_False) < 0)
        return -1;
    return found;
}

static int buffer(PyObject *obj, Py_buffer *view, Py_ssize_t itemsize, Py_ssize_t count) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (view->itemsize != itemsize || view->len != itemsize * count) {
        PyBuffer_Release(view);
        PyErr_SetString(PyExc_ValueError, "supervise: a reading buffer of the wrong size");
        return -1;
    }
    return 0;
}

static int parse_setup(PyObject *t, setup_t *s) {
    if (!PyTuple_CheckExact(t) || PyTuple_GET_SIZE(t) != 10
        || !PyBytes_CheckExact(PyTuple_GET_ITEM(t, 0))
        || PyBytes_GET_SIZE(PyTuple_GET_ITEM(t, 0)) != 65536) {
        PyErr_SetString(PyExc_TypeError, "supervise: a bad setup tuple");
        return -1;
    }
    s->valid = (const uint8_t *)PyBytes_AS_STRING(PyTuple_GET_ITEM(t, 0));
    s->operational = PyTuple_GET_ITEM(t, 1);
    s->booting = PyTuple_GET_ITEM(t, 2);
    s->stopped = PyTuple_GET_ITEM(t, 3);
    s->encoder_samples = PyLong_AsLong(PyTuple_GET_ITEM(t, 4));
    s->over_samples = PyLong_AsLong(PyTuple_GET_ITEM(t, 5));
    s->current_mode = PyLong_AsLong(PyTuple_GET_ITEM(t, 6));
    s->over_margin = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 7));
    s->stuck_share = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 8));
    s->swing = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 9));
    return PyErr_Occurred() ? -1 : 0;
}

static PyObject *supervise(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6 || !PyTuple_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError,
                        "supervise(boards: tuple, words, counts, currents, now: float, setup)");
        return NULL;
    }
    setup_t s;
    if (parse_setup(args[5], &s) < 0) return NULL;
    PyObject *boards = args[0], *now = args[4];
    const Py_ssize_t count = PyTuple_GET_SIZE(boards);
    if (count == 0) Py_RETURN_NONE;
    Py_buffer wv, cv, iv;
    if (PyObject_GetBuffer(args[1], &wv, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    const Py_ssize_t total = wv.len / 2, n = total / count;
    if (wv.itemsize != 2 || n * count != total || n < 1 || n > MAX_AXES) {
        PyBuffer_Release(&wv);
        PyErr_SetString(PyExc_ValueError, "supervise: words are not boards x axes uint16");
        return NULL;
    }
    if (buffer(args[2], &cv, 8, total) < 0) { PyBuffer_Release(&wv); return NULL; }
    if (buffer(args[3], &iv, 8, total) < 0) {
        PyBuffer_Release(&wv);
        PyBuffer_Release(&cv);
        return NULL;
    }
    const uint16_t *words = wv.buf;
    const int64_t *counts = cv.buf;
    const double *currents = iv.buf;
    PyObject *result = NULL;  /* a new reference once decided; NULL: an error */
    board_t *b = PyMem_Calloc((size_t)count, sizeof(board_t));
    event_t *ev = PyMem_Malloc(sizeof(event_t) * 3 * (size_t)n);
    /* per board: NULL (it answered and raised nothing), None (it does not answer SYNC:
       powered off, booting or stopped) or the list of its events */
    PyObject **entries = PyMem_Calloc((size_t)count, sizeof(PyObject *));
    Py_ssize_t loaded = 0;
    int quiet = 1;  /* every board answered, none raised anything */
    if (!b || !ev || !entries) { PyErr_NoMemory(); goto done; }
    if (!PyFloat_CheckExact(now)) goto declined;
    for (Py_ssize_t a = 0; a < total; a++)
        if (!isfinite(currents[a]) || fabs(currents[a]) >= 1e15) goto declined;
    for (; loaded < count; loaded++)
        if (!load_board(PyTuple_GET_ITEM(boards, loaded), n, &b[loaded])) {
            loaded++;
            goto declined;
        }
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *state = b[k].a[A_STATE];
        if (b[k].a[A_POWERED] != Py_True || state == s.booting || state == s.stopped) {
            Py_INCREF(Py_None);
            entries[k] = Py_None;
            quiet = 0;
            continue;
        }
        int found = supervise_board(PyTuple_GET_ITEM(boards, k), &b[k], n, words + k * n,
                                    counts + k * n, currents + k * n, now, &s, ev);
        if (found < 0) goto done;
        if (found == 0) continue;
        quiet = 0;
        if (!(entries[k] = PyList_New(found))) goto done;
        for (int e = 0; e < found; e++) {
            PyObject *item = Py_BuildValue("(inL)", ev[e].kind, ev[e].axis, ev[e].detail);
            if (!item) goto done;
            PyList_SET_ITEM(entries[k], e, item);
        }
    }
    if (quiet) {
        Py_INCREF(Py_None);
        result = Py_None;
        goto done;
    }
    PyObject *lists = PyList_New(count);
    if (!lists) goto done;
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *entry = entries[k] ? entries[k] : PyList_New(0);
        entries[k] = NULL;  /* moved into lists */
        if (!entry) { Py_DECREF(lists); goto done; }
        PyList_SET_ITEM(lists, k, entry);
    }
    result = lists;
    goto done;
declined:
    Py_INCREF(Py_False);
    result = Py_False;
done:
    if (entries)
        for (Py_ssize_t k = 0; k < count; k++) Py_XDECREF(entries[k]);
    if (b) release(b, loaded);
    PyMem_Free(b);
    PyMem_Free(ev);
    PyMem_Free(entries);
    PyBuffer_Release(&wv);
    PyBuffer_Release(&cv);
    PyBuffer_Release(&iv);
    return result;
}

static PyMethodDef methods[] = {
    {"supervise", (PyCFunction)(void (*)(void))supervise, METH_FASTCALL,
     "BoardFirmware._supervise of every board at one SYNC"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fo_supervise", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fo_supervise(void) {
    for (int i = 0; i < N_ATTRS; i++) {
        names[i] = PyUnicode_InternFromString(ATTR_NAMES[i]);
        if (!names[i]) return NULL;
    }
    return PyModule_Create(&module);
}
