import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import ragnar_jax as rj
from ragnar_jax.kinematics import cold_start_seeds

from conftest import random_poses

HOME = np.array([0.0, 0.0, -0.45, 0.0])
CHECK = [
    (HOME, [87.65, 94.61, -94.61, -87.65]),
    (np.array([0.1, -0.1, -0.4, 0.1]), [83.98, 73.61, -97.06, -44.33]),
]


@pytest.mark.parametrize("pose,theta_deg", CHECK)
def test_ik_check_values(params, pose, theta_deg):
    res = rj.inverse_kinematics(params, pose)
    assert bool(res.reachable)
    np.testing.assert_allclose(np.degrees(res.theta), theta_deg, atol=0.01)
    assert np.all(np.abs(rj.constraint_residual(params, res.theta, pose)) < 1e-13)


def test_ik_satisfies_constraints_in_workspace(params, poses):
    res = rj.inverse_kinematics(params, poses)
    assert bool(jnp.all(res.reachable))
    assert float(jnp.max(jnp.abs(rj.constraint_residual(params, res.theta, poses)))) < 1e-12


def test_unreachable_is_flagged_with_finite_numbers(params):
    poses = np.array([[0.0, 0.0, -0.1, 0.0], [0.0, 0.0, -1.2, 0.0], [0.6, 0.0, -0.4, 0.0]])
    res = rj.inverse_kinematics(params, poses)
    assert not np.any(res.reachable)
    for leaf in res:
        assert np.all(np.isfinite(leaf))
    assert np.all(np.min(res.margin, axis=-1) < 0)
    with pytest.raises(ValueError, match=r"arm 1 misses by \d+\.\d+ mm"):
        rj.check_reachable(params, poses[0])


@pytest.mark.parametrize("bad,match", [
    (np.array([0.0, np.nan, -0.4, 0.0]), "finite"),
    (np.array([0.0, 0.0, -0.4]), r"shape \(\.\.\., 4\)"),
    ("home", "expected"),
])
def test_bad_pose_is_a_value_error(params, bad, match):
    with pytest.raises(ValueError, match=match):
        rj.inverse_kinematics(params, bad)
    with pytest.raises(ValueError, match=match):
        rj.task_jacobian(params, bad)


def test_bad_theta_is_a_value_error(params):
    with pytest.raises(ValueError, match="theta"):
        rj.forward_kinematics(params, np.array([0.0, np.inf, 0.0, 0.0]), HOME)


def test_jacobian_matches_finite_differences(params, poses):
    sample = poses[:64]
    jac, ja, jb = rj.task_jacobian(params, sample)
    eps = 1e-6
    inv_fd = np.zeros((len(sample), 4, 4))
    for k in range(4):
        step = np.zeros(4)
        step[k] = eps
        plus = np.asarray(rj.inverse_kinematics(params, sample + step).theta)
        minus = np.asarray(rj.inverse_kinematics(params, sample - step).theta)
        inv_fd[:, :, k] = (plus - minus) / (2 * eps)  # dtheta/dz = J^-1
    jac_fd = np.linalg.inv(inv_fd)
    rel = np.linalg.norm(jac - jac_fd, axis=(1, 2)) / np.linalg.norm(jac, axis=(1, 2))
    assert rel.max() < 1e-6
    # the blocks satisfy J_a J = J_b, and J_b is diagonal
    np.testing.assert_allclose(ja @ jac, jb, atol=1e-12)
    assert np.all(jb[:, ~np.eye(4, dtype=bool)] == 0)


def test_singularity_measures(params):
    line = np.zeros((2001, 4))
    line[:, 2] = np.linspace(-0.45, -0.95, 2001)
    reachable = np.asarray(rj.inverse_kinematics(params, line).reachable)
    serial, parallel = (np.asarray(m) for m in rj.singularity_measures(params, line))
    assert 0.3 < serial[0] <= 1.0 and 0.0 < parallel[0] <= 1.0
    last = np.flatnonzero(reachable)[-1]
    assert 0 < last < len(line) - 1  # going down, the arms reach full stretch ...
    assert serial[last] < 0.05 < serial[last - 40]  # ... where the serial measure drops to 0


def test_fk_inverts_ik_warm_started(params, poses):
    rng = np.random.default_rng(1)
    ik = rj.inverse_kinematics(params, poses)
    guess = poses + np.concatenate([rng.uniform(-0.005, 0.005, (len(poses), 3)) / np.sqrt(3),
                                    rng.uniform(-0.05, 0.05, (len(poses), 1))], axis=1)
    fk = rj.forward_kinematics(params, ik.theta, guess)
    err = np.abs(np.asarray(fk.pose) - poses).max(axis=1)
    assert len(poses) >= 1000
    assert bool(np.all(fk.converged)), f"{int(np.sum(~np.asarray(fk.converged)))} did not converge"
    assert err.max() <= 1e-10
    assert float(np.max(fk.residual)) < 1e-12


