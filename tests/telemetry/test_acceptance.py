"""Issue 6 acceptance with real processes over loopback: the four bench services started with the
real CLI from deploy/config/bench.toml (as the systemd units start them) and a relay; a real
telemetry subscriber, control clients and a relay client.

Every service publishes its topics with the listed fields; each control command is seen to change
the loop's behaviour through telemetry; relayed frames carry the stream's cnt0, shape and pixels; a
subscriber that stops reading fills its queue (telemetry drops counted) while the loop keeps its
frame rate and loses no frame. The bench runs on a real 100 Hz clock (no pacing), so a stalled
worker would lose frames from its 256-frame ring.
"""
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from services import client
from services.control import ControlClient
from services.state import load_state
from services.supervisor import stop_processes
from services.telemetry import TelemetrySubscriber
from streams import Stream

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
BENCH_TOML = REPO / "deploy" / "config" / "bench.toml"
SERVICES = ("dm-sink", "sim-wfs", "sim-camera", "rtfa-worker")
SECTIONS = {"dm-sink": "dm_sink", "sim-wfs": "sim_wfs", "sim-camera": "sim_camera",
            "rtfa-worker": "worker"}
RATE_HZ = 100.0
K_MODES = 14          # the default search basis: Z38-Z50 and the 3.5 cycles/D cosine
FIELDS = {
    ("rtfa-worker", "state"): {"state", "state_name", "loop_state", "gain", "leak", "tc",
                               "method", "model"},
    ("rtfa-worker", "estimate"): {"coefficients", "phi_rms", "residual_rms", "condition",
                                  "method", "model", "updates"},
    ("rtfa-worker", "timing"): {"accumulate_p50_us", "accumulate_p99_us", "solve_ms",
                                "latency_p50_us", "latency_p99_us"},
    ("rtfa-worker", "counters"): {"frames", "unpaired", "lost", "rejected", "telemetry_drops"},
    ("rtfa-worker", "dm"): {"rms_m", "max_stroke_m", "saturated_fraction"},
    ("dm-sink", "state"): {"state", "state_name", "saturation_fraction", "saturation_frames"},
    ("dm-sink", "counters"): {"combinations", "refused", "trips", "telemetry_drops"},
    ("dm-sink", "dm"): {"rms_m", "max_stroke_m", "saturated_fraction", "saturated_actuators"},
    ("sim-wfs", "state"): {"state", "state_name"},
    ("sim-wfs", "counters"): {"frames", "late", "telemetry_drops"},
    ("sim-wfs", "timing"): {"rate_hz", "target_rate_hz"},
    ("sim-camera", "state"): {"state", "state_name"},
    ("sim-camera", "counters"): {"frames", "dropped", "telemetry_drops"},
}


def free_ports(n):
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


class Bench:
    """The bench services and a relay as real processes, private directories and ports."""

    def __init__(self, root: Path):
        self.root = root
        self.shm = root / "shm"
        self.shm.mkdir()
        ports = iter(free_ports(7))
        self.telemetry = {name: f"tcp://127.0.0.1:{next(ports)}" for name in SERVICES}
        self.control = {name: f"tcp://127.0.0.1:{next(ports)}" for name in ("dm-sink",
                                                                              "rtfa-worker")}
        self.relay = f"tcp://127.0.0.1:{next(ports)}"
        self.overrides = [
            f'streams.dir="{self.shm}"', f'run.run_dir="{root / "run"}"',
            f'run.state_dir="{root / "state"}"', "streams.ring=256",
            "ao.control_radius=13.14", "ao.close_at_frame=0", "algorithm.batch_frames=60",
            "worker.close_loop_at_frame=20", f"sim_wfs.rate_hz={RATE_HZ}", "sim_wfs.max_lead=0",
            "run.publish_hz=50", "network.telemetry_hwm=20", "network.telemetry_sndbuf=4096",
            *(f'{SECTIONS[n]}.telemetry="{a}"' for n, a in self.telemetry.items()),
            *(f'{SECTIONS[n]}.control="{a}"' for n, a in self.control.items())]
        self.env = {**os.environ, "MILK_SHM_DIR": str(self.shm)}
        self.processes = {}

    def start(self):
        sets = [a for o in self.overrides for a in ("--set", o)]
        for name in SERVICES:
            self._spawn(name, ["service", name, "--config", str(BENCH_TOML), *sets])
        self._spawn("relay", ["relay", "serve", "rtfa_camera", "dm00disp", "--address",
                              self.relay, "--rate", "50"])

    def _spawn(self, name, args):
        log = open(self.root / f"{name}.log", "wb")
        self.processes[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *args],
                                                stdout=log, stderr=log, env=self.env)
        log.close()

    def log(self, name):
        return (self.root / f"{name}.log").read_text(errors="replace")[-3000:]

    def stop(self):
        """Consumers first (SIGTERM, then SIGKILL after the grace period)."""
        stop_processes([self.processes[n] for n in ("relay", "rtfa-worker", "sim-camera",
                                                    "sim-wfs", "dm-sink") if n in self.processes])


