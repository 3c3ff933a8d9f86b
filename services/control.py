"""Control over ZeroMQ REP + msgpack: validated requests in, one reply out, never a crash.

Request: ONE msgpack object, either a map ``{"cmd": "set", "args": ["gain", 0.5]}`` or the
CLI-ish string ``"set gain 0.5"`` (split on whitespace; values are parsed by the key's
:class:`Setting`). Commands:

=========================  ===================================================================
``status``                 the state, nothing changes
``loop open|close``        open or close the loop
``set KEY VALUE``          KEY one of the target's ``settable`` (worker: gain, leak, tc,
                           method, model; dm-sink: saturation_fraction, saturation_frames),
                           VALUE checked against its type and range/choices
``zero``                   zero the target's command (its DM channel, integrator)
``save``                   save the state that survives a restart
``shutdown``               stop the service (the reply is sent first)
=========================  ===================================================================

Reply: a msgpack map ``{"v": SCHEMA_VERSION, "ok": bool, "error": str | None, "state": map}``,
``state`` being ``target.control_status()`` after the command (None only when the status itself
failed). A malformed, unknown or out-of-range request, or an exception raised by the target,
gets ``ok: false`` and an ``error`` naming the problem; the server answers every request exactly
once and never raises from :meth:`ControlServer.poll`.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import zmq

from .telemetry import MAX_MESSAGE_BYTES, SCHEMA_VERSION, CurveConfig, SocketOwner, bind, pack, \
    secure_client, unpack

COMMANDS = {"status": 0, "loop": 1, "set": 2, "zero": 0, "save": 0, "shutdown": 0}
LOOP_STATES = ("open", "close")
MAX_REQUESTS_PER_POLL = 64


class RequestError(ValueError):
    """A control request that cannot be carried out; the message is the reply's ``error``."""


@dataclass(frozen=True)
class Setting:
    """A settable key: its type and its inclusive range or its choices.

    ``kind`` is float, int, bool or str. Strings (from the CLI form) are converted; floats must
    be finite; an int accepts an integral float (150.0); a bool is never taken for a number.
    """

    kind: type
    low: float | None = None
    high: float | None = None
    choices: tuple | None = None
    help: str = ""

    def parse(self, key: str, value):
        """``value`` converted to ``kind`` and checked; RequestError naming ``key`` otherwise."""
        got = f"{value!r} ({type(value).__name__})"
        if self.kind is bool:
            value = _parse_bool(key, value)
        elif self.kind in (int, float):
            if isinstance(value, str):
                try:
                    value = float(value) if self.kind is float else _parse_int_text(value)
                except ValueError:
                    raise RequestError(f"set {key}: expected a {self.kind.__name__}, got "
                                       f"{got}") from None
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise RequestError(f"set {key}: expected a {self.kind.__name__}, got {got}")
            if not math.isfinite(value):
                raise RequestError(f"set {key}: expected a finite number, got {got}")
            if self.kind is int:
                if value != int(value):
                    raise RequestError(f"set {key}: expected an integer, got {got}")
                value = int(value)
            else:
                value = float(value)
            if (self.low is not None and value < self.low) or \
                    (self.high is not None and value > self.high):
                raise RequestError(f"set {key}: {value!r} is out of range "
                                   f"[{self.low}, {self.high}]")
        elif not isinstance(value, self.kind):
            raise RequestError(f"set {key}: expected a {self.kind.__name__}, got {got}")
        if self.choices is not None and value not in self.choices:
            raise RequestError(f"set {key}: {value!r} is not one of {list(self.choices)}")
        return value

    def describe(self) -> dict:
        """Plain description (for status replies and ``rtfa ctl`` help)."""
        return {"type": self.kind.__name__, "low": self.low, "high": self.high,
                "choices": list(self.choices) if self.choices is not None else None,
                "help": self.help}

    @classmethod
    def from_config(cls, schema: type, name: str, help: str | None = None) -> "Setting":
        """The Setting of field ``name`` of config dataclass ``schema``: its type (Literal →
        choices) and its ``min``/``max``/``choices`` metadata (see ``services.config``)."""
        fields = {f.name: f for f in dataclasses.fields(schema)}
        if name not in fields:
            raise KeyError(f"{schema.__name__} has no field {name!r}")
        meta = fields[name].metadata
        tp = typing.get_type_hints(schema)[name]
        choices = meta.get("choices")
        if typing.get_origin(tp) is typing.Literal:
            choices = typing.get_args(tp)
            tp = type(choices[0])
        if tp not in (int, float, bool, str):
            raise TypeError(f"{schema.__name__}.{name}: a {tp} field cannot be a live setting")
        return cls(tp, meta.get("min"), meta.get("max"),
                   tuple(choices) if choices is not None else None,
                   meta.get("help", "") if help is None else help)


