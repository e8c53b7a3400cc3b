/* The serial link's FIFO medium in C (a CPython extension, _fo_bus; built and loaded by
   hil_mock/bus.py): Fifo, the C twin of hil_mock.bus.Medium(timing, arbitrate=False,
   ties_by_id=...), call for call: the same deliveries at the same times, the same next
   event, busy time, frame, overflow and backlog counts after every call.

   How it works. A waiting frame is (ready, id, order, its frame time, record, direction),
   kept sorted by (ready, id, order): the Python's (ready, order + (can_id << 40)) key,
   which orders as (ready, can_id, order) while fewer than 2 ** 40 frames were submitted
   (id is 0 without ties_by_id). submit and submit_many do what the Python's do, including
   its bookkeeping of the largest ready time and (ties_by_id) the largest key put in order,
   which decide whether a frame is appended or inserted at its place; the overflow rule
   (a full queue first starts what it can by the sender's now) is the same. start_until
   starts the waiting frames in order while their start (ready, or when the wire is free)
   is not after t: each ends its frame time later, and is then in flight. advance(t) starts
   what it can by t, returns the frames in flight that ended by t as (end, record,
   direction) and sets next_event to the next delivery: the earliest in flight, or the
   head of the queue's start plus its frame time. deliveries(t) is advance(t) as (end,
   record) pairs. Frame times come from the Python's table (timing.frame_time by data
   length, passed in for lengths 0..TABLE-1; other lengths are asked of the Python table
   object); a record's can_id and data are read through its type's slot offsets when it is
   the Record type given at construction, else as attributes. The doubles are added in the
   Python's order (no fused multiply-add: -ffp-contract=off). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <string.h>

#define TABLE 256

typedef struct {
    double ready, duration;
    long long id, order;
    PyObject *record, *direction;  /* owned */
} entry_t;

typedef struct {
    double end;
    PyObject *record, *direction;  /* owned */
} flight_t;

typedef struct {
    PyObject_HEAD
    entry_t *wait;
    Py_ssize_t n_wait, cap_wait;
    flight_t *flight;
    Py_ssize_t head, n_flight, cap_flight;  /* in flight: flight[head .. head + n_flight) */
    double free_at, max_ready, next_event, busy_s;
    double last_ready;  /* ties_by_id: the largest (ready, id, order) put in order */
    long long last_id, last_order;
    long long order, frames, overflows;
    Py_ssize_t limit;
    int ties;
    double times[TABLE];
    PyObject *timing, *times_obj, *record_type;
    Py_ssize_t off_id, off_data;  /* Record's slots (0: read as attributes) */
} Fifo;

static PyObject *s_can_id, *s_data;

/* a frame's time on the wire and its id (ties_by_id) from its record; -1 on an error */
static int frame_of(Fifo *m, PyObject *record, double *duration, long long *id) {
    PyObject *data, *can_id = NULL;
    int owned = 0;
    if ((PyObject *)Py_TYPE(record) == m->record_type && m->off_data) {
        data = *(PyObject **)((char *)record + m->off_data);
        can_id = *(PyObject **)((char *)record + m->off_id);
        if (!data || !can_id) {
            PyErr_SetString(PyExc_AttributeError, "record without can_id or data");
            return -1;
        }
    } else {
        if (!(data = PyObject_GetAttr(record, s_data))) return -1;
        owned = 1;
    }
    Py_ssize_t n = PyBytes_CheckExact(data) ? PyBytes_GET_SIZE(data) : PyObject_Size(data);
    if (owned) Py_DECREF(data);
    if (n < 0) return -1;
    if (n < TABLE) {
        *duration = m->times[n];
    } else {
        PyObject *key = PyLong_FromSsize_t(n);
        if (!key) return -1;
        PyObject *t = PyObject_GetItem(m->times_obj, key);
        Py_DECREF(key);
        if (!t) return -1;
        *duration = PyFloat_AsDouble(t);
        Py_DECREF(t);
        if (*duration == -1.0 && PyErr_Occurred()) return -1;
    }
    *id = 0;
    if (m->ties) {
        if (!can_id) {
            if (!(can_id = PyObject_GetAttr(record, s_can_id))) return -1;
            *id = PyLong_AsLongLong(can_id);
            Py_DECREF(can_id);
        } else {
            *id = PyLong_AsLongLong(can_id);
        }
        if (*id == -1 && PyErr_Occurred()) return -1;
    }
    return 0;
}

