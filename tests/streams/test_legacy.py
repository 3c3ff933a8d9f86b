"""Reading 1.0x streams (named semaphores), written here by a writer of the old layout.

The layout is that of ImageStreamIO's named-semaphore era: packed sections, a 208-byte
SEMFILEDATA record per semaphore, semaphores named <dir as dots>.<name>_semNN. The released 1.05
(commit 601cd0e8) adds wCBindex/wCBcycle to the header (400 bytes) and a 3200-byte write history
at the end of the file: its offsets below are the ones milk's own 1.05 code, compiled here by
hand on 2026-12-16, printed (it is not vendored: this file writes the layout itself). The
variant without them (a 384-byte header) is kept for earlier 1.0x builds; 1.04 was not
available to check.
"""
import ctypes
import mmap
import os
import struct

import numpy as np
import posix_ipc
import pytest

from streams import Stream, StreamError
from streams import layout
from streams.inspect import show_stream
from streams.legacy import semaphore_name


def make_legacy_stream(directory, name, shape, nsem=3, nkw=2, version="1.05", write_history=True):
    size = layout.header_size_from_shape(shape)
    nelement = int(np.prod(shape))
    sec = layout.compute_sections(nelement, 4, len(shape), size, layout.MATH_DATA, nkw, nsem, 0,
                                  version=version, write_history=write_history)
    path = os.path.join(directory, name + ".im.shm")
    with open(path, "wb") as f:
        f.truncate(sec.file_size)
    fd = os.open(path, os.O_RDWR)
    mm = mmap.mmap(fd, sec.file_size)
    h = layout.Header.from_buffer(mm)
    h.name, h.naxis, h.nelement, h.datatype = name.encode(), len(shape), nelement, 9
    h.size[:] = size
    h.sem, h.NBkw, h.NBproctrace, h.shared = nsem, nkw, layout.NB_PROCTRACE, 1
    h.version = version.encode()
    if write_history:   # the released 1.05 header's imdatamemsize, after wCBindex and wCBcycle
        struct.pack_into("<Q", mm, 328, nelement * 4)
    sems = [posix_ipc.Semaphore(semaphore_name(directory, name, i), posix_ipc.O_CREAT,
                                initial_value=0) for i in range(nsem)]
    data = np.ndarray(shape, np.float32, buffer=mm, offset=sec.data)

    def write(value):
        h.write = 1
        data[...] = value
        h.cnt0 += 1
        h.write = 0
        for s in sems:
            s.release()

    def close():
        os.close(fd)
        for s in sems:
            s.unlink()
            s.close()
    return sec, write, close


def test_released_1_05_layout_is_what_its_c_code_lays_out():
    """Section offsets and file sizes printed by milk's 1.05 ImageStreamIO (commit 601cd0e8)."""
    def sections(shape, itemsize, cbsize):
        size = layout.header_size_from_shape(shape)
        return layout.compute_sections(int(np.prod(shape)), itemsize, len(shape), size, layout.MATH_DATA,
                                       2, 3, cbsize, version="1.05", write_history=True)
    big = sections((64, 64), 4, 0)
    assert (big.data, big.keywords, big.semaphores, big.sem_read_pid, big.proctrace, big.file_size) == (
        400, 16784, 17040, 17664, 17712, 21552)
    ring = sections((5, 3), 2, 4)
    assert (ring.data, ring.keywords, ring.semaphores, ring.sem_read_pid, ring.cb_metadata, ring.cb_data,
            ring.file_size) == (400, 430, 686, 1310, 1998, 2190, 5510)
    assert sections((5, 3), 2, 0).file_size == 5198
    with pytest.raises(ValueError, match="legacy"):
        layout.compute_sections(4, 4, 1, (4, 0, 0), layout.MATH_DATA, 1, 1, 0, write_history=True)


@pytest.mark.parametrize("version, write_history", [("1.05", True), ("1.05", False), ("1.04", False)])
def test_read_legacy_named_semaphore_stream(shm, version, write_history):
    sec, write, close = make_legacy_stream(str(shm), "old", (6, 5), version=version,
                                           write_history=write_history)
    assert sec.semlog is None and sec.sem_read_pid == sec.semaphores + 3 * 208  # packed
    assert sec.data == (400 if write_history else 384)
    s = Stream.open("old")
    assert s.version == version and s.shape == (6, 5) and s.sections == sec
    shown = show_stream("old")
    assert ("wCBindex" in shown) == write_history
    assert "imdatamemsize   120" in shown if write_history else "imdatamemsize   0" in shown
    with s.reader() as r:
        write(4.0)
        got, info = r.read(timeout=1.0)
        assert info.cnt0 == 1 and (got == 4.0).all()
        with pytest.raises(TimeoutError):
            r.read(timeout=0.2)
    with pytest.raises(StreamError, match="read-only"):
        s.write(np.zeros((6, 5), np.float32))
    s.close()
    close()


def test_semaphore_name_matches_imagestreamio():
    assert semaphore_name("/milk/shm", "cam", 3) == "/.milk.shm.cam_sem03"
    assert ctypes.sizeof(layout.Header) == 384
