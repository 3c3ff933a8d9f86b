"""Telemetry over ZeroMQ + msgpack: a never-blocking publisher, a subscriber, CURVE security.

Wire format (schema ``SCHEMA_VERSION``): a two-frame message ``[topic, body]``; ``topic`` is the
ASCII topic name (one of :data:`TOPICS`), ``body`` is a msgpack map of plain values only
(nil/bool/int/float/str/list/map)::

    {"v": 1, "service": "rtfa-worker", "topic": "estimate", "seq": 42, "ts": 1718000000.123,
     "msg": {...}}

``ts`` is the publish time, unix seconds (CLOCK_REALTIME); ``seq`` counts this publisher's
messages of that topic from 0, so a subscriber sees its own gaps (a restart starts again at 0); ``msg`` is the topic's payload (numpy
arrays become lists, numpy scalars Python numbers). Any language with msgpack and ZeroMQ
decodes it. Topics and their payload keys are listed in ``docs/deploying.md``.

Never blocking, drops counted, subscribers isolated: the socket is an XPUB with a send
high-water mark per subscriber, sent with ``NOBLOCK``. It first tries with ``XPUB_NODROP``
set, which refuses (EAGAIN) when a matching subscriber's queue is full: that is counted in
:attr:`TelemetryPublisher.drops` (``counters`` messages carry it as ``telemetry_drops``),
``publish`` returns False, and the message goes out again in lossy mode, so every subscriber
that keeps up still gets it. libzmq then parks the full subscriber until it has read half its
queue: it misses the messages meanwhile without further refusals, so ``drops`` counts overflow
EPISODES (publishes that found a queue full), and the subscriber counts the exact number it
missed from the gaps in ``seq`` (:attr:`TelemetrySubscriber.missed`). One stuck viewer never
costs the loop time nor the other viewers a message. ZMTP heartbeats (``heartbeat_s``)
disconnect peers that vanished without closing.
"""
from __future__ import annotations

import ipaddress
import os
import re
import threading
import time
from dataclasses import dataclass

import msgpack
import numpy as np
import zmq

SCHEMA_VERSION = 1
TOPICS = ("state", "estimate", "timing", "counters", "dm")
MAX_MESSAGE_BYTES = 1 << 20      # larger incoming messages drop the connection (ZMQ_MAXMSGSIZE)


