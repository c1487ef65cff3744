"""The model's check of the encoders: an observer of the arms under the torques sent.

Each cycle it predicts the arm angles from the torque the drives applied (command, send time,
torque slope) and the controller's model, and compares them with the counts. Why this test: with
four arms for four degrees of freedom any discrepancy is some platform wrench, so an unknown load
cannot be told from a wrong encoder by size. A load of one kind has fewer components (a force at
the tool or at the platform centre three, a moment about the shaft one): its joint accelerations
G = J^-1 M^-1 W are tracked fast (``load_hz``), the rest, I - P, slowly (``unexplained_hz``). A
frozen encoder i stands still while the torques and the other arms move the model's angle: its
innovation grows along e_i, and (I - P) e_i of it is left unexplained. For any load of the kind
the displacement it implies for arm i alone, d_i = [(I - P) e]_i / [I - P]_ii, stays within the
quantisation bound 1/2 sum_j |[I - P]_ij| / [I - P]_ii counts; a frozen arm drives it to its true
displacement. One observer runs per kind (``HYPOTHESES``); ``hil.safety.ModelCheck`` trips on an
arm that stood still and is beyond its bound under every kind.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ragnar_jax import soa_model
from ragnar_jax.contact import tool_tip
from ragnar_jax.sampled import TORQUE_SLOPE_PERMILLE_PER_S, arm_nm_per_permille, counts_per_arm_rad
from ragnar_jax.types import RobotParams
from ragnar_jax.unrolled4x4 import inv4, solve4_entries

HYPOTHESES = ("tool", "platform", "moment")  # the kinds of external load an observer tracks fast
NO_BOUND = 1e9  # counts: the bound reported before the observer has a prediction


class ObserverConfig(NamedTuple):
    """The observer's bandwidths (Hz), the kinds of load it runs for (``HYPOTHESES``) and the
    drives' torque slope (0x6087, per mille/s).

    load_hz: how fast a load of a hypothesis's kind is tracked; unexplained_hz: how fast what
    the load cannot explain is, slower: a frozen encoder must show before it is absorbed, and a
    load of another kind, or two at once, is absorbed only at this rate.
    """

    load_hz: float = 30.0
    unexplained_hz: float = 1.0
    hypotheses: tuple[str, ...] = HYPOTHESES
    torque_slope_permille_per_s: float = float(TORQUE_SLOPE_PERMILLE_PER_S)

    def check(self, period_s: float) -> "ObserverConfig":
        """ValueError naming the field unless the observer is usable at ``period_s``."""
        for name in ("load_hz", "unexplained_hz", "torque_slope_permille_per_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"observer {name} must be a number > 0, got {value!r}")
        if not self.unexplained_hz < self.load_hz:
            raise ValueError(f"observer unexplained_hz ({self.unexplained_hz}) must be below load_hz "
                             f"({self.load_hz})")
        if not self.load_hz * period_s < 0.25:
            raise ValueError(f"observer load_hz {self.load_hz} Hz is too fast for a {1e3 * period_s:g} ms period "
                             f"(at most {0.25 / period_s:g} Hz)")
        unknown = [h for h in self.hypotheses if h not in HYPOTHESES]
        if not self.hypotheses or unknown or len(set(self.hypotheses)) != len(self.hypotheses):
            raise ValueError(f"observer hypotheses must be distinct names from {HYPOTHESES}, got {self.hypotheses}")
        return self


class ObserverState(NamedTuple):
    """What the observer carries from cycle to cycle, on the device, hypothesis axis first (H):
    theta, omega (H, 4) rad, rad/s; load (H, 3) its coordinates (N or N m); slow (H, 4) rad/s^2,
    what the load does not explain; the model of the last cycle: accel_free (H, 4) rad/s^2 at
    zero torque and each hypothesis's rates, accel_gain (4, 4) per N m of arm torque, load_map
    (H, 4, 3) per unit load; torques per mille: applied over the last interval, its target, this
    cycle's own command; started 0 before the first prediction."""

    theta: jax.Array
    omega: jax.Array
    load: jax.Array
    slow: jax.Array
    accel_free: jax.Array
    accel_gain: jax.Array
    load_map: jax.Array
    applied_permille: jax.Array
    target_permille: jax.Array
    own_permille: jax.Array
    started: jax.Array


