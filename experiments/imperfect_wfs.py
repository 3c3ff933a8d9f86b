"""imperfect-wfs (paper Fig. 6): the RTFA fed a Gaussian-blurred (low-order) phi_r.

The rtfa case without a planet, with the WFS reporting a pupil-normalised Gaussian blur of phi_r
(``WFSConfig(model="gaussian", kernel_width)``, the paper's Sec. 3.3). Closed loops with the
ideal and the blurred WFS give the exposures to convergence (the rule of
:func:`experiments.metrics.reduction_point`); the blurred loop runs at ``seeds`` bench seeds and
the median is reported (its floor sits near the 99% threshold, so one seed's number is
luck: 4350 / 5100 / 6000 exposures at seeds 0 / 1 / 2). One open-loop estimate with the blurred
WFS (DM flat, so the true coefficients are known) gives the scale factor and the ratio
correlation of the coefficients.

The estimate is the joint solve, not AL: with the blurred phi_r the per-pixel solves that AL
averages are ill-conditioned (measured at sigma = 0.3 m, 450 frames: AL scale 4.8 with ratio
correlation 0.78; joint 1.29 and 0.999), and the AL loop diverges. Both methods' open-loop
numbers are reported.
"""

from __future__ import annotations

import numpy as np

from experiments import figures
from experiments.executor import Task
from experiments.metrics import (REDUCTION_FACTOR, convergence_point, reduction_point,
                                 ratio_correlation, scale_factor)
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.rtfa_loop import FULL as RTFA_FULL, RTFA_ZERNIKES, loop_kwargs
from experiments.setups import COSINE_MODE
from experiments.tasks import run_closed_loop, run_estimate_curve
from simulators import WFSConfig, ncpa_preset

FULL = {**RTFA_FULL, "frames": 100 + 40 * 150, "kernel_width": 0.3, "open_loop_frames": 600, "method": "joint",
        "seeds": 3}
QUICK = {**FULL, "frames": 20 + 10 * 150, "start": 20, "open_loop_frames": 450, "seeds": 1}
PAPER = {"slowdown": "29x (4400 exposures)", "scale_factor": "≠ 1 (overall scale error)",
         "ratio_correlation": "relative values right"}


def _wfs(params):
    return WFSConfig(model="gaussian", kernel_width=params["kernel_width"])


def plan(params, seed):
    loops = [Task(run_closed_loop, loop_kwargs(params, seed), params["frames"], "imperfect-wfs-ideal"),
             *(Task(run_closed_loop, loop_kwargs(params, seed + i, wfs=_wfs(params)), params["frames"],
                    f"imperfect-wfs-gaussian-{i}") for i in range(params["seeds"]))]
    frames = params["open_loop_frames"]
    estimate = Task(run_estimate_curve,
                    dict(seed=seed, strehl=params["strehl"], ncpa=ncpa_preset("bart"), zernikes=RTFA_ZERNIKES,
                         fourier=(COSINE_MODE,), fa_planet=False, form="phase", frames=frames, checkpoint=frames // 3,
                         methods=("AL", "joint"), pupil_samples=params["pupil_samples"], wfs=_wfs(params)),
                    frames, "imperfect-wfs-open-loop")
    return [*loops, estimate]


