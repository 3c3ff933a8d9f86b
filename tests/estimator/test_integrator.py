"""The integrator (paper Eq. 9): sign, gain, leak, clip, projection onto actuators, safety."""

import numpy as np
import pytest

import rtfa
from rtfa.optics import DM_SIGN, phase_from_opd

from conftest import TRUE_A

WAVELENGTH = 1.6e-6


def camera_ncpa(ncpa, opd):
    """The NCPA the camera sees behind a DM holding ``opd`` (docs/conventions.md)."""
    return ncpa + DM_SIGN * phase_from_opd(opd, WAVELENGTH)


def test_gain_one_cancels_an_in_basis_aberration_in_one_update(bench, basis, model):
    ncpa = np.tensordot(TRUE_A, basis, axes=1)
    residuals = bench.residual_phases(150)
    images = bench.frames(residuals, ncpa)
    acc = rtfa.Accumulator(model, basis, max_frames=150, second_order=True)
    for phase, image in zip(residuals, images):
        acc.add(phase, image)
    integrator = rtfa.Integrator(WAVELENGTH, gain=1.0, batch_frames=150)
    assert integrator.batch_ready(acc)
    command = integrator.update(acc.solve("joint"), accumulator=acc)
    assert acc.frames == 0 and integrator.updates == 1
    inside = bench.pupil > 0.5
    after = camera_ncpa(ncpa, command)[inside].std()
    assert after < 0.02 * ncpa[inside].std()
    # The wrong sign would double it: the convention is what makes this work.
    assert camera_ncpa(ncpa, -command)[inside].std() > 1.9 * ncpa[inside].std()


def test_gain_leak_and_clip():
    phase = np.full((8, 8), 0.5)
    step = phase[0, 0] * WAVELENGTH / (2 * np.pi)
    integ = rtfa.Integrator(WAVELENGTH, gain=0.5, leak=0.1)
    np.testing.assert_allclose(integ.update(phase), 0.5 * step)
    np.testing.assert_allclose(integ.update(phase), 0.9 * 0.5 * step + 0.5 * step)
    integ.gain, integ.leak = 1.0, 0.0
    clipped = rtfa.Integrator(WAVELENGTH, gain=1.0, stroke_limit=0.5 * step)
    phase[:4] = 0.0
    command = clipped.update(phase)
    assert command.max() == pytest.approx(0.5 * step) and clipped.clipped_fraction == pytest.approx(0.5)
    clipped.zero()
    np.testing.assert_array_equal(clipped.command, 0.0)
    with pytest.raises(ValueError, match="gain must be in"):
        integ.gain = -1
    with pytest.raises(ValueError, match="leak must be in"):
        integ.leak = 1.0


def test_step_limit_bounds_each_update_and_the_loop_still_gets_there():
    """The DM rate limit: no element moves by more than step_limit per update."""
    phase = np.linspace(-1.0, 1.0, 64).reshape(8, 8)  # rad; OPD up to ~0.25 um at 1.6 um
    target = phase * WAVELENGTH / (2 * np.pi)
    limit = 0.1 * np.abs(target).max()
    integ = rtfa.Integrator(WAVELENGTH, gain=1.0, step_limit=limit)
    previous = np.zeros_like(target)
    for _ in range(12):
        residual = (target - previous) * 2 * np.pi / WAVELENGTH  # what a perfect estimator sees
        command = integ.update(residual)
        assert np.abs(command - previous).max() <= limit * (1 + 1e-12)
        previous = command
    np.testing.assert_allclose(command, target, atol=1e-15)  # bounded steps, same destination
    with pytest.raises(ValueError, match="step_limit must be a positive step"):
        rtfa.Integrator(WAVELENGTH, step_limit=0.0)


def test_non_finite_estimate_is_refused_and_command_kept():
    integ = rtfa.Integrator(WAVELENGTH, gain=1.0)
    good = integ.update(np.ones((8, 8)))
    bad = np.ones((8, 8))
    bad[2, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        integ.update(bad)
    np.testing.assert_array_equal(integ.command, good)
    with pytest.raises(ValueError, match="command of shape"):
        integ.update(np.ones((4, 4)))


def gaussian_influence_functions(grid, per_side=12, coupling=0.15):
    """A square actuator grid of Gaussian influences (unit peak, metres per metre)."""
    pitch = grid.diameter / (per_side - 1)
    centres = (np.arange(per_side) - (per_side - 1) / 2) * pitch
    sigma = pitch / np.sqrt(-2 * np.log(coupling))
    return np.stack([np.exp(-((grid.x - cx) ** 2 + (grid.y - cy) ** 2) / (2 * sigma**2))
                     for cy in centres for cx in centres])


def test_actuator_projection_fits_through_influence_functions(bench):
    influences = gaussian_influence_functions(bench.grid)
    projection = rtfa.ActuatorProjection(influences, bench.pupil, regularisation=1e-6)
    truth = np.random.default_rng(2).normal(size=projection.n_actuators) * 1e-8
    opd = projection.surface(truth)
    inside = bench.pupil > 0.5
    np.testing.assert_allclose(projection.surface(projection.fit(opd))[inside], opd[inside], atol=1e-3 * np.abs(opd).max())
    integ = rtfa.Integrator(WAVELENGTH, gain=1.0, projection=projection)
    command = integ.update(phase_from_opd(opd, WAVELENGTH))
    assert command.shape == (144,)
    residual = opd - projection.surface(command)
    assert residual[inside].std() < 1e-2 * opd[inside].std()
    with pytest.raises(ValueError, match="influence_functions must have shape"):
        rtfa.ActuatorProjection(influences[:, :32], bench.pupil)
