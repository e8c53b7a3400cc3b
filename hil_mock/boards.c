/* The boards' hot paths of a SYNC, all boards in one call each (a CPython extension,
   _fo_boards; built and loaded by hil_mock/boards_native.py): supervise, the C twin of
   hil_mock.firmware.BoardFirmware._supervise, take, the C twin of
   hil_mock.firmware.SteadyCommands.take (described above it, below), timers_due, whether
   any board's BoardFirmware.tick would do anything at a physics tick, and quiet_limit, the
   quiet SYNC's test of every board (below).

   How it works. supervise(dicts, setup, words, counts, currents, now) reads every board's
   supervision state where the Python reference keeps it, in the board's own instance dict
   (``dicts``: vars(board) of each board, taken once): the lists _invalid_run, _last_motor,
   setpoints, _swing_lo, _swing_hi, modes, _over_current, _stuck_since, _limits, _stuck_s
   and the values state, powered, _invalid_any, _supervising, _limit_min; and the module's
   readings from their numpy buffers (uint16 words, int64 motor counts, float64 currents,
   board after board). It runs _supervise's steps on them in the same order with the same
   arithmetic (IEEE doubles, no fused multiply-add): the encoder-invalid runs, the new last
   motor counts, the holding-still return, then per axis the over-current count and the
   stuck motor's swing window and timer. It writes what _supervise writes (list items set
   to the objects Python would store: the setpoint's float, now's float, ints, None) and
   returns the fault events _supervise would raise, as (kind, axis, detail), kind 0 encoder
   invalid, 1 over-current, 2 motor stuck, for the board to raise in order
   (BoardFirmware.raise_found: the latching, the lifecycle move and its heartbeat stay in
   Python). Boards are independent, so all boards first, then the raising, gives what each
   board's _supervise gives in turn.

   Two passes. The first copies every board's state into C arrays, checking it is of the
   kinds the Python code makes (exact lists of the axis count, each its own object; floats,
   ints, None, True / False; no NaN setpoint; finite currents, a float time); if anything is
   not, nothing is touched and False is returned: the caller runs the Python reference.
   The second computes and writes. Returns None when every board answered the SYNC and none
   raised anything (the usual case), else a list per board: None (the board does not answer
   SYNC: powered off, booting or stopped) or its event tuples (maybe none). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_AXES 8
#define MAX_BOARDS 32

enum { L_RUN, L_LAST, L_SETPOINTS, L_LO, L_HI, L_MODES, L_OVER, L_SINCE, L_LIMITS, L_STUCK_S,
       N_LISTS };
enum { A_STATE = N_LISTS, A_POWERED, A_INVALID_ANY, A_SUPERVISING, A_LIMIT_MIN, N_ATTRS };
static const char *const ATTR_NAMES[N_ATTRS] = {
    "_invalid_run", "_last_motor", "setpoints", "_swing_lo", "_swing_hi", "modes",
    "_over_current", "_stuck_since", "_limits", "_stuck_s",
    "state", "powered", "_invalid_any", "_supervising", "_limit_min"};
static PyObject *names[N_ATTRS];

enum { KIND_ENCODER, KIND_OVER_CURRENT, KIND_STUCK };

/* the constants of hil_mock.firmware (the setup tuple) */
typedef struct {
    const uint8_t *valid;  /* 65536 bytes: 1 where a word is valid */
    PyObject *operational, *booting, *stopped;
    long long encoder_samples, over_samples, current_mode;
    double over_margin, stuck_share, swing;
} setup_t;

/* one board's state, copied in the first pass */
typedef struct {
    PyObject *dict;
    PyObject *a[N_ATTRS];  /* new references */
    long long run[MAX_AXES], last[MAX_AXES], mode[MAX_AXES], over[MAX_AXES];
    double sp[MAX_AXES], lo[MAX_AXES], hi[MAX_AXES], limit[MAX_AXES], stuck_s[MAX_AXES],
        since[MAX_AXES];
    char since_none[MAX_AXES];
} board_t;

typedef struct {
    int kind;
    Py_ssize_t axis;
    long long detail;
} event_t;

static int floats(PyObject *list, Py_ssize_t n, double *out, int no_nan) {
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(list, i);
        if (!PyFloat_CheckExact(v)) return 0;
        out[i] = PyFloat_AS_DOUBLE(v);
        if (no_nan && isnan(out[i])) return 0;
    }
    return 1;
}

