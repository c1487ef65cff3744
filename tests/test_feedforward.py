"""The model feedforward (ragnar_jax.feedforward): it is the plant's inverse dynamics, it holds
the robot still at rest, and open loop it drives the plant along a pick-and-place cycle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax import trajectory as tr
from ragnar_jax.dynamics import dynamics_terms, forward_dynamics
from ragnar_jax.feedforward import feedforward
from ragnar_jax.integrate import rk4

from conftest import random_poses

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PLACE = np.array([-0.02, 0.10, -0.45, 0.0])


def test_inverse_of_forward_dynamics(params):
    rng = np.random.default_rng(1)
    z = random_poses(params, 64, seed=4)
    zd = rng.uniform(-1, 1, (64, 4)) * [0.5, 0.5, 0.5, 2.0]
    zdd = rng.uniform(-1, 1, (64, 4)) * [10.0, 10.0, 10.0, 60.0]
    wrench = rng.uniform(-1, 1, (64, 4)) * [2.0, 2.0, 5.0, 0.1]
    wrench[:32] = 0.0  # half without an external wrench (one compilation for both)
    tau = feedforward(params, z, zd, zdd, wrench)
    back = forward_dynamics(params, z, zd, tau, wrench)
    np.testing.assert_allclose(back, zdd, atol=1e-9 * np.max(np.abs(zdd)))


def test_static_holding_torque(params):
    """At rest the feedforward is J^T g, with J from `task_jacobian` (its own inverse)."""
    z = random_poses(params, 16, seed=5)
    tau = np.asarray(feedforward(params, z, np.zeros(4), np.zeros(4)))
    jac, _, _ = rj.task_jacobian(params, z)
    _, _, g = dynamics_terms(params, z, np.zeros_like(z))
    np.testing.assert_allclose(tau, np.einsum("bki,bk->bi", jac, g), rtol=1e-10, atol=1e-12)


def test_open_loop_tracks_the_cycle(params):
    """RK4 (1 ms) of the plant under the feedforward of the benchmark cycle, evaluated at every
    stage: the pose follows the reference to well under 0.1 mm, the torque stays in the limit."""
    cycle = tr.pick_and_place(PICK, PLACE, approach_height=0.025, dwell_pick=0.05, dwell_place=0.05)
    motion = cycle.motion
    dt = 1e-3
    n = int(np.ceil(float(tr.motion_duration(motion)) / dt))

    def deriv(x):
        t, z, zd = x
        ref = tr.evaluate(motion, t)
        tau = feedforward(params, ref.pose, ref.velocity, ref.acceleration)
        return (jnp.ones_like(t), zd, forward_dynamics(params, z, zd, tau)), tau

    def step(x, _):
        x, taus = rk4(deriv, x, dt)
        return x, (x[1], jnp.max(jnp.abs(taus), axis=0))

    x0 = (jnp.asarray(0.0), jnp.asarray(motion.waypoints[0]), jnp.zeros(4))
    _, (poses, peak) = jax.jit(lambda x: jax.lax.scan(step, x, None, length=n))(x0)
    ref = tr.evaluate(motion, dt * np.arange(1, n + 1))
    err = np.max(np.abs(np.asarray(poses) - np.asarray(ref.pose))[:, :3])
    print(f"open-loop error {err:.2e} m, peak torque {float(np.max(peak)):.3f} N m")
    assert err < 2e-5, err
    peak = float(np.max(peak))
    assert 0.5 < peak < float(rj.arm_torque_limit(params)), peak
