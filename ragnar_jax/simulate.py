"""Closed-loop simulation: the plant under sampled impedance control (docs/model.md#controller, #sampling-delays-and-quantisation).

One `lax.scan` over control periods; each period runs the controller on the (delayed,
quantised) encoder angles, holds its torque command (zero-order hold, delayed, saturated and
quantised as the drive would), and advances the plant by RK4 steps of dt. Everything the loop
remembers is in the scan carry. The batch is laid out as structure-of-arrays, so one call
runs B scenarios in the same vector loops; `simulate` is the one-scenario view of it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import sampled, soa_model
from .batching import as_batch, is_traced, seed_tangents
from .controller import (ControllerConfig, Gains, control_update, home_masses, init_state,
                         torque_request)
from .integrate import has_friction, plant_step
from .params import with_payload
from .types import Array, RobotParams


class Status(IntEnum):
    """Why a run stopped; the state is frozen from then on (errors as values, like diffrax)."""

    OK = 0
    NONFINITE = 1  # a non-finite state or torque
    SINGULAR = 2  # an RK4 stage left the reachable set (an arm at full stretch)
    LEFT_WORKSPACE = 3  # the platform left the workspace box plus its margin
    ESTIMATE_LOST = 4  # the controller's FK did not converge


_static = dict(static=True)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Scenario:
    """One test: start pose, held reference, a wrench step, delays, timing.

    Array fields (a leading batch axis is allowed, as `sweep` uses):
      start_pose (4,), reference (4,) pose m / rad; wrench (4,) [Fx, Fy, Fz, M_phi] N, N m,
      applied from wrench_time (s); measurement_delay and actuation_delay (s); payload (kg)
      added to the plant's end effector only (the controller does not know it);
      compensated_delay (s, None: 0) the delay a predicting controller structure makes up for;
      quantised (bool, None: every scenario as `quantise` says) with quantise on, the
      scenarios where it is False run ideal sensors and commands, so one compiled program
      runs the deployed and the ideal chain side by side;
      delay_stream, compensated_stream ((periods,) s; None: absent) the measurement delay and
      the compensated delay of each control period, in place of measurement_delay and
      compensated_delay: a delay that changes during the run, and the runner's estimate of
      it (`ragnar_jax.delay`). Absent, the loop is the constant-delay one, unchanged.
    Static fields set the computation: dt and control_period (s, a whole multiple of dt),
    duration (s, a whole number of control periods), quantise (encoder counts and per-mille
    torque steps), straight_through (with quantise: the same values, but the rounding passes
    tangents through unchanged, for forward-mode training; `sampled.quantiser`), max_delay
    (s, sizes the delay lines), record_every (control periods per recorded sample), margin_m / margin_rad (how far outside the workspace box counts as
    divergence).
    A delay that is not a whole number of plant steps interpolates linearly between the two
    nearest samples (so it has a gradient); with quantise on, the controller then sees a
    fraction of a count. Whole-step delays give whole counts, as the drives would.
    """

    start_pose: Array
    reference: Array
    wrench: Array
    wrench_time: Array
    measurement_delay: Array
    actuation_delay: Array
    payload: Array
    compensated_delay: Array | None = None
    quantised: Array | None = None
    delay_stream: Array | None = None
    compensated_stream: Array | None = None
    dt: float = field(default=1e-3, metadata=_static)
    control_period: float = field(default=2e-3, metadata=_static)
    duration: float = field(default=2.0, metadata=_static)
    quantise: bool = field(default=False, metadata=_static)
    straight_through: bool = field(default=False, metadata=_static)
    max_delay: float = field(default=0.0, metadata=_static)
    record_every: int = field(default=1, metadata=_static)
    margin_m: float = field(default=0.05, metadata=_static)
    margin_rad: float = field(default=0.5, metadata=_static)

    @property
    def substeps(self) -> int:
        return int(round(self.control_period / self.dt))

    @property
    def periods(self) -> int:
        return int(round(self.duration / self.control_period))

    @property
    def records(self) -> int:
        return self.periods // self.record_every

    def replace(self, **kw) -> "Scenario":
        return dataclasses.replace(self, **kw)

    def times(self) -> np.ndarray:
        """Times (s) of the recorded samples, (records,)."""
        return np.arange(self.records) * self.record_every * self.control_period

    def check(self) -> "Scenario":
        """Validate the static timing and, for concrete values, the arrays (ValueError)."""
        if not (self.dt > 0 and self.control_period > 0 and self.duration > 0):
            raise ValueError(f"dt, control_period and duration must be > 0, got {self.dt}, "
                             f"{self.control_period}, {self.duration}")
        if abs(self.substeps * self.dt - self.control_period) > 1e-9 * self.control_period:
            raise ValueError(f"control_period {self.control_period} s must be a whole multiple "
                             f"of dt {self.dt} s")
        if abs(self.periods * self.control_period - self.duration) > 1e-9 * self.duration:
            raise ValueError(f"duration {self.duration} s must be a whole number of control "
                             f"periods ({self.control_period} s)")
        if self.record_every < 1 or self.periods % self.record_every:
            raise ValueError(f"record_every={self.record_every} must divide the "
                             f"{self.periods} control periods")
        if self.max_delay < 0:
            raise ValueError(f"max_delay must be >= 0, got {self.max_delay}")
        for name in ("start_pose", "reference", "wrench"):
            as_batch(f"scenario.{name}", getattr(self, name), 4)
        for name in ("wrench_time", "measurement_delay", "actuation_delay", "payload",
                     "compensated_delay"):
            value = getattr(self, name)
            if value is None or is_traced(value):
                continue
            given = np.asarray(value)
            arr = given.astype(np.float64)
            # a float32 scenario holds max_delay itself rounded up (0.004 -> 0.0040000002)
            rounding = np.finfo(given.dtype).eps if np.issubdtype(given.dtype, np.floating) else 0.0
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"scenario.{name}: expected finite values, got {arr.tolist()}")
            if name != "wrench_time" and np.any(arr < 0):
                raise ValueError(f"scenario.{name}: expected values >= 0, got {arr.tolist()}")
            if name in ("measurement_delay", "actuation_delay") and np.any(arr > self.max_delay * (1 + 2 * rounding) + 1e-12):
                raise ValueError(f"scenario.{name} = {arr.max()} s exceeds max_delay = "
                                 f"{self.max_delay} s; raise max_delay (it sizes the delay line)")
        if self.quantised is not None and not is_traced(self.quantised):
            flags = np.asarray(self.quantised)
            batch = np.shape(self.start_pose)[:-1]
            if flags.shape != batch:
                raise ValueError(f"scenario.quantised: expected shape {batch} (one flag per "
                                 f"scenario), got {flags.shape}")
            if not np.all((flags == 0) | (flags == 1)):
                raise ValueError(f"scenario.quantised: expected booleans (one per scenario), got "
                                 f"{flags.tolist()}")
            if flags.any() and not self.quantise:
                raise ValueError("scenario.quantised marks scenarios to round, but quantise is "
                                 "off; set quantise=True (quantised then picks the rows that "
                                 "round)")
        for name in ("delay_stream", "compensated_stream"):
            self._check_stream(name)
        return self

    def _check_stream(self, name: str) -> None:
        value = getattr(self, name)
        if value is None:
            return
        want = tuple(np.shape(self.start_pose)[:-1]) + (self.periods,)
        if tuple(np.shape(value)) != want:
            raise ValueError(f"scenario.{name}: expected shape {want} (one delay per control "
                             f"period of each scenario), got {tuple(np.shape(value))}")
        if is_traced(value):
            return
        given = np.asarray(value)
        arr = given.astype(np.float64)
        if not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
            raise ValueError(f"scenario.{name}: expected finite delays >= 0 s")
        rounding = np.finfo(given.dtype).eps if np.issubdtype(given.dtype, np.floating) else 0.0
        if name == "delay_stream" and np.any(arr > self.max_delay * (1 + 2 * rounding) + 1e-12):
            raise ValueError(f"scenario.delay_stream reaches {arr.max()} s, beyond max_delay = "
                             f"{self.max_delay} s; raise max_delay (it sizes the delay line)")

    def streams(self, dtype=None):
        """The per-period inputs of the loop, (records, record_every, B) each (None where
        absent), or None without streams."""
        if self.delay_stream is None and self.compensated_stream is None:
            return None
        blocks = lambda x: None if x is None else jnp.moveaxis(  # noqa: E731
            jnp.asarray(x, dtype), -1, 0).reshape((self.records, self.record_every, -1))
        return blocks(self.delay_stream), blocks(self.compensated_stream)

    def with_streams(self) -> "Scenario":
        """The same runs with their delays as per-period streams (constant where they were):
        the form that shares one compiled loop with scenarios whose delays change."""
        batch = tuple(np.shape(self.start_pose)[:-1])
        full = lambda x: np.broadcast_to(  # noqa: E731
            np.asarray(0.0 if x is None else x, np.float64)[..., None], batch + (self.periods,))
        return self.replace(
            delay_stream=full(self.measurement_delay) if self.delay_stream is None
            else self.delay_stream,
            compensated_stream=full(self.compensated_delay) if self.compensated_stream is None
            else self.compensated_stream)

    def rounding(self):
        """Where the chain rounds, for `sampled.where_rounded`: the static `quantise`, or
        per scenario (B,) bool where `quantised` is given and quantise is on."""
        if not self.quantise or self.quantised is None:
            return bool(self.quantise)
        return jnp.asarray(self.quantised) != 0


def step_scenario(start_pose, wrench=(0.0, 0.0, 0.0, 0.0), *, reference=None,
                  wrench_time=0.0, measurement_delay=0.0, actuation_delay=0.0, payload=0.0,
                  compensated_delay=None, max_delay=None, delay_stream=None,
                  compensated_stream=None, **static) -> Scenario:
    """A wrench step at a held pose (the report's test journals); validated.

    max_delay defaults to the largest delay given (streams included); other keywords are
    Scenario's static fields.
    """
    f = lambda x: None if x is None else np.asarray(x, dtype=np.float64)  # noqa: E731
    start_pose = f(start_pose)
    reference = start_pose if reference is None else f(reference)
    if max_delay is None:
        max_delay = float(max(np.max(measurement_delay), np.max(actuation_delay),
                              0.0 if delay_stream is None else np.max(delay_stream)))
    return Scenario(start_pose, reference, f(wrench) * np.ones_like(start_pose), f(wrench_time),
                    f(measurement_delay), f(actuation_delay), f(payload), f(compensated_delay),
                    delay_stream=f(delay_stream), compensated_stream=f(compensated_stream),
                    max_delay=max_delay, **static).check()


def stack_scenarios(scenarios) -> Scenario:
    """One batched Scenario from a list with the same static fields."""
    first = scenarios[0]
    for s in scenarios[1:]:
        if jax.tree_util.tree_structure(s) != jax.tree_util.tree_structure(first):
            raise ValueError("scenarios to stack must share dt, control_period, duration, "
                             "quantise, max_delay, record_every and margins")
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenarios)


class Trajectory(NamedTuple):
    """A run, recorded every `record_every` control periods; leading batch axes as given."""

    t: Array  # (R,) s, the start of every record_every-th control period, from 0
    pose: Array  # (..., R, 4) plant pose at t
    pose_estimate: Array  # (..., R, 4) the controller's FK estimate made at t (delayed theta)
    tau: Array  # (..., R, 4) arm torque command issued at t (after saturation / quantisation)
    status: Array  # (...,) int32, a Status
    diverged: Array  # (...,) bool, status != OK
    t_diverged: Array  # (...,) s, inf if it never diverged
    dz_max: Array  # (..., 4) max over every plant step of pose - start_pose
    dz_min: Array  # (..., 4) min of the same
    peak_tau: Array  # (..., 4) max |tau| N m over the run
    final_pose: Array  # (..., 4)
    final_pose_dot: Array  # (..., 4)


class _Carry(NamedTuple):
    z: Array
    zd: Array
    ctrl: object
    meas: object
    act: object
    cmd: Array
    status: Array
    t_div: Array
    dz_max: Array
    dz_min: Array
    peak_tau: Array
    k: Array


def _measure(params, ar, z, quantise, straight_through=False):
    kin = soa_model.kinematics(params, ar, z)
    return sampled.encoder_theta(params.drive, soa_model.joint_angles(kin), quantise,
                                 straight_through)


def divergence_box(params: RobotParams, margin_m: float, margin_rad: float, dtype=None):
    """(lo, hi) (4, 1): the workspace box widened by margin_m on x, y, z and margin_rad on phi;
    a run that leaves it has diverged."""
    margin = jnp.asarray([margin_m] * 3 + [margin_rad], dtype)[:, None]
    return params.workspace.lower[:, None] - margin, params.workspace.upper[:, None] + margin


def checked_step(plant: RobotParams, ar: soa_model.Arms, z, zd, tau, wrench, dt, friction,
                 lo, hi):
    """One plant step (`integrate.plant_step`) and its Status code (B,): NONFINITE, SINGULAR
    (a stage left the reachable set), LEFT_WORKSPACE (outside lo..hi, see `divergence_box`) or
    OK. Returns (z (4, B), zd (4, B), code)."""
    z1, zd1, disc = plant_step(plant, ar, z, zd, tau, wrench, dt, friction)
    z1, zd1 = soa_model.stack_rows(z1), soa_model.stack_rows(zd1)
    finite = jnp.all(jnp.isfinite(z1), axis=0) & jnp.all(jnp.isfinite(zd1), axis=0)
    inside = jnp.all((z1 >= lo) & (z1 <= hi), axis=0)
    code = jnp.where(~finite, int(Status.NONFINITE),
                     jnp.where(disc < 0, int(Status.SINGULAR),
                               jnp.where(~inside, int(Status.LEFT_WORKSPACE), int(Status.OK))))
    return z1, zd1, code


def closed_loop(params: RobotParams, cparams: RobotParams, gains: Gains, scn: Scenario,
         config: ControllerConfig, friction: bool = True) -> Trajectory:
    """The batched simulation core, traceable (`sweep` and the tuner's objective build on
    it; `closed_loop_jit` is it compiled): scenario leaves (B, ...), gains (B, 4) or (4,),
    unchecked (see `check_inputs`). friction (static): whether the plant's friction terms are
    computed (`has_friction(params)`)."""
    dt, period, n_sub = scn.dt, scn.control_period, scn.substeps
    batch = scn.start_pose.shape[0]
    dtype = jnp.asarray(scn.start_pose).dtype  # float64, or float32 for fast sweeps
    cast = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)  # noqa
    params, cparams = cast(params), cast(cparams)
    col = lambda x: jnp.asarray(x, dtype).T  # noqa: E731  (B, 4) -> (4, B)
    start, ref, wrench = col(scn.start_pose), col(scn.reference), col(scn.wrench)
    kp = col(jnp.broadcast_to(gains.kp, (batch, 4)))
    zeta = col(jnp.broadcast_to(gains.zeta, (batch, 4)))
    law = gains.damping_law
    plant = with_payload(params, jnp.asarray(scn.payload, dtype))
    ar_p, ar_c = soa_model.arms(params), soa_model.arms(cparams)
    m_home = home_masses(cparams)[:, None]
    lo, hi = divergence_box(params, scn.margin_m, scn.margin_rad, dtype)
    delayed = scn.max_delay > 0
    n_line = int(np.ceil(scn.max_delay / dt - 1e-9)) + 2
    d_meas = jnp.asarray(scn.measurement_delay, dtype) / dt
    d_act = jnp.asarray(scn.actuation_delay, dtype) / dt
    t_wrench = jnp.asarray(scn.wrench_time, dtype)
    tau_c = (jnp.zeros(batch, dtype) if scn.compensated_delay is None
             else jnp.broadcast_to(jnp.asarray(scn.compensated_delay, dtype), (batch,)))
    drive = params.drive

    # the controller has been running at rest at the start pose before t = 0: its state and
    # the delay lines hold that rest (the actuation line takes the first command, see below)
    rounds = scn.rounding()
    theta0 = _measure(params, ar_p, start, rounds)
    pose0, _ = soa_model.fk_newton(cparams, ar_c, jnp.cos(theta0), jnp.sin(theta0), tuple(start),
                                 config.fk_iterations + 5)
    ctrl0 = init_state(cparams, jnp.stack(pose0), theta0)
    zero4 = jnp.zeros_like(start)
    carry = _Carry(
        z=start, zd=zero4, ctrl=ctrl0,
        meas=sampled.delay_line(n_line, theta0) if delayed else None,
        act=sampled.delay_line(n_line, zero4) if delayed else None,
        cmd=zero4, status=jnp.zeros(batch, jnp.int32), t_div=jnp.full(batch, jnp.inf, dtype),
        dz_max=zero4, dz_min=zero4, peak_tau=zero4, k=jnp.zeros((), jnp.int32))
    carry = seed_tangents(carry, (kp, zeta))

    def period_step(c: _Carry, xs):
        d_k, tc_k = (None, None) if xs is None else xs  # this period's delays, if streamed
        if delayed:
            theta_m = sampled.delay_read(c.meas, d_meas if d_k is None else d_k / dt)
        else:
            theta_m = _measure(params, ar_p, c.z, rounds, scn.straight_through)
        ctrl, out = control_update(cparams, ar_c, law, kp, zeta, m_home, config, c.ctrl, theta_m, ref,
                                   period, tau_c if tc_k is None else tc_k)
        ok = c.status == 0
        status = jnp.where(ok & ~out.fk_ok, int(Status.ESTIMATE_LOST), c.status)
        t_now = c.k.astype(dtype) * period
        t_div = jnp.where(ok & (status != 0), t_now, c.t_div)
        running = status == 0
        ctrl, request = torque_request(cparams.drive, config, ctrl, out.tau, rounds,
                                       scn.straight_through)
        sent = sampled.torque_command(drive, request, rounds, scn.straight_through)
        cmd = jnp.where(running, sent, 0.0)
        ctrl = jax.tree_util.tree_map(lambda new, old: jnp.where(running, new, old), ctrl, c.ctrl)

        def substep(sc, j):
            z, zd, meas, act, status, t_div, dz_max, dz_min, peak = sc
            if delayed:
                act = sampled.delay_push(act, cmd)
                # before t = 0 the first command was in force: read no further back than
                # the first sample pushed (c.k * n_sub + j steps ago)
                pushed = (c.k * n_sub + j).astype(dtype)
                tau = sampled.delay_read(act, jnp.minimum(d_act, pushed))
            else:
                tau = cmd
            t_j = t_now + j.astype(dtype) * dt
            w = jnp.where(t_j >= t_wrench - 1e-9 * dt, wrench, 0.0)
            z1, zd1, code = checked_step(plant, ar_p, z, zd, tau, w, dt, friction, lo, hi)
            fresh = (status == 0) & (code != 0)
            t_div = jnp.where(fresh, t_j + dt, t_div)
            status = jnp.where(fresh, code, status)
            keep = status == 0
            z = jnp.where(keep, z1, z)
            zd = jnp.where(keep, zd1, zd)
            dz = z - start
            dz_max, dz_min = jnp.maximum(dz_max, dz), jnp.minimum(dz_min, dz)
            peak = jnp.maximum(peak, jnp.where(keep, jnp.abs(tau), 0.0))
            if delayed:
                meas = sampled.delay_push(meas, _measure(params, ar_p, z, rounds,
                                                         scn.straight_through))
            return (z, zd, meas, act, status, t_div, dz_max, dz_min, peak), None

        sub = (c.z, c.zd, c.meas, c.act, status, t_div, c.dz_max, c.dz_min, c.peak_tau)
        sub, _ = jax.lax.scan(substep, sub, jnp.arange(n_sub))
        z, zd, meas, act, status, t_div, dz_max, dz_min, peak = sub
        new = _Carry(z, zd, ctrl, meas, act, cmd, status, t_div, dz_max, dz_min, peak, c.k + 1)
        return new, (c.z, ctrl.pose, cmd)  # all at the start of the period, t_k

    def record_block(c: _Carry, xs):
        c, ys = jax.lax.scan(period_step, c, xs, length=scn.record_every)
        return c, jax.tree_util.tree_map(lambda y: y[0], ys)

    carry, (zs, est, taus) = jax.lax.scan(record_block, carry, scn.streams(dtype),
                                          length=scn.periods // scn.record_every)
    rows = lambda a: a.transpose(2, 0, 1)  # noqa: E731  (R, 4, B) -> (B, R, 4)
    return Trajectory(
        t=jnp.asarray(scn.times(), dtype),
        pose=rows(zs), pose_estimate=rows(est), tau=rows(taus),
        status=carry.status, diverged=carry.status != 0, t_diverged=carry.t_div,
        dz_max=carry.dz_max.T, dz_min=carry.dz_min.T, peak_tau=carry.peak_tau.T,
        final_pose=carry.z.T, final_pose_dot=carry.zd.T)


closed_loop_jit = jax.jit(closed_loop, static_argnames=("config", "friction"))


def check_inputs(gains: Gains, scenario: Scenario):
    """ValueError unless gains is a Gains and scenario a valid Scenario (see Scenario.check)."""
    if not isinstance(gains, Gains):
        raise ValueError(f"gains must be a ragnar_jax.Gains, got {type(gains).__name__}")
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a ragnar_jax.Scenario, got {type(scenario).__name__}")
    scenario.check()


def simulate_batch(params: RobotParams, gains: Gains, scenarios: Scenario,
                   controller_params: RobotParams | None = None,
                   config: ControllerConfig = ControllerConfig()) -> Trajectory:
    """B scenarios in one structure-of-arrays run: scenario leaves with a leading axis B,
    gains kp/zeta (B, 4) or (4,). Returns a Trajectory with leading axis B."""
    check_inputs(gains, scenarios)
    cparams = params if controller_params is None else controller_params
    return closed_loop_jit(params, cparams, gains, scenarios, config, has_friction(params))


def simulate(params: RobotParams, gains: Gains, scenario: Scenario,
             controller_params: RobotParams | None = None,
             config: ControllerConfig = ControllerConfig()) -> Trajectory:
    """One scenario (unbatched leaves) under `gains`; the controller uses `controller_params`
    (default: the plant's) as its model. jit- and vmap-safe."""
    check_inputs(gains, scenario)
    cparams = params if controller_params is None else controller_params
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], scenario)
    g1 = Gains(jnp.asarray(gains.kp)[None], jnp.asarray(gains.zeta)[None], gains.damping_law)
    traj = closed_loop_jit(params, cparams, g1, one, config, has_friction(params))
    return traj._replace(**{k: v[0] for k, v in traj._asdict().items() if k != "t"})
