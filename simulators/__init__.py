"""The bench simulator: atmosphere, AO residual, WFS, NCPA, DM, coronagraphic camera, detector.

Physics only, no I/O. Builds on ``rtfa.optics`` and nothing else of ``rtfa``.
"""

from simulators.ao import AOResidual, Calibration, calibrate_control_radius
from simulators.atmosphere import Atmosphere, von_karman_covariance, von_karman_structure_function
from simulators.bench import Bench, BenchFrame, WavefrontSource
from simulators.camera import ScienceCamera, bench_pupil, star_photons_per_frame
from simulators.config import (AOConfig, AtmosphereConfig, BenchConfig, CameraConfig, DetectorConfig, DMConfig,
                               LayerConfig, NCPAConfig, OpticsConfig, PlanetConfig, WFSConfig, ncpa_preset,
                               planet_preset)
from simulators.detector import Detector
from simulators.dm import DeformableMirror
from simulators.ncpa import NCPA
from simulators.wfs import WavefrontSensor

__all__ = [
    "AOConfig", "AOResidual", "AtmosphereConfig", "Atmosphere", "Bench", "BenchConfig", "BenchFrame", "Calibration",
    "CameraConfig", "DMConfig", "DeformableMirror", "Detector", "DetectorConfig", "LayerConfig", "NCPA", "NCPAConfig",
    "OpticsConfig", "PlanetConfig", "ScienceCamera", "WFSConfig", "WavefrontSensor", "WavefrontSource",
    "bench_pupil", "calibrate_control_radius", "ncpa_preset", "planet_preset", "star_photons_per_frame",
    "von_karman_covariance", "von_karman_structure_function",
]
