"""rtfa-worker behaviour on real shared memory: the four services stepped in one process.

Every part is the real one (sim-wfs, sim-camera, dm-sink, worker classes on real streams in a
private MILK_SHM_DIR); stepping them in turn makes each frame's path deterministic and fast.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

import services.worker
from services.base import Disconnected, State
from services.config import bench_config, channel_name, load
from services.dm_sink import DMSink
from services.report import TruthNCPA
from services.sim_camera import SimCamera
from services.sim_wfs import SimWFS
from services.state import load_state, save_state
from services.worker import Worker
from simulators.camera import ScienceCamera
from simulators.dm import DeformableMirror
from streams import Stream


class HardwareCamera:
    """A camera like the instrument's: the bench's optics, but it only writes frames (none of
    sim-camera's DMCNT/DMFRAME keywords saying which frames saw a new DM shape)."""

    def __init__(self, config):
        self.camera = ScienceCamera(bench_config(config))
        self.dm = DeformableMirror(config.dm, self.camera.grid)
        self.truth = Stream.open(config.streams.truth).reader()
        self.combined = Stream.open(config.streams.dm)
        self.out = Stream.create(config.streams.camera, config.optics.camera_shape, "float32")
        self.phase = np.empty(self.truth.shape, np.float32)

    def step(self):
        _, info = self.truth.read(timeout=1.0, out=self.phase)
        frame = self.camera.image(self.phase, self.dm.opd(self.combined.latest()[0]))
        self.out.write(frame.astype(np.float32), cnt0=info.cnt0)

    def shutdown(self):
        for s in (self.truth, self.combined, self.out):
            s.close()


class KeywordlessCombiner:
    """A combiner like CACAO's DMcomb or MagAO-X's dmcomb: sums the 12 channels into the combined
    stream whenever one changes, and writes no keywords (no C<nn>, no TRIPCNT)."""

    def __init__(self, config):
        self.channels = [Stream.open(channel_name(config, i)) for i in range(12)]
        self.out = Stream.create(config.streams.dm, self.channels[0].shape, "float32")
        self.counts = None

    def step(self):
        counts = [c.cnt0 for c in self.channels]
        if counts != self.counts:
            self.counts = counts
            self.out.write(sum(c.latest()[0] for c in self.channels))

    def shutdown(self):
        for s in (*self.channels, self.out):
            s.close()


class InProcessBench:
    """dm-sink, sim-wfs (free-running), sim-camera and the worker, one frame at a time."""

    def __init__(self, tmp_path, monkeypatch, fast, *overrides, hardware_camera=False,
                 keywordless_combiner=False):
        monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
        (tmp_path / "run").mkdir()              # (made by the PID lock in a service process)
        self.config = load(overrides=[f'run.run_dir="{tmp_path / "run"}"',
                                      f'run.state_dir="{tmp_path / "state"}"', *fast,
                                      "sim_wfs.rate_hz=0", "sim_wfs.max_lead=0",
                                      "worker.close_loop_at_frame=-1",
                                      *overrides])
        self.sink = DMSink(self.config)
        assert self.sink.connect()                # makes the channels
        if keywordless_combiner:
            self.sink.shutdown()
            self.sink = KeywordlessCombiner(self.config)
        self.wfs = SimWFS(self.config)
        assert self.wfs.connect()
        if hardware_camera:
            self.camera = HardwareCamera(self.config)
        else:
            self.camera = SimCamera(self.config)
            assert self.camera.connect()
            self.camera.on_connected()
        self.worker = Worker(self.config)
        assert not self.worker.connect()        # attaches its readers: the clock may start
        self.truth = TruthNCPA(self.config)
        self.frame(connect=True)

    def frame(self, connect=False):
        """One bench frame through the four services."""
        self.wfs.step()
        self.camera.step()
        if connect:
            assert self.worker.connect()
            self.worker.on_connected()
        self.worker.step()
        self.sink.step()

    def run(self, frames):
        for _ in range(frames):
            self.frame()

    def until(self, predicate, limit=3000):
        for _ in range(limit):
            if predicate():
                return
            self.frame()
        raise AssertionError(f"not reached in {limit} frames; counters {self.worker.counters}")

    def residual_variance(self):
        """The bench truth: residual NCPA variance (rad²) with the combined DM now."""
        return self.truth.variance(self.truth.residual(Stream.open("dm00disp").latest()[0]))

    def close(self):
        self.worker.shutdown()
        for service in (self.camera, self.wfs, self.sink):
            service.shutdown()


@pytest.fixture
def bench_factory(tmp_path, monkeypatch, fast):
    made = []

    def make(*overrides, **options):
        made.append(InProcessBench(tmp_path, monkeypatch, fast, *overrides, **options))
        return made[-1]

    yield make
    for b in made:
        b.close()


@pytest.fixture
def make_worker(tmp_path, monkeypatch):
    """make_worker(*overrides): a worker of the default config (not connected), its state in
    tmp_path/state; shut down after the test."""
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    made = []

    def make(*overrides) -> Worker:
        made.append(Worker(load(overrides=[f'run.state_dir="{tmp_path / "state"}"', *overrides])))
        return made[-1]

    yield make
    for worker in made:
        worker.shutdown()


def test_a_restored_command_is_clipped_to_the_stroke_limit(make_worker):
    worker = make_worker()
    big = np.full(worker.command_shape, 4e-7)
    save_state(worker.state_file, {"command": big, "estimate": worker.last_estimate,
                                   "coefficients": worker.last_coefficients}, {"loop": worker.settings})
    restored = make_worker("dm.stroke_limit=5e-8")
    assert restored.restored and np.abs(restored.integrator.command).max() == 5e-8


@pytest.mark.parametrize("bad", ["nan", "shape", "corrupt"])
def test_a_bad_state_file_is_a_warning_never_a_failed_start(make_worker, capsys, bad):
    worker = make_worker()
    command = np.zeros(worker.command_shape)
    if bad == "nan":
        command[3, 3] = np.nan
    elif bad == "shape":
        command = np.zeros((32, 32))
    save_state(worker.state_file, {"command": command, "estimate": worker.last_estimate,
                                   "coefficients": worker.last_coefficients}, {"loop": worker.settings})
    if bad == "corrupt":
        with open(worker.state_file, "r+b") as f:
            f.write(b"not a zip file")
    restored = make_worker()
    assert restored.integrator.command is None
    assert {"nan": "non-finite", "shape": "shape (32, 32)",
            "corrupt": "unreadable"}[bad] in capsys.readouterr().err
    restored.save_state()                        # what a shutdown saves is good again
    assert "command" not in load_state(restored.state_file)[0]


def test_restored_live_settings_never_override_the_deployment(make_worker):
    """A gain set at run time comes back after a restart while the config still says what it
    said; a --set (or an edited file) wins."""
    worker = make_worker("algorithm.gain=0.5")
    worker.control_set("gain", 0.8)
    worker.control_set("method", "joint")
    worker.save_state()
    again = make_worker("algorithm.gain=0.5")
    assert again.settings["gain"] == 0.8 and again.integrator.gain == 0.8
    assert again.settings["method"] == "joint"
    overridden = make_worker("algorithm.gain=0.3")
    assert overridden.settings["gain"] == 0.3 and overridden.integrator.gain == 0.3
    assert overridden.settings["method"] == "joint"   # not given anew: the live value stays


def _write(stream, value, n):
    stream.write(np.full(stream.shape, value, stream.dtype), cnt0=n)


def test_the_wfs_clock_waits_for_readers_that_map_its_streams(tmp_path, monkeypatch, fast):
    """sim-wfs starts its clock only when both its streams have a reader; a slot naming a live
    process that does not map the stream (a PID reused after a reader died) is not one."""
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    (tmp_path / "run").mkdir()
    config = load(overrides=[f'run.run_dir="{tmp_path / "run"}"', *fast, "sim_wfs.rate_hz=0", "sim_wfs.max_lead=0"])
    wfs = SimWFS(config)
    assert wfs.connect()
    stranger = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        for s in (wfs.wfs, wfs.truth):
            s._read_pid[0] = stranger.pid
        wfs.step()
        assert wfs._clock_start is None and wfs.wfs.cnt0 == 0
        readers = [Stream.open(s.name).reader() for s in (wfs.wfs, wfs.truth)]
        wfs.step()
        assert wfs._clock_start is not None and wfs.wfs.cnt0 == 1
        for r in readers:
            r.close()
    finally:
        stranger.kill()
        stranger.wait()
        wfs.shutdown()


def test_frames_pair_by_number_never_by_arrival_order(tmp_path, monkeypatch, fast):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    config = load(overrides=[f'run.run_dir="{tmp_path}"', f'run.state_dir="{tmp_path}"', *fast,
                             "worker.close_loop_at_frame=-1"])
    sink = DMSink(config)
    sink.connect()
    wfs = Stream.create("rtfa_wfs", (64, 64), "float32", ring=64)
    camera = Stream.create("rtfa_camera", (64, 64), "float32", ring=64)
    worker = Worker(config)
    try:
        assert not worker.connect()             # attaches its readers: no frame yet
        _write(camera, 1, 1)
        assert worker.connect()                 # holds camera frame 1
        for n in range(1, 11):                  # the WFS lacks frame 4 ...
            if n != 4:
                _write(wfs, n, n)
        for n in range(2, 11):                  # ... the camera lacks frame 7
            if n != 7:
                _write(camera, n, n)
        pairs = []
        for _ in range(9):
            before = worker.counters["paired"]
            worker.step()
            if worker.counters["paired"] > before:
                pairs.append((worker._cam[0, 0], worker._wfs[0, 0]))
        assert worker.counters["paired"] == 8
        assert worker.counters["unpaired"] == 2       # camera 4 and WFS 7 found no partner
        assert [c for c, w in pairs] == [1, 2, 3, 5, 6, 8, 9, 10]
        assert all(c == w for c, w in pairs)          # each camera frame with its own WFS frame
        assert worker.counters["dropped"] == 0
    finally:
        worker.shutdown()
        sink.shutdown()


@pytest.mark.parametrize("stream, shape, what", [("rtfa_camera", (32, 32), "camera frames"),
                                                 ("rtfa_wfs", (48, 48), "WFS phase maps")])
def test_input_of_the_wrong_shape_is_refused_naming_it(tmp_path, monkeypatch, fast, stream,
                                                      shape, what):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    config = load(overrides=[f'run.run_dir="{tmp_path}"', f'run.state_dir="{tmp_path}"', *fast])
    sink = DMSink(config)
    sink.connect()
    for name in ("rtfa_wfs", "rtfa_camera"):
        Stream.create(name, shape if name == stream else (64, 64), "float32")
    worker = Worker(config)
    try:
        with pytest.raises(ValueError, match=rf"{stream}: {what} are \({shape[0]}, {shape[1]}\), "
                                             r"the model expects \(64, 64\)"):
            worker.connect()
    finally:
        worker.shutdown()
        sink.shutdown()


def test_a_wfs_stream_recreated_while_the_camera_is_awaited_is_followed(tmp_path, monkeypatch,
                                                                        fast):
    """Stale streams at a start: the worker opened the old WFS file before sim-wfs re-created
    it. Its WFS reader must follow (sim-wfs waits for a reader of its new file, the camera for
    the WFS), or nothing ever starts."""
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    config = load(overrides=[f'run.run_dir="{tmp_path}"', f'run.state_dir="{tmp_path}"', *fast])
    sink = DMSink(config)
    sink.connect()
    for name in ("rtfa_wfs", "rtfa_camera"):
        Stream.create(name, (64, 64), "float32")           # left over from an earlier run
    worker = Worker(config)
    try:
        assert not worker.connect()                          # no camera frame yet
        fresh = Stream.create("rtfa_wfs", (64, 64), "float32")
        assert not worker.connect()
        assert worker.wfs_reader.stream.inode == fresh.inode
        assert os.getpid() in fresh.reader_pids()            # what sim-wfs waits for
    finally:
        worker.shutdown()
        sink.shutdown()


def test_closed_loop_reduces_the_bench_ncpa(bench_factory):
    bench = bench_factory()
    initial = bench.residual_variance()
    bench.worker.control_loop("close")
    bench.until(lambda: bench.worker.counters["updates"] >= 5)
    assert bench.worker.state == State.OPERATING
    assert bench.residual_variance() < initial / 100


def test_actuator_dm_with_gaussian_influence_functions_closes_the_loop(bench_factory):
    bench = bench_factory('dm.model="actuators"', "dm.n_actuators=32")
    channel = Stream.open("dm00disp04")
    assert channel.shape == (32, 32) and Stream.open("dm00disp").shape == (32, 32)
    initial = bench.residual_variance()
    bench.worker.control_loop("close")
    bench.until(lambda: bench.worker.counters["updates"] >= 5)
    command = channel.latest()[0]
    assert np.isfinite(command).all() and np.abs(command).max() > 0
    # 32 actuators across the pupil cannot fit Z38-Z50 and 3.5 cycles/D exactly: the residual is
    # the DM's fitting error, still a large reduction of the bench's NCPA
    assert bench.residual_variance() < initial / 10


def test_settings_change_while_running(bench_factory):
    bench = bench_factory()
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["updates"] >= 1 and worker._solve is None)
    worker.control_set("tc", 200)                 # more frames than the accumulator holds
    worker.control_set("method", "joint")
    worker.control_set("model", "FA")
    solves = worker.counters["solves"]
    bench.until(lambda: worker.counters["solves"] >= solves + 2 and worker._solve is None)
    assert worker._solve_settings == (200, "joint", (0.0, 3.5))
    assert worker.last_method == "joint" and worker.integrator.batch_frames == 200
    # a new method's residuals are not compared with the old one's: no false divergence
    assert worker.loop_closed and worker.counters["opened"] == 0
    worker.control_set("tc", 40)
    worker.control_set("model", "RTFA")
    solves = worker.counters["solves"]
    bench.until(lambda: worker.counters["solves"] >= solves + 1 and worker._solve is None)
    assert worker._solve_settings == (40, "joint", None)
    # gain 0 and leak 0: an update no longer moves the DM
    worker.control_set("gain", 0.0)
    held = Stream.open("dm00disp04").latest()[0].copy()
    updates = worker.counters["updates"]
    bench.until(lambda: worker.counters["updates"] >= updates + 1)
    np.testing.assert_array_equal(Stream.open("dm00disp04").latest()[0], held)
    with pytest.raises(ValueError, match="set gain"):
        worker.control_set("gain", 5.0)
    with pytest.raises(ValueError, match="set method"):
        worker.control_set("method", "XX")
    assert worker.settings["gain"] == 0.0 and worker.settings["method"] == "joint"


