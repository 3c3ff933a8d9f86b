import sys
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).parent))

from synthetic import SyntheticBench  # noqa: E402

import rtfa  # noqa: E402

TRUE_A = np.array([0.04, -0.03, 0.05, 0.025])  # rad on Noll 43-46: 0.076 rad rms


@pytest.fixture(scope="session")
def bench():
    return SyntheticBench(seed=11)


@pytest.fixture(scope="session")
def basis(bench):
    return bench.zernikes([43, 44, 45, 46])


@pytest.fixture(scope="session")
def model(bench):
    return rtfa.InstrumentModel(**bench.model_kwargs())


@pytest.fixture(scope="session")
def run(bench, basis):
    """300 exact noiseless frames at Strehl ~0.55 with the NCPA TRUE_A on Z43-46."""
    residuals = bench.residual_phases(300)
    ncpa = np.tensordot(TRUE_A, basis, axes=1)
    return residuals, bench.frames(residuals, ncpa)


def relative_error(estimate, truth):
    return float(np.linalg.norm(np.asarray(estimate) - truth) / np.linalg.norm(truth))


@pytest.fixture(scope="module", autouse=True)
def single_blas_thread():
    """The estimator's GEMMs are small: one BLAS thread is fastest and spares the shared cores."""
    with threadpool_limits(1):
        yield
