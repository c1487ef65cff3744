"""Impedance controller with gravity and Coriolis compensation (docs/model.md#controller).

    tau = J^T (h_hat + g_hat + K_v (z_dot_ref - z_dot_hat) + K_p e)  [+ f_hat(theta_dot_hat)]

(the bracket: `ControllerConfig.friction_compensation`, the model's joint friction.) Where the
law is evaluated is `ControllerConfig.structure` (STRUCTURES); how its torque becomes a per-mille
command, `torque_request` (TORQUE_ROUNDINGS).

A pure function of its state: `ControllerState` holds everything the report's MATLAB
`persistent` variables held (the last estimate, which also warm-starts FK, and the previous
sample for the velocity estimate) and what the last torque rounding left over, and `simulate`
carries it through `lax.scan`. Arrays are
in the structure-of-arrays layout, (4, B) per joint or axis.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import sampled, soa_model, unrolled4x4
from .batching import is_traced
from .unrolled4x4 import solve4_entries
from .params import HOME_POSE
from .types import Array, RobotParams

DAMPING_LAWS = ("report", "listing", "mass", "scheduled", "modal")
VELOCITY_SOURCES = ("difference", "jacobian")
# How the runner rounds torque requests to the drive's whole per-mille steps: "nearest" each
# cycle on its own; "error_feedback" adds what the last rounding left over to the next request,
# so the commands average to the requests (one step is about 0.05 N at the platform).
TORQUE_ROUNDINGS = ("nearest", "error_feedback")
# Where the law is evaluated (docs/model.md#controller-structures), with z_p = z_hat + tau_c z_dot_hat:
# "estimate" is the report's law at z_hat; "predicted_gravity" takes g_hat at z_p; "predicted"
# the whole law (Jacobian, M, h, g and the pose error) at z_p; "predicted_rate" the whole law at
# z_p with the damping that keeps the law's damping ratio although the rate it acts on is late by
# tau_c (`rate_compensated_damping`). With tau_c = 0 all are the same.
STRUCTURES = ("estimate", "predicted_gravity", "predicted", "predicted_rate")
REPORT_KP = (12.0, 8.0, 4.0, 4.0)  # the report's hand-picked gains, N/m, N/m, N/m, N m/rad
REPORT_ZETA = 0.8  # with the `report` law


def _concrete(x) -> bool:
    return not is_traced(x) and isinstance(
        x, (np.ndarray, jax.Array, list, tuple, float, int, np.floating))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Gains:
    """Diagonal impedance gains and the law that maps (kp, zeta) to the damping K_v.

    kp (..., 4): N/m, N/m, N/m, N m/rad. zeta (..., 4): damping ratios (the `modal` law uses
    one zeta, so its four values must be equal). damping_law: one of DAMPING_LAWS.
    """

    kp: Array
    zeta: Array
    damping_law: str = field(default="mass", metadata=dict(static=True))

    def __post_init__(self):
        if self.damping_law not in DAMPING_LAWS:
            raise ValueError(f"damping_law must be one of {DAMPING_LAWS}, got {self.damping_law!r}")
        for name in ("kp", "zeta"):
            value = getattr(self, name)
            if not _concrete(value):
                continue  # traced or a JAX placeholder: checked where it was made
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim < 1 or arr.shape[-1] != 4:
                raise ValueError(f"gains.{name}: expected 4 values (x, y, z, phi), got shape "
                                 f"{arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"gains.{name}: expected finite values, got {arr.tolist()}")
            if not np.all(arr > 0):
                raise ValueError(f"gains.{name}: expected values > 0, got {arr.tolist()}")
        if self.damping_law == "modal" and _concrete(self.zeta):
            z = np.asarray(self.zeta, dtype=np.float64)
            if not np.all(z == z[..., :1]):
                raise ValueError("gains.zeta: the modal law takes one damping ratio for every "
                                 f"mode; got {z.tolist()} (give four equal values)")

    @classmethod
    def report(cls) -> "Gains":
        """The report's hand-picked gains: kp = REPORT_KP, zeta = REPORT_ZETA, `report` law."""
        return cls(np.array(REPORT_KP), np.full(4, REPORT_ZETA), "report")


