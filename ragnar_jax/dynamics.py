"""Reduced Lagrangian dynamics in task coordinates (docs/model.md#dynamics).

    M(z) z_ddot + h(z, z_dot) + g(z) = J^-T tau + w_ext

Lean formulation (`soa_model.terms`, the one `simulate` runs): every body is a point or an axis inertia whose
velocity is linear in z_dot, v_k = A_k(z) z_dot. Then M = sum m_k A_k^T A_k, and the
Coriolis/centrifugal term is h = sum m_k A_k^T (dA_k/dt z_dot), where dA_k/dt z_dot is the
body's acceleration at z_ddot = 0, written in closed form from the loop constraint. No
autodiff passes and no matrix inverse except one 4x4 Cholesky solve.

The autodiff formulation (`dynamics_terms_autodiff`) builds T and V from the body positions
and differentiates them; it is the independent cross-check.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import soa_model
from .batching import as_batch, flat_batch, per_configuration, soa
from .kinematics import elbows_core, ik_core, rotate_x
from .types import RobotParams


def _lean(params, pose, pose_dot):
    ar = soa_model.arms(params)
    tm = soa_model.terms(params, ar, soa(pose), soa(pose_dot))
    return soa_model.mass_matrix(tm.mass), jnp.stack(tm.coriolis, -1), jnp.stack(tm.gravity, -1)


# ---------------------------------------------------------------- autodiff cross-check

def _body_positions(params: RobotParams, pose):
    """Positions of every body centre and the arm angles: (theta (4,), points (11, 3))."""
    geom = params.geometry
    theta, cos_t, sin_t, _, c = ik_core(geom, pose)
    b, _ = elbows_core(geom, cos_t, sin_t)
    hr, _ = rotate_x(pose[3], geom.crank)
    tool, _ = rotate_x(pose[3], geom.tool)
    p = pose[:3]
    points = jnp.concatenate([(geom.base + b) / 2, (b + c) / 2,
                              jnp.stack([p + hr[0], p + hr[2], p + tool])], axis=0)
    return theta, points


def _point_masses(params: RobotParams):
    inr = params.inertia
    return jnp.concatenate([jnp.full(4, inr.proximal_mass), jnp.full(4, inr.distal_mass),
                            inr.subplatform_mass, jnp.atleast_1d(inr.effector_mass)])


def energy_core(params: RobotParams, pose, pose_dot):
    """Kinetic and potential energy (J) of one configuration from body velocities."""
    (theta, points), (theta_dot, velocities) = jax.jvp(
        lambda z: _body_positions(params, z), (pose,), (pose_dot,))
    masses = _point_masses(params)
    inr = params.inertia
    kinetic = 0.5 * (jnp.sum(masses * jnp.sum(velocities ** 2, -1))
                     + inr.proximal_inertia * jnp.sum(theta_dot ** 2)
                     + inr.effector_inertia * pose_dot[3] ** 2)
    potential = inr.gravity * jnp.sum(masses * points[:, 2])
    return kinetic, potential


def autodiff_terms(params: RobotParams, pose, pose_dot):
    """(M, h, g) of one configuration by differentiating T and V (slow; for testing)."""
    kin = lambda z, zd: energy_core(params, z, zd)[0]  # noqa: E731
    pot = lambda z: energy_core(params, z, jnp.zeros(4))[1]  # noqa: E731
    mass = jax.hessian(kin, argnums=1)(pose, pose_dot)
    momentum = lambda z: jax.grad(kin, argnums=1)(z, pose_dot)  # noqa: E731
    dmom = jax.jacfwd(momentum)(pose)
    cor = dmom @ pose_dot - jax.grad(kin, argnums=0)(pose, pose_dot)
    return mass, cor, jax.grad(pot)(pose)


# ---------------------------------------------------------------- public API

_terms = jax.jit(flat_batch(_lean))


def dynamics_terms(params: RobotParams, pose, pose_dot):
    """(M (..., 4, 4), h (..., 4), g (..., 4)) in the reduced task coordinates."""
    return _terms(params, as_batch("pose", pose, 4), as_batch("pose_dot", pose_dot, 4))


@jax.jit
def _terms_ad(params, pose, pose_dot):
    return per_configuration(lambda p, z, zd: autodiff_terms(p, z, zd))(params, pose, pose_dot)


def dynamics_terms_autodiff(params: RobotParams, pose, pose_dot):
    """The same (M, h, g) by autodiff of the energies: the cross-check of `dynamics_terms`."""
    return _terms_ad(params, as_batch("pose", pose, 4), as_batch("pose_dot", pose_dot, 4))


def _accel_flat(params, pose, pose_dot, tau, wrench):
    acc, _ = soa_model.acceleration(params, soa_model.arms(params), soa(pose), soa(pose_dot),
                                  tau.T, soa(wrench))
    return jnp.stack(acc, -1)


_accel = jax.jit(flat_batch(_accel_flat))


def forward_dynamics(params: RobotParams, pose, pose_dot, tau, wrench=None):
    """pose_ddot (..., 4) from pose, pose_dot, arm torques tau (..., 4) N m, wrench (..., 4)."""
    wrench = jnp.zeros(4) if wrench is None else as_batch("wrench", wrench, 4)
    return _accel(params, as_batch("pose", pose, 4), as_batch("pose_dot", pose_dot, 4),
                  as_batch("tau", tau, 4), wrench)


@jax.jit
def _energy(params, pose, pose_dot):
    return per_configuration(lambda p, z, zd: energy_core(p, z, zd))(params, pose, pose_dot)


def energy(params: RobotParams, pose, pose_dot):
    """(T, V) in J, each (...,); V is zero at z = 0 for every body."""
    return _energy(params, as_batch("pose", pose, 4), as_batch("pose_dot", pose_dot, 4))