static int ints(PyObject *list, Py_ssize_t n, long long *out) {
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(list, i);
        int overflow;
        if (!PyLong_CheckExact(v)) return 0;
        out[i] = PyLong_AsLongLongAndOverflow(v, &overflow);
        if (overflow) return 0;
    }
    return 1;
}

static int is_bool(PyObject *v) { return v == Py_True || v == Py_False; }

/* first pass: one board's state copied and checked; 0 where the kernel does not take it */
static int load_board(PyObject *dict, Py_ssize_t n, board_t *b) {
    b->dict = dict;
    if (!PyDict_CheckExact(dict)) return 0;
    for (int i = 0; i < N_ATTRS; i++) {
        PyObject *v = PyDict_GetItemWithError(dict, names[i]);
        if (!v) { PyErr_Clear(); return 0; }
        Py_INCREF(v);
        b->a[i] = v;
    }
    for (int i = 0; i < N_LISTS; i++) {
        PyObject *list = b->a[i];
        if (!PyList_CheckExact(list) || PyList_GET_SIZE(list) != n) return 0;
        for (int j = 0; j < i; j++)
            if (b->a[j] == list) return 0;  /* each list its own object */
    }
    PyObject *since = b->a[L_SINCE];
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(since, i);
        b->since_none[i] = v == Py_None;
        if (v == Py_None)
            b->since[i] = 0.0;
        else if (PyFloat_CheckExact(v))
            b->since[i] = PyFloat_AS_DOUBLE(v);
        else
            return 0;
    }
    return floats(b->a[L_SETPOINTS], n, b->sp, 1) && floats(b->a[L_LO], n, b->lo, 1)
        && floats(b->a[L_HI], n, b->hi, 1) && floats(b->a[L_LIMITS], n, b->limit, 0)
        && floats(b->a[L_STUCK_S], n, b->stuck_s, 0) && ints(b->a[L_RUN], n, b->run)
        && ints(b->a[L_LAST], n, b->last) && ints(b->a[L_MODES], n, b->mode)
        && ints(b->a[L_OVER], n, b->over) && is_bool(b->a[A_POWERED])
        && is_bool(b->a[A_INVALID_ANY]) && is_bool(b->a[A_SUPERVISING])
        && PyFloat_CheckExact(b->a[A_LIMIT_MIN]);
}

/* list[i] = value (a new reference stored, the old item released) */
static void store(PyObject *list, Py_ssize_t i, PyObject *value) {
    PyObject *old = PyList_GET_ITEM(list, i);
    Py_INCREF(value);
    PyList_SET_ITEM(list, i, value);
    Py_DECREF(old);
}

/* list[i] = value, an int, where it changes; -1 on failure */
static int store_int(PyObject *list, Py_ssize_t i, long long old, long long value) {
    if (value == old) return 0;
    PyObject *v = PyLong_FromLongLong(value);
    if (!v) return -1;
    PyObject *was = PyList_GET_ITEM(list, i);
    PyList_SET_ITEM(list, i, v);
    Py_DECREF(was);
    return 0;
}

static int set_flag(board_t *b, int attr, int value) {
    PyObject *flag = value ? Py_True : Py_False;
    return b->a[attr] == flag ? 0 : PyDict_SetItem(b->dict, names[attr], flag);
}

/* the board's _last_motor: the SYNC's counts (the list changed in place where only the
   board holds it, else a new one) */
static int store_counts(board_t *b, Py_ssize_t n, const int64_t *counts) {
    PyObject *last = b->a[L_LAST];
    if (Py_REFCNT(last) == 2) {  /* the dict's reference and ours */
        for (Py_ssize_t a = 0; a < n; a++)
            if (store_int(last, a, b->last[a], counts[a]) < 0) return -1;
        return 0;
    }
    PyObject *motor = PyList_New(n);
    if (!motor) return -1;
    for (Py_ssize_t a = 0; a < n; a++) {
        PyObject *v = PyLong_FromLongLong(counts[a]);
        if (!v) { Py_DECREF(motor); return -1; }
        PyList_SET_ITEM(motor, a, v);
    }
    int stored = PyDict_SetItem(b->dict, names[L_LAST], motor);
    Py_DECREF(motor);
    return stored;
}

