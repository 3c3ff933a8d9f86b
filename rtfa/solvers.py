"""Solvers of the accumulated regression: PL (per pixel), AL (pixel average) and joint.

All three start from the per-pixel augmented normal matrices ``M_p = [H_p, y_p]^T [H_p, y_p]``
(double-precision ``W^T W`` products over blocks of pixels, the rows formed from the stored
fields; real in both forms: the complex form is solved in its real parameterisation, see
``rtfa.regression``), after scaling every column of H to unit rms over the whole batch (equilibration; the
joint normal matrix is the sum over pixels of the planet-eliminated M_p).

- PL: each pixel alone, minimum-norm least squares (paper Sec. 2). Computed as the ridge limit
  ``(G + eps * mean(diag G) I)^-1 H^H y`` with eps = 1e-10 on the equilibrated columns, which is
  the minimum-norm solution up to a relative 1e-10 and stays defined when T < n_unknowns.
- AL: the mean over the region's pixels of the PL solutions (paper Sec. 2).
- joint: one common a (and products) for all pixels, with one u^2 per pixel eliminated by the
  Schur complement, so the system solved is only n_unknowns - 1 wide.
- weighting: iteratively reweighted least squares for photon noise (Var y = E[I] photons): an
  unweighted solve gives I_model = A + h.x, then every row is weighted by 1 / max(I_model,
  I_observed / 2, 1) and solved again. The floor at half the observed counts keeps a row the
  model predicts near or below zero (its truncation error can exceed the signal) from taking a
  weight ~ its true intensity times that of the others: at high flux such a few dozen rows
  carried nearly all the weight and the weighted estimate was worse than the plain one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import get_lapack_funcs

from rtfa.regression import RegressionForm

METHODS = ("PL", "AL", "joint")
RIDGE = 1e-10
ROW_BLOCK_BYTES = 1 << 20
"""Size of the block of rows (a few pixels, all frames) the normal-matrix builder forms at a time."""


@dataclass(frozen=True)
class EstimateResult:
    """One solve of the accumulated frames.

    Attributes
    ----------
    coefficients : (K,) estimated phase coefficients Re(a), rad per unit basis mode.
    phase : (N, N) estimated NCPA phase sum_k coefficients_k psi_k, rad.
    complex_coefficients : (K,) complex a (form="complex"; Im(a) = -log-amplitude), else None.
    log_amplitude : (N, N) estimated log-amplitude -sum_k Im(a_k) psi_k (complex form), else None.
    planet_flux : common planet/star contrast u^2 (the i_p column is computed with the star's
        photometry), or None without a planet column. AL and joint combine the per-pixel values
        weighted by sum_t i_p^2 (their information); PL reports its pixel's.
    planet_photons : planet_flux times the model's star photons per frame, or None.
    planet_flux_per_pixel : (S, S) per-pixel u^2 over the search box, or None.
    pixel_coefficients : (S*S, K) per-pixel Re(a) for PL/AL, else None.
    condition_number : cond of the equilibrated system solved (joint: exact, of the Schur-reduced
        system; AL: max over pixels of the Cholesky-diagonal estimate, a lower bound; PL: its
        pixel's).
    residual_rms : rms of y - H x over all rows (PL: its pixel's), photons per pixel per frame
        (unweighted).
    consistency : ``product_mismatch`` |x_products - a_k* a_l| / |x_products|, the quadratic
        block against the linear estimate (relative; None without products). The complex form's
        x_a* = conj(x_a), real u^2 and real x_kk hold exactly: it is solved in its real
        parameterisation (``rtfa.regression``).
    underdetermined : True when some solved system had fewer equations than unknowns
        (PL/AL at T < n_unknowns): the estimate is then the minimum-norm one.
    """

    coefficients: np.ndarray
    phase: np.ndarray
    method: str
    form: str
    frames: int
    condition_number: float
    residual_rms: float
    consistency: dict = field(default_factory=dict)
    complex_coefficients: np.ndarray | None = None
    log_amplitude: np.ndarray | None = None
    planet_flux: float | None = None
    planet_photons: float | None = None
    planet_flux_per_pixel: np.ndarray | None = None
    pixel_coefficients: np.ndarray | None = None
    underdetermined: bool = False
    unknowns: np.ndarray | None = None
    """The full solved x (complex for form='complex'); per pixel (S*S, n) for PL. With an
    operating point a_0 its linear block is the increment a - a_0 (coefficients are a_0 + it)."""


def _row_blocks(form: RegressionForm, fields: np.ndarray, extra: int = 0):
    """(start, stop, block) over blocks of pixels of ``fields`` (P, T, F), any view:
    ``block`` (n_unknowns + extra, B, T) float64, C-contiguous, holds the pixels' real rows h_r
    (``RegressionForm.real_rows``) in its first n_unknowns planes (the caller fills the rest). B is chosen so that a
    block is about ``ROW_BLOCK_BYTES`` (in cache); the buffers are reused."""
    n_pix, frames, n_fields = fields.shape
    planes = form.n_unknowns + extra
    per_pixel = planes * frames * 8
    size = int(np.clip(ROW_BLOCK_BYTES // max(per_pixel, 1), 1, n_pix))
    gathered = np.empty(n_fields * size * frames, np.complex128)
    work = np.empty(planes * size * frames)
    for start in range(0, n_pix, size):
        stop = min(start + size, n_pix)
        count = (stop - start) * frames
        block = work[: planes * count].reshape(planes, stop - start, frames)
        source = gathered[: n_fields * count].reshape(n_fields, stop - start, frames)
        np.copyto(source, fields[start:stop].transpose(2, 0, 1))
        form.real_rows(source, out=block[: form.n_unknowns])
        yield start, stop, block


def normal_matrices(form: RegressionForm, fields: np.ndarray, y: np.ndarray, root_weights: np.ndarray | None = None,
                    out: np.ndarray | None = None, accumulate: bool = False) -> np.ndarray:
    """Per-pixel augmented normal matrices M_p = W_p^T W_p, W_p = [H_p, y_p] (real rows, rows
    weighted by ``root_weights`` (P, T) if given), (P, U+1, U+1) float64, photons^2.

    The rows H_p are formed here from the stored fields (P, T, F) (any view: the accumulator's
    is pixel-last in memory), a block of pixels at a time into one (U+1, B, T) work array (in
    cache), and multiplied by one batched ``W^T W`` (numpy runs SYRK for an array times its
    own transpose, and releases the GIL: a solve in a background thread does not hold up
    ``add``). They are written into ``out`` if given (a new array otherwise); with
    ``accumulate`` they are ADDED to it (the accumulator's cache of the frames already reduced).
    """
    n_pix, frames, _ = fields.shape
    u = form.n_unknowns
    if out is None:
        out = np.empty((n_pix, u + 1, u + 1))
    if frames == 0:
        if not accumulate:
            out[...] = 0
        return out
    for start, stop, block in _row_blocks(form, fields, extra=1):
        block[u] = y[start:stop]
        if root_weights is not None:
            block *= root_weights[start:stop]
        product = np.matmul(block.transpose(1, 0, 2), block.transpose(1, 2, 0),
                            out=None if accumulate else out[start:stop])
        if accumulate:
            out[start:stop] += product
    return out


def _predicted(form: RegressionForm, fields: np.ndarray, x_pix: np.ndarray) -> np.ndarray:
    """h_r . x_r (P, T), photons: the model intensity minus A, for per-pixel real-parameterisation
    unknowns (P, U)."""
    n_pix, frames, _ = fields.shape
    out = np.empty((n_pix, frames))
    for start, stop, block in _row_blocks(form, fields):
        out[start:stop] = np.einsum("ubt,bu->bt", block, x_pix[start:stop])
    return out


def _ridge_solve(gram: np.ndarray, rhs: np.ndarray, scale: np.ndarray):
    """Solve the equilibrated (D G D + ridge) z = D rhs, D = diag(1 / scale), for a stack
    (P, U, U) by Cholesky (LAPACK posv, one call per system, in place in one Fortran-ordered
    buffer); returns x = D z (P, U) in the units of ``gram`` and per-system cond estimates of the
    equilibrated H (Cholesky-diagonal ratio)."""
    n_sys, u, _ = gram.shape
    inverse = 1.0 / scale
    outer = np.outer(inverse, inverse)
    level = np.einsum("pii,i->p", gram, inverse * inverse) / u
    ridge = RIDGE * np.where(level > 0, level, 1.0)
    posv = get_lapack_funcs("posv", (gram,))
    work = np.empty((u, u), order="F")
    diagonal = work.reshape(-1, order="F")[:: u + 1]
    x = np.empty((n_sys, u))
    cond = np.empty(n_sys)
    for p in range(n_sys):
        np.multiply(gram[p], outer, out=work)
        diagonal += ridge[p]
        factor, x[p], info = posv(work, rhs[p] * inverse, lower=0, overwrite_a=1, overwrite_b=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"normal matrix of system {p} is not positive definite (posv info {info})")
        diag = np.diagonal(factor)
        cond[p] = diag.max() / diag.min()
    return x * inverse, cond


def _residual_ms(aug_gram: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Sum of squared residuals ||y - H x||^2 per pixel from augmented normal matrices."""
    u = aug_gram.shape[-1] - 1
    g, r, yy = aug_gram[..., :u, :u], aug_gram[..., :u, u], aug_gram[..., u, u]
    quad = np.sum(x * (g @ x[..., None])[..., 0], axis=-1)
    return np.maximum(yy - 2 * np.sum(x * r, axis=-1) + quad, 0.0)


def _solve_joint(normals: np.ndarray, planet: bool, scale: np.ndarray):
    """Common x with one u^2 per pixel eliminated: each pixel's augmented normal matrix is
    Schur-reduced on its planet column (the same as projecting that column out of its rows and
    y), the reduced matrices are summed over pixels, and ONE system n_unknowns - 1 wide is solved
    (equilibrated by ``scale``, the columns' rms). ``planet``: x has a planet column, which
    ``RegressionForm`` puts first (column 0).

    Returns (x per pixel (P, U) in physical units, cond, sum of squared residuals).
    """
    n_pix, size, _ = normals.shape
    common = scale[1:] if planet else scale
    if not planet:
        normal = normals.sum(axis=0)
    else:
        column = normals[:, 1:, 0]  # (P, Uc + 1): <w_j, p> for the common columns and y
        pp = normals[:, 0, 0]
        proj = column / np.where(pp > 0, pp, np.inf)[:, None]  # <p, w_j> / <p, p>
        # sum_p (M_p - <w, p><p, w> / <p, p>) on the common block: one (Uc+1, P) @ (P, Uc+1) GEMM.
        normal = normals[:, 1:, 1:].sum(axis=0) - column.T @ proj
    gram, rhs = normal[:-1, :-1], normal[:-1, -1]
    inverse = 1.0 / common
    eig = np.linalg.eigvalsh(gram * np.outer(inverse, inverse))
    x_common = _ridge_solve(gram[None], rhs[None], common)[0][0]
    cond = float(np.sqrt(max(eig[-1], 0.0) / eig[0])) if eig[0] > 0 else float("inf")
    x = np.zeros((n_pix, size - 1))
    if not planet:
        x[:] = x_common
    else:
        x[:, 1:] = x_common
        x[:, 0] = proj[:, -1] - proj[:, :-1] @ x_common
    ssr = _residual_ms(normal, x_common).sum()
    return x, cond, ssr


def _consistency(form: RegressionForm, x: np.ndarray) -> dict:
    """Relative consistency checks of one solved x (see EstimateResult.consistency)."""
    if not form.quadratic:
        return {"product_mismatch": None}
    a = x[form.linear_columns]
    prod = x[form.product_columns]
    expected = np.conj(a[form.products[:, 0]]) * a[form.products[:, 1]]
    mismatch = np.linalg.norm(prod - expected) / max(np.linalg.norm(prod), np.finfo(float).tiny)
    return {"product_mismatch": float(mismatch)}


def solve_fields(form: RegressionForm, fields: np.ndarray, y: np.ndarray, model_intensity: np.ndarray,
                 method: str, weighting: bool = False, pixel: int | None = None, normals: np.ndarray | None = None):
    """Solve the regression of stored fields (P, T, F), y (P, T) and A (P, T) by ``method``.

    ``normals``: the unweighted :func:`normal_matrices` of exactly these fields and y, if already
    built (the accumulator's incremental cache); built here otherwise. With ``weighting`` the
    reweighted pass is always rebuilt from the fields (its weights depend on the first solve).

    Returns (x, x_per_pixel, cond, residual_rms, underdetermined): x the reported (U,) unknowns
    in physical units, x_per_pixel (P, U), both in the paper's layout (complex for the complex
    form, solved in its real parameterisation and mapped back by ``RegressionForm.from_real``).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    n_pix, frames, _ = fields.shape
    n_unk = form.n_unknowns
    if normals is None:
        normals = normal_matrices(form, fields, y)
    # Equilibration: every column of H to unit rms over the batch, sum_p diag(G_p) = sum |h|^2.
    power = np.einsum("pii->i", normals[:, :n_unk, :n_unk])
    first, second = form.real_pairs.T  # a complex pair's two real columns share their scale
    power[first] = power[second] = 0.5 * (power[first] + power[second])
    scale = np.sqrt(power / (n_pix * frames))
    scale = np.where(scale > 0, scale, 1.0)

    def run(aug):
        """(x per pixel, cond, sum of squared residuals): per pixel (P,) for PL/AL."""
        if method == "joint":
            return _solve_joint(aug, form.planet, scale)
        x, cond = _ridge_solve(aug[:, :n_unk, :n_unk], aug[:, :n_unk, n_unk], scale)
        return x, cond, _residual_ms(aug, x)

    x_pix, cond, ssr = run(normals)
    if weighting:
        y = y.astype(np.float64)
        predicted = model_intensity + _predicted(form, fields, x_pix)
        variance = np.maximum(np.maximum(predicted, 0.5 * (model_intensity + y)), 1.0)
        x_pix, cond, _ = run(normal_matrices(form, fields, y, np.sqrt(1.0 / variance)))
        ssr = np.sum((y - _predicted(form, fields, x_pix)) ** 2, axis=-1)
    x_pix = form.from_real(x_pix)
    if method == "PL":          # one pixel alone: its unknowns, planet, residual and cond
        chosen = n_pix // 2 if pixel is None else pixel
        x, cond, residual = x_pix[chosen], float(cond[chosen]), np.sqrt(ssr[chosen] / frames)
    else:
        x = x_pix.mean(axis=0)
        cond, residual = float(np.max(cond)), np.sqrt(np.sum(ssr) / (n_pix * frames))
        if form.planet:
            info = normals[:, form.planet_column, form.planet_column]  # sum_t |i_p|^2 per pixel
            x[form.planet_column] = np.sum(info * x_pix[:, form.planet_column]) / np.sum(info)
    residual = float(residual)
    underdetermined = method != "joint" and frames < n_unk
    return x, x_pix, cond, residual, underdetermined