def _parse_int_text(text: str) -> int:
    number = float(text)
    if number != int(number):
        raise ValueError(text)
    return int(number)


def _parse_bool(key: str, value) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "on", "yes", "1", "false", "off",
                                                    "no", "0"):
        return value.lower() in ("true", "on", "yes", "1")
    raise RequestError(f"set {key}: expected true/false, got {value!r}")


@runtime_checkable
class Controllable(Protocol):
    """What a service offers to :class:`ControlServer`.

    ``settable`` maps each live key to its :class:`Setting`; ``control_set`` receives values
    already checked against it. Methods may raise: the exception becomes an error reply.
    """

    settable: dict[str, Setting]

    def control_status(self) -> dict: ...

    def control_loop(self, state: str) -> None: ...

    def control_set(self, key: str, value) -> None: ...

    def control_zero(self) -> None: ...

    def control_save(self) -> None: ...

    def control_shutdown(self) -> None: ...


def parse_request(request, settable: dict[str, Setting]) -> tuple[str, list]:
    """(command, checked arguments) of a decoded request; RequestError names what is wrong."""
    if isinstance(request, str):
        words = request.split()
        if not words:
            raise RequestError("empty request string; expected e.g. 'set gain 0.5'")
        cmd, args = words[0], words[1:]
    elif isinstance(request, dict):
        extra = sorted(str(k) for k in request if k not in ("cmd", "args"))
        if extra:
            raise RequestError(f"unknown request keys {extra}; a request has 'cmd' and 'args'")
        cmd = request.get("cmd")
        args = request.get("args", [])
        if not isinstance(cmd, str):
            raise RequestError(f"'cmd' must be a string, got {cmd!r:.80}")
        if not isinstance(args, list):
            raise RequestError(f"'args' must be a list, got {type(args).__name__}")
    else:
        raise RequestError(f"a request is a map {{'cmd', 'args'}} or a string, got a "
                           f"{type(request).__name__}")
    if cmd not in COMMANDS:
        raise RequestError(f"unknown command {cmd!r:.80}; commands: {sorted(COMMANDS)}")
    if len(args) != COMMANDS[cmd]:
        raise RequestError(f"{cmd} takes {COMMANDS[cmd]} argument(s), got {len(args)}")
    if cmd == "loop" and args[0] not in LOOP_STATES:
        raise RequestError(f"loop: expected 'open' or 'close', got {args[0]!r:.80}")
    if cmd == "set":
        key = args[0]
        if not isinstance(key, str) or key not in settable:
            raise RequestError(f"set: unknown key {key!r:.80}; settable: {sorted(settable)}")
        args = [key, settable[key].parse(key, args[1])]
    return cmd, args


