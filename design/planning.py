"""Pick-and-place design by gradient (issue 15, item 5): choose the cycle's timing (a time
scale per segment of the time-optimal cycle at the default limits) and the impedance schedule
(kp, zeta per phase) with optax, through the batched closed loop of `ragnar_jax.tracking`,
over training pick/place pairs x delays x payloads:

    minimise  mean cycle time  s.t.  peak torque <= limit, place error <= spec, peak contact
              force <= spec, tracking error under the trip (no divergence),

each constraint a squared hinge per scenario at a margin under its limit. The best iterate
that meets every constraint on the training set is kept; it is then verified, with the
deployed sensor chain (quantised encoders and torque steps) compensating the delay as the runner
will (its estimate of the delay it measures, or the file's fixed delay), on pairs never used in
training and on the delays' midpoints (the held-out discipline of `ragnar tune`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ragnar_jax import (contact as ct, delay as rd, plan as pl, regions, sampled, soa_model,
                        tracking as tk, trajectory as tr)
from ragnar_jax.controller import ControllerConfig
from ragnar_jax.params import arm_torque_limit
from ragnar_jax.types import RobotParams


@dataclass(frozen=True)
class PlanSpec:
    """What `ragnar plan` designs for; every field has a default (the issue's benchmark)."""

    pick: tuple = (-0.13, -0.10, -0.45, 0.0)
    place: tuple = (-0.02, 0.10, -0.45, 0.0)
    approach_height_m: float = 0.025
    payload_kg: float = 0.1
    dwell_pick_s: float = 0.05
    dwell_place_s: float = 0.05
    squeeze_m: float = 0.002  # how far the object's top lies above the tool tip at the pick
    object_stiffness: float = ct.TOMATO["stiffness"]
    object_damping: float = ct.TOMATO["damping"]
    force_limit_n: float = 5.0
    place_error_m: float = 1e-3
    torque_fraction: float = 0.95  # of the drive's arm torque limit
    constraint_margin: float = 0.8  # training aims at this fraction of every limit
    delays_s: tuple = (0.0, 0.01, 0.02)
    payloads_kg: tuple = (0.0, 0.5)
    train_pairs: int = 3  # the spec's own pair plus this many - 1 random ones
    held_out_pairs: int = 8
    held_out_payloads_kg: tuple = (0.0, 0.25, 0.5)
    region_box_lower: tuple = (-0.16, -0.12, -0.47, -0.1)  # where random pairs are drawn
    region_box_upper: tuple = (0.0, 0.12, -0.42, 0.1)
    kp_transfer: tuple = (60.0, 60.0, 60.0, 0.4)  # the schedule's start: stiff in transfer
    kp_contact: tuple = (15.0, 15.0, 15.0, 0.15)  # soft at contact
    zeta: float = 0.7
    damping_law: str = "mass"
    steps: int = 40
    learning_rate: float = 0.05
    min_scale: float = 0.15
    control_period_s: float = 2e-3
    dt_s: float = 1e-3
    # the drives' torque slope (0x6087) the deployed chain is verified with; ragnar hil writes it
    torque_slope_permille_per_s: float = float(sampled.TORQUE_SLOPE_PERMILLE_PER_S)
    # the velocity estimate's low-pass (Hz; 0: off), written to the plan file for ragnar hil:
    # the raw difference of quantised encoders, through J^T near the singular band, makes
    # torque steps the drives' slope cannot follow
    velocity_cutoff_hz: float = 25.0
    friction_compensation: bool = True  # as TuneSpec.friction_compensation
    # how the runner gets the delay the reference timing compensates (as TuneSpec's):
    # "measured" (its estimate of the delay it measures, `ragnar_jax.delay`; verified at the
    # actual delay +- delay_estimate_error_s and with a delay that wanders) or "fixed"
    # (compensated_delay_s whatever the bus does). "fixed" by default: `ragnar hil --plan`
    # streams a reference timed for one delay, so that is what a plan is verified for
    compensated_delay: str = "fixed"
    compensated_delay_s: float = 0.0
    delay_estimate_error_s: float = rd.ESTIMATE_ERROR_S
    unseen_delay_s: float = rd.UNSEEN_DELAY_S
    serial_margin: float = regions.Margins().serial
    parallel_margin: float = regions.Margins().parallel
    seed: int = 0

    @classmethod
    def from_dict(cls, data: dict, source: str = "plan spec") -> "PlanSpec":
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known - {"schema"})
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        kw = {}
        for key, value in data.items():
            if key == "schema":
                continue
            default = getattr(cls, key)
            if isinstance(default, tuple):
                if not isinstance(value, list):
                    raise ValueError(f"{source}: {key} must be a list, got {value!r}")
                value = tuple(float(v) for v in value)
            elif isinstance(default, bool) or isinstance(default, str):
                if type(value) is not type(default):
                    raise ValueError(f"{source}: {key} must be a {type(default).__name__}")
            elif isinstance(default, int):
                if not isinstance(value, int) or value < 0:
                    raise ValueError(f"{source}: {key} must be an integer >= 0, got {value!r}")
            else:
                if not isinstance(value, (int, float)) or not np.isfinite(value):
                    raise ValueError(f"{source}: {key} must be a finite number, got {value!r}")
                value = float(value)
            kw[key] = value
        spec = cls(**kw)
        spec.check(source)
        return spec

    def check(self, source: str = "plan spec") -> None:
        for key in ("pick", "place", "kp_transfer", "kp_contact", "region_box_lower",
                    "region_box_upper"):
            if len(getattr(self, key)) != 4:
                raise ValueError(f"{source}: {key} must have 4 values (x, y, z, phi)")
        positive = ("force_limit_n", "place_error_m", "torque_fraction", "zeta", "learning_rate",
                    "min_scale", "control_period_s", "dt_s", "object_stiffness")
        for key in positive:
            if not getattr(self, key) > 0:
                raise ValueError(f"{source}: {key} must be > 0, got {getattr(self, key)}")
        if not self.delays_s or min(self.delays_s) < 0 or not self.payloads_kg or \
                min(self.payloads_kg) < 0:
            raise ValueError(f"{source}: delays_s and payloads_kg must be non-empty lists >= 0")
        if self.train_pairs < 1:
            raise ValueError(f"{source}: train_pairs must be >= 1")
        for key in ("torque_slope_permille_per_s", "velocity_cutoff_hz"):
            if not getattr(self, key) >= 0:
                raise ValueError(f"{source}: {key} must be >= 0 (0: off), got {getattr(self, key)}")
        for key in ("compensated_delay_s", "delay_estimate_error_s", "unseen_delay_s"):
            if not (np.isfinite(getattr(self, key)) and getattr(self, key) >= 0):
                raise ValueError(f"{source}: {key} must be a delay >= 0 s, got "
                                 f"{getattr(self, key)}")
        if self.compensated_delay not in ("measured", "fixed"):
            raise ValueError(f"{source}: compensated_delay must be 'measured' (the runner's "
                             f"estimate of the delay it measures) or 'fixed' "
                             f"(compensated_delay_s), got {self.compensated_delay!r}")

    def controller_config(self) -> ControllerConfig:
        """The controller the plan is verified with and its file records."""
        return ControllerConfig(cutoff_hz=self.velocity_cutoff_hz or None,
                                friction_compensation=self.friction_compensation)

    @property
    def torque_slope(self) -> float | None:
        """The drives' torque slope of the deployed chain (None: off)."""
        return self.torque_slope_permille_per_s or None

    @property
    def margins(self) -> regions.Margins:
        return regions.Margins(self.serial_margin, self.parallel_margin)

    def delay_estimate(self) -> rd.DelayEstimate | None:
        """What the plan file states of the runner's delay estimate; None: the fixed
        compensated_delay_s."""
        return rd.DelayEstimate.stated(self.compensated_delay, self.unseen_delay_s,
                                       self.delay_estimate_error_s)


