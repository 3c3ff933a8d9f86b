"""Multi-layer frozen-flow von Karman phase screens that never repeat.

Each layer is a square screen that the wind carries across the pupil. When a layer has moved a
whole sample, the screen shifts by one row or column and a new one is drawn at its upwind edge,
conditioned on the rows already there (the extrusion method of Assemat, Wilson & Gendron 2006,
Opt. Express 14, 988): ``new = A z + B w`` with ``z`` a stencil of existing samples, ``w`` white
Gaussian, ``A = C_xz C_zz^-1`` and ``B B^T = C_xx - A C_zx`` from the von Karman covariance.
Fresh random rows keep coming, so the turbulence never repeats. Sub-sample motion is bilinear
interpolation between the screen's samples.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.special import gamma, kv

from rtfa.optics import PupilGrid
from simulators.config import AtmosphereConfig

_VK_CONSTANT = gamma(11 / 6) / (2 ** (5 / 6) * np.pi ** (8 / 3)) * (24 / 5 * gamma(6 / 5)) ** (5 / 6)
_VK_ZERO = _VK_CONSTANT * 2 ** (-1 / 6) * gamma(5 / 6)  # lim x->0 of x^(5/6) K_(5/6)(x) is 2^(-1/6) Gamma(5/6)


def von_karman_covariance(r, r0: float, outer_scale: float) -> np.ndarray:
    """Phase covariance B(r) in rad^2 of von Karman turbulence (separation r, r0, L0 in metres)."""
    x = 2 * np.pi * np.asarray(r, dtype=np.float64) / outer_scale
    scale = (outer_scale / r0) ** (5 / 3)
    with np.errstate(invalid="ignore"):
        cov = _VK_CONSTANT * x ** (5 / 6) * kv(5 / 6, x)
    return scale * np.where(x > 0, cov, _VK_ZERO)


def von_karman_structure_function(r, r0: float, outer_scale: float) -> np.ndarray:
    """Phase structure function D(r) = 2 (B(0) - B(r)) in rad^2; -> 6.88 (r/r0)^(5/3) for r << L0."""
    return 2 * (von_karman_covariance(0.0, r0, outer_scale) - von_karman_covariance(r, r0, outer_scale))


class _Extruder:
    """Draws the row in front of a screen (row 0 of a view) given the rows behind it.

    Built for unit turbulence strength, (L0/r0)^(5/3) = 1; a layer scales the noise term by the
    square root of its own strength. The stencil is the two nearest rows in full plus every 4th
    sample of rows 3, 5, 9, 17, ... back, which carries the large scales forward.
    """

    def __init__(self, width: int, spacing: float, outer_scale: float):
        cols = np.arange(width)
        sparse = np.unique(np.r_[cols[::4], width - 1])
        rows, stencil_cols = [1, 2], [cols, cols]
        distance = 3
        while distance < width:
            rows.append(distance)
            stencil_cols.append(sparse)
            distance = 2 * distance - 1
        self.rows = np.concatenate([np.full(len(c), r) for r, c in zip(rows, stencil_cols)])
        self.cols = np.concatenate(stencil_cols)
        new = np.stack([np.zeros(width), cols], axis=1) * spacing
        old = np.stack([self.rows, self.cols], axis=1) * spacing

        def cov(a, b):
            return von_karman_covariance(np.hypot(*(a[:, None, :] - b[None, :, :]).transpose(2, 0, 1)), outer_scale, outer_scale)

        czz, cxz, cxx = cov(old, old), cov(new, old), cov(new, new)
        values, vectors = np.linalg.eigh(czz)
        keep = values > values.max() * 1e-13
        czz_inv = (vectors[:, keep] / values[keep]) @ vectors[:, keep].T
        self.A = cxz @ czz_inv
        values, vectors = np.linalg.eigh(cxx - self.A @ cxz.T)
        self.B = vectors * np.sqrt(np.clip(values, 0, None))

    def extrude(self, view: np.ndarray, strength: float, rng: np.random.Generator) -> None:
        """Shift ``view`` one row away from its front and draw a new row 0 in place."""
        view[1:] = view[:-1]
        noise = rng.standard_normal(self.B.shape[1])
        view[0] = self.A @ view[self.rows, self.cols] + strength * (self.B @ noise)


@lru_cache(maxsize=8)
def _extruder(width: int, spacing: float, outer_scale: float) -> _Extruder:
    """The (read-only) extrusion operator of a screen geometry, built once per process."""
    return _Extruder(width, spacing, outer_scale)


class Atmosphere:
    """Frozen-flow von Karman turbulence over a pupil, in radians at ``wavelength``.

    Parameters
    ----------
    config : the turbulence (seeing, outer scale, layers, time step).
    grid : the pupil grid; screens share its sampling.
    wavelength : science wavelength in metres (r0 scales as lambda^(6/5)).
    margin : extra samples on each side of the pupil in ``patch`` (the AO filters on it).
    seed : int or ``numpy.random.SeedSequence``; the same seed gives bit-identical screens.

    ``step()`` advances one ``config.time_step`` and returns the (N, N) pupil phase, a view of the
    centre of the (N + 2 margin)^2 ``patch``; both are overwritten by the next step.
    """

    def __init__(self, config: AtmosphereConfig, grid: PupilGrid, wavelength: float, margin: int = 0, seed=None):
        if int(margin) != margin or margin < 0:
            raise ValueError(f"atmosphere margin must be an integer >= 0 samples, got {margin!r}")
        self.config, self.grid, self.wavelength, self.margin = config, grid, float(wavelength), int(margin)
        self.r0 = config.fried_parameter(self.wavelength)
        self.patch_size = grid.n + 2 * self.margin
        width = self.patch_size + 1  # one more sample for the bilinear interpolation
        self._rng = np.random.default_rng(seed)
        self._extruder = _extruder(width, grid.dx, config.outer_scale)
        total = (config.outer_scale / self.r0) ** (5 / 3)
        layers = [layer for layer in config.layers if layer.cn2_fraction > 0]
        self._strength = np.sqrt([total * layer.cn2_fraction for layer in layers])
        angle = np.deg2rad([layer.direction for layer in layers])
        speed = np.array([layer.speed for layer in layers]) * config.time_step / grid.dx
        self._velocity = np.stack([speed * np.sin(angle), speed * np.cos(angle)], axis=1)  # (dy, dx) samples/step
        self._offset = np.zeros((len(layers), 2))
        self._screens = np.zeros((len(layers), width, width), dtype=np.float32)
        for screen, strength in zip(self._screens, self._strength):
            for _ in range(2 * width):  # burn in: replace the zero start twice over
                self._extruder.extrude(screen, strength, self._rng)
        p, layers = self.patch_size, len(self._screens)
        self.patch = np.zeros((p, p), dtype=np.float32)
        self._rows = np.empty((layers, p, width), dtype=np.float32)
        self._rows_b = np.empty((layers, p, width), dtype=np.float32)
        self.frame = -1
        """Number of the last frame ``step`` returned (-1 before the first)."""

    @property
    def pupil_phase(self) -> np.ndarray:
        """(N, N) view of the last pupil phase, rad."""
        m, n = self.margin, self.grid.n
        return self.patch[m:m + n, m:m + n]

    def _move(self, steps: float) -> None:
        self._offset += steps * self._velocity
        for screen, strength, offset in zip(self._screens, self._strength, self._offset):
            for axis, view_forward, view_backward in ((0, screen, screen[::-1]), (1, screen.T, screen.T[::-1])):
                while offset[axis] >= 1:
                    self._extruder.extrude(view_forward, strength, self._rng)
                    offset[axis] -= 1
                while offset[axis] < 0:
                    self._extruder.extrude(view_backward, strength, self._rng)
                    offset[axis] += 1

    def advance(self, steps: int) -> None:
        """Let the wind blow for ``steps`` time steps without forming the phase (fast skip)."""
        if int(steps) != steps or steps < 0:
            raise ValueError(f"advance steps must be an integer >= 0, got {steps!r}")
        self._move(steps)
        self.frame += int(steps)

    def step(self) -> np.ndarray:
        """Advance one time step; return the (N, N) pupil phase in rad (a view, see class doc)."""
        self._move(1)
        self.frame += 1
        # Content moved by +offset: patch sample i reads the screen at i + 1 - offset (bilinear).
        oy, ox = self._offset.astype(np.float32).T
        np.multiply(self._screens[:, 1:], (1 - oy)[:, None, None], out=self._rows)
        np.multiply(self._screens[:, :-1], oy[:, None, None], out=self._rows_b)
        self._rows += self._rows_b
        np.add(np.einsum("l,lij->ij", 1 - ox, self._rows[:, :, 1:]),
               np.einsum("l,lij->ij", ox, self._rows[:, :, :-1]), out=self.patch)
        return self.pupil_phase
