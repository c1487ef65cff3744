"""The ragnar_jax model in the HIL: the plant behind the virtual drives, and the controller.

- ``RagnarPlant`` implements ``hil.virtual.ArmPlant`` on the reduced dynamics: RK4 substeps of
  at most ``dt_s`` (one jitted substep per parameter set), an external wrench, optionally a
  compliant object under the tool (``ragnar_jax.contact``) and a carried part, theta = IK of the
  pose. A step that leaves the reachable set (an arm at full stretch) raises
  ``PlantLeftReachableSet`` and keeps the last valid state.
- ``make_controller`` builds the ``(init_state, control_step)`` pair that ``hil.loop.Runner``
  takes: ragnar_jax's ``control_update`` with B = 1, jitted once, its state carried explicitly,
  holding a reference; ``make_tracking_controller`` the same streaming a ``Schedule`` (reference,
  its velocity, feedforward and gains per cycle, arguments of one jitted cycle). The same jitted
  cycle runs the model's check of the encoders (``hil.innovation``), on the torques the runner
  reports it sent (``hil.safety.record_sent``).

With VirtualRagnar in lockstep, a run is the offline ``simulate`` with control_period = period_s,
dt = the plant's substep, no delays and quantise=True (see ``hil.virtual``).

Latency: on the CPU, JAX runs a small computation faster on the calling thread. The entry
points (``ragnar hil``, the benchmark) set ``jax_cpu_enable_async_dispatch = False`` before JAX
starts; this module changes no global setting.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import ragnar_jax as rj
from ragnar_jax import soa_model
from ragnar_jax.contact import Contact, check_contact, wrench_components
from ragnar_jax.controller import (ControllerConfig, ControllerState, Gains, control_update, home_masses,
                                   torque_request)
from ragnar_jax.controller import init_state as controller_init_state
from ragnar_jax.integrate import plant_step
from ragnar_jax.io import params_digest
from ragnar_jax.kinematics import explain_unreachable, singularity_from_blocks
from ragnar_jax.params import with_payload
from ragnar_jax.types import RobotParams

from hil.innovation import ObserverConfig, ObserverState, init_observer, observe, observer_constants


class PlantLeftReachableSet(RuntimeError):
    """An RK4 stage of the plant left the reachable set, or its state stopped being finite."""


class EstimateLost(RuntimeError):
    """The controller's forward kinematics found no pose for the measured arm angles."""


class AmbiguousStartPose(EstimateLost):
    """At power on the measured arm angles fit two distinct poses inside the workspace box."""


START_GUESS_RADIUS = (0.05, 0.05, 0.05, 0.3)  # m, m, m, rad: how far a warm start may end from its guess
# Below this parallel-singularity measure two FK solutions lie so close that quantised arm angles
# cannot tell them apart (the second may not even converge): the cold start refuses there.
START_MIN_PARALLEL = 0.01


# ---- plant ---------------------------------------------------------------------------------


def _col(x) -> jax.Array:
    return jnp.asarray(np.asarray(x, dtype=np.float64).reshape(4, 1))


def _joint_state(params: RobotParams, ar: soa_model.Arms, z, zd):
    """theta (4,) by IK and theta_dot (4,) from J_a z_dot = J_b theta_dot, z and zd 4 x (1,)."""
    kin = soa_model.kinematics(params, ar, z)
    theta = soa_model.joint_angles(kin)[:, 0]
    theta_dot = jnp.stack([
        (kin.rod[0][i] * zd[0] + kin.rod[1][i] * zd[1] + kin.rod[2][i] * zd[2] + kin.ja_phi[i] * zd[3])
        / kin.jb[i] for i in range(4)])[:, 0]
    return theta, theta_dot


