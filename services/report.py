"""The report of ``rtfa run``: summary.json, PNG plots and report.md.

The NCPA figures come from the bench's truth — the camera's NCPA (``simulators.NCPA`` of the
config) plus the DM's correction as the camera sees it (``DM_SIGN * k * OPD(dm00disp)``) — never
from the worker's own estimate. Variances are rad² over the pupil, weighted by the pupil
intensity, piston removed; peak-to-valley over the pupil (amplitude > 0.5).
"""
from __future__ import annotations

import json
import os

import numpy as np

from rtfa.optics import DM_SIGN, wavenumber
from simulators.camera import bench_pupil
from simulators.dm import DeformableMirror
from simulators.ncpa import NCPA


class TruthNCPA:
    """The residual NCPA the camera sees for a given combined DM command."""

    def __init__(self, config):
        self.grid, self.pupil = bench_pupil(config.optics)
        self.ncpa = NCPA.from_config(config.ncpa, self.grid).phase
        self.dm = DeformableMirror(config.dm, self.grid)
        self.k = wavenumber(config.optics.wavelength)
        self.weights = self.pupil ** 2 / np.sum(self.pupil ** 2)
        self.inside = self.pupil > 0.5

    def residual(self, command: np.ndarray) -> np.ndarray:
        """(N, N) rad: NCPA + DM_SIGN k OPD(command), piston removed over the pupil."""
        phase = self.ncpa + DM_SIGN * self.k * self.dm.opd(command)
        return phase - np.sum(self.weights * phase)

    def variance(self, phase: np.ndarray) -> float:
        """Pupil-weighted variance, rad² (``phase`` already piston-free)."""
        return float(np.sum(self.weights * phase ** 2))

    def pv(self, phase: np.ndarray) -> float:
        """Peak-to-valley over the pupil, rad."""
        values = phase[self.inside]
        return float(values.max() - values.min())


def summarise(config, dm_history, statuses: dict, elapsed_s: float, frames: int,
              cpu_start: dict | None = None) -> dict:
    """The summary.json content.

    dm_history : list of (frame number, combined DM command) in time order, the first being the
        DM before the loop's first update.
    statuses : the final status of each service (``rtfa status --json`` rows).
    cpu_start : each service's status when the run started: the summary's ``cpu_fraction`` is
        then its CPU time (``cpu_s``; the worker's solver process ``solver_cpu_s``, as
        "rtfa-solver") during the run over ``elapsed_s`` (1.0 = one core).
    """
    truth = TruthNCPA(config)
    first, last = truth.residual(dm_history[0][1]), truth.residual(dm_history[-1][1])
    worker, camera, wfs = (statuses.get(n, {}) for n in ("rtfa-worker", "sim-camera", "sim-wfs"))
    var0, var1 = truth.variance(first), truth.variance(last)
    cpu = {}
    for name, status in statuses.items():
        for key, label in (("cpu_s", name), ("solver_cpu_s", "rtfa-solver")):
            start = (cpu_start or {}).get(name, {}).get(key)
            if status.get(key) is not None and start is not None and elapsed_s > 0:
                cpu[label] = (status[key] - start) / elapsed_s
    return {
        "frames": frames,
        "frames_written": wfs.get("frames"),
        "dropped_frames": int(worker.get("dropped", 0)) + int(camera.get("dropped", 0)),
        "unpaired_frames": worker.get("unpaired"),
        "paired_frames": worker.get("paired"),
        "rejected_frames": worker.get("rejected"),
        "discarded_frames": worker.get("discarded"),   # taken while a solve or a DM update ran
        "updates": worker.get("updates"),
        "rate_hz": wfs.get("rate_hz"),
        "late_frames": wfs.get("late"),
        "elapsed_s": elapsed_s,
        "ncpa_variance_initial": var0,
        "ncpa_variance_final": var1,
        "variance_reduction": var0 / var1 if var1 > 0 else None,
        "ncpa_pv_initial": truth.pv(first),
        "ncpa_pv_final": truth.pv(last),
        "worker_latency_p50_us": worker.get("latency_p50_us"),
        "worker_latency_p99_us": worker.get("latency_p99_us"),
        "cpu_fraction": cpu,
        "variance_history": [[int(n), truth.variance(truth.residual(c))] for n, c in dm_history],
        "config": {"model": config.algorithm.model, "method": config.algorithm.method,
                   "batch_frames": config.algorithm.batch_frames, "gain": config.algorithm.gain,
                   "search_modes": len(config.algorithm.basis.zernike)
                   + len(config.algorithm.basis.fourier) + len(config.algorithm.basis.fourier_sine),
                   "ao_strehl_target": config.ao.target_strehl,
                   "rate_hz_setting": config.sim_wfs.rate_hz},
    }


