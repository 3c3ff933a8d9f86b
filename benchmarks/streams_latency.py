"""Writer-to-reader latency, sustained rate and per-call costs of streams (a script, not a test).

    python benchmarks/streams_latency.py [--frames 20000] [--rate 1000] [--rings 64,128,1024]

1. Per-call costs, one process (min over repeats of many calls): Stream.write and its parts,
   Reader.read of a frame already there and its parts, the semaphore calls. Stream.write and
   Reader.read through their compiled hot paths (streams/_fastpath.c) and through the
   pure-Python ones, side by side, back to back and right after a 1 ms sleep, with the ratio.
2. One-way latency, reader in another process, 64x64 float32 at ``--rate`` Hz: the writer
   stamps atime = CLOCK_REALTIME just before ``write``; the reader subtracts it from
   CLOCK_REALTIME when ``read`` returns. For the blocking reader and the spinning one, each next
   to the floor of the same hand-off done with bare semaphores (no stream code: one ctypes
   sem_post, one sem_timedwait or a poll of a counter; then the same carrying the frame, one
   16 KB copy in and one out), and the ratio of the p50s to the bare one; then the
   anticipating reader (``read(anticipate=...)``: asleep except around each expected frame).
   Each reader reports the CPU it used (process time / wall time), and how the latency splits
   at the frame's writetime (stamped inside ``write`` after both copies, just before cnt0 is
   bumped): the writer's own ``write`` up to it, then the hand-off to the reader's return.
   Each stream run is made twice, one after the other, writer and reader through the compiled
   hot paths and through the pure-Python ones (``--paths``).
3. Maximum sustained rate with one reader, per ring depth: a run passes when the reader got
   every frame written, in order (cnt0 + 1 each time) and lost none. The free-running writer is
   tried first; when it loses frames the rate is bisected between a passing and a failing one.
   A reader stopped for t s loses frames once t x rate exceeds the ring, so this part begins
   by measuring how long the machine itself stops a process: one busy loop pinned to each CPU,
   all at once and nothing else of ours running, records every gap between two clock reads
   over 0.5 ms (on a virtual machine, the host taking the CPU away; ``--stall-seconds``).

The machine's load average is printed before every part (our own two processes add to it).
"""
import argparse
import contextlib
import ctypes
import datetime
import json
import mmap
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from streams import FrameInfo, Stream  # noqa: E402
from streams import semaphore  # noqa: E402
from streams import stream as stream_module  # noqa: E402

SHAPE = (64, 64)
_NS = 1_000_000_000
FIFO_ENV = "STREAMS_BENCH_READER_FIFO"      # --fifo, passed on to the reader processes
CPU_ENV = "STREAMS_BENCH_READER_CPU"        # --cpus, the readers' CPU


def reader_priority() -> None:
    """Pin this reader process (--cpus) and put it SCHED_FIFO (--fifo) when asked."""
    if os.environ.get(CPU_ENV):
        os.sched_setaffinity(0, {int(os.environ[CPU_ENV])})
    prio = int(os.environ.get(FIFO_ENV, "0"))
    if prio:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def percentiles(lat_ns) -> str:
    us = np.asarray(lat_ns) / 1e3
    if us.size == 0:
        return "no frames"
    return (f"p50 {np.percentile(us, 50):7.1f} us   p99 {np.percentile(us, 99):8.1f} us   "
            f"max {us.max():9.1f} us")


# ---------------------------------------------------------------- 1. per-call costs
def per_call(label: str, fn, n: int = 100, rounds: int = 300, setup=None) -> float:
    """Median over ``rounds`` of the mean cost of ``n`` calls of ``fn()`` (us), printed.

    ``setup()`` runs untimed before each round.
    """
    per_round = []
    for _ in range(rounds):
        if setup is not None:
            setup()
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        per_round.append((time.perf_counter_ns() - t0) / n / 1e3)
    median = float(np.median(per_round))
    print(f"  {label:<66} {median:6.2f} us  (min {min(per_round):5.2f})")
    return median


