"""Model feedforward along a reference (docs/model.md#tracking):

    tau_ff = J^T (M_z(z_d) z_ddot_d + h(z_d, z_dot_d) + g(z_d)),

the arm torques under which the plant (no friction, no external wrench) follows the reference
exactly: the inverse dynamics of `soa_model.terms`. J^T = J_b J_a^-T, applied by one unrolled
4x4 solve as the controller does. Add `- J^T w` for a known external wrench w (e.g. `contact`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import soa_model
from .batching import as_batch, flat_batch, soa
from .types import RobotParams


def feedforward_soa(params: RobotParams, ar: soa_model.Arms, z, zd, zdd, wrench=None):
    """Structure-of-arrays feedforward: z, zd, zdd (and an optional wrench) as 4 entries (B,)
    -> 4 arm torques (B,), N m."""
    tm = soa_model.terms(params, ar, z, zd)
    m = tm.mass
    sym = lambda a, b: m[(min(a, b), max(a, b))]  # noqa: E731
    force = [sum(sym(k, j) * zdd[j] for j in range(4)) + tm.coriolis[k] + tm.gravity[k]
             - (0.0 if wrench is None else wrench[k]) for k in range(4)]
    return soa_model.joint_torques(tm.kin, force)


def _flat(params, pose, pose_dot, pose_ddot, wrench):
    tau = feedforward_soa(params, soa_model.arms(params), soa(pose), soa(pose_dot),
                          soa(pose_ddot), soa(wrench))
    return jnp.stack(tau, -1)


_feedforward = jax.jit(flat_batch(_flat))


def feedforward(params: RobotParams, z_d, z_dot_d, z_ddot_d, wrench=None):
    """Arm torques tau_ff (..., 4) N m for reference pose, velocity, acceleration (..., 4)
    (broadcast), against an optional external wrench (..., 4) the plant will feel."""
    wrench = jnp.zeros(4) if wrench is None else as_batch("wrench", wrench, 4)
    return _feedforward(params, as_batch("z_d", z_d, 4), as_batch("z_dot_d", z_dot_d, 4),
                        as_batch("z_ddot_d", z_ddot_d, 4), wrench)
