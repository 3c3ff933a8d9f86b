"""The runs the experiments are made of: module-level functions, so any executor can ship them.

Each builds a bench (:mod:`simulators`) and the estimator (:mod:`rtfa`) from plain parameters,
runs one of the two loops of :mod:`experiments.loops`, and returns plain arrays and numbers.
"""

from __future__ import annotations

import numpy as np

from experiments import setups
from experiments.loops import CURVE_METHODS, closed_loop, estimate_curve
from rtfa import Accumulator, Integrator, estimate
from simulators import Bench


def _bench_and_basis(seed, strehl, ncpa, zernikes, fourier, planet_contrast, pupil_samples, close_at_frame,
                     wfs=None, detector=None, star_flux=1e10):
    config = setups.bench_config(strehl=strehl, ncpa=ncpa, seed=seed, pupil_samples=pupil_samples,
                                 planet_contrast=planet_contrast, close_at_frame=close_at_frame, wfs=wfs,
                                 detector=detector, star_flux=star_flux)
    bench = Bench(config)
    model = setups.instrument_model(config, bench.pupil, bench.star_photons_per_frame)
    basis = setups.search_basis(model.grid, zernikes, fourier)
    return config, bench, model, basis


def _read_off(results, methods, fa_planet: bool, centre: int):
    """({method: coefficients}, {method: planet contrast}) of the final EstimateResults; PL is the
    AL solve's centre pixel (see :func:`experiments.loops.estimate_curve`), its planet contrast
    only with the FA planet column."""
    coefficients = {m: results["AL"].pixel_coefficients[centre] if m == "PL" else results[m].coefficients
                    for m in methods}
    contrast = {m: r.planet_flux for m, r in results.items()}
    if fa_planet and "PL" in methods:
        contrast["PL"] = float(results["AL"].planet_flux_per_pixel.reshape(-1)[centre])
    return coefficients, contrast


def run_estimate_curve(*, seed: int, strehl: float, ncpa, zernikes, fourier=(), planet_contrast=None,
                       fa_planet: bool = True, form: str = "phase", second_order: bool = False, frames: int = 500,
                       checkpoint: int = 25, methods=CURVE_METHODS, pupil_samples: int = 64, wfs=None,
                       relinearize: int = 0, progress) -> dict:
    """Open-loop estimate (AO closed from frame 0, DM flat): the paper's Sec. 2 runs.

    ``fa_planet`` gives the estimator the FA model's planet column at the box centre (the FA
    of the paper); False is the RTFA model. Returns the curve of :func:`estimate_curve` plus the
    true coefficients, the planet contrast estimated by each method and the AO's control radius.

    ``relinearize`` > 0: the same frames (kept from the first pass) are re-accumulated that many
    times with the model linearised about the previous estimate (:func:`rtfa.estimate`'s
    Gauss-Newton passes), AL and joint each about their own estimate, PL read off the AL pass;
    ``coefficients`` and ``planet_contrast`` are then the last pass's, ``first_pass`` holds the
    paper's one-pass ``coefficients`` and ``planet_contrast``, and the curve (``variance``) stays
    the first pass's.
    """
    config, bench, model, basis = _bench_and_basis(seed, strehl, ncpa, zernikes, fourier, planet_contrast,
                                                   pupil_samples, close_at_frame=0, wfs=wfs)
    planet = setups.planet_offset() if fa_planet else None
    accumulator = Accumulator(model, basis, planet=planet, form=form, second_order=second_order, max_frames=frames)
    # The AO subtracts a correction lag_frames old: frames before that are open loop, not used.
    curve = estimate_curve(bench, accumulator, frames, checkpoint, methods, skip=config.ao.lag_frames,
                           progress=progress, keep_frames=relinearize > 0)
    results = curve.pop("results")
    centre = model.n_pixels // 2
    curve["coefficients"], curve["planet_contrast"] = _read_off(results, methods, fa_planet, centre)
    if relinearize:
        phases, images = curve.pop("wfs_phases"), curve.pop("images")
        curve["first_pass"] = {"coefficients": curve["coefficients"], "planet_contrast": curve["planet_contrast"]}
        results = {m: estimate(model, basis, phases, images, method=m, planet=planet, relinearize=relinearize - 1,
                               operating_point=first.coefficients, form=form, second_order=second_order)
                   for m, first in results.items()}
        curve["coefficients"], curve["planet_contrast"] = _read_off(results, methods, fa_planet, centre)
    curve["true_coefficients"] = setups.true_coefficients(ncpa, zernikes, fourier)
    curve["labels"] = setups.basis_labels(zernikes, fourier)
    curve["control_radius"] = bench.source.ao.control_radius
    return curve


def run_closed_loop(*, seed: int, strehl: float, ncpa, zernikes, fourier=(), planet_contrast=None,
                    fa_planet: bool = False, form: str = "phase", frames: int = 2500, start: int = 100,
                    batch_frames: int = 150, gain: float = 0.8, method: str = "AL", wfs=None, detector=None,
                    star_flux: float = 1e10, weighting: bool = False, pupil_samples: int = 64,
                    progress) -> dict:
    """The FA/RTFA control loop of the paper's Sec. 3 on the bench.

    The AO closes at frame ``start``, where the loop starts: every ``batch_frames`` frames an
    estimate by ``method``, a DM update with gain ``gain`` (paper Eq. 9). ``fa_planet`` True is
    the FA model (planet column at the planet's known position), False the RTFA (Eq. 8).
    Returns :func:`closed_loop`'s record plus the true coefficients and the mean Strehl.
    """
    config, bench, model, basis = _bench_and_basis(seed, strehl, ncpa, zernikes, fourier, planet_contrast,
                                                   pupil_samples, close_at_frame=start, wfs=wfs,
                                                   detector=detector, star_flux=star_flux)
    accumulator = Accumulator(model, basis, planet=setups.planet_offset() if fa_planet else None, form=form,
                              weighting=weighting, max_frames=batch_frames)
    integrator = Integrator(config.optics.wavelength, gain=gain, stroke_limit=config.dm.stroke_limit,
                            batch_frames=batch_frames)
    record = closed_loop(bench, accumulator, integrator, frames, start, method, ao_closes_at=start,
                         progress=progress)
    record["true_coefficients"] = setups.true_coefficients(ncpa, zernikes, fourier)
    record["labels"] = setups.basis_labels(zernikes, fourier)
    record["star_photons_per_frame"] = bench.star_photons_per_frame
    record["pupil"] = np.asarray(bench.pupil)
    return record
