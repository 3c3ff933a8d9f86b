"""A spatial-frequency AO residual: the loop removes |f| < f_c of the turbulence it saw ``lag`` frames ago.

``phi_res(t) = phi_atm(t) - Pi_fc[phi_atm(t - L)]`` with ``Pi_fc`` a low-pass that keeps spatial
frequencies |f| < f_c cycles/D (rolling off over +-1 cycle/D around f_c, see ``control_mask``). The
filter runs on the atmosphere's screen patch, ``margin`` samples wider than the pupil on every
side, so the FFT's periodic wrap (the jump between opposite edges of the patch) stays outside the
pupil: with the default 32-sample margin the residual in the pupil is within ~2.5% rms of that of
a 512-sample patch.

With no lag the residual holds no power inside f_c: no AO speckles, hence no probe, in the dark
hole |rho| < f_c lambda/D. A lag of L frames leaves ``phi(t) - phi(t - L)`` of the corrected band,
the wind's displacement error, which grows with the layer speeds and with f_c and is the probe
field inside the control radius.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pyfftw

from rtfa.optics import PupilGrid, strehl_from_pupil
from simulators.atmosphere import Atmosphere
from simulators.config import AOConfig, AtmosphereConfig


def _frequency_radius(patch_size: int, pupil_samples: int) -> np.ndarray:
    """|f| in cycles/D on an rfft2 grid of a patch sampled like the pupil."""
    fy = np.fft.fftfreq(patch_size) * pupil_samples
    fx = np.fft.rfftfreq(patch_size) * pupil_samples
    return np.hypot(fy[:, None], fx[None, :])


TAPER_WIDTH = 2.0
"""Width in cycles/D of the AO's roll-off around the control radius (see ``control_mask``)."""


def control_mask(radius: np.ndarray, control_radius: float) -> np.ndarray:
    """Transmission of the AO's corrected band at spatial frequencies ``radius`` (cycles/D).

    1 for |f| < f_c - 1, 0 for |f| > f_c + 1, a sin^2 roll-off between (0.5 at f_c). A hard edge
    would ring across the whole patch (the filter's kernel decays as r^-3/2) and let the patch's
    periodic wrap reach the pupil; the roll-off keeps the kernel within ~1 m.
    """
    ramp = np.clip((control_radius + TAPER_WIDTH / 2 - radius) / TAPER_WIDTH, 0.0, 1.0)
    return np.sin(np.pi / 2 * ramp) ** 2


@dataclass(frozen=True)
class Calibration:
    """A control radius (cycles/D) and the mean closed-loop Strehl it gave on the calibration run."""

    control_radius: float
    strehl: float


def calibrate_control_radius(target_strehl: float, atmosphere: AtmosphereConfig, grid: PupilGrid,
                             pupil: np.ndarray, wavelength: float, lag_frames: int = 1, margin: int = 32,
                             samples: int = 64, seed: int | np.random.SeedSequence = 0) -> Calibration:
    """The control radius f_c (cycles/D) whose closed loop gives a mean Strehl of ``target_strehl``.

    Simulates ``samples`` decorrelated pairs (phi(t - lag), phi(t)) of the actual turbulence on the
    actual grid and pupil, then bisects f_c on the mean of ``|<exp(i phi_res)>_P|^2``.

    Raises
    ------
    ValueError naming the target and the reachable range when no f_c on the grid reaches it.
    """
    return _calibrate(float(target_strehl), atmosphere, grid, np.asarray(pupil, dtype=np.float64).tobytes(),
                      float(wavelength), int(lag_frames), int(margin), int(samples),
                      seed if isinstance(seed, int) else tuple(int(v) for v in seed.generate_state(4)))


