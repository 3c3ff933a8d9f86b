"""Single-process behaviour: writing, reading, the ring, keywords, slots, errors."""
import os
import subprocess
import sys
import threading
import time
import types

import numpy as np
import pytest

from streams import (NoFreeSemaphoreError, Stream, StreamChangedError, StreamError, semaphore,
                     shm_dir, stream_path)
from streams import layout
from streams.stream import _MD_WORDS, FrameInfo, maps_file


def frame(shape, value, dtype="float32"):
    return np.full(shape, value, dtype)


def test_shm_dir_order(tmp_path, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    assert shm_dir() == str(tmp_path)
    assert stream_path("cam") == os.path.join(str(tmp_path), "cam.im.shm")
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "missing"))
    assert shm_dir() == ("/milk/shm" if os.path.isdir("/milk/shm") else "/tmp")
    monkeypatch.delenv("MILK_SHM_DIR")
    assert shm_dir() == ("/milk/shm" if os.path.isdir("/milk/shm") else "/tmp")


def test_reader_starts_at_current_frame_and_reads_in_order(shm):
    s = Stream.create("camsci", shape=(64, 64), dtype="float32", ring=64, semaphores=10)
    s.write(frame((64, 64), 1.0))
    r = Stream.open("camsci").reader()
    with pytest.raises(TimeoutError, match=r"camsci.*0\.100 s"):
        r.read(timeout=0.1)                       # frame 1 predates the reader
    latest, info = r.latest()
    assert info.cnt0 == 1 and (latest == 1).all()
    for v in range(2, 12):
        s.write(frame((64, 64), v), atime=100.5 + v)
    for v in range(2, 12):
        got, info = r.read(timeout=1.0)
        assert info.cnt0 == v and (got == v).all() and info.lost == 0
        assert info.atime == pytest.approx(100.5 + v)
        assert info.writetime_ns > 0
    r.close()
    s.close()


def test_read_into_caller_buffer(shm):
    s = Stream.create("buf", shape=(8, 4), dtype="uint16", ring=4)
    r = s.reader()
    s.write(frame((8, 4), 3, "uint16"))
    out = np.zeros((8, 4), np.uint16)
    got, _ = r.read(1.0, out=out)
    assert got is out and (out == 3).all()
    with pytest.raises(ValueError, match=r"shape \(8, 4\) dtype uint16"):
        r.read(1.0, out=np.zeros((4, 8), np.uint16))
    r.close()
    s.close()


def test_ring_lossless_within_depth_and_exact_loss_beyond(shm):
    ring = 16
    s = Stream.create("ring", shape=(4, 4), ring=ring)
    r = s.reader()
    for v in range(1, ring + 1):                 # exactly `ring` frames behind: all held
        s.write(frame((4, 4), v))
    assert [r.read(1.0)[1].cnt0 for _ in range(ring)] == list(range(1, ring + 1))
    for v in range(ring + 1, ring + 1 + 3 * ring):
        s.write(frame((4, 4), v))
    got, info = r.read(1.0)
    assert info.lost == 2 * ring and info.cnt0 == 3 * ring + 1 and (got == info.cnt0).all()
    rest = [r.read(1.0)[1] for _ in range(ring - 1)]
    assert [i.cnt0 for i in rest] == list(range(3 * ring + 2, 4 * ring + 1))
    assert all(i.lost == 0 for i in rest) and r.lost == 2 * ring
    r.close()
    s.close()


def test_explicit_cnt0_is_carried(shm):
    s = Stream.create("hw", shape=(2, 2), ring=8)
    r = s.reader()
    s.write(frame((2, 2), 0), cnt0=1000)
    s.write(frame((2, 2), 0), cnt0=1005)
    assert [r.read(1.0)[1].cnt0 for _ in range(2)] == [1000, 1005]
    assert r.lost == 0                            # loss comes from ring positions, not cnt0
    with pytest.raises(ValueError, match="must increase.*1005.*1005"):
        s.write(frame((2, 2), 0), cnt0=1005)
    with pytest.raises(ValueError, match=r"at most 2\*\*64 - 1"):
        s.write(frame((2, 2), 0), cnt0=2**64)
    assert s.cnt0 == 1005
    s.write(frame((2, 2), 0), cnt0=2**64 - 1)       # the counter's last value
    with pytest.raises(ValueError, match=r"at most 2\*\*64 - 1"):
        s.write(frame((2, 2), 1))                  # no room for +1: refused before anything
    assert s.cnt0 == 2**64 - 1
    assert r.read(1.0)[1].cnt0 == 2**64 - 1
    with pytest.raises(TimeoutError):              # nothing half-written reaches a reader
        r.read(0.2)
    assert r.latest()[1].cnt0 == 2**64 - 1          # and the write flag is down (no torn state)
    r.close()
    s.close()