def breakdown():
    ring = 64
    s = Stream.create("bench_calls", SHAPE, "float32", ring=ring)
    frame = np.ones(SHAPE, np.float32)
    out = np.empty(SHAPE, np.float32)
    for _ in range(10):
        s.write(frame)                        # every semaphore at the cap of 10
    print("Stream.write, 64x64 float32, ring 64, 10 semaphores:")
    at_cap = per_call("write(), every semaphore at the cap (nothing to post)",
                      lambda: s.write(frame))
    against_python(s, at_cap, "back to back",
                   lambda: per_call("  the same through the pure-Python path",
                                    lambda: s.write(frame)))
    per_call("  two 16 KB frame copies (data + ring slot)",
             lambda: (s._data.__setitem__(Ellipsis, frame),
                      s._cb_slots[1].__setitem__(Ellipsis, frame)))
    per_call("  two CLOCK_REALTIME reads + divmod", lambda: (
        divmod(time.clock_gettime_ns(time.CLOCK_REALTIME), _NS),
        divmod(time.clock_gettime_ns(time.CLOCK_REALTIME), _NS)))
    per_call("  10 semaphore counts read from memory, none below the cap",
             lambda: s._sem_array.post_below(10, s._wpid, os.getpid()))
    per_call("  (the same 10 counts through sem_getvalue, ImageStreamIO's way)",
             lambda: [sem.value() < 10 for sem in s._sems])
    r = s.reader()
    mine = r._sem
    post = per_call("sem_post, nobody waiting", mine.post, setup=mine.flush)
    print(f"  => write() posting one reader's semaphore ~{at_cap + post:.2f} us")
    print("Reader.read of frames already in the ring (out= buffer, no wait):")

    def fill_ring():
        for _ in range(ring - 1):
            s.write(frame)
        mine.flush()

    warm_read = per_call("read()", lambda: r.read(1.0, out=out), n=ring - 1, setup=fill_ring)
    against_python(r._stream, warm_read, "back to back",
                   lambda: per_call("  the same through the pure-Python path",
                                    lambda: r.read(1.0, out=out), n=ring - 1, setup=fill_ring))
    per_call("  seqlock read of the head (write flag, cnt0, CBcycle, CBindex)", s._head)
    head = s._head()
    per_call("  _copy_slot: 16 KB copy, metadata, seqlock check, FrameInfo",
             lambda: s._copy_slot(head[0], out, head))
    per_call("  one 16 KB copy", lambda: out.__setitem__(Ellipsis, s._data))
    per_call("  FrameInfo()", lambda: FrameInfo(1, 2, 3))
    pair = per_call("sem_post + sem_timedwait on it (no sleep)",
                    lambda: (mine.post(), mine.wait(1.0)))
    print(f"  => sem_timedwait returning at once ~{pair - post:.2f} us")
    print("the same calls one at a time right after a 1 ms sleep (what a paced writer or a "
          "woken reader pays):")
    r._next = s._head()[0] + 1
    cold_write = cold("write(), nothing to post", lambda: s.write(frame))
    against_python(s, cold_write, "after a sleep",
                   lambda: cold("  the same through the pure-Python path", lambda: s.write(frame)))
    cold("sem_post, nobody waiting", mine.post)
    cold_read = cold("read() of a frame written just before the sleep",
                     lambda: r.read(1.0, out=out), before=lambda: s.write(frame))
    against_python(r._stream, cold_read, "after a sleep",
                   lambda: cold("  the same through the pure-Python path",
                                lambda: r.read(1.0, out=out), before=lambda: s.write(frame)))
    cold("an empty Python call", lambda: None)
    cold("time.clock_gettime_ns()", lambda: time.clock_gettime_ns(time.CLOCK_REALTIME))
    r.close()
    s.close()
    os.unlink(s.path)


@contextlib.contextmanager
def python_paths(s: Stream):
    """Stream ``s`` writing and reading through the pure-Python hot paths inside the block."""
    fast = s._fast
    read_paths = s.__dict__.pop("_head", None), s.__dict__.pop("_copy_slot", None)
    s._fast = None
    try:
        yield
    finally:
        s._fast = fast
        if fast is not None:
            s._head, s._copy_slot = read_paths


def against_python(s: Stream, compiled_us: float, when: str, measure) -> None:
    """When ``s`` uses the extension: ``measure()`` (us) through the Python paths instead, and
    the ratio to ``compiled_us``."""
    if s._fast is None:
        return
    with python_paths(s):
        python_us = measure()
    print(f"  => the compiled path is {python_us / compiled_us:.1f}x faster {when}")