def _substep(params: RobotParams, z, zd, tau, wrench, h):
    """One RK4 step of h s. z, zd, tau, wrench (4, 1). Returns (z, zd, packed (17,)): the new pose,
    pose rate, theta, theta_dot (4 each) and 1.0 if the step is valid (it stayed in the
    reachable set and finite), for one transfer to the host."""
    ar = soa_model.arms(params)
    z1, zd1, disc = plant_step(params, ar, tuple(z), tuple(zd), tau, tuple(wrench), h)
    z1, zd1 = jnp.stack(z1), jnp.stack(zd1)
    theta, theta_dot = _joint_state(params, ar, z1, zd1)
    ok = (disc[0] >= 0) & jnp.all(jnp.isfinite(z1)) & jnp.all(jnp.isfinite(zd1))
    return z1, zd1, jnp.concatenate([z1[:, 0], zd1[:, 0], theta, theta_dot, ok[None].astype(z1.dtype)])


def _at_rest(params: RobotParams, z, zd):
    """The packed (17,) layout of ``_substep`` for a state that does not move."""
    theta, theta_dot = _joint_state(params, soa_model.arms(params), z, zd)
    return jnp.concatenate([z[:, 0], zd[:, 0], theta, theta_dot, jnp.ones(1, z.dtype)])


def _contact_substep(params: RobotParams, contact: Contact, z, zd, tau, wrench, h):
    """``_substep`` with the compliant object of ``ragnar_jax.contact`` under the tool: its wrench
    at the step's start is added to ``wrench`` and held over the step (as ``ragnar_jax.tracking``
    steps its plant). Returns (z, zd, packed (18,)): ``_substep``'s 17 and the object's normal
    force (N) at the step's end, the one the next step holds."""
    pushed = wrench_components(params, contact, tuple(z), tuple(zd))
    z1, zd1, packed = _substep(params, z, zd, tau, jnp.stack([wrench[k] + pushed[k] for k in range(4)]), h)
    return z1, zd1, jnp.concatenate([packed, wrench_components(params, contact, tuple(z1), tuple(zd1))[2]])


def _contact_force(params: RobotParams, contact: Contact, z, zd):
    """The object's normal force (N) at the pose z and rate zd (4, 1)."""
    return wrench_components(params, contact, tuple(z), tuple(zd))[2][0]


_contact_force_jit = jax.jit(_contact_force)


_at_rest_jit = jax.jit(_at_rest)
_SUBSTEPS: dict[tuple, Callable] = {}


def _substep_for(params: RobotParams, contact: Contact | None = None) -> Callable:
    """``_substep`` (``_contact_substep`` with a contact) jitted with the parameters and the
    object folded in (a pytree argument costs tens of us a call), once per parameter set and
    object: plants of the same robot share it."""
    key = (params_digest(params), None if contact is None else
           tuple(np.concatenate([np.ravel(np.asarray(x, dtype=np.float64)) for x in contact]).tolist()))
    fn = _SUBSTEPS.get(key)
    if fn is None:
        pj = jax.tree_util.tree_map(jnp.asarray, params)
        if contact is None:
            fn = jax.jit(lambda z, zd, tau, wrench, h: _substep(pj, z, zd, tau, wrench, h))
        else:
            cj = jax.tree_util.tree_map(jnp.asarray, contact)
            fn = jax.jit(lambda z, zd, tau, wrench, h: _contact_substep(pj, cj, z, zd, tau, wrench, h))
        _SUBSTEPS[key] = fn
    return fn


class Carried(NamedTuple):
    """A part the platform carries: mass_kg added to the effector mass for the substeps that
    start in [from_s, until_s) of plant time."""

    mass_kg: float
    from_s: float
    until_s: float