/* (ready, id, order) of a before that of b */
static inline int before(double ra, long long ia, long long oa, double rb, long long ib,
                         long long ob) {
    if (ra != rb) return ra < rb;
    if (ia != ib) return ia < ib;
    return oa < ob;
}

static int grow_wait(Fifo *m, Py_ssize_t need) {
    if (need <= m->cap_wait) return 0;
    Py_ssize_t cap = m->cap_wait ? m->cap_wait : 16;
    while (cap < need) cap *= 2;
    entry_t *w = PyMem_Realloc(m->wait, (size_t)cap * sizeof(entry_t));
    if (!w) { PyErr_NoMemory(); return -1; }
    m->wait = w;
    m->cap_wait = cap;
    return 0;
}

/* e into the waiting list: at its end (in order) or at its place (the list stays sorted) */
static void put(Fifo *m, const entry_t *e, int in_order) {
    Py_ssize_t at = m->n_wait;
    if (!in_order) {  /* bisect: the first entry after e (keys are unique) */
        Py_ssize_t lo = 0, hi = m->n_wait;
        while (lo < hi) {
            Py_ssize_t mid = (lo + hi) / 2;
            entry_t *w = &m->wait[mid];
            if (before(e->ready, e->id, e->order, w->ready, w->id, w->order)) hi = mid;
            else lo = mid + 1;
        }
        at = lo;
        memmove(&m->wait[at + 1], &m->wait[at], (size_t)(m->n_wait - at) * sizeof(entry_t));
    }
    m->wait[at] = *e;
    Py_INCREF(e->record);
    Py_INCREF(e->direction);
    m->n_wait++;
}

static int push_flight(Fifo *m, double end, PyObject *record, PyObject *direction) {
    if (m->head + m->n_flight >= m->cap_flight) {
        if (m->head > 0) {  /* room at the front: move down first */
            memmove(m->flight, &m->flight[m->head], (size_t)m->n_flight * sizeof(flight_t));
            m->head = 0;
        }
        if (m->n_flight >= m->cap_flight) {
            Py_ssize_t cap = m->cap_flight ? 2 * m->cap_flight : 16;
            flight_t *f = PyMem_Realloc(m->flight, (size_t)cap * sizeof(flight_t));
            if (!f) { PyErr_NoMemory(); return -1; }
            m->flight = f;
            m->cap_flight = cap;
        }
    }
    flight_t *f = &m->flight[m->head + m->n_flight++];
    f->end = end;
    f->record = record;  /* the reference moves over from the waiting entry */
    f->direction = direction;
    return 0;
}

/* Medium._start_fifo_until: every waiting frame whose start is not after t onto the wire */
static int start_until(Fifo *m, double t) {
    double free_at = m->free_at, busy_s = m->busy_s;
    Py_ssize_t started = 0;
    int err = 0;
    for (; started < m->n_wait; started++) {
        entry_t *w = &m->wait[started];
        double start = w->ready > free_at ? w->ready : free_at;
        if (start > t) break;
        free_at = start + w->duration;
        busy_s += w->duration;
        if (push_flight(m, free_at, w->record, w->direction) < 0) { err = -1; break; }
    }
    memmove(m->wait, &m->wait[started], (size_t)(m->n_wait - started) * sizeof(entry_t));
    m->n_wait -= started;
    m->free_at = free_at;
    m->busy_s = busy_s;
    m->frames += started;
    return err;
}

static int submit_one(Fifo *m, PyObject *record, double ready, PyObject *direction,
                      PyObject *now) {
    if (m->n_wait >= m->limit) {
        if (now != Py_None) {
            double t = PyFloat_AsDouble(now);
            if (t == -1.0 && PyErr_Occurred()) return -1;
            if (start_until(m, t) < 0) return -1;
        }
        if (m->n_wait >= m->limit) {
            m->overflows++;
            return 0;
        }
    }
    entry_t e = {ready, 0.0, 0, 0, record, direction};
    if (frame_of(m, record, &e.duration, &e.id) < 0) return -1;
    if (grow_wait(m, m->n_wait + 1) < 0) return -1;
    e.order = ++m->order;
    int in_order = ready >= m->max_ready || m->n_wait == 0;
    if (m->ties) {
        in_order = !before(ready, e.id, e.order, m->last_ready, m->last_id, m->last_order);
        if (in_order) {
            m->last_ready = ready;
            m->last_id = e.id;
            m->last_order = e.order;
        }
    }
    put(m, &e, in_order);
    if (ready > m->max_ready) m->max_ready = ready;
    double start = ready > m->free_at ? ready : m->free_at;
    start += e.duration;
    if (start < m->next_event) m->next_event = start;
    return 0;
}

