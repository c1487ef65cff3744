"""The `ragnar tune` and `ragnar sweep` workflows: tune and verify, write the gains file and
the plots (the output folder whole, or not at all), print the table; or score a gains file on
the held-out set."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import numpy as np

import ragnar_jax as rj
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.integrate import has_friction
from ragnar_jax.io import GainsFile, params_digest, save_gains, staged_output, write_atomic
from ragnar_jax.types import AXES

from . import tune_plots
from .spec import TuneSpec
from .tune import (ScenarioSet, delay_estimate, format_table, heldout_delays, metrics_on_set,
                   per_axis, sample_poses, summary_row, training_set, tune, verification_sets,
                   verify)


def gains_file(params, spec: TuneSpec, gains: Gains, heldout: dict, delays, command: str,
               ideal: dict | None = None, mismatch: dict | None = None, smallest_load=None,
               exact: dict | None = None):
    """The gains file of a design: the spec's controller, the delay it compensates (the
    runner's estimate of the delay it measures, or the spec's fixed delay), and where it was
    verified (box, delays, singularity margins, test load); [metrics] holds the held-out
    figures of the deployed chain, with ideal sensors, the delay outside the range and a
    controller told the exact delay beside them."""
    lo = spec.box_lower if spec.box_lower is not None else params.workspace.lower
    hi = spec.box_upper if spec.box_upper is not None else params.workspace.upper
    metrics = {"target_overshoot": np.asarray(spec.target_overshoot, float),
               "worst_abs_error": heldout["worst_abs_error"],
               "mean_abs_error": heldout["mean_abs_error"], "spread": heldout["spread"],
               "divergences": heldout["divergences"],
               "peak_torque_over_limit": heldout["peak_torque_over_limit"]}
    if ideal is not None:
        metrics["ideal_worst_abs_error"] = ideal["worst_abs_error"]
        metrics["ideal_divergences"] = ideal["divergences"]
    if mismatch is not None:
        metrics["mismatch_worst_abs_error"] = mismatch["worst_abs_error"]
    if exact is not None:
        metrics["exact_delay_worst_abs_error"] = exact["worst_abs_error"]
    if smallest_load is not None and np.all(np.isfinite(smallest_load)):
        metrics["smallest_load"] = np.asarray(smallest_load, float)
    return GainsFile(
        gains=gains, control_period_s=spec.control_period_s, delays_s=tuple(delays),
        workspace_lower=tuple(np.asarray(lo, float).tolist()),
        workspace_upper=tuple(np.asarray(hi, float).tolist()),
        params_sha256=params_digest(params), tool_version=rj.__version__,
        created=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), command=command,
        metrics={k: v for k, v in metrics.items() if np.all(np.isfinite(v))},
        controller=spec.controller_config(), compensated_delay_s=spec.compensated_delay_s,
        delay_estimate=delay_estimate(spec), serial_margin=spec.serial_margin, parallel_margin=spec.parallel_margin,
        test_load=tuple(float(abs(w)) for w in spec.wrench))


def _responses(gains: Gains, held: ScenarioSet, m: dict):
    """Recorded step responses of the best and the worst held-out scenario."""
    err = np.where(np.isfinite(m["abs_error"]), m["abs_error"], np.inf)
    picks = [("best", int(np.nanargmin(err))), ("worst", int(np.argmax(np.where(
        np.isfinite(err), err, -1))))]
    traj, start = m["trajectory"], np.asarray(held.scenarios.start_pose)
    runs = []
    for label, i in picks:
        a = held.axis[i]
        dz = np.asarray(traj.pose[i, :, a]) - start[i, a]
        target = held.step[i] / float(np.asarray(gains.kp)[a])
        runs.append((f"{label}: {'xyz'[a] if a < 3 else 'phi'} step at "
                     f"{np.round(start[i], 3).tolist()}, delay "
                     f"{1e3 * held.delay[i]:.1f} ms, OS {100 * m['overshoot'][i]:.1f} %",
                     dz, target))
    return np.asarray(traj.t), runs


def region_text(spec: TuneSpec, params, delays, config: ControllerConfig) -> str:
    """Where gains were checked: box, margins, delays, load, controller and sensor chain."""
    lo = spec.box_lower if spec.box_lower is not None else params.workspace.lower
    hi = spec.box_upper if spec.box_upper is not None else params.workspace.upper
    r = lambda v: np.round(np.asarray(v, float), 4).tolist()  # noqa: E731
    est = delay_estimate(spec)
    comp = ("nothing" if config.structure == "estimate" else
            f"the fixed {1e3 * spec.compensated_delay_s:g} ms" if est is None else
            f"the runner's estimate of the delay it measures: the actual delay +- "
            f"{1e3 * est.error_s:g} ms, and a delay that wanders over the range")
    cutoff = "off" if config.cutoff_hz is None else f"{config.cutoff_hz:g} Hz"
    rounding = ("torque rounded with error feedback" if config.torque_rounding == "error_feedback"
                else "torque rounded to the nearest step")
    chain = (f"quantised (encoder counts, per-mille torque, {rounding})" if spec.quantise
             else "ideal sensors")
    friction = ("no friction compensation" if not config.friction_compensation
                else "the model's friction compensated" if has_friction(params)
                else "friction compensation on (the model has none)")
    return (f"region: box {r(lo)} .. {r(hi)}; serial measure >= {spec.serial_margin}, parallel "
            f">= {spec.parallel_margin}; delays {[round(1e3 * d, 1) for d in delays]} ms, actual "
            f"{1e3 * spec.delay_mismatch_s:g} ms outside the range checked too; load {r(np.abs(spec.wrench))} "
            f"(N, N, N, N m)\ncontroller: {config.structure} (compensating {comp}), velocity "
            f"{config.velocity}, low-pass {cutoff}; {friction}; {chain}")


def axis_table(rows: dict) -> str:
    """Per-axis percentiles of |OS - OS*| (pp), one line per (name, per_axis dict)."""
    lines = [f"{'':22s} {'axis':>4s} {'p50':>7s} {'p90':>7s} {'p99':>7s} {'max':>7s} {'div':>4s}"]
    for name, table in rows.items():
        for ax, row in table.items():
            lines.append(f"{name:22s} {ax:>4s} " + " ".join(
                f"{100 * row[k]:6.2f}p" for k in ("p50", "p90", "p99", "p100"))
                + f" {row['divergences']:4d}")
    return "\n".join(lines)


def run_tune(params, spec: TuneSpec, out: Path, command: str, progress: bool = True) -> dict:
    """`ragnar tune`: design, verify, write gains.toml, tune.json and the plots, print the
    tables; returns the summary written to tune.json."""
    return tune_and_write(params, spec, out, command, progress)[0]


def tune_and_write(params, spec: TuneSpec, out: Path, command: str, progress: bool = True):
    """`run_tune`, returning (the summary, the TuneResult). `out` is checked before the tune
    starts; its files are replaced together once all are written (a failure or Ctrl-C before
    then leaves it as it was)."""
    out = Path(out)
    report = Gains.report()
    with staged_output(out) as stage:
        # the report's gains under today's controller, on the same held-out chain
        res = tune(params, spec, progress=progress, baseline=(report, ControllerConfig()))
        summary, text = write_outputs(params, spec, res, report, command, stage)
    print(text)
    print(f"\nwrote {out / 'gains.toml'} and plots in {out}")
    return summary, res


def write_outputs(params, spec: TuneSpec, res, report: Gains, command: str, folder: Path):
    """Write gains.toml, tune.json and the plots of a tune into `folder`: (the summary, the
    text to print)."""
    base = res.baseline_metrics
    rows = [summary_row("report", report, base),
            summary_row("tuned", res.gains, res.heldout_metrics),
            summary_row("tuned, ideal", res.gains, res.ideal_metrics),
            summary_row(f"tuned, +-{1e3 * spec.delay_mismatch_s:g} ms", res.gains,
                        res.mismatch_metrics)]
    if res.exact_metrics is not None:
        rows.append(summary_row("tuned, exact delay", res.gains, res.exact_metrics))
    delays = sorted(set(res.heldout.delay.tolist()))
    gf = gains_file(params, spec, res.gains, res.heldout_metrics, delays, command,
                    res.ideal_metrics, res.mismatch_metrics, res.smallest_load,
                    res.exact_metrics)
    save_gains(gf, folder / "gains.toml")
    names = ("report gains", f"tuned ({spec.damping_law}, {spec.controller})")
    target = np.asarray(spec.target_overshoot)
    tune_plots.heatmaps(res.heldout.poses, base, res.heldout_metrics, names, target,
                        folder / "heatmap_overshoot.png")
    tune_plots.histogram(base, res.heldout_metrics, names, target,
                         folder / "histogram_overshoot.png")
    tune_plots.loss_curve(res.history, folder / "loss.png")
    tune_plots.overshoot_vs_delay(base, res.heldout_metrics, names, target,
                                  folder / "overshoot_vs_delay.png")
    t, runs = _responses(res.gains, res.heldout, res.heldout_metrics)
    tune_plots.step_responses(t, runs, folder / "step_responses.png")
    axes = {"tuned": per_axis(res.heldout_metrics, spec),
            "tuned, ideal": per_axis(res.ideal_metrics, spec),
            "tuned, delay mismatch": per_axis(res.mismatch_metrics, spec)}
    load = np.asarray(res.smallest_load, float)
    summary = {"rows": rows, "history": res.history, "heldout_scenarios": len(res.heldout.axis),
               "train_scenarios": len(training_set(spec, sample_poses(
                   params, spec, spec.poses, seed=spec.seed)).axis), "per_axis": axes,
               "smallest_load": load.tolist(), "controller": spec.controller,
               "quantise": spec.quantise}
    write_atomic(folder / "tune.json", json.dumps(summary, indent=1, default=float).encode())
    lines = [f"\nheld-out set: {len(res.heldout.axis)} scenarios ({spec.heldout_poses} new poses "
             f"x {len(delays)} delays {[round(1e3 * d, 1) for d in delays]} ms x "
             f"{len(spec.axes)} axes)",
             region_text(spec, params, delays, spec.controller_config()),
             format_table(rows),
             "\n|OS - OS*| per axis over the held-out runs (percentiles, pp):",
             axis_table(axes),
             f"\nsmallest load that holds {100 * spec.hold_tolerance:g} pp on the deployed chain "
             f"(first {min(spec.load_poses, spec.heldout_poses)} held-out poses, scales "
             f"{sorted(set(spec.load_scales) | {1.0})} of the load): "
             f"{np.round(load, 4).tolist()} (N, N, N, N m)"]
    wrench = np.abs(np.asarray(spec.wrench, float))
    for a in spec.axes:
        if not wrench[a] >= load[a]:
            lines.append(f"warning: the {AXES[a]} load {wrench[a]:g} is below the smallest load "
                         f"that holds the target there ({load[a]:g}; inf: none of the tried "
                         f"loads)")
    return summary, "\n".join(lines)


def file_spec(spec: TuneSpec, gf: GainsFile) -> TuneSpec:
    """`spec` with the delay the file compensates: as `ragnar hil` runs it."""
    est = gf.delay_estimate
    if est is None:
        return spec.replace(compensated_delay="fixed", compensated_delay_s=gf.compensated_delay_s)
    return spec.replace(compensated_delay="measured", compensated_delay_s=gf.compensated_delay_s,
                        delay_estimate_error_s=est.error_s, unseen_delay_s=est.unseen_delay_s)


def score_gains_file(params, gf: GainsFile, spec: TuneSpec, progress: bool = True) -> list:
    """Evaluate a gains file as the runner runs it (its controller and the delay it
    compensates, the runner's estimate or its fixed delay) and the report's gains on the spec's
    held-out set and chain, with the file told the exact delay beside it; print the region and
    the table."""
    spec = file_spec(spec, gf)
    train_poses = sample_poses(params, spec, spec.poses, seed=spec.seed)
    config = gf.controller
    ver = verify(params, gf.gains, spec, verification_sets(params, spec, train_poses), config,
                 progress=progress)
    report = metrics_on_set(params, Gains.report(), ver.heldout, spec, ControllerConfig())
    rows = [summary_row("report", Gains.report(), report),
            summary_row("file", gf.gains, ver.deployed),
            summary_row("file, exact delay", gf.gains, ver.exact)]
    print(region_text(spec, params, heldout_delays(spec), config))
    load = "not stated" if gf.test_load is None else np.round(gf.test_load, 4).tolist()
    comp = ("its estimate of the measured delay" if gf.delay_estimate is not None else
            f"{1e3 * gf.compensated_delay_s:g} ms")
    print(f"the file states: delays {[round(1e3 * d, 1) for d in gf.delays_s]} ms, serial >= "
          f"{gf.serial_margin}, parallel >= {gf.parallel_margin}, load {load}, compensated delay "
          f"{comp}")
    print(format_table(rows))
    return rows
