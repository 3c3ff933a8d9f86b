"""Streams byte-compatible with milk ImageStreamIO 2.00: writer, lossless ring reader, keywords.

Memory-ordering note: the writer's protocol (write flag, data, ring slot, times, ring index,
cnt0, write flag, posts) relies on stores becoming visible in program order, which x86_64
guarantees (TSO). Readers validate every copy (see ``Reader.read``) and never return a torn frame.
"""
from __future__ import annotations

import ctypes
import errno
import fcntl
import functools
import math
import mmap
import os
import threading
import time
from collections import deque
from collections.abc import MutableMapping
from dataclasses import dataclass

import numpy as np

from . import layout
from .errors import NoFreeSemaphoreError, StreamChangedError, StreamError, StreamFormatError
from .semaphore import InFileSemaphore, SemaphoreArray

NO_EXTENSION_ENV = "RTFA_STREAMS_NO_EXTENSION"   # set (not "0"): pure Python hot paths
try:   # the compiled hot paths of write and read (streams/_fastpath.c), when it was built
    from . import _fastpath
except ImportError:
    _fastpath = None
if os.environ.get(NO_EXTENSION_ENV, "0") not in ("", "0") or (
        _fastpath and _fastpath.SEM_T_SIZE != layout.SEM_T_SIZE):
    _fastpath = None

DEFAULT_MODE = 0o660
RELINK_POLL_S = 0.2     # longest single semaphore wait before the reader checks for a new writer
PERIOD_STEPS = 15       # frame steps whose median is an anticipating reader's writer period
_NS = 1_000_000_000
_U64 = 2**64 - 1
_I64 = 2**63 - 1
_HEAD_WAIT_NS = 1_000_000   # a header held mid-write this long: give up, wait on the semaphore
_KEYWORD_READ_TRIES = 10000   # reads of a keyword slot that changed meanwhile before giving up

