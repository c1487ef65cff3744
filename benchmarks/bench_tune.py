"""The default gain design against the targets of issue 14 (printed, never asserted).

    python benchmarks/bench_tune.py [--law scheduled] [--structures estimate predicted ...]

1. The default `ragnar tune`, exactly as the command runs it (compile included; the persistent
   compilation cache is off here): wall time (target <= 3 min) and peak memory (max RSS,
   target <= 4 GiB), and the time per objective + gradient.
2. Every controller structure tuned with the default spec and checked on its held-out set
   (>= 96 new poses x the delays and midpoints x 4 axes, the spec's load, the deployed chain:
   quantised, the spec's velocity filter): worst |OS - OS*| (target <= 2 pp), divergences
   (target 0), and with the actual delay off by +- delay_mismatch_s (target <= 3 pp); per
   axis, with ideal sensors beside them, and the stiffness (kp) each costs.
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
from design.spec import TuneSpec  # noqa: E402
from design.tune import (make_objective, per_axis, sample_poses, training_set,  # noqa: E402
                         transform_for, tune)
from design.workflow import tune_and_write  # noqa: E402
from ragnar_jax.controller import STRUCTURES  # noqa: E402


def verdict(value, target, lower_is_better=True) -> str:
    ok = value <= target if lower_is_better else value >= target
    return f"(target {target:g}: {'met' if ok else 'MISSED'})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--law", default=None)
    ap.add_argument("--out", default="out/bench_tune")
    ap.add_argument("--structures", nargs="*", default=list(STRUCTURES), choices=STRUCTURES)
    ap.add_argument("--heldout-poses", type=int, help="fewer held-out poses than the spec's "
                    "(a quicker look; the targets are stated for >= 96)")
    args = ap.parse_args()
    params = rj.default_params()
    spec = (TuneSpec() if args.law is None else TuneSpec(damping_law=args.law)).check()
    if args.heldout_poses is not None:
        spec = spec.replace(heldout_poses=args.heldout_poses)
        print(f"reduced held-out set: {spec.heldout_poses} poses (not the default spec: the "
              f"held-out targets are for >= 96 new poses)")

    t0 = time.perf_counter()
    summary, default = tune_and_write(params, spec, Path(args.out), command="bench_tune",
                                      progress=False)
    wall = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20

    poses = sample_poses(params, spec, spec.poses, seed=spec.seed)
    f = make_objective(params, spec, training_set(spec, poses), spec.controller_config())
    u = jax.numpy.asarray(transform_for(spec).inverse(spec.initial_kp(), spec.initial_zeta()))
    jax.block_until_ready(f(u))  # compiled already by the run above: this is a cache hit
    times = []
    for _ in range(2):
        t1 = time.perf_counter()
        jax.block_until_ready(f(u))
        times.append(time.perf_counter() - t1)
    print(f"\n== default `ragnar tune` ({spec.damping_law} law, {spec.controller}, "
          f"{summary['train_scenarios']} training scenarios, {len(summary['history'])} steps, "
          f"{summary['heldout_scenarios']} held-out scenarios), {jax.device_count()} CPU device(s)")
    print(f"wall {wall:.0f} s, compile included {verdict(wall, 180)}")
    print(f"peak memory (max RSS) {rss:.2f} GiB {verdict(rss, 4)}")
    print(f"objective + gradient ({len(u)} parameters, forward mode, {spec.precision}): "
          f"{np.median(times):.2f} s per evaluation")

    print(f"\n== per controller structure (the default spec: load {list(spec.wrench)}, held-out "
          f"{spec.heldout_poses} new poses; quantised = the deployed chain, mismatch = actual "
          f"delay +- {1e3 * spec.delay_mismatch_s:g} ms, quantised)", flush=True)
    for s in [spec.controller] + [s for s in args.structures if s != spec.controller]:
        sp = spec.replace(controller=s)
        if s == spec.controller:
            res, secs = default, wall
        else:
            t1 = time.perf_counter()
            res = tune(params, sp, progress=False, load_search=False)
            secs = time.perf_counter() - t1
        q, i, mm = res.heldout_metrics, res.ideal_metrics, res.mismatch_metrics
        tag = " (default)" if s == spec.controller else (" (today's)" if s == "estimate" else "")
        print(f"\n{s}{tag}: kp = {np.round(res.gains.kp, 3).tolist()}, zeta = "
              f"{np.round(res.gains.zeta, 3).tolist()} ({secs:.0f} s)")
        worst = 100 * q['worst_abs_error']
        print(f"  quantised worst {worst:.2f} pp {verdict(worst, 2)}, mean "
              f"{100 * q['mean_abs_error']:.2f} pp, divergences {q['divergences']} "
              f"{verdict(q['divergences'], 0)}")
        print(f"  ideal     worst {100 * i['worst_abs_error']:.2f} pp, mean "
              f"{100 * i['mean_abs_error']:.2f} pp, divergences {i['divergences']}")
        print(f"  mismatch  worst {100 * mm['worst_abs_error']:.2f} pp "
              f"{verdict(100 * mm['worst_abs_error'], 3)}, divergences {mm['divergences']}")
        pq, pi, pm = per_axis(q, sp), per_axis(i, sp), per_axis(mm, sp)
        for ax in pq:
            print(f"  {ax:>3}: quantised worst {100 * pq[ax]['p100']:6.2f} pp (p90 "
                  f"{100 * pq[ax]['p90']:5.2f}, div {pq[ax]['divergences']}), ideal "
                  f"{100 * pi[ax]['p100']:6.2f} pp, mismatch {100 * pm[ax]['p100']:6.2f} pp "
                  f"(div {pm[ax]['divergences']})")
        if s == spec.controller:
            print(f"  smallest load that holds {100 * sp.hold_tolerance:g} pp: "
                  f"{np.round(res.smallest_load, 4).tolist()} (spec's load {list(spec.wrench)})")
        print(flush=True)


if __name__ == "__main__":
    main()
