"""Sweep throughput of the closed-loop simulation (figures printed, never asserted).

    python benchmarks/bench_sweep.py [--batch 4096] [--duration 2.0] [--loop 16]

Measures, in one run: config-steps per second (one RK4 step of dt = 1 ms, plus the controller
update every 2 ms) of one batched `sweep` call over all CPU devices, in float64 and float32;
the same configurations as a Python loop of the jitted single `simulate`, and the ratio;
compile time of the batched call; XLA-counted flops per config-step and the achieved GFLOP/s
against this machine's FP64 peak; peak memory (max RSS of the process).
"""

from __future__ import annotations

import os

from ragnar_jax.runtime import cpu_flags  # noqa: E402

# the `ragnar` command's CPU flags, before JAX starts: one host device per core (the sweep
# shards its batch over them)
os.environ["XLA_FLAGS"] = cpu_flags()

import argparse  # noqa: E402
import re  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import ragnar_jax as rj  # noqa: E402
from ragnar_jax import soa_model  # noqa: E402
from ragnar_jax.controller import ControllerConfig, Gains, control_update, home_masses, init_state  # noqa: E402
from ragnar_jax.simulate import Scenario, simulate  # noqa: E402
from ragnar_jax.sweep import sweep  # noqa: E402
from ragnar_jax.workspace import reachable_poses  # noqa: E402


def scenarios(params, n, duration, rng):
    cand = rng.uniform(params.workspace.lower, params.workspace.upper, size=(6 * n, 4))
    poses = reachable_poses(params, cand, serial_margin=0.1, parallel_margin=0.05).poses[:n]
    wrench = np.zeros((n, 4))
    axis = rng.integers(0, 3, n)
    wrench[np.arange(n), axis] = rng.choice([-0.2, 0.2], n)
    delay = rng.choice([0.0, 2e-3, 4e-3], n)
    z = np.zeros(n)
    return Scenario(poses, poses, wrench, z, delay, z, z, duration=duration, record_every=50,
                    max_delay=4e-3)


def flops_per_config_step(params, gains, n=256):
    """XLA's flop count of one control period (controller + 2 RK4 steps), per config-step.

    Counted on loop-free functions: XLA's cost analysis counts a loop body once.
    """
    ar = soa_model.arms(params)
    z = jnp.tile(jnp.array([0.0, 0.0, -0.45, 0.0])[:, None], (1, n))
    theta = jnp.asarray(rj.inverse_kinematics(params, z.T).theta.T)
    kp = jnp.broadcast_to(jnp.asarray(gains.kp)[:, None], (4, n))
    zeta = jnp.broadcast_to(jnp.asarray(gains.zeta)[:, None], (4, n))
    mh = home_masses(params)[:, None]

    def ctrl(z, theta):
        cfg = ControllerConfig()
        return control_update(params, ar, gains.damping_law, kp, zeta, mh,
                              cfg.replace(fk_iterations=1), init_state(params, z, theta),
                              theta, z, 2e-3)

    def accel(z):
        return soa_model.acceleration(params, ar, tuple(z), tuple(jnp.zeros_like(z)),
                                    jnp.zeros((4, n)), (0.0, 0.0, 0.0, 0.0))

    def fk_step(z, theta):
        return soa_model.fk_newton(params, ar, jnp.cos(theta), jnp.sin(theta), tuple(z), 1)

    cost = lambda f, *a: jax.jit(f).lower(*a).compile().cost_analysis()["flops"] / n  # noqa
    c_ctrl = cost(ctrl, z, theta)  # includes one Newton step
    c_newton = cost(fk_step, z, theta)
    c_rk4 = 4 * cost(accel, z) + 4 * 16  # four stages and their 16 axpy per config
    fk_iters = ControllerConfig().fk_iterations
    per_period = c_ctrl + (fk_iters - 1) * c_newton + 2 * c_rk4
    return per_period / 2, c_rk4, c_ctrl + (fk_iters - 1) * c_newton


