"""rtfa: the Real-Time Frazin Algorithm, probe-free NCPA estimation from simultaneous WFS and
science-camera frames (Frazin 2013, ApJ 767:21; Rodack et al.). Pure numpy/scipy, no I/O.

Public API
----------
``InstrumentModel(pupil, pupil_diameter, wavelength, pixels_per_lambda_over_d, camera_shape,
star_pixel, region_center, region_size=13, coronagraph_order=2, star_photons=1.0,
precision="single")``
    Geometry, flux calibration (photons per frame entering the pupil) and the search region.
``Accumulator(model, basis, planet=None, form="phase", quadratic=True, second_order=False,
weighting=False, max_frames=1000, operating_point=None)``
    ``.add(wfs_phase, frame) -> bool`` (False: rejected as non-finite, counted in ``.rejected``),
    ``.frames``, ``.reset()``, ``.snapshot() -> Snapshot``, ``.solve(method, pixel=None)``,
    ``.min_frames(method)``; ``.solve`` (add thread only) is incremental: it caches the normal
    matrices of the frames already reduced. ``planet=(dy, dx)`` in lambda/D gives the FA model with the u^2 i_p
    column; ``planet=None`` the RTFA (paper Eq. 8). ``form="complex"`` is the paper's exact
    x = [u^2; a; a*; {a_k* a_l}]; ``form="phase"`` the real phase-only form.
``Snapshot.solve(method="joint", pixel=None) -> EstimateResult``
    ``method`` is "PL" (one pixel, minimum-norm), "AL" (mean of the per-pixel estimates) or
    "joint" (all pixels, common a, per-pixel u^2).
``EstimateResult``: coefficients, phase, planet_flux (contrast u^2), planet_photons,
    planet_flux_per_pixel, complex_coefficients, log_amplitude, pixel_coefficients,
    condition_number, residual_rms, consistency, underdetermined, method, form, frames, unknowns.
``estimate(model, basis, wfs_phases, frames, method="joint", planet=None, relinearize=0,
**accumulator_options)``
    Batch wrapper; ``relinearize`` extra passes linearise about the previous estimate.
``Integrator(wavelength, gain=0.8, leak=0.0, stroke_limit=None, batch_frames=150, projection=None,
step_limit=None)``
    ``.update(estimate, accumulator=None) -> command`` adds +g phi_hat / k (the DM's OPD enters
    the wavefront with a minus sign, ``rtfa.optics.DM_SIGN``); ``.command``, ``.reset()`` /
    ``.zero()``, ``.batch_ready(acc)``, ``.clipped_fraction``; gain and leak are settable.
``ActuatorProjection(influence_functions, pupil, regularisation=1e-3)``
    ``.fit(opd) -> commands``, ``.surface(commands) -> opd``.

Thread safety: ``add``/``reset``/``snapshot`` from one thread; a ``Snapshot`` is an independent
copy whose ``solve`` may run in another thread while ``add`` continues.
"""

from rtfa.accumulator import Accumulator, Snapshot, estimate
from rtfa.integrator import ActuatorProjection, Integrator
from rtfa.model import InstrumentModel
from rtfa.solvers import EstimateResult

__all__ = [
    "ActuatorProjection",
    "Accumulator",
    "EstimateResult",
    "InstrumentModel",
    "Integrator",
    "Snapshot",
    "estimate",
]
