"""ragnar_jax.plan and the tracking inputs of control_update: the schedule per phase, the
feedforward force, the plan checks, and the law unchanged when the new inputs are None."""

import jax.numpy as jnp
import numpy as np
import pytest

import ragnar_jax as rj

from ragnar_jax import contact as ct, plan as pl, soa_model, trajectory as tr
from ragnar_jax.controller import ControllerConfig, control_update, home_masses, init_state
from ragnar_jax.dynamics import dynamics_terms

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PLACE = np.array([-0.02, 0.10, -0.45, 0.0])
KP = {"default": [400.0, 400.0, 400.0, 4.0], "contact": [100.0, 100.0, 100.0, 2.0]}


@pytest.fixture(scope="module")
def plan(params):
    cycle = tr.pick_and_place(PICK, PLACE, params=params)
    return pl.check_plan(params, pl.build(cycle, ct.object_at(params, PICK), kp=KP, zeta=0.7,
                                          payload=0.1))


def test_sample_follows_the_motion_and_the_schedule(plan):
    s = pl.sample(plan, 0.002)
    assert s.t[1] == pytest.approx(0.002) and s.t[-1] <= float(plan.duration)
    ref = tr.evaluate(plan.motion, s.t)
    np.testing.assert_allclose(s.pose, ref.pose, rtol=0, atol=1e-15)  # jit may fuse differently
    np.testing.assert_allclose(s.acceleration, ref.acceleration, rtol=1e-12, atol=1e-12)
    starts = np.asarray(plan.phase_starts)
    k = plan.phase_index("contact")
    inside = (s.t >= starts[k]) & (s.t < starts[k + 1])
    assert inside.sum() > 10 and np.all(s.phase[inside] == k)
    np.testing.assert_array_equal(s.kp[inside], np.tile(KP["contact"], (inside.sum(), 1)))
    np.testing.assert_array_equal(s.kp[s.phase == plan.phase_index("transfer")][0], KP["default"])
    assert np.all(np.diff(s.phase) >= 0)
    assert plan.phase_names[s.phase[-1]] == "return"


def test_feedforward_forces_are_the_inverse_dynamics(params, plan):
    s = pl.sample(plan, 0.002)
    ff = pl.feedforward_forces(params, s)
    assert ff.shape == (len(s.t), 4)
    pick = np.arange(0, len(s.t), 37)
    m, h, g = (np.asarray(x) for x in dynamics_terms(params, s.pose[pick], s.velocity[pick]))
    want = np.einsum("nij,nj->ni", m, s.acceleration[pick]) + h + g
    np.testing.assert_allclose(ff[pick], want, rtol=1e-9, atol=1e-12)


def _cycle(params, law, **kw):
    period = 0.002
    pose = np.array([[0.05], [-0.04], [-0.42], [0.1]])
    vel = np.array([0.05, -0.04, 0.03, 0.2])[:, None]
    ar = soa_model.arms(params)
    theta = soa_model.joint_angles(soa_model.kinematics(params, ar, jnp.asarray(pose)))
    state = init_state(params, jnp.asarray(pose - period * vel), theta)
    kp, zeta = jnp.full((4, 1), 10.0).at[3].set(0.3), jnp.full((4, 1), 0.7)
    _, out = control_update(params, ar, law, kp, zeta, home_masses(params)[:, None],
                            ControllerConfig(), state, theta, jnp.asarray(pose + 0.01), period,
                            0.0, **kw)
    return np.asarray(out.tau[:, 0]), pose[:, 0], vel[:, 0]


@pytest.mark.parametrize("law", ["scheduled", "modal"])
def test_tracking_inputs(params, law):
    today, pose, vel = _cycle(params, law)
    # zeros and the model's own h + g give today's law
    zero = jnp.zeros((4, 1))
    np.testing.assert_array_equal(_cycle(params, law, reference_velocity=zero)[0], today)
    _, h, g = (np.asarray(x) for x in dynamics_terms(params, pose, vel))
    same = _cycle(params, law, feedforward=jnp.asarray(h + g)[:, None])[0]
    np.testing.assert_allclose(same, today, rtol=1e-9, atol=1e-12)
    # a reference velocity equal to the estimate removes the damping: tau = J^T (h + g + K_p e)
    undamped = _cycle(params, law, reference_velocity=jnp.asarray(vel)[:, None])[0]
    from ragnar_jax.kinematics import task_jacobian
    jac = np.asarray(task_jacobian(params, pose)[0])
    kp = np.array([10.0, 10.0, 10.0, 0.3])
    np.testing.assert_allclose(undamped, jac.T @ (h + g + kp * 0.01), rtol=1e-6, atol=1e-9)
    # the feedforward replaces h + g: a force f adds J^T (f - h - g)
    f = np.array([1.0, -2.0, 3.0, 0.1])
    moved = _cycle(params, law, feedforward=jnp.asarray(f)[:, None])[0]
    np.testing.assert_allclose(moved - today, jac.T @ (f - h - g), rtol=1e-6, atol=1e-9)