# Indices of the header fields the hot paths touch, in views of the mapping cast to bytes ('B'),
# 32-bit ('I') and 64-bit ('Q' counters, 'q' timespecs) words: set once, no ctypes object per call.
_H = layout.Header
_WRITE = _H.write.offset
_CBINDEX = _H.CBindex.offset // 4
_CNT0, _CNT1, _CBCYCLE = (_H.cnt0.offset // 8, _H.cnt1.offset // 8, _H.CBcycle.offset // 8)
_ATIME, _WRITETIME = _H.atime.offset // 8, _H.writetime.offset // 8
_MD_WORDS = layout.CBFRAMEMD_SIZE // 8          # per ring slot: cnt0, cnt1, atime, writetime
_MD_CNT0, _MD_CNT1 = layout.CBFrameMD.cnt0.offset // 8, layout.CBFrameMD.cnt1.offset // 8
_MD_ATIME, _MD_WRITETIME = layout.CBFrameMD.atime.offset // 8, layout.CBFrameMD.writetime.offset // 8
assert all(getattr(_H, f).offset % 8 == 0 for f in ("cnt0", "cnt1", "CBcycle", "atime", "writetime"))
assert _H.CBindex.offset % 4 == 0

_pid = os.getpid()      # this process's PID for semWritePID, refreshed in a forked child


def _refresh_pid() -> None:
    global _pid
    _pid = os.getpid()


os.register_at_fork(after_in_child=_refresh_pid)

_claimed_slots: set[tuple[int, int, int]] = set()   # (st_dev, inode, slot) held in this process
_claim_lock = threading.Lock()


def shm_dir() -> str:
    """Stream directory: $MILK_SHM_DIR if it exists, else /milk/shm, else /tmp (as ImageStreamIO)."""
    env = os.environ.get("MILK_SHM_DIR")
    if env and os.path.isdir(env):
        return env
    if os.path.isdir("/milk/shm"):
        return "/milk/shm"
    return "/tmp"


def stream_path(name: str) -> str:
    """Path of the file of stream ``name``: <shm_dir()>/<name>.im.shm."""
    if not name or "/" in name or len(name) > layout.NAME_MAX:
        raise ValueError(f"invalid stream name {name!r}: 1..{layout.NAME_MAX} chars, no '/'")
    return os.path.join(shm_dir(), name + ".im.shm")


def pid_alive(pid: int) -> bool:
    """True when ``pid`` is a running (not zombie) process (see :func:`maps_file` for reuse)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state not in (b"Z", b"X")


def maps_file(pid: int, dev: int, inode: int) -> bool | None:
    """Whether process ``pid`` has the file (``st_dev``, ``st_ino``) mapped: a stream's reader
    or writer always has, so a live PID that has not is a reused one. None when its
    /proc/PID/maps cannot be read (another user's process, or no /proc)."""
    major, minor = os.major(dev), os.minor(dev)
    try:
        with open(f"/proc/{pid}/maps", "rb") as f:
            for line in f:
                fields = line.split(maxsplit=5)
                if len(fields) > 4 and int(fields[4]) == inode:
                    file_major, _, file_minor = fields[3].partition(b":")
                    if (int(file_major, 16), int(file_minor, 16)) == (major, minor):
                        return True
    except (OSError, ValueError):
        return None
    return False


def holds_stream(pid: int, stream: "Stream") -> bool:
    """True when ``pid`` is alive and, where that can be checked, has ``stream`` mapped."""
    return pid_alive(pid) and maps_file(pid, stream._dev, stream._file_inode) is not False


def _now_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_REALTIME)


def _set_ts(ts: layout.Timespec, ns: int) -> None:
    ts.tv_sec, ts.tv_nsec = divmod(ns, _NS)


def _time_to_ns(t) -> int:
    """Epoch time given as float/int seconds or a (tv_sec, tv_nsec) pair, in nanoseconds.

    ValueError when it is not finite or outside 1970 .. 2**63 s (a timespec's range).
    """
    if isinstance(t, tuple):
        sec, nsec = t
        ns = int(sec) * _NS + int(nsec)
    else:
        seconds = float(t)
        if not math.isfinite(seconds):
            raise ValueError(f"atime {t!r} is not a finite time")
        ns = round(seconds * _NS)
    if not 0 <= ns < 2**63 * _NS:
        raise ValueError(f"atime {t!r} is outside 1970 .. 2**63 s since the epoch")
    return ns


@dataclass(slots=True)
class FrameInfo:
    """Metadata of a returned frame.

    cnt0 : the stream's frame counter of this frame.
    atime_ns, writetime_ns : acquisition and write times, ns since the epoch (CLOCK_REALTIME);
        0 when a C writer left the ring slot's metadata empty.
    lost : frames skipped just before this one (the reader fell more than ``ring`` behind).
    relinked : True on the first frame after the reader followed a re-created stream.
    """

    cnt0: int
    atime_ns: int
    writetime_ns: int
    lost: int = 0
    relinked: bool = False

    @property
    def atime(self) -> float:
        """Acquisition time, seconds since the epoch."""
        return self.atime_ns / _NS

    @property
    def writetime(self) -> float:
        """Write time, seconds since the epoch."""
        return self.writetime_ns / _NS


class Keywords(MutableMapping):
    """The stream's keyword slots as a mapping: int → 'L', float → 'D', str (≤ 15 chars) → 'S'.

    Nothing locks keyword writes. As in ImageStreamIO, a write bumps the slot's ``cnt`` once,
    when done (so its parity means nothing: milk writers leave it odd or even); a read is retried
    while ``cnt`` changes across it.
    """

    def __init__(self, slots, stream_name: str, readonly: bool = False):
        self._slots = slots
        self._stream_name = stream_name
        self._readonly = readonly

    def _refuse_if_readonly(self, name: str, what: str) -> None:
        if self._readonly:
            raise StreamError(f"stream '{self._stream_name}' was opened read-only: keyword "
                              f"{name!r} not {what}")

    def _index(self, name: str) -> int | None:
        key = name.encode()
        for i, kw in enumerate(self._slots):
            if kw.type in (b"L", b"D", b"S") and kw.name == key:
                return i
        return None

    def _read(self, i: int):
        kw = self._slots[i]
        for _ in range(_KEYWORD_READ_TRIES):
            before = kw.cnt
            kind = kw.type
            if kind == b"L":
                value = kw.value.numl
            elif kind == b"D":
                value = kw.value.numf
            else:
                value = kw.value.valstr.decode("ascii", "replace")
            comment = kw.comment.decode("ascii", "replace")
            if kw.cnt == before:
                return value, comment
        raise StreamError(f"stream '{self._stream_name}': keyword slot {i} changed during each of "
                          f"{_KEYWORD_READ_TRIES} reads (a writer rewriting it without pause?)")

    def __getitem__(self, name: str):
        i = self._index(name)
        if i is None:
            raise KeyError(f"stream '{self._stream_name}' has no keyword {name!r}")
        return self._read(i)[0]

    def comment(self, name: str) -> str:
        """The keyword's comment string."""
        i = self._index(name)
        if i is None:
            raise KeyError(f"stream '{self._stream_name}' has no keyword {name!r}")
        return self._read(i)[1]

    def __setitem__(self, name: str, value) -> None:
        self.set(name, value)

    def set(self, name: str, value, comment: str | None = None) -> None:
        """Set keyword ``name`` (≤ 15 ASCII chars) to ``value``, optionally with a comment."""
        self._refuse_if_readonly(name, "set")
        if not name or len(name.encode()) > layout.KEYWORD_NAME_MAX:
            raise ValueError(f"keyword name {name!r} must be 1..{layout.KEYWORD_NAME_MAX} chars")
        if isinstance(value, (bool, np.bool_)) or not isinstance(
                value, (int, float, str, np.integer, np.floating)):
            raise TypeError(f"keyword {name!r}: value {value!r} is not an int, float or str")
        if isinstance(value, (int, np.integer)) and not -2**63 <= int(value) < 2**63:
            raise ValueError(f"keyword {name!r}: integer {value!r} does not fit an 'L' keyword "
                             "(int64)")
        if isinstance(value, str) and len(value.encode()) > layout.KEYWORD_STRING_MAX:
            raise ValueError(f"keyword {name!r}: string {value!r} is longer than "
                             f"{layout.KEYWORD_STRING_MAX} bytes")
        if comment is not None and len(comment.encode()) > layout.KEYWORD_COMMENT_MAX:
            raise ValueError(f"keyword {name!r}: comment longer than "
                             f"{layout.KEYWORD_COMMENT_MAX} bytes")
        i = self._index(name)
        if i is None:
            free = [j for j, kw in enumerate(self._slots) if kw.type not in (b"L", b"D", b"S")]
            if not free:
                raise StreamError(f"stream '{self._stream_name}': all {len(self._slots)} keyword "
                                  "slots are used; create it with more keywords")
            i = free[0]
        kw = self._slots[i]
        kw.name = name.encode()
        if isinstance(value, str):
            kw.value.valstr = value.encode()
            kw.type = b"S"
        elif isinstance(value, (int, np.integer)):
            kw.value.numl = int(value)
            kw.type = b"L"
        else:
            kw.value.numf = float(value)
            kw.type = b"D"
        if comment is not None:
            kw.comment = comment.encode()
        kw.cnt += 1

    def __delitem__(self, name: str) -> None:
        self._refuse_if_readonly(name, "deleted")
        i = self._index(name)
        if i is None:
            raise KeyError(f"stream '{self._stream_name}' has no keyword {name!r}")
        kw = self._slots[i]
        kw.type = b"N"
        kw.cnt += 1

    def __iter__(self):
        names = [kw.name.decode("ascii", "replace") for kw in self._slots
                 if kw.type in (b"L", b"D", b"S")]
        return iter(names)

    def __len__(self) -> int:
        return sum(kw.type in (b"L", b"D", b"S") for kw in self._slots)


class Stream:
    """A mapped ImageStreamIO stream. Make one with ``Stream.create`` or ``Stream.open``.

    Frames are numpy arrays of C-order shape (size[2], size[1], size[0]): a 2-D frame is [y, x].
    """

    def __init__(self, path: str, fd: int, mm: mmap.mmap, version: str,
                 sections: layout.Sections | None = None, readonly: bool = False):
        self.path = path
        self.version = version
        self.readonly = readonly
        self._fd = fd
        self._mm = mm
        self._file_inode = os.fstat(fd).st_ino
        self._dev = os.fstat(fd).st_dev
        h = self._hdr = layout.Header.from_buffer(mm)
        sec = self.sections = sections or layout.sections_of(h, version)
        self.name = h.name.decode("ascii", "replace")
        self.shape = layout.numpy_shape(h.naxis, h.size)
        self.dtype = layout.DATATYPES[h.datatype]
        self.ring = int(h.CBsize)
        self._data = np.ndarray(self.shape, self.dtype, buffer=mm, offset=sec.data)
        cb_data = (np.ndarray((self.ring,) + self.shape, self.dtype, buffer=mm,
                              offset=sec.cb_data) if self.ring else ())
        self._cb_slots = list(cb_data)                        # one numpy view per ring slot
        self._read_pid = np.ndarray((h.sem,), np.int32, buffer=mm, offset=sec.sem_read_pid)
        self.keywords = Keywords((layout.Keyword * h.NBkw).from_buffer(mm, sec.keywords),
                                 self.name, readonly)
        self._views = views = [memoryview(mm)]

        def view(offset: int, nbytes: int, fmt: str):
            if nbytes == 0:
                return None
            views.append(views[0][offset:offset + nbytes].cast(fmt))
            return views[-1]

        self._hB = view(0, layout.HEADER_SIZE, "B")
        self._hI = view(0, layout.HEADER_SIZE, "I")
        self._hQ = view(0, layout.HEADER_SIZE, "Q")
        self._hq = view(0, layout.HEADER_SIZE, "q")
        self._mdQ = view(sec.cb_metadata, layout.CBFRAMEMD_SIZE * self.ring, "Q")
        self._mdq = view(sec.cb_metadata, layout.CBFRAMEMD_SIZE * self.ring, "q")
        self._wpid = view(sec.sem_write_pid, 4 * h.sem, "i")   # semWritePID
        if version == layout.VERSION:
            self._base = ctypes.c_char.from_buffer(mm)
            sem_bytes = layout.SEM_T_SIZE * h.sem
            self._sem_array = SemaphoreArray(views[0][sec.semaphores:sec.semaphores + sem_bytes],
                                             ctypes.addressof(self._base) + sec.semaphores, h.sem)
            self._sems = self._sem_array.sems
            self._fast = (_fast_path(mm, sec, h, self._data.nbytes)
                          if _fastpath and not readonly else None)
        else:
            from .legacy import open_named_semaphores
            self._base = self._sem_array = self._fast = None
            self._sems = open_named_semaphores(os.path.dirname(path), self.name, h.sem)
        if self._fast is not None:   # the readers' hot path in C: these shadow the methods
            self._head, self._copy_slot = self._fast.head, self._fast.copy_slot

    # ---------------------------------------------------------------- making and opening
    @classmethod
    def create(cls, name: str, shape, dtype="float32", ring: int = 64, semaphores: int = 10,
               keywords: int = 16, mode: int = DEFAULT_MODE,
               imagetype: int = layout.MATH_DATA) -> "Stream":
        """Create stream ``name``, replacing an existing one (the new file has a new inode).

        Parameters
        ----------
        shape : numpy C-order frame shape, 1 to 3 axes ([y, x] for 2-D).
        dtype : pixel type, one of ImageStreamIO's 13 types.
        ring : circular-buffer depth in frames (0: no ring, readers see only the newest frame).
        semaphores : semaphore slots, one per concurrent reader.
        keywords : keyword slots.
        mode : file permission bits (default 0o660; ImageStreamIO uses 0o666).
        """
        shape = tuple(int(n) for n in np.atleast_1d(shape)) if not isinstance(shape, int) \
            else (int(shape),)
        if not 1 <= len(shape) <= 3 or min(shape) < 1:
            raise ValueError(f"shape {shape} must have 1..3 axes, each >= 1")
        dt = np.dtype(dtype)
        if dt not in layout.DATATYPE_CODES:
            raise ValueError(f"dtype {dt} is not an ImageStreamIO type; use one of "
                             f"{sorted(str(d) for d in layout.DATATYPE_CODES)}")
        for label, value, top in (("ring", ring, 2**32 - 1), ("semaphores", semaphores, 2**16 - 1),
                                  ("keywords", keywords, 2**16 - 1)):
            if not 0 <= int(value) <= top:
                raise ValueError(f"{label}={value} must be in 0..{top}")
        path = stream_path(name)
        size = layout.header_size_from_shape(shape)
        nelement = math.prod(shape)
        sec = layout.compute_sections(nelement, dt.itemsize, len(shape), size, imagetype,
                                      keywords, semaphores, ring)
        tmp = f"{path}.{os.getpid()}.tmp"
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, mode)
        try:
            os.fchmod(fd, mode)
            os.ftruncate(fd, sec.file_size)
            mm = mmap.mmap(fd, sec.file_size)
            _initialize(mm, sec, name, shape, size, nelement, dt, imagetype, keywords,
                        semaphores, ring, os.fstat(fd).st_ino)
            os.rename(tmp, path)
        except BaseException:
            os.close(fd)
            os.unlink(tmp)
            raise
        return cls(path, fd, mm, layout.VERSION)

    @classmethod
    def open(cls, name: str, readonly: bool = False) -> "Stream":
        """Open an existing stream; FileNotFoundError names the path when it is absent.

        ``readonly``: for inspecting a stream one may not write (read permission is enough).
        The file is opened read-only and mapped copy-on-write, so the header, keywords,
        semaphore values and ``latest()`` follow the writer live, and nothing done through this
        object can reach the file: ``write`` and keyword assignments are refused. A reader
        (``reader()``) claims a slot and waits on a semaphore in the file, so it needs write
        access and opens the file on its own.
        """
        return cls.open_path(stream_path(name), readonly)

    @classmethod
    def open_path(cls, path: str, readonly: bool = False) -> "Stream":
        """Open the stream file at ``path``, refusing a corrupt, truncated or unknown one
        (``readonly``: see :meth:`open`)."""
        try:
            fd = os.open(path, os.O_RDONLY if readonly else os.O_RDWR)
        except FileNotFoundError:
            raise FileNotFoundError(errno.ENOENT, "no stream file", path) from None
        try:
            size = os.fstat(fd).st_size
            if size <= layout.HEADER_SIZE:
                raise StreamFormatError(f"{path}: file is {size} bytes, not more than the "
                                        f"{layout.HEADER_SIZE}-byte header: truncated")
            access = mmap.ACCESS_COPY if readonly else mmap.ACCESS_DEFAULT
            mm = mmap.mmap(fd, size, access=access)
            try:
                version, sections = layout.validate_header(layout.Header.from_buffer_copy(mm), size, path)
            except BaseException:
                mm.close()
                raise
        except BaseException:
            os.close(fd)
            raise
        return cls(path, fd, mm, version, sections, readonly)

    def close(self) -> None:
        """Unmap the stream (the file stays)."""
        if self._mm is None:
            return
        if self._fast is not None:
            self._fast.release()
        self._hdr = self._data = self._base = self._fast = None
        self._cb_slots = []
        self._read_pid = None
        self.keywords = None
        self._sems = []
        if self._sem_array is not None:
            self._sem_array.release()
            self._sem_array = None
        self._hB = self._hI = self._hQ = self._hq = self._mdQ = self._mdq = self._wpid = None
        for v in reversed(self._views):
            v.release()
        self._views = []
        try:
            self._mm.close()
        except BufferError:  # a view still exported elsewhere; the GC unmaps later
            pass
        os.close(self._fd)
        self._mm = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return (f"Stream({self.name!r}, shape={self.shape}, dtype={self.dtype}, "
                f"ring={self.ring}, path={self.path!r})")

    # ---------------------------------------------------------------- state
    @property
    def cnt0(self) -> int:
        """Frame counter of the newest frame (0 before the first write)."""
        return self._hdr.cnt0

    @property
    def inode(self) -> int:
        """Inode recorded in the header (the mapped file's inode when the header has none)."""
        return self._hdr.inode or self._file_inode

    def replaced(self) -> bool:
        """True when the file at this stream's path is no longer the one mapped (its writer
        re-created it). Compared with the mapped file's own device and inode, not the header's
        inode field, which a copied or restored file carries over. FileNotFoundError when the
        path is gone."""
        st = os.stat(self.path)
        return (st.st_ino, st.st_dev) != (self._file_inode, self._dev)

    @property
    def header(self) -> layout.Header:
        """The live header structure (read-only use)."""
        return self._hdr

    def semaphore_values(self) -> list[int]:
        """Current value of every semaphore."""
        return [s.value() for s in self._sems]

    def reader_pids(self) -> list[int]:
        """semReadPID of every slot (0 or -1: free)."""
        return [int(p) for p in self._read_pid]

    def writer_pids(self) -> list[int]:
        """semWritePID of every slot (the PID that last posted it)."""
        return list(self._wpid or ())

    # ---------------------------------------------------------------- writing
    def write(self, frame, atime=None, cnt0: int | None = None) -> int:
        """Copy ``frame`` in, stamp it, bump cnt0, post the semaphores; return the new cnt0.

        Every semaphore whose value is below 10 is posted and gets this PID in semWritePID
        (ImageStreamIO's rule), so C readers waiting on a fixed index are woken too. The frame
        is checked here; the publishing steps run in C (streams/_fastpath.c) where the extension
        was built, else the same steps in Python (``RTFA_STREAMS_NO_EXTENSION=1`` forces that).

        Parameters
        ----------
        frame : array of exactly the stream's shape and dtype.
        atime : acquisition time, epoch seconds (float) or (tv_sec, tv_nsec); default now.
        cnt0 : set the frame counter to this value (must exceed the current one) instead of
            adding 1, e.g. to carry a camera's hardware frame number.
        """
        if self._sem_array is None or self.readonly:
            raise StreamError(f"stream '{self.name}' is closed" if self._mm is None else
                              f"stream '{self.name}' was opened read-only" if self.readonly else
                              f"stream '{self.name}' is a legacy {self.version} stream: "
                              "read-only support")
        arr = frame if type(frame) is np.ndarray else np.asarray(frame)
        if arr.shape != self.shape or arr.dtype != self.dtype:
            raise ValueError(f"stream '{self.name}' expects shape {self.shape} dtype "
                             f"{self.dtype}; got shape {arr.shape} dtype {arr.dtype}")
        old_cnt0 = self._hQ[_CNT0]
        new_cnt0 = old_cnt0 + 1 if cnt0 is None else int(cnt0)
        if not old_cnt0 < new_cnt0 < 2**64:   # checked before the write flag is raised
            raise ValueError(f"stream '{self.name}': cnt0 must increase, it is {old_cnt0} "
                             f"and the next would be {new_cnt0} (at most 2**64 - 1)")
        a_sec, a_nsec = divmod(_now_ns() if atime is None else _time_to_ns(atime), _NS)
        if self._fast is None:
            self._publish_python(arr, new_cnt0, a_sec, a_nsec)
            return new_cnt0
        if not arr.flags.c_contiguous:
            arr = np.ascontiguousarray(arr)
        self._fast.publish(arr, new_cnt0, a_sec, a_nsec, _pid)
        return new_cnt0

    def _publish_python(self, arr: np.ndarray, new_cnt0: int, a_sec: int, a_nsec: int) -> None:
        """The publishing step of ``write`` without the extension: flag, copies, metadata,
        times, ring index, cnt0, flag, posts (streams/_fastpath.c does the same in C)."""
        hB, hI, hQ, hq = self._hB, self._hI, self._hQ, self._hq
        ring = self.ring
        if ring:   # the next position, worked out before the flag goes up (nothing fails after)
            index = hI[_CBINDEX] + 1
            cycle = hQ[_CBCYCLE]
            if index >= ring:
                index = 0
                cycle = (cycle + 1) & _U64   # a corrupt CBcycle of 2**64 - 1 wraps, as in C
        hB[_WRITE] = 1
        self._data[...] = arr
        if ring:
            self._cb_slots[index][...] = arr
            w = index * _MD_WORDS
            mdq = self._mdq
            self._mdQ[w + _MD_CNT0] = new_cnt0
            self._mdQ[w + _MD_CNT1] = hQ[_CNT1]
            mdq[w + _MD_ATIME] = a_sec
            mdq[w + _MD_ATIME + 1] = a_nsec
        w_sec, w_nsec = divmod(_now_ns(), _NS)
        if ring:
            mdq[w + _MD_WRITETIME] = w_sec
            mdq[w + _MD_WRITETIME + 1] = w_nsec
        hq[_WRITETIME] = w_sec
        hq[_WRITETIME + 1] = w_nsec
        hq[_ATIME] = a_sec
        hq[_ATIME + 1] = a_nsec
        if ring:
            hQ[_CBCYCLE] = cycle
            hI[_CBINDEX] = index
        hQ[_CNT0] = new_cnt0
        hB[_WRITE] = 0
        self._sem_array.post_below(layout.SEMAPHORE_MAXVAL, self._wpid, _pid)

    # ---------------------------------------------------------------- reading helpers
    def reader(self) -> "Reader":
        """A reader with its own semaphore slot, starting at the current frame."""
        return Reader(self.path)

    def latest(self, out: np.ndarray | None = None,
               timeout: float = 1.0) -> tuple[np.ndarray, FrameInfo]:
        """The newest frame (a copy) and its metadata, without waiting for a new one.
        StreamError when the write flag stays set for ``timeout`` s (a writer killed
        mid-frame)."""
        out = _output_buffer(self, out)
        got = self._copy_current(out, time.monotonic() + timeout)
        if got is None:
            raise StreamError(f"stream '{self.name}': the writer has held the write flag for "
                              f"over {timeout:g} s (a writer killed mid-frame?)")
        return out, got

    def _head(self):
        """Consistent (ring position, cnt0) of the newest frame, or None while mid-write
        (where the extension is built, its ``head`` does the same in C in place of this).

        A seqlock read: write flag clear, cnt0, the ring index, then the write flag and cnt0
        again in that order (a flag cleared by the next frame's end shows as a new cnt0),
        retried for up to 1 ms while the header is mid-write. A position beyond 2**63 - 1 (a
        corrupt CBcycle) raises StreamError, and so does a closed stream.
        """
        hB, hI, hQ = self._hB, self._hI, self._hQ
        if hB is None:
            raise StreamError(f"stream '{self.name}' is closed")
        deadline = 0
        while True:
            if not hB[_WRITE]:
                cnt = hQ[_CNT0]
                cycle = hQ[_CBCYCLE]
                index = hI[_CBINDEX]
                if not hB[_WRITE] and hQ[_CNT0] == cnt:
                    position = cycle * self.ring + index
                    if position > _I64:
                        _raise_position_error(self.name, cycle, self.ring, index)
                    return position, cnt
            now = time.monotonic_ns()              # mid-write: look again for _HEAD_WAIT_NS
            if not deadline:
                deadline = now + _HEAD_WAIT_NS
            elif now > deadline:
                return None

    def _copy_slot(self, position: int, out: np.ndarray, head) -> FrameInfo | None:
        """Copy ring position ``position``; None when the writer touched the slot meanwhile
        (where the extension is built, its ``copy_slot`` does the same in C in place of this).

        ``head`` is the (position, cnt0) read just before. When the write flag is still clear
        and cnt0 unchanged after the copy, nothing was written meanwhile (seqlock); otherwise
        the copy stands only if the slot's cnt0 did not change and the ring has not come round.
        """
        if self._mdQ is None:
            raise StreamError(f"stream '{self.name}' is closed")
        slot = position % self.ring
        w = slot * _MD_WORDS
        mdQ, mdq, hQ, hq = self._mdQ, self._mdq, self._hQ, self._hq
        cnt_before = mdQ[w + _MD_CNT0]
        out[...] = self._cb_slots[slot]
        atime_ns = mdq[w + _MD_ATIME] * _NS + mdq[w + _MD_ATIME + 1]
        writetime_ns = mdq[w + _MD_WRITETIME] * _NS + mdq[w + _MD_WRITETIME + 1]
        # ImageStreamIO's UpdateIm leaves the ring metadata at 0: the header's times are then
        # this frame's while it is the newest (checked with it below), unknown (0) otherwise.
        header_times = not writetime_ns and position == head[0]
        if header_times:
            atime_ns = hq[_ATIME] * _NS + hq[_ATIME + 1]
            writetime_ns = hq[_WRITETIME] * _NS + hq[_WRITETIME + 1]
        cnt = mdQ[w + _MD_CNT0]
        if self._hB[_WRITE] or hQ[_CNT0] != head[1]:
            head = self._head()
            if head is None or cnt != cnt_before or head[0] >= position + self.ring:
                return None
            if header_times:   # the header has moved on to a newer frame
                atime_ns = writetime_ns = 0
        if cnt == 0:  # a C writer that does not fill the ring metadata
            cnt = head[1] - (head[0] - position)
        return FrameInfo(cnt, atime_ns, writetime_ns)

    def _copy_current(self, out: np.ndarray, deadline: float) -> FrameInfo | None:
        """Copy the main data buffer, retrying torn copies until ``deadline`` (monotonic s)."""
        hB, hQ, hq = self._hB, self._hQ, self._hq
        while True:
            for _ in range(1000):
                if hB[_WRITE]:
                    continue
                cnt_before = hQ[_CNT0]
                out[...] = self._data
                atime_ns = hq[_ATIME] * _NS + hq[_ATIME + 1]
                writetime_ns = hq[_WRITETIME] * _NS + hq[_WRITETIME + 1]
                if not hB[_WRITE] and hQ[_CNT0] == cnt_before:
                    return FrameInfo(cnt_before, atime_ns, writetime_ns)
            if time.monotonic() > deadline:
                return None
            time.sleep(0)

    def _slot_lock(self):
        return _SlotLock(self._fd, self.sections.sem_read_pid, 4 * len(self._sems))


