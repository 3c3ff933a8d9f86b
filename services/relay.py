"""Relay stream frames to remote viewers the milkzmq way, over ZeroMQ ROUTER/DEALER.

Protocol (credit flow control): a client sends a stream name; the server answers with ONE frame
of that stream when its cnt0 differs from the last frame that client got, and no sooner than
``1 / max_rate_hz`` after it. A slow client just gets fewer frames; nothing queues. Messages
from the server:

- a frame: the 256-byte milkzmq header (:func:`pack_header`), then the pixels, native
  little-endian, C order ([y, x] for 2-D);
- a hang-up: one byte, ``b"\\0"``, sent to every known client when the server closes;
- an error: ``b"ERR "`` + text (2..255 bytes), e.g. for a stream this server does not relay.

Header (little-endian, packed): 0–127 stream name (NUL padded) · 128 datatype u8 (ImageStreamIO
code) · 129 size0 u32 (x) · 133 size1 u32 (y; 0 for a 1-D stream) · 137 cnt0 u64 · 145
atime.tv_sec u64 · 153 atime.tv_nsec u64 · 161, 163, 165 xrif difference/reorder/compress i16
(0: not compressed) · 167 data size u32 · pixels at 256. milkzmq fills the time fields from the
frame's acquisition time (``atime``), and so do we.

The C++ milkzmq uses libzmq's draft CLIENT/SERVER sockets, which pyzmq wheels lack: this relay
speaks the same header and credit rule over ROUTER/DEALER and does NOT interoperate with C++
milkzmq peers. 3-D streams are not relayed (the header carries two axes).
"""
from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import numpy as np
import zmq

from streams import Stream
from streams.errors import StreamError
from streams.layout import DATATYPE_CODES, DATATYPES

from .telemetry import CurveConfig, SocketOwner, bind, secure_client

HEADER_SIZE = 256
NAME_SIZE = 128
HANGUP = b"\0"
ERROR_PREFIX = b"ERR "
_HEADER = struct.Struct("<128sBIIQQQhhhI")    # the fields at offsets 0..170, packed
REOPEN_INTERVAL_S = 1.0                      # how often a missing/re-created stream is re-checked
MAX_CLIENTS = 1024


def pack_header(name: str, datatype: int, size0: int, size1: int, cnt0: int, tv_sec: int,
                tv_nsec: int, data_size: int) -> bytes:
    """The 256-byte milkzmq header (see the module docstring for the offsets)."""
    encoded = name.encode()
    if len(encoded) >= NAME_SIZE:
        raise ValueError(f"stream name {name!r} is longer than {NAME_SIZE - 1} bytes")
    return _HEADER.pack(encoded, datatype, size0, size1, cnt0, tv_sec, tv_nsec, 0, 0, 0,
                        data_size).ljust(HEADER_SIZE, b"\0")


def unpack_header(message: bytes) -> dict:
    """The header fields of a relayed frame message, plus its numpy ``shape`` and ``dtype``."""
    if len(message) < HEADER_SIZE:
        raise ValueError(f"a relay frame starts with a {HEADER_SIZE}-byte header; got "
                         f"{len(message)} bytes")
    (name, datatype, size0, size1, cnt0, tv_sec, tv_nsec, xrif_difference, xrif_reorder,
     xrif_compress, data_size) = _HEADER.unpack_from(message)
    if datatype not in DATATYPES:
        raise ValueError(f"relay header datatype code {datatype} is not an ImageStreamIO type")
    return {"name": name.rstrip(b"\0").decode("utf-8", "replace"), "datatype": datatype,
            "dtype": DATATYPES[datatype].str, "size0": size0, "size1": size1, "cnt0": cnt0,
            "atime": tv_sec + tv_nsec * 1e-9, "tv_sec": tv_sec, "tv_nsec": tv_nsec,
            "xrif": (xrif_difference, xrif_reorder, xrif_compress), "data_size": data_size,
            "shape": (size1, size0) if size1 else (size0,)}


class RelayError(RuntimeError):
    """The relay server refused a request (its ``ERR`` message) or sent a bad frame."""


@dataclass
class _Credit:
    pending: bool = False
    last_frame: tuple[int, int] = (-1, -1)    # (source generation, cnt0) of the last frame sent
    last_sent: float = -float("inf")


LATEST_TIMEOUT_S = 0.001   # a write flag held longer: a stuck stream, skipped this time


