"""Bad input gets a clear error naming the argument, and loses nothing."""

import numpy as np
import pytest

import rtfa


@pytest.fixture()
def acc(model, basis):
    return rtfa.Accumulator(model, basis, max_frames=20)


def test_wrong_shapes_and_dtypes_name_the_argument(acc, run):
    residuals, images = run
    with pytest.raises(ValueError, match=r"wfs_phase must have shape \(64, 64\), got \(32, 32\)"):
        acc.add(residuals[0][:32, :32], images[0])
    with pytest.raises(ValueError, match=r"frame must have shape \(64, 64\), got \(64, 63\)"):
        acc.add(residuals[0], images[0][:, :63])
    with pytest.raises(TypeError, match="wfs_phase must be a real numeric array.*complex"):
        acc.add(residuals[0].astype(complex), images[0])
    with pytest.raises(TypeError, match="frame must be a real numeric array.*object"):
        acc.add(residuals[0], images[0].astype(object))
    assert acc.frames == 0 and acc.rejected == 0


def test_non_finite_frames_are_rejected_counted_and_harmless(acc, run, basis):
    residuals, images = run
    for t in range(10):
        assert acc.add(residuals[t], images[t])
    before = acc.solve("joint").coefficients
    bad_frame = images[10].copy()
    bad_frame[35, 40] = np.nan
    bad_phase = residuals[10].copy()
    bad_phase[3, 3] = np.inf
    assert acc.add(residuals[10], bad_frame) is False
    assert acc.add(bad_phase, images[10]) is False
    assert acc.rejected == 2 and acc.frames == 10
    result = acc.solve("joint")
    np.testing.assert_array_equal(result.coefficients, before)
    assert np.all(np.isfinite(result.phase))


def test_basis_shape_mismatch(model):
    with pytest.raises(ValueError, match=r"basis must have shape \(K, 64, 64\).*got \(3, 32, 32\)"):
        rtfa.Accumulator(model, np.zeros((3, 32, 32)))


def test_too_few_frames_says_how_many(model, basis, run):
    residuals, images = run
    acc = rtfa.Accumulator(model, basis, planet=(0.0, 3.5), form="complex", max_frames=5)
    with pytest.raises(ValueError, match=r"solve\(method='PL'\) needs at least 1 frames, got 0"):
        acc.solve("PL")
    acc.add(residuals[0], images[0])
    need = acc.min_frames("joint")
    assert need == 2  # 24 common unknowns over 169 pixels, plus one per-pixel u^2
    with pytest.raises(ValueError, match=rf"solve\(method='joint'\) needs at least {need} frames, got 1"):
        acc.solve("joint")
    with pytest.raises(ValueError, match="method must be one of"):
        acc.solve("median")


def test_full_accumulator_refuses_and_keeps_its_frames(model, basis, run):
    residuals, images = run
    acc = rtfa.Accumulator(model, basis, max_frames=3)
    for t in range(3):
        acc.add(residuals[t], images[t])
    with pytest.raises(RuntimeError, match="max_frames=3"):
        acc.add(residuals[3], images[3])
    assert acc.frames == 3


def test_region_outside_the_detector(bench):
    kwargs = dict(bench.model_kwargs(), region_center=(32, 60))
    with pytest.raises(ValueError, match=r"region_center=\(32, 60\).*outside the detector camera_shape=\(64, 64\)"):
        rtfa.InstrumentModel(**kwargs)
    with pytest.raises(ValueError, match="region_size must be a positive odd integer"):
        rtfa.InstrumentModel(**dict(bench.model_kwargs(), region_size=12))


def test_other_bad_settings(bench, model, basis):
    with pytest.raises(ValueError, match="form must be one of"):
        rtfa.Accumulator(model, basis, form="polar")
    with pytest.raises(ValueError, match="second_order=True needs form='phase'"):
        rtfa.Accumulator(model, basis, form="complex", second_order=True)
    with pytest.raises(ValueError, match="planet must be a finite"):
        rtfa.Accumulator(model, basis, planet=(np.nan, 1.0))
    with pytest.raises(ValueError, match="star_photons"):
        rtfa.InstrumentModel(**dict(bench.model_kwargs(), star_photons=0.0))
    with pytest.raises(ValueError, match="precision"):
        rtfa.InstrumentModel(**dict(bench.model_kwargs(), precision="half"))


def test_operating_point_and_relinearize_are_checked(model, basis, run):
    with pytest.raises(ValueError, match=r"operating_point must be \(4,\) real coefficients.*got shape \(3,\)"):
        rtfa.Accumulator(model, basis, operating_point=np.zeros(3))
    with pytest.raises(ValueError, match="operating_point must be.*complex"):
        rtfa.Accumulator(model, basis, operating_point=np.zeros(4, complex))
    with pytest.raises(ValueError, match="operating_point holds non-finite"):
        rtfa.Accumulator(model, basis, operating_point=[0.0, np.nan, 0.0, 0.0])
    residuals, images = run
    with pytest.raises(ValueError, match="relinearize must be an integer >= 0"):
        rtfa.estimate(model, basis, residuals[:5], images[:5], relinearize=-1)
