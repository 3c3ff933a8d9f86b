"""rtfa-worker: pairs camera and WFS frames by number, accumulates y/H, solves every T_c
frames in the background and integrates the estimate into its own DM channel.

The solve runs in a child process (``worker.solver = "process"``, :mod:`services.solver`;
``"thread"`` keeps it in a thread, where it holds the GIL). The frame loop keeps reading while
it runs; frames read meanwhile are discarded (counted), never queued. With ``run.rt_priority``
the frame loop is SCHED_FIFO, its background thread one level below, the solver process at
normal priority.

Streams (names from ``[streams]``): reads ``camera`` and ``wfs``; writes only
``<dm><channel>`` (default dm00disp04; 00 and 03 are refused at config load); watches the
combined ``<dm>`` for its keywords ``Cnn`` (which channel frame each combination used) and
``TRIPCNT`` (the dm-sink's saturation trips).

Frame numbers are the streams' cnt0. Camera frame n is paired with WFS frame n, never by arrival
order; frames that never find their partner are counted as ``unpaired``, frames a reader lost
from its ring as ``dropped``.

A batch holds frames taken with one DM shape. After an update the worker waits until the
combined DM holds its new command (keyword ``C<channel>``) and the camera has applied it (the
camera's keywords ``DMCNT``, ``DMFRAME``: combined-DM cnt0 in use and the first frame made with
it). A camera without those keywords (real hardware) is handled by skipping
``worker.settle_frames`` frames instead.

The loop starts OPEN. It opens by itself when the inputs stop, when the dm-sink trips on
saturation, or when an estimate diverges (estimate rms or residual growth over limits).
"""
from __future__ import annotations

import math
import time
import zipfile
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial

import numpy as np

import rtfa
from rtfa.optics import PupilGrid, fourier_mode, zernike_basis
from simulators.camera import bench_pupil, star_photons_per_frame
from streams import Stream, StreamFormatError

from .base import (LAUNCH_CPUS, Disconnected, Service, State, background_priority, follow,
                   normal_priority, state_dir_of)
from .config import PROGRESS_KEYWORD, AlgorithmConfig, channel_name, cpu_list
from .control import Setting
from .dm_sink import dm_command_shape, dm_stats, dm_support
from .solver import SolverProcess
from .state import load_state, save_state, state_path

LATENCY_BIN_US = 10
LATENCY_BINS = 10_000          # 10 us bins up to 100 ms
READ_WAIT_S = 0.2
DM_CHECK_S = 1.0               # how often the combined DM stream is checked for a re-creation
TIMING_WINDOW_S = 1.0          # the timing topic's percentiles cover the last second
LIVE_SETTINGS = {"gain": "gain", "leak": "leak", "tc": "batch_frames", "method": "method",
                 "model": "model"}   # control key -> [algorithm] field


def instrument_model(config) -> rtfa.InstrumentModel:
    """The estimator's instrument model from ``[optics]``, ``[camera]`` and ``[algorithm]``."""
    o, a = config.optics, config.algorithm
    grid, pupil = bench_pupil(o)
    return rtfa.InstrumentModel(pupil, o.pupil_diameter, o.wavelength, o.pixels_per_lambda_over_d,
                                o.camera_shape, o.star_pixel, a.region_center, a.region_size,
                                o.coronagraph_order, star_photons_per_frame(config.camera, grid,
                                                                            pupil))


def search_basis(config) -> np.ndarray:
    """(K, N, N) search modes: ``[algorithm.basis]`` Zernikes then cosine and sine modes."""
    o, b = config.optics, config.algorithm.basis
    grid = PupilGrid(o.pupil_samples, o.pupil_diameter)
    modes = [zernike_basis(grid, b.zernike)] if b.zernike else []
    modes += [fourier_mode(grid, fx, fy, "cos")[None] for fx, fy in b.fourier]
    modes += [fourier_mode(grid, fx, fy, "sin")[None] for fx, fy in b.fourier_sine]
    if not modes:
        raise ValueError("algorithm.basis: the search basis is empty")
    return np.concatenate(modes)


