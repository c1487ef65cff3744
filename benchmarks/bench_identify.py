"""`ragnar identify` on the virtual Ragnar: recovery of hidden parameters, honesty on logs
that cannot determine them, held-out prediction, and wall time (printed).

    python benchmarks/bench_identify.py [--out out/bench_identify] [--skip-retune | --honesty-only]

The virtual robot is built from a hidden perturbed parameter set (seeded): masses and
inertias each off by up to +-30 %, a 0.2 kg payload, Coulomb friction 0.02-0.05 N m and
viscous friction 0.005-0.03 N m s/rad per arm, each arm different. The nominal parameters
are the prior and the controller's model. Logs are multi-sine excitations (design.excitation)
run in closed loop with quantised encoders and per-mille torques, 20 s at 1 ms each.
The timed figure is the CLI path (read the log, identify, write the file) on one 20 s log,
compilation included (no persistent cache).

The honesty table runs every kind of log the issue names, with the nominal prior and with a
prior 1.5 x the default (masses and inertias): logs with motion (clean, one count of encoder
jitter on 10 % of the samples, a torque acting one cycle late) must give masses and inertias
within 5 % and friction within 10 %; logs that cannot determine the robot (no motion, an
encoder zero 100 counts off, per-arm masses the model lacks) must report nothing outside its
3-sigma interval as identified and end not good enough (the command's exit code 2); the
identified values must not move with the prior. Payloads whose centre of mass sits 20 mm off
or down the tool axis are listed too: the model has no effector centre of mass apart from the
tool offset; off the axis the fit check catches it, down the axis the sub-platform and
effector masses can absorb it (see the table).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import ragnar_jax as rj  # noqa: E402
from design.excitation import simulate_log  # noqa: E402
from ragnar_jax.excitation import ExcitationSpec, reference  # noqa: E402
from design.excitation import prescribed_log, with_encoder_jitter, with_encoder_offset  # noqa: E402
from design.identify import (IdentifyOptions, NotGoodEnough, identify, true_values,  # noqa: E402
                             prepare, predicted_torques, run_identify)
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
            lines.append(f"  {name:<30}{truth[j]:12.5g}{rep.value[j]:12.5g}   not identified, "
                         f"kept prior")
    return "\n".join(lines), worst


#: Per-arm mass offsets (kg: proximal arms 1-4, distal arms 1-4) of the per-arm log.
ARM_MASS_OFFSETS = np.array([0.03, -0.02, 0.0, 0.01, -0.02, 0.0, 0.025, 0.0])


truth_of = true_values  # the hidden values a fit should find


def scaled_prior(params, factor):
    inr = params.inertia
    keys = ("proximal_mass", "proximal_inertia", "distal_mass", "subplatform_mass",
            "effector_mass", "effector_inertia")
    return params._replace(inertia=inr._replace(
        **{k: factor * np.asarray(getattr(inr, k)) for k in keys}))


def honesty_logs(out: Path, prior, hidden, spec) -> list:
    """(label, path, has motion, truth offsets, options) of every kind of log in the table."""
    logs = []

    def add(label, arrays, meta, moving, offsets=np.zeros(8), opts=IdentifyOptions()):
        path = out / f"honesty_{len(logs)}.npz"
        save_signals(path, arrays, meta)
        logs.append((label, path, moving, offsets, opts))

    arrays, meta = simulate_log(hidden, prior, spec.replace(seed=0))
    add("clean", arrays, meta, True)
    add("jitter (1 count on 10 %)", with_encoder_jitter(arrays, meta, 0.1, seed=5), meta, True)
    add("offset (arm 2, 100 counts)", with_encoder_offset(arrays, meta, 1, 100), meta, False)
    add("delay (one cycle, in delay_s)", *simulate_log(hidden, prior, spec.replace(seed=3),
                                                       delay_s=spec.period_s), True)
    add("static (amplitude 0)", *simulate_log(hidden, prior, spec.replace(
        seed=2, amplitude=(0.0, 0.0, 0.0, 0.0))), False)
    ref = reference(spec, spec.times())
    per_arm = prescribed_log(hidden, ref, spec.period_s, arm_mass_offsets=ARM_MASS_OFFSETS)
    add("per-arm masses", *per_arm, False, ARM_MASS_OFFSETS)
    add("per-arm masses, per_arm_masses option", *per_arm, True, ARM_MASS_OFFSETS,
        IdentifyOptions(per_arm_masses=True))
    for label, shift in (("payload CoM 20 mm off the tool axis", (0.0, 0.02, 0.0)),
                         ("payload CoM 20 mm down the tool axis", (0.0, 0.0, -0.02))):
        payload = hidden._replace(geometry=hidden.geometry._replace(
            tool=np.asarray(hidden.geometry.tool) + np.array(shift)))
        add(label, *simulate_log(payload, prior, spec.replace(seed=0)), False)
    return logs


def exit_code(prior, path, out: Path, opts) -> int:
    """The exit code `ragnar identify` gives on this log (2: not good enough)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            run_identify(prior, [path], out / "honesty.toml", command="bench", opts=opts)
    except NotGoodEnough:
        return 2
    return 0


