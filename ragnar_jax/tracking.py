"""Offline simulation of plans (issue 15, items 3-5): the plant under the tracking impedance
controller following a `plan.Plan`, batched over tasks (pick/place locations) x delays x
payloads, with the object's contact force on the plant.

Each control period the controller reads the plan at t_k (pose, velocity, acceleration, the
phase's kp and zeta), adds the model feedforward M_z(z_d) z_ddot_d + h(z_d, z_dot_d) + g(z_d)
(its own model, carrying the part's stated mass while the part is held), and runs
`controller.control_update` on the delayed, optionally quantised encoder angles; the plant
(RK4, step dt) feels the torque command (saturated, optionally quantised), the carried part
(its true mass, from the end of the contact phase to the end of release) and the contact
wrench of `contact` at the start of every step while the object stands at the pick point
(`plan.object_present`: until the part is picked). Everything is traceable and differentiable in
the plan's durations and schedule (with quantise off), so `design` can optimise through it.

Figures per scenario (`Outcome`): place error (the tool tip's largest distance from its
reference during the release phase, where the reference is the place pose), the peak contact
force, the peak requested torque over the drive limit, the largest position tracking error,
and divergence (the run stopped: non-finite, singular, out of the box, FK lost) or a
tracking-error trip (the error above `trip_error`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import sampled, soa_model, trajectory as tr
from .contact import Contact, tool_tip
from .controller import ControllerConfig, control_update, home_masses, init_state, torque_request
from .integrate import has_friction
from .params import arm_torque_limit, with_payload
from .plan import CycleInputs, Plan, carrying, cycle_inputs_core, object_present, present_wrench
from .simulate import Status, checked_step, divergence_box
from .types import Array, RobotParams


class Outcome(NamedTuple):
    """Per scenario (B,) unless noted; records (R = periods) for the plots."""

    place_error: Array  # m, tool tip vs the place pose, worst over the release phase
    peak_force: Array  # N, contact force, max over every plant step
    peak_torque_ratio: Array  # max |tau requested| / the drive's arm torque limit
    tracking_error: Array  # m, max |p - p_d| over the run
    diverged: Array  # bool: status != OK or the tracking error tripped
    status: Array  # int32 Status (OK where only the trip fired)
    tripped: Array  # bool, tracking error above trip_error
    t: Array  # (R,) s
    pose: Array  # (B, R, 4) plant pose at t
    reference: Array  # (B, R, 4)
    tau: Array  # (B, R, 4) N m requested (before saturation)
    force: Array  # (B, R) N, contact force at t
    phase: Array  # (B, R) int


class Setup(NamedTuple):
    """The batch: one row per scenario, (B,) each; the delays may instead be (B, R), one per
    control period (a delay that changes during the run, and the runner's estimate of it)."""

    measurement_delay: Array  # s
    payload: Array  # kg, the part's true mass
    payload_known: Array  # kg, the mass the feedforward carries (the plan's stated part)
    compensated_delay: Array  # s, the delay the reference timing makes up for


def _rows(x):
    return jnp.asarray(x).T  # (B, 4) -> (4, B)


class Stream(NamedTuple):
    """The per-cycle inputs of a batch, (R, 4, B) or (R, B): what the loop reads each period."""

    inputs: CycleInputs  # reference, reference_velocity, feedforward, kp, zeta (R, 4, B); phase (R, B)
    pose: Array  # (R, 4, B) z_d(t_k), for the records and the tracking error
    held: Array  # (R, B) bool, the part is carried (the plant's payload)


def stream_core(cparams: RobotParams, plan: Plan, setup: Setup, periods: int,
                contact_feedforward: bool = True, dynamic: bool = True,
                velocity_cutoff_hz: float | None = None) -> Stream:
    """The controller inputs of every period of a batch (plan leaves with a leading axis B;
    kp, zeta (P, 4) or (B, P, 4)), traceable. dynamic=False feeds forward only gravity (and
    the contact) at the reference, without M z_ddot + h: the baseline the tests compare with.
    velocity_cutoff_hz: the loop's controller's velocity low-pass (its config.cutoff_hz), which
    the reference velocity goes through too (`plan.reference_rate`)."""
    motion = plan.motion
    batch = jnp.shape(motion.waypoints)[0]
    dtype = jnp.asarray(motion.waypoints).dtype
    kp_all = jnp.broadcast_to(jnp.asarray(plan.kp, dtype), (batch,) + jnp.shape(plan.kp)[-2:])
    per_task = plan.replace(kp=kp_all, zeta=jnp.broadcast_to(jnp.asarray(plan.zeta, dtype),
                                                             kp_all.shape),
                            payload=jnp.zeros(batch, dtype))
    t = jnp.arange(periods, dtype=dtype) * plan.control_period
    ar_c = soa_model.arms(cparams)

    def one(p, tc, m):
        cin = cycle_inputs_core(cparams, ar_c, p, t, tc, m, contact_feedforward, dynamic,
                                velocity_cutoff_hz)
        return cin, tr.evaluate_core(p.motion, t).pose, carrying(p, cin.phase)

    cin, pose, held = jax.vmap(one)(per_task, jnp.asarray(setup.compensated_delay, dtype),
                                    jnp.asarray(setup.payload_known, dtype))
    lanes = lambda a: jnp.moveaxis(a, 0, -1)  # noqa: E731  (B, R, ...) -> (R, ..., B)
    return Stream(CycleInputs(*(lanes(x) for x in cin)), lanes(pose), lanes(held))


def loop_core(params: RobotParams, cparams: RobotParams, plan: Plan, stream: Stream,
              setup: Setup, config: ControllerConfig, *, dt: float = 1e-3,
              quantise: bool = False, max_delay: float = 0.02, trip_error: float = 0.02,
              friction: bool = True, feedforward: bool = True,
              torque_slope: float | None = None, active=None) -> Outcome:
    """The batched closed loop on a precomputed `Stream`, traceable. plan: its motion's first
    waypoint, the contact (leaves with a leading axis B), the phase names, the damping law and
    the control period are read here. Static: dt, quantise, max_delay, trip_error, friction,
    feedforward (off: the report's compensation h_hat + g_hat, the reference still tracked),
    torque_slope (per mille of rated torque per s, 0x6087: the applied torque moves toward each
    command by at most slope x period, from the first command on; None: at once). active
    (traced int, None: every period): only the first `active` periods count; the state stays
    frozen after them, so one compiled horizon serves shorter runs with the same figures."""
    period = float(plan.control_period)
    n_sub = int(round(period / dt))
    periods = stream.held.shape[0]
    motion = plan.motion
    batch = jnp.shape(motion.waypoints)[0]
    dtype = jnp.asarray(motion.waypoints).dtype
    k_release = plan.phase_names.index("release")
    ar_p, ar_c = soa_model.arms(params), soa_model.arms(cparams)
    m_home = home_masses(cparams)[:, None]
    limit = arm_torque_limit(params)
    lo, hi = divergence_box(params, 0.05, 0.5)
    con = Contact(*(jnp.asarray(x, dtype) for x in plan.contact))
    con = con._replace(centre=con.centre.T)  # (2, B): the elementwise layout of the wrench
    delayed = max_delay > 0
    n_line = int(np.ceil(max_delay / dt - 1e-9)) + 2
    d_meas = jnp.asarray(setup.measurement_delay, dtype) / dt
    # a delay per period (B, R) goes into the scan beside the stream; a constant one (B,) stays
    d_rows = d_meas.T if d_meas.ndim == 2 else None
    drive = params.drive

    def measure(z):
        kin = soa_model.kinematics(params, ar_p, z)
        return sampled.encoder_theta(drive, soa_model.joint_angles(kin), quantise)

    start = _rows(motion.waypoints[:, 0])
    theta0 = measure(start)
    pose0, _ = soa_model.fk_newton(cparams, ar_c, jnp.cos(theta0), jnp.sin(theta0), tuple(start),
                                   config.fk_iterations + 5)
    ctrl0 = init_state(cparams, jnp.stack(pose0), theta0)
    zero4 = jnp.zeros_like(start)
    zeros = jnp.zeros(batch, dtype)
    carry0 = (start, zero4, ctrl0, sampled.delay_line(n_line, theta0) if delayed else None,
              jnp.zeros(batch, jnp.int32), zeros, zeros, zeros, jnp.zeros((), jnp.int32), zero4)
    max_step = None if torque_slope is None else sampled.slope_step(drive, torque_slope, period)

    def period_step(c, xs):
        z, zd, ctrl, meas, status, peak_f, peak_tau, err_max, k, applied = c
        (cin, rp, held), d_k = xs
        theta_m = (sampled.delay_read(meas, d_meas if d_k is None else d_k) if delayed
                   else measure(z))
        ctrl_new, out = control_update(
            cparams, ar_c, plan.damping_law, cin.kp, cin.zeta, m_home, config, ctrl, theta_m,
            cin.reference, period, 0.0, reference_velocity=cin.reference_velocity,
            feedforward=cin.feedforward if feedforward else None)
        ok = status == 0
        status = jnp.where(ok & ~out.fk_ok, int(Status.ESTIMATE_LOST), status)
        running = status == 0
        ctrl_new, request = torque_request(cparams.drive, config, ctrl_new, out.tau, quantise)
        cmd = jnp.where(running, sampled.torque_command(drive, request, quantise), 0.0)
        if max_step is not None:  # the robot is held at the start: the first command at once
            cmd = jnp.where(k == 0, cmd, sampled.slew(applied, cmd, max_step))
        ctrl = jax.tree_util.tree_map(lambda n, o: jnp.where(running, n, o), ctrl_new, ctrl)
        peak_tau = jnp.maximum(peak_tau, jnp.where(running, jnp.max(jnp.abs(out.tau), 0), 0.0))
        err = jnp.sqrt(jnp.sum((z[:3] - rp[:3]) ** 2, axis=0))
        err_max = jnp.maximum(err_max, jnp.where(running, err, 0.0))
        plant = with_payload(params, jnp.where(held, setup.payload, 0.0))
        present = object_present(plan, cin.phase)  # the object until the part is picked
        pushed = lambda z, zd: present_wrench(params, con, present, z, zd)  # noqa: E731
        fz0 = pushed(z, zd)[2]

        def substep(sc, _):
            z, zd, meas, status, peak_f = sc
            w = pushed(z, zd)
            z1, zd1, code = checked_step(plant, ar_p, z, zd, cmd, w, dt, friction, lo, hi)
            status = jnp.where((status == 0) & (code != 0), code, status)
            keep = status == 0
            z, zd = jnp.where(keep, z1, z), jnp.where(keep, zd1, zd)
            peak_f = jnp.maximum(peak_f, jnp.where(keep, w[2], 0.0))
            if delayed:
                meas = sampled.delay_push(meas, measure(z))
            return (z, zd, meas, status, peak_f), None

        (z1, zd1, meas, status, peak_f), _ = jax.lax.scan(
            substep, (z, zd, meas, status, peak_f), None, length=n_sub)
        new = (z1, zd1, ctrl, meas, status, peak_f, peak_tau, err_max, k + 1, cmd)
        if active is not None:  # past the run's own horizon: nothing moves, nothing counts
            new = jax.tree_util.tree_map(lambda n, o: jnp.where(k < active, n, o), new, c)
        return new, (z, out.tau, fz0)

    step = jax.checkpoint(period_step)
    carry, (zs, taus, forces) = jax.lax.scan(step, carry0, (stream, d_rows), length=periods)
    refs, phases = stream.pose, stream.inputs.phase
    _, _, _, _, status, peak_f, peak_tau, err_max, _, _ = carry
    rows = lambda a: a.transpose(2, 0, 1)  # noqa: E731  (R, 4, B) -> (B, R, 4)
    pose, refp = rows(zs), rows(refs)
    tip = jnp.stack(tool_tip(params, *[pose[..., i] for i in range(4)])[0], -1)
    tip_ref = jnp.stack(tool_tip(params, *[refp[..., i] for i in range(4)])[0], -1)
    miss = jnp.sqrt(jnp.sum((tip - tip_ref) ** 2, axis=-1) + 1e-30)  # (B, R)
    release = phases.T == k_release
    if active is not None:
        release = release & (jnp.arange(periods) < active)
    place_error = jnp.max(jnp.where(release, miss, 0.0), axis=1)
    tripped = err_max > trip_error
    return Outcome(place_error, peak_f, peak_tau / limit, err_max, (status != 0) | tripped,
                   status, tripped, jnp.arange(periods) * period, pose, refp, rows(taus),
                   forces.T, phases.T)


def track_core(params: RobotParams, cparams: RobotParams, plan: Plan, setup: Setup,
               config: ControllerConfig, *, periods: int, contact_feedforward: bool = True,
               **static) -> Outcome:
    """`stream_core` then `loop_core`, traceable (the optimiser's objective)."""
    stream = stream_core(cparams, plan, setup, periods, contact_feedforward,
                         velocity_cutoff_hz=config.cutoff_hz)
    return loop_core(params, cparams, plan, stream, setup, config, **static)


_stream = jax.jit(stream_core, static_argnames=("periods", "contact_feedforward", "dynamic",
                                                "velocity_cutoff_hz"))
_loop = jax.jit(loop_core, static_argnames=("config", "dt", "quantise", "max_delay", "trip_error",
                                            "friction", "feedforward", "torque_slope"))


class LoopShape(NamedTuple):
    """The compiled shape of a closed-loop run: scenarios per call, control periods per call."""

    lanes: int
    periods: int


def chunk_rows(n: int, lanes: int) -> np.ndarray:
    """Row indices of n scenarios in calls of `lanes` each, (calls, lanes): the last call
    padded by repeating the last scenario (a real one, so it runs like the others); `track`
    keeps only the first n rows of the results."""
    if n < 1 or lanes < 1:
        raise ValueError(f"chunk_rows: expected n >= 1 scenarios and lanes >= 1, got {n}, {lanes}")
    calls = -(-n // lanes)
    return np.minimum(np.arange(calls * lanes), n - 1).reshape(calls, lanes)


def stack_plans(plans) -> Plan:
    """One batched Plan from plans with the same phases, law, margins and period (numpy)."""
    first = plans[0]
    for p in plans[1:]:
        if jax.tree_util.tree_structure(p) != jax.tree_util.tree_structure(first):
            raise ValueError("plans to stack must share phase names, damping law, margins and "
                             "control period")
        if np.shape(p.motion.waypoints) != np.shape(first.motion.waypoints):
            raise ValueError("plans to stack must have the same number of waypoints")
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *plans)


def horizon(plan: Plan, settle: float = 0.1) -> int:
    """Control periods covering the longest plan of a batch plus `settle` s, (int)."""
    dur = np.max(np.asarray(tr.motion_duration(plan.motion)))
    return int(np.ceil((dur + settle) / plan.control_period))


def _delay_cases(values, name: str):
    """Delays (s): a list or tuple whose entries are each a number or a stream (one per control
    period from 0), an array of numbers, or a (D, R) array of D streams; checked: (a list of
    floats and 1-D float64 arrays, whether any is a stream)."""
    if isinstance(values, (list, tuple)):
        items = list(values)
    else:
        arr = np.asarray(values, dtype=np.float64)
        items = list(arr) if arr.ndim == 2 else list(np.atleast_1d(arr))
    out = []
    for item in items:
        arr = np.asarray(item, dtype=np.float64)
        if arr.ndim > 1 or arr.size == 0:
            raise ValueError(f"{name}: expected delays (s), each a number or a 1-D stream, got "
                             f"shape {arr.shape}")
        if not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
            raise ValueError(f"{name}: expected finite values >= 0, got {arr.tolist()}")
        out.append(arr if arr.ndim == 1 else float(arr))
    if not out:
        raise ValueError(f"{name}: expected at least one delay")
    return out, any(isinstance(x, np.ndarray) for x in out)


def _as_rows(cases, run: int) -> np.ndarray:
    """(D, run) per-period delays: a number repeated, a stream cut to run periods or held at its
    last value past its end."""
    def row(x):
        if not isinstance(x, np.ndarray):
            return np.full(run, x)
        return np.concatenate([x[:run], np.full(max(0, run - len(x)), x[-1])])
    return np.stack([row(x) for x in cases])


def track(params: RobotParams, plan: Plan, *, delays=(0.0,), payloads=None, known_payload=None,
          compensated_delay=None,
          controller_params: RobotParams | None = None,
          config: ControllerConfig = ControllerConfig(), quantise: bool = False,
          dt: float = 1e-3, settle: float = 0.1, trip_error: float = 0.02,
          feedforward: bool = True, contact_feedforward: bool = True, dynamic: bool = True,
          periods: int | None = None, torque_slope: float | None = None,
          shape: LoopShape | None = None, per_period: bool = False) -> Outcome:
    """Every task of a plan (one Plan, or a batched one from `stack_plans`) x every delay x
    every payload (default: the plan's), in one run. payloads: true part masses (kg);
    known_payload: the mass the controller's feedforward carries (default: the true one, the
    part's stated mass); delays: the actual measurement delays (s), each a number or a stream
    (one per control period from t = 0, held at its last value past its end: a delay that
    changes during the run); compensated_delay: the delay the reference timing assumes: None
    (default) the actual one of each scenario (a runner that knows its delay), a number (a
    fixed tau_c), or one entry per delay, each a number or a stream (the runner's estimate,
    `ragnar_jax.delay`); per_period: run every delay as a stream even if none is (the same
    figures, and the compiled loop a streamed run uses); torque_slope: the drives' 0x6087
    (per mille/s; `sampled.TORQUE_SLOPE_PERMILLE_PER_S` is what the runner writes), None:
    torque applied at once. shape: run in calls of shape.lanes scenarios (the last padded,
    `chunk_rows`) over max(horizon, shape.periods) periods (the extra ones frozen, `loop_core`'s
    active), so runs of other sizes reuse one compiled loop with the same figures; None: one
    call of every scenario over the horizon. Returns an Outcome with leading axis
    B = tasks x delays x payloads, in that order (C order)."""
    if np.ndim(plan.motion.waypoints) == 2:
        plan = stack_plans([plan])
    n_task = np.shape(plan.motion.waypoints)[0]
    cases, streamed = _delay_cases(delays, "delays")
    if compensated_delay is None:
        comp_cases = cases
    elif not isinstance(compensated_delay, (list, tuple)) and np.ndim(compensated_delay) == 0:
        comp_cases, _ = _delay_cases([compensated_delay] * len(cases), "compensated_delay")
    else:
        comp_cases, comp_streamed = _delay_cases(compensated_delay, "compensated_delay")
        if len(comp_cases) != len(cases):
            raise ValueError(f"compensated_delay: expected one entry per delay ({len(cases)}), "
                             f"got {len(comp_cases)}")
        streamed = streamed or comp_streamed
    streamed = streamed or per_period
    payloads = np.atleast_1d(np.asarray(np.asarray(plan.payload).reshape(-1)[0] if payloads is None
                                        else payloads, dtype=np.float64))
    if payloads.ndim != 1 or not np.all(np.isfinite(payloads)) or np.any(payloads < 0):
        raise ValueError(f"payloads: expected finite values >= 0, got {payloads.tolist()}")
    for name in ("contact", "release"):
        if name not in plan.phase_names:
            raise ValueError(f"plan phases {list(plan.phase_names)} lack {name!r}")
    task, di, m = np.meshgrid(np.arange(n_task), np.arange(len(cases)), payloads, indexing="ij")
    task, di, m = task.ravel(), di.ravel(), m.ravel()
    known = m if known_payload is None else np.full_like(m, float(known_payload))
    n = periods if periods is not None else horizon(plan, settle)
    lanes, run = (len(task), n) if shape is None else (int(shape.lanes), max(n, int(shape.periods)))
    if streamed:
        d_all, comp_all = _as_rows(cases, run)[di], _as_rows(comp_cases, run)[di]
    else:
        d_all, comp_all = np.asarray(cases)[di], np.asarray(comp_cases)[di]
    cparams = params if controller_params is None else controller_params
    top = max(float(np.max(np.asarray(x))) for x in cases)
    static = dict(dt=dt, quantise=quantise, max_delay=float(max(top, dt)),
                  trip_error=trip_error, friction=has_friction(params), feedforward=feedforward,
                  torque_slope=None if torque_slope is None else float(torque_slope))
    pick = lambda tree, rows: jax.tree_util.tree_map(lambda x: np.asarray(x)[rows], tree)  # noqa: E731
    sched = lambda a, rows: np.asarray(a)[rows] if np.ndim(a) == 3 else np.asarray(a)  # noqa: E731
    outs = []
    for r in chunk_rows(len(task), lanes):
        rows = task[r]
        # payload per lane too: a leaf shaped by the plans, not the lanes, would retrace
        batched = plan.replace(motion=pick(plan.motion, rows), contact=pick(plan.contact, rows),
                               kp=sched(plan.kp, rows), zeta=sched(plan.zeta, rows),
                               payload=known[r])
        setup = Setup(d_all[r], m[r], known[r], comp_all[r])
        stream = _stream(cparams, batched, setup, periods=run,
                         contact_feedforward=contact_feedforward, dynamic=dynamic,
                         velocity_cutoff_hz=config.cutoff_hz)
        # a shaped call always masks (one signature for every run length); an unshaped one
        # runs exactly its own periods and needs no mask in the loop
        outs.append(_loop(params, cparams, batched, stream, setup, config, **static,
                          active=None if shape is None else np.int32(n)))
    if len(outs) == 1 and run == n:
        return outs[0]
    b = len(task)
    joined = {k: np.concatenate([np.asarray(getattr(o, k)) for o in outs])[:b]
              for k in Outcome._fields if k != "t"}
    for k in ("pose", "reference", "tau", "force", "phase"):
        joined[k] = joined[k][:, :n]
    return Outcome(t=np.asarray(outs[0].t)[:n], **joined)