@pytest.mark.parametrize("keywordless_combiner", [False, True], ids=["dm-sink", "DMcomb-like"])
def test_a_camera_without_dm_keywords_skips_settle_frames(bench_factory, keywordless_combiner):
    """Without the camera's DMCNT/DMFRAME the worker skips settle_frames once the combined DM
    holds its command: C04 says so (our dm-sink), or, from a combiner that writes no C<nn>
    (CACAO's DMcomb), the combined stream's next write (the loop used to stall there)."""
    bench = bench_factory("worker.settle_frames=5", hardware_camera=True,
                          keywordless_combiner=keywordless_combiner)
    worker = bench.worker
    initial = bench.residual_variance()
    worker.control_loop("close")
    for update in range(1, 4):
        bench.until(lambda: worker.counters["updates"] >= update)
        discarded, waited = worker.counters["discarded"], 0
        while worker.accumulator.frames == 0:
            bench.frame()
            waited += 1
        # one frame for dm00disp to show the command, then settle_frames skipped
        assert waited == 6 and worker.counters["discarded"] - discarded == 5
    assert worker.loop_closed
    assert bench.residual_variance() < initial / 30


def test_a_restarted_combiner_is_followed_the_loop_opens_and_its_trips_count(bench_factory,
                                                                             monkeypatch, capsys):
    monkeypatch.setattr(services.worker, "DM_CHECK_S", 0.0)
    bench = bench_factory("dm_sink.saturation_frames=3", "dm_sink.saturation_fraction=0.5")
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["updates"] >= 1)
    bench.sink.shutdown()                        # the dm-sink restarts: a new dm00disp file
    bench.sink = DMSink(bench.config)
    assert bench.sink.connect()
    bench.run(2)
    assert not worker.loop_closed and worker.combined.inode == Stream.open("dm00disp").inode
    assert "loop OPENED: dm00disp was re-created" in capsys.readouterr().err
    worker.control_loop("close")
    other = Stream.open("dm00disp05")
    for _ in range(3):                           # saturation on the NEW combined stream
        other.write(np.full(other.shape, 10 * bench.config.dm.stroke_limit, np.float32))
        bench.frame()
    bench.run(2)
    assert bench.sink.trips == 1 and not worker.loop_closed
    assert "sustained saturation" in capsys.readouterr().err


