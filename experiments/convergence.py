"""convergence (paper Fig. 2): how fast the FA estimate converges, against three parameters.

Open loop as in the control case (FA model with the 1e-6 planet column, phase form, first
order), the variance of (true - estimated) NCPA over the pupil every 25 exposures for PL (the
box's centre pixel), AL (mean over the box) and joint. Sweeps: the number of search functions
(consecutive Noll indices around Z43-Z46, :func:`experiments.setups.zernike_block`) plus the
15-mode NCPA (Z36-Z50) with 21 search functions; the mean Strehl; the NCPA scale (1 = Z43-Z46 of
the control case, 0.068 rad rms; 100 ~ 1.1 waves rms). Convergence and floor of each curve follow
:func:`experiments.metrics.convergence_point`. All runs of a sweep share the seed (the same
turbulence), so the curves differ only by the swept parameter.
"""

from __future__ import annotations

from experiments import figures, setups
from experiments.executor import Task
from experiments.metrics import CONVERGENCE_BAND, CONVERGENCE_TAIL, REDUCTION_FACTOR, convergence_point, reduction_point
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.tasks import run_estimate_curve
from simulators import NCPAConfig, ncpa_preset

FULL = {"frames": 500, "checkpoint": 25, "search_functions": [4, 6, 9, 13, 17, 21], "fifteen_mode_search": 21,
        "strehl": [0.3, 0.55, 0.75, 0.95], "scale": [0.1, 1.0, 10.0, 100.0], "base_strehl": 0.55,
        "planet_contrast": 1e-6, "pupil_samples": 64}
QUICK = {**FULL, "frames": 300, "search_functions": [4, 13], "fifteen_mode_search": None,
         "strehl": [0.55, 0.95], "scale": [1.0, 100.0]}

PAPER = {
    "search_functions": "slower with more search functions; 15-mode NCPA with 21: ~100 exposures later, similar floor",
    "strehl": "higher Strehl: PL unreliable, AL converges fast to a low floor",
    "scale": "scale < 100 converge orders of magnitude faster than 100 (~1 wave)",
}
SWEEP_TITLES = {"search_functions": "number of search functions", "strehl": "mean Strehl", "scale": "NCPA scale"}


def _points(params):
    """(sweep, label, NCPA, search Noll indices, Strehl) of every curve."""
    z4346 = ncpa_preset("z43-46")
    base = params["base_strehl"]
    points = [("search_functions", f"K={k}", z4346, setups.zernike_block(k), base) for k in params["search_functions"]]
    if params["fifteen_mode_search"]:
        k = params["fifteen_mode_search"]
        points.append(("search_functions", f"15-mode NCPA, K={k}", ncpa_preset("fifteen"), setups.zernike_block(k), base))
    points += [("strehl", f"S={s:g}", z4346, setups.CONTROL_ZERNIKES, s) for s in params["strehl"]]
    points += [("scale", f"scale {c:g}", NCPAConfig(zernike=z4346.zernike, scale=c), setups.CONTROL_ZERNIKES, base)
               for c in params["scale"]]
    return points


def plan(params, seed):
    return [Task(run_estimate_curve,
                 dict(seed=seed, strehl=strehl, ncpa=ncpa, zernikes=zernikes, planet_contrast=params["planet_contrast"],
                      fa_planet=True, form="phase", frames=params["frames"], checkpoint=params["checkpoint"],
                      pupil_samples=params["pupil_samples"]),
                 params["frames"], f"convergence-{label}")
            for sweep, label, ncpa, zernikes, strehl in _points(params)]


def summarize(params, results, folder):
    sweeps = {name: [] for name in SWEEP_TITLES}
    for (sweep, label, _, zernikes, strehl), run in zip(_points(params), results):
        methods = {}
        for method, variance in run["variance"].items():
            converged, floor = convergence_point(run["exposures"], variance, reference=run["variance_ncpa"])
            removed = reduction_point(run["exposures"], variance, run["variance_ncpa"])
            methods[method] = {"variance": variance, "converged_at": converged, "floor": floor,
                               "removed_99_at": removed}
        sweeps[sweep].append({"label": label, "search_functions": len(zernikes), "target_strehl": strehl,
                              "mean_strehl": run["strehl"], "variance_ncpa": run["variance_ncpa"],
                              "exposures": run["exposures"], "methods": methods})
    files, rows = [], []
    for sweep, curves in sweeps.items():
        figure, axes = figures.new_figure(1, 3, (4.0, 3.3))
        for ax, method in zip(axes[0], ("PL", "AL", "joint")):
            figures.curves(ax, {c["label"]: (c["exposures"], c["methods"][method]["variance"]) for c in curves},
                           "exposures", "var(true - estimated NCPA) (rad²)", f"{method}: {SWEEP_TITLES[sweep]}")
        files.append(figures.save(figure, folder / f"{sweep}.png"))
        for c in curves:
            cells = "; ".join(f"{m} {fmt(c['methods'][m]['converged_at'])} / {fmt(c['methods'][m]['floor'])}"
                              f" / {fmt(c['methods'][m]['removed_99_at'])}" for m in ("PL", "AL", "joint"))
            rows.append(Row(f"{SWEEP_TITLES[sweep]}: {c['label']} (S={c['mean_strehl']:.2f})", cells, PAPER[sweep]))
    notes = (f"Cells: exposures to convergence / floor (rad²) / exposures to remove 99% of the NCPA (error variance "
             f"stays ≤ 1/{REDUCTION_FACTOR:g} of the NCPA's) for PL; AL; joint. Rule: the floor is the median "
             f"variance over the last {CONVERGENCE_TAIL:.0%} of the checkpoints; a curve has converged at the first "
             f"checkpoint after which every checkpoint stays within a factor {CONVERGENCE_BAND:g} of the floor "
             "(— : still outside that band at the last checkpoint, or a floor not below the NCPA's own variance "
             f"divided by {CONVERGENCE_BAND:g}: the estimate has not learnt the NCPA).")
    summary = {"sweeps": sweeps,
               "convergence_rule": {"band": CONVERGENCE_BAND, "tail_fraction": CONVERGENCE_TAIL,
                                    "definition": notes.split("Rule: ")[1], "removed_99_factor": REDUCTION_FACTOR}}
    return Outcome(summary, rows, files, notes)


EXPERIMENT = Experiment(
    name="convergence", title="convergence against search functions, Strehl and NCPA scale", paper="Fig. 2",
    setup=("The control case's open loop (FA model, phase form, first order; 1e-6 planet), the variance of "
           "(true - estimated) NCPA every 25 exposures for PL, AL and joint, over three sweeps."),
    full=FULL, quick=QUICK, plan=plan, summarize=summarize,
)
