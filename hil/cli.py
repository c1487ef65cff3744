"""``ragnar hil``: run designed gains on the robot's drives, or on the virtual Ragnar.

    ragnar hil (--gains gains.toml | --excite excite.toml | --plan plan.toml [--tracking-bound X Y Z PHI])
               [--interface socketcan --channel can0 --bitrate 1000000 | --virtual [--virtual-params P]]
               [--duration 10] [--period-ms MS] [--dry-run] [--log run.blf] [--signals run.npz]
               [--params robot.toml] [--force] [--wrench FX FY FZ MPHI] [--wrench-at S]
               [--node-ids 1 2 3 4] [--realtime] [--virtual-delay-ms D [--virtual-jitter-ms J]]
               [--velocity-cutoff-hz HZ] [--compensated-delay-ms MS]

The controller is the gains file's (``[controller]``: structure, velocity source and low-pass,
compensated delay, friction compensation with the ``--params`` model's friction, the torque rounding: with
``error_feedback`` the residual of each per-mille rounding goes into the next request); ``--velocity-cutoff-hz`` and
``--compensated-delay-ms`` override it, with a
warning that the run is not the verified design. The runner enforces the file's validity: the
workspace box, the singularity margins (a pose estimate below them trips, a start pose below
them is never enabled) and, on paced runs, the verified delays (the measured SYNC-to-torque
delay's median over the last ``SafetyConfig.delay_window_cycles`` cycles outside [min, max] of
the file's delays trips; more than ``SafetyConfig.delay_warn_s`` from the compensated delay warns).

``--excite SPEC`` (``schema = "ragnar-excite/1"``, the fields of
``ragnar_jax.excitation.ExcitationSpec``) runs an identification excitation instead of holding a
pose: the spec's stiff gains follow its multi-sine from its centre, where the robot must stand
(the virtual one starts there), for the spec's duration; its reference is checked against the
workspace box and the spec's singularity margins before anything is sent. ``ragnar identify``
reads the signal log (``--signals``).

``--plan PLAN`` (``schema = "ragnar-plan/1"``, from ``ragnar plan``) runs a pick-and-place cycle:
the plan is loaded and checked (``ragnar_jax.io.load_plan``: schema, timing, workspace box,
singularity margins) before a frame is sent, sampled at the run's period (which must be the
plan's), and each cycle streams the reference pose and velocity, the model feedforward and the
phase's kp and zeta to the tracking controller (``hil.plan``). The robot must stand within
``hil.excite.START_TOLERANCE`` (and the tracking bound) of the plan's first waypoint (the virtual
one starts there); the run does not move it there. Beside the gains file's checks, the estimate more than the tracking
bound from the cycle's reference trips (``--tracking-bound``, else from the plan file's worst
tracking error, see ``hil.plan.tracking_bound``). The virtual robot presses on the plan's object
and carries its part; at the end the place error and the peak contact force read from the
signal log are printed beside the offline simulation and the plan file's own figures.

Everything is checked before a frame is sent: the gains file must parse, be as ``ragnar tune``
verified it (``GainsFile.edited``; a plan file as ``ragnar plan`` did), run at its own control
period (``--period-ms``, if given, must equal it) and have the robot parameters (sha256) of
``--params`` (``--force`` runs an edited file or other parameters anyway, with a warning); the
start pose must lie inside the file's singularity margins (the virtual robot starts at home, or at
the nearest pose that clears them, see ``start_pose_inside``); the folders of ``--log`` and
``--signals`` are created if missing and must be writable. The signal log is written atomically,
with the run's provenance in its meta (``provenance_meta``); if it cannot be written where asked,
it goes to the system temp folder and the summary says where. Exit codes: 0 a clean run, 1 a safety
trip or an error during the run (drives disabled either way), 2 refused before any torque was sent,
130 stopped by Ctrl-C / SIGINT / SIGTERM (drives disabled, logs complete).

Without ``--virtual`` or ``--interface`` the bus comes from python-can's own configuration
(``~/.canrc``, ``CAN_INTERFACE`` ...). ``--virtual`` runs the virtual Ragnar (``hil.virtual``
around ``hil.model.RagnarPlant``) on a private python-can virtual bus, in lockstep unless
``--realtime`` (then the drives run in a second process, ``hil.pipebus``), applies the wrench
step and prints the overshoot read from the signal log next to the offline ``simulate`` of the
same scenario. In lockstep the runner's clock is the emulator's plant time (``hil.virtual.LockstepClock``),
so what it measures is deterministic; ``--virtual-delay-ms D [--virtual-jitter-ms J]`` makes the
virtual bus apply each cycle's torque D (+- J) ms after its SYNC, as a loaded bus and a slow host
would (the runner measures D less the file's unseen delay, which the bus adds after the host sent
the frame), and the offline ``simulate`` applies the same delay to the torque and compensates the
tau_c the runner logged each cycle (``compensated_delay_s`` in the signal log, with a file that says
compensated_delay = "measured").
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import io
import math
import os
import shlex
import sys
import tempfile
import uuid
from pathlib import Path

import numpy as np

LOG_SUFFIXES = (".asc", ".blf", ".log")
DEFAULT_WRENCH = (0.2, 0.0, 0.0, 0.0)
# The virtual robot's default start: the first pose of an x/y grid about home (z and phi of home),
# nearest first, whose measures are START_HEADROOM times the file's margins and stay above the
# margins over the wrench step's path (to STEP_OVERSHOOT times the static deflection).
START_HEADROOM = 1.3
STEP_OVERSHOOT = 1.5
START_GRID_STEP_M = 0.01
START_GRID_RADIUS_M = 0.1


class Refused(Exception):
    """The run cannot start; nothing has been sent. Exit code 2."""

    suffix = "nothing was sent"


class NotEnabled(Refused):
    """The drives were brought up, but not enabled: no torque was sent. Exit code 2."""

    suffix = "the drives were not enabled, no torque was sent"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ragnar hil", description="Run designed gains on the robot's drives, or on the virtual Ragnar.",
        epilog="exit codes: 0 a clean run, 1 a safety trip or an error at run time, or a signal log that could not "
               "be written where asked (drives disabled; the summary and the logs are kept), 2 refused input (before "
               "any torque was sent), 130 stopped by Ctrl-C / SIGINT / SIGTERM. See the README, section \"Running on "
               "the robot\".")
    task = p.add_mutually_exclusive_group(required=True)
    task.add_argument("--gains", help="gains file (schema ragnar-gains/2 or /1, from `ragnar tune`): hold a pose")
    task.add_argument("--excite", metavar="SPEC",
                      help="excitation spec (schema ragnar-excite/1): run an identification excitation")
    task.add_argument("--plan", help="plan file (schema ragnar-plan/1, from `ragnar plan`): run its pick-and-place "
                                     "cycle, streaming the reference and the impedance schedule")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--virtual", action="store_true", help="run the virtual Ragnar instead of the drives")
    where.add_argument("--interface", help="python-can interface (socketcan, pcan, kvaser, ...); default: "
                                           "python-can's configuration")
    p.add_argument("--channel", help="python-can channel (can0, PCAN_USBBUS1, ...)")
    p.add_argument("--bitrate", type=int, help="bit rate, bit/s (default: the interface's configuration; the "
                                               "bus-time model assumes 1000000)")
    p.add_argument("--duration", type=float, help="run time, s (default 10; with --excite, the spec's)")
    p.add_argument("--period-ms", type=float, metavar="MS",
                   help="control period, ms (default: the gains, plan or excitation file's; given, it must equal it)")
    p.add_argument("--dry-run", action="store_true", help="drives stay SWITCHED ON, zero torque is sent")
    p.add_argument("--log", help="every CAN frame, format by suffix: .asc, .blf or .log (missing folders are "
                                 "created, as mkdir -p; checked writable before anything is sent)")
    p.add_argument("--signals", help="signal log (.npz): t, counts, pose estimate, torques, timing, and where the run "
                                     "came from (meta_*); written atomically (missing folders are created, as "
                                     "mkdir -p; if it cannot be written, it goes to the system temp folder)")
    p.add_argument("--params", help="robot parameter TOML (default: the built-in robot)")
    p.add_argument("--force", action="store_true", help="run, with a warning, although the gains (or plan) file "
                                                         "was designed for other robot parameters, or was edited "
                                                         "after ragnar tune (ragnar plan) verified it")
    p.add_argument("--node-ids", type=int, nargs=4, default=[1, 2, 3, 4], metavar="ID",
                   help="CANopen node ids of arms 1..4 (default 1 2 3 4)")
    p.add_argument("--zero-offset-counts", type=int, nargs=4, default=[0, 0, 0, 0], metavar="N",
                   help="position actual (counts) of each arm at theta = 0 (default 0 0 0 0)")
    p.add_argument("--rpdo", choices=("torque", "combined"), default="torque",
                   help="RPDO1 layout: torque only, 2 B, with the controlword in RPDO2 when it changes (default; "
                        "0.74 / 0.90 ms of bus time per cycle at 1 Mbit/s), or torque + controlword, 4 B, every "
                        "cycle (0.81 / 0.98 ms)")
    p.add_argument("--busy-wait", action="store_true",
                   help="the loop never sleeps: it spins between cycles and polls for the TPDOs (the lowest "
                        "jitter; it takes a CPU core, so pin the process to one, e.g. taskset -c 3)")
    p.add_argument("--velocity-cutoff-hz", type=float, metavar="HZ",
                   help="override the gains file's first-order low-pass on the velocity estimate, Hz; 0 is off "
                        "(default: the file's; an override warns that the run differs from the verified design)")
    p.add_argument("--compensated-delay-ms", type=float, metavar="MS",
                   help="override the gains file's compensated delay, ms (default: the file's; an override warns "
                        "that the run differs from the verified design)")
    p.add_argument("--torque-limit-permille", type=int,
                   help="software torque limit, per mille of rated torque (default and maximum: the "
                        "parameters' max_torque_permille, also written to 0x6072)")
    p.add_argument("--start-pose", type=float, nargs=4, metavar=("X", "Y", "Z", "PHI"),
                   help="the pose at power on, m/rad: the pose estimate starts from it instead of the cold start "
                        "(needed where the arm angles fit two poses, near the singular band); it must lie inside "
                        "the file's singularity margins. With --virtual the virtual robot starts there (default: "
                        "cold start; the virtual robot at home 0 0 -0.45 0, or, where home is below the file's "
                        "margins, at the nearest pose that clears them, as the start line says)")
    p.add_argument("--tracking-bound", type=float, nargs=4, metavar=("X", "Y", "Z", "PHI"),
                   help="with --plan: the largest |estimate - reference| per axis, m and rad, beyond which the run "
                        "trips (default: from the plan file's worst tracking error, see hil.plan)")
    virtual = p.add_argument_group("virtual Ragnar (with --virtual)")
    virtual.add_argument("--realtime", action="store_true", help="real-time plant and paced loop (default: "
                                                                  "lockstep, deterministic)")
    virtual.add_argument("--wrench", type=float, nargs=4, metavar=("FX", "FY", "FZ", "MPHI"),
                         help="external wrench step, N and N·m (default 0.2 0 0 0)")
    virtual.add_argument("--wrench-at", type=float, default=0.1, metavar="S",
                         help="time of the wrench step, s (default 0.1)")
    virtual.add_argument("--virtual-params", metavar="FILE",
                         help="the virtual robot's own parameter TOML, which the controller does not know "
                              "(default: --params)")
    virtual.add_argument("--virtual-delay-ms", type=float, metavar="D",
                         help="a loaded bus and a slow host: the drives apply each cycle's torque D ms after its "
                              "SYNC (lockstep, on plant time; the runner measures it on the emulator's clock, less "
                              "the unseen delay); default 0")
    virtual.add_argument("--virtual-jitter-ms", type=float, metavar="J",
                         help="with --virtual-delay-ms: each cycle's delay D +- J ms, uniform, seeded (default 0)")
    return p


def _check_args(args: argparse.Namespace) -> None:
    if args.plan is not None:
        for flag, value in (("--duration", args.duration is not None), ("--wrench", args.wrench is not None)):
            if value:
                raise Refused(f"{flag} does not apply to --plan (the plan sets its duration; the virtual robot's load "
                              "is the plan's object and part)")
        if args.tracking_bound is not None and not all(math.isfinite(b) and b > 0 for b in args.tracking_bound):
            raise Refused(f"--tracking-bound must be 4 bounds > 0 (x, y, z m, phi rad), got {args.tracking_bound}")
    elif args.tracking_bound is not None:
        raise Refused("--tracking-bound applies to --plan only")
    if args.excite is not None:
        for flag, value in (("--duration", args.duration is not None), ("--wrench", args.wrench is not None),
                            ("--compensated-delay-ms", args.compensated_delay_ms is not None),
                            ("--velocity-cutoff-hz", args.velocity_cutoff_hz is not None)):
            if value:
                raise Refused(f"{flag} does not apply to --excite (the spec sets its duration and controller)")
    elif args.duration is None and args.plan is None:
        args.duration = 10.0
    if not args.virtual:
        for flag, value in (("--realtime", args.realtime), ("--wrench", args.wrench is not None),
                            ("--virtual-params", args.virtual_params is not None),
                            ("--virtual-delay-ms", args.virtual_delay_ms is not None),
                            ("--virtual-jitter-ms", args.virtual_jitter_ms is not None)):
            if value:
                raise Refused(f"{flag} applies to the virtual Ragnar only (add --virtual; a real bus has "
                              "its own delay, which the runner measures)")
    elif args.channel is not None or args.bitrate is not None:
        raise Refused("--channel and --bitrate select a real bus; --virtual uses its own")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise Refused(f"--duration must be positive, got {args.duration}")
    if args.period_ms is not None and not (math.isfinite(args.period_ms) and args.period_ms > 0):
        raise Refused(f"--period-ms must be positive, got {args.period_ms}")
    if args.log is not None and Path(args.log).suffix.lower() not in LOG_SUFFIXES:
        raise Refused(f"--log {args.log}: the format comes from the suffix, one of {', '.join(LOG_SUFFIXES)}")
    if args.signals is not None and Path(args.signals).suffix.lower() != ".npz":
        raise Refused(f"--signals {args.signals}: the signal log is an .npz file")
    if args.virtual and args.wrench is not None and not all(math.isfinite(w) for w in args.wrench):
        raise Refused(f"--wrench must be finite, got {args.wrench}")
    if args.velocity_cutoff_hz is not None and not (math.isfinite(args.velocity_cutoff_hz)
                                                    and args.velocity_cutoff_hz >= 0):
        raise Refused(f"--velocity-cutoff-hz must be a frequency > 0 Hz, or 0 for off; got {args.velocity_cutoff_hz}")
    if args.compensated_delay_ms is not None and not (math.isfinite(args.compensated_delay_ms)
                                                      and args.compensated_delay_ms >= 0):
        raise Refused(f"--compensated-delay-ms must be a delay >= 0 ms, got {args.compensated_delay_ms}")
    _check_virtual_delay(args)
    if len(set(args.node_ids)) != 4 or not all(1 <= n <= 127 for n in args.node_ids):
        raise Refused(f"--node-ids must be four distinct ids in 1..127, got {args.node_ids}")


def _check_virtual_delay(args: argparse.Namespace) -> None:
    """--virtual-delay-ms and --virtual-jitter-ms: finite delays >= 0, a jitter only with a
    delay and no larger than it, lockstep only."""
    for flag, value in (("--virtual-delay-ms", args.virtual_delay_ms), ("--virtual-jitter-ms", args.virtual_jitter_ms)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise Refused(f"{flag} must be a delay >= 0 ms, got {value}")
    if args.virtual_jitter_ms is not None and not args.virtual_delay_ms:
        raise Refused("--virtual-jitter-ms needs a delay to jitter about: add --virtual-delay-ms D (> 0)")
    if args.virtual_jitter_ms is not None and args.virtual_jitter_ms > args.virtual_delay_ms:
        raise Refused(f"--virtual-jitter-ms {args.virtual_jitter_ms:g} exceeds --virtual-delay-ms "
                      f"{args.virtual_delay_ms:g}: a delay cannot go below 0")
    if args.virtual_delay_ms is not None and args.realtime:
        raise Refused("--virtual-delay-ms runs in lockstep only (drop --realtime): the real-time virtual robot's "
                      "delay is the host's own")


def load_inputs(args: argparse.Namespace):
    """(params, gains file, params source), checked against the run; Refused says why not. With
    --plan the plan file is ``args.plan_file`` and the duration its length."""
    import ragnar_jax as rj
    from ragnar_jax.io import load_gains, load_params, load_plan, params_digest

    from ragnar_jax.io import load_excitation

    try:
        params = rj.default_params() if args.params is None else load_params(args.params)
        if args.excite is not None:
            from hil.excite import excitation_gains_file

            spec = load_excitation(args.excite)
            args.duration = spec.duration_s
            gf = excitation_gains_file(params, spec, command="ragnar hil --excite " + args.excite)
        elif args.plan is not None:
            from hil.plan import plan_gains_file

            args.plan_file = load_plan(args.plan, params)
            gf = plan_gains_file(params, args.plan_file, command="ragnar hil --plan " + args.plan)
        else:
            gf = load_gains(args.gains)
    except ValueError as err:
        raise Refused(str(err)) from None
    if args.gains is not None:
        _check_edited(args.gains, gf.edited, "ragnar tune", args.force)
    elif args.plan is not None:
        _check_edited(args.plan, args.plan_file.edited, "ragnar plan", args.force)
    args.period_s = period_s = _run_period(args, gf)
    if args.plan is not None:
        from ragnar_jax.plan import sample_times

        args.duration = len(sample_times(args.plan_file.plan, period_s)) * period_s
    source = "the built-in robot" if args.params is None else args.params
    digest = params_digest(params)
    if gf.params_sha256 != digest:
        msg = (f"{args.gains or args.plan} was designed for robot parameters sha256 {gf.params_sha256[:12]}..., "
               f"{source} has {digest[:12]}...")
        if not args.force:
            raise Refused(msg + ": give the parameter file it was designed with (--params), or --force")
        print(f"ragnar hil: warning: {msg}; running anyway (--force)", file=sys.stderr)
    return params, gf, source


def _run_period(args: argparse.Namespace, gf) -> float:
    """The run's control period, s: the file's; ``--period-ms``, if given, must equal it."""
    period_s = float(gf.control_period_s)
    if args.period_ms is None:
        return period_s
    if abs(args.period_ms / 1e3 - period_s) <= 1e-9 * period_s:
        return args.period_ms / 1e3
    fix = f"leave --period-ms out (or give --period-ms {1e3 * period_s:g})"
    if args.gains is None:
        field = "period_s" if args.excite is not None else "control_period_s"
        raise Refused(f"{args.excite or args.plan} runs at a {1e3 * period_s:g} ms control period ({field}), this run "
                      f"is {args.period_ms:g} ms (--period-ms): {fix}")
    raise Refused(f"{args.gains} was designed for a {1e3 * period_s:g} ms control period, this run is "
                  f"{args.period_ms:g} ms (--period-ms): {fix}, or tune the gains for {args.period_ms:g} ms")


def _check_edited(path: str, edited, tool: str, force: bool) -> None:
    """Refuse a file edited after ``tool`` verified it (``edited``: the keys), unless ``force``;
    warn where the file cannot tell (no digests: an older version wrote it)."""
    if edited is None:
        print(f"ragnar hil: warning: {path} cannot be checked against what {tool} verified (written by an older "
              f"version, without digests of its content); re-run {tool} to have it checked", file=sys.stderr)
    elif edited:
        msg = f"{path} was edited after {tool} verified it ({', '.join(edited)})"
        if not force:
            raise Refused(f"{msg}; re-run {tool}, or --force to run it anyway")
        print(f"ragnar hil: warning: {msg}; running it anyway (--force): the run is not the verified design",
              file=sys.stderr)


def run_estimate(args: argparse.Namespace, gf):
    """The ``ragnar_jax.delay.DelayEstimate`` the runner compensates (the file says
    compensated_delay = "measured"), or None: the fixed compensated delay (an older file, a
    "fixed" one, --compensated-delay-ms, --excite, or --plan, whose reference timing is streamed
    for the file's compensated_delay_s)."""
    if args.compensated_delay_ms is not None or args.excite is not None or args.plan is not None:
        return None
    return getattr(gf, "delay_estimate", None)


def run_controller(args: argparse.Namespace, gf):
    """(ControllerConfig, compensated delay s, differences) the run executes: the gains file's,
    with the overrides; ``differences`` says, per override, how the run differs from the file.
    The compensated delay is the fixed tau_c, or with a measured estimate (``run_estimate``)
    the prior its estimator starts from."""
    controller, compensated = gf.controller, float(gf.compensated_delay_s)
    differences = []
    source = args.plan_file if args.plan is not None else gf
    measured = args.excite is None and getattr(source, "delay_estimate", None) is not None
    if measured and args.plan is not None and args.compensated_delay_ms is None:
        differences.append(f"the plan's reference timing compensates the fixed {1e3 * compensated:g} ms, not the "
                           "runner's estimate of the delay it measures (the plan file says compensated_delay = "
                           "\"measured\"; a streamed plan runs a fixed delay)")
    low_pass = lambda hz: "off" if hz is None else f"{hz:g} Hz"  # noqa: E731
    if args.velocity_cutoff_hz is not None:
        cutoff = args.velocity_cutoff_hz or None
        if cutoff != controller.cutoff_hz:
            differences.append(f"velocity low-pass {low_pass(cutoff)} instead of the file's "
                               f"{low_pass(controller.cutoff_hz)} (--velocity-cutoff-hz)")
        controller = controller.replace(cutoff_hz=cutoff)
    if args.compensated_delay_ms is not None:
        override = args.compensated_delay_ms / 1e3
        if measured:
            differences.append(f"a fixed compensated delay {args.compensated_delay_ms:g} ms instead of the runner's "
                               "estimate of the delay it measures, as the file says (--compensated-delay-ms)")
        elif override != compensated:
            differences.append(f"compensated delay {args.compensated_delay_ms:g} ms instead of the file's "
                               f"{1e3 * compensated:g} ms (--compensated-delay-ms)")
        compensated = override
    return controller, compensated, differences


def describe_controller(controller, compensated_s: float, estimate=None, delays_s=()) -> str:
    """The controller as the start line says it; ``estimate`` (a DelayEstimate): the runner
    compensates the delay it measures, from ``compensated_s``, clamped to ``delays_s``."""
    low_pass = "off" if controller.cutoff_hz is None else f"{controller.cutoff_hz:g} Hz"
    delay = f"compensated delay {1e3 * compensated_s:g} ms" if estimate is None else (
        f"compensated delay measured (the median of the last {estimate.window_cycles} SYNC-to-torque delays plus "
        f"the unseen {1e3 * estimate.unseen_delay_s:g} ms it cannot see, clamped to [{1e3 * min(delays_s):g}, "
        f"{1e3 * max(delays_s):g}] ms, at most {1e3 * estimate.slew_rate:g} ms per s; from {1e3 * compensated_s:g} ms; "
        f"verified with an estimate error of {1e3 * estimate.error_s:g} ms)")
    return (f"controller {controller.structure}, {delay}, velocity "
            f"{controller.velocity}, low-pass {low_pass}, {controller.fk_iterations} FK iterations"
            + (", the --params model's friction compensated" if controller.friction_compensation else "")
            + (", torque rounded with error feedback" if controller.torque_rounding == "error_feedback" else ""))


# The lockstep virtual run's transport and host-loss times: it runs as fast as the machine lets it,
# so these only bound a hang (a paced run, and the real robot, keep DriveSettings' own).
LOCKSTEP_DRIVE_TIMES = dict(sdo_timeout_s=2.0, state_timeout_s=4.0, shutdown_timeout_s=2.0, consumer_heartbeat_ms=5000)


def runner_config(args: argparse.Namespace, params, gf):
    """The run's ``RunnerConfig`` (drive, safety and loop settings) from the arguments and the gains file."""
    from hil.drive import DriveSettings
    from hil.loop import ConfigError, RunnerConfig
    from hil.safety import SafetyConfig, WorkspaceBox
    from hil.units import DriveUnits

    drive_max = int(round(float(params.drive.max_torque_permille)))
    limit = drive_max if args.torque_limit_permille is None else args.torque_limit_permille
    if not 0 < limit <= drive_max:
        raise Refused(f"--torque-limit-permille must be in 1..{drive_max} (the parameters' max_torque_permille), "
                      f"got {limit}")
    units = DriveUnits(counts_per_rev=int(round(float(params.drive.counts_per_rev))),
                       belt_ratio=float(params.drive.belt_ratio), rated_torque_nm=float(params.drive.rated_torque),
                       zero_offset_counts=tuple(args.zero_offset_counts))
    drive = DriveSettings(max_torque_permille=drive_max, controlword_in_rpdo1=args.rpdo == "combined")
    lockstep = args.virtual and not args.realtime
    if lockstep:  # not paced, so wall-clock limits only detect a hang: the machine's load must not trip them
        drive = dataclasses.replace(drive, **LOCKSTEP_DRIVE_TIMES)
    _, compensated, _ = run_controller(args, gf)
    estimate = run_estimate(args, gf)
    try:
        config = RunnerConfig(
            node_ids=tuple(args.node_ids), period_s=args.period_s,
            paced=not lockstep, tpdo_deadline_s=0.7 * args.period_s, dry_run=args.dry_run,
            bitrate_bps=float(args.bitrate or 1_000_000), units=units, drive=drive,
            safety=SafetyConfig(torque_limit_permille=limit,
                                workspace=WorkspaceBox(tuple(gf.workspace_lower), tuple(gf.workspace_upper)),
                                serial_margin=float(gf.serial_margin), parallel_margin=float(gf.parallel_margin),
                                delay_range_s=(float(min(gf.delays_s)), float(max(gf.delays_s))),
                                # a measured estimate follows the delay: no fixed value to warn against
                                compensated_delay_s=compensated if estimate is None else None,
                                tracking_bound=_tracking_bound(args)[0]),
            can_log=args.log, signal_log=args.signals,
            spin_s=args.period_s if args.busy_wait else RunnerConfig.spin_s,
            delay_estimator=None if estimate is None else estimate.config(args.period_s, gf.delays_s),
            delay_prior_s=compensated)
        config.check()
    except (ConfigError, ValueError) as err:
        raise Refused(str(err)) from None
    return config


def _tracking_bound(args: argparse.Namespace):
    """(bound, its source) of a --plan run, (None, None) otherwise."""
    if args.plan is None:
        return None, None
    from hil.plan import tracking_bound

    return tracking_bound(args.plan_file, args.tracking_bound)


def _open_bus(args: argparse.Namespace):
    import can

    kwargs = {k: v for k, v in (("interface", args.interface), ("channel", args.channel),
                                ("bitrate", args.bitrate)) if v is not None}
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as err:
        raise Refused(f"cannot open the CAN bus {kwargs or '(python-can configuration)'}: {err}") from None


def _announcing(control_step, dry_run: bool):
    """control_step that says once, on the first loop cycle, that the loop runs. The Runner's
    call before enabling (compilation) is the first call, the loop's first cycle the second."""
    calls = [0]

    def step(state, theta, t_s):
        out = control_step(state, theta, t_s)
        calls[0] += 1
        if calls[0] == 2:
            what = "dry run, drives switched on, zero torque" if dry_run else "drives enabled"
            print(f"ragnar hil: loop running ({what}); Ctrl-C stops it safely", flush=True)
        return out

    return step


def _compare(params, gf, controller, compensated_s: float, start_pose, wrench, k_wrench: int, period_s: float,
             dt_s: float, signals_path: Path, cycles: int, actuation_delay_s: float = 0.0) -> list[str]:
    """Overshoot per loaded axis from the HIL signal log and from the offline simulate of the
    same run: the virtual bus's delay as an actuation delay (the torque of t_k applied from
    t_k + delay), and the tau_c the runner compensated each cycle (the log's
    ``compensated_delay_s``, where it has one; else ``compensated_s``)."""
    from ragnar_jax.metrics import overshoot
    from ragnar_jax.simulate import simulate, step_scenario
    from ragnar_jax.types import AXES

    signals = np.load(signals_path)
    pose = signals["pose"][:cycles]
    stream = None
    if "compensated_delay_s" in signals.files:
        logged = np.asarray(signals["compensated_delay_s"][:cycles], dtype=np.float64)
        stream = logged if logged.shape == (cycles,) and np.all(np.isfinite(logged)) else None
    scenario = step_scenario(start_pose, wrench, wrench_time=k_wrench * period_s, control_period=period_s,
                             dt=dt_s, duration=cycles * period_s, quantise=True, record_every=1,
                             actuation_delay=actuation_delay_s,
                             compensated_delay=None if stream is not None else compensated_s,
                             compensated_stream=stream,
                             delay_stream=None if stream is None else np.full(cycles, 0.0))
    traj = simulate(params, gf.gains, scenario, config=controller)
    plant, estimate = np.asarray(traj.pose), np.asarray(traj.pose_estimate)
    kp = np.asarray(gf.gains.kp, dtype=np.float64)
    delay = "no delay" if not actuation_delay_s else f"torque applied {1e3 * actuation_delay_s:g} ms after SYNC"
    tau_c = (f"compensating {1e3 * compensated_s:g} ms" if stream is None else
             f"compensating the runner's estimate ({1e3 * stream.min():.3f} .. {1e3 * stream.max():.3f} ms)")
    lines = [f"overshoot of the {np.round(wrench, 4).tolist()} step at {k_wrench * period_s:.3f} s "
             f"(lockstep equivalent: simulate, control period {1e3 * period_s:g} ms, dt {1e3 * dt_s:g} ms, "
             f"{delay}, quantised, {controller.structure} {tau_c}):"]
    for a in np.flatnonzero(wrench):
        target = wrench[a] / kp[a]
        hil = float(overshoot(pose[:, a] - pose[0, a], target))
        off_plant = float(overshoot(plant[:, a] - start_pose[a], target))
        off_est = float(overshoot(estimate[:, a] - estimate[0, a], target))
        unit = "mm" if a < 3 else "mrad"
        lines.append(f"  {AXES[a]}: HIL (pose estimate in the log) {100 * hil:.2f} %;  offline simulate "
                     f"{100 * off_plant:.2f} % (plant pose), {100 * off_est:.2f} % (pose estimate);  "
                     f"target {1e3 * target:.3f} {unit}")
    if traj.diverged:
        lines.append(f"  offline simulate diverged (status {int(traj.status)}) at {float(traj.t_diverged):.3f} s")
    return lines


def check_outputs(args: argparse.Namespace) -> list[str]:
    """Make the folders of ``--log`` and ``--signals`` (as mkdir -p) and check that each file can
    be written there; Refused naming the path otherwise. Returns a line per folder created."""
    created = []
    for flag, value in (("--log", args.log), ("--signals", args.signals)):
        if value is None:
            continue
        path = Path(value)
        if path.is_dir():
            raise Refused(f"{flag} {path} is a folder; give a file in it, e.g. {flag} {path / ('run' + path.suffix)}")
        folder = path.parent
        existed = folder.is_dir()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".probe")
            os.close(fd)
            os.unlink(probe)
        except OSError as err:
            raise Refused(f"{flag} {path}: cannot write into the folder {folder} ({err.strerror or err})") from None
        if path.exists() and not os.access(path, os.W_OK):
            raise Refused(f"{flag} {path} exists and is not writable")
        if not existed:
            created.append(f"ragnar hil: created the folder {folder} (for {flag})")
    return created


