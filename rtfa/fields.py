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
        n_modes = len(modes)
        self._phase = np.empty((n, n), np.finfo(dtype).dtype)
        carrier = np.empty((n, n), dtype)  # exp(i phi_r), (x, y) order
        stack = np.empty((n, n_fields, n), dtype)
        half = np.empty((cols, n_fields * n), dtype)
        focal = np.empty((cols * n_fields, rows), dtype)
        coeffs = np.empty(n_fields * n_modes, dtype)
        leak = np.empty((n_fields, rows, cols), dtype)
        self._fields = np.empty((n_fields, rows * cols), dtype)
        # Every view compute() uses, made once (a view costs as much as a small ufunc call).
        self._carrier_parts = (carrier.real, carrier.imag)
        self._carrier_rows, self._carrier_flat = carrier[:, np.newaxis, :], carrier.reshape(-1)
        self._stack, self._stack_2d = stack, stack.reshape(n, n_fields * n)
        self._half, self._half_2d = half, half.reshape(cols * n_fields, n)
        self._focal, self._focal_fields = focal, focal.reshape(cols, n_fields, rows).transpose(1, 2, 0)
        self._coeffs, self._leak, self._fields_3d = coeffs, leak, self._fields.reshape(n_fields, rows, cols)
        self._field_shape = (n_fields, rows, cols)
        if n_modes == 1:  # order 2 (piston only): the leak is an outer product, no BLAS call
            self._leak_product = np.multiply
            self._leak_operands = (coeffs.reshape(n_fields, 1, 1), self._mode_images.reshape(1, rows, cols))
            self._leak_out = leak
        else:
            self._leak_product = np.matmul
            self._leak_operands = (coeffs.reshape(n_fields, n_modes), self._mode_images)
            self._leak_out = leak.reshape(n_fields, rows * cols)

    def compute(self, phase: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Fields (F, n_pixels) in sqrt(photons) for one AO residual phase map (N, N) in rad.

        Pixels are the search region's, row-major. Written into ``out`` (C-contiguous, the
        model's field dtype) if given, else into an internal buffer that the next call overwrites.
        """
        theta = self._phase
        np.copyto(theta, phase.T, casting="same_kind")
        np.cos(theta, out=self._carrier_parts[0])
        np.sin(theta, out=self._carrier_parts[1])
        np.multiply(self._modulators, self._carrier_rows, out=self._stack)
        np.matmul(self._cols_matrix_t, self._stack_2d, out=self._half)  # (cols, F N_y)
        np.matmul(self._half_2d, self._rows_matrix_t, out=self._focal)  # (cols F, rows)
        np.matmul(self._mode_weights, self._carrier_flat, out=self._coeffs)
        self._leak_product(*self._leak_operands, out=self._leak_out)
        if out is None:
            np.subtract(self._focal_fields, self._leak, out=self._fields_3d)
            return self._fields
        if out.shape != self._fields.shape or out.dtype != self._fields.dtype or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous {self._fields.dtype} array of shape {self._fields.shape}, "
                             f"got {out.dtype} {out.shape}")
        np.subtract(self._focal_fields, self._leak, out=out.reshape(self._field_shape))
        return out
