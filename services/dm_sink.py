"""dm-sink: the DM combiner, like CACAO's DMcomb.

It creates the channels ``<dm>00..<dm>11`` and the combined stream ``<dm>`` (``dm00disp``), all
float32 OPD in metres of the DM command shape: (N, N) for the ideal DM (an OPD map on the pupil
grid), (n_actuators, n_actuators) for the actuator DM. When the sum of the channels' cnt0
changes it validates each changed channel, sums them, clips to ±``dm.stroke_limit`` and writes
the combined stream. A channel frame that is non-finite or that its writer left mid-write (the
write flag held), or a channel re-created with the wrong shape/type, is refused: its last good
frame is kept and the refusal logged (once per cause) and counted. An existing channel of
another shape or type at start is an error naming it: it is never replaced (it may be another
team's, or the flat).

Keywords on the combined stream (set after each write):
  ``C00``..``C11`` the channel cnt0 values this combination used (a writer waits on its own to
  know which combined frame holds its command); ``NSAT`` clipped actuators, ``SATFRAC`` their
  share; ``TRIPCNT`` bumps each time saturation above ``dm_sink.saturation_fraction`` lasted
  ``dm_sink.saturation_frames`` combinations: the worker opens its loop when it changes.

Control (``dm_sink.control``): ``loop open`` trips every loop (bumps ``TRIPCNT``); ``loop
close`` is refused (each controller closes its own loop); ``set saturation_fraction|
saturation_frames``; ``zero`` trips the loops then zeroes ``dm_sink.zero_channels`` (default the
worker's channel; never the flat, 00, or the fast AO loop, 03);
``save`` writes the channels and the combined shape to ``<state_dir>/<instance>.state.npz`` (a
snapshot: channels live in shared memory and survive a dm-sink restart, nothing is reloaded).
"""
from __future__ import annotations

import time

import numpy as np

from rtfa.optics import PupilGrid
from simulators.camera import bench_pupil
from simulators.dm import DeformableMirror
from streams import Stream, StreamError, StreamFormatError

from .base import Service, State, state_dir_of
from .config import DM_CHANNELS, DMSinkConfig, channel_name
from .control import Setting
from .state import save_state, state_path

INODE_CHECK_S = 1.0
COMBINED_KEYWORDS = 32
LATEST_TIMEOUT_S = 2e-4     # a channel's write flag held longer: a writer killed mid-frame


def dm_command_shape(config) -> tuple[int, int]:
    """Shape of a DM channel frame: (N, N) OPD map (ideal DM) or (n_act, n_act) (actuators)."""
    grid = PupilGrid(config.optics.pupil_samples, config.optics.pupil_diameter)
    return tuple(DeformableMirror(config.dm, grid).command_shape)


def dm_support(config) -> np.ndarray:
    """Boolean mask of the command elements that act on the beam: the pupil for the ideal DM
    (an OPD map on the pupil grid), every actuator for the actuator DM."""
    if config.dm.model == "ideal":
        return bench_pupil(config.optics)[1] > 0
    return np.ones(dm_command_shape(config), bool)


def dm_stats(frame: np.ndarray, support: np.ndarray, stroke_limit: float) -> dict:
    """The ``dm`` telemetry of a command frame (metres of OPD): ``rms_m`` over ``support``,
    ``max_stroke_m`` = max |frame|, ``saturated_fraction`` of elements at ±``stroke_limit``."""
    active, stroke = frame[support], np.abs(frame)
    return {"rms_m": float(np.sqrt(np.mean(np.square(active, dtype=np.float64)))),
            "max_stroke_m": float(np.max(stroke)),
            "saturated_fraction": float(np.mean(stroke >= frame.dtype.type(stroke_limit))),
            "stroke_limit_m": float(stroke_limit)}