def test_reference_velocity_has_the_estimates_low_pass(params, plan):
    """Fed the reference's own poses (perfect tracking), the controller's filtered velocity
    estimate is the stream's reference velocity, so the damping is zero; the unfiltered
    reference velocity (today's without a low-pass) is off by the filter's lag."""
    import jax

    period, cutoff, tau_c = plan.control_period, 25.0, 3 * plan.control_period
    t = np.arange(150) * period  # the descent and the contact, from rest
    theta = np.asarray(rj.inverse_kinematics(params, tr.evaluate(plan.motion, t - tau_c).pose).theta)
    ar, config = soa_model.arms(params), ControllerConfig(cutoff_hz=cutoff)
    kp, zeta = jnp.full((4, 1), 10.0), jnp.full((4, 1), 0.7)

    def estimates(theta):
        def step(state, th):
            state, _ = control_update(params, ar, "mass", kp, zeta, home_masses(params)[:, None],
                                      config, state, th[:, None], state.pose, period)
            return state, state.velocity[:, 0]

        pose0 = jnp.asarray(plan.motion.waypoints[0])[:, None]
        return jax.lax.scan(step, init_state(params, pose0, jnp.asarray(theta[0])[:, None]), theta)[1]

    est = np.asarray(jax.jit(estimates)(theta))
    rate = np.asarray(pl.reference_rate(plan, jnp.asarray(t), tau_c, cutoff))
    assert np.abs(est).max() > 0.1  # m/s: it moves
    np.testing.assert_allclose(rate, est, rtol=0, atol=1e-8)
    raw = np.asarray(pl.reference_rate(plan, jnp.asarray(t), tau_c))
    np.testing.assert_allclose(raw, tr.evaluate(plan.motion, t - tau_c - period / 2).velocity,
                               rtol=0, atol=1e-12)
    assert np.abs(raw - est).max() > 0.02  # m/s: the lag the damping would fight
    _, cin = pl.cycle_inputs(params, plan, tau_c, velocity_cutoff_hz=cutoff)
    np.testing.assert_allclose(cin.reference_velocity[:len(t)], rate, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="velocity_cutoff_hz"):
        pl.cycle_inputs(params, plan, velocity_cutoff_hz=-1.0)


def test_check_plan_refuses(params, plan):
    def refused(match, **kw):
        with pytest.raises(ValueError, match=match):
            pl.check_plan(params, plan.replace(**kw))

    m = plan.motion
    refused("not finite", motion=m._replace(waypoints=np.where(np.arange(4) == 1, np.nan, m.waypoints)))
    refused("t_cruise", motion=m._replace(t_cruise=np.where(np.arange(9) == 2, -0.1, m.t_cruise)))
    refused("t_acc", motion=m._replace(t_acc=np.full(9, np.nan)))
    far = m.waypoints.copy()
    far[5, 0] = 0.5
    refused("outside the workspace box", motion=m._replace(waypoints=far))
    across = m.waypoints.copy()
    across[5:8, 0] = 0.10  # place on the other side of the parallel-singular surface
    refused("crosses the parallel-singular surface", motion=m._replace(waypoints=across))
    refused(r"plan.kp: phase 2 \(contact\)", kp=np.where(np.arange(9)[:, None] == 2, 0.0, plan.kp))
    refused(r"plan.zeta: expected shape \(9, 4\)", zeta=plan.zeta[:3])
    refused("phase_names", phase_names=plan.phase_names[:-1])
    refused("damping_law", damping_law="stiff")
    refused("payload", payload=np.array(-1.0))
    refused("contact.stiffness", contact=plan.contact._replace(stiffness=np.nan))


def test_the_object_stands_until_the_part_is_picked(params, plan):
    # the tool 3 mm into the object's top: the push is there through the contact phase, and
    # gone from the lift on (the object is then the part the platform carries), return included
    pressed = jnp.asarray(PICK + [0.0, 0.0, -0.001, 0.0])[:, None]
    rest = jnp.zeros((4, 1))
    phases = jnp.arange(len(plan.phase_names))
    push = np.asarray([pl.object_wrench(params, plan, p, list(pressed), list(rest))[2][0]
                       for p in phases])
    k = plan.phase_index("contact")
    assert np.all(push[: k + 1] > 0.5) and np.all(push[k + 1:] == 0.0), push
    np.testing.assert_array_equal(np.asarray(pl.object_present(plan, phases)), phases <= k)
    carried = np.asarray(pl.carrying(plan, phases))
    assert not np.any(carried & np.asarray(pl.object_present(plan, phases)))  # never both
