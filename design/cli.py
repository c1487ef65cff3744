"""The `ragnar` command. `ragnar hil ...` is handed to `hil.cli`, imported only then."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

#: The exit codes of every subcommand (`ragnar hil`'s too), shown in each --help.
EXIT_CODES = """exit codes:
  0    done
  1    a failure while running (a file could not be written, the output pipe closed)
  2    refused input (a bad file or option, an --out that cannot be written); nothing written
  130  interrupted (Ctrl-C)"""
STAGED = """
The files of --out are replaced together at the end: a failure or Ctrl-C before then
leaves the folder as it was."""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ragnar-jax")
    except PackageNotFoundError:  # run from a source tree that was never installed
        from ragnar_jax import __version__

        return __version__


def _writable_folder(folder) -> Path:
    """`folder`, created if missing; ValueError naming it if no file can be written there, so
    that a bad --out is refused before the work starts."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder, prefix=".ragnar-probe-"):
            pass
    except OSError as err:
        raise ValueError(f"cannot write to the folder {folder}: {err.strerror or err}") from None
    return folder


def _writable_file(path) -> Path:
    """`path` if a file can be written there (its folder created if missing), else ValueError."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name")
    _writable_folder(path.parent)
    return path


def _creatable(path: Path, file: bool) -> None:
    """ValueError naming `path` unless it (a file, or a folder) could be written, creating nothing:
    the nearest existing folder above it must be writable."""
    if file and path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name")
    if not file and path.exists() and not path.is_dir():
        raise ValueError(f"{path} exists and is not a folder")
    above = path.parent
    while not above.exists():
        above = above.parent
    if not above.is_dir() or not os.access(above, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {path}: {above} is not a writable folder")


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
    print(f"Ragnar 3T1R  ({'the built-in robot, docs/model.md' if args.params is None else args.params})")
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
    _writable_folder(args.out)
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
    out = _writable_file(args.out)
    # drawn under the same name in a temporary folder beside it, then renamed over it: an
    # interrupted or failed drawing leaves the previous file
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.name}.") as tmp:
        os.replace(draw_robot_file(params, args.pose, Path(tmp) / out.name,
                                   view=tuple(args.view)), out)
    print(f"wrote {out}")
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
                           max_rel_se=args.max_rel_se, per_arm_masses=args.per_arm_masses,
                           prior_rel_sd=args.prior_rel_sd,
                           prior_rel_sd_friction=args.prior_rel_sd_friction,
                           max_residual_ratio=args.max_residual_ratio)
    _creatable(Path(args.out), file=True)  # checked before the fit; nothing is created until it ends
    if args.plots is not None:
        _creatable(Path(args.plots), file=False)
    run_identify(_load_params(args.params), args.signals, Path(args.out),
                 command=" ".join(["ragnar"] + sys.argv[1:]),
                 plots=None if args.plots is None else Path(args.plots), opts=opts,
                 write_anyway=args.write_anyway)
    return 0


def cmd_plan(args) -> int:
    from design.plan_workflow import load_spec, run_plan

    spec = load_spec(args.spec)
    run_plan(_load_params(args.params), spec, args.out,
             command="ragnar " + " ".join(sys.argv[1:]) if sys.argv[1:] else "ragnar plan")
    return 0


def cmd_export(args) -> int:
    from design.export import export_signals

    out = _writable_file(args.out)
    rows, columns = export_signals(args.signals, out)
    print(f"wrote {out}: {rows} cycles x {columns} columns")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ragnar_jax.controller import DAMPING_LAWS, STRUCTURES

    parser = argparse.ArgumentParser(
        prog="ragnar", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXIT_CODES + """
