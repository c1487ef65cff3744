"""3T1R kinematics (docs/model.md#kinematics): closed-form IK, Jacobians, robust forward kinematics.

Pose `[x, y, z, phi]` (m, rad), joint angles `theta` (4,) rad. The functions named for the
job (`inverse_kinematics`, `task_jacobian`, ...) take any leading batch shape `(...)`; the
`*_core` and `ik_full` stages act on one configuration and are what `dynamics` and
`workspace` build on. The closed-form IK itself is `soa_model.arm_ik`, shared with the
structure-of-arrays model.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import soa_model
from .batching import as_batch, per_configuration
from .unrolled4x4 import inv4
from .types import Array, Geometry, RobotParams


class IKResult(NamedTuple):
    theta: Array  # (..., 4) rad, finite even where unreachable
    discriminant: Array  # (..., 4) m^4, D_i = I^2 + J^2 - K^2; < 0: arm i cannot reach
    reachable: Array  # (...,) bool, every D_i >= 0 and the pose is finite
    margin: Array  # (..., 4) m, how far l_d is inside the arm's reach interval (< 0: outside)


class FKResult(NamedTuple):
    pose: Array  # (..., 4)
    residual: Array  # (...,) m, max_i | |C_i - B_i| - l_d |
    converged: Array  # (...,) bool


# ---------------------------------------------------------------- per-configuration cores

def arm_axes(geom: Geometry):
    """Columns 1 and 2 of Rz(alpha_i) Ry(beta_i): (u1, u2), each (4, 3).

    B_i = a_i + l_p (cos(theta) u1 + sin(theta) u2); the motor axis is u1 x u2.
    """
    ca, sa = jnp.cos(geom.alpha), jnp.sin(geom.alpha)
    cb, sb = jnp.cos(geom.beta), jnp.sin(geom.beta)
    u1 = jnp.stack([ca * cb, sa * cb, -sb], axis=-1)
    u2 = jnp.stack([-sa, ca, jnp.zeros_like(ca)], axis=-1)
    return u1, u2


def rotate_x(phi, v):
    """Rx(phi) v and its first derivative d/dphi, for v (..., 3); returns (rv, drv)."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    c = jnp.asarray(c)[..., None] if jnp.ndim(v) > 1 else c
    s = jnp.asarray(s)[..., None] if jnp.ndim(v) > 1 else s
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    ry = c * y - s * z
    rz = s * y + c * z
    rv = jnp.stack([x, ry, rz], axis=-1)
    drv = jnp.stack([jnp.zeros_like(ry), -rz, ry], axis=-1)
    return rv, drv


def _attachments(geom: Geometry, pose):
    """C_i (4, 3), the crank Rx(phi) h_i and dC_i/dphi = Rx'(phi) h_i, each (4, 3)."""
    hr, hd = rotate_x(pose[3], geom.crank)
    c = pose[:3] + hr + geom.attach
    return c, hr, hd


def _ik_arms(geom: Geometry, pose):
    """`soa_model.arm_ik` for the four arms at one pose: (tan(theta/2), cos, sin, D, (I, J, K)),
    each (4,), and C (4, 3)."""
    u1, u2 = arm_axes(geom)
    c, _, _ = _attachments(geom, pose)
    d = c - geom.base
    cols = lambda m: (m[:, 0], m[:, 1], m[:, 2])  # noqa: E731
    tiny = jnp.finfo(jnp.result_type(d)).tiny
    return soa_model.arm_ik(cols(d), cols(u1), cols(u2), geom.proximal_length,
                          geom.distal_length, geom.branch, tiny), c


def ik_core(geom: Geometry, pose):
    """One pose (4,) -> (theta (4,), cos, sin, discriminant (4,), C (4, 3))."""
    (t, cos_t, sin_t, disc, _), c = _ik_arms(geom, pose)
    return 2.0 * jnp.arctan(t), cos_t, sin_t, disc, c


def elbows_core(geom: Geometry, cos_t, sin_t):
    """Elbow points B_i (4, 3) and dB_i/dtheta_i (4, 3) from cos/sin of theta (4,)."""
    u1, u2 = arm_axes(geom)
    lp = geom.proximal_length
    radial = cos_t[:, None] * u1 + sin_t[:, None] * u2
    tangent = -sin_t[:, None] * u1 + cos_t[:, None] * u2
    return geom.base + lp * radial, lp * tangent