def start_candidates(centre) -> np.ndarray:
    """(C, 4) poses on an x/y grid (START_GRID_STEP_M, within START_GRID_RADIUS_M) about
    ``centre``, at its z, phi 0: nearest first, ties in the order of x, then y."""
    n = int(round(START_GRID_RADIUS_M / START_GRID_STEP_M))
    steps = sorted((i * i + j * j, i, j) for i in range(-n, n + 1) for j in range(-n, n + 1) if i * i + j * j <= n * n)
    centre = np.asarray(centre, dtype=np.float64)
    return np.array([[centre[0] + i * START_GRID_STEP_M, centre[1] + j * START_GRID_STEP_M, centre[2], 0.0]
                     for _, i, j in steps])


def start_clears(params, poses, margins, lower, upper, deflection) -> np.ndarray:
    """(C,) bool: pose k's (serial, parallel) measures are START_HEADROOM times ``margins`` and,
    along the path to STEP_OVERSHOOT times the step's static ``deflection`` (4,) m/rad from it,
    the pose stays reachable, inside the box [lower, upper] and above the margins."""
    import ragnar_jax as rj

    fractions = np.linspace(0.0, STEP_OVERSHOOT, 7)
    path = np.asarray(poses)[:, None, :] + fractions[None, :, None] * np.asarray(deflection, dtype=np.float64)
    flat = path.reshape(-1, 4)
    serial, parallel = (np.asarray(m, dtype=np.float64).reshape(path.shape[:2])
                        for m in rj.singularity_measures(params, flat))
    reachable = np.asarray(rj.inverse_kinematics(params, flat).reachable).reshape(path.shape[:2])
    inside = np.all((path >= np.asarray(lower)) & (path <= np.asarray(upper)), axis=-1)
    along = (reachable & inside & (serial >= margins[0]) & (parallel >= margins[1])).all(axis=1)
    return along & (serial[:, 0] >= START_HEADROOM * margins[0]) & (parallel[:, 0] >= START_HEADROOM * margins[1])


