"""`ragnar export`: a signal log (NPZ of `hil.loop.SignalLog`) as CSV, one row per cycle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ragnar_jax.io import load_signals, write_atomic

_POSE = ("x_m", "y_m", "z_m", "phi_rad")
#: Column names of the log's per-cycle arrays with more than one column; "{}" is the drive,
#: from 1. A 1-d array keeps its key (t_s, delay_s, late, ...); any other array of the log
#: gets key_1, key_2, ...
_NAMES = {
    "counts": "counts_{}",  # encoder counts, motor side
    "velocity_raw": "velocity_raw_{}",  # the drive's velocity actual value, its own units
    "theta": "theta_{}_rad",
    "tau_cmd_nm": "tau_cmd_{}_nm",
    "torque_permille": "torque_permille_{}",
    "statusword": "statusword_{}",
    "tpdo_fresh": "tpdo_fresh_{}",
    "pose": tuple(f"pose_{a}" for a in _POSE),
    "reference": tuple(f"reference_{a}" for a in _POSE),
    "singularity": ("singularity_serial", "singularity_parallel"),
}


def column_names(key: str, width: int) -> tuple:
    """The CSV column names of a per-cycle array with `width` columns (0: a 1-d array)."""
    if width == 0:
        return (key,)
    pattern = _NAMES.get(key, key + "_{}")
    if isinstance(pattern, tuple) and len(pattern) == width:
        return pattern
    pattern = pattern if isinstance(pattern, str) else key + "_{}"
    return tuple(pattern.format(i + 1) for i in range(width))


def _cells(column: np.ndarray) -> list:
    """A column's values as text: booleans 0/1, integers as they are, floats in the shortest
    form that reads back to the same float64 (nan where none was recorded)."""
    if column.dtype == bool:
        return ["1" if v else "0" for v in column.tolist()]
    if np.issubdtype(column.dtype, np.integer):
        return [str(v) for v in column.tolist()]
    return [repr(v) for v in column.astype(np.float64).tolist()]


def _meta_line(key: str, value) -> str:
    """'# key = value' with the value as JSON (one line, strings quoted)."""
    return f"# {key} = {json.dumps(np.asarray(value).tolist())}"


def signals_csv(path) -> tuple[str, int, int]:
    """The CSV text of a signal log and its (rows, columns). The log is checked as
    `ragnar_jax.io.load_signals` checks it (ValueError naming the file and the problem)."""
    sig = load_signals(path, for_identification=False)  # a log is shown as it is
    with np.load(path, allow_pickle=False) as npz:
        data = {key: npz[key] for key in npz.files}
    n = len(sig.t_s)
    order = ["t_s"] + [k for k in data if k != "t_s" and not k.startswith("meta_")]
    names, cells, skipped = [], [], []
    for key in order:
        arr = np.asarray(data[key])
        if arr.ndim not in (1, 2) or arr.shape[0] != n or arr.dtype.kind not in "biuf":
            skipped.append(f"{key} {arr.shape}")
            continue
        cols = arr[:, None] if arr.ndim == 1 else arr
        names += column_names(key, 0 if arr.ndim == 1 else arr.shape[1])
        cells += [_cells(cols[:, j]) for j in range(cols.shape[1])]
    head = [f"# ragnar signal log {Path(path).name} (sha256 {sig.sha256}): {n} cycles; "
            f"its meta entries follow as key = JSON value"]
    head += [_meta_line(key, value) for key, value in sorted(sig.meta.items())]
    if skipped:
        head.append(f"# not per cycle, left out: {', '.join(skipped)}")
    rows = [",".join(row) for row in zip(*cells)]
    return "\n".join(head + [",".join(names)] + rows) + "\n", n, len(names)


def export_signals(path, out) -> tuple[int, int]:
    """Write the CSV of the signal log `path` to `out` atomically: (rows, columns)."""
    text, rows, columns = signals_csv(path)
    write_atomic(out, text.encode())
    return rows, columns
