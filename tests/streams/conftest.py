import os
import signal
import subprocess
import sys

import pytest

PROCS = os.path.join(os.path.dirname(__file__), "procs.py")


@pytest.fixture
def spawn():
    """Start helper processes (procs.py); every one still running is killed at the end."""
    children = []

    def start(*args):
        proc = subprocess.Popen([sys.executable, PROCS, *map(str, args)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        children.append(proc)
        return proc

    yield start
    for proc in children:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


@pytest.fixture
def expect_line():
    """Assert that a helper process printed ``expected`` (default "ready") as its next line."""
    def check(proc, expected="ready"):
        line = proc.stdout.readline().strip()
        assert line == expected, f"helper said {line!r}; stderr: {proc.stderr.read()}"
    return check
