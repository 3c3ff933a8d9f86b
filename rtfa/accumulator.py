"""Frame-by-frame accumulation of the Frazin regression, and its solve.

Thread-safety contract
----------------------
``add``, ``reset`` and ``snapshot`` mutate or read the accumulator's buffers and must be called
from one thread (or serialised by the caller); they hold no locks. ``snapshot()`` copies the
stored fields (3 MB at T = 150, K = 14: about a millisecond) into an independent
:class:`Snapshot` whose ``solve`` may run
in any other thread while ``add`` continues. ``Accumulator.solve`` gives the same result (to
rounding) without the copy, from the add thread: it keeps the per-pixel normal matrices of the
frames already reduced and adds only the new frames' (see :meth:`Accumulator.solve`).
"""

from __future__ import annotations

import numpy as np

from rtfa.fields import FieldStack
from rtfa.model import InstrumentModel
from rtfa.regression import RegressionForm
from rtfa.solvers import METHODS, EstimateResult, _consistency, normal_matrices, solve_fields


def _check_real_map(name: str, value, shape) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    if arr.dtype.kind not in "fiu":  # float, signed or unsigned integer
        raise TypeError(f"{name} must be a real numeric array (float or integer), got dtype {arr.dtype}")
    return arr


def _check_operating_point(value, n_modes: int, form: str) -> np.ndarray:
    """(K,) a_0: real rad, or complex for the complex form (Im a_0 = -log-amplitude)."""
    if value is None:
        return np.zeros(n_modes)
    arr = np.asarray(value)
    kinds = "fiuc" if form == "complex" else "fiu"   # the real-number test of _check_real_map
    if arr.shape != (n_modes,) or arr.dtype.kind not in kinds:
        what = "real or complex" if form == "complex" else "real"
        raise ValueError(f"operating_point must be ({n_modes},) {what} coefficients in rad (one per basis "
                         f"mode; complex only with form='complex'), got shape {arr.shape} dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("operating_point holds non-finite coefficients")
    return arr.astype(np.complex128 if arr.dtype.kind == "c" else np.float64)


class Snapshot:
    """An independent copy of accumulated frames, solvable in any thread.

    ``fields`` (P, T, F) sqrt(photons), ``y`` and ``model_intensity`` (P, T) photons are
    pixel-major views of frame-major copies (a plain memory copy, no transpose, at snapshot
    time: the add thread is not held up).
    """

    def __init__(self, model: InstrumentModel, basis: np.ndarray, form: RegressionForm, fields, y,
                 model_intensity, weighting: bool, rejected: int, operating_point: np.ndarray):
        self.model, self.basis, self.form = model, basis, form
        self.operating_point = operating_point
        self.fields, self.y, self.model_intensity = fields.transpose(2, 0, 1), y.T, model_intensity.T
        self.weighting, self.rejected = weighting, rejected

    @property
    def frames(self) -> int:
        return self.fields.shape[1]

    @property
    def rows(self) -> np.ndarray:
        """The regression rows h (P, T, n_unknowns) of the copied frames (formed on each call)."""
        return np.moveaxis(self.form.rows(np.moveaxis(self.fields, -1, 0)), 0, -1)

    def min_frames(self, method: str) -> int:
        """Fewest frames ``method`` needs."""
        return self.form.min_frames(method, self.model.n_pixels)

    def solve(self, method: str = "joint", pixel: int | None = None) -> EstimateResult:
        """Estimate the NCPA from the copied frames.

        Parameters
        ----------
        method : "PL" (one pixel alone; ``pixel`` is its row-major index in the search box,
            default the centre), "AL" (mean of all pixels' PL estimates) or "joint".
        """
        return _solve(self, self.fields, self.y, self.model_intensity, method, pixel)


def _solve(source, fields, y, model_intensity, method: str, pixel, normals=None) -> EstimateResult:
    """Checks, solve and result of pixel-major ``fields`` (P, T, F), ``y``, ``model_intensity``
    (P, T) for a Snapshot or Accumulator ``source``; ``normals``: their cached normal matrices."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    frames = fields.shape[1]
    need = source.min_frames(method)
    if frames < need:
        raise ValueError(f"solve(method={method!r}) needs at least {need} frames, got {frames}")
    model, form, point = source.model, source.form, source.operating_point
    n_pix = model.n_pixels
    if pixel is not None and not 0 <= int(pixel) < n_pix:
        raise ValueError(f"pixel must be in [0, {n_pix}), got {pixel!r}")
    x, x_pix, cond, residual, under = solve_fields(form, fields, y, model_intensity, method, source.weighting,
                                                   pixel, normals)
    a = x[form.linear_columns] + point
    coefficients = np.real(a).astype(np.float64)
    phase = np.tensordot(coefficients, source.basis, axes=1)
    complex_kw = {}
    if form.form == "complex":
        complex_kw = {"complex_coefficients": a.astype(np.complex128),
                      "log_amplitude": -np.tensordot(np.imag(a), source.basis, axes=1)}
    planet_kw = {}
    if form.planet:
        flux = float(np.real(x[form.planet_column]))
        size = model.region_size
        planet_kw = {"planet_flux": flux, "planet_photons": flux * model.star_photons,
                     "planet_flux_per_pixel": np.real(x_pix[:, form.planet_column]).reshape(size, size)}
    return EstimateResult(
        coefficients=coefficients,
        phase=phase,
        method=method,
        form=form.form,
        frames=frames,
        condition_number=cond,
        residual_rms=residual,
        consistency=_consistency(form, x),
        pixel_coefficients=None if method == "joint" else np.real(x_pix[:, form.linear_columns] + point),
        underdetermined=under,
        unknowns=x_pix if method == "PL" else x,
        **complex_kw,
        **planet_kw,
    )


class Accumulator:
    """Accumulates the Frazin regression y = I - A = h . x frame by frame (paper Eqs. 3-8).

    Parameters
    ----------
    model : the instrument model.
    basis : (K, N, N) search modes psi_k, rad per unit coefficient (no orthogonality needed).
    planet : (dy, dx) in lambda/D for the FA model's u^2 i_p column; None for the RTFA (Eq. 8).
    form : "phase" (real, phase only; default) or "complex" (the paper's x, with the log-amplitude).
    quadratic : keep the product unknowns (False: the paper's future-work linear-only trade-off).
    second_order : keep the second-order field term -phi_u^2/2 (phase form).
    weighting : photon-noise weights 1 / max(I_model, I_observed / 2, 1) (iteratively reweighted
        at solve time; see rtfa.solvers).
    max_frames : capacity; ``add`` raises once full (solve, then ``reset``).
    operating_point : (K,) coefficients a_0 (rad) of a prior NCPA estimate about which the
        model is linearised (real; complex with form="complex", Im a_0 the -log-amplitude, which
        ``estimate(relinearize=)`` passes on in that form): every field, the planet's included, carries exp(i sum_k a_0k psi_k),
        the unknowns are the increments a - a_0, and the results report a_0 + increment. The
        model's truncation error then scales with |a - a_0| instead of |a| (the offline
        equivalent of what the closed loop does through the DM). None: a_0 = 0, the paper's model.

    Attributes
    ----------
    frames : frames accumulated. rejected : frames refused as non-finite since the last reset.
    n_unknowns : length of x.
    """

    def __init__(self, model: InstrumentModel, basis, planet=None, form: str = "phase", quadratic: bool = True,
                 second_order: bool = False, weighting: bool = False, max_frames: int = 1000,
                 operating_point=None):
        self.model = model
        self.basis = model.check_basis(basis)
        if int(max_frames) != max_frames or max_frames < 1:
            raise ValueError(f"max_frames must be a positive integer, got {max_frames!r}")
        self.operating_point = _check_operating_point(operating_point, len(self.basis), form)
        self.planet = None if planet is None else tuple(float(v) for v in planet)
        self.form = RegressionForm(len(self.basis), form, self.planet is not None, quadratic, second_order)
        tilt = None if self.planet is None else model.planet_tilt(self.planet)
        modulators = self.form.modulators(self.basis, tilt)
        if np.any(self.operating_point):
            modulators *= np.exp(1j * np.tensordot(self.operating_point, self.basis, axes=1))
        self.fields = FieldStack(model, modulators)
        self.weighting = bool(weighting)
        self.max_frames = int(max_frames)
        n_pix = model.n_pixels
        # Frame-major storage of the fields (T, F, P): one frame's fields are one contiguous
        # block, written by the field stack itself (model precision: complex64 by default, ~1e-7
        # relative, far below photon noise). The rows h, a fixed function of the fields with
        # 8x (phase form, K = 14) to 15x (complex form) more numbers, are formed at solve time,
        # a block of pixels at a time in double precision, where they are vectorised over frames.
        self._fields = np.zeros((self.max_frames, self.fields.n_fields, n_pix), model.field_dtype)
        self._y = np.zeros((self.max_frames, n_pix), np.float32)
        self._model_intensity = np.zeros((self.max_frames, n_pix), np.float32)
        self.frames = 0
        self.rejected = 0
        # Incremental solves: normal matrices of frames [0, _normal_frames), allocated on first solve.
        self._normals = None
        self._normal_frames = 0

    @property
    def n_unknowns(self) -> int:
        return self.form.n_unknowns

    def add(self, wfs_phase, frame) -> bool:
        """Add one frame pair; returns False (and counts it in ``rejected``) if it was non-finite.

        Parameters
        ----------
        wfs_phase : (N, N) AO residual phase phi_r measured by the WFS, rad.
        frame : camera_shape science frame, photons per pixel.
        """
        phase = _check_real_map("wfs_phase", wfs_phase, self.model.pupil.shape)
        image = _check_real_map("frame", frame, self.model.camera_shape)
        if self.frames >= self.max_frames:
            raise RuntimeError(f"accumulator is full (max_frames={self.max_frames}): solve, then reset()")
        if not (np.isfinite(phase).all() and np.isfinite(image).all()):
            self.rejected += 1
            return False
        t = self.frames
        e0 = self.fields.compute(phase, out=self._fields[t])[0]
        intensity = self._model_intensity[t]
        np.multiply(e0.real, e0.real, out=intensity)
        intensity += e0.imag * e0.imag
        size = self.model.region_size
        np.subtract(image[self.model.region], intensity.reshape(size, size), out=self._y[t].reshape(size, size),
                    casting="same_kind")
        self.frames = t + 1
        return True

    def reset(self) -> None:
        """Forget all frames (after a DM update), the rejection count and the cached normal matrices."""
        self.frames = 0
        self.rejected = 0
        self._normal_frames = 0

    def snapshot(self) -> Snapshot:
        """Copy the accumulated frames into an independent, solvable :class:`Snapshot`."""
        t = self.frames
        return Snapshot(self.model, self.basis, self.form, self._fields[:t].copy(), self._y[:t].copy(),
                        self._model_intensity[:t].copy(), self.weighting, self.rejected, self.operating_point)

    def min_frames(self, method: str) -> int:
        """Fewest frames ``method`` needs."""
        return self.form.min_frames(method, self.model.n_pixels)

    def solve(self, method: str = "joint", pixel: int | None = None) -> EstimateResult:
        """Estimate the NCPA from the frames so far (see :meth:`Snapshot.solve`), in the add thread.

        Incremental: the per-pixel normal matrices (and right-hand sides) of the frames reduced by
        the previous solve are kept, and only the frames added since are reduced and added, so
        checkpoint solves on a growing accumulator cost the new frames plus the small solves.
        ``reset`` clears them. Photon-noise weighting reuses them for its first (unweighted) pass;
        its reweighted pass is rebuilt from all frames. Equal to ``snapshot().solve`` to rounding.
        """
        t = self.frames
        fields, y = self._fields[:t].transpose(2, 0, 1), self._y[:t].T
        if self._normals is None:
            u = self.form.n_unknowns + 1
            self._normals = np.empty((self.model.n_pixels, u, u))
        normal_matrices(self.form, fields[:, self._normal_frames:], y[:, self._normal_frames:], out=self._normals,
                        accumulate=self._normal_frames > 0)
        self._normal_frames = t
        return _solve(self, fields, y, self._model_intensity[:t].T, method, pixel, self._normals)


def estimate(model: InstrumentModel, basis, wfs_phases, frames, method: str = "joint", planet=None,
             relinearize: int = 0, **accumulator_options) -> EstimateResult:
    """Batch wrapper: accumulate (T, N, N) WFS phases and (T, rows, cols) frames, then solve.

    ``relinearize`` extra passes each re-accumulate the same frames with the model linearised
    about the previous estimate (``operating_point``; Gauss-Newton on the exact intensity), which
    removes the truncation bias of the small-aberration expansion (see docs/estimator.md).
    """
    wfs_phases, frames = np.asarray(wfs_phases), np.asarray(frames)
    if wfs_phases.ndim != 3 or frames.ndim != 3 or len(wfs_phases) != len(frames):
        raise ValueError(f"wfs_phases (T, N, N) and frames (T, rows, cols) must pair up, got shapes "
                         f"{wfs_phases.shape} and {frames.shape}")
    if int(relinearize) != relinearize or relinearize < 0:
        raise ValueError(f"relinearize must be an integer >= 0 (extra passes), got {relinearize!r}")
    point = accumulator_options.pop("operating_point", None)
    for _ in range(int(relinearize) + 1):
        acc = Accumulator(model, basis, planet=planet, max_frames=max(len(frames), 1), operating_point=point,
                          **accumulator_options)
        for phase, frame in zip(wfs_phases, frames):
            acc.add(phase, frame)
        result = acc.solve(method)
        point = result.coefficients if result.complex_coefficients is None else result.complex_coefficients
    return result
