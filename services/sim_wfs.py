"""sim-wfs: the simulated wavefront sensor and the bench's frame clock.

Owns the atmosphere, the AO residual and the WFS model (``simulators.WavefrontSource``). Each
frame it writes the measured phi_r to ``streams.wfs`` and the bench's true phi_r to
``streams.truth`` (both (N, N) float32 rad), with the same cnt0 = bench frame number + 1
(ImageStreamIO counters start at 1) and the same acquisition time (wall clock).

The clock runs at ``sim_wfs.rate_hz`` (0 = free-running). It starts once both streams have a
reader attached (the camera and the worker are armed), so no early frame goes unseen. With
``sim_wfs.max_lead > 0`` the simulated bench waits, like a triggered camera, until the worker
(keyword ``RTFAFRM`` on its DM channel) is at most that many frames behind; a worker that makes no
progress for ``PACE_STALL_S`` is no longer waited for. ``sim_wfs.frames > 0`` stops the clock
after that many frames.
"""
from __future__ import annotations

import time

import numpy as np

from simulators.bench import WavefrontSource
from streams import Stream
from streams.stream import holds_stream

from .base import Service, State
from .config import PROGRESS_KEYWORD, bench_config, channel_name

PACE_STALL_S = 2.0
IDLE_S = 0.05


class SimWFS(Service):
    """Writes the measured and true AO-residual phase streams at the frame clock."""

    name = "sim-wfs"
    section = "sim_wfs"

    def __init__(self, config, instance=None):
        super().__init__(config, instance)
        self.source = WavefrontSource(bench_config(config))
        if self.source.calibration is not None:
            self.log.info(f"AO control radius {self.source.calibration.control_radius:.2f} "
                          f"cycles/D for Strehl {config.ao.target_strehl}")
        n = config.optics.pupil_samples
        self._measured = np.empty((n, n), np.float32)
        self._true = np.empty((n, n), np.float32)
        self.wfs = self.truth = self.pace = None
        self.frames = 0
        self.late = 0
        self.paced_waits = 0
        self.started_ns = self.last_ns = 0
        self._clock_start = None
        self._progress = (0, time.monotonic())
        self._pace_stalled = False

    def connect(self) -> bool:
        s = self.config.streams
        shape = self._true.shape
        self.wfs = Stream.create(s.wfs, shape, "float32", ring=s.ring)
        self.truth = Stream.create(s.truth, shape, "float32", ring=s.ring)
        self.log.notice(f"created {s.wfs} and {s.truth} {shape}; clock "
                        f"{self.config.sim_wfs.rate_hz or 'free-running'} Hz, waiting for readers")
        return True

    def _armed(self) -> bool:
        """True when both streams have a live reader (a process that maps the stream: a PID
        reused by another process after a reader died does not start the clock)."""
        return all(any(p > 0 and holds_stream(p, s) for p in s.reader_pids()) for s in (self.wfs, self.truth))

    def step(self) -> None:
        cfg = self.config.sim_wfs
        if self._clock_start is None:
            if not self._armed():
                time.sleep(IDLE_S)
                return
            self._clock_start = time.monotonic()
            self._progress = (0, self._clock_start)
            self.log.notice("readers attached: clock started")
            self.set_state(State.OPERATING)
        if cfg.frames and self.frames >= cfg.frames:
            if self.state == State.OPERATING:
                self.log.notice(f"{self.frames} frames written: clock stopped")
                self.set_state(State.READY)
            time.sleep(IDLE_S)
            return
        if cfg.max_lead and not self._wait_for_worker(cfg.max_lead):
            if cfg.rate_hz:   # paced: the clock restarts from now
                self._clock_start = time.monotonic() - self.frames / cfg.rate_hz
            return
        if cfg.rate_hz:
            due = self._clock_start + self.frames / cfg.rate_hz
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -1.0 / cfg.rate_hz:
                self.late += 1    # a missed tick: the clock re-anchors instead of bursting
                self._clock_start -= wait
        atime_ns = time.clock_gettime_ns(time.CLOCK_REALTIME)
        number, _, true_phase, measured = self.source.step()
        np.copyto(self._measured, measured, casting="same_kind")
        np.copyto(self._true, true_phase, casting="same_kind")
        atime = divmod(atime_ns, 1_000_000_000)
        self.wfs.write(self._measured, atime=atime, cnt0=number + 1)
        self.truth.write(self._true, atime=atime, cnt0=number + 1)
        self.frames += 1
        self.started_ns = self.started_ns or atime_ns
        self.last_ns = atime_ns

    def _wait_for_worker(self, max_lead: int) -> bool:
        """True when the worker is close enough behind (or stalled); False to come back later."""
        if self.pace is None:
            try:
                self.pace = Stream.open(channel_name(self.config, self.config.worker.channel))
            except FileNotFoundError:
                return True
        try:
            progress = self.pace.keywords[PROGRESS_KEYWORD]
        except KeyError:
            progress = 0
        now = time.monotonic()
        if progress != self._progress[0]:
            self._progress = (progress, now)
            if self._pace_stalled:
                self._pace_stalled = False
                self.log.notice("worker progressing again: pacing on")
        if self.frames + 1 - progress <= max_lead:
            return True
        if now - self._progress[1] > PACE_STALL_S:
            if not self._pace_stalled:
                self._pace_stalled = True
                self.log.warning(f"worker stalled at frame {progress}: pacing off")
            return True
        self.paced_waits += 1
        time.sleep(0.0002)
        return False

    def status(self) -> dict:
        elapsed = (self.last_ns - self.started_ns) * 1e-9
        return {"frames": self.frames, "late": self.late, "paced_waits": self.paced_waits,
                "rate_hz": (self.frames - 1) / elapsed if elapsed > 0 else None,
                "clock_started": self._clock_start is not None}

    def telemetry_messages(self) -> dict[str, dict]:
        """counters (frames written, late ticks, paced waits); timing: the measured frame rate
        over the run and the configured one, Hz."""
        status = self.status()
        return {"counters": {k: status[k] for k in ("frames", "late", "paced_waits")},
                "timing": {"rate_hz": status["rate_hz"],
                           "target_rate_hz": self.config.sim_wfs.rate_hz,
                           "clock_started": status["clock_started"]}}

    def shutdown(self) -> None:
        for s in (self.wfs, self.truth, self.pace):
            if s is not None:
                s.close()


if __name__ == "__main__":
    from .base import service_main
    raise SystemExit(service_main(SimWFS))
