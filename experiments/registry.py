"""The catalogue of experiments: what each one runs (full and quick) and how it reports.

An experiment module defines ``EXPERIMENT = Experiment(...)``; :func:`get` imports it on demand
so ``rtfa reproduce --help`` stays fast.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from experiments.executor import Task

MODULES = {
    "control": "experiments.control",
    "convergence": "experiments.convergence",
    "bart": "experiments.bart",
    "rtfa": "experiments.rtfa_loop",
    "imperfect-wfs": "experiments.imperfect_wfs",
    "noise": "experiments.noise",
}
"""Experiment name -> module, in the order ``all`` runs and reports them."""


@dataclass(frozen=True)
class Row:
    """One line of a report table: a quantity, our value, the paper's, and why they differ."""

    quantity: str
    ours: str
    paper: str
    note: str = ""


@dataclass(frozen=True)
class Outcome:
    """What an experiment's summary step produced.

    ``summary``: the experiment's own keys for summary.json (JSON-able: numbers, strings, lists,
    dicts; numpy values are converted). ``figures``: PNG file names written in its folder.
    """

    summary: dict
    rows: list[Row]
    figures: list[str] = field(default_factory=list)
    notes: str = ""


@dataclass(frozen=True)
class Experiment:
    """One of the paper's figures as a command.

    Parameters
    ----------
    name : the CLI name (``rtfa reproduce NAME``).
    title, paper : a short title and the paper's figure it reproduces ("Fig. 1", or "beyond").
    setup : one Markdown paragraph describing what is run.
    full, quick : parameter sets; ``quick`` is the reduced test-suite version.
    plan : ``plan(params, seed) -> [Task]``, the independent runs (each seeded from ``seed``).
    summarize : ``summarize(params, results, folder) -> Outcome``, given the tasks' results in
        plan order; writes the figures into ``folder``.
    """

    name: str
    title: str
    paper: str
    setup: str
    full: Mapping[str, Any]
    quick: Mapping[str, Any]
    plan: Callable[[Mapping[str, Any], int], list[Task]]
    summarize: Callable[[Mapping[str, Any], list, Path], Outcome]

    def params(self, quick: bool) -> dict:
        return dict(self.quick if quick else self.full)


def names() -> list[str]:
    """All experiment names, in report order."""
    return list(MODULES)


def get(name: str) -> Experiment:
    """The experiment called ``name`` (see :data:`MODULES`)."""
    if name not in MODULES:
        raise ValueError(f"unknown experiment {name!r}; expected one of {', '.join(MODULES)} or 'all'")
    return importlib.import_module(MODULES[name]).EXPERIMENT