/* second pass: BoardFirmware._supervise of one board (it answers SYNC); the events found go
   to ev, their count is returned (-1 on a Python error) */
static int supervise_board(board_t *b, Py_ssize_t n, const uint16_t *words,
                           const int64_t *counts, const double *currents, PyObject *now,
                           const setup_t *s, event_t *ev) {
    int found = 0;
    int all_valid = 1;
    for (Py_ssize_t a = 0; a < n; a++) all_valid &= s->valid[words[a]];
    if (b->a[A_INVALID_ANY] == Py_True || !all_valid) {
        PyObject *runs = b->a[L_RUN];
        int any = 0;
        for (Py_ssize_t a = 0; a < n; a++) {
            const long long run = s->valid[words[a]] ? 0 : b->run[a] + 1;
            if (store_int(runs, a, b->run[a], run) < 0) return -1;
            any |= run != 0;
            if (run >= s->encoder_samples) ev[found++] = (event_t){KIND_ENCODER, a, 0};
        }
        if (set_flag(b, A_INVALID_ANY, any) < 0) return -1;
    }
    if (store_counts(b, n, counts) < 0) return -1;
    if (b->a[A_STATE] != s->operational) return found;

    int same = b->a[A_SUPERVISING] == Py_False;
    for (Py_ssize_t a = 0; same && a < n; a++)
        same = counts[a] == b->last[a] && b->sp[a] == b->lo[a] && b->sp[a] == b->hi[a];
    if (same) {  /* max(map(abs, currents)) <= STUCK_SHARE * _limit_min (finite currents) */
        double peak = fabs(currents[0]);
        for (Py_ssize_t a = 1; a < n; a++)
            if (fabs(currents[a]) > peak) peak = fabs(currents[a]);
        if (peak <= s->stuck_share * PyFloat_AS_DOUBLE(b->a[A_LIMIT_MIN]))
            return found;  /* holding still at a steady setpoint */
    }
    PyObject *setpoints = b->a[L_SETPOINTS], *lo = b->a[L_LO], *hi = b->a[L_HI],
        *since_all = b->a[L_SINCE], *over = b->a[L_OVER];
    int supervising = 0;
    const double now_s = PyFloat_AS_DOUBLE(now);
    for (Py_ssize_t a = 0; a < n; a++) {
        const double amps = currents[a], limit = b->limit[a];
        if (fabs(amps) > limit * s->over_margin) {
            supervising = 1;
            if (store_int(over, a, b->over[a], b->over[a] + 1) < 0) return -1;
            if (b->over[a] + 1 >= s->over_samples)
                ev[found++] = (event_t){KIND_OVER_CURRENT, a, (long long)(amps * 1000.0)};
        } else if (store_int(over, a, b->over[a], 0) < 0) {
            return -1;
        }
        PyObject *sp_obj = PyList_GET_ITEM(setpoints, a);
        const double sp = b->sp[a];
        if (counts[a] != b->last[a] || b->mode[a] != s->current_mode
            || (-s->swing < sp && sp < s->swing)) {  /* moved, or not driven: a new window */
            store(lo, a, sp_obj);
            store(hi, a, sp_obj);
            store(since_all, a, Py_None);
            continue;
        }
        double low = b->lo[a], high = b->hi[a];
        if (sp < low) {
            store(lo, a, sp_obj);
            low = sp;
        } else if (sp > high) {
            store(hi, a, sp_obj);
            high = sp;
        }
        if (!(high - low > s->swing || fabs(amps) > s->stuck_share * limit)) {
            store(since_all, a, Py_None);
            continue;
        }
        supervising = 1;
        if (b->since_none[a])
            store(since_all, a, now);
        else if (now_s - b->since[a] >= b->stuck_s[a])
            ev[found++] = (event_t){KIND_STUCK, a, 0};
    }
    if (set_flag(b, A_SUPERVISING, supervising) < 0) return -1;
    return found;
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
    s->encoder_samples = PyLong_AsLongLong(PyTuple_GET_ITEM(t, 4));
    s->over_samples = PyLong_AsLongLong(PyTuple_GET_ITEM(t, 5));
    s->current_mode = PyLong_AsLongLong(PyTuple_GET_ITEM(t, 6));
    s->over_margin = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 7));
    s->stuck_share = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 8));
    s->swing = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 9));
    return PyErr_Occurred() ? -1 : 0;
}

