"""PL, AL and joint solves on exact synthetic frames (no simulator), both forms."""

import numpy as np
import pytest

import rtfa
from rtfa.regression import RegressionForm
from rtfa.solvers import _consistency, _ridge_solve, solve_fields

from conftest import TRUE_A, relative_error
from synthetic import SyntheticBench


def accumulate(model, basis, run, frames=300, **options):
    residuals, images = run
    acc = rtfa.Accumulator(model, basis, max_frames=frames, **options)
    for phase, image in zip(residuals[:frames], images[:frames]):
        assert acc.add(phase, image)
    return acc


@pytest.fixture(scope="module")
def phase_acc(model, basis, run):
    return accumulate(model, basis, run)


@pytest.fixture(scope="module")
def second_order_acc(model, basis, run):
    return accumulate(model, basis, run, second_order=True)


@pytest.mark.parametrize("method", ["PL", "AL", "joint"])
def test_rtfa_phase_form_recovers_coefficients(phase_acc, method):
    res = phase_acc.solve(method)
    # The first-order (paper) model biases the estimate by ~the NCPA rms (0.076 rad here).
    assert relative_error(res.coefficients, TRUE_A) < 0.05
    assert res.planet_flux is None and res.frames == 300 and res.method == method
    assert np.isfinite(res.condition_number) and res.condition_number >= 1
    assert res.phase.shape == (64, 64)
    np.testing.assert_allclose(res.phase, np.tensordot(res.coefficients, phase_acc.basis, axes=1))


def test_second_order_term_removes_most_of_the_bias(phase_acc, second_order_acc):
    for method in ("AL", "joint"):
        first = relative_error(phase_acc.solve(method).coefficients, TRUE_A)
        second = relative_error(second_order_acc.solve(method).coefficients, TRUE_A)
        assert second < 0.012 and second < 0.6 * first


def test_joint_is_at_least_as_accurate_as_al(second_order_acc):
    al = relative_error(second_order_acc.solve("AL").coefficients, TRUE_A)
    joint = relative_error(second_order_acc.solve("joint").coefficients, TRUE_A)
    assert joint <= al * 1.05


def test_complex_form_is_the_papers_system_and_self_consistent(model, basis, run, phase_acc):
    acc = accumulate(model, basis, run, frames=200, form="complex")
    assert acc.n_unknowns == 2 * 4 + 16
    res = acc.solve("AL")
    assert res.form == "complex" and res.complex_coefficients.dtype == np.complex128
    assert relative_error(res.coefficients, TRUE_A) < 0.05
    assert relative_error(res.coefficients, TRUE_A) < 0.03          # 1.8 % measured
    assert res.consistency["product_mismatch"] < 0.3                 # 0.21: AL's products are loose
    # A phase-only NCPA: the log-amplitude part is small compared with the phase.
    assert np.linalg.norm(res.complex_coefficients.imag) < 0.2 * np.linalg.norm(TRUE_A)


def test_consistency_check_can_fail():
    form = RegressionForm(2, "complex", planet=True)
    a = np.array([0.1 + 0.01j, -0.05])
    good = np.concatenate([[1e-6], a, np.conj(a), [np.conj(a[k]) * a[l] for k, l in form.products]])
    assert _consistency(form, good)["product_mismatch"] < 1e-12
    bad = good.copy()
    bad[form.product_columns[0]] += 0.05j
    assert _consistency(form, bad)["product_mismatch"] > 0.1


@pytest.mark.parametrize("form_name, planet, second_order", [("phase", True, True), ("phase", False, False),
                                                           ("complex", True, False)])
