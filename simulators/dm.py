"""The science-path deformable mirror (the RTFA loop's actuator). The WFS never sees it."""

from __future__ import annotations

import numpy as np

from rtfa.optics import PupilGrid
from simulators.config import DMConfig


class DeformableMirror:
    """Turns a DM command into an (N, N) OPD map in metres (``DMConfig`` states the models).

    Commands are checked (shape, finiteness) and clipped to +-``stroke_limit``; ``saturated`` counts
    the clipped entries of the last command. The actuator model's OPD is ``G.T @ command @ G`` with
    ``G`` (n_act, N) the separable Gaussian influence profile along one axis.
    """

    def __init__(self, config: DMConfig, grid: PupilGrid):
        self.config, self.grid = config, grid
        if config.model == "actuators":
            n = config.n_actuators
            pitch = grid.diameter / n
            centres = (np.arange(n) - (n - 1) / 2) * pitch
            self._profile = config.coupling ** (((grid.coords[None, :] - centres[:, None]) / pitch) ** 2)
            self.command_shape = (n, n)
        else:
            self._profile = None
            self.command_shape = grid.shape
        self.saturated = 0

    @property
    def influence_functions(self) -> np.ndarray:
        """(A, N, N) OPD in metres per metre of command of each actuator, row-major actuator order.

        For the 'ideal' model these are the N^2 single-sample maps (an identity)."""
        if self._profile is None:
            return np.eye(self.grid.n**2).reshape(-1, *self.grid.shape)
        g = self._profile
        return (g[:, None, :, None] * g[None, :, None, :]).reshape(-1, *self.grid.shape)

    def opd(self, command) -> np.ndarray:
        """(N, N) OPD in metres for a command of ``command_shape`` in metres (a new array)."""
        command = np.asarray(command, dtype=np.float64)
        if command.shape != self.command_shape:
            raise ValueError(f"DM command must have shape {self.command_shape} ({self.config.model} model), "
                             f"got {command.shape}")
        if not np.all(np.isfinite(command)):
            raise ValueError(f"DM command holds {int(np.sum(~np.isfinite(command)))} non-finite values; rejected")
        limit = self.config.stroke_limit
        self.saturated = int(np.count_nonzero(np.abs(command) > limit))
        command = np.clip(command, -limit, limit)
        if self._profile is None:
            return command
        return self._profile.T @ command @ self._profile