class ControlServer(SocketOwner):
    """A REP socket serving ``target`` (a :class:`Controllable`); the service calls
    :meth:`poll` from its loop, so requests run between frames, in the loop's thread.

    ``requests`` and ``errors`` count handled requests and error replies.
    """

    _linger = None   # the reply to a last request (shutdown) still goes out on close

    def __init__(self, address: str, target: Controllable, curve: CurveConfig | None = None):
        if not isinstance(target, Controllable):
            missing = [n for n in ("settable", "control_status", "control_loop", "control_set",
                                   "control_zero", "control_save", "control_shutdown")
                       if not hasattr(target, n)]
            raise TypeError(f"target {type(target).__name__} is not Controllable: it lacks "
                            f"{missing}")
        self.target = target
        self.requests = 0
        self.errors = 0
        sock = self._socket = zmq.Context.instance().socket(zmq.REP)
        try:
            sock.linger = 500      # lets the reply to "shutdown" leave before the process exits
            sock.maxmsgsize = MAX_MESSAGE_BYTES
            sock.sndhwm = 100
            self.address = bind(sock, address, curve)
        except BaseException:
            sock.close(0)
            raise

    def poll(self, timeout_ms: int = 0) -> int:
        """Answer the pending requests (at most 64), waiting up to ``timeout_ms`` for the
        first; return how many were handled."""
        handled = 0
        sock = self._socket
        wait = int(timeout_ms)
        while handled < MAX_REQUESTS_PER_POLL and sock.poll(wait, zmq.POLLIN):
            wait = 0
            frames = sock.recv_multipart(zmq.NOBLOCK)
            reply = self.handle(frames)
            try:
                sock.send(reply, zmq.NOBLOCK)
            except zmq.Again:   # not expected (REP drops replies to gone/full peers); if it
                pass            # ever happens the reply is lost, the requester times out
            handled += 1
        return handled

    def handle(self, frames: list[bytes]) -> bytes:
        """The packed reply to one request message (a list of frames)."""
        self.requests += 1
        error = None
        label = "request"
        try:
            if len(frames) != 1:
                raise RequestError(f"a request is one message frame, got {len(frames)}")
            try:
                request = unpack(frames[0])
            except ValueError as exc:
                raise RequestError(f"malformed request: {exc}") from None
            cmd, args = parse_request(request, self.target.settable)
            label = " ".join(str(word) for word in (cmd, *args))
            self._dispatch(cmd, args)
        except RequestError as exc:
            error = str(exc)
        except Exception as exc:  # noqa: BLE001 - a target's failure is an error reply
            error = f"{label} failed: {type(exc).__name__}: {exc}"
        try:
            state = self.target.control_status()
            reply = pack({"v": SCHEMA_VERSION, "ok": error is None, "error": error,
                          "state": state})
        except Exception as exc:  # noqa: BLE001
            error = (error + "; " if error else "") + \
                f"status failed: {type(exc).__name__}: {exc}"
            reply = pack({"v": SCHEMA_VERSION, "ok": False, "error": error, "state": None})
        if error is not None:
            self.errors += 1
        return reply

    def _dispatch(self, cmd: str, args: list) -> None:
        t = self.target
        if cmd == "loop":
            t.control_loop(args[0])
        elif cmd == "set":
            t.control_set(args[0], args[1])
        elif cmd == "zero":
            t.control_zero()
        elif cmd == "save":
            t.control_save()
        elif cmd == "shutdown":
            t.control_shutdown()



class ControlClient(SocketOwner):
    """Sends control requests to a :class:`ControlServer` and waits for the reply.

    A REQ socket in relaxed/correlated mode: after a timeout the next request can go at once
    and a late reply to the old one is discarded.
    """

    def __init__(self, address: str, timeout: float = 1.0, curve: CurveConfig | None = None):
        self.address = address
        self.timeout = float(timeout)
        sock = self._socket = zmq.Context.instance().socket(zmq.REQ)
        sock.linger = 0
        sock.setsockopt(zmq.REQ_RELAXED, 1)
        sock.setsockopt(zmq.REQ_CORRELATE, 1)
        sock.maxmsgsize = MAX_MESSAGE_BYTES
        secure_client(sock, curve)
        sock.connect(address)

    def request(self, cmd: str, *args: Any) -> dict:
        """Send ``{"cmd": cmd, "args": args}``; the reply map. TimeoutError names the address
        when no reply came within ``timeout`` seconds."""
        return self.send_raw(pack({"cmd": cmd, "args": list(args)}))

    def send_raw(self, payload: bytes) -> dict:
        """Send an already packed request (any bytes); the decoded reply map."""
        self._socket.send(payload)
        if not self._socket.poll(int(self.timeout * 1000)):
            raise TimeoutError(f"no control reply from {self.address} within "
                               f"{self.timeout:g} s (service down, or CURVE keys refused?)")
        reply = unpack(self._socket.recv())
        if not isinstance(reply, dict) or "ok" not in reply:
            raise ValueError(f"{self.address} sent a reply that is not a control reply: "
                             f"{reply!r:.200}")
        return reply

