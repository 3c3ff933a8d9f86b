"""The acceptance tests of issue 5: real processes, real shared memory, real signals."""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from services.base import State
from services.config import bench_config, load
from simulators.camera import ScienceCamera
from services.state import load_state, state_path
from streams import Stream
from streams.stream import pid_alive

pytestmark = pytest.mark.integration
READY = (State.READY, State.OPERATING)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(240)
def test_rtfa_run_default_config_reduces_ncpa_100x_without_drops(tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "run", "--out", str(out)],
                          capture_output=True, text=True, timeout=230, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 2500 and summary["frames_written"] == 2500
    assert summary["paired_frames"] == 2500
    assert summary["dropped_frames"] == 0 and summary["unpaired_frames"] == 0
    assert summary["ncpa_variance_initial"] / summary["ncpa_variance_final"] >= 100
    assert summary["ncpa_pv_final"] < 0.1 * summary["ncpa_pv_initial"]
    assert summary["updates"] >= 10          # 16 would be the paper's (no solve latency)
    assert summary["rate_hz"] > 0
    # the initial NCPA is the camera's own (the paper's cosine mode + Z43-Z46), variance
    # weighted by the pupil intensity with piston removed
    camera = ScienceCamera(bench_config(load()))
    w = camera.pupil ** 2 / np.sum(camera.pupil ** 2)
    phase = camera.ncpa.phase - np.sum(w * camera.ncpa.phase)
    assert summary["ncpa_variance_initial"] == pytest.approx(np.sum(w * phase ** 2), rel=1e-6)
    for name in ("summary.json", "report.md", "ncpa_before_after.png", "residual_variance.png",
                 "camera_before_after.png"):
        assert (out / name).stat().st_size > 0
    assert "frame" in proc.stdout                                   # progress was shown
    shm = re.search(r"streams in (\S+)\)", proc.stdout).group(1)
    assert not os.path.exists(shm)                                  # shared memory cleaned
    pids = [int(p) for p in re.findall(r"\(PID (\d+)\)", proc.stderr)]
    assert len(pids) == 4 and not any(pid_alive(p) for p in pids)  # no process left behind


@pytest.mark.timeout(120)
def test_camera_sigkill_opens_loop_then_supervisor_restarts_it(deployment):
    deployment.overrides += ["sim_wfs.rate_hz=200", "supervisor.restart_backoff_s=0.5"]
    supervisor = deployment.start("services.supervisor")
    deployment.wait("supervisor", lambda s: s["state"] == State.OPERATING, 60, "OPERATING")
    deployment.wait("rtfa-worker", lambda s: s["loop_state"] == "closed", 30, "loop closed")
    camera_pid = deployment.status("sim-camera")["pid"]
    os.kill(camera_pid, signal.SIGKILL)
    opened = deployment.wait("rtfa-worker", lambda s: s["state"] == State.NOTCONNECTED, 10,
                             "NOTCONNECTED")
    assert opened["loop_state"] == "open" and opened["opened"] == 1
    restarted = deployment.wait("sim-camera", lambda s: s["pid"] != camera_pid
                                and s["state"] == State.OPERATING, 30, "camera restarted")
    assert deployment.status("supervisor")["children"]["sim-camera"]["restarts"] == 1
    paired = opened["paired"]
    back = deployment.wait("rtfa-worker", lambda s: s["state"] == State.READY
                           and s["paired"] > paired + 50, 30, "worker reconnected")
    # The WFS paces itself to the worker, but not for longer than PACE_STALL_S (2 s): when the
    # restart takes longer (a loaded machine), the WFS frames of the outage that outran its
    # ring are counted as dropped, once, at the reconnection. None is dropped after it.
    later = deployment.wait("rtfa-worker", lambda s: s["paired"] > back["paired"] + 50, 30,
                            "worker running on")
    assert later["dropped"] == back["dropped"]
    assert deployment.status("sim-camera")["frames"] > 0 and restarted["pid"] != camera_pid
    supervisor.send_signal(signal.SIGTERM)
    assert supervisor.wait(15) == 0
    for name in ("dm-sink", "sim-wfs", "sim-camera", "rtfa-worker"):
        assert not pid_alive(deployment.status(name)["pid"])