class _SlotLock:
    """Process- and thread-exclusive section around claiming a semReadPID slot."""

    def __init__(self, fd: int, start: int, length: int):
        self._args = (fd, start, length)

    def __enter__(self):
        _claim_lock.acquire()
        fd, start, length = self._args
        fcntl.lockf(fd, fcntl.LOCK_EX, length, start, os.SEEK_SET)

    def __exit__(self, *exc):
        fd, start, length = self._args
        fcntl.lockf(fd, fcntl.LOCK_UN, length, start, os.SEEK_SET)
        _claim_lock.release()


def _output_buffer(stream: Stream, out: np.ndarray | None) -> np.ndarray:
    if out is None:
        return np.empty(stream.shape, stream.dtype)
    if out.shape != stream.shape or out.dtype != stream.dtype or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous array of shape {stream.shape} dtype "
                         f"{stream.dtype}; got shape {out.shape} dtype {out.dtype}")
    return out


def _raise_position_error(name: str, cycle: int, ring: int, index: int):
    """Raise the StreamError of a ring position beyond 2**63 - 1 (both hot paths do)."""
    raise StreamError(f"stream '{name}': ring position CBcycle x CBsize + CBindex = {cycle} x "
                      f"{ring} + {index} is beyond 2**63 - 1: the header is corrupt")