@dataclass(frozen=True)
class ControllerConfig:
    """Static choices of the controller (they set the computation, not its numbers).

    fk_iterations: Newton steps per cycle, warm-started from the last estimate.
    velocity: "difference" (backward difference of the FK estimate, the report) or
        "jacobian" (J times the backward difference of the measured theta).
    cutoff_hz: first-order low-pass on the velocity estimate; None is off.
    fk_tolerance: FK residual (m) above which the estimate counts as lost.
    structure: one of STRUCTURES, where the law is evaluated (the compensated delay itself is
        an input of `control_update`: a simulation gives each scenario its own).
    friction_compensation: add the controller model's joint friction (`soa_model.friction`)
        at the estimated joint rates to the torque; a no-op for a model without friction (the
        default parameters), so off and on are the same law there.
    torque_rounding: one of TORQUE_ROUNDINGS (`torque_request`); it acts only where commands
        are rounded (the quantised chain, the drives).
    """

    fk_iterations: int = 3
    velocity: str = "difference"
    cutoff_hz: float | None = None
    fk_tolerance: float = 1e-6
    structure: str = "estimate"
    friction_compensation: bool = False
    torque_rounding: str = "nearest"

    def __post_init__(self):
        if self.structure not in STRUCTURES:
            raise ValueError(f"structure must be one of {STRUCTURES}, got {self.structure!r}")
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(f"velocity must be one of {VELOCITY_SOURCES}, got {self.velocity!r}")
        if int(self.fk_iterations) != self.fk_iterations or self.fk_iterations < 1:
            raise ValueError(f"fk_iterations must be a positive integer, got {self.fk_iterations}")
        if self.cutoff_hz is not None and not (np.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise ValueError(f"cutoff_hz must be > 0 or None (off), got {self.cutoff_hz}")
        if not self.fk_tolerance > 0:
            raise ValueError(f"fk_tolerance must be > 0, got {self.fk_tolerance}")
        if self.torque_rounding not in TORQUE_ROUNDINGS:
            raise ValueError(f"torque_rounding must be one of {TORQUE_ROUNDINGS}, got "
                             f"{self.torque_rounding!r}")
        if not isinstance(self.friction_compensation, bool):
            raise ValueError(f"friction_compensation must be true or false, got "
                             f"{self.friction_compensation!r}")

    def replace(self, **kw) -> "ControllerConfig":
        return dataclasses.replace(self, **kw)


class ControllerState(NamedTuple):
    pose: Array  # (4, B) last FK estimate; warm start of the next FK
    velocity: Array  # (4, B) last velocity estimate (after the filter)
    theta: Array  # (4, B) last measured theta, for the `jacobian` velocity source
    command_residual: Array  # (4, B) N m the last command's rounding left (`torque_request`)


def home_masses(params: RobotParams):
    """diag(M_z) at the home pose (4,), the masses of the `mass` damping law."""
    ar = soa_model.arms(params)
    z = jnp.asarray(HOME_POSE, dtype=jnp.asarray(params.inertia.gravity).dtype)[:, None]
    tm = soa_model.terms(params, ar, z, jnp.zeros_like(z))
    return jnp.stack([tm.mass[(k, k)][0] for k in range(4)])


def init_state(params: RobotParams, pose, theta) -> ControllerState:
    """State of a controller that has been running at rest at `pose` (4, B), theta (4, B)."""
    return ControllerState(pose, jnp.zeros_like(pose), theta, jnp.zeros_like(theta))


def damping_gains(law: str, kp, zeta, mass_home, mass_diag):
    """Diagonal K_v (4, B) of the diagonal laws. mass_home (4, 1), mass_diag (4, B)."""
    if law == "report":
        return zeta * jnp.sqrt(kp)
    if law == "listing":
        return 2.0 * zeta * jnp.sqrt(kp)
    if law == "mass":
        return 2.0 * zeta * jnp.sqrt(kp * mass_home)
    if law == "scheduled":
        return 2.0 * zeta * jnp.sqrt(kp * mass_diag)
    raise ValueError(f"no diagonal K_v for damping law {law!r}")


def modal_damping_entries(mass: dict, kp, zeta):
    """Double diagonalisation, unrolled: K_v = Q diag(2 zeta w) Q^T, M = Q Q^T,
    K_p = Q diag(w^2) Q^T.

    With M = L L^T (Cholesky) and A = L^-1 K_p L^-T, K_v = 2 zeta L A^(1/2) L^T: the
    eigenvectors are never formed, only the square root of A (`sqrtm_spd_entries`; its first
    step uses A^-1 = L^T K_p^-1 L and det A = prod(kp) / det M, both exact). Entries
    throughout, so the law fuses over the batch (and runs no LAPACK call).

    mass {(i, j): (B,)} upper entries of M_z; kp 4 entries (B,) or scalars; zeta (B,) or a
    scalar. Returns K_v as entries kv[i][j], NaN where M_z is not positive definite.
    """
    low, inv_d, pivots = unrolled4x4.cholesky_entries(mass)
    low.update({(i, i): 1.0 / inv_d[i] for i in range(4)})  # L[i][j] = low[(i, j)], i >= j
    # L^-1, lower triangular, by forward substitution
    linv = {}
    for j in range(4):
        linv[(j, j)] = inv_d[j]
        for i in range(j + 1, 4):
            acc = low[(i, j)] * linv[(j, j)]
            for k in range(j + 1, i):
                acc = acc + low[(i, k)] * linv[(k, j)]
            linv[(i, j)] = -acc * inv_d[i]
    a = [[None] * 4 for _ in range(4)]
    a_inv = [[None] * 4 for _ in range(4)]
    for i in range(4):
        for j in range(i, 4):
            a[i][j] = a[j][i] = sum(linv[(i, k)] * kp[k] * linv[(j, k)] for k in range(i + 1))
            a_inv[i][j] = a_inv[j][i] = sum(low[(k, i)] * low[(k, j)] / kp[k] for k in range(j, 4))
    det_a = (kp[0] * kp[1]) * (kp[2] * kp[3]) / ((pivots[0] * pivots[1]) * (pivots[2] * pivots[3]))
    s = unrolled4x4.sqrtm_spd_entries(a, a_inv, det_a)
    ls = [[sum(low[(i, k)] * s[k][j] for k in range(i + 1)) for j in range(4)] for i in range(4)]  # L S
    pd = (jnp.minimum(pivots[0], pivots[1]) > 0) & (jnp.minimum(pivots[2], pivots[3]) > 0)
    kv = [[None] * 4 for _ in range(4)]
    for i in range(4):
        for j in range(i, 4):
            v = 2.0 * zeta * sum(ls[i][k] * low[(j, k)] for k in range(j + 1))
            kv[i][j] = kv[j][i] = jnp.where(pd, v, jnp.nan)
    return kv


def modal_damping(mass, kp, zeta):
    """`modal_damping_entries` on arrays: mass (B, 4, 4), kp (B, 4), zeta (B,) -> K_v (B, 4, 4)."""
    upper = {(i, j): mass[..., i, j] for i in range(4) for j in range(i, 4)}
    kv = modal_damping_entries(upper, [kp[..., k] for k in range(4)], zeta)
    return jnp.stack([jnp.stack(row, axis=-1) for row in kv], axis=-2)


def wrap(angle):
    """Angle difference wrapped to (-pi, pi]: atan2(sin a, cos a)."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def lowpass_alpha(cutoff_hz: float, period: float) -> float:
    """Gain per cycle of the velocity low-pass: z_dot_hat += alpha (raw - z_dot_hat). A Python
    float (weakly typed): a numpy scalar would promote a float32 run to float64."""
    return float(1.0 - np.exp(-2.0 * np.pi * cutoff_hz * period))


def velocity_lowpass(raw, period: float, cutoff_hz: float | None):
    """The controller's velocity low-pass (`ControllerConfig.cutoff_hz`; None: off, raw as it
    is) run over raw velocities (N, ...), one per cycle, from rest (its state 0 before the
    first, as `init_state` starts it). Fed the backward differences of a reference, it gives
    the reference velocity with the same lag as z_dot_hat: the damping then sees only real
    deviations, not the filter's lag. Traceable (`lax.scan`)."""
    raw = jnp.asarray(raw)
    if cutoff_hz is None:
        return raw
    alpha = lowpass_alpha(cutoff_hz, period)

    def step(v, x):
        v = v + alpha * (x - v)
        return v, v

    return jax.lax.scan(step, jnp.zeros_like(raw[0]), raw)[1]


