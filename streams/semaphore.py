"""Process-shared POSIX semaphores living inside a stream file, through libc and ctypes.

ImageStreamIO 2.00 keeps one unnamed ``sem_t`` per reader in the mapped file
(``sem_init(addr, pshared=1, 0)``); posix_ipc cannot reach those, libc can. Deadlines of
``sem_timedwait`` are CLOCK_REALTIME, which is what glibc measures them against.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import time

from .layout import SEM_T_SIZE


def _load_libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    try:
        libc.sem_timedwait
    except AttributeError:  # glibc < 2.34 keeps the semaphore calls in libpthread
        libc = ctypes.CDLL(ctypes.util.find_library("pthread"), use_errno=True)
    return libc


_libc = _load_libc()
_sem_init = _libc.sem_init
_sem_init.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint]
_sem_init.restype = ctypes.c_int
_sem_post = _libc.sem_post
_sem_post.argtypes = [ctypes.c_void_p]
_sem_post.restype = ctypes.c_int
_sem_trywait = _libc.sem_trywait
_sem_trywait.argtypes = [ctypes.c_void_p]
_sem_trywait.restype = ctypes.c_int
_sem_getvalue = _libc.sem_getvalue
_sem_getvalue.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)]
_sem_getvalue.restype = ctypes.c_int


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_sem_timedwait = _libc.sem_timedwait
_sem_timedwait.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Timespec)]
_sem_timedwait.restype = ctypes.c_int


def _value_word_is_count() -> bool:
    """True when a glibc ``sem_t``'s first 32-bit word is its count, as sem_getvalue reports.

    glibc >= 2.21 on 64-bit keeps ``uint64 data`` = count | nwaiters << 32 at offset 0; checked
    here on a scratch semaphore, so the writer can read the counts without a call per semaphore.
    """
    scratch = (ctypes.c_uint32 * (SEM_T_SIZE // 4))()
    if _sem_init(scratch, 1, 0) != 0:
        return False
    value = ctypes.c_int()
    for expected in (1, 2, 3):
        _sem_post(scratch)
        _sem_getvalue(scratch, value)
        if scratch[0] != expected or value.value != expected:
            return False
    return True


VALUE_WORD_IS_COUNT = _value_word_is_count()


class InFileSemaphore:
    """One ``sem_t`` at a fixed address of a mapped stream file.

    The mapping must stay open for as long as this object is used.
    """

    __slots__ = ("address", "_value", "_deadline")

    def __init__(self, address: int):
        self.address = ctypes.c_void_p(address)
        self._value = ctypes.c_int()
        self._deadline = _Timespec()

    def initialize(self, value: int = 0) -> None:
        """``sem_init`` as a process-shared semaphore (only when creating the stream)."""
        if _sem_init(self.address, 1, value) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"sem_init failed: {os.strerror(err)}")

    def post(self) -> None:
        """``sem_post``."""
        _sem_post(self.address)

    def value(self) -> int:
        """``sem_getvalue``."""
        _sem_getvalue(self.address, self._value)
        return self._value.value

    def trywait(self) -> bool:
        """``sem_trywait``: True when a post was consumed."""
        return _sem_trywait(self.address) == 0

    def flush(self) -> int:
        """Consume every pending post; return how many."""
        n = 0
        while _sem_trywait(self.address) == 0:
            n += 1
        return n

    def wait(self, timeout: float) -> bool:
        """``sem_timedwait`` for at most ``timeout`` seconds; True when woken by a post."""
        deadline_ns = time.clock_gettime_ns(time.CLOCK_REALTIME) + int(timeout * 1e9)
        self._deadline.tv_sec, self._deadline.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while True:
            if _sem_timedwait(self.address, self._deadline) == 0:
                return True
            err = ctypes.get_errno()
            if err == errno.ETIMEDOUT:
                return False
            if err != errno.EINTR:
                raise OSError(err, f"sem_timedwait failed: {os.strerror(err)}")


class SemaphoreArray:
    """The ``count`` consecutive in-file semaphores of a stream, as the writer posts them.

    ``buffer`` is a writable buffer over the semaphore section (``count`` x 32 bytes) whose
    first byte is at ``address``; it must stay mapped while this object is used.
    """

    __slots__ = ("sems", "_words", "_posts")

    def __init__(self, buffer, address: int, count: int):
        self.sems = [InFileSemaphore(address + SEM_T_SIZE * i) for i in range(count)]
        self._words = (memoryview(buffer).cast("I")
                       if VALUE_WORD_IS_COUNT and count else None)
        self._posts = [(i, SEM_T_SIZE // 4 * i, sem.address) for i, sem in enumerate(self.sems)]

    def post_below(self, cap: int, poster_pids, pid: int) -> None:
        """Post every semaphore whose value is below ``cap``, as ImageStreamIO's sempost(-1).

        Each one posted gets ``pid`` in ``poster_pids`` (the stream's semWritePID) first. The
        counts are read from memory rather than by a call per semaphore, so an unclaimed one
        sitting at the cap costs ~0.1 us; a post costs one libc call (plus a futex wake when a
        reader is waiting on it).
        """
        words = self._words
        for i, word, address in self._posts:
            if (words[word] if words is not None else self.sems[i].value()) < cap:
                poster_pids[i] = pid
                _sem_post(address)

    def release(self) -> None:
        """Drop the view of the mapping (before it is unmapped)."""
        if self._words is not None:
            self._words.release()
            self._words = None
        self.sems = []
        self._posts = []
