"""dm-sink: the DM combiner, like CACAO's DMcomb.

It creates the channels ``<dm>00..<dm>11`` and the combined stream ``<dm>`` (``dm00disp``), all
float32 OPD in metres of the DM command shape: (N, N) for the ideal DM (an OPD map on the pupil
grid), (n_actuators, n_actuators) for the actuator DM. When the sum of the channels' cnt0
changes it validates each changed channel, sums them, clips to ±``dm.stroke_limit`` and writes
the combined stream. A channel frame that is non-finite (or a channel re-created with the wrong
shape/type) is refused: its last good frame is kept and the refusal logged and counted.

Keywords on the combined stream (set after each write):
  ``C00``..``C11`` the channel cnt0 values this combination used (a writer waits on its own to
  know which combined frame holds its command); ``NSAT`` clipped actuators, ``SATFRAC`` their
  share; ``TRIPCNT`` bumps each time saturation above ``dm_sink.saturation_fraction`` lasted
  ``dm_sink.saturation_frames`` combinations: the worker opens its loop when it changes.
"""
from __future__ import annotations

import os
import time

import numpy as np

from rtfa.optics import PupilGrid
from simulators.dm import DeformableMirror
from streams import Stream, StreamFormatError

from .base import Service, State
from .config import DM_CHANNELS, channel_name

INODE_CHECK_S = 1.0
COMBINED_KEYWORDS = 32


def dm_command_shape(config) -> tuple[int, int]:
    """Shape of a DM channel frame: (N, N) OPD map (ideal DM) or (n_act, n_act) (actuators)."""
    grid = PupilGrid(config.optics.pupil_samples, config.optics.pupil_diameter)
    return tuple(DeformableMirror(config.dm, grid).command_shape)


class DMSink(Service):
    """Sums the DM channels into the combined stream, validating and clipping."""

    name = "dm-sink"

    def __init__(self, config, instance=None):
        super().__init__(config, instance)
        self.shape = dm_command_shape(config)
        self.stroke = float(config.dm.stroke_limit)
        self.channels: list[Stream] = []
        self.combined: Stream | None = None
        self._good = np.zeros((DM_CHANNELS,) + self.shape, np.float32)
        self._used = np.zeros(DM_CHANNELS, np.int64)
        self._scratch = np.empty(self.shape, np.float32)
        self._total = np.empty(self.shape, np.float32)
        self._last_sum = -1
        self._next_inode_check = 0.0
        self.combinations = 0
        self.refused = 0
        self.saturated_run = 0
        self.trips = 0
        self.nsat = 0

    def connect(self) -> bool:
        self.channels = [self._open_or_create(channel_name(self.config, i))
                         for i in range(DM_CHANNELS)]
        self.combined = Stream.create(self.config.streams.dm, self.shape, "float32",
                                      ring=self.config.streams.ring,
                                      keywords=COMBINED_KEYWORDS)
        self.combined.keywords["TRIPCNT"] = 0
        self.log.notice(f"combining {DM_CHANNELS} channels of shape {self.shape} into "
                        f"{self.config.streams.dm}, stroke limit {self.stroke:.3g} m")
        self._combine()
        return True

    def _open_or_create(self, name: str) -> Stream:
        """Keep an existing channel of the right shape (its writer keeps its handle)."""
        try:
            s = Stream.open(name)
            if s.shape == self.shape and s.dtype == np.float32:
                return s
            s.close()
        except (FileNotFoundError, StreamFormatError):
            pass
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
                if os.stat(s.path).st_ino == s.inode:
                    continue
                new = Stream.open_path(s.path)
            except (FileNotFoundError, StreamFormatError):
                continue
            if new.shape != self.shape or new.dtype != np.float32:
                self._refuse(i, f"re-created with shape {new.shape} dtype {new.dtype}, expected "
                                f"{self.shape} float32")
                new.close()
                continue
            s.close()
            self.channels[i] = new
            self._last_sum = -1

    def _refuse(self, index: int, why: str) -> None:
        self.refused += 1
        self.log.warning(f"refused {channel_name(self.config, index)}: {why}; keeping its last "
                         "good frame")

    def _combine(self) -> None:
        total_cnt = 0
        for i, s in enumerate(self.channels):
            cnt = s.cnt0
            total_cnt += cnt
            if cnt == self._used[i]:
                continue
            _, info = s.latest(self._scratch)
            self._used[i] = info.cnt0
            if not np.isfinite(self._scratch).all():
                self._refuse(i, f"frame {info.cnt0} holds non-finite values")
                continue
            self._good[i] = self._scratch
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
        if fraction > self.config.dm_sink.saturation_fraction:
            self.saturated_run += 1
        else:
            self.saturated_run = 0
        if self.saturated_run >= self.config.dm_sink.saturation_frames:
            self.trips += 1
            self.saturated_run = 0
            self.combined.keywords["TRIPCNT"] = self.trips
            self.log.warning(f"sustained saturation: {fraction:.1%} of actuators at the stroke "
                             f"limit for {self.config.dm_sink.saturation_frames} updates; "
                             "tripping the loops (TRIPCNT "
                             f"{self.trips})")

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
