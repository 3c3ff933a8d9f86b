"""The lifecycle every service shares: configure → connect → loop → shutdown (MagAO-X style).

A service subclasses :class:`Service` and overrides a few hooks:

- ``connect()``: open the input streams; return True when connected (called while NOTCONNECTED).
- ``step()``: one loop iteration (wait ≤ ~0.2 s on an input, process, write); raise
  :class:`Disconnected` when an input stops — the base goes NOTCONNECTED and calls ``connect``
  again.
- ``shutdown()``: release the hardware/DM channel (policy hold/zero).
- ``status()``: counters published with the state.
- ``telemetry_messages()``: the topics it publishes besides ``state`` (counters, estimate,
  timing, dm), each sent on change and at least every 10 s.

The base does the rest once: a PID lock per named instance, SIGINT/SIGTERM → clean exit within
the loop's wait (< 2 s), UTC-timestamped logs with a priority on stderr, a status file (JSON,
atomic) in the run directory published at a bounded rate — what the supervisor and
``rtfa status`` read — and the seams for ZeroMQ telemetry/control (``services.telemetry`` /
``services.control``) and sd-notify.
"""
from __future__ import annotations

import enum
import fcntl
import json
import os
import signal
import sys
import time
from datetime import datetime, timezone

from . import sdnotify

