import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax import soa_model
from ragnar_jax.dynamics import dynamics_terms, dynamics_terms_autodiff, energy, forward_dynamics
from ragnar_jax.integrate import PlantState, rk4_step

HOME = np.array([0.0, 0.0, -0.45, 0.0])
MASS_CHECKS = [
    (HOME, [0.675, 0.531, 0.939, 0.0024]),
    (np.array([0.1, -0.1, -0.4, 0.1]), [0.801, 0.672, 1.274, 0.0032]),
    (np.array([0.0, 0.0, -0.3, 0.005]), [2.670, 0.699, 2.664, 0.0051]),
]


@pytest.mark.parametrize("pose,diag", MASS_CHECKS)
def test_mass_matrix_check_values(params, pose, diag):
    m, _, _ = dynamics_terms(params, pose, np.zeros(4))
    # MODEL.md rounds to 3 decimals (4 for phi): compare to the last digit given, within 1e-3
    np.testing.assert_allclose(np.diag(m), diag, atol=1e-3, rtol=0)
    np.testing.assert_allclose(np.diag(m)[3], diag[3], atol=1e-4)


def test_mass_matrix_spd_and_light_rotation_mode(params, poses):
    m, _, _ = dynamics_terms(params, poses, np.zeros_like(poses))
    np.testing.assert_allclose(m, np.swapaxes(m, -1, -2), atol=1e-14)
    assert np.linalg.eigvalsh(m).min() > 0
    m1, _, _ = dynamics_terms(params, MASS_CHECKS[1][0], np.zeros(4))
    np.testing.assert_allclose(np.linalg.eigvalsh(m1)[0], 0.0022, atol=1e-4)


def test_lean_equals_autodiff(params, poses):
    rng = np.random.default_rng(3)
    z = poses[:200]
    zd = rng.normal(scale=[0.5, 0.5, 0.5, 2.0], size=z.shape)
    lean = dynamics_terms(params, z, zd)
    auto = dynamics_terms_autodiff(params, z, zd)
    for a, b, name in zip(lean, auto, ("M", "h", "g")):
        scale = max(1.0, float(np.abs(b).max()))
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-10 * scale, name


def test_kinetic_energy_is_quadratic_form(params, poses):
    rng = np.random.default_rng(4)
    zd = rng.normal(size=poses[:50].shape)
    kinetic, _ = energy(params, poses[:50], zd)
    m, _, _ = (np.asarray(x) for x in dynamics_terms(params, poses[:50], zd))
    form = 0.5 * np.einsum("ni,nij,nj->n", zd, m, zd)
    # the bodies' velocities and M round apart by up to about cond(M) ulps (cond(M) 400-1700
    # here; measured at most 0.9 cond(M) ulps, the last digits of the inputs moved by 1 ulp)
    tol = 8 * np.finfo(float).eps * np.linalg.cond(m) * np.abs(form)
    assert np.all(np.abs(np.asarray(kinetic) - form) <= tol)


def test_free_fall_conserves_energy_then_hits_the_stretch_singularity(params):
    step = jax.jit(lambda s: rk4_step(params, s, np.zeros(4), dt=1e-3))
    state = PlantState(HOME, np.zeros(4))
    e0 = sum(energy(params, state.pose, state.pose_dot))
    drift, t_singular = 0.0, None
    for k in range(1, 501):
        state, disc = step(state)
        if k <= 200:
            e = sum(energy(params, state.pose, state.pose_dot))
            drift = max(drift, abs(float((e - e0) / e0)))
        ik = rj.inverse_kinematics(params, state.pose) if np.all(np.isfinite(state.pose)) else None
        if float(disc) < 0 or ik is None or not bool(ik.reachable):
            t_singular = k * 1e-3
            break
    assert drift <= 1e-9, drift
    assert t_singular is not None and 0.30 <= t_singular <= 0.36, t_singular
    # the model reports the singularity (negative discriminant) instead of a NaN
    assert np.isfinite(float(disc)) or ik is not None


def test_gravity_holding_torque_keeps_still(params):
    pose = np.array([0.05, -0.03, -0.42, 0.08])
    jac, _, _ = rj.task_jacobian(params, pose)
    _, _, g = dynamics_terms(params, pose, np.zeros(4))
    tau = np.asarray(jac).T @ np.asarray(g)
    step = jax.jit(lambda s: rk4_step(params, s, tau, dt=1e-3)[0])
    state = PlantState(pose, np.zeros(4))
    for _ in range(1000):
        state = step(state)
    assert np.abs(np.asarray(state.pose) - pose).max() <= 1e-9


def test_forward_dynamics_batched_equals_loop(params, poses):
    rng = np.random.default_rng(5)
    zd = rng.normal(size=poses.shape)
    tau = rng.normal(size=poses.shape)
    w = rng.normal(size=poses.shape)
    batch = np.asarray(forward_dynamics(params, poses, zd, tau, w))
    one = jax.jit(lambda *a: forward_dynamics(params, *a))
    loop = np.stack([one(poses[i], zd[i], tau[i], w[i]) for i in range(len(poses))])
    m, h, g = (np.asarray(x) for x in dynamics_terms(params, poses, zd))
    jac = np.asarray(rj.task_jacobian(params, poses)[0])
    # vectorised and scalar code round apart; z_ddot = M^-1 (J^-T tau + ...) is good to
    # cond(M) cond(J) ulps of its largest entry (up to 2e6 near the singular band; measured at
    # most 0.02 of that)
    kappa = np.linalg.cond(m) * np.linalg.cond(jac)
    tol = np.finfo(float).eps * kappa * np.abs(loop).max(axis=1)
    assert np.all(np.abs(batch - loop).max(axis=1) <= tol)
    # J^-T tau + w balances M z_ddot + h + g
    lhs = np.einsum("nij,nj->ni", m, batch) + h + g
    rhs = np.linalg.solve(np.swapaxes(jac, 1, 2), tau[..., None])[..., 0] + w
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)


def test_friction_opposes_motion(params):
    from ragnar_jax.soa_model import friction
    from ragnar_jax.params import with_report_friction

    p = with_report_friction(params)
    w = np.array([1.0, -2.0, 0.0, 0.5])
    f = np.asarray(friction(p, w[:, None]))[:, 0]
    assert np.all(np.asarray(friction(params, w[:, None])) == 0)  # off by default
    assert np.all(f * w >= 0) and f[2] == 0.0
    np.testing.assert_allclose(f[0], 0.6841 * (1 - np.exp(-3.0)) + 0.0098, rtol=1e-12)


def test_each_sine_and_cosine_is_computed_once_per_evaluation(params):
    """XLA on the CPU fused cos(phi), sin(phi) and the arms' fixed cos / sin into every loop
    that reads them (a third of the dynamics' time); `soa_model.cos_sin` keeps one of each."""
    n = 64

    def accel(params, z, zd):
        ar = soa_model.arms(params)
        return soa_model.acceleration(params, ar, tuple(z), tuple(zd), jnp.zeros((4, n)),
                                    (0.0,) * 4, with_friction=False)[0]

    z = np.tile(HOME[:, None], (1, n))
    text = jax.jit(accel).lower(params, z, 0.1 * z).compile().as_text()
    for op in ("sine", "cosine"):
        shapes = re.findall(rf"= f64\[([0-9,]*)\]\S* {op}\(", text)
        batched = [s for s in shapes if str(n) in s.split(",")]
        # phi's, once in each of the cond's two (equal) branches; it was in 22 fused loops
        assert len(batched) == 2, (op, shapes)