/* a reading buffer of count items of itemsize bytes (C-contiguous) */
static int reading(PyObject *obj, Py_buffer *view, Py_ssize_t itemsize, Py_ssize_t count) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (view->itemsize == itemsize && view->len == itemsize * count) return 0;
    PyBuffer_Release(view);
    PyErr_SetString(PyExc_ValueError, "supervise: readings are not boards x axes items");
    return -1;
}

static PyObject *supervise(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6 || !PyTuple_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError,
                        "supervise(dicts: tuple, setup, words, counts, currents, now)");
        return NULL;
    }
    setup_t s;
    if (parse_setup(args[1], &s) < 0) return NULL;
    PyObject *dicts = args[0], *now = args[5];
    const Py_ssize_t count = PyTuple_GET_SIZE(dicts);
    if (count == 0) Py_RETURN_NONE;
    Py_buffer wv, cv, iv;
    if (PyObject_GetBuffer(args[2], &wv, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    const Py_ssize_t total = wv.len / 2, n = total / count;
    if (wv.itemsize != 2 || wv.len != 2 * total || n * count != total || n < 1) {
        PyBuffer_Release(&wv);
        PyErr_SetString(PyExc_ValueError, "supervise: readings are not boards x axes items");
        return NULL;
    }
    if (reading(args[3], &cv, 8, total) < 0) { PyBuffer_Release(&wv); return NULL; }
    if (reading(args[4], &iv, 8, total) < 0) {
        PyBuffer_Release(&wv);
        PyBuffer_Release(&cv);
        return NULL;
    }
    const uint16_t *words = wv.buf;
    const int64_t *counts = cv.buf;
    const double *currents = iv.buf;
    PyObject *result = NULL;  /* a new reference once decided; NULL: an error */
    board_t b[MAX_BOARDS];
    event_t ev[3 * MAX_AXES];
    /* per board: NULL (it answered and raised nothing), None (it does not answer SYNC) or
       the list of its events */
    PyObject *entries[MAX_BOARDS] = {NULL};
    Py_ssize_t loaded = 0;
    int quiet = 1;  /* every board answered, none raised anything */
    if (count > MAX_BOARDS || n > MAX_AXES || !PyFloat_CheckExact(now)) goto declined;
    for (Py_ssize_t a = 0; a < total; a++)
        if (!isfinite(currents[a]) || fabs(currents[a]) >= 1e15) goto declined;
    for (; loaded < count; loaded++) {
        memset(b[loaded].a, 0, sizeof b[loaded].a);
        if (!load_board(PyTuple_GET_ITEM(dicts, loaded), n, &b[loaded])) {
            loaded++;
            goto declined;
        }
    }
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *state = b[k].a[A_STATE];
        if (b[k].a[A_POWERED] != Py_True || state == s.booting || state == s.stopped) {
            Py_INCREF(Py_None);
            entries[k] = Py_None;
            quiet = 0;
            continue;
        }
        int found = supervise_board(&b[k], n, words + k * n, counts + k * n, currents + k * n,
                                    now, &s, ev);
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
    for (Py_ssize_t k = 0; k < loaded; k++)
        for (int i = 0; i < N_ATTRS; i++) Py_XDECREF(b[k].a[i]);
    for (Py_ssize_t k = 0; k < count && k < MAX_BOARDS; k++) Py_XDECREF(entries[k]);
    PyBuffer_Release(&wv);
    PyBuffer_Release(&cv);
    PyBuffer_Release(&iv);
    return result;
}

/* ------------------------------------------------------------ a cycle's steady commands
   take(dicts, setup, ids, drive, frames): hil_mock.firmware.SteadyCommands.take. frames is
   the medium's delivery ([(when, record, _)]); one Command record per board in node order
   (ids: each board's Command id), each its board's steady command
   (BoardFirmware.steady_command: the record well formed, the board operational and powered
   with every axis in CURRENT mode, the record's modes those, the axis count right, its
   sequence number the next one) and no setpoint past the smallest limit of any board:
   then every board's _cmd_seq, _last_command_at (the frame's time object) and setpoints (a
   new list) are set and the drive (the module's float64 array, board after board) written:
   True. Else nothing changes: False (each frame takes its own path). setup: (OPERATIONAL,
   the modes' bytes of an all-CURRENT command, the record's size, the axis count, the
   setpoints' scale, the CURRENT mode's value). */
enum { C_STATE, C_POWERED, C_MODES, C_SEQ, C_LIMIT_MIN, C_SETPOINTS, N_COMMAND_ATTRS };
static const char *const COMMAND_NAMES[N_COMMAND_ATTRS] = {
    "state", "powered", "modes", "_cmd_seq", "_limit_min", "setpoints"};
static PyObject *command_names[N_COMMAND_ATTRS], *s_can_id, *s_data, *s_last_command_at;

/* one board's steady command: its sequence number and raw setpoints; 0 where it is not */
static int steady(PyObject *dict, PyObject *frame, long id, PyObject *operational,
                  PyObject *modes_bytes, Py_ssize_t size, Py_ssize_t n, long current,
                  long *seq, int16_t *raw, double *limit_min, PyObject **when,
                  PyObject **setpoints) {
    if (!PyDict_CheckExact(dict) || !PyTuple_CheckExact(frame) || PyTuple_GET_SIZE(frame) != 3)
        return 0;
    PyObject *a[N_COMMAND_ATTRS];
    for (int i = 0; i < N_COMMAND_ATTRS; i++)
        if (!(a[i] = PyDict_GetItemWithError(dict, command_names[i]))) return 0;
    if (a[C_STATE] != operational || a[C_POWERED] != Py_True || !PyList_CheckExact(a[C_MODES])
        || PyList_GET_SIZE(a[C_MODES]) != n || !PyFloat_CheckExact(a[C_LIMIT_MIN]))
        return 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *m = PyList_GET_ITEM(a[C_MODES], i);
        if (!PyLong_Check(m) || PyLong_AsLong(m) != current) return 0;
    }
    PyObject *record = PyTuple_GET_ITEM(frame, 1);
    PyObject *can_id = PyObject_GetAttr(record, s_can_id);
    if (!can_id) return 0;
    const long got = PyLong_Check(can_id) ? PyLong_AsLong(can_id) : -1;
    Py_DECREF(can_id);
    if (got != id) return 0;
    PyObject *data = PyObject_GetAttr(record, s_data);
    if (!data) return 0;
    int ok = PyBytes_CheckExact(data) && PyBytes_GET_SIZE(data) == size;
    if (ok) {
        const uint8_t *d = (const uint8_t *)PyBytes_AS_STRING(data);
        const Py_ssize_t head = 2;
        ok = d[1] == n && memcmp(d + head, PyBytes_AS_STRING(modes_bytes), (size_t)n) == 0;
        *seq = d[0];
        for (Py_ssize_t i = 0; ok && i < n; i++)
            raw[i] = (int16_t)(d[head + n + 2 * i] | d[head + n + 2 * i + 1] << 8);
    }
    Py_DECREF(data);
    if (!ok) return 0;
    PyObject *last = a[C_SEQ];
    if (last != Py_None) {
        if (!PyLong_Check(last)) return 0;
        const long previous = PyLong_AsLong(last);
        if (previous == -1 && PyErr_Occurred()) return 0;
        if (*seq != ((previous + 1) & 0xFF)) return 0;
    }
    *limit_min = PyFloat_AS_DOUBLE(a[C_LIMIT_MIN]);
    *when = PyTuple_GET_ITEM(frame, 0);
    *setpoints = a[C_SETPOINTS];
    return 1;
}

