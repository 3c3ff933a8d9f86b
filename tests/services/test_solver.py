"""The worker's solver child process: same results as an in-process solve, errors named, the
child never outlives its worker."""
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

import rtfa
from services.config import bench_config, load
from services.solver import SolveError, SolverProcess, pack, unpack
from services.worker import instrument_model, search_basis
from simulators.bench import WavefrontSource
from simulators.camera import ScienceCamera
from streams.stream import pid_alive


@pytest.fixture(scope="module")
def snapshot():
    """A real 60-frame batch from the bench (AO closed, DM flat)."""
    config = load(overrides=["ao.control_radius=13.14", "ao.close_at_frame=0"])
    source, camera = WavefrontSource(bench_config(config)), ScienceCamera(bench_config(config))
    accumulator = rtfa.Accumulator(instrument_model(config), search_basis(config), max_frames=60)
    for _ in range(60):
        _, _, true_phase, measured = source.step()
        accumulator.add(measured, camera.image(true_phase, np.zeros((64, 64))))
    return accumulator.snapshot()


@pytest.fixture
def solver():
    s = SolverProcess()
    yield s
    s.close()


def test_pack_keeps_views_strides_and_offsets():
    base = np.arange(4 * 5 * 6 * 700, dtype=np.float32).reshape(4, 5, 6 * 700)
    obj = SimpleNamespace(view=base[1:].transpose(2, 0, 1), small=np.arange(3), tag="x",
                          strided=np.asfortranarray(base[:2].reshape(10, -1))[:, ::2])
    meta, buffers = pack(obj)
    assert obj.view is not None                             # the original is untouched
    rebuilt = unpack(meta, lambda i: np.frombuffer(bytes(buffers[i]), np.uint8).copy())
    np.testing.assert_array_equal(rebuilt.view, obj.view)
    np.testing.assert_array_equal(rebuilt.strided, obj.strided)
    np.testing.assert_array_equal(rebuilt.small, obj.small)
    assert rebuilt.tag == "x" and len(buffers) == 2


@pytest.mark.parametrize("method", ["AL", "PL"])
def test_child_solve_equals_the_in_process_solve(snapshot, solver, method):
    here = snapshot.solve(method)
    there = solver.solve(snapshot, method)
    assert solver.pid != os.getpid() and pid_alive(solver.pid)
    np.testing.assert_array_equal(there.coefficients, here.coefficients)
    np.testing.assert_array_equal(there.phase, here.phase)
    assert there.residual_rms == here.residual_rms and there.method == method


def test_ctrl_c_in_the_workers_terminal_does_not_kill_the_child(snapshot, solver):
    """A terminal's Ctrl-C goes to the whole process group, the child included."""
    solver.solve(snapshot, "joint")                    # serving (past its start-up imports)
    os.kill(solver.pid, signal.SIGINT)
    time.sleep(0.2)
    assert pid_alive(solver.pid)
    np.testing.assert_allclose(solver.solve(snapshot, "AL").coefficients,
                               snapshot.solve("AL").coefficients, rtol=1e-10)


def test_a_failing_solve_is_named_and_the_child_keeps_serving(snapshot, solver):
    with pytest.raises(SolveError, match="ValueError: .*method must be one of"):
        solver.solve(snapshot, "XX")
    assert solver.solve(snapshot, "AL").frames == 60


def test_close_stops_the_child(solver, snapshot):
    solver.solve(snapshot, "AL")
    pid = solver.pid
    solver.close()
    assert not pid_alive(pid) and solver.pid is None


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_the_child_exits_when_its_worker_is_killed():
    code = ("import os, signal, sys; from services.solver import SolverProcess; "
            "s = SolverProcess(); s.start(); print(s.pid, flush=True); "
            "os.kill(os.getpid(), signal.SIGKILL)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=50)
    pid = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 20
    while pid_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not pid_alive(pid)