@pytest.mark.timeout(150)
def test_nan_frame_rejected_dm_always_finite_and_state_survives_sigterm(deployment):
    port = _free_port()
    deployment.overrides += ["sim_wfs.rate_hz=100", "sim_wfs.max_lead=0",
                             f'worker.control="tcp://127.0.0.1:{port}"']
    deployment.start("services.dm_sink")
    deployment.wait("dm-sink", lambda s: s["state"] == State.OPERATING, 30, "OPERATING")
    channel = Stream.open("dm00disp04").reader()          # lossless readers, before any write
    combined = Stream.open("dm00disp").reader()
    deployment.start("services.sim_wfs")
    deployment.wait("sim-wfs", lambda s: s["state"] in READY, 30, "READY")
    deployment.start("services.sim_camera")
    deployment.wait("sim-camera", lambda s: s["state"] == State.OPERATING, 30, "OPERATING")
    worker = deployment.start("services.worker")
    deployment.wait("rtfa-worker", lambda s: s["updates"] >= 1, 60, "first update")

    from services.control import ControlClient
    with ControlClient(f"tcp://127.0.0.1:{port}", timeout=5) as client:
        reply = client.request("set", "gain", 0.5)
    assert reply["ok"], reply

    camera = Stream.open("rtfa_camera")
    reader = camera.reader()
    _, info = reader.read(timeout=5)
    nan_frame = np.full(camera.shape, np.nan, camera.dtype)
    camera.write(nan_frame, cnt0=info.cnt0 + 1)           # the camera skips that number
    status = deployment.wait("rtfa-worker", lambda s: s["rejected"] >= 1, 20, "NaN rejected")
    deployment.wait("rtfa-worker", lambda s: s["updates"] >= status["updates"] + 1, 30,
                    "an update after the NaN frame")
    assert deployment.status("sim-camera")["skipped"] == 1

    t0 = time.monotonic()
    worker.send_signal(signal.SIGTERM)
    assert worker.wait(5) == 0
    assert time.monotonic() - t0 < 2.0
    final = deployment.status("rtfa-worker")
    assert final["state_name"] == "SHUTDOWN"

    frames = []
    for r in (channel, combined):
        while True:
            try:
                frame, info = r.read(timeout=0.3)
            except TimeoutError:
                break
            assert info.lost == 0
            frames.append(frame)
    assert len(frames) >= 2 * final["updates"]            # every write of both streams seen
    assert all(np.isfinite(f).all() for f in frames)
    command = frames[len(frames) // 2 - 1]                # the channel's last frame

    saved = load_state(state_path(str(deployment.state), "rtfa-worker"))
    assert saved is not None
    arrays, settings = saved
    np.testing.assert_allclose(arrays["command"], command, rtol=1e-6, atol=1e-15)
    assert settings["loop"]["gain"] == 0.5

    deployment.start("services.worker")
    restored = deployment.wait("rtfa-worker", lambda s: s["state"] in READY
                               and s["pid"] != final["pid"], 30, "restarted")
    assert restored["restored"] is True and restored["gain"] == 0.5
    assert restored["loop_state"] == "open"      # a restarted loop starts open
    np.testing.assert_allclose(Stream.open("dm00disp04").latest()[0], command, rtol=1e-6,
                               atol=1e-15)


@pytest.mark.timeout(120)
def test_rtfa_run_without_ncpa_reports_no_reduction_instead_of_crashing(tmp_path):
    """Final variance 0 (no NCPA on the bench): the reduction is undefined ('-'), not a
    TypeError that lost the report."""
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "run", "--frames", "60", "--out",
                           str(out), "--set", "ncpa.zernike=[]", "--set", "ncpa.fourier=[]"],
                          capture_output=True, text=True, timeout=110, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ncpa_variance_final"] == 0 and summary["variance_reduction"] is None
    assert "| variance_reduction | - |" in (out / "report.md").read_text()
    assert "(-x)" in proc.stdout
