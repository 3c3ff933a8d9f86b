"""The bench's settings and their defaults: the one place they live.

Each section is a frozen dataclass that validates itself in ``__post_init__`` and names the
offending ``section.field`` and value in its error. The services' TOML config maps 1:1 onto
these classes (section = dataclass, key = field), so fields are simple types only: float, int,
bool, str, tuples of those, and tuples of the small ``LayerConfig``/``PlanetConfig`` records.
An optional seed is ``None`` (absent key) by default.

Units: lengths in metres, angles on the sky in arcsec, focal-plane positions in lambda/D, phase in
radians at the science wavelength, OPD in metres, fluxes in photons/ms/m^2, times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _require(ok: bool, name: str, expected: str, value) -> None:
    if not ok:
        raise ValueError(f"{name} must be {expected}, got {value!r}")


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _as_tuple(obj, name: str, label: str, record=None, nested: bool = False) -> None:
    """Store ``obj.name`` as a tuple (TOML gives lists; frozen configs must hash), building
    ``record`` dataclasses from dicts and inner tuples from lists where asked."""
    value = getattr(obj, name)
    _require(isinstance(value, (tuple, list)), label, "a sequence", value)
    items = []
    for item in value:
        if record is not None and isinstance(item, dict):
            item = record(**item)
        elif nested and isinstance(item, list):
            item = tuple(item)
        items.append(item)
    object.__setattr__(obj, name, tuple(items))


def _check_seed(name: str, seed) -> None:
    _require(seed is None or (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0),
             name, "None or an integer >= 0", seed)


@dataclass(frozen=True)
class OpticsConfig:
    """Pupil, wavelength, coronagraph and camera sampling.

    ``star_pixel`` is the (row, col) of the optical axis on the camera, possibly fractional.
    """

    pupil_samples: int = 64
    pupil_diameter: float = 8.0
    wavelength: float = 1.6e-6
    obstruction: float = 0.0
    spiders: int = 0
    spider_width: float = 0.0
    coronagraph_order: int = 2
    camera_shape: tuple[int, int] = (64, 64)
    pixels_per_lambda_over_d: float = 2.0
    star_pixel: tuple[float, float] = (32.0, 32.0)

    def __post_init__(self):
        _require(isinstance(self.pupil_samples, int) and self.pupil_samples >= 8,
                 "optics.pupil_samples", "an integer >= 8", self.pupil_samples)
        _require(_finite(self.pupil_diameter) and self.pupil_diameter > 0,
                 "optics.pupil_diameter", "> 0 metres", self.pupil_diameter)
        _require(_finite(self.wavelength) and self.wavelength > 0, "optics.wavelength", "> 0 metres", self.wavelength)
        _require(_finite(self.obstruction) and 0 <= self.obstruction < 1,
                 "optics.obstruction", "a diameter fraction in [0, 1)", self.obstruction)
        _require(isinstance(self.spiders, int) and self.spiders >= 0, "optics.spiders", "an integer >= 0", self.spiders)
        _require(_finite(self.spider_width) and self.spider_width >= 0,
                 "optics.spider_width", ">= 0 metres", self.spider_width)
        _as_tuple(self, "camera_shape", "optics.camera_shape")
        _as_tuple(self, "star_pixel", "optics.star_pixel")
        _require(self.coronagraph_order in (2, 4, 6), "optics.coronagraph_order", "2, 4 or 6", self.coronagraph_order)
        shape = tuple(self.camera_shape)
        _require(len(shape) == 2 and all(isinstance(v, int) and v >= 1 for v in shape),
                 "optics.camera_shape", "(rows, cols) of positive integers", self.camera_shape)
        _require(_finite(self.pixels_per_lambda_over_d) and self.pixels_per_lambda_over_d > 0,
                 "optics.pixels_per_lambda_over_d", "> 0", self.pixels_per_lambda_over_d)
        _require(len(tuple(self.star_pixel)) == 2 and all(_finite(v) for v in self.star_pixel),
                 "optics.star_pixel", "a finite (row, col) pair", self.star_pixel)


@dataclass(frozen=True)
class LayerConfig:
    """One frozen-flow layer. ``direction`` is where the wind blows TO, in degrees from +x towards +y.

    ``height`` (metres) is recorded for reference only: the bench is phase-only and on-axis, so
    it has no effect on the phase (no scintillation, no anisoplanatism).
    """

    height: float
    speed: float
    direction: float
    cn2_fraction: float

    def validate(self, name: str) -> None:
        _require(_finite(self.height) and self.height >= 0, f"{name}.height", ">= 0 metres", self.height)
        _require(_finite(self.speed) and self.speed >= 0, f"{name}.speed", ">= 0 m/s", self.speed)
        _require(_finite(self.direction), f"{name}.direction", "finite degrees", self.direction)
        _require(_finite(self.cn2_fraction) and self.cn2_fraction >= 0,
                 f"{name}.cn2_fraction", ">= 0", self.cn2_fraction)


LAS_CAMPANAS_LAYERS = tuple(
    LayerConfig(height, speed, direction, fraction)
    for height, speed, direction, fraction in zip(
        (250.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0, 16000.0),
        (10.0, 10.0, 20.0, 20.0, 25.0, 30.0, 25.0),
        (0.0, 60.0, 135.0, 200.0, 250.0, 310.0, 20.0),
        (0.42, 0.03, 0.06, 0.16, 0.11, 0.10, 0.12),
    )
)
"""Seven-layer Las Campanas profile (heights, speeds and Cn^2 fractions as HCIPy's
``make_las_campanas_atmospheric_layers``); the wind directions are our own, spread over the circle."""


@dataclass(frozen=True)
class AtmosphereConfig:
    """Frozen-flow von Karman turbulence. ``seeing`` (arcsec FWHM) is given at ``seeing_wavelength``."""

    seeing: float = 0.65
    seeing_wavelength: float = 500e-9
    outer_scale: float = 25.0
    layers: tuple[LayerConfig, ...] = LAS_CAMPANAS_LAYERS
    time_step: float = 1e-3
    seed: int | None = None

    def __post_init__(self):
        _require(_finite(self.seeing) and self.seeing > 0, "atmosphere.seeing", "> 0 arcsec", self.seeing)
        _require(_finite(self.seeing_wavelength) and self.seeing_wavelength > 0,
                 "atmosphere.seeing_wavelength", "> 0 metres", self.seeing_wavelength)
        _require(_finite(self.outer_scale) and self.outer_scale > 0,
                 "atmosphere.outer_scale", "> 0 metres", self.outer_scale)
        _as_tuple(self, "layers", "atmosphere.layers", LayerConfig)
        _require(len(self.layers) >= 1, "atmosphere.layers", "at least one layer", self.layers)
        for i, layer in enumerate(self.layers):
            _require(isinstance(layer, LayerConfig), f"atmosphere.layers[{i}]", "a LayerConfig", layer)
            layer.validate(f"atmosphere.layers[{i}]")
        total = sum(layer.cn2_fraction for layer in self.layers)
        _require(abs(total - 1.0) < 1e-3, "the sum of atmosphere.layers[].cn2_fraction", "1 (within 1e-3)", total)
        _require(_finite(self.time_step) and self.time_step > 0, "atmosphere.time_step", "> 0 seconds", self.time_step)
        _check_seed("atmosphere.seed", self.seed)

    def fried_parameter(self, wavelength: float) -> float:
        """r0 in metres at ``wavelength``: r0 = 0.98 lambda_s / seeing at lambda_s, scaling as lambda^(6/5)."""
        r0_seeing = 0.98 * self.seeing_wavelength / (self.seeing * math.pi / 180 / 3600)
        return r0_seeing * (wavelength / self.seeing_wavelength) ** 1.2


@dataclass(frozen=True)
class AOConfig:
    """Spatial-frequency AO: removes |f| < control_radius (cycles/D) of the turbulence seen
    ``lag_frames`` earlier.

    ``control_radius = None`` calibrates it on the actual grid for ``target_strehl`` (mean Strehl of
    the closed loop). ``close_at_frame``: 0 closed from the start, negative never (open loop).
    ``patch_margin``: pupil samples of extra screen on each side on which the filter runs, so the
    FFT's periodic wrap falls outside the pupil.
    """

    control_radius: float | None = None
    target_strehl: float = 0.55
    lag_frames: int = 1
    close_at_frame: int = 100
    patch_margin: int = 32
    calibration_samples: int = 64

    def __post_init__(self):
        _require(self.control_radius is None or (_finite(self.control_radius) and self.control_radius >= 0),
                 "ao.control_radius", "None or >= 0 cycles/D", self.control_radius)
        _require(_finite(self.target_strehl) and 0 < self.target_strehl < 1,
                 "ao.target_strehl", "in (0, 1)", self.target_strehl)
        _require(isinstance(self.lag_frames, int) and self.lag_frames >= 0, "ao.lag_frames", "an integer >= 0", self.lag_frames)
        _require(isinstance(self.close_at_frame, int), "ao.close_at_frame", "an integer", self.close_at_frame)
        _require(isinstance(self.patch_margin, int) and self.patch_margin >= 0,
                 "ao.patch_margin", "an integer >= 0", self.patch_margin)
        _require(isinstance(self.calibration_samples, int) and self.calibration_samples >= 4,
                 "ao.calibration_samples", "an integer >= 4", self.calibration_samples)


@dataclass(frozen=True)
class WFSConfig:
    """What the WFS reports of the true AO residual phi_r.

    measured(t) = optical_gain * K[phi_r(t - latency_frames)] + noise, where K is the identity
    (``model='ideal'``) or a pupil-normalised Gaussian blur of standard deviation ``kernel_width``
    metres in the pupil (``model='gaussian'``, the paper's Sec. 3.3 low-order reconstruction), and
    the noise is white Gaussian of ``noise_rms`` rad per pupil sample.
    """

    model: str = "ideal"
    kernel_width: float = 0.25
    noise_rms: float = 0.0
    latency_frames: int = 0
    optical_gain: float = 1.0
    seed: int | None = None

    def __post_init__(self):
        _require(self.model in ("ideal", "gaussian"), "wfs.model", "'ideal' or 'gaussian'", self.model)
        _require(_finite(self.kernel_width) and self.kernel_width > 0, "wfs.kernel_width", "> 0 metres", self.kernel_width)
        _require(_finite(self.noise_rms) and self.noise_rms >= 0, "wfs.noise_rms", ">= 0 rad", self.noise_rms)
        _require(isinstance(self.latency_frames, int) and self.latency_frames >= 0,
                 "wfs.latency_frames", "an integer >= 0", self.latency_frames)
        _require(_finite(self.optical_gain), "wfs.optical_gain", "finite", self.optical_gain)
        _check_seed("wfs.seed", self.seed)


@dataclass(frozen=True)
class NCPAConfig:
    """Quasi-static NCPA: ``scale * (sum_j c_j Z_j + sum c F(fx, fy, kind))`` in rad.

    ``zernike``: (Noll j, coefficient rad) pairs, unit-rms Noll modes.
    ``fourier``: (fx, fy, 'cos'|'sin', coefficient rad), unit-rms modes at (fx, fy) cycles/D.
    """

    zernike: tuple[tuple[int, float], ...] = ()
    fourier: tuple[tuple[float, float, str, float], ...] = ()
    scale: float = 1.0

    def __post_init__(self):
        _as_tuple(self, "zernike", "ncpa.zernike", nested=True)
        _as_tuple(self, "fourier", "ncpa.fourier", nested=True)
        for i, term in enumerate(self.zernike):
            _require(len(term) == 2 and isinstance(term[0], int) and term[0] >= 1 and _finite(term[1]),
                     f"ncpa.zernike[{i}]", "(Noll index >= 1, finite coefficient rad)", term)
        for i, term in enumerate(self.fourier):
            _require(len(term) == 4 and _finite(term[0]) and _finite(term[1]) and term[2] in ("cos", "sin")
                     and _finite(term[3]), f"ncpa.fourier[{i}]", "(fx, fy, 'cos'|'sin', coefficient rad)", term)
        _require(_finite(self.scale), "ncpa.scale", "finite", self.scale)


_Z43_46 = ((43, 0.040), (44, -0.030), (45, 0.035), (46, -0.030))
_FIFTEEN = tuple((j, round(0.07 / math.sqrt(15) * (1 + 0.5 * math.sin(j)) * (-1) ** j, 5)) for j in range(36, 51))

NCPA_PRESETS = {
    "none": NCPAConfig(),
    "z43-46": NCPAConfig(zernike=_Z43_46),
    "bart": NCPAConfig(zernike=_Z43_46, fourier=((3.5, 0.0, "cos", 0.05),)),
    "fifteen": NCPAConfig(zernike=_FIFTEEN),
}
"""The paper's NCPA cases: 'z43-46' the control case (0.068 rad rms), 'bart' a cosine mode putting a
speckle pair at (0, +-3.5) lambda/D plus Z43-Z46, 'fifteen' Z36-Z50 (0.07 rad rms in total)."""


def ncpa_preset(name: str) -> NCPAConfig:
    """The NCPA of one of the paper's cases: 'none', 'z43-46', 'bart' or 'fifteen'."""
    if name not in NCPA_PRESETS:
        raise ValueError(f"ncpa preset must be one of {sorted(NCPA_PRESETS)}, got {name!r}")
    return NCPA_PRESETS[name]


@dataclass(frozen=True)
class PlanetConfig:
    """An incoherent point source. ``contrast`` is its flux over the star's; ``separation`` in lambda/D.

    ``position_angle`` in degrees follows the sky convention for an image shown with row 0 at the
    bottom: from north (+y, increasing row) through east (-x, decreasing column). The offset from
    the star is therefore ``(dy, dx) = separation * (cos PA, -sin PA)``: PA 0 is straight up,
    PA 90 to the left, PA 270 to the right (+x).
    """

    contrast: float
    separation: float
    position_angle: float

    def validate(self, name: str) -> None:
        _require(_finite(self.contrast) and self.contrast >= 0, f"{name}.contrast", ">= 0", self.contrast)
        _require(_finite(self.separation) and self.separation >= 0,
                 f"{name}.separation", ">= 0 lambda/D", self.separation)
        _require(_finite(self.position_angle), f"{name}.position_angle", "finite degrees", self.position_angle)

    @property
    def offset(self) -> tuple[float, float]:
        """(dy, dx) offset from the star in lambda/D."""
        pa = math.radians(self.position_angle)
        dy, dx = self.separation * math.cos(pa), -self.separation * math.sin(pa)
        return (0.0 if abs(dy) < 1e-12 else dy, 0.0 if abs(dx) < 1e-12 else dx)


PLANET_PRESETS = {
    "none": (),
    "control": (PlanetConfig(contrast=1e-6, separation=3.5, position_angle=270.0),),
    "bart": (PlanetConfig(contrast=1e-3, separation=3.5, position_angle=270.0),),
}
"""The paper's planets: 'control' 1e-6 (100/1e10) and 'bart' 1e-3, both at (dy, dx) = (0, +3.5)
lambda/D, the centre of the default search box and, for 'bart', on the cosine mode's speckle."""


def planet_preset(name: str) -> tuple[PlanetConfig, ...]:
    """The planets of one of the paper's cases: 'none', 'control' or 'bart'."""
    if name not in PLANET_PRESETS:
        raise ValueError(f"planet preset must be one of {sorted(PLANET_PRESETS)}, got {name!r}")
    return PLANET_PRESETS[name]


@dataclass(frozen=True)
class CameraConfig:
    """Science-camera photometry: the star's flux (photons/ms/m^2), the exposure (s) and the planets."""

    star_flux: float = 1e10
    exposure: float = 1e-3
    planets: tuple[PlanetConfig, ...] = ()

    def __post_init__(self):
        _require(_finite(self.star_flux) and self.star_flux >= 0,
                 "camera.star_flux", ">= 0 photons/ms/m^2", self.star_flux)
        _require(_finite(self.exposure) and self.exposure > 0, "camera.exposure", "> 0 seconds", self.exposure)
        _as_tuple(self, "planets", "camera.planets", PlanetConfig)
        for i, planet in enumerate(self.planets):
            _require(isinstance(planet, PlanetConfig), f"camera.planets[{i}]", "a PlanetConfig", planet)
            planet.validate(f"camera.planets[{i}]")


@dataclass(frozen=True)
class DetectorConfig:
    """Detector model.

    'noiseless': float64 photons (the paper's case). 'photon': float64 Poisson counts.
    'full': uint16 counts = clip(round(Poisson(photons + dark_current*exposure) + N(0, read_noise)),
    0, saturation), one count per electron.
    """

    model: str = "noiseless"
    read_noise: float = 0.0
    dark_current: float = 0.0
    saturation: int = 65535
    seed: int | None = None

    def __post_init__(self):
        _require(self.model in ("noiseless", "photon", "full"), "detector.model",
                 "'noiseless', 'photon' or 'full'", self.model)
        _require(_finite(self.read_noise) and self.read_noise >= 0, "detector.read_noise", ">= 0 e- rms", self.read_noise)
        _require(_finite(self.dark_current) and self.dark_current >= 0,
                 "detector.dark_current", ">= 0 e-/s", self.dark_current)
        _require(isinstance(self.saturation, int) and 1 <= self.saturation <= 65535,
                 "detector.saturation", "an integer in [1, 65535]", self.saturation)
        _check_seed("detector.seed", self.seed)


@dataclass(frozen=True)
class DMConfig:
    """The science-path DM the RTFA loop drives (the WFS never sees it).

    'ideal': the command is the (N, N) OPD map itself, metres. 'actuators': the command is
    (n_actuators, n_actuators) metres of OPD per actuator on a square grid of pitch D/n_actuators;
    each actuator's influence is a Gaussian that has fallen to ``coupling`` at the neighbouring
    actuator. Commands are clipped to +-``stroke_limit`` metres.
    """

    model: str = "ideal"
    n_actuators: int = 32
    coupling: float = 0.15
    stroke_limit: float = 1.5e-6

    def __post_init__(self):
        _require(self.model in ("ideal", "actuators"), "dm.model", "'ideal' or 'actuators'", self.model)
        _require(isinstance(self.n_actuators, int) and self.n_actuators >= 2,
                 "dm.n_actuators", "an integer >= 2", self.n_actuators)
        _require(_finite(self.coupling) and 0 < self.coupling < 1, "dm.coupling", "in (0, 1)", self.coupling)
        _require(_finite(self.stroke_limit) and self.stroke_limit > 0, "dm.stroke_limit", "> 0 metres", self.stroke_limit)


_SEED_STREAMS = {"atmosphere": 1, "wfs": 2, "detector": 3, "calibration": 4}


@dataclass(frozen=True)
class BenchConfig:
    """The whole bench. ``seed`` seeds every random stream whose section leaves its own seed None.

    ``epoch`` (s) is the acquisition time of frame 0; frame n is acquired at
    ``epoch + n * atmosphere.time_step``.
    """

    optics: OpticsConfig = field(default_factory=OpticsConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    ao: AOConfig = field(default_factory=AOConfig)
    wfs: WFSConfig = field(default_factory=WFSConfig)
    ncpa: NCPAConfig = field(default_factory=NCPAConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    seed: int = 0
    epoch: float = 0.0

    def __post_init__(self):
        for name, cls in (("optics", OpticsConfig), ("atmosphere", AtmosphereConfig), ("ao", AOConfig),
                          ("wfs", WFSConfig), ("ncpa", NCPAConfig), ("camera", CameraConfig),
                          ("detector", DetectorConfig), ("dm", DMConfig)):
            _require(isinstance(getattr(self, name), cls), name, f"a {cls.__name__}", getattr(self, name))
        _require(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0,
                 "bench.seed", "an integer >= 0", self.seed)
        _require(_finite(self.epoch), "bench.epoch", "finite seconds", self.epoch)

    def seed_sequence(self, stream: str) -> np.random.SeedSequence:
        """Seed of one random stream: 'atmosphere', 'wfs', 'detector' or 'calibration'.

        The section's own seed when set, else an independent child of ``seed``.
        """
        if stream not in _SEED_STREAMS:
            raise ValueError(f"seed stream must be one of {sorted(_SEED_STREAMS)}, got {stream!r}")
        own = getattr(getattr(self, stream), "seed", None) if stream != "calibration" else None
        if own is not None:
            return np.random.SeedSequence(own)
        return np.random.SeedSequence(self.seed, spawn_key=(_SEED_STREAMS[stream],))