def test_no_ring_stream_sees_newest_and_counts_jumps(shm):
    s = Stream.create("flat", shape=(3,), dtype="float64", ring=0)
    r = s.reader()
    s.write(np.ones(3))
    assert r.read(1.0)[1].cnt0 == 1
    for _ in range(4):
        s.write(np.ones(3) * 2)
    got, info = r.read(1.0)
    assert info.cnt0 == 5 and info.lost == 3 and (got == 2).all()
    r.close()
    s.close()


def test_bad_write_leaves_stream_unchanged(shm):
    s = Stream.create("strict", shape=(4, 6), dtype="float32", ring=4)
    s.write(frame((4, 6), 1.0))
    before = open(s.path, "rb").read()
    with pytest.raises(ValueError, match=r"expects shape \(4, 6\) dtype float32; got shape "
                                         r"\(6, 4\) dtype float32"):
        s.write(frame((6, 4), 2.0))
    with pytest.raises(ValueError, match=r"dtype float32; got shape \(4, 6\) dtype float64"):
        s.write(frame((4, 6), 2.0, "float64"))
    for bad in (float("nan"), float("inf"), -1.0, 1e30, (-5, 0)):
        with pytest.raises(ValueError, match="atime"):
            s.write(frame((4, 6), 2.0), atime=bad)
    assert open(s.path, "rb").read() == before
    s.close()


def test_ring_copy_is_checked_against_the_head_read_before_it(shm):
    """The seqlock check after a ring copy: nothing written since the head was read, the copy
    stands; the head moved, it is read again and the copy stands only while its slot was not
    reused; the write flag set, the copy is refused."""
    s = Stream.create("seqlock", shape=(2,), ring=2)
    out = np.empty(2, np.float32)
    s.write(frame((2,), 1))
    head = s._head()
    assert s._copy_slot(head[0], out, head).cnt0 == 1
    s.write(frame((2,), 2))                       # a newer frame in the other slot
    assert s._copy_slot(head[0], out, head).cnt0 == 1 and out.tolist() == [1, 1]
    s.write(frame((2,), 3))                       # the ring came round: the slot now holds 3
    assert s._copy_slot(head[0], out, head) is None
    head = s._head()
    s.header.write = 1                            # a write begun since the head was read
    assert s._copy_slot(head[0], out, head) is None
    s.header.write = 0
    assert s._copy_slot(head[0], out, head).cnt0 == 3 and out.tolist() == [3, 3]
    s.close()


def test_stuck_write_flag_is_never_returned(shm):
    s = Stream.create("stuck", shape=(4,), ring=4)
    r = s.reader()
    s.write(np.ones(4, np.float32))
    s.header.write = 1                            # a writer killed mid-frame
    with pytest.raises(TimeoutError):
        r.read(timeout=0.3)
    s.header.write = 0
    assert r.read(0.5)[1].cnt0 == 1
    r.close()
    s.close()


def test_a_reader_made_while_the_write_flag_is_stuck_does_not_hang(shm):
    """A writer killed mid-frame leaves the flag set: a new reader starts at its ring position
    within a second (it used to spin for ever) and times out honestly."""
    s = Stream.create("stuck", shape=(4,), ring=4)
    s.write(np.ones(4, np.float32))
    s.header.write = 1
    t0 = time.monotonic()
    r = s.reader()
    assert time.monotonic() - t0 < 10.0          # bounded (1 s of retries), not for ever
    with pytest.raises(TimeoutError):
        r.read(timeout=0.2)
    with pytest.raises(StreamError, match="write flag for over 0.001 s"):
        s.latest(timeout=0.001)
    s.header.write = 0
    s.write(np.full(4, 2, np.float32))
    assert r.read(0.5)[1].cnt0 == 2
    r.close()
    s.close()


