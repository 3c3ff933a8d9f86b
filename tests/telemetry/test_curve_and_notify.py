"""CURVE: unauthenticated clients get nothing, authorised ones get replies; public binds need
keys; a real service bound to 0.0.0.0 with the [network] keys of its config. sd_notify:
READY/STATUS/WATCHDOG datagrams on a real AF_UNIX socket, also from a real service."""
import os
import socket
import subprocess
import sys
import time
import uuid

import pytest
import zmq
import zmq.auth

from services import sdnotify
from services.control import ControlClient, ControlServer
from services.supervisor import stop_processes
from services.telemetry import (CurveConfig, TelemetryPublisher, TelemetrySubscriber,
                                is_local_address)

from .targets import Integrator

needs_curve = pytest.mark.skipif(not zmq.has("curve"), reason="libzmq without CURVE")


@pytest.fixture
def keys(tmp_path):
    """Server, authorised client and intruder certificates; only the client is authorised."""
    made = {}
    for who in ("server", "client", "intruder"):
        (tmp_path / who).mkdir()
        public, secret = zmq.auth.create_certificates(str(tmp_path / who), who)
        made[who] = (public, secret)
    authorized = tmp_path / "authorized"
    authorized.mkdir()
    os.link(made["client"][0], authorized / "client.key")
    server = CurveConfig(made["server"][1], authorized_clients_dir=str(authorized))
    client = CurveConfig(made["client"][1], server_public_key_file=made["server"][0])
    intruder = CurveConfig(made["intruder"][1], server_public_key_file=made["server"][0])
    return server, client, intruder


@needs_curve
def test_control_answers_only_authorised_clients(keys, in_thread):
    server_keys, client_keys, intruder_keys = keys
    server = ControlServer("tcp://127.0.0.1:*", Integrator(None), curve=server_keys)
    halt = in_thread(server.poll)
    try:
        for who in (None, intruder_keys):
            stranger = ControlClient(server.address, timeout=0.5, curve=who)
            with pytest.raises(TimeoutError):
                stranger.request("set", "gain", 2.0)
            stranger.close()
        friend = ControlClient(server.address, timeout=3.0, curve=client_keys)
        assert friend.request("status")["state"]["gain"] == 0.5   # strangers changed nothing
        assert friend.request("set", "gain", 1.0)["ok"]
        friend.close()
        assert server.requests == 2
    finally:
        halt()
        server.close()


@needs_curve
def test_telemetry_reaches_only_authorised_subscribers(keys):
    server_keys, client_keys, intruder_keys = keys
    pub = TelemetryPublisher("secure", "tcp://127.0.0.1:*", curve=server_keys)
    friend = TelemetrySubscriber(pub.address, curve=client_keys)
    plain = TelemetrySubscriber(pub.address)
    intruder = TelemetrySubscriber(pub.address, curve=intruder_keys)
    try:
        got = None
        deadline = time.monotonic() + 5
        while got is None and time.monotonic() < deadline:
            pub.publish("state", {"state": 35, "name": "READY"})
            got = friend.recv(0.05)
        assert got is not None and got["msg"]["name"] == "READY"
        for _ in range(10):
            pub.publish("state", {"state": 35, "name": "READY"})
        assert plain.recv(0.3) is None and intruder.recv(0.3) is None
    finally:
        for s in (friend, plain, intruder, pub):
            s.close()


@pytest.mark.parametrize("address", ["tcp://0.0.0.0:*", "tcp://*:7799", "tcp://10.1.2.3:7799",
                                     "tcp://eth0:7799"])
def test_public_binds_without_keys_are_refused_naming_the_address(address):
    with pytest.raises(ValueError, match="needs CURVE keys") as err:
        TelemetryPublisher("x", address)
    assert address in str(err.value)
    with pytest.raises(ValueError, match="needs CURVE keys"):
        ControlServer(address, Integrator(None))


def test_local_addresses():
    for address in ("tcp://127.0.0.1:7704", "tcp://127.0.0.5:*", "tcp://localhost:1",
                    "tcp://[::1]:7704", "ipc:///tmp/rtfa.sock", "inproc://x"):
        assert is_local_address(address), address
    for address in ("tcp://0.0.0.0:7704", "tcp://*:7704", "tcp://192.168.0.2:1", "tcp://host:1",
                    "udp://127.0.0.1:1"):
        assert not is_local_address(address), address


@needs_curve
def test_curve_config_errors_are_clear(keys, tmp_path):
    server_keys, client_keys, _ = keys
    with pytest.raises(ValueError, match="authorized_clients_dir"):
        TelemetryPublisher("x", "tcp://0.0.0.0:*",
                           curve=CurveConfig(server_keys.secret_key_file, None))
    with pytest.raises(ValueError, match="holds no secret key"):
        TelemetryPublisher("x", "tcp://127.0.0.1:*",
                           curve=CurveConfig(client_keys.server_public_key_file,
                                             server_keys.authorized_clients_dir))
    with pytest.raises(ValueError, match="server_public_key_file"):
        ControlClient("tcp://127.0.0.1:1", curve=CurveConfig(client_keys.secret_key_file))


# ------------------------------------------------------------------------------ sd_notify
@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify")
    sock.bind(path)
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield sock
    sock.close()


