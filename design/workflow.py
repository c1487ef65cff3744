"""The `ragnar tune` and `ragnar sweep` workflows: tune and verify, write the gains file and
the plots, print the table; or score a gains file on the held-out set."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import numpy as np

import ragnar_jax as rj
from ragnar_jax.controller import Gains
from ragnar_jax.io import GainsFile, params_digest, save_gains

from . import tune_plots
from .spec import TuneSpec
from .tune import (ScenarioSet, format_table, heldout_set, metrics_on_set, sample_poses, summary_row,
                   tune)


def gains_file(params, spec: TuneSpec, gains: Gains, heldout: dict, delays, command: str):
    lo = spec.box_lower if spec.box_lower is not None else params.workspace.lower
    hi = spec.box_upper if spec.box_upper is not None else params.workspace.upper
    return GainsFile(
        gains=gains, control_period_s=spec.control_period_s, delays_s=tuple(delays),
        workspace_lower=tuple(np.asarray(lo, float).tolist()),
        workspace_upper=tuple(np.asarray(hi, float).tolist()),
        params_sha256=params_digest(params), tool_version=rj.__version__,
        created=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), command=command,
        # the held-out poses were drawn above these margins, with this load: the runner holds to them
        serial_margin=float(spec.serial_margin), parallel_margin=float(spec.parallel_margin),
        test_load=tuple(abs(float(w)) for w in spec.wrench) if all(spec.wrench) else None,
        metrics={"target_overshoot": np.asarray(spec.target_overshoot, float),
                 "worst_abs_error": heldout["worst_abs_error"],
                 "mean_abs_error": heldout["mean_abs_error"], "spread": heldout["spread"],
                 "divergences": heldout["divergences"],
                 "peak_torque_over_limit": heldout["peak_torque_over_limit"]})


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


def run_tune(params, spec: TuneSpec, out: Path, command: str, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    res = tune(params, spec, progress=progress)
    report = Gains.report()
    base = metrics_on_set(params, report, res.heldout, spec)
    rows = [summary_row("report", report, base), summary_row("tuned", res.gains, res.heldout_metrics)]
    delays = sorted(set(res.heldout.delay.tolist()))
    gf = gains_file(params, spec, res.gains, res.heldout_metrics, delays, command)
    save_gains(gf, out / "gains.toml")
    names = ("report gains", f"tuned ({spec.damping_law})")
    target = np.asarray(spec.target_overshoot)
    tune_plots.heatmaps(res.heldout.poses, base, res.heldout_metrics, names, target,
                        out / "heatmap_overshoot.png")
    tune_plots.histogram(base, res.heldout_metrics, names, target, out / "histogram_overshoot.png")
    tune_plots.loss_curve(res.history, out / "loss.png")
    tune_plots.overshoot_vs_delay(base, res.heldout_metrics, names, target,
                                  out / "overshoot_vs_delay.png")
    t, runs = _responses(res.gains, res.heldout, res.heldout_metrics)
    tune_plots.step_responses(t, runs, out / "step_responses.png")
    summary = {"rows": rows, "history": res.history, "heldout_scenarios": len(res.heldout.axis),
               "train_scenarios": len(res.train_metrics["axis"])}
    (out / "tune.json").write_text(json.dumps(summary, indent=1, default=float))
    print(f"\nheld-out set: {len(res.heldout.axis)} scenarios ({spec.heldout_poses} new poses x "
          f"{len(delays)} delays {[round(1e3 * d, 1) for d in delays]} ms x {len(spec.axes)} axes)")
    print(format_table(rows))
    print(f"\nwrote {out / 'gains.toml'} and plots in {out}")
    return summary


def score_gains_file(params, gains: Gains, spec: TuneSpec, progress: bool = True) -> list:
    """Evaluate gains (and the report's) on the spec's held-out set and print the table."""
    train_poses = sample_poses(params, spec, spec.poses, seed=spec.seed)
    held = heldout_set(params, spec, train_poses)
    rows = [summary_row("report", Gains.report(), metrics_on_set(params, Gains.report(), held, spec)),
            summary_row("file", gains, metrics_on_set(params, gains, held, spec, progress=progress))]
    print(format_table(rows))
    return rows
