/* The compiled hot paths of streams.Stream (the optional extension streams._fastpath).
 *
 * publish(): Stream.write checks the frame and the counter in Python, then this does what its
 * Python body does, in the same order: raise the write flag, copy the frame into the data buffer
 * and the ring slot, fill the slot's metadata and the header's times, advance the ring index and
 * cnt0, clear the flag, and post every semaphore whose value is below the cap (ImageStreamIO's
 * sempost(-1)), writing this PID in semWritePID first.
 * head() and copy_slot(): the ring reader's seqlock reads, as Stream._head and Stream._copy_slot.
 * The byte offsets all come from the caller (streams.layout), so this file knows no layout of its
 * own; they are checked against the mapping once, when the FastPath is made.
 *
 * Memory order: the writer's steps (flag, frame, metadata, cnt0, flag) are separated by release
 * fences and the reader's loads by acquire fences, which cost no instruction on x86_64 (TSO; the
 * fences stop the compiler reordering) and order them on weakly ordered CPUs too. The GIL is held
 * throughout: AO frames are small (both copies of a 256x256 float32 frame take tens of us), and a
 * released GIL would let another thread unmap the stream mid-copy.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <semaphore.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#define STORE_FENCE() __atomic_thread_fence(__ATOMIC_RELEASE)
#define LOAD_FENCE() __atomic_thread_fence(__ATOMIC_ACQUIRE)

typedef struct {        /* sizes and byte offsets in the mapping, checked against it once */
    Py_ssize_t frame_bytes, ring, nsem, sem_cap, head_wait_ns;
    Py_ssize_t data, cb_data, cb_metadata, md_size, md_cnt0, md_cnt1, md_atime, md_writetime;
    Py_ssize_t h_write, h_cnt0, h_cnt1, h_cbindex, h_cbcycle, h_atime, h_writetime;
    Py_ssize_t semaphores, sem_write_pid;
} Layout;

typedef struct {
    PyObject_HEAD
    Py_buffer mapping;   /* a writable export of the stream's mmap, held while in use */
    int held;
    Layout at;
    PyObject *name;           /* the stream's name, for messages */
    PyObject *frame_info;     /* streams.stream.FrameInfo, what copy_slot returns */
    PyObject *bad_position;   /* raises the StreamError of a ring position beyond 2**63 - 1 */
} FastPath;

#define AT(type, offset) ((type *)(base + (offset)))

static PyObject *StreamError;   /* streams.errors.StreamError */

/* A 128-bit integer as a Python int (exact). */
static PyObject *
int128_value(__int128 v)
{
    if (v >= INT64_MIN && v <= INT64_MAX)
        return PyLong_FromLongLong((long long)v);
    if (v > 0 && v <= (__int128)UINT64_MAX)
        return PyLong_FromUnsignedLongLong((unsigned long long)v);
    int negative = v < 0;
    unsigned __int128 m = negative ? (unsigned __int128)(-(v + 1)) + 1 : (unsigned __int128)v;
    PyObject *high = PyLong_FromUnsignedLongLong((unsigned long long)(m >> 64));
    PyObject *low = PyLong_FromUnsignedLongLong((unsigned long long)m);
    PyObject *shift = PyLong_FromLong(64), *shifted = NULL, *sum = NULL, *result = NULL;
    if (high && low && shift && (shifted = PyNumber_Lshift(high, shift))
            && (sum = PyNumber_Or(shifted, low)))
        result = negative ? PyNumber_Negative(sum) : (Py_INCREF(sum), sum);
    Py_XDECREF(high); Py_XDECREF(low); Py_XDECREF(shift); Py_XDECREF(shifted); Py_XDECREF(sum);
    return result;
}

/* The StreamError of a use after close (NULL, to return). */
static PyObject *
closed_error(FastPath *self)
{
    return PyErr_Format(StreamError, "stream '%U' is closed", self->name);
}

static int64_t
monotonic_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