def summarize(params, results, folder):
    ideal, *blurred_runs, estimate = results
    blurred = blurred_runs[0]                 # the master seed's: figures, floor, history
    reduction = REDUCTION_FACTOR
    loops = {"ideal": ideal, "imperfect": blurred}

    def converged_at(run):
        return reduction_point(run["exposures"], run["variance"], run["variance_initial"], reduction)

    by_seed = [converged_at(run) for run in blurred_runs]
    middle = float(np.median([np.inf if c is None else c for c in by_seed]))
    converged = {"ideal": converged_at(ideal), "imperfect": None if np.isinf(middle) else middle}
    floors = {name: convergence_point(run["exposures"], run["variance"])[1] for name, run in loops.items()}
    true = np.asarray(estimate["true_coefficients"])
    coefficients = {m: np.asarray(c) for m, c in estimate["coefficients"].items()}
    method = params["method"]
    chosen = coefficients[method]
    slowdown = (converged["imperfect"] / converged["ideal"]
                if converged["ideal"] and converged["imperfect"] else None)
    summary = {"convergence_exposures_ideal": converged["ideal"],
               "convergence_exposures_imperfect": converged["imperfect"],
               "convergence_exposures_imperfect_by_seed": by_seed, "slowdown": slowdown,
               "scale_factor": scale_factor(chosen, true), "ratio_correlation": ratio_correlation(chosen, true),
               "method": method, "convergence_reduction": reduction, "floor": floors,
               "scale_factor_by_method": {m: scale_factor(c, true) for m, c in coefficients.items()},
               "ratio_correlation_by_method": {m: ratio_correlation(c, true) for m, c in coefficients.items()},
               "kernel_width_m": params["kernel_width"], "labels": estimate["labels"],
               "coefficients_true": true, "coefficients_estimated": chosen,
               "coefficients_by_method": coefficients,
               "variance_per_update": {"ideal": ideal["variance"], "imperfect": blurred["variance"]},
               "exposures": ideal["exposures"]}
    files = figures.loop_history(folder, "imperfect_wfs", {"ideal WFS": ideal, "Gaussian WFS": blurred}, ideal["pupil"])
    figure, axes = figures.new_figure(1, 1, (7.0, 3.4))
    figures.bar_chart(axes[0, 0], estimate["labels"],
                      {"true": true, **{f"{m} (Gaussian WFS)": c for m, c in coefficients.items()}}, "coefficient (rad)")
    axes[0, 0].tick_params(axis="x", labelsize="x-small", rotation=60)
    files.append(figures.save(figure, folder / "imperfect_wfs_coefficients.png"))
    seeds = "" if len(by_seed) == 1 else (f" (median of {len(by_seed)} seeds: "
                                          f"{', '.join(fmt(c) for c in by_seed)})")
    rows = [Row(f"exposures to convergence, ideal / Gaussian WFS{seeds}",
                f"{fmt(converged['ideal'])} / {fmt(converged['imperfect'])}", "~150 / 4400"),
            Row("slowdown", fmt(slowdown), PAPER["slowdown"]),
            *(Row(f"{key.replace('_', ' ')} ({m}{', the loops' if m == method else ''})",
                  fmt(summary[f"{key}_by_method"][m]), PAPER[key])
              for key in ("scale_factor", "ratio_correlation") for m in coefficients),
            Row("floor (median of the last third of the updates), ideal / Gaussian (rad²)",
                f"{fmt(floors['ideal'])} / {fmt(floors['imperfect'])}", "— (less stable)")]
    notes = (f"Loops and open-loop estimate by the {method} solve (AL's per-pixel solves are ill-conditioned "
             f"with the blurred φ_r). Convergence: the first update after which the residual NCPA variance stays "
             f"≤ initial / {reduction:g} (99% removed). "
             f"Gaussian kernel σ = {params['kernel_width']} m in the pupil ({params['kernel_width'] / (8.0 / params['pupil_samples']):.1f} "
             f"samples). Scale factor: least-squares s in â ≈ s a over the {len(true)} search modes after "
             f"{params['open_loop_frames']} open-loop exposures; ratio correlation: the uncentred correlation "
             "â·a / (|â||a|), 1 when â ∝ a.")
    return Outcome(summary, rows, files, notes)


EXPERIMENT = Experiment(
    name="imperfect-wfs", title="the RTFA with a low-order (Gaussian-blurred) WFS", paper="Fig. 6",
    setup=("The rtfa case without planet; the WFS reports a Gaussian-kernel low-order reconstruction of φ_r. "
           "Closed loops with the ideal and the blurred WFS; an open-loop estimate with the blurred WFS."),
    full=FULL, quick=QUICK, plan=plan, summarize=summarize,
)
