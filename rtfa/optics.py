"""Fourier-optics helpers shared by the estimator (``rtfa``) and the bench (``simulators``).

Both sides build on this module, so a bug here would hide from both: every helper is checked
against HCIPy in ``tests/optics``.

Conventions (the one place they are stated; see also ``docs/conventions.md``)
-----------------------------------------------------------------------------
- Arrays are numpy C-order ``[row, col] = [y, x]``; pupil maps are ``(N, N)``.
- Pupil coordinates are cell-centred, as in HCIPy: ``x_i = (i - (N - 1)/2) * D/N`` in metres.
- Phase is in radians at the science wavelength; OPD in metres; ``phase = 2*pi/lambda * OPD``.
- The DM's OPD enters the camera's wavefront with a MINUS sign (``DM_SIGN = -1``):
  ``phi_camera = phi_r + phi_ncpa - 2*pi/lambda * OPD_dm``. A positive DM command therefore
  cancels a positive NCPA, and the integrator adds ``+g * phi_hat / k`` (paper Eq. 9).
- Focal-plane angles are in lambda/D. A pupil tilt ``exp(2*pi*i*(ax*x + ay*y)/D)`` moves the
  image by ``(+ay, +ax)`` lambda/D in ``(row, col)``.
- Photometry: fields are scaled so that ``sum |E_pupil|^2`` is the photon count entering the
  pupil; the matrix Fourier transform then returns focal fields whose ``|E|^2`` are photons per
  pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from math import factorial, sqrt

import numpy as np

DM_SIGN = -1.0
"""Sign with which the DM's OPD enters the science wavefront (see module docstring)."""


def wavenumber(wavelength: float) -> float:
    """Return k = 2*pi/lambda in rad/m for a wavelength in metres."""
    if not wavelength > 0:
        raise ValueError(f"wavelength must be positive (metres), got {wavelength!r}")
    return 2.0 * np.pi / wavelength


def phase_from_opd(opd: np.ndarray, wavelength: float) -> np.ndarray:
    """Phase in radians for an OPD map in metres."""
    return wavenumber(wavelength) * np.asarray(opd)


def opd_from_phase(phase: np.ndarray, wavelength: float) -> np.ndarray:
    """OPD in metres for a phase map in radians."""
    return np.asarray(phase) / wavenumber(wavelength)


