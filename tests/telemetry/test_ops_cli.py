"""The operator commands, run for real: rtfa ctl, telemetry record/watch, relay get/serve."""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from services import client
from services.control import ControlServer
from services.ops_cli import main
from services.telemetry import TelemetryPublisher
from streams import Stream

from .targets import Integrator


@pytest.fixture
def publishing():
    """A publisher sending state/estimate/counters at ~200 Hz in a thread."""
    pub = TelemetryPublisher("rtfa-worker", "tcp://127.0.0.1:*")
    stop = threading.Event()

    def run():
        i = 0
        while not stop.is_set():
            pub.publish("estimate", {"coefficients": np.full(14, 0.01 * i), "phi_rms": 0.02,
                                     "condition": float("inf")})
            pub.publish("counters", {"frames": i})
            i += 1
            time.sleep(0.005)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    yield pub
    stop.set()
    thread.join(2)
    pub.close()


def test_ctl_prints_the_reply_and_exits_by_outcome(tmp_path, in_thread, capsys):
    target = Integrator(tmp_path / "s.json")
    server = ControlServer("tcp://127.0.0.1:*", target)
    halt = in_thread(server.poll)
    assert main(["ctl", "--address", server.address, "set", "gain", "1.5"]) == 0
    assert json.loads(capsys.readouterr().out)["state"]["gain"] == 1.5 == target.gain
    assert main(["ctl", "--address", server.address, "loop", "shut"]) == 1
    assert "expected 'open' or 'close'" in capsys.readouterr().err
    halt()
    server.close()
    assert main(["ctl", "--address", server.address, "--timeout", "0.2", "status"]) == 2
    assert "no control reply" in capsys.readouterr().err
    assert main(["ctl", "--service", "sim-wfs", "status"]) == 2
    assert "has no control socket" in capsys.readouterr().err


def test_telemetry_record_writes_observatory_ndjson(publishing, tmp_path, capsys):
    path = tmp_path / "telemetry.ndjson"
    assert main(["telemetry", "record", str(path), "--address", publishing.address,
                 "--seconds", "0.6"]) == 0
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(lines) > 10
    assert all(set(line) == {"ts", "prio", "ec", "msg"} and line["prio"] == "TELM"
               for line in lines)
    assert {line["ec"] for line in lines} == {"estimate", "counters"}
    estimate = next(line for line in lines if line["ec"] == "estimate")
    assert estimate["msg"]["service"] == "rtfa-worker"
    assert len(estimate["msg"]["coefficients"]) == 14
    assert estimate["msg"]["condition"] is None          # inf is not JSON: null
    assert estimate["ts"].endswith("Z") and "T" in estimate["ts"]
    assert "recorded" in capsys.readouterr().err


def test_telemetry_watch_lines(publishing, capsys):
    assert main(["telemetry", "watch", "--lines", "--address", publishing.address,
                 "--topics", "counters", "--seconds", "0.5"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out and all(" rtfa-worker  counters  frames=" in line for line in out)


def test_relay_get_saves_frames(shm, tmp_path, in_thread, capsys):
    from services.relay import ImageRelayServer
    cam = Stream.create("cam", (6, 8), "float32")
    server = ImageRelayServer("tcp://127.0.0.1:*", ["cam"], max_rate_hz=100)
    halt = in_thread(server.poll, 5)
    stop = threading.Event()

    def write():
        k = 0
        while not stop.is_set():
            cam.write(np.full((6, 8), k, np.float32))
            k += 1
            time.sleep(0.002)

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    out = tmp_path / "frames.npy"
    try:
        assert main(["relay", "get", "cam", "--address", server.address, "--count", "3",
                     "--out", str(out)]) == 0
    finally:
        stop.set()
        writer.join(2)
        halt()
        server.close()
    frames = np.load(out)
    assert frames.shape == (3, 6, 8) and np.all(np.diff(frames[:, 0, 0]) > 0)
    assert capsys.readouterr().out.count("cnt0=") == 3


def test_relay_serve_is_a_notify_service(shm, tmp_path):
    """``rtfa relay serve`` in its own process: READY=1 on $NOTIFY_SOCKET, frames to a client,
    WATCHDOG=1 at half $WATCHDOG_USEC, STOPPING=1 and exit 0 on SIGTERM."""
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(20)
    cam = Stream.create("cam", (4, 4), "uint16")
    cam.write(np.arange(16, dtype=np.uint16).reshape(4, 4), cnt0=7)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "400000"}
    proc = subprocess.Popen([sys.executable, "-m", "services.ops_cli", "relay", "serve", "cam",
                             "--address", f"tcp://127.0.0.1:{port}"], env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert notify.recv(4096).startswith(b"READY=1\nSTATUS=relaying 1 stream(s)")
        frames = client.relay_get("cam", f"tcp://127.0.0.1:{port}", timeout=10)
        assert frames[0][0]["cnt0"] == 7 and frames[0][1].tolist()[3] == [12, 13, 14, 15]
        assert notify.recv(4096) == b"WATCHDOG=1"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        received = []
        notify.settimeout(0.5)
        try:
            while True:
                received.append(notify.recv(4096))
        except TimeoutError:
            pass
        assert received[-1] == b"STOPPING=1"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stderr.close()
        notify.close()
        cam.close()


def test_endpoints_follow_the_config_else_the_port_plan():
    from services.config import load
    plan = client.telemetry_endpoints()
    assert plan["rtfa-worker"] == "tcp://127.0.0.1:7704" and plan["sim-wfs"].endswith(":7701")
    assert client.control_endpoint("worker") == "tcp://127.0.0.1:7714"
    assert client.control_endpoint("dm-sink") == "tcp://127.0.0.1:7713"
    config = load(None, ["worker.telemetry=tcp://127.0.0.1:9904",
                         "worker.control=tcp://127.0.0.1:9914"])
    assert client.telemetry_endpoints(config) == {"rtfa-worker": "tcp://127.0.0.1:9904"}
    assert client.control_endpoint("rtfa-worker", config) == "tcp://127.0.0.1:9914"
    with pytest.raises(ValueError, match="unknown service 'camera'"):
        client.control_endpoint("camera")