static int parse_now(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t at, PyObject **now) {
    *now = nargs > at ? args[at] : Py_None;
    return 0;
}

static PyObject *fifo_submit(Fifo *m, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs < 3 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "submit(record, ready, direction, now=None)");
        return NULL;
    }
    double ready = PyFloat_AsDouble(args[1]);
    if (ready == -1.0 && PyErr_Occurred()) return NULL;
    PyObject *now;
    parse_now(args, nargs, 3, &now);
    if (submit_one(m, args[0], ready, args[2], now) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *fifo_submit_many(Fifo *m, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs < 3 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "submit_many(records, ready, direction, now=None)");
        return NULL;
    }
    double ready = PyFloat_AsDouble(args[1]);
    if (ready == -1.0 && PyErr_Occurred()) return NULL;
    PyObject *now, *direction = args[2];
    parse_now(args, nargs, 3, &now);
    PyObject *seq = PySequence_Fast(args[0], "submit_many: records is not a sequence");
    if (!seq) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    PyObject **records = PySequence_Fast_ITEMS(seq);
    PyObject *result = NULL;
    entry_t *batch = NULL;
    if (m->n_wait + n > m->limit) {
        if (now != Py_None) {
            double t = PyFloat_AsDouble(now);
            if (t == -1.0 && PyErr_Occurred()) goto done;
            if (ready > t && start_until(m, t) < 0) goto done;
        }
        if (m->n_wait + n > m->limit) {  /* some would find the queue full: one by one */
            for (Py_ssize_t i = 0; i < n; i++)
                if (submit_one(m, records[i], ready, direction, now) < 0) goto done;
            Py_INCREF(Py_None);
            result = Py_None;
            goto done;
        }
    }
    if (n && !(batch = PyMem_Malloc((size_t)n * sizeof(entry_t)))) {
        PyErr_NoMemory();
        goto done;
    }
    double start = ready > m->free_at ? ready : m->free_at;
    Py_ssize_t shortest = 0;  /* the batch's shortest frame (its time is the least) */
    for (Py_ssize_t i = 0; i < n; i++) {
        entry_t *e = &batch[i];
        e->ready = ready;
        e->order = m->order + 1 + i;
        e->record = records[i];
        e->direction = direction;
        if (frame_of(m, records[i], &e->duration, &e->id) < 0) goto done;
        if (e->duration < batch[shortest].duration) shortest = i;
    }
    int in_order;
    if (m->ties) {
        in_order = 1;
        for (Py_ssize_t i = 1; i < n && in_order; i++) in_order = batch[i - 1].id <= batch[i].id;
        double lr = ready;
        long long li = 0, lo = 0;  /* an empty batch: (ready, 0) */
        if (n) {
            in_order = in_order && before(m->last_ready, m->last_id, m->last_order, ready,
                                          batch[0].id, batch[0].order);
            Py_ssize_t top = n - 1;  /* the largest key: the last one in order, else found */
            if (!in_order)
                for (Py_ssize_t i = 0; i < n; i++)
                    if (before(ready, batch[top].id, batch[top].order, ready, batch[i].id,
                               batch[i].order))
                        top = i;
            li = batch[top].id;
            lo = batch[top].order;
        }
        if (before(m->last_ready, m->last_id, m->last_order, lr, li, lo)) {
            m->last_ready = lr;
            m->last_id = li;
            m->last_order = lo;
        }
    } else {
        in_order = m->n_wait == 0 || ready >= m->max_ready;
    }
    if (grow_wait(m, m->n_wait + n) < 0) goto done;
    for (Py_ssize_t i = 0; i < n; i++) put(m, &batch[i], in_order);
    if (in_order) m->max_ready = ready;
    m->order += n;
    if (n) {
        double first = start + batch[shortest].duration;
        if (first < m->next_event) m->next_event = first;
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyMem_Free(batch);
    Py_DECREF(seq);
    return result;
}

