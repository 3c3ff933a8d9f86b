"""noise (beyond the paper): the rtfa loop with photon and read noise at realistic stars.

Star fluxes from I-band magnitudes (Vega system, Bessell et al. 1998 zero point: 452.0 photons
cm^-2 s^-1 A^-1 at I, bandwidth 0.15 um, hence 6.78e6 photons/ms/m^2 at I = 0; 100% throughput),
kept in I as the paper's future-work text does, although our science camera is at 1.6 um (an A0
star gives ~2.4x fewer photons per frame in H: 93.3 photons cm^-2 s^-1 A^-1 over 0.29 um). The
paper's 1e10 photons/ms/m^2 is I = -7.9. Detector 'full': Poisson photons + 1 e- rms read noise,
uint16 counts. The RTFA loop of the rtfa case (no planet), with and without photon-noise weighting.

The loops use the joint solve: AL averages per-pixel solves of K + K(K+1)/2 = 119 unknowns
(the RTFA: no planet column) from T_c = 150 noisy frames, and with photon noise its loop
diverges (one AL run, I = 5, is kept as the evidence).
"""

from __future__ import annotations

from experiments import figures
from experiments.executor import Task
from experiments.registry import Experiment, Outcome, Row
from experiments.report import fmt
from experiments.rtfa_loop import FULL as RTFA_FULL, loop_kwargs
from experiments.tasks import run_closed_loop
from simulators import DetectorConfig

I_BAND_PHOTONS = 452.0
"""Vega-system I-band photon flux density at magnitude 0, photons cm^-2 s^-1 A^-1 (Bessell et al. 1998)."""
I_BAND_WIDTH = 0.15
"""I-band width in micrometres (Bessell et al. 1998)."""


def star_flux_from_i_magnitude(magnitude: float) -> float:
    """Photons per ms per m^2 of a star of I-band ``magnitude`` (the bench's ``camera.star_flux``)."""
    per_m2_per_ms = I_BAND_PHOTONS * I_BAND_WIDTH * 1e4 * 1e4 * 1e-3  # A per um, cm^2 per m^2, s per ms
    return per_m2_per_ms * 10 ** (-0.4 * magnitude)


FULL = {**RTFA_FULL, "frames": 10000, "magnitudes": [5.0, 8.0], "read_noise": 1.0, "checkpoints": [2500, 10000],
        "method": "joint", "al_frames": 2500}
QUICK = {**FULL, "frames": 1000, "magnitudes": [5.0], "checkpoints": [1000], "al_frames": 470}


def _runs(params):
    """(label, I magnitude, weighting, method, frames) of every loop."""
    runs = [(f"I={m:g}{', weighted' if w else ''}", m, w, params["method"], params["frames"])
            for m in params["magnitudes"] for w in (False, True)]
    m = params["magnitudes"][0]
    return [*runs, (f"I={m:g}, AL", m, False, "AL", params["al_frames"])]


def plan(params, seed):
    detector = DetectorConfig(model="full", read_noise=params["read_noise"])
    return [Task(run_closed_loop,
                 loop_kwargs(params, seed, detector=detector, star_flux=star_flux_from_i_magnitude(m), weighting=w,
                             method=method, frames=frames),
                 frames, f"noise-{label}")
            for label, m, w, method, frames in _runs(params)]


def _reduction_at(run, exposures_total, start):
    """Variance reduction after the last update at or before ``exposures_total`` frames in all."""
    done = [i for i, e in enumerate(run["exposures"]) if e + start <= exposures_total]
    return run["variance_initial"] / run["variance"][done[-1]] if done else None


def summarize(params, results, folder):
    table = {}
    for (label, magnitude, weighted, method, frames), run in zip(_runs(params), results):
        checkpoints = [c for c in params["checkpoints"] if c <= frames] or [frames]  # a shorter run: its end
        table[label] = {"magnitude_I": magnitude, "weighting": weighted, "method": method, "frames": frames,
                        "star_photons_per_frame": run["star_photons_per_frame"],
                        "variance_reduction": {str(c): _reduction_at(run, c, params["start"]) for c in checkpoints},
                        "variance_per_update": run["variance"], "exposures": run["exposures"]}
    summary = {"runs": table, "star_flux_I0_photons_per_ms_m2": star_flux_from_i_magnitude(0.0)}
    files = figures.loop_history(folder, "noise", {label: run for (label, *_), run in zip(_runs(params), results)},
                                 results[0]["pupil"])
    rows = [Row(f"variance reduction {label} ({fmt(v['star_photons_per_frame'])} photons/frame), after "
                + " / ".join(v["variance_reduction"]) + " exposures",
                " / ".join(fmt(r) for r in v["variance_reduction"].values()), "— (beyond the paper)")
            for label, v in table.items()]
    notes = (f"Loops by the {params['method']} solve; the AL run shows why (a reduction < 1: the loop diverges). "
             "Weighting: photon-noise weights 1 / max(I_model, I_obs / 2, 1), iteratively reweighted.")
    return Outcome(summary, rows, files, notes)


EXPERIMENT = Experiment(
    name="noise", title="the RTFA loop with photon and read noise", paper="beyond",
    setup=("The rtfa case (no planet) with photon noise at I = 5 and 8 on the 8 m pupil (I-band photon rate, see "
           "docs/reproduction.md) and 1 e- rms read noise, joint solve, with and without photon-noise weighting; "
           "one AL loop at I = 5 for comparison."),
    full=FULL, quick=QUICK, plan=plan, summarize=summarize,
)
