"""The worker's solves in a child process, so that a solve never holds the frame loop's GIL.

A solve (``rtfa.Snapshot.solve``: per-pixel SYRK and POSV through SciPy's BLAS/LAPACK wrappers)
holds the GIL for most of its ~0.1 s; in a thread of the worker it delayed the frame loop's
wake-ups by up to the interpreter's 5 ms switch interval (p99 ~4 ms measured while solving).
:class:`SolverProcess` runs ``snapshot.solve(method)`` in a spawned child instead. The
snapshot's large arrays (the per-frame fields, ~3 MB for T_c = 150, K = 14) travel out of band
through the pipe as raw bytes (``os.write`` releases the GIL), the rest (model, basis, form:
~1 MB) pickled; the result comes back pickled with the child's CPU time on solves (``cpu_s``).
The child runs at normal priority with ``run.blas_threads`` BLAS threads and exits when the
worker closes it or dies (its pipe closes).

``solve`` blocks its caller (the worker's background thread) until the result is back; it
raises :class:`SolveError` with the child's exception type and message when the solve failed.
"""
from __future__ import annotations

import copy
import multiprocessing
import os
import pickle
import signal
import threading
import time

import numpy as np

from .base import normal_priority

OUT_OF_BAND_BYTES = 1 << 16     # ndarray attributes at least this big travel as raw bytes
CLOSE_WAIT_S = 5.0


class SolveError(RuntimeError):
    """The solve raised in the child process; the message names its type and text."""


def _contiguous_base(a: np.ndarray) -> np.ndarray:
    """The C-contiguous array ``a`` views (``a`` itself when it owns its data), else a copy."""
    base = a
    while isinstance(base.base, np.ndarray):
        base = base.base
    if base.flags.c_contiguous:
        return base
    return np.ascontiguousarray(a)


def pack(snapshot) -> tuple[bytes, list[memoryview]]:
    """(pickled shell, raw buffers): the snapshot with its big arrays replaced by (buffer index,
    dtype, shape, strides, byte offset) specs, and those arrays' contiguous bases."""
    shell = copy.copy(snapshot)
    specs, buffers = {}, []
    for key, value in vars(snapshot).items():
        if isinstance(value, np.ndarray) and value.nbytes >= OUT_OF_BAND_BYTES:
            base = _contiguous_base(value)
            if base is not value and not np.may_share_memory(base, value):   # a copy
                value = base
            offset = value.__array_interface__["data"][0] - base.__array_interface__["data"][0]
            specs[key] = (len(buffers), value.dtype.str, value.shape, value.strides, offset)
            buffers.append(memoryview(base.reshape(-1)).cast("B"))
            setattr(shell, key, None)
    return pickle.dumps((shell, specs), protocol=pickle.HIGHEST_PROTOCOL), buffers


def unpack(meta: bytes, receive) -> object:
    """The snapshot rebuilt from :func:`pack`'s shell; ``receive(i)`` returns the bytes of
    buffer ``i`` as a writable uint8 array."""
    shell, specs = pickle.loads(meta)
    for key, (index, dtype, shape, strides, offset) in sorted(specs.items(),
                                                              key=lambda kv: kv[1][0]):
        raw = receive(index)
        setattr(shell, key, np.ndarray(shape, np.dtype(dtype), buffer=raw, offset=offset,
                                       strides=strides))
    return shell


def _serve(conn, blas_threads: int) -> None:
    """The child: solve each job until told to stop or the worker's end of the pipe closes.

    SIGINT is ignored: Ctrl-C in the worker's terminal (``rtfa-tmux stop``) reaches the whole
    process group; the worker then stops and closes this child itself, and a solve in flight
    must not die with a KeyboardInterrupt meanwhile."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from threadpoolctl import threadpool_limits
    normal_priority()
    threadpool_limits(blas_threads)
    used = 0.0                 # CPU seconds spent on jobs (not the start-up imports)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        meta, sizes, method = job
        started = time.process_time()

        def receive(index):
            raw = np.empty(sizes[index], np.uint8)
            conn.recv_bytes_into(raw)
            return raw

        try:
            snapshot = unpack(meta, receive)
            reply = ["ok", snapshot.solve(method)]
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the worker
            reply = ["error", f"{type(exc).__name__}: {exc}"]
        used += time.process_time() - started
        reply.append(used)
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


class SolverProcess:
    """A child process that solves snapshots; one solve at a time (calls are serialised)."""

    def __init__(self, blas_threads: int = 1, cpus: set[int] | None = None):
        self.blas_threads = int(blas_threads)
        self.cpus = cpus           # the child's CPU affinity; None: inherited
        self._context = multiprocessing.get_context("spawn")   # the worker has threads: no fork
        self._process = None
        self._conn = None
        self._lock = threading.Lock()
        self.cpu_s = 0.0           # CPU seconds the child had spent on solves at its last reply

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def start(self) -> None:
        """Spawn the child (about a second of imports) if it is not running. The calling
        thread is SCHED_OTHER while it spawns, so the child never imports at real-time
        priority."""
        if self._process is not None and self._process.is_alive():
            return
        parent, child = self._context.Pipe()
        self._process = self._context.Process(target=_serve, args=(child, self.blas_threads),
                                              name="rtfa-solver", daemon=True)
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        normal_priority()
        try:
            self._process.start()
        finally:
            if policy != os.SCHED_OTHER:
                os.sched_setscheduler(0, policy, param)
        child.close()
        if self.cpus is not None:
            os.sched_setaffinity(self._process.pid, self.cpus)
        self._conn = parent

    def solve(self, snapshot, method: str):
        """``snapshot.solve(method)`` in the child; the EstimateResult."""
        with self._lock:
            self.start()
            meta, buffers = pack(snapshot)
            try:
                self._conn.send((meta, [b.nbytes for b in buffers], method))
                for b in buffers:
                    self._conn.send_bytes(b)
                reply = self._conn.recv()
            except (EOFError, OSError) as exc:
                self._discard()
                raise SolveError(f"the solver process died ({type(exc).__name__}: {exc})") from None
        self.cpu_s = reply[2]
        if reply[0] == "error":
            raise SolveError(reply[1])
        return reply[1]

    def _discard(self) -> None:
        if self._process is not None:
            self._process.kill()
            self._process.join()
        if self._conn is not None:
            self._conn.close()
        self._process = self._conn = None

    def close(self) -> None:
        """Stop the child (a stop message, then SIGKILL after ``CLOSE_WAIT_S``)."""
        with self._lock:
            if self._process is None:
                return
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._process.join(CLOSE_WAIT_S)
            self._discard()
