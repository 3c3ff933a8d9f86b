"""Acceptance of the estimator on the real simulator (simulators.Bench), the paper's control case.

Control case (paper Sec. 2, Fig. 1): NCPA Z43-Z46 (0.068 rad rms), search basis = aberration
basis, AO closed from the start at a mean Strehl of 0.55 (1.6 um), noiseless detector, a 1e-6
planet at (0, +3.5) lambda/D (the box centre), 500 exposures, FA model.
"""

import numpy as np
import pytest

import rtfa
from simulators import (AOConfig, Bench, BenchConfig, CameraConfig, NCPAConfig, WFSConfig, ncpa_preset,
                        planet_preset)
from rtfa.optics import strehl_from_pupil, zernike_basis

from conftest import relative_error

MODES = (43, 44, 45, 46)
REGION_CENTER, REGION_SIZE = (32, 39), 13
SEED = 3


def record(config: BenchConfig, frames: int):
    """Run the bench; drop the first ``lag_frames`` frames (the AO has not acted on them yet)."""
    bench = Bench(config)
    steps = [bench.step() for _ in range(frames + config.ao.lag_frames)][config.ao.lag_frames:]
    pupil, true_phase = bench.pupil, np.array([s.true_phase for s in steps])
    optics = config.optics
    model = rtfa.InstrumentModel(pupil, optics.pupil_diameter, optics.wavelength, optics.pixels_per_lambda_over_d,
                                 optics.camera_shape, optics.star_pixel, REGION_CENTER, REGION_SIZE,
                                 optics.coronagraph_order, bench.star_photons_per_frame)
    return {
        "bench": bench, "model": model, "basis": zernike_basis(bench.camera.grid, MODES),
        "true_phase": true_phase,
        "measured": np.array([s.measured_phase for s in steps]),
        "images": np.array([s.image for s in steps]),
        "strehl": float(strehl_from_pupil(true_phase, pupil).mean()),
        "truth": config.ncpa.scale * np.array([c for _, c in config.ncpa.zernike]),
    }


@pytest.fixture(scope="module")
def control():
    config = BenchConfig(ao=AOConfig(target_strehl=0.55, close_at_frame=0), ncpa=ncpa_preset("z43-46"),
                         camera=CameraConfig(planets=planet_preset("control")), seed=SEED)
    run = record(config, 500)
    run["planet"] = config.camera.planets[0]
    return run


@pytest.fixture(scope="module")
def control_radius(control):
    """The calibrated control radius (cycles/D) of the control case, reused to skip calibration."""
    return control["bench"].source.ao.control_radius


@pytest.fixture(scope="module")
def no_planet(control_radius):
    config = BenchConfig(ao=AOConfig(control_radius=control_radius, close_at_frame=0), ncpa=ncpa_preset("z43-46"),
                         seed=SEED + 1)
    return record(config, 300)


def test_control_case_setup(control):
    assert control["strehl"] == pytest.approx(0.55, abs=0.03)
    assert control["images"].shape == (500, 64, 64)
    assert np.linalg.norm(control["truth"]) == pytest.approx(0.068, abs=0.001)  # rad rms (unit-rms Noll)


@pytest.mark.parametrize("method", ["AL", "joint"])
def test_control_case_recovers_coefficients(control, method):
    """The paper's FA model (complex form, first order), one pass: within 2% (relative norm)."""
    res = rtfa.estimate(control["model"], control["basis"], control["measured"], control["images"], method=method,
                        planet=control["planet"].offset, form="complex")
    assert relative_error(res.coefficients, control["truth"]) < 0.02
    # Phase-only NCPA: no log-amplitude beyond the model's truncation error.
    assert np.linalg.norm(res.complex_coefficients.imag) < 0.05 * np.linalg.norm(control["truth"])


@pytest.mark.parametrize("method", ["AL", "joint"])
def test_control_case_recovers_planet_flux(control, method):
    """Planet within 1% of its 1e-6 contrast with the FA model relinearised once about the first
    estimate. One pass is not enough at this NCPA: see docs/estimator.md (planet flux)."""
    res = rtfa.estimate(control["model"], control["basis"], control["measured"], control["images"], method=method,
                        planet=control["planet"].offset, form="complex", relinearize=1)
    contrast = control["planet"].contrast
    assert res.planet_flux / contrast == pytest.approx(1.0, abs=0.01)
    assert res.planet_photons == pytest.approx(res.planet_flux * control["model"].star_photons)
    assert relative_error(res.coefficients, control["truth"]) < 1e-3


