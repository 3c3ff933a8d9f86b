"""Writing summary.json and the Markdown report sections."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from experiments.registry import Experiment, Outcome


def jsonable(value):
    """``value`` with numpy types turned into Python ones and non-finite floats into None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, data: dict) -> None:
    """Write strict JSON (no NaN), indented, atomically (write then rename)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def fmt(value, digits: int = 3) -> str:
    """A number for a table: 3 significant digits, scientific outside [1e-3, 1e4); '—' for None."""
    if value is None:
        return "—"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    value = float(value)
    if not math.isfinite(value):
        return str(value)
    if value != 0 and not 1e-3 <= abs(value) < 1e4:
        return f"{value:.{digits - 1}e}"
    return f"{value:.{digits}g}"


def section(experiment: Experiment, outcome: Outcome, figure_prefix: str = "", level: int = 2) -> str:
    """The Markdown section of one experiment: setup, the table next to the paper, figures."""
    hashes = "#" * level
    lines = [f"{hashes} {experiment.name}: {experiment.title} (paper {experiment.paper})", "",
             experiment.setup, "", "| quantity | ours | paper | note |", "|---|---|---|---|"]
    lines += [f"| {r.quantity} | {r.ours} | {r.paper} | {r.note} |" for r in outcome.rows]
    lines.append("")
    if outcome.notes:
        lines += [outcome.notes, ""]
    lines += [f"![{name}]({figure_prefix}{name})" for name in outcome.figures]
    return "\n".join(lines).rstrip() + "\n"
