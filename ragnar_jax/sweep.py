"""Batched sweeps: many scenarios (and gains) in chunks, sharded over every JAX device.

`simulate_batch` already runs a batch in one structure-of-arrays call. This wrapper adds what
a large sweep needs and keeps it out of the physics: a fixed chunk size (one compile for any
sweep length; the last chunk is padded), the batch axis sharded over all devices of a
`jax.sharding.Mesh` (every GPU of a machine, or every host of a `jax.distributed` cluster),
and a tqdm progress bar.

Multi-host: start one process per host with the same arguments and call
`jax.distributed.initialize()` (coordinator address, process count and id from the launcher or
environment) before `sweep`; `jax.devices()` then spans the cluster and each chunk is split
over all of them. Every process must pass the same scenarios and receives all results.
On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=N` splits one host into N devices
(the `ragnar` command sets N to the number of cores).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .controller import ControllerConfig, Gains
from .integrate import has_friction
from .simulate import Scenario, Trajectory, check_inputs, closed_loop_jit
from .types import RobotParams


def batch_sharding(devices=None) -> NamedSharding:
    """The leading (batch) axis split over `devices` (default: all of them)."""
    devices = list(jax.devices() if devices is None else devices)
    return NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))


def batch_size(scenarios: Scenario) -> int:
    return int(np.shape(scenarios.start_pose)[0])


def _take(tree, sl):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[sl], tree)


def _pad(tree, n):
    """Pad the leading axis to n by repeating the last entry (a valid scenario)."""
    def pad(x):
        x = np.asarray(x)
        extra = n - x.shape[0]
        return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
    return jax.tree_util.tree_map(pad, tree)


class _Plan(NamedTuple):
    """What `sweep` and `precompile` run: N, the chunk count, chunk i's arguments of
    `closed_loop_jit` (padded and sharded) by index."""
    n: int
    n_chunks: int
    chunk_args: Callable  # i -> the arguments of closed_loop_jit for chunk i


def _plan(params, gains, scenarios, controller_params, config, chunk, devices, dtype) -> _Plan:
    check_inputs(gains, scenarios)
    cparams = params if controller_params is None else controller_params
    n = batch_size(scenarios)
    per_row = np.ndim(gains.kp) == 2
    if per_row and np.shape(gains.kp)[0] != n:
        raise ValueError(f"gains has {np.shape(gains.kp)[0]} rows for {n} scenarios; give one "
                         "row per scenario or a single (4,) set")
    devices = list(jax.devices() if devices is None else devices)
    size = min(chunk, n)
    size = int(math.ceil(size / len(devices)) * len(devices))
    rows = batch_sharding(devices)
    shard = lambda tree: jax.tree_util.tree_map(lambda x: jax.device_put(x, rows), tree)  # noqa
    if dtype is not None:
        scenarios = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), scenarios)
    real = np.float64 if dtype is None else dtype
    gains_all = Gains(np.asarray(gains.kp, real), np.asarray(gains.zeta, real),
                      gains.damping_law)
    friction = has_friction(params)

    def chunk_args(i):
        sl = slice(i * size, min(n, (i + 1) * size))
        part = shard(_pad(_take(scenarios, sl), size))
        g = shard(_pad(_take(gains_all, sl), size)) if per_row else gains_all
        return params, cparams, g, part, config, friction

    return _Plan(n, math.ceil(n / size), chunk_args)


def sweep(params: RobotParams, gains: Gains, scenarios: Scenario, *,
          controller_params: RobotParams | None = None,
          config: ControllerConfig = ControllerConfig(), chunk: int = 4096,
          devices=None, progress: bool | None = None, dtype=None) -> Trajectory:
    """Run every scenario (leaves with a leading axis N) under `gains`.

    gains kp / zeta are (4,) for all scenarios or (N, 4), one row per scenario (use
    `product` for every gains-scenario pair). Returns a Trajectory of numpy arrays with
    leading axis N. chunk is rounded up to a multiple of the device count. dtype=float32
    runs the whole simulation in single precision (faster; the benchmark `bench_sweep`
    compares its overshoots with float64), default float64.
    """
    plan = _plan(params, gains, scenarios, controller_params, config, chunk, devices, dtype)
    show = plan.n_chunks > 1 if progress is None else progress
    outs = []
    from tqdm.auto import tqdm

    for i in tqdm(range(plan.n_chunks), desc="sweep", unit="chunk", disable=not show):
        traj = closed_loop_jit(*plan.chunk_args(i))  # sharded by its inputs
        outs.append(jax.tree_util.tree_map(lambda x: np.asarray(x), traj))
    keep = lambda xs: np.concatenate(xs, axis=0)[:plan.n]  # noqa: E731
    fields = {k: keep([o._asdict()[k] for o in outs]) for k in Trajectory._fields if k != "t"}
    return Trajectory(t=np.asarray(outs[0].t), **fields)


def precompile(params: RobotParams, gains: Gains, scenarios: Scenario, *,
               controller_params: RobotParams | None = None,
               config: ControllerConfig = ControllerConfig(), chunk: int = 4096,
               devices=None, dtype=None) -> None:
    """Compile what `sweep` with the same arguments runs, without running it: a later `sweep`
    of the same shapes, dtypes and static settings (the gains' values and the scenarios'
    may differ) reuses the compiled chunk. XLA compiles on one core and releases the GIL,
    so a thread can compile a sweep while another core works."""
    plan = _plan(params, gains, scenarios, controller_params, config, chunk, devices, dtype)
    closed_loop_jit.lower(*plan.chunk_args(0)).compile()


def product(gains: Gains, scenarios: Scenario):
    """Every (gains row, scenario) pair: gains kp (G, 4) x N scenarios -> G*N rows each,
    gains-major. Returns (gains, scenarios) ready for `sweep`."""
    kp = np.atleast_2d(np.asarray(gains.kp, float))
    zeta = np.atleast_2d(np.asarray(gains.zeta, float))
    n = batch_size(scenarios)
    g = Gains(np.repeat(kp, n, axis=0), np.repeat(zeta, n, axis=0), gains.damping_law)
    s = jax.tree_util.tree_map(lambda x: np.tile(np.asarray(x), (len(kp),) + (1,) * (np.ndim(x) - 1)),
                               scenarios)
    return g, s
