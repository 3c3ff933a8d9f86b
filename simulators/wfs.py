"""Wavefront-sensor models: what the RTFA worker is told phi_r was."""

from __future__ import annotations

import numpy as np

from rtfa.optics import PupilGrid
from simulators.config import WFSConfig


class WavefrontSensor:
    """``measure(true_phase)`` -> the reported phase, rad on the (N, N) pupil grid.

    reported(t) = optical_gain * K[phi_r(t - latency)] + noise (see ``WFSConfig``). The Gaussian
    reconstruction K is a pupil-normalised blur, ``(G * (w phi)) / (G * w)`` with w the pupil
    support, so the pupil edge is not darkened; it is applied as ``G @ x @ G.T`` with a
    precomputed (N, N) kernel matrix; outside the pupil it reports 0. The ideal model reports
    ``optical_gain * phi_r`` everywhere, so with gain 1 and no noise it is exactly phi_r. Until ``latency`` frames
    have been measured the oldest measurement is repeated. ``seed`` seeds the noise.
    """

    def __init__(self, config: WFSConfig, grid: PupilGrid, pupil: np.ndarray, seed=None):
        self.config, self.grid = config, grid
        self._support = (np.asarray(pupil) > 0).astype(np.float64)
        if self._support.shape != grid.shape:
            raise ValueError(f"WFS pupil must have shape {grid.shape}, got {self._support.shape}")
        self._rng = np.random.default_rng(seed)
        if config.model == "gaussian":
            d = (grid.coords[:, None] - grid.coords[None, :]) / config.kernel_width
            self._kernel = np.exp(-0.5 * d**2)
            weight = self._kernel @ self._support @ self._kernel.T
            self._gain_map = np.where(self._support > 0, config.optical_gain / np.where(weight > 0, weight, 1), 0.0)
        else:
            self._kernel = None
            self._gain_map = np.full(grid.shape, float(config.optical_gain))
        self._history = np.zeros((config.latency_frames + 1, *grid.shape))
        self._count = 0

    def measure(self, true_phase: np.ndarray) -> np.ndarray:
        """The reported (N, N) phase in rad for this frame's true AO residual (a new array)."""
        phase = np.asarray(true_phase, dtype=np.float64)
        if phase.shape != self.grid.shape:
            raise ValueError(f"WFS true_phase must have shape {self.grid.shape}, got {phase.shape}")
        if self._kernel is not None:
            phase = self._kernel @ (self._support * phase) @ self._kernel.T
        report = self._gain_map * phase
        if self.config.noise_rms > 0:
            report += self._support * self._rng.normal(0.0, self.config.noise_rms, self.grid.shape)
        slots = len(self._history)
        if self._count == 0:
            self._history[...] = report  # so the first frames repeat the first measurement
        self._history[self._count % slots] = report
        delayed = self._history[(self._count - self.config.latency_frames) % slots].copy()
        self._count += 1
        return delayed