def cold(label: str, fn, samples: int = 1000, before=None) -> float:
    """Median cost (us) of one ``fn()`` timed right after a 1 ms sleep, printed and returned."""
    took = []
    for _ in range(samples):
        if before is not None:
            before()
        time.sleep(0.001)
        t0 = time.perf_counter_ns()
        fn()
        took.append(time.perf_counter_ns() - t0)
    median = float(np.median(took)) / 1e3
    print(f"  {label:<66} {median:6.2f} us")
    return median


# ---------------------------------------------------------------- 2. latency
def reader_main(name: str, frames: int, spin: float, anticipate: float, keep_latency: bool):
    reader_priority()
    r = Stream.open(name).reader()
    out = np.empty(SHAPE, np.float32)
    print("ready", flush=True)
    lat = np.empty(frames if keep_latency else 0, np.int64)
    after_write = np.empty_like(lat)              # reader's return - writetime
    n = disorder = 0
    last = None
    clock = time.clock_gettime_ns
    cpu0, wall0 = time.process_time(), time.monotonic()
    while n < frames:
        try:
            _, info = r.read(timeout=1.0, out=out, spin=spin, anticipate=anticipate)
        except TimeoutError:
            break
        if keep_latency:
            now = clock(time.CLOCK_REALTIME)
            lat[n] = now - info.atime_ns
            after_write[n] = now - info.writetime_ns
        if last is not None and info.cnt0 != last + 1 + info.lost:
            disorder += 1                     # a frame out of order (skips are in lost)
        last = info.cnt0
        n += 1
    cpu = (time.process_time() - cpu0) / max(time.monotonic() - wall0, 1e-9)
    print(json.dumps({"n": n, "lost": r.lost, "disorder": disorder, "cpu": cpu,
                      "lat_ns": lat[:n].tolist(), "after_write_ns": after_write[:n].tolist()}),
          flush=True)


def start_reader(name, frames, spin, anticipate, keep_latency, path="compiled"):
    env = {**os.environ, stream_module.NO_EXTENSION_ENV: "1" if path == "python" else "0"}
    proc = subprocess.Popen([sys.executable, __file__, "--reader", name, str(frames), str(spin),
                             str(anticipate), str(int(keep_latency))], stdout=subprocess.PIPE,
                            text=True, env=env)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def pace(rate: float, seconds: float | None, frames: int, step):
    """Call step() ``frames`` times at ``rate`` Hz (0: as fast as possible); (calls, elapsed s)."""
    period_ns = int(1e9 / rate) if rate else 0
    t0 = time.monotonic_ns()
    t_next = t0
    t_stop = t0 + int(seconds * 1e9) if seconds else None
    n = 0
    while n < frames and (t_stop is None or time.monotonic_ns() < t_stop):
        if period_ns:
            t_next += period_ns
            while True:
                left = t_next - time.monotonic_ns()
                if left <= 0:
                    break
                if left > 200_000:
                    time.sleep((left - 150_000) / 1e9)
        step()
        n += 1
    return n, (time.monotonic_ns() - t0) / 1e9


def run_stream(name, frames, rate, seconds, ring, spin, keep_latency, anticipate=0.0,
               path="compiled"):
    """One writer here, one reader process; returns (written, elapsed s, reader's report).

    ``path``: "compiled": writer and reader use the extension when it is built; "python": both
    run the pure-Python hot paths."""
    s = Stream.create(name, SHAPE, "float32", ring=ring)
    if path == "python":
        s._fast = None
    proc = start_reader(name, frames, spin, anticipate, keep_latency, path)
    frame = np.zeros(SHAPE, np.float32)
    clock = time.clock_gettime_ns

    def step():
        s.write(frame, atime=divmod(clock(time.CLOCK_REALTIME), _NS))

    written, elapsed = pace(rate, seconds, frames, step)
    out, _ = proc.communicate(timeout=(seconds or frames / max(rate, 1)) + 60)
    s.close()
    os.unlink(s.path)
    return written, elapsed, json.loads(out.strip().splitlines()[-1])


