"""Settings: defaults, TOML-shaped input, and errors that name the field and the value."""

import numpy as np
import pytest

from rtfa.optics import PupilGrid
from simulators.config import (AOConfig, AtmosphereConfig, BenchConfig, CameraConfig, LayerConfig, NCPAConfig,
                               OpticsConfig, PlanetConfig, ncpa_preset, planet_preset)
from simulators.ncpa import NCPA


def test_defaults_are_the_papers_setup():
    config = BenchConfig()
    assert config.optics.pupil_diameter == 8.0 and config.optics.camera_shape == (64, 64)
    assert config.optics.pixels_per_lambda_over_d == 2.0 and config.optics.coronagraph_order == 2
    assert config.atmosphere.seeing == 0.65 and config.atmosphere.seeing_wavelength == 500e-9
    assert len(config.atmosphere.layers) == 7 and config.atmosphere.time_step == 1e-3
    assert config.ao.lag_frames == 1 and config.ao.close_at_frame == 100
    assert config.camera.star_flux == 1e10
    # r0 = 0.98 lambda / seeing: 0.155 m at 500 nm, scaling as lambda^1.2.
    assert config.atmosphere.fried_parameter(500e-9) == pytest.approx(0.1555, abs=5e-4)
    assert config.atmosphere.fried_parameter(1.6e-6) == pytest.approx(0.1555 * 3.2**1.2, rel=2e-3)


def test_toml_shaped_input_becomes_hashable_records():
    atm = AtmosphereConfig(layers=[{"height": 0.0, "speed": 10.0, "direction": 0.0, "cn2_fraction": 1.0}])
    camera = CameraConfig(planets=[{"contrast": 1e-4, "separation": 5.0, "position_angle": 0.0}])
    ncpa = NCPAConfig(zernike=[[4, 0.1]], fourier=[[3.5, 0.0, "cos", 0.01]])
    config = BenchConfig(atmosphere=atm, camera=camera, ncpa=ncpa, optics=OpticsConfig(camera_shape=[32, 48]))
    assert isinstance(config.atmosphere.layers[0], LayerConfig) and config.optics.camera_shape == (32, 48)
    hash(config)


@pytest.mark.parametrize("make,field,value", [
    (lambda: OpticsConfig(coronagraph_order=3), "optics.coronagraph_order", "3"),
    (lambda: CameraConfig(star_flux=-1.0), "camera.star_flux", "-1.0"),
    (lambda: CameraConfig(planets=(PlanetConfig(-1e-3, 3.0, 0.0),)), "camera.planets[0].contrast", "-0.001"),
    (lambda: AOConfig(target_strehl=1.2), "ao.target_strehl", "1.2"),
    (lambda: AtmosphereConfig(layers=(LayerConfig(0, 10, 0, 0.5),)), "cn2_fraction", "0.5"),
    (lambda: NCPAConfig(fourier=((3.5, 0.0, "tan", 0.1),)), "ncpa.fourier[0]", "tan"),
])
def test_bad_settings_name_the_field_and_value(make, field, value):
    with pytest.raises(ValueError) as info:
        make()
    assert field in str(info.value) and value in str(info.value)


def test_a_basis_that_does_not_match_the_pupil_is_refused():
    with pytest.raises(ValueError, match=r"NCPA basis must have shape \(K, 64, 64\).*\(2, 32, 32\)"):
        NCPA(np.zeros((2, 32, 32)), [0.1, 0.2], (64, 64))


def test_planet_position_angle_convention():
    # PA from north (+y, up) through east (-x, left).
    assert PlanetConfig(1e-3, 2.0, 0.0).offset == pytest.approx((2.0, 0.0))
    assert PlanetConfig(1e-3, 2.0, 90.0).offset == pytest.approx((0.0, -2.0))
    assert planet_preset("bart")[0].offset == (0.0, 3.5)
    assert planet_preset("control")[0].contrast == 1e-6


@pytest.mark.parametrize("name,rms", [("z43-46", 0.068), ("fifteen", 0.07), ("bart", np.hypot(0.068, 0.05))])
def test_ncpa_presets_hold_the_papers_small_aberrations(name, rms):
    grid = PupilGrid(128, 8.0)
    ncpa = NCPA.from_config(ncpa_preset(name), grid)
    inside = grid.r < 4.0
    assert np.sqrt(np.mean(ncpa.phase[inside] ** 2)) == pytest.approx(rms, rel=0.08)
    scaled = NCPA.from_config(NCPAConfig(ncpa_preset(name).zernike, ncpa_preset(name).fourier, scale=10.0), grid)
    np.testing.assert_allclose(scaled.phase, 10 * ncpa.phase, atol=1e-12)
