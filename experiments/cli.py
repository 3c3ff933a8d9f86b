"""``rtfa reproduce NAME|all``: registered on the ``rtfa`` CLI by :func:`add_reproduce_command`."""

from __future__ import annotations

import argparse
import shlex
import sys

from experiments import registry


def add_reproduce_command(subparsers) -> argparse.ArgumentParser:
    """Register ``reproduce`` on an argparse ``subparsers`` object; returns its parser.

    The parser's default ``func`` takes the parsed Namespace and returns the exit code.
    """
    parser = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper's experiments (figures, summary.json, report.md)",
        description="Run one of the paper's experiments, or all of them, on the simulated bench and "
                    "write DIR/NAME/summary.json, PNG figures and report.md next to the paper's numbers.",
    )
    parser.add_argument("name", choices=[*registry.names(), "all"], metavar="NAME|all",
                        help="experiment: " + ", ".join(registry.names()) + ", or all")
    parser.add_argument("--out", default="reproduction", metavar="DIR", help="output folder (default %(default)s)")
    parser.add_argument("--quick", action="store_true", help="reduced version (the test suite's, < 60 s each)")
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="worker processes for independent runs (default: one per available core)")
    parser.add_argument("--executor", default=None, metavar="dask://host:port",
                        help="send the runs to an existing Dask cluster (needs the [dask] extra)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="master seed (default %(default)s)")
    parser.set_defaults(func=run_reproduce)
    return parser


def run_reproduce(args: argparse.Namespace) -> int:
    """Run ``rtfa reproduce`` from parsed arguments; 0 on success, 2 on bad arguments."""
    from experiments.executor import make_executor
    from experiments.runner import reproduce

    if args.jobs is not None and args.jobs < 1:
        print(f"rtfa reproduce: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return 2
    if args.seed < 0:
        print(f"rtfa reproduce: --seed must be >= 0, got {args.seed}", file=sys.stderr)
        return 2
    try:
        executor = make_executor(args.executor, args.jobs)
    except (ValueError, RuntimeError) as exc:
        print(f"rtfa reproduce: {exc}", file=sys.stderr)
        return 2
    names = registry.names() if args.name == "all" else [args.name]
    command = " ".join(["rtfa reproduce", shlex.quote(args.name), "--out", shlex.quote(str(args.out)),
                        *(["--quick"] if args.quick else []), *([f"--jobs {args.jobs}"] if args.jobs else []),
                        *([f"--executor {shlex.quote(args.executor)}"] if args.executor else []),
                        f"--seed {args.seed}"])
    summaries = reproduce(names, args.out, quick=args.quick, seed=args.seed, executor=executor, command=command)
    for name, summary in summaries.items():
        print(f"{name}: {args.out}/{name}/summary.json ({summary['task_seconds']:.0f} s of runs)")
    if len(names) > 1:
        print(f"report: {args.out}/report.md")
    return 0
