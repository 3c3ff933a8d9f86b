"""The supervisor: starts the services as child processes in dependency order, waits for each to
be ready, restarts a crashed one with exponential backoff, and stops them all (reverse order) on
shutdown. ``rtfa up`` runs it in the foreground (as a systemd ``simple`` unit or in tmux);
``rtfa down`` signals it; ``rtfa status`` reads the status files the services publish.

A child is READY when its status file (``<run_dir>/<name>.status.json``) shows its PID in state
READY or OPERATING. Children get the same config file and ``--set`` overrides as the supervisor.
"""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time

from .base import Service, State, lock_holder, read_status, run_dir_of

SERVICES = {"sim-wfs": "services.sim_wfs:SimWFS", "sim-camera": "services.sim_camera:SimCamera",
            "dm-sink": "services.dm_sink:DMSink", "rtfa-worker": "services.worker:Worker"}
"""Service name -> "module:Class"; ``python -m <module>`` runs it."""
READY_STATES = (State.READY, State.OPERATING)
HANG_CHECK_S = 1.0        # how often the children's status files are looked at for a hang
STOP_GRACE_S = 3.0
HEALTHY_AFTER_S = 30.0
PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(None, use_errno=True)


def _stop_with_parent(parent: int) -> None:
    """In a child between fork and exec: SIGTERM it when its parent dies (even by SIGKILL), so
    no service runs on unsupervised; at once if the parent is already gone."""
    _libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def published_ready(status: dict | None, pid: int | None) -> bool:
    """True when a status file shows process ``pid`` READY or OPERATING."""
    return bool(status) and pid is not None and status.get("pid") == pid and \
        status.get("state") in READY_STATES


def service_command(name: str, config_path: str | None, overrides) -> list[str]:
    """The command line that runs service ``name`` with this config."""
    if name not in SERVICES:
        raise ValueError(f"unknown service {name!r}; known: {sorted(SERVICES)}")
    cmd = [sys.executable, "-m", SERVICES[name].split(":")[0]]
    if config_path:
        cmd += ["--config", config_path]
    for assignment in overrides:
        cmd += ["--set", assignment]
    return cmd


def service_class(name: str) -> type:
    """The Service subclass of service ``name``."""
    from importlib import import_module
    module, cls = SERVICES[name].split(":")
    return getattr(import_module(module), cls)


class Child:
    """One supervised service process."""

    def __init__(self, name: str, command: list[str]):
        self.name = name
        self.command = command
        self.process: subprocess.Popen | None = None
        self.started_at = 0.0
        self.restarts = 0
        self.backoff = 0.0
        self.restart_at = None
        self.finished = False     # exited 0 (asked to stop: SIGTERM, `rtfa ctl shutdown`)

    def start(self, env) -> None:
        parent = os.getpid()
        self.process = subprocess.Popen(self.command, env=env,
                                        preexec_fn=lambda: _stop_with_parent(parent))
        self.started_at = time.monotonic()

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None


