"""The paper's setups on our bench: configs, search bases, the estimator's instrument model.

Team geometry (see ``services/default.toml``): a 64 x 64 camera at 2 px per lambda/D with the
star at (32, 32); the 13 x 13 search box centred at (32, 39), +3.5 lambda/D along x, which holds
the Z43-Z46 speckle rings and, for 'bart', the cosine mode's speckle and the planet at
(dy, dx) = (0, +3.5) lambda/D.
"""

from __future__ import annotations

import numpy as np

from rtfa import InstrumentModel
from rtfa.optics import fourier_mode, zernike
from simulators.config import (
    AOConfig,
    BenchConfig,
    CameraConfig,
    DetectorConfig,
    NCPAConfig,
    OpticsConfig,
    PlanetConfig,
    WFSConfig,
)

REGION_CENTER = (32, 39)
REGION_SIZE = 13
PLANET_SEPARATION = 3.5
"""lambda/D; at position angle 270 deg the planet sits at (dy, dx) = (0, +3.5), the box centre."""
PLANET_POSITION_ANGLE = 270.0
COSINE_MODE = (3.5, 0.0, "cos")
"""(fx, fy, kind) of the 'bart' cosine mode: a speckle pair at (0, +-3.5) lambda/D."""
CONTROL_ZERNIKES = (43, 44, 45, 46)


def zernike_block(count: int) -> tuple[int, ...]:
    """``count`` consecutive Noll indices centred on Z43-Z46 (4: Z43-46, 13: Z39-51, 21: Z35-55).

    The convergence sweep's search bases: each contains the control NCPA, and the 21-mode basis
    contains the 15-mode NCPA Z36-Z50.
    """
    if int(count) != count or count < len(CONTROL_ZERNIKES):
        raise ValueError(f"search basis size must be an integer >= 4 (it contains Z43-Z46), got {count!r}")
    start = CONTROL_ZERNIKES[0] - (int(count) - len(CONTROL_ZERNIKES)) // 2
    return tuple(range(start, start + int(count)))


def planets(contrast: float | None) -> tuple[PlanetConfig, ...]:
    """One planet at the box centre with ``contrast`` (None or 0: no planet)."""
    if not contrast:
        return ()
    return (PlanetConfig(contrast=float(contrast), separation=PLANET_SEPARATION,
                         position_angle=PLANET_POSITION_ANGLE),)


def planet_offset() -> tuple[float, float]:
    """(dy, dx) lambda/D of the planets of :func:`planets`, as the FA model's planet column needs."""
    return planets(1.0)[0].offset


def bench_config(*, strehl: float, ncpa: NCPAConfig, seed: int, pupil_samples: int = 64,
                 planet_contrast: float | None = None, close_at_frame: int = 0,
                 wfs: WFSConfig | None = None, detector: DetectorConfig | None = None,
                 star_flux: float = 1e10) -> BenchConfig:
    """A bench in the team geometry with the paper's atmosphere and an ideal DM.

    ``strehl`` is the AO's target mean Strehl (its control radius is calibrated on the grid);
    ``close_at_frame`` 0 closes the AO from the start (the open-loop estimation experiments).
    """
    return BenchConfig(
        optics=OpticsConfig(pupil_samples=pupil_samples),
        ao=AOConfig(target_strehl=strehl, close_at_frame=close_at_frame),
        wfs=WFSConfig() if wfs is None else wfs,
        ncpa=ncpa,
        camera=CameraConfig(star_flux=star_flux, planets=planets(planet_contrast)),
        detector=DetectorConfig() if detector is None else detector,
        seed=int(seed),
    )


def search_basis(grid, zernikes=(), fourier=()) -> np.ndarray:
    """(K, N, N) search modes, rad per unit coefficient: unit-rms Noll Zernikes, then unit-rms
    Fourier modes given as (fx, fy, kind)."""
    modes = [zernike(grid, j) for j in zernikes] + [fourier_mode(grid, fx, fy, kind) for fx, fy, kind in fourier]
    if not modes:
        raise ValueError("a search basis needs at least one Zernike or Fourier mode")
    return np.stack(modes)


def basis_labels(zernikes=(), fourier=()) -> list[str]:
    """Names of the search modes, in basis order ('Z43', 'cos(3.5, 0)')."""
    return [f"Z{j}" for j in zernikes] + [f"{kind}({fx:g}, {fy:g})" for fx, fy, kind in fourier]


def true_coefficients(ncpa: NCPAConfig, zernikes=(), fourier=()) -> np.ndarray:
    """The NCPA's coefficients (rad, scale applied) on the search basis; 0 where it has none.

    NCPA terms outside the basis are left out (they are not estimable).
    """
    z = {j: c for j, c in ncpa.zernike}
    f = {(fx, fy, kind): c for fx, fy, kind, c in ncpa.fourier}
    values = [z.get(j, 0.0) for j in zernikes] + [f.get(tuple(mode), 0.0) for mode in fourier]
    return ncpa.scale * np.asarray(values, dtype=float)


def instrument_model(config: BenchConfig, pupil: np.ndarray, star_photons: float) -> InstrumentModel:
    """The estimator's model of the bench: its pupil, flux calibration and the search box."""
    optics = config.optics
    return InstrumentModel(
        pupil, optics.pupil_diameter, optics.wavelength, optics.pixels_per_lambda_over_d,
        optics.camera_shape, optics.star_pixel, REGION_CENTER, REGION_SIZE,
        optics.coronagraph_order, star_photons,
    )
