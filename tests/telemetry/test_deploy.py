"""deploy/: the systemd units (systemd-analyze verify where available, the required keys always,
ExecStart lines parsed by the real rtfa CLI), the example configs (validated, the port plan, an
instrument config naming only external streams) and the tmux launcher run for real."""
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from services import client
from services.base import State, read_status
from services.cli import build_parser
from services.config import FORBIDDEN_CHANNELS, ConfigError, load
from services.supervisor import SERVICES

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
CONFIGS = {p.name: p for p in (DEPLOY / "config").glob("*.toml")}
INSTALLED_RTFA = "/opt/rtfa/.venv/bin/rtfa"
VENV_RTFA = Path(sys.executable).with_name("rtfa")
LAUNCHER = DEPLOY / "tmux" / "rtfa-tmux"


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """section -> [(key, value)] of a systemd unit file (keys may repeat, as Environment=)."""
    sections, current = {}, None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
        else:
            key, _, value = line.partition("=")
            assert current is not None, f"{path.name}: {line!r} outside a section"
            current.append((key.strip(), value.strip()))
    return sections


def values(unit, section, key):
    return [v for k, v in unit.get(section, []) if k == key]


def exec_argv(unit) -> list[str]:
    """ExecStart as systemd splits it: ${VAR} one word, $VAR split on whitespace, with the
    unit's Environment= values."""
    env = {}
    for assignment in values(unit, "Service", "Environment"):
        for word in shlex.split(assignment):
            key, _, value = word.partition("=")
            env[key] = value
    argv = []
    for word in shlex.split(values(unit, "Service", "ExecStart")[0]):
        if word.startswith("${") and word.endswith("}"):
            argv.append(env[word[2:-1]])
        elif word.startswith("$"):
            argv.extend(env[word[1:]].split())
        else:
            argv.append(word)
    return argv


def test_there_is_a_unit_per_service_and_a_target():
    names = {p.stem for p in UNITS}
    assert names == {f"rtfa-{s.removeprefix('rtfa-')}" for s in SERVICES} | {"rtfa-relay"}
    target = parse_unit(DEPLOY / "systemd" / "rtfa.target")
    assert values(target, "Install", "WantedBy") == ["multi-user.target"]


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_units_have_the_required_keys(path):
    unit = parse_unit(path)
    service = dict(unit["Service"])
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert service["Restart"] == "on-failure"
    assert 0 < int(service["WatchdogSec"]) <= 60
    assert float(service["TimeoutStopSec"]) <= 10     # operators escalate to kill after ~5 s
    assert service["User"] and service["Group"]       # placeholders the installer edits
    assert service["RestartPreventExitStatus"].split() == ["2", "3"]   # config error, 2nd instance
    if path.stem != "rtfa-relay":
        # the example configs' run_dir (tmpfs: gone at a reboot) and state_dir, made by systemd
        bench = load(str(CONFIGS["bench.toml"]))
        assert bench.run.run_dir == f"/run/{service['RuntimeDirectory']}"
        assert bench.run.state_dir == f"/var/lib/{service['StateDirectory']}"
        assert service["RuntimeDirectoryPreserve"] == "yes"   # shared by the units
    assert values(unit, "Unit", "PartOf") == ["rtfa.target"]
    assert values(unit, "Install", "WantedBy") == ["rtfa.target"]


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_exec_start_is_the_real_cli(path):
    argv = exec_argv(parse_unit(path))
    assert argv[0] == INSTALLED_RTFA
    args = build_parser().parse_args(argv[1:])
    bench = load(str(CONFIGS["bench.toml"]))
    if path.stem == "rtfa-relay":
        assert (args.command, args.relay_command) == ("relay", "serve")
        assert set(args.names) <= {bench.streams.camera, bench.streams.dm, bench.streams.wfs}
        assert args.address == f"tcp://127.0.0.1:{client.RELAY_PORT}"
    else:
        assert args.command == "service" and f"rtfa-{args.service.removeprefix('rtfa-')}" == \
            path.stem
        assert Path(args.config).name in CONFIGS        # /etc/rtfa/bench.toml: the example


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_analyze_verifies_the_units(tmp_path):
    """The units as installed, with ExecStart pointing at this checkout's rtfa."""
    for path in [*UNITS, DEPLOY / "systemd" / "rtfa.target"]:
        (tmp_path / path.name).write_text(path.read_text().replace(INSTALLED_RTFA,
                                                                   str(VENV_RTFA)))
    files = sorted(str(p) for p in tmp_path.iterdir())
    result = subprocess.run(["systemd-analyze", "verify", "--man=no", *files],
                            capture_output=True, text=True, timeout=120)
    complaints = [line for line in (result.stdout + result.stderr).splitlines()
                  if "rtfa" in line]
    assert result.returncode == 0 and not complaints, complaints


# ----------------------------------------------------------------------------- example configs
def test_bench_config_validates_and_follows_the_port_plan():
    config = load(str(CONFIGS["bench.toml"]))
    assert client.telemetry_endpoints(config) == client.telemetry_endpoints()
    for service in client.CONTROL_PORTS:
        assert client.control_endpoint(service, config) == client.control_endpoint(service)
    assert config.worker.channel not in FORBIDDEN_CHANNELS
    assert set(config.supervisor.services) == set(SERVICES)


def test_instrument_config_names_only_external_streams():
    config = load(str(CONFIGS["instrument.toml"]))
    raw = tomllib.loads(CONFIGS["instrument.toml"].read_text())
    assert set(raw["streams"]) == {"dir", "wfs", "camera", "dm"}     # no simulated truth
    assert config.supervisor.services == ("rtfa-worker",)
    assert config.worker.close_loop_at_frame == -1                   # loops start open
    assert config.worker.channel not in FORBIDDEN_CHANNELS
    assert config.streams.dm != load(None).streams.dm                # not the bench's DM


