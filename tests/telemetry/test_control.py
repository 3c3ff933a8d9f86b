"""ControlServer / ControlClient / Setting: every command changes behaviour, bad requests get
an error reply naming the problem, and fuzzed input never crashes or silences the server."""
import json
import math

import msgpack
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.config import AlgorithmConfig
from services.control import (COMMANDS, ControlClient, ControlServer, RequestError, Setting,
                              parse_request)
from services.telemetry import pack, unpack

from .targets import Integrator


@pytest.fixture
def served(tmp_path, in_thread):
    target = Integrator(tmp_path / "state.json")
    server = ControlServer("tcp://127.0.0.1:*", target)
    halt = in_thread(server.poll)
    client = ControlClient(server.address, timeout=2.0)
    yield target, server, client
    client.close()
    halt()
    server.close()


def test_each_command_changes_behaviour(served, tmp_path):
    target, server, client = served
    reply = client.request("status")
    assert reply == {"v": 1, "ok": True, "error": None, "state": target.control_status()}

    target.step(1.0)
    assert target.cmd == 0.0                         # loop open: nothing applied
    assert client.request("loop", "close")["state"]["loop"] == "close"
    target.step(1.0)
    assert target.cmd == pytest.approx(0.5)          # gain 0.5
    assert client.request("set", "gain", 1.5)["state"]["gain"] == 1.5
    target.step(1.0)
    assert target.cmd == pytest.approx(2.0)          # 1.5 + 0.5
    assert client.request("set", "leak", 0.5)["ok"]
    target.step(0.0)
    assert target.cmd == pytest.approx(1.0)          # leaked by half
    assert client.request("zero")["state"]["cmd"] == 0.0
    assert client.request("set", "tc", 300)["state"]["tc"] == 300
    assert client.request("set", "method", "PL")["state"]["method"] == "PL"
    assert client.request("loop", "open")["ok"]
    target.step(1.0)
    assert target.cmd == 0.0
    assert client.request("save")["ok"]
    assert json.loads((tmp_path / "state.json").read_text())["tc"] == 300
    reply = client.request("shutdown")
    assert reply["ok"] and target.stop_requested
    assert server.requests == 10 and server.errors == 0


def test_string_form_is_parsed_by_the_settings(served):
    target, _, client = served
    assert client.send_raw(pack("set gain 0.25"))["state"]["gain"] == 0.25
    assert client.send_raw(pack("set tc 2e2"))["state"]["tc"] == 200
    assert client.send_raw(pack("  loop   close "))["state"]["loop"] == "close"
    assert client.send_raw(pack("set verbose on"))["ok"] and target.verbose is True


@pytest.mark.parametrize("request_, message", [
    ({"cmd": "launch"}, "unknown command 'launch'"),
    ({"cmd": "set", "args": ["gain"]}, "set takes 2 argument"),
    ({"cmd": "set", "args": ["gain", 2.5]}, "set gain: 2.5 is out of range [0.0, 2.0]"),
    ({"cmd": "set", "args": ["gain", -0.1]}, "out of range"),
    ({"cmd": "set", "args": ["gain", math.nan]}, "set gain: expected a finite number"),
    ({"cmd": "set", "args": ["gain", math.inf]}, "finite"),
    ({"cmd": "set", "args": ["gain", True]}, "set gain: expected a float"),
    ({"cmd": "set", "args": ["gain", "fast"]}, "set gain: expected a float, got 'fast'"),
    ({"cmd": "set", "args": ["tc", 1.5]}, "set tc: expected an integer"),
    ({"cmd": "set", "args": ["tc", 0]}, "out of range"),
    ({"cmd": "set", "args": ["method", "LS"]}, "'LS' is not one of ['PL', 'AL', 'joint']"),
    ({"cmd": "set", "args": ["stroke", 1.0]}, "set: unknown key 'stroke'; settable:"),
    ({"cmd": "set", "args": [3, 1.0]}, "unknown key 3"),
    ({"cmd": "loop", "args": ["closed"]}, "loop: expected 'open' or 'close', got 'closed'"),
    ({"cmd": "status", "args": [1]}, "status takes 0 argument"),
    ({"cmd": "status", "id": 4}, "unknown request keys ['id']"),
    ({"cmd": 5}, "'cmd' must be a string"),
    ({"cmd": "zero", "args": "x"}, "'args' must be a list"),
    ([1, 2], "a request is a map"),
    ("", "empty request string"),
])
def test_bad_requests_get_an_error_naming_the_problem(served, request_, message):
    target, _, client = served
    before = target.control_status()
    reply = client.send_raw(pack(request_))
    assert reply["ok"] is False
    assert message in reply["error"]
    assert reply["state"] == before                   # nothing changed


def test_malformed_bytes_and_target_failures_become_error_replies(served):
    target, server, client = served
    reply = client.send_raw(b"\xc1\xc1")
    assert not reply["ok"] and reply["error"].startswith("malformed request: not a msgpack")
    client.request("set", "tc", 5)
    reply = client.request("set", "method", "joint")   # the target itself refuses
    assert reply["error"] == "set method joint failed: ValueError: joint needs tc >= 10"
    assert client.request("status")["ok"]
    assert server.errors == 2


