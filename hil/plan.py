"""A pick-and-place plan on the drives (``ragnar hil --plan``): the plan's reference streamed
to the tracking impedance controller, one row per cycle, with its impedance schedule.

``plan_controller`` samples the plan at the run's period and precomputes every cycle's
controller inputs (``ragnar_jax.plan.cycle_inputs``: the reference, its velocity, the model
feedforward with the part while it is carried, kp and zeta; the stream the offline
``ragnar_jax.tracking`` feeds its controller). It wraps ``hil.model.make_tracking_controller``:
``init_state`` refuses to start unless the robot stands within ``hil.excite.START_TOLERANCE``
(and the tracking bound) of the plan's first waypoint (the run never moves it there itself), and cycle k sends row k
(the last row, the end at rest, after the end). ``plan_gains_file`` states what the runner
enforces, as a gains file would: the plan's controller, its verified delays, its singularity
margins and the robot's workspace box. ``log_figures`` reads the place error and the peak
contact force back from a run's signal log, as ``ragnar_jax.tracking`` defines them offline.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ragnar_jax.contact import tool_tip
from ragnar_jax.controller import ControllerConfig
from ragnar_jax.io import GainsFile, PlanFile
from ragnar_jax.plan import Plan, Sampled, carrying, cycle_inputs, object_present, sample
from ragnar_jax.types import RobotParams

from hil.excite import START_TOLERANCE, require_start
from hil.model import Carried, Schedule, make_tracking_controller

# The tracking-error bound (m, m, m, rad) when neither --tracking-bound nor the plan file's
# worst tracking error gives one; from the file it is TRACKING_BOUND_FACTOR times that error on
# x, y and z, at least TRACKING_BOUND_FLOOR_M, and DEFAULT_TRACKING_BOUND's phi.
DEFAULT_TRACKING_BOUND = (0.02, 0.02, 0.02, 0.2)
TRACKING_BOUND_FACTOR = 2.0
TRACKING_BOUND_FLOOR_M = 0.002
# The schedule runs on past the plan's end for this many time constants of the velocity
# low-pass, so its last row, held after the end, has the filtered reference velocity at rest.
SETTLE_TIME_CONSTANTS = 20.0


def plan_gains_file(params: RobotParams, pf: PlanFile, command: str) -> GainsFile:
    """What the runner checks a plan against, as a gains file would state it: the first phase's
    gains, the plan's control period, controller, compensated delay, verified delays and
    singularity margins, the robot's workspace box and the file's parameter digest."""
    plan = pf.plan
    return GainsFile(
        gains=plan.gains(0), control_period_s=float(plan.control_period), delays_s=tuple(pf.delays_s),
        workspace_lower=tuple(np.asarray(params.workspace.lower, float).tolist()),
        workspace_upper=tuple(np.asarray(params.workspace.upper, float).tolist()),
        params_sha256=pf.params_sha256, tool_version=pf.tool_version, created=pf.created, command=command,
        controller=pf.controller, compensated_delay_s=float(pf.compensated_delay_s),
        serial_margin=float(plan.margins.serial), parallel_margin=float(plan.margins.parallel))


def tracking_bound(pf: PlanFile, override=None) -> tuple[tuple[float, float, float, float], str]:
    """(bound (x, y, z m, phi rad), where it came from): ``override`` if given, else from the
    file's worst tracking error, else DEFAULT_TRACKING_BOUND."""
    if override is not None:
        return tuple(float(b) for b in override), "--tracking-bound"
    worst = pf.metrics.get("worst_tracking_error_m")
    if worst is None:
        return DEFAULT_TRACKING_BOUND, "the default (the plan file states no worst tracking error)"
    xyz = max(TRACKING_BOUND_FACTOR * float(worst), TRACKING_BOUND_FLOOR_M)
    return (xyz, xyz, xyz, DEFAULT_TRACKING_BOUND[3]), (
        f"{TRACKING_BOUND_FACTOR:g} x the plan file's worst tracking error {1e3 * float(worst):.2f} mm")


def carried_part(plan: Plan, sampled: Sampled) -> Carried:
    """The part as the plant carries it: the plan's payload over the cycles that start while it
    is held (``ragnar_jax.plan.carrying``: from the end of the contact phase to the end of
    release), as ``ragnar_jax.tracking`` carries it, in plant time."""
    held = np.flatnonzero(np.asarray(carrying(plan, np.asarray(sampled.phase))))
    if not len(held):
        return Carried(0.0, 0.0, 0.0)
    t = np.asarray(sampled.t, dtype=np.float64)
    period = float(t[1] - t[0]) if len(t) > 1 else float(plan.control_period)
    return Carried(float(plan.payload), float(t[held[0]]), float(t[held[-1]]) + period)


def object_gone_at(plan: Plan, sampled: Sampled) -> float:
    """Plant time (s) from which the plan's object no longer stands at the pick point: the start
    of the first cycle where ``ragnar_jax.plan.object_present`` is False (the part is picked),
    as ``ragnar_jax.tracking`` steps its plant; inf if it stays."""
    gone = np.flatnonzero(~np.asarray(object_present(plan, np.asarray(sampled.phase))))
    return float(np.asarray(sampled.t, dtype=np.float64)[gone[0]]) if len(gone) else math.inf


