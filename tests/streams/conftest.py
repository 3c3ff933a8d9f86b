import os
import signal
import subprocess
import sys

import pytest

from streams import stream as stream_module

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


@pytest.fixture(params=["compiled", "python"])
def write_path(request, monkeypatch):
    """Run the test once with Stream.write's compiled publishing step (streams/_publish.c) and
    once with the pure-Python one, here and in the helper processes it starts."""
    if request.param == "compiled":
        if stream_module._publish is None:
            pytest.skip("streams._publish is not built here (no C compiler or Python headers "
                        f"at install) or {stream_module.NO_EXTENSION_ENV} is set")
        monkeypatch.delenv(stream_module.NO_EXTENSION_ENV, raising=False)
    else:
        monkeypatch.setattr(stream_module, "_publish", None)
        monkeypatch.setenv(stream_module.NO_EXTENSION_ENV, "1")
    return request.param