class _Source:
    """One relayed stream: opened lazily, re-opened when re-created, framed once per cnt0."""

    def __init__(self, name: str):
        self.name = name
        self.stream: Stream | None = None
        self.generation = 0          # bumped at each (re)open: a re-created stream restarts cnt0
        self._checked = -float("inf")
        self._message: bytearray | None = None
        self._pixels: np.ndarray | None = None
        self._framed_cnt0 = -1

    def current(self, now: float) -> Stream | None:
        """The open stream (None while absent); re-opens a re-created one at most 1/s."""
        if now - self._checked < REOPEN_INTERVAL_S:
            return self.stream
        self._checked = now
        s = self.stream
        if s is not None:
            try:
                if not s.replaced():
                    return s
            except FileNotFoundError:
                pass
            s.close()
            self.stream = self._message = None
        try:
            s = Stream.open(self.name)
        except (FileNotFoundError, StreamError):
            return None
        if len(s.shape) > 2:
            s.close()
            raise RelayError(f"stream '{self.name}' is 3-D {s.shape}: the relay header carries "
                             "two axes")
        self.stream = s
        self.generation += 1
        self._pixels = None
        self._framed_cnt0 = -1
        return s

    def message(self) -> tuple[int, bytearray]:
        """(cnt0, header + pixels) of the newest frame, built once per new cnt0."""
        s = self.stream
        if self._message is None:
            nbytes = int(np.prod(s.shape)) * s.dtype.itemsize
            self._message = bytearray(HEADER_SIZE + nbytes)
            self._pixels = np.frombuffer(self._message, s.dtype, offset=HEADER_SIZE
                                         ).reshape(s.shape)
        if s.cnt0 != self._framed_cnt0:
            _, info = s.latest(out=self._pixels, timeout=LATEST_TIMEOUT_S)
            size0 = s.shape[-1]
            size1 = s.shape[0] if len(s.shape) == 2 else 0
            sec, nsec = divmod(info.atime_ns, 1_000_000_000)
            self._message[:HEADER_SIZE] = pack_header(
                self.name, DATATYPE_CODES[s.dtype], size0, size1, info.cnt0, sec, nsec,
                self._pixels.nbytes)
            self._framed_cnt0 = info.cnt0
        return self._framed_cnt0, self._message

    def close(self) -> None:
        if self.stream is not None:
            self._pixels = self._message = None
            self.stream.close()
            self.stream = None


