"""`ragnar plan`: design a pick-and-place plan (design.planning), verify it on held-out pairs
with the deployed sensor chain, compare it with toppra's torque-limited bound, write the plan
file (ragnar-plan/1) and the plots."""

from __future__ import annotations

import datetime
import time
from pathlib import Path

import numpy as np

import ragnar_jax as rj
from design import planning as dp
from ragnar_jax import io, regions, trajectory as tr
from ragnar_jax.types import RobotParams


#: The first line of a plan spec file; the other keys are the fields of design.planning.PlanSpec.
PLAN_SPEC_SCHEMA = "ragnar-plan-spec/1"


def load_spec(path) -> dp.PlanSpec:
    """The plan spec of a TOML file (`schema = "ragnar-plan-spec/1"` and any fields of
    `PlanSpec`), or the default spec for None; ValueError naming the file and what is wrong."""
    if path is None:
        return dp.PlanSpec()
    data = io.read_toml(path)
    if "schema" not in data:
        raise ValueError(f"{path}: not a plan spec (no schema key; expected schema = "
                         f"{PLAN_SPEC_SCHEMA!r} on its first line)")
    schema = data.pop("schema")
    if schema != PLAN_SPEC_SCHEMA:
        hint = " (that is a plan file, from ragnar plan)" if schema == io.PLAN_SCHEMA else ""
        raise ValueError(f"{path}: schema must be {PLAN_SPEC_SCHEMA!r}, got {schema!r}{hint}")
    return dp.PlanSpec.from_dict(data, source=str(path))


def run_plan(params: RobotParams, spec: dp.PlanSpec, out_dir, command: str = "ragnar plan",
             log=print, plots: bool = True) -> dict:
    """`ragnar plan`: design, verify, and write plan.toml and the plots into `out_dir`, whose
    files are replaced together once all are written (a failure or Ctrl-C before then leaves
    it as it was; it is checked before the design starts). Returns the figures and the files."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    with io.staged_output(out) as stage:
        res = _design_and_write(params, spec, stage, command, log, plots)
    files = [out / p.relative_to(stage) for p in res["files"]]
    seconds = time.perf_counter() - t0
    log(f"wrote {', '.join(str(p) for p in files)} in {seconds:.0f} s")
    return {**res, "files": files, "seconds": seconds}


def _design_and_write(params: RobotParams, spec: dp.PlanSpec, out: Path, command: str, log,
                      plots: bool) -> dict:
    """The plan of `spec`, verified; plan.toml and the plots written into `out`."""
    own = dp.make_task(params, spec, spec.pick, spec.place)
    n_vias = len(own.cycle.names) - 9
    train = [own] + dp.random_tasks(params, spec, spec.train_pairs - 1, spec.seed, n_vias)
    log(f"training on {len(train)} pairs x {len(spec.delays_s)} delays x "
        f"{len(spec.payloads_kg)} payloads")
    design = dp.optimise(params, spec, train, log)
    held = dp.random_tasks(params, spec, spec.held_out_pairs, spec.seed + 7919, n_vias)
    # one torque fit for the spec's pair and the held-out ones (one compiled shape)
    plans = dp.fit_to_torque(params, spec, [own] + held, design.scale, design.kp, design.zeta)
    plan = plans[0]
    ver = dp.verify(params, spec, design, [own] + held, plans=plans)
    o = ver.outcome
    per = len(dp.held_out_delays(spec)) * len(spec.held_out_payloads_kg)
    rest = slice(per, None)  # the held-out pairs (the spec's own pair comes first)
    f = lambda x: float(np.max(np.asarray(x)[rest]))  # noqa: E731
    metrics = {"cycle_time_s": float(plan.duration),
               "worst_place_error_m": f(o.place_error), "worst_peak_force_n": f(o.peak_force),
               "peak_torque_over_limit": f(o.peak_torque_ratio),
               "worst_tracking_error_m": f(o.tracking_error),
               "divergences": int(np.sum(np.asarray(o.diverged)[rest])),
               "held_out_pairs": len(held), "force_limit_n": spec.force_limit_n,
               "place_error_limit_m": spec.place_error_m}
    if ver.exact is not None:  # beside them: a controller told the exact delay
        e = ver.exact.outcome
        metrics["exact_delay_worst_place_error_m"] = float(np.max(np.asarray(e.place_error)[rest]))
        metrics["exact_delay_worst_peak_force_n"] = float(np.max(np.asarray(e.peak_force)[rest]))
    try:
        from design.plan import torque_limited_bound

        bound = torque_limited_bound(params, plan.motion, spec.payload_kg)
        metrics["bound_time_s"] = bound.duration
        metrics["bound_ratio"] = metrics["cycle_time_s"] / bound.duration
        # the plan carries any payload up to the heaviest it is designed for: its bound too
        heaviest = torque_limited_bound(params, plan.motion, max(spec.payloads_kg))
        metrics["bound_time_heaviest_s"] = heaviest.duration
        metrics["bound_ratio_heaviest"] = metrics["cycle_time_s"] / heaviest.duration
    except ImportError:  # toppra not installed
        bound = None
    pf = io.PlanFile(plan, tuple(float(d) for d in dp.held_out_delays(spec)),
                     tuple(float(m) for m in spec.held_out_payloads_kg), io.params_digest(params),
                     rj.__version__, datetime.datetime.now(datetime.timezone.utc).isoformat(
                         timespec="seconds"), command, metrics,
                     controller=spec.controller_config(),
                     compensated_delay_s=spec.compensated_delay_s,
                     delay_estimate=spec.delay_estimate())
    io.save_plan(out / "plan.toml", pf, params)
    files = [out / "plan.toml"]
    if plots:
        from design.plan_plots import path_figure, time_figure

        path_figure(params, plan, out / "path.png")
        time_figure(params, plan, o, spec, out / "cycle.png", per)
        files += [out / "path.png", out / "cycle.png"]
    log(f"cycle {metrics['cycle_time_s']:.3f} s"
        + (f", toppra bound {metrics['bound_time_s']:.3f} s (ratio {metrics['bound_ratio']:.2f}); "
           f"at the heaviest design payload {max(spec.payloads_kg):g} kg "
           f"{metrics['bound_time_heaviest_s']:.3f} s (ratio {metrics['bound_ratio_heaviest']:.2f})"
           if bound is not None else ""))
    est = spec.delay_estimate()
    comp = (f"the runner's estimate of the measured delay (actual +- {1e3 * est.error_s:g} ms, "
            f"and a wandering delay)" if est is not None else
            f"the fixed {1e3 * spec.compensated_delay_s:g} ms")
    log(f"held out ({len(held)} pairs x {len(dp.held_out_delays(spec))} delays x "
        f"{len(spec.held_out_payloads_kg)} payloads, quantised, compensating {comp}): worst place error "
        f"{metrics['worst_place_error_m'] * 1e3:.3f} mm (limit {spec.place_error_m * 1e3:g}), "
        f"worst peak force {metrics['worst_peak_force_n']:.2f} N (limit {spec.force_limit_n:g}), "
        f"peak torque {metrics['peak_torque_over_limit']:.2f} of the limit, "
        f"{metrics['divergences']} diverged")
    if ver.exact is not None:
        log(f"  told the exact delay instead: worst place error "
            f"{metrics['exact_delay_worst_place_error_m'] * 1e3:.3f} mm, worst peak force "
            f"{metrics['exact_delay_worst_peak_force_n']:.2f} N")
    return dict(metrics=metrics, plan=plan, design=design, verification=ver, bound=bound, files=files,
                train=train, held=held)
