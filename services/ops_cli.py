"""Operator commands: ``rtfa telemetry watch|record``, ``rtfa relay get|serve``, ``rtfa ctl``.

``services.cli`` registers them with :func:`add_commands`. Endpoints: ``--address`` when given,
else the deployment config's (``--config``), else the port plan (see ``services.client``).
Exit codes: 0 done, 1 the service answered with an error, 2 no answer / bad arguments.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import numpy as np

from . import client, sdnotify
from .telemetry import TOPICS, CurveConfig, Throttle


def add_commands(subparsers) -> None:
    """Register ``telemetry``, ``relay`` and ``ctl`` on an argparse subparsers object."""
    tel = subparsers.add_parser("telemetry", help="watch or record the services' telemetry")
    tel_sub = tel.add_subparsers(dest="telemetry_command", required=True)
    watch = tel_sub.add_parser("watch", help="live view of every service's telemetry")
    _endpoint_options(watch, many=True)
    watch.add_argument("--topics", nargs="+", choices=TOPICS, default=None)
    watch.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    watch.add_argument("--lines", action="store_true",
                       help="one line per message instead of a refreshed table")
    watch.set_defaults(func=cmd_watch)
    rec = tel_sub.add_parser("record", help="append telemetry to FILE as NDJSON lines")
    rec.add_argument("file")
    _endpoint_options(rec, many=True)
    rec.add_argument("--topics", nargs="+", choices=TOPICS, default=None)
    rec.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    rec.set_defaults(func=cmd_record)

    relay = subparsers.add_parser("relay", help="relay stream frames to remote viewers")
    relay_sub = relay.add_subparsers(dest="relay_command", required=True)
    get = relay_sub.add_parser("get", help="fetch relayed frames of stream NAME")
    get.add_argument("name")
    _endpoint_options(get)
    get.add_argument("--count", type=int, default=1, help="frames to fetch (default 1)")
    get.add_argument("--out", default=None, help="save the frames to this .npy file "
                                                 "(count > 1: stacked)")
    get.add_argument("--timeout", type=float, default=2.0, help="seconds to wait per frame")
    get.set_defaults(func=cmd_relay_get)
    serve = relay_sub.add_parser("serve", help="serve streams to relay clients (a service)")
    serve.add_argument("names", nargs="+", help="stream names to relay")
    _endpoint_options(serve, config=False)
    serve.add_argument("--rate", type=float, default=10.0, help="frames/s per client (10)")
    serve.add_argument("--curve-secret", default=None, help="server .key_secret (CURVE)")
    serve.add_argument("--curve-clients", default=None, help="directory of client .key files")
    serve.set_defaults(func=cmd_relay_serve)

    ctl = subparsers.add_parser("ctl", help="send a control request to a service",
                                description="commands: status | loop open|close | set KEY "
                                            "VALUE (worker: gain, leak, tc, method, model; "
                                            "dm-sink: saturation_fraction, saturation_frames) "
                                            "| zero | save | shutdown")
    ctl.add_argument("--service", default="worker",
                     help="worker (rtfa-worker) or dm-sink (default worker)")
    _endpoint_options(ctl)
    ctl.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the reply")
    ctl.add_argument("cmd", help="status, loop, set, zero, save or shutdown")
    ctl.add_argument("args", nargs="*", help="loop: open|close; set: KEY VALUE")
    ctl.set_defaults(func=cmd_ctl)


def _endpoint_options(parser, many: bool = False, config: bool = True) -> None:
    parser.add_argument("--address", action="append" if many else "store", default=None,
                        help="ZeroMQ endpoint" + (" (repeatable)" if many else ""))
    if config:
        parser.add_argument("--config", "-c", default=None,
                            help="deployment TOML to read the endpoints from")
        parser.add_argument("--curve-secret", default=None,
                            help="this client's .key_secret file (CURVE)")
        parser.add_argument("--curve-server", default=None,
                            help="the server's public .key file (CURVE)")


def _config(args):
    if not getattr(args, "config", None):
        return None
    from .config import load
    return load(args.config)


def _client_curve(args) -> CurveConfig | None:
    if not args.curve_secret:
        return None
    return CurveConfig(args.curve_secret, server_public_key_file=args.curve_server)


class _Interruptible:
    """``with _Interruptible() as should_stop``: SIGINT/SIGTERM make ``should_stop()`` true
    (a second SIGINT still interrupts); the previous handlers come back on exit."""

    def __enter__(self):
        self._signals = []
        self._previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        for sig in self._previous:
            signal.signal(sig, self._handle)
        return lambda: bool(self._signals)

    def _handle(self, signum, _frame):
        self._signals.append(signum)
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


# ----------------------------------------------------------------------------- telemetry
def _subscriber(args):
    return client.subscribe(args.address, args.topics, _config(args), _client_curve(args))


def cmd_record(args) -> int:
    with _subscriber(args) as sub, _Interruptible() as should_stop:
        n = client.record(args.file, sub, args.seconds, should_stop)
        missed = sub.missed
    print(f"recorded {n} messages to {args.file}" + (f" ({missed} missed)" if missed else ""),
          file=sys.stderr)
    return 0


def cmd_watch(args) -> int:
    end = time.monotonic() + args.seconds if args.seconds is not None else float("inf")
    latest: dict[tuple[str, str], dict] = {}
    redraw = Throttle(min_interval_s=0.5, max_interval_s=0.5)
    table = not args.lines and sys.stdout.isatty()
    with _subscriber(args) as sub, _Interruptible() as should_stop:
        while not should_stop() and time.monotonic() < end:
            message = sub.recv(0.1)
            if message is not None:
                latest[(message["service"], message["topic"])] = message
                if not table:
                    print(watch_line(message), flush=True)
            if table and redraw.due():
                print("\x1b[H\x1b[2J" + watch_table(latest, sub.missed), end="", flush=True)
    return 0


def watch_line(message: dict) -> str:
    """One line of a message: ``HH:MM:SS.mmm service topic key=value …``."""
    stamp = time.strftime("%H:%M:%S", time.gmtime(message["ts"])) + \
        f".{int(message['ts'] % 1 * 1000):03d}"
    fields = " ".join(f"{k}={_short(v)}" for k, v in message["msg"].items())
    return f"{stamp} {message['service']:12s} {message['topic']:9s} {fields}"


def watch_table(latest: dict, missed: int) -> str:
    """The refreshed view: the newest message of every (service, topic), with its age."""
    now = time.time()
    lines = [f"rtfa telemetry  {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(now))}"
             f"  missed {missed}", ""]
    for (service, topic), message in sorted(latest.items()):
        fields = " ".join(f"{k}={_short(v)}" for k, v in message["msg"].items())
        lines.append(f"{service:12s} {topic:9s} {now - message['ts']:6.1f}s  {fields}")
    return "\n".join(lines) + "\n"


def _short(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        if len(value) > 4:
            arr = np.asarray(value, dtype=float) if all(
                isinstance(v, (int, float)) for v in value) else None
            return f"[{len(value)}]" if arr is None else \
                f"[{len(value)}: rms {np.sqrt(np.mean(arr ** 2)):.3g}]"
        return "[" + ",".join(_short(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_short(v)}" for k, v in value.items()) + "}"
    return str(value)


# ----------------------------------------------------------------------------- relay
def cmd_relay_get(args) -> int:
    if args.count < 1:
        print(f"rtfa relay get: --count must be >= 1, got {args.count}", file=sys.stderr)
        return 2
    frames = client.relay_get(args.name, args.address, args.count, args.timeout,
                              _client_curve(args))
    for header, frame in frames:
        print(f"{header['name']} cnt0={header['cnt0']} shape={list(frame.shape)} "
              f"dtype={frame.dtype} min={frame.min():.4g} max={frame.max():.4g} "
              f"mean={frame.mean():.4g}")
    if args.out and frames:
        data = frames[0][1] if args.count == 1 else np.stack([f for _, f in frames])
        np.save(args.out, data)
        print(f"saved {len(frames)} frame(s) to {args.out}", file=sys.stderr)
    if len(frames) < args.count:
        print(f"rtfa relay get: got {len(frames)} of {args.count} frames of '{args.name}' "
              f"(timeout {args.timeout:g} s or the relay hung up)", file=sys.stderr)
        return 2
    return 0


def cmd_relay_serve(args) -> int:
    from .relay import ImageRelayServer
    curve = (CurveConfig(args.curve_secret, authorized_clients_dir=args.curve_clients)
             if args.curve_secret else None)
    address = args.address or f"tcp://127.0.0.1:{client.RELAY_PORT}"
    server = ImageRelayServer(address, args.names, args.rate, curve)
    interval = sdnotify.watchdog_interval()
    watchdog = Throttle(min_interval_s=interval / 2 if interval else 1.0,
                        max_interval_s=interval / 2 if interval else 1.0)
    print(f"relaying {', '.join(args.names)} on {server.address} at <= {args.rate:g} "
          "frames/s per client", file=sys.stderr)
    sdnotify.notify(ready=True, status=f"relaying {len(args.names)} stream(s) on "
                                       f"{server.address}")
    try:
        with _Interruptible() as should_stop:
            def tick() -> bool:
                if interval and watchdog.due():
                    sdnotify.notify(watchdog=True)
                return should_stop()

            server.serve(tick)
    finally:
        sdnotify.notify(stopping=True)
        server.close()
    return 0


# ----------------------------------------------------------------------------- control
def cmd_ctl(args) -> int:
    try:
        address = args.address or client.control_endpoint(args.service, _config(args))
    except ValueError as exc:
        print(f"rtfa ctl: {exc}", file=sys.stderr)
        return 2
    with client.control(address=address, timeout=args.timeout,
                        curve=_client_curve(args)) as ctl:
        try:
            reply = ctl.request(args.cmd, *args.args)
        except TimeoutError as exc:
            print(f"rtfa ctl: {exc}", file=sys.stderr)
            return 2
    print(json.dumps(reply, indent=1, default=str))
    if not reply["ok"]:
        print(f"rtfa ctl: {reply['error']}", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    """Run one operator command (used when ``services.cli`` is not wiring them in)."""
    parser = argparse.ArgumentParser(prog="rtfa")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