def plan_schedule(params: RobotParams, plan: Plan, period_s: float,
                  compensated_delay_s: float = 0.0,
                  velocity_cutoff_hz: float | None = None) -> tuple[Sampled, Schedule]:
    """The plan every ``period_s`` (``ragnar_jax.plan.sample``: the reference and phase at each
    cycle's time) and the controller's stream, the one ``ragnar_jax.tracking`` simulates
    (``ragnar_jax.plan.cycle_inputs``: the reference and its velocity at the compensated
    instants, the model feedforward of the controller's model ``params`` with the part while it
    is carried and the object's push, the scheduled kp and zeta). velocity_cutoff_hz: the
    controller's velocity low-pass (its config.cutoff_hz), which the reference velocity goes
    through too, as offline; the schedule then has rows past the plan's end until that
    velocity is at rest (``SETTLE_TIME_CONSTANTS``), the sampled plan none."""
    sampled = sample(plan, period_s)
    settle = 0.0 if velocity_cutoff_hz is None else SETTLE_TIME_CONSTANTS / (2 * np.pi * velocity_cutoff_hz)
    _, cin = cycle_inputs(params, plan, compensated_delay_s, period_s=period_s,
                          velocity_cutoff_hz=velocity_cutoff_hz, settle_s=settle)
    return sampled, Schedule(cin.reference, cin.reference_velocity, cin.feedforward, cin.kp, cin.zeta)


def plan_controller(params: RobotParams, pf: PlanFile, period_s: float,
                    config: ControllerConfig | None = None, compensated_delay_s: float | None = None,
                    tracking_bound=None):
    """``(init_state, control_step, sampled)`` for ``hil.loop.Runner`` (with
    ``reference_of=hil.loop.reference_from_state``); config and compensated_delay_s default to
    the plan file's. The start must lie within START_TOLERANCE of the first waypoint, and within
    ``tracking_bound`` (4,) if given (its first cycle would trip otherwise). ValueError if the
    plan cannot be streamed."""
    plan = pf.plan
    config = pf.controller if config is None else config
    compensated = float(pf.compensated_delay_s if compensated_delay_s is None else compensated_delay_s)
    sampled, schedule = plan_schedule(params, plan, period_s, compensated, config.cutoff_hz)
    init_inner, control_step = make_tracking_controller(params, plan.damping_law, period_s, schedule, config,
                                                        compensated)
    first = start_of(plan)
    tolerance = START_TOLERANCE if tracking_bound is None else tuple(
        min(a, float(b)) for a, b in zip(START_TOLERANCE, tracking_bound))

    def init_state(theta0):
        state = init_inner(theta0)
        require_start(state.pose, first, "the plan starts at its first waypoint", "the first waypoint", tolerance)
        return state

    return init_state, control_step, sampled


class LogFigures(NamedTuple):
    """A run's figures from its signal log."""

    place_error_m: float  # the tool tip's largest distance from the reference's during release (nan: none logged)
    peak_force_n: float  # the largest contact force logged (nan: none in the log)
    tracking_error_m: float  # the largest |p_hat - p_d| over the logged cycles
    release_cycles: int  # logged cycles in the release phase


def contact_per_cycle(contact_log, period_s: float, n_cycles: int) -> np.ndarray:
    """The plant's contact force at each cycle's start, (n_cycles,) N, from its (start time s,
    force N) log of every substep (nan where the log has none)."""
    out = np.full(n_cycles, np.nan)
    if not contact_log:
        return out
    t, force = np.asarray(contact_log, dtype=np.float64).T
    k = np.round(t / period_s).astype(np.int64)
    at_cycle = np.abs(t - k * period_s) < 1e-6 * period_s + 1e-12
    keep = at_cycle & (k >= 0) & (k < n_cycles)
    out[k[keep]] = force[keep]
    return out


def log_figures(params: RobotParams, plan: Plan, sampled: Sampled, pose, contact_force=None) -> LogFigures:
    """Place error (the tool tip of the logged pose estimate against the tool tip of the plan's
    pose at the same cycle, largest over the release phase, as ``ragnar_jax.tracking`` measures
    it offline), the peak of the logged contact force and the largest position tracking error.
    pose (n, 4): the log's rows, cycle k at t = k * period; contact_force: the logged forces
    (any number, e.g. the virtual plant's of every substep) or None."""
    pose = np.asarray(pose, dtype=np.float64)
    n = min(len(pose), len(sampled.t))
    pose, ref = pose[:n], np.asarray(sampled.pose[:n], dtype=np.float64)
    tip = np.stack(tool_tip(params, *(pose[:, i] for i in range(4)))[0], -1)
    tip_ref = np.stack(tool_tip(params, *(ref[:, i] for i in range(4)))[0], -1)
    release = np.asarray(sampled.phase[:n]) == plan.phase_index("release")
    miss = np.sqrt(np.sum((np.asarray(tip) - np.asarray(tip_ref)) ** 2, axis=-1))
    force = None if contact_force is None else np.asarray(contact_force, dtype=np.float64)
    return LogFigures(
        place_error_m=float(miss[release].max()) if release.any() else float("nan"),
        peak_force_n=float(np.nanmax(force)) if force is not None and np.isfinite(force).any() else float("nan"),
        tracking_error_m=float(np.sqrt(np.sum((pose[:, :3] - ref[:, :3]) ** 2, axis=-1)).max()) if n else float("nan"),
        release_cycles=int(release.sum()))


def start_of(plan: Plan) -> np.ndarray:
    """The plan's first waypoint (4,), where the robot must stand."""
    return np.asarray(plan.motion.waypoints[0], dtype=np.float64)