def test_rtfa_without_planet_all_methods(no_planet):
    run = no_planet
    acc = rtfa.Accumulator(run["model"], run["basis"], max_frames=300)
    errors = {}
    for t, (phase, image) in enumerate(zip(run["measured"], run["images"]), start=1):
        assert acc.add(phase, image)
        if t in (100, 300):
            errors[t] = {m: relative_error(acc.solve(m).coefficients, run["truth"]) for m in ("PL", "AL", "joint")}
    assert errors[300]["AL"] < 0.02 and errors[300]["joint"] < 0.02
    assert errors[300]["PL"] < 0.1  # one pixel alone: noisier, still in the right place
    for t in errors:  # joint at least as accurate as AL at equal T
        assert errors[t]["joint"] <= errors[t]["AL"]


def model_error(acc: rtfa.Accumulator, truth: np.ndarray) -> float:
    """rms of (I - model) over rms of (I - A), the model evaluated at the true coefficients."""
    snap = acc.snapshot()
    form = acc.form
    k, l = form.products[:, 0], form.products[:, 1]
    x = np.concatenate([truth, truth if form.form == "complex" else [], truth[k] * truth[l]])
    predicted = np.real(snap.rows.astype(np.complex128) @ x)
    return float(np.linalg.norm(snap.y - predicted) / np.linalg.norm(snap.y))


def test_intensity_model_against_exact_frames(control_radius):
    """A + a^H b + b^H a + a^H C a against the bench's exact |Cc{P e^{i(phi_r + phi_u)}}|^2 at
    0.07 rad rms NCPA: the paper's first-order model misses the -phi_u^2/2 field term (error
    ~ NCPA rms); with it kept (second_order=True) the error is within 3% of (I - A)."""
    preset = ncpa_preset("z43-46")
    scale = 0.07 / np.linalg.norm([c for _, c in preset.zernike])
    config = BenchConfig(ao=AOConfig(control_radius=control_radius, close_at_frame=0),
                         ncpa=NCPAConfig(zernike=preset.zernike, scale=scale), seed=SEED + 2)
    run = record(config, 40)
    assert np.linalg.norm(run["truth"]) == pytest.approx(0.07)
    errors = {}
    for name, options in {"complex": dict(form="complex"), "phase": {}, "second": dict(second_order=True)}.items():
        acc = rtfa.Accumulator(run["model"], run["basis"], max_frames=40, **options)
        for phase, image in zip(run["measured"], run["images"]):
            acc.add(phase, image)
        errors[name] = model_error(acc, run["truth"])
    assert errors["complex"] == pytest.approx(errors["phase"], rel=1e-3)  # the same model, two forms
    assert 0.6 * 0.07 < errors["phase"] < 1.5 * 0.07  # first order: ~ the NCPA rms in rad
    assert errors["second"] < 0.03
    assert errors["second"] < 0.2 * errors["phase"]


def test_double_wfs_gain_halves_the_estimate(control_radius):
    """A WFS reporting 2 phi_r (the simulator's optical gain): the model's probe field E_0
    doubles while the NCPA fields E_k are dominated by their static part, so the estimate's
    response to the NCPA halves: a_hat = a / 2 (1 + O(sigma_r)) + b. The offset b does not depend
    on a: it is the mis-modelled AO halo |E_0'|^2 = 4 |E_0|^2 leaking into the fit, measured here
    with no NCPA on the same atmosphere. First order in phi_r: at Strehl ~0.97 the response is
    0.54; at the control case's 0.55 it does not halve at all (docs/estimator.md)."""
    estimates = {}
    for name, ncpa in (("ncpa", ncpa_preset("z43-46")), ("none", ncpa_preset("none"))):
        config = BenchConfig(ao=AOConfig(control_radius=16.0, close_at_frame=0), ncpa=ncpa,
                             wfs=WFSConfig(optical_gain=2.0), seed=SEED + 3)
        run = record(config, 300)
        assert run["strehl"] > 0.95
        np.testing.assert_allclose(run["measured"], 2.0 * run["true_phase"])  # the ideal WFS, gain 2
        estimates[name] = {key: rtfa.estimate(run["model"], run["basis"], run[key], run["images"],
                                              method="joint").coefficients for key in ("true_phase", "measured")}
    truth = np.array([c for _, c in ncpa_preset("z43-46").zernike])
    unit = estimates["ncpa"]["true_phase"]
    assert relative_error(unit, truth) < 0.02
    assert np.linalg.norm(estimates["none"]["true_phase"]) < 1e-3 * np.linalg.norm(truth)
    response = (estimates["ncpa"]["measured"] - estimates["none"]["measured"]) / truth
    np.testing.assert_allclose(response, 0.5, atol=0.07)