def jacobian_blocks(geom: Geometry, pose, cos_t, sin_t):
    """J_a (4, 4) and diag of J_b (4,), with rods u = C - B (4, 3), dB/dtheta, dC/dphi."""
    c, _, hd = _attachments(geom, pose)
    b, db = elbows_core(geom, cos_t, sin_t)
    u = c - b
    ja = jnp.concatenate([u, jnp.sum(u * hd, axis=-1, keepdims=True)], axis=-1)
    jb = jnp.sum(u * db, axis=-1)
    return ja, jb, u, db, hd


def _reach_margin(geom: Geometry, i_, j_, k_, c):
    """Signed distance (m) of l_d inside [min, max] of |C - B| over the arm's circle."""
    lp, ld = geom.proximal_length, geom.distal_length
    d2 = k_ - lp * lp + ld * ld  # |C - a|^2
    rho = jnp.sqrt(i_ * i_ + j_ * j_)  # 2 l_p * (distance of C's projection from the axis)
    near = jnp.sqrt(jnp.maximum(d2 + lp * lp - rho, 0.0))
    far = jnp.sqrt(jnp.maximum(d2 + lp * lp + rho, 0.0))
    return jnp.minimum(ld - near, far - ld)


def ik_full(geom: Geometry, pose) -> IKResult:
    """IK of one pose (4,) with the reach checks: an IKResult of (4,) arrays."""
    (t, _, _, disc, (i_, j_, k_)), c = _ik_arms(geom, pose)
    finite = jnp.all(jnp.isfinite(pose))
    theta = jnp.where(finite, 2.0 * jnp.arctan(t), 0.0)
    disc = jnp.where(finite, disc, -jnp.inf)
    return IKResult(theta, disc, finite & jnp.all(disc >= 0), _reach_margin(geom, i_, j_, k_, c))


def constraint_core(geom: Geometry, theta, pose):
    """g_i = |C_i - B_i|^2 - l_d^2 (4,) m^2 for one configuration."""
    c, _, _ = _attachments(geom, pose)
    b, _ = elbows_core(geom, jnp.cos(theta), jnp.sin(theta))
    u = c - b
    return jnp.sum(u * u, axis=-1) - geom.distal_length ** 2


def fk_core(params: RobotParams, theta, guess, iterations: int):
    """Damped Newton z <- z - s (2 J_a)^-1 g with a static iteration count (docs/model.md#kinematics),
    for one configuration: theta (4,), guess (4,) -> (pose (4,), residual m). The iteration is
    `soa_model.fk_newton`, the one the controller runs."""
    z, residual = soa_model.fk_newton(params, soa_model.arms(params), jnp.cos(theta),
                                    jnp.sin(theta), tuple(guess[k] for k in range(4)), iterations)
    return jnp.stack(z), residual


# ---------------------------------------------------------------- public API

@jax.jit
def _ik(params: RobotParams, pose):
    return per_configuration(lambda p, z: ik_full(p.geometry, z))(params, pose)


def inverse_kinematics(params: RobotParams, pose) -> IKResult:
    """Closed-form IK. pose (..., 4) -> IKResult with theta (..., 4) rad, finite everywhere."""
    return _ik(params, as_batch("pose", pose, 4))


def explain_unreachable(params: RobotParams, pose) -> str | None:
    """A sentence naming the arm(s) that cannot reach one pose (4,) and by how much, or None."""
    res = inverse_kinematics(params, np.asarray(pose, dtype=np.float64).reshape(4))
    if bool(res.reachable):
        return None
    margin = np.asarray(res.margin)
    parts = [f"arm {i + 1} misses by {-1e3 * m:.2f} mm" for i, m in enumerate(margin) if m < 0]
    return (f"pose {np.asarray(pose).tolist()} is unreachable: " + ", ".join(parts)
            + "; choose a pose inside the workspace (see ragnar_jax.workspace)")


def check_reachable(params: RobotParams, pose) -> None:
    """Raise ValueError naming the arm and the shortfall if a pose (4,) is unreachable."""
    msg = explain_unreachable(params, as_batch("pose", pose, 4))
    if msg is not None:
        raise ValueError(msg)


@jax.jit
def _residual(params, theta, pose):
    return per_configuration(lambda p, q, z: constraint_core(p.geometry, q, z))(params, theta, pose)


def constraint_residual(params: RobotParams, theta, pose):
    """Loop constraints g_i = |C_i - B_i|^2 - l_d^2 (..., 4) m^2."""
    return _residual(params, as_batch("theta", theta, 4), as_batch("pose", pose, 4))


