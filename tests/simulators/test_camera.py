"""The coronagraphic camera: photometry, planets, coronagraph, DM sign, against HCIPy and theory."""

import hcipy
import numpy as np
import pytest
from scipy.special import j1

from rtfa.optics import CoronagraphicImager, MatrixFourierTransform, PerfectCoronagraph, wavenumber
from simulators.camera import ScienceCamera
from simulators.config import (BenchConfig, CameraConfig, OpticsConfig, PlanetConfig, ncpa_preset)

FLAT = np.zeros((64, 64))


def camera(planets=(), ncpa="none", **optics):
    return ScienceCamera(BenchConfig(optics=OpticsConfig(**optics), ncpa=ncpa_preset(ncpa),
                                     camera=CameraConfig(planets=tuple(planets))))


def throughput(s):
    """Order-2 perfect-coronagraph throughput of a point source s lambda/D off axis."""
    return 1 - (2 * j1(np.pi * s) / (np.pi * s)) ** 2


def test_star_photons_are_flux_times_exposure_times_area():
    cam = camera()
    assert cam.star_photons == pytest.approx(1e10 * np.pi * 4.0**2, rel=2e-3)


def test_a_flat_wavefront_is_dark_behind_the_coronagraph():
    cam = camera()
    assert cam.photons(FLAT).sum() < 1e-9 * cam.star_photons


def test_planet_peak_pixel_is_the_peak_fraction_times_its_photons():
    contrast, q = 1e-3, 2.0
    cam = camera([PlanetConfig(contrast, 10.0, 270.0)])
    image = cam.photons(FLAT)
    assert np.unravel_index(np.argmax(image), image.shape) == (32, 52)
    expected = contrast * cam.star_photons * np.pi / (4 * q**2) * throughput(10.0)
    assert image.max() == pytest.approx(expected, rel=0.01)


@pytest.mark.parametrize("separation", [0.7, 1.5, 3.0])
def test_planet_throughput_of_the_perfect_coronagraph(separation):
    # The full 128 x 128 plane at 2 px per lambda/D holds every photon the coronagraph passes.
    cam = camera([PlanetConfig(1e-2, separation, 0.0)], camera_shape=(128, 128), star_pixel=(64.0, 64.0))
    total = cam.photons(FLAT).sum() / (1e-2 * cam.star_photons)
    assert total == pytest.approx(throughput(separation), rel=0.02)


def test_the_bart_cosine_mode_puts_a_speckle_on_the_planet_pixel():
    cam = camera(ncpa="bart")
    image = cam.photons(FLAT)
    right, left = image[32, 39], image[32, 25]
    assert right == pytest.approx(left, rel=0.3) and right > 0.2 * image.max()
    # Without the cosine mode the pixel holds only the much fainter Z43-Z46 halo.
    assert camera(ncpa="z43-46").photons(FLAT)[32, 39] < 0.2 * right


def test_the_dm_cancels_the_ncpa_with_the_documented_sign():
    cam = camera(ncpa="z43-46")
    assert cam.photons(FLAT).sum() > 1e-4 * cam.star_photons
    opd = cam.ncpa.phase / wavenumber(1.6e-6)  # phi = phi_ncpa - k OPD = 0
    assert cam.photons(FLAT, opd).sum() < 1e-9 * cam.star_photons


def test_camera_matches_hcipy_fraunhofer_and_perfect_coronagraph():
    planet = PlanetConfig(1e-4, 3.5, 270.0)
    cam = camera([planet], ncpa="z43-46")
    rng = np.random.default_rng(2)
    phase = 0.3 * rng.standard_normal((64, 64))
    ours = cam.photons(phase)
    hgrid = hcipy.make_pupil_grid(64, 8.0)
    fgrid = hcipy.make_focal_grid(2, 16, spatial_resolution=1.0)
    prop = hcipy.FraunhoferPropagator(hgrid, fgrid, focal_length=8.0)
    aperture = hcipy.Field(cam.pupil.ravel(), hgrid)
    coro = hcipy.PerfectCoronagraph(aperture, order=2)
    total = np.zeros((64, 64))
    science = (phase + cam.ncpa.phase).ravel()
    scale = np.sqrt(cam.star_photons / np.sum(cam.pupil**2))
    dy, dx = planet.offset
    tilt = np.exp(2j * np.pi * (dx * hgrid.x + dy * hgrid.y) / 8.0)
    for amplitude in (scale, scale * np.sqrt(planet.contrast) * tilt):
        wf = hcipy.Wavefront(aperture * amplitude * np.exp(1j * science), wavelength=1.0)
        total = total + np.asarray(prop.forward(coro.forward(wf)).power).reshape(64, 64) / np.mean(hgrid.weights)
    np.testing.assert_allclose(ours, total, rtol=1e-3, atol=1e-5 * total.max())


def test_single_precision_transform_agrees_with_double_in_the_search_box():
    cam = camera([PlanetConfig(1e-6, 3.5, 270.0)], ncpa="z43-46")
    rng = np.random.default_rng(5)
    phase = 0.2 * rng.standard_normal((64, 64))
    reference = CoronagraphicImager(PerfectCoronagraph(cam.pupil, 2, cam.grid),
                                    MatrixFourierTransform(cam.grid, (64, 64), (32, 32), 2.0))
    science = phase + cam.ncpa.phase
    fields = cam._sources * np.exp(1j * science)
    expected = np.sum(np.abs(reference.forward(fields)) ** 2, axis=0)
    box = (slice(26, 39), slice(33, 46))
    np.testing.assert_allclose(cam.photons(phase)[box], expected[box], rtol=1e-4)


def test_bad_input_is_refused():
    cam = camera()
    with pytest.raises(ValueError, match=r"true_phase must have shape \(64, 64\), got \(32, 32\)"):
        cam.photons(np.zeros((32, 32)))
    with pytest.raises(ValueError, match="dm_opd holds non-finite"):
        cam.photons(FLAT, np.full((64, 64), np.nan))