class Watcher:
    """A live telemetry subscriber: a thread reads every message as it comes (so it never
    falls behind) and keeps them, and the newest of every (service, topic)."""

    def __init__(self, addresses):
        self.sub = TelemetrySubscriber(addresses)
        self.latest = {}
        self.messages = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        while not self._stop.is_set():
            message = self.sub.recv(0.1)
            if message is not None:
                with self._cond:
                    self.latest[(message["service"], message["topic"])] = message
                    self.messages.append(message)
                    self._cond.notify_all()

    def wait(self, service, topic, predicate=None, timeout=20.0, what=""):
        """Without ``predicate``: the next message of (service, topic). With one: the newest
        message when it satisfies it (topics are published on change), else the first one
        arriving that does."""
        deadline = time.monotonic() + timeout
        with self._cond:
            newest = self.latest.get((service, topic))
            if predicate is None:
                predicate = lambda m: True  # noqa: E731
            elif newest is not None and predicate(newest["msg"]):
                return newest["msg"]
            seen = len(self.messages)
            while True:
                for message in self.messages[seen:]:
                    if (message["service"], message["topic"]) == (service, topic) and \
                            predicate(message["msg"]):
                        return message["msg"]
                seen = len(self.messages)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"{service} {topic}: {what or 'message'} not seen in "
                                         f"{timeout} s; last {self.latest.get((service, topic))}")
                self._cond.wait(remaining)

    def newest(self, service, topic, seconds=0.3):
        """The newest ``msg`` of (service, topic) after ``seconds`` more of telemetry."""
        time.sleep(seconds)
        with self._cond:
            return self.latest[(service, topic)]["msg"]

    def collect(self, seconds):
        """Every message arriving in the next ``seconds`` seconds."""
        with self._cond:
            seen = len(self.messages)
        time.sleep(seconds)
        with self._cond:
            return self.messages[seen:]

    def snapshot(self):
        """(service, topic) -> the newest msg."""
        with self._cond:
            return {key: m["msg"] for key, m in self.latest.items()}

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.sub.close()


@pytest.fixture(scope="module")
def bench(request):
    """The bench on tmpfs when there is one (as milk's /milk/shm: stream and status-file writes
    on a disk file system cost the frame loops milliseconds); removed at the end."""
    tmpfs = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None
    root = Path(tempfile.mkdtemp(prefix="rtfa-acceptance-", dir=tmpfs))
    try:
        failed = request.session.testsfailed
        b = Bench(root)
        yield from _running(b)
        if request.session.testsfailed > failed:   # what the services said, for the failure
            print("\n".join(f"--- {n}\n{b.log(n)}" for n in b.processes))
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _running(b):
    b.start()
    watcher = Watcher(list(b.telemetry.values()))
    try:
        watcher.wait("rtfa-worker", "estimate", lambda m: m["updates"] >= 1, 90,
                     "a first update")
    except AssertionError:
        b.stop()
        raise AssertionError("the bench did not come up:\n" +
                             "\n".join(f"--- {n}\n{b.log(n)}" for n in b.processes)) from None
    b.watch = watcher
    b.ctl = {name: ControlClient(address, timeout=5.0) for name, address in b.control.items()}
    yield b
    for c in b.ctl.values():
        c.close()
    watcher.close()
    b.stop()
    assert all(p.poll() is not None for p in b.processes.values())