def honesty_table(out: Path, prior, hidden, spec) -> None:
    """Per log: what is identified, how far off, and whether the answer follows the prior."""
    t0 = time.perf_counter()
    logs = honesty_logs(out, prior, hidden, spec)
    print(f"\nhonesty logs: {len(logs)} of {spec.duration_s:g} s ({time.perf_counter() - t0:.0f} s)")
    print(f"  {'log':<40}{'ids':>5}{'worst m/I':>11}{'worst fr':>10}{'>3 se':>7}{'fit/floor':>11}"
          f"{'prior 1.5x':>12}{'exit':>6}")
    details = []
    for label, path, moving, offsets, opts in logs:
        sig = load_signals(path, drive=prior.drive)
        rep, _ = identify(prior, [sig], opts)
        rep15, _ = identify(scaled_prior(prior, 1.5), [sig], opts)
        truth = truth_of(hidden, rep.names, offsets)
        ok = rep.identifiable
        err = np.abs(rep.value - truth) / np.abs(truth)
        friction = np.array([n.startswith("friction") for n in rep.names])
        worst_i = float(np.max(err[ok & ~friction], initial=0.0))
        worst_f = float(np.max(err[ok & friction], initial=0.0))
        outside = int(np.sum(ok & (np.abs(rep.value - truth) > 3 * rep.std_error)))
        both = ok & rep15.identifiable
        shift = np.abs(rep.value - rep15.value) / np.maximum(rep.std_error, rep15.std_error)
        shift_text = f"{np.max(shift[both]):.1e} se" if both.any() else "none both"
        code = exit_code(prior, path, out, opts)
        print(f"  {label:<40}{int(ok.sum()):>3}/{ok.size:<2}{100 * worst_i:9.2f} %"
              f"{100 * worst_f:8.2f} %{outside:>7}{np.max(rep.residual_ratio):10.2f}x"
              f"{shift_text:>12}{code:>6}", flush=True)
        details.append((label, rep, truth, moving))
    print("  (ids: identified / candidates; worst: of the identified against the truth; >3 se: "
          "identified values outside their 3-sigma interval; fit/floor: worst arm, allowed 3x; "
          "prior 1.5x: largest shift of a value identified with both priors; exit: 2 = not good "
          "enough)")
    for label, rep, truth, _ in details:
        print(f"\n  {label}: true vs identified")
        for j, name in enumerate(rep.names):
            status = ("identified" if rep.identifiable[j] else
                      "selected, fit rejected" if rep.selected[j] else "not identified")
            print(f"    {name:<32}{truth[j]:12.5g}{rep.value[j]:12.5g} +- {rep.std_error[j]:<10.2g}"
                  f"{100 * (rep.value[j] - truth[j]) / truth[j]:+9.2f} %  {status}")
        for c in rep.combinations:
            idx = [rep.names.index(n) for n in c.names]
            print(f"    determined: {c.describe()}  (truth {c.coefficients @ truth[idx]:.5g})")
        for line in rep.problems():
            print(f"    ! {line}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/bench_identify")
    ap.add_argument("--skip-retune", action="store_true",
                    help="leave out the re-tuning comparison (minutes) and the virtual-Ragnar logs")
    ap.add_argument("--honesty-only", action="store_true", help="only the honesty table")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prior = rj.default_params()
    hidden = hidden_params(prior)
    spec = ExcitationSpec(duration_s=20.0)
    if args.honesty_only:
        honesty_table(out, prior, hidden, spec)
        return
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
                 plots=None, write_anyway=True)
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

    honesty_table(out, prior, hidden, spec)
    if args.skip_retune:
        return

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