def init_observer(theta, hypotheses: int = len(HYPOTHESES)) -> ObserverState:
    """The observer before its first cycle, at the measured arm angles theta (4,) rad."""
    theta = 1.0 * jnp.asarray(theta).reshape(4)
    zeros = lambda *shape: jnp.zeros(shape, theta.dtype)  # noqa: E731
    return ObserverState(jnp.tile(theta, (hypotheses, 1)), zeros(hypotheses, 4), zeros(hypotheses, 3),
                         zeros(hypotheses, 4), zeros(hypotheses, 4), zeros(4, 4), zeros(hypotheses, 4, 3), zeros(4),
                         zeros(4), zeros(4), zeros())


def observer_gains(period_s: float, hz: float) -> np.ndarray:
    """Gains (angle, rate 1/s, acceleration 1/s^2) of the observer of one arm coordinate, state
    [angle, rate, acceleration disturbance], corrected after each prediction (x += L e): its
    error (I - L C) A has a triple pole at exp(-2 pi hz period)."""
    t = float(period_s)
    a = np.array([[1.0, t, 0.5 * t * t], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
    c = np.array([[1.0, 0.0, 0.0]])
    pole = math.exp(-2.0 * math.pi * hz * t)
    phi = np.linalg.matrix_power(a - pole * np.eye(3), 3)
    obs = np.vstack([c @ np.linalg.matrix_power(a, i) for i in range(3)])
    # Ackermann's formula places the poles of A - L' C; (I - L C) A has those of A - A L C
    return np.linalg.solve(a, phi @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0])))


def joint_acceleration_bias(params: RobotParams, kin: soa_model.Kinematics, zd):
    """theta_ddot at z_ddot = 0 (4 entries (B,)), from d^2/dt^2 |C_i - B_i|^2 = 0 at the rate zd
    (4 entries (B,)): theta_ddot = J^-1 z_ddot + this."""
    lp = params.geometry.proximal_length
    phid = zd[3]
    out = []
    for i in range(4):
        rod = tuple(kin.rod[k][i] for k in range(3))
        db = tuple(kin.d_elbow[k][i] for k in range(3))
        hr = tuple(kin.crank_r[k][i] for k in range(3))
        hd = tuple(kin.crank_d[k][i] for k in range(3))
        ddb = tuple(-lp * kin.radial[k][i] for k in range(3))
        td = (rod[0] * zd[0] + rod[1] * zd[1] + rod[2] * zd[2] + kin.ja_phi[i] * zd[3]) / kin.jb[i]
        rod_dot = (zd[0] - db[0] * td, zd[1] + hd[1] * phid - db[1] * td, zd[2] + hd[2] * phid - db[2] * td)
        bias = -(rod[1] * hr[1] + rod[2] * hr[2]) * phid * phid - td * td * soa_model.dot3(rod, ddb)
        out.append((bias + soa_model.dot3(rod_dot, rod_dot)) / kin.jb[i])
    return out


def model_terms(params: RobotParams, ar: soa_model.Arms, pose, omega):
    """The model at the pose (4, 1) and arm rates omega (4,) rad/s, in joint space:
    theta_ddot = accel_free + accel_gain tau + per_wrench w for arm torques tau (4,) N m and a
    platform wrench w (4,) [Fx, Fy, Fz, M_phi]; and the tool tip's lever (dty, dtz) (d/dphi of
    its y and z), which turns a force at the tool into a wrench."""
    kin = soa_model.kinematics(params, ar, pose)
    rows = [kin.rod[0], kin.rod[1], kin.rod[2], kin.ja_phi]  # J_a z_dot = J_b theta_dot
    zd, _ = solve4_entries([[rows[k][i] for k in range(4)] for i in range(4)],
                           [kin.jb[i] * omega[i] for i in range(4)])
    zd = soa_model.stack_rows(zd)
    tm = soa_model.terms(params, ar, pose, zd)
    mass = jnp.stack([jnp.stack([tm.mass[(min(i, j), max(i, j))][0] for j in range(4)]) for i in range(4)])
    inv_jac = jnp.stack([jnp.stack([tm.inv_jac[k][i][0] for k in range(4)]) for i in range(4)])  # [arm, axis]
    per_wrench = inv_jac @ inv4(mass)[0]
    gain = per_wrench @ inv_jac.T  # the wrench of arm torques is J^-T tau
    bias = jnp.stack([b[0] for b in joint_acceleration_bias(params, tm.kin, zd)])
    friction = jnp.stack(soa_model.friction(params, [omega[i] for i in range(4)]))
    compensation = jnp.stack([tm.coriolis[k][0] + tm.gravity[k][0] for k in range(4)])
    free = bias - per_wrench @ compensation - gain @ friction
    _, lever = tool_tip(params, *(pose[k, 0] for k in range(4)))
    return free, gain, per_wrench, jnp.stack(lever)


