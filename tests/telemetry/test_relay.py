"""The milkzmq-style relay: header byte offsets, frames with the right cnt0/shape/pixels from a
real stream, one frame per request and only when cnt0 changed, the rate cap, hang-up."""
import struct
import threading
import time

import numpy as np
import pytest

from services.relay import (HANGUP, HEADER_SIZE, ImageRelayServer, RelayClient, RelayError,
                            pack_header, unpack_header)
from streams import Stream


def test_header_offsets_match_milkzmq():
    header = pack_header("dm00disp04", 9, 50, 48, 123456789012, 1700000000, 999999999, 9600)
    assert len(header) == HEADER_SIZE == 256
    assert header[0:10] == b"dm00disp04" and header[10:128] == bytes(118)
    assert header[128] == 9
    assert int.from_bytes(header[129:133], "little") == 50
    assert int.from_bytes(header[133:137], "little") == 48
    assert int.from_bytes(header[137:145], "little") == 123456789012
    assert int.from_bytes(header[145:153], "little") == 1700000000
    assert int.from_bytes(header[153:161], "little") == 999999999
    assert struct.unpack_from("<hhh", header, 161) == (0, 0, 0)
    assert int.from_bytes(header[167:171], "little") == 9600
    assert header[171:] == bytes(85)
    fields = unpack_header(header + bytes(9600))
    assert fields["shape"] == (48, 50) and fields["cnt0"] == 123456789012
    assert fields["dtype"] == "<f4" and fields["name"] == "dm00disp04"
    with pytest.raises(ValueError, match="longer than 127"):
        pack_header("x" * 128, 9, 1, 1, 1, 0, 0, 4)
    with pytest.raises(ValueError, match="256-byte header"):
        unpack_header(b"\0" * 100)


@pytest.fixture
def relay(shm, in_thread):
    """A 48x50 float32 stream 'cam', a 1-D uint16 stream 'vec', and a relay serving both."""
    cam = Stream.create("cam", (48, 50), "float32", ring=4)
    vec = Stream.create("vec", (7,), "uint16", ring=0)
    server = ImageRelayServer("tcp://127.0.0.1:*", ["cam", "vec", "later"], max_rate_hz=20.0)
    halt = in_thread(server.poll, 5)
    yield server, cam, vec, halt
    halt()
    server.close()
    cam.close()
    vec.close()


def test_relayed_frames_carry_cnt0_shape_and_pixels(relay):
    server, cam, vec, _ = relay
    client = RelayClient(server.address, "cam")
    assert client.get(0.3) is None                    # nothing written yet
    frame = np.random.default_rng(1).normal(size=(48, 50)).astype(np.float32)
    cnt0 = cam.write(frame, atime=1700000000.25)
    header, got = client.get(2.0)
    assert header["cnt0"] == cnt0 == cam.cnt0
    assert header["shape"] == (48, 50) and got.dtype == np.float32
    assert np.array_equal(got, frame)
    assert header["atime"] == pytest.approx(1700000000.25)
    assert client.get(0.3) is None                    # cnt0 unchanged: no second copy
    cam.write(frame * 2)
    header, got = client.get(2.0)
    assert header["cnt0"] == cnt0 + 1 and np.array_equal(got, frame * 2)
    v = RelayClient(server.address, "vec")
    vec.write(np.arange(7, dtype=np.uint16), cnt0=41)
    header, got = v.get(2.0)
    assert header["shape"] == (7,) and header["cnt0"] == 41
    assert got.dtype == np.uint16 and got.tolist() == list(range(7))
    client.close()
    v.close()


def test_one_frame_per_request_capped_at_the_rate(relay):
    """A writer at ~1 kHz; a greedy client asking continuously for 1 s gets at most
    20 Hz x 1 s (+1) frames, each newer than the last."""
    server, cam, _, _ = relay
    stop = threading.Event()

    def write():
        frame = np.zeros((48, 50), np.float32)
        while not stop.is_set():
            cam.write(frame)
            time.sleep(0.001)

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    client = RelayClient(server.address, "cam")
    try:
        counts = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            got = client.get(0.2)
            if got is not None:
                counts.append(got[0]["cnt0"])
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        writer.join(2)
        client.close()
    assert 2 <= len(counts) <= 20 * elapsed + 2
    assert all(b > a for a, b in zip(counts, counts[1:]))
    assert counts[-1] - counts[0] > len(counts)       # frames in between were skipped