static PyObject *take(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5 || !PyTuple_CheckExact(args[0]) || !PyTuple_CheckExact(args[1])
        || PyTuple_GET_SIZE(args[1]) != 6 || !PyTuple_CheckExact(args[2])) {
        PyErr_SetString(PyExc_TypeError, "take(dicts: tuple, setup: tuple, ids: tuple, drive, "
                                         "frames)");
        return NULL;
    }
    PyObject *dicts = args[0], *setup = args[1], *ids = args[2], *frames = args[4];
    PyObject *operational = PyTuple_GET_ITEM(setup, 0), *modes_bytes = PyTuple_GET_ITEM(setup, 1);
    const Py_ssize_t size = PyLong_AsSsize_t(PyTuple_GET_ITEM(setup, 2));
    const Py_ssize_t n = PyLong_AsSsize_t(PyTuple_GET_ITEM(setup, 3));
    const double scale = PyFloat_AsDouble(PyTuple_GET_ITEM(setup, 4));
    const long current = PyLong_AsLong(PyTuple_GET_ITEM(setup, 5));
    if (PyErr_Occurred()) return NULL;
    const Py_ssize_t count = PyTuple_GET_SIZE(dicts);
    if (!PyBytes_CheckExact(modes_bytes) || PyBytes_GET_SIZE(modes_bytes) != n || n < 1
        || n > MAX_AXES || count > MAX_BOARDS || PyTuple_GET_SIZE(ids) != count
        || size != 2 + 3 * n) {
        PyErr_SetString(PyExc_ValueError, "take: a bad setup");
        return NULL;
    }
    if (!PyList_CheckExact(frames) || PyList_GET_SIZE(frames) != count) Py_RETURN_FALSE;
    long seqs[MAX_BOARDS];
    int16_t raw[MAX_BOARDS * MAX_AXES];
    PyObject *whens[MAX_BOARDS], *held[MAX_BOARDS];
    double limit = INFINITY;
    for (Py_ssize_t k = 0; k < count; k++) {
        double limit_min;
        const long id = PyLong_AsLong(PyTuple_GET_ITEM(ids, k));
        if (!steady(PyTuple_GET_ITEM(dicts, k), PyList_GET_ITEM(frames, k), id, operational,
                    modes_bytes, size, n, current, &seqs[k], raw + k * n, &limit_min,
                    &whens[k], &held[k])) {
            PyErr_Clear();
            Py_RETURN_FALSE;
        }
        if (limit_min < limit) limit = limit_min;
    }
    double setpoints[MAX_BOARDS * MAX_AXES];
    double peak = 0.0;
    for (Py_ssize_t i = 0; i < count * n; i++) {
        setpoints[i] = scale * (double)raw[i];
        if (i == 0 || fabs(setpoints[i]) > peak) peak = fabs(setpoints[i]);
    }
    if (peak > limit) Py_RETURN_FALSE;  /* some board clamps: each on its own */
    Py_buffer drive;
    if (PyObject_GetBuffer(args[3], &drive, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0)
        return NULL;
    if (drive.itemsize != 8 || drive.len != 8 * count * n) {
        PyBuffer_Release(&drive);
        PyErr_SetString(PyExc_ValueError, "take: the drive is not boards x axes float64");
        return NULL;
    }
    /* the new values first (nothing is set if one cannot be made), then set; a board's
       setpoints list is kept where it holds the new values bit for bit (floats whose
       identity nothing asks: the swing window's comparisons then meet the same objects) */
    PyObject *lists[MAX_BOARDS] = {NULL}, *seq_objects[MAX_BOARDS] = {NULL};
    PyObject *result = NULL;
    for (Py_ssize_t k = 0; k < count; k++) Py_INCREF(held[k]);
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *old = held[k];
        int same = PyList_CheckExact(old) && PyList_GET_SIZE(old) == n;
        for (Py_ssize_t a = 0; same && a < n; a++) {
            PyObject *v = PyList_GET_ITEM(old, a);
            same = PyFloat_CheckExact(v) && memcmp(&((PyFloatObject *)v)->ob_fval,
                                                   &setpoints[k * n + a], sizeof(double)) == 0;
        }
        if (!(seq_objects[k] = PyLong_FromLong(seqs[k]))) goto done;
        if (same) {
            Py_INCREF(old);
            lists[k] = old;
            continue;
        }
        if (!(lists[k] = PyList_New(n))) goto done;
        for (Py_ssize_t a = 0; a < n; a++) {
            PyObject *v = PyFloat_FromDouble(setpoints[k * n + a]);
            if (!v) goto done;
            PyList_SET_ITEM(lists[k], a, v);
        }
    }
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *dict = PyTuple_GET_ITEM(dicts, k);
        if (PyDict_SetItem(dict, command_names[C_SEQ], seq_objects[k]) < 0
            || PyDict_SetItem(dict, s_last_command_at, whens[k]) < 0
            || (lists[k] != held[k]
                && PyDict_SetItem(dict, names[L_SETPOINTS], lists[k]) < 0))
            goto done;
    }
    memcpy(drive.buf, setpoints, sizeof(double) * (size_t)(count * n));
    Py_INCREF(Py_True);
    result = Py_True;
