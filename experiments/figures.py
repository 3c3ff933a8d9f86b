"""Matplotlib figure helpers (the ``[plot]`` extra), object-oriented and backend-free.

Figures are built with :class:`matplotlib.figure.Figure` directly (no pyplot state), so they are
safe in worker processes and need no display.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.metrics import pupil_mask


def _figure_class():
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise RuntimeError("rtfa reproduce writes figures with matplotlib: pip install 'rtfa[plot]'") from exc
    return Figure


def new_figure(rows: int = 1, cols: int = 1, panel_size=(4.0, 3.2)):
    """A figure and its (rows, cols) array of axes."""
    figure = _figure_class()(figsize=(panel_size[0] * cols, panel_size[1] * rows), layout="constrained")
    axes = np.atleast_2d(figure.subplots(rows, cols, squeeze=False))
    return figure, axes


def save(figure, path: Path) -> str:
    """Write a PNG and return its file name (for the report's links)."""
    path = Path(path)
    figure.savefig(path, dpi=110)
    return path.name


def bar_chart(ax, labels, series: dict, ylabel: str) -> None:
    """Grouped bars: one group per label, one bar per series {name: values}."""
    x = np.arange(len(labels))
    width = 0.8 / max(len(series), 1)
    for i, (name, values) in enumerate(series.items()):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=name)
    ax.set_xticks(x, labels)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize="small")


def curves(ax, curves: dict, xlabel: str, ylabel: str, title: str = "", logy: bool = True) -> None:
    """Line plot of {label: (x, y)} (y on a log axis by default)."""
    for label, (x, y) in curves.items():
        ax.plot(x, y, label=label, lw=1.2)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize="medium")
    ax.legend(fontsize="x-small", ncol=2)


def phase_maps(figure, axes, maps, titles, pupil, unit: str = "rad") -> None:
    """Pupil phase maps on one symmetric colour scale, outside the pupil blank."""
    mask = pupil_mask(pupil)
    limit = max(float(np.max(np.abs(np.asarray(m)[mask]))) for m in maps) or 1.0
    for ax, phase, title in zip(axes, maps, titles):
        shown = np.where(mask, phase, np.nan)
        image = ax.imshow(shown, origin="lower", cmap="RdBu_r", vmin=-limit, vmax=limit)
        ax.set_title(title, fontsize="small")
        ax.set_axis_off()
    figure.colorbar(image, ax=list(axes), shrink=0.8, label=unit)


def camera_frames(figure, axes, frames, titles, floor: float = 1e-3) -> None:
    """Camera frames on one logarithmic scale (photons per pixel), clipped below at ``floor``."""
    from matplotlib.colors import LogNorm

    top = max(float(np.max(f)) for f in frames)
    norm = LogNorm(vmin=max(top * 1e-6, floor), vmax=max(top, floor * 10))
    for ax, frame, title in zip(axes, frames, titles):
        image = ax.imshow(np.maximum(frame, norm.vmin), origin="lower", cmap="inferno", norm=norm)
        ax.set_title(title, fontsize="small")
        ax.set_axis_off()
    figure.colorbar(image, ax=list(axes), shrink=0.8, label="photons / pixel / frame")


def loop_history(folder: Path, name: str, runs: dict, pupil) -> list[str]:
    """The closed-loop figures of one or more runs {label: closed_loop record}.

    Writes ``{name}_variance.png`` (residual NCPA variance after each update) and
    ``{name}_ncpa.png`` (the NCPA before and after, with variance and P-V); returns the file names.
    """
    figure, axes = new_figure(1, 1, (5.0, 3.4))
    curves(axes[0, 0], {label: ([0, *r["exposures"]], [r["variance_initial"], *r["variance"]])
                        for label, r in runs.items()},
           "exposures since the loop started", "residual NCPA variance (rad²)")
    files = [save(figure, folder / f"{name}_variance.png")]
    first = next(iter(runs.values()))
    maps = [first["initial_phase"], *(r["final_phase"] for r in runs.values())]
    titles = [f"initial: var {first['variance_initial']:.2e}, P-V {first['peak_to_valley_initial']:.3f}"]
    titles += [f"{label}: var {r['variance'][-1]:.2e}, P-V {r['peak_to_valley'][-1]:.3f}" for label, r in runs.items()]
    figure, axes = new_figure(1, len(maps), (3.4, 3.0))
    phase_maps(figure, axes[0], maps, titles, pupil)
    files.append(save(figure, folder / f"{name}_ncpa.png"))
    return files
