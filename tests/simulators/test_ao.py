"""The AO residual: filtering, lag, open/closed by frame, Strehl (vs HCIPy) and its calibration."""

import hcipy
import numpy as np
import pytest

from rtfa.optics import PupilGrid, circular_aperture, strehl_from_pupil
from simulators.ao import AOResidual, calibrate_control_radius
from simulators.bench import WavefrontSource
from simulators.config import AOConfig, AtmosphereConfig, BenchConfig

N, MARGIN = 64, 32
GRID = PupilGrid(N, 8.0)
PUPIL = circular_aperture(GRID)


def sinusoid_patch(cycles_per_d):
    p = N + 2 * MARGIN
    x = (np.arange(p) - (p - 1) / 2) * GRID.dx
    return np.broadcast_to(0.3 * np.cos(2 * np.pi * cycles_per_d * x / GRID.diameter), (p, p)).copy()


def test_the_loop_removes_frequencies_inside_the_control_radius_and_keeps_those_outside():
    ao = AOResidual(AOConfig(lag_frames=0, close_at_frame=0), N, control_radius=6.0)
    crop = slice(MARGIN, MARGIN + N)
    low, high = sinusoid_patch(2.0), sinusoid_patch(12.0)
    assert np.max(np.abs(ao.step(low))) < 1e-10
    np.testing.assert_allclose(ao.step(high), high[crop, crop], atol=1e-10)


def test_lag_subtracts_the_correction_of_an_earlier_frame_and_the_loop_closes_on_its_frame():
    ao = AOResidual(AOConfig(lag_frames=2, close_at_frame=3), N, control_radius=6.0)
    crop = slice(MARGIN, MARGIN + N)
    patches = [sinusoid_patch(2.0) * (1 + k) for k in range(6)]
    residuals = [ao.step(p).copy() for p in patches]
    for k in range(3):  # open: the raw turbulence
        np.testing.assert_array_equal(residuals[k], patches[k][crop, crop].astype(float))
    for k in range(3, 6):  # closed: phi(t) - Pi[phi(t - 2)] = (k + 1 - (k - 1)) * low
        np.testing.assert_allclose(residuals[k], 2 * patches[0][crop, crop], atol=1e-10)
    never = AOResidual(AOConfig(lag_frames=0, close_at_frame=-1), N, 6.0)
    assert not any(never.is_closed(k) for k in range(1000))


def test_a_wrong_patch_is_refused():
    ao = AOResidual(AOConfig(), N, 5.0)
    with pytest.raises(ValueError, match=r"patch must have shape \(128, 128\).*\(64, 64\)"):
        ao.step(np.zeros((N, N)))


def test_strehl_matches_hcipy():
    rng = np.random.default_rng(0)
    phase = 0.6 * rng.standard_normal((N, N))
    hgrid = hcipy.make_pupil_grid(N, 8.0)
    aperture = hcipy.Field(PUPIL.ravel(), hgrid)
    theirs = hcipy.get_strehl_from_pupil(aperture * np.exp(1j * phase.ravel()), aperture)
    assert strehl_from_pupil(phase, PUPIL) == pytest.approx(theirs, rel=1e-10)


@pytest.mark.parametrize("target", [0.55, 0.95])
def test_the_calibrated_loop_reaches_the_target_mean_strehl(target):
    strehls = []
    for seed in range(100, 104):  # independent turbulence, none of it the calibration's
        config = BenchConfig(ao=AOConfig(target_strehl=target, close_at_frame=0),
                             atmosphere=AtmosphereConfig(seed=seed), seed=7)
        source = WavefrontSource(config)
        assert source.calibration.strehl == pytest.approx(target, abs=0.005)
        frames = [source.step()[2] for _ in range(92)][2:]  # the loop's first correction lands on frame 1
        strehls += list(strehl_from_pupil(np.array(frames), source.pupil))
    assert np.mean(strehls) == pytest.approx(target, abs=0.03)


def test_an_unreachable_target_names_the_target_and_the_reachable_range():
    with pytest.raises(ValueError, match=r"ao.target_strehl 0.9999 is unreachable.*runs from 0\.0\d+ .* to 0\.9"):
        calibrate_control_radius(0.9999, AtmosphereConfig(), GRID, PUPIL, 1.6e-6, lag_frames=3, samples=8)