@lru_cache(maxsize=32)
def _calibrate(target, atmosphere, grid, pupil_bytes, wavelength, lag, margin, samples, seed) -> Calibration:
    pupil = np.frombuffer(pupil_bytes).reshape(grid.shape)
    atm = Atmosphere(atmosphere, grid, wavelength, margin, np.random.SeedSequence(seed))
    n, p = grid.n, atm.patch_size
    spacing = int(np.ceil(2 * grid.diameter / max(min(layer.speed for layer in atmosphere.layers), 1.0)
                          / atmosphere.time_step / 10))  # a fifth of a pupil crossing of the slowest layer
    old = np.empty((samples, p, p))
    now = np.empty((samples, n, n))
    for i in range(samples):
        atm.advance(spacing)
        atm.step()
        old[i] = atm.patch
        for _ in range(lag):
            atm.step()
        now[i] = atm.pupil_phase
    spectrum = np.fft.rfft2(old)
    radius = _frequency_radius(p, n)

    def mean_strehl(fc):
        correction = np.fft.irfft2(spectrum * control_mask(radius, fc), s=(p, p))[:, margin:margin + n, margin:margin + n]
        return float(np.mean(strehl_from_pupil(now - correction, pupil)))

    low, high = 0.0, float(radius.max()) + 1e-9
    s_low, s_high = mean_strehl(low), mean_strehl(high)
    if not s_low <= target <= s_high:
        raise ValueError(
            f"ao.target_strehl {target!r} is unreachable on this grid ({n} samples across the pupil, "
            f"lag {lag} frames): the mean Strehl runs from {s_low:.4f} (open loop) to {s_high:.4f} "
            f"(f_c = {high:.1f} cycles/D, everything the grid holds corrected)")
    for _ in range(24):  # f_c to within 3e-6 cycles/D
        mid = 0.5 * (low + high)
        if mean_strehl(mid) < target:
            low = mid
        else:
            high = mid
    fc = 0.5 * (low + high)
    return Calibration(fc, mean_strehl(fc))


class AOResidual:
    """The AO loop's residual phase, frame by frame.

    Parameters
    ----------
    config : lag, closing frame and patch margin (``config.control_radius`` is not read here).
    pupil_samples : N, samples across the pupil.
    control_radius : f_c in cycles/D; see ``calibrate_control_radius`` to set it from a Strehl.

    ``step(patch)`` takes the atmosphere's (N + 2 margin)^2 patch (rad) of the current frame and
    returns the (N, N) residual in rad, a buffer overwritten by the next step. Frames count from 0;
    the loop is closed on frames ``>= close_at_frame`` (never if that is negative) and then
    subtracts the correction computed ``lag_frames`` frames earlier (none before frame ``lag``).
    """

    def __init__(self, config: AOConfig, pupil_samples: int, control_radius: float):
        if not (np.isfinite(control_radius) and control_radius >= 0):
            raise ValueError(f"ao.control_radius must be >= 0 cycles/D, got {control_radius!r}")
        self.config, self.control_radius = config, float(control_radius)
        n, m = int(pupil_samples), config.patch_margin
        p = n + 2 * m
        self._crop = (slice(m, m + n), slice(m, m + n))
        self.patch_shape = (p, p)
        self._input = pyfftw.empty_aligned((p, p), dtype=np.float64)
        self._forward = pyfftw.builders.rfft2(self._input, threads=1, planner_effort="FFTW_ESTIMATE")
        self._spectrum = pyfftw.empty_aligned(self._forward.output_shape, dtype=np.complex128)
        self._backward = pyfftw.builders.irfft2(self._spectrum, s=(p, p), threads=1, planner_effort="FFTW_ESTIMATE")
        self._mask = control_mask(_frequency_radius(p, n), self.control_radius)
        self._corrections = np.zeros((config.lag_frames + 1, n, n))
        self._residual = np.empty((n, n))
        self.frame = -1
        """Number of the last frame stepped (-1 before the first)."""

    def is_closed(self, frame: int) -> bool:
        """Whether the loop is closed on ``frame``."""
        return 0 <= self.config.close_at_frame <= frame

    def step(self, patch: np.ndarray) -> np.ndarray:
        """Residual (N, N) rad of this frame's atmospheric ``patch`` (see class doc)."""
        if patch.shape != self.patch_shape:
            raise ValueError(f"AO input patch must have shape {self.patch_shape} (pupil plus ao.patch_margin "
                             f"on each side), got {patch.shape}")
        self.frame += 1
        lag = self.config.lag_frames
        self._input[...] = patch
        self._spectrum[...] = self._forward()
        self._spectrum *= self._mask
        self._corrections[self.frame % (lag + 1)] = self._backward()[self._crop]
        self._residual[...] = patch[self._crop]
        if self.is_closed(self.frame) and self.frame >= lag:
            self._residual -= self._corrections[(self.frame - lag) % (lag + 1)]
        return self._residual