def test_a_ring_reader_sees_a_writer_that_bypasses_the_ring(shm):
    """Older milk code writes the main buffer, bumps cnt0 and posts, without UpdateIm's ring
    update: a reader of a ring stream takes those frames from the main buffer (it went mute)."""
    s = Stream.create("bypass", shape=(4,), ring=8)
    r = s.reader()
    s.write(np.ones(4, np.float32))
    assert r.read(0.5)[1].cnt0 == 1
    for value in (2, 3, 4):
        s._data[...] = value                      # what such a writer does
        s.header.cnt0 += 1
        for sem in s._sems:
            sem.post()
        got, info = r.read(0.5)
        assert info.cnt0 == value and np.all(got == value)
    s._data[...] = 9
    s.header.cnt0 += 2                            # one frame skipped by the writer
    assert r.read(0.5)[1].lost == 1
    s.write(np.full(4, 12, np.float32))           # the ring path again
    got, info = r.read(0.5)
    assert info.cnt0 == 7 and info.lost == 0 and np.all(got == 12)
    r.close()
    s.close()


def test_a_copied_stream_file_is_not_taken_for_a_recreated_one(shm):
    """A copy (a restored backup) carries the original's header inode: compared with the mapped
    file's own inode it is not 're-created', so a reader does not relink and re-deliver its
    frames at every timeout."""
    import shutil
    original = Stream.create("orig", shape=(4,), ring=4)
    shutil.copyfile(original.path, stream_path("copy"))
    copy = Stream.open("copy")
    assert copy.header.inode == original.inode and not copy.replaced()
    r = copy.reader()
    copy.write(np.ones(4, np.float32))
    assert r.read(0.5)[1].cnt0 == 1
    with pytest.raises(TimeoutError):
        r.read(timeout=0.1)
    assert not r.relink_if_recreated()
    Stream.create("copy", shape=(4,), ring=4)     # now re-created for real
    assert copy.replaced() and r.relink_if_recreated()
    r.close()
    for stream in (copy, original):
        stream.close()


def test_keyword_counts_follow_imagestreamio(shm):
    """A keyword write bumps cnt once, as ImageStreamIO documents, so a milk writer leaves it odd
    as often as even: a read of an odd cnt returns at once (it once spun on it for ever); a slot
    that changes during every read is an error, never a hang."""
    s = Stream.create("kwcnt", shape=(2,), keywords=2)
    s.keywords["GAIN"] = 42
    slot = s.keywords._slots[0]
    assert slot.cnt == 1
    s.keywords["GAIN"] = 43
    assert slot.cnt == 2
    slot.cnt = 7                              # left odd by a C writer
    got = []
    reader = threading.Thread(target=lambda: got.append(Stream.open("kwcnt").keywords["GAIN"]), daemon=True)
    reader.start()
    reader.join(5.0)
    assert got == [43]

    class Restless:                           # a slot whose cnt moves at every look
        def __init__(self, real):
            self.__dict__["real"], self.__dict__["reads"] = real, 0

        def __getattr__(self, name):
            if name == "cnt":
                self.__dict__["reads"] += 1
                return self.reads
            return getattr(self.real, name)

    s.keywords._slots = [Restless(slot), s.keywords._slots[1]]
    with pytest.raises(StreamError, match="keyword slot 0 changed during each of"):
        s.keywords["GAIN"]


