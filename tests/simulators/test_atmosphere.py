"""The turbulence: von Karman statistics, frozen flow that never repeats, reproducible draws."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j0

from rtfa.optics import PupilGrid
from simulators.atmosphere import Atmosphere, von_karman_structure_function
from simulators.config import AtmosphereConfig, LayerConfig

GRID = PupilGrid(64, 8.0)
WAVELENGTH = 1.6e-6


def test_theory_matches_kolmogorov_and_the_spectrum():
    r0, outer = 0.3, 25.0
    # Kolmogorov for r << L0 (the outer-scale correction goes as (r/L0)^(1/3)).
    assert von_karman_structure_function(0.01, r0, 1e6) == pytest.approx(6.88 * (0.01 / r0) ** (5 / 3), rel=5e-3)

    def from_spectrum(r):  # D(r) = 2 int (1 - J0(2 pi f r)) Phi(f) 2 pi f df
        def psd(f):
            return 0.023 * r0 ** (-5 / 3) * (f**2 + outer**-2) ** (-11 / 6)
        def integrand(u):  # over u = ln f
            f = np.exp(u)
            return (1 - j0(2 * np.pi * f * r)) * psd(f) * 2 * np.pi * f * f
        return 2 * quad(integrand, np.log(1e-5), np.log(1e3), limit=400)[0]
    for r in (0.1, 1.0, 4.0):
        assert von_karman_structure_function(r, r0, outer) == pytest.approx(from_spectrum(r), rel=0.01)


def test_structure_function_of_a_run_matches_von_karman():
    config = AtmosphereConfig()
    atm = Atmosphere(config, GRID, WAVELENGTH, margin=0, seed=11)
    separations = np.array([4, 8, 16, 32])
    total = np.zeros(len(separations))
    frames = 120
    for _ in range(frames):
        atm.advance(200)
        phase = atm.step().astype(np.float64)
        total += [0.5 * (np.mean((phase[:, s:] - phase[:, :-s]) ** 2) + np.mean((phase[s:] - phase[:-s]) ** 2))
                  for s in separations]
    measured = total / frames
    theory = von_karman_structure_function(separations * GRID.dx, atm.r0, config.outer_scale)
    np.testing.assert_allclose(measured, theory, rtol=0.10)


def test_frozen_flow_moves_the_screen_downwind():
    config = AtmosphereConfig(layers=(LayerConfig(0.0, 12.5, 0.0, 1.0),))  # 0.1 sample per step along +x
    atm = Atmosphere(config, GRID, WAVELENGTH, seed=3)
    before = atm.step().copy()
    for _ in range(10):
        after = atm.step()
    np.testing.assert_allclose(after[:, 1:], before[:, :-1], atol=1e-4)


def test_the_turbulence_never_repeats():
    # A periodic screen would come back after a crossing of the screen; extrusion draws new air.
    config = AtmosphereConfig(layers=(LayerConfig(0.0, 30.0, 30.0, 1.0),))
    atm = Atmosphere(config, GRID, WAVELENGTH, seed=4)
    first = atm.step().astype(np.float64).ravel()
    width = atm.patch_size + 1
    for crossings in range(1, 4):
        atm.advance(int(width * GRID.dx / 30.0 / config.time_step))  # one screen width downwind
        later = atm.step().astype(np.float64).ravel()
        assert abs(np.corrcoef(first - first.mean(), later - later.mean())[0, 1]) < 0.5


def test_same_seed_same_screens_and_different_seed_different():
    a, b, c = (Atmosphere(AtmosphereConfig(), GRID, WAVELENGTH, 8, seed) for seed in (1, 1, 2))
    for _ in range(30):
        pa, pb, pc = a.step(), b.step(), c.step()
    assert np.array_equal(pa, pb) and not np.allclose(pa, pc)