def velocity_lag(config: ControllerConfig, period: float) -> float:
    """Low-frequency lag (s) of z_dot_hat behind the true rate: half a period of the backward
    difference, plus the low-pass's (1 - alpha) / alpha periods."""
    lag = 0.5 * period
    if config.cutoff_hz is not None:
        alpha = lowpass_alpha(config.cutoff_hz, period)
        lag += (1.0 - alpha) / alpha * period
    return lag


def rate_compensated_damping(kv, kp, mass, delay, lag: float, hold: float, friction=0.0):
    """Diagonal damping K_v' for a rate estimate late by delay + lag + hold (s).

    A damping force on a rate late by s acts like -K_v s z_ddot: the mass it sees is
    M - K_v s (less the predicted spring's K delay (delay / 2 + lag)), so a later rate gives a
    better damped, slower step; friction compensated at that rate adds B s, B = `friction` the
    task-space slope diag(J^-T F' J^-1) of the compensated friction. K_v' keeps K_v^2 / M_eff
    (the damping ratio squared times 4 K) what it is at delay 0: K_v'^2 + c (delay + lag +
    hold) K_v' - c (M + B (delay + lag + hold) - K delay (delay / 2 + lag)) = 0,
    c = K_v^2 / (M - (K_v - B) (lag + hold)); K_v' = K_v at delay 0.
    kv, kp, mass, friction (4, B) or broadcastable; delay (B,) or a scalar.
    """
    floor = 0.1 * mass  # the expansion is meaningless past it; keeps the root real
    c = kv * kv / jnp.maximum(mass - (kv - friction) * (lag + hold), floor)
    b = c * (delay + lag + hold)
    q = jnp.maximum(mass + friction * (delay + lag + hold) - kp * delay * (0.5 * delay + lag),
                    floor)
    # the root is K_v at delay 0 up to rounding; the law there is today's to the bit
    return jnp.where(delay == 0, kv, 2.0 * c * q / (b + jnp.sqrt(b * b + 4.0 * c * q)))