def test_rows_are_the_papers_h_of_the_fields(form_name, planet, second_order):
    """h from the fields (F, T, P), checked pair by pair against the definitions: phase form
    [|E_p|^2, 2 Re(i conj(E_0) E_k), (2 - d_kl) Re(conj(E_k) E_l) - (2 - d_kl) Re(conj(E_0) E_kl)];
    complex form [|E_p|^2, i conj(E_0) E_k, its conjugate, conj(E_k) E_l]."""
    k = 3
    form = RegressionForm(k, form_name, planet=planet, second_order=second_order)
    n_fields = 1 + k + planet + (len(form.products) if second_order else 0)
    rng = np.random.default_rng(3)
    fields = rng.standard_normal((n_fields, 5, 7)) + 1j * rng.standard_normal((n_fields, 5, 7))
    rows = form.rows(fields)
    assert rows.shape == (form.n_unknowns, 5, 7) and rows.dtype == form.dtype
    e0 = fields[0]
    if planet:
        np.testing.assert_allclose(rows[form.planet_column], np.abs(fields[form.planet_field]) ** 2)
    for j, column in enumerate(form.linear_columns):
        cross = 1j * np.conj(e0) * fields[1 + j]
        np.testing.assert_allclose(rows[column], 2 * cross.real if form_name == "phase" else cross)
        if form_name == "complex":
            np.testing.assert_allclose(rows[form.conjugate_columns[j]], np.conj(cross))
    for n, ((kk, ll), column) in enumerate(zip(form.products, form.product_columns)):
        product = np.conj(fields[1 + kk]) * fields[1 + ll]
        if form_name == "complex":
            np.testing.assert_allclose(rows[column], product)
            continue
        expected = (2 - (kk == ll)) * product.real
        if second_order:
            expected -= (2 - (kk == ll)) * np.real(np.conj(e0) * fields[1 + k + planet + n])
        np.testing.assert_allclose(rows[column], expected, atol=1e-12)


@pytest.mark.parametrize("planet, quadratic", [(True, True), (False, True), (True, False)])
def test_real_rows_give_the_complex_rows_intensity_on_conjugate_symmetric_unknowns(planet, quadratic):
    """h_r . x_r = h . x for every real x_r and x = from_real(x_r), which is conjugate-symmetric
    (x_a* = conj(x_a), x_lk = conj(x_kl), u^2 and x_kk real)."""
    k = 3
    form = RegressionForm(k, "complex", planet=planet, quadratic=quadratic)
    rng = np.random.default_rng(5)
    fields = rng.standard_normal((1 + k + planet, 6, 4)) + 1j * rng.standard_normal((1 + k + planet, 6, 4))
    x_real = rng.standard_normal(form.n_unknowns)
    x = form.from_real(x_real)
    assert np.array_equal(x[form.conjugate_columns], np.conj(x[form.linear_columns]))
    if planet:
        assert x[form.planet_column].imag == 0
    if quadratic:
        products = x[form.product_columns].reshape(k, k)
        assert np.array_equal(products, products.conj().T)
    intensity = np.tensordot(x, form.rows(fields), axes=1)
    np.testing.assert_allclose(intensity.imag, 0, atol=1e-12)
    np.testing.assert_allclose(np.tensordot(x_real, form.real_rows(fields), axes=1), intensity.real, atol=1e-12)