class RagnarPlant:
    """The Ragnar as the drives see it (``hil.virtual.ArmPlant``), on ragnar_jax's dynamics.

    pose (4,) [x, y, z, phi] m/rad and pose_dot (4,) start the plant; dt_s is the largest RK4
    substep: ``step(tau, d)`` takes ceil(d / dt_s) equal substeps (d = k * dt_s gives exactly
    dt_s, as ``simulate`` does). Arrays in and out are (4,), arm side, SI units. The jitted
    substep is compiled here (once per parameter set and object).

    contact: a ``ragnar_jax.contact.Contact``, the compliant object under the tool; its wrench at
    the start of every substep acts over it, and ``contact_log`` holds (time s, normal force N)
    at the start and after every substep (None without a contact): each force but the last is
    the one the next substep holds. contact_until_s: plant time from which the object is gone
    (picked: ``ragnar_jax.plan.object_present``); the substeps that start later feel no contact
    and log 0 N. carried: a ``Carried`` part (a second substep, compiled here too, runs while
    it is held).
    """

    def __init__(self, params: RobotParams, pose, pose_dot=None, dt_s: float = 1e-3, contact: Contact | None = None,
                 carried: Carried | None = None, contact_until_s: float = math.inf):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        pose = np.asarray(pose, dtype=np.float64).reshape(4)
        reason = explain_unreachable(params, pose)
        if reason is not None:
            raise ValueError(f"start pose: {reason}")
        params = rj.validate_params(params)
        self.params = jax.tree_util.tree_map(jnp.asarray, params)
        self.contact = None if contact is None else check_contact(contact)
        if not contact_until_s >= 0:
            raise ValueError(f"contact_until_s must be a time >= 0 s (inf: always), got {contact_until_s}")
        self.contact_until_s = float(contact_until_s)
        self.dt_s = float(dt_s)
        self.time_s = 0.0
        self.error: str | None = None
        self._z, self._zd = _col(pose), _col(np.zeros(4) if pose_dot is None else pose_dot)
        self._wrench = _col(np.zeros(4))
        self._unpack(np.asarray(_at_rest_jit(self.params, self._z, self._zd)))
        self.contact_log: list[tuple[float, float]] | None = None
        if self.contact is not None:
            cj = jax.tree_util.tree_map(jnp.asarray, self.contact)
            self.contact_log = [(0.0, float(_contact_force_jit(self.params, cj, self._z, self._zd)))]
        self.carried = carried
        if carried is not None and not (math.isfinite(carried.mass_kg) and carried.mass_kg >= 0
                                        and carried.from_s <= carried.until_s):
            raise ValueError(f"carried: expected a mass >= 0 kg over from_s <= until_s, got {carried}")
        # the substep per (part held, object touching), each this run can take compiled here
        masses = [(False, params)] + ([] if carried is None else
                                      [(True, with_payload(params, float(carried.mass_kg)))])
        touches = ([True] if self.contact is not None else []) + (
            [False] if self.contact is None or math.isfinite(self.contact_until_s) else [])
        self._steps = {(held, touch): _substep_for(p, self.contact if touch else None)
                       for held, p in masses for touch in touches}
        for fn in {id(fn): fn for fn in self._steps.values()}.values():
            fn(self._z, self._zd, np.zeros((4, 1)), self._wrench, self.dt_s)  # compiles it, result unused

    # ArmPlant
    def theta(self) -> np.ndarray:
        return self._theta.copy()

    def theta_dot(self) -> np.ndarray:
        return self._theta_dot.copy()

    def step(self, tau_arm: np.ndarray, duration_s: float) -> None:
        """Advance ``duration_s`` holding arm torques ``tau_arm`` (4,) N·m and the wrench.

        Raises PlantLeftReachableSet (the state stays at the last valid substep) if a substep
        leaves the reachable set, and on every later call.
        """
        if self.error is not None:
            raise PlantLeftReachableSet(self.error)
        if duration_s <= 0:
            return
        n = max(1, math.ceil(duration_s / self.dt_s - 1e-9))
        self._run(tau_arm, duration_s / n, n)

    def set_wrench(self, w: np.ndarray) -> None:
        self._wrench = _col(w)

    # observation
    def pose(self) -> np.ndarray:
        """Platform pose (4,) [x, y, z, phi]."""
        return self._pose.copy()

    def pose_dot(self) -> np.ndarray:
        return self._pose_dot.copy()

    def _unpack(self, packed: np.ndarray) -> None:
        self._pose, self._pose_dot = packed[0:4], packed[4:8]
        self._theta, self._theta_dot = packed[8:12], packed[12:16]

    def _run(self, tau_arm, h: float, n: int) -> None:
        tau = np.asarray(tau_arm, dtype=np.float64).reshape(4, 1)
        for _ in range(n):
            c = self.carried
            held = c is not None and c.from_s - 1e-9 <= self.time_s < c.until_s - 1e-9
            touch = self.contact is not None and self.time_s < self.contact_until_s - 1e-9
            z, zd, packed = self._steps[held, touch](self._z, self._zd, tau, self._wrench, h)
            packed = np.asarray(packed)
            if packed[16] != 1.0:
                margin = np.asarray(rj.inverse_kinematics(self.params, self._pose).margin)
                arm = int(np.argmin(margin))
                self.error = (f"the plant left the reachable set at t = {self.time_s:.4f} s: an RK4 substep from "
                              f"pose {np.round(self._pose, 5).tolist()} crossed an arm's full stretch (arm "
                              f"{arm + 1} was {1e3 * margin[arm]:.2f} mm inside its reach) or became non-finite")
                raise PlantLeftReachableSet(self.error)
            self._z, self._zd = z, zd
            self._unpack(packed)
            self.time_s += h
            if self.contact_log is not None:
                # the force the next substep holds: none once the object is gone
                there = touch and self.time_s < self.contact_until_s - 1e-9
                self.contact_log.append((self.time_s, float(packed[17]) if there else 0.0))