def start_pose_inside(params, gf, deflection=(0.0, 0.0, 0.0, 0.0)):
    """The nearest pose to home (``start_candidates``) that ``start_clears`` the gains file's
    margins and box, for a step of static ``deflection`` (4,); None if none does."""
    import ragnar_jax as rj

    candidates = start_candidates(rj.HOME_POSE)
    ok = start_clears(params, candidates, (float(gf.serial_margin), float(gf.parallel_margin)), gf.workspace_lower,
                      gf.workspace_upper, deflection)
    return candidates[int(np.argmax(ok))] if ok.any() else None


def _fmt_pose(pose) -> str:
    return " ".join(f"{v:g}" for v in np.round(np.asarray(pose, dtype=np.float64), 4) + 0.0)


def _below_margins(params, gf, pose) -> str | None:
    """What of ``pose`` is below the gains file's singularity margins (naming the pose), or None."""
    import ragnar_jax as rj
    from hil.safety import check_singularity

    measures = np.asarray(rj.singularity_measures(params, pose), dtype=np.float64)
    return check_singularity(measures, float(gf.serial_margin), float(gf.parallel_margin), pose)


def _step_deflection(args: argparse.Namespace, gf) -> np.ndarray:
    """The virtual wrench step's static deflection (4,) m/rad: wrench / kp (zero in a dry run)."""
    if args.dry_run or not args.virtual or args.gains is None:  # --excite and --plan apply no wrench
        return np.zeros(4)
    wrench = np.asarray(args.wrench if args.wrench is not None else DEFAULT_WRENCH, dtype=np.float64)
    return wrench / np.asarray(gf.gains.kp, dtype=np.float64).reshape(4)


