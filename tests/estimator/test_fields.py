"""The per-frame fields and the intensity model against exact coronagraphic images."""

import numpy as np
import pytest

import rtfa
from rtfa.fields import FieldStack
from rtfa.optics import CoronagraphicImager, MatrixFourierTransform, PerfectCoronagraph, strehl_from_pupil

from conftest import relative_error


def region(model, images):
    return images[..., model.region[0], model.region[1]].reshape(*images.shape[:-2], -1)


@pytest.fixture(scope="module")
def double_fields(bench, basis):
    model = rtfa.InstrumentModel(**bench.model_kwargs(), precision="double")
    return model, FieldStack(model, np.concatenate([np.ones((1, 64, 64)), basis]))


def test_synthetic_run_has_the_control_case_strehl(bench, run):
    residuals, _ = run
    assert 0.45 < strehl_from_pupil(residuals, bench.pupil).mean() < 0.65


def test_e0_and_ek_match_exact_coronagraphic_fields(bench, basis, double_fields):
    model, stack = double_fields
    phase = bench.residual_phases(1)[0]
    fields = stack.compute(phase)
    carrier = bench.amplitude * bench.pupil * np.exp(1j * phase)
    exact0 = region(model, bench.imager.forward(carrier))
    np.testing.assert_allclose(fields[0], exact0, rtol=0, atol=1e-10 * np.abs(exact0).max())
    # E_k is the derivative of the field along i psi_k: a central finite difference.
    eps = 1e-4
    plus = region(model, bench.imager.forward(carrier * np.exp(1j * eps * basis[2])))
    minus = region(model, bench.imager.forward(carrier * np.exp(-1j * eps * basis[2])))
    derivative = (plus - minus) / (2j * eps)
    assert relative_error(fields[3], derivative) < 1e-6


def test_fields_written_into_a_given_buffer(bench, model, basis):
    stack = FieldStack(model, np.concatenate([np.ones((1, 64, 64)), basis]))
    phase = bench.residual_phases(1)[0]
    expected = stack.compute(phase).copy()
    store = np.zeros((3,) + expected.shape, expected.dtype)
    assert np.shares_memory(stack.compute(phase, out=store[1]), store[1])
    np.testing.assert_array_equal(store[1], expected)
    assert not store[0].any() and not store[2].any()
    with pytest.raises(ValueError, match="C-contiguous complex64 array of shape"):
        stack.compute(phase, out=store[:, 0])
    with pytest.raises(ValueError, match="complex64"):
        stack.compute(phase, out=np.zeros(expected.shape, np.complex128))


def test_single_precision_fields_agree_with_double(bench, basis, double_fields, model):
    _, double = double_fields
    single = FieldStack(model, np.concatenate([np.ones((1, 64, 64)), basis]))
    phase = bench.residual_phases(1)[0]
    assert single.compute(phase).dtype == np.complex64
    assert relative_error(single.compute(phase), double.compute(phase)) < 1e-5


def test_intensity_model_reproduces_exact_images(bench, basis, double_fields):
    """Paper Eq. 1 (first-order field) vs exact |Cc{P e^{i(phi_r + phi_u)}}|^2 at 0.07 rad rms.

    Measured: the first-order model's error is ~1.05 x the NCPA rms of (I - A) (7% at 0.07 rad,
    not the 1-2% of the reference); keeping the second-order field term brings it to ~0.5%.
    """
    model, stack = double_fields
    pairs = [(k, l) for k in range(4) for l in range(4)]
    second = FieldStack(model, np.stack([basis[k] * basis[l] for k, l in pairs]))
    residuals = bench.residual_phases(40)
    fields = np.array([stack.compute(p).copy() for p in residuals])
    fields2 = np.array([second.compute(p).copy() for p in residuals]).reshape(40, 4, 4, -1)
    direction = np.array([1.0, -0.6, 0.8, 0.5])
    errors = {}
    for rms in (0.02, 0.07):
        a = direction * rms / np.tensordot(direction, basis, axes=1)[bench.pupil > 0.5].std()
        exact = region(model, bench.frames(residuals, np.tensordot(a, basis, axes=1)))
        e0, e1 = fields[:, 0], np.einsum("k,tkp->tp", a, fields[:, 1:])
        e2 = -0.5 * np.einsum("k,l,tklp->tp", a, a, fields2)
        signal = np.sqrt(np.mean((exact - np.abs(e0) ** 2) ** 2))
        first = np.sqrt(np.mean((np.abs(e0 + 1j * e1) ** 2 - exact) ** 2)) / signal
        with_second = np.sqrt(np.mean((np.abs(e0 + 1j * e1 + e2) ** 2 - exact) ** 2)) / signal
        errors[rms] = first
        assert with_second < 0.03
        assert first < 1.5 * rms  # the dropped -phi_u^2/2 term: first order in the NCPA
    assert 2.5 < errors[0.07] / errors[0.02] < 4.5  # it scales linearly with the NCPA


@pytest.mark.parametrize("order", [4, 6])
def test_higher_order_coronagraphs_match_exact_fields(bench, basis, order):
    """Orders 4 and 6 remove 3 and 6 pupil modes: the leak term is then a real matrix product."""
    kwargs = {**bench.model_kwargs(), "coronagraph_order": order, "precision": "double"}
    model = rtfa.InstrumentModel(**kwargs)
    stack = FieldStack(model, np.concatenate([np.ones((1, 64, 64)), basis[:1]]))
    phase = bench.residual_phases(1)[0]
    fields = stack.compute(phase)
    mft = MatrixFourierTransform(bench.grid, (64, 64), (32.0, 32.0), 2.0)
    imager = CoronagraphicImager(PerfectCoronagraph(bench.pupil, order, bench.grid), mft)
    carrier = bench.amplitude * bench.pupil * np.exp(1j * phase)
    for field, modulator in zip(fields, (1.0, basis[0])):
        exact = region(model, imager.forward(carrier * modulator))
        np.testing.assert_allclose(field, exact, rtol=0, atol=1e-10 * np.abs(exact).max())
