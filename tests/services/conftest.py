"""Fixtures for the services tests: private directories, a fast bench config, real processes."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

# A fast bench: fixed AO control radius (no calibration at start), AO closed from frame 0,
# short batches. Everything else is the embedded default (the paper's RTFA loop).
FAST = ["ao.control_radius=13.14", "ao.close_at_frame=0", "algorithm.batch_frames=60",
        "worker.close_loop_at_frame=20"]


@pytest.fixture
def fast():
    """The fast-bench --set overrides."""
    return list(FAST)


class Deployment:
    """Private stream/run/state directories and the --set overrides naming them."""

    def __init__(self, root, extra=()):
        self.shm = root / "shm"
        self.run = root / "run"
        self.state = root / "state"
        self.shm.mkdir()
        self.overrides = [f'streams.dir="{self.shm}"', f'run.run_dir="{self.run}"',
                          f'run.state_dir="{self.state}"', *FAST, *extra]
        self.children = []

    def args(self):
        return [a for o in self.overrides for a in ("--set", o)]

    def start(self, module, *extra, log=None):
        """Start ``python -m module`` with this deployment's overrides."""
        proc = subprocess.Popen([sys.executable, "-m", module, *self.args(), *extra],
                                stdout=subprocess.DEVNULL, stderr=log or subprocess.DEVNULL,
                                env={**os.environ, "MILK_SHM_DIR": str(self.shm)})
        self.children.append(proc)
        return proc

    def status(self, name):
        try:
            return json.loads((self.run / f"{name}.status.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def wait(self, name, predicate, timeout=30.0, what=""):
        """Wait until ``predicate(status)`` holds for service ``name``; the status."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = self.status(name)
            if status and predicate(status):
                return status
            time.sleep(0.05)
        raise AssertionError(f"{name}: {what or predicate} not reached in {timeout} s; "
                             f"last status {self.status(name)}")

    def stop_all(self):
        for proc in reversed(self.children):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@pytest.fixture
def deployment(tmp_path, monkeypatch):
    """A private deployment; every process it started is stopped (then killed) at the end."""
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "shm"))
    d = Deployment(tmp_path)
    yield d
    d.stop_all()