# ---- controller ----------------------------------------------------------------------------


class HilControllerState(NamedTuple):
    """What the HIL controller carries from cycle to cycle.

    ctrl: ragnar_jax's ControllerState in the structure-of-arrays layout (4, 1), on the device;
    pose (4,): host copy of the estimate [x, y, z, phi] (``hil.loop.pose_from_state`` reads it);
    fk_residual_m: the estimate's FK residual; reference (4, 1): the pose held, on the device;
    singularity (2,): the (serial, parallel) measures at the estimate, as
    ``ragnar_jax.singularity_measures`` defines them (``hil.loop.singularity_from_state``);
    observer: the encoder check's ``hil.innovation.ObserverState``, on the device; innovation
    (2, 4): its report, per arm the implied displacement and its bound in counts
    (``hil.safety.innovation_from_state``); sent: (per mille (4,), delay s) the runner sent
    after this cycle (``hil.safety.record_sent``), None until it says. compensated_delay_s:
    the tau_c the next cycle compensates (s), an argument of the jitted cycle, so the runner's
    estimate of the delay (``hil.loop.compensate_delay``) changes it without a recompile.
    """

    ctrl: ControllerState
    pose: np.ndarray
    fk_residual_m: float
    reference: jax.Array
    singularity: np.ndarray
    observer: ObserverState | None = None
    innovation: np.ndarray | None = None
    sent: tuple[np.ndarray, float] | None = None
    compensated_delay_s: float = 0.0


InitState = Callable[[np.ndarray], HilControllerState]
ControlStep = Callable[[HilControllerState, np.ndarray, float], tuple[HilControllerState, np.ndarray]]


_CYCLES: dict[tuple, Callable] = {}


def estimate_singularity(params: RobotParams, ar: soa_model.Arms, pose):
    """(serial, parallel) (2,) at the estimate pose (4, 1), from the structure-of-arrays
    Jacobian blocks there (the kinematics the law evaluates at the estimate; the `predicted`
    structure evaluates its law elsewhere, so there they are computed once more)."""
    kin = soa_model.kinematics(params, ar, pose)
    rows = (kin.rod[0], kin.rod[1], kin.rod[2], kin.ja_phi)
    ja = jnp.stack([jnp.stack([rows[k][i][0] for k in range(4)]) for i in range(4)])  # J_a[i, k]
    jb = jnp.stack([kin.jb[i][0] for i in range(4)])
    return jnp.stack(singularity_from_blocks(params.geometry, ja, jb))