def fp64_peak_gflops():
    """cores x clock x 2 FMA units x vector doubles x 2: an upper bound, from /proc/cpuinfo."""
    info = open("/proc/cpuinfo").read()
    mhz = max(float(m) for m in re.findall(r"cpu MHz\s*:\s*([\d.]+)", info))
    flags = re.search(r"flags\s*:(.*)", info).group(1).split()
    lanes = 8 if "avx512f" in flags else 4 if "avx2" in flags else 2
    return os.cpu_count() * mhz / 1e3 * 2 * lanes * 2, mhz, lanes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--loop", type=int, default=16)
    args = ap.parse_args()
    params = rj.default_params()
    gains = Gains(np.array([12.0, 8.0, 4.0, 0.25]), np.full(4, 0.69), "mass")
    rng = np.random.default_rng(0)
    scn = scenarios(params, args.batch, args.duration, rng)
    n = len(scn.start_pose)
    steps = int(round(args.duration / 1e-3))
    print(f"jax {jax.__version__}, {jax.device_count()} CPU device(s) on {os.cpu_count()} cores; "
          f"batch {n} x {args.duration} s, dt 1 ms, control period 2 ms, 'mass' law, "
          f"delays 0/2/4 ms; XLA_FLAGS={os.environ['XLA_FLAGS']}")

    results = {}
    for name, dtype in (("float64", None), ("float32", np.float32)):
        t0 = time.perf_counter()
        traj = sweep(params, gains, scn, chunk=n, dtype=dtype, progress=False)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        traj = sweep(params, gains, scn, chunk=n, dtype=dtype, progress=False)
        run = time.perf_counter() - t0
        results[name] = (first - run, run, traj)
        print(f"  {name}: {n * steps / run:12,.0f} config-steps/s  ({run:.2f} s; compile "
              f"{first - run:.1f} s; {int(np.sum(traj.diverged))} diverged)")

    # the same configurations one at a time: a Python loop over the jitted single simulate, in
    # each precision (as sweep casts them: scenario and gains leaves in that dtype)
    for name, dtype in (("float64", np.float64), ("float32", np.float32)):
        one = lambda i: jax.tree_util.tree_map(lambda x: np.asarray(x, dtype)[i], scn)  # noqa: E731
        g = Gains(np.asarray(gains.kp, dtype), np.asarray(gains.zeta, dtype), gains.damping_law)
        jax.block_until_ready(simulate(params, g, one(0)))
        t0 = time.perf_counter()
        for i in range(args.loop):
            jax.block_until_ready(simulate(params, g, one(i)))
        loop = (time.perf_counter() - t0) / args.loop
        batched = results[name][1] / n
        print(f"  python loop of jitted simulate ({name}, {args.loop} configs): "
              f"{steps / loop:12,.0f} config-steps/s; batched/loop ratio {loop / batched:.0f}x")

    per_step, rk4_flops, ctrl_flops = flops_per_config_step(params, gains)
    peak, mhz, lanes = fp64_peak_gflops()
    rate64 = n * steps / results["float64"][1]
    print(f"  XLA-counted flops: {rk4_flops:,.0f} per RK4 step, {ctrl_flops:,.0f} per controller "
          f"update, {per_step:,.0f} per config-step")
    print(f"  achieved {per_step * rate64 / 1e9:.1f} GFLOP/s in float64 against a peak of "
          f"{peak:.0f} GFLOP/s ({os.cpu_count()} cores x {mhz / 1e3:.1f} GHz x 2 FMA x {lanes} "
          f"lanes x 2): {100 * per_step * rate64 / 1e9 / peak:.1f} %")
    t64, t32 = results["float64"][2], results["float32"][2]
    both = ~t64.diverged & ~t32.diverged
    d = np.abs(t64.dz_max - t32.dz_max)[both].max(axis=-1) * 1e3
    print(f"  float32 vs float64: {int(np.sum(t64.diverged != t32.diverged))} runs differ in "
          f"divergence; elsewhere |d peak deflection| median {np.median(d):.2g} mm, "
          f"p99 {np.percentile(d, 99):.2g} mm, max {d.max():.2g} mm (marginally stable runs)")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"  peak memory (max RSS) {rss:.2f} GiB")


if __name__ == "__main__":
    main()
