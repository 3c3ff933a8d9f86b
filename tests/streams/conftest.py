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


@pytest.fixture(params=["compiled", "python"], autouse=True)
def code_path(request, monkeypatch):
    """Run every stream test twice: with the compiled hot paths of write and read
    (streams/_fastpath.c) and with the pure-Python ones, here and in the helper processes."""
    if request.param == "python" and request.node.get_closest_marker("extension_api"):
        pytest.skip("calls the extension itself (or compares it with the Python path)")
    if request.param == "compiled":
        if stream_module._fastpath is None:
            pytest.skip("streams._fastpath is not built here (no C compiler or Python headers "
                        f"at install) or {stream_module.NO_EXTENSION_ENV} is set")
        monkeypatch.delenv(stream_module.NO_EXTENSION_ENV, raising=False)
    else:
        monkeypatch.setattr(stream_module, "_fastpath", None)
        monkeypatch.setenv(stream_module.NO_EXTENSION_ENV, "1")
    return request.param