def test_a_public_bind_needs_curve_keys():
    public = ['worker.telemetry="tcp://0.0.0.0:7704"']
    with pytest.raises(ConfigError, match=r"worker\.telemetry: 'tcp://0.0.0.0:7704' is not a "
                                          "loopback address; binding it needs CURVE keys"):
        load(str(CONFIGS["bench.toml"]), public)
    with pytest.raises(ConfigError, match="go together"):
        load(None, [*public, 'network.curve_secret_key_file="/etc/rtfa/server.key_secret"'])
    keyed = load(None, [*public, 'network.curve_secret_key_file="s.key_secret"',
                        'network.curve_authorized_clients_dir="clients"'])
    assert keyed.worker.telemetry == "tcp://0.0.0.0:7704"
    with pytest.raises(ConfigError, match=r"dm_sink\.control: '127.0.0.1:7713' is not a ZeroMQ "
                                          "endpoint"):
        load(None, ['dm_sink.control="127.0.0.1:7713"'])


# ----------------------------------------------------------------------------- tmux launcher
def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def launcher(tmp_path):
    """Runs deploy/tmux/rtfa-tmux on a private tmux server and a private deployment."""
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed")
    shm = tmp_path / "shm"
    shm.mkdir()
    config = tmp_path / "rtfa.toml"
    config.write_text(f'[streams]\ndir = "{shm}"\n[run]\nrun_dir = "{tmp_path / "run"}"\n'
                      f'state_dir = "{tmp_path / "state"}"\n')
    relay = f"tcp://127.0.0.1:{free_port()}"
    socket_name = f"rtfa-test-{os.getpid()}"
    env = {**os.environ, "RTFA": str(VENV_RTFA), "RTFA_CONFIG": str(config),
           "RTFA_TMUX_SOCKET": socket_name, "RTFA_ENV": str(tmp_path / "none.env"),
           "MILK_SHM_DIR": str(shm), "RTFA_RELAY_STREAMS": "dm00disp",
           "RTFA_RELAY_ARGS": f"--address {relay} --rate 20", "RTFA_LOG_DIR": str(tmp_path / "log"),
           "RTFA_SERVICES": "dm-sink relay"}

    def run(*args):
        return subprocess.run([str(LAUNCHER), *args], env=env, capture_output=True, text=True,
                              timeout=60)

    run.relay, run.run_dir, run.tmp = relay, tmp_path / "run", tmp_path
    yield run
    run("stop")
    subprocess.run(["tmux", "-L", socket_name, "kill-server"], capture_output=True)


def wait_status(run_dir, name, predicate, timeout=30):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = read_status(str(run_dir), name)
        if status and predicate(status):
            return status
        time.sleep(0.1)
    raise AssertionError(f"{name}: status {read_status(str(run_dir), name)}")


def test_tmux_launcher_start_status_stop(launcher):
    started = launcher("start")
    assert started.returncode == 0, started.stderr
    assert "dm-sink: started in tmux session rtfa-dm-sink" in started.stdout
    # each service is ready before the next is started (stale streams cannot race)
    assert started.stdout.index("dm-sink: ready") < started.stdout.index("relay: started")
    status = read_status(str(launcher.run_dir), "dm-sink")
    assert status["state"] in (State.READY, State.OPERATING)
    shown = launcher("status")
    assert shown.returncode == 0, shown.stdout + shown.stderr
    assert f"dm-sink      running   PID {status['pid']}" in shown.stdout
    assert "relay        running" in shown.stdout and "OPERATING" in shown.stdout
    again = launcher("start", "dm-sink")
    assert f"already running in tmux session rtfa-dm-sink (PID {status['pid']})" in again.stdout
    (header, frame), = client.relay_get("dm00disp", launcher.relay, timeout=10)
    assert header["name"] == "dm00disp" and frame.shape == (64, 64) and not np.any(frame)

    stopped = launcher("stop")
    assert stopped.returncode == 0, stopped.stderr
    assert stopped.stdout.index("relay: stopped") < stopped.stdout.index("dm-sink: stopped")
    final = wait_status(launcher.run_dir, "dm-sink", lambda s: s["pid"] == status["pid"])
    assert final["state"] == State.SHUTDOWN            # Ctrl-C: a clean exit, not a kill
    gone = launcher("status")
    assert gone.returncode == 3 and gone.stdout.count("no session") == 2
    assert "NOTICE dm-sink: stopped" in (launcher.tmp / "log" / "dm-sink.log").read_text()


def test_tmux_launcher_shows_a_crashed_service(launcher):
    assert launcher("start", "dm-sink").returncode == 0
    status = wait_status(launcher.run_dir, "dm-sink", lambda s: s["state"] == State.OPERATING)
    os.kill(status["pid"], signal.SIGKILL)
    deadline = time.monotonic() + 10
    while os.path.exists(f"/proc/{status['pid']}"):  # until its shell has reaped it
        assert time.monotonic() < deadline
        time.sleep(0.1)
    shown = launcher("status", "dm-sink")
    assert shown.returncode == 3 and "dm-sink      exited" in shown.stdout   # session kept
    assert "dm-sink: started" in launcher("start", "dm-sink").stdout     # retyped in place
    wait_status(launcher.run_dir, "dm-sink", lambda s: s["pid"] != status["pid"] and
                s["state"] == State.OPERATING)
    bad = launcher("start", "camera")
    assert bad.returncode == 2 and "unknown service 'camera'" in bad.stderr