class Task(NamedTuple):
    pick: np.ndarray
    place: np.ndarray
    cycle: tr.Cycle
    contact: ct.Contact


def make_task(params: RobotParams, spec: PlanSpec, pick, place) -> Task:
    """The time-optimal cycle at the default limits for one pair, its transfer planned clear of
    the singular surface (`regions.plan_path`: bent or refused with the reason)."""
    pick, place = np.asarray(pick, float), np.asarray(place, float)
    up = np.array([0.0, 0.0, spec.approach_height_m, 0.0])
    path = regions.plan_path(params, pick + up, place + up, spec.margins)
    cycle = tr.pick_and_place(pick, place, approach_height=spec.approach_height_m,
                              dwell_pick=spec.dwell_pick_s, dwell_place=spec.dwell_place_s,
                              via=path[1:-1], params=params)
    contact = ct.object_at(params, pick, squeeze=spec.squeeze_m, stiffness=spec.object_stiffness,
                           damping=spec.object_damping)
    return Task(pick, place, cycle, contact)


def random_tasks(params: RobotParams, spec: PlanSpec, n: int, seed: int, n_vias: int = 0):
    """n pairs drawn in the spec's region box whose cycle passes the plan check and whose
    transfer needs exactly n_vias via points (so the cycles stack), pick and place apart."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(spec.region_box_lower), np.asarray(spec.region_box_upper)
    out, tries = [], 0
    while len(out) < n:
        tries += 1
        if tries > 50 * n + 100:
            raise ValueError(f"found only {len(out)} of {n} clear pick/place pairs in the box "
                             f"{lo.tolist()} .. {hi.tolist()}")
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        if np.linalg.norm(a[:3] - b[:3]) < 0.05:
            continue
        try:
            task = make_task(params, spec, a, b)
        except ValueError:
            continue
        if len(task.cycle.names) == 9 + n_vias:
            out.append(task)
    return out


def default_schedule(spec: PlanSpec, names) -> tuple[np.ndarray, np.ndarray]:
    soft = {"descend_pick", "contact", "lift"}
    kp = np.array([spec.kp_contact if n in soft else spec.kp_transfer for n in names], float)
    return kp, np.full((len(names), 4), spec.zeta)


def scaled_motion(base: tr.Motion, scale, moving):
    """base motions (L, ...) with every moving segment's durations times scale (S,)."""
    s = jnp.where(moving, scale, 1.0)
    cruise = jnp.where(moving, base.t_cruise * s, base.t_cruise)
    return tr.Motion(base.waypoints, base.t_jerk * s, base.t_acc * s, cruise)