def floor_reader(mm, sem, frames: int, spin: bool, carry: bool, pipe_w: int):
    """Child side of the floor test: wait on the bare semaphore (or poll the counter), copying
    the frame out when ``carry``."""
    reader_priority()
    words = np.ndarray((2,), np.int64, buffer=mm, offset=64)
    shared = np.ndarray(SHAPE, np.float32, buffer=mm, offset=4096)
    out = np.empty(SHAPE, np.float32)
    lat = []
    last = 0
    t_end = time.monotonic() + frames / 100 + 30
    while last < frames and time.monotonic() < t_end:
        if spin:
            if words[1] == last:
                continue
        elif not sem.wait(1.0):
            break
        if carry:
            out[...] = shared
        lat.append(time.clock_gettime_ns(time.CLOCK_REALTIME) - words[0])
        last = words[1]
    os.write(pipe_w, np.array(lat, np.int64).tobytes())


def run_floor(frames: int, rate: float, spin: bool, carry: bool = False):
    """The same hand-off with a bare ctypes semaphore between two processes: latencies (ns).

    ``carry``: the writer copies a 64x64 float32 frame into the shared page before posting and
    the reader copies it out (the memory traffic of a frame, without any stream code)."""
    mm = mmap.mmap(-1, 4096 + 4 * SHAPE[0] * SHAPE[1])
    anchor = ctypes.c_char.from_buffer(mm)
    sem = semaphore.InFileSemaphore(ctypes.addressof(anchor))
    sem.initialize(0)
    words = np.ndarray((2,), np.int64, buffer=mm, offset=64)
    shared = np.ndarray(SHAPE, np.float32, buffer=mm, offset=4096)
    frame = np.zeros(SHAPE, np.float32)
    pipe_r, pipe_w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(pipe_r)
        try:
            floor_reader(mm, sem, frames, spin, carry, pipe_w)
        finally:
            os._exit(0)
    os.close(pipe_w)
    time.sleep(0.2)
    count = [0]

    def step(words=words, shared=shared, sem=sem):   # bound now: the names are deleted below
        words[0] = time.clock_gettime_ns(time.CLOCK_REALTIME)
        if carry:
            shared[...] = frame
        count[0] += 1
        words[1] = count[0]
        sem.post()

    pace(rate, None, frames, step)
    chunks = []
    while chunk := os.read(pipe_r, 1 << 20):
        chunks.append(chunk)
    os.close(pipe_r)
    os.waitpid(pid, 0)
    del step, words, shared, anchor, sem              # every view of the mapping, then unmap
    mm.close()
    return np.frombuffer(b"".join(chunks), np.int64)


def report_reader(written: int, got: dict, path: str) -> None:
    """One latency run's line: frames received, lost, out of order, percentiles, reader CPU."""
    print(f"  Stream -> Reader, {path} paths, {got['n']} of {written} received, "
          f"{got['lost']} lost, "
          f"{got['disorder']} out of order:  {percentiles(got['lat_ns'])}  "
          f"reader CPU {got['cpu']:.0%}")
    if got["n"]:
        lat, after = np.array(got["lat_ns"]), np.array(got["after_write_ns"])
        print(f"    split at writetime, p50s: the writer's write() up to it "
              f"{np.median(lat - after) / 1e3:5.1f} us, then to the reader's return "
              f"{np.median(after) / 1e3:5.1f} us")


def latency(args):
    for spin in (0.0, args.spin):
        mode = ("blocking on the semaphore" if spin == 0
                else f"spinning up to {spin * 1e3:g} ms before blocking")
        print(f"\nlatency, {SHAPE[0]}x{SHAPE[1]} float32 at {args.rate:.0f} Hz, reader {mode} "
              f"({load()}):")
        floor = run_floor(args.floor_frames, args.rate, spin > 0)
        print(f"  bare semaphore hand-off, {floor.size} of {args.floor_frames}:  "
              f"{percentiles(floor)}")
        carried = run_floor(args.floor_frames, args.rate, spin > 0, carry=True)
        print(f"  the same carrying the frame (one copy in, one out), {carried.size} of "
              f"{args.floor_frames}:  {percentiles(carried)}")
        p50 = {}
        for path in args.paths:
            written, _, got = run_stream("bench_latency", args.frames, args.rate, None, 64, spin,
                                         True, path=path)
            report_reader(written, got, path)
            if floor.size and carried.size and got["n"]:
                p50[path] = np.median(got["lat_ns"])
                print(f"    p50 ratio stream / bare: {p50[path] / np.median(floor):.2f}, "
                      f"stream / bare carrying the frame: {p50[path] / np.median(carried):.2f}")
        compare_paths(p50)
    print(f"\nlatency, {SHAPE[0]}x{SHAPE[1]} float32 at {args.rate:.0f} Hz, reader anticipating "
          f"(asleep until {args.anticipate * 1e6:g} us before each expected frame) ({load()}):")
    p50 = {}
    for path in args.paths:
        written, _, got = run_stream("bench_latency", args.frames, args.rate, None, 64, 0.0, True,
                                     anticipate=args.anticipate, path=path)
        report_reader(written, got, path)
        if got["n"]:
            p50[path] = np.median(got["lat_ns"])
    compare_paths(p50)


