"""Real processes on real shared memory: ordering, loss accounting, tearing, restarts, slots."""
import json
import os
import signal
import time

import numpy as np
import pytest

from streams import NoFreeSemaphoreError, Stream

pytestmark = pytest.mark.integration


def result(proc, timeout=60):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.timeout(90)
def test_three_readers_get_every_frame_at_1khz_for_10s(shm, spawn, expect_line):
    n = 10_000
    Stream.create("fast", shape=(64, 64), ring=256).close()
    readers = [spawn("reader", "fast", "--count", n, "--timeout", 3) for _ in range(3)]
    for r in readers:
        expect_line(r)
    writer = spawn("writer", "fast", "--rate", 1000, "--count", n)
    for r in readers:
        got = result(r)
        assert got["cnt0"] == list(range(1, n + 1))
        assert not any(got["lost"]) and got["bad"] == []
    writer.wait(timeout=30)


@pytest.mark.timeout(60)
def test_anticipating_reader_gets_every_frame_and_sleeps_between_them(shm, spawn, expect_line):
    """read(anticipate=A) polls only around each expected frame: every frame of a 200 Hz writer
    process arrives in order, the period is learnt, and the reader uses a fraction of a CPU
    (windows of 2 x 0.5 ms per 5 ms frame: ~20%; a spinning reader uses all of one)."""
    n, rate = 600, 200.0
    s = Stream.create("ahead", shape=(64, 64), ring=64)
    r = s.reader()
    writer = spawn("writer", "ahead", "--rate", rate, "--count", n)
    expect_line(writer)
    out = np.empty(r.shape, r.dtype)
    got, torn = [], 0
    for i in range(n):
        frame, info = r.read(timeout=20.0 if i == 0 else 2.0, out=out, anticipate=0.0005)
        if i == 0:
            cpu, wall = time.thread_time(), time.monotonic()
        got.append(info.cnt0)
        torn += not (frame == info.cnt0).all()
    used = (time.thread_time() - cpu) / (time.monotonic() - wall)
    assert got == list(range(1, n + 1)) and r.lost == 0 and torn == 0
    assert r.frame_period == pytest.approx(1 / rate, rel=0.1)
    assert used < 0.6
    writer.wait(timeout=30)
    r.close()
    s.close()


@pytest.mark.timeout(60)
def test_paused_reader_loses_nothing_within_ring_and_counts_loss_beyond(shm, spawn, expect_line):
    ring = 64
    s = Stream.create("pause", shape=(64, 64), ring=ring)
    r = s.reader()
    writer = spawn("writer", "pause", "--rate", 1000, "--count", ring // 2)
    writer.wait(timeout=30)                       # the reader sleeps through ring/2 frames
    infos = [r.read(2.0)[1] for _ in range(ring // 2)]
    assert [i.cnt0 for i in infos] == list(range(1, ring // 2 + 1))
    assert r.lost == 0
    writer = spawn("writer", "pause", "--rate", 1000, "--count", 2 * ring)
    writer.wait(timeout=30)                       # ... then through 2 x ring frames
    first, info = r.read(2.0)
    assert info.lost == ring and r.lost == ring   # exactly the frames no longer held
    assert info.cnt0 == ring // 2 + ring + 1 and (first == info.cnt0).all()
    rest = [r.read(2.0)[1].cnt0 for _ in range(ring - 1)]
    assert rest == list(range(info.cnt0 + 1, info.cnt0 + ring))
    with pytest.raises(TimeoutError):
        r.read(0.2)
    r.close()
    s.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("ring", [0, 2, 8])
def test_no_torn_frame_under_a_stress_writer(shm, spawn, expect_line, ring):
    Stream.create("stress", shape=(256, 256), dtype="float64", ring=ring).close()
    readers = [spawn("reader", "stress", "--count", 10**9, "--timeout", 1, "--max-seconds", 2)
               for _ in range(2)]
    for r in readers:
        expect_line(r)
    writer = spawn("writer", "stress", "--rate", 0)
    expect_line(writer)
    for r in readers:
        got = result(r)
        assert len(got["cnt0"]) > 50, "the reader saw too few frames to test anything"
        assert got["bad"] == []                   # no pixel differs from its frame number
        assert got["cnt0"] == sorted(set(got["cnt0"]))
        if ring:                                  # the ring accounts for every frame
            span = got["cnt0"][-1] - got["cnt0"][0] + 1
            assert span == len(got["cnt0"]) + sum(got["lost"][1:])
    writer.kill()


@pytest.mark.timeout(60)
def test_readers_relink_after_writer_sigkill_and_restart(shm, spawn, expect_line):
    Stream.create("cam", shape=(32, 32), ring=64).close()
    readers = [spawn("reader", "cam", "--count", 10**9, "--timeout", 1,
                     "--until-relinked-count", 300, "--max-seconds", 30) for _ in range(2)]
    for r in readers:
        expect_line(r)
    first = spawn("writer", "cam", "--rate", 1000)
    expect_line(first)
    time.sleep(0.5)
    first.send_signal(signal.SIGKILL)
    first.wait()
    second = spawn("writer", "cam", "--create", "--shape", 32, 32, "--ring", 64,
                   "--rate", 1000, "--count", 300, "--delay", 0.6)
    for r in readers:
        got = result(r)
        at = got["relinked"].index(True)
        assert got["relinked"].count(True) == 1 and at > 50
        assert got["cnt0"][:at] == list(range(1, at + 1))      # old writer, in order
        assert got["cnt0"][at:] == list(range(1, 301))           # new writer from its first frame
        assert got["bad"] == [] and not any(got["lost"])
    second.wait(timeout=30)


@pytest.mark.timeout(60)
def test_sigkilled_reader_slot_is_reclaimed_and_full_slots_fail_clearly(
        shm, spawn, expect_line):
    s = Stream.create("few", shape=(4,), semaphores=2)
    child = spawn("reader", "few", "--count", 0, "--hold")
    expect_line(child)
    child_slot = json.loads(child.stdout.readline())["slot"]
    mine = s.reader()
    assert sorted(s.reader_pids()) == sorted([child.pid, os.getpid()])
    with pytest.raises(NoFreeSemaphoreError, match=rf"all 2 semaphore slots.*{child.pid}"):
        s.reader()
    child.send_signal(signal.SIGKILL)
    child.wait()
    again = s.reader()
    assert again.slot == child_slot and s.reader_pids()[child_slot] == os.getpid()
    s.write(np.ones(4, np.float32))
    assert again.read(1.0)[1].cnt0 == 1 and mine.read(1.0)[1].cnt0 == 1
    again.close()
    mine.close()
    s.close()
