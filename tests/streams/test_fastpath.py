"""The compiled hot paths of Stream (streams/_fastpath.c) against the Python ones."""
import importlib.util
import mmap
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from streams import Stream, StreamError, layout
from streams import stream as stream_module

_not_built = pytest.mark.skipif(
    stream_module._fastpath is None,
    reason="streams._fastpath is not built here (no C compiler or Python headers at install) "
           f"or {stream_module.NO_EXTENSION_ENV} is set")


def needs_extension(test):
    """A test of the extension's own API: skipped where it is not built, run once (the
    directory's code_path fixture runs the other stream tests on both paths)."""
    return _not_built(pytest.mark.extension_api(test))


def _write_sequence(ring: int, position=None) -> bytes:
    """Create stream "twin", claim a reader slot, set cnt1, write frames (wrapping the ring,
    explicit and default cnt0, given atimes, an unclaimed slot left below the cap); return the
    file's bytes with what differs between two runs zeroed: the inode, the creation and
    last-access times and every writetime. ``position``: a (CBindex, CBcycle) to start from, as
    a foreign or corrupt header may hold."""
    s = Stream.create("twin", shape=(3, 5), dtype="int16", ring=ring, semaphores=3)
    s.keywords["EXPTIME"] = 0.001
    r = s.reader()                               # (made first: it reads the ring position)
    if position is not None:
        s._hdr.CBindex, s._hdr.CBcycle = position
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
@pytest.mark.parametrize("ring, position", [(0, None), (4, None), (4, (2**32 - 1, 5)),
                                            (4, (3, 2**64 - 1))],
                         ids=["no-ring", "ring", "CBindex-2**32-1", "CBcycle-2**64-1"])
def test_compiled_and_python_writes_leave_the_same_bytes(shm, monkeypatch, ring, position):
    compiled = _write_sequence(ring, position)
    monkeypatch.setattr(stream_module, "_fastpath", None)
    python = _write_sequence(ring, position)
    assert compiled == python
    s = Stream.open("twin")                      # and the result is a valid stream
    assert s.cnt0 == 100 + 3 * 8 + 3 and s.latest()[0][1, 1] == 6 * 11
    assert not s.header.write                    # the flag came down after every frame
    s.close()


def test_writes_are_stamped_with_the_realtime_clock(shm):
    """atime as given, writetime CLOCK_REALTIME at the write, in the header and the ring slot."""
    s = Stream.create("clock", shape=(2,), ring=2)
    r = s.reader()
    before = time.clock_gettime_ns(time.CLOCK_REALTIME)
    s.write(np.zeros(2, np.float32), atime=(1_700_000_000, 5))
    after = time.clock_gettime_ns(time.CLOCK_REALTIME)
    h = s.header
    assert before <= h.writetime.tv_sec * 10**9 + h.writetime.tv_nsec <= after
    assert (h.atime.tv_sec, h.atime.tv_nsec) == (1_700_000_000, 5)
    s.write(np.zeros(2, np.float32))             # the first frame is now an older ring slot
    info = r.read(1.0)[1]
    assert before <= info.writetime_ns <= after and info.atime_ns == 1_700_000_000 * 10**9 + 5
    r.close()
    s.close()


def test_writing_holds_no_reference_to_the_frame(shm):
    s = Stream.create("refs", shape=(8,), ring=2)
    f = np.zeros(8, np.float32)
    held = sys.getrefcount(f)
    for _ in range(1000):
        s.write(f)
    assert sys.getrefcount(f) == held
    s.close()


@needs_extension
def test_a_non_contiguous_frame_is_written_by_value(shm):
    s = Stream.create("strided", shape=(4, 6), dtype="float64", ring=2)
    assert s._fast is not None
    r = s.reader()
    source = np.arange(24.0).reshape(6, 4)
    s.write(source.T)                            # a transposed view: not C-contiguous
    got, info = r.read(1.0)
    assert info.cnt0 == 1 and (got == source.T).all()
    r.close()
    s.close()


