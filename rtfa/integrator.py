"""The RTFA loop integrator (paper Eq. 9) and the optional fit onto DM actuators.

Sign convention (``rtfa.optics.DM_SIGN = -1``): the DM's OPD enters the camera's wavefront with a
minus sign, phi_camera = phi_r + phi_ncpa - (2 pi / lambda) OPD_dm. Hence the update ADDS the
estimate, psi_DM,n = (1 - leak) psi_DM,n-1 + g phi_hat_u,n / k, and with g = 1 one update cancels
an aberration that lies in the search basis.
"""

from __future__ import annotations

import numpy as np

from rtfa.optics import DM_SIGN, opd_from_phase
from rtfa.solvers import EstimateResult


class ActuatorProjection:
    """Least-squares fit of an OPD map through DM influence functions.

    Parameters
    ----------
    influence_functions : (A, N, N) OPD in metres per unit actuator command.
    pupil : (N, N) pupil amplitude; the fit is weighted by it (only the pupil matters).
    regularisation : Tikhonov weight, relative to the mean diagonal of the normal matrix.

    ``fit(opd)`` returns the (A,) commands c minimising |P (sum_a c_a F_a - opd)|^2 + reg |c|^2;
    ``surface(c)`` returns the (N, N) OPD the commands make.
    """

    def __init__(self, influence_functions, pupil, regularisation: float = 1e-3):
        inf = np.asarray(influence_functions, dtype=np.float64)
        pupil = np.asarray(pupil, dtype=np.float64)
        if inf.ndim != 3 or inf.shape[1:] != pupil.shape:
            raise ValueError(f"influence_functions must have shape (A, {pupil.shape[0]}, {pupil.shape[1]}) "
                             f"to match the pupil, got {inf.shape}")
        if not np.all(np.isfinite(inf)):
            raise ValueError("influence_functions hold non-finite values")
        if not regularisation >= 0:
            raise ValueError(f"regularisation must be >= 0, got {regularisation!r}")
        flat = inf.reshape(len(inf), -1)
        weighted = flat * pupil.reshape(1, -1)
        normal = weighted @ weighted.T
        normal += regularisation * np.trace(normal) / len(inf) * np.eye(len(inf))
        self.influence_functions = inf
        self.pupil_shape = pupil.shape
        self._reconstructor = np.linalg.solve(normal, weighted * pupil.reshape(1, -1))  # (A, N^2)
        self._flat = flat

    @property
    def n_actuators(self) -> int:
        return len(self.influence_functions)

    def fit(self, opd: np.ndarray) -> np.ndarray:
        """Actuator commands (A,) best reproducing an (N, N) OPD map in metres."""
        opd = np.asarray(opd, dtype=np.float64)
        if opd.shape != self.pupil_shape:
            raise ValueError(f"opd must have shape {self.pupil_shape}, got {opd.shape}")
        return self._reconstructor @ opd.reshape(-1)

    def surface(self, command: np.ndarray) -> np.ndarray:
        """(N, N) OPD in metres made by actuator commands (A,)."""
        return (np.asarray(command, dtype=np.float64) @ self._flat).reshape(self.pupil_shape)