def test_ring_frames_of_a_writer_that_leaves_the_ring_metadata_empty(shm):
    """ImageStreamIO's UpdateIm fills the ring slot but not its CBFRAMEMD (cnt0, times stay 0):
    cnt0 is inferred from the ring position; the times are the header's for the newest frame and
    unknown (0) for an older one, never another frame's."""
    s = Stream.create("bare_ring", shape=(2,), ring=4)
    r = Stream.open("bare_ring").reader()
    for value in (1.0, 2.0):
        s.write(frame((2,), value))
        w = s._hI[layout.Header.CBindex.offset // 4] * _MD_WORDS
        s._mdQ[w : w + _MD_WORDS] = memoryview(bytes(8 * _MD_WORDS)).cast("Q")
    older, info_older = r.read(timeout=1.0)
    newer, info_newer = r.read(timeout=1.0)
    assert (older[0], info_older.cnt0, info_older.writetime_ns, info_older.atime_ns) == (1.0, 1, 0, 0)
    assert (newer[0], info_newer.cnt0) == (2.0, 2)
    _, header = s.latest()
    assert info_newer.writetime_ns == header.writetime_ns > 0 and info_newer.atime_ns == header.atime_ns > 0
    r.close()


def test_keywords(shm):
    s = Stream.create("kw", shape=(2,), keywords=3)
    s.keywords["EXPTIME"] = 0.001
    s.keywords["NFRAME"] = 12
    s.keywords.set("FILTER", "H-band", comment="science filter")
    other = Stream.open("kw")
    assert dict(other.keywords) == {"EXPTIME": 0.001, "NFRAME": 12, "FILTER": "H-band"}
    assert other.keywords.comment("FILTER") == "science filter"
    s.keywords["NFRAME"] = 13
    assert other.keywords["NFRAME"] == 13 and len(other.keywords) == 3
    with pytest.raises(StreamError, match="all 3 keyword slots"):
        s.keywords["MORE"] = 1
    with pytest.raises(ValueError, match="longer than 15"):
        s.keywords["FILTER"] = "a string that is too long"
    with pytest.raises(TypeError):
        s.keywords["BAD"] = [1]
    for too_big in (2**64 + 5, np.uint64(2**63 + 1), -2**63 - 1):   # wrapped silently before
        with pytest.raises(ValueError, match="does not fit an 'L' keyword"):
            s.keywords["NFRAME"] = too_big
    s.keywords["NFRAME"] = -2**63
    assert other.keywords["NFRAME"] == -2**63
    del s.keywords["NFRAME"]
    assert "NFRAME" not in other.keywords
    with pytest.raises(KeyError, match="NFRAME"):
        other.keywords["NFRAME"]
    other.close()
    s.close()


def test_slots_are_never_shared_and_released(shm):
    s = Stream.create("slots", shape=(2,), semaphores=3)
    readers = [s.reader() for _ in range(3)]
    assert sorted(r.slot for r in readers) == [0, 1, 2]
    assert s.reader_pids() == [os.getpid()] * 3
    with pytest.raises(NoFreeSemaphoreError, match="all 3 semaphore slots are held"):
        s.reader()
    readers[1].close()
    assert s.reader_pids()[1] == 0
    with s.reader() as again:
        assert again.slot == 1
    assert s.reader_pids()[1] == 0
    for r in readers:
        r.close()
    s.close()


def test_a_stream_without_semaphores_says_so(shm):
    s = Stream.create("nosem", shape=(4,), semaphores=0)
    with pytest.raises(NoFreeSemaphoreError, match="has no semaphores"):
        s.reader()
    s.close()


def test_dead_pid_slot_is_reclaimed(shm):
    s = Stream.create("dead", shape=(2,), semaphores=1)
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    s._read_pid[0] = pid                          # left behind by a process now gone
    with s.reader() as r:
        assert r.slot == 0 and s.reader_pids() == [os.getpid()]
    s.close()


def test_recreated_stream_relinks_or_names_the_change(shm):
    s = Stream.create("re", shape=(4, 4), ring=8)
    r = s.reader()
    s.write(frame((4, 4), 1))
    assert r.read(1.0)[1].cnt0 == 1
    s2 = Stream.create("re", shape=(4, 4), ring=8)
    s2.write(frame((4, 4), 7))
    got, info = r.read(timeout=2.0)
    assert info.relinked and info.cnt0 == 1 and (got == 7).all()
    s2.write(frame((4, 4), 8))
    assert not r.read(1.0)[1].relinked
    s3 = Stream.create("re", shape=(5, 4), dtype="float64", ring=8)
    with pytest.raises(StreamChangedError, match=r"shape \(5, 4\) dtype float64.*"
                                                 r"shape \(4, 4\) dtype float32"):
        r.read(timeout=1.0)
    for x in (r, s, s2, s3):
        x.close()


def test_timeout_waits_as_long_as_asked(shm):
    s = Stream.create("slow", shape=(2,), ring=4)
    r = s.reader()
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="slow.*0.500 s"):
        r.read(timeout=0.5)
    assert 0.45 < time.monotonic() - t0 < 5.0
    r.close()
    s.close()


@pytest.mark.parametrize("code_path, value_word",
                         [("python", True), ("python", False), ("compiled", False)],
                         ids=["python-count-from-memory", "python-sem_getvalue", "compiled"],
                         indirect=["code_path"])