def _fast_path(mm: mmap.mmap, sec: layout.Sections, h: layout.Header, frame_bytes: int):
    """The extension's FastPath for a mapped 2.00 stream, given every offset it uses and what
    it returns (FrameInfo) or raises (a corrupt ring position)."""
    md = layout.CBFrameMD
    name = h.name.decode("ascii", "replace")
    return _fastpath.FastPath(
        mm, name=name, frame_info=FrameInfo,
        bad_position=functools.partial(_raise_position_error, name),
        frame_bytes=frame_bytes, ring=int(h.CBsize), nsem=int(h.sem),
        sem_cap=layout.SEMAPHORE_MAXVAL, head_wait_ns=_HEAD_WAIT_NS, data=sec.data,
        cb_data=sec.cb_data, cb_metadata=sec.cb_metadata, md_size=layout.CBFRAMEMD_SIZE,
        md_cnt0=md.cnt0.offset, md_cnt1=md.cnt1.offset, md_atime=md.atime.offset,
        md_writetime=md.writetime.offset, write=_H.write.offset, cnt0=_H.cnt0.offset,
        cnt1=_H.cnt1.offset, CBindex=_H.CBindex.offset, CBcycle=_H.CBcycle.offset,
        atime=_H.atime.offset, writetime=_H.writetime.offset, semaphores=sec.semaphores,
        sem_write_pid=sec.sem_write_pid)


