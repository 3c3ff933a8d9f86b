"""control (paper Fig. 1): the FA on 500 exposures recovers the NCPA coefficients and the planet.

Runs, each open loop with the AO closed (mean Strehl 0.55), a noiseless detector and a 1e-6
planet at the box centre, search basis = aberration basis Z43-Z46, AL estimate:

- ``paper``: the paper's FA model (complex form, first order in the NCPA) at the NCPA of the
  control case (0.068 rad rms);
- ``second-order``: the same NCPA with the estimator's -phi_u^2/2 field term kept;
- ``weak-ncpa``: the NCPA scaled by 0.1, second-order term kept: where the truncation error of
  the intensity model falls below the planet's signal;
- ``relinearized``: the paper's model at the paper's NCPA, then the same 500 frames
  re-accumulated twice with the model linearised about the previous estimate (Gauss-Newton,
  :func:`rtfa.estimate`'s ``relinearize``): the truncation error then scales with the error of the
  estimate, not with the NCPA. The reported variant.
"""

from __future__ import annotations

import numpy as np

from experiments import figures, setups
from experiments.executor import Task
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.tasks import run_estimate_curve
from simulators import NCPAConfig, ncpa_preset

VARIANTS = {
    "paper": {"form": "complex", "second_order": False, "scale": 1.0, "relinearize": 0},
    "second-order": {"form": "phase", "second_order": True, "scale": 1.0, "relinearize": 0},
    "weak-ncpa": {"form": "phase", "second_order": True, "scale": 0.1, "relinearize": 0},
    "relinearized": {"form": "complex", "second_order": False, "scale": 1.0, "relinearize": 2},
}
FIRST_PASS_OF = {"paper": "relinearized"}
"""Variants not run on their own: the first pass of another variant's run (the same seed, model
and frames, the variant differing only in ``relinearize``)."""
PAPER_PLANET_RATIO = 0.99964
REPORTED = "relinearized"
"""The variant behind the top-level summary keys: the paper's model and NCPA, with the model's
truncation error removed by relinearisation; see :data:`REPORTED_WHY`."""
REPORTED_WHY = ("At the control NCPA (0.068 rad rms) the first-order FA intensity model errs by ~NCPA rms "
                "(~7%) of the speckle intensity; its time mean leaks into the planet term, which at 1e-6 "
                "contrast is far smaller, so one pass of the paper's model ('paper') mis-estimates the planet "
                "flux by a large factor, and the second-order term alone does not fix it. Re-accumulating the "
                "same frames with the paper's model linearised about the previous estimate (two Gauss-Newton "
                "passes, 'relinearized') leaves a truncation error of the order of the estimate's error, far "
                "below the planet: the paper's FA model at the paper's NCPA then reproduces its planet flux. "
                "'weak-ncpa' (NCPA x 0.1, second order, one pass) shows the same from the other side.")

FULL = {"frames": 500, "strehl": 0.55, "planet_contrast": 1e-6, "pupil_samples": 64, "method": "AL"}
QUICK = {**FULL, "frames": 300}


def _run_variants():
    """The variants that run a task, in :data:`VARIANTS` order."""
    return [name for name in VARIANTS if name not in FIRST_PASS_OF]


def plan(params, seed):
    ncpa = ncpa_preset("z43-46")
    tasks = []
    for name in _run_variants():
        variant = VARIANTS[name]
        kwargs = dict(seed=seed, strehl=params["strehl"],
                      ncpa=NCPAConfig(zernike=ncpa.zernike, scale=variant["scale"]),
                      zernikes=setups.CONTROL_ZERNIKES, planet_contrast=params["planet_contrast"], fa_planet=True,
                      form=variant["form"], second_order=variant["second_order"], frames=params["frames"],
                      checkpoint=params["frames"], methods=("PL", "AL", "joint"),
                      pupil_samples=params["pupil_samples"], relinearize=variant["relinearize"])
        tasks.append(Task(run_estimate_curve, kwargs, params["frames"], f"control-{name}"))
    return tasks


