"""Run experiments through an executor and write their outputs.

``reproduce(["control"], out)`` writes ``out/control/{summary.json, report.md, *.png}``; with
several experiments (``all``) their tasks share one executor (so small experiments fill the
workers while sweeps run) and a combined ``out/report.md`` is written too.
"""

from __future__ import annotations

import platform
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from experiments import registry
from experiments.executor import LocalExecutor
from experiments.progress import ProgressBar
from experiments.report import section, write_json


def reproduce(names, out, quick: bool = False, seed: int = 0, executor=None, stream=None,
              command: str = "") -> dict:
    """Run the named experiments and write their outputs under ``out``.

    Parameters
    ----------
    names : experiment names (see :func:`experiments.registry.names`).
    out : output folder; ``out/NAME/`` is created per experiment.
    quick : the reduced parameter sets (the test suite's).
    seed : master seed; every run's seed derives from it and its place in the plan, so the same
        seed gives the same numbers on any executor.
    executor : a :class:`~experiments.executor.LocalExecutor` or ``DaskExecutor`` (default:
        in-process).
    stream : where the progress bar goes (default stderr).
    command : the command line, recorded in the reports.

    Returns
    -------
    {name: summary dict as written to summary.json}
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    experiments = [registry.get(name) for name in names]
    executor = LocalExecutor(1) if executor is None else executor
    out = Path(out)
    plans = []
    for experiment in experiments:
        params = experiment.params(quick)
        plans.append((experiment, params, experiment.plan(params, int(seed))))
    tasks = [task for _, _, plan in plans for task in plan]
    started = datetime.now(timezone.utc)
    wall_start = time.perf_counter()
    label = "reproduce " + (",".join(names) if len(names) <= 2 else f"{len(names)} experiments")
    with ProgressBar(sum(t.frames for t in tasks), label + (" (quick)" if quick else ""), stream) as bar:
        completed = executor.run(tasks, bar)
    wall = time.perf_counter() - wall_start
    context = {"seed": int(seed), "quick": bool(quick), "executor": executor.describe(),
               "started": started.isoformat(timespec="seconds"), "command": command,
               "wall_seconds": wall, "python": platform.python_version(), "numpy": np.__version__}
    summaries, sections, offset = {}, [], 0
    for experiment, params, plan in plans:
        done = completed[offset: offset + len(plan)]
        offset += len(plan)
        folder = out / experiment.name
        folder.mkdir(parents=True, exist_ok=True)
        outcome = experiment.summarize(params, [c.result for c in done], folder)
        summary = {"experiment": experiment.name, "paper": experiment.paper, **context,
                   "runs": len(plan), "task_seconds": sum(c.seconds for c in done),
                   "parameters": params, **outcome.summary}
        write_json(folder / "summary.json", summary)
        (folder / "report.md").write_text(section(experiment, outcome, level=1))
        summaries[experiment.name] = summary
        sections.append(section(experiment, outcome, figure_prefix=f"{experiment.name}/"))
    if len(plans) > 1:
        header = [f"# rtfa reproduce: {len(plans)} experiments", "",
                  f"- date: {context['started']}", f"- command: `{command or 'reproduce(' + repr(names) + ')'}`",
                  f"- seed {seed}, {'quick' if quick else 'full'} parameters, executor: {context['executor']}",
                  f"- wall time {wall / 60:.1f} min; task time per experiment (s): "
                  + ", ".join(f"{s['experiment']} {s['task_seconds']:.0f}" for s in summaries.values()), ""]
        (out / "report.md").write_text("\n".join(header) + "\n" + "\n".join(sections))
    return summaries
