/* The compiled form of Stream.write's publishing step (the optional extension streams._publish).
 *
 * Stream.write checks the frame and the counter in Python; publish() then does what the Python
 * body does, in the same order: raise the write flag, copy the frame into the data buffer and the
 * ring slot, fill the slot's metadata and the header's times, advance the ring index and cnt0,
 * clear the flag, and post every semaphore whose value is below the cap (ImageStreamIO's
 * sempost(-1)), writing this PID in semWritePID first. The byte offsets all come from the caller
 * (streams.layout), so this file knows no layout of its own; they are checked against the mapping
 * once, when the Publisher is made.
 *
 * Readers rely on the stores becoming visible in program order (flag, frame, metadata, cnt0,
 * flag): each step is separated by a release fence, which costs no instruction on x86_64 (TSO
 * keeps stores in order; the fence stops the compiler moving them) and orders the stores on
 * weakly ordered CPUs too. The GIL is held throughout: AO frames are small (both copies of a
 * 256x256 float32 frame take tens of us), and a released GIL would let another thread unmap the
 * stream mid-copy.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <semaphore.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#define STORE_FENCE() __atomic_thread_fence(__ATOMIC_RELEASE)

typedef struct {        /* sizes and byte offsets in the mapping, checked against it once */
    Py_ssize_t frame_bytes, ring, nsem, sem_cap;
    Py_ssize_t data, cb_data, cb_metadata, md_size, md_cnt0, md_cnt1, md_atime, md_writetime;
    Py_ssize_t h_write, h_cnt0, h_cnt1, h_cbindex, h_cbcycle, h_atime, h_writetime;
    Py_ssize_t semaphores, sem_write_pid;
} Layout;

typedef struct {
    PyObject_HEAD
    Py_buffer mapping;   /* a writable export of the stream's mmap, held while in use */
    int held;
    Layout at;
} Publisher;

#define AT(type, offset) ((type *)(base + (offset)))

static PyObject *
Publisher_publish(Publisher *self, PyObject *const *args, Py_ssize_t nargs)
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
            PyErr_SetString(PyExc_ValueError, "the stream's mapping was released (stream closed)");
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

static PyObject *
Publisher_release(Publisher *self, PyObject *Py_UNUSED(ignored))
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
Publisher_init(Publisher *self, PyObject *args, PyObject *kwargs)
{
    static char *names[] = {
        "mapping", "frame_bytes", "ring", "nsem", "sem_cap", "data", "cb_data", "cb_metadata",
        "md_size", "md_cnt0", "md_cnt1", "md_atime", "md_writetime", "write", "cnt0", "cnt1",
        "CBindex", "CBcycle", "atime", "writetime", "semaphores", "sem_write_pid", NULL};
    PyObject *mapping;
    Layout at;   /* parsed and checked here; the Publisher takes it only when all is well */
    if (!PyArg_ParseTupleAndKeywords(
            args, kwargs, "O$nnnnnnnnnnnnnnnnnnnnn", names, &mapping, &at.frame_bytes,
            &at.ring, &at.nsem, &at.sem_cap, &at.data, &at.cb_data, &at.cb_metadata,
            &at.md_size, &at.md_cnt0, &at.md_cnt1, &at.md_atime, &at.md_writetime, &at.h_write,
            &at.h_cnt0, &at.h_cnt1, &at.h_cbindex, &at.h_cbcycle, &at.h_atime, &at.h_writetime,
            &at.semaphores, &at.sem_write_pid))
        return -1;
    Py_buffer view;
    if (PyObject_GetBuffer(mapping, &view, PyBUF_WRITABLE) < 0)
        return -1;
    Py_ssize_t n = view.len;
    Py_ssize_t ring = at.ring;
    int ok = at.frame_bytes > 0 && ring >= 0 && ring <= UINT32_MAX && at.nsem >= 0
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
            PyErr_SetString(PyExc_ValueError, "frame_bytes, ring or nsem out of range");
        PyBuffer_Release(&view);
        return -1;
    }
    if (self->held)
        PyBuffer_Release(&self->mapping);
    self->mapping = view;
    self->held = 1;
    self->at = at;
    return 0;
}

static void
Publisher_dealloc(Publisher *self)
{
    if (self->held)
        PyBuffer_Release(&self->mapping);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef Publisher_methods[] = {
    {"publish", (PyCFunction)(void (*)(void))Publisher_publish, METH_FASTCALL,
     "publish(frame, cnt0, atime_sec, atime_nsec, pid): write one checked frame and post."},
    {"release", (PyCFunction)Publisher_release, METH_NOARGS,
     "Drop the hold on the mapping (before it is closed); publish() then refuses."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject PublisherType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "streams._publish.Publisher",
    .tp_doc = "Publishes frames into one mapped ImageStreamIO 2.00 stream.",
    .tp_basicsize = sizeof(Publisher),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Publisher_init,
    .tp_dealloc = (destructor)Publisher_dealloc,
    .tp_methods = Publisher_methods,
};

static struct PyModuleDef publish_module = {
    PyModuleDef_HEAD_INIT, "streams._publish",
    "Compiled publishing step of streams.Stream.write.", -1, NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__publish(void)
{
    if (PyType_Ready(&PublisherType) < 0)
        return NULL;
    PyObject *module = PyModule_Create(&publish_module);
    if (module == NULL)
        return NULL;
    if (PyModule_AddIntConstant(module, "SEM_T_SIZE", (long)sizeof(sem_t)) < 0) {
        Py_DECREF(module);
        return NULL;
    }
    Py_INCREF(&PublisherType);
    if (PyModule_AddObject(module, "Publisher", (PyObject *)&PublisherType) < 0) {
        Py_DECREF(&PublisherType);
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