def test_writer_posts_every_semaphore_below_the_cap(shm, monkeypatch, code_path, value_word):
    """ImageStreamIO's rule: each write posts every semaphore whose value is below 10 and puts
    the writer's PID in its semWritePID; one at the cap is not posted. A C reader waiting on a
    fixed index it never claimed is woken too. (The Python path reads the counts from memory or
    through sem_getvalue; the compiled one always calls sem_getvalue.)"""
    if value_word and not semaphore.VALUE_WORD_IS_COUNT:
        pytest.skip("this libc's sem_t does not keep the count in its first word")
    monkeypatch.setattr(semaphore, "VALUE_WORD_IS_COUNT", value_word)
    s = Stream.create("posts", shape=(2,), semaphores=3)
    assert (s._sem_array._words is not None) == value_word      # the path this case names
    assert (s._fast is not None) == (code_path == "compiled")
    r = s.reader()
    zeros = np.zeros(2, np.float32)
    for k in range(1, 13):
        s.write(zeros)
        assert s.semaphore_values() == [min(k, 10)] * 3          # sem_getvalue's view
    assert s.writer_pids() == [os.getpid()] * 3
    s._wpid[2] = 4242                                         # as if another writer posted it
    s.write(zeros)
    assert s.writer_pids()[2] == 4242 and s.semaphore_values() == [10] * 3
    fixed = s._sems[2]                                        # a C tool on index 2, unclaimed
    assert fixed.flush() == 10
    s.write(zeros)
    assert fixed.wait(0.5) and s.writer_pids()[2] == os.getpid()
    assert s.semaphore_values() == [10, 10, 0]
    r.close()
    s.close()


@pytest.mark.parametrize("ring", [0, 4])
def test_spinning_reader_takes_a_frame_without_the_semaphore(shm, ring):
    """read(spin=S) polls cnt0 for up to S s: a frame written meanwhile is returned without
    sleeping on the semaphore."""
    s = Stream.create("spin", shape=(2,), ring=ring)
    r = s.reader()

    def no_wait(timeout):
        raise AssertionError("the spinning reader slept on its semaphore")

    r._sem = types.SimpleNamespace(wait=no_wait)
    writer = threading.Timer(0.05, s.write, args=(frame((2,), 5),))
    writer.start()
    got, info = r.read(timeout=10.0, spin=5.0)
    writer.join()
    assert info.cnt0 == 1 and got.tolist() == [5, 5]
    r.close()
    s.close()


def test_anticipating_read_learns_the_period_refuses_negative_margins_and_times_out(shm):
    """read(anticipate=A) learns the writer's period from the frames' writetimes; a writer that
    stops still gives a TimeoutError after the whole timeout (never earlier, never stale data)."""
    s = Stream.create("late", shape=(2,), ring=4)
    r = s.reader()
    with pytest.raises(ValueError, match="anticipate"):
        r.read(timeout=0.1, anticipate=-1e-3)
    assert r.frame_period is None
    for i in range(1, 6):
        s.write(frame((2,), i))
        got, info = r.read(timeout=1.0, anticipate=1e-3)
        assert info.cnt0 == i and got.tolist() == [i, i]
        time.sleep(0.02)
    assert r.frame_period == pytest.approx(0.02, rel=0.5)
    start = time.monotonic()
    with pytest.raises(TimeoutError, match="late"):
        r.read(timeout=0.3, anticipate=1e-3)
    assert time.monotonic() - start >= 0.3
    s.write(frame((2,), 9))
    assert r.read(timeout=1.0, anticipate=1e-3)[1].cnt0 == 6
    r.close()
    s.close()


def test_the_anticipating_reader_locks_to_the_writers_cadence(shm):
    """The due time follows a jittery 1 kHz writer to well under its jitter; a skipped frame,
    a pause and the catch-up burst after a writer's stall leave the period and re-lock the due
    time; a new rate is taken after half the frame steps kept."""
    s = Stream.create("cadence", shape=(2,), ring=4)
    r = s.reader()
    rng = np.random.default_rng(1)
    start, period = 10**18, 1_000_000
    misses = []
    for n in range(200):
        t = start + n * period + int(rng.uniform(-100_000, 100_000))   # +-100 us jitter
        if n > 50:
            misses.append(abs(t - r._due_ns))
        r._track_period(FrameInfo(n + 1, t, t))
    assert r.frame_period == pytest.approx(1e-3, rel=0.02)
    assert np.median(misses) < 80_000                     # the frames' own jitter: 50 us median
    t += 2 * period
    r._track_period(FrameInfo(202, t, t, lost=1))         # a skip
    assert r.frame_period == pytest.approx(1e-3, rel=0.02) and r._due_ns == t + r._period_ns
    t += 300 * period                                     # a pause
    r._track_period(FrameInfo(203, t, t))
    assert r._due_ns == t + r._period_ns and r.frame_period == pytest.approx(1e-3, rel=0.02)
    for n in range(204, 209):                             # a stall, then a burst catching up
        t += 50_000
        r._track_period(FrameInfo(n, t, t))
    assert r.frame_period == pytest.approx(1e-3, rel=0.1)   # not the burst's 50 us
    for n in range(209, 229):                             # now at 500 Hz
        t += 2 * period
        r._track_period(FrameInfo(n, t, t))
    assert r.frame_period == pytest.approx(2e-3, rel=0.02)
    assert abs(r._due_ns - (t + 2 * period)) < 100_000     # locked again
    r.close()
    s.close()