def test_unknown_stream_is_an_error_and_a_late_stream_is_picked_up(relay):
    server, *_ = relay
    with pytest.raises(RelayError, match="'nope' is not relayed here"):
        RelayClient(server.address, "nope").get(2.0)
    late = RelayClient(server.address, "later")
    assert late.get(0.2) is None                       # does not exist yet
    stream = Stream.create("later", (3, 4), "float64")
    stream.write(np.ones((3, 4)))
    got = None
    deadline = time.monotonic() + 5
    while got is None and time.monotonic() < deadline:
        got = late.get(0.5)
    assert got is not None and got[0]["shape"] == (3, 4) and got[1].dtype == np.float64
    stream = Stream.create("later", (2, 2), "float32")  # re-created with another shape
    stream.write(np.full((2, 2), 5, np.float32))
    got = None
    deadline = time.monotonic() + 5
    while (got is None or got[0]["shape"] != (2, 2)) and time.monotonic() < deadline:
        got = late.get(0.5)
    assert got[0]["shape"] == (2, 2) and got[1].tolist() == [[5, 5], [5, 5]]
    late.close()


def test_three_d_streams_are_refused_clearly(shm, in_thread):
    Stream.create("cube", (2, 3, 4), "float32").write(np.zeros((2, 3, 4), np.float32))
    server = ImageRelayServer("tcp://127.0.0.1:*", ["cube"])
    halt = in_thread(server.poll, 5)
    try:
        with pytest.raises(RelayError, match="3-D"):
            RelayClient(server.address, "cube").get(3.0)
    finally:
        halt()
        server.close()


def test_closing_the_server_hangs_up_on_its_clients(relay):
    server, cam, _, halt = relay
    client = RelayClient(server.address, "cam")
    cam.write(np.zeros((48, 50), np.float32))
    assert client.get(2.0) is not None
    assert client.get(0.2) is None                     # a credit is now outstanding
    halt()
    server.close()
    assert client._socket.poll(2000)
    assert client.get(0.5) is None and client.hung_up
    client.close()


def test_bad_arguments():
    with pytest.raises(ValueError, match="max_rate_hz"):
        ImageRelayServer("tcp://127.0.0.1:*", ["a"], max_rate_hz=0)
    with pytest.raises(ValueError, match="stream_names"):
        ImageRelayServer("tcp://127.0.0.1:*", [])
    with pytest.raises(ValueError, match="stream name"):
        RelayClient("tcp://127.0.0.1:1", "")
    assert HANGUP == b"\0"


def test_a_stream_left_mid_write_does_not_stop_the_relay_of_the_others(relay):
    """A writer killed mid-frame holds 'cam''s write flag: 'vec' is still served (the whole
    server used to die), and 'cam' again once a writer finishes a frame."""
    server, cam, vec, _ = relay
    cam.write(np.ones((48, 50), np.float32))
    cam_client, vec_client = RelayClient(server.address, "cam"), RelayClient(server.address, "vec")
    assert cam_client.get(2.0)[0]["cnt0"] == 1
    cam.header.write = 1
    cam.header.cnt0 += 1
    assert cam_client.get(0.3) is None
    vec.write(np.arange(7, dtype=np.uint16))
    assert vec_client.get(2.0)[0]["cnt0"] == 1
    cam.write(np.full((48, 50), 3, np.float32))   # a new writer's frame (it clears the flag)
    header, got = cam_client.get(2.0)
    assert header["cnt0"] == 3 and np.all(got == 3)
    cam_client.close()
    vec_client.close()


def test_a_frame_that_came_after_a_timeout_is_not_returned_later(relay):
    """get() timed out; the server answered that request with the next frame meanwhile. The next
    get() must not return that queued, by now stale frame but the current one."""
    server, cam, _, _ = relay
    client = RelayClient(server.address, "cam")
    assert client.get(0.05) is None
    cam.write(np.ones((48, 50), np.float32))            # answers the request that timed out
    time.sleep(0.3)
    cam.write(np.full((48, 50), 2, np.float32))
    header, got = client.get(2.0)
    assert header["cnt0"] == 2 and np.all(got == 2)
    client.close()