def resolve_start(args: argparse.Namespace, params, gf, default_start) -> tuple[np.ndarray, str]:
    """(start pose (4,), why it is not the default, or ""): ``--start-pose``, else the task's
    default; for a virtual --gains run whose home is below the file's margins, the nearest pose
    that clears them (``start_pose_inside``). Where the robot is said to stand there (given, or
    virtual) the pose must be reachable and inside the margins, else Refused with a suggestion."""
    import ragnar_jax as rj

    given = args.start_pose is not None
    pose = np.asarray(args.start_pose if given else default_start, dtype=np.float64)
    deflection = _step_deflection(args, gf)
    why = ""
    below = _below_margins(params, gf, pose)
    if not given and args.virtual and args.gains is not None and below is not None:
        found = start_pose_inside(params, gf, deflection)
        if found is None:
            raise Refused(f"the virtual robot cannot start at home: the {below}; and no pose within "
                          f"{1e3 * START_GRID_RADIUS_M:g} mm of home at its height clears the margins by "
                          f"{START_HEADROOM:g} x over the wrench step {np.round(deflection, 4).tolist()} m/rad: "
                          "give one with --start-pose X Y Z PHI, or a smaller --wrench")
        home = np.asarray(rj.singularity_measures(params, pose), dtype=np.float64)
        serial, parallel = np.asarray(rj.singularity_measures(params, found), dtype=np.float64)
        margins = (float(gf.serial_margin), float(gf.parallel_margin))
        short = [f"{name} measure {value:.3f} is below the gains file's margin {margin:g}"
                 for name, value, margin in zip(("serial", "parallel"), home, margins) if value < margin]
        why = (f" (not home: its {' and its '.join(short)}; this is the nearest pose to home with {START_HEADROOM:g} x "
               f"the margins, serial {serial:.3f} and parallel {parallel:.3f}, that stays above them over the wrench "
               "step)")
        pose, below = found, None
    if given or args.virtual:
        reason = rj.explain_unreachable(params, pose)
        if reason is not None:
            raise Refused(f"--start-pose: {reason}" if given else reason)
        if below is not None:
            where = f"--start-pose {_fmt_pose(pose)}" if given else f"the virtual robot's start {_fmt_pose(pose)}"
            raise Refused(f"{where}: the {below}; " + _inside_hint(params, gf, deflection))
    return pose, why


