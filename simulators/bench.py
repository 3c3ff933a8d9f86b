"""The single-process bench: atmosphere, AO, WFS, NCPA, DM and camera stepped one frame at a time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtfa.optics import DM_SIGN, strehl_from_pupil, wavenumber
from simulators.ao import AOResidual, Calibration, calibrate_control_radius
from simulators.atmosphere import Atmosphere
from simulators.camera import ScienceCamera, bench_pupil
from simulators.config import BenchConfig
from simulators.dm import DeformableMirror
from simulators.wfs import WavefrontSensor


class WavefrontSource:
    """Atmosphere + AO residual + WFS: the sim-wfs half of the bench (the frame clock).

    ``step()`` -> ``(number, atime, true_phase, measured_phase)``: frames count from 0, ``atime`` is
    ``config.epoch + number * atmosphere.time_step`` seconds of simulated time, phases are new
    (N, N) float64 arrays in rad. With ``ao.control_radius = None`` the control radius is
    calibrated for ``ao.target_strehl`` at construction (``calibration`` holds the result).
    """

    def __init__(self, config: BenchConfig = BenchConfig()):
        self.config = config
        optics = config.optics
        self.grid, self.pupil = bench_pupil(optics)
        self.atmosphere = Atmosphere(config.atmosphere, self.grid, optics.wavelength, config.ao.patch_margin,
                                     config.seed_sequence("atmosphere"))
        self.calibration: Calibration | None = None
        control_radius = config.ao.control_radius
        if control_radius is None:
            self.calibration = calibrate_control_radius(
                config.ao.target_strehl, config.atmosphere, self.grid, self.pupil, optics.wavelength,
                config.ao.lag_frames, config.ao.patch_margin, config.ao.calibration_samples,
                config.seed_sequence("calibration"))
            control_radius = self.calibration.control_radius
        self.ao = AOResidual(config.ao, self.grid.n, control_radius)
        self.wfs = WavefrontSensor(config.wfs, self.grid, self.pupil, config.seed_sequence("wfs"))

    def step(self) -> tuple[int, float, np.ndarray, np.ndarray]:
        """Advance one frame; see the class doc."""
        self.atmosphere.step()
        true_phase = self.ao.step(self.atmosphere.patch).copy()
        number = self.ao.frame
        atime = self.config.epoch + number * self.config.atmosphere.time_step
        return number, atime, true_phase, self.wfs.measure(true_phase)


@dataclass(frozen=True)
class BenchFrame:
    """One frame: number (from 0), acquisition time (s), true and measured phi_r (rad), camera image."""

    number: int
    atime: float
    true_phase: np.ndarray
    measured_phase: np.ndarray
    image: np.ndarray


class Bench:
    """The whole bench in one process (offline experiments, acceptance tests).

    ``step()`` returns a ``BenchFrame``; ``set_dm(command)`` sets the science-path DM (clipped to its
    stroke, non-finite or mis-shaped commands rejected), seen by the camera from the next frame on.
    """

    def __init__(self, config: BenchConfig = BenchConfig()):
        self.config = config
        self.source = WavefrontSource(config)
        self.camera = ScienceCamera(config)
        self.dm = DeformableMirror(config.dm, self.camera.grid)
        self.dm_command = np.zeros(self.dm.command_shape)
        self.dm_opd = np.zeros(self.camera.grid.shape)
        """(N, N) OPD of the DM in metres."""
        self._last_true_phase = None

    @property
    def pupil(self) -> np.ndarray:
        """(N, N) pupil amplitude, ``rtfa.optics.circular_aperture`` of the optics config."""
        return self.camera.pupil

    @property
    def star_photons_per_frame(self) -> float:
        """Star photons entering the pupil per frame (the estimator's ``star_photons``)."""
        return self.camera.star_photons

    @property
    def ncpa_phase(self) -> np.ndarray:
        """(N, N) true NCPA in rad."""
        return self.camera.ncpa.phase

    @property
    def residual_ncpa_phase(self) -> np.ndarray:
        """(N, N) NCPA left after the DM, rad: ``NCPA + DM_SIGN k OPD`` (what the camera sees)."""
        return self.ncpa_phase + DM_SIGN * wavenumber(self.config.optics.wavelength) * self.dm_opd

    @property
    def strehl(self) -> float:
        """Strehl |<exp(i phi_r)>_P|^2 of the last frame's AO residual (NaN before the first frame)."""
        if self._last_true_phase is None:
            return float("nan")
        return float(strehl_from_pupil(self._last_true_phase, self.pupil))

    def set_dm(self, command) -> None:
        """Set the DM command (``dm.command_shape``, metres of OPD)."""
        self.dm_opd = self.dm.opd(command)
        self.dm_command = np.clip(np.asarray(command, dtype=np.float64), -self.config.dm.stroke_limit,
                                  self.config.dm.stroke_limit)

    def step(self) -> BenchFrame:
        """Advance one frame and image it."""
        number, atime, true_phase, measured_phase = self.source.step()
        self._last_true_phase = true_phase
        image = self.camera.image(true_phase, self.dm_opd)
        return BenchFrame(number, atime, true_phase, measured_phase, image)