def solver_cpus(cpus) -> set[int] | None:
    """CPUs of the solver process (``cpus`` the [cpus] section): ``cpus.solver``, else, when
    the worker is pinned, every CPU the worker was started on (a solve must not be confined to
    the frame loop's core), else None (inherited)."""
    if cpus.solver:
        return cpu_list(cpus.solver)
    return set(LAUNCH_CPUS) if cpus.worker else None


class LatencyHistogram:
    """Camera-write → worker-read latencies in 10 µs bins (O(1) per frame, no allocation)."""

    def __init__(self):
        self.counts = np.zeros(LATENCY_BINS, np.int64)
        self._mark = self.counts.copy()

    def add(self, seconds: float) -> None:
        self.counts[min(max(int(seconds * 1e6) // LATENCY_BIN_US, 0), LATENCY_BINS - 1)] += 1

    def percentile_us(self, q: float) -> float | None:
        total = int(self.counts.sum())
        if not total:
            return None
        index = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q / 100 * total)))
        return float((index + 1) * LATENCY_BIN_US)

    def window_percentiles_us(self, qs=(50, 99)) -> list[float | None]:
        """Percentiles (µs) of the samples added since the previous call."""
        window = LatencyHistogram()
        np.subtract(self.counts, self._mark, out=window.counts)
        self._mark[:] = self.counts
        return [window.percentile_us(q) for q in qs]