class Supervisor(Service):
    """Runs and watches the services named in ``supervisor.services``."""

    name = "supervisor"

    def __init__(self, config, instance=None, config_path=None, overrides=()):
        super().__init__(config, instance)
        s = config.supervisor
        self.children = [Child(n, service_command(n, config_path, overrides)) for n in s.services]
        self.env = dict(os.environ)
        if config.streams.dir:
            self.env["MILK_SHM_DIR"] = config.streams.dir
        self._next_hang_check = 0.0

    def connect(self) -> bool:
        for child in self.children:
            holder = lock_holder(self.run_dir, child.name)
            if holder is not None:
                raise RuntimeError(f"{child.name} is already running (PID {holder}); "
                                   "stop it first (rtfa down)")
        for child in self.children:
            child.start(self.env)
            self.log.notice(f"started {child.name} (PID {child.pid})")
            if not self.wait_ready(child):
                return False
        return True

    def wait_ready(self, child: Child) -> bool:
        """Wait until ``child`` publishes READY/OPERATING; False on stop, exit or timeout."""
        deadline = time.monotonic() + self.config.supervisor.ready_timeout_s
        while not self.stopping:
            status = read_status(self.run_dir, child.name)
            if published_ready(status, child.pid):
                self.log.notice(f"{child.name} is {State(status['state']).name}")
                return True
            if not child.running():
                self.log.error(f"{child.name} exited with code {child.process.returncode} "
                               "before it was ready")
                raise RuntimeError(f"{child.name} failed to start")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{child.name} was not ready within "
                                   f"{self.config.supervisor.ready_timeout_s} s")
            time.sleep(0.05)
        return False

    def on_connected(self) -> None:
        self.set_state(State.OPERATING)

    def step(self) -> None:
        s = self.config.supervisor
        now = time.monotonic()
        check_hangs = s.hang_timeout_s and now >= self._next_hang_check
        if check_hangs:
            self._next_hang_check = now + HANG_CHECK_S
        for child in self.children:
            if child.running():
                if child.backoff and now - child.started_at > HEALTHY_AFTER_S:
                    child.backoff = 0.0
                if check_hangs:
                    self._kill_if_hung(child)
                continue
            if child.finished:
                continue
            if child.restart_at is None:
                code = child.process.returncode
                if code == 0:
                    child.finished = True
                    self.log.notice(f"{child.name} (PID {child.pid}) stopped cleanly (exit code "
                                    "0, asked to stop): not restarted")
                    continue
                if child.restarts >= s.max_restarts:
                    raise RuntimeError(f"{child.name} exited (code {code}) and has been "
                                       f"restarted {child.restarts} times: giving up")
                child.backoff = min(max(child.backoff * 2, s.restart_backoff_s),
                                    s.restart_backoff_max_s)
                child.restart_at = now + child.backoff
                self.log.warning(f"{child.name} (PID {child.pid}) exited with code {code}; "
                                 f"restarting in {child.backoff:.1f} s")
            elif now >= child.restart_at:
                child.restart_at = None
                child.restarts += 1
                child.start(self.env)
                self.log.notice(f"restarted {child.name} (PID {child.pid}), restart "
                                f"{child.restarts}")
        time.sleep(0.05)

    def _kill_if_hung(self, child: Child) -> None:
        """SIGKILL a child whose status file (rewritten ``run.publish_hz`` times a second by its
        loop) is older than ``supervisor.hang_timeout_s`` (a hung or stopped process; systemd's
        watchdog does this for the units); it is then restarted as a crash."""
        limit = self.config.supervisor.hang_timeout_s
        status = read_status(self.run_dir, child.name)
        if not status or status.get("pid") != child.pid:
            return                     # not published yet (starting)
        age = time.time() - status["time"]
        if age > limit:
            self.log.error(f"{child.name} (PID {child.pid}) has not published for {age:.1f} s "
                           f"(supervisor.hang_timeout_s {limit:g}): killed")
            child.process.kill()
            child.process.wait()

    def status(self) -> dict:
        return {"children": {c.name: {"pid": c.pid, "running": c.running(),
                                      "restarts": c.restarts} for c in self.children}}

    def shutdown(self) -> None:
        stop_processes([c.process for c in reversed(self.children) if c.process is not None])


def stop_processes(processes) -> None:
    """Stop each process in turn: SIGTERM, then SIGKILL if still alive after the grace period
    (consumers first, so the worker applies its DM exit policy while the DM sink still runs)."""
    for p in processes:
        if p.poll() is not None:
            continue
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def signal_supervisor(config, instance: str = "supervisor", sig=signal.SIGTERM,
                      timeout: float | None = None) -> tuple[int, bool] | None:
    """Send ``sig`` to a running supervisor and wait for it to exit: (its PID, whether it
    exited), or None when none runs. The default wait covers every child's stop grace."""
    run_dir = run_dir_of(config)
    pid = lock_holder(run_dir, instance)
    if pid is None:
        return None
    if timeout is None:
        timeout = STOP_GRACE_S * (len(config.supervisor.services) + 1) + 5.0
    os.kill(pid, sig)
    deadline = time.monotonic() + timeout
    while lock_holder(run_dir, instance) is not None:
        if time.monotonic() > deadline:
            return pid, False
        time.sleep(0.05)
    return pid, True


if __name__ == "__main__":
    from .base import service_argument_parser, Logger
    from .config import ConfigError, load
    args = service_argument_parser("supervisor").parse_args()
    try:
        cfg = load(args.config, args.overrides)
    except ConfigError as exc:
        Logger("supervisor").error(f"config: {exc}")
        raise SystemExit(2)
    raise SystemExit(Supervisor(cfg, args.name, args.config, args.overrides).run())