static PyObject *
FastPath_publish(FastPath *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "publish(frame, cnt0, atime_sec, atime_nsec, pid)");
        return NULL;
    }
    /* Every conversion (which may run Python code) comes before the mapping is looked at. */
    unsigned long long cnt0 = PyLong_AsUnsignedLongLong(args[1]);
    long long a_sec = PyLong_AsLongLong(args[2]);
    long long a_nsec = PyLong_AsLongLong(args[3]);
    long pid = PyLong_AsLong(args[4]);
    if (PyErr_Occurred())
        return NULL;
    Py_buffer frame;
    if (PyObject_GetBuffer(args[0], &frame, PyBUF_C_CONTIGUOUS) < 0)
        return NULL;   /* a non-contiguous frame: the caller copies it first */
    const Layout *at = &self->at;
    if (!self->held || frame.len != at->frame_bytes) {
        if (!self->held)
            closed_error(self);
        else
            PyErr_Format(PyExc_ValueError, "frame has %zd bytes, the stream's frames %zd",
                         frame.len, at->frame_bytes);
        PyBuffer_Release(&frame);
        return NULL;
    }
    char *base = self->mapping.buf;
    volatile uint8_t *write_flag = AT(uint8_t, at->h_write);
    *write_flag = 1;
    STORE_FENCE();
    memcpy(base + at->data, frame.buf, (size_t)at->frame_bytes);
    uint64_t index = 0;   /* 64-bit: a corrupt CBindex of 2**32 - 1 wraps into the next cycle */
    uint64_t cycle = 0;
    char *md = NULL;
    if (at->ring) {
        index = (uint64_t)*AT(uint32_t, at->h_cbindex) + 1;
        cycle = *AT(uint64_t, at->h_cbcycle);
        if (index >= (uint64_t)at->ring) {   /* cycle wraps modulo 2**64, as in Python */
            index = 0;
            cycle += 1;
        }
        memcpy(base + at->cb_data + (Py_ssize_t)index * at->frame_bytes, frame.buf,
               (size_t)at->frame_bytes);
        md = base + at->cb_metadata + (Py_ssize_t)index * at->md_size;
        *(uint64_t *)(md + at->md_cnt0) = cnt0;
        *(uint64_t *)(md + at->md_cnt1) = *AT(uint64_t, at->h_cnt1);
        ((int64_t *)(md + at->md_atime))[0] = a_sec;
        ((int64_t *)(md + at->md_atime))[1] = a_nsec;
    }
    PyBuffer_Release(&frame);
    struct timespec now;
    clock_gettime(CLOCK_REALTIME, &now);
    if (md) {
        ((int64_t *)(md + at->md_writetime))[0] = now.tv_sec;
        ((int64_t *)(md + at->md_writetime))[1] = now.tv_nsec;
    }
    AT(int64_t, at->h_writetime)[0] = now.tv_sec;
    AT(int64_t, at->h_writetime)[1] = now.tv_nsec;
    AT(int64_t, at->h_atime)[0] = a_sec;
    AT(int64_t, at->h_atime)[1] = a_nsec;
    if (at->ring) {
        *AT(uint64_t, at->h_cbcycle) = cycle;
        *AT(uint32_t, at->h_cbindex) = (uint32_t)index;
    }
    STORE_FENCE();
    *(volatile uint64_t *)AT(uint64_t, at->h_cnt0) = cnt0;
    STORE_FENCE();
    *write_flag = 0;
    STORE_FENCE();
    for (Py_ssize_t i = 0; i < at->nsem; i++) {
        sem_t *sem = AT(sem_t, at->semaphores) + i;
        int value;
        if (sem_getvalue(sem, &value) == 0 && value < at->sem_cap) {
            AT(int32_t, at->sem_write_pid)[i] = (int32_t)pid;
            sem_post(sem);
        }
    }
    Py_RETURN_NONE;
}


/* The newest frame's ring position and cnt0 (a seqlock read, as Stream._head): 1 when read,
   0 when the header stays mid-write for head_wait_ns, -1 with the error set when the position
   is beyond 2**63 - 1 (a corrupt CBcycle). */
