"""Per-frame coronagraphic fields on the search region: the hot path of the estimator.

For a measured AO residual phase phi_r, :class:`FieldStack` returns the focal fields

    E_f(rho) = Cc{ amplitude * P * m_f * exp(i phi_r) }(rho),   f = 0..F-1

for a fixed stack of pupil modulators m_f (1 for E_0, the search modes psi_k for E_k, a tilt for
the planet, psi_k psi_l for the second-order fields). ``Cc{g} = mft(g) - mft(Q) <Q, g>`` is linear
in g, so the whole stack costs two matrix products and one small matrix-vector product per frame,
with every matrix precomputed and every buffer preallocated.
"""

from __future__ import annotations

import numpy as np

from rtfa.model import InstrumentModel


class FieldStack:
    """Focal fields of a fixed stack of pupil modulators, modulated frame by frame by exp(i phi_r).

    Parameters
    ----------
    model : the instrument model (pupil, flux calibration, search region, precision).
    modulators : (F, N, N) real or complex pupil maps m_f (dimensionless; rad per unit
        coefficient for the search modes).

    Notes
    -----
    Buffers are reused: the array returned by :meth:`compute` is overwritten by the next call.
    Not thread-safe; one FieldStack per thread.
    """

    def __init__(self, model: InstrumentModel, modulators: np.ndarray):
        modulators = np.asarray(modulators)
        n = model.n_pupil
        if modulators.ndim != 3 or modulators.shape[1:] != (n, n):
            raise ValueError(f"modulators must have shape (F, {n}, {n}), got {modulators.shape}")
        dtype = model.field_dtype
        imager = model.imager
        rows, cols = imager.mft.shape
        n_fields = modulators.shape[0]
        self.model, self.n_fields = model, n_fields
        weighted = model.amplitude * model.pupil * modulators  # (F, N_y, N_x)
        # Pupil-transposed layout (N_x, F, N_y): the first transform (over x) is then ONE wide GEMM
        # (S, N_x) @ (N_x, F * N_y), the orientation BLAS runs fastest for a 13-pixel region.
        self._modulators = np.ascontiguousarray(weighted.transpose(2, 0, 1)).astype(dtype)
        # <Q_m, g_f> = sum_r Q_m(r) weighted_f(r) exp(i phi_r(r)): one (F*M, N^2) @ (N^2,) product,
        # the pupil flattened in the same (x, y) order as the carrier.
        modes = imager.coronagraph.modes  # (M, N_y, N_x) real orthonormal
        products = modes[np.newaxis] * weighted[:, np.newaxis]  # (F, M, N_y, N_x)
        self._mode_weights = products.transpose(0, 1, 3, 2).reshape(-1, n * n).astype(dtype)
        self._mode_images = imager.mode_images.reshape(len(modes), rows * cols).astype(dtype)
        self._rows_matrix_t = np.ascontiguousarray(imager.mft.rows_matrix.T).astype(dtype)  # (N_y, rows)
        self._cols_matrix_t = np.ascontiguousarray(imager.mft.cols_matrix.T).astype(dtype)  # (cols, N_x)
        self._n_modes = len(modes)
        self._phase = np.empty((n, n), np.finfo(dtype).dtype)
        self._carrier = np.empty((n, n), dtype)  # exp(i phi_r), (x, y) order
        self._stack = np.empty((n, n_fields, n), dtype)
        self._half = np.empty((cols, n_fields * n), dtype)
        self._focal = np.empty((cols * n_fields, rows), dtype)
        self._coeffs = np.empty(n_fields * self._n_modes, dtype)
        self._leak = np.empty((n_fields, rows * cols), dtype)
        self._fields = np.empty((n_fields, rows * cols), dtype)

    def compute(self, phase: np.ndarray) -> np.ndarray:
        """Fields (F, n_pixels) in sqrt(photons) for one AO residual phase map (N, N) in rad.

        Pixels are the search region's, row-major. The returned array is an internal buffer.
        """
        rows, cols = self.model.imager.mft.shape
        n, f = self.model.n_pupil, self.n_fields
        carrier, theta = self._carrier, self._phase
        np.copyto(theta, phase.T, casting="same_kind")
        np.cos(theta, out=carrier.real)
        np.sin(theta, out=carrier.imag)
        np.multiply(self._modulators, carrier[:, np.newaxis, :], out=self._stack)
        np.matmul(self._cols_matrix_t, self._stack.reshape(n, f * n), out=self._half)  # (cols, F N_y)
        np.matmul(self._half.reshape(cols * f, n), self._rows_matrix_t, out=self._focal)  # (cols F, rows)
        np.matmul(self._mode_weights, carrier.reshape(-1), out=self._coeffs)
        coeffs = self._coeffs.reshape(f, self._n_modes)
        if self._n_modes == 1:  # order 2 (piston only): an outer product, no BLAS call
            np.multiply(coeffs, self._mode_images, out=self._leak)
        else:
            np.matmul(coeffs, self._mode_images, out=self._leak)
        np.copyto(self._fields.reshape(f, rows, cols), self._focal.reshape(cols, f, rows).transpose(1, 2, 0))
        np.subtract(self._fields, self._leak, out=self._fields)
        return self._fields
