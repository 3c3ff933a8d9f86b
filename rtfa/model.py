"""The instrument model the estimator needs: pupil, flux, coronagraph and the search region.

Everything here is built once; the per-frame work lives in :mod:`rtfa.fields`.
"""

from __future__ import annotations

import numpy as np

from rtfa.optics import (
    CoronagraphicImager,
    MatrixFourierTransform,
    PerfectCoronagraph,
    PupilGrid,
    check_basis,
)

FIELD_DTYPES = {"single": np.complex64, "double": np.complex128}


class InstrumentModel:
    """Geometry and photometry of a coronagraphic camera, restricted to the search region.

    Parameters
    ----------
    pupil : (N, N) pupil amplitude in [0, 1]; N samples across ``pupil_diameter``.
    pupil_diameter : metres.
    wavelength : science wavelength in metres (phases are radians at this wavelength).
    pixels_per_lambda_over_d : focal sampling q (2 = Nyquist).
    camera_shape : (rows, cols) of the science frames.
    star_pixel : (row, col) of the optical axis on the detector; may be fractional.
    region_center : (row, col) integer pixel at the centre of the search box.
    region_size : side of the square search box in pixels (the paper uses 13); odd.
    coronagraph_order : 2, 4 or 6 (perfect coronagraph, Cavarroc et al. 2006 / Guyon et al. 2006).
    star_photons : photons per frame entering the pupil (the flux calibration of the model).
    precision : "single" (complex64 fields, the real-time default) or "double".

    Notes
    -----
    The pupil field of the star is ``sqrt(star_photons / sum P^2) * P``, so the model's focal
    intensities are photons per pixel per frame, directly comparable with the camera frames.
    """

    def __init__(
        self,
        pupil,
        pupil_diameter: float,
        wavelength: float,
        pixels_per_lambda_over_d: float,
        camera_shape,
        star_pixel,
        region_center,
        region_size: int = 13,
        coronagraph_order: int = 2,
        star_photons: float = 1.0,
        precision: str = "single",
    ):
        pupil = np.asarray(pupil)
        if pupil.ndim != 2 or pupil.shape[0] != pupil.shape[1]:
            raise ValueError(f"pupil must be a square (N, N) amplitude map, got shape {pupil.shape}")
        if np.iscomplexobj(pupil) or not np.all(np.isfinite(pupil)) or pupil.min() < 0:
            raise ValueError("pupil must be a finite, real, non-negative amplitude map")
        if not pupil.sum() > 0:
            raise ValueError("pupil is empty (all zero)")
        if not wavelength > 0:
            raise ValueError(f"wavelength must be positive (metres), got {wavelength!r}")
        if not star_photons > 0 or not np.isfinite(star_photons):
            raise ValueError(f"star_photons must be a positive photon count per frame, got {star_photons!r}")
        if precision not in FIELD_DTYPES:
            raise ValueError(f"precision must be one of {sorted(FIELD_DTYPES)}, got {precision!r}")
        camera_shape = tuple(int(v) for v in camera_shape)
        if len(camera_shape) != 2 or min(camera_shape) < 1:
            raise ValueError(f"camera_shape must be (rows, cols) > 0, got {camera_shape}")
        size = int(region_size)
        if size != region_size or size < 1 or size % 2 == 0:
            raise ValueError(f"region_size must be a positive odd integer, got {region_size!r}")
        centre = tuple(int(v) for v in region_center)
        if len(centre) != 2 or tuple(region_center) != centre:
            raise ValueError(f"region_center must be an integer (row, col), got {region_center!r}")
        top, left = centre[0] - size // 2, centre[1] - size // 2
        if top < 0 or left < 0 or top + size > camera_shape[0] or left + size > camera_shape[1]:
            raise ValueError(
                f"region_center={centre} with region_size={size} spans rows {top}..{top + size - 1}, "
                f"cols {left}..{left + size - 1}, outside the detector camera_shape={camera_shape}"
            )

        self.pupil = pupil.astype(np.float64)
        self.grid = PupilGrid(pupil.shape[0], float(pupil_diameter))
        self.wavelength = float(wavelength)
        self.pixels_per_lambda_over_d = float(pixels_per_lambda_over_d)
        self.camera_shape = camera_shape
        self.star_pixel = (float(star_pixel[0]), float(star_pixel[1]))
        self.region_center, self.region_size = centre, size
        self.region = (slice(top, top + size), slice(left, left + size))
        """Slices selecting the search box from a camera frame."""
        self.coronagraph_order = coronagraph_order
        self.star_photons = float(star_photons)
        self.precision = precision
        self.field_dtype = FIELD_DTYPES[precision]
        self.amplitude = np.sqrt(self.star_photons / np.sum(self.pupil**2))
        """Scale of the star's pupil field: sum |amplitude * P|^2 = star_photons."""
        mft = MatrixFourierTransform(
            self.grid,
            (size, size),
            (self.star_pixel[0] - top, self.star_pixel[1] - left),
            self.pixels_per_lambda_over_d,
            dtype=self.field_dtype,
        )
        self.imager = CoronagraphicImager(PerfectCoronagraph(self.pupil, coronagraph_order, self.grid), mft)

    @property
    def n_pupil(self) -> int:
        return self.grid.n

    @property
    def n_pixels(self) -> int:
        """Number of pixels in the search region."""
        return self.region_size**2

    def check_basis(self, basis) -> np.ndarray:
        """Validate a (K, N, N) search basis (rad per unit coefficient) against the pupil."""
        return check_basis(basis, self.pupil.shape, "basis")

    def planet_tilt(self, planet) -> np.ndarray:
        """Unit-modulus pupil tilt putting a point source at ``planet = (dy, dx)`` lambda/D."""
        planet = tuple(float(v) for v in planet)
        if len(planet) != 2 or not all(np.isfinite(planet)):
            raise ValueError(f"planet must be a finite (dy, dx) offset in lambda/D, got {planet!r}")
        dy, dx = planet
        return np.exp(2j * np.pi * (dx * self.grid.x + dy * self.grid.y) / self.grid.diameter)