def _initialize(mm, sec, name, shape, size, nelement, dt, imagetype, nkw, nsem, ring, inode):
    """Fill a new, zeroed stream file; the version string goes in last."""
    h = layout.Header.from_buffer(mm)
    now = _now_ns()
    h.name = name.encode()
    h.naxis = len(shape)
    h.size[:] = size
    h.nelement = nelement
    h.datatype = layout.DATATYPE_CODES[dt]
    h.imagetype = imagetype
    _set_ts(h.creationtime, now)
    _set_ts(h.lastaccesstime, now)
    h.creatorPID = os.getpid()
    h.ownerPID = 0
    h.shared = 1
    h.inode = inode
    h.location = -1
    h.sem = nsem
    h.NBproctrace = layout.NB_PROCTRACE
    h.NBkw = nkw
    h.CBsize = ring
    h.imdatamemsize = nelement * dt.itemsize
    base_obj = ctypes.c_char.from_buffer(mm)
    base = ctypes.addressof(base_obj)
    for i in range(nsem):
        InFileSemaphore(base + sec.semaphores + layout.SEM_T_SIZE * i).initialize(0)
    InFileSemaphore(base + sec.semlog).initialize(0)
    del base_obj
    np.ndarray((nsem,), np.int32, buffer=mm, offset=sec.sem_read_pid)[:] = -1
    np.ndarray((nsem,), np.int32, buffer=mm, offset=sec.sem_write_pid)[:] = -1
    trig = np.ndarray((layout.NB_PROCTRACE,), np.int32, buffer=mm, offset=sec.proctrace + 48,
                      strides=(layout.PROCTRACE_SIZE,))
    trig[:] = -1   # STREAM_PROC_TRACE.trigsemindex
    for kw in (layout.Keyword * nkw).from_buffer(mm, sec.keywords):
        kw.type = b"N"
    h.version = layout.VERSION.encode()
    del h, trig


