"""The ``rtfa`` command line (console script ``services.cli:main``).

``rtfa run``        the main job: the bench and the RTFA loop for N frames, then a report
``rtfa up``         the supervisor in the foreground: all services, restarted when they crash
``rtfa down``       stop a running supervisor (and so every service)
``rtfa status``     the state and counters each service publishes
``rtfa service X``  run one service (sim-wfs, sim-camera, dm-sink, rtfa-worker) in the foreground
``rtfa config dump``  print the effective config
``rtfa stream …``   inspect shared-memory streams
``rtfa telemetry watch|record``, ``rtfa relay get|serve``, ``rtfa ctl …``  operator clients
``rtfa reproduce NAME|all``  the paper's experiments
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from experiments.cli import add_reproduce_command
from streams.cli import add_stream_commands

from .base import State, lock_holder, read_status, run_dir_of, run_service
from .config import ConfigError, dump, load
from .ops_cli import add_commands as add_operator_commands
from .supervisor import SERVICES, published_ready, service_class


def _config_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", "-c", default=None, help="TOML deployment config "
                                                             "(default: the embedded one)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override a config value (repeatable)")


def _load(args):
    return load(args.config, args.overrides)


def cmd_service(args) -> int:
    return run_service(service_class(args.service), args.config, args.overrides, args.name)


def cmd_up(args) -> int:
    from .supervisor import Supervisor
    config = _load(args)
    return Supervisor(config, args.name, args.config, args.overrides).run()


def cmd_down(args) -> int:
    from .supervisor import signal_supervisor
    result = signal_supervisor(_load(args), args.name or "supervisor")
    if result is None:
        print("rtfa down: no supervisor is running", file=sys.stderr)
        return 1
    pid, stopped = result
    if not stopped:
        print(f"rtfa down: supervisor PID {pid} is still running", file=sys.stderr)
        return 1
    print(f"stopped supervisor (PID {pid})")
    return 0


def cmd_status(args) -> int:
    config = _load(args)
    run_dir = run_dir_of(config)
    if args.ready:
        ready = published_ready(read_status(run_dir, args.ready), lock_holder(run_dir, args.ready))
        return 0 if ready else 1
    names = ["supervisor", *config.supervisor.services]
    rows = {}
    for name in names:
        status = read_status(run_dir, name) or {}
        pid = lock_holder(run_dir, name)
        status["running"] = pid is not None
        if pid is None and status.get("state") not in (None, int(State.FAILURE)):
            status["state_name"] = "STOPPED"
        rows[name] = status
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    now = time.time()
    for name, status in rows.items():
        age = f"{now - status['time']:.1f}s ago" if "time" in status else "never"
        extra = " ".join(f"{k}={status[k]}" for k in ("frame", "paired", "dropped", "unpaired",
                                                      "updates", "loop_state", "frames")
                         if k in status)
        print(f"{name:12s} {status.get('state_name', 'ABSENT'):13s} pid {status.get('pid', '-')}"
              f"  (published {age}) {extra}")
    return 0


def cmd_config_dump(args) -> int:
    print(dump(_load(args)))
    return 0


def cmd_run(args) -> int:
    from .run import run_job
    return run_job(args.config, args.overrides, args.frames, args.out, quiet=args.quiet)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtfa", description="Real-Time Frazin Algorithm: "
                                     "probe-free NCPA estimation and correction")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the bench and the RTFA loop, then write a report")
    _config_options(run)
    run.add_argument("--frames", type=int, default=2500, help="frames to run (default 2500)")
    run.add_argument("--out", default="rtfa-report", help="report directory")
    run.add_argument("--quiet", action="store_true", help="no progress lines")
    run.set_defaults(func=cmd_run)

    up = sub.add_parser("up", help="start every service under the supervisor (foreground)")
    _config_options(up)
    up.add_argument("-n", "--name", default=None, help="supervisor instance name")
    up.set_defaults(func=cmd_up)

    down = sub.add_parser("down", help="stop the running supervisor and its services")
    _config_options(down)
    down.add_argument("-n", "--name", default=None, help="supervisor instance name")
    down.set_defaults(func=cmd_down)

    status = sub.add_parser("status", help="state and counters of every service")
    _config_options(status)
    status.add_argument("--json", action="store_true", help="machine-readable output")
    status.add_argument("--ready", metavar="SERVICE", help="print nothing; exit 0 when SERVICE "
                        "runs and is READY or OPERATING, else 1 (for start scripts)")
    status.set_defaults(func=cmd_status)

    service = sub.add_parser("service", help="run one service in the foreground")
    service.add_argument("service", choices=sorted(SERVICES))
    _config_options(service)
    service.add_argument("-n", "--name", default=None, help="instance name (PID lock, state)")
    service.set_defaults(func=cmd_service)

    config = sub.add_parser("config", help="the deployment config")
    config_sub = config.add_subparsers(dest="config_command", required=True)
    config_dump = config_sub.add_parser("dump", help="print the effective config as TOML")
    _config_options(config_dump)
    config_dump.set_defaults(func=cmd_config_dump)

    add_stream_commands(sub)
    add_operator_commands(sub)
    add_reproduce_command(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rtfa: config: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `rtfa ... | head`: the reader left; end quietly like other tools
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
