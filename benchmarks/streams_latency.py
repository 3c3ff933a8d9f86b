"""Writer-to-reader hand-off latency and the sustained rate of streams (a script, not a test).

    python benchmarks/streams_latency.py [--frames 20000] [--rate 1000]

Latency: the writer stamps atime = CLOCK_REALTIME just before ``write``; the reader, in another
process, subtracts it from CLOCK_REALTIME when ``read`` returns. 64x64 float32 frames.
Sustained rate: the writer runs free (or paced) for a few seconds with one reader; the rate
counts only runs where the reader lost no frame.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from streams import Stream  # noqa: E402

SHAPE = (64, 64)


def reader_main(name, frames, seconds, spin):
    r = Stream.open(name).reader()
    out = np.empty(SHAPE, np.float32)
    print("ready", flush=True)
    lat = np.empty(frames, np.int64)
    n = 0
    t_end = time.monotonic() + seconds
    while n < frames and time.monotonic() < t_end:
        try:
            _, info = r.read(timeout=1.0, out=out, spin=spin)
        except TimeoutError:
            break
        lat[n] = time.clock_gettime_ns(time.CLOCK_REALTIME) - info.atime_ns
        n += 1
    print(json.dumps({"n": n, "lost": r.lost, "lat_ns": lat[:n].tolist()}), flush=True)


def start_reader(name, frames, seconds, spin):
    proc = subprocess.Popen([sys.executable, __file__, "--reader", name, str(frames),
                             str(seconds), str(spin)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def write_paced(s, frames, rate, seconds=None):
    """Write ``frames`` frames at ``rate`` Hz (0: free-running); return (written, elapsed s)."""
    frame = np.zeros(SHAPE, np.float32)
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
        s.write(frame, atime=(lambda ns: divmod(ns, 1_000_000_000))(
            time.clock_gettime_ns(time.CLOCK_REALTIME)))
        n += 1
    return n, (time.monotonic_ns() - t0) / 1e9


def run_once(name, frames, rate, seconds, ring=64, spin=0.0):
    s = Stream.create(name, SHAPE, "float32", ring=ring)
    proc = start_reader(name, frames, seconds + 5, spin)
    written, elapsed = write_paced(s, frames, rate, seconds)
    out, _ = proc.communicate(timeout=seconds + 30)
    s.close()
    got = json.loads(out.strip().splitlines()[-1])
    return written, elapsed, got


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--rate-seconds", type=float, default=3.0)
    p.add_argument("--spin", type=float, default=0.002, help="reader spin for the second "
                   "latency run (s)")
    args = p.parse_args()
    os.environ.setdefault("MILK_SHM_DIR", tempfile.mkdtemp(prefix="streams-bench-"))
    for spin in (0.0, args.spin):
        written, elapsed, got = run_once("bench_latency", args.frames, args.rate,
                                         args.frames / args.rate + 10, spin=spin)
        lat_us = np.array(got["lat_ns"]) / 1e3
        mode = "blocking on the semaphore" if spin == 0 else f"spinning up to {spin * 1e3:g} ms"
        print(f"latency, {SHAPE[0]}x{SHAPE[1]} float32 at {args.rate:.0f} Hz, reader {mode}: "
              f"{got['n']} of {written} frames received, {got['lost']} lost")
        print(f"  p50 {np.percentile(lat_us, 50):.1f} us   p99 {np.percentile(lat_us, 99):.1f} "
              f"us   max {lat_us.max():.1f} us")
    rate = 0.0
    while True:
        written, elapsed, got = run_once("bench_rate", 10**9, rate, args.rate_seconds)
        achieved = got["n"] / elapsed
        label = "free-running" if rate == 0 else f"paced at {rate:.0f} Hz"
        print(f"rate, one reader, writer {label}: wrote {written / elapsed:.0f} Hz, read "
              f"{achieved:.0f} Hz, lost {got['lost']}")
        if got["lost"] == 0:
            print(f"maximum sustained rate (no loss): {written / elapsed:.0f} Hz")
            break
        rate = 0.8 * achieved
    print(f"(cpus: {os.cpu_count()}, load average {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--reader":
        reader_main(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]))
    else:
        main()
