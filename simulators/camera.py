"""The coronagraphic science camera: star and incoherent planets through NCPA, DM and coronagraph."""

from __future__ import annotations

import numpy as np

from rtfa.optics import DM_SIGN, MatrixFourierTransform, PerfectCoronagraph, PupilGrid, circular_aperture, wavenumber
from simulators.config import BenchConfig, CameraConfig, OpticsConfig
from simulators.detector import Detector
from simulators.ncpa import NCPA


def bench_pupil(optics: OpticsConfig) -> tuple[PupilGrid, np.ndarray]:
    """The pupil grid and amplitude both the bench and the estimator use (``rtfa.optics.circular_aperture``)."""
    grid = PupilGrid(optics.pupil_samples, optics.pupil_diameter)
    return grid, circular_aperture(grid, optics.obstruction, optics.spiders, optics.spider_width)


def star_photons_per_frame(camera: CameraConfig, grid: PupilGrid, pupil: np.ndarray) -> float:
    """Star photons entering the pupil per frame: flux (photons/ms/m^2) x exposure (ms) x pupil area.

    The area is the sampled pupil's geometric area ``sum(P) dx^2`` m^2 (grey edges count their
    covered fraction); the camera scales its pupil field so that ``sum |E_pupil|^2`` equals it.
    """
    return camera.star_flux * (camera.exposure / 1e-3) * float(np.sum(pupil)) * grid.dx**2


class ScienceCamera:
    """Coronagraphic image of the star and planets, one frame at a time.

    The science wavefront is ``phi = phi_r + phi_ncpa + DM_SIGN * 2 pi/lambda * OPD_dm``
    (``DM_SIGN = -1``). The star's pupil field ``sqrt(photons / sum P^2) P exp(i phi)`` and each
    planet's (scaled by sqrt(contrast) and tilted by its offset) pass the perfect coronagraph,
    subtracted in the pupil in double precision, then a single-precision MFT onto the camera; the
    intensities add incoherently, in photons per pixel per frame, and the detector reads them.
    """

    def __init__(self, config: BenchConfig = BenchConfig()):
        optics = config.optics
        self.config = config
        self.grid, self.pupil = bench_pupil(optics)
        self.ncpa = NCPA.from_config(config.ncpa, self.grid)
        self.planets = config.camera.planets
        self.star_photons = star_photons_per_frame(config.camera, self.grid, self.pupil)
        self.coronagraph = PerfectCoronagraph(self.pupil, optics.coronagraph_order, self.grid)
        self.mft = MatrixFourierTransform(self.grid, optics.camera_shape, optics.star_pixel,
                                          optics.pixels_per_lambda_over_d, dtype=np.complex64)
        self.detector = Detector(config.detector, config.camera.exposure, config.seed_sequence("detector"))
        self._k = wavenumber(optics.wavelength)
        amplitude = np.sqrt(self.star_photons / np.sum(self.pupil**2)) * self.pupil
        sources = [amplitude.astype(np.complex128)]
        for planet in self.planets:
            dy, dx = planet.offset
            tilt = np.exp(2j * np.pi * (dx * self.grid.x + dy * self.grid.y) / self.grid.diameter)
            sources.append(np.sqrt(planet.contrast) * amplitude * tilt)
        self._sources = np.stack(sources)
        self._wave = np.empty(self.grid.shape, dtype=np.complex128)
        self._fields = np.empty(self._sources.shape, dtype=np.complex128)
        self._modes = self.coronagraph.modes.reshape(len(self.coronagraph.modes), -1).astype(np.complex128)

    def _check(self, name: str, array) -> np.ndarray:
        array = np.asarray(array, dtype=np.float64)
        if array.shape != self.grid.shape:
            raise ValueError(f"camera {name} must have shape {self.grid.shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"camera {name} holds non-finite values")
        return array

    def science_phase(self, true_phase, dm_opd=None) -> np.ndarray:
        """The (N, N) phase in rad the science light carries: phi_r + NCPA + DM_SIGN k OPD."""
        phase = self._check("true_phase", true_phase) + self.ncpa.phase
        if dm_opd is not None:
            phase += DM_SIGN * self._k * self._check("dm_opd", dm_opd)
        return phase

    def photons(self, true_phase, dm_opd=None) -> np.ndarray:
        """Expected photons per pixel (rows, cols) float64, before the detector."""
        phase = self.science_phase(true_phase, dm_opd)
        np.cos(phase, out=self._wave.real)
        np.sin(phase, out=self._wave.imag)
        fields = np.multiply(self._sources, self._wave, out=self._fields)
        flat = fields.reshape(len(fields), -1)
        flat -= (flat @ self._modes.T) @ self._modes  # the coronagraph, Cor{g} = g - Q <Q, g>
        focal = self.mft.forward(fields.astype(np.complex64))
        return np.sum(np.square(focal.real) + np.square(focal.imag), axis=0, dtype=np.float64)

    def image(self, true_phase, dm_opd=None) -> np.ndarray:
        """The detector frame for this frame's true AO residual (rad) and DM OPD (m, or None)."""
        return self.detector.read(self.photons(true_phase, dm_opd))