class DMSink(Service):
    """Sums the DM channels into the combined stream, validating and clipping."""

    name = "dm-sink"
    section = "dm_sink"
    settable = {key: Setting.from_config(DMSinkConfig, key)
                for key in ("saturation_fraction", "saturation_frames")}

    def __init__(self, config, instance=None):
        super().__init__(config, instance)
        self.settings = {key: getattr(config.dm_sink, key) for key in self.settable}
        self.support = dm_support(config)
        self.shape = dm_command_shape(config)
        self.stroke = float(config.dm.stroke_limit)
        self.channels: list[Stream] = []
        self.combined: Stream | None = None
        self._good = np.zeros((DM_CHANNELS,) + self.shape, np.float32)
        self._used = np.zeros(DM_CHANNELS, np.int64)
        self._scratch = np.empty(self.shape, np.float32)
        self._total = np.zeros(self.shape, np.float32)
        self._last_sum = -1
        self._refusals: list[str | None] = [None] * DM_CHANNELS   # each channel's last cause
        self._next_inode_check = 0.0
        self.combinations = 0
        self.refused = 0
        self.saturated_run = 0
        self.trips = 0
        self.nsat = 0

    def connect(self) -> bool:
        self.channels = [self._open_or_create(channel_name(self.config, i))
                         for i in range(DM_CHANNELS)]
        total = self._gather()          # the sum first: dm00disp is never left zeroed
        self.combined = Stream.create(self.config.streams.dm, self.shape, "float32",
                                      ring=self.config.streams.ring,
                                      keywords=COMBINED_KEYWORDS)
        self.combined.keywords["TRIPCNT"] = 0
        self.log.notice(f"combining {DM_CHANNELS} channels of shape {self.shape} into "
                        f"{self.config.streams.dm}, stroke limit {self.stroke:.3g} m")
        self._publish(total)
        return True

    def _open_or_create(self, name: str) -> Stream:
        """An existing channel (its writer keeps its handle), or a new one. One of another shape
        or type is an error (ValueError naming both): never replaced, it may hold the flat or
        another team's offsets. An unreadable file (half made, corrupt) is replaced."""
        try:
            s = Stream.open(name)
        except FileNotFoundError:
            pass
        except StreamFormatError as exc:
            self.log.warning(f"{name}: unreadable ({exc}); re-created")
        else:
            if s.shape == self.shape and s.dtype == np.float32:
                return s
            s.close()
            raise ValueError(f"{name} exists with shape {s.shape} dtype {s.dtype}; this DM is "
                             f"{self.shape} float32 ([dm] config). Not replaced: remove it "
                             "(rtfa stream rm) if it is no longer used")
        return Stream.create(name, self.shape, "float32", ring=self.config.streams.ring)

    def step(self) -> None:
        now = time.monotonic()
        if now >= self._next_inode_check:
            self._next_inode_check = now + INODE_CHECK_S
            self._follow_recreated_channels()
        total = sum(s.cnt0 for s in self.channels)
        if total != self._last_sum:
            self._combine()
        elif self.config.dm_sink.poll_s:
            time.sleep(self.config.dm_sink.poll_s)

    def _follow_recreated_channels(self) -> None:
        for i, s in enumerate(self.channels):
            try:
                if not s.replaced():
                    continue
                new = Stream.open_path(s.path)
            except (FileNotFoundError, StreamFormatError):
                continue
            if new.shape != self.shape or new.dtype != np.float32:
                if self._refusals[i] != f"shape {new.inode}":   # once per file, not per check
                    self._refuse(i, f"re-created with shape {new.shape} dtype {new.dtype}, "
                                    f"expected {self.shape} float32", f"shape {new.inode}")
                new.close()
                continue
            s.close()
            self.channels[i] = new
            self._used[i] = -1          # its cnt0 restarts: combined whatever it is
            self._last_sum = -1

    def _refuse(self, index: int, why: str, cause: str) -> None:
        """Keep channel ``index``'s last good frame; count it, and log it once per ``cause``."""
        self.refused += 1
        if self._refusals[index] != cause:
            self._refusals[index] = cause
            self.log.warning(f"refused {channel_name(self.config, index)}: {why}; keeping its "
                             "last good frame")

    def _combine(self) -> None:
        self._publish(self._gather())

    def _gather(self) -> int:
        """Take each channel's new frame into its last good one (refusing non-finite frames and
        frames held mid-write); returns the sum of the channels' cnt0."""
        total_cnt = 0
        for i, s in enumerate(self.channels):
            cnt = s.cnt0
            total_cnt += cnt
            if cnt == self._used[i]:
                continue
            self._used[i] = cnt
            try:
                _, info = s.latest(self._scratch, timeout=LATEST_TIMEOUT_S)
            except StreamError:
                self._refuse(i, f"frame {cnt}: its writer holds the write flag (killed "
                                "mid-frame?)", f"stuck {s.inode}")
                continue
            self._used[i] = info.cnt0
            if not np.isfinite(self._scratch).all():
                self._refuse(i, f"frame {info.cnt0} holds non-finite values", "non-finite")
                continue
            self._good[i] = self._scratch
            self._refusals[i] = None
        return total_cnt

    def _publish(self, total_cnt: int) -> None:
        """Sum the good frames, clip, write the combined stream and its keywords."""
        np.sum(self._good, axis=0, out=self._total)
        saturated = np.abs(self._total) >= self.stroke
        np.clip(self._total, -self.stroke, self.stroke, out=self._total)
        self.nsat = int(saturated.sum())
        fraction = self.nsat / saturated.size
        self.combined.write(self._total)
        self._last_sum = total_cnt
        self.combinations += 1
        self._track_saturation(fraction)
        kw = self.combined.keywords
        kw["NSAT"] = self.nsat
        kw["SATFRAC"] = fraction
        for i in range(DM_CHANNELS):
            kw[f"C{i:02d}"] = int(self._used[i])

    def _track_saturation(self, fraction: float) -> None:
        if fraction > self.settings["saturation_fraction"]:
            self.saturated_run += 1
        else:
            self.saturated_run = 0
        if self.saturated_run >= self.settings["saturation_frames"]:
            self.saturated_run = 0
            self._trip(f"sustained saturation: {fraction:.1%} of actuators at the stroke limit "
                       f"for {self.settings['saturation_frames']} updates")

    def _trip(self, why: str) -> None:
        """Open every loop writing into this DM: bump ``TRIPCNT``."""
        self.trips += 1
        self.combined.keywords["TRIPCNT"] = self.trips
        self.log.warning(f"{why}; tripping the loops (TRIPCNT {self.trips})")

    # ------------------------------------------------------------------ control
    def control_status(self) -> dict:
        return {"state": self.state.name, **self.status(), **self.settings,
                **dm_stats(self._total, self.support, self.stroke)}

    def control_loop(self, state: str) -> None:
        if state != "open":
            raise ValueError("the dm-sink has no loop to close: close each controller's own "
                             "loop (rtfa ctl --service worker loop close)")
        self._require_connected()
        self._trip("loop open requested")

    def control_set(self, key: str, value) -> None:
        self.settings[key] = value
        self.log.notice(f"setting {key} = {value}")

    def control_zero(self) -> None:
        """Trip the loops, then zero the rtfa channels (``dm_sink.zero_channels``, default the
        worker's) and recombine. Never the flat (00) nor the fast AO loop (03): other
        controllers' channels are theirs to zero."""
        self._require_connected()
        self._trip("zero requested")
        zeros = np.zeros(self.shape, np.float32)
        channels = self.config.dm_sink.zero_channels or (self.config.worker.channel,)
        for i in channels:
            self.channels[i].write(zeros)
        self._combine()
        self.log.notice(f"channels {', '.join(f'{i:02d}' for i in channels)} zeroed")

    def control_save(self) -> None:
        self._require_connected()
        path = state_path(state_dir_of(self.config), self.instance)
        save_state(path, {"channels": self._good, "combined": self._total},
                   {"stroke_limit": self.stroke, "channels_cnt0": self._used.tolist()})
        self.log.notice(f"channels and combined DM saved to {path}")

    def control_shutdown(self) -> None:
        self.request_stop()

    def _require_connected(self) -> None:
        if self.combined is None:
            raise RuntimeError("the DM streams are not created yet")

    def telemetry_messages(self) -> dict[str, dict]:
        """state: the saturation settings; counters; dm: the combined shape (:func:`dm_stats`;
        ``saturated_actuators`` clipped by the last combination)."""
        return {"state": dict(self.settings),
                "counters": self.status(),
                "dm": {**dm_stats(self._total, self.support, self.stroke),
                       "saturated_actuators": self.nsat}}

    def on_connected(self) -> None:
        self.set_state(State.OPERATING)

    def status(self) -> dict:
        return {"combinations": self.combinations, "refused": self.refused,
                "saturated_actuators": self.nsat, "trips": self.trips}

    def shutdown(self) -> None:
        for s in self.channels:
            s.close()
        if self.combined is not None:
            self.combined.close()


if __name__ == "__main__":
    from .base import service_main
    raise SystemExit(service_main(DMSink))
