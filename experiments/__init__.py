"""The paper reproduction behind ``rtfa reproduce``: every figure of Rodack et al. as a command.

Each experiment (:mod:`experiments.registry`) turns a parameter set (full, or ``--quick`` for
the test suite) and a seed into independent runs, executes them through a pluggable executor
(:mod:`experiments.executor`: local worker processes or a Dask cluster), and writes
``summary.json``, PNG figures and a Markdown section next to the paper's numbers
(:mod:`experiments.report`).

The runs use the bench (:mod:`simulators`) and the estimator (:mod:`rtfa`) in one process, for
speed; nothing imports this package except the ``rtfa`` CLI (:mod:`experiments.cli`).
"""