class Design(NamedTuple):
    plan: pl.Plan  # for the spec's own pair
    scale: np.ndarray  # (S,)
    kp: np.ndarray
    zeta: np.ndarray
    history: list  # per step: (cycle time, penalty, feasible)
    train: dict  # figures of the chosen iterate on the training set
    seconds: float
    loop_shape: tk.LoopShape | None = None  # the closed loop's compiled shape in training


def build_plan(spec: PlanSpec, task: Task, scale, kp, zeta) -> pl.Plan:
    base = task.cycle.motion
    moving = np.any(base.waypoints[1:] != base.waypoints[:-1], axis=1)
    motion = tr.Motion(*(np.asarray(x) for x in scaled_motion(base, jnp.asarray(scale), moving)))
    return pl.Plan(motion, np.asarray(kp), np.asarray(zeta), task.contact,
                   np.asarray(spec.payload_kg, float), tuple(task.cycle.names), spec.damping_law,
                   spec.margins, spec.control_period_s)


def reference_figures(params: RobotParams, plan: pl.Plan, periods: int, payload):
    """Along one plan's reference (traceable): the arm torques that the feedforward asks for
    (carrying `payload`, against the object's push) and the object's force on the
    reference, each sample (N, 4) and (N,): what perfect tracking would need."""
    ar = soa_model.arms(params)
    t = jnp.arange(periods) * plan.control_period
    cin = pl.cycle_inputs_core(params, ar, plan, t, 0.0, payload)
    cols = lambda a: [a[..., k] for k in range(4)]  # noqa: E731
    kin = soa_model.kinematics(params, ar, cols(cin.reference))
    tau = jnp.stack(soa_model.joint_torques(kin, cols(cin.feedforward)), -1)
    ref = tr.evaluate_core(plan.motion, t)
    force = pl.object_wrench(params, plan, cin.phase, cols(ref.pose), cols(ref.velocity))[2]
    return tau, force


def soft_max(x, sharpness):
    """A smooth upper estimate of max(x) (log-sum-exp), for gradients that reach every peak."""
    return jax.nn.logsumexp(sharpness * x) / sharpness


