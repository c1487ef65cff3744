"""HIL loop timing on the virtual Ragnar in real time (figures printed, never asserted).

    python benchmarks/bench_hil.py [--duration 60] [--period-ms 1] [--rpdo torque|combined]
                                   [--same-process] [--no-pin] [--spin-us US] [--floor-s 10]
                                   [--signal-log run.npz]

The host runs ``hil.loop.Runner`` with the ragnar_jax controller (``hil.model.make_controller``),
paced at the period, against a ``VirtualRagnar`` in real-time mode around ``RagnarPlant``. By
default the virtual drives run in a second process (``hil.pipebus.VirtualRagnarProcess``),
joined to the host by ``PipeBus``, a point-to-point CAN "bus" over a multiprocessing pipe, so
the emulator does not compete with the loop for the interpreter lock; ``--same-process`` puts
them on one python-can virtual bus.

Printed: cycle period mean, p99 and max, the p99 period error; deadline misses and cycles with a
late TPDO; controller compute p99 inside the loop and alone, and alone for each controller
structure (estimate, predicted_gravity, predicted, predicted_rate, compensating ``--compensated-delay-ms``),
called in turn in one run so that they share the machine's state; the delay the loop measured
(SYNC to the torque's RPDO: median, p99, max); the bus-time model per cycle at
1 Mbit/s, nominal and worst-case stuffing, for both RPDO layouts. Targets (issue 5): p99 period
error <= 200 us, no cycle over 2 ms, compute p99 <= 150 us, bus time <= 0.9 ms.
The loop never sleeps (``RunnerConfig.spin_s`` = the period; ``--spin-us`` to sleep): it spins
between cycles and polls the bus for the TPDOs, on its own CPU. Before and after the run a thread
spins on the host's CPU for ``--floor-s`` each and counts how often the machine itself took the
CPU away: on a virtual machine no loop can do better than that. The loop's late cycles (over half
a period behind, or a TPDO late: the last torque is held) per minute are printed against the
floor's stalls over half a period per minute, as a ratio (goal: at most 1, the loop adds none).
The safety limits are loosened (watchdog 50 ms, 50 missed TPDO cycles) so that one stall is
counted instead of ending the run. The host and the drives are pinned to CPUs 0 and 1
(``--no-pin`` not), the GIL switch interval is 100 us in both processes, and the velocity
estimate has a 25 Hz low-pass (``--velocity-cutoff-hz``). In real time the motion is no longer
mirror-symmetric, and with quantised encoders the 1 ms difference of one arm's count makes a
large phi velocity: unfiltered it destabilises phi, and with 50 Hz half of the 30 s runs here
still lost the estimate (the phi mode chatters, then grows).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.pipebus import pin_to_cpu, setup_process  # noqa: E402  (no JAX import: pinning comes first)

HOME = (0.0, 0.0, -0.45, 0.0)


def virtual_config(period_s: float):
    from hil.virtual import VirtualConfig

    return VirtualConfig(mode="realtime", period_s=period_s, realtime_tick_s=period_s)


def make_robot(bus: can.BusABC, period_s: float, wrench, k_wrench: int):
    import ragnar_jax as rj
    from hil.model import RagnarPlant
    from hil.virtual import VirtualRagnar

    plant = RagnarPlant(rj.default_params(), HOME, dt_s=min(period_s, 1e-3))
    robot = VirtualRagnar(bus, plant, virtual_config(period_s))
    robot.set_wrench(np.asarray(wrench), at_cycle=k_wrench)
    return robot


def machine_stalls(duration_s: float) -> np.ndarray:
    """Pauses (s) over 0.5 ms that a thread spinning on the clock sees in ``duration_s``: how often
    this machine takes the CPU away from a process that wants it (the floor under any loop)."""
    gaps, t_end = [], time.monotonic() + duration_s
    last = time.monotonic()
    while last < t_end:
        now = time.monotonic()
        if now - last > 5e-4:
            gaps.append(now - last)
        last = now
    return np.asarray(gaps)


def controllers_alone(controllers, n: int = 5000) -> list[np.ndarray]:
    """Per-call times (s) of each (init_state, control_step) of make_controller, called in turn on the same slightly
    moving angles, so that the machine's load falls on all of them alike."""
    import ragnar_jax as rj

    theta0 = np.asarray(rj.inverse_kinematics(rj.default_params(), np.array(HOME)).theta)
    states = [init_state(theta0) for init_state, _ in controllers]
    out = [np.empty(n) for _ in controllers]
    for i in range(n):
        theta = theta0 + 1e-4 * np.sin(1e-2 * i)
        for j, (_, control_step) in enumerate(controllers):
            t0 = time.perf_counter()
            states[j], tau = control_step(states[j], theta, i * 1e-3)
            out[j][i] = time.perf_counter() - t0
    return out


