"""bart (paper Figs. 3-4): the FA in a real-time loop removes a speckle on a 1e-3 planet.

NCPA = the cosine mode (the paper's vertical speckle pair; in our [y, x] frames the pair lies along
x at (0, +-3.5) lambda/D, one speckle on the 1e-3 planet) plus Z43-Z46; search = the same five modes; Strehl ~0.95; the AO
closes at exposure 100 where the FA loop starts; T_c = 150, g = 0.8; FA model (planet column at
the planet's known position), AL estimate.
"""

from __future__ import annotations

from experiments import figures, setups
from experiments.executor import Task
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.tasks import run_closed_loop
from simulators import ncpa_preset

FULL = {"frames": 1050, "start": 100, "batch_frames": 150, "gain": 0.8, "strehl": 0.95, "planet_contrast": 1e-3,
        "method": "AL", "pupil_samples": 64}
QUICK = {**FULL, "frames": 620, "start": 20}
PAPER = {"variance_reduction": "just over 1e3", "pv_reduction": "~0.95"}


def plan(params, seed):
    kwargs = dict(seed=seed, strehl=params["strehl"], ncpa=ncpa_preset("bart"), zernikes=setups.CONTROL_ZERNIKES,
                  fourier=(setups.COSINE_MODE,), planet_contrast=params["planet_contrast"], fa_planet=True,
                  form="phase", frames=params["frames"], start=params["start"],
                  batch_frames=params["batch_frames"], gain=params["gain"], method=params["method"],
                  pupil_samples=params["pupil_samples"])
    return [Task(run_closed_loop, kwargs, params["frames"], "bart")]


def summarize(params, results, folder):
    run = results[0]
    initial, final = run["variance_initial"], run["variance"][-1]
    pv_initial, pv_final = run["peak_to_valley_initial"], run["peak_to_valley"][-1]
    summary = {"variance_initial": initial, "variance_final": final, "variance_reduction": initial / final,
               "pv_initial": pv_initial, "pv_final": pv_final, "pv_reduction": 1 - pv_final / pv_initial,
               "updates": len(run["variance"]), "exposures": run["exposures"], "variance_per_update": run["variance"],
               "mean_strehl": run["strehl"], "labels": run["labels"], "coefficients_true": run["true_coefficients"],
               "coefficients_per_update": run["coefficients"]}
    files = figures.loop_history(folder, "bart", {"FA loop": run}, run["pupil"])
    frames = run["mean_frames"]
    figure, axes = figures.new_figure(1, len(frames), (2.8, 2.6))
    figures.camera_frames(figure, axes[0], frames, run["mean_frame_labels"])
    files.append(figures.save(figure, folder / "bart_frames.png"))
    rows = [Row("variance reduction (initial / final)", fmt(summary["variance_reduction"]), PAPER["variance_reduction"]),
            Row("P-V reduction", fmt(summary["pv_reduction"]), PAPER["pv_reduction"]),
            Row("variance initial → final (rad²)", f"{fmt(initial)} → {fmt(final)}", "—"),
            Row("updates / mean Strehl (AO closed)", f"{summary['updates']} / {fmt(run['strehl'])}", "6 / ~0.95")]
    notes = "Frames (bart_frames.png) are batch means: AO open, then each T_c batch (DM flat, then after each update)."
    return Outcome(summary, rows, files, notes)


EXPERIMENT = Experiment(
    name="bart", title="the FA in a real-time loop (BART)", paper="Figs. 3-4",
    setup=("Cosine mode (3.5 cycles/D, speckles at (0, ±3.5) λ/D, one on a 1e-3 planet) plus Z43-Z46; search = "
           "the same 5 modes; Strehl ≈ 0.95; AO closes at exposure 100 where the FA loop starts; T_c = 150, g = 0.8; "
           "FA model with the planet column; AL; 1050 exposures (6 updates)."),
    full=FULL, quick=QUICK, plan=plan, summarize=summarize,
)