# ----------------------------------------------------------------------------- encoding
def _plain(obj):
    """msgpack ``default`` hook: numpy arrays → lists, numpy scalars → Python scalars."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"cannot encode a {type(obj).__name__} ({obj!r:.60}): telemetry carries "
                    "only numbers, strings, lists, dicts and numpy arrays")


def pack(obj) -> bytes:
    """msgpack bytes of ``obj`` with numpy values made plain (the one encoder of services/)."""
    return msgpack.packb(obj, default=_plain, use_bin_type=True)


def unpack(data: bytes):
    """The object of msgpack ``data``; raises ValueError on bytes that are not one msgpack
    object (maps with non-string keys are allowed: keys are taken as they come)."""
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except (ValueError, msgpack.UnpackException, TypeError) as exc:
        detail = f": {exc}" if str(exc) else ""
        raise ValueError(f"not a msgpack object ({type(exc).__name__}{detail})") from None


# ----------------------------------------------------------------------------- security
@dataclass(frozen=True)
class CurveConfig:
    """ZeroMQ CURVE keys (files made by ``zmq.auth.create_certificates``).

    A server (PUB, REP, relay ROUTER) uses ``secret_key_file`` (its ``.key_secret``) and
    ``authorized_clients_dir`` (the clients' public ``.key`` files; anyone else is refused). A
    client uses its own ``secret_key_file`` and the server's public ``server_public_key_file``.
    """

    secret_key_file: str
    authorized_clients_dir: str | None = None
    server_public_key_file: str | None = None


def is_local_address(address: str) -> bool:
    """True for ipc://, inproc:// and tcp:// on a loopback interface (127.0.0.0/8, ::1,
    localhost): addresses other machines cannot reach."""
    if address.startswith(("ipc://", "inproc://")):
        return True
    match = re.fullmatch(r"tcp://(\[[^\]]+\]|[^:/]+):(\d+|\*)", address)
    if match is None:
        return False
    host = match.group(1).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_auth_lock = threading.Lock()
_authenticators: dict[int, "zmq.auth.thread.ThreadAuthenticator"] = {}


def _require_curve() -> None:
    if not zmq.has("curve"):
        raise RuntimeError(f"this libzmq {zmq.zmq_version()} has no CURVE support "
                           "(build pyzmq against libzmq with libsodium)")


def secure_server(socket: zmq.Socket, address: str, curve: CurveConfig | None) -> None:
    """Make ``socket`` a CURVE server before it binds to ``address``.

    Binding anything but a loopback/ipc address without ``curve`` raises ValueError naming the
    address: a public interface must authenticate its clients.
    """
    if curve is None:
        if not is_local_address(address):
            raise ValueError(f"address {address!r} is not a loopback/ipc address: binding it "
                             "needs CURVE keys (curve.secret_key_file and "
                             "curve.authorized_clients_dir)")
        return
    _require_curve()
    import zmq.auth
    import zmq.auth.thread

    if not curve.authorized_clients_dir or not os.path.isdir(curve.authorized_clients_dir):
        raise ValueError(f"curve.authorized_clients_dir={curve.authorized_clients_dir!r} must be "
                         "a directory of client public keys (.key files)")
    public, secret = zmq.auth.load_certificate(curve.secret_key_file)
    if secret is None:
        raise ValueError(f"curve.secret_key_file={curve.secret_key_file!r} holds no secret key "
                         "(give the .key_secret file)")
    context = socket.context
    domain = "rtfa:" + os.path.abspath(curve.authorized_clients_dir)
    with _auth_lock:
        auth = _authenticators.get(id(context))
        if auth is None:
            auth = zmq.auth.thread.ThreadAuthenticator(context)
            auth.start()
            _authenticators[id(context)] = auth
        auth.configure_curve(domain=domain, location=curve.authorized_clients_dir)
    socket.zap_domain = domain.encode()
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_server = True


def secure_client(socket: zmq.Socket, curve: CurveConfig | None) -> None:
    """Make ``socket`` a CURVE client of the server whose public key ``curve`` names."""
    if curve is None:
        return
    _require_curve()
    import zmq.auth

    if not curve.server_public_key_file:
        raise ValueError("curve.server_public_key_file is required on a client")
    public, secret = zmq.auth.load_certificate(curve.secret_key_file)
    if secret is None:
        raise ValueError(f"curve.secret_key_file={curve.secret_key_file!r} holds no secret key "
                         "(give the .key_secret file)")
    server_public, _ = zmq.auth.load_certificate(curve.server_public_key_file)
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_serverkey = server_public


def bind(socket: zmq.Socket, address: str, curve: CurveConfig | None) -> str:
    """Secure (see :func:`secure_server`) and bind ``socket``; return the bound endpoint (the
    real port when ``address`` ends in ``:*`` or ``:0``)."""
    if address.startswith("tcp://") and address.endswith(":0"):
        address = address[:-2] + ":*"
    secure_server(socket, address, curve)
    try:
        socket.bind(address)
    except zmq.ZMQError as exc:
        raise OSError(f"cannot bind {address!r}: {exc}") from None
    return socket.getsockopt_string(zmq.LAST_ENDPOINT)


# ----------------------------------------------------------------------------- publishing
class SocketOwner:
    """Owns one ZeroMQ socket ``self._socket``; a context manager.

    ``close()`` discards what is still queued (``_linger = 0``); a subclass whose last messages
    must still go out (a control reply to ``shutdown``) sets ``_linger = None``: the socket's
    own LINGER.
    """

    _socket: zmq.Socket
    _linger: int | None = 0

    def close(self) -> None:
        if not self._socket.closed:
            self._socket.close(self._linger)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class TelemetryPublisher(SocketOwner):
    """Publishes ``service``'s telemetry on an XPUB socket bound to ``address``; never blocks.

    Parameters
    ----------
    service : service name carried in every message (e.g. "rtfa-worker").
    address : endpoint to bind; ``tcp://127.0.0.1:*`` binds an ephemeral port (see
        :attr:`address`). Non-loopback addresses need ``curve``.
    hwm : messages queued per subscriber before that subscriber starts missing messages
        (``publish`` returns False and counts a drop).
    curve : CURVE server keys, or None on loopback.
    heartbeat_s : ZMTP ping interval; a peer silent for 3× this is disconnected.
    sndbuf : kernel send buffer per subscriber connection, bytes (0: the OS default, which
        autotunes to megabytes). A small one bounds how stale a slow subscriber's messages get
        and makes a stuck one overflow (counted) before the heartbeat disconnects it.
    """

    def __init__(self, service: str, address: str = "tcp://127.0.0.1:7704", hwm: int = 1000,
                 curve: CurveConfig | None = None, heartbeat_s: float = 1.0, sndbuf: int = 0):
        if int(hwm) < 1:
            raise ValueError(f"hwm={hwm} must be >= 1 message")
        if int(sndbuf) < 0:
            raise ValueError(f"sndbuf={sndbuf} must be >= 0 bytes (0 = the OS default)")
        self.service = service
        self.drops = 0
        self._seq = dict.fromkeys(TOPICS, 0)
        self._context = zmq.Context.instance()
        sock = self._socket = self._context.socket(zmq.XPUB)
        try:
            sock.setsockopt(zmq.XPUB_NODROP, 1)
            sock.sndhwm = int(hwm)
            sock.linger = 0
            sock.maxmsgsize = MAX_MESSAGE_BYTES
            sock.heartbeat_ivl = int(heartbeat_s * 1000)
            sock.heartbeat_timeout = int(3 * heartbeat_s * 1000)
            if sndbuf:
                sock.sndbuf = int(sndbuf)
            self.address = bind(sock, address, curve)
        except BaseException:
            sock.close(0)
            raise
        self._topics = {t: t.encode() for t in TOPICS}

    def publish(self, topic: str, payload: dict) -> bool:
        """Send ``payload`` under ``topic`` without waiting; False when it found a subscriber's
        queue full (counted in ``drops``; that subscriber misses it, the others get it).

        ``counters`` payloads get ``telemetry_drops`` (this publisher's drop count) added.
        Raises ValueError for an unknown topic, TypeError for a value msgpack cannot carry.
        """
        topic_bytes = self._topics.get(topic)
        if topic_bytes is None:
            raise ValueError(f"telemetry topic {topic!r} is not one of {TOPICS}")
        if topic == "counters":
            payload = {**payload, "telemetry_drops": self.drops}
        body = pack({"v": SCHEMA_VERSION, "service": self.service, "topic": topic,
                     "seq": self._seq[topic], "ts": time.time(), "msg": payload})
        self._seq[topic] += 1
        sock = self._socket
        if sock.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            self._drain_subscriptions()
        try:
            sock.send_multipart((topic_bytes, body), zmq.NOBLOCK, copy=False)
        except zmq.Again:   # some subscriber's queue is full: it misses this one, others not
            self.drops += 1
            sock.setsockopt(zmq.XPUB_NODROP, 0)
            try:
                sock.send_multipart((topic_bytes, body), zmq.NOBLOCK, copy=False)
            finally:
                sock.setsockopt(zmq.XPUB_NODROP, 1)
            return False
        return True

    def _drain_subscriptions(self) -> None:
        """Read the (un)subscription notices an XPUB queues, so they never pile up."""
        try:
            while True:
                self._socket.recv(zmq.NOBLOCK)
        except zmq.Again:
            pass


class Throttle:
    """Publish on change and at least every ``max_interval_s``, never more often than
    ``min_interval_s`` (the observatory rule: on change and at least every 10 s).

    ``due(value)`` is True when ``value`` differs from the last accepted one (and
    ``min_interval_s`` has passed), or when ``max_interval_s`` has passed since the last True.
    ``due()`` without a value counts as a change: a periodic timer (timing at 10 Hz is
    ``Throttle(min_interval_s=0.1)``). Times are ``time.monotonic()`` seconds.
    """

    _NOTHING = object()

    def __init__(self, min_interval_s: float = 0.0, max_interval_s: float = 10.0):
        if min_interval_s < 0 or max_interval_s <= 0 or min_interval_s > max_interval_s:
            raise ValueError(f"need 0 <= min_interval_s ({min_interval_s}) <= max_interval_s "
                             f"({max_interval_s}) and max_interval_s > 0")
        self.min_interval_s = float(min_interval_s)
        self.max_interval_s = float(max_interval_s)
        self._last_time = -float("inf")
        self._last_value = self._NOTHING

    def due(self, value=_NOTHING, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        elapsed = now - self._last_time
        if elapsed >= self.max_interval_s:
            fire = True
        elif elapsed < self.min_interval_s:
            fire = False
        else:
            fire = value is self._NOTHING or not _same(value, self._last_value)
        if fire:
            self._last_time = now
            if value is not self._NOTHING:
                self._last_value = value
        return fire


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and \
            a.shape == b.shape and bool(np.array_equal(a, b))
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False


# ----------------------------------------------------------------------------- subscribing
class TelemetrySubscriber(SocketOwner):
    """Receives telemetry from one or more publishers (SUB connected to each address).

    Parameters
    ----------
    addresses : one endpoint or a list of them.
    topics : topic names to receive; None for all.
    curve : CURVE client keys when the publishers use CURVE.

    ``missed`` counts messages a publisher sent that this subscriber never got (gaps in
    ``seq``, per service and topic); ``malformed`` counts messages that were not valid telemetry.
    """

    def __init__(self, addresses, topics=None, curve: CurveConfig | None = None):
        if isinstance(addresses, str):
            addresses = [addresses]
        self.addresses = list(addresses)
        if not self.addresses:
            raise ValueError("addresses: at least one telemetry endpoint is needed")
        if topics is not None:
            topics = list(topics)
            unknown = [t for t in topics if t not in TOPICS]
            if unknown:
                raise ValueError(f"topics {unknown} are not telemetry topics {TOPICS}")
        self.topics = topics
        self.missed = 0
        self.malformed = 0
        self._last_seq: dict[tuple[str, str], int] = {}
        sock = self._socket = zmq.Context.instance().socket(zmq.SUB)
        sock.linger = 0
        sock.maxmsgsize = MAX_MESSAGE_BYTES
        secure_client(sock, curve)
        for topic in topics if topics is not None else [""]:
            sock.setsockopt(zmq.SUBSCRIBE, topic.encode())
        for address in self.addresses:
            sock.connect(address)

    def recv(self, timeout: float = 1.0) -> dict | None:
        """The next message dict (``v, service, topic, seq, ts, msg``) within ``timeout`` s, or
        None. Malformed messages are counted and skipped."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if not self._socket.poll(max(0, int(remaining * 1000))):
                return None
            message = self._decode(self._socket.recv_multipart())
            if message is not None:
                return message

    def _decode(self, frames: list[bytes]) -> dict | None:
        try:
            if len(frames) != 2:
                raise ValueError(f"{len(frames)} frames")
            body = unpack(frames[1])
            if not isinstance(body, dict) or not isinstance(body.get("msg"), dict) \
                    or body.get("topic") != frames[0].decode("ascii", "replace") \
                    or not isinstance(body.get("seq"), int):
                raise ValueError("not a telemetry map")
        except ValueError:
            self.malformed += 1
            return None
        if self.topics is not None and body["topic"] not in self.topics:
            return None   # a longer topic sharing a subscribed prefix
        key = (str(body.get("service")), body["topic"])
        last = self._last_seq.get(key)
        if last is not None and body["seq"] > last + 1:
            self.missed += body["seq"] - last - 1
        self._last_seq[key] = body["seq"]
        return body
