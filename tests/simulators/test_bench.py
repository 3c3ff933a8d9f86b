"""The single-process Bench: frame numbering and time, determinism, DM correction, truth outputs."""

import subprocess
import sys

import numpy as np
import pytest

from rtfa.optics import circular_aperture, PupilGrid, strehl_from_pupil, wavenumber
from simulators.bench import Bench
from simulators.config import (AOConfig, BenchConfig, CameraConfig, DetectorConfig, WFSConfig, ncpa_preset,
                               planet_preset)


def config(**changes):
    base = dict(ao=AOConfig(control_radius=8.0, close_at_frame=2), ncpa=ncpa_preset("z43-46"),
                camera=CameraConfig(planets=planet_preset("control")), epoch=100.0)
    base.update(changes)
    return BenchConfig(**base)


def test_frames_count_from_zero_at_the_time_step_after_the_epoch():
    bench = Bench(config())
    frames = [bench.step() for _ in range(4)]
    assert [f.number for f in frames] == [0, 1, 2, 3]
    assert [f.atime for f in frames] == pytest.approx([100.0, 100.001, 100.002, 100.003])
    np.testing.assert_array_equal(frames[3].measured_phase, frames[3].true_phase)  # ideal WFS
    assert frames[3].image.shape == (64, 64) and np.all(np.isfinite(frames[3].image))
    assert bench.strehl == pytest.approx(float(strehl_from_pupil(frames[3].true_phase, bench.pupil)))
    assert frames[0].true_phase is not frames[1].true_phase


def test_same_seed_is_bit_identical_and_another_seed_is_not():
    noisy = dict(wfs=WFSConfig(noise_rms=0.05), detector=DetectorConfig(model="full", read_noise=2.0))
    runs = [Bench(config(seed=seed, **noisy)) for seed in (3, 3, 4)]
    frames = [[bench.step() for _ in range(12)] for bench in runs]
    for a, b in zip(frames[0], frames[1]):
        assert np.array_equal(a.true_phase, b.true_phase) and np.array_equal(a.measured_phase, b.measured_phase)
        assert np.array_equal(a.image, b.image)
    assert not np.array_equal(frames[0][-1].true_phase, frames[2][-1].true_phase)
    assert not np.array_equal(frames[0][-1].image, frames[2][-1].image)


FRAME_HASH_SCRIPT = """
import hashlib
from simulators.bench import Bench
from simulators.config import BenchConfig
bench = Bench(BenchConfig(seed=0))  # the default bench: AO calibrated on its grid at construction
digest = hashlib.sha256()
for _ in range(150):
    frame = bench.step()
    digest.update(frame.true_phase.tobytes()); digest.update(frame.image.tobytes())
print(digest.hexdigest())
"""


def test_same_seed_is_bit_identical_across_fresh_processes():
    """FFT plans and BLAS paths must not depend on timing: every process gets the same frames."""
    runs = [subprocess.Popen([sys.executable, "-c", FRAME_HASH_SCRIPT], stdout=subprocess.PIPE, text=True)
            for _ in range(4)]
    digests = {run.communicate(timeout=120)[0].strip() for run in runs}
    assert all(run.returncode == 0 for run in runs)
    assert len(digests) == 1, digests


def test_the_pupil_is_the_shared_circular_aperture():
    bench = Bench(config())
    np.testing.assert_array_equal(bench.pupil, circular_aperture(PupilGrid(64, 8.0)))
    assert bench.star_photons_per_frame == pytest.approx(1e10 * np.pi * 16, rel=1e-3)


def test_a_dm_matching_the_ncpa_removes_it_from_the_science_path_only():
    reference = Bench(config(ncpa=ncpa_preset("none")))
    bench = Bench(config())
    bench.set_dm(bench.ncpa_phase / wavenumber(1.6e-6))
    assert np.max(np.abs(bench.residual_ncpa_phase)) < 1e-12
    for _ in range(3):
        a, b = reference.step(), bench.step()
    np.testing.assert_array_equal(a.true_phase, b.true_phase)  # the WFS never sees the DM
    np.testing.assert_allclose(b.image, a.image, rtol=1e-6, atol=1e-6 * a.image.max())


def test_bad_dm_commands_are_refused_and_lose_nothing():
    bench = Bench(config())
    good = np.full((64, 64), 1e-8)
    bench.set_dm(good)
    with pytest.raises(ValueError, match="non-finite"):
        bench.set_dm(np.full((64, 64), np.nan))
    np.testing.assert_array_equal(bench.dm_opd, good)