def load_directions(hypothesis: str, lever):
    """(4, 3): the platform wrenches of a hypothesis's unit loads, in columns (a zero column pads
    a smaller one): a force at the tool tip (lever (dty, dtz) gives its phi moment), a force at
    the platform centre, a moment about the shaft."""
    eye = jnp.eye(4, 3, dtype=lever.dtype)
    if hypothesis == "tool":
        return eye.at[3, 1].set(lever[0]).at[3, 2].set(lever[1])
    if hypothesis == "platform":
        return eye
    if hypothesis == "moment":
        return jnp.zeros((4, 3), lever.dtype).at[3, 0].set(1.0)
    raise ValueError(f"unknown observer hypothesis {hypothesis!r}; expected one of {HYPOTHESES}")


def _inv3(a):
    """Inverse of a 3x3 by its adjugate."""
    cof = jnp.stack([jnp.stack([a[(j + 1) % 3, (i + 1) % 3] * a[(j + 2) % 3, (i + 2) % 3]
                                - a[(j + 1) % 3, (i + 2) % 3] * a[(j + 2) % 3, (i + 1) % 3] for j in range(3)])
                     for i in range(3)])
    return cof / jnp.dot(a[0], cof[:, 0])


def load_solver(load_map):
    """For G = load_map (4, 3), zero columns allowed: (G^+ (3, 4) by least squares, the projector
    P (4, 4) onto the joint accelerations G explains)."""
    gtg = load_map.T @ load_map
    regular = gtg + 1e-12 * (jnp.trace(gtg) + 1.0) * jnp.eye(3, dtype=gtg.dtype)  # a zero column's 0 stays 0
    pinv = _inv3(regular) @ load_map.T
    return pinv, load_map @ pinv


class Constants(NamedTuple):
    """What the traced observer folds in, host numbers: the hypotheses, the gains (3,) of the
    fast and slow channels, the period (s), radians per count, N m per per-mille step, the
    drives' limit and slope per cycle (per mille)."""

    hypotheses: tuple[str, ...]
    load_gains: np.ndarray
    unexplained_gains: np.ndarray
    period_s: float
    rad_per_count: float
    nm_per_permille: float
    limit_permille: float
    slope_permille: float


def observer_constants(params: RobotParams, period_s: float, config: ObserverConfig) -> Constants:
    config = config.check(period_s)
    d = params.drive
    return Constants(tuple(config.hypotheses), observer_gains(period_s, config.load_hz),
                     observer_gains(period_s, config.unexplained_hz), float(period_s),
                     1.0 / float(counts_per_arm_rad(d.counts_per_rev, d.belt_ratio)),
                     float(arm_nm_per_permille(d.rated_torque, d.belt_ratio)), float(d.max_torque_permille),
                     config.torque_slope_permille_per_s * float(period_s))


