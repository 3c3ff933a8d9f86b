"""Lifecycle plumbing: PID lock, atomic state, log format, clean signal shutdown."""
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from services.base import LockError, Logger, PidLock, State, lock_holder, read_status
from services.state import load_state, save_state, state_path


def test_pid_lock_refuses_a_second_live_instance(tmp_path):
    first = PidLock(str(tmp_path), "worker-a")
    first.acquire()
    try:
        assert lock_holder(str(tmp_path), "worker-a") == os.getpid()
        with pytest.raises(LockError, match=f"live PID {os.getpid()}"):
            PidLock(str(tmp_path), "worker-a").acquire()
        PidLock(str(tmp_path), "worker-b").acquire()   # another instance name is independent
    finally:
        first.release()
    assert lock_holder(str(tmp_path), "worker-a") is None


def test_stale_pid_file_is_taken_over(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "worker.pid").write_text(f"{dead.pid}\n")     # a crashed process's file
    assert lock_holder(str(tmp_path), "worker") is None
    (tmp_path / "other.pid").write_text("1\n")                  # a PID now running init
    lock = PidLock(str(tmp_path), "other")
    lock.acquire()
    assert (tmp_path / "other.pid").read_text().split()[0] == str(os.getpid())
    lock.release()


def test_state_round_trip_is_atomic(tmp_path):
    path = state_path(str(tmp_path / "state"), "rtfa-worker")
    command = np.linspace(-1e-8, 1e-8, 16).reshape(4, 4)
    save_state(path, {"command": command}, {"loop": {"gain": 0.5, "method": "AL"}})
    save_state(path, {"command": 2 * command}, {"loop": {"gain": 0.4, "method": "joint"}})
    arrays, settings = load_state(path)
    np.testing.assert_array_equal(arrays["command"], 2 * command)
    assert settings == {"loop": {"gain": 0.4, "method": "joint"}}
    assert os.listdir(os.path.dirname(path)) == ["rtfa-worker.state.npz"]   # no temp left
    assert load_state(str(tmp_path / "none.npz")) is None


def test_log_lines_have_utc_timestamp_and_priority(capsys):
    Logger("rtfa-worker").notice("loop closed")
    line = capsys.readouterr().err.strip()
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z NOTICE rtfa-worker: loop closed",
                        line), line
    with pytest.raises(ValueError, match="priority"):
        Logger("x").log("LOUD", "no")


@pytest.mark.integration
@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_service_stops_cleanly_within_two_seconds(deployment, sig):
    proc = deployment.start("services.dm_sink")
    deployment.wait("dm-sink", lambda s: s["state"] == State.OPERATING, what="OPERATING")
    second = deployment.start("services.dm_sink")          # same instance name: refused
    assert second.wait(30) == 3
    t0 = time.monotonic()
    proc.send_signal(sig)
    assert proc.wait(5) == 0
    assert time.monotonic() - t0 < 2.0
    assert read_status(str(deployment.run), "dm-sink")["state_name"] == "SHUTDOWN"
    assert lock_holder(str(deployment.run), "dm-sink") is None


def _fifo_allowed():
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_rt_priority_makes_the_service_fifo(deployment):
    if not _fifo_allowed():
        pytest.skip("SCHED_FIFO is not permitted here")
    proc = deployment.start("services.dm_sink", "--set", "run.rt_priority=10")
    deployment.wait("dm-sink", lambda s: s["state"] == State.OPERATING, what="OPERATING")
    assert os.sched_getscheduler(proc.pid) == os.SCHED_FIFO
    assert os.sched_getparam(proc.pid).sched_priority == 10


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_cpus_pin_a_service_and_a_list_of_no_allowed_cpu_fails_at_configure(deployment):
    cpu = max(os.sched_getaffinity(0))
    proc = deployment.start("services.dm_sink", "--set", f'cpus.dm_sink="{cpu}"')
    deployment.wait("dm-sink", lambda s: s["state"] == State.OPERATING, what="OPERATING")
    assert os.sched_getaffinity(proc.pid) == {cpu}
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(5) == 0
    bad = subprocess.run([sys.executable, "-m", "services.dm_sink", *deployment.args(), "--set",
                          'cpus.dm_sink="4095"'], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert "cpus.dm_sink = '4095'" in bad.stderr and "allows CPUs" in bad.stderr


def test_a_run_dir_that_cannot_be_made_is_a_clear_exit_2(tmp_path):
    """/run/rtfa missing and not creatable (no RuntimeDirectory=): a message naming the
    setting, exit 2 (the units do not restart it), not a traceback."""
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    bad = subprocess.run([sys.executable, "-m", "services.dm_sink", "--set",
                          f'run.run_dir="{not_a_dir}/run"'], capture_output=True, text=True,
                         timeout=60, env={**os.environ, "MILK_SHM_DIR": str(tmp_path)})
    assert bad.returncode == 2
    assert "run.run_dir: cannot make the instance lock" in bad.stderr
    assert "Traceback" not in bad.stderr


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_pinned_workers_solver_gets_the_cpus_the_worker_was_started_on_not_the_machines():
    """Started on one CPU (taskset, systemd CPUAffinity=), the solver must not be offered others."""
    cpu = max(os.sched_getaffinity(0))
    probe = ("from services.config import CpusConfig; from services.worker import solver_cpus; "
             f"print(sorted(solver_cpus(CpusConfig(worker='{cpu}'))))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         timeout=60, preexec_fn=lambda: os.sched_setaffinity(0, {cpu}))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"[{cpu}]"


def test_a_pinned_workers_solver_may_use_any_cpu_unless_cpus_solver_pins_it():
    from services.config import CpusConfig
    from services.solver import SolverProcess
    from services.worker import solver_cpus
    assert solver_cpus(CpusConfig()) is None
    assert solver_cpus(CpusConfig(worker="0")) == os.sched_getaffinity(0)
    cpu = min(os.sched_getaffinity(0))
    assert solver_cpus(CpusConfig(worker="0", solver=str(cpu))) == {cpu}
    solver = SolverProcess(cpus={cpu})
    try:
        solver.start()
        assert os.sched_getaffinity(solver.pid) == {cpu}
    finally:
        solver.close()


def test_background_work_of_a_fifo_loop_runs_below_it_and_solves_at_normal_priority():
    from concurrent.futures import ThreadPoolExecutor

    from services.base import background_priority
    from services.solver import SolverProcess
    if not _fifo_allowed():
        pytest.skip("SCHED_FIFO is not permitted here")
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))   # this thread: a frame loop
    solver = SolverProcess()
    try:
        with ThreadPoolExecutor(1, initializer=background_priority) as pool:
            policy = pool.submit(lambda: (os.sched_getscheduler(0),
                                          os.sched_getparam(0).sched_priority)).result()
        assert policy == (os.SCHED_FIFO, 4)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        with ThreadPoolExecutor(1, initializer=background_priority) as pool:
            assert pool.submit(os.sched_getscheduler, 0).result() == os.SCHED_OTHER
        solver.start()                      # spawned at normal priority, never FIFO
        assert os.sched_getscheduler(solver.pid) == os.SCHED_OTHER
        assert os.sched_getscheduler(0) == os.SCHED_FIFO       # the caller's policy is back
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        solver.close()


def test_default_run_dir_is_the_runtime_dir_else_tmpfs(monkeypatch, tmp_path):
    from services.base import default_run_dir
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert default_run_dir() == str(tmp_path / "rtfa")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    tmpfs = os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK)
    assert default_run_dir() == f"{'/dev/shm' if tmpfs else '/tmp'}/rtfa-{os.getuid()}"