class ControlOutput(NamedTuple):
    tau: Array  # (4, B) requested arm torques N m (before saturation and quantisation)
    fk_residual: Array  # (B,) m
    fk_ok: Array  # (B,) bool


def control_update(params: RobotParams, ar: soa_model.Arms, law: str, kp, zeta, mass_home,
                   config: ControllerConfig, state: ControllerState, theta, reference,
                   period: float, compensated_delay=0.0, reference_velocity=None,
                   feedforward=None):
    """One control cycle: FK of the measured theta (4, B), velocity estimate, control law
    (at the estimate or the predicted pose, as `config.structure` says).

    `params` is the controller's own model (it may differ from the plant's); `law` one of
    DAMPING_LAWS; kp and zeta (4, B) or (4, 1) (a schedule passes each cycle's values);
    mass_home (4, 1) (see `home_masses`); reference (4, B) pose; period in s;
    compensated_delay tau_c (s), (B,) or a scalar, used by the predicting structures.
    Tracking (docs/model.md#tracking): reference_velocity (4, B) z_dot_ref, so the damping acts
    on z_dot_ref - z_dot_hat (None: 0, a held reference; with config.cutoff_hz, give z_dot_ref
    the same low-pass, `velocity_lowpass`, or the damping fights the filter's lag); feedforward (4, B) a task-space
    force (e.g. `plan.feedforward_forces`) that replaces the compensation h_hat + g_hat (None:
    the model's h_hat + g_hat). With both None this is the law above exactly.
    Returns (new ControllerState, ControlOutput).
    """
    cos_t, sin_t = soa_model.cos_sin(params, theta)
    pose, residual = soa_model.fk_newton(params, ar, cos_t, sin_t, tuple(state.pose),
                                       config.fk_iterations)
    pose = soa_model.stack_rows(pose)
    if config.velocity == "difference":
        vel = (pose - state.pose) / period
        kin = None
    else:
        theta_dot = (theta - state.theta) / period
        kin = soa_model.kinematics(params, ar, pose)
        rows = [kin.rod[0], kin.rod[1], kin.rod[2], kin.ja_phi]  # J_a z_dot = J_b theta_dot
        vel, _ = solve4_entries([[rows[k][i] for k in range(4)] for i in range(4)],
                                [kin.jb[i] * theta_dot[i] for i in range(4)])
        vel = soa_model.stack_rows(vel)
    if config.cutoff_hz is not None:
        alpha = lowpass_alpha(config.cutoff_hz, period)
        vel = state.velocity + alpha * (vel - state.velocity)

    predict = config.structure != "estimate"
    at = pose + compensated_delay * vel if predict else pose
    whole = config.structure in ("predicted", "predicted_rate")
    rated = config.structure == "predicted_rate"
    tm = soa_model.terms(params, ar, at if whole else pose, vel)
    kin = tm.kin
    gravity = (soa_model.gravity(params, soa_model.kinematics(params, ar, at))
               if predict and not whole else tm.gravity)
    err = reference - (at if whole else pose)
    err = err.at[3].set(wrap(err[3]))
    rate = -vel if reference_velocity is None else reference_velocity - vel  # z_dot_ref - z_dot_hat
    diag = soa_model.stack_rows([tm.mass[(k, k)] for k in range(4)])
    if rated:  # the diagonal damping re-solved for the late rate (`rate_compensated_damping`)
        fric = 0.0
        if config.friction_compensation:  # diag(J^-T F' J^-1)
            slope = soa_model.friction_slope(params, tm.theta_dot)
            fric = soa_model.stack_rows([sum(tm.inv_jac[k][i] ** 2 * slope[i] for i in range(4))
                                         for k in range(4)])
        late = lambda kv: rate_compensated_damping(  # noqa: E731
            kv, kp, diag, compensated_delay, velocity_lag(config, period), 0.5 * period, fric)
    if law == "modal":
        kv = modal_damping_entries(tm.mass, [kp[k] for k in range(4)], zeta[0])
        if rated:  # each row and column scaled by the square root of its diagonal's ratio
            kd = soa_model.stack_rows([kv[k][k] for k in range(4)])
            r = jnp.sqrt(late(kd) / kd)
            kv = [[kv[i][j] * r[i] * r[j] for j in range(4)] for i in range(4)]
        damp = [kv[i][0] * rate[0] + kv[i][1] * rate[1] + kv[i][2] * rate[2] + kv[i][3] * rate[3]
                for i in range(4)]
    else:
        kv = damping_gains(law, kp, zeta, mass_home, diag)
        damp = (late(kv) if rated else kv) * rate
    comp = ([tm.coriolis[k] + gravity[k] for k in range(4)] if feedforward is None
            else [feedforward[k] for k in range(4)])
    force = [comp[k] + damp[k] + kp[k] * err[k] for k in range(4)]
    tau = soa_model.joint_torques(kin, force)
    if config.friction_compensation:  # the model's friction at the estimated joint rates
        tau = [t + f for t, f in zip(tau, soa_model.friction(params, tm.theta_dot))]
    tau = soa_model.stack_rows(tau)
    ok = (residual < config.fk_tolerance) & jnp.all(jnp.isfinite(tau), axis=0)
    return ControllerState(pose, vel, theta, state.command_residual), ControlOutput(tau, residual, ok)


def torque_request(drive, config: ControllerConfig, state: ControllerState, tau, rounded,
                   straight_through: bool = False):
    """What the runner asks the drive for, given the law's torque tau (4, B) N m: tau itself,
    or with `error_feedback` and `rounded` (the commands are rounded to per-mille steps; a
    bool or per column, see `sampled.where_rounded`) tau plus the residual of the last
    request, which then becomes what rounding this one leaves (within half a step, whatever
    the saturation); where a column is not rounded its residual stays 0. The drive's rounding
    of the request is `sampled.torque_command`'s. Returns (state, request)."""
    if rounded is False or config.torque_rounding != "error_feedback":
        return state, tau
    request = tau + state.command_residual
    step = sampled.arm_nm_per_permille(drive.rated_torque, drive.belt_ratio)
    left = request - step * sampled.quantiser(straight_through)(request / step)
    return state._replace(command_residual=sampled.where_rounded(rounded, left, 0.0)), request