def test_an_anticipating_reader_forgets_the_old_writers_cadence_on_relink(shm):
    s = Stream.create("recadence", shape=(2,), ring=8)
    r = s.reader()
    for i in range(1, 4):
        s.write(frame((2,), i))
        r.read(timeout=1.0, anticipate=1e-3)
        time.sleep(0.01)
    assert r.frame_period is not None
    s2 = Stream.create("recadence", shape=(2,), ring=8)
    s2.write(frame((2,), 7))
    _, info = r.read(timeout=2.0, anticipate=1e-3)
    assert info.relinked and r.frame_period is None and r._due_ns == 0
    r.close()
    s.close()
    s2.close()


def test_a_slot_named_by_a_reused_pid_is_free(shm):
    """A live process that does not have the stream mapped is not its reader (the PID was
    reused after the reader died): its slot is taken; this process, which maps it, is seen."""
    s = Stream.create("reuse", shape=(2,), semaphores=2)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert maps_file(os.getpid(), s._dev, s._file_inode) is True
        assert maps_file(other.pid, s._dev, s._file_inode) is False
        s._read_pid[:] = other.pid            # both slots name a live stranger
        r = s.reader()
        assert r.slot == 0 and s.reader_pids() == [os.getpid(), other.pid]
        r.close()
    finally:
        other.kill()
        other.wait()
    s.close()


def test_a_forked_writer_puts_its_own_pid_in_semwritepid(shm):
    s = Stream.create("forked", shape=(2,), semaphores=2)
    pid = os.fork()
    if pid == 0:
        try:
            s.write(np.zeros(2, np.float32))
        finally:
            os._exit(0)
    os.waitpid(pid, 0)
    assert s.cnt0 == 1 and s.writer_pids() == [pid, pid]
    s.close()


def test_writing_a_closed_stream_says_it_is_closed(shm):
    s = Stream.create("shut", shape=(2, 2), ring=4)
    s.close()
    with pytest.raises(StreamError, match="stream 'shut' is closed"):
        s.write(frame((2, 2), 0))


def test_a_read_only_view_follows_the_writer_and_cannot_change_the_file(shm):
    s = Stream.create("peek", shape=(2, 3), ring=4, semaphores=2)
    s.keywords["EXPTIME"] = 0.001
    r = s.reader()
    s.write(frame((2, 3), 1.0))
    view = Stream.open("peek", readonly=True)
    assert view.readonly and not s.readonly
    s.write(frame((2, 3), 7.0))                  # written after the view was made: seen live
    s.keywords["EXPTIME"] = 0.002
    got, info = view.latest()
    assert view.cnt0 == 2 and info.cnt0 == 2 and (got == 7.0).all()
    assert view.keywords["EXPTIME"] == 0.002
    assert view.semaphore_values() == s.semaphore_values() and view.reader_pids()[r.slot] > 0
    before = open(s.path, "rb").read()
    with pytest.raises(StreamError, match="stream 'peek' was opened read-only"):
        view.write(frame((2, 3), 9.0))
    with pytest.raises(StreamError, match="read-only: keyword 'EXPTIME' not set"):
        view.keywords["EXPTIME"] = 5.0
    with pytest.raises(StreamError, match="read-only: keyword 'EXPTIME' not deleted"):
        del view.keywords["EXPTIME"]
    assert open(s.path, "rb").read() == before
    s.write(frame((2, 3), 8.0))
    assert [r.read(1.0)[1].cnt0 for _ in range(3)] == [1, 2, 3]   # the real reader: all there
    assert view.latest()[1].cnt0 == 3
    view.close()
    r.close()
    s.close()


