"""TelemetryPublisher / TelemetrySubscriber / Throttle: wire format, never blocking, drops."""
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq

from services.telemetry import (SCHEMA_VERSION, TOPICS, TelemetryPublisher, TelemetrySubscriber,
                                Throttle)


def connected_pair(publisher, topics=None):
    """A subscriber that has provably joined ``publisher`` (a probe message got through)."""
    sub = TelemetrySubscriber(publisher.address, topics)
    probe_topic = topics[0] if topics else "state"
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        publisher.publish(probe_topic, {"probe": True})
        if sub.recv(0.05) is not None:
            while sub.recv(0.05) is not None:
                pass
            return sub
    raise AssertionError("subscriber never connected")


@pytest.fixture
def publisher():
    pub = TelemetryPublisher("test-service", "tcp://127.0.0.1:*")
    yield pub
    pub.close()


def test_binds_an_ephemeral_port_and_reports_it():
    for address in ("tcp://127.0.0.1:*", "tcp://127.0.0.1:0"):
        pub = TelemetryPublisher("x", address)
        try:
            assert pub.address.startswith("tcp://127.0.0.1:")
            assert int(pub.address.rsplit(":", 1)[1]) > 0
        finally:
            pub.close()


def test_wire_format_is_two_frames_of_plain_msgpack(publisher):
    raw = zmq.Context.instance().socket(zmq.SUB)
    raw.linger = 0
    raw.subscribe(b"estimate")
    raw.connect(publisher.address)
    try:
        payload = {"coefficients": np.arange(3, dtype=np.float32) * 0.5,
                   "phi_rms": np.float64(0.02), "iterations": np.int64(7),
                   "condition": np.float32(12.5), "method": "AL", "nested": {"a": (1, 2)}}
        frames = None
        for _ in range(100):
            publisher.publish("estimate", payload)
            if raw.poll(50):
                frames = raw.recv_multipart()
                break
        assert frames is not None
        assert len(frames) == 2 and frames[0] == b"estimate"
        body = msgpack.unpackb(frames[1], raw=False)   # any msgpack decoder, no numpy needed
        assert set(body) == {"v", "service", "topic", "seq", "ts", "msg"}
        assert body["v"] == SCHEMA_VERSION and body["service"] == "test-service"
        assert body["topic"] == "estimate"
        assert abs(body["ts"] - time.time()) < 60
        msg = body["msg"]
        assert msg["coefficients"] == [0.0, 0.5, 1.0]
        assert type(msg["iterations"]) is int and msg["iterations"] == 7
        assert type(msg["phi_rms"]) is float and type(msg["condition"]) is float
        assert msg["nested"] == {"a": [1, 2]}
    finally:
        raw.close()


def test_seq_counts_per_topic_and_counters_carry_the_drop_count(publisher):
    sub = connected_pair(publisher)
    publisher.drops = 5   # as if five sends had been refused
    for i in range(3):
        assert publisher.publish("timing", {"i": i})
    publisher.publish("counters", {"frames": 10})
    got = [sub.recv(1.0) for _ in range(4)]
    timing = [m for m in got if m["topic"] == "timing"]
    assert [m["msg"]["i"] for m in timing] == [0, 1, 2]
    assert [m["seq"] for m in timing] == [0, 1, 2]
    counters = next(m for m in got if m["topic"] == "counters")
    assert counters["msg"] == {"frames": 10, "telemetry_drops": 5}
    assert sub.missed == 0
    sub.close()


def test_bad_topic_and_unencodable_payload_are_named(publisher):
    with pytest.raises(ValueError, match="'bogus'"):
        publisher.publish("bogus", {})
    with pytest.raises(TypeError, match="object"):
        publisher.publish("state", {"x": object()})
    with pytest.raises(ValueError, match="topics"):
        TelemetrySubscriber(publisher.address, topics=["estimate", "nope"])


def test_subscriber_filters_topics_exactly(publisher):
    sub = connected_pair(publisher, topics=["dm"])
    publisher.publish("state", {"s": 1})
    publisher.publish("dm", {"rms": 1e-8})
    message = sub.recv(1.0)
    assert message["topic"] == "dm" and message["msg"] == {"rms": 1e-8}
    assert sub.recv(0.1) is None
    sub.close()


def test_subscriber_counts_malformed_messages_and_keeps_going():
    pub = zmq.Context.instance().socket(zmq.PUB)
    pub.linger = 0
    pub.bind("tcp://127.0.0.1:*")
    sub = TelemetrySubscriber(pub.getsockopt_string(zmq.LAST_ENDPOINT))
    good = msgpack.packb({"v": 1, "service": "s", "topic": "state", "seq": 0, "ts": 0.0,
                          "msg": {"ok": 1}})
    try:
        got = None
        for _ in range(100):
            pub.send_multipart([b"state", b"\xc1 not msgpack"])
            pub.send_multipart([b"state"])
            pub.send_multipart([b"state", msgpack.packb([1, 2])])
            pub.send_multipart([b"state", good])
            got = sub.recv(0.05)
            if got is not None:
                break
        assert got is not None and got["msg"] == {"ok": 1}
        assert sub.malformed >= 3
    finally:
        sub.close()
        pub.close()


