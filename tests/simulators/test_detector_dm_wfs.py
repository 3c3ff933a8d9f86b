"""Detector noise models, the DM's influence functions and limits, and the WFS models."""

import numpy as np
import pytest

from rtfa.optics import PupilGrid, circular_aperture, fourier_mode
from simulators.config import DetectorConfig, DMConfig, WFSConfig
from simulators.detector import Detector
from simulators.dm import DeformableMirror
from simulators.wfs import WavefrontSensor

GRID = PupilGrid(64, 8.0)
PUPIL = circular_aperture(GRID)
INSIDE = PUPIL > 0


def test_noiseless_detector_returns_the_photons():
    photons = np.random.default_rng(0).uniform(0, 1e6, (16, 16))
    frame = Detector(DetectorConfig(), 1e-3).read(photons)
    assert frame.dtype == np.float64 and np.array_equal(frame, photons)


def test_photon_noise_is_poisson_and_seeded():
    photons = np.full((200, 200), 50.0)
    frame = Detector(DetectorConfig(model="photon"), 1e-3, seed=1).read(photons)
    assert frame.mean() == pytest.approx(50, rel=0.01) and frame.var() == pytest.approx(50, rel=0.05)
    assert np.array_equal(frame, Detector(DetectorConfig(model="photon"), 1e-3, seed=1).read(photons))


def test_full_detector_adds_dark_and_read_noise_and_saturates_in_uint16():
    config = DetectorConfig(model="full", read_noise=3.0, dark_current=2000.0, saturation=1000)
    detector = Detector(config, exposure=1e-2, seed=2)
    frame = detector.read(np.full((200, 200), 100.0))
    assert frame.dtype == np.uint16
    assert frame.mean() == pytest.approx(120, rel=0.01)  # 100 photons + 2000 e-/s x 10 ms
    assert frame.var() == pytest.approx(120 + 9 + 1 / 12, rel=0.05)
    assert detector.read(np.full((4, 4), 1e6)).max() == 1000


def test_detector_refuses_negative_photons():
    with pytest.raises(ValueError, match="finite photons >= 0"):
        Detector(DetectorConfig(), 1e-3).read(-np.ones((2, 2)))


def test_actuator_dm_influence_coupling_and_linearity():
    dm = DeformableMirror(DMConfig(model="actuators", n_actuators=16, coupling=0.15), GRID)
    functions = dm.influence_functions
    assert functions.shape == (256, 64, 64) and dm.command_shape == (16, 16)
    # Actuator (8, 3) sits at y = 0.25 m, x = -2.25 m on a 0.5 m pitch; its influence has fallen to
    # the coupling one pitch away.
    single = np.zeros((16, 16))
    single[8, 3] = 1e-7
    pitch, yc, xc = 0.5, 0.25, -2.25
    expected = 1e-7 * 0.15 ** (((GRID.y - yc) ** 2 + (GRID.x - xc) ** 2) / pitch**2)
    np.testing.assert_allclose(dm.opd(single), expected, rtol=1e-12, atol=1e-30)
    command = np.random.default_rng(3).uniform(-1e-7, 1e-7, (16, 16))
    np.testing.assert_allclose(dm.opd(command), np.tensordot(command.ravel(), functions, axes=1), atol=1e-20)


def test_dm_clips_to_its_stroke_and_refuses_bad_commands():
    dm = DeformableMirror(DMConfig(stroke_limit=1e-6), GRID)
    command = np.zeros((64, 64))
    command[0, :3] = 5e-6
    assert dm.opd(command).max() == 1e-6 and dm.saturated == 3
    with pytest.raises(ValueError, match="non-finite"):
        dm.opd(np.full((64, 64), np.inf))
    with pytest.raises(ValueError, match=r"must have shape \(64, 64\).*\(32, 32\)"):
        dm.opd(np.zeros((32, 32)))


def test_ideal_wfs_with_gain_noise_and_latency():
    phases = [np.random.default_rng(k).standard_normal((64, 64)) for k in range(4)]
    ideal = WavefrontSensor(WFSConfig(), GRID, PUPIL)
    np.testing.assert_array_equal(ideal.measure(phases[0])[INSIDE], phases[0][INSIDE])
    late = WavefrontSensor(WFSConfig(latency_frames=2, optical_gain=0.5), GRID, PUPIL)
    reports = [late.measure(p) for p in phases]
    np.testing.assert_allclose(reports[3][INSIDE], 0.5 * phases[1][INSIDE])
    np.testing.assert_allclose(reports[1][INSIDE], 0.5 * phases[0][INSIDE])  # before any is late enough
    noisy = WavefrontSensor(WFSConfig(noise_rms=0.1), GRID, PUPIL, seed=4)
    assert np.std((noisy.measure(phases[0]) - phases[0])[INSIDE]) == pytest.approx(0.1, rel=0.05)


def test_gaussian_wfs_keeps_low_orders_and_loses_high_ones():
    wfs = WavefrontSensor(WFSConfig(model="gaussian", kernel_width=0.25), GRID, PUPIL)
    np.testing.assert_allclose(wfs.measure(np.ones((64, 64)))[INSIDE], 1.0, atol=1e-12)  # no edge darkening
    for cycles, kept in ((1.0, 0.95), (12.0, 0.1)):
        mode = fourier_mode(GRID, cycles, 0.0)
        central = GRID.r < 3.0
        gain = np.sum(wfs.measure(mode)[central] * mode[central]) / np.sum(mode[central] ** 2)
        assert (gain > kept) if cycles < 5 else (gain < kept)