def optimise_timing(params: RobotParams, spec: PlanSpec, tasks, log=print):
    """Time scales per segment by optax (Adam): minimise the mean cycle time over the
    training pairs s.t. the feedforward's peak arm torque (heaviest payload) stays under the
    margin times the limit and the object's force along the reference under the margin times
    its limit. Returns (scale (S,), history, seconds)."""
    t0 = time.perf_counter()
    names = tasks[0].cycle.names
    kp0, zeta0 = default_schedule(spec, names)
    base = tk.stack_plans([build_plan(spec, t, np.ones(len(names)), kp0, zeta0) for t in tasks])
    moving = np.any(np.asarray(base.motion.waypoints[0, 1:] != base.motion.waypoints[0, :-1]), 1)
    periods = tk.horizon(base, settle=0.0)
    payloads = jnp.asarray(spec.payloads_kg, float)
    limit = float(arm_torque_limit(params))
    lim_tau = spec.constraint_margin * spec.torque_fraction
    lim_force = spec.constraint_margin * spec.force_limit_n
    lo = np.log(spec.min_scale)

    def loss_fn(u):
        scale = jnp.exp(jnp.clip(u, lo, np.log(1.2)))
        motion = scaled_motion(base.motion, scale, moving)

        def one(m, c, mass):
            plan = base.replace(motion=m, contact=c, kp=kp0, zeta=zeta0, payload=jnp.asarray(0.0))
            tau, force = reference_figures(params, plan, periods, mass)
            return soft_max(jnp.abs(tau).ravel() / limit, 200.0), soft_max(force, 20.0)

        per_mass = jax.vmap(lambda mass: jax.vmap(lambda m, c: one(m, c, mass))(motion, base.contact))
        tau, force = per_mass(payloads)
        cycle = jnp.mean(tr.motion_duration(motion))
        hinge = lambda x, lim: jnp.sum(jax.nn.relu(x / lim - 1.0) ** 2)  # noqa: E731
        penalty = hinge(tau, lim_tau) + hinge(force, lim_force)
        return cycle + 20.0 * penalty, (cycle, jnp.max(tau), jnp.max(force), penalty)

    grad_fn = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    u = jnp.zeros(len(names))
    opt = optax.adam(spec.learning_rate)
    state = opt.init(u)
    history, best, best_cycle = [], u, np.inf
    for step in range(spec.steps + 1):
        (_, (cycle, tau, force, pen)), g = grad_fn(u)
        cycle, tau, force = float(cycle), float(tau), float(force)
        ok = tau <= lim_tau * 1.0001 and force <= lim_force * 1.0001
        history.append((cycle, tau, force, ok))
        if step % 20 == 0 or step == spec.steps:
            log(f"timing step {step:3d}: mean cycle {cycle:.3f} s, feedforward torque {tau:.3f} "
                f"of the limit, force on the reference {force:.2f} N")
        if ok and cycle < best_cycle:
            best, best_cycle = u, cycle
        if step == spec.steps:
            break
        updates, state = opt.update(jnp.where(jnp.isfinite(g), g, 0.0), state, u)
        u = optax.apply_updates(u, updates)
    scale = np.asarray(jnp.exp(jnp.clip(best, lo, np.log(1.2))))
    return scale, history, time.perf_counter() - t0


def candidate_schedules(spec: PlanSpec, names):
    """The schedules `choose_schedule` compares: the spec's, and its translational and its
    rotational stiffness halved (the light phi mode is the first to suffer from quantised
    encoders under delay), in every phase."""
    kp0, zeta = default_schedule(spec, names)
    out = []
    for fx, fphi in ((1.0, 1.0), (0.5, 1.0), (1.0, 0.5), (0.5, 0.5)):
        out.append((f"kp x{fx:g}, kp_phi x{fphi:g}", kp0 * np.array([fx, fx, fx, fphi]), zeta))
    return out


TIE_RATIO = 0.05  # of a limit: worst ratios closer than this rank by place error