class Reader:
    """Reads every frame of a stream in order through its own semaphore slot.

    A slot is free when its semReadPID is 0 or -1, names a dead process, or names a live
    process that does not have the stream mapped (the PID was reused).

    A new reader starts at the current frame: its first ``read`` returns the first frame
    written after it was made. It returns frames losslessly while less than ``ring`` frames
    behind; further behind it skips to the oldest frame still held and reports the skipped
    count (``info.lost``, cumulative ``lost``).
    """

    def __init__(self, path: str):
        self._path = path
        self._stream = Stream.open_path(path)
        self.name = self._stream.name
        self.shape = self._stream.shape
        self.dtype = self._stream.dtype
        self.lost = 0
        self._pending_lost = 0
        self._relinked = False
        self._slot = None
        self._checked_out = None   # the last caller buffer found to fit (checked once)
        self._seen_cnt0 = -1       # cnt0 seen by the last attempt to read (spin polls for change)
        # Anticipating reads: (cnt0, writetime) of the last frame returned, the last frame
        # steps (ns), the writer's period (their median) and the next frame's due writetime.
        self._steps = deque(maxlen=PERIOD_STEPS)
        self._forget_cadence()
        self._claim_slot()
        self._start_at_current()

    @property
    def slot(self) -> int:
        """Index of the semaphore (and semReadPID entry) this reader holds."""
        return self._slot

    @property
    def stream(self) -> Stream:
        """The stream currently followed (replaced after a relink)."""
        return self._stream

    @property
    def frame_period(self) -> float | None:
        """The writer's frame period (s) learnt by anticipating reads; None until known."""
        return self._period_ns / _NS if self._period_ns else None

    def _start_at_current(self):
        s = self._stream
        self._skip_margin = 0
        if s.ring:
            deadline = time.monotonic() + 1.0
            head = s._head()
            while head is None and time.monotonic() < deadline:
                head = s._head()
            if head is None:   # a writer killed mid-frame left the write flag set: its position
                head = (s._hQ[_CBCYCLE] * s.ring + s._hI[_CBINDEX], s.cnt0)
            self._next, self._last_cnt0 = head[0] + 1, head[1]
        else:
            self._last_cnt0 = s.cnt0

    def _claim_slot(self):
        s = self._stream
        me = os.getpid()
        pids = s._read_pid
        if not len(pids):
            raise NoFreeSemaphoreError(f"stream '{s.name}' has no semaphores (made with 0): a "
                                       "reader waits on one of its own; poll latest() instead")
        with s._slot_lock():
            for i in range(len(pids)):
                pid = int(pids[i])
                mine = (s._dev, s._file_inode, i) in _claimed_slots
                if pid in (0, -1) or (pid == me and not mine) or (pid != me and not holds_stream(pid, s)):
                    pids[i] = me
                    _claimed_slots.add((s._dev, s._file_inode, i))
                    self._slot = i
                    break
            else:
                raise NoFreeSemaphoreError(
                    f"stream '{s.name}': all {len(pids)} semaphore slots are held by live "
                    f"processes (semReadPID {[int(p) for p in pids]}); close a reader or create "
                    "the stream with more semaphores")
        self._sem = s._sems[self._slot]
        self._sem.flush()

    def _release_slot(self):
        s = self._stream
        if self._slot is None or s._mm is None:
            return
        if int(s._read_pid[self._slot]) == os.getpid():
            s._read_pid[self._slot] = 0
        _claimed_slots.discard((s._dev, s._file_inode, self._slot))
        self._slot = None

    def close(self) -> None:
        """Give the semaphore slot back and unmap."""
        if self._stream is None:
            return
        self._release_slot()
        self._stream.close()
        self._stream = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def read(self, timeout: float = 1.0, out: np.ndarray | None = None, spin: float = 0.0,
             anticipate: float = 0.0):
        """The next unread frame (a copy, or ``out`` filled) and its FrameInfo.

        ``spin`` (s) polls the stream that long before sleeping on the semaphore: it trades a
        busy CPU for a lower wake-up latency. ``anticipate`` (s) does the same only around the
        next frame's expected time (the last frame's writetime plus the writer's period,
        estimated from the frames read): the reader sleeps on the semaphore until
        ``anticipate`` s before it, polls until ``anticipate`` s after it, then sleeps again.
        A paced writer's frames are then taken at polling latency for ~2 anticipate / period of
        a CPU (all of it when the period is shorter than 2 anticipate). Raises TimeoutError
        naming the stream and the wait when no frame came within ``timeout`` seconds,
        StreamChangedError when the stream was re-created with another shape or dtype.
        """
        if out is None:
            out = np.empty(self.shape, self.dtype)
        elif out is not self._checked_out:   # validated once per caller buffer
            self._checked_out = _output_buffer(self._stream, out)
        info = self._try_read(out)
        if info is None:
            if spin < 0 or anticipate < 0:
                raise ValueError(f"stream '{self.name}': read(spin={spin!r}, anticipate={anticipate!r}) "
                                 "needs both >= 0 s")
            if anticipate:
                info = self._anticipate_and_read(out, timeout, spin, anticipate)
            else:
                info = self._wait_and_read(out, timeout, spin)
        if self._pending_lost or self._relinked:
            info.lost = self._pending_lost
            info.relinked = self._relinked
            self._pending_lost = 0
            self._relinked = False
        if anticipate:
            self._track_period(info)
        return out, info

    def _track_period(self, info: FrameInfo) -> None:
        """Update the writer's period, the median frame step (writetime over cnt0) of the last
        ``PERIOD_STEPS`` frames (a pause, or a short catch-up burst after a writer's stall,
        barely moves it; a new rate is taken after half of them), and the next frame's due time,
        locked to the writer's cadence: 1/4 of a frame's offset from its prediction is kept, so
        one late frame does not shift the next window; an offset over half a period re-locks."""
        now = info.writetime_ns
        if not now:   # a writer that stamps no writetime (a relink forgets the cadence itself)
            self._forget_cadence()
        last, self._last_write = self._last_write, (info.cnt0, now) if now else None
        if last is not None and info.cnt0 > last[0] and now > last[1]:
            self._steps.append((now - last[1]) // (info.cnt0 - last[0]))
        if not self._steps:
            return
        period = self._period_ns = sorted(self._steps)[len(self._steps) // 2]
        offset = now - self._due_ns
        if self._due_ns and 2 * abs(offset) < period:
            self._due_ns += offset // 4 + period
        else:
            self._due_ns = now + period

    def _forget_cadence(self) -> None:
        self._last_write = None
        self._steps.clear()
        self._period_ns = self._due_ns = 0

    def _anticipate_and_read(self, out: np.ndarray, timeout: float, spin: float,
                             anticipate: float) -> FrameInfo:
        """Sleep on the semaphore until ``anticipate`` s before the next frame is due, then
        :meth:`_wait_and_read` polling until ``anticipate`` s after it (at least ``spin`` s)."""
        deadline = time.monotonic() + timeout
        window = spin
        while self._due_ns:
            due = (self._due_ns - time.clock_gettime_ns(time.CLOCK_REALTIME)) / _NS
            sleep = min(due - anticipate, deadline - time.monotonic(), RELINK_POLL_S)
            if sleep <= 0:
                window = max(spin, due + anticipate)
                break
            self._sem.flush()              # the posts of frames already taken by polling
            info = self._try_read(out)     # one written since the last look
            if info is None:
                if self._sem.wait(sleep):
                    info = self._try_read(out)
                else:
                    self.relink_if_recreated()
            if info is not None:
                return info
        return self._wait_and_read(out, max(deadline - time.monotonic(), 0.0), window)

    def _wait_and_read(self, out: np.ndarray, timeout: float, spin: float) -> FrameInfo:
        """Poll for ``spin`` s, then sleep on the semaphore until a frame or ``timeout``."""
        now = time.monotonic()
        deadline = now + timeout
        spin_until = now + min(spin, timeout)
        counter = self._stream._hQ
        while time.monotonic() < spin_until:
            if counter[_CNT0] != self._seen_cnt0:
                info = self._try_read(out)
                if info is not None:
                    return info
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if not self.relink_if_recreated():
                    raise TimeoutError(f"stream '{self.name}' ({self._path}): no new frame "
                                       f"within {timeout:.3f} s{self._missing_note()}")
            elif not self._sem.wait(min(remaining, RELINK_POLL_S)):
                self.relink_if_recreated()
            info = self._try_read(out)
            if info is not None:
                return info

    def latest(self, out: np.ndarray | None = None):
        """The newest frame and its FrameInfo, without waiting (the read position is kept)."""
        return self._stream.latest(out)

    def _try_read(self, out: np.ndarray) -> FrameInfo | None:
        """The next frame if the writer has made it, else None (records the cnt0 seen)."""
        s = self._stream
        if not s.ring:
            return self._read_main(out)
        while True:
            head = s._head()
            if head is None:
                return None
            self._seen_cnt0 = head[1]
            if head[0] < self._next:
                if head[1] > self._last_cnt0:   # cnt0 moved, the ring did not: a writer that
                    return self._read_main(out)  # bumps cnt0 without UpdateIm (older milk code)
                return None
            if head[0] - self._next >= s.ring:
                oldest = head[0] - s.ring + 1 + self._skip_margin
                self._note_lost(oldest - self._next)
                self._next = oldest
            info = s._copy_slot(self._next, out, head)
            if info is not None:
                self._next += 1
                self._skip_margin = 0
                self._last_cnt0 = info.cnt0
                return info
            self._skip_margin = min(self._skip_margin + 1, s.ring - 1)

    def _read_main(self, out: np.ndarray) -> FrameInfo | None:
        """The main buffer's frame when its cnt0 is not the last one returned (frames lost in
        between counted from cnt0), else None (records the cnt0 seen)."""
        info = self._stream._copy_current(out, time.monotonic())
        if info is None:
            return None
        self._seen_cnt0 = info.cnt0
        if info.cnt0 == self._last_cnt0:
            return None
        if info.cnt0 > self._last_cnt0 + 1:
            self._note_lost(info.cnt0 - self._last_cnt0 - 1)
        self._last_cnt0 = info.cnt0
        return info

    def _note_lost(self, n: int):
        self._pending_lost += n
        self.lost += n

    def _missing_note(self) -> str:
        if not os.path.exists(self._path):
            return "; the stream file is gone (writer stopped?)"
        return ""

    def relink_if_recreated(self) -> bool:
        """Follow a re-created stream (new inode) now; True when relinked. ``read`` does this on
        its own at each timeout; a process that holds a reader it is not reading from (waiting
        on another input) calls it to release a stale file."""
        old = self._stream
        try:
            if not old.replaced():
                return False
        except FileNotFoundError:
            return False
        try:
            new = Stream.open_path(self._path)
        except (FileNotFoundError, StreamFormatError):
            return False  # half-made: try again at the next timeout
        if new.shape != old.shape or new.dtype != old.dtype:
            new.close()
            raise StreamChangedError(
                f"stream '{self.name}' was re-created with shape {new.shape} dtype {new.dtype}; "
                f"this reader expects shape {old.shape} dtype {old.dtype}")
        self._release_slot()
        old.close()
        self._stream = new
        self._claim_slot()
        self._skip_margin = 0
        self._forget_cadence()
        self._next = 1
        self._last_cnt0 = 0
        self._relinked = True
        return True
