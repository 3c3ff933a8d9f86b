"""rtfa (paper Fig. 5): the RTFA loop (no planet column) with a planet it does not know about.

Search Z38-Z50 plus the cosine mode (K = 14), NCPA = cosine mode + Z43-Z46, Strehl ~0.95, AO
and loop start at exposure 100, 16 updates of T_c = 150 (2500 exposures), g = 0.8, AL; a planet
at (0, +3.5) lambda/D absent, at 1e-3 and at 10^-2.5 contrast.
"""

from __future__ import annotations

from experiments import figures, setups
from experiments.executor import Task
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.tasks import run_closed_loop
from simulators import ncpa_preset

RTFA_ZERNIKES = tuple(range(38, 51))
PLANETS = {"none": None, "1e-3": 1e-3, "1e-2.5": 10 ** -2.5}
PAPER = {"none": "~1e7", "1e-3": "(between)", "1e-2.5": "~1e3 (as bart)"}

FULL = {"frames": 2500, "start": 100, "batch_frames": 150, "gain": 0.8, "strehl": 0.95, "method": "AL",
        "pupil_samples": 64}
QUICK = {**FULL, "frames": 920, "start": 20}


def loop_kwargs(params, seed, **overrides):
    """The rtfa experiment's closed-loop run (also the base of imperfect-wfs and noise)."""
    kwargs = dict(seed=seed, strehl=params["strehl"], ncpa=ncpa_preset("bart"), zernikes=RTFA_ZERNIKES,
                  fourier=(setups.COSINE_MODE,), fa_planet=False, form="phase", frames=params["frames"],
                  start=params["start"], batch_frames=params["batch_frames"], gain=params["gain"],
                  method=params["method"], pupil_samples=params["pupil_samples"])
    kwargs.update(overrides)
    return kwargs


def plan(params, seed):
    return [Task(run_closed_loop, loop_kwargs(params, seed, planet_contrast=contrast), params["frames"], f"rtfa-{name}")
            for name, contrast in PLANETS.items()]


def summarize(params, results, folder):
    runs = dict(zip(PLANETS, results))
    reduction = {name: r["variance_initial"] / r["variance"][-1] for name, r in runs.items()}
    summary = {"variance_reduction": reduction,
               "variance_final": {name: r["variance"][-1] for name, r in runs.items()},
               "variance_initial": runs["none"]["variance_initial"],
               "pv_reduction": {name: 1 - r["peak_to_valley"][-1] / r["peak_to_valley_initial"] for name, r in runs.items()},
               "updates": len(runs["none"]["variance"]), "exposures": runs["none"]["exposures"],
               "variance_per_update": {name: r["variance"] for name, r in runs.items()},
               "mean_strehl": {name: r["strehl"] for name, r in runs.items()}}
    files = figures.loop_history(folder, "rtfa", {f"planet {name}": r for name, r in runs.items()},
                                 runs["none"]["pupil"])
    rows = [Row(f"variance reduction, planet {name}", fmt(value), PAPER[name]) for name, value in reduction.items()]
    rows.append(Row("updates / exposures", f"{summary['updates']} / {params['frames']}", "16 / 2500"))
    return Outcome(summary, rows, files)


EXPERIMENT = Experiment(
    name="rtfa", title="the RTFA loop with an unknown planet", paper="Fig. 5",
    setup=("RTFA model (no planet column), search Z38-Z50 plus the cosine mode (K = 14), NCPA = cosine + Z43-Z46, "
           "Strehl ≈ 0.95, AO and loop start at exposure 100, 16 updates of T_c = 150 (2500 exposures), g = 0.8, AL; "
           "a planet at (0, +3.5) λ/D absent, at 1e-3 and at 10^-2.5 contrast, unknown to the estimator."),
    full=FULL, quick=QUICK, plan=plan, summarize=summarize,
)