def compare_paths(p50: dict) -> None:
    """The ratio of the pure-Python paths' p50 latency to the compiled ones', when both ran."""
    if len(p50) == 2:
        print(f"  p50 ratio python / compiled paths: {p50['python'] / p50['compiled']:.2f}")


# ---------------------------------------------------------------- 3. sustained rate
def stall_probe(cpu: int, seconds: float) -> None:
    """Child: busy-loop pinned to ``cpu`` for ``seconds``; print the gaps over 0.5 ms (ms)."""
    os.sched_setaffinity(0, {cpu})
    clock = time.monotonic_ns
    last = clock()
    t_end = last + int(seconds * 1e9)
    gaps = []
    while last < t_end:
        now = clock()
        if now - last > 500_000:
            gaps.append((now - last) / 1e6)
        last = now
    print(json.dumps(gaps), flush=True)


def machine_stalls(seconds: float) -> None:
    """Every CPU's stalls at once (stall_probe), and the ring each would take at 20 kHz."""
    cpus = sorted(os.sched_getaffinity(0))
    print(f"\nthe machine's own stalls, a busy loop pinned to each of CPUs {cpus} for "
          f"{seconds:g} s ({load()}):")
    procs = [subprocess.Popen([sys.executable, __file__, "--stall-probe", str(cpu), str(seconds)],
                              stdout=subprocess.PIPE, text=True) for cpu in cpus]
    for cpu, proc in zip(cpus, procs):
        gaps = np.array(json.loads(proc.communicate(timeout=seconds + 60)[0]))
        worst = gaps.max() if gaps.size else 0.0
        print(f"  CPU {cpu}: {gaps.size} gaps over 0.5 ms, {np.sum(gaps > 2)} over 2 ms, longest "
              f"{worst:.2f} ms (at 20 kHz, {worst * 20:.0f} frames)")


def rate_trial(rate, ring, seconds, spin):
    written, elapsed, got = run_stream("bench_rate", 10**9, rate, seconds, ring, spin, False)
    ok = got["lost"] == 0 and got["disorder"] == 0 and got["n"] == written
    label = "free-running" if rate == 0 else f"paced at {rate:7.0f} Hz"
    print(f"  ring {ring:5d}, writer {label}: wrote {written / elapsed:7.0f} Hz, reader got "
          f"{got['n']} of {written}, lost {got['lost']}, {got['disorder']} out of order"
          f"{'  PASS' if ok else ''}")
    return ok, written / elapsed


