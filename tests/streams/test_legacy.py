"""Reading a 1.05 stream (named semaphores), written here by a writer of the old layout.

The layout is rebuilt from ImageStreamIO's named-semaphore era sources (packed sections, a
208-byte SEMFILEDATA record per semaphore, semaphores named <dir as dots>.<name>_semNN); no real
old milk was available to cross-check it.
"""
import ctypes
import mmap
import os

import numpy as np
import posix_ipc
import pytest

from streams import Stream, StreamError
from streams import layout
from streams.legacy import semaphore_name


def make_legacy_stream(directory, name, shape, nsem=3, nkw=2, version="1.05"):
    size = layout.header_size_from_shape(shape)
    nelement = int(np.prod(shape))
    sec = layout.compute_sections(nelement, 4, len(shape), size, layout.MATH_DATA, nkw, nsem, 0,
                                  version=version)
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


@pytest.mark.parametrize("version", ["1.04", "1.05"])
def test_read_legacy_named_semaphore_stream(shm, version):
    sec, write, close = make_legacy_stream(str(shm), "old", (6, 5), version=version)
    assert sec.semlog is None and sec.sem_read_pid == sec.semaphores + 3 * 208  # packed
    s = Stream.open("old")
    assert s.version == version and s.shape == (6, 5)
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