def _packed(pj, ar, theta, state: ControllerState, out, report):
    """The cycle's host transfer (20,): tau (4), pose estimate (4), FK residual, 1.0 if the
    estimate is good, the serial and parallel singularity measures at the estimate, the encoder
    check's report (8: ``hil.innovation.observe``)."""
    flags = jnp.stack([out.fk_residual[0], out.fk_ok[0].astype(theta.dtype)])
    return jnp.concatenate([out.tau[:, 0], state.pose[:, 0], flags, estimate_singularity(pj, ar, state.pose), report])


def _requested(pj, ar, config: ControllerConfig, constants, state: ControllerState, observer: ObserverState, theta,
               out, sent):
    """The cycle's end: the torque request the drives round (their commands are always whole
    per-mille steps, so `error_feedback` always acts here), the encoder check on it and the
    packed transfer. sent: (per mille (4,), known 0/1, delay s) of the runner's last cycle."""
    state, request = torque_request(pj.drive, config, state, out.tau, True)
    observer, report = observe(pj, ar, constants, observer, theta, state.pose, request[:, 0], *sent)
    return state, observer, _packed(pj, ar, theta, state, out._replace(tau=request), report)


def _cycle_for(params, pj, ar, kp, zeta, mass_home, law: str, period: float, config: ControllerConfig,
               observer: ObserverConfig = ObserverConfig()) -> Callable:
    """One control cycle jitted with the model and the gains folded in, once per robot, gains,
    period and configuration: (state, observer, theta (4,), reference (4, 1), tau_c s, sent per
    mille (4,), sent known, sent delay s) -> (state, observer, packed (20,)) (``_packed``)."""
    key = (params_digest(params), tuple(np.asarray(kp).ravel()), tuple(np.asarray(zeta).ravel()), law, period, config,
           observer)
    fn = _CYCLES.get(key)
    if fn is None:
        constants = observer_constants(params, period, observer)

        def cycle(state: ControllerState, obs: ObserverState, theta, ref, tau_c, *sent):
            state, out = control_update(pj, ar, law, kp, zeta, mass_home, config, state, theta[:, None], ref, period,
                                        tau_c)
            return _requested(pj, ar, config, constants, state, obs, theta, out, sent)

        fn = _CYCLES[key] = jax.jit(cycle)
    return fn


def _tracking_cycle_for(params, pj, ar, mass_home, law: str, period: float, config: ControllerConfig,
                        observer: ObserverConfig = ObserverConfig()) -> Callable:
    """One tracking cycle jitted with the model folded in, once per robot, law, period and
    configuration; the cycle's reference, reference velocity, feedforward force and gains are
    arguments, so a schedule never recompiles it: (state, observer, theta (4,), reference,
    velocity, feedforward, kp, zeta (4, 1) each, tau_c s, sent per mille (4,), sent known, sent
    delay s) -> (state, observer, packed (20,)) (``_packed``)."""
    key = ("tracking", params_digest(params), law, period, config, observer)
    fn = _CYCLES.get(key)
    if fn is None:
        constants = observer_constants(params, period, observer)

        def cycle(state: ControllerState, obs: ObserverState, theta, ref, ref_velocity, feedforward, kp, zeta, tau_c,
                  *sent):
            state, out = control_update(pj, ar, law, kp, zeta, mass_home, config, state, theta[:, None], ref, period,
                                        tau_c, reference_velocity=ref_velocity,
                                        feedforward=feedforward)
            return _requested(pj, ar, config, constants, state, obs, theta, out, sent)

        fn = _CYCLES[key] = jax.jit(cycle)
    return fn


def _sent(state: HilControllerState) -> tuple:
    """The runner's last command for the observer: (per mille (4,), known 1.0 / 0.0, delay s)."""
    if state.sent is None:
        return np.zeros(4), 0.0, 0.0
    return state.sent[0], 1.0, state.sent[1]


def _next(ctrl, observer, packed: np.ndarray, reference, compensated_delay_s: float) -> HilControllerState:
    """The state after a cycle from its packed transfer (``_packed``); tau_c carried on."""
    return HilControllerState(ctrl, packed[4:8], float(packed[8]), reference, packed[10:12], observer,
                              packed[12:20].reshape(2, 4), compensated_delay_s=compensated_delay_s)