def test_a_status_that_cannot_be_encoded_is_an_error_not_a_crash(tmp_path):
    class Broken(Integrator):
        def control_status(self):
            return {"thing": object()}

    server = ControlServer("tcp://127.0.0.1:*", Broken(tmp_path / "s.json"))
    reply = unpack(server.handle([pack({"cmd": "zero"})]))
    assert reply["ok"] is False and "status failed: TypeError" in reply["error"]
    assert reply["state"] is None
    server.close()


def test_server_refuses_a_target_that_is_not_controllable():
    with pytest.raises(TypeError, match="control_save"):
        ControlServer("tcp://127.0.0.1:*", type("Half", (), {"settable": {},
                                                              "control_status": lambda s: {}})())


def test_client_times_out_naming_the_address_then_recovers(tmp_path, in_thread):
    target = Integrator(tmp_path / "s.json")
    server = ControlServer("tcp://127.0.0.1:*", target)
    client = ControlClient(server.address, timeout=0.2)
    with pytest.raises(TimeoutError, match=server.address):
        client.request("set", "gain", 0.1)          # nobody polls the server yet
    halt = in_thread(server.poll)
    client.timeout = 2.0
    reply = client.request("set", "gain", 1.25)      # the stale reply is discarded
    assert reply["ok"] and reply["state"]["gain"] == 1.25
    client.close()
    halt()
    server.close()


def test_settings_come_from_the_config_schema():
    gain = Setting.from_config(AlgorithmConfig, "gain")
    assert (gain.kind, gain.low, gain.high) == (float, 0.0, 2.0)
    method = Setting.from_config(AlgorithmConfig, "method")
    assert method.kind is str and set(method.choices) == {"PL", "AL", "joint"}
    tc = Setting.from_config(AlgorithmConfig, "batch_frames")
    assert tc.kind is int and tc.parse("tc", "300") == 300
    with pytest.raises(RequestError, match="out of range"):
        tc.parse("tc", 0)
    with pytest.raises(KeyError, match="nope"):
        Setting.from_config(AlgorithmConfig, "nope")


def test_parse_request_is_the_single_validator():
    settable = Integrator.settable
    assert parse_request({"cmd": "status"}, settable) == ("status", [])
    assert parse_request("set leak 0.125", settable) == ("set", ["leak", 0.125])
    assert parse_request({"cmd": "set", "args": ["tc", 150.0]}, settable) == ("set", ["tc", 150])
    assert set(COMMANDS) == {"status", "loop", "set", "zero", "save", "shutdown"}


# ------------------------------------------------------------------------------- fuzzing
msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=8) | st.integers(0, 9), children, max_size=4),
    max_leaves=12)
near_miss = st.fixed_dictionaries(
    {"cmd": st.sampled_from(sorted(COMMANDS)) | st.text(max_size=8)},
    optional={"args": st.lists(st.sampled_from(["gain", "leak", "tc", "method", "open",
                                                "close", "x"]) | msgpack_values, max_size=3)})
requests = (st.binary(max_size=64).map(lambda b: [b])
            | msgpack_values.map(lambda v: [pack(v)])
            | near_miss.map(lambda v: [pack(v)])
            | st.lists(st.binary(max_size=16), min_size=2, max_size=3))


def test_fuzzed_requests_always_get_exactly_one_well_formed_reply(tmp_path, in_thread):
    """Arbitrary bytes, arbitrary msgpack and near-miss requests, as single or multi-frame
    messages, through a real REP socket: one reply each, ``ok`` false with a message unless
    the request happened to be valid, and the server keeps serving."""
    target = Integrator(tmp_path / "s.json")
    server = ControlServer("tcp://127.0.0.1:*", target)
    halt = in_thread(server.poll)
    dealer = zmq.Context.instance().socket(zmq.DEALER)   # sees every reply, counted exactly
    dealer.linger = 0
    dealer.connect(server.address)
    sent = [0]

    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
    @given(frames=requests)
    def one(frames):
        dealer.send_multipart([b"", *frames])               # b"": the REQ envelope
        sent[0] += 1
        assert dealer.poll(5000), f"no reply to {frames!r}"
        empty, body = dealer.recv_multipart()
        assert empty == b""
        reply = msgpack.unpackb(body, raw=False)
        assert set(reply) == {"v", "ok", "error", "state"}
        assert reply["state"] is not None
        if reply["ok"]:
            assert reply["error"] is None
        else:
            assert isinstance(reply["error"], str) and reply["error"]
        assert not dealer.poll(0)                           # and only one
        assert math.isfinite(target.gain) and 0 <= target.gain <= 2
        assert target.method in ("PL", "AL", "joint")

    one()
    assert server.requests == sent[0]
    assert not dealer.poll(200)
    dealer.close()
    client = ControlClient(server.address, timeout=2.0)
    assert client.request("status")["ok"]
    client.close()
    halt()
    server.close()