def _passive_core(geom: Geometry, theta, pose):
    cos_t, sin_t = jnp.cos(theta), jnp.sin(theta)
    u1, u2 = arm_axes(geom)
    radial = cos_t[:, None] * u1 + sin_t[:, None] * u2
    tangent = -sin_t[:, None] * u1 + cos_t[:, None] * u2
    axis = jnp.cross(u1, u2)
    c, _, _ = _attachments(geom, pose)
    b, _ = elbows_core(geom, cos_t, sin_t)
    w = (c - b) / geom.distal_length
    in_plane = jnp.arctan2(jnp.sum(w * tangent, -1), jnp.sum(w * radial, -1))
    out_of_plane = jnp.arcsin(jnp.clip(jnp.sum(w * axis, -1), -1.0, 1.0))
    return jnp.stack([in_plane, out_of_plane], axis=-1)


@jax.jit
def _passive(params, theta, pose):
    return per_configuration(lambda p, q, z: _passive_core(p.geometry, q, z))(params, theta, pose)


def passive_angles(params: RobotParams, theta, pose):
    """Elbow angles of each distal rod against its arm, (..., 4, 2) rad.

    [..., 0]: in the arm's plane of motion, from the arm's direction (0: rod continues the
    arm, a serial singularity); [..., 1]: out of that plane, along the motor axis.
    """
    return _passive(params, as_batch("theta", theta, 4), as_batch("pose", pose, 4))


def _points_core(geom: Geometry, theta, pose):
    c, hr, _ = _attachments(geom, pose)
    b, _ = elbows_core(geom, jnp.cos(theta), jnp.sin(theta))
    return b, c, pose[:3] + hr


@jax.jit
def _points(params, theta, pose):
    return per_configuration(lambda p, q, z: _points_core(p.geometry, q, z))(params, theta, pose)


def link_points(params: RobotParams, theta, pose):
    """Elbows B (..., 4, 3), distal attachments C (..., 4, 3), sub-platform centres (..., 4, 3)."""
    return _points(params, as_batch("theta", theta, 4), as_batch("pose", pose, 4))


def _jacobian_core(geom: Geometry, pose):
    _, cos_t, sin_t, _, _ = ik_core(geom, pose)
    ja, jb, _, _, _ = jacobian_blocks(geom, pose, cos_t, sin_t)
    ja_inv, _ = inv4(ja)
    return ja_inv * jb[None, :], ja, jnp.diag(jb)


@jax.jit
def _jacobian(params, pose):
    return per_configuration(lambda p, z: _jacobian_core(p.geometry, z))(params, pose)


def task_jacobian(params: RobotParams, pose):
    """(J, J_a, J_b), each (..., 4, 4): pose_dot = J theta_dot, J = J_a^-1 J_b, J_b diagonal."""
    return _jacobian(params, as_batch("pose", pose, 4))


def singularity_from_blocks(geom: Geometry, ja, jb):
    """(serial, parallel) from J_a (4, 4) and diag J_b (4,) at one pose: the measures'
    definition, shared by `singularity_measures` and the HIL cycle (which has the blocks)."""
    serial = jnp.min(jnp.abs(jb)) / (geom.proximal_length * geom.distal_length)
    cols = ja / jnp.sqrt(jnp.sum(ja * ja, axis=0, keepdims=True))
    sv = jnp.linalg.svd(cols, compute_uv=False)
    return serial, sv[-1] / sv[0]


def singularity_core(geom: Geometry, pose):
    _, cos_t, sin_t, _, _ = ik_core(geom, pose)
    ja, jb, _, _, _ = jacobian_blocks(geom, pose, cos_t, sin_t)
    return singularity_from_blocks(geom, ja, jb)


@jax.jit
def _singularity(params, pose):
    return per_configuration(lambda p, z: singularity_core(p.geometry, z))(params, pose)


def singularity_measures(params: RobotParams, pose):
    """(serial, parallel), each (...,) in [0, 1]; 0 at a singularity.

    serial: min_i |J_b,ii| / (l_p l_d), the sine of the smallest arm-rod angle.
    parallel: inverse condition number of J_a with unit-norm columns.
    """
    return _singularity(params, as_batch("pose", pose, 4))


FK_ITERATIONS = 10


def _fk_full(params, theta, guess, iterations, tol):
    z, residual = fk_core(params, theta, guess, iterations)
    return FKResult(z, residual, residual < tol)