def test_a_subscriber_that_never_reads_never_blocks_the_publisher():
    """100k publishes toward a subscriber that never reads: every call returns at once, the
    overflow is counted, and the subscriber, once it reads again, counts exactly what it
    missed. The per-publish time distribution is printed next to the one with no subscriber
    (no timing assert: the machine is shared)."""
    n = 100_000
    payload = {"p50": 1.2e-4, "p99": 3.1e-4, "solve": 2.0e-3, "latency": 4.0e-4,
               "pad": "x" * 150}

    def run(pub):
        times = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            pub.publish("timing", payload)
            times[i] = time.perf_counter() - t0
        return times

    alone = TelemetryPublisher("alone", "tcp://127.0.0.1:*", hwm=1000)
    t_alone = run(alone)
    assert alone.drops == 0
    alone.close()

    pub = TelemetryPublisher("stuck", "tcp://127.0.0.1:*", hwm=1000)
    dead = connected_pair(pub, topics=["timing"])     # joined, then never read
    first_seq = pub._seq["timing"]
    t_dead = run(pub)
    assert pub.drops >= 1          # its queue filled, and that was counted
    print(f"\nper-publish time, us: no subscriber p50 {np.median(t_alone) * 1e6:.1f} "
          f"p99 {np.percentile(t_alone, 99) * 1e6:.1f}; dead subscriber p50 "
          f"{np.median(t_dead) * 1e6:.1f} p99 {np.percentile(t_dead, 99) * 1e6:.1f}; "
          f"{pub.drops} overflow(s)")
    received = 0
    while dead.recv(0.2) is not None:    # the subscriber wakes up and drains its queue
        received += 1
    deadline = time.monotonic() + 5
    while dead.recv(0.05) is None:       # one more message reveals the tail gap
        pub.publish("timing", payload)
        assert time.monotonic() < deadline
    received += 1
    total = pub._seq["timing"] - first_seq
    assert 1000 <= received < n
    assert received + dead.missed == total   # every message is either received or counted
    dead.close()
    pub.close()


def test_a_stuck_subscriber_costs_the_others_nothing():
    """While a stuck subscriber's queue stays full, a subscriber that keeps reading gets every
    message, in sequence, and the overflow was counted."""
    pub = TelemetryPublisher("hb", "tcp://127.0.0.1:*", hwm=1000)
    good = connected_pair(pub)
    stuck = zmq.Context.instance().socket(zmq.SUB)   # tiny queues, and it never reads
    stuck.linger = 0
    stuck.rcvhwm = 1
    stuck.rcvbuf = 4096
    stuck.subscribe(b"")
    stuck.connect(pub.address)
    received = []
    stop = threading.Event()

    def read():
        while not stop.is_set():
            message = good.recv(0.05)
            if message is not None:
                received.append(message["seq"])

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        time.sleep(0.3)
        mark = pub._seq["counters"]
        deadline = time.monotonic() + 20
        count = 0
        while pub.drops == 0 or count < 2000:   # 5 kHz of 20 kB messages fills the stuck one
            pub.publish("counters", {"pad": "y" * 20000})
            count += 1
            time.sleep(0.0002)
            assert time.monotonic() < deadline
        while (not received or received[-1] < mark + count - 1) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [s for s in received if s >= mark] == list(range(mark, mark + count))
        assert good.missed == 0
    finally:
        stop.set()
        reader.join(2)
        good.close()
        stuck.close()
        pub.close()


def test_throttle_publishes_on_change_and_at_least_every_interval():
    th = Throttle(min_interval_s=0.0, max_interval_s=10.0)
    assert th.due("READY", now=0.0)            # first value
    assert not th.due("READY", now=1.0)        # unchanged
    assert th.due("OPERATING", now=2.0)        # changed
    assert not th.due("OPERATING", now=11.9)
    assert th.due("OPERATING", now=12.0)       # 10 s since the last one
    arrays = Throttle(max_interval_s=10.0)
    assert arrays.due(np.zeros(3), now=0.0)
    assert not arrays.due(np.zeros(3), now=1.0)
    assert arrays.due(np.ones(3), now=2.0)
    assert arrays.due(np.ones(4), now=3.0)


def test_throttle_as_a_rate_limit():
    th = Throttle(min_interval_s=10.0, max_interval_s=100.0)
    fired = [t for t in range(100) if th.due(now=float(t))]
    assert fired == list(range(0, 100, 10))
    th = Throttle(min_interval_s=0.5, max_interval_s=10.0)
    assert th.due(1, now=0.0)
    assert not th.due(2, now=0.2)              # changed, but too soon
    assert th.due(2, now=0.6)
    with pytest.raises(ValueError, match="min_interval_s"):
        Throttle(min_interval_s=2.0, max_interval_s=1.0)


def test_topics_are_the_documented_five():
    assert TOPICS == ("state", "estimate", "timing", "counters", "dm")