class ImageRelayServer(SocketOwner):
    """Serves frames of ``stream_names`` to :class:`RelayClient` peers at ``address``.

    Call :meth:`poll` repeatedly (or :meth:`serve`); it answers requests and sends the frames
    that are due. Streams may appear, vanish and be re-created while it runs.

    Parameters
    ----------
    address : ROUTER endpoint (``tcp://127.0.0.1:7720``; ``:*`` picks a free port).
    stream_names : the streams it relays; requests for others get an ``ERR`` reply.
    max_rate_hz : most frames per second sent to one client for one stream.
    curve : CURVE server keys (required for a non-loopback address).
    """

    def __init__(self, address: str, stream_names, max_rate_hz: float = 10.0,
                 curve: CurveConfig | None = None):
        if not max_rate_hz > 0:
            raise ValueError(f"max_rate_hz={max_rate_hz} must be > 0")
        names = list(stream_names)
        if not names:
            raise ValueError("stream_names: give at least one stream to relay")
        self.min_interval_s = 1.0 / float(max_rate_hz)
        self.frames_sent = 0
        self._sources = {name: _Source(name) for name in names}
        self._credits: dict[tuple[bytes, str], _Credit] = {}
        sock = self._socket = zmq.Context.instance().socket(zmq.ROUTER)
        try:
            sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
            sock.linger = 200
            sock.maxmsgsize = 4096
            self.address = bind(sock, address, curve)
        except BaseException:
            sock.close(0)
            raise

    @property
    def stream_names(self) -> list[str]:
        return list(self._sources)

    def poll(self, timeout_ms: int = 0) -> int:
        """Take the pending requests (waiting up to ``timeout_ms`` for one when no credit is
        outstanding), then send the frames that are due; the number of frames sent."""
        sock = self._socket
        wait = 0 if any(c.pending for c in self._credits.values()) else int(timeout_ms)
        while sock.poll(wait, zmq.POLLIN):
            wait = 0
            frames = sock.recv_multipart(zmq.NOBLOCK)
            if len(frames) == 2:
                self._request(frames[0], frames[1])
        return self._send_due()

    def serve(self, should_stop, tick_s: float = 0.005) -> None:
        """Poll until ``should_stop()`` is true, waking at least every ``tick_s`` seconds."""
        while not should_stop():
            sent = self.poll(timeout_ms=int(tick_s * 1000))
            if not sent and any(c.pending for c in self._credits.values()):
                time.sleep(tick_s)

    def _request(self, client: bytes, payload: bytes) -> None:
        name = payload.rstrip(b"\0").decode("utf-8", "replace")
        if name not in self._sources:
            self._send(client, ERROR_PREFIX + f"stream {name!r:.80} is not relayed here; "
                       f"relayed: {sorted(self._sources)}".encode()[:250])
            return
        key = (client, name)
        credit = self._credits.get(key)
        if credit is None:
            if len(self._credits) >= MAX_CLIENTS:
                self._forget_idle()
            if len(self._credits) >= MAX_CLIENTS:
                self._send(client, ERROR_PREFIX + f"{MAX_CLIENTS} relay clients are waiting "
                           "for frames; try later".encode())
                return
            credit = self._credits[key] = _Credit()
        credit.pending = True

    def _forget_idle(self) -> None:
        """Drop the clients that hold no credit (they ask again with their next request)."""
        for key in [k for k, c in self._credits.items() if not c.pending]:
            del self._credits[key]

    def _send_due(self) -> int:
        now = time.monotonic()
        sent = 0
        for (client, name), credit in list(self._credits.items()):
            if not credit.pending or now - credit.last_sent < self.min_interval_s:
                continue
            source = self._sources[name]
            try:
                stream = source.current(now)
            except RelayError as exc:
                self._send(client, ERROR_PREFIX + str(exc).encode()[:250])
                credit.pending = False
                continue
            if stream is None or stream.cnt0 == 0 or \
                    (source.generation, stream.cnt0) == credit.last_frame:
                continue
            try:
                cnt0, message = source.message()
            except StreamError:     # a writer killed mid-frame: this stream only, not the relay
                continue
            if self._send(client, message):
                credit.pending = False
                credit.last_frame = (source.generation, cnt0)
                credit.last_sent = now
                sent += 1
        self.frames_sent += sent
        return sent

    def _send(self, client: bytes, message) -> bool:
        """Send to one client; a client that is gone is forgotten."""
        try:
            self._socket.send_multipart((client, message), zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False
        except zmq.ZMQError as exc:
            if exc.errno != zmq.EHOSTUNREACH:
                raise
            for key in [k for k in self._credits if k[0] == client]:
                del self._credits[key]
            return False

    def close(self) -> None:
        """Send the one-byte hang-up to every known client, then close."""
        if self._socket.closed:
            return
        for client in {k[0] for k in self._credits}:
            self._send(client, HANGUP)
        self._credits.clear()
        for source in self._sources.values():
            source.close()
        self._socket.close()



class RelayClient(SocketOwner):
    """Requests frames of stream ``name`` from an :class:`ImageRelayServer` (a DEALER).

    Each :meth:`get` sends one request (one credit). ``hung_up`` becomes True when the server
    sent its hang-up; the next :meth:`get` asks again, so a restarted server answers.
    """

    def __init__(self, address: str, name: str, curve: CurveConfig | None = None):
        if not name or len(name.encode()) >= NAME_SIZE:
            raise ValueError(f"stream name {name!r} must be 1..{NAME_SIZE - 1} bytes")
        self.address = address
        self.name = name
        self.hung_up = False
        sock = self._socket = zmq.Context.instance().socket(zmq.DEALER)
        sock.linger = 0
        secure_client(sock, curve)
        sock.connect(address)

    def get(self, timeout: float = 1.0) -> tuple[dict, np.ndarray] | None:
        """The next frame as (header dict, array), or None on timeout or hang-up.

        A frame that answered an earlier request after its ``get`` had timed out is dropped,
        not returned now: it may be long stale. Raises RelayError when the server refuses the
        stream or sends a malformed frame.
        """
        while self._socket.poll(0):
            if self._socket.recv() == HANGUP:        # queued while no get was waiting
                self.hung_up = True
                return None
        self._socket.send(self.name.encode())
        if not self._socket.poll(int(timeout * 1000)):
            return None
        message = self._socket.recv()
        if message == HANGUP:
            self.hung_up = True
            return None
        self.hung_up = False
        if message.startswith(ERROR_PREFIX) and len(message) < HEADER_SIZE:
            raise RelayError(f"relay {self.address}: {message[4:].decode('utf-8', 'replace')}")
        try:
            header = unpack_header(message)
        except ValueError as exc:
            raise RelayError(f"relay {self.address}: {exc}") from None
        dtype = np.dtype(header["dtype"])
        expected = int(np.prod(header["shape"])) * dtype.itemsize
        if len(message) - HEADER_SIZE != expected or header["data_size"] != expected:
            raise RelayError(f"relay {self.address}: frame of shape {header['shape']} "
                             f"{dtype} needs {expected} data bytes, message has "
                             f"{len(message) - HEADER_SIZE} (header says "
                             f"{header['data_size']})")
        frame = np.frombuffer(message, dtype, offset=HEADER_SIZE).reshape(header["shape"])
        return header, frame