def forward_kinematics(params: RobotParams, theta, guess, iterations: int = FK_ITERATIONS,
                       tol: float = 1e-9) -> FKResult:
    """Warm-started FK: theta (..., 4), guess (..., 4) -> FKResult; static iteration count.

    `converged` means every rod length is within `tol` m of l_d.
    """
    theta = as_batch("theta", theta, 4)
    guess = as_batch("guess", guess, 4)
    return _fk_batched(params, theta, guess, iterations, tol)


def _fk_batched_impl(params, theta, guess, iterations, tol):
    return per_configuration(lambda p, q, z: _fk_full(p, q, z, iterations, tol))(params, theta, guess)


_fk_batched = jax.jit(_fk_batched_impl, static_argnums=(3,))


def cold_start_seeds(params: RobotParams, per_axis: int = 3):
    """A grid of seeds inside the workspace box: (per_axis**3 * 3, 4), phi at -1/2, 0, +1/2 range."""
    lo = np.asarray(params.workspace.lower)
    hi = np.asarray(params.workspace.upper)
    axes = [np.linspace(lo[k], hi[k], per_axis) for k in range(3)]
    phis = np.array([lo[3] / 2, 0.0, hi[3] / 2])
    grid = np.stack(np.meshgrid(*axes, phis, indexing="ij"), axis=-1).reshape(-1, 4)
    return grid


class ColdStart(NamedTuple):
    """What the cold start found for one theta: the chosen pose and whether it is unique."""

    pose: Array  # (..., 4) the chosen solution: inside the workspace box when one is
    residual: Array  # (...,) m
    converged: Array  # (...,) bool, an exact solution whose IK gives theta back
    in_box: Array  # (...,) bool, the chosen pose lies inside params.workspace
    ambiguous: Array  # (...,) bool, another distinct exact solution lies inside the box too
    alternative: Array  # (..., 4) that other in-box solution (the chosen pose where there is none)


COLD_START_DISTINCT = 1e-6  # m or rad: two exact FK solutions further apart are different poses


def _fk_cold_core(params, theta, seeds, iterations, tol):
    geom, ws = params.geometry, params.workspace
    z, residual = jax.vmap(lambda s: fk_core(params, theta, s, iterations))(seeds)
    back = jax.vmap(lambda zz: ik_full(geom, zz))(z)
    dtheta = jnp.arctan2(jnp.sin(back.theta - theta), jnp.cos(back.theta - theta))
    mismatch = jnp.max(jnp.abs(dtheta), axis=-1)
    valid = (residual < tol) & back.reachable & (mismatch < 1e-6) & (z[:, 2] < 0)
    in_box = jnp.all((z >= ws.lower) & (z <= ws.upper), axis=-1)
    # An exact solution inside the box beats one outside it; among equals the smaller error wins.
    score = jnp.where(valid, residual + mismatch + jnp.where(in_box, 0.0, 1.0), jnp.inf)
    best = jnp.argmin(score)
    apart = jnp.max(jnp.abs(z - z[best]), axis=-1) > COLD_START_DISTINCT
    rival = valid & in_box & apart
    other = jnp.argmin(jnp.where(rival, score, jnp.inf))
    ambiguous = jnp.any(rival) & in_box[best] & valid[best]
    return ColdStart(z[best], residual[best], valid[best], in_box[best] & valid[best], ambiguous,
                     jnp.where(ambiguous, z[other], z[best]))


@jax.jit
def _fk_cold(params, theta, seeds):
    return per_configuration(lambda p, q: _fk_cold_core(p, q, seeds, 40, 1e-9))(params, theta)


def cold_start(params: RobotParams, theta, seeds=None) -> ColdStart:
    """FK without a guess (power on): Newton from many seeds in the workspace box; of the exact
    solutions (converged, below the base, IK gives theta back) one inside the box is preferred,
    and ``ambiguous`` says that a second, distinct one lies inside the box as well.
    theta (..., 4) -> ColdStart."""
    theta = as_batch("theta", theta, 4)
    seeds = cold_start_seeds(params) if seeds is None else as_batch("seeds", seeds, 4)
    return _fk_cold(params, theta, jnp.asarray(seeds))


def forward_kinematics_cold(params: RobotParams, theta, seeds=None) -> FKResult:
    """The pose ``cold_start`` chooses, as an FKResult: theta (..., 4) -> FKResult."""
    found = cold_start(params, theta, seeds)
    return FKResult(found.pose, found.residual, found.converged)
