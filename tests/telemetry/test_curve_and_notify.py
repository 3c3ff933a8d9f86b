"""CURVE: unauthenticated clients get nothing, authorised ones get replies; public binds need
keys. sd_notify: READY/STATUS/WATCHDOG datagrams on a real AF_UNIX socket."""
import os
import socket
import time
import uuid

import pytest
import zmq
import zmq.auth

from services import sdnotify
from services.control import ControlClient, ControlServer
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
