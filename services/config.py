"""The deployment config: one TOML file, validated on load against dataclasses.

The schema IS a tree of frozen dataclasses: a TOML table is a dataclass, a key is a field. The
bench's sections come from :mod:`simulators.config` (one place for the simulator's schema); the
services' own sections are defined here. Loading walks the dataclass fields generically: an
unknown key, a wrong type or a value out of range raises :class:`ConfigError` naming the key's
full dotted path (``atmosphere.layers[2].speed``).

Precedence: the embedded default (``services/default.toml``) < the user's file < ``--set
section.key=value`` overrides. Range limits are declared on fields with :func:`setting`
(``metadata={"min": .., "max": .., "choices": ..}``); a dataclass's own ``__post_init__``
``ValueError`` is reported under the dotted path of its table.
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Literal

DEFAULT_CONFIG = "default.toml"
DM_CHANNELS = 12
FORBIDDEN_CHANNELS = (0, 3)   # flat and the fast AO loop: never written by the NCPA controller
PROGRESS_KEYWORD = "RTFAFRM"  # on the worker's DM channel: the last frame it took in (bench pacing)


class ConfigError(ValueError):
    """A config value is unknown, of the wrong type or out of range; the message names the key."""


def setting(default=dataclasses.MISSING, *, min=None, max=None, choices=None, help="",
            default_factory=dataclasses.MISSING):
    """A dataclass field with validation limits (inclusive ``min``/``max``, ``choices``)."""
    meta = {"min": min, "max": max, "choices": choices, "help": help}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


# ----------------------------------------------------------------------------- services' sections
@dataclass(frozen=True)
class StreamsConfig:
    """Names of the shared-memory streams and where they live."""

    dir: str = setting("", help="stream directory; '' = $MILK_SHM_DIR, /milk/shm, /tmp")
    wfs: str = setting("rtfa_wfs", help="measured AO-residual phase phi_r, rad")
    truth: str = setting("rtfa_truephase", help="the bench's true phi_r, rad (simulation only)")
    camera: str = setting("rtfa_camera", help="coronagraphic science frames, photons/pixel")
    dm: str = setting("dm00disp", help="combined DM stream; channels are <dm>00..<dm>11")
    ring: int = setting(64, min=2, max=4096, help="ring depth of the streams the bench creates")


@dataclass(frozen=True)
class RunConfig:
    """Where services keep PID files, status files and saved state."""

    run_dir: str = setting("", help="PID/status files; '' = $XDG_RUNTIME_DIR/rtfa, else "
                                    "/dev/shm/rtfa-$UID, else /tmp/rtfa-$UID")
    state_dir: str = setting("", help="saved state; '' = ~/.local/state/rtfa/<instance>")
    publish_hz: float = setting(10.0, min=0.1, max=1000.0, help="status/telemetry publish rate")
    blas_threads: int = setting(1, min=1, max=256, help="BLAS threads per service process")
    log_settings: bool = setting(True, help="log every effective setting at start (one INFO line "
                                             "per section); rtfa run turns it off")
    rt_priority: int = setting(0, min=0, max=99,
                               help="SCHED_FIFO priority of each service's frame loop (0 = normal "
                                    "scheduling); the worker's solver process stays at normal "
                                    "priority")


def cpu_list(text: str) -> set[int]:
    """The CPUs of a Linux cpu list ("2", "0-3,6"; taskset/cpuset syntax); ValueError if malformed."""
    cpus = set()
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        if not first.isdigit() or (dash and not last.isdigit()):
            raise ValueError("not a cpu list such as \"2\" or \"0-3,6\"")
        low, high = int(first), int(last) if dash else int(first)
        if high < low:
            raise ValueError(f"the range {part.strip()!r} runs backwards")
        cpus.update(range(low, high + 1))
    return cpus


@dataclass(frozen=True)
class CpusConfig:
    """CPU affinity of each process, as CACAO and MagAO-X pin their real-time loops: a loop kept
    off the cores of the other loops is never made to wait for them (a reader the scheduler
    puts on its writer's core waits for that core). Linux cpu lists ("2", "0-3,6"); '' = any."""

    dm_sink: str = setting("", help="CPUs of the DM sink")
    sim_wfs: str = setting("", help="CPUs of the simulated WFS")
    sim_camera: str = setting("", help="CPUs of the simulated camera")
    worker: str = setting("", help="CPUs of the RTFA worker's frame loop")
    solver: str = setting("", help="CPUs of the worker's solver process ('' = any CPU, also "
                                   "when the worker is pinned)")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value:
                try:
                    cpu_list(value)
                except ValueError as exc:
                    raise ValueError(f"{f.name} = {value!r}: {exc}") from None


@dataclass(frozen=True)
class SimWFSConfig:
    """The simulated wavefront sensor: the frame clock."""

    rate_hz: float = setting(1000.0, min=0.0, max=100000.0, help="frame rate; 0 = free-running")
    max_lead: int = setting(0, min=0, max=4096,
                            help="bench pacing: stay at most this many frames ahead of the "
                                 "worker (0 = off, a real clock)")
    frames: int = setting(0, min=0, help="stop after this many frames (0 = run until stopped)")
    telemetry: str = setting("", help="ZeroMQ PUB telemetry endpoint, e.g. tcp://127.0.0.1:7701 "
                                      "('' = none)")


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated science camera."""

    input_timeout_s: float = setting(1.0, min=0.01, max=60.0)
    telemetry: str = setting("", help="ZeroMQ PUB telemetry endpoint, e.g. tcp://127.0.0.1:7702 "
                                      "('' = none)")


@dataclass(frozen=True)
class DMSinkConfig:
    """The DM combiner (CACAO DMcomb): sums the channels, validates, clips, trips."""

    poll_s: float = setting(0.0005, min=0.0, max=1.0, help="channel poll period, s")
    saturation_fraction: float = setting(0.05, min=0.0, max=0.99,
                                         help="share of clipped actuators counted as saturated")
    saturation_frames: int = setting(10, min=1, max=1_000_000,
                                     help="consecutive saturated updates that trip the loop")
    zero_channels: tuple[int, ...] = setting((), help="channels `zero` clears (empty: the "
                                             "worker's, worker.channel); never 00 or 03")
    control: str = setting("", help="ZeroMQ REP control endpoint, e.g. tcp://127.0.0.1:7713 "
                                    "('' = none)")
    telemetry: str = setting("", help="ZeroMQ PUB telemetry endpoint, e.g. tcp://127.0.0.1:7703 "
                                      "('' = none)")


@dataclass(frozen=True)
class SearchBasisConfig:
    """The search basis psi_k: Noll Zernikes plus Fourier modes (cycles/D, unit rms)."""

    zernike: tuple[int, ...] = setting((38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50),
                                       help="Noll indices")
    fourier: tuple[tuple[float, float], ...] = setting(((3.5, 0.0),),
                                                       help="(fx, fy) cycles/D of cosine modes")
    fourier_sine: tuple[tuple[float, float], ...] = setting((), help="(fx, fy) of sine modes")


@dataclass(frozen=True)
class AlgorithmConfig:
    """The estimator and the integrator (paper Eqs. 1-9)."""

    model: Literal["RTFA", "FA"] = setting("RTFA", help="RTFA: no planet term (paper Eq. 8)")
    method: Literal["PL", "AL", "joint"] = setting("AL")
    form: Literal["phase", "complex"] = setting("phase")
    batch_frames: int = setting(150, min=1, max=1_000_000, help="T_c, frames per update")
    gain: float = setting(0.8, min=0.0, max=2.0)
    leak: float = setting(0.0, min=0.0, max=0.999)
    step_limit: float = setting(0.0, min=0.0, help="largest change of any DM element per update, "
                                                   "metres of OPD (the rate limit; 0 = none)")
    region_center: tuple[int, int] = setting((32, 39), help="(row, col) of the search box, px")
    region_size: int = setting(13, min=1, max=255)
    planet: tuple[float, float] = setting((0.0, 3.5), help="(dy, dx) lambda/D of the FA model's "
                                                           "planet column")
    basis: SearchBasisConfig = setting(default_factory=SearchBasisConfig)


@dataclass(frozen=True)
class WorkerConfig:
    """The RTFA worker: pairs frames, accumulates, solves, drives its own DM channel."""

    channel: int = setting(4, min=0, max=DM_CHANNELS - 1, help="its DM channel; never 0 or 3")
    close_loop_at_frame: int = setting(-1, min=-1, help="close the loop at this frame; -1 never")
    settle_frames: int = setting(0, min=0, help="frames skipped after a DM update is seen")
    input_timeout_s: float = setting(1.0, min=0.01, max=60.0,
                                     help="no input for this long: NOTCONNECTED, loop opened")
    pair_window: int = setting(256, min=1, help="unpaired frames kept waiting for a partner")
    residual_growth_limit: float = setting(10.0, min=0.0,
                                           help="open when a solve's residual rms exceeds this "
                                                "many times the first batch's (0 = off; "
                                                "not checked while T_c < unknowns)")
    residual_floor: float = setting(1.0, min=0.0,
                                    help="photons/px/frame: residual growth below this many "
                                         "times the limit is not divergence (a noiseless "
                                         "bench's residuals sit at rounding level)")
    estimate_rms_limit: float = setting(1.0, min=0.0,
                                        help="open when an estimate's rms over the pupil "
                                             "exceeds this, rad (0 = off)")
    exit_policy: Literal["hold", "zero"] = setting("hold", help="DM channel on exit")
    solver: Literal["process", "thread"] = setting(
        "process", help="where solves run: a child process (never holds the frame loop's GIL) "
                        "or a thread of the worker")
    restore_state: bool = setting(True, help="restore the saved integrator/estimate on start")
    control: str = setting("", help="ZeroMQ REP control endpoint, e.g. tcp://127.0.0.1:7714 "
                                    "('' = none)")
    telemetry: str = setting("", help="ZeroMQ PUB telemetry endpoint, e.g. tcp://127.0.0.1:7704 "
                                      "('' = none)")


@dataclass(frozen=True)
class NetworkConfig:
    """ZeroMQ settings shared by every service's telemetry and control sockets."""

    curve_secret_key_file: str = setting("", help="this server's CURVE .key_secret; needed to "
                                                  "bind any non-loopback address")
    curve_authorized_clients_dir: str = setting("", help="directory of the client public .key "
                                                         "files CURVE lets in")
    telemetry_hwm: int = setting(1000, min=1, max=1_000_000,
                                 help="telemetry messages queued per subscriber before it "
                                      "misses some (counted as telemetry_drops)")
    telemetry_sndbuf: int = setting(0, min=0, max=1 << 30,
                                    help="kernel send buffer per telemetry subscriber, bytes "
                                         "(0 = OS default); small bounds a slow viewer's lag")


@dataclass(frozen=True)
class SupervisorConfig:
    """The supervisor that starts, watches and restarts the services."""

    services: tuple[str, ...] = setting(("dm-sink", "sim-wfs", "sim-camera", "rtfa-worker"),
                                        help="started in this order")
    ready_timeout_s: float = setting(60.0, min=1.0)
    restart_backoff_s: float = setting(0.5, min=0.0)
    restart_backoff_max_s: float = setting(10.0, min=0.0)
    max_restarts: int = setting(10, min=0)
    hang_timeout_s: float = setting(10.0, min=0.0, help="a running service whose status file is "
                                    "older than this is killed and restarted (0: off)")


SERVICE_SECTIONS: dict[str, type] = {
    "streams": StreamsConfig, "run": RunConfig, "sim_wfs": SimWFSConfig,
    "sim_camera": SimCameraConfig, "dm_sink": DMSinkConfig, "algorithm": AlgorithmConfig,
    "worker": WorkerConfig, "supervisor": SupervisorConfig, "network": NetworkConfig,
    "cpus": CpusConfig,
}


def deployment_schema() -> type:
    """The root dataclass: every field of ``simulators.config.BenchConfig`` (its sections and
    top-level ``seed``/``epoch``) plus the services' sections."""
    global _SCHEMA
    if _SCHEMA is None:
        from simulators.config import BenchConfig
        hints = _resolve_hints(BenchConfig)
        fields = [(f.name, hints[f.name], field(default=f.default) if f.default_factory is
                   dataclasses.MISSING else field(default_factory=f.default_factory))
                  for f in dataclasses.fields(BenchConfig)]
        fields += [(name, cls, field(default_factory=cls)) for name, cls in SERVICE_SECTIONS.items()]
        _SCHEMA = dataclasses.make_dataclass("DeploymentConfig", fields, frozen=True)
        _SCHEMA.__doc__ = "The whole deployment: the bench's sections and the services'."
    return _SCHEMA


_SCHEMA: type | None = None


def bench_config(config):
    """The ``simulators.config.BenchConfig`` part of a deployment config."""
    from simulators.config import BenchConfig
    return BenchConfig(**{f.name: getattr(config, f.name) for f in dataclasses.fields(BenchConfig)})


# ----------------------------------------------------------------------------- generic walker
def _resolve_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(tp) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(value, tp, path: str):
    """Check/convert a TOML value to type ``tp``; raise ConfigError naming ``path``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in args:
            if option is type(None):
                continue
            try:
                return _convert(value, option, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{path}: {value!r} matches none of {_type_name(tp)}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table ({tp.__name__}), got {value!r}")
        return build(tp, value, path)
    if origin is tuple:
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}: {value!r}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(value):   # a NaN passes every limit and disables every comparison
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported schema type {_type_name(tp)}")


def _check_limits(value, meta, path: str) -> None:
    if not meta or value is None:
        return
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, (int, float)):
            continue
        if lo is not None and v < lo:
            raise ConfigError(f"{path}: {value!r} is below the minimum {lo}")
        if hi is not None and v > hi:
            raise ConfigError(f"{path}: {value!r} is above the maximum {hi}")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path}: expected one of {list(choices)}, got {value!r}")


def build(cls, table: dict, path: str = ""):
    """Make dataclass ``cls`` from a TOML table, validating every key (dotted ``path``)."""
    hints = _resolve_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{path}." if path else ""
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"unknown config key {prefix}{unknown[0]}"
                          f" (known keys of [{path or 'top level'}]: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in table.items():
        key = prefix + name
        converted = _convert(value, hints[name], key)
        _check_limits(converted, fields[name].metadata, key)
        kwargs[name] = converted
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path or 'config'}: {exc}") from None


def to_table(obj) -> dict:
    """A dataclass tree as plain TOML-able dicts/lists (the inverse of :func:`build`)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_table(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_table(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------- loading
_OVERRIDE = re.compile(r"^(?P<key>[A-Za-z_][\w\-]*(?:\[\d+\])?(?:\.[A-Za-z_][\w\-]*(?:\[\d+\])?)*)"
                       r"=(?P<value>.*)$", re.S)
_PART = re.compile(r"^(?P<name>[A-Za-z_][\w\-]*)(?:\[(?P<index>\d+)\])?$")


def parse_value(text: str):
    """A ``--set`` value: a TOML value (1, 0.8, true, "x", [1, 2]) or else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(table: dict, assignment: str) -> None:
    """Apply ``section.key=value`` (``layers[2].speed=…`` indexes an array) to ``table``."""
    match = _OVERRIDE.match(assignment.strip())
    if not match:
        raise ConfigError(f"--set {assignment!r}: expected section.key=value")
    parts = match["key"].split(".")
    node = table
    walked = []
    for i, part in enumerate(parts):
        m = _PART.match(part)
        name, index = m["name"], m["index"]
        walked.append(part)
        last = i == len(parts) - 1
        if index is None:
            if last:
                node[name] = parse_value(match["value"])
            else:
                node = node.setdefault(name, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"--set {assignment!r}: {'.'.join(walked)} is not a table")
            continue
        array = node.get(name)
        if not isinstance(array, list) or int(index) >= len(array):
            raise ConfigError(f"--set {assignment!r}: {'.'.join(walked)} does not exist")
        if last:
            array[int(index)] = parse_value(match["value"])
        else:
            node = array[int(index)]


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def default_table() -> dict:
    """The embedded default config as a TOML table."""
    text = resources.files("services").joinpath(DEFAULT_CONFIG).read_text()
    return tomllib.loads(text)


def load(path: str | None = None, overrides: typing.Iterable[str] = ()):
    """The effective config: defaults < file ``path`` < ``overrides`` (``section.key=value``)."""
    table = _merge(to_table(deployment_schema()()), default_table())
    if path:
        try:
            with open(path, "rb") as f:
                user = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: {exc}") from None
        table = _merge(table, user)
    for assignment in overrides:
        apply_override(table, assignment)
    config = build(deployment_schema(), table)
    check_deployment(config)
    return config


def check_deployment(config) -> None:
    """Cross-section rules the per-field limits cannot express."""
    from .supervisor import SERVICES
    names = config.supervisor.services
    unknown = [name for name in names if name not in SERVICES]
    if unknown or len(set(names)) != len(names):
        raise ConfigError(f"supervisor.services: {list(names)} must name each of "
                          f"{sorted(SERVICES)} at most once" + (f"; unknown: {unknown}" if unknown else ""))
    for channel in config.dm_sink.zero_channels:
        if channel in FORBIDDEN_CHANNELS or not 0 < channel < DM_CHANNELS:
            raise ConfigError(f"dm_sink.zero_channels: {channel} is not a zero-point channel "
                              f"1..{DM_CHANNELS - 1} other than {FORBIDDEN_CHANNELS[1]:02d} (the "
                              "fast AO loop's)")
    if config.worker.channel in FORBIDDEN_CHANNELS:
        raise ConfigError(f"worker.channel: {config.worker.channel} is forbidden (channel 00 is "
                          "the flat, 03 the fast AO loop); use a zero-point channel 04..11")
    size = config.algorithm.region_size
    if size % 2 == 0:
        raise ConfigError(f"algorithm.region_size: must be odd, got {size}")
    hang = config.supervisor.hang_timeout_s
    if hang and hang < 3.0 / config.run.publish_hz:
        raise ConfigError(f"supervisor.hang_timeout_s: {hang} s is under three status periods "
                          f"(run.publish_hz = {config.run.publish_hz}): a live service would be "
                          "killed")
    check_endpoints(config)


ENDPOINT_SECTIONS = ("sim_wfs", "sim_camera", "dm_sink", "worker")
_ENDPOINT = re.compile(r"^(tcp://(\[[^\]]+\]|[^:/\s]+):(\d+|\*)|ipc://\S+|inproc://\S+)$")


def check_endpoints(config) -> None:
    """Every ``<section>.telemetry``/``.control`` is a ZeroMQ endpoint; a non-loopback one needs
    both CURVE settings of ``[network]`` (a public interface must authenticate its clients)."""
    from .telemetry import is_local_address
    net = config.network
    if bool(net.curve_secret_key_file) != bool(net.curve_authorized_clients_dir):
        raise ConfigError("network.curve_secret_key_file and network.curve_authorized_clients_dir "
                          "go together: set both or neither")
    for section in ENDPOINT_SECTIONS:
        for key in ("telemetry", "control"):
            address = getattr(getattr(config, section), key, "")
            if not address:
                continue
            if not _ENDPOINT.match(address):
                raise ConfigError(f"{section}.{key}: {address!r} is not a ZeroMQ endpoint "
                                  "(tcp://HOST:PORT, ipc://PATH)")
            if not is_local_address(address) and not net.curve_secret_key_file:
                raise ConfigError(f"{section}.{key}: {address!r} is not a loopback address; "
                                  "binding it needs CURVE keys (network.curve_secret_key_file "
                                  "and network.curve_authorized_clients_dir)")


def dump(config) -> str:
    """The effective config as TOML text (what ``rtfa config dump`` prints)."""
    return _to_toml(to_table(config))


def settings_lines(config) -> list[str]:
    """Every effective setting, one line per top-level section: ``[ao] lag_frames=1 ...``.

    Nested tables are flattened to dotted keys; top-level scalars share the first line. What a
    service logs at start, as the observatories' apps do.
    """
    def flatten(table, prefix=""):
        for key, value in table.items():
            if isinstance(value, dict):
                yield from flatten(value, f"{prefix}{key}.")
            elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
                yield f"{prefix}{key}=[" + ", ".join("{" + " ".join(flatten(v)) + "}" for v in value) + "]"
            else:
                yield f"{prefix}{key}={'none' if value is None else _toml_value(value)}"
    table = to_table(config)
    top = [f"{k}={_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    lines = [f"[] {' '.join(top)}"] if top else []
    return lines + [f"[{k}] {' '.join(flatten(v))}" for k, v in table.items() if isinstance(v, dict)]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        raise ConfigError("None cannot be written to TOML")
    return str(v)


def _to_toml(table: dict, path: str = "") -> str:
    scalars, tables, arrays = [], [], []
    for key, value in table.items():
        if isinstance(value, dict):
            tables.append((key, value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            arrays.append((key, value))
        elif value is not None:
            scalars.append(f"{key} = {_toml_value(value)}")
    out = []
    if scalars:
        if path:
            out.append(f"[{path}]")
        out.extend(scalars)
        out.append("")
    for key, value in tables:
        out.append(_to_toml(value, f"{path}.{key}" if path else key))
    for key, items in arrays:
        full = f"{path}.{key}" if path else key
        for item in items:
            out.append(_to_toml_array_item(item, full))
    return "\n".join(out)


def _to_toml_array_item(item: dict, full: str) -> str:
    body = _to_toml({k: v for k, v in item.items() if not isinstance(v, dict)}, "")
    return f"[[{full}]]\n{body}"


def channel_name(config, index: int) -> str:
    """Stream name of DM channel ``index``: ``<streams.dm>NN`` (dm00disp04)."""
    return f"{config.streams.dm}{index:02d}"
