"""Read support for ImageStreamIO 1.04/1.05 streams, whose semaphores are named POSIX ones.

Those versions pack the sections without 8-byte rounding, keep a 208-byte record
(``char fname[200]; ino_t inode``) per semaphore in the file where 2.00 keeps the ``sem_t``,
and name semaphore NN ``<shm dir with '/' as '.'>.<name>_semNN`` (the file
``/dev/shm/sem.<that>``). posix_ipc opens them.
"""
from __future__ import annotations

import posix_ipc


def semaphore_name(directory: str, name: str, index: int) -> str:
    """posix_ipc name of semaphore ``index`` of legacy stream ``name`` living in ``directory``."""
    return "/" + directory.rstrip("/").replace("/", ".") + f".{name}_sem{index:02d}"


class NamedSemaphore:
    """A named POSIX semaphore with the interface of ``InFileSemaphore``."""

    __slots__ = ("_sem",)

    def __init__(self, sem: posix_ipc.Semaphore):
        self._sem = sem

    def post(self) -> None:
        """``sem_post``."""
        self._sem.release()

    def value(self) -> int:
        """``sem_getvalue``."""
        return self._sem.value

    def trywait(self) -> bool:
        """True when a post was consumed."""
        try:
            self._sem.acquire(0)
        except posix_ipc.BusyError:
            return False
        return True

    def flush(self) -> int:
        """Consume every pending post; return how many."""
        n = 0
        while self.trywait():
            n += 1
        return n

    def wait(self, timeout: float) -> bool:
        """Wait at most ``timeout`` seconds; True when woken by a post."""
        try:
            self._sem.acquire(max(timeout, 0.0))
        except posix_ipc.BusyError:
            return False
        return True


def open_named_semaphores(directory: str, name: str, count: int) -> list[NamedSemaphore]:
    """Open (creating at 0 when absent, as ImageStreamIO 1.0x does) the stream's semaphores."""
    return [NamedSemaphore(posix_ipc.Semaphore(semaphore_name(directory, name, i),
                                               posix_ipc.O_CREAT, mode=0o660, initial_value=0))
            for i in range(count)]