def _inside_hint(params, gf, deflection=(0.0, 0.0, 0.0, 0.0)) -> str:
    """Which flag starts the run inside the margins, with a pose that does."""
    found = start_pose_inside(params, gf, deflection)
    if found is None:
        return "start at a pose inside the margins, given with --start-pose X Y Z PHI"
    return (f"start at a pose inside the margins, given with --start-pose X Y Z PHI, e.g. --start-pose "
            f"{_fmt_pose(found)} (the nearest to home with {START_HEADROOM:g} x the margins)")


def provenance_meta(args: argparse.Namespace, params, source: str, start_pose, argv) -> dict:
    """The signal log's provenance (``RunnerConfig.signal_meta``): the input file and its sha256,
    the robot parameters' digest and source, the tool version, the command line and the start."""
    import ragnar_jax as rj
    from ragnar_jax.io import file_sha256, params_digest

    kind, path = next((k, v) for k, v in (("gains", args.gains), ("plan", args.plan), ("excite", args.excite))
                      if v is not None)
    start = np.asarray(start_pose if start_pose is not None else np.full(4, np.nan), dtype=np.float64)
    return {
        "input_kind": kind, "input_path": str(path), "input_sha256": file_sha256(path),
        "params_digest": params_digest(params), "params_source": source,
        "params_file_sha256": "" if args.params is None else file_sha256(args.params),
        "tool_version": rj.__version__, "command": shlex.join(["ragnar", "hil", *argv]),
        "virtual": bool(args.virtual), "start_pose": start,
    }