def start_pose(params: RobotParams, theta0: np.ndarray, guess=None, fk_iterations: int = 15,
               fk_tolerance: float = 1e-9) -> tuple[np.ndarray, float]:
    """The pose at power on from the measured arm angles theta0 (4,) rad -> (pose (4,), residual m).

    guess (4,): FK warm-started from it, and the result must lie within START_GUESS_RADIUS of it.
    None: the cold start, which takes a solution inside the workspace box and refuses
    (AmbiguousStartPose) when a second, distinct one lies inside the box too, or when the pose is
    on the parallel-singular band (measure below START_MIN_PARALLEL). Raises EstimateLost when no
    pose fits.
    """
    theta0 = np.asarray(theta0, dtype=np.float64).reshape(4)
    where = f"the measured arm angles {np.round(theta0, 5).tolist()} rad"
    if guess is not None:
        guess = np.asarray(guess, dtype=np.float64).reshape(4)
        fk = rj.forward_kinematics(params, theta0, guess, iterations=fk_iterations, tol=fk_tolerance)
        pose, residual = np.asarray(fk.pose), float(fk.residual)
        if not bool(fk.converged):
            raise EstimateLost(f"no pose found for {where} from the start pose {guess.tolist()} (FK residual "
                               f"{residual:.3g} m); check the encoder zero offsets and the start pose")
        if np.any(np.abs(pose - guess) > START_GUESS_RADIUS):
            raise EstimateLost(f"{where} put the robot at {np.round(pose, 4).tolist()}, not near the given start pose "
                               f"{guess.tolist()} (allowed {list(START_GUESS_RADIUS)} m/rad); check the start pose "
                               "and the encoder zero offsets")
        return pose, residual
    found = rj.cold_start(params, theta0)
    pose, residual = np.asarray(found.pose), float(found.residual)
    if not bool(found.converged):
        raise EstimateLost(f"no pose found for {where} (FK residual {residual:.3g} m); check the encoder "
                           "zero offsets")
    if not bool(found.in_box):
        raise EstimateLost(f"{where} fit no pose inside the workspace box (the only solution is "
                           f"{np.round(pose, 4).tolist()}); check the encoder zero offsets, or give the pose "
                           "with --start-pose")
    if bool(found.ambiguous):
        other = np.asarray(found.alternative)
        raise AmbiguousStartPose(
            f"{where} fit two distinct poses inside the workspace box, {np.round(pose, 4).tolist()} and "
            f"{np.round(other, 4).tolist()} (the robot is at or near the parallel-singular band, where the "
            "forward kinematics has two solutions); not enabling. Give the pose with --start-pose X Y Z PHI, "
            "or move the robot away from the singular band and start again")
    parallel = float(rj.singularity_measures(params, pose)[1])
    if parallel < START_MIN_PARALLEL:
        raise AmbiguousStartPose(
            f"{where} put the robot at {np.round(pose, 4).tolist()}, on the parallel-singular band (parallel "
            f"measure {parallel:.4f} < {START_MIN_PARALLEL}), where the forward kinematics has two close "
            "solutions that the encoders cannot tell apart; not enabling. Give the pose with --start-pose X Y Z "
            "PHI, or move the robot away from the singular band and start again")
    return pose, residual


