"""Fixed-step RK4 for the reduced dynamics."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import soa_model
from .batching import as_batch, flat_batch, is_traced, seed_tangents, soa
from .types import Array, RobotParams


class PlantState(NamedTuple):
    pose: Array  # (..., 4) m, rad
    pose_dot: Array  # (..., 4) m/s, rad/s


_TM = jax.tree_util.tree_map


def rk4(deriv, x, dt, unroll: bool = False):
    """One classical RK4 step of dx/dt = deriv(x) for a pytree x; deriv returns (dx, aux).

    Returns (x_next, aux of the four stages stacked on a leading axis). The four stages run
    as a `lax.scan` over one traced copy of `deriv`, which keeps compile time down; with
    `unroll` they are traced four times.
    """
    if unroll:
        axpy = lambda a, u, v: _TM(lambda p, q: p + a * q, u, v)  # noqa: E731
        k1, a1 = deriv(x)
        k2, a2 = deriv(axpy(0.5 * dt, x, k1))
        k3, a3 = deriv(axpy(0.5 * dt, x, k2))
        k4, a4 = deriv(axpy(dt, x, k3))
        step = _TM(lambda p, q, r, s: p + 2.0 * (q + r) + s, k1, k2, k3, k4)
        return axpy(dt / 6.0, x, step), _TM(lambda *a: jnp.stack(a), a1, a2, a3, a4)

    # stage i evaluates at x + c_i dt k_{i-1} and adds b_i dt k_i to the sum
    dtype = jax.tree_util.tree_leaves(x)[0].dtype
    coeffs = jnp.asarray(np.array([[0.0, 1.0], [0.5, 2.0], [0.5, 2.0], [1.0, 1.0]])
                         * np.array([1.0, 1.0 / 6.0]), dtype) * dt

    def stage(carry, cb):
        k_prev, acc = carry
        k, aux = deriv(_TM(lambda p, q: p + cb[0] * q, x, k_prev))
        return (k, _TM(lambda s, q: s + cb[1] * q, acc, k)), aux

    zero = seed_tangents(_TM(jnp.zeros_like, x), x)
    (_, acc), aux = jax.lax.scan(stage, (zero, zero), coeffs)
    return _TM(lambda p, s: p + s, x, acc), aux


def plant_step(params: RobotParams, ar: soa_model.Arms, z, zd, tau, wrench, dt,
               friction: bool = True):
    """RK4 of the plant in the structure-of-arrays layout: z, zd 4 x (B,), tau (4, B), wrench 4 x (B,).

    friction=False leaves the joint friction out (static; for plants without it, see
    `has_friction`). Returns (z, zd, min discriminant over the four stages (B,)): negative
    means a stage left the reachable set (a singularity), so the step is not valid.
    """
    def deriv(x):
        acc, disc = soa_model.acceleration(params, ar, x[0], x[1], tau, wrench, friction)
        return (x[1], acc), disc

    (z, zd), discs = rk4(deriv, (tuple(z), tuple(zd)), dt)
    return z, zd, jnp.min(discs, axis=0)


def has_friction(params: RobotParams) -> bool:
    """False only when the friction coefficients are concrete zeros (the default robot): a
    run may then leave the friction terms out. Traced coefficients count as friction."""
    f = params.friction
    if any(is_traced(x) for x in (f.coulomb, f.viscous)):
        return True
    return bool(np.any(np.asarray(f.coulomb) != 0) or np.any(np.asarray(f.viscous) != 0))


def _rk4_flat(params, pose, pose_dot, tau, wrench, dt):
    z, zd, disc = plant_step(params, soa_model.arms(params), soa(pose), soa(pose_dot), tau.T,
                             soa(wrench), dt)
    return jnp.stack(z, -1), jnp.stack(zd, -1), disc


_rk4 = jax.jit(lambda p, z, zd, t, w, dt: flat_batch(lambda *a: _rk4_flat(*a, dt))(p, z, zd, t, w))


def rk4_step(params: RobotParams, state: PlantState, tau, wrench=None, dt: float = 1e-3):
    """Advance PlantState by dt (s) with arm torques tau (..., 4) and wrench (..., 4) held.

    Returns (new_state, min_discriminant (...,)); a negative discriminant means the step
    crossed out of the reachable set (a singularity): the state is then not meaningful.
    """
    wrench = jnp.zeros(4) if wrench is None else as_batch("wrench", wrench, 4)
    pose = as_batch("pose", state.pose, 4)
    pose_dot = as_batch("pose_dot", state.pose_dot, 4)
    z, zd, disc = _rk4(params, pose, pose_dot, as_batch("tau", tau, 4), wrench, dt)
    return PlantState(z, zd), disc