class Worker(Service):
    """The RTFA loop: see the module docstring."""

    name = "rtfa-worker"
    section = "worker"

    def __init__(self, config, instance=None):
        super().__init__(config, instance)
        a = config.algorithm
        self.model = instrument_model(config)
        self.basis = search_basis(config)
        self.settings = {"gain": a.gain, "leak": a.leak, "tc": a.batch_frames, "method": a.method,
                         "model": a.model}
        self._configured = dict(self.settings)   # the deployment's values (file < --set)
        self.settable = {key: Setting.from_config(AlgorithmConfig, field)
                         for key, field in LIVE_SETTINGS.items()}
        self.command_shape = dm_command_shape(config)
        self.projection = self._projection() if config.dm.model == "actuators" else None
        self.integrator = rtfa.Integrator(config.optics.wavelength, a.gain, a.leak,
                                          config.dm.stroke_limit, a.batch_frames, self.projection,
                                          step_limit=a.step_limit or None)
        self.accumulator = self._new_accumulator()
        self.loop_closed = False
        self._auto_close_done = False
        # light background work (a batch to the solver, state saves) one FIFO level below the
        # frame loop; a solve in a thread runs at normal priority in a pool of its own
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rtfa-background",
                                            initializer=background_priority)
        if config.worker.solver == "process":
            self._solver = SolverProcess(config.run.blas_threads, solver_cpus(config.cpus))
            self._solve_pool = self._executor
        else:
            self._solver = None
            self._solve_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rtfa-solve",
                                                  initializer=normal_priority)
        self._solve: Future | None = None
        self._save: Future | None = None
        self._await_channel_cnt = 0     # channel cnt0 of our last write, until the DM shows it
        self._combined_at_write = None  # combined cnt0 just before that write
        self._next_dm_check = 0.0
        self._await_dm_cnt = 0          # combined-DM cnt0 holding it, until the camera uses it
        self._settle_left = 0
        self._batch_dm = None           # camera DMCNT at the batch start
        self._first_residual = None     # ((frames, method, planet), residual rms) to compare to
        self._solve_settings = None     # (frames, method, planet) of the solve in flight
        self._trips_seen = None
        self.last_estimate = np.zeros(self.model.pupil.shape)
        self.last_coefficients = np.zeros(len(self.basis))
        self.cam_reader = self.wfs_reader = None
        self.channel = self.combined = None
        self._cam = np.empty(config.optics.camera_shape, np.float64)
        self._wfs = None
        self._wfs_cnt = 0
        self._pending_cam = None
        self._last_input = time.monotonic()
        self._wfs_silent_since = None   # first WFS timeout while camera frames kept coming
        self.latency = LatencyHistogram()
        self.accumulate_time = LatencyHistogram()
        self._timing, self._timing_at = {}, -math.inf
        self.last_condition = self.last_estimate_rms = self.last_residual = None
        self.last_method = self.last_planet_flux = None
        self.dm_support = dm_support(config)
        self.counters = dict(frames=0, paired=0, unpaired=0, dropped=0, rejected=0, discarded=0,
                             updates=0, opened=0, solves=0)
        self.last_frame = 0
        self.solve_ms = None
        self.restored = False
        self.state_file = state_path(state_dir_of(config), self.instance)
        if config.worker.restore_state:
            self._restore()

    # ------------------------------------------------------------------ building
    def _projection(self):
        from simulators.dm import DeformableMirror
        dm = DeformableMirror(self.config.dm, PupilGrid(self.config.optics.pupil_samples,
                                                        self.config.optics.pupil_diameter))
        return rtfa.ActuatorProjection(dm.influence_functions, self.model.pupil)

    def _new_accumulator(self) -> rtfa.Accumulator:
        planet = None
        if self.settings["model"] == "FA":
            planet = self.config.algorithm.planet
        return rtfa.Accumulator(self.model, self.basis, planet=planet,
                                form=self.config.algorithm.form,
                                max_frames=int(self.settings["tc"]))

    # ------------------------------------------------------------------ settings (control seam)
    def control_set(self, key: str, value) -> None:
        """Change a loop setting while running (gain/leak now; tc/model at the next batch)."""
        value = self.settable[key].parse(key, value)
        self.settings[key] = value
        if key == "gain":
            self.integrator.gain = value
        elif key == "leak":
            self.integrator.leak = value
        elif key in ("tc", "model"):
            self.integrator.batch_frames = int(self.settings["tc"])
            self._start_batch()      # the accumulator is rebuilt as the next batch starts
        self.log.notice(f"setting {key} = {value}")

    def control_loop(self, state: str) -> None:
        if state == "close":
            self.close_loop("requested")
        elif state == "open":
            self.open_loop("requested")
        else:
            raise ValueError(f"loop state must be 'open' or 'close', got {state!r}")

    def control_zero(self) -> None:
        """loop_zero: zero the integrator and the channel."""
        self.integrator.zero()
        self._write_channel(np.zeros(self.command_shape, np.float32))
        self.log.notice("integrator and channel zeroed")

    def control_save(self) -> None:
        self.save_state()

    def control_shutdown(self) -> None:
        self.request_stop()

    def control_status(self) -> dict:
        return {"state": self.state.name, **self.status()}

    # ------------------------------------------------------------------ loop state
    def close_loop(self, why: str) -> None:
        if self.loop_closed:
            return
        self.loop_closed = True
        self._first_residual = None
        self._start_batch()
        self.log.notice(f"loop CLOSED ({why})")
        self.set_state(State.OPERATING)

    def open_loop(self, why: str) -> None:
        if not self.loop_closed:
            return
        self.loop_closed = False
        self.counters["opened"] += 1
        self.accumulator.reset()
        self.log.warning(f"loop OPENED: {why}")
        if self.state == State.OPERATING:
            self.set_state(State.READY)

    def _start_batch(self) -> None:
        self.accumulator.reset()
        self._batch_dm = None

    def _accumulator_for_settings(self) -> None:
        """Rebuild the (empty) accumulator when T_c or the model changed since it was made."""
        a = self.accumulator
        if a.max_frames != int(self.settings["tc"]) or (
                (a.planet is None) != (self.settings["model"] == "RTFA")):
            self.accumulator = self._new_accumulator()

    # ------------------------------------------------------------------ connecting
    def connect(self) -> bool:
        s = self.config.streams
        try:
            if self.channel is None:
                self.channel = Stream.open(channel_name(self.config, self.config.worker.channel))
                self._check_channel()
                if self.restored and self.integrator.command is not None:
                    self._write_channel(self._channel_frame(self.integrator.command))
                    self.log.notice("restored integrator command re-applied to "
                                    f"{self.channel.name}")
            if self.combined is None:
                self.combined = Stream.open(s.dm)
            if self.wfs_reader is None:
                self.wfs_reader = self._input(s.wfs, self.model.pupil.shape, "WFS phase maps")
                self._wfs = np.empty(self.wfs_reader.shape, self.wfs_reader.dtype)
            if self.cam_reader is None:
                self.cam_reader = self._input(s.camera, self.model.camera_shape, "camera frames")
                self._cam = np.empty(self.cam_reader.shape, self.cam_reader.dtype)
        except FileNotFoundError as exc:
            self._log_waiting(str(exc))
            return False
        try:
            _, info = self.cam_reader.read(timeout=READ_WAIT_S, out=self._cam)
        except TimeoutError:
            # a WFS stream re-created since we opened it (stale files at a start): follow it, or
            # its new writer waits for a reader that never comes, and so does the camera
            self.wfs_reader.relink_if_recreated()
            self._log_waiting(f"no frame on {s.camera}")
            return False
        self._pending_cam = info
        self._last_input = time.monotonic()
        self._wfs_silent_since = None
        self._waiting_note = None
        return True

    def _log_waiting(self, why: str) -> None:
        if getattr(self, "_waiting_note", None) != why:
            self._waiting_note = why
            self.log.info(f"waiting for inputs: {why}")

    def _check_channel(self) -> None:
        if self.channel.shape != self.command_shape or self.channel.dtype != np.float32:
            raise ValueError(f"{self.channel.name} has shape {self.channel.shape} dtype "
                             f"{self.channel.dtype}; expected {self.command_shape} float32")

    @staticmethod
    def _input(name: str, shape, what: str):
        """A reader of input stream ``name``; ValueError when its frames are not ``shape``."""
        reader = Stream.open(name).reader()
        if tuple(reader.shape) != tuple(shape):
            reader.close()
            raise ValueError(f"{name}: {what} are {tuple(reader.shape)}, the model expects "
                             f"{tuple(shape)} ([optics] pupil_samples / camera_shape)")
        return reader

    def on_connected(self) -> None:
        if self._solver is not None:      # spawned from the normal-priority thread
            self._executor.submit(self._solver.start)
        self.log.notice("inputs connected")
        self.set_state(State.OPERATING if self.loop_closed else State.READY)

    def on_disconnected(self) -> None:
        self.open_loop("inputs stopped")

    # ------------------------------------------------------------------ the loop body
    def step(self) -> None:
        info = self._pending_cam
        self._pending_cam = None
        if info is None:
            try:
                _, info = self.cam_reader.read(timeout=READ_WAIT_S, out=self._cam)
            except TimeoutError:
                if self._solve is not None:
                    # a paced bench (sim_wfs.max_lead) waits for this solve: the input timeout
                    # counts from its end
                    self._last_input = time.monotonic()
                idle = time.monotonic() - self._last_input
                self._poll_solve()
                self._report_progress()
                if idle > self.config.worker.input_timeout_s:
                    raise Disconnected(f"no camera frame for {idle:.1f} s") from None
                return
        now_ns = time.clock_gettime_ns(time.CLOCK_REALTIME)
        self._last_input = time.monotonic()
        self.counters["frames"] += 1
        if info.writetime_ns:
            self.latency.add((now_ns - info.writetime_ns) * 1e-9)
        self.counters["dropped"] += info.lost
        if info.relinked:
            self._wfs_cnt = 0
        n = info.cnt0
        if not self._pair(n):
            self.counters["unpaired"] += 1
            return
        self.counters["paired"] += 1
        self.last_frame = n
        self._check_trip()
        close_at = self.config.worker.close_loop_at_frame
        if close_at >= 0 and not self._auto_close_done:
            if self.counters["paired"] == 1 and n > close_at + 1:
                self._auto_close_done = True     # started late (a restart): stay open
                self.log.notice(f"first frame {n} is past worker.close_loop_at_frame = "
                                f"{close_at}: the loop stays open")
            elif n >= close_at:
                self._auto_close_done = True
                self.close_loop(f"worker.close_loop_at_frame = {close_at}")
        if self.loop_closed:
            self._take(n)
        self._poll_solve()
        self._report_progress()

    def _report_progress(self) -> None:
        """Publish the last frame taken in (keyword RTFAFRM on our channel), except while a
        solve runs: a paced simulated bench (``sim_wfs.max_lead``) then waits for the solve."""
        if self._solve is None and self.last_frame:
            self.channel.keywords[PROGRESS_KEYWORD] = self.last_frame

    def _pair(self, n: int) -> bool:
        """Bring the WFS reader to frame ``n``; True when self._wfs holds WFS frame n."""
        while self._wfs_cnt < n:
            if self._wfs_cnt:
                self.counters["unpaired"] += 1   # a WFS frame no camera frame came for
            try:
                _, winfo = self.wfs_reader.read(timeout=READ_WAIT_S, out=self._wfs)
            except TimeoutError:
                self._wfs_cnt = 0
                now = time.monotonic()
                if self._wfs_silent_since is None:
                    self._wfs_silent_since = now
                elif now - self._wfs_silent_since > self.config.worker.input_timeout_s:
                    raise Disconnected(f"no WFS frame for {now - self._wfs_silent_since:.1f} s "
                                       "while camera frames come") from None
                return False
            self._wfs_silent_since = None
            self.counters["dropped"] += winfo.lost
            self._wfs_cnt = winfo.cnt0
        if self._wfs_cnt - n > self.config.worker.pair_window:
            self._wfs_cnt = 0    # the WFS was restarted: its numbering starts again
        if self._wfs_cnt != n:
            return False
        self._wfs_cnt = 0
        return True

    def _check_trip(self) -> None:
        self._follow_combined()
        try:
            trips = self.combined.keywords["TRIPCNT"]
        except KeyError:
            return
        if self._trips_seen is not None and trips != self._trips_seen:
            self.open_loop(f"the dm-sink reports sustained saturation (TRIPCNT {trips})")
        self._trips_seen = trips

    def _follow_combined(self) -> None:
        """Every ``DM_CHECK_S``, follow a combined DM stream that its combiner re-created (a
        restart): the loop opens (the DM may have been reset), trips count from the new stream
        and a pending wait for the DM is dropped."""
        now = time.monotonic()
        if now < self._next_dm_check:
            return
        self._next_dm_check = now + DM_CHECK_S
        try:
            new = follow(self.combined)
        except (FileNotFoundError, StreamFormatError):
            return                  # down, or being re-created: looked at again next time
        if new is self.combined:
            return
        self.combined = new
        self._trips_seen = None
        self._await_channel_cnt = self._await_dm_cnt = 0
        self._combined_at_write = None
        self.open_loop(f"{new.name} was re-created (the DM combiner restarted)")
        self._start_batch()

    def _camera_dm(self):
        """(DMCNT, DMFRAME) stamped by the camera, read consistently; None without them."""
        kw = self.cam_reader.stream.keywords
        try:
            for _ in range(100):
                before = kw["DMCNT"]
                first = kw["DMFRAME"]
                if kw["DMCNT"] == before:
                    return before, first
        except KeyError:
            return None
        return None

    def _take(self, n: int) -> None:
        """Feed frame ``n`` to the batch, or skip it while a solve or a DM update is pending."""
        if self._solve is not None or not self._dm_settled(n):
            self.counters["discarded"] += 1
            return
        stamp = self._camera_dm()
        if stamp is not None:
            if self._batch_dm is None:
                self._batch_dm = stamp[0]
            elif stamp[0] != self._batch_dm and stamp[1] <= n:
                self.log.info(f"the DM changed during the batch (combined cnt0 {stamp[0]}); "
                              "restarting the batch")
                self._start_batch()
                self._batch_dm = stamp[0]
        if self.accumulator.frames == 0:
            self._accumulator_for_settings()
        started = time.perf_counter()
        taken = self.accumulator.add(self._wfs, self._cam)
        self.accumulate_time.add(time.perf_counter() - started)
        if not taken:
            self.counters["rejected"] += 1
            self.log.warning(f"frame {n} rejected: non-finite WFS or camera values")
            return
        if self.accumulator.frames >= self.settings["tc"]:
            snapshot = self.accumulator.snapshot()
            self._solve_settings = (snapshot.frames, self.settings["method"],
                                    self.accumulator.planet)
            self.accumulator.reset()
            self._solve_started = time.monotonic()
            solve = snapshot.solve if self._solver is None else partial(self._solver.solve,
                                                                        snapshot)
            self._solve = self._solve_pool.submit(solve, self.settings["method"])

    def _dm_settled(self, n: int) -> bool:
        """True once the camera's frame ``n`` was made with our last command."""
        if self._await_channel_cnt:
            if not self._combined_holds_our_write():
                return False
            self._await_channel_cnt = 0
            self._await_dm_cnt = self.combined.cnt0
            self._settle_left = self.config.worker.settle_frames
        if self._await_dm_cnt:
            stamp = self._camera_dm()
            if stamp is None:
                if self._settle_left > 0:
                    self._settle_left -= 1
                    return False
            elif not (stamp[0] >= self._await_dm_cnt and stamp[1] <= n):
                return False
            self._await_dm_cnt = 0
            self._start_batch()
        return True

    def _combined_holds_our_write(self) -> bool:
        """True once the combined DM was made with our last channel write: its keyword C<nn>
        (the channel cnt0 a combination used) has reached it, or, for a combiner that writes no
        such keyword (CACAO DMcomb, MagAO-X dmcomb), the combined stream was written since."""
        try:
            return self.combined.keywords[f"C{self.config.worker.channel:02d}"] >= \
                self._await_channel_cnt
        except KeyError:
            pass
        if self._combined_at_write is None:     # written before the combined stream was open
            self._combined_at_write = self.combined.cnt0
            return False
        return self.combined.cnt0 > self._combined_at_write

    def _poll_solve(self) -> None:
        if self._solve is None or not self._solve.done():
            return
        future, self._solve = self._solve, None
        self.counters["solves"] += 1
        self.solve_ms = (time.monotonic() - self._solve_started) * 1e3
        try:
            result = future.result()
        except Exception as exc:  # noqa: BLE001 - a failed solve opens the loop, never crashes
            self.open_loop(f"solve failed: {type(exc).__name__}: {exc}")
            return
        if self.loop_closed:
            self._apply(result)

    def _apply(self, result) -> None:
        w = self.config.worker
        pupil = self.model.pupil > 0
        estimate_rms = float(np.sqrt(np.mean(result.phase[pupil] ** 2)))
        if not np.isfinite(estimate_rms) or (w.estimate_rms_limit and
                                             estimate_rms > w.estimate_rms_limit):
            self.open_loop(f"estimate diverged: rms {estimate_rms:.3g} rad > "
                           f"worker.estimate_rms_limit {w.estimate_rms_limit}")
            return
        if result.underdetermined:
            pass  # fewer frames than unknowns: the fit is exact and its residual means nothing
        elif self._first_residual is None or self._first_residual[0] != self._solve_settings:
            # residuals compare only between solves of one T_c, method and model
            self._first_residual = (self._solve_settings, result.residual_rms)
        elif w.residual_growth_limit and result.residual_rms > (
                w.residual_growth_limit * max(self._first_residual[1], w.residual_floor)):
            self.open_loop(f"estimate diverged: residual rms {result.residual_rms:.3g} > "
                           f"{w.residual_growth_limit} x max(the first batch's "
                           f"{self._first_residual[1]:.3g}, worker.residual_floor "
                           f"{w.residual_floor:g}) ph/px")
            return
        try:
            command = self.integrator.update(result)
        except ValueError as exc:
            self.open_loop(f"integrator refused the estimate: {exc}")
            return
        self.last_estimate = result.phase
        self.last_coefficients = result.coefficients
        self.last_estimate_rms = estimate_rms
        self.last_residual = result.residual_rms
        self.last_condition = result.condition_number
        self.last_method = result.method
        self.last_planet_flux = result.planet_flux
        self.counters["updates"] += 1
        self._write_channel(self._channel_frame(command))
        if self._save is None or self._save.done():
            self._save = self._executor.submit(self.save_state)
        self.log.info(f"update {self.counters['updates']}: estimate rms {estimate_rms:.3g} rad, "
                      f"residual {result.residual_rms:.3g} ph/px, cond "
                      f"{result.condition_number:.3g}")

    def _channel_frame(self, command: np.ndarray) -> np.ndarray:
        frame = np.asarray(command, np.float32).reshape(self.command_shape)
        if not np.isfinite(frame).all():
            raise ValueError("refusing to write a non-finite DM command")
        return frame

    def _write_channel(self, frame: np.ndarray) -> None:
        """Write our channel (following a re-created one); then wait for the DM to show it."""
        try:
            channel = follow(self.channel)
            if channel is not self.channel:
                self.channel = channel
                self._check_channel()
        except FileNotFoundError:
            self.log.error(f"{self.channel.path} is gone; command not written")
            return
        self._combined_at_write = None if self.combined is None else self.combined.cnt0
        self._await_channel_cnt = self.channel.write(frame)

    # ------------------------------------------------------------------ state
    def save_state(self) -> None:
        command = self.integrator.command
        arrays = {"estimate": np.asarray(self.last_estimate),
                  "coefficients": np.asarray(self.last_coefficients)}
        if command is not None:
            arrays["command"] = command
        save_state(self.state_file, arrays, {"loop": self.settings, "configured": self._configured,
                                             "updates": self.integrator.updates})

    def _restore(self) -> None:
        """Restore the saved integrator command, estimate and live settings.

        A live setting changed at run time (``rtfa ctl set``) comes back only while the
        deployment still sets the value it was changed from: an edited file or a ``--set`` wins
        (defaults < file < command line). A saved command of another shape or with non-finite
        values is dropped with a warning; a kept one is clipped to ``dm.stroke_limit``. An
        unreadable state file is a warning: the worker starts afresh."""
        try:
            saved = load_state(self.state_file)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            self.log.warning(f"state file {self.state_file} unreadable, not restored: {exc}")
            return
        if saved is None:
            return
        arrays, meta = saved
        configured = meta.get("configured", {})
        for key, value in meta.get("loop", {}).items():
            if key not in self.settable or value == self.settings[key]:
                continue
            if configured.get(key) != self._configured[key]:
                self.log.notice(f"saved setting {key} = {value!r} not restored: the deployment "
                                f"sets {self.settings[key]!r}")
                continue
            try:
                self.settings[key] = self.settable[key].parse(key, value)
            except ValueError as exc:
                self.log.warning(f"saved setting not restored: {exc}")
        self.integrator.gain = self.settings["gain"]
        self.integrator.leak = self.settings["leak"]
        self.integrator.batch_frames = self.settings["tc"]
        self.accumulator = self._new_accumulator()
        command = arrays.get("command")
        expected = (self.command_shape if self.projection is None
                    else (self.projection.n_actuators,))
        if command is not None and command.shape != expected:
            self.log.warning(f"saved DM command of shape {command.shape} not restored: this DM "
                             f"takes {expected}")
            command = None
        if command is not None:
            try:
                self.integrator.seed(command)
            except ValueError as exc:
                self.log.warning(f"saved DM command not restored: {exc}")
                command = None
        if arrays.get("estimate", np.empty(0)).shape == self.last_estimate.shape:
            self.last_estimate = arrays["estimate"]
            self.last_coefficients = arrays["coefficients"]
        self.restored = True
        self.log.notice(f"restored state from {self.state_file}: settings {self.settings}, "
                        f"command {'present' if command is not None else 'absent'}")

    def status(self) -> dict:
        return {**self.counters, "loop_state": self.loop_state,
                "frame": self.last_frame, "restored": self.restored,
                "accumulated": self.accumulator.frames, "solve_ms": self.solve_ms, **self.settings,
                "solver_cpu_s": None if self._solver is None else self._solver.cpu_s,
                "latency_p50_us": self.latency.percentile_us(50),
                "latency_p99_us": self.latency.percentile_us(99),
                "estimate_coefficients": [float(c) for c in self.last_coefficients]}

    @property
    def loop_state(self) -> str:
        """``closed`` or ``open``: the observatories' ``loop_state``."""
        return "closed" if self.loop_closed else "open"

    def telemetry_messages(self) -> dict[str, dict]:
        """state: loop state and live settings; estimate: the last applied estimate
        (coefficients and phi_rms in rad, residual_rms in photons/px/frame, condition number,
        method, model, planet_flux: the FA model's planet/star contrast u^2, else None);
        timing: per-frame accumulate time and camera-write → worker-read latency p50/p99 in µs
        over the last second, last solve in ms; counters (``lost``: frames a reader lost from
        its ring); dm: this worker's channel (see :func:`dm_stats`)."""
        now = time.monotonic()
        if now - self._timing_at >= TIMING_WINDOW_S:
            self._timing_at = now
            latency = self.latency.window_percentiles_us()
            accumulate = self.accumulate_time.window_percentiles_us()
            self._timing = {"accumulate_p50_us": accumulate[0], "accumulate_p99_us": accumulate[1],
                            "latency_p50_us": latency[0], "latency_p99_us": latency[1],
                            "solve_ms": self.solve_ms, "window_s": TIMING_WINDOW_S}
        c = self.counters
        command = self.integrator.command
        if command is None:
            command = np.zeros(self.command_shape)
        return {
            "state": {"loop_state": self.loop_state, **self.settings},
            "estimate": {"updates": c["updates"], "coefficients": self.last_coefficients,
                         "phi_rms": self.last_estimate_rms, "residual_rms": self.last_residual,
                         "condition": self.last_condition, "method": self.last_method,
                         "model": self.settings["model"], "planet_flux": self.last_planet_flux},
            "timing": self._timing,
            "counters": {"frames": c["frames"], "paired": c["paired"], "unpaired": c["unpaired"],
                         "lost": c["dropped"], "rejected": c["rejected"],
                         "discarded": c["discarded"], "updates": c["updates"],
                         "solves": c["solves"], "opened": c["opened"],
                         "accumulated": self.accumulator.frames, "frame": self.last_frame},
            "dm": {"channel": self.config.worker.channel,
                   **dm_stats(np.reshape(command, self.command_shape), self.dm_support,
                              self.config.dm.stroke_limit)},
        }

    def shutdown(self) -> None:
        self._solve_pool.shutdown(wait=True, cancel_futures=True)
        self._executor.shutdown(wait=True, cancel_futures=True)
        if self._solver is not None:
            self._solver.close()
        if self.channel is not None:
            if self.config.worker.exit_policy == "zero":   # the saved command is the DM's: zero
                self.integrator.reset()
                self.channel.write(np.zeros(self.command_shape, np.float32))
                self.log.notice(f"exit policy zero: {self.channel.name} zeroed")
            self.save_state()
            self.log.notice(f"state saved to {self.state_file}")
        for r in (self.cam_reader, self.wfs_reader):
            if r is not None:
                r.close()


if __name__ == "__main__":
    from .base import service_main
    raise SystemExit(service_main(Worker))
