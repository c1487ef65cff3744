"""The model runs in float64: enable it for the tests (the library never does on import). The
tests share the `ragnar` command's persistent compilation cache: compiling is most of their time."""

import jax
import numpy as np
import pytest

from ragnar_jax.runtime import use_compilation_cache

jax.config.update("jax_enable_x64", True)
use_compilation_cache()

import ragnar_jax as rj  # noqa: E402
from ragnar_jax.workspace import reachable_poses  # noqa: E402


@pytest.fixture(scope="session")
def params():
    return rj.default_params()


def random_poses(params, n, seed=0, serial_margin=0.05, parallel_margin=0.02):
    """n random reachable poses of the default box, away from singularities."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    out = []
    while sum(len(o) for o in out) < n:
        cand = rng.uniform(lo, hi, size=(4 * n, 4))
        out.append(reachable_poses(params, cand, serial_margin=serial_margin,
                                   parallel_margin=parallel_margin).poses)
    return np.concatenate(out)[:n]


@pytest.fixture(scope="session")
def poses(params):
    return random_poses(params, 1024)
