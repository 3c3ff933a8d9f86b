"""The small Python client of a running rtfa deployment: the calls behind ``rtfa telemetry``,
``rtfa relay`` and ``rtfa ctl``.

>>> from services import client
>>> with client.control("worker") as ctl:          # doctest: +SKIP
...     ctl.request("set", "gain", 0.5)["state"]["gain"]
>>> sub = client.subscribe(topics=["estimate"])     # doctest: +SKIP
>>> sub.recv(2.0)["msg"]["phi_rms"]                 # doctest: +SKIP
>>> header, frame = client.relay_get("rtfa_camera")[0]   # doctest: +SKIP

Endpoints come from the deployment config (each service section's ``telemetry`` and
``control`` keys) when one is given and sets them, else from the port plan
(:data:`TELEMETRY_PORTS`, :data:`CONTROL_PORTS`, :data:`RELAY_PORT`) on 127.0.0.1.
"""
from __future__ import annotations

import json
import math
import time
from datetime import datetime, timezone

from .control import ControlClient
from .relay import RelayClient
from .telemetry import CurveConfig, TelemetrySubscriber

TELEMETRY_PORTS = {"sim-wfs": 7701, "sim-camera": 7702, "dm-sink": 7703, "rtfa-worker": 7704}
CONTROL_PORTS = {"dm-sink": 7713, "rtfa-worker": 7714}
RELAY_PORT = 7720
SECTIONS = {"sim-wfs": "sim_wfs", "sim-camera": "sim_camera", "dm-sink": "dm_sink",
            "rtfa-worker": "worker"}
ALIASES = {"worker": "rtfa-worker"}


def service_name(name: str) -> str:
    """The canonical service name ('worker' → 'rtfa-worker'); ValueError for unknown ones."""
    name = ALIASES.get(name, name)
    if name not in TELEMETRY_PORTS:
        raise ValueError(f"unknown service {name!r}; services: {sorted(TELEMETRY_PORTS)} "
                         f"(or {sorted(ALIASES)})")
    return name


def telemetry_endpoints(config=None, host: str = "127.0.0.1") -> dict[str, str]:
    """service → telemetry endpoint: the config's non-empty ``<section>.telemetry`` keys, else
    (no config, or none set) the port plan on ``host``."""
    found = _configured(config, "telemetry")
    return found or {s: f"tcp://{host}:{p}" for s, p in TELEMETRY_PORTS.items()}


def control_endpoint(service: str = "rtfa-worker", config=None, host: str = "127.0.0.1") -> str:
    """The control endpoint of ``service``: the config's ``<section>.control`` when set, else
    the port plan."""
    service = service_name(service)
    configured = _configured(config, "control").get(service)
    if configured:
        return configured
    if service not in CONTROL_PORTS:
        raise ValueError(f"service {service!r} has no control socket; controllable: "
                         f"{sorted(CONTROL_PORTS)}")
    return f"tcp://{host}:{CONTROL_PORTS[service]}"


def _configured(config, key: str) -> dict[str, str]:
    if config is None:
        return {}
    found = {}
    for service, section in SECTIONS.items():
        value = getattr(getattr(config, section, None), key, "")
        if value:
            found[service] = value
    return found


def subscribe(addresses=None, topics=None, config=None,
              curve: CurveConfig | None = None) -> TelemetrySubscriber:
    """A subscriber to ``addresses`` (default: every service's telemetry endpoint)."""
    if addresses is None:
        addresses = list(telemetry_endpoints(config).values())
    return TelemetrySubscriber(addresses, topics, curve)


def control(service: str = "rtfa-worker", address: str | None = None, config=None,
            timeout: float = 2.0, curve: CurveConfig | None = None) -> ControlClient:
    """A control client of ``service`` (or of ``address``); ``.request(cmd, *args)``."""
    return ControlClient(address or control_endpoint(service, config), timeout, curve)


def relay_get(name: str, address: str | None = None, count: int = 1, timeout: float = 2.0,
              curve: CurveConfig | None = None) -> list:
    """Up to ``count`` successive relayed frames of stream ``name`` as (header, array) pairs;
    fewer when ``timeout`` s pass without one or the server hangs up."""
    frames = []
    with RelayClient(address or f"tcp://127.0.0.1:{RELAY_PORT}", name, curve) as relay:
        while len(frames) < count:
            got = relay.get(timeout)
            if got is None:
                break
            header, frame = got
            frames.append((header, frame.copy()))
    return frames


def ndjson_line(message: dict) -> str:
    """The observatory NDJSON line of a telemetry message:
    ``{"ts": ISO-8601 UTC, "prio": "TELM", "ec": topic, "msg": {"service", **payload}}``;
    non-finite floats become null (JSON has no NaN)."""
    ts = datetime.fromtimestamp(message["ts"], timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    line = {"ts": ts, "prio": "TELM", "ec": message["topic"],
            "msg": {"service": message["service"], **message["msg"]}}
    return json.dumps(_finite(line), separators=(",", ":"), allow_nan=False)


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj


def record(path: str, subscriber: TelemetrySubscriber, seconds: float | None = None,
           should_stop=lambda: False) -> int:
    """Append every message ``subscriber`` receives to ``path`` as NDJSON lines (flushed each
    line) for ``seconds`` (None: until ``should_stop()``); the number of lines written."""
    written = 0
    end = math.inf if seconds is None else time.monotonic() + seconds
    with open(path, "a", encoding="utf-8") as out:
        while not should_stop() and time.monotonic() < end:
            message = subscriber.recv(min(0.2, max(0.0, end - time.monotonic())))
            if message is not None:
                out.write(ndjson_line(message) + "\n")
                out.flush()
                written += 1
    return written