static int
read_head(FastPath *self, uint64_t *position, uint64_t *cnt0)
{
    const Layout *at = &self->at;
    const char *base = self->mapping.buf;
    const volatile uint8_t *flag = (const volatile uint8_t *)(base + at->h_write);
    const volatile uint64_t *counter = (const volatile uint64_t *)(base + at->h_cnt0);
    int64_t deadline = 0;
    for (unsigned tries = 0;; tries++) {
        uint64_t cnt = 0, cycle = 0, index = 0;
        int consistent = !*flag;
        if (consistent) {
            LOAD_FENCE();
            cnt = *counter;
            cycle = *(const volatile uint64_t *)(base + at->h_cbcycle);
            index = *(const volatile uint32_t *)(base + at->h_cbindex);
            LOAD_FENCE();
            consistent = !*flag && *counter == cnt;
        }
        if (!consistent) {   /* mid-write: look again, for at most head_wait_ns */
            if (tries % 64 == 0) {
                int64_t now = monotonic_ns();
                if (!deadline)
                    deadline = now + at->head_wait_ns;
                else if (now > deadline)
                    return 0;
            }
            continue;
        }
        uint64_t pos;
        if (__builtin_mul_overflow(cycle, (uint64_t)at->ring, &pos)
                || __builtin_add_overflow(pos, index, &pos) || pos > INT64_MAX) {
            PyObject *r = PyObject_CallFunction(self->bad_position, "KnK",
                                                (unsigned long long)cycle, at->ring,
                                                (unsigned long long)index);
            Py_XDECREF(r);
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_RuntimeError, "ring position beyond 2**63 - 1");
            return -1;
        }
        *position = pos;
        *cnt0 = cnt;
        return 1;
    }
}

static PyObject *
FastPath_head(FastPath *self, PyObject *Py_UNUSED(ignored))
{
    if (!self->held)
        return closed_error(self);
    uint64_t position, cnt0;
    int got = read_head(self, &position, &cnt0);
    if (got < 0)
        return NULL;
    if (got == 0)
        Py_RETURN_NONE;
    return Py_BuildValue("(KK)", (unsigned long long)position, (unsigned long long)cnt0);
}

/* sec * 1e9 + nsec as a Python int (exact, as the Python path computes it: |sec| * 1e9 < 2**94). */
static PyObject *
ns_value(int64_t sec, int64_t nsec)
{
    return int128_value((__int128)sec * 1000000000 + nsec);
}

static PyObject *
FastPath_copy_slot(FastPath *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* As Stream._copy_slot: copy ring position `position` into `out`; None when the writer
       touched the slot meanwhile. `head` is the (position, cnt0) read just before. */
    if (nargs != 3 || !PyTuple_Check(args[2]) || PyTuple_GET_SIZE(args[2]) != 2) {
        PyErr_SetString(PyExc_TypeError, "copy_slot(position, out, (head_position, head_cnt0))");
        return NULL;
    }
    uint64_t position = PyLong_AsUnsignedLongLong(args[0]);
    uint64_t head_position = PyLong_AsUnsignedLongLong(PyTuple_GET_ITEM(args[2], 0));
    uint64_t head_cnt0 = PyLong_AsUnsignedLongLong(PyTuple_GET_ITEM(args[2], 1));
    if (PyErr_Occurred())
        return NULL;
    Py_buffer out;
    if (PyObject_GetBuffer(args[1], &out, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    const Layout *at = &self->at;
    if (!self->held || out.len != at->frame_bytes || at->ring == 0 || position > INT64_MAX
            || head_position > INT64_MAX) {
        if (!self->held)
            closed_error(self);
        else
            PyErr_Format(PyExc_ValueError, "copy_slot: out has %zd bytes (frames %zd), ring %zd, "
                         "positions %llu / %llu (at most 2**63 - 1)", out.len, at->frame_bytes,
                         at->ring, (unsigned long long)position,
                         (unsigned long long)head_position);
        PyBuffer_Release(&out);
        return NULL;
    }
    const char *base = self->mapping.buf;
    uint64_t slot = position % (uint64_t)at->ring;
    const char *md = base + at->cb_metadata + (Py_ssize_t)slot * at->md_size;
    const volatile uint64_t *md_cnt0 = (const volatile uint64_t *)(md + at->md_cnt0);
    const volatile int64_t *md_atime = (const volatile int64_t *)(md + at->md_atime);
    const volatile int64_t *md_writetime = (const volatile int64_t *)(md + at->md_writetime);
    uint64_t cnt_before = *md_cnt0;
    LOAD_FENCE();
    memcpy(out.buf, base + at->cb_data + (Py_ssize_t)slot * at->frame_bytes,
           (size_t)at->frame_bytes);
    PyBuffer_Release(&out);
    LOAD_FENCE();
    int64_t a_sec = md_atime[0], a_nsec = md_atime[1];
    int64_t w_sec = md_writetime[0], w_nsec = md_writetime[1];
    /* ImageStreamIO's UpdateIm leaves the ring metadata at 0: the header's times are then this
       frame's while it is the newest (checked with it below), unknown (0) otherwise. */
    int header_times = (__int128)w_sec * 1000000000 + w_nsec == 0 && position == head_position;
    if (header_times) {
        const volatile int64_t *h_atime = (const volatile int64_t *)(base + at->h_atime);
        const volatile int64_t *h_writetime = (const volatile int64_t *)(base + at->h_writetime);
        a_sec = h_atime[0];
        a_nsec = h_atime[1];
        w_sec = h_writetime[0];
        w_nsec = h_writetime[1];
    }
    uint64_t cnt = *md_cnt0;
    LOAD_FENCE();
    if (*(const volatile uint8_t *)(base + at->h_write)
            || *(const volatile uint64_t *)(base + at->h_cnt0) != head_cnt0) {
        int got = read_head(self, &head_position, &head_cnt0);
        if (got < 0)
            return NULL;
        if (got == 0 || cnt != cnt_before || head_position >= position + (uint64_t)at->ring)
            Py_RETURN_NONE;
        if (header_times)   /* the header has moved on to a newer frame */
            a_sec = a_nsec = w_sec = w_nsec = 0;
    }
    PyObject *fields[3];
    if (cnt == 0)   /* a C writer that does not fill the ring metadata */
        fields[0] = int128_value((__int128)head_cnt0
                                 - ((__int128)head_position - (__int128)position));
    else
        fields[0] = PyLong_FromUnsignedLongLong(cnt);
    fields[1] = ns_value(a_sec, a_nsec);
    fields[2] = ns_value(w_sec, w_nsec);
    PyObject *info = NULL;
    if (fields[0] && fields[1] && fields[2])
        info = PyObject_Vectorcall(self->frame_info, fields, 3, NULL);
    for (int i = 0; i < 3; i++)
        Py_XDECREF(fields[i]);
    return info;
}

static PyObject *
FastPath_release(FastPath *self, PyObject *Py_UNUSED(ignored))
{
    if (self->held) {
        PyBuffer_Release(&self->mapping);
        self->held = 0;
    }
    Py_RETURN_NONE;
}

static int
fits(Py_ssize_t offset, Py_ssize_t bytes, Py_ssize_t align, Py_ssize_t total, const char *what)
{
    if (offset < 0 || bytes < 0 || offset > total - bytes || offset % align) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes at offset %zd do not fit the %zd-byte "
                     "mapping %zd-aligned", what, bytes, offset, total, align);
        return 0;
    }
    return 1;
}