def choose_schedule(params: RobotParams, spec: PlanSpec, tasks, scale, log=print):
    """Each candidate schedule in closed loop (forward, batched, with the deployed quantised
    sensor chain) over the training pairs x delays x payloads; the one with the largest margin to every limit (the least worst ratio
    of place error, peak force and torque to their limits, within `TIE_RATIO`; then the best
    place error) and no divergence. Returns that row and the closed loop's shape."""
    names = tasks[0].cycle.names
    cands = candidate_schedules(spec, names)
    plans = [build_plan(spec, t, scale, kp, zeta) for _, kp, zeta in cands for t in tasks]
    batch = tk.stack_plans(plans).replace(kp=np.stack([p.kp for p in plans]),
                                          zeta=np.stack([p.zeta for p in plans]))
    per = len(tasks) * len(spec.delays_s) * len(spec.payloads_kg)
    shape = tk.LoopShape(len(cands) * per, tk.horizon(batch, settle=0.15))
    # per period: the delays as streams, so that the verification's runs (a delay that wanders
    # and the runner's estimate of it) reuse this compiled loop
    out = tk.track(params, batch, delays=spec.delays_s, payloads=spec.payloads_kg, dt=spec.dt_s,
                   settle=0.15, quantise=True, torque_slope=spec.torque_slope,
                   config=spec.controller_config(), shape=shape, per_period=True)
    rows = []
    for k, (label, kp, zeta) in enumerate(cands):
        sl = slice(k * per, (k + 1) * per)
        f = {name: float(np.max(np.asarray(getattr(out, name))[sl])) for name in
             ("place_error", "peak_force", "peak_torque_ratio", "tracking_error")}
        div = int(np.sum(np.asarray(out.diverged)[sl]))
        worst = max(f["place_error"] / spec.place_error_m, f["peak_force"] / spec.force_limit_n,
                    f["peak_torque_ratio"] / spec.torque_fraction)
        rows.append((div > 0, worst, label, kp, zeta, f, div,
                     f["peak_torque_ratio"] / spec.torque_fraction))
        log(f"schedule {label}: place {f['place_error'] * 1e3:.3f} mm, force "
            f"{f['peak_force']:.2f} N, torque {f['peak_torque_ratio']:.2f}, {div} diverged")
    return select_schedule(rows), shape


def select_schedule(rows, tie: float = TIE_RATIO):
    """The row (diverged, worst ratio, label, kp, zeta, figures, ...) to keep: none diverged
    first, then the least worst ratio; worst ratios within `tie` of the least are a tie (three
    training pairs do not resolve less), which goes to the best place error."""
    best = min(rows, key=lambda r: (r[0], r[1]))
    tied = [r for r in rows if r[0] == best[0] and r[1] <= best[1] + tie]
    return min(tied, key=lambda r: r[5]["place_error"])


def optimise(params: RobotParams, spec: PlanSpec, tasks, log=print) -> Design:
    """The timing by gradient, then the schedule by closed-loop comparison (quantised); the
    timing backed off (by the torque's excess, at least 5 %) until every constraint holds on
    the training set. If none does within 8 tries, the try with the least worst ratio and no
    divergence is kept, with a warning naming the limit it misses (ValueError if every try
    diverged)."""
    t0 = time.perf_counter()
    scale, history, _ = optimise_timing(params, spec, tasks, log)
    tries = []
    for attempt in range(8):
        row, shape = choose_schedule(params, spec, tasks, scale, log)
        div, worst, label, kp, zeta, figs, n_div, torque = row
        tries.append((div, worst, attempt, scale, row))
        if not div and worst <= 1.0:
            break
        # accelerations go as 1 / scale^2: back off by the torque's excess, at least 5 %
        factor = max(1.05, float(np.sqrt(max(torque, 1.0))))
        log(f"closed loop misses a limit (worst ratio {worst:.2f}, {n_div} diverged): timing "
            f"backed off by {factor:.3f}")
        scale = np.minimum(scale * factor, 1.2)
    else:
        div, worst, _, scale, row = min(tries, key=lambda t: (t[0], t[1], t[2]))
        if div:
            raise ValueError("every schedule diverged in closed loop on the training set")
        div, worst, label, kp, zeta, figs, n_div, torque = row
        log(f"warning: no schedule met every limit on the training set; kept the closest "
            f"(worst ratio {worst:.2f}: place error {1e3 * figs['place_error']:.2f} mm against "
            f"{1e3 * spec.place_error_m:.2f} mm, peak force {figs['peak_force']:.2f} N against "
            f"{spec.force_limit_n:.2f} N, torque {figs['peak_torque_ratio']:.2f} against "
            f"{spec.torque_fraction:.2f} of the limit)")
    log(f"chosen schedule: {label}")
    plan = build_plan(spec, tasks[0], scale, kp, zeta)
    return Design(plan, scale, kp, zeta, history, dict(figs, divergences=n_div),
                  time.perf_counter() - t0, shape)


class Verification(NamedTuple):
    worst_place_error: float
    worst_peak_force: float
    worst_torque_ratio: float
    worst_tracking_error: float
    divergences: int
    scenarios: int
    outcome: tk.Outcome  # tasks x delays x payloads; in the deployed check each its worst case
    exact: "Verification | None" = None  # the same with tau_c = d: the exact-delay controller


