"""Model side of parameter identification: pure functions of frozen pytrees, no file I/O.

The inverse dynamics of docs/model.md#dynamics solved for the arm torques,

    tau = J^T (M(z) z_ddot + h(z, z_dot) + g(z)) + f(theta_dot),   J^T = J_b J_a^-T,

is linear in every mass, inertia and friction coefficient (for a fixed friction rate), which
is what makes them identifiable from logged motion and torque. The parameters that an
identification may fit are named once, in `PARAMETERS`; `with_values` writes a vector of
them into a RobotParams, so the same differentiable structure-of-arrays model that `simulate` runs give the
residual and its Jacobian. `design.identify` runs the fit and writes the result.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import soa_model
from .integrate import plant_step
from .types import Array, RobotParams


class Parameter(NamedTuple):
    """One scalar an identification can fit: RobotParams.<section>.<key>[index]."""

    name: str  # as printed and in the report, e.g. "friction.coulomb[2]"
    section: str
    key: str
    index: int | None  # None for a scalar field
    kind: str  # "positive" (masses, inertias) or "non_negative" (friction coefficients)
    scale: float  # typical magnitude (SI): relative standard errors are taken against
    # max(|prior|, scale)

    @property
    def lower(self) -> float:
        """The smallest physical value a fit may give: 0 for a non-negative parameter, a
        millionth of the typical magnitude for a positive one (a mass or inertia of 0 would
        make the mass matrix singular)."""
        return 1e-6 * self.scale if self.kind == "positive" else 0.0


def _fields():
    out = [
        Parameter("inertia.effector_mass", "inertia", "effector_mass", None, "positive", 0.1),
        Parameter("inertia.subplatform_mass[0]", "inertia", "subplatform_mass", 0, "positive", 0.05),
        Parameter("inertia.subplatform_mass[1]", "inertia", "subplatform_mass", 1, "positive", 0.05),
        Parameter("inertia.effector_inertia", "inertia", "effector_inertia", None, "positive", 1e-4),
        Parameter("inertia.proximal_mass", "inertia", "proximal_mass", None, "positive", 0.16),
        Parameter("inertia.proximal_inertia", "inertia", "proximal_inertia", None, "positive",
                  3.5e-3),
        Parameter("inertia.distal_mass", "inertia", "distal_mass", None, "positive", 0.126),
    ]
    out += [Parameter(f"friction.coulomb[{i}]", "friction", "coulomb", i, "non_negative", 0.05)
            for i in range(4)]
    out += [Parameter(f"friction.viscous[{i}]", "friction", "viscous", i, "non_negative", 0.02)
            for i in range(4)]
    return tuple(out)


#: Every parameter `design.identify` may fit, in report order.
PARAMETERS: tuple[Parameter, ...] = _fields()
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)


def parameter(name: str) -> Parameter:
    for p in PARAMETERS:
        if p.name == name:
            return p
    raise ValueError(f"unknown parameter {name!r}; expected one of {list(PARAMETER_NAMES)}")


def values_of(params: RobotParams, names) -> np.ndarray:
    """The current values (n,) of the named parameters."""
    out = []
    for name in names:
        p = parameter(name)
        leaf = np.asarray(getattr(getattr(params, p.section), p.key), dtype=np.float64)
        out.append(float(leaf if p.index is None else leaf[p.index]))
    return np.asarray(out)


def with_values(params: RobotParams, names, values) -> RobotParams:
    """`params` with the named parameters set to `values` (n,); traceable in `values`."""
    sections = {s: getattr(params, s)._asdict() for s in ("inertia", "friction")}
    for j, name in enumerate(names):
        p = parameter(name)
        leaf = jnp.asarray(sections[p.section][p.key])
        if p.index is None:
            leaf = values[j] + 0.0 * leaf
        else:
            leaf = leaf.astype(jnp.result_type(leaf, values)).at[p.index].set(values[j])
        sections[p.section][p.key] = leaf
    return params._replace(inertia=type(params.inertia)(**sections["inertia"]),
                           friction=type(params.friction)(**sections["friction"]))


# ---------------------------------------------------------------- inverse dynamics

def arm_torques(params: RobotParams, pose, pose_dot, pose_ddot, friction: bool = True):
    """Arm torques (N, 4) N m that produce pose_ddot at (pose, pose_dot), each (N, 4), with no
    external wrench: J_b J_a^-T (M z_ddot + h + g) + friction(theta_dot). The inverse of
    `dynamics.forward_dynamics`."""
    ar = soa_model.arms(params)
    z = tuple(pose[:, k] for k in range(4))
    zd = tuple(pose_dot[:, k] for k in range(4))
    tm = soa_model.terms(params, ar, z, zd)
    m = tm.mass
    full = lambda i, j: m[(min(i, j), max(i, j))]  # noqa: E731
    force = [sum(full(k, j) * pose_ddot[:, j] for j in range(4)) + tm.coriolis[k]
             + tm.gravity[k] for k in range(4)]
    tau = list(soa_model.joint_torques(tm.kin, force))
    if friction:
        fr = soa_model.friction(params, tm.theta_dot)
        tau = [t + f for t, f in zip(tau, fr)]
    return jnp.stack(tau, axis=-1)


#: Per-arm proximal and distal masses (`per_arm_mass_torques`): candidates of an
#: identification that the parameter file cannot hold (it has one mass of each), so they are
#: reported, and their mean is what `with_values` writes into the scalar field.
PER_ARM_MASSES: tuple[Parameter, ...] = tuple(
    Parameter(f"inertia.{key}.arm[{i}]", "inertia", key, None, "positive", scale)
    for key, scale in (("proximal_mass", 0.16), ("distal_mass", 0.126)) for i in range(4))


def _arm_points(params: RobotParams, ar, z):
    """Per arm (theta_i, distal centre (B_i + C_i) / 2 as a 3-tuple) of a batch z (4 x (B,))."""
    kin = soa_model.kinematics(params, ar, z)
    lp = params.geometry.proximal_length
    theta = [2.0 * jnp.arctan(t) for t in kin.tan_half]
    centre = [tuple(ar.base[i][k] + lp * kin.radial[k][i] + 0.5 * kin.rod[k][i]
                    for k in range(3)) for i in soa_model.ARMS]
    return theta, centre, kin


def per_arm_mass_torques(params: RobotParams, pose, pose_dot, pose_ddot):
    """Arm torques (N, 4, 8) N m per kg of each arm's proximal link (columns 0-3: its mass at
    (a_i + B_i) / 2 and its share m_p l_p^2 / 4 of the arm's inertia about the motor axis) and
    distal rod (columns 4-7: a point mass at (B_i + C_i) / 2), at the samples (N, 4) of pose
    and its derivatives: the bodies of docs/model.md#dynamics one at a time, by automatic
    differentiation of their positions. A proximal link loads its own arm only
    (tau_i = m (l_p^2 / 4 theta_i'' + g / 2 dB_z/dtheta_i)); a rod gives J^T of
    J_c^T (c'' + g e_z). Their sums over the arms are the columns of `proximal_mass` and
    `distal_mass` (checked by the tests)."""
    ar = soa_model.arms(params)
    z = tuple(pose[:, k] for k in range(4))
    zd = tuple(pose_dot[:, k] for k in range(4))
    zdd = tuple(pose_ddot[:, k] for k in range(4))
    grav = params.inertia.gravity
    lp = params.geometry.proximal_length

    def points(zz):
        theta, centre, _ = _arm_points(params, ar, zz)
        return theta, centre

    def rate(zz):  # d/dt of the points along z_dot
        return jax.jvp(points, (zz,), (zd,))[1]

    _, acc_zdd = jax.jvp(points, (z,), (zdd,))
    acc = jax.tree_util.tree_map(lambda a, b: a + b, acc_zdd, jax.jvp(rate, (z,), (zd,))[1])
    theta_dd, centre_dd = acc
    _, centre_fn_vjp = jax.vjp(lambda zz: points(zz)[1], z)
    _, _, kin = _arm_points(params, ar, z)
    zero = jnp.zeros_like(pose[:, 0])
    cols = []
    for i in soa_model.ARMS:
        tau = [zero] * 4
        tau[i] = 0.25 * lp * lp * theta_dd[i] + 0.5 * grav * kin.d_elbow[2][i]
        cols.append(tau)
    for i in soa_model.ARMS:
        cot = [(zero, zero, zero)] * 4
        cot[i] = (centre_dd[i][0], centre_dd[i][1], centre_dd[i][2] + grav)
        (force,) = centre_fn_vjp(cot)  # J_c^T (c'' + g e_z), 4 x (B,)
        cols.append(list(soa_model.joint_torques(kin, list(force))))
    return jnp.stack([jnp.stack(c, axis=-1) for c in cols], axis=-1)


per_arm_mass_torques_jit = jax.jit(per_arm_mass_torques)


class MotionData(NamedTuple):
    """Samples for the inverse-dynamics residual, all (N, 4): pose, its first and second
    derivatives, and the arm torques (N m) that were applied."""

    pose: Array
    pose_dot: Array
    pose_ddot: Array
    tau: Array


def torque_residual(params: RobotParams, names, values, data: MotionData):
    """Measured minus predicted arm torque, flattened (4 N,) N m, for the named parameters
    set to `values` (n,)."""
    model = with_values(params, names, values)
    return (data.tau - arm_torques(model, data.pose, data.pose_dot, data.pose_ddot)).reshape(-1)


# ---------------------------------------------------------------- poses of a log

def _track(params, theta, start, iterations):
    ar = soa_model.arms(params)

    def step(guess, th):
        cos_t, sin_t = jnp.cos(th)[:, None], jnp.sin(th)[:, None]
        z, res = soa_model.fk_newton(params, ar, list(cos_t), list(sin_t),
                                   tuple(g[None] for g in guess), iterations)
        z = jnp.stack([zk[0] for zk in z])
        return z, (z, res[0])

    _, (poses, residuals) = jax.lax.scan(step, start, theta)
    return poses, residuals


_track_jit = jax.jit(_track, static_argnums=(3,))


def track_poses(params: RobotParams, theta, start, iterations: int = 6):
    """Forward kinematics along a log: theta (N, 4) rad, start (4,) a pose near the first
    sample (e.g. from `forward_kinematics_cold`). Each sample warm-starts from the one before.
    Returns (poses (N, 4), residual (N,) m)."""
    theta = jnp.asarray(theta)
    return _track_jit(params, theta, jnp.asarray(start, theta.dtype), iterations)


# ---------------------------------------------------------------- angles predicted over windows

def _window_angles(params, pose0, pose_dot0, tau, period):
    ar = soa_model.arms(params)
    z0 = tuple(pose0[:, k] for k in range(4))
    zd0 = tuple(pose_dot0[:, k] for k in range(4))
    zero = jnp.zeros_like(pose0[:, 0])

    def step(carry, tau_k):
        z, zd = carry
        theta = soa_model.joint_angles(soa_model.kinematics(params, ar, z))
        z, zd, _ = plant_step(params, ar, z, zd, tau_k.T, (zero, zero, zero, zero), period)
        return (z, zd), soa_model.stack_rows(theta).T

    _, theta = jax.lax.scan(step, (z0, zd0), jnp.swapaxes(tau, 0, 1))
    return jnp.swapaxes(theta, 0, 1)


_window_angles_jit = jax.jit(_window_angles, static_argnums=(4,))


def window_angles(params: RobotParams, pose0, pose_dot0, tau, period: float):
    """Arm angles (W, L, 4) rad the model predicts over W windows of L cycles: each starts at
    its own measured state pose0, pose_dot0 (W, 4) and is driven by the arm torques tau
    (W, L, 4) N m the drives applied, each held for one period (s). Row k of a window is the
    angle at the start of cycle k. A simulation error that restarts every window stays
    bounded even though the open loop is not stable, so it compares models on angles."""
    pose0 = jnp.asarray(pose0, jnp.float64)
    return _window_angles_jit(params, pose0, jnp.asarray(pose_dot0, pose0.dtype),
                              jnp.asarray(tau, pose0.dtype), float(period))