def _run(args: argparse.Namespace, argv=()) -> int:
    _check_args(args)
    # float64, the compilation cache, and synchronous CPU dispatch (the controller's latency)
    from ragnar_jax.runtime import setup

    setup(sync_dispatch=True)
    import ragnar_jax as rj
    from hil.loop import Runner, StartRefused, reference_from_state
    from hil.model import EstimateLost, make_controller

    params, gf, source = load_inputs(args)
    config = runner_config(args, params, gf)
    for line in check_outputs(args):  # before the compile: a run must not end with its logs unwritable
        print(line, flush=True)
    period_s = config.period_s
    spec = plan_file = None
    if args.excite is not None:
        from ragnar_jax.io import load_excitation

        spec = load_excitation(args.excite)
    if args.plan is not None:
        from hil.plan import start_of

        plan_file = args.plan_file
    default_start = (rj.HOME_POSE if spec is None else spec.centre) if plan_file is None else start_of(plan_file.plan)
    start_pose, start_why = resolve_start(args, params, gf, default_start)

    controller, compensated, differences = run_controller(args, gf)
    for difference in differences:
        print(f"ragnar hil: warning: this run differs from the verified design: {difference}", file=sys.stderr)
    # compile the controller (and the plant) before any frame is sent
    sampled = None
    try:
        if spec is not None:
            from hil.excite import excitation_controller

            init_state, control_step, _ = excitation_controller(params, spec, controller.fk_iterations)
        elif plan_file is not None:
            from hil.plan import plan_controller

            init_state, control_step, sampled = plan_controller(params, plan_file, period_s, controller, compensated,
                                                                config.safety.tracking_bound)
        else:
            init_state, control_step = make_controller(params, gf.gains, period_s, config=controller,
                                                       start_guess=args.start_pose, compensated_delay_s=compensated)
    except ValueError as err:
        raise Refused(str(err)) from None
    theta_warm = np.asarray(rj.inverse_kinematics(params, start_pose).theta, dtype=np.float64)
    try:
        control_step(init_state(theta_warm), theta_warm, 0.0)
    except EstimateLost as err:
        raise Refused(f"--start-pose: {err}" if args.start_pose is not None else str(err)) from None

    law = gf.gains.damping_law
    if plan_file is not None:
        plan = plan_file.plan
        what = (f"plan {args.plan} ({len(sampled.t)} cycles, {float(plan.duration):.3f} s, phases "
                f"{', '.join(plan.phase_names)}; payload {float(plan.payload):g} kg) (first phase's")
    else:
        what = (f"gains {args.gains}" if spec is None else
                f"excitation {args.excite} ({spec.duration_s:g} s multi-sine)") + " ("
    print(f"ragnar hil: {what} kp {np.asarray(gf.gains.kp).tolist()}, zeta "
          f"{np.asarray(gf.gains.zeta).tolist()}, {law} law) on {source}; "
          f"{describe_controller(controller, compensated, run_estimate(args, gf), gf.delays_s)}; "
          f"period {1e3 * period_s:g} ms, {args.duration:g} s; torque limit {config.safety.torque_limit_permille} per "
          f"mille; RPDO {args.rpdo}" + (", dry run" if args.dry_run else ""), flush=True)
    safety = config.safety
    margins = (f"serial {safety.serial_margin:g}, parallel {safety.parallel_margin:g}"
               if safety.serial_margin > 0 or safety.parallel_margin > 0 else "none in the file")
    checked = (f"checked: the median of the last {safety.delay_window_cycles} cycles" if config.paced
               else "not checked: lockstep is not paced")
    delays = f"verified delays [{1e3 * safety.delay_range_s[0]:g}, {1e3 * safety.delay_range_s[1]:g}] ms ({checked})"
    bound, bound_source = _tracking_bound(args)
    tracking = "" if bound is None else (
        f"; tracking error bound {[round(1e3 * b, 3) for b in bound]} mm, mm, mm, mrad ({bound_source})")
    print(f"ragnar hil: validity: workspace box, singularity margins {margins}; {delays}{tracking}", flush=True)
    reference_of = None if plan_file is None else reference_from_state
    known_start = args.start_pose is not None or args.virtual
    meta = provenance_meta(args, params, source, start_pose if known_start else None, argv)

    try:
        with tempfile.TemporaryDirectory(prefix="ragnar-hil-") as tmp:
            if (args.virtual or plan_file is not None) and config.signal_log is None:
                config = dataclasses.replace(config, signal_log=Path(tmp) / "signals.npz")
            started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")
            config = dataclasses.replace(config, signal_meta={**meta, "started_utc": started})
            if args.virtual:
                return _run_virtual(args, params, gf, controller, compensated, config, start_pose, init_state,
                                    control_step, reference_of, sampled, start_why)
            bus = _open_bus(args)
            try:
                print(f"ragnar hil: bus {bus.channel_info}; node ids {list(config.node_ids)}", flush=True)
                report = Runner(bus, config, _announcing(control_step, args.dry_run), init_state,
                                reference_of=reference_of).run(args.duration)
            finally:
                bus.shutdown()
            code = _finish(report)
            if plan_file is not None and report.cycles and report.signal_log is not None:
                for line in _plan_figures(params, plan_file, sampled, report.signal_log, None, None):
                    print(line)
            return code
    except StartRefused as err:  # the Runner's own check of the estimate at the start, before enabling
        hint = _inside_hint(params, gf, _step_deflection(args, gf))
        if args.start_pose is None and not args.virtual:  # a cold start: the robot stands where it stands
            hint = ("if the robot stands elsewhere than that estimate, give its pose with --start-pose X Y Z PHI; "
                    f"else move it, then {hint}")
        raise NotEnabled(f"{err}; {hint}") from None


