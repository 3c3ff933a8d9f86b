"""The functions behind ``rtfa stream ls / show / watch / rm``."""
from __future__ import annotations

import glob
import os
import time

import numpy as np

from . import layout
from .errors import StreamError
from .stream import Stream, holds_stream, shm_dir, stream_path

SUFFIX = ".im.shm"


def _writer_pid(s: Stream) -> int:
    posted = [p for p in s.writer_pids() if p > 0]
    return max(set(posted), key=posted.count) if posted else s.header.creatorPID


def list_streams(directory: str | None = None, sample_s: float = 0.2) -> list[dict]:
    """Summaries of every stream in ``directory`` (default shm_dir()), each opened read-only
    (read permission is enough; nothing is written).

    The rate (Hz) is measured from cnt0 over ``sample_s`` seconds. A file that cannot be
    opened gets a row with only ``name`` and ``error``.
    """
    directory = directory or shm_dir()
    opened, rows = [], []
    for path in sorted(glob.glob(os.path.join(directory, "*" + SUFFIX))):
        name = os.path.basename(path)[: -len(SUFFIX)]
        try:
            s = Stream.open_path(path, readonly=True)
        except (OSError, StreamError) as exc:
            rows.append({"name": name, "error": str(exc)})
            continue
        opened.append((s, s.cnt0, time.monotonic()))
    time.sleep(sample_s if opened else 0)
    for s, cnt_start, t_start in opened:
        rate = (s.cnt0 - cnt_start) / (time.monotonic() - t_start)
        writer = _writer_pid(s)
        rows.append({
            "name": os.path.basename(s.path)[: -len(SUFFIX)], "shape": s.shape,
            "dtype": str(s.dtype), "cnt0": s.cnt0, "rate_hz": rate, "ring": s.ring,
            "version": s.version, "writer_pid": writer, "writer_alive": holds_stream(writer, s),
            "readers": [(i, p, holds_stream(p, s)) for i, p in enumerate(s.reader_pids()) if p > 0],
        })
        s.close()
    return sorted(rows, key=lambda r: r["name"])


def format_listing(rows: list[dict]) -> str:
    """Table of ``list_streams`` rows."""
    lines = [f"{'NAME':<24} {'SHAPE':<14} {'DTYPE':<10} {'CNT0':>10} {'RATE/Hz':>9} "
             f"{'WRITER':<14} READERS (slot:pid)"]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['name']:<24} unreadable: {r['error']}")
            continue
        writer = f"{r['writer_pid']} {'alive' if r['writer_alive'] else 'dead'}"
        readers = " ".join(f"{i}:{p}{'' if alive else '(dead)'}" for i, p, alive in r["readers"])
        lines.append(f"{r['name']:<24} {str(r['shape']):<14} {r['dtype']:<10} {r['cnt0']:>10} "
                     f"{r['rate_hz']:>9.1f} {writer:<14} {readers or '-'}")
    return "\n".join(lines)


def show_stream(name: str) -> str:
    """Header fields, section offsets, keywords and semaphore values of stream ``name``
    (opened read-only: read permission is enough)."""
    with Stream.open(name, readonly=True) as s:
        h = s.header
        history = s.sections.data == layout.LEGACY_HISTORY_HEADER_SIZE   # the released 1.05 header
        lines = [f"stream {name}  ({s.path}, {os.path.getsize(s.path)} bytes)",
                 f"numpy shape {s.shape} [..., y, x], dtype {s.dtype}", "header:"]
        for field, _ in layout.Header._fields_:
            if field == "cudaMemHandle" or (history and field == "imdatamemsize"):
                continue
            value = getattr(h, field)
            if isinstance(value, layout.Timespec):
                value = f"{value.tv_sec}.{value.tv_nsec:09d}"
            elif field == "size":
                value = list(value)
            elif isinstance(value, bytes):
                value = value.decode("ascii", "replace")
            lines.append(f"  {field:<15} {value}")
        if history:
            offset, fields = layout.LEGACY_HISTORY_FIELDS
            for field, value in zip(("wCBindex", "wCBcycle", "imdatamemsize"),
                                    fields.unpack_from(s._mm, offset)):
                lines.append(f"  {field:<15} {value}")
        lines.append("sections (byte offsets):")
        for field, value in vars(s.sections).items():
            lines.append(f"  {field:<15} {value}")
        lines.append("keywords:")
        for key in s.keywords:
            lines.append(f"  {key:<16} {s.keywords[key]!r:<20} {s.keywords.comment(key)}")
        lines.append("semaphores (index: value, semReadPID, semWritePID):")
        for i, (v, rp, wp) in enumerate(zip(s.semaphore_values(), s.reader_pids(),
                                            s.writer_pids())):
            lines.append(f"  {i:2d}: {v:3d}  read {rp:>8}  write {wp:>8}")
    return "\n".join(lines)


def watch_stream(name: str, seconds: float = 10.0, interval: float = 1.0, emit=print) -> dict:
    """Follow stream ``name`` for ``seconds``: every ``interval`` emit rate, latency and losses.

    Latency is the reader's CLOCK_REALTIME on return minus the frame's writetime (µs).
    Returns the totals: frames, lost, rate_hz, latency p50/max (µs).
    """
    latencies: list[float] = []
    frames = 0
    t_end = time.monotonic() + seconds
    with Stream.open(name) as s, s.reader() as r:
        out = np.empty(s.shape, s.dtype)
        t_start = t_tick = time.monotonic()
        tick_frames, tick_lat = 0, []
        while time.monotonic() < t_end:
            try:
                _, info = r.read(timeout=min(interval, max(t_end - time.monotonic(), 0.01)),
                                 out=out)
            except TimeoutError:
                info = None
            if info is not None:
                lat = (time.clock_gettime_ns(time.CLOCK_REALTIME) - info.writetime_ns) / 1e3
                tick_lat.append(lat)
                tick_frames += 1
            now = time.monotonic()
            if now - t_tick >= interval:
                p50 = float(np.median(tick_lat)) if tick_lat else float("nan")
                emit(f"{name}: {tick_frames / (now - t_tick):9.1f} Hz  latency p50 {p50:8.1f} "
                     f"us  lost {r.lost}")
                frames += tick_frames
                latencies += tick_lat
                t_tick, tick_frames, tick_lat = now, 0, []
        frames += tick_frames
        latencies += tick_lat
        elapsed = time.monotonic() - t_start
        return {"frames": frames, "lost": r.lost, "rate_hz": frames / elapsed,
                "latency_p50_us": float(np.median(latencies)) if latencies else float("nan"),
                "latency_max_us": max(latencies) if latencies else float("nan")}


def remove_stream(name: str) -> str:
    """Delete the file of stream ``name``; return its path. Mapped readers keep their copy."""
    path = stream_path(name)
    os.unlink(path)
    return path
