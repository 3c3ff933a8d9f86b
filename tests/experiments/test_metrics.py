"""The merit values: pupil statistics, the convergence rule, scale factor and ratio correlation."""

import numpy as np
import pytest

from experiments import metrics
from rtfa.optics import PupilGrid, circular_aperture, zernike


@pytest.fixture(scope="module")
def pupil():
    return circular_aperture(PupilGrid(64, 8.0))


def test_pupil_variance_of_a_unit_rms_zernike_is_its_coefficient_squared(pupil):
    grid = PupilGrid(64, 8.0)
    phase = 0.07 * zernike(grid, 7) + 1.3  # piston must not count
    assert metrics.pupil_variance(phase, pupil) == pytest.approx(0.07**2, rel=0.02)
    # Noll 43-46 (n = 8, 9) are unit rms to within their discretisation on 64 samples (~3-5%).
    assert metrics.pupil_variance(zernike(grid, 44), pupil) == pytest.approx(1.0, rel=0.05)


def test_peak_to_valley_of_tilt_across_the_pupil(pupil):
    grid = PupilGrid(64, 8.0)
    phase = 0.1 * grid.x  # rad per metre
    mask = pupil >= 0.5
    assert metrics.peak_to_valley(phase, pupil) == pytest.approx(0.1 * (grid.x[mask].max() - grid.x[mask].min()))


def test_convergence_of_an_exponential_decay_onto_a_floor():
    exposures = np.arange(25, 1001, 25)
    floor = 1e-4
    variance = floor + 1e-1 * np.exp(-exposures / 50.0)
    point, found = metrics.convergence_point(exposures, variance)
    assert found == pytest.approx(floor, rel=1e-3)
    # exp(-t/50) * 1e-1 <= floor (factor 2 band) first at t >= 50 ln(1000) = 345.4
    assert point == 350


def test_a_curve_still_falling_at_the_end_has_not_converged():
    exposures = np.arange(25, 501, 25)
    variance = np.exp(-exposures / 20.0)
    point, _ = metrics.convergence_point(exposures, variance)
    assert point is None


def test_a_late_excursion_delays_convergence():
    exposures = np.arange(25, 1001, 25)
    variance = np.full(exposures.shape, 1e-3)
    variance[:4] = 1.0
    assert metrics.convergence_point(exposures, variance)[0] == 125
    variance[20] = 1e-1  # an unstable estimate at 525 exposures
    assert metrics.convergence_point(exposures, variance)[0] == 550


def test_convergence_rule_rejects_bad_curves():
    with pytest.raises(ValueError, match="same length"):
        metrics.convergence_point([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="increasing"):
        metrics.convergence_point([1, 3, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="band"):
        metrics.convergence_point([1, 2, 3], [1, 2, 3], band=1.0)


def test_scale_factor_and_ratio_correlation():
    true = np.array([0.04, -0.03, 0.035, -0.03, 0.0])
    assert metrics.scale_factor(0.3 * true, true) == pytest.approx(0.3)
    assert metrics.ratio_correlation(0.3 * true, true) == pytest.approx(1.0)
    assert metrics.ratio_correlation(np.array([0, 0, 0, 0, 1.0]), true) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="all zero"):
        metrics.scale_factor(true, np.zeros(5))


def test_a_curve_that_never_learns_the_ncpa_has_not_converged():
    exposures = np.arange(25, 501, 25)
    flat = np.full(exposures.shape, 45.0)  # stays at the NCPA's own variance (46 rad^2)
    assert metrics.convergence_point(exposures, flat)[0] == 25  # stable, but ...
    point, floor = metrics.convergence_point(exposures, flat, reference=46.0)
    assert point is None and floor == 45.0  # ... no better than the zero estimate
    learnt = 46.0 * np.exp(-exposures / 25.0) + 1e-3
    assert metrics.convergence_point(exposures, learnt, reference=46.0)[0] is not None


def test_loop_convergence_of_an_ideal_and_a_floored_loop():
    exposures = np.arange(150, 16 * 150 + 1, 150)
    ideal = 1e-2 * 0.04 ** np.arange(1, 17)  # gain 0.8, exact estimates: (1 - g)^2 per update
    assert metrics.reduction_point(exposures, ideal, 1e-2) == 300  # 4e-4 > 1e-4, then below
    floored = np.maximum(ideal, 2e-4)  # an additive bias sets a floor above initial / 100
    assert metrics.reduction_point(exposures, floored, 1e-2) is None
    assert metrics.reduction_point(exposures, floored, 1e-2, reduction=10) == 150
    excursion = ideal.copy()
    excursion[9] = 5e-4  # an unstable update delays convergence past it
    assert metrics.reduction_point(exposures, excursion, 1e-2) == 11 * 150
    with pytest.raises(ValueError, match="reduction"):
        metrics.reduction_point(exposures, ideal, 1e-2, reduction=1.0)
