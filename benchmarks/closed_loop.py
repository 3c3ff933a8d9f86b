"""Closed-loop benchmark: all four services as real processes on this machine.

Cases, each one ``rtfa run`` of the default config (K = 14, T_c = 150, AL) on tmpfs streams:

1. ``clocked``: sim-wfs at ``--rate`` Hz (default 1000) for ``--seconds`` (default 60) with no
   back-pressure (``sim_wfs.max_lead = 0``, a real clock): dropped frames (ring losses of the
   camera and the worker), unpaired frames, missed clock ticks (``late_frames``), the worker
   latency (camera write -> worker read) p50/p99 from the worker's own histogram, and each
   service's CPU use (1.0 = one core).
2. ``clocked-rt-thread`` and ``clocked-rt``: the same with ``run.rt_priority`` (SCHED_FIFO
   frame loops, background work at normal priority), the solve in a thread of the worker
   (``worker.solver = "thread"``: it holds the GIL) and in its child process (the default), side
   by side; ``p99_ratio_thread_vs_process`` compares their latency p99. Skipped when the kernel
   refuses SCHED_FIFO.
3. ``free-running`` (and ``free-running-rt`` with ``run.rt_priority``): ``sim_wfs.rate_hz = 0``
   with the bench paced to the worker (``max_lead = 16``): the sustained closed-loop frame rate
   with no frame dropped.

Every service runs one BLAS thread (``run.blas_threads = 1``; this process too). The load
average before and after each case is recorded: other work on the machine shares its cores.

Run: ``.venv/bin/python benchmarks/closed_loop.py [--rate 1000] [--seconds 60]``; JSON lines on
stdout, also written to ``--out`` (default ``closed_loop.json``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone

from threadpoolctl import threadpool_limits

from services.run import run_job

KEYS = ("frames", "rate_hz", "dropped_frames", "unpaired_frames", "late_frames", "updates",
        "worker_latency_p50_us", "worker_latency_p99_us", "variance_reduction", "elapsed_s",
        "cpu_fraction")


def realtime_allowed() -> bool:
    """True when this process may use SCHED_FIFO (tested on a short-lived child)."""
    pid = os.fork()
    if pid == 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except OSError:
            os._exit(1)
        os._exit(0)
    return os.waitpid(pid, 0)[1] == 0


def case(name: str, frames: int, overrides: list[str]) -> dict:
    out = tempfile.mkdtemp(prefix=f"rtfa-bench-{name}-")
    load_before = os.getloadavg()
    started = time.time()
    try:
        code = run_job(None, ["run.blas_threads=1", *overrides], frames, out, quiet=True)
        if code:
            raise SystemExit(f"{name}: rtfa run failed with exit code {code}")
        with open(os.path.join(out, "summary.json")) as f:
            summary = json.load(f)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {"case": name, "date": datetime.fromtimestamp(started, timezone.utc).isoformat(
        timespec="seconds"), "cpus": os.cpu_count(), "overrides": overrides,
            "loadavg_before": [round(v, 2) for v in load_before],
            "loadavg_after": [round(v, 2) for v in os.getloadavg()],
            **{k: summary[k] for k in KEYS}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="clocked case rate, Hz")
    parser.add_argument("--seconds", type=float, default=60.0, help="clocked case duration")
    parser.add_argument("--free-frames", type=int, default=5000, help="free-running frames")
    parser.add_argument("--rt-priority", type=int, default=50, help="clocked-rt case priority")
    parser.add_argument("--out", default="closed_loop.json")
    args = parser.parse_args(argv)
    threadpool_limits(1)
    clocked = [f"sim_wfs.rate_hz={args.rate}", "sim_wfs.max_lead=0"]
    frames = int(args.rate * args.seconds)
    results = [case("clocked", frames, clocked)]
    if realtime_allowed():
        rt = [*clocked, f"run.rt_priority={args.rt_priority}"]
        thread = case("clocked-rt-thread", frames, [*rt, 'worker.solver="thread"'])
        process = case("clocked-rt", frames, rt)
        p99 = thread["worker_latency_p99_us"], process["worker_latency_p99_us"]
        process["p99_ratio_thread_vs_process"] = p99[0] / p99[1] if p99[1] else None
        results += [thread, process]
    else:
        print("SCHED_FIFO refused: clocked-rt skipped", file=sys.stderr)
    free = ["sim_wfs.rate_hz=0", "sim_wfs.max_lead=16"]
    results.append(case("free-running", args.free_frames, free))
    if realtime_allowed():
        results.append(case("free-running-rt", args.free_frames,
                            [*free, f"run.rt_priority={args.rt_priority}"]))
    with open(args.out, "w") as f:
        for r in results:
            line = json.dumps(r)
            print(line)
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