def _run_virtual(args, params, gf, controller, compensated, config, start_pose, init_state, control_step,
                 reference_of=None, sampled=None, start_why="") -> int:
    import can

    from hil.loop import Runner
    from hil.model import RagnarPlant
    from hil.virtual import ClockedBus, LockstepClock, VirtualConfig, VirtualRagnar

    period_s = config.period_s
    dt_s = period_s / math.ceil(period_s / 1e-3 - 1e-9)  # substeps of at most 1 ms that divide the period
    wrench = np.asarray(args.wrench if args.wrench is not None else DEFAULT_WRENCH, dtype=np.float64)
    contact = carried = None
    contact_until = math.inf
    if args.excite is not None or args.plan is not None:
        wrench = np.zeros(4)
    if args.plan is not None:
        from hil.plan import carried_part, object_gone_at

        contact, carried = args.plan_file.plan.contact, carried_part(args.plan_file.plan, sampled)
        contact_until = object_gone_at(args.plan_file.plan, sampled)
    k_wrench = int(round(args.wrench_at / period_s))
    mode = "realtime" if args.realtime else "lockstep"
    plant_params = params
    if args.virtual_params is not None:
        from ragnar_jax.io import load_params

        try:
            plant_params = load_params(args.virtual_params)
        except ValueError as err:
            raise Refused(str(err)) from None
    if args.dry_run:  # no torque: the virtual robot is held where it is, as a real one would be supported
        plant_params = plant_params._replace(inertia=plant_params.inertia._replace(gravity=np.asarray(0.0)))
        wrench = np.zeros(4)
    bus_delay = None if mode == "realtime" else virtual_bus_delay(args, gf)
    virtual = VirtualConfig(node_ids=config.node_ids, mode=mode, period_s=period_s, units=config.units,
                            bus_delay=bus_delay)
    own = "" if args.virtual_params is None else f" with the parameters of {args.virtual_params}"
    bus = "" if not args.virtual_delay_ms else (
        f", torque applied {args.virtual_delay_ms:g}"
        + (f" +- {args.virtual_jitter_ms:g}" if bus_delay.jitter_s else "")
        + f" ms after SYNC ({1e3 * bus_delay.unseen_s:g} ms of it after the host sent it)")
    announce = (f"ragnar hil: virtual Ragnar ({mode}{bus}){own} at pose "
                f"{(np.round(start_pose, 6) + 0.0).tolist()}{start_why}; "
                + ("dry run: no gravity, no wrench" if args.dry_run else
                   f"wrench {wrench.tolist()} from {k_wrench * period_s:.3f} s"))
    if contact is not None:
        announce += (f"; the plan's object (k {float(contact.stiffness):g} N/m, c {float(contact.damping):g} N s/m, "
                     f"top at z {float(contact.surface_height):.4f} m, picked at {contact_until:.3f} s) and part "
                     f"({carried.mass_kg:g} kg from {carried.from_s:.3f} to {carried.until_s:.3f} s)")
    if mode == "realtime":  # the drives in a second process: one interpreter lock would stall both by ms
        from hil.pipebus import VirtualRagnarProcess

        try:
            robot = VirtualRagnarProcess(plant_params, start_pose, virtual, dt_s=dt_s, wrench=wrench,
                                         wrench_at_cycle=k_wrench, contact=contact, carried=carried,
                                         contact_until_s=contact_until)
        except RuntimeError as err:
            raise Refused(str(err)) from None
        try:
            print(announce + " (drives in a second process)", flush=True)
            report = Runner(robot.host_bus, config, _announcing(control_step, args.dry_run),
                            init_state, reference_of=reference_of).run(args.duration)
        finally:
            result = robot.stop()
        states, plant_error, contact_log = result.states, result.plant_error, result.contact_log
    else:
        plant = RagnarPlant(plant_params, start_pose, dt_s=dt_s, contact=contact, carried=carried,
                            contact_until_s=contact_until)
        channel = f"ragnar-hil-{uuid.uuid4().hex}"
        robot_bus = can.Bus(interface="virtual", channel=channel)
        host_bus = can.Bus(interface="virtual", channel=channel)
        robot = VirtualRagnar(robot_bus, plant, virtual)
        clock = LockstepClock(period_s, bus_delay)  # the delay is measured on plant time
        clocked = ClockedBus(host_bus, clock)
        try:
            robot.start()
            robot.set_wrench(wrench, at_cycle=k_wrench)
            print(announce, flush=True)
            report = Runner(clocked, config, _announcing(control_step, args.dry_run), init_state,
                            reference_of=reference_of, clock=clock).run(args.duration)
        finally:
            robot.stop()
            targets = robot.target_torque_permille()
            states = [(n, robot.state(n), int(targets[i])) for i, n in enumerate(config.node_ids)]
            clocked.shutdown()
            robot_bus.shutdown()
            host_bus.shutdown()
        plant_error, contact_log = robot.plant_error, plant.contact_log
    code = _finish(report)
    print("virtual drives: " + "; ".join(f"node {n} {s}, target torque {t}" for n, s, t in states))
    if plant_error:
        print(f"virtual plant: {plant_error}")
    if mode == "lockstep" and report.cycles:
        print("timing: lockstep, the loop ran as fast as the emulator answered (not real time)")
    if code == 0 and np.any(wrench) and report.cycles > k_wrench and report.signal_log is not None:
        for line in _compare(params, gf, controller, compensated, start_pose, wrench, k_wrench, period_s, dt_s,
                             report.signal_log, report.cycles,
                             0.0 if bus_delay is None else bus_delay.delay_s):
            print(line)
    if args.plan is not None and report.cycles and report.signal_log is not None:
        offline = dict(params=plant_params, controller_params=params, controller=controller,
                       compensated_s=compensated, dt_s=dt_s, realtime=mode == "realtime",
                       delay_s=0.0 if bus_delay is None else bus_delay.delay_s,
                       torque_slope=config.drive.torque_slope_permille_per_s)
        for line in _plan_figures(params, args.plan_file, sampled, report.signal_log, contact_log, offline):
            print(line)
    return code


