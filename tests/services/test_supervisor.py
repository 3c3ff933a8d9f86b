"""The supervisor and the operator commands with real processes: rtfa up/status/down, rtfa
service NAME, restart with backoff."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from services.base import State, status_path
from services.config import ConfigError, load
from services.report import TruthNCPA
from services.supervisor import Supervisor
from streams import Stream
from streams.stream import pid_alive

pytestmark = pytest.mark.integration
SERVICES = ("dm-sink", "sim-wfs", "sim-camera", "rtfa-worker")


def _rtfa(deployment, *args, timeout=60):
    """``rtfa ARGS`` (the console script's module) with the deployment's overrides."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args, *deployment.args()],
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "MILK_SHM_DIR": str(deployment.shm)})


@pytest.mark.timeout(150)
def test_up_status_down_with_an_actuator_dm(deployment):
    deployment.overrides += ["sim_wfs.rate_hz=300", "sim_wfs.max_lead=0",
                             'dm.model="actuators"', "dm.n_actuators=32"]
    log_path = deployment.run.parent / "up.log"
    with open(log_path, "w") as log:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", *deployment.args()],
                              stdout=subprocess.DEVNULL, stderr=log,
                              env={**os.environ, "MILK_SHM_DIR": str(deployment.shm)})
    deployment.children.append(up)
    deployment.wait("supervisor", lambda s: s["state"] == State.OPERATING, 90, "OPERATING")
    pids = {n: deployment.status(n)["pid"] for n in SERVICES}
    # dependency order: each service was ready before the next one was started
    lines = [line.split(": ", 1)[1] for line in log_path.read_text().splitlines()
             if " supervisor: " in line]
    for before, after in zip(SERVICES, SERVICES[1:]):
        ready = next(i for i, line in enumerate(lines) if line.startswith(f"{before} is "))
        started = next(i for i, line in enumerate(lines) if line.startswith(f"started {after} "))
        assert ready < started, lines
    initial = TruthNCPA(load(overrides=deployment.overrides))
    deployment.wait("rtfa-worker", lambda s: s["updates"] >= 3, 60, "three updates")

    status = _rtfa(deployment, "status", "--json")
    assert status.returncode == 0, status.stderr
    rows = json.loads(status.stdout)
    assert set(rows) == {"supervisor", *SERVICES}
    assert all(row["running"] for row in rows.values())
    assert rows["rtfa-worker"]["loop_state"] == "closed"
    assert rows["supervisor"]["children"]["rtfa-worker"]["pid"] == pids["rtfa-worker"]
    text = _rtfa(deployment, "status").stdout
    assert "rtfa-worker" in text and "OPERATING" in text

    # the camera sees the actuator DM's surface: the bench's NCPA is being corrected
    combined = Stream.open("dm00disp").latest()[0]
    assert combined.shape == (32, 32) and np.isfinite(combined).all()
    ncpa = initial.variance(initial.residual(np.zeros((32, 32))))
    assert initial.variance(initial.residual(combined)) < ncpa / 3

    down = _rtfa(deployment, "down")
    assert down.returncode == 0 and "stopped supervisor" in down.stdout
    assert up.wait(15) == 0
    assert not any(pid_alive(pid) for pid in pids.values())
    rows = json.loads(_rtfa(deployment, "status", "--json").stdout)
    assert not any(row["running"] for row in rows.values())
    assert rows["rtfa-worker"]["state_name"] in ("SHUTDOWN", "STOPPED")
    again = _rtfa(deployment, "down")
    assert again.returncode == 1 and "no supervisor is running" in again.stderr


@pytest.mark.timeout(120)
def test_rtfa_service_runs_each_service(deployment):
    deployment.overrides += ["sim_wfs.rate_hz=200", "sim_wfs.max_lead=0"]
    env = {**os.environ, "MILK_SHM_DIR": str(deployment.shm)}
    procs, logs = {}, {}
    for name in SERVICES:
        logs[name] = deployment.shm.parent / f"{name}.log"
        with open(logs[name], "w") as log:
            procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", "service", name,
                                            *deployment.args()], stdout=subprocess.DEVNULL,
                                           stderr=log, env=env)
        deployment.children.append(procs[name])
        deployment.wait(name, lambda s: s["state"] in (State.READY, State.OPERATING), 60,
                        f"{name} ready")
    deployment.wait("rtfa-worker", lambda s: s["paired"] > 100, 30, "frames paired")
    for name in reversed(SERVICES):
        procs[name].send_signal(signal.SIGTERM)
        assert procs[name].wait(5) == 0
        assert deployment.status(name)["state_name"] == "SHUTDOWN"
    for name in SERVICES:  # every effective setting is logged at start, the overrides included
        text = logs[name].read_text()
        assert " INFO " + name + ": setting [worker] channel=4 " in text
        assert "[sim_wfs] rate_hz=200.0 max_lead=0 " in text