def test_fk_reports_non_convergence(params):
    theta = rj.inverse_kinematics(params, HOME).theta
    fk = rj.forward_kinematics(params, theta, np.array([0.0, 0.0, 0.4, 0.0]), iterations=1)
    assert not bool(fk.converged) and np.isfinite(fk.residual)


def test_fk_cold_start_recovers_poses(params):
    poses = random_poses(params, 256, seed=7)
    ik = rj.inverse_kinematics(params, poses)
    fk = rj.forward_kinematics_cold(params, ik.theta)
    ok = np.asarray(fk.converged) & (np.abs(np.asarray(fk.pose) - poses).max(axis=1) < 1e-9)
    assert ok.sum() >= 200, f"recovered {ok.sum()} of {len(poses)}"
    assert np.all(cold_start_seeds(params)[:, 2] < 0)


def test_cold_start_prefers_the_box_and_flags_a_second_in_box_solution(params):
    """Over 500 reachable poses drawn anywhere in the box (the singular band included), the cold
    start returns the true pose or says that another in-box pose fits the same arm angles; it
    never returns a wrong pose silently, nor one outside the box when one inside fits."""
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    poses = lo + (hi - lo) * rng.random((3000, 4))
    poses = poses[np.asarray(rj.inverse_kinematics(params, poses).reachable)][:500]
    found = rj.cold_start(params, rj.inverse_kinematics(params, poses).theta)
    right = np.abs(np.asarray(found.pose) - poses).max(axis=1) < 1e-6
    ambiguous = np.asarray(found.ambiguous)
    assert len(poses) == 500 and np.all(np.asarray(found.converged)) and np.all(np.asarray(found.in_box))
    assert np.all(right | ambiguous), poses[~(right | ambiguous)]
    other_right = np.abs(np.asarray(found.alternative) - poses).max(axis=1) < 1e-6
    assert np.all(right[ambiguous] | other_right[ambiguous])  # the true pose is one of the two named
    assert 0 < ambiguous.sum() <= 10  # the band near det(J_a) = 0
    parallel = np.asarray(rj.singularity_measures(params, poses[ambiguous])[1])
    assert np.all(parallel < 0.01)
    fk = rj.forward_kinematics_cold(params, rj.inverse_kinematics(params, poses).theta)
    np.testing.assert_array_equal(np.asarray(fk.pose), np.asarray(found.pose))


# the same examples every run; over 16888 poses of this domain the worst error was 4e-13
@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.floats(-0.12, 0.12), st.floats(-0.12, 0.12), st.floats(-0.52, -0.33), st.floats(-0.25, 0.25))
def test_property_fk_of_ik_is_identity(params, x, y, z, phi):
    pose = np.array([x, y, z, phi])
    ik = rj.inverse_kinematics(params, pose)
    if not bool(ik.reachable):
        return
    serial, parallel = rj.singularity_measures(params, pose)
    if float(parallel) < 0.02 or float(serial) < 0.05:
        return
    fk = rj.forward_kinematics(params, ik.theta, pose + np.array([0.003, -0.002, 0.002, 0.03]))
    assert bool(fk.converged)
    np.testing.assert_allclose(fk.pose, pose, atol=1e-10)


def test_jit_vmap_equals_loop(params, poses):
    batch = rj.inverse_kinematics(params, poses).theta
    one = jax.jit(lambda z: rj.inverse_kinematics(params, z).theta)
    loop = np.stack([np.asarray(one(z)) for z in poses])
    np.testing.assert_allclose(np.asarray(batch), loop, rtol=1e-13, atol=1e-13)
    jac_batch = rj.task_jacobian(params, poses)[0]
    jac_one = jax.jit(lambda z: rj.task_jacobian(params, z)[0])
    np.testing.assert_allclose(jac_batch[:64], np.stack([jac_one(z) for z in poses[:64]]),
                               rtol=1e-13, atol=1e-13)


def test_passive_angles_and_points(params):
    theta = rj.inverse_kinematics(params, HOME).theta
    b, c, sub = rj.link_points(params, theta, HOME)
    np.testing.assert_allclose(np.linalg.norm(c - b, axis=-1), 0.6, atol=1e-12)
    ang = rj.passive_angles(params, theta, HOME)
    assert ang.shape == (4, 2) and np.all(np.isfinite(ang))
    # by the symmetry of the default robot at home, arms 1/4 and 2/3 mirror each other
    np.testing.assert_allclose(np.abs(ang[0]), np.abs(ang[3]), atol=1e-12)
