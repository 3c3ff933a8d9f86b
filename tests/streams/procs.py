"""Helper processes for the multi-process stream tests: ``python procs.py writer|reader ...``.

Frames carry their own number: every pixel of frame cnt0 equals cnt0, so a torn copy shows.
"""
import argparse
import json
import sys
import time

import numpy as np

from streams import Stream


def writer(args):
    if args.create:
        s = Stream.create(args.name, tuple(args.shape), args.dtype, ring=args.ring,
                          semaphores=args.semaphores)
    else:
        s = Stream.open(args.name)
    print("ready", flush=True)
    time.sleep(args.delay)
    frame = np.empty(s.shape, s.dtype)
    period = 1.0 / args.rate if args.rate > 0 else 0.0
    t_next = time.monotonic()
    n = 0
    while args.count < 0 or n < args.count:
        frame.fill(s.cnt0 + 1)
        s.write(frame)
        n += 1
        if period:
            t_next += period
            pause = t_next - time.monotonic()
            if pause > 0:
                time.sleep(pause)
    print("done", flush=True)


def reader(args):
    r = Stream.open(args.name).reader()
    print("ready", flush=True)
    cnt0, lost, relinked, bad = [], [], [], []
    out = np.empty(r.shape, r.dtype)
    t_end = time.monotonic() + args.max_seconds
    while len(cnt0) < args.count and time.monotonic() < t_end:
        try:   # the first frame may wait for a writer process still starting up
            frame, info = r.read(timeout=args.timeout if cnt0 else args.first_timeout, out=out)
        except TimeoutError:
            if args.until_relinked_count:
                continue
            break
        if not cnt0:
            t_end = time.monotonic() + args.max_seconds
        cnt0.append(info.cnt0)
        lost.append(info.lost)
        relinked.append(info.relinked)
        if not (frame == info.cnt0).all():
            bad.append(info.cnt0)
        if args.until_relinked_count and any(relinked) and \
                len(cnt0) - relinked.index(True) >= args.until_relinked_count:
            break
    json.dump({"cnt0": cnt0, "lost": lost, "relinked": relinked, "bad": bad,
               "slot": r.slot}, sys.stdout)
    sys.stdout.write("\n")
    sys.stdout.flush()
    if args.hold:
        time.sleep(3600)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["writer", "reader"])
    p.add_argument("name")
    p.add_argument("--create", action="store_true")
    p.add_argument("--shape", type=int, nargs="+", default=[64, 64])
    p.add_argument("--dtype", default="float32")
    p.add_argument("--ring", type=int, default=64)
    p.add_argument("--semaphores", type=int, default=10)
    p.add_argument("--rate", type=float, default=1000.0, help="Hz; 0 = as fast as possible")
    p.add_argument("--count", type=int, default=-1, help="frames; -1 = forever")
    p.add_argument("--delay", type=float, default=0.0, help="s before the first frame")
    p.add_argument("--timeout", type=float, default=2.0)
    p.add_argument("--first-timeout", type=float, default=20.0,
                   help="s to wait for the first frame (a writer process starting up)")
    p.add_argument("--max-seconds", type=float, default=60.0, help="s of reading after the "
                   "first frame")
    p.add_argument("--until-relinked-count", type=int, default=0)
    p.add_argument("--hold", action="store_true", help="sleep after reading (slot tests)")
    args = p.parse_args()
    writer(args) if args.role == "writer" else reader(args)


if __name__ == "__main__":
    main()