class DelayCase(NamedTuple):
    """One delay run of the verification: the actual delay and the compensated one (s, each a
    number or a stream per control period), the held-out delay it counts for (index), and
    whether the runner would run it (else it gives only the exact-delay figures)."""

    actual: object
    compensated: object
    row: int
    deployed: bool


def delay_cases(spec: PlanSpec, delays, periods: int) -> list:
    """The runs of the held-out delays [lo .. hi], as the runner runs the plan file. "measured":
    tau_c = d (the exact-delay figures too) and clamp(d +- delay_estimate_error_s, lo, hi)
    where it differs; "fixed": tau_c = compensated_delay_s at every delay (tau_c = d beside
    it for the exact-delay figures). Both: a delay that wanders from lo upward and from hi
    downward at the estimator's slew rate over `periods` control periods, compensated with the
    runner's estimate of it as it measures it, +- `delay.WANDER_JITTER_S` every cycle (or the
    fixed delay)."""
    lo, hi = min(delays), max(delays)
    measured = spec.compensated_delay == "measured"
    out = [DelayCase(float(d), float(d), i, measured) for i, d in enumerate(delays)]
    if measured:
        for sign in (1.0, -1.0):
            for i, d in enumerate(delays):
                tau_c = float(np.clip(d + sign * spec.delay_estimate_error_s, lo, hi))
                if tau_c != d:
                    out.append(DelayCase(float(d), tau_c, i, True))
    else:
        out += [DelayCase(float(d), spec.compensated_delay_s, i, True)
                for i, d in enumerate(delays)]
    if hi > lo:
        estimate = spec.delay_estimate()
        used = rd.DelayEstimate() if estimate is None else estimate
        history = 2 * used.window_cycles
        for i, upward in ((0, True), (len(delays) - 1, False)):
            wander = lambda **kw: rd.wandering_delay(  # noqa: E731
                lo, hi, delays[i], upward, used.slew_rate, spec.control_period_s,
                history + periods, first_cycle=-history, **kw)
            if estimate is None:
                comp = np.full(periods, spec.compensated_delay_s)
            else:  # what the runner measures jitters about the loop's delay
                seen = wander(jitter_s=rd.WANDER_JITTER_S, seed=[spec.seed, i])
                comp = estimate.estimator(spec.control_period_s, delays).in_force(seen, history)
            out.append(DelayCase(wander()[history:], comp, i, True))
    return out


def fold_cases(out: tk.Outcome, n_task: int, n_payload: int, cases, keep, n_rows: int,
               spec: PlanSpec) -> tk.Outcome:
    """An Outcome of tasks x cases x payloads folded to tasks x held-out delays x payloads over
    the cases where `keep` is True: each row's figures the largest of its cases (diverged and
    tripped if any is), its records and status those of its worst case (a divergence, else the
    largest ratio of place error, force and torque to their limits)."""
    def per_case(x):
        x = np.asarray(x)
        return x.reshape((n_task, len(cases), n_payload) + x.shape[1:])

    ratio = np.maximum.reduce([per_case(out.place_error) / spec.place_error_m,
                               per_case(out.peak_force) / spec.force_limit_n,
                               per_case(out.peak_torque_ratio) / spec.torque_fraction])
    badness = np.where(per_case(out.diverged), np.inf, ratio)
    fields = {}
    for k in tk.Outcome._fields:
        if k == "t":
            continue
        rows = []
        for r in range(n_rows):
            sel = [c for c, case in enumerate(cases) if case.row == r and keep[c]]
            x, bad = per_case(getattr(out, k))[:, sel], badness[:, sel]
            if k in ("place_error", "peak_force", "peak_torque_ratio", "tracking_error"):
                rows.append(x.max(axis=1))
            elif k in ("diverged", "tripped"):
                rows.append(x.any(axis=1))
            else:  # the worst case's status and records
                worst = np.argmax(bad, axis=1)
                rows.append(np.take_along_axis(
                    x, worst.reshape(worst.shape[:1] + (1,) + worst.shape[1:]
                                     + (1,) * (x.ndim - 3)), axis=1)[:, 0])
        fields[k] = np.stack(rows, axis=1).reshape((n_task * n_rows * n_payload,)
                                                    + rows[0].shape[2:])
    return tk.Outcome(t=np.asarray(out.t), **fields)


def _figures(out: tk.Outcome, exact=None) -> Verification:
    f = lambda x: float(np.max(np.asarray(x)))  # noqa: E731
    return Verification(f(out.place_error), f(out.peak_force), f(out.peak_torque_ratio),
                        f(out.tracking_error), int(np.sum(np.asarray(out.diverged))),
                        int(np.size(out.diverged)), out, exact)