def summarize(params, results, folder):
    method = params["method"]
    ran = dict(zip(_run_variants(), results))
    runs = {name: {**ran[FIRST_PASS_OF[name]], **ran[FIRST_PASS_OF[name]]["first_pass"]} if name in FIRST_PASS_OF
            else ran[name] for name in VARIANTS}
    summary = {"variants": {}}
    for name, run in runs.items():
        true = np.asarray(run["true_coefficients"])
        est = np.asarray(run["coefficients"][method])
        summary["variants"][name] = {
            **VARIANTS[name],
            "coefficients_true": true, "coefficients_estimated": est,
            "coefficient_rel_error": (est - true) / true,
            "planet_flux_ratio": run["planet_contrast"][method] / params["planet_contrast"],
            "planet_flux_ratio_by_method": {m: c / params["planet_contrast"] for m, c in run["planet_contrast"].items()},
            "coefficients_by_method": run["coefficients"], "mean_strehl": run["strehl"],
        }
    paper, reported = summary["variants"]["paper"], summary["variants"][REPORTED]
    for key in ("coefficients_true", "coefficients_estimated", "coefficient_rel_error", "planet_flux_ratio"):
        summary[key] = reported[key]
    summary["reported_variant"], summary["reported_variant_why"] = REPORTED, REPORTED_WHY
    summary["reproduces_paper_within_1pct"] = bool(abs(reported["planet_flux_ratio"] / PAPER_PLANET_RATIO - 1) < 0.01)
    summary["labels"] = runs["paper"]["labels"]

    figure, axes = figures.new_figure(1, 2, (5.0, 3.4))
    figures.bar_chart(axes[0, 0], summary["labels"],
                      {"true": paper["coefficients_true"],
                       **{f"AL ({n})": summary["variants"][n]["coefficients_by_method"]["AL"]
                          for n in ("paper", "second-order", "relinearized")},
                       "PL (paper)": paper["coefficients_by_method"]["PL"],
                       "AL (NCPA x 0.1) x 10": 10 * np.asarray(summary["variants"]["weak-ncpa"]["coefficients_estimated"])},
                      "coefficient (rad)")
    axes[0, 0].set_title(f"Z43-Z46, {params['frames']} exposures, S = {params['strehl']}", fontsize="small")
    names = list(VARIANTS)
    ratios = {m: [summary["variants"][n]["planet_flux_ratio_by_method"][m] for n in names] for m in ("PL", "AL", "joint")}
    figures.bar_chart(axes[0, 1], names, ratios, "estimated / true planet contrast")
    axes[0, 1].axhline(1.0, color="k", ls=":")
    axes[0, 1].set_yscale("symlog", linthresh=1.0)
    files = [figures.save(figure, folder / "coefficients.png")]

    weak, relin = summary["variants"]["weak-ncpa"], summary["variants"]["relinearized"]
    by_method = relin["planet_flux_ratio_by_method"]
    rows = [
        Row(f"planet flux ratio (paper model, NCPA 0.068 rad rms, {VARIANTS['relinearized']['relinearize']} "
            f"relinearisations; AL)", fmt(relin["planet_flux_ratio"], 6), fmt(PAPER_PLANET_RATIO, 5),
            "the reported variant"),
        Row("  same, joint; PL", f"{fmt(by_method['joint'], 6)}; {fmt(by_method['PL'], 6)}", "—", ""),
        Row("max abs. relative coefficient error (relinearized)",
            fmt(float(np.max(np.abs(relin["coefficient_rel_error"])))), "Fig. 1: visually exact", ""),
        Row("planet flux ratio (paper model, NCPA 0.068 rad rms)", fmt(paper["planet_flux_ratio"], 5),
            fmt(PAPER_PLANET_RATIO, 5), "first-order model error, time-mean, leaks into u^2"),
        Row("planet flux ratio (second-order term kept)", fmt(summary["variants"]["second-order"]["planet_flux_ratio"], 5),
            "—", "third-order error still ~ the 1e-6 planet at 3.5 λ/D"),
        Row("planet flux ratio (NCPA x 0.1, second order)", fmt(weak["planet_flux_ratio"], 5), fmt(PAPER_PLANET_RATIO, 5),
            "the truncation error falls below the planet"),
        Row("max abs. relative coefficient error (paper model)", fmt(float(np.max(np.abs(paper["coefficient_rel_error"])))),
            "Fig. 1: visually exact", ""),
        Row("max abs. relative coefficient error (NCPA x 0.1, second order)",
            fmt(float(np.max(np.abs(weak["coefficient_rel_error"])))), "Fig. 1: visually exact", ""),
        Row("mean Strehl of the frames", fmt(paper["mean_strehl"]), "0.55", ""),
    ]
    notes = f"summary.json's top-level keys are those of the '{REPORTED}' variant. {REPORTED_WHY}"
    return Outcome(summary, rows, files, notes)


EXPERIMENT = Experiment(
    name="control", title="coefficients and planet flux from 500 exposures", paper="Fig. 1",
    setup=("Open loop, AO closed from the start at a mean Strehl of 0.55 (1.6 µm), noiseless detector, "
           "NCPA Z43-Z46 (0.068 rad rms), search basis Z43-Z46, a 1e-6 planet at (0, +3.5) λ/D modelled "
           "by the FA planet column, AL estimate over the 13 x 13 box. Four variants: the paper's first-order "
           "FA model (complex form), one pass; with the second-order field term; with the NCPA scaled by 0.1; "
           "and the paper's model relinearised twice about its previous estimate on the same frames "
           "(reported)."),
    full=FULL, quick=QUICK, plan=plan, summarize=summarize,
)