def test_a_silent_wfs_opens_the_loop_while_the_camera_goes_on(bench_factory, capsys):
    bench = bench_factory("worker.input_timeout_s=0.3", hardware_camera=True)
    worker = bench.worker
    worker.control_loop("close")
    bench.run(3)
    truth = Stream.open(bench.config.streams.truth)
    with pytest.raises(Disconnected, match="no WFS frame"):
        for n in range(10):                      # the camera goes on, the WFS writes nothing
            truth.write(np.zeros(truth.shape, truth.dtype), cnt0=truth.cnt0 + 1)
            bench.camera.step()
            worker.step()
    assert n >= 1                                # one 0.2 s wait is not yet a loss


@pytest.mark.parametrize("solver", ["process", "thread"])
def test_a_solve_never_stalls_frame_intake(bench_factory, solver):
    bench = bench_factory(f'worker.solver="{solver}"')
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker._solve is not None)
    read = worker.counters["frames"]
    bench.until(lambda: worker._solve is None)          # the solve ran in the background ...
    assert worker.counters["frames"] > read             # ... while frames kept being read
    assert worker.counters["discarded"] > 0             # (taken while it ran, never queued)
    assert worker.counters["dropped"] == 0
    bench.until(lambda: worker.counters["updates"] >= 1)


