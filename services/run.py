"""``rtfa run``: bring the bench up, run N frames with the loops closed as configured, show
progress, write the report, bring everything down.

Everything the job creates lives in a private temporary directory (streams unless the config
names a stream directory, PID/status files, saved state) removed at the end, also on Ctrl-C or
SIGTERM; the services are stopped in every case. That directory is on tmpfs (``/dev/shm``) when
there is one, as milk's ``/milk/shm``: streams on a disk file system are written back by the
kernel, and replacing a status file there costs ~0.2-1.5 ms in the services' frame loops.
"""
from __future__ import annotations

import os
import shutil
import signal
import sys
import tempfile
import time

from streams import Stream

from .base import read_status, run_dir_of, writable_tmpfs
from .config import PROGRESS_KEYWORD, channel_name, load
from .report import format_value, summarise, write_report
from .supervisor import Supervisor

STALL_TIMEOUT_S = 60.0
PROGRESS_PERIOD_S = 1.0


class Recorder:
    """Every combined-DM frame (lossless reader) with the worker's frame number at that time,
    and camera frames before the first update and at the end."""

    def __init__(self, config):
        self.config = config
        s = config.streams
        self.dm = Stream.open(s.dm).reader()
        self.camera = Stream.open(s.camera)
        self.progress = Stream.open(channel_name(config, config.worker.channel))
        command, _ = self.dm.latest()
        self.history = [(self.frame(), command)]
        self.camera_before = None
        self.camera_after = None
        self._before_at = max(config.ao.close_at_frame, 0) + 10

    def frame(self) -> int:
        try:
            return int(self.progress.keywords[PROGRESS_KEYWORD])
        except KeyError:
            return 0

    def poll(self) -> None:
        while True:
            try:
                command, _ = self.dm.read(timeout=0.0)
            except TimeoutError:
                break
            self.history.append((self.frame(), command))
        if self.camera_before is None and (self.frame() >= self._before_at
                                           or len(self.history) > 1):
            self.camera_before = (self.frame(), self.camera.latest()[0])

    def finish(self) -> None:
        self.poll()
        self.camera_after = (self.frame(), self.camera.latest()[0])
        if self.camera_before is None:
            self.camera_before = self.camera_after

    def close(self) -> None:
        for s in (self.dm, self.camera, self.progress):
            s.close()


def _private_overrides(config, root: str, frames: int) -> list[str]:
    shm = config.streams.dir or os.path.join(root, "shm")
    os.makedirs(shm, exist_ok=True)
    return [f'streams.dir="{shm}"', f'run.run_dir="{os.path.join(root, "run")}"',
            f'run.state_dir="{os.path.join(root, "state")}"', f"sim_wfs.frames={frames}",
            "run.log_settings=false"]  # the job's terminal shows progress, not 70 setting lines


def private_root() -> str:
    """A new private directory for one job: under /dev/shm (tmpfs) when writable, else $TMPDIR."""
    return tempfile.mkdtemp(prefix="rtfa-run-", dir=writable_tmpfs())


def _raise_interrupt(*_args):
    raise KeyboardInterrupt


def run_job(config_path, overrides, frames: int, out_dir: str, quiet: bool = False) -> int:
    """The main job; returns the exit code (0 done, 1 failed, 130 interrupted)."""
    if frames < 1:
        print(f"rtfa run: --frames must be >= 1, got {frames}", file=sys.stderr)
        return 2
    say = (lambda *a: None) if quiet else (lambda msg: print(msg, flush=True))
    root = private_root()
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    supervisor = recorder = None
    try:
        overrides = [*overrides, *_private_overrides(load(config_path, overrides), root, frames)]
        config = load(config_path, overrides)
        os.environ["MILK_SHM_DIR"] = config.streams.dir
        supervisor = Supervisor(config, "supervisor", config_path, overrides)
        say(f"rtfa run: starting {', '.join(config.supervisor.services)} "
            f"(streams in {config.streams.dir})")
        started = time.monotonic()
        supervisor.connect()
        recorder = Recorder(config)
        cpu_start = {n: read_status(run_dir_of(config), n) or {}
                     for n in config.supervisor.services}
        say(f"rtfa run: bench up in {time.monotonic() - started:.1f} s; running {frames} frames")
        clock = time.monotonic()
        _follow(supervisor, recorder, frames, say)
        elapsed = time.monotonic() - clock
        recorder.finish()
        supervisor.shutdown()
        statuses = {n: read_status(run_dir_of(config), n) or {} for n in config.supervisor.services}
        summary = summarise(config, recorder.history, statuses, elapsed, frames, cpu_start)
        write_report(out_dir, config, summary, recorder.history,
                     [recorder.camera_before, recorder.camera_after])
        say(f"rtfa run: {summary['frames']} frames at {summary['rate_hz'] or 0:.0f} Hz, "
            f"{summary['updates']} updates, dropped {summary['dropped_frames']}, unpaired "
            f"{summary['unpaired_frames']}; NCPA variance {summary['ncpa_variance_initial']:.3g} "
            f"-> {summary['ncpa_variance_final']:.3g} rad² ({format_value(summary['variance_reduction'])}x)"
            f"; report in {out_dir}/")
        return 0
    except KeyboardInterrupt:
        print("rtfa run: interrupted; stopping the services", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"rtfa run: {exc}", file=sys.stderr)
        return 1
    finally:
        if recorder is not None:
            recorder.close()
        if supervisor is not None:
            supervisor.shutdown()
        signal.signal(signal.SIGTERM, previous)
        shutil.rmtree(root, ignore_errors=True)


def _follow(supervisor: Supervisor, recorder: Recorder, frames: int, say) -> None:
    """Supervise until the worker has taken frame ``frames`` (cnt0 counts from 1)."""
    last_frame, last_change = 0, time.monotonic()
    next_print = time.monotonic()
    rates = []
    while True:
        supervisor.step()
        recorder.poll()
        frame = recorder.frame()
        now = time.monotonic()
        if frame != last_frame:
            rates.append((now, frame))
            last_frame, last_change = frame, now
        if frame >= frames:
            return
        if now - last_change > STALL_TIMEOUT_S:
            raise RuntimeError(f"the worker made no progress for {STALL_TIMEOUT_S:.0f} s "
                               f"(at frame {frame} of {frames})")
        if now >= next_print:
            next_print = now + PROGRESS_PERIOD_S
            recent = [r for r in rates if r[0] > now - 2.0]
            rate = ((recent[-1][1] - recent[0][1]) / (recent[-1][0] - recent[0][0])
                    if len(recent) > 1 and recent[-1][0] > recent[0][0] else 0.0)
            say(f"  frame {frame:6d}/{frames}  {rate:7.0f} frames/s  "
                f"DM updates {len(recorder.history) - 1:3d}")
