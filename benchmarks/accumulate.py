"""Per-frame cost of ``Accumulator.add`` and of ``solve``, single-threaded BLAS.

Side by side it times the straightforward way of getting the same fields: one zero-padded full
FFT (4x padding) per field with the coronagraph applied in the pupil, then extraction of the
search-region pixels, and checks that both give the same intensities. Single calls are
interleaved and the minimum and median reported: on a shared machine the minimum is the cost
of the code, the median what the load leaves of it. Run: ``.venv/bin/python benchmarks/accumulate.py``.
"""

from __future__ import annotations

import os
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


def interleaved(functions, calls):
    """(min, median) seconds per call of each function, single calls interleaved."""
    samples = np.empty((len(functions), calls))
    clock = time.perf_counter
    for j in range(calls):
        for i, function in enumerate(functions):
            start = clock()
            function()
            samples[i, j] = clock() - start
    return [(float(np.min(s)), float(np.median(s))) for s in samples]


def straightforward_fields(model, basis, coronagraph, phase, pad=4):
    """Reference implementation: one padded FFT per field (K + 1 of them), then extraction."""
    pupil = model.pupil
    n = pupil.shape[0]
    size = pad * n
    carrier = pupil * np.exp(1j * phase)
    # fftshift puts zero frequency at (size/2, size/2); at 4x padding there are 4 samples per
    # lambda/D, so every other one gives 2 px per lambda/D with the star at subsampled index n:
    # the search box is model.region shifted by n - star_pixel.
    rows, cols = (slice(box.start + n - int(star), box.stop + n - int(star))
                  for box, star in zip(model.region, model.star_pixel))
    out = []
    for mode in (np.ones_like(phase), *basis):
        padded = np.zeros((size, size), complex)
        padded[:n, :n] = coronagraph.forward(carrier * mode)
        focal = np.fft.fftshift(np.fft.fft2(padded))
        out.append(focal[::2, ::2][rows, cols].reshape(-1))
    return np.array(out)


def same_intensities(a, b) -> float:
    """1 - normalised correlation of two stacks of intensities (0: equal up to a constant)."""
    ia, ib = np.abs(a).ravel() ** 2, np.abs(b).ravel() ** 2
    return float(1 - ia @ ib / np.linalg.norm(ia) / np.linalg.norm(ib))


def bench_add(rng):
    print("Accumulator.add per frame; naive = one 4x-padded FFT per field; ratio of the minima")
    print(f"{'N':>4} {'K':>3} {'form':>8} {'add min':>8} {'median':>7} {'kHz':>5} {'naive min':>9} {'ratio':>6}"
          f" {'check':>8}")
    for n in (64, 128):
        grid, pupil, model = make_model(n)
        coronagraph = PerfectCoronagraph(pupil, 2, grid)
        phase = 0.7 * rng.standard_normal((n, n))
        frame = rng.uniform(0, 1e6, (64, 64))
        for k, modes in SEARCH_MODES.items():
            basis = zernike_basis(grid, modes)
            naive = straightforward_fields(model, basis, coronagraph, phase)
            (naive_min, _), = interleaved([lambda: straightforward_fields(model, basis, coronagraph, phase)], 10)
            for form in ("phase", "complex"):
                acc = rtfa.Accumulator(model, basis, form=form, max_frames=100)
                mismatch = same_intensities(acc.fields.compute(phase), naive)

                def add():
                    if acc.frames == acc.max_frames:
                        acc.reset()
                    acc.add(phase, frame)

                (add_min, add_med), = interleaved([add], 2000)
                print(f"{n:>4} {k:>3} {form:>8} {add_min * 1e3:8.3f} {add_med * 1e3:7.3f} {1e-3 / add_min:5.1f}"
                      f" {naive_min * 1e3:9.2f} {naive_min / add_min:6.0f} {mismatch:8.1e}")


def bench_solve(rng):
    print("\nsolve at T_c = 150 frames, N = 64, 169 pixels (ms; snapshot = the copy made in the add thread)")
    grid, pupil, model = make_model(64)
    phases, frames = 0.7 * rng.standard_normal((150, 64, 64)), rng.uniform(0, 1e6, (150, 64, 64))
    for k in (4, 14):
        basis = zernike_basis(grid, SEARCH_MODES[k])
        for form in ("phase", "complex"):
            acc = rtfa.Accumulator(model, basis, form=form, max_frames=150)
            for phase, frame in zip(phases, frames):
                acc.add(phase, frame)
            snap = acc.snapshot()
            calls = 7 if (k, form) != (14, "complex") else 2
            timings = interleaved([acc.snapshot] + [lambda m=m: snap.solve(m) for m in ("PL", "AL", "joint")], calls)
            text = "  ".join(f"{name} {lo * 1e3:6.1f} (med {mid * 1e3:6.1f})"
                             for name, (lo, mid) in zip(("snapshot", "PL", "AL", "joint"), timings))
            print(f"K={k:>2} {form:>8} ({acc.n_unknowns:>3} unknowns): {text}")


def main():
    rng = np.random.default_rng(0)
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; BLAS limited to 1 thread")
    with threadpool_limits(1):
        bench_add(rng)
        bench_solve(rng)
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