class Integrator:
    """Leaky integrator of NCPA estimates into a DM command (paper Eq. 9).

    Parameters
    ----------
    wavelength : science wavelength in metres (phase estimates are rad at this wavelength).
    gain : loop gain g (0 < g <= 2).
    leak : fraction of the previous command forgotten per update, in [0, 1).
    stroke_limit : clip of each command element, metres of OPD (or actuator units with a
        projection); None for no clip.
    step_limit : largest change of any command element in one update, same units (the DM's
        rate limit: a wrong estimate moves the mirror by at most this much per T_c); None for none.
    batch_frames : T_c, frames accumulated per update (see :meth:`batch_ready`).
    projection : optional :class:`ActuatorProjection`; the command is then actuator commands.

    The command is an OPD map in metres (N, N), or (A,) actuator commands with a projection.
    Non-finite estimates are refused (ValueError) and leave the command unchanged.
    """

    def __init__(self, wavelength: float, gain: float = 0.8, leak: float = 0.0, stroke_limit: float | None = None,
                 batch_frames: int = 150, projection: ActuatorProjection | None = None,
                 step_limit: float | None = None):
        if not wavelength > 0:
            raise ValueError(f"wavelength must be positive (metres), got {wavelength!r}")
        if int(batch_frames) != batch_frames or batch_frames < 1:
            raise ValueError(f"batch_frames must be a positive integer, got {batch_frames!r}")
        if stroke_limit is not None and not (np.isfinite(stroke_limit) and stroke_limit > 0):
            raise ValueError(f"stroke_limit must be a positive stroke (metres) or None, got {stroke_limit!r}")
        if step_limit is not None and not (np.isfinite(step_limit) and step_limit > 0):
            raise ValueError(f"step_limit must be a positive step (metres) or None, got {step_limit!r}")
        self.wavelength = float(wavelength)
        self.gain, self.leak = gain, leak
        self.stroke_limit = None if stroke_limit is None else float(stroke_limit)
        self.step_limit = None if step_limit is None else float(step_limit)
        self.batch_frames = int(batch_frames)
        self.projection = projection
        self.updates = 0
        self.clipped_fraction = 0.0
        """Fraction of command elements at the stroke limit after the last update."""
        self._command = None

    @property
    def gain(self) -> float:
        return self._gain

    @gain.setter
    def gain(self, value: float) -> None:
        if not (np.isfinite(value) and 0 <= value <= 2):
            raise ValueError(f"gain must be in [0, 2], got {value!r}")
        self._gain = float(value)

    @property
    def leak(self) -> float:
        return self._leak

    @leak.setter
    def leak(self, value: float) -> None:
        if not (np.isfinite(value) and 0 <= value < 1):
            raise ValueError(f"leak must be in [0, 1), got {value!r}")
        self._leak = float(value)

    @property
    def command(self) -> np.ndarray | None:
        """A copy of the current command (None before the first update)."""
        return None if self._command is None else self._command.copy()

    def seed(self, command) -> np.ndarray:
        """Start from ``command`` (e.g. restored after a restart; OPD in metres, or actuator
        commands with a projection), clipped to ``stroke_limit``; returns the command held.
        ValueError when it holds non-finite values (the command is then left unchanged)."""
        command = np.array(command, dtype=np.float64)
        if not np.all(np.isfinite(command)):
            raise ValueError("seed command holds non-finite values")
        if self.stroke_limit is not None:
            np.clip(command, -self.stroke_limit, self.stroke_limit, out=command)
        self._command = command
        return command.copy()

    def batch_ready(self, accumulator) -> bool:
        """True once ``accumulator`` holds T_c = batch_frames frames."""
        return accumulator.frames >= self.batch_frames

    def update(self, estimate, accumulator=None) -> np.ndarray:
        """Integrate one NCPA estimate; returns the new command (a copy).

        Parameters
        ----------
        estimate : an :class:`EstimateResult` or an (N, N) phase map, rad.
        accumulator : if given, it is reset after the update (its frames saw the old DM).
        """
        phase = estimate.phase if isinstance(estimate, EstimateResult) else np.asarray(estimate, dtype=np.float64)
        if phase.ndim != 2:
            raise ValueError(f"phase estimate must be an (N, N) map in rad, got shape {phase.shape}")
        if not np.all(np.isfinite(phase)):
            raise ValueError("phase estimate holds non-finite values; the DM command is left unchanged")
        # DM_SIGN = -1: the DM subtracts its OPD from the wavefront, so adding +phi/k cancels phi.
        step = -DM_SIGN * opd_from_phase(phase, self.wavelength)
        if self.projection is not None:
            step = self.projection.fit(step)
        if self._command is None:
            self._command = np.zeros_like(step)
        elif self._command.shape != step.shape:
            raise ValueError(f"estimate gives a command of shape {step.shape}, the integrator holds "
                             f"{self._command.shape}")
        new = (1.0 - self.leak) * self._command + self.gain * step
        if self.step_limit is not None:
            new = self._command + np.clip(new - self._command, -self.step_limit, self.step_limit)
        if self.stroke_limit is not None:
            clipped = np.abs(new) >= self.stroke_limit
            new = np.clip(new, -self.stroke_limit, self.stroke_limit)
            self.clipped_fraction = float(clipped.mean())
        if not np.all(np.isfinite(new)):
            raise ValueError("integrator produced a non-finite command; the DM command is left unchanged")
        self._command = new
        self.updates += 1
        if accumulator is not None:
            accumulator.reset()
        return new.copy()

    def reset(self) -> None:
        """Zero the command (``loop_zero``) and the update count."""
        if self._command is not None:
            self._command[...] = 0.0
        self.updates = 0
        self.clipped_fraction = 0.0

    zero = reset