def make_controller(params: RobotParams, gains: Gains, period_s: float, reference=None,
                    config: ControllerConfig = ControllerConfig(), start_guess=None,
                    compensated_delay_s: float = 0.0,
                    observer: ObserverConfig = ObserverConfig()) -> tuple[InitState, ControlStep]:
    """ragnar_jax's impedance controller as ``(init_state, control_step)`` for ``hil.loop.Runner``.

    init_state(theta0 (4,) rad): the pose estimate by forward kinematics, warm-started from
    ``reference`` (4,) if given (as ``simulate`` starts), else ``start_pose`` (from
    ``start_guess``, or the cold start of a power on); the controller then holds ``reference``,
    by default that start estimate. ``config.structure`` and ``compensated_delay_s`` choose the
    law's structure as the gains file says.
    control_step(state, theta (4,) rad, t_s) -> (state, tau (4,) N·m requested arm torque); t_s is
    unused (the reference is held). The cycle is jitted with every model constant and gain folded
    in, once per robot, gains, period, config and observer (later controllers reuse it); the
    first call compiles it. It runs the encoder check (``hil.innovation``, bandwidths and drive
    slope from ``observer``) on what the state's ``sent`` says the runner sent. Raises
    EstimateLost if FK does not converge, AmbiguousStartPose if the cold start finds two
    plausible poses.
    """
    if not period_s > 0:
        raise ValueError(f"period_s must be positive, got {period_s}")
    params = rj.validate_params(params)
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    ar = soa_model.arms(pj)
    kp, zeta = _col(gains.kp), _col(gains.zeta)
    mass_home = home_masses(pj)[:, None]
    law, period = gains.damping_law, float(period_s)
    fixed_reference = None if reference is None else np.asarray(reference, dtype=np.float64).reshape(4)

    if not (math.isfinite(compensated_delay_s) and compensated_delay_s >= 0):
        raise ValueError(f"compensated_delay_s must be a delay >= 0 s, got {compensated_delay_s}")
    cycle_jit = _cycle_for(params, pj, ar, kp, zeta, mass_home, law, period, config, observer.check(period))
    tau_c0 = float(compensated_delay_s)

    def init_state(theta0: np.ndarray) -> HilControllerState:
        theta0 = np.asarray(theta0, dtype=np.float64).reshape(4)
        if fixed_reference is not None:
            c, s = np.cos(theta0)[:, None], np.sin(theta0)[:, None]
            pose, residual = soa_model.fk_newton(pj, ar, jnp.asarray(c), jnp.asarray(s),
                                               tuple(_col(fixed_reference)), config.fk_iterations + 5)
            pose, residual = np.asarray(jnp.stack(pose))[:, 0], float(residual[0])
            if not residual < config.fk_tolerance:
                raise EstimateLost(f"no pose found for the measured arm angles {np.round(theta0, 5).tolist()} rad "
                                   f"(FK residual {residual:.3g} m); check the encoder zero offsets")
        else:
            pose, residual = start_pose(params, theta0, start_guess, config.fk_iterations + 5, config.fk_tolerance)
        reference = _col(pose if fixed_reference is None else fixed_reference)
        ctrl = controller_init_state(pj, _col(pose), _col(theta0))
        singularity = np.asarray(jnp.stack(rj.singularity_measures(pj, pose)), dtype=np.float64)
        return HilControllerState(ctrl, pose, residual, reference, singularity,
                                  init_observer(theta0, len(observer.hypotheses)), compensated_delay_s=tau_c0)

    def control_step(state: HilControllerState, theta: np.ndarray, t_s: float):
        tau_c = float(state.compensated_delay_s)
        ctrl, obs, packed = cycle_jit(state.ctrl, state.observer, theta, state.reference, tau_c, *_sent(state))
        packed = _checked(np.asarray(packed), theta, t_s, config)
        return _next(ctrl, obs, packed, state.reference, tau_c), packed[:4]

    return init_state, control_step


def _checked(packed: np.ndarray, theta, t_s: float, config: ControllerConfig) -> np.ndarray:
    """``packed`` of a cycle whose estimate is good; EstimateLost otherwise."""
    if packed[9] != 1.0:
        raise EstimateLost(f"forward kinematics lost the pose at t = {t_s:.4f} s: residual {packed[8]:.3g} m "
                           f"(tolerance {config.fk_tolerance:g} m) for theta {np.round(theta, 5).tolist()} rad, "
                           f"or the torque {np.round(packed[:4], 4).tolist()} N·m is not finite")
    return packed