def test_notify_sends_ready_status_watchdog(notify_socket):
    assert sdnotify.notify(ready=True, status="READY\nloop open")
    assert notify_socket.recv(4096) == b"READY=1\nSTATUS=READY loop open"
    assert sdnotify.notify(watchdog=True)
    assert notify_socket.recv(4096) == b"WATCHDOG=1"
    assert sdnotify.notify(stopping=True, status="SHUTDOWN")
    assert notify_socket.recv(4096) == b"STOPPING=1\nSTATUS=SHUTDOWN"


def test_notify_abstract_socket(monkeypatch):
    name = f"rtfa-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    try:
        assert sdnotify.notify(ready=True)
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_notify_is_a_quiet_no_op_outside_systemd(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.notify(ready=True) is False
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    assert sdnotify.notify(ready=True) is False
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path))
    assert sdnotify.notify() is False            # nothing asked


def test_watchdog_interval(monkeypatch):
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    assert sdnotify.watchdog_interval() is None
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    assert sdnotify.watchdog_interval() == 10.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert sdnotify.watchdog_interval() == 10.0
    monkeypatch.setenv("WATCHDOG_PID", "1")
    assert sdnotify.watchdog_interval() is None  # meant for another process
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    monkeypatch.setenv("WATCHDOG_USEC", "soon")
    assert sdnotify.watchdog_interval() is None


# ------------------------------------------------------------------------------ real services
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _service(name, tmp_path, overrides, env=None):
    """``rtfa service NAME`` with private directories and ``overrides``; its log path."""
    shm = tmp_path / "shm"
    shm.mkdir(exist_ok=True)
    sets = [f'streams.dir="{shm}"', f'run.run_dir="{tmp_path / "run"}"',
            f'run.state_dir="{tmp_path / "state"}"', *overrides]
    log = tmp_path / f"{name}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "service", name,
                                 *[a for s in sets for a in ("--set", s)]], stdout=out,
                                stderr=out, env={**os.environ, "MILK_SHM_DIR": str(shm),
                                                 **(env or {})})
    return proc, log


def _stop(proc):
    """SIGTERM (SIGKILL after the supervisor's grace period); the exit code."""
    stop_processes([proc])
    return proc.returncode


@needs_curve
def test_a_service_on_a_public_address_serves_only_keyed_clients(keys, tmp_path):
    """dm-sink bound to 0.0.0.0 with [network] CURVE keys from its config."""
    server_keys, client_keys, intruder_keys = keys
    tel, ctl = _free_port(), _free_port()
    proc, log = _service("dm-sink", tmp_path, [
        f'dm_sink.telemetry="tcp://0.0.0.0:{tel}"', f'dm_sink.control="tcp://0.0.0.0:{ctl}"',
        f'network.curve_secret_key_file="{server_keys.secret_key_file}"',
        f'network.curve_authorized_clients_dir="{server_keys.authorized_clients_dir}"'])
    friend = TelemetrySubscriber(f"tcp://127.0.0.1:{tel}", curve=client_keys)
    plain = TelemetrySubscriber(f"tcp://127.0.0.1:{tel}")
    intruder = TelemetrySubscriber(f"tcp://127.0.0.1:{tel}", curve=intruder_keys)
    try:
        with ControlClient(f"tcp://127.0.0.1:{ctl}", timeout=30, curve=client_keys) as keyed:
            assert keyed.request("status")["ok"], log.read_text()       # the service is up
            for who in (None, intruder_keys):
                with ControlClient(f"tcp://127.0.0.1:{ctl}", timeout=0.5,
                                   curve=who) as stranger:
                    with pytest.raises(TimeoutError):
                        stranger.request("zero")
            reply = keyed.request("set", "saturation_frames", 7)   # a change: published now
        assert reply["ok"] and reply["state"]["state"] == "OPERATING"
        assert reply["state"]["trips"] == 0                      # the strangers tripped nothing
        got = friend.recv(10.0)
        assert got is not None and got["service"] == "dm-sink", log.read_text()
        assert plain.recv(0.5) is None and intruder.recv(0.2) is None
    finally:
        for s in (friend, plain, intruder):
            s.close()
        assert _stop(proc) == 0


def test_a_service_tells_systemd_ready_status_and_watchdog(notify_socket, tmp_path):
    """sim-camera with no inputs: READY=1 while NOTCONNECTED (serving, waiting for its
    streams), WATCHDOG=1 every half WatchdogSec, STOPPING=1 on SIGTERM."""
    proc, log = _service("sim-camera", tmp_path, [],
                         env={"WATCHDOG_USEC": "1000000"})     # NOTIFY_SOCKET from the fixture

    def datagrams(until, timeout):
        got, deadline = [], time.monotonic() + timeout
        while not until(got) and time.monotonic() < deadline:
            try:
                got.append(notify_socket.recv(4096).decode())
            except TimeoutError:
                pass
        return got

    try:
        got = datagrams(lambda g: g.count("WATCHDOG=1") >= 4, 30)
    finally:
        code = _stop(proc)
    assert got[:2] == ["STATUS=INITIALIZED", "READY=1\nSTATUS=NOTCONNECTED"], log.read_text()
    assert got.count("WATCHDOG=1") == 4                   # every 0.5 s, not only at start
    assert code == 0 and "STOPPING=1" in datagrams(lambda g: "STOPPING=1" in g, 5)