done:
    for (Py_ssize_t k = 0; k < count; k++) {
        Py_XDECREF(lists[k]);
        Py_XDECREF(seq_objects[k]);
        Py_DECREF(held[k]);
    }
    PyBuffer_Release(&drive);
    return result;
}

/* ------------------------------------------------------------------ timers
   timers_due(dicts, setup, now): whether some board's BoardFirmware.tick(now) would do
   anything: False when for every board it would return [] and change nothing (powered off;
   booting with now before _boot_done_at; else no watchdog run out while operational,
   now - _last_command_at > _watchdog_s, and no heartbeat due, now >= _next_heartbeat -
   1e-9: the same double arithmetic), True otherwise, and where a value is not of the kinds
   the Python makes (then the caller runs every board's tick). setup: (OPERATIONAL,
   BOOTING). */
enum { T_POWERED, T_STATE, T_BOOT_DONE, T_LAST_COMMAND, T_WATCHDOG, T_NEXT_BEAT,
       N_TIMER_ATTRS };
static const char *const TIMER_NAMES[N_TIMER_ATTRS] = {
    "powered", "state", "_boot_done_at", "_last_command_at", "_watchdog_s",
    "_next_heartbeat"};
static PyObject *timer_names[N_TIMER_ATTRS];

static PyObject *timers_due(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3 || !PyTuple_CheckExact(args[0]) || !PyTuple_CheckExact(args[1])
        || PyTuple_GET_SIZE(args[1]) != 2) {
        PyErr_SetString(PyExc_TypeError, "timers_due(dicts, setup, now)");
        return NULL;
    }
    PyObject *operational = PyTuple_GET_ITEM(args[1], 0), *booting = PyTuple_GET_ITEM(args[1], 1);
    if (!PyFloat_CheckExact(args[2])) Py_RETURN_TRUE;
    const double now = PyFloat_AS_DOUBLE(args[2]);
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(args[0]); k++) {
        PyObject *dict = PyTuple_GET_ITEM(args[0], k), *a[N_TIMER_ATTRS];
        if (!PyDict_CheckExact(dict)) Py_RETURN_TRUE;
        for (int i = 0; i < N_TIMER_ATTRS; i++)
            if (!(a[i] = PyDict_GetItemWithError(dict, timer_names[i]))) {
                PyErr_Clear();
                Py_RETURN_TRUE;
            }
        if (a[T_POWERED] == Py_False) continue;
        if (a[T_POWERED] != Py_True) Py_RETURN_TRUE;
        if (a[T_STATE] == booting) {
            if (!PyFloat_CheckExact(a[T_BOOT_DONE]) || !(now < PyFloat_AS_DOUBLE(a[T_BOOT_DONE])))
                Py_RETURN_TRUE;
            continue;
        }
        if (!PyFloat_CheckExact(a[T_LAST_COMMAND]) || !PyFloat_CheckExact(a[T_WATCHDOG])
            || !PyFloat_CheckExact(a[T_NEXT_BEAT]))
            Py_RETURN_TRUE;
        if (a[T_STATE] == operational
            && now - PyFloat_AS_DOUBLE(a[T_LAST_COMMAND]) > PyFloat_AS_DOUBLE(a[T_WATCHDOG]))
            Py_RETURN_TRUE;
        if (now >= PyFloat_AS_DOUBLE(a[T_NEXT_BEAT]) - 1e-9) Py_RETURN_TRUE;
    }
    Py_RETURN_FALSE;
}

