"""``rtfa stream …`` sub-commands, registered on the rtfa argparse tree by ``add_stream_commands``."""
from __future__ import annotations

import argparse
import sys

from . import inspect
from .errors import StreamError


def _ls(args: argparse.Namespace) -> int:
    print(inspect.format_listing(inspect.list_streams(args.dir)))
    return 0


def _show(args: argparse.Namespace) -> int:
    print(inspect.show_stream(args.name))
    return 0


def _watch(args: argparse.Namespace) -> int:
    summary = inspect.watch_stream(args.name, seconds=args.seconds, interval=args.interval)
    print(f"{args.name}: {summary['frames']} frames, {summary['rate_hz']:.1f} Hz, "
          f"latency p50 {summary['latency_p50_us']:.1f} us max {summary['latency_max_us']:.1f} "
          f"us, lost {summary['lost']}")
    return 0


def _rm(args: argparse.Namespace) -> int:
    print(f"removed {inspect.remove_stream(args.name)}")
    return 0


def _guarded(func):
    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except (OSError, StreamError, ValueError) as exc:
            print(f"rtfa stream: {exc}", file=sys.stderr)
            return 1
    return run


def add_stream_commands(subparsers) -> argparse.ArgumentParser:
    """Register ``stream ls|show|watch|rm`` on ``subparsers``; each func returns an exit code."""
    stream = subparsers.add_parser("stream", help="inspect milk/ImageStreamIO shared-memory streams")
    sub = stream.add_subparsers(dest="stream_command", required=True)
    ls = sub.add_parser("ls", help="list streams: shape, dtype, cnt0, rate, writer, readers")
    ls.add_argument("--dir", default=None, help="stream directory (default: MILK_SHM_DIR, "
                                                "/milk/shm, /tmp)")
    ls.set_defaults(func=_guarded(_ls))
    show = sub.add_parser("show", help="print a stream's header, keywords and semaphores")
    show.add_argument("name")
    show.set_defaults(func=_guarded(_show))
    watch = sub.add_parser("watch", help="follow a stream: live rate, latency, lost frames")
    watch.add_argument("name")
    watch.add_argument("--seconds", type=float, default=10.0, help="how long to watch (s)")
    watch.add_argument("--interval", type=float, default=1.0, help="report period (s)")
    watch.set_defaults(func=_guarded(_watch))
    rm = sub.add_parser("rm", help="delete a stream file")
    rm.add_argument("name")
    rm.set_defaults(func=_guarded(_rm))
    return stream
