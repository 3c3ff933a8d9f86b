"""sim-camera: the simulated coronagraphic science camera.

Owns the NCPA, the planets and the detector (``simulators.ScienceCamera``). For each frame of
``streams.truth`` it reads the combined DM stream (``streams.dm``, through
``simulators.DeformableMirror.opd``) and writes the science frame to ``streams.camera`` under
the same cnt0 and acquisition time: float32 photons per pixel (uint16 counts for
``detector.model = "full"``).

Before the first frame made with a new combined-DM frame it sets the keywords ``DMFRAME`` (that
frame's number) then ``DMCNT`` (the combined-DM cnt0 in use): the worker learns exactly which
frames saw its command.
"""
from __future__ import annotations

import time

import numpy as np

from simulators.camera import ScienceCamera
from simulators.dm import DeformableMirror
from streams import Stream

from .base import Service, State, follow
from .config import bench_config

FOLLOW_CHECK_S = 1.0


class SimCamera(Service):
    """Images each true-phase frame through the NCPA, the DM and the coronagraph."""

    name = "sim-camera"
    section = "sim_camera"

    def __init__(self, config, instance=None):
        super().__init__(config, instance)
        self.camera = ScienceCamera(bench_config(config))
        self.dm = DeformableMirror(config.dm, self.camera.grid)
        self.dtype = np.uint16 if config.detector.model == "full" else np.float32
        n = config.optics.pupil_samples
        self._phase = np.empty((n, n), np.float32)
        self._command = np.zeros(self.dm.command_shape, np.float32)
        self._frame = np.empty(config.optics.camera_shape, self.dtype)
        self.dm_opd = np.zeros((n, n))
        self.truth = self.combined = self.science = None
        self.dm_cnt = 0
        self.frames = 0
        self.dropped = 0
        self.skipped = 0
        self._last_input = time.monotonic()
        self._next_follow = 0.0

    def connect(self) -> bool:
        s = self.config.streams
        try:
            if self.combined is None:
                self.combined = Stream.open(s.dm)
            if self.truth is None:
                self.truth = Stream.open(s.truth).reader()
        except FileNotFoundError as exc:
            self.log.info(f"waiting for inputs: {exc}")
            time.sleep(0.2)
            return False
        if self.science is None:
            self.science = Stream.create(s.camera, self._frame.shape, self.dtype, ring=s.ring)
            self.science.keywords["DMFRAME"] = 0
            self.science.keywords["DMCNT"] = 0
        self._last_input = time.monotonic()
        return True

    def on_connected(self) -> None:
        self.set_state(State.OPERATING)

    def step(self) -> None:
        try:
            _, info = self.truth.read(timeout=0.2, out=self._phase)
        except TimeoutError:
            idle = time.monotonic() - self._last_input
            if idle > self.config.sim_camera.input_timeout_s and self.state == State.OPERATING:
                self.log.warning(f"no true-phase frame for {idle:.1f} s")
                self.set_state(State.READY)
            return
        self._last_input = time.monotonic()
        if self.state != State.OPERATING:
            self.set_state(State.OPERATING)
        self.dropped += info.lost
        self._update_dm(info.cnt0)
        if self.science.cnt0 >= info.cnt0:
            self.skipped += 1   # another writer already wrote this number (e.g. an injection)
            return
        image = self.camera.image(self._phase, self.dm_opd)
        np.copyto(self._frame, image, casting="unsafe")
        self.science.write(self._frame, atime=divmod(info.atime_ns, 1_000_000_000),
                           cnt0=info.cnt0)
        self.frames += 1

    def _update_dm(self, number: int) -> None:
        now = time.monotonic()
        if now >= self._next_follow:
            self._next_follow = now + FOLLOW_CHECK_S
            try:
                self.combined = follow(self.combined)
            except FileNotFoundError:
                pass
        if self.combined.cnt0 == self.dm_cnt:
            return
        _, dinfo = self.combined.latest(self._command)
        try:
            self.dm_opd = self.dm.opd(self._command)
        except ValueError as exc:
            self.log.warning(f"DM frame {dinfo.cnt0} refused, keeping the last one: {exc}")
        self.dm_cnt = dinfo.cnt0
        kw = self.science.keywords
        kw["DMFRAME"] = number
        kw["DMCNT"] = dinfo.cnt0

    def status(self) -> dict:
        return {"frames": self.frames, "dropped": self.dropped, "skipped": self.skipped,
                "dm_cnt": self.dm_cnt}

    def shutdown(self) -> None:
        for s in (self.truth, self.combined, self.science):
            if s is not None:
                s.close()


if __name__ == "__main__":
    from .base import service_main
    raise SystemExit(service_main(SimCamera))
