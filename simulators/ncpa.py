"""The quasi-static non-common-path aberration: a fixed phase in the science path only."""

from __future__ import annotations

import numpy as np

from rtfa.optics import PupilGrid, check_basis, fourier_mode, zernike
from simulators.config import NCPAConfig


class NCPA:
    """``phase = sum_k coefficients[k] * basis[k]`` in rad on the (N, N) pupil grid.

    Parameters
    ----------
    basis : (K, N, N) real modes, rad per unit coefficient (K may be 0).
    coefficients : (K,) rad.
    pupil_shape : (N, N) the basis must match.
    """

    def __init__(self, basis: np.ndarray, coefficients, pupil_shape: tuple[int, int]):
        coefficients = np.asarray(coefficients, dtype=np.float64).reshape(-1)
        if len(coefficients) == 0:
            self.basis = np.zeros((0, *pupil_shape))
        else:
            self.basis = check_basis(basis, pupil_shape, "NCPA basis")
        if len(coefficients) != len(self.basis) or not np.all(np.isfinite(coefficients)):
            raise ValueError(f"NCPA coefficients must be {len(self.basis)} finite values (one per basis mode), "
                             f"got {coefficients!r}")
        self.coefficients = coefficients
        self.phase = np.tensordot(coefficients, self.basis, axes=1) if len(coefficients) else np.zeros(pupil_shape)
        """(N, N) NCPA phase in rad."""

    @classmethod
    def from_config(cls, config: NCPAConfig, grid: PupilGrid) -> "NCPA":
        """Zernike then Fourier modes of ``config``; ``coefficients`` include ``config.scale``."""
        modes = [zernike(grid, j) for j, _ in config.zernike]
        modes += [fourier_mode(grid, fx, fy, kind) for fx, fy, kind, _ in config.fourier]
        values = [c for _, c in config.zernike] + [c for *_, c in config.fourier]
        basis = np.stack(modes) if modes else np.zeros((0, *grid.shape))
        return cls(basis, config.scale * np.asarray(values, dtype=np.float64), grid.shape)