def write_report(out_dir: str, config, summary: dict, dm_history, camera_frames) -> list[str]:
    """Write summary.json, the plots and report.md into ``out_dir``; the paths written."""
    os.makedirs(out_dir, exist_ok=True)
    written = [os.path.join(out_dir, "summary.json")]
    with open(written[0], "w") as f:
        json.dump(summary, f, indent=1)
    written += _plots(out_dir, config, summary, dm_history, camera_frames)
    written.append(_markdown(out_dir, summary, [os.path.basename(p) for p in written[1:]]))
    return written


def _plots(out_dir, config, summary, dm_history, camera_frames) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = TruthNCPA(config)
    paths = []
    mask = np.where(truth.inside, 1.0, np.nan)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, (label, (n, command)) in zip(axes, (("before", dm_history[0]),
                                                ("after", dm_history[-1]))):
        phase = truth.residual(command) * mask
        im = ax.imshow(phase, origin="lower", cmap="RdBu_r")
        rms = np.sqrt(truth.variance(truth.residual(command)))
        ax.set_title(f"NCPA {label} (frame {n})\n{rms:.2e} rad rms", fontsize=10)
        fig.colorbar(im, ax=ax, label="rad")
        ax.set_xticks([])
        ax.set_yticks([])
    paths.append(_save(fig, out_dir, "ncpa_before_after.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    history = np.array(summary["variance_history"], dtype=float)
    ax.semilogy(history[:, 0], history[:, 1], "o-")
    ax.set_xlabel("frame")
    ax.set_ylabel("residual NCPA variance (rad²)")
    ax.set_title(f"{config.algorithm.model} {config.algorithm.method}: "
                 f"{format_value(summary['variance_reduction'])}x reduction")
    ax.grid(True, which="both", alpha=0.3)
    paths.append(_save(fig, out_dir, "residual_variance.png"))

    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    floor = max(float(np.max([np.max(f) for _, f in camera_frames])) * 1e-9, 1e-3)
    for ax, (label, (n, frame)) in zip(axes, zip(("before", "after"), camera_frames)):
        im = ax.imshow(np.log10(np.maximum(frame, floor)), origin="lower", cmap="inferno")
        ax.set_title(f"camera {label} (frame {n})")
        fig.colorbar(im, ax=ax, label="log10 photons/pixel")
    paths.append(_save(fig, out_dir, "camera_before_after.png"))
    return paths


def _save(fig, out_dir: str, name: str) -> str:
    import matplotlib.pyplot as plt
    path = os.path.join(out_dir, name)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _markdown(out_dir: str, summary: dict, images: list[str]) -> str:
    keys = ("frames", "dropped_frames", "unpaired_frames", "rejected_frames", "discarded_frames",
            "updates",
            "rate_hz", "elapsed_s", "ncpa_variance_initial", "ncpa_variance_final",
            "variance_reduction", "ncpa_pv_initial", "ncpa_pv_final", "worker_latency_p50_us",
            "worker_latency_p99_us")
    rows = "\n".join(f"| {k} | {format_value(summary.get(k))} |" for k in keys)
    cfg = summary["config"]
    text = (f"# rtfa run report\n\n{cfg['model']} loop, {cfg['method']} solve, "
            f"T_c = {cfg['batch_frames']}, g = {cfg['gain']}, K = {cfg['search_modes']} search "
            f"modes, AO Strehl target {cfg['ao_strehl_target']}.\n\nNCPA figures are the bench's "
            "truth (the camera's NCPA plus the DM correction), rad² / rad over the pupil.\n\n"
            f"| quantity | value |\n|---|---|\n{rows}\n\n"
            + "".join(f"![{name}]({name})\n\n" for name in images))
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write(text)
    return path


def format_value(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "-" if value is None else str(value)