/* ------------------------------------------------------------------ the quiet SYNC
   quiet_limit(dicts, operational): MotorModule's smallest BoardFirmware.quiet_limit() of
   all boards (full layout): -1.0 where some board's is -1 (not operational and powered, an
   invalid encoder run or a supervision timer on, setpoints not equal to _swing_lo and
   _swing_hi as Python's list comparison finds them: the same object, or floats of equal
   value), else the smallest _limit_min; -1.0 also where a value is not of the kinds the
   Python makes (the module then takes the general path, which gives the same). */
enum { Q_STATE, Q_POWERED, Q_INVALID_ANY, Q_SUPERVISING, Q_SETPOINTS, Q_LO, Q_HI, Q_LIMIT_MIN,
       N_QUIET_ATTRS };
static const char *const QUIET_NAMES[N_QUIET_ATTRS] = {
    "state", "powered", "_invalid_any", "_supervising", "setpoints", "_swing_lo", "_swing_hi",
    "_limit_min"};
static PyObject *quiet_names[N_QUIET_ATTRS];

/* a == b for two lists as Python compares them, where every item is the same object or an
   exact float; 0 otherwise (also where an item is of another kind) */
static int same_floats(PyObject *a, PyObject *b) {
    if (a == b) return 1;
    if (!PyList_CheckExact(a) || !PyList_CheckExact(b) || PyList_GET_SIZE(a) != PyList_GET_SIZE(b))
        return 0;
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(a); i++) {
        PyObject *x = PyList_GET_ITEM(a, i), *y = PyList_GET_ITEM(b, i);
        if (x == y) continue;
        if (!PyFloat_CheckExact(x) || !PyFloat_CheckExact(y)
            || !(PyFloat_AS_DOUBLE(x) == PyFloat_AS_DOUBLE(y)))
            return 0;
    }
    return 1;
}

