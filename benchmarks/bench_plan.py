"""Pick and place (issue 15): the optimised cycle against toppra's torque-limited bound, the
bound's own trajectory tracked by the same controller under 10 ms delay, the design on 64
held-out pairs x delays x payloads (quantised), and the wall time of `ragnar plan` (printed).

    python benchmarks/bench_plan.py [--out out/bench_plan] [--held-out 64]

The wall time is that of the default `ragnar plan` run (8 held-out pairs) with the persistent
compilation cache on, as the command runs; the 64-pair verification runs after it.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from ragnar_jax.runtime import setup

setup()

import ragnar_jax as rj  # noqa: E402
from design import planning as dp  # noqa: E402
from design.plan_workflow import run_plan  # noqa: E402
from ragnar_jax import plan as pl, soa_model, tracking as tk  # noqa: E402
from ragnar_jax.controller import velocity_lowpass  # noqa: E402


def bound_stream(params, plan: pl.Plan, bound, delay: float, payload: float, periods: int,
                 cutoff_hz=None):
    """The controller stream (as `plan.cycle_inputs_core` builds it) along toppra's sampled
    trajectory: the reference at t - delay, its velocity at t - delay - T/2 (with the
    controller's low-pass cutoff_hz: its backward differences through that filter), the
    feedforward (carried part, the object's push) at t + T/2."""
    T = plan.control_period
    t = np.arange(periods) * T
    starts = np.concatenate([[0.0], np.cumsum(bound.segment_durations)])

    def at(x, when):
        return np.stack([np.interp(when, bound.times, x[:, k]) for k in range(4)], -1)

    fb = at(bound.pose, t - delay)
    if cutoff_hz is None:
        fbv = at(bound.velocity, t - delay - T / 2)
    else:
        fbv = np.asarray(velocity_lowpass((fb - at(bound.pose, t - delay - T)) / T, T, cutoff_hz))
    mid = [at(a, t + T / 2) for a in (bound.pose, bound.velocity, bound.acceleration)]
    phase = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(plan.phase_names) - 1)
    held = np.asarray(pl.carrying(plan, jnp.asarray(phase)))
    inr = params.inertia
    model = params._replace(inertia=inr._replace(effector_mass=inr.effector_mass + held * payload))
    ar = soa_model.arms(params)
    cols = lambda a: [jnp.asarray(a[:, k]) for k in range(4)]  # noqa: E731
    force = pl.feedforward_soa(model, ar, *(cols(a) for a in mid))
    w = pl.object_wrench(params, plan, jnp.asarray(phase), cols(mid[0]), cols(mid[1]))
    force = [f - wk for f, wk in zip(force, w)]
    ff = np.stack([np.asarray(x) for x in pl.retarget(params, ar, jnp.asarray(mid[0]),
                                                       jnp.asarray(fb), force)], -1)
    kp, zeta = np.asarray(plan.kp)[phase], np.asarray(plan.zeta)[phase]
    lane = lambda a: jnp.asarray(a)[..., None]  # noqa: E731  one scenario: (R, 4, 1)
    cin = pl.CycleInputs(lane(fb), lane(fbv), lane(ff), lane(kp), lane(zeta),
                         jnp.asarray(phase)[:, None])
    return tk.Stream(cin, lane(at(bound.pose, t)), jnp.asarray(held)[:, None])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/bench_plan")
    ap.add_argument("--held-out", type=int, default=64)
    args = ap.parse_args()
    params = rj.default_params()
    spec = dp.PlanSpec()
    t0 = time.perf_counter()
    res = run_plan(params, spec, args.out, command="benchmarks/bench_plan.py", log=lambda s: None)
    wall = time.perf_counter() - t0
    m, design = res["metrics"], res["design"]
    print(f"ragnar plan (default spec) wall time: {wall:.0f} s (goal <= 180 s)")
    print(f"cycle: pick {list(spec.pick)}, place {list(spec.place)}, {spec.approach_height_m * 1e3:g} mm "
          f"approach, {spec.payload_kg} kg part, dwells {spec.dwell_pick_s}/{spec.dwell_place_s} s")
    print(f"  optimised cycle time {m['cycle_time_s']:.3f} s; toppra torque-limited bound "
          f"{m['bound_time_s']:.3f} s (same path and dwells, perfect tracking); ratio "
          f"{m['bound_ratio']:.2f} (goal <= 1.10)")
    print(f"  the bound at the heaviest payload the plan is designed for "
          f"({max(spec.payloads_kg):g} kg): {m['bound_time_heaviest_s']:.3f} s; ratio "
          f"{m['bound_ratio_heaviest']:.2f}")
    print("  time scales per segment (designed): "
          + ", ".join(f"{n} {s:.3f}" for n, s in zip(design.plan.phase_names, design.scale)))

    # the bound's own trajectory, tracked by the same controller and schedule, 10 ms delay
    bound, plan = res["bound"], res["plan"]
    delay = 0.01
    periods = int(np.ceil((bound.duration + 0.15) / plan.control_period))
    stream = bound_stream(params, plan, bound, delay, spec.payload_kg, periods,
                          spec.controller_config().cutoff_hz)
    one = np.asarray([delay]), np.asarray([spec.payload_kg])
    setup_ = tk.Setup(one[0], one[1], one[1], one[0])
    batched = tk.stack_plans([plan])
    rows = {}
    for name, quantise in (("ideal sensors", False), ("quantised", True)):
        slope = spec.torque_slope if quantise else None  # the deployed chain: the drives' slope too
        o = tk.loop_core(params, params, batched, stream, setup_, spec.controller_config(),
                         dt=spec.dt_s, quantise=quantise, max_delay=delay, torque_slope=slope)
        mine = tk.track(params, plan, delays=[delay], payloads=[spec.payload_kg],
                        quantise=quantise, dt=spec.dt_s, settle=0.15, torque_slope=slope,
                        config=spec.controller_config())
        rows[name] = (o, mine)
    for name, (o, mine) in rows.items():
        for label, r in (("toppra bound's trajectory", o), ("optimised cycle", mine)):
            print(f"  10 ms delay, {name}, {label}: place error "
                  f"{1e3 * float(r.place_error[0]):.3f} mm, peak force {float(r.peak_force[0]):.2f} N, "
                  f"requested torque {float(r.peak_torque_ratio[0]):.2f} of the limit, tracking "
                  f"error {1e3 * float(r.tracking_error[0]):.2f} mm, diverged {bool(r.diverged[0])}")

    # held out: pairs never used in training x delays (and midpoints) x payloads, quantised
    t1 = time.perf_counter()
    own = dp.make_task(params, spec, spec.pick, spec.place)
    held = dp.random_tasks(params, spec, args.held_out, spec.seed + 104729, len(own.cycle.names) - 9)
    v = dp.verify(params, spec, design, held)
    print(f"held out: {args.held_out} pairs x delays {dp.held_out_delays(spec)} s x payloads "
          f"{list(spec.held_out_payloads_kg)} kg = {v.scenarios} runs, quantised "
          f"({time.perf_counter() - t1:.0f} s)")
    print(f"  worst place error {1e3 * v.worst_place_error:.3f} mm (limit {1e3 * spec.place_error_m:g}), "
          f"worst peak contact force {v.worst_peak_force:.2f} N (limit {spec.force_limit_n:g}), "
          f"peak requested torque {v.worst_torque_ratio:.2f} of the limit (margin "
          f"{1 - v.worst_torque_ratio:+.2f}), worst tracking error {1e3 * v.worst_tracking_error:.2f} mm, "
          f"{v.divergences} of {v.scenarios} diverged")
    pe = np.asarray(v.outcome.place_error)
    print(f"  place error over the runs: median {1e3 * np.median(pe):.3f} mm, 95th percentile "
          f"{1e3 * np.percentile(pe, 95):.3f} mm, {int(np.sum(pe > spec.place_error_m))} runs over "
          f"the limit")


if __name__ == "__main__":
    main()