@pytest.mark.parametrize("cycle", [2**61, 2**62], ids=["2**63", "beyond-2**64"])
def test_a_corrupt_ring_position_is_named_not_read(shm, cycle):
    s = Stream.create("corrupt", shape=(2,), ring=4)
    r = s.reader()
    s._hdr.CBcycle = cycle                       # x 4 frames: 2**63, or past 64 bits
    with pytest.raises(StreamError, match=rf"stream 'corrupt': ring position CBcycle x CBsize "
                                          rf"\+ CBindex = {cycle} x 4 \+ 0 is beyond"):
        r.read(0.2)
    s._hdr.CBcycle = 0
    r.close()
    s.close()


def test_ring_reads_take_exact_counters_and_times_at_their_limits(shm):
    """cnt0 near 2**64 inferred for a slot a C writer left without metadata, and times far from
    now, come back exactly (no 64-bit wrap)."""
    s = Stream.create("limits", shape=(2,), ring=4)
    r = s.reader()
    s.write(frame(2, 1.0), cnt0=2**63 + 5, atime=(10**10, 5))
    slot = s._hI[layout.Header.CBindex.offset // 4]
    s._mdQ[slot * _MD_WORDS + layout.CBFrameMD.cnt0.offset // 8] = 0   # as ImageStreamIO leaves it
    _, info = r.read(1.0)
    assert info.cnt0 == 2**63 + 5 and info.atime_ns == 10**10 * 10**9 + 5
    s.write(frame(2, 2.0), atime=(2**40, 7))     # past 2**64 ns
    assert r.read(1.0)[1].atime_ns == 2**40 * 10**9 + 7
    r.close()
    s.close()


def test_a_header_that_moved_on_during_the_copy_gives_no_times(shm):
    """A slot without ring metadata takes the header's times only while it is the newest frame:
    when the header moved on during the copy, its times are unknown (0), never the next's."""
    s = Stream.create("moved", shape=(2,), ring=4)

    def write_like_update_im(value):             # the slot's metadata left at 0
        s.write(frame(2, value), atime=(1_700_000_000 + int(value), 0))
        slot = s._hI[layout.Header.CBindex.offset // 4]
        for k in range(_MD_WORDS):
            s._mdq[slot * _MD_WORDS + k] = 0
    out = np.empty(2, np.float32)
    write_like_update_im(1.0)
    head = s._head()
    info = s._copy_slot(head[0], out, head)
    assert info.atime_ns == 1_700_000_001 * 10**9 and info.cnt0 == 1   # the newest: header's
    write_like_update_im(2.0)                    # the header moves on after `head` was read
    info = s._copy_slot(head[0], out, head)
    assert (info.cnt0, info.atime_ns, info.writetime_ns) == (1, 0, 0) and out.tolist() == [1, 1]
    s.close()


def test_the_head_waits_out_a_write_in_progress_for_a_millisecond(shm):
    s = Stream.create("midwrite", shape=(2,), ring=4)
    s.write(frame(2, 1.0))
    s._hB[layout.Header.write.offset] = 1          # a writer in the middle of a frame
    t0 = time.monotonic()
    assert s._head() is None
    assert time.monotonic() - t0 >= 0.0009
    s._hB[layout.Header.write.offset] = 0
    assert s._head()[1] == 1
    s.close()


def test_reading_a_closed_stream_raises_naming_it(shm):
    s = Stream.create("gone", shape=(2,), ring=4)
    s.write(frame(2, 1.0))
    head = s._head()
    s.close()
    for call in (s._head, lambda: s._copy_slot(head[0], np.empty(2, np.float32), head)):
        with pytest.raises(StreamError, match="stream 'gone' is closed"):
            call()


def test_reading_keeps_no_objects(shm):
    import tracemalloc
    s = Stream.create("noleak", shape=(8,), ring=4)
    r = s.reader()
    out = np.empty(8, np.float32)
    f = frame(8, 1.0)
    for _ in range(200):                         # warm up caches and free lists
        s.write(f)
        r.read(1.0, out=out)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(20000):
        s.write(f)
        r.read(1.0, out=out)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 100_000, f"{grown} bytes kept over 20 000 reads"
    r.close()
    s.close()
