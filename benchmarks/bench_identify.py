"""`ragnar identify` on the virtual Ragnar: recovery of hidden parameters, held-out
prediction, and wall time (printed).

    python benchmarks/bench_identify.py [--out out/bench_identify]

The virtual robot is built from a hidden perturbed parameter set (seeded): masses and
inertias each off by up to +-30 %, a 0.2 kg payload, Coulomb friction 0.02-0.05 N m and
viscous friction 0.005-0.03 N m s/rad per arm, each arm different. The nominal parameters
are the prior and the controller's model. Logs are multi-sine excitations (design.excitation)
run in closed loop with quantised encoders and per-mille torques, 20 s at 1 ms each.
The timed figure is the CLI path (read the log, identify, write the file) on one 20 s log,
compilation included (no persistent cache).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import ragnar_jax as rj  # noqa: E402
from design.excitation import simulate_log  # noqa: E402
from ragnar_jax.excitation import ExcitationSpec  # noqa: E402
from design.identify import IdentifyOptions, identify, prepare, predicted_torques, run_identify  # noqa: E402,E501
from ragnar_jax import identification as idn  # noqa: E402
from ragnar_jax.io import load_params, load_signals, save_signals  # noqa: E402


def hidden_params(params, seed=0):
    rng = np.random.default_rng(seed)
    inr, f = params.inertia, params.friction
    scale = lambda x: np.asarray(x) * rng.uniform(0.7, 1.3, np.shape(x))  # noqa: E731
    return params._replace(
        inertia=inr._replace(effector_mass=scale(inr.effector_mass) + 0.2,  # 0.2 kg payload
                             subplatform_mass=scale(inr.subplatform_mass),
                             effector_inertia=scale(inr.effector_inertia),
                             proximal_mass=scale(inr.proximal_mass),
                             proximal_inertia=scale(inr.proximal_inertia),
                             distal_mass=scale(inr.distal_mass)),
        friction=f._replace(coulomb=rng.uniform(0.02, 0.05, 4),
                            viscous=rng.uniform(0.005, 0.03, 4)))


def recovery_table(rep, hidden):
    truth = idn.values_of(hidden, rep.names)
    lines, worst = [], {"inertial": 0.0, "friction": 0.0}
    for j, name in enumerate(rep.names):
        err = 100 * (rep.value[j] - truth[j]) / truth[j]
        if rep.identifiable[j]:
            kind = "friction" if name.startswith("friction") else "inertial"
            worst[kind] = max(worst[kind], abs(err))
            lines.append(f"  {name:<30}{truth[j]:12.5g}{rep.value[j]:12.5g}{err:+9.2f} %"
                         f"  ({abs(rep.value[j] - truth[j]) / rep.std_error[j]:.1f} se)")
        else:
            lines.append(f"  {name:<30}{truth[j]:12.5g}{rep.value[j]:12.5g}   unidentifiable, "
                         f"kept prior")
    return "\n".join(lines), worst


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/bench_identify")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prior = rj.default_params()
    hidden = hidden_params(prior)
    spec = ExcitationSpec(duration_s=20.0)
    t0 = time.perf_counter()
    paths = {}
    for name, seed in (("run0", 0), ("run1", 1), ("heldout", 7)):
        arrays, meta = simulate_log(hidden, prior, spec.replace(seed=seed))
        paths[name] = out / f"{name}.npz"
        save_signals(paths[name], arrays, meta)
    print(f"virtual logs: 3 x {spec.duration_s:g} s at {1e3 * spec.period_s:g} ms "
          f"({time.perf_counter() - t0:.1f} s to simulate)")

    t0 = time.perf_counter()
    run_identify(prior, [paths["run0"]], out / "identified_1log.toml", command="bench",
                 plots=None)
    wall_1 = time.perf_counter() - t0
    print(f"\nwall time of identify (read, fit, write) on one 20 s log at 1 ms, compile "
          f"included: {wall_1:.1f} s (target <= 120 s)")

    logs = [load_signals(paths[k], drive=prior.drive) for k in ("run0", "run1")]
    t0 = time.perf_counter()
    rep2, _ = identify(prior, logs)
    print(f"identify on two 20 s logs: {time.perf_counter() - t0:.1f} s")
    rep1, _ = identify(prior, logs[:1])
    for label, rep in (("one 20 s log", rep1), ("two 20 s logs", rep2)):
        table, worst = recovery_table(rep, hidden)
        print(f"\nrecovered vs hidden, {label}:\n  {'parameter':<30}{'hidden':>12}"
              f"{'identified':>12}{'error':>11}\n{table}")
        print(f"  worst error of the identifiable: {worst['inertial']:.2f} % (masses, "
              f"inertias; target 5 %), {worst['friction']:.2f} % (friction; target 10 %)")
        print(f"  torque residual RMS {1e3 * rep.rms_prior_nm:.2f} mN m (prior) -> "
              f"{1e3 * rep.rms_fit_nm:.2f} mN m; {rep.solver}")

    t0 = time.perf_counter()
    hil_logs = [load_signals(hil_virtual_log(out, hidden, seed), drive=prior.drive) for seed in (0, 1)]
    print(f"\nvirtual Ragnar logs (ragnar hil --excite --virtual, lockstep): 2 x 20 s "
          f"({time.perf_counter() - t0:.1f} s)")
    rep_hil, _ = identify(prior, hil_logs)
    table, worst = recovery_table(rep_hil, hidden)
    print(f"recovered vs hidden, two virtual-Ragnar logs:\n{table}")
    print(f"  worst error of the identifiable: {worst['inertial']:.2f} % (masses, inertias; target 5 %), "
          f"{worst['friction']:.2f} % (friction; target 10 %)")
    print(f"  torque residual RMS {1e3 * rep_hil.rms_prior_nm:.2f} mN m (prior) -> "
          f"{1e3 * rep_hil.rms_fit_nm:.2f} mN m; {rep_hil.solver}")

    print("\nre-tuned gains on the hidden robot (model identified from one 20 s offline log):")
    retune_comparison(prior, load_params(out / "identified_1log.toml"), hidden)

    identified = rep2.params
    assert load_params(out / "identified_1log.toml") is not None  # the file reads back
    held = load_signals(paths["heldout"], drive=prior.drive)
    part = prepare(prior, held, IdentifyOptions())
    tau = np.asarray(part.tau)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    print(f"\nheld-out run (another excitation, seed 7), torque prediction RMS: nominal "
          f"{1e3 * rms(tau - predicted_torques(prior, part)):.2f} mN m, identified "
          f"{1e3 * rms(tau - predicted_torques(identified, part)):.2f} mN m")
    # arm angles: the same excitation and controller on a plant with each model, against
    # the hidden robot's log
    theta_true = held.theta
    floor = 2 * np.pi / float(prior.drive.counts_per_rev * prior.drive.belt_ratio) / np.sqrt(12)
    for label, model in (("nominal", prior), ("identified", identified)):
        arrays, _ = simulate_log(model, prior, spec.replace(seed=7))
        print(f"held-out arm-angle RMS error, plant = {label:<10} model: "
              f"{1e3 * rms(arrays['theta'] - theta_true):.4f} mrad "
              f"({rms(arrays['theta'] - theta_true) / floor:.1f} x the quantisation floor "
              f"{1e3 * floor:.4f} mrad)")


def retune_comparison(prior, identified, hidden, spec=None) -> None:
    """Gains tuned on the nominal and on the identified model, each run by a controller that
    uses its own model (its friction compensated, the spec's default), on the hidden robot:
    worst |OS - OS*| over a held-out set."""
    from design.spec import TuneSpec
    from design.tune import scenario_metrics, tune
    from ragnar_jax.sweep import sweep

    spec = spec or TuneSpec(poses=4, heldout_poses=16, steps=15)
    for label, model in (("nominal", prior), ("identified", identified)):
        t0 = time.perf_counter()
        res = tune(model, spec, progress=False)
        held = res.heldout
        # the controller the gains were designed for (structure, velocity low-pass), on its own model
        traj = sweep(hidden, res.gains, held.scenarios, controller_params=model,
                     config=spec.controller_config())
        os_, _, _, div = (np.asarray(x) for x in scenario_metrics(
            hidden, traj, held.scenarios.start_pose, held.axis, held.step, np.asarray(res.gains.kp)))
        err = np.abs(os_ - np.asarray(spec.target_overshoot)[held.axis])
        ok = ~div
        worst = float(np.max(err[ok])) if ok.any() else float("inf")
        own = res.heldout_metrics["worst_abs_error"]
        print(f"gains tuned on the {label:<10} model: on the hidden robot worst |OS - OS*| "
              f"{100 * worst:.2f} pp, {int(div.sum())} of {div.size} diverged (on its own model "
              f"{100 * own:.2f} pp; {time.perf_counter() - t0:.0f} s; target "
              f"{100 * spec.hold_tolerance:g} pp, none diverged)", flush=True)


def hil_virtual_log(out: Path, hidden, seed: int) -> Path:
    """A 20 s excitation through `ragnar hil --excite --virtual` (lockstep): the virtual drives,
    their torque slope and the CAN loop, on a robot of the hidden parameters."""
    from hil.cli import main as hil_main
    from ragnar_jax.io import save_params

    save_params(hidden, out / "hidden.toml")
    spec = out / f"excite{seed}.toml"
    spec.write_text(f'schema = "ragnar-excite/1"\nduration_s = 20.0\nseed = {seed}\n')
    log = out / f"hil{seed}.npz"
    code = hil_main(["--excite", str(spec), "--virtual", "--virtual-params", str(out / "hidden.toml"),
                     "--signals", str(log)])
    if code != 0:
        raise SystemExit(f"ragnar hil --excite failed (exit {code})")
    return log


if __name__ == "__main__":
    main()
