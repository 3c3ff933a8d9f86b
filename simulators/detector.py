"""The science detector: photons in, a frame out."""

from __future__ import annotations

import numpy as np

from simulators.config import DetectorConfig


class Detector:
    """``read(photons)`` -> a frame (see ``DetectorConfig`` for the models and their dtypes).

    Parameters
    ----------
    config : the model and its noise terms.
    exposure : seconds per frame (for the dark current).
    seed : int or ``numpy.random.SeedSequence`` of the noise.
    """

    def __init__(self, config: DetectorConfig, exposure: float, seed=None):
        self.config, self.exposure = config, float(exposure)
        self._rng = np.random.default_rng(seed)

    def read(self, photons: np.ndarray) -> np.ndarray:
        """The frame for a (rows, cols) map of expected photons per pixel (float64 or uint16, new)."""
        photons = np.asarray(photons, dtype=np.float64)
        if not np.all(np.isfinite(photons)) or np.any(photons < 0):
            raise ValueError("detector input must be finite photons >= 0 per pixel")
        model = self.config.model
        if model == "noiseless":
            return photons.copy()
        if model == "photon":
            return self._rng.poisson(photons).astype(np.float64)
        electrons = self._rng.poisson(photons + self.config.dark_current * self.exposure).astype(np.float64)
        if self.config.read_noise > 0:
            electrons += self._rng.normal(0.0, self.config.read_noise, photons.shape)
        return np.clip(np.rint(electrons), 0, self.config.saturation).astype(np.uint16)
