"""The compiled publishing step of Stream.write (streams/_publish.c) against the Python one."""
import mmap
import os
import subprocess
import sys

import numpy as np
import pytest

from streams import Stream, layout
from streams import stream as stream_module

needs_extension = pytest.mark.skipif(
    stream_module._publish is None,
    reason="streams._publish is not built here (no C compiler or Python headers at install) "
           f"or {stream_module.NO_EXTENSION_ENV} is set")


def _write_sequence(ring: int) -> bytes:
    """Create stream "twin", claim a reader slot, set cnt1, write frames (wrapping the ring, explicit and
    default cnt0, given atimes, an unclaimed slot left below the cap); return the file's bytes
    with what differs between two runs zeroed: the inode, the creation and last-access times and
    every writetime."""
    s = Stream.create("twin", shape=(3, 5), dtype="int16", ring=ring, semaphores=3)
    s.keywords["EXPTIME"] = 0.001
    r = s.reader()
    s._sems[2].flush()                           # one never-claimed slot, at 0 instead of 10
    s._hdr.cnt1 = 7                              # copied into each ring slot's metadata
    for k in range(1, 12):
        s.write(np.arange(15, dtype=np.int16).reshape(3, 5) * k,
                atime=(1_700_000_000 + k, 1000 * k), cnt0=100 + 3 * k if k % 4 == 0 else None)
    r.close()
    image = bytearray(open(s.path, "rb").read())
    sec = s.sections
    s.close()
    zeroed = [(layout.Header.inode.offset, 8), (layout.Header.writetime.offset, 16),
              (layout.Header.creationtime.offset, 16), (layout.Header.lastaccesstime.offset, 16)]
    zeroed += [(sec.cb_metadata + i * layout.CBFRAMEMD_SIZE + layout.CBFrameMD.writetime.offset,
                16) for i in range(ring)]
    for offset, n in zeroed:
        image[offset:offset + n] = bytes(n)
    return bytes(image)


@needs_extension
@pytest.mark.parametrize("ring", [0, 4])
def test_compiled_and_python_writes_leave_the_same_bytes(shm, monkeypatch, ring):
    compiled = _write_sequence(ring)
    monkeypatch.setattr(stream_module, "_publish", None)
    python = _write_sequence(ring)
    assert compiled == python
    s = Stream.open("twin")                      # and the result is a valid stream
    assert s.cnt0 == 100 + 3 * 8 + 3 and s.latest()[0][1, 1] == 6 * 11
    s.close()


@needs_extension
def test_a_non_contiguous_frame_is_written_by_value(shm):
    s = Stream.create("strided", shape=(4, 6), dtype="float64", ring=2)
    assert s._publisher is not None
    r = s.reader()
    source = np.arange(24.0).reshape(6, 4)
    s.write(source.T)                            # a transposed view: not C-contiguous
    got, info = r.read(1.0)
    assert info.cnt0 == 1 and (got == source.T).all()
    r.close()
    s.close()


def test_closing_a_stream_unmaps_it(shm, write_path):
    """The publisher's hold on the mapping is dropped first, so close() really unmaps."""
    s = Stream.create("shut", shape=(8,), ring=4)
    s.write(np.ones(8, np.float32))
    mm = s._mm
    s.close()
    assert mm.closed


@needs_extension
def test_the_publisher_refuses_offsets_outside_the_mapping():
    mapping = mmap.mmap(-1, 4096)
    ok = dict(frame_bytes=64, ring=2, nsem=2, sem_cap=10, data=1024, cb_data=2048,
              cb_metadata=512, md_size=48, md_cnt0=0, md_cnt1=8, md_atime=16, md_writetime=32,
              write=288, cnt0=264, cnt1=272, CBindex=296, CBcycle=304, atime=184, writetime=200,
              semaphores=3072, sem_write_pid=3200)
    publisher = stream_module._publish.Publisher(mapping, **ok)
    for field, bad, named in (("data", 4090, "data"), ("cb_data", 4000, "ring data"),
                              ("cnt0", 263, "cnt0"), ("semaphores", 4080, "semaphores"),
                              ("md_writetime", 40, "slot writetime"), ("data", -8, "data")):
        with pytest.raises(ValueError, match=named):
            stream_module._publish.Publisher(mapping, **{**ok, field: bad})
    with pytest.raises(BufferError):               # a read-only buffer cannot be a stream
        stream_module._publish.Publisher(b"\0" * 4096, **ok)
    with pytest.raises(ValueError, match="frame has 32 bytes, the stream's frames 64"):
        publisher.publish(np.zeros(8, np.float32), 1, 0, 0, os.getpid())
    publisher.release()
    with pytest.raises(ValueError, match="released"):
        publisher.publish(np.zeros(16, np.float32), 1, 0, 0, os.getpid())
    mapping.close()                                # nothing holds it any more


def test_the_environment_variable_selects_the_python_path(shm):
    check = ("import streams.stream as s; "
             "print(s._publish is None, s.Stream.create('envpath', (2,))._publisher is None)")
    env = {**os.environ, stream_module.NO_EXTENSION_ENV: "1"}
    out = subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["True", "True"]