PRIORITIES = ("ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
# the CPUs this process was started on (systemd CPUAffinity=, taskset, a cgroup's cpuset),
# read before any [cpus] pinning narrows them
LAUNCH_CPUS = frozenset(os.sched_getaffinity(0))


class State(enum.IntEnum):
    """MagAO-X application state codes."""

    FAILURE = -20
    ERROR = -10
    UNINITIALIZED = 0
    INITIALIZED = 1
    NODEVICE = 2
    NOTCONNECTED = 8
    CONNECTED = 10
    CONFIGURING = 20
    OPERATING = 30
    READY = 35
    SHUTDOWN = 10000


class Disconnected(Exception):
    """An input stream stopped or vanished: the service goes NOTCONNECTED and reconnects."""


class LockError(RuntimeError):
    """Another live process holds this instance's PID lock."""


def utc_stamp(t: float | None = None) -> str:
    """ISO-8601 UTC timestamp with milliseconds: 2026-12-13T01:23:45.678Z."""
    t = time.time() if t is None else t
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


class Logger:
    """``<UTC time> <PRIORITY> <name>: <message>`` lines on stderr."""

    def __init__(self, name: str, stream=None):
        self.name = name
        self._stream = stream

    def log(self, priority: str, message: str) -> None:
        if priority not in PRIORITIES:
            raise ValueError(f"priority {priority!r} is not one of {PRIORITIES}")
        out = self._stream or sys.stderr
        out.write(f"{utc_stamp()} {priority} {self.name}: {message}\n")
        out.flush()

    def error(self, message: str) -> None:
        self.log("ERROR", message)

    def warning(self, message: str) -> None:
        self.log("WARNING", message)

    def notice(self, message: str) -> None:
        self.log("NOTICE", message)

    def info(self, message: str) -> None:
        self.log("INFO", message)


TMPFS = "/dev/shm"


def writable_tmpfs() -> str | None:
    """``/dev/shm`` when it exists and this user may write there, else None."""
    return TMPFS if os.path.isdir(TMPFS) and os.access(TMPFS, os.W_OK) else None


def default_run_dir() -> str:
    """$XDG_RUNTIME_DIR/rtfa, else /dev/shm/rtfa-<uid> (tmpfs), else /tmp/rtfa-<uid>.

    The status files are replaced ``run.publish_hz`` times a second from the frame loops: on
    tmpfs that costs ~30 µs, on a disk file system (ext4) 0.2-1.6 ms."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg):
        return os.path.join(xdg, "rtfa")
    return os.path.join(writable_tmpfs() or "/tmp", f"rtfa-{os.getuid()}")


def run_dir_of(config) -> str:
    return config.run.run_dir or default_run_dir()


def state_dir_of(config) -> str:
    return config.run.state_dir or os.path.expanduser("~/.local/state/rtfa")


def pid_path(run_dir: str, instance: str) -> str:
    return os.path.join(run_dir, f"{instance}.pid")


def status_path(run_dir: str, instance: str) -> str:
    return os.path.join(run_dir, f"{instance}.status.json")


class PidLock:
    """A PID file per named instance, held with ``flock`` for the process's life.

    A PID file left by a dead process (or whose PID now runs another program) is not locked, so
    it is taken over; a live holder makes :meth:`acquire` raise :class:`LockError`.
    """

    def __init__(self, run_dir: str, instance: str):
        self.path = pid_path(run_dir, instance)
        self._fd: int | None = None

    def acquire(self) -> None:
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockError(f"instance lock {self.path} is held by live PID "
                            f"{read_pid(self.path)}; a second instance is refused") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        os.fsync(fd)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None


def read_pid(path: str) -> int | None:
    try:
        with open(path) as f:
            return int(f.read().split()[0])
    except (FileNotFoundError, ValueError, IndexError):
        return None


def lock_holder(run_dir: str, instance: str) -> int | None:
    """PID of the live process holding ``instance``'s lock, or None (free or stale)."""
    path = pid_path(run_dir, instance)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return read_pid(path)
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def write_json_atomic(path: str, payload: dict) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(payload, f)
    os.replace(tmp, path)


def read_status(run_dir: str, instance: str) -> dict | None:
    try:
        with open(status_path(run_dir, instance)) as f:
            return json.load(f)
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def follow(stream):
    """``stream`` itself, or the stream re-opened when its writer re-created the file (a new
    inode); the old mapping is closed. FileNotFoundError when the file is gone."""
    from streams import Stream
    if not stream.replaced():
        return stream
    new = Stream.open_path(stream.path)
    stream.close()
    return new


class Service:
    """Base of every rtfa service. Subclasses set ``name`` and override the hooks."""

    name = "service"

    def __init__(self, config, instance: str | None = None):
        self.config = config
        self.instance = instance or self.name
        self.log = Logger(self.instance)
        self.state = State.UNINITIALIZED
        self.run_dir = run_dir_of(config)
        self._lock = PidLock(self.run_dir, self.instance)
        self._stop = False
        self._publish_period = 1.0 / config.run.publish_hz
        self._next_publish = 0.0
        self.telemetry = None   # a services.telemetry.TelemetryPublisher when configured
        self.control = None     # a services.control.ControlServer when configured
        self._notified_ready = False
        self._throttles = {}
        self._watchdog_s = sdnotify.watchdog_interval()
        self._next_watchdog = 0.0

    # ------------------------------------------------------------------ hooks
    def connect(self) -> bool:
        """Open the inputs; True when connected (then the state goes CONNECTED or further)."""
        return True

    def step(self) -> None:
        """One loop iteration; must return within ~0.2 s so signals are honoured."""
        time.sleep(0.1)

    def shutdown(self) -> None:
        """Release resources (DM channel policy hold/zero)."""

    def status(self) -> dict:
        """Counters and settings published with the state."""
        return {}

    def telemetry_messages(self) -> dict[str, dict]:
        """topic -> payload of the telemetry besides ``state`` (default: ``counters`` = the
        status); a ``state`` entry adds fields to the state message."""
        return {"counters": self.status()}

    # ------------------------------------------------------------------ machinery
    section = None   # the [section] of this service's settings (control/telemetry endpoints)

    def set_state(self, state: State) -> None:
        if state != self.state:
            self.log.info(f"state {self.state.name} -> {state.name}")
            self.state = state
            self.publish(force=True)
            # systemd READY once serving (endpoints up), also while waiting for inputs
            ready = state >= State.NOTCONNECTED and not self._notified_ready
            self._notified_ready |= ready
            sdnotify.notify(ready=ready, status=state.name)

    def _open_endpoints(self) -> None:
        """Bind the telemetry publisher and control server named in this service's section."""
        section = getattr(self.config, self.section) if self.section else None
        telemetry = getattr(section, "telemetry", "")
        control = getattr(section, "control", "")
        net = self.config.network
        curve = None
        if net.curve_secret_key_file:
            from .telemetry import CurveConfig
            curve = CurveConfig(net.curve_secret_key_file, net.curve_authorized_clients_dir)
        if telemetry:
            from .telemetry import TelemetryPublisher
            self.telemetry = TelemetryPublisher(self.name, telemetry, net.telemetry_hwm, curve,
                                                sndbuf=net.telemetry_sndbuf)
            self.log.notice(f"telemetry on {self.telemetry.address}")
        if control:
            from .control import ControlServer
            self.control = ControlServer(control, self, curve)
            self.log.notice(f"control on {self.control.address}")

    def _close_endpoints(self) -> None:
        for endpoint in (self.control, self.telemetry):
            if endpoint is not None:
                endpoint.close()

    def request_stop(self, *_args) -> None:
        self._stop = True

    @property
    def stopping(self) -> bool:
        return self._stop

    def publish(self, force: bool = False) -> None:
        """Write the status file (and telemetry) at most ``run.publish_hz`` times a second."""
        now = time.monotonic()
        if not force and now < self._next_publish:
            return
        self._next_publish = now + self._publish_period
        payload = {"service": self.name, "instance": self.instance, "pid": os.getpid(),
                   "state": int(self.state), "state_name": self.state.name,
                   "time": time.time(), "cpu_s": time.process_time(), **self.status()}
        write_json_atomic(status_path(self.run_dir, self.instance), payload)
        if self.telemetry is not None:
            self._publish_telemetry(force)

    def _kick_watchdog(self) -> None:
        """WATCHDOG=1 every half ``WatchdogSec`` while the loop turns (systemd restarts a hung
        service)."""
        now = time.monotonic()
        if self._watchdog_s and now >= self._next_watchdog:
            self._next_watchdog = now + self._watchdog_s / 2
            sdnotify.notify(watchdog=True)

    def _publish_telemetry(self, force: bool) -> None:
        """Each topic on change and at least every 10 s (``state`` also on every change)."""
        from .telemetry import Throttle
        messages = self.telemetry_messages()
        messages["state"] = {"state": int(self.state), "state_name": self.state.name,
                             "instance": self.instance, "pid": os.getpid(),
                             **messages.get("state", {})}
        for topic, payload in messages.items():
            throttle = self._throttles.setdefault(topic, Throttle(0.0, 10.0))
            if throttle.due(payload) or force:
                self.telemetry.publish(topic, payload)

    def run(self) -> int:
        """Lock, install signal handlers, loop until stopped; the process exit code."""
        try:
            self._lock.acquire()
        except LockError as exc:
            self.log.error(str(exc))
            return 3
        except OSError as exc:
            self.log.error(f"run.run_dir: cannot make the instance lock {self._lock.path}: "
                           f"{exc.strerror}")
            return 2
        signal.signal(signal.SIGINT, self.request_stop)
        signal.signal(signal.SIGTERM, self.request_stop)
        code = 0
        try:
            self.set_state(State.INITIALIZED)
            self.log.notice(f"started, pid {os.getpid()}")
            self._open_endpoints()
            while not self._stop:
                if self.state < State.CONNECTED:
                    if self.connect():
                        self.on_connected()
                    else:
                        self.set_state(State.NOTCONNECTED)
                        time.sleep(0.1)
                else:
                    try:
                        self.step()
                    except Disconnected as exc:
                        self.log.warning(f"input lost: {exc}")
                        self.on_disconnected()
                        self.set_state(State.NOTCONNECTED)
                if self.control is not None:
                    self.control.poll(0)
                self.publish()
                self._kick_watchdog()
        except Exception as exc:  # noqa: BLE001 - a crash is logged, then FAILURE/exit 1
            self.log.error(f"{type(exc).__name__}: {exc}")
            import traceback
            traceback.print_exc()
            self.state = State.FAILURE
            code = 1
        finally:
            sdnotify.notify(stopping=True)
            try:
                self.shutdown()
            finally:
                self.state = State.SHUTDOWN if code == 0 else State.FAILURE
                try:
                    self.publish(force=True)
                finally:
                    self._close_endpoints()
                    self.log.notice("stopped")
                    self._lock.release()
        return code

    def on_connected(self) -> None:
        """Called once each time ``connect`` succeeds; default: READY."""
        self.set_state(State.READY)

    def on_disconnected(self) -> None:
        """Called when ``step`` raised Disconnected (e.g. open the loop)."""


def limit_threads(config) -> None:
    """Cap BLAS/OpenMP threads (``run.blas_threads``): several real-time processes share few
    cores, and oversubscribed BLAS threads slow each small matrix product tens of times."""
    from threadpoolctl import threadpool_limits
    threadpool_limits(config.run.blas_threads)


def realtime(config, log: Logger) -> None:
    """Run this process SCHED_FIFO at ``run.rt_priority`` (its threads inherit it), as MagAO-X
    apps do; a refusal (no CAP_SYS_NICE / RLIMIT_RTPRIO) is a warning, not a failure."""
    priority = config.run.rt_priority
    if not priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning(f"run.rt_priority = {priority}: SCHED_FIFO refused ({exc}); normal "
                    "scheduling")
    else:
        log.notice(f"SCHED_FIFO priority {priority}")


def pin_cpus(config, section: str | None, log: Logger) -> None:
    """Pin this process to ``cpus.<section>`` when set (its threads and children inherit it)."""
    from .config import cpu_list
    text = getattr(config.cpus, section, "") if section else ""
    if not text:
        return
    try:
        os.sched_setaffinity(0, cpu_list(text))
    except OSError as exc:
        raise OSError(f"cpus.{section} = {text!r}: {exc.strerror} (this machine allows CPUs "
                      f"{sorted(os.sched_getaffinity(0))})") from None
    log.notice(f"pinned to CPUs {text}")


def normal_priority() -> None:
    """Put the calling thread back to SCHED_OTHER (heavy work, e.g. a solve, must never
    preempt a real-time frame loop)."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def background_priority() -> None:
    """The calling thread one SCHED_FIFO level below a real-time frame loop (else SCHED_OTHER).

    A frame loop's helper thread (handing a batch to the solver, saving state) is light, but it
    shares the frame loop's GIL: at SCHED_OTHER, ordinary processes could deschedule it while it
    holds the GIL and so stall the loop (priority inversion); one level below, it never
    preempts the loop and is never preempted by ordinary work."""
    if os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority > 1:
        os.sched_setscheduler(0, os.SCHED_FIFO,
                              os.sched_param(os.sched_getparam(0).sched_priority - 1))
    else:
        normal_priority()


def service_argument_parser(prog: str):
    """The options every service takes: --config, --set, -n."""
    import argparse
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("--config", "-c", default=None, help="TOML deployment config")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override a config value")
    parser.add_argument("-n", "--name", default=None, help="instance name (PID lock, state)")
    return parser


def service_main(cls, argv=None) -> int:
    """``python -m services.<name>``: load the config, run one ``cls`` instance."""
    args = service_argument_parser(cls.name).parse_args(argv)
    return run_service(cls, args.config, args.overrides, args.name)


def run_service(cls, config_path, overrides, instance) -> int:
    """Load and validate the config (exit 2 naming the bad key), then run the service."""
    from .config import ConfigError, load, settings_lines
    log = Logger(instance or cls.name)
    try:
        config = load(config_path, overrides)
    except ConfigError as exc:
        log.error(f"config: {exc}")
        return 2
    if config.run.log_settings:
        for line in settings_lines(config):
            log.info(f"setting {line}")
    if config.streams.dir:
        os.environ["MILK_SHM_DIR"] = config.streams.dir
    limit_threads(config)
    try:
        pin_cpus(config, cls.section, log)
    except OSError as exc:
        log.error(f"configure: {exc}")
        return 2
    realtime(config, log)
    try:
        service = cls(config, instance)
    except (ValueError, OSError) as exc:
        log.error(f"configure: {exc}")
        return 2
    return service.run()