@pytest.mark.parametrize("frames", [40, 12], ids=["overdetermined", "underdetermined"])
def test_complex_least_squares_is_conjugate_symmetric_and_is_what_the_real_solve_returns(frames):
    """frazin-model.md: with real y, complex least squares returns x_a* = conj(x_a), real u^2 and
    real diagonal products. Checked with numpy's complex lstsq on the paper's complex rows (the
    minimum-norm one on equilibrated columns when underdetermined), against the solver's PL
    solution of the same pixels, solved in the real parameterisation."""
    k, n_pix = 3, 5
    form = RegressionForm(k, "complex", planet=True)
    rng = np.random.default_rng(11)
    fields = rng.standard_normal((n_pix, frames, 2 + k)) + 1j * rng.standard_normal((n_pix, frames, 2 + k))
    y = rng.standard_normal((n_pix, frames))
    rows = np.moveaxis(form.rows(np.moveaxis(fields, -1, 0)), 0, -1)  # (P, T, U) complex
    scale = np.sqrt(np.mean(np.abs(rows) ** 2, axis=(0, 1)))  # the solver's equilibration
    reference = np.array([np.linalg.lstsq(h / scale, target.astype(complex), rcond=None)[0] / scale
                          for h, target in zip(rows, y)])
    np.testing.assert_allclose(reference[:, form.conjugate_columns], np.conj(reference[:, form.linear_columns]),
                               atol=1e-9 * np.abs(reference).max())
    np.testing.assert_allclose(reference[:, form.planet_column].imag, 0, atol=1e-9 * np.abs(reference).max())
    diagonal = form.product_columns[form.products[:, 0] == form.products[:, 1]]
    np.testing.assert_allclose(reference[:, diagonal].imag, 0, atol=1e-9 * np.abs(reference).max())
    _, x_pix, _, _, under = solve_fields(form, fields, y, np.zeros_like(y), "PL")
    assert under == (frames < form.n_unknowns)
    np.testing.assert_allclose(x_pix, reference, rtol=0, atol=1e-5 * np.abs(reference).max())


def test_relinearizing_the_complex_form_recovers_the_amplitude_too(bench, basis, model):
    """A phase and amplitude NCPA (complex a): each relinearisation of the complex form starts
    from the complex estimate (the amplitude included), so the truncation error falls for both
    parts: 2.4 % -> 1e-5 for Im a in one pass (it used to restart from Re a alone)."""
    residuals = bench.residual_phases(300)
    truth = TRUE_A + 1j * np.array([0.02, -0.01, 0.0, 0.015])          # Im a = -log-amplitude
    images = bench.frames(residuals, np.tensordot(truth, basis, axes=1))
    one = rtfa.estimate(model, basis, residuals, images, method="joint", form="complex")
    again = rtfa.estimate(model, basis, residuals, images, method="joint", form="complex",
                          relinearize=1)
    assert relative_error(one.complex_coefficients.imag, truth.imag) > 0.01
    assert relative_error(again.complex_coefficients.imag, truth.imag) < 1e-4
    assert relative_error(again.coefficients, truth.real) < 1e-4
    with pytest.raises(ValueError, match="complex only with form='complex'"):
        rtfa.Accumulator(model, basis, operating_point=truth)


def test_log_amplitude_sign(bench, basis, model):
    """A pure amplitude aberration P e^{chi}: the complex form returns Im(a) = -chi."""
    residuals = bench.residual_phases(150)
    chi = np.array([0.0, 0.03, 0.0, -0.02])
    field = bench.amplitude * bench.pupil * np.exp(1j * residuals + np.tensordot(chi, basis, axes=1))
    images = np.abs(bench.imager.forward(field)) ** 2
    res = rtfa.estimate(model, basis, residuals, images, method="joint", form="complex")
    assert relative_error(-res.complex_coefficients.imag, chi) < 0.05
    assert np.abs(res.coefficients).max() < 0.05 * np.abs(chi).max()
    np.testing.assert_allclose(res.log_amplitude, np.tensordot(-res.complex_coefficients.imag, basis, axes=1))


def test_linear_only_form(model, basis, run):
    acc = accumulate(model, basis, run, frames=200, quadratic=False)
    assert acc.n_unknowns == 4
    res = acc.solve("joint")
    assert relative_error(res.coefficients, TRUE_A) < 0.03   # 1.6 % measured at 200 frames
    assert res.consistency["product_mismatch"] is None


