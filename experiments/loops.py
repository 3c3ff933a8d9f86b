"""The two ways the experiments drive the bench and the estimator, in one process.

- :func:`estimate_curve`: open loop (DM flat), the paper's Sec. 2 — accumulate frames and, every
  ``checkpoint`` frames, solve and record the variance of (true - estimated) NCPA.
- :func:`closed_loop`: the paper's Sec. 3 — batches of T_c frames with the DM held, one solve
  per batch, the integrator's command sent to the bench's DM, the accumulator cleared.
"""

from __future__ import annotations

import numpy as np

from experiments.metrics import peak_to_valley, pupil_variance

CURVE_METHODS = ("PL", "AL", "joint")


def _solve_methods(accumulator, methods):
    """{method: EstimateResult-like (coefficients, phase)} with PL read off the AL solve.

    AL is the mean of the per-pixel PL solutions, so one AL solve also gives PL (the centre
    pixel's solution, as ``solve("PL")`` returns) at no extra cost.
    """
    out = {}
    if "AL" in methods or "PL" in methods:
        al = accumulator.solve("AL")
        out["AL"] = al.coefficients
        centre = accumulator.model.n_pixels // 2
        out["PL"] = al.pixel_coefficients[centre]
        out["_AL_result"] = al
    if "joint" in methods:
        joint = accumulator.solve("joint")
        out["joint"] = joint.coefficients
        out["_joint_result"] = joint
    return out


def estimate_curve(bench, accumulator, frames: int, checkpoint: int, methods=CURVE_METHODS,
                   skip: int = 0, progress=lambda n: None, keep_frames: bool = False) -> dict:
    """Open-loop convergence curve of the NCPA estimate.

    Parameters
    ----------
    bench : the bench (DM flat); its ``ncpa_phase`` is the truth.
    accumulator : an empty :class:`rtfa.Accumulator` with room for ``frames`` frames.
    frames : exposures to accumulate; ``checkpoint`` : solve every this many.
    methods : any of "PL", "AL", "joint".
    skip : frames stepped first and not used (the AO loop's first frames before it acts).
    progress : called with the number of frames stepped.
    keep_frames : also return the frames used, ``wfs_phases`` (T, N, N) rad and ``images``
        (T, rows, cols) photons, to re-accumulate the same frames (relinearisation).

    Returns
    -------
    dict with ``exposures`` (checkpoints), ``variance`` {method: [rad^2 per checkpoint]},
    ``coefficients`` {method: final (K,) estimate}, the final ``results`` {method: EstimateResult}
    ``strehl`` (mean instantaneous Strehl of the frames used) and ``variance_ncpa``, the variance
    of the true NCPA (that of the zero estimate), rad^2.
    """
    truth = bench.ncpa_phase
    basis, pupil = accumulator.basis, bench.pupil
    for _ in range(skip):
        bench.step()
    progress(skip)
    exposures, variance, strehl = [], {m: [] for m in methods}, []
    solved, kept = {}, []
    for n in range(1, frames + 1):
        frame = bench.step()
        accumulator.add(frame.measured_phase, frame.image)
        if keep_frames:
            kept.append((np.array(frame.measured_phase), np.array(frame.image)))
        strehl.append(bench.strehl)
        progress(1)
        if n % checkpoint == 0 or n == frames:
            solved = _solve_methods(accumulator, methods)
            exposures.append(n)
            for method in methods:
                estimate = np.tensordot(solved[method], basis, axes=1)
                variance[method].append(pupil_variance(truth - estimate, pupil))
    out = {} if not keep_frames else {"wfs_phases": np.array([k[0] for k in kept]),
                                      "images": np.array([k[1] for k in kept])}
    return {
        **out,
        "exposures": exposures,
        "variance": variance,
        "coefficients": {m: solved[m] for m in methods},
        "results": {m: solved[f"_{m}_result"] for m in ("AL", "joint") if f"_{m}_result" in solved},
        "strehl": float(np.mean(strehl)),
        "variance_ncpa": pupil_variance(truth, pupil),
    }


def closed_loop(bench, accumulator, integrator, frames: int, start: int, method: str = "AL",
                ao_closes_at: int = 0, progress=lambda n: None) -> dict:
    """Run the RTFA/FA control loop on the bench for ``frames`` frames in all.

    Frames ``>= start`` are accumulated; each time the accumulator holds T_c =
    ``integrator.batch_frames`` frames, it is solved by ``method``, the integrator's command goes
    to the bench's DM, and the accumulator is cleared (its frames saw the old DM).

    Returns
    -------
    dict with, per update, ``exposures`` (frames since ``start``), ``variance`` and
    ``peak_to_valley`` of the true residual NCPA (rad^2, rad), ``coefficients`` (the estimates),
    ``mean_frames`` with ``mean_frame_labels`` (the mean camera frame of the frames before
    ``start``, "AO open" when the AO closes at ``ao_closes_at >= start``, then of each batch, and
    of the frames after the last update); and ``variance_initial``,
    ``peak_to_valley_initial``, ``initial_phase``, ``final_phase``, ``strehl``.
    """
    pupil = bench.pupil
    initial = np.array(bench.residual_ncpa_phase, dtype=float)
    out = {"variance_initial": pupil_variance(initial, pupil),
           "peak_to_valley_initial": peak_to_valley(initial, pupil),
           "exposures": [], "variance": [], "peak_to_valley": [], "coefficients": [],
           "mean_frames": [], "mean_frame_labels": []}
    batch_sum, batch_count, strehl = None, 0, []
    before_label = "AO open" if ao_closes_at >= start or ao_closes_at < 0 else "AO closed, DM flat"
    for n in range(frames):
        frame = bench.step()
        image = np.asarray(frame.image, dtype=float)
        batch_sum = image if batch_sum is None else batch_sum + image   # never updated in place
        batch_count += 1
        if n >= start:
            strehl.append(bench.strehl)
            accumulator.add(frame.measured_phase, frame.image)
        progress(1)
        if n == start - 1:  # the frames before the loop starts
            out["mean_frames"].append(batch_sum / batch_count)
            out["mean_frame_labels"].append(before_label)
            batch_sum, batch_count = None, 0
        if n >= start and accumulator.frames >= integrator.batch_frames:
            estimate = accumulator.solve(method)
            bench.set_dm(integrator.update(estimate, accumulator))
            residual = bench.residual_ncpa_phase
            out["exposures"].append(n + 1 - start)
            out["variance"].append(pupil_variance(residual, pupil))
            out["peak_to_valley"].append(peak_to_valley(residual, pupil))
            out["coefficients"].append(np.asarray(estimate.coefficients, dtype=float))
            out["mean_frames"].append(batch_sum / batch_count)
            out["mean_frame_labels"].append("AO closed, DM flat" if integrator.updates == 1
                                            else f"after update {integrator.updates - 1}")
            batch_sum, batch_count = None, 0
    if batch_count:
        out["mean_frames"].append(batch_sum / batch_count)
        out["mean_frame_labels"].append(f"after update {integrator.updates}")
    out["final_phase"] = np.array(bench.residual_ncpa_phase, dtype=float)
    out["initial_phase"] = initial
    out["strehl"] = float(np.mean(strehl)) if strehl else float("nan")
    return out