def request_ok(bench, service, cmd, *args):
    reply = bench.ctl[service].request(cmd, *args)
    assert reply["ok"], reply["error"]
    return reply["state"]


def test_a_dead_subscriber_costs_the_loop_nothing(bench):
    w = bench.watch
    before = w.wait("rtfa-worker", "counters")
    time.sleep(3.0)
    base = w.wait("rtfa-worker", "counters")
    base_rate = (base["frames"] - before["frames"]) / 3.0
    base_timing = w.wait("rtfa-worker", "timing", timeout=5)
    dead = zmq.Context.instance().socket(zmq.SUB)
    dead.setsockopt(zmq.RCVHWM, 1)
    dead.setsockopt(zmq.RCVBUF, 1024)
    dead.setsockopt(zmq.SUBSCRIBE, b"")
    dead.connect(bench.telemetry["rtfa-worker"])          # ... and never reads
    try:
        full = w.wait("rtfa-worker", "counters",
                      lambda m: m["telemetry_drops"] > base["telemetry_drops"], 40,
                      "the dead subscriber's queue full")
        clock = w.wait("sim-wfs", "counters")["frames"]
        time.sleep(3.0)
        after = w.wait("rtfa-worker", "counters")
        ticks = w.wait("sim-wfs", "counters")["frames"] - clock
        timing = w.wait("rtfa-worker", "timing", timeout=5)
    finally:
        dead.close(0)
    rate = (after["frames"] - full["frames"]) / 3.0
    print(f"worker frames/s {base_rate:.1f} -> {rate:.1f}; latency p50 "
          f"{base_timing['latency_p50_us']} -> {timing['latency_p50_us']} us, accumulate p50 "
          f"{base_timing['accumulate_p50_us']} -> {timing['accumulate_p50_us']} us; telemetry "
          f"drops {after['telemetry_drops']}")
    assert after["lost"] == base["lost"] == 0             # no frame lost from the ring
    assert after["telemetry_drops"] > base["telemetry_drops"]   # the dead queue was full
    # the worker keeps up with the clock (whatever rate a loaded machine lets the bench
    # run at) and with its own rate before the dead subscriber came
    assert abs(after["frames"] - full["frames"] - ticks) <= 0.1 * ticks + 5
    assert rate > 0.75 * base_rate
    assert timing["latency_p50_us"] < max(3 * base_timing["latency_p50_us"],
                                          base_timing["latency_p50_us"] + 5000)


def test_every_service_publishes_its_topics(bench):
    w = bench.watch
    w.collect(1.5)   # state/estimate go out on change and at least every 10 s
    deadline = time.monotonic() + 15
    while set(FIELDS) - set(w.snapshot()) and time.monotonic() < deadline:
        time.sleep(0.5)
    latest = w.snapshot()
    for key, fields in FIELDS.items():
        assert key in latest, f"{key} never published"
        assert fields <= set(latest[key]), f"{key} lacks {fields - set(latest[key])}"
    estimate = latest[("rtfa-worker", "estimate")]
    assert len(estimate["coefficients"]) == K_MODES
    assert estimate["phi_rms"] > 0 and estimate["condition"] >= 1
    timing = latest[("rtfa-worker", "timing")]
    assert 0 < timing["accumulate_p50_us"] <= timing["accumulate_p99_us"]
    assert 0 < timing["latency_p50_us"] <= timing["latency_p99_us"] < 1e6
    assert timing["solve_ms"] > 0
    clock = latest[("sim-wfs", "timing")]
    assert clock["target_rate_hz"] == RATE_HZ and 0 < clock["rate_hz"] < 1.05 * RATE_HZ
    assert latest[("rtfa-worker", "counters")]["lost"] == 0


