"""imperfect-wfs (paper Fig. 6): the RTFA fed a Gaussian-blurred (low-order) phi_r.

The rtfa case without a planet, with the WFS reporting a pupil-normalised Gaussian blur of phi_r
(``WFSConfig(model="gaussian", kernel_width)``, the paper's Sec. 3.3). Two closed loops (ideal
and blurred WFS) give the exposures to convergence (the rule of
:func:`experiments.metrics.convergence_point` on the residual variance after each update), and
one open-loop estimate with the blurred WFS (DM flat, so the true coefficients are known) gives
the scale factor and the ratio correlation of the AL coefficients.
"""

from __future__ import annotations

import numpy as np

from experiments import figures
from experiments.executor import Task
from experiments.metrics import convergence_point, ratio_correlation, scale_factor
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.rtfa_loop import FULL as RTFA_FULL, RTFA_ZERNIKES, loop_kwargs
from experiments.setups import COSINE_MODE
from experiments.tasks import run_closed_loop, run_estimate_curve
from simulators import WFSConfig, ncpa_preset

FULL = {**RTFA_FULL, "frames": 100 + 40 * 150, "kernel_width": 0.15, "open_loop_frames": 600}
QUICK = {**FULL, "frames": 20 + 10 * 150, "start": 20, "open_loop_frames": 450}
PAPER = {"slowdown": "29x (4400 exposures)", "scale_factor": "≠ 1 (overall scale error)",
         "ratio_correlation": "relative values right"}


def _wfs(params):
    return WFSConfig(model="gaussian", kernel_width=params["kernel_width"])


def plan(params, seed):
    loops = [Task(run_closed_loop, loop_kwargs(params, seed, wfs=wfs), params["frames"], f"imperfect-wfs-{name}")
             for name, wfs in (("ideal", None), ("gaussian", _wfs(params)))]
    frames = params["open_loop_frames"]
    estimate = Task(run_estimate_curve,
                    dict(seed=seed, strehl=params["strehl"], ncpa=ncpa_preset("bart"), zernikes=RTFA_ZERNIKES,
                         fourier=(COSINE_MODE,), fa_planet=False, form="phase", frames=frames, checkpoint=frames // 3,
                         methods=("AL", "joint"), pupil_samples=params["pupil_samples"], wfs=_wfs(params)),
                    frames, "imperfect-wfs-open-loop")
    return [*loops, estimate]


def summarize(params, results, folder):
    ideal, blurred, estimate = results
    converged = {}
    for name, run in (("ideal", ideal), ("imperfect", blurred)):
        converged[name], _ = convergence_point(run["exposures"], run["variance"])
    true = np.asarray(estimate["true_coefficients"])
    coefficients = {m: np.asarray(c) for m, c in estimate["coefficients"].items()}
    al = coefficients[params["method"]]
    slowdown = (converged["imperfect"] / converged["ideal"]
                if converged["ideal"] and converged["imperfect"] else None)
    summary = {"convergence_exposures_ideal": converged["ideal"],
               "convergence_exposures_imperfect": converged["imperfect"], "slowdown": slowdown,
               "scale_factor": scale_factor(al, true), "ratio_correlation": ratio_correlation(al, true),
               "scale_factor_joint": scale_factor(coefficients["joint"], true),
               "ratio_correlation_joint": ratio_correlation(coefficients["joint"], true),
               "kernel_width_m": params["kernel_width"], "labels": estimate["labels"],
               "coefficients_true": true, "coefficients_estimated": al, "coefficients_joint": coefficients["joint"],
               "variance_per_update": {"ideal": ideal["variance"], "imperfect": blurred["variance"]},
               "exposures": ideal["exposures"]}
    files = figures.loop_history(folder, "imperfect_wfs", {"ideal WFS": ideal, "Gaussian WFS": blurred}, ideal["pupil"])
    figure, axes = figures.new_figure(1, 1, (7.0, 3.4))
    figures.bar_chart(axes[0, 0], estimate["labels"], {"true": true, "AL (Gaussian WFS)": al,
                                                       "joint (Gaussian WFS)": coefficients["joint"]}, "coefficient (rad)")
    axes[0, 0].tick_params(axis="x", labelsize="x-small", rotation=60)
    files.append(figures.save(figure, folder / "imperfect_wfs_coefficients.png"))
    rows = [Row("exposures to convergence, ideal / Gaussian WFS",
                f"{fmt(converged['ideal'])} / {fmt(converged['imperfect'])}", "~150 / 4400"),
            Row("slowdown", fmt(slowdown), PAPER["slowdown"]),
            Row("scale factor (AL; joint)", f"{fmt(summary['scale_factor'])}; {fmt(summary['scale_factor_joint'])}",
                PAPER["scale_factor"]),
            Row("ratio correlation (AL; joint)",
                f"{fmt(summary['ratio_correlation'])}; {fmt(summary['ratio_correlation_joint'])}",
                PAPER["ratio_correlation"]),
            Row("final variance, ideal / Gaussian (rad²)", f"{fmt(ideal['variance'][-1])} / {fmt(blurred['variance'][-1])}",
                "—")]
    notes = (f"Gaussian kernel σ = {params['kernel_width']} m in the pupil ({params['kernel_width'] / (8.0 / params['pupil_samples']):.1f} "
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