def checks_alone(safety_config, period_s: float, n: int = 20000) -> dict[str, np.ndarray]:
    """Per-cycle time (s) of the safety checks on their own (``Safety.check_feedback``, then
    ``check_pose`` with the singularity measures, then ``check_delay``), on feedback that passes
    every check: four fresh encoders, three of them moving a count every few cycles."""
    from hil.feedback import Snapshot
    from hil.objects import NMT_STATE_OPERATIONAL
    from hil.safety import Safety
    from hil.units import DriveUnits

    safety = Safety(safety_config, (1, 2, 3, 4), period_s, DriveUnits(), paced=True, heartbeat=True,
                    statusword_max_age_s=0.101)
    pose, measures = np.array(HOME), np.array([0.68, 0.057])
    base, rate = np.array([1000, 2000, 3000, 4000], np.int64), np.array([1, 2, 1, 0], np.int64)
    out = {name: np.empty(n) for name in ("feedback", "pose", "delay")}
    for i in range(n):
        snap = Snapshot(base + (i // 3) * rate, np.zeros(4, np.int64), np.ones(4, bool), np.full(4, 0x0237),
                        np.full(4, 0.01), np.full(4, 0.05), np.full(4, NMT_STATE_OPERATIONAL), [], [], [])
        t0 = time.perf_counter()
        reasons = safety.check_feedback(snap)
        t1 = time.perf_counter()
        reasons = reasons or safety.check_pose(pose, measures)
        t2 = time.perf_counter()
        reasons = reasons or safety.check_delay(0.5 * period_s, i)
        t3 = time.perf_counter()
        if reasons is not None:
            raise RuntimeError(f"checks_alone: the synthetic feedback tripped: {reasons}")
        out["feedback"][i], out["pose"][i], out["delay"][i] = t1 - t0, t2 - t1, t3 - t2
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="run time, s (default 60)")
    ap.add_argument("--period-ms", type=float, default=1.0)
    ap.add_argument("--rpdo", choices=("torque", "combined"), default="torque",
                    help="RPDO layout: torque only (2 B, controlword in RPDO2 on change; default) or torque + "
                         "controlword (4 B)")
    ap.add_argument("--velocity-cutoff-hz", type=float, default=25.0,
                    help="low-pass on the velocity estimate (default 25; 0 is off: with quantised encoders the raw "
                         "1 ms difference destabilises phi once the motion is not mirror-symmetric)")
    ap.add_argument("--structure", choices=("estimate", "predicted_gravity", "predicted", "predicted_rate"),
                    default="estimate",
                    help="controller structure of the loop run (default estimate)")
    ap.add_argument("--compensated-delay-ms", type=float, default=2.0,
                    help="the compensated delay of the predicting structures, ms (default 2)")
    ap.add_argument("--same-process", action="store_true", help="virtual drives in this process")
    ap.add_argument("--switch-interval-us", type=float, default=100.0,
                    help="sys.setswitchinterval in both processes, us (default 100; 0 keeps Python's 5000)")
    ap.add_argument("--no-pin", dest="pin", action="store_false",
                    help="do not pin the host to CPU 0 and the drives to CPU 1 (pinning is the default)")
    ap.add_argument("--spin-us", type=float, default=None,
                    help="the host spins this long before each cycle instead of sleeping (default: the whole period)")
    ap.add_argument("--signal-log", type=Path, default=None, help="keep the run's signal log (NPZ) here")
    ap.add_argument("--floor-s", type=float, default=10.0,
                    help="first measure the machine's own stalls with a spinning thread for this long (default 10)")
    args = ap.parse_args(argv)
    switch_s = args.switch_interval_us * 1e-6
    host_pinned = pin_to_cpu(0) if args.pin else ""  # before JAX starts its threads: they inherit the CPU set
    setup_process(switch_s)

    import ragnar_jax as rj
    from ragnar_jax.controller import STRUCTURES, ControllerConfig, Gains
    from hil.bustime import pdo_cycle
    from hil.drive import DriveSettings
    from hil.loop import Runner, RunnerConfig
    from hil.model import make_controller
    from hil.safety import SafetyConfig, WorkspaceBox

    period_s = args.period_ms / 1e3
    wrench, k_wrench = (0.2, 0.0, 0.0, 0.0), int(round(0.1 / period_s))
    gains = Gains(np.array([12.0, 8.0, 4.0, 0.05]), np.full(4, 0.69), "scheduled")
    compensated_s = args.compensated_delay_ms / 1e3
    built = {structure: make_controller(rj.default_params(), gains, period_s, compensated_delay_s=compensated_s,
                                        config=ControllerConfig(cutoff_hz=args.velocity_cutoff_hz or None,
                                                                structure=structure))
             for structure in STRUCTURES}
    init_state, control_step = built[args.structure]
    per_structure = dict(zip(STRUCTURES, controllers_alone([built[s] for s in STRUCTURES])))
    alone = per_structure[args.structure]
    checks = checks_alone(SafetyConfig(workspace=WorkspaceBox((-0.15, -0.15, -0.55, -0.3), (0.15, 0.15, -0.3, 0.3)),
                                       serial_margin=0.05, parallel_margin=0.02, delay_range_s=(0.0, 0.02),
                                       compensated_delay_s=compensated_s), period_s)
    stalls_before = machine_stalls(args.floor_s) if args.floor_s > 0 else np.zeros(0)

    tmp = Path(tempfile.mkdtemp(prefix="bench-hil-"))
    config = RunnerConfig(
        period_s=period_s, paced=True, tpdo_deadline_s=0.7 * period_s,
        drive=DriveSettings(controlword_in_rpdo1=args.rpdo == "combined"),
        safety=SafetyConfig(watchdog_s=0.05, max_missed_tpdo_cycles=50, compensated_delay_s=compensated_s),
        signal_log=tmp / "bench.npz", spin_s=period_s if args.spin_us is None else args.spin_us * 1e-6)
    if args.same_process:
        channel = f"bench-hil-{uuid.uuid4().hex}"
        robot_bus = can.Bus(interface="virtual", channel=channel)
        host_bus = can.Bus(interface="virtual", channel=channel)
        robot = make_robot(robot_bus, period_s, wrench, k_wrench).start()
    else:
        from hil.pipebus import VirtualRagnarProcess

        robot = VirtualRagnarProcess(rj.default_params(), HOME, virtual_config(period_s), dt_s=min(period_s, 1e-3),
                                     wrench=wrench, wrench_at_cycle=k_wrench, cpu=1 if args.pin else None,
                                     switch_interval_s=switch_s)
        host_bus = robot.host_bus
    error = None
    try:
        report = Runner(host_bus, config, control_step, init_state).run(args.duration)
    except Exception as exc:  # printed below with the figures the signal log holds
        error, report = exc, None
    finally:
        if args.same_process:
            robot.stop()
            robot_bus.shutdown()
            host_bus.shutdown()
            robot_info = {"errors": robot.errors, "plant_error": robot.plant_error, "cycles": robot.cycle + 1}
        else:
            result = robot.stop()  # also closes host_bus
            robot_info = {"errors": result.errors, "plant_error": result.plant_error, "cycles": result.cycles,
                          "pinned": result.pinned}
    stalls_after = machine_stalls(args.floor_s) if args.floor_s > 0 else np.zeros(0)
    stalls = np.concatenate([stalls_before, stalls_after])

    with np.load(tmp / "bench.npz") as npz:
        signals = {key: npz[key] for key in npz.files}
    if args.signal_log is not None:
        shutil.copyfile(tmp / "bench.npz", args.signal_log)
    shutil.rmtree(tmp, ignore_errors=True)
    pct = lambda x, q: float(np.percentile(x, q)) if x.size else float("nan")  # noqa: E731
    periods = signals["cycle_period_s"]
    periods = periods[np.isfinite(periods)]
    compute = signals["compute_s"]
    compute = compute[np.isfinite(compute)]
    wait = signals["tpdo_wait_s"]
    wait = wait[np.isfinite(wait)]
    delay = signals["delay_s"]
    delay = delay[np.isfinite(delay)]
    cycles = int(signals["t_s"].shape[0])
    us = 1e6
    where = "same process, python-can virtual bus" if args.same_process else "separate process, PipeBus"
    print(f"bench_hil: {cycles} cycles at {args.period_ms:g} ms ({args.duration:g} s requested), virtual drives in "
          f"real-time mode, {where}; RPDO layout {args.rpdo}; controller {args.structure} (compensated "
          f"{args.compensated_delay_ms:g} ms); velocity low-pass "
          f"{args.velocity_cutoff_hz or 'off'} Hz; GIL switch interval {1e6 * sys.getswitchinterval():g} us; "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
          + (f"; host {host_pinned}, drives {robot_info.get('pinned')}" if args.pin else ""))
    if periods.size:
        print(f"  cycle period   mean {us * periods.mean():8.1f} us   p99 {us * pct(periods, 99):8.1f} us   "
              f"max {us * periods.max():8.1f} us")
        print(f"  period error   p99 {us * pct(np.abs(periods - period_s), 99):8.1f} us   (target <= 200 us)")
        print(f"  cycles > 2 ms  {int(np.sum(periods > 2e-3))}   (target 0); > 1.5 periods "
              f"{int(np.sum(periods > 1.5 * period_s))}")
    if args.floor_s > 0:
        print(f"  machine floor: a thread spinning on the host's CPU for 2 x {args.floor_s:g} s alone lost the CPU "
              f"{int(np.sum(stalls > 2e-3))} times for > 2 ms ({30 / args.floor_s * np.sum(stalls > 2e-3):.0f} per "
              f"minute), {int(np.sum(stalls > 1e-3))} times for > 1 ms, longest {1e3 * stalls.max(initial=0):.1f} ms")
    if report is not None:
        print(f"  deadline misses {report.missed_deadlines}   cycles with a late TPDO {report.late_tpdo_cycles}")
        if args.floor_s > 0:
            threshold = config.late_threshold_s
            loop_rate = report.late_cycles / max(cycles * period_s, 1e-9) * 60
            floor_rate = np.sum(stalls > threshold) / (2 * args.floor_s) * 60
            ratio = loop_rate / floor_rate if floor_rate > 0 else float("inf") if loop_rate > 0 else 0.0
            print(f"  late cycles (last torque held) {report.late_cycles}: {loop_rate:.1f} per minute; the machine's "
                  f"own stalls over {1e3 * threshold:g} ms, measured before and after the run: {floor_rate:.1f} per "
                  f"minute; ratio {ratio:.2f}   (goal <= 1: the loop adds no late cycles)")
    else:
        print(f"  cycles with a late TPDO {int(np.sum(~signals['tpdo_fresh'].all(axis=1)))}")
    print(f"  controller compute in the loop   p99 {us * pct(compute, 99):7.1f} us   max "
          f"{us * (compute.max() if compute.size else np.nan):7.1f} us   (target p99 <= 150 us)")
    print(f"  controller compute alone         p50 {us * np.median(alone):7.1f} us   p99 "
          f"{us * np.percentile(alone, 99):7.1f} us   ({alone.size} calls)")
    for structure, times in per_structure.items():
        print(f"  controller cycle at B = 1, {structure:17s} p50 {us * np.median(times):7.1f} us   p99 "
              f"{us * np.percentile(times, 99):7.1f} us   max {us * times.max():7.1f} us   (alone, in turn, "
              f"{times.size} calls each)")
    checks_total = sum(checks.values())
    print("  safety checks per cycle alone    " + "   ".join(
        f"{name} p50 {us * np.median(t):5.1f} us p99 {us * np.percentile(t, 99):5.1f} us" for name, t in
        (*checks.items(), ("all", checks_total))) + f"   ({checks_total.size} cycles)")
    print(f"  SYNC -> all TPDOs in             p50 {us * pct(wait, 50):7.1f} us   p99 {us * pct(wait, 99):7.1f} us")
    print(f"  measured delay (SYNC -> torque RPDO sent)  median {us * pct(delay, 50):7.1f} us   p99 "
          f"{us * pct(delay, 99):7.1f} us   max {us * (delay.max() if delay.size else np.nan):7.1f} us   "
          f"(compensated {args.compensated_delay_ms:g} ms)")
    if report is not None and report.warnings:
        print("  " + "; ".join(f"warning: {w}" for w in report.warnings))
    for layout, rpdo_bytes in (("torque", 2), ("combined", 4)):
        bt = pdo_cycle(1_000_000.0, rpdo_bytes=rpdo_bytes)
        print(f"  bus-time model, RPDO {layout:8s} ({bt.frames} frames) at 1 Mbit/s: nominal "
              f"{1e3 * bt.nominal_s:.3f} ms, worst case {1e3 * bt.worst_s:.3f} ms   (target <= 0.9 ms)")
    if report is not None:
        print(f"  trip: {report.trip or 'none'}; shutdown: all power off {report.shutdown.all_power_off}")
    else:
        print(f"  the run ended with {type(error).__name__}: {error}")
    print(f"  virtual drives saw {robot_info['cycles']} SYNCs; emulator errors {len(robot_info['errors'])}; plant "
          f"error {robot_info['plant_error'] or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
