"""Camera frame: our ScienceCamera vs HCIPy's FraunhoferPropagator + PerfectCoronagraph, side by side.

Same frame for both: 64-sample pupil, 64 x 64 detector at 2 px per lambda/D, order-2 perfect
coronagraph, one planet, Z43-Z46 NCPA, a random AO residual. Single-threaded BLAS. Also times
``WavefrontSource.step()`` (atmosphere + AO + ideal WFS). Run: ``python benchmarks/camera_frame.py``.
"""

from __future__ import annotations

import time

import hcipy
import numpy as np
from threadpoolctl import threadpool_limits

from simulators.bench import WavefrontSource
from simulators.camera import ScienceCamera
from simulators.config import AOConfig, BenchConfig, CameraConfig, PlanetConfig, ncpa_preset


def best_of(fn, repeats: int = 7, number: int = 200) -> float:
    """Best mean seconds per call over ``repeats`` runs of ``number`` calls (robust to a shared machine)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - start) / number)
    return min(times)


def hcipy_frame(camera: ScienceCamera, planet: PlanetConfig):
    """An HCIPy function computing the same photons per pixel as ``camera.photons``."""
    n, d = camera.grid.n, camera.grid.diameter
    hgrid = hcipy.make_pupil_grid(n, d)
    fgrid = hcipy.make_focal_grid(2, 16, spatial_resolution=1.0)
    propagator = hcipy.FraunhoferPropagator(hgrid, fgrid, focal_length=d)
    aperture = hcipy.Field(camera.pupil.ravel(), hgrid)
    coronagraph = hcipy.PerfectCoronagraph(aperture, order=2)
    scale = np.sqrt(camera.star_photons / np.sum(camera.pupil**2)) / np.sqrt(np.mean(hgrid.weights))
    dy, dx = planet.offset
    planet_amplitude = np.sqrt(planet.contrast) * np.exp(2j * np.pi * (dx * hgrid.x + dy * hgrid.y) / d)
    ncpa = camera.ncpa.phase.ravel()

    def frame(true_phase):
        field = aperture * scale * np.exp(1j * (true_phase.ravel() + ncpa))
        star = propagator.forward(coronagraph.forward(hcipy.Wavefront(field, 1.0))).power
        companion = propagator.forward(coronagraph.forward(hcipy.Wavefront(field * planet_amplitude, 1.0))).power
        return np.asarray(star + companion).reshape(64, 64)

    return frame


def main() -> None:
    planet = PlanetConfig(contrast=1e-6, separation=3.5, position_angle=270.0)
    config = BenchConfig(ncpa=ncpa_preset("z43-46"), camera=CameraConfig(planets=(planet,)),
                         ao=AOConfig(control_radius=8.0, close_at_frame=0))
    with threadpool_limits(1):
        camera = ScienceCamera(config)
        theirs = hcipy_frame(camera, planet)
        phase = 0.4 * np.random.default_rng(0).standard_normal((64, 64))
        ours_image, their_image = camera.image(phase), theirs(phase)
        mismatch = np.max(np.abs(ours_image - their_image)) / their_image.max()
        t_ours = best_of(lambda: camera.image(phase))
        t_theirs = best_of(lambda: theirs(phase), number=50)
        source = WavefrontSource(config)
        t_source = best_of(source.step)
    print("camera frame (N=64, 64x64 detector, order 2, one planet), single-threaded BLAS")
    print(f"  ours  ScienceCamera.image   {t_ours * 1e3:8.3f} ms")
    print(f"  HCIPy Fraunhofer+Perfect    {t_theirs * 1e3:8.3f} ms")
    print(f"  speed-up                    {t_theirs / t_ours:8.1f} x")
    print(f"  images agree to             {mismatch:8.1e} of the peak")
    print(f"WavefrontSource.step (atmosphere + AO + ideal WFS) {t_source * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