def virtual_bus_delay(args: argparse.Namespace, gf):
    """The lockstep virtual bus's ``BusDelay`` from --virtual-delay-ms / --virtual-jitter-ms (a
    bus without delay where not given: the emulator runs on plant time all the same); its
    unseen part is what the file's estimate states (else ``ragnar_jax.delay``'s), so the
    runner's estimate of a constant delay is the delay itself."""
    from ragnar_jax.delay import UNSEEN_DELAY_S
    from hil.virtual import BusDelay

    if not args.virtual_delay_ms:
        return BusDelay(0.0)

    estimate = getattr(gf, "delay_estimate", None)
    unseen = UNSEEN_DELAY_S if estimate is None else float(estimate.unseen_delay_s)
    return BusDelay(args.virtual_delay_ms / 1e3, (args.virtual_jitter_ms or 0.0) / 1e3, min(unseen, args.virtual_delay_ms / 1e3))


def _plan_figures(params, plan_file, sampled, signals_path: Path, contact_log, offline) -> list[str]:
    """The place error and peak contact force of the run, read from its signal log (the virtual
    plant's contact force is added to it as ``contact_force_n``), beside the offline simulation
    of the same run (``offline``: the virtual robot's) and the plan file's own figures."""
    from hil.plan import contact_per_cycle, log_figures

    with np.load(signals_path) as npz:
        signals = dict(npz)
    n, period = len(signals["t_s"]), float(signals["meta_period_s"])
    plan = plan_file.plan
    forces = None
    if contact_log is not None:
        signals["contact_force_n"] = contact_per_cycle(contact_log, period, n)
        _rewrite_signals(signals_path, signals)
        log = np.asarray(contact_log, dtype=np.float64).reshape(-1, 2)
        forces = log[log[:, 0] <= n * period + 1e-9, 1]  # while the run lasted: a real-time plant runs on
    hil = log_figures(params, plan, sampled, signals["pose"], forces)
    force = ("not measured (no force sensor)" if forces is None else
             f"{hil.peak_force_n:.3f} N (the virtual plant's, over its {len(forces)} substeps)")
    place = ("not reached (the run ended before the release phase)" if not hil.release_cycles else
             f"{1e3 * hil.place_error_m:.3f} mm")
    lines = [f"plan figures from the signal log (pose estimate; {n} cycles, {hil.release_cycles} in release): "
             f"place error {place}, peak contact force {force}, largest tracking error "
             f"{1e3 * hil.tracking_error_m:.3f} mm"]
    if offline is not None:
        lines.extend(_offline_plan(plan, offline, n))
    metrics = plan_file.metrics
    stated = [f"{label} {scale * metrics[key]:.3f} {unit}" for key, label, scale, unit in (
        ("worst_place_error_m", "worst place error", 1e3, "mm"), ("worst_peak_force_n", "worst peak force", 1.0, "N"),
        ("worst_tracking_error_m", "worst tracking error", 1e3, "mm")) if key in metrics]
    lines.append("  the plan file's figures (its verification, over its held-out tasks, delays and payloads): "
                 + ("; ".join(stated) if stated else "none stated"))
    return lines


def _rewrite_signals(path: Path, signals: dict) -> None:
    """``signals`` (the log's keys, meta_* included) back to ``path``, atomically; a failed write
    leaves the log as the run wrote it, and says so."""
    from ragnar_jax.io import write_atomic

    buf = io.BytesIO()
    np.savez(buf, **signals)
    try:
        write_atomic(path, buf.getvalue())
    except OSError as err:
        print(f"ragnar hil: warning: could not add the contact force to the signal log {path} "
              f"({err.strerror or err}); it holds the run's own signals", file=sys.stderr)


def _offline_plan(plan, offline: dict, n_cycles: int) -> list[str]:
    """The lockstep run's offline equivalent (``ragnar_jax.tracking.track``: the virtual robot's
    parameters, no delay, quantised, the drives' torque slope, the same controller, substep and
    cycles)."""
    if offline["realtime"]:
        return ["  offline simulation: compared in lockstep only (a real-time run's delay is not the offline one's)"]
    from ragnar_jax.tracking import track

    delay = offline.get("delay_s", 0.0)
    out = track(offline["params"], plan, delays=(delay,), compensated_delay=offline["compensated_s"],
                controller_params=offline["controller_params"], config=offline["controller"], quantise=True,
                dt=offline["dt_s"], periods=n_cycles, torque_slope=offline["torque_slope"])
    delayed = "no delay" if not delay else f"the bus's {1e3 * delay:g} ms as a measurement delay"
    return [f"  offline simulation (ragnar_jax.tracking, {delayed}, quantised, the drives' torque slope "
            f"{offline['torque_slope']} per mille/s, {n_cycles} cycles): place error "
            f"{1e3 * float(out.place_error[0]):.3f} mm (plant pose), peak contact force "
            f"{float(out.peak_force[0]):.3f} N" + ("; it diverged" if bool(out.diverged[0]) else "")]


def _finish(report) -> int:
    print(report.summary(), flush=True)
    if report.can_log is not None:
        print(f"CAN log: {report.can_log} ({report.frames_logged} frames)")
    if report.signal_log_failed is not None:
        where = (f"it is in {report.signal_log}" if report.signal_log is not None else "it was not written anywhere")
        print(f"ragnar hil: error: the signal log could not be written to {report.signal_log_failed}; {where}",
              file=sys.stderr)
    if report.trip is not None and report.trip.startswith("interrupted"):
        return 130
    return 0 if report.clean and report.signal_log_failed is None else 1


def main(argv=None) -> int:
    """``ragnar hil ARGS``; returns the exit code (see the module docstring)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error (argparse printed it)
        return int(exc.code or 0)
    try:
        return _run(args, argv)
    except Refused as err:
        print(f"ragnar hil: error: {err}; {err.suffix}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ragnar hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed (`ragnar hil ... | head`): the Runner has shut the drives down
        _quiet_stdout()
        print("ragnar hil: stopped: its output was closed (broken pipe)", file=sys.stderr)
        return 1
    except Exception as err:  # the Runner shut the drives down first; its summary is in the notes
        print(f"ragnar hil: error: {type(err).__name__}: {err}", file=sys.stderr)
        for note in getattr(err, "__notes__", ()):
            print(note, file=sys.stderr)
        return 1


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's last flush does not fail on a closed pipe."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
