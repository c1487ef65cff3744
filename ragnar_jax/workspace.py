"""Workspace sampling: the reachable poses of a box and their distance to singularity."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .batching import per_configuration
from .kinematics import ik_full, singularity_core
from .types import Array, RobotParams


class WorkspaceSample(NamedTuple):
    poses: Array  # (n, 4) reachable poses with margins above the thresholds
    serial: Array  # (n,) serial singularity measure in [0, 1]
    parallel: Array  # (n,) parallel singularity measure in [0, 1]
    share: float  # reachable (and margin-satisfying) share of the candidates


def _measures(params, poses):
    def one(p, z):
        ik = ik_full(p.geometry, z)
        serial, parallel = singularity_core(p.geometry, z)
        return ik.reachable, jnp.where(ik.reachable, serial, 0.0), jnp.where(ik.reachable, parallel, 0.0)
    return per_configuration(one)(params, poses)


_measures_jit = jax.jit(_measures)


def box_grid(lower, upper, per_axis=(7, 7, 6, 5)) -> np.ndarray:
    """A regular grid over the box [lower, upper] (4,), as (prod(per_axis), 4)."""
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(lower, upper, per_axis)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 4)


def reachable_poses(params: RobotParams, candidates=None, *, serial_margin: float = 0.0,
                    parallel_margin: float = 0.0) -> WorkspaceSample:
    """Keep the candidate poses (n, 4) that are reachable with the given singularity margins.

    candidates defaults to a grid over the params' workspace box.
    """
    if candidates is None:
        candidates = box_grid(np.asarray(params.workspace.lower), np.asarray(params.workspace.upper))
    candidates = np.asarray(candidates, dtype=np.float64).reshape(-1, 4)
    ok, serial, parallel = (np.asarray(x) for x in _measures_jit(params, candidates))
    keep = ok & (serial > serial_margin) & (parallel > parallel_margin)
    return WorkspaceSample(candidates[keep], serial[keep], parallel[keep],
                           float(keep.mean()) if len(keep) else 0.0)