def test_worker_control_commands_change_the_loop(bench):
    w, ctl = bench.watch, "rtfa-worker"
    status = request_ok(bench, ctl, "status")
    assert status["loop_state"] == "closed" and status["state"] == "OPERATING"

    state = request_ok(bench, ctl, "set", "gain", 0.3)
    assert state["gain"] == 0.3
    w.wait(ctl, "state", lambda m: m["gain"] == 0.3, what="gain 0.3")
    request_ok(bench, ctl, "set", "leak", 0.1)
    w.wait(ctl, "state", lambda m: m["leak"] == 0.1, what="leak 0.1")
    request_ok(bench, ctl, "set", "leak", 0.0)    # a lasting leak lets the NCPA back in and
    w.wait(ctl, "state", lambda m: m["leak"] == 0.0, what="leak 0")   # the loop opens itself
    bad = bench.ctl[ctl].request("set", "gain", 5)
    assert not bad["ok"] and "out of range" in bad["error"] and bad["state"]["gain"] == 0.3

    w.wait(ctl, "counters", lambda m: m["accumulated"] > 35, what="a batch past 35 frames")
    request_ok(bench, ctl, "set", "tc", 30)
    w.wait(ctl, "state", lambda m: m["tc"] == 30, what="tc 30")
    u0 = w.newest(ctl, "estimate")["updates"]
    window = w.collect(2.5)
    counters = [m["msg"] for m in window if (m["service"], m["topic"]) == (ctl, "counters")]
    assert max(c["accumulated"] for c in counters) <= 30      # batches of T_c = 30 now
    assert counters[-1]["updates"] > u0

    request_ok(bench, ctl, "set", "method", "PL")
    u = w.newest(ctl, "estimate")["updates"]
    got = w.wait(ctl, "estimate", lambda m: m["updates"] > u, what="a PL update")
    assert got["method"] == "PL"
    request_ok(bench, ctl, "set", "model", "FA")
    u = got["updates"]
    got = w.wait(ctl, "estimate", lambda m: m["updates"] > u, what="an FA update")
    assert got["model"] == "FA" and got["planet_flux"] is not None   # a planet column solved
    request_ok(bench, ctl, "set", "model", "RTFA")
    request_ok(bench, ctl, "set", "method", "AL")
    got = w.wait(ctl, "estimate", lambda m: m["updates"] > got["updates"] and
                 m["planet_flux"] is None and m["method"] == "AL", what="an RTFA AL update")

    request_ok(bench, ctl, "loop", "open")
    w.wait(ctl, "state", lambda m: m["loop_state"] == "open" and m["state_name"] == "READY",
           what="loop open, READY")
    frozen = w.newest(ctl, "estimate")["updates"]
    window = w.collect(1.5)
    assert all(m["msg"]["updates"] == frozen for m in window
               if (m["service"], m["topic"]) == (ctl, "counters"))
    worker_dm = w.newest(ctl, "dm")
    combined = w.newest("dm-sink", "dm")
    assert worker_dm["rms_m"] > 0          # only channel 04 is non-zero: the same shape
    assert combined["rms_m"] == pytest.approx(worker_dm["rms_m"], rel=1e-5)

    request_ok(bench, ctl, "zero")
    w.wait(ctl, "dm", lambda m: m["rms_m"] == 0 and m["max_stroke_m"] == 0, what="zeroed")
    w.wait("dm-sink", "dm", lambda m: m["rms_m"] == 0, what="combined DM flat")

    path = bench.root / "state" / "rtfa-worker.state.npz"
    saved_before = path.stat().st_mtime_ns if path.exists() else 0
    request_ok(bench, ctl, "save")
    arrays, settings = load_state(str(path))
    assert path.stat().st_mtime_ns > saved_before
    assert settings["loop"]["gain"] == 0.3 and settings["loop"]["tc"] == 30
    assert settings["loop"]["method"] == "AL" and settings["loop"]["model"] == "RTFA"
    assert "command" not in arrays or not np.any(arrays["command"])

    for key, value in (("gain", 0.8), ("tc", 60)):
        request_ok(bench, ctl, "set", key, value)
    request_ok(bench, ctl, "loop", "close")
    w.wait(ctl, "state", lambda m: m["loop_state"] == "closed" and m["state_name"] ==
           "OPERATING", what="closed again")
    u = w.newest(ctl, "estimate")["updates"]
    w.wait(ctl, "dm", lambda m: m["rms_m"] > 0, what="a correction after closing")
    assert w.newest(ctl, "estimate")["updates"] > u