def test_no_frames_while_solving_is_not_an_input_loss(bench_factory):
    """A paced bench (sim_wfs.max_lead) waits for the solve: the input timeout counts from its
    end; after it, silence is an input loss again."""
    bench = bench_factory("worker.input_timeout_s=0.1")
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker._solve is not None)
    while worker._solve is not None:                      # no frame comes while it solves
        worker.step()
    assert worker.loop_closed
    with pytest.raises(Disconnected, match="no camera frame"):
        for _ in range(5):
            worker.step()


def test_sustained_dm_saturation_opens_the_loop(bench_factory, capsys):
    bench = bench_factory("dm_sink.saturation_frames=3", "dm_sink.saturation_fraction=0.5")
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["updates"] >= 1)
    other = Stream.open("dm00disp05")
    for _ in range(3):                                   # another loop drives the DM to its limit
        other.write(np.full(other.shape, 10 * bench.config.dm.stroke_limit, np.float32))
        bench.frame()
    bench.run(2)
    assert bench.sink.trips == 1
    assert not worker.loop_closed and worker.counters["opened"] == 1
    assert worker.state == State.READY
    assert "loop OPENED: the dm-sink reports sustained saturation" in capsys.readouterr().err


def test_an_estimate_over_the_rms_limit_opens_the_loop(bench_factory, capsys):
    bench = bench_factory("worker.estimate_rms_limit=0.01")   # the first estimate is ~0.08 rad
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["solves"] >= 1)
    bench.run(1)
    assert not worker.loop_closed and worker.counters["updates"] == 0
    assert np.all(Stream.open("dm00disp04").latest()[0] == 0)      # nothing was applied
    assert "loop OPENED: estimate diverged: rms" in capsys.readouterr().err


