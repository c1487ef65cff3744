"""The `ragnar` command. `ragnar hil ...` is handed to `hil.cli`, imported only then."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _load_params(path):
    from ragnar_jax import default_params
    from ragnar_jax.io import load_params

    return default_params() if path is None else load_params(path)


def cmd_info(args) -> int:
    import numpy as np

    import ragnar_jax as rj
    from ragnar_jax.dynamics import dynamics_terms
    from ragnar_jax.workspace import reachable_poses

    params = _load_params(args.params)
    g, inr, drv = params.geometry, params.inertia, params.drive
    home = np.asarray(args.pose, dtype=float)
    rj.check_reachable(params, home)
    np.set_printoptions(precision=4, suppress=True)
    print(f"Ragnar 3T1R  ({'defaults of MODEL.md' if args.params is None else args.params})")
    print(f"  arms       l_p = {float(g.proximal_length):.3f} m, l_d = {float(g.distal_length):.3f} m")
    for i in range(4):
        print(f"  arm {i + 1}      a = {np.asarray(g.base[i])}  alpha = {np.degrees(g.alpha[i]):6.1f} deg"
              f"  beta = {np.degrees(g.beta[i]):6.1f} deg")
    print(f"  masses     m_p = {float(inr.proximal_mass)} kg, m_d = {float(inr.distal_mass)} kg, "
          f"sub-platforms = {np.asarray(inr.subplatform_mass)} kg, m_e = {float(inr.effector_mass)} kg")
    print(f"  drive      {float(drv.counts_per_rev):.0f} counts/rev, belt {float(drv.belt_ratio):.4f}, "
          f"limit {float(rj.arm_torque_limit(params)):.2f} N m at the arm")
    ik = rj.inverse_kinematics(params, home)
    jac, _, _ = rj.task_jacobian(params, home)
    mass, _, _ = dynamics_terms(params, home, np.zeros(4))
    serial, parallel = rj.singularity_measures(params, home)
    print(f"\nat pose {home.tolist()} (m, m, m, rad):")
    print(f"  theta            = {np.degrees(np.asarray(ik.theta))} deg")
    print(f"  cond(J)          = {np.linalg.cond(np.asarray(jac)):.1f}")
    print(f"  diag(M_z)        = {np.diag(np.asarray(mass))} (kg, kg, kg, kg m^2)")
    print(f"  singularity      serial {float(serial):.3f}, parallel {float(parallel):.3f} (0 = singular)")
    ws = reachable_poses(params)
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    print(f"\nworkspace box {lo.tolist()} .. {hi.tolist()}:")
    print(f"  reachable share  = {100 * ws.share:.1f} % of a {len(ws.poses) / max(ws.share, 1e-12):.0f}-point grid")
    return 0


def cmd_report(args) -> int:
    from design.report import metrics_table, run_journals
    from ragnar_jax.types import AXES

    params = _load_params(args.params)
    report = run_journals(params, args.journal, duration=args.duration, out_dir=args.out,
                          quantise=args.quantise, grid=args.grid, frames=args.frames)
    for n in sorted(k for k in report if isinstance(k, int)):
        print()
        print(metrics_table(report[n]))
    hm = report.get("heatmap")
    if hm is not None:
        import numpy as np

        over = 100 * np.asarray(hm["overshoot"], dtype=float)
        print("\nworkspace map (report gains, z = {:.2f} m, phi = {:g}):".format(hm["z"], hm["phi"]))
        for a, name in enumerate(AXES):
            ok = over[a][np.isfinite(over[a])]
            rng = f"{ok.min():6.1f} .. {ok.max():6.1f} %" if ok.size else "n/a"
            print(f"  {name:>3} step  overshoot {rng} over {ok.size} poses, "
                  f"{int(np.asarray(hm['diverged'])[a].sum())} diverged")
    print(f"\nwrote {len(report['files'])} files to {args.out}")
    return 0


def cmd_draw(args) -> int:
    from design.draw import draw_robot_file

    params = _load_params(args.params)
    path = draw_robot_file(params, args.pose, args.out, view=tuple(args.view))
    print(f"wrote {path}")
    return 0


def spec_from_args(args):
    """The tuning spec of a command: --spec (or the default), with --law and --controller."""
    from design.spec import TuneSpec, load_spec

    spec = TuneSpec() if args.spec is None else load_spec(args.spec)
    if getattr(args, "law", None):
        spec = spec.replace(damping_law=args.law)
    if getattr(args, "controller", None):
        spec = spec.replace(controller=args.controller)
    return spec.check()


def cmd_tune(args) -> int:
    from design.workflow import run_tune

    params = _load_params(args.params)
    spec = spec_from_args(args)
    run_tune(params, spec, Path(args.out), command=" ".join(["ragnar"] + sys.argv[1:]))
    return 0


def cmd_sweep(args) -> int:
    from design.workflow import score_gains_file
    from ragnar_jax.io import load_gains, params_digest

    params = _load_params(args.params)
    gf = load_gains(args.gains)
    if gf.params_sha256 != params_digest(params):
        print(f"note: {args.gains} was designed for other robot parameters "
              f"(sha256 {gf.params_sha256[:12]}...)", file=sys.stderr)
    spec = spec_from_args(args).replace(control_period_s=gf.control_period_s)
    score_gains_file(params, gf, spec)
    return 0


def cmd_identify(args) -> int:
    from design.identify import IdentifyOptions, run_identify

    opts = IdentifyOptions(cutoff_hz=args.cutoff_hz, prefilter_hz=args.prefilter_hz,
                           max_rel_se=args.max_rel_se)
    run_identify(_load_params(args.params), args.signals, Path(args.out),
                 command=" ".join(["ragnar"] + sys.argv[1:]),
                 plots=None if args.plots is None else Path(args.plots), opts=opts)
    return 0


def cmd_plan(args) -> int:
    from design.plan_workflow import load_spec, run_plan

    spec = load_spec(args.spec)
    run_plan(_load_params(args.params), spec, args.out,
             command="ragnar " + " ".join(sys.argv[1:]) if sys.argv[1:] else "ragnar plan")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ragnar_jax.controller import DAMPING_LAWS, STRUCTURES

    parser = argparse.ArgumentParser(prog="ragnar", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print the robot, its kinematics and masses at a pose")
    info.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    info.add_argument("--pose", nargs=4, type=float, default=[0.0, 0.0, -0.45, 0.0],
                      metavar=("X", "Y", "Z", "PHI"), help="pose (m, m, m, rad); default home")
    info.set_defaults(func=cmd_info)
    report = sub.add_parser("report", help="run the report's test journals 9-12, write plots and metrics")
    report.add_argument("--journal", default="all", choices=["9", "10", "11", "12", "all"],
                        help="which journal (default: all)")
    report.add_argument("--out", default="out/report", help="output folder (default: out/report)")
    report.add_argument("--duration", type=float, default=10.0,
                        help="horizon per run in s (default: 10, the report's)")
    report.add_argument("--quantise", action="store_true",
                        help="quantise encoders and torque commands as the drives do")
    report.add_argument("--grid", type=int, default=11,
                        help="start poses per side of the workspace overshoot map (default: 11)")
    report.add_argument("--frames", type=int, default=50, help="frames of the GIF (default: 50)")
    report.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    report.set_defaults(func=cmd_report)
    draw = sub.add_parser("draw", help="draw the robot in 3D at a pose into a PNG")
    draw.add_argument("--pose", nargs=4, type=float, default=[0.0, 0.0, -0.45, 0.0],
                      metavar=("X", "Y", "Z", "PHI"), help="pose (m, m, m, rad); default home")
    draw.add_argument("--out", default="robot.png", help="PNG file (default: robot.png)")
    draw.add_argument("--view", nargs=2, type=float, default=[22.0, -58.0],
                      metavar=("ELEV", "AZIM"), help="view angles in degrees")
    draw.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    draw.set_defaults(func=cmd_draw)
    tune = sub.add_parser("tune", help="design kp and zeta for uniform overshoot; write gains.toml")
    tune.add_argument("--spec", help="tuning spec TOML (default: the built-in spec)")
    tune.add_argument("--law", choices=DAMPING_LAWS,
                      help="damping law (overrides the spec)")
    tune.add_argument("--controller", choices=STRUCTURES,
                      help="controller structure: where the law is evaluated (overrides the spec)")
    tune.add_argument("--out", default="out/tune", help="output folder (default out/tune)")
    tune.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    tune.set_defaults(func=cmd_tune)
    swp = sub.add_parser("sweep", help="evaluate a gains file on the spec's held-out set")
    swp.add_argument("--gains", required=True, help="gains file (schema ragnar-gains/2, or /1)")
    swp.add_argument("--spec", help="tuning spec TOML (default: the built-in spec)")
    swp.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    swp.set_defaults(func=cmd_sweep)
    ident = sub.add_parser("identify", help="fit masses, inertias and friction to signal logs")
    ident.add_argument("--signals", action="append", required=True,
                       help="signal log (.npz) of a run; repeat for several")
    ident.add_argument("--params", help="prior robot parameter TOML (default: the built-in robot)")
    ident.add_argument("--out", required=True, help="identified parameter TOML to write")
    ident.add_argument("--plots", help="folder for the measured/predicted torque plot")
    ident.add_argument("--prefilter-hz", type=float, default=20.0,
                       help="zero-phase low-pass on angles and torques before differentiating "
                            "(default 20 Hz)")
    ident.add_argument("--cutoff-hz", type=float, default=5.0,
                       help="zero-phase low-pass on the torque residual and its Jacobian "
                            "(parallel filtering; default 5 Hz)")
    ident.add_argument("--max-rel-se", type=float, default=0.1,
                       help="largest relative standard error of a fitted parameter (default 0.1)")
    ident.set_defaults(func=cmd_identify)
    plan = sub.add_parser("plan", help="design a pick-and-place plan; write plan.toml and plots")
    plan.add_argument("--spec", help="plan spec TOML (default: the built-in spec, the issue's cycle)")
    plan.add_argument("--out", default="out/plan", help="output folder (default out/plan)")
    plan.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    plan.set_defaults(func=cmd_plan)
    sub.add_parser("hil", help="run the controller on the drives (see `ragnar hil --help`)",
                   add_help=False)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "hil":
        from hil.cli import main as hil_main  # the hardware side, imported only here

        return hil_main(argv[1:])
    args = build_parser().parse_args(argv)
    from ragnar_jax.runtime import setup  # float64, one CPU device per core, compile cache

    setup()
    try:
        return args.func(args)
    except ValueError as err:
        print(f"ragnar {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