def test_pl_is_minimum_norm_when_underdetermined(phase_acc, model, basis, run):
    acc = accumulate(model, basis, run, frames=5)
    assert acc.n_unknowns == 14
    res = acc.solve("PL")
    assert res.underdetermined and np.all(np.isfinite(res.coefficients))
    with pytest.raises(ValueError, match="pixel"):
        acc.solve("PL", pixel=169)
    # Minimum-norm: the per-pixel solution lies in the row space of that pixel's rows.
    rows = acc.snapshot().rows[model.n_pixels // 2].astype(np.float64)
    scale = np.sqrt(np.mean(np.abs(acc.snapshot().rows.astype(np.float64)) ** 2, axis=(0, 1)))
    scaled_x = res.unknowns[model.n_pixels // 2] * scale
    projector = np.linalg.pinv(rows / scale) @ (rows / scale)
    assert relative_error(projector @ scaled_x, scaled_x) < 1e-4


def test_photon_noise_weighting(bench, basis, model, run):
    residuals, images = run
    noisy = np.random.default_rng(5).poisson(images[:300] * 1e-4).astype(float) / 1e-4
    plain = rtfa.estimate(model, basis, residuals[:300], noisy, method="joint")
    weighted = rtfa.estimate(model, basis, residuals[:300], noisy, method="joint", weighting=True)
    assert relative_error(weighted.coefficients, TRUE_A) < 0.08
    assert relative_error(weighted.coefficients, TRUE_A) < relative_error(plain.coefficients, TRUE_A) + 0.02


def test_weighting_beats_plain_least_squares_when_photon_noise_dominates():
    """Frames that follow the model exactly plus Poisson noise (4e6 photons per frame, a few
    photons in the dark pixels): weights 1/Var(y) must help, as the Gauss-Markov theorem says."""
    bench = SyntheticBench(star_photons=4e6, seed=11)
    basis = bench.zernikes([43, 44, 45, 46])
    model = rtfa.InstrumentModel(**bench.model_kwargs(), precision="double")
    residuals = bench.residual_phases(300)
    acc = rtfa.Accumulator(model, basis, max_frames=300)
    for phase, image in zip(residuals, bench.frames(residuals, np.tensordot(TRUE_A, basis, axes=1))):
        acc.add(phase, image)
    snap, form = acc.snapshot(), acc.form
    x = np.concatenate([TRUE_A, [TRUE_A[k] * TRUE_A[l] for k, l in form.products]])
    exact = np.maximum(snap.model_intensity + snap.rows @ x, 0.0)        # (P, T) photons
    errors = {False: [], True: []}
    for seed in range(2):
        y = np.random.default_rng(seed).poisson(exact) - snap.model_intensity
        for weighting in errors:
            solved = solve_fields(form, snap.fields, y, snap.model_intensity, "joint", weighting)[0]
            errors[weighting].append(relative_error(solved[form.linear_columns], TRUE_A))
    assert np.mean(errors[True]) < 0.7 * np.mean(errors[False]), errors


def test_weighting_does_not_depend_on_the_flux_of_noiseless_frames():
    """Weights 1/I scale with the flux, so on noiseless frames the weighted estimate is the same
    at any flux. It was not: at 4e11 photons per frame a few dozen rows the first solve
    predicted below zero took weight 1 (the floor) against ~1e-7 for the rest, and the weighted
    second-order estimate was 7.8 % off instead of 1 %."""
    errors = []
    for flux in (4e7, 4e11):
        bench = SyntheticBench(star_photons=flux, seed=11)
        basis = bench.zernikes([43, 44, 45, 46])
        model = rtfa.InstrumentModel(**bench.model_kwargs())
        residuals = bench.residual_phases(300)
        images = bench.frames(residuals, np.tensordot(TRUE_A, basis, axes=1))
        result = rtfa.estimate(model, basis, residuals, images, method="joint", second_order=True,
                               weighting=True)
        errors.append(relative_error(result.coefficients, TRUE_A))
    assert errors[1] == pytest.approx(errors[0], rel=0.05) and errors[1] < 0.02, errors


def test_fa_planet_column_recovers_contrast(bench, basis, model):
    residuals = bench.residual_phases(300)
    planet, contrast = (0.0, 3.5), 1e-4
    ncpa = np.tensordot(TRUE_A, basis, axes=1)
    images = bench.frames(residuals, ncpa, planet=planet, contrast=contrast)
    res = rtfa.estimate(model, basis, residuals, images, method="joint", planet=planet, second_order=True)
    assert abs(res.planet_flux / contrast - 1) < 0.02
    assert res.planet_photons == pytest.approx(res.planet_flux * bench.star_photons)
    assert res.planet_flux_per_pixel.shape == (13, 13)
    assert relative_error(res.coefficients, TRUE_A) < 0.02


def test_pl_reports_its_own_pixels_planet_residual_and_condition(bench, basis, model):
    """PL is one pixel alone (paper Sec. 2): its planet flux, residual and condition number are
    that pixel's, not combinations over the box (AL's)."""
    residuals = bench.residual_phases(60)
    images = bench.frames(residuals, np.tensordot(TRUE_A, basis, axes=1), planet=(0.0, 3.5),
                          contrast=1e-4)
    acc = rtfa.Accumulator(model, basis, planet=(0.0, 3.5), max_frames=60)
    for phase, image in zip(residuals, images):
        acc.add(phase, image)
    al = acc.solve("AL")
    squares, conds = [], []
    for pixel in range(model.n_pixels):
        pl = acc.solve("PL", pixel=pixel)
        assert pl.planet_flux == pl.planet_flux_per_pixel.ravel()[pixel]
        np.testing.assert_array_equal(pl.coefficients, pl.pixel_coefficients[pixel])
        squares.append(pl.residual_rms**2)
        conds.append(pl.condition_number)
    assert np.mean(squares) == pytest.approx(al.residual_rms**2, rel=1e-9)  # AL's is all rows
    assert max(conds) == al.condition_number and min(conds) < al.condition_number


def test_snapshot_is_independent_of_later_adds(model, basis, run):
    residuals, images = run
    acc = accumulate(model, basis, run, frames=60)
    snap = acc.snapshot()
    before = snap.solve("joint").coefficients
    acc.reset()
    for phase, image in zip(residuals[100:160], images[100:160]):
        acc.add(phase, image)
    np.testing.assert_array_equal(snap.solve("joint").coefficients, before)
    assert not np.allclose(acc.solve("joint").coefficients, before)


def test_operating_point_at_the_truth_leaves_no_increment(model, basis, run):
    """Linearised about the true NCPA, the increment is ~0 and the result is the truth: the
    operating point enters every field as exp(i phi_0), not as an offset added afterwards."""
    acc = accumulate(model, basis, run, frames=100, operating_point=TRUE_A)
    res = acc.solve("joint")
    assert relative_error(res.coefficients, TRUE_A) < 1e-3
    assert np.linalg.norm(res.unknowns[acc.form.linear_columns]) < 1e-3 * np.linalg.norm(TRUE_A)
    np.testing.assert_allclose(res.phase, np.tensordot(res.coefficients, basis, axes=1))


def test_relinearize_removes_the_truncation_bias(model, basis, run):
    residuals, images = run
    first = rtfa.estimate(model, basis, residuals[:200], images[:200], method="AL")
    again = rtfa.estimate(model, basis, residuals[:200], images[:200], method="AL", relinearize=1)
    assert relative_error(first.coefficients, TRUE_A) > 0.01
    assert relative_error(again.coefficients, TRUE_A) < 1e-3


def test_estimate_starts_from_a_given_operating_point(model, basis, run):
    """estimate(..., operating_point=a0) is the accumulator linearised about a0 (the first pass's
    point), and relinearize=1 from it is the second pass about the first's estimate."""
    residuals, images = run
    point = 0.9 * TRUE_A
    first = accumulate(model, basis, run, frames=100, operating_point=point).solve("AL")
    given = rtfa.estimate(model, basis, residuals[:100], images[:100], method="AL", operating_point=point)
    np.testing.assert_array_equal(given.coefficients, first.coefficients)
    second = accumulate(model, basis, run, frames=100, operating_point=first.coefficients).solve("AL")
    again = rtfa.estimate(model, basis, residuals[:100], images[:100], method="AL", operating_point=point,
                          relinearize=1)
    np.testing.assert_array_equal(again.coefficients, second.coefficients)


def fresh_solve(model, basis, run, frames, method, **options):
    return accumulate(model, basis, run, frames=frames, **options).solve(method)


@pytest.mark.parametrize("options", [{"planet": (0.0, 3.5)}, {"form": "complex", "planet": (0.0, 3.5)},
                                     {"weighting": True}], ids=["phase-planet", "complex-planet", "weighted"])
def test_incremental_solves_equal_a_rebuild(model, basis, run, options):
    """Solve at 100 frames, add 50, solve again: the cached normal matrices plus the 50 new
    frames' give what a fresh accumulator of the 150 frames and the snapshot path give."""
    residuals, images = run
    acc = rtfa.Accumulator(model, basis, max_frames=150, **options)
    for phase, image in zip(residuals[:100], images[:100]):
        acc.add(phase, image)
    for method in ("PL", "AL", "joint"):
        acc.solve(method)
    for phase, image in zip(residuals[100:150], images[100:150]):
        acc.add(phase, image)
    assert acc._normal_frames == 100
    for method in ("joint", "AL", "PL"):
        incremental = acc.solve(method)
        assert acc._normal_frames == 150
        for reference in (fresh_solve(model, basis, run, 150, method, **options), acc.snapshot().solve(method)):
            np.testing.assert_allclose(incremental.coefficients, reference.coefficients, rtol=1e-10, atol=0)
            np.testing.assert_allclose(incremental.residual_rms, reference.residual_rms, rtol=1e-8)
            if "planet" in options:
                assert incremental.planet_flux == pytest.approx(reference.planet_flux, rel=1e-10)


def test_reset_clears_the_cached_normal_matrices(model, basis, run):
    residuals, images = run
    acc = accumulate(model, basis, run, frames=120)
    acc.solve("joint")
    acc.reset()
    for phase, image in zip(residuals[150:250], images[150:250]):
        acc.add(phase, image)
    fresh = rtfa.estimate(model, basis, residuals[150:250], images[150:250], method="joint")
    np.testing.assert_allclose(acc.solve("joint").coefficients, fresh.coefficients, rtol=1e-10, atol=0)


def test_snapshot_solve_in_a_thread_while_adds_continue(model, basis, run):
    """The services worker's path: snapshot in the add thread, solve in another while adds go on."""
    from concurrent.futures import ThreadPoolExecutor

    residuals, images = run
    acc = rtfa.Accumulator(model, basis, max_frames=200)
    for phase, image in zip(residuals[:100], images[:100]):
        acc.add(phase, image)
    acc.solve("AL")  # a cache exists: the snapshot must not depend on it
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(acc.snapshot().solve, "joint")
        for phase, image in zip(residuals[100:200], images[100:200]):
            acc.add(phase, image)
        threaded = future.result()
    expected = fresh_solve(model, basis, run, 100, "joint")
    np.testing.assert_allclose(threaded.coefficients, expected.coefficients, rtol=1e-10, atol=0)
    np.testing.assert_allclose(acc.solve("joint").coefficients, fresh_solve(model, basis, run, 200, "joint").coefficients,
                               rtol=1e-10, atol=0)


def test_pixel_coefficients_include_the_operating_point(model, basis, run):
    acc = accumulate(model, basis, run, frames=100, operating_point=0.9 * TRUE_A)
    res = acc.solve("AL")
    np.testing.assert_allclose(res.pixel_coefficients.mean(axis=0), res.coefficients, rtol=1e-12)


def test_a_normal_matrix_that_is_not_positive_definite_is_named():
    """Sums of outer products plus the ridge always are; a corrupted one is refused, named."""
    grams = np.stack([np.eye(3), -np.eye(3)])
    with pytest.raises(np.linalg.LinAlgError, match="normal matrix of system 1 is not positive definite"):
        _ridge_solve(grams, np.ones((2, 3)), np.ones(3))