static int
FastPath_init(FastPath *self, PyObject *args, PyObject *kwargs)
{
    static char *names[] = {
        "mapping", "name", "frame_info", "bad_position", "frame_bytes", "ring", "nsem", "sem_cap",
        "head_wait_ns", "data", "cb_data", "cb_metadata",
        "md_size", "md_cnt0", "md_cnt1", "md_atime", "md_writetime", "write", "cnt0", "cnt1",
        "CBindex", "CBcycle", "atime", "writetime", "semaphores", "sem_write_pid", NULL};
    PyObject *mapping, *name, *frame_info, *bad_position;
    Layout at;   /* parsed and checked here; the FastPath takes it only when all is well */
    if (!PyArg_ParseTupleAndKeywords(
            args, kwargs, "O$UOOnnnnnnnnnnnnnnnnnnnnnn", names, &mapping, &name, &frame_info,
            &bad_position, &at.frame_bytes, &at.ring, &at.nsem, &at.sem_cap, &at.head_wait_ns,
            &at.data, &at.cb_data, &at.cb_metadata, &at.md_size, &at.md_cnt0, &at.md_cnt1, &at.md_atime, &at.md_writetime, &at.h_write,
            &at.h_cnt0, &at.h_cnt1, &at.h_cbindex, &at.h_cbcycle, &at.h_atime, &at.h_writetime,
            &at.semaphores, &at.sem_write_pid))
        return -1;
    Py_buffer view;
    if (PyObject_GetBuffer(mapping, &view, PyBUF_WRITABLE) < 0)
        return -1;
    Py_ssize_t n = view.len;
    Py_ssize_t ring = at.ring;
    int ok = at.frame_bytes > 0 && ring >= 0 && ring <= UINT32_MAX && at.nsem >= 0
        && at.head_wait_ns > 0
        && fits(at.data, at.frame_bytes, 1, n, "data")
        && fits(at.h_write, 1, 1, n, "write flag")
        && fits(at.h_cnt0, 8, 8, n, "cnt0") && fits(at.h_cnt1, 8, 8, n, "cnt1")
        && fits(at.h_cbindex, 4, 4, n, "CBindex") && fits(at.h_cbcycle, 8, 8, n, "CBcycle")
        && fits(at.h_atime, 16, 8, n, "atime") && fits(at.h_writetime, 16, 8, n, "writetime")
        && at.nsem <= PY_SSIZE_T_MAX / (Py_ssize_t)sizeof(sem_t)
        && fits(at.semaphores, at.nsem * (Py_ssize_t)sizeof(sem_t), 8, n, "semaphores")
        && fits(at.sem_write_pid, at.nsem * 4, 4, n, "semWritePID");
    if (ok && ring) {
        ok = at.frame_bytes <= PY_SSIZE_T_MAX / ring && at.md_size <= PY_SSIZE_T_MAX / ring
            && at.md_size % 8 == 0
            && fits(at.cb_data, ring * at.frame_bytes, 1, n, "ring data")
            && fits(at.cb_metadata, ring * at.md_size, 8, n, "ring metadata")
            && fits(at.md_cnt0, 8, 8, at.md_size, "slot cnt0")
            && fits(at.md_cnt1, 8, 8, at.md_size, "slot cnt1")
            && fits(at.md_atime, 16, 8, at.md_size, "slot atime")
            && fits(at.md_writetime, 16, 8, at.md_size, "slot writetime");
    }
    if (!ok) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "frame_bytes, ring, nsem or head_wait_ns out of range");
        PyBuffer_Release(&view);
        return -1;
    }
    if (!PyCallable_Check(frame_info) || !PyCallable_Check(bad_position)) {
        PyErr_SetString(PyExc_TypeError, "frame_info and bad_position must be callable");
        PyBuffer_Release(&view);
        return -1;
    }
    if (self->held)
        PyBuffer_Release(&self->mapping);
    self->mapping = view;
    self->held = 1;
    self->at = at;
    Py_INCREF(name);
    Py_INCREF(frame_info);
    Py_INCREF(bad_position);
    Py_XSETREF(self->name, name);
    Py_XSETREF(self->frame_info, frame_info);
    Py_XSETREF(self->bad_position, bad_position);
    return 0;
}