def test_a_growing_residual_opens_the_loop(bench_factory, capsys):
    # T_c = 150 > the 120 unknowns: a least-squares fit whose residual measures the model error
    bench = bench_factory("worker.residual_growth_limit=3", "algorithm.batch_frames=150")
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["updates"] >= 1 and worker._solve is None)
    first = worker._first_residual[1]
    # a large aberration outside the search basis appears (a bump on another DM channel, 2 rad
    # peak): the model no longer explains the frames and the residual grows
    other = Stream.open("dm00disp06")
    y, x = np.indices(other.shape) - 32
    bump = 2.0 / (2 * np.pi / bench.config.optics.wavelength) * np.exp(-(x**2 + y**2) / 8)
    other.write(bump.astype(np.float32))
    bench.until(lambda: not worker.loop_closed, 1000)
    assert worker.last_residual is None or worker.last_residual <= 3 * first
    assert "loop OPENED: estimate diverged: residual rms" in capsys.readouterr().err


def test_exact_fits_and_rounding_level_residuals_never_trip_the_growth_guard(bench_factory, capsys):
    # AL with T_c = 30 < the 120 unknowns: every per-pixel fit is exact, its residual is rounding
    bench = bench_factory("worker.residual_growth_limit=1.5", "algorithm.batch_frames=30")
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["updates"] >= 4, 2000)
    assert worker.loop_closed and worker._first_residual is None
    # joint at T_c = 30 is overdetermined; once converged its residuals sit far below a photon
    worker.control_set("method", "joint")
    start = worker.counters["updates"]
    bench.until(lambda: worker.counters["updates"] >= start + 3, 2000)
    assert worker.loop_closed
    assert "diverged" not in capsys.readouterr().err


