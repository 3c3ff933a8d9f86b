"""Per-frame cost of ``Accumulator.add`` and of ``solve``, single-threaded BLAS.

Side by side it times the straightforward way of getting the same fields: one zero-padded full
FFT (4x padding) per field with the coronagraph applied in the pupil, then extraction of the
search-region pixels. Run: ``.venv/bin/python benchmarks/accumulate.py``.
"""

from __future__ import annotations

import time

import numpy as np
from threadpoolctl import threadpool_limits

import rtfa
from rtfa.optics import PerfectCoronagraph, PupilGrid, circular_aperture, zernike_basis

SEARCH_MODES = {4: range(43, 47), 5: range(42, 47), 14: range(37, 51), 21: range(30, 51)}


def make_model(n):
    grid = PupilGrid(n, 8.0)
    pupil = circular_aperture(grid)
    model = rtfa.InstrumentModel(pupil, 8.0, 1.6e-6, 2.0, (64, 64), (32.0, 32.0), (32, 39), 13, 2, 4.0e11)
    return grid, pupil, model


def best_time(fn, repeats, rounds=5, reset=None):
    """Best-of-rounds mean seconds per call; ``reset`` runs untimed before each round."""
    best = np.inf
    for _ in range(rounds):
        if reset is not None:
            reset()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def straightforward_fields(pupil, basis, coronagraph, phase, region, pad=4):
    """Reference implementation: one padded FFT per field (K + 1 of them), then extraction."""
    n = pupil.shape[0]
    size = pad * n
    carrier = pupil * np.exp(1j * phase)
    out = []
    for mode in (np.ones_like(phase), *basis):
        padded = np.zeros((size, size), complex)
        padded[:n, :n] = coronagraph.forward(carrier * mode)
        focal = np.fft.fftshift(np.fft.fft2(padded))
        # 2 px per lambda/D at 4x padding means every other FFT sample; pick the region's.
        out.append(focal[::2, ::2][region])
    return np.array(out)


def main():
    rng = np.random.default_rng(0)
    print("Accumulator.add per frame (single-threaded BLAS; shared machine: numbers are noisy)")
    print(f"{'N':>4} {'K':>3} {'form':>8} {'add ms':>8} {'kHz':>6} {'naive ms':>9} {'ratio':>6}")
    with threadpool_limits(1):
        for n in (64, 128):
            grid, pupil, model = make_model(n)
            coronagraph = PerfectCoronagraph(pupil, 2, grid)
            phase = 0.7 * rng.standard_normal((n, n))
            frame = rng.uniform(0, 1e6, (64, 64))
            for k, modes in SEARCH_MODES.items():
                basis = zernike_basis(grid, modes)
                for form in ("phase", "complex"):
                    acc = rtfa.Accumulator(model, basis, form=form, max_frames=200)
                    per_add = best_time(lambda: acc.add(phase, frame), 200, reset=acc.reset)
                    naive = best_time(lambda: straightforward_fields(pupil, basis, coronagraph, phase,
                                                                     model.region), 3, rounds=2)
                    print(f"{n:>4} {k:>3} {form:>8} {per_add * 1e3:8.3f} {1e-3 / per_add:6.1f} "
                          f"{naive * 1e3:9.2f} {naive / per_add:6.0f}")
        print("\nsolve at T_c = 150 frames, N = 64, 169 pixels")
        grid, pupil, model = make_model(64)
        for k in (4, 14):
            basis = zernike_basis(grid, SEARCH_MODES[k])
            for form in ("phase", "complex"):
                acc = rtfa.Accumulator(model, basis, form=form, max_frames=150)
                for _ in range(150):
                    acc.add(0.7 * rng.standard_normal((64, 64)), rng.uniform(0, 1e6, (64, 64)))
                for method in ("PL", "AL", "joint"):
                    seconds = best_time(lambda: acc.solve(method), 1, rounds=3)
                    print(f"K={k:>2} {form:>8} {method:>5}: {seconds * 1e3:7.1f} ms "
                          f"({acc.n_unknowns} unknowns)")


if __name__ == "__main__":
    main()
