"""The default gain design: wall time, time per objective + gradient, peak memory (printed).

    python benchmarks/bench_tune.py [--law scheduled] [--out out/bench_tune]

Runs exactly what `ragnar tune` runs (compile included, with an empty in-memory cache; the
persistent cache is off here so the figure includes compilation).
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

from ragnar_jax.runtime import cpu_flags

os.environ["XLA_FLAGS"] = cpu_flags()  # as `ragnar tune`: one CPU device per core

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import ragnar_jax as rj  # noqa: E402
from design.workflow import run_tune  # noqa: E402
from design.spec import TuneSpec  # noqa: E402
from design.tune import make_objective, sample_poses, scenario_set, transform_for  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--law", default=None)
    ap.add_argument("--out", default="out/bench_tune")
    args = ap.parse_args()
    params = rj.default_params()
    spec = TuneSpec() if args.law is None else TuneSpec(damping_law=args.law)
    spec = spec.check()
    t0 = time.perf_counter()
    summary = run_tune(params, spec, Path(args.out), command="bench_tune", progress=False)
    wall = time.perf_counter() - t0

    poses = sample_poses(params, spec, spec.poses, seed=spec.seed)
    train = scenario_set(spec, poses, list(spec.delays_s))
    f = make_objective(params, spec, train)
    tr = transform_for(spec)
    u = jax.numpy.asarray(tr.inverse(spec.kp_init, spec.initial_zeta()))
    jax.block_until_ready(f(u))  # compiled already by the run above: this is a cache hit
    times = []
    for _ in range(3):
        t1 = time.perf_counter()
        jax.block_until_ready(f(u))
        times.append(time.perf_counter() - t1)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    tuned = summary["rows"][-1]
    print(f"default `ragnar tune` ({spec.damping_law} law, {summary['train_scenarios']} training "
          f"scenarios, {len(summary['history'])} steps): wall {wall:.0f} s, compile included")
    print(f"objective + gradient ({len(u)} parameters, forward mode, {spec.precision}): "
          f"{np.median(times):.2f} s per evaluation")
    print(f"held-out ({summary['heldout_scenarios']} scenarios): worst |OS - OS*| "
          f"{tuned['worst_pp']:.2f} pp, mean {tuned['mean_pp']:.2f} pp, "
          f"{tuned['divergences']} divergences; kp = {tuned['kp']}")
    print(f"peak memory (max RSS) {rss:.2f} GiB; {jax.device_count()} CPU device(s)")


if __name__ == "__main__":
    main()