static void
FastPath_dealloc(FastPath *self)
{
    if (self->held)
        PyBuffer_Release(&self->mapping);
    Py_XDECREF(self->name);
    Py_XDECREF(self->frame_info);
    Py_XDECREF(self->bad_position);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef FastPath_methods[] = {
    {"publish", (PyCFunction)(void (*)(void))FastPath_publish, METH_FASTCALL,
     "publish(frame, cnt0, atime_sec, atime_nsec, pid): write one checked frame and post."},
    {"head", (PyCFunction)FastPath_head, METH_NOARGS,
     "head(): the newest frame's (ring position, cnt0), or None while mid-write."},
    {"copy_slot", (PyCFunction)(void (*)(void))FastPath_copy_slot, METH_FASTCALL,
     "copy_slot(position, out, head): a FrameInfo, or None when the slot changed meanwhile."},
    {"release", (PyCFunction)FastPath_release, METH_NOARGS,
     "Drop the hold on the mapping (before it is closed); publish() then refuses."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FastPathType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "streams._fastpath.FastPath",
    .tp_doc = "Publishes frames into one mapped ImageStreamIO 2.00 stream.",
    .tp_basicsize = sizeof(FastPath),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)FastPath_init,
    .tp_dealloc = (destructor)FastPath_dealloc,
    .tp_methods = FastPath_methods,
};

static struct PyModuleDef fastpath_module = {
    PyModuleDef_HEAD_INIT, "streams._fastpath",
    "Compiled publishing step of streams.Stream.write.", -1, NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__fastpath(void)
{
    PyObject *errors = PyImport_ImportModule("streams.errors");
    if (errors == NULL)
        return NULL;
    StreamError = PyObject_GetAttrString(errors, "StreamError");
    Py_DECREF(errors);
    if (StreamError == NULL)
        return NULL;
    if (PyType_Ready(&FastPathType) < 0)
        return NULL;
    PyObject *module = PyModule_Create(&fastpath_module);
    if (module == NULL)
        return NULL;
    if (PyModule_AddIntConstant(module, "SEM_T_SIZE", (long)sizeof(sem_t)) < 0) {
        Py_DECREF(module);
        return NULL;
    }
    Py_INCREF(&FastPathType);
    if (PyModule_AddObject(module, "FastPath", (PyObject *)&FastPathType) < 0) {
        Py_DECREF(&FastPathType);
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