class Schedule(NamedTuple):
    """A reference streamed one row per control cycle (``make_tracking_controller``), host arrays:
    pose, velocity (N, 4) the reference z_ref and z_dot_ref; feedforward (N, 4) the task-space
    force replacing the model compensation h_hat + g_hat; kp, zeta (N, 4) the gains of each cycle."""

    pose: np.ndarray
    velocity: np.ndarray
    feedforward: np.ndarray
    kp: np.ndarray
    zeta: np.ndarray


def check_schedule(schedule: Schedule) -> Schedule:
    """The schedule as float64 (N, 4) arrays of one length N >= 1, finite, gains > 0; a
    ValueError naming the field otherwise."""
    out = {}
    n = None
    for name in Schedule._fields:
        arr = np.asarray(getattr(schedule, name), dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] < 1 or (n is not None and arr.shape[0] != n):
            raise ValueError(f"schedule.{name}: expected shape (N, 4) with N = {n or 'the length'} >= 1, got "
                             f"{arr.shape}")
        n = arr.shape[0]
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        if len(bad):
            raise ValueError(f"schedule.{name}: row {int(bad[0])} is not finite: {arr[bad[0]].tolist()}")
        if name in ("kp", "zeta") and not np.all(arr > 0):
            row = int(np.argmin(arr.min(axis=1)))
            raise ValueError(f"schedule.{name}: expected gains > 0, got row {row}: {arr[row].tolist()}")
        out[name] = arr
    return Schedule(**out)


def make_tracking_controller(params: RobotParams, law: str, period_s: float, schedule: Schedule,
                             config: ControllerConfig = ControllerConfig(), compensated_delay_s: float = 0.0,
                             observer: ObserverConfig = ObserverConfig()) -> tuple[InitState, ControlStep]:
    """ragnar_jax's impedance controller tracking a streamed reference, as ``(init_state,
    control_step)`` for ``hil.loop.Runner``.

    Cycle k (t_s = k * period_s) sends row k of ``schedule`` (the last row after its end) to
    ``control_update``: reference pose and velocity, feedforward force, kp and zeta; its state's
    ``reference`` is that pose (``hil.loop.reference_from_state``). init_state(theta0): the pose
    estimate by forward kinematics warm-started from the first reference pose (as
    ``make_controller`` with a reference). The cycle is jitted once per robot, law, period and
    config (the schedule's rows are its arguments); the first call compiles it. The encoder check
    runs in it as in ``make_controller``.
    """
    schedule = check_schedule(schedule)
    if not period_s > 0:
        raise ValueError(f"period_s must be positive, got {period_s}")
    if not (math.isfinite(compensated_delay_s) and compensated_delay_s >= 0):
        raise ValueError(f"compensated_delay_s must be a delay >= 0 s, got {compensated_delay_s}")
    start = schedule.pose[0]
    init_state, _ = make_controller(params, Gains(schedule.kp[0], schedule.zeta[0], law), period_s,
                                    reference=start, config=config, compensated_delay_s=compensated_delay_s,
                                    observer=observer)
    params = rj.validate_params(params)
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    ar = soa_model.arms(pj)
    cycle_jit = _tracking_cycle_for(params, pj, ar, home_masses(pj)[:, None], law, float(period_s), config,
                                    observer)
    rows = [tuple(np.ascontiguousarray(a[k].reshape(4, 1)) for a in schedule) for k in range(len(schedule.pose))]
    period = float(period_s)

    def control_step(state: HilControllerState, theta: np.ndarray, t_s: float):
        pose, velocity, feedforward, kp, zeta = rows[min(max(int(round(t_s / period)), 0), len(rows) - 1)]
        tau_c = float(state.compensated_delay_s)
        ctrl, obs, packed = cycle_jit(state.ctrl, state.observer, theta, pose, velocity, feedforward, kp, zeta,
                                      tau_c, *_sent(state))
        packed = _checked(np.asarray(packed), theta, t_s, config)
        return _next(ctrl, obs, packed, pose, tau_c), packed[:4]

    return init_state, control_step