@dataclass(frozen=True)
class PupilGrid:
    """A square pupil grid of ``n`` cell-centred samples across ``diameter`` metres."""

    n: int
    diameter: float

    def __post_init__(self):
        if int(self.n) != self.n or self.n < 2:
            raise ValueError(f"PupilGrid n must be an integer >= 2, got {self.n!r}")
        if not self.diameter > 0:
            raise ValueError(f"PupilGrid diameter must be positive (metres), got {self.diameter!r}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.n)

    @property
    def dx(self) -> float:
        """Sample spacing in metres."""
        return self.diameter / self.n

    @cached_property
    def coords(self) -> np.ndarray:
        """1-D cell-centred coordinates in metres."""
        return (np.arange(self.n) - (self.n - 1) / 2) * self.dx

    @cached_property
    def x(self) -> np.ndarray:
        """(N, N) x coordinate in metres (varies along columns)."""
        return np.broadcast_to(self.coords[np.newaxis, :], self.shape)

    @cached_property
    def y(self) -> np.ndarray:
        """(N, N) y coordinate in metres (varies along rows)."""
        return np.broadcast_to(self.coords[:, np.newaxis], self.shape)

    @cached_property
    def r(self) -> np.ndarray:
        return np.hypot(self.x, self.y)

    @cached_property
    def theta(self) -> np.ndarray:
        return np.arctan2(self.y, self.x)

    def supersampled(self, factor: int) -> "PupilGrid":
        """The same extent sampled ``factor`` times finer (cell-centred sub-samples)."""
        return PupilGrid(self.n * int(factor), self.diameter)


def _aperture_mask(x, y, diameter, obstruction, spiders, spider_width, spider_angle):
    inside = (x**2 + y**2) <= (diameter / 2) ** 2
    if obstruction > 0:
        inside &= ~((x**2 + y**2) <= (obstruction * diameter / 2) ** 2)
    for angle in spider_angle + np.linspace(0, 2 * np.pi, spiders, endpoint=False):
        # An arm from the centre to the rim, HCIPy's make_spider((0, 0), (D cos a, D sin a), w).
        xc, yc = diameter / 2 * np.cos(angle), diameter / 2 * np.sin(angle)
        along = (x - xc) * np.cos(angle) + (y - yc) * np.sin(angle)
        across = (y - yc) * np.cos(angle) - (x - xc) * np.sin(angle)
        inside &= ~((np.abs(along) <= diameter / 2) & (np.abs(across) <= spider_width / 2))
    return inside


def circular_aperture(
    grid: PupilGrid,
    obstruction: float = 0.0,
    spiders: int = 0,
    spider_width: float = 0.0,
    spider_angle: float = 0.0,
    supersample: int = 8,
) -> np.ndarray:
    """Circular pupil amplitude in [0, 1] with grey edges from ``supersample``² sub-samples.

    Parameters
    ----------
    obstruction : central obstruction diameter as a fraction of the pupil diameter.
    spiders : number of spider arms, evenly spaced from ``spider_angle`` (radians).
    spider_width : arm width in metres.
    """
    if not 0 <= obstruction < 1:
        raise ValueError(f"obstruction must be a fraction in [0, 1), got {obstruction!r}")
    if spiders < 0 or spider_width < 0:
        raise ValueError(f"spiders and spider_width must be >= 0, got {spiders!r}, {spider_width!r}")
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    fine = grid.supersampled(s)
    mask = _aperture_mask(fine.x, fine.y, grid.diameter, obstruction, spiders, spider_width, spider_angle)
    return mask.reshape(grid.n, s, grid.n, s).mean(axis=(1, 3))


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial and azimuthal order (n, m) of Noll index j >= 1; odd j carry sine terms (m < 0)."""
    if int(j) != j or j < 1:
        raise ValueError(f"Noll index must be an integer >= 1, got {j!r}")
    n = int(sqrt(2 * j - 1) + 0.5) - 1
    if n % 2:
        m = 2 * ((2 * (j + 1) - n * (n + 1)) // 4) - 1
    else:
        m = 2 * ((2 * j + 1 - n * (n + 1)) // 4)
    return n, m * (-1) ** (j % 2)


def _zernike_radial(n: int, m: int, rho: np.ndarray) -> np.ndarray:
    m = abs(m)
    out = np.zeros_like(rho)
    for s in range((n - m) // 2 + 1):
        c = (-1) ** s * factorial(n - s) / (factorial(s) * factorial((n + m) // 2 - s) * factorial((n - m) // 2 - s))
        out += c * rho ** (n - 2 * s)
    return out


def zernike(grid: PupilGrid, j: int) -> np.ndarray:
    """Zernike mode of Noll index j, unit rms over the full circle (Noll), zero outside r = D/2."""
    n, m = noll_to_nm(j)
    rho = 2 * grid.r / grid.diameter
    if m == 0:
        azimuthal = 1.0
    elif m > 0:
        azimuthal = sqrt(2) * np.cos(m * grid.theta)
    else:
        azimuthal = sqrt(2) * np.sin(-m * grid.theta)
    return sqrt(n + 1) * azimuthal * _zernike_radial(n, m, rho) * (rho < 1)


def zernike_basis(grid: PupilGrid, modes) -> np.ndarray:
    """(K, N, N) stack of Noll-indexed Zernike modes, rad per unit coefficient."""
    return np.stack([zernike(grid, j) for j in modes])


def fourier_mode(grid: PupilGrid, fx: float, fy: float, kind: str = "cos") -> np.ndarray:
    """Unit-rms Fourier mode ``sqrt(2) cos|sin(2 pi (fx x + fy y)/D)``, frequencies in cycles/D.

    A small cosine phase of amplitude a (rad rms) puts a speckle pair at ``±(fy, fx)`` lambda/D,
    each speckle holding the fraction a^2/2 of the light. Zero outside r = D/2, like the Zernike modes.
    """
    arg = 2 * np.pi * (fx * grid.x + fy * grid.y) / grid.diameter
    if kind == "cos":
        wave = np.cos(arg)
    elif kind == "sin":
        wave = np.sin(arg)
    else:
        raise ValueError(f"fourier_mode kind must be 'cos' or 'sin', got {kind!r}")
    return sqrt(2) * wave * (2 * grid.r < grid.diameter)


def check_basis(basis: np.ndarray, pupil_shape: tuple[int, int], name: str = "basis") -> np.ndarray:
    """Validate a (K, N, N) real, finite mode stack against the pupil shape; return it as float64."""
    arr = np.asarray(basis)
    if arr.ndim != 3 or arr.shape[1:] != tuple(pupil_shape):
        raise ValueError(
            f"{name} must have shape (K, {pupil_shape[0]}, {pupil_shape[1]}) to match the pupil, got {arr.shape}"
        )
    if arr.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one mode, got shape {arr.shape}")
    if np.iscomplexobj(arr):
        raise ValueError(f"{name} must be real (rad per unit coefficient), got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds non-finite values")
    return arr.astype(np.float64, copy=False)


def strehl_from_pupil(phase: np.ndarray, pupil: np.ndarray) -> np.ndarray:
    """Strehl ratio |<exp(i phi)>_P|^2, the amplitude-weighted pupil mean; phase (..., N, N) rad."""
    field = np.exp(1j * np.asarray(phase)) * pupil
    return np.abs(field.sum(axis=(-2, -1)) / pupil.sum()) ** 2


class MatrixFourierTransform:
    """Photometric matrix Fourier transform from a pupil grid onto a rectangular focal region.

    Parameters
    ----------
    grid : the pupil grid.
    shape : (rows, cols) of the focal region in pixels.
    center : (row, col) of the pixel holding the optical axis; may be fractional and may lie
        outside the region (a region off-axis).
    pixels_per_lambda_over_d : focal sampling q; q = 2 is Nyquist.
    dtype : complex128 (default) or complex64 for speed.

    With ``sum |E_pupil|^2`` photons in the pupil, ``|forward(E)|^2`` is photons per pixel; the
    unaberrated peak pixel holds the fraction pi/(4 q^2) of the photons.
    """

    def __init__(self, grid: PupilGrid, shape, center, pixels_per_lambda_over_d: float, dtype=np.complex128):
        rows, cols = (int(v) for v in shape)
        if rows < 1 or cols < 1:
            raise ValueError(f"focal region shape must be positive, got {tuple(shape)}")
        q = float(pixels_per_lambda_over_d)
        if not q > 0:
            raise ValueError(f"pixels_per_lambda_over_d must be positive, got {pixels_per_lambda_over_d!r}")
        self.grid, self.shape, self.q = grid, (rows, cols), q
        self.center = (float(center[0]), float(center[1]))
        x_over_d = grid.coords / grid.diameter
        u = (np.arange(rows) - self.center[0]) / q
        v = (np.arange(cols) - self.center[1]) / q
        norm = 1.0 / sqrt(grid.n * q)
        self.rows_matrix = (norm * np.exp(-2j * np.pi * np.outer(u, x_over_d))).astype(dtype)
        self.cols_matrix = (norm * np.exp(-2j * np.pi * np.outer(x_over_d, v))).astype(dtype)

    @property
    def angles(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) angles of the region's pixels in lambda/D, each 1-D."""
        return ((np.arange(self.shape[0]) - self.center[0]) / self.q, (np.arange(self.shape[1]) - self.center[1]) / self.q)

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Focal fields (..., rows, cols) of pupil fields (..., N, N)."""
        return self.rows_matrix @ field @ self.cols_matrix


class PerfectCoronagraph:
    """Perfect coronagraph of even order 2, 4 or 6 acting on pupil fields (a linear operator).

    ``Cor{g} = g - sum_m Q_m <Q_m, g>`` where Q is an orthonormal basis of ``P * x^j y^i`` for
    ``i + j < order/2`` (Cavarroc et al. 2006 for order 2, which removes ``P <P, g>/<P, P>``;
    Guyon et al. 2006 for higher orders: 4 adds tip/tilt, 6 the three quadratic modes), the same
    construction as HCIPy's ``PerfectCoronagraph(aperture, order)``.
    """

    def __init__(self, pupil: np.ndarray, order: int = 2, grid: PupilGrid | None = None):
        if order not in (2, 4, 6):
            raise ValueError(f"coronagraph order must be 2, 4 or 6, got {order!r}")
        pupil = np.asarray(pupil, dtype=np.float64)
        if pupil.ndim != 2 or pupil.shape[0] != pupil.shape[1]:
            raise ValueError(f"pupil must be a square (N, N) amplitude map, got shape {pupil.shape}")
        grid = grid or PupilGrid(pupil.shape[0], 1.0)
        xs, ys = grid.x / grid.diameter, grid.y / grid.diameter
        modes = [pupil * xs**j * ys ** (i - j) for i in range(order // 2) for j in range(i + 1)]
        q, _ = np.linalg.qr(np.stack([m.ravel() for m in modes], axis=1))
        self.order, self.pupil = order, pupil
        self.modes = q.T.reshape(len(modes), *pupil.shape)
        """(M, N, N) orthonormal real modes removed by the coronagraph."""

    def mode_coefficients(self, field: np.ndarray) -> np.ndarray:
        """<Q_m, g> for pupil fields (..., N, N): shape (..., M)."""
        n2 = self.pupil.size
        return field.reshape(*field.shape[:-2], n2) @ self.modes.reshape(-1, n2).T

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Post-coronagraph pupil fields (..., N, N)."""
        coeffs = self.mode_coefficients(field)
        return field - (coeffs @ self.modes.reshape(len(self.modes), -1)).reshape(field.shape)


class CoronagraphicImager:
    """The linear map ``Cc{g} = F{Cor{g}}`` from pupil fields onto a focal region.

    Computes ``mft(g) - mft(Q) <Q, g>``: one MFT plus one small pupil inner product, with the
    focal images of the coronagraph's modes precomputed.
    """

    def __init__(self, coronagraph: PerfectCoronagraph, mft: MatrixFourierTransform):
        if coronagraph.pupil.shape != mft.grid.shape:
            raise ValueError(
                f"coronagraph pupil shape {coronagraph.pupil.shape} does not match the MFT grid {mft.grid.shape}"
            )
        self.coronagraph, self.mft = coronagraph, mft
        dtype = mft.rows_matrix.dtype
        self.mode_images = mft.forward(coronagraph.modes.astype(dtype))
        self._modes_flat = coronagraph.modes.reshape(len(coronagraph.modes), -1).T.astype(dtype)
        self._mode_images_flat = self.mode_images.reshape(len(coronagraph.modes), -1)

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Coronagraphic focal fields (..., rows, cols) of pupil fields (..., N, N)."""
        lead = field.shape[:-2]
        coeffs = field.reshape(*lead, -1) @ self._modes_flat
        leak = (coeffs @ self._mode_images_flat).reshape(*lead, *self.mft.shape)
        return self.mft.forward(field) - leak