`ragnar tune` and `ragnar plan` replace the files of their --out folder together at the end;
`ragnar hil` has the same exit codes (see `ragnar hil --help`).""")
    parser.add_argument("--version", action="version", version=f"ragnar {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help: str, staged: bool = False) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, description=help,
                              epilog=EXIT_CODES + (STAGED if staged else ""),
                              formatter_class=argparse.RawDescriptionHelpFormatter)

    info = command("info", "print the robot, its kinematics and masses at a pose")
    info.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    info.add_argument("--pose", nargs=4, type=float, default=[0.0, 0.0, -0.45, 0.0],
                      metavar=("X", "Y", "Z", "PHI"), help="pose (m, m, m, rad); default home")
    info.set_defaults(func=cmd_info)
    report = command("report", "run the report's test journals 9-12, write plots and metrics")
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
    draw = command("draw", "draw the robot in 3D at a pose into a PNG")
    draw.add_argument("--pose", nargs=4, type=float, default=[0.0, 0.0, -0.45, 0.0],
                      metavar=("X", "Y", "Z", "PHI"), help="pose (m, m, m, rad); default home")
    draw.add_argument("--out", default="robot.png", help="PNG file (default: robot.png)")
    draw.add_argument("--view", nargs=2, type=float, default=[22.0, -58.0],
                      metavar=("ELEV", "AZIM"), help="view angles in degrees")
    draw.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    draw.set_defaults(func=cmd_draw)
    tune = command("tune", "design kp and zeta for uniform overshoot; write gains.toml",
                   staged=True)
    tune.add_argument("--spec", help="tuning spec TOML, schema ragnar-tune-spec/1 (default: the "
                                     "built-in spec)")
    tune.add_argument("--law", choices=DAMPING_LAWS,
                      help="damping law (overrides the spec)")
    tune.add_argument("--controller", choices=STRUCTURES,
                      help="controller structure: where the law is evaluated (overrides the spec)")
    tune.add_argument("--out", default="out/tune", help="output folder (default out/tune)")
    tune.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    tune.set_defaults(func=cmd_tune)
    swp = command("sweep", "evaluate a gains file on the spec's held-out set")
    swp.add_argument("--gains", required=True, help="gains file (schema ragnar-gains/2, or /1)")
    swp.add_argument("--spec", help="tuning spec TOML (default: the built-in spec)")
    swp.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    swp.set_defaults(func=cmd_sweep)
    ident = command("identify", "fit masses, inertias and friction to signal logs")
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
                       help="largest total relative standard error (against max(|value|, floor)) "
                            "of a parameter reported identified (default 0.1)")
    ident.add_argument("--write-anyway", action="store_true",
                       help="write the parameter file even when the logs were not good enough "
                            "(what was not identified keeps its prior; [provenance] lists the "
                            "problems)")
    ident.add_argument("--per-arm-masses", action="store_true",
                       help="fit one proximal and one distal mass per arm (the file holds their "
                            "means)")
    ident.add_argument("--prior-rel-sd", type=float, default=0.3,
                       help="stated uncertainty of the prior's masses and inertias, relative "
                            "(default 0.3)")
    ident.add_argument("--prior-rel-sd-friction", type=float, default=1.0,
                       help="stated uncertainty of the prior's friction, relative to "
                            "max(|prior|, typical scale) (default 1.0)")
    ident.add_argument("--max-residual-ratio", type=float, default=3.0,
                       help="largest per-arm torque residual over the noise floor the encoder "
                            "and torque quantisation imply (default 3)")
    ident.set_defaults(func=cmd_identify)
    plan = command("plan", "design a pick-and-place plan; write plan.toml and plots", staged=True)
    plan.add_argument("--spec", help="plan spec TOML, schema ragnar-plan-spec/1 (default: the "
                                     "built-in spec, the issue's cycle)")
    plan.add_argument("--out", default="out/plan", help="output folder (default out/plan)")
    plan.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    plan.set_defaults(func=cmd_plan)
    export = command("export", "write a signal log (.npz of ragnar hil) as CSV, one row per cycle")
    export.add_argument("--signals", required=True, help="signal log (.npz) of a run")
    export.add_argument("--out", required=True, help="CSV file to write")
    export.set_defaults(func=cmd_export)
    sub.add_parser("hil", help="run the controller on the drives (see `ragnar hil --help`)",
                   add_help=False)
    return parser


def main(argv=None) -> int:
    """`ragnar ARGS`; returns the exit code (`EXIT_CODES`). Without `argv` it is the process's
    own command (sys.argv): then Ctrl-C ends the process at once (see `_interrupted`)."""
    process = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "hil":
        from hil.cli import main as hil_main  # the hardware side, imported only here

        return hil_main(argv[1:])
    name = "ragnar"
    try:
        try:
            args = build_parser().parse_args(argv)
        finally:  # --help or --version into a closed pipe fails here, not at the exit's flush
            sys.stdout.flush()
        name = f"ragnar {args.command}"
        from ragnar_jax.runtime import setup  # float64, one CPU device per core, compile cache

        setup()
        code = args.func(args)
        sys.stdout.flush()
        return code
    except BrokenPipeError:  # the reader left (`ragnar info | head`): nothing more to say
        _stdout_to_devnull()
        return 1
    except KeyboardInterrupt:
        return _interrupted(name, process)
    except ValueError as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # after the checks of the input: a failure while running
        print(f"{name}: error: {_os_error_text(err)}", file=sys.stderr)
        return 1


def _os_error_text(err: OSError) -> str:
    """One line naming the file: 'out/.tune.staging-x/loss.png: No space left on device'."""
    if err.filename is None:
        return str(err)
    files = f"{err.filename}" + (f" -> {err.filename2}" if err.filename2 is not None else "")
    return f"{files}: {err.strerror or err}"


def _stdout_to_devnull() -> None:
    """Point stdout's descriptor at /dev/null, so that the interpreter's flush at exit does not
    fail again on the closed pipe (as the Python docs on SIGPIPE advise)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a file (a test's capture)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def _interrupted(name: str, process: bool) -> int:
    """Ctrl-C: one line, exit code 130. As the process's command it exits at once: an
    interpreter shutdown would wait for threads still compiling beside the work (ragnar tune's)
    and can crash in XLA while they run; every staged output was already discarded."""
    print(f"{name}: interrupted", file=sys.stderr)
    if process:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass  # a closed pipe: nothing left to tell
        os._exit(130)
    return 130


if __name__ == "__main__":
    sys.exit(main())