def test_dm_sink_control_trips_and_zeroes(bench):
    w = bench.watch
    request_ok(bench, "rtfa-worker", "loop", "close")
    w.wait("rtfa-worker", "state", lambda m: m["loop_state"] == "closed", what="closed")
    trips = w.newest("dm-sink", "counters")["trips"]
    opened = w.newest("rtfa-worker", "counters")["opened"]
    request_ok(bench, "dm-sink", "loop", "open")
    w.wait("dm-sink", "counters", lambda m: m["trips"] == trips + 1, what="a trip")
    w.wait("rtfa-worker", "state", lambda m: m["loop_state"] == "open", what="worker opened")
    assert w.newest("rtfa-worker", "counters")["opened"] == opened + 1
    refused = bench.ctl["dm-sink"].request("loop", "close")
    assert not refused["ok"] and "no loop to close" in refused["error"]

    request_ok(bench, "dm-sink", "set", "saturation_frames", 5)
    w.wait("dm-sink", "state", lambda m: m["saturation_frames"] == 5, what="setting")
    w.wait("dm-sink", "dm", lambda m: m["rms_m"] > 0, what="a shape before zero")
    request_ok(bench, "dm-sink", "zero")
    w.wait("dm-sink", "dm", lambda m: m["rms_m"] == 0, what="zeroed")
    request_ok(bench, "dm-sink", "save")
    arrays, settings = load_state(str(bench.root / "state" / "dm-sink.state.npz"))
    assert arrays["combined"].shape == (64, 64) and not np.any(arrays["combined"])
    assert arrays["channels"].shape == (12, 64, 64)


def test_relayed_frames_carry_cnt0_shape_and_pixels(bench, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(bench.shm))
    camera = Stream.open("rtfa_camera")
    dm = Stream.open("dm00disp")
    try:
        first = camera.cnt0
        frames = client.relay_get("rtfa_camera", bench.relay, count=3, timeout=5)
        last = camera.cnt0
        assert len(frames) == 3
        counts = [h["cnt0"] for h, _ in frames]
        assert first <= counts[0] < counts[1] < counts[2] <= last
        for header, frame in frames:
            assert header["name"] == "rtfa_camera" and frame.shape == camera.shape == (64, 64)
            assert frame.dtype == np.float32 and np.isfinite(frame).all() and frame.sum() > 0
        # the loop is open (previous test): the combined DM holds still, pixels compare exactly
        (header, frame), = client.relay_get("dm00disp", bench.relay, timeout=5)
        current, info = dm.latest()
        assert header["cnt0"] == info.cnt0 and frame.shape == (64, 64)
        assert np.array_equal(frame, current)
    finally:
        camera.close()
        dm.close()


def test_shutdown_requests_stop_the_services_cleanly(bench):
    for name in ("rtfa-worker", "dm-sink"):
        request_ok(bench, name, "shutdown")
        assert bench.processes[name].wait(30) == 0, bench.log(name)
        assert "stopped" in bench.log(name)