def test_a_crashing_service_is_restarted_with_growing_backoff_then_given_up(tmp_path):
    config = load(overrides=[f'run.run_dir="{tmp_path}"', "supervisor.restart_backoff_s=0.1",
                             "supervisor.restart_backoff_max_s=0.4", "supervisor.max_restarts=3",
                             'supervisor.services=["sim-camera"]'])
    supervisor = Supervisor(config)
    child = supervisor.children[0]
    child.command = [sys.executable, "-c", "raise SystemExit(7)"]    # a real crashing process
    child.start(supervisor.env)
    starts = [child.started_at]
    with pytest.raises(RuntimeError, match="restarted 3 times: giving up"):
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            supervisor.step()
            if child.started_at != starts[-1]:
                starts.append(child.started_at)
    assert child.restarts == 3 and child.process.returncode == 7
    gaps = np.diff(starts)
    assert len(gaps) == 3
    assert all(gap >= backoff for gap, backoff in zip(gaps, (0.1, 0.2, 0.4)))   # 0.1, 0.2, 0.4 s


def test_a_service_that_stops_cleanly_is_not_restarted(tmp_path):
    """Exit code 0 means it was asked to stop (SIGTERM, `rtfa ctl shutdown`): as systemd's
    Restart=on-failure, the supervisor leaves it stopped; a crash (exit 7 above) is restarted."""
    config = load(overrides=[f'run.run_dir="{tmp_path}"', "supervisor.restart_backoff_s=0.05",
                             'supervisor.services=["sim-camera"]'])
    supervisor = Supervisor(config)
    child = supervisor.children[0]
    child.command = [sys.executable, "-c", "raise SystemExit(0)"]
    child.start(supervisor.env)
    child.process.wait(30)
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        supervisor.step()
    assert child.restarts == 0 and child.finished


def test_the_services_stop_when_their_supervisor_is_killed(tmp_path):
    """SIGKILL of the supervisor (no shutdown runs) must not leave its services running
    unsupervised: each child gets SIGTERM from the kernel when its parent dies."""
    parent = subprocess.Popen(
        [sys.executable, "-c",
         "import os, sys, time\n"
         "from services.supervisor import Child\n"
         "child = Child('sleeper', [sys.executable, '-c', 'import time; time.sleep(60)'])\n"
         "child.start(dict(os.environ))\n"
         "print(child.pid, flush=True)\n"
         "time.sleep(60)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(parent.stdout.readline())
        assert pid_alive(child_pid)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 10
        while pid_alive(child_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not pid_alive(child_pid)
    finally:
        parent.kill()


def test_a_hung_service_is_killed_and_restarted(tmp_path):
    """A service whose status file stops being rewritten (hung, or SIGSTOPped) is killed and
    restarted like a crash."""
    config = load(overrides=[f'run.run_dir="{tmp_path}"', "supervisor.hang_timeout_s=0.5",
                             "run.publish_hz=10", "supervisor.restart_backoff_s=0.05",
                             'supervisor.services=["sim-camera"]'])
    supervisor = Supervisor(config)
    child = supervisor.children[0]
    path = status_path(str(tmp_path), "sim-camera")
    child.command = [sys.executable, "-c",            # publishes once, then hangs
                     "import json, os, time\n"
                     f"open({path!r}, 'w').write(json.dumps({{'pid': os.getpid(), "
                     "'time': time.time(), 'state': 5}))\n"
                     "time.sleep(60)\n"]
    child.start(supervisor.env)
    first = child.pid
    deadline = time.monotonic() + 20
    while child.restarts == 0 and time.monotonic() < deadline:
        supervisor.step()
    assert child.restarts == 1 and child.pid != first and not pid_alive(first)
    child.process.kill()
    with pytest.raises(ConfigError, match="hang_timeout_s: 0.5 s is under three status periods"):
        load(overrides=["supervisor.hang_timeout_s=0.5", "run.publish_hz=1"])
