"""The merit values of the paper's figures, each with its exact definition.

Phases are radians at the science wavelength over an (N, N) pupil; the pupil statistics use the
samples where the pupil amplitude is at least one half (the grey edge samples of
:func:`rtfa.optics.circular_aperture` below that are left out).
"""

from __future__ import annotations

import math

import numpy as np

CONVERGENCE_BAND = 2.0
"""A converged curve stays within this factor of its floor, above and below (variance units)."""
CONVERGENCE_TAIL = 1 / 3
"""The floor is the median over this final fraction of the checkpoints."""
REDUCTION_FACTOR = 100.0
"""99% of the NCPA variance removed: a closed loop has converged once its residual stays this
factor below the initial variance; an open-loop estimate, once its error stays this factor
below the NCPA's own variance."""


def pupil_mask(pupil: np.ndarray) -> np.ndarray:
    """Boolean (N, N) mask of the samples the pupil statistics use (amplitude >= 0.5)."""
    mask = np.asarray(pupil) >= 0.5
    if not mask.any():
        raise ValueError("pupil has no sample with amplitude >= 0.5")
    return mask


def pupil_variance(phase: np.ndarray, pupil: np.ndarray) -> float:
    """Variance of a phase map over the pupil (piston removed), rad^2."""
    return float(np.var(np.asarray(phase)[pupil_mask(pupil)]))


def peak_to_valley(phase: np.ndarray, pupil: np.ndarray) -> float:
    """Peak-to-valley of a phase map over the pupil, rad."""
    values = np.asarray(phase)[pupil_mask(pupil)]
    return float(values.max() - values.min())


def convergence_point(exposures, variance, band: float = CONVERGENCE_BAND, tail: float = CONVERGENCE_TAIL,
                      reference: float | None = None):
    """Exposures to convergence and the floor of one convergence curve (paper Sec. 2).

    The paper calls a curve converged "where the variance difference is minimized and stable".
    Made exact here:

    - the **floor** F is the median of the variance over the last ``ceil(tail * n)`` of the n
      checkpoints (at least 2): the value the curve has settled to;
    - the curve has **converged at** the first checkpoint from which every later checkpoint lies
      within a factor ``band`` of F (``F / band <= v <= F * band``).

    - with ``reference`` (the variance of the NCPA itself, i.e. of the zero estimate), a floor
      not below ``reference / band`` is no convergence: the estimate has not learnt the NCPA.

    Returns ``(exposures_to_convergence, floor)``; the first is None when even the last
    checkpoint lies outside the band (the curve is still moving at the end of the run) or the
    floor is not below ``reference / band``.

    Parameters
    ----------
    exposures : (n,) increasing exposure counts of the checkpoints.
    variance : (n,) variance of (true - estimated) NCPA at each checkpoint, rad^2.
    """
    exposures, variance = np.asarray(exposures, float), np.asarray(variance, float)
    if exposures.ndim != 1 or exposures.shape != variance.shape or len(exposures) < 3:
        raise ValueError(f"exposures and variance must be 1-D of the same length >= 3, got shapes "
                         f"{exposures.shape} and {variance.shape}")
    if not np.all(np.diff(exposures) > 0):
        raise ValueError("exposures must be strictly increasing")
    if not band > 1:
        raise ValueError(f"band must be a factor > 1, got {band!r}")
    if not 0 < tail <= 1:
        raise ValueError(f"tail must be a fraction in (0, 1], got {tail!r}")
    if not np.all(np.isfinite(variance)) or np.any(variance <= 0):
        # A non-finite or zero variance cannot be compared in ratio; report "not converged".
        finite = variance[np.isfinite(variance)]
        return None, float(np.median(finite)) if finite.size else float("nan")
    n_tail = max(2, math.ceil(tail * len(variance)))
    floor = float(np.median(variance[-n_tail:]))
    if reference is not None and floor >= reference / band:
        return None, floor
    return _settled_from(exposures, (variance >= floor / band) & (variance <= floor * band)), floor


def _settled_from(exposures, ok):
    """The exposures of the first checkpoint from which ``ok`` holds to the end of the run; None
    when it does not hold at the last checkpoint."""
    if not ok[-1]:
        return None
    failed = np.flatnonzero(~ok)
    return float(exposures[0 if failed.size == 0 else failed[-1] + 1])


def reduction_point(exposures, variance, initial: float, reduction: float = REDUCTION_FACTOR):
    """The first checkpoint from which the variance stays at or below ``initial / reduction``
    (rad^2) to the end of the run; None when the last checkpoint is above it.

    For a closed loop (``initial``: the NCPA variance before the first update) this is its
    convergence. With gain g an exact estimate leaves (1 - g)^2 of the variance per update (0.04 at g = 0.8),
    so the default 100 (99% of the NCPA variance removed) takes an ideal loop two updates; a
    loop whose floor or fluctuations reach above the threshold converges later or never. For an
    open-loop estimate (``initial``: the true NCPA's variance, that of the zero estimate) it is
    the exposures needed to remove 99% of the NCPA, less sensitive to a curve's late wander
    than :func:`convergence_point`.
    """
    exposures, variance = np.asarray(exposures, float), np.asarray(variance, float)
    if exposures.ndim != 1 or exposures.shape != variance.shape or len(exposures) < 1:
        raise ValueError(f"exposures and variance must be 1-D of the same non-zero length, got shapes "
                         f"{exposures.shape} and {variance.shape}")
    if not (math.isfinite(initial) and initial > 0 and math.isfinite(reduction) and reduction > 1):
        raise ValueError(f"initial must be a variance > 0 and reduction a factor > 1, got {initial!r}, {reduction!r}")
    return _settled_from(exposures, np.isfinite(variance) & (variance <= initial / reduction))


def scale_factor(estimated, true) -> float:
    """Least-squares factor s in estimated ~= s * true (1 for an unbiased estimate)."""
    estimated, true = np.asarray(estimated, float), np.asarray(true, float)
    norm = float(true @ true)
    if norm == 0:
        raise ValueError("true coefficients are all zero: no scale factor is defined")
    return float(estimated @ true) / norm


def ratio_correlation(estimated, true) -> float:
    """Uncentred correlation (cosine similarity) of two coefficient vectors.

    1 when the estimate is proportional to the truth (the relative values are right whatever
    the overall scale), 0 when they are orthogonal.
    """
    estimated, true = np.asarray(estimated, float), np.asarray(true, float)
    norms = float(np.linalg.norm(estimated) * np.linalg.norm(true))
    if norms == 0:
        raise ValueError("a coefficient vector is all zero: no correlation is defined")
    return float(estimated @ true) / norms