def sustained(args):
    machine_stalls(args.stall_seconds)
    for ring in args.rings:
        reader = (f"one reader spinning up to {args.rate_spin * 1e3:g} ms" if args.rate_spin
                  else "one blocking reader")
        print(f"\nsustained rate, {reader}, ring {ring}, {args.rate_seconds:g} s per "
              f"trial ({load()}):")
        ok, top = rate_trial(0, ring, args.rate_seconds, args.rate_spin)
        if ok:
            print(f"  maximum sustained rate with ring {ring}: >= {top:.0f} Hz (the writer's "
                  f"own maximum; no loss)")
            continue
        good, bad = 0.0, top
        while bad - good > args.rate_precision * bad:
            mid = good + 0.5 * (bad - good) if good else 0.25 * bad
            ok, achieved = rate_trial(mid, ring, args.rate_seconds, args.rate_spin)
            if ok:
                good = max(good, achieved)    # the rate written, which may fall short of mid
            else:
                bad = mid
        print(f"  maximum sustained rate with ring {ring}: {good:.0f} Hz "
              f"(between {good:.0f} and {bad:.0f} Hz)")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000, help="frames per latency run")
    p.add_argument("--floor-frames", type=int, default=5000,
                   help="frames per bare-semaphore floor run")
    p.add_argument("--rate", type=float, default=1000.0, help="latency runs' rate (Hz)")
    p.add_argument("--spin", type=float, default=0.002, help="reader spin of the second "
                   "latency run (s); must exceed the frame period to help")
    p.add_argument("--anticipate", type=float, default=0.0002,
                   help="margin of the anticipating latency run (s)")
    p.add_argument("--cpus", default="", metavar="W,R",
                   help="pin the writer (this process) to CPU W and the readers to CPU R "
                   "(default: the scheduler places them)")
    p.add_argument("--rings", type=lambda t: [int(x) for x in t.split(",")],
                   default=[64, 128, 1024],
                   help="ring depths of the sustained-rate search")
    p.add_argument("--rate-seconds", type=float, default=3.0, help="length of a rate trial (s)")
    p.add_argument("--stall-seconds", type=float, default=10.0,
                   help="length of the machine-stall probe before the rate trials (s)")
    p.add_argument("--rate-spin", type=float, default=0.0,
                   help="the rate trials' reader polls this long before blocking (s; 0: blocking)")
    p.add_argument("--rate-precision", type=float, default=0.05,
                   help="stop the rate bisection at this relative width")
    p.add_argument("--paths", type=lambda t: t.split(","), default=None,
                   help="comma list of hot paths (writer and reader) for the latency runs: "
                   "compiled,python (default: both when the extension is built, else python)")
    p.add_argument("--skip", default="", help="comma list of parts to skip: calls,latency,rate")
    p.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                   help="run the readers SCHED_FIFO at this priority (needs the privilege; "
                   "0: the normal scheduler). The writer stays normal: its busy-wait pacing "
                   "at SCHED_FIFO would trip the kernel's RT throttling")
    args = p.parse_args()
    built = stream_module._fastpath is not None
    if args.paths is None:
        args.paths = ["compiled", "python"] if built else ["python"]
    if "compiled" in args.paths and not built:
        p.error("--paths compiled: streams._fastpath is not built "
                f"(or {stream_module.NO_EXTENSION_ENV} is set)")
    os.environ[FIFO_ENV] = str(args.fifo)
    if args.cpus:
        writer_cpu, os.environ[CPU_ENV] = args.cpus.split(",")
        os.sched_setaffinity(0, {int(writer_cpu)})
    skip = set(filter(None, args.skip.split(",")))
    # On tmpfs, as milk's /milk/shm: a stream file on a disk file system is written back by
    # the kernel, and each write to a page cleaned meanwhile faults (slower, ms-long stalls).
    tmpfs = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None
    os.environ["MILK_SHM_DIR"] = tempfile.mkdtemp(prefix="streams-bench-", dir=tmpfs)
    print(f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
          f"{os.cpu_count()} cpus ({platform.processor() or platform.machine()}), "
          f"Python {platform.python_version()}, numpy {np.__version__}, "
          f"semaphore counts read from memory: {semaphore.VALUE_WORD_IS_COUNT}, "
          f"compiled hot paths built: {built}, "
          f"readers {f'SCHED_FIFO {args.fifo}' if args.fifo else 'normal scheduling'}, "
          f"{f'writer/reader pinned to CPUs {args.cpus}' if args.cpus else 'not pinned'}, "
          f"streams in {os.environ['MILK_SHM_DIR']}; "
          f"{load()}")
    with threadpool_limits(limits=1):
        if "calls" not in skip:
            print("\nper-call costs, one process, median over 300 rounds of 100 calls "
                  f"({load()}):")
            breakdown()
        if "latency" not in skip:
            latency(args)
        if "rate" not in skip:
            sustained(args)
    print(f"\n(end: {load()})")
    shutil.rmtree(os.environ["MILK_SHM_DIR"])


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--stall-probe":
        stall_probe(int(sys.argv[2]), float(sys.argv[3]))
    elif len(sys.argv) > 1 and sys.argv[1] == "--reader":
        reader_main(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]),
                    bool(int(sys.argv[6])))
    else:
        main()