def test_closing_a_stream_unmaps_it(shm):
    """The publisher's hold on the mapping is dropped first, so close() really unmaps."""
    s = Stream.create("shut", shape=(8,), ring=4)
    s.write(np.ones(8, np.float32))
    mm = s._mm
    s.close()
    assert mm.closed


_FITS = dict(name="fits", frame_info=stream_module.FrameInfo, bad_position=print,
             head_wait_ns=1000, frame_bytes=64, ring=2, nsem=2, sem_cap=10, data=1024, cb_data=2048,
             cb_metadata=512, md_size=48, md_cnt0=0, md_cnt1=8, md_atime=16, md_writetime=32,
             write=288, cnt0=264, cnt1=272, CBindex=296, CBcycle=304, atime=184, writetime=200,
             semaphores=3072, sem_write_pid=3200)   # offsets that fit a 4096-byte mapping


@needs_extension
@pytest.mark.parametrize("field, bad, named", [
    ("data", 4090, "data"), ("data", -8, "data"), ("cb_data", 4000, "ring data"),
    ("cb_metadata", 4050, "ring metadata"), ("write", 4096, "write flag"),
    ("cnt0", 263, "cnt0"), ("cnt1", 4092, "cnt1"), ("CBindex", 4094, "CBindex"),
    ("CBcycle", 301, "CBcycle"), ("atime", 4088, "atime"), ("writetime", 4084, "writetime"),
    ("semaphores", 4080, "semaphores"), ("sem_write_pid", 4092, "semWritePID"),
    ("md_cnt0", 44, "slot cnt0"), ("md_cnt1", 41, "slot cnt1"), ("md_atime", 40, "slot atime"),
    ("md_writetime", 40, "slot writetime"), ("nsem", 2**62, "semaphores|out of range"),
    ("ring", 2**40, "out of range"), ("frame_bytes", 0, "out of range")])
def test_the_publisher_refuses_offsets_outside_the_mapping(field, bad, named):
    mapping = mmap.mmap(-1, 4096)
    with pytest.raises(ValueError, match=named):
        stream_module._fastpath.FastPath(mapping, **{**_FITS, field: bad})
    mapping.close()                                # the refused Publisher holds nothing


@needs_extension
def test_the_publisher_is_safe_against_misuse():
    mapping = mmap.mmap(-1, 4096)
    publisher = stream_module._fastpath.FastPath(mapping, **_FITS)
    with pytest.raises(BufferError):               # a read-only buffer cannot be a stream
        stream_module._fastpath.FastPath(b"\0" * 4096, **_FITS)
    with pytest.raises(ValueError, match="frame has 32 bytes, the stream's frames 64"):
        publisher.publish(np.zeros(8, np.float32), 1, 0, 0, os.getpid())
    other = mmap.mmap(-1, 4096)
    with pytest.raises(TypeError):   # a failed re-initialisation keeps the checked layout
        publisher.__init__(other, **{**_FITS, "data": 2**40, "sem_write_pid": "x"})
    publisher.publish(np.full(16, 3.0, np.float32), 1, 0, 0, os.getpid())
    assert np.frombuffer(mapping, np.float32, 16, _FITS["data"]).tolist() == [3.0] * 16
    other.close()

    class ReleasesTheMapping:        # a conversion that closes the stream mid-call
        def __index__(self):
            publisher.release()
            return 0
    with pytest.raises(StreamError, match="stream 'fits' is closed"):
        publisher.publish(np.zeros(16, np.float32), 2, ReleasesTheMapping(), 0, os.getpid())
    mapping.close()                                # nothing holds it any more


@pytest.mark.parametrize("value, python", [("1", True), ("0", False), ("", False)])
def test_the_environment_variable_selects_the_python_path(shm, value, python):
    if not python and importlib.util.find_spec("streams._fastpath") is None:
        pytest.skip("streams._fastpath is not built here: nothing to keep")
    check = ("import streams.stream as s; "
             "print(s._fastpath is None, s.Stream.create('envpath', (2,))._fast is None)")
    env = {**os.environ, stream_module.NO_EXTENSION_ENV: value}
    out = subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [str(python)] * 2
