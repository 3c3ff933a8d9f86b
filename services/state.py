"""State that survives a restart, written atomically: one .npz per named instance.

The file holds the arrays (integrator command, last estimate, ...) and the settings as a JSON
string under the key ``__settings__``. It is written to a temporary file in the same directory,
fsynced, then ``os.replace``d over the old one, so a crash mid-save leaves the previous state.
"""
from __future__ import annotations

import json
import os

import numpy as np

SETTINGS_KEY = "__settings__"


def state_path(state_dir: str, instance: str) -> str:
    """The state file of ``instance``: <state_dir>/<instance>.state.npz."""
    return os.path.join(state_dir, f"{instance}.state.npz")


def save_state(path: str, arrays: dict[str, np.ndarray], settings: dict) -> None:
    """Atomically write ``arrays`` and the JSON-able ``settings`` to ``path``."""
    if SETTINGS_KEY in arrays:
        raise ValueError(f"array name {SETTINGS_KEY!r} is reserved")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays, **{SETTINGS_KEY: np.array(json.dumps(settings))})
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dir_fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_state(path: str) -> tuple[dict[str, np.ndarray], dict] | None:
    """(arrays, settings) saved at ``path``, or None when there is no state file."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files if k != SETTINGS_KEY}
            settings = json.loads(str(data[SETTINGS_KEY]))
    except FileNotFoundError:
        return None
    return arrays, settings
