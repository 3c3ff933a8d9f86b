"""Synthetic coronagraphic data made directly with rtfa.optics (no simulator): an independent check.

AO-like residual phases are Gaussian random screens keeping the spatial frequencies above a
control radius plus a small inner part; images are the exact |Cc{P e^{i(phi_r + phi_u)}}|^2.
"""

from __future__ import annotations

import numpy as np

from rtfa.optics import (
    CoronagraphicImager,
    MatrixFourierTransform,
    PerfectCoronagraph,
    PupilGrid,
    circular_aperture,
    zernike_basis,
)

GEOMETRY = dict(pupil_diameter=8.0, wavelength=1.6e-6, pixels_per_lambda_over_d=2.0, camera_shape=(64, 64),
                star_pixel=(32.0, 32.0), region_center=(32, 39), region_size=13, coronagraph_order=2)


class SyntheticBench:
    """Exact double-precision coronagraphic frames for given residual and NCPA phases."""

    def __init__(self, n=64, star_photons=4.0e11, seed=1):
        self.grid = PupilGrid(n, GEOMETRY["pupil_diameter"])
        self.pupil = circular_aperture(self.grid)
        self.star_photons = star_photons
        self.rng = np.random.default_rng(seed)
        mft = MatrixFourierTransform(self.grid, GEOMETRY["camera_shape"], GEOMETRY["star_pixel"], 2.0)
        self.imager = CoronagraphicImager(PerfectCoronagraph(self.pupil, 2, self.grid), mft)
        self.amplitude = np.sqrt(star_photons / np.sum(self.pupil**2))
        f = np.fft.fftfreq(2 * n, d=1.0 / (2 * n)) / 2  # cycles per D on a 2x padded screen
        self._fr = np.hypot(*np.meshgrid(f, f, indexing="ij"))

    def model_kwargs(self):
        return dict(GEOMETRY, pupil=self.pupil, star_photons=self.star_photons)

    def zernikes(self, modes):
        return zernike_basis(self.grid, modes)

    def residual_phases(self, frames, rms=0.75, control_radius=6.0, inner_rms=0.05):
        """(T, N, N) AO residuals: high-pass Kolmogorov-like screens + a small inner part, rad."""
        n = self.grid.n
        filt = np.where(self._fr > control_radius, np.maximum(self._fr, 1e-3) ** (-11 / 6), 0.0)
        inner = np.where((self._fr <= control_radius) & (self._fr > 0), np.maximum(self._fr, 1) ** (-11 / 6), 0.0)
        out = np.empty((frames, n, n))
        for t in range(frames):
            noise = self.rng.standard_normal(filt.shape) + 1j * self.rng.standard_normal(filt.shape)
            outer = np.fft.ifft2(noise * filt).real[:n, :n]
            low = np.fft.ifft2(noise * inner).real[:n, :n]
            out[t] = rms * outer / outer[self.pupil > 0].std() + inner_rms * low / low[self.pupil > 0].std()
        return out

    def frames(self, residuals, ncpa, planet=None, contrast=0.0):
        """Exact (T, 64, 64) frames, photons per pixel, for residuals (T, N, N) and an NCPA (N, N)."""
        field = self.amplitude * self.pupil * np.exp(1j * (residuals + ncpa))
        image = np.abs(self.imager.forward(field)) ** 2
        if planet is not None:
            dy, dx = planet
            tilt = np.exp(2j * np.pi * (dx * self.grid.x + dy * self.grid.y) / self.grid.diameter)
            image += contrast * np.abs(self.imager.forward(field * tilt)) ** 2
        return image