static PyObject *quiet_limit(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2 || !PyTuple_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError, "quiet_limit(dicts, operational)");
        return NULL;
    }
    double limit = INFINITY;
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(args[0]); k++) {
        PyObject *dict = PyTuple_GET_ITEM(args[0], k), *a[N_QUIET_ATTRS];
        if (!PyDict_CheckExact(dict)) return PyFloat_FromDouble(-1.0);
        for (int i = 0; i < N_QUIET_ATTRS; i++)
            if (!(a[i] = PyDict_GetItemWithError(dict, quiet_names[i]))) {
                PyErr_Clear();
                return PyFloat_FromDouble(-1.0);
            }
        if (a[Q_STATE] != args[1] || a[Q_POWERED] != Py_True || a[Q_INVALID_ANY] != Py_False
            || a[Q_SUPERVISING] != Py_False || !PyFloat_CheckExact(a[Q_LIMIT_MIN])
            || !same_floats(a[Q_SETPOINTS], a[Q_LO]) || !same_floats(a[Q_SETPOINTS], a[Q_HI]))
            return PyFloat_FromDouble(-1.0);
        const double board = PyFloat_AS_DOUBLE(a[Q_LIMIT_MIN]);
        if (board < 0.0) return PyFloat_FromDouble(-1.0);
        if (board < limit) limit = board;
    }
    return PyFloat_FromDouble(limit);
}

static PyMethodDef methods[] = {
    {"supervise", (PyCFunction)(void (*)(void))supervise, METH_FASTCALL,
     "BoardFirmware._supervise of every board at one SYNC"},
    {"take", (PyCFunction)(void (*)(void))take, METH_FASTCALL,
     "SteadyCommands.take: a cycle's steady commands of every board"},
    {"timers_due", (PyCFunction)(void (*)(void))timers_due, METH_FASTCALL,
     "whether some board's tick(now) would do anything"},
    {"quiet_limit", (PyCFunction)(void (*)(void))quiet_limit, METH_FASTCALL,
     "the smallest BoardFirmware.quiet_limit() of all boards"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fo_boards", NULL, -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__fo_boards(void) {
    for (int i = 0; i < N_ATTRS; i++)
        if (!(names[i] = PyUnicode_InternFromString(ATTR_NAMES[i]))) return NULL;
    for (int i = 0; i < N_COMMAND_ATTRS; i++)
        if (!(command_names[i] = PyUnicode_InternFromString(COMMAND_NAMES[i]))) return NULL;
    for (int i = 0; i < N_TIMER_ATTRS; i++)
        if (!(timer_names[i] = PyUnicode_InternFromString(TIMER_NAMES[i]))) return NULL;
    for (int i = 0; i < N_QUIET_ATTRS; i++)
        if (!(quiet_names[i] = PyUnicode_InternFromString(QUIET_NAMES[i]))) return NULL;
    if (!(s_can_id = PyUnicode_InternFromString("can_id"))
        || !(s_data = PyUnicode_InternFromString("data"))
        || !(s_last_command_at = PyUnicode_InternFromString("_last_command_at")))
        return NULL;
    return PyModule_Create(&module);
}