def _correct(c: Constants, theta, accel, load_map, theta_hat, omega_hat, load, slow):
    """One hypothesis's prediction over the last interval, corrected by the measured theta: what
    its load explains (P) fast, the rest (I - P) slowly. Returns the new (theta_hat, omega_hat,
    load, slow), the unexplained innovation (4,) rad and I - P (4, 4)."""
    t = c.period_s
    acc = accel + load_map @ load + slow
    theta_p = theta_hat + t * omega_hat + 0.5 * t * t * acc
    omega_p = omega_hat + t * acc
    e = theta - theta_p
    pinv, explained = load_solver(load_map)
    rest = jnp.eye(4, dtype=e.dtype) - explained
    e_load, e_rest = explained @ e, rest @ e
    lf, ls = c.load_gains, c.unexplained_gains
    theta_hat = theta_p + lf[0] * e_load + ls[0] * e_rest
    omega_hat = omega_p + lf[1] * e_load + ls[1] * e_rest
    return theta_hat, omega_hat, load + pinv @ (lf[2] * e_load), rest @ (slow + ls[2] * e_rest), e_rest, rest


def observe(params: RobotParams, ar: soa_model.Arms, c: Constants, state: ObserverState, theta, pose, request,
            sent_permille, sent_known, delay_s):
    """One cycle of the observer, traced inside the control cycle.

    theta (4,) rad the measured arm angles; pose (4, 1) the controller's estimate; request (4,)
    N m the torque requested this cycle; sent_permille (4,) what the runner sent last cycle and
    delay_s when, after its SYNC (used where sent_known is 1; else the last own command, at once).
    Returns (state, report (8,)): per arm the displacement (counts) the model implies if that
    encoder alone were wrong, and the quantisation bound (counts) of that displacement, under the
    hypothesis that explains that arm best.
    """
    t = c.period_s
    command = jnp.where(sent_known > 0, sent_permille, state.own_permille)
    share = jnp.clip(delay_s / t, 0.0, 1.0)  # of the interval still under the previous target
    target = jnp.clip(share * state.target_permille + (1.0 - share) * command, -c.limit_permille, c.limit_permille)
    applied = jnp.clip(target, state.applied_permille - c.slope_permille, state.applied_permille + c.slope_permille)
    torque = applied * c.nm_per_permille

    # each hypothesis's model at its own rates: a rate another one got wrong would carry that
    # error into its Coriolis terms
    accel_before = state.accel_free + state.accel_gain @ torque
    free, gain, per_wrench, lever = jax.vmap(lambda w: model_terms(params, ar, pose, w))(
        state.omega + t * accel_before)
    gain, per_wrench, lever = gain[0], per_wrench[0], lever[0]  # these depend on the pose alone
    load_map = jnp.stack([per_wrench @ load_directions(h, lever) for h in c.hypotheses])
    accel = 0.5 * (accel_before + free + gain @ torque)  # the interval's mean, by the trapezoid
    mean_map = 0.5 * (state.load_map + load_map)
    theta_hat, omega_hat, load, slow, e_rest, rest = jax.vmap(lambda *a: _correct(c, theta, *a))(
        accel, mean_map, state.theta, state.omega, state.load, state.slow)

    started = state.started > 0
    fresh = init_observer(theta, len(c.hypotheses))
    keep = lambda new, old: jnp.where(started, new, old)  # noqa: E731
    own = jnp.clip(jnp.round(request / c.nm_per_permille), -c.limit_permille, c.limit_permille)
    new = ObserverState(keep(theta_hat, fresh.theta), keep(omega_hat, fresh.omega), keep(load, fresh.load),
                        keep(slow, fresh.slow), free, gain, load_map, applied, command, own, jnp.ones((), theta.dtype))
    ok = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(leaf)) for leaf in new]))
    # a model that stopped being finite (a singular pose) starts the observer afresh
    reset = fresh._replace(applied_permille=applied, target_permille=command, own_permille=own)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, reset)

    # arm i alone off by d moves the innovation by d e_i, of which (I - P) e_i is unexplained
    diag = jnp.maximum(jnp.diagonal(rest, axis1=1, axis2=2), 1e-12)  # (H, 4)
    displacement = e_rest / diag / c.rad_per_count
    bound = 0.5 * jnp.sum(jnp.abs(rest), axis=2) / diag
    best = jnp.argmin(jnp.abs(displacement) / bound, axis=0)
    pick = lambda a: jnp.take_along_axis(a, best[None], axis=0)[0]  # noqa: E731
    valid = started & ok
    return new, jnp.concatenate([jnp.where(valid, pick(displacement), 0.0), jnp.where(valid, pick(bound), NO_BOUND)])