/* Medium.advance; pairs: (end, record) instead of (end, record, direction) */
static PyObject *advance(Fifo *m, PyObject *arg, int pairs) {
    double t = PyFloat_AsDouble(arg);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    if (m->next_event > t) return PyList_New(0);
    if (start_until(m, t) < 0) return NULL;
    Py_ssize_t done = 0;
    if (m->n_flight && m->flight[m->head + m->n_flight - 1].end <= t) {
        done = m->n_flight;  /* all of them (they end in order) */
    } else {
        while (done < m->n_flight && m->flight[m->head + done].end <= t) done++;
    }
    PyObject *out = PyList_New(done);
    if (!out) return NULL;
    for (Py_ssize_t i = 0; i < done; i++) {
        flight_t *f = &m->flight[m->head + i];
        PyObject *end = PyFloat_FromDouble(f->end);
        PyObject *item = end ? (pairs ? PyTuple_Pack(2, end, f->record)
                                      : PyTuple_Pack(3, end, f->record, f->direction)) : NULL;
        Py_XDECREF(end);
        if (!item) { Py_DECREF(out); return NULL; }
        PyList_SET_ITEM(out, i, item);
    }
    for (Py_ssize_t i = 0; i < done; i++) {
        Py_DECREF(m->flight[m->head + i].record);
        Py_DECREF(m->flight[m->head + i].direction);
    }
    m->head += done;
    m->n_flight -= done;
    if (!m->n_flight) m->head = 0;
    double start = INFINITY, end = m->n_flight ? m->flight[m->head].end : INFINITY;
    if (m->n_wait) {
        start = m->wait[0].ready;
        if (start < m->free_at) start = m->free_at;
        start += m->wait[0].duration;
    }
    m->next_event = end < start ? end : start;
    return out;
}

static PyObject *fifo_advance(Fifo *m, PyObject *arg) { return advance(m, arg, 0); }
static PyObject *fifo_deliveries(Fifo *m, PyObject *arg) { return advance(m, arg, 1); }

static PyObject *fifo_backlog(Fifo *m, PyObject *unused) {
    return PyLong_FromSsize_t(m->n_wait + m->n_flight);
}

static PyObject *fifo_next_delivery(Fifo *m, PyObject *unused) {
    if (m->next_event == INFINITY) Py_RETURN_NONE;
    return PyFloat_FromDouble(m->next_event);
}