def test_step_limit_bounds_how_far_one_update_moves_the_channel(bench_factory):
    bench = bench_factory("algorithm.step_limit=2e-9")
    worker = bench.worker
    channel = Stream.open("dm00disp04")
    worker.control_loop("close")
    commands = [channel.latest()[0].copy()]
    for updates in (1, 2):
        bench.until(lambda: worker.counters["updates"] >= updates)
        commands.append(channel.latest()[0].copy())
    steps = [np.abs(b.astype(np.float64) - a).max() for a, b in zip(commands, commands[1:])]
    assert all(0 < step <= 2e-9 * (1 + 1e-6) for step in steps), steps


@pytest.mark.parametrize("policy", ["hold", "zero"])
def test_dm_channel_exit_policy(bench_factory, policy):
    bench = bench_factory(f'worker.exit_policy="{policy}"')
    worker = bench.worker
    worker.control_loop("close")
    bench.until(lambda: worker.counters["updates"] >= 1)
    command = Stream.open("dm00disp04").latest()[0].copy()
    assert np.abs(command).max() > 0
    worker.shutdown()
    after = Stream.open("dm00disp04").latest()[0]
    restarted = Worker(bench.config)             # what a restart would re-apply
    if policy == "hold":
        np.testing.assert_array_equal(after, command)
        np.testing.assert_allclose(restarted.integrator.command, command, rtol=1e-6)
    else:
        assert np.all(after == 0)
        assert np.all(restarted.integrator.command == 0)   # a zeroed DM stays zeroed
    restarted.shutdown()
    worker.channel = None           # already shut down: the fixture's close must not redo it
