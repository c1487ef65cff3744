"""Speed of the model: batched forward dynamics, IK, FK and RK4 (figures printed, not asserted).

    python benchmarks/bench_dynamics.py [--batch 4096]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import ragnar_jax as rj  # noqa: E402
from ragnar_jax.dynamics import dynamics_terms_autodiff, forward_dynamics  # noqa: E402
from ragnar_jax.integrate import PlantState, rk4_step  # noqa: E402
from ragnar_jax.workspace import reachable_poses  # noqa: E402


def timeit(fn, *args, repeat=20):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4096)
    n = ap.parse_args().batch
    params = rj.default_params()
    rng = np.random.default_rng(0)
    cand = rng.uniform(params.workspace.lower, params.workspace.upper, size=(4 * n, 4))
    poses = reachable_poses(params, cand, serial_margin=0.05, parallel_margin=0.02).poses[:n]
    zd = rng.normal(size=poses.shape)
    tau = rng.normal(size=poses.shape)
    w = np.zeros_like(poses)
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}, "
          f"{jax.device_count()} device(s), batch {len(poses)}, float64")

    rows = []
    # the public functions under jit: their input checks run once, at tracing
    accel = jax.jit(forward_dynamics)
    terms_ad = jax.jit(dynamics_terms_autodiff)
    rk4 = jax.jit(lambda p, z, zd, t, w, dt: rk4_step(p, PlantState(z, zd), t, w, dt))
    c, t, _ = timeit(accel, params, poses, zd, tau, w)
    rows.append(("forward_dynamics (lean)", c, t))
    c, t_ad, _ = timeit(terms_ad, params, poses, zd, repeat=3)
    rows.append(("M, h, g by autodiff (cross-check)", c, t_ad))
    c, t_ik, _ = timeit(jax.jit(lambda p, z: rj.inverse_kinematics(p, z)), params, poses)
    rows.append(("inverse_kinematics", c, t_ik))
    c, t_fk, _ = timeit(jax.jit(lambda p, q, g: rj.forward_kinematics(p, q, g, iterations=3)),
                        params, rj.inverse_kinematics(params, poses).theta, poses + 1e-3)
    rows.append(("forward_kinematics, 3 Newton steps", c, t_fk))
    c, t_rk, _ = timeit(rk4, params, poses, zd, tau, w, 1e-3)
    rows.append(("rk4 step (4 dynamics evaluations)", c, t_rk))

    print(f"{'':38s} {'compile s':>10s} {'evals/s':>14s}")
    for name, c, t in rows:
        print(f"{name:38s} {c:10.2f} {len(poses) / t:14,.0f}")
    lean = rows[0][2]
    print(f"\nlean / autodiff speed ratio: {t_ad / lean:.1f}x")


if __name__ == "__main__":
    main()