/* Fifo(timing, ties_by_id, times, times_obj, limit, record_type) */
static int fifo_init(Fifo *m, PyObject *args, PyObject *kwds) {
    PyObject *timing, *times, *times_obj, *record_type;
    int ties;
    Py_ssize_t limit;
    if (!PyArg_ParseTuple(args, "OpOOnO", &timing, &ties, &times, &times_obj, &limit,
                          &record_type))
        return -1;
    if (!PyTuple_Check(times) || PyTuple_GET_SIZE(times) != TABLE) {
        PyErr_Format(PyExc_ValueError, "times: a tuple of %d frame times", TABLE);
        return -1;
    }
    for (Py_ssize_t i = 0; i < TABLE; i++) {
        m->times[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(times, i));
        if (m->times[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    m->off_id = m->off_data = 0;
    if (PyType_Check(record_type)) {  /* Record's slots, read at their offsets */
        PyObject *a = PyObject_GetAttr(record_type, s_can_id);
        PyObject *b = a ? PyObject_GetAttr(record_type, s_data) : NULL;
        if (a && b && Py_IS_TYPE(a, &PyMemberDescr_Type) && Py_IS_TYPE(b, &PyMemberDescr_Type)
                && ((PyMemberDescrObject *)a)->d_member->type == T_OBJECT_EX
                && ((PyMemberDescrObject *)b)->d_member->type == T_OBJECT_EX) {
            m->off_id = ((PyMemberDescrObject *)a)->d_member->offset;
            m->off_data = ((PyMemberDescrObject *)b)->d_member->offset;
        }
        Py_XDECREF(a);
        Py_XDECREF(b);
        PyErr_Clear();
    }
    Py_INCREF(timing);
    Py_XSETREF(m->timing, timing);
    Py_INCREF(times_obj);
    Py_XSETREF(m->times_obj, times_obj);
    Py_INCREF(record_type);
    Py_XSETREF(m->record_type, record_type);
    m->ties = ties;
    m->limit = limit;
    m->free_at = 0.0;
    m->max_ready = -INFINITY;
    m->next_event = INFINITY;
    m->busy_s = 0.0;
    m->last_ready = -INFINITY;
    m->last_id = m->last_order = 0;
    m->order = m->frames = m->overflows = 0;
    return 0;
}

static void fifo_dealloc(Fifo *m) {
    for (Py_ssize_t i = 0; i < m->n_wait; i++) {
        Py_DECREF(m->wait[i].record);
        Py_DECREF(m->wait[i].direction);
    }
    for (Py_ssize_t i = 0; i < m->n_flight; i++) {
        Py_DECREF(m->flight[m->head + i].record);
        Py_DECREF(m->flight[m->head + i].direction);
    }
    PyMem_Free(m->wait);
    PyMem_Free(m->flight);
    Py_XDECREF(m->timing);
    Py_XDECREF(m->times_obj);
    Py_XDECREF(m->record_type);
    Py_TYPE(m)->tp_free((PyObject *)m);
}

static PyObject *get_ties(Fifo *m, void *unused) { return PyBool_FromLong(m->ties); }
static PyObject *get_false(Fifo *m, void *unused) { Py_RETURN_FALSE; }

static PyMethodDef fifo_methods[] = {
    {"submit", (PyCFunction)(void (*)(void))fifo_submit, METH_FASTCALL,
     "Medium.submit(record, ready, direction, now=None)"},
    {"submit_many", (PyCFunction)(void (*)(void))fifo_submit_many, METH_FASTCALL,
     "Medium.submit_many(records, ready, direction, now=None)"},
    {"advance", (PyCFunction)fifo_advance, METH_O, "Medium.advance(t)"},
    {"deliveries", (PyCFunction)fifo_deliveries, METH_O, "Medium.deliveries(t)"},
    {"backlog", (PyCFunction)fifo_backlog, METH_NOARGS, "Medium.backlog()"},
    {"next_delivery", (PyCFunction)fifo_next_delivery, METH_NOARGS, "Medium.next_delivery()"},
    {NULL, NULL, 0, NULL}
};

static PyMemberDef fifo_members[] = {
    {"next_event", T_DOUBLE, offsetof(Fifo, next_event), READONLY, "the next delivery"},
    {"busy_s", T_DOUBLE, offsetof(Fifo, busy_s), READONLY, "time on the wire so far"},
    {"frames", T_LONGLONG, offsetof(Fifo, frames), READONLY, "frames started"},
    {"overflows", T_LONGLONG, offsetof(Fifo, overflows), READONLY, "frames dropped"},
    {"timing", T_OBJECT, offsetof(Fifo, timing), READONLY, "the link's bit rates"},
    {NULL, 0, 0, 0, NULL}
};

static PyGetSetDef fifo_getset[] = {
    {"ties_by_id", (getter)get_ties, NULL, "ties in CAN id order", NULL},
    {"arbitrate", (getter)get_false, NULL, "False: a FIFO", NULL},
    {NULL, NULL, NULL, NULL, NULL}
};

static PyTypeObject FifoType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "_fo_bus.Fifo",
    .tp_basicsize = sizeof(Fifo),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "hil_mock.bus.Medium(timing, arbitrate=False, ties_by_id) in C",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)fifo_init,
    .tp_dealloc = (destructor)fifo_dealloc,
    .tp_methods = fifo_methods,
    .tp_members = fifo_members,
    .tp_getset = fifo_getset,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fo_bus", NULL, -1, NULL,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__fo_bus(void) {
    if (!(s_can_id = PyUnicode_InternFromString("can_id"))
        || !(s_data = PyUnicode_InternFromString("data")))
        return NULL;
    if (PyType_Ready(&FifoType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&FifoType);
    if (PyModule_AddObject(m, "Fifo", (PyObject *)&FifoType) < 0) {
        Py_DECREF(&FifoType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