def held_out_delays(spec: PlanSpec) -> list:
    """The training delays and their midpoints."""
    d = sorted(set(spec.delays_s))
    return sorted(set(d) | {0.5 * (a + b) for a, b in zip(d[:-1], d[1:])})


FIT_HORIZON_S = 2.5  # the reference figures of `fit_to_torque` cover this long (one compile)


@jax.jit
def _peak_torque(params, plans, payloads):
    periods = int(np.ceil(FIT_HORIZON_S / plans.control_period))
    limit = arm_torque_limit(params)

    def one(plan, mass):
        tau, _ = reference_figures(params, plan, periods, mass)
        return jnp.max(jnp.abs(tau)) / limit

    return jax.vmap(lambda mass: jax.vmap(lambda p: one(p, mass))(plans))(payloads).max(axis=0)


def fit_to_torque(params: RobotParams, spec: PlanSpec, tasks, scale, kp, zeta) -> list:
    """Plans for tasks with the designed scale, each slowed down (its moving segments by one
    common factor) until the feedforward's peak arm torque at the heaviest payload is within
    the training margin of the limit: the timing generalises to a pair of other masses."""
    target = spec.constraint_margin * spec.torque_fraction
    factors = np.ones(len(tasks))
    for _ in range(4):
        plans = [build_plan(spec, t, np.minimum(scale * f, 4.0), kp, zeta)
                 for t, f in zip(tasks, factors)]
        ratio = np.asarray(_peak_torque(params, tk.stack_plans(plans),
                                        jnp.asarray(spec.payloads_kg, float)))
        over = ratio > target * 1.001
        if not np.any(over):
            break
        factors = np.where(over, factors * np.sqrt(ratio / target) * 1.01, factors)
    return plans


def verify(params: RobotParams, spec: PlanSpec, design: Design, tasks, *, delays=None,
           payloads=None, quantise: bool = True, compensated_delay=None,
           plans=None) -> Verification:
    """The design on tasks (held out) x delays x payloads, with the deployed sensor chain;
    each pair's plan fitted to the torque limit (`fit_to_torque`; `plans`: already fitted,
    one per task). By default (delays and compensated_delay None) as the runner runs the plan
    file: the held-out delays, each with the cases of `delay_cases` (the runner's delay
    estimate, or its fixed delay), every (task, delay, payload) its worst case, and the
    figures with tau_c = d beside them (`Verification.exact`). Given delays or a
    compensated_delay (`tracking.track`'s), those runs alone. Run in the training's
    closed-loop shape (`Design.loop_shape`): the loop compiled for training serves here too,
    with the same figures."""
    if plans is None:
        plans = fit_to_torque(params, spec, tasks, design.scale, design.kp, design.zeta)
    elif len(plans) != len(tasks):
        raise ValueError(f"verify: {len(plans)} plans for {len(tasks)} tasks")
    plans = tk.stack_plans(plans)
    payloads = spec.held_out_payloads_kg if payloads is None else payloads
    run = dict(payloads=payloads, quantise=quantise, dt=spec.dt_s, settle=0.15,
               torque_slope=spec.torque_slope if quantise else None,
               config=spec.controller_config(), shape=design.loop_shape, per_period=True)
    if delays is not None or compensated_delay is not None:
        out = tk.track(params, plans, delays=held_out_delays(spec) if delays is None else delays,
                       compensated_delay=compensated_delay, **run)
        return _figures(out)
    layout = held_out_delays(spec)
    periods = tk.horizon(plans, settle=0.15)
    if design.loop_shape is not None:
        periods = max(periods, int(design.loop_shape.periods))
    cases = delay_cases(spec, layout, periods)
    out = tk.track(params, plans, delays=[c.actual for c in cases],
                   compensated_delay=[c.compensated for c in cases], **run)
    n_task, n_pay = len(tasks), len(np.atleast_1d(payloads))
    deployed = fold_cases(out, n_task, n_pay, cases, [c.deployed for c in cases], len(layout),
                          spec)
    exact = [not isinstance(c.actual, np.ndarray) and c.compensated == c.actual for c in cases]
    exact = fold_cases(out, n_task, n_pay, cases, exact, len(layout), spec)
    return _figures(deployed, _figures(exact))
