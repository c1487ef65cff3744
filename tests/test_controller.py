import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from ragnar_jax.controller import STRUCTURES, ControllerConfig, Gains, modal_damping
from ragnar_jax.dynamics import dynamics_terms
from ragnar_jax.simulate import Scenario, closed_loop_jit

from conftest import random_poses


@pytest.fixture(scope="module")
def masses(params):
    poses = random_poses(params, 64, seed=3)
    return np.asarray(dynamics_terms(params, poses, np.zeros_like(poses))[0])


@pytest.mark.parametrize("kp", [(27.5, 20.8, 8.65, 0.384), (0.5, 0.5, 0.5, 1.0), (12, 8, 4, 4)])
def test_modal_damping_gives_every_mode_the_damping_ratio(masses, kp):
    """Phi^T K_v Phi = diag(2 zeta w) for the generalised eigenvectors (Phi^T M Phi = I,
    Phi^T K_p Phi = diag(w^2)), at model masses across the workspace."""
    n = len(masses)
    zeta = np.linspace(0.3, 1.2, n)
    kv = np.asarray(modal_damping(masses, np.tile(kp, (n, 1)), zeta))
    for m, k, z in zip(masses, kv, zeta):
        w2, phi = scipy.linalg.eigh(np.diag(kp), m)
        np.testing.assert_allclose(phi.T @ k @ phi, np.diag(2 * z * np.sqrt(w2)),
                                   rtol=1e-10, atol=1e-10 * np.sqrt(w2.max()))
    np.testing.assert_allclose(kv, np.swapaxes(kv, 1, 2), atol=1e-12)


def test_modal_damping_float32_and_not_positive_definite(masses):
    kp = np.tile([27.5, 20.8, 8.65, 0.384], (len(masses), 1))
    ref = np.asarray(modal_damping(masses, kp, np.full(len(masses), 0.7)))
    f32 = np.asarray(modal_damping(masses.astype(np.float32), kp.astype(np.float32),
                                   np.full(len(masses), 0.7, np.float32)))
    assert f32.dtype == np.float32
    np.testing.assert_allclose(f32, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    bad = np.asarray(modal_damping(-np.eye(4)[None], kp[:1], np.array([0.7])))
    assert np.all(np.isnan(bad))  # not a mass matrix: NaN (a divergence), never a number


def test_modal_sweep_runs_no_lapack_call(params):
    """The modal law is unrolled algebra: a LAPACK call per control cycle (jnp.linalg.eigh)
    hung 2-device CPU sweeps of 1344 scenarios and more (XLA CPU, jax 0.10.2)."""
    home = np.tile([0.0, 0.0, -0.45, 0.0], (8, 1))
    z = np.zeros(8)
    scn = Scenario(home, home, np.zeros((8, 4)), z, z, z, z, duration=0.01).check()
    gains = Gains(jnp.full((8, 4), 1.0), jnp.full((8, 4), 0.7), "modal")
    text = closed_loop_jit.lower(params, params, gains, scn, ControllerConfig(), False).as_text()
    assert "custom_call" not in text.replace("custom_call @Sharding", "")
    assert "lapack" not in text


def _one_cycle(params, config, law="scheduled", vel=(0.05, -0.04, 0.03, 0.2), tau_c=0.0,
               theta_step=None):
    """One control_update at a pose with a known previous estimate, so the velocity is `vel`
    (theta_step: the previous measured theta is theta - theta_step, for the `jacobian` source)."""
    from ragnar_jax import soa_model
    from ragnar_jax.controller import control_update, home_masses, init_state

    period = 0.002
    pose = np.array([[0.05], [-0.04], [-0.42], [0.1]])
    prev = pose - period * np.asarray(vel)[:, None]
    ar = soa_model.arms(params)
    theta = np.asarray(soa_model.joint_angles(soa_model.kinematics(params, ar, jnp.asarray(pose))))
    state = init_state(params, jnp.asarray(prev), jnp.asarray(theta))
    if theta_step is not None:
        state = state._replace(theta=jnp.asarray(theta - np.asarray(theta_step)[:, None]))
    kp, zeta = jnp.full((4, 1), 10.0).at[3].set(0.3), jnp.full((4, 1), 0.7)
    ref = jnp.asarray(pose + 0.01)
    _, out = control_update(params, ar, law, kp, zeta, home_masses(params)[:, None], config, state,
                            jnp.asarray(theta), ref, period, tau_c)
    return np.asarray(out.tau[:, 0])


@pytest.mark.parametrize("law", ["scheduled", "modal"])
@pytest.mark.parametrize("structure", STRUCTURES[1:])
def test_each_structure_is_the_report_law_when_the_compensated_delay_is_zero(params, structure, law):
    cfg = ControllerConfig(cutoff_hz=25.0)
    today = _one_cycle(params, cfg, law)
    assert np.array_equal(_one_cycle(params, cfg.replace(structure=structure), law), today)
    moved = _one_cycle(params, cfg.replace(structure=structure), law, tau_c=0.01)
    assert np.max(np.abs(moved - today)) > 1e-4  # a delay does change the law


@pytest.mark.parametrize("friction", [0.0, 0.8])
def test_rate_compensated_damping_keeps_the_damping_ratio_on_the_mass_a_late_rate_leaves(friction):
    """K_v'^2 / M_eff(K_v', tau) = K_v^2 / M_eff(K_v, 0), M_eff(k, tau) = M - (k - B) (tau + lag
    + hold) - K tau (tau / 2 + lag), B the compensated friction's slope: the delay-0 damping
    ratio at every compensated delay, and less damping for a later rate."""
    from ragnar_jax.controller import rate_compensated_damping

    kp = np.array([27.0, 26.0, 25.0, 0.4])[:, None]
    mass = np.array([0.9, 1.4, 2.4, 0.0032])[:, None]
    kv = 2 * 0.65 * np.sqrt(kp * mass)
    lag, hold = 0.0064, 0.001
    tau = np.array([0.0, 0.005, 0.02])
    fric = friction * np.array([1.0, 1.0, 1.0, 0.001])[:, None]
    got = np.asarray(rate_compensated_damping(kv, kp, mass, tau, lag, hold, fric))
    m_eff = lambda k, t: mass - (k - fric) * (t + lag + hold) - kp * t * (t / 2 + lag)  # noqa: E731
    np.testing.assert_allclose(got ** 2 / m_eff(got, tau), np.broadcast_to(kv ** 2 / m_eff(kv, 0.0), got.shape),
                               rtol=1e-10)
    np.testing.assert_array_equal(got[:, 0], kv[:, 0])
    assert np.all(np.diff(got, axis=1) < 0)


def test_velocity_lag_is_the_difference_and_the_low_pass():
    from ragnar_jax.controller import lowpass_alpha, velocity_lag

    assert velocity_lag(ControllerConfig(), 0.002) == 0.001
    a = lowpass_alpha(25.0, 0.002)
    assert velocity_lag(ControllerConfig(cutoff_hz=25.0), 0.002) == pytest.approx(0.001 + 0.002 * (1 - a) / a)


def test_predicted_gravity_is_gravity_at_the_predicted_pose(params):
    """With a compensated delay the torque changes by exactly J^T (g(z_p) - g(z_hat))."""
    from ragnar_jax.dynamics import dynamics_terms
    from ragnar_jax.kinematics import task_jacobian

    vel = np.array([0.05, -0.04, 0.03, 0.2])
    pose = np.array([0.05, -0.04, -0.42, 0.1])
    tau_c = 0.01
    today = _one_cycle(params, ControllerConfig(), vel=vel)
    moved = _one_cycle(params, ControllerConfig(structure="predicted_gravity"), vel=vel, tau_c=tau_c)
    g = lambda z: np.asarray(dynamics_terms(params, z, np.zeros(4))[2])  # noqa: E731
    jac = np.asarray(task_jacobian(params, pose)[0])
    # tau = J^T f with z_dot = J theta_dot: the change of the task force maps through J^T
    np.testing.assert_allclose(moved - today, jac.T @ (g(pose + tau_c * vel) - g(pose)), rtol=1e-6, atol=1e-9)


def test_friction_slope_is_the_derivative_of_the_friction(params):
    import jax

    from ragnar_jax import soa_model
    from ragnar_jax.params import with_report_friction

    rough = with_report_friction(params)
    w = jnp.array([0.05, -0.3, 2.0, -0.01])
    _, dfdw = jax.jvp(lambda v: jnp.stack(soa_model.friction(rough, list(v))), (w,), (jnp.ones(4),))
    np.testing.assert_allclose(np.stack(soa_model.friction_slope(rough, list(w))), dfdw, rtol=1e-12)


def test_friction_compensation_adds_the_models_friction_at_the_estimated_joint_rates(params):
    """With the `jacobian` velocity source theta_dot_hat is the measured theta's backward
    difference, so the torque changes by exactly c sign(w)(1 - exp(-r|w|)) + b w (MODEL.md)."""
    from ragnar_jax.params import with_report_friction

    rough = with_report_friction(params)
    step = np.array([1e-4, -3e-4, 2e-3, -5e-5])  # rad per 2 ms cycle: each arm in another regime
    cfg = ControllerConfig(velocity="jacobian")
    off = _one_cycle(rough, cfg, theta_step=step)
    on = _one_cycle(rough, cfg.replace(friction_compensation=True), theta_step=step)
    w = step / 0.002
    f = rough.friction
    expect = (np.asarray(f.coulomb) * np.sign(w) * (1 - np.exp(-float(f.rate) * np.abs(w)))
              + np.asarray(f.viscous) * w)
    np.testing.assert_allclose(on - off, expect, rtol=1e-9, atol=1e-12)
    # a model without friction (the default parameters): the same law, bit for bit
    assert np.array_equal(_one_cycle(params, cfg.replace(friction_compensation=True), theta_step=step),
                          _one_cycle(params, cfg, theta_step=step))


def test_error_feedback_commands_average_to_the_requests(params):
    """With error feedback the drive's rounded commands sum to the law's torques within half a
    step, however long the run; rounding each on its own drifts by a step per cycle here. Where
    nothing is rounded, or with `nearest`, the request is the law's torque."""
    from ragnar_jax import sampled
    from ragnar_jax.controller import init_state, torque_request

    drive = params.drive
    step = sampled.arm_nm_per_permille(drive.rated_torque, drive.belt_ratio)
    tau = jnp.asarray(np.array([[0.4], [-0.3], [0.2], [0.1]]) * step)  # below half a step
    cfg = ControllerConfig(torque_rounding="error_feedback")
    state = init_state(params, jnp.zeros((4, 1)), jnp.zeros((4, 1)))
    sent = []
    for _ in range(50):
        state, request = torque_request(drive, cfg, state, tau, True)
        sent.append(np.asarray(sampled.torque_command(drive, request, True)))
        assert np.all(np.abs(np.asarray(state.command_residual)) <= 0.5 * step + 1e-15)
    total = np.sum(sent, axis=0)
    assert np.all(np.abs(total - 50 * np.asarray(tau)) <= 0.5 * step + 1e-12)
    assert np.all(np.asarray(sampled.torque_command(drive, tau, True)) == 0)  # nearest: nothing sent
    for c, rounded in ((cfg, False), (ControllerConfig(), True)):
        same, request = torque_request(drive, c, state, tau, rounded)
        assert same is state and request is tau


def test_predicted_rate_keeps_the_overshoot_over_the_delay(params):
    """Steps on x, y and phi at 0 and 20 ms of delay, each compensated, ideal sensors: with the
    damping acting on a rate 20 ms late, `predicted` loses 2-3 points of overshoot (a better
    damped step); `predicted_rate` keeps it within a point."""
    from ragnar_jax.simulate import simulate_batch, stack_scenarios, step_scenario

    gains = Gains(np.array([27.8, 25.8, 27.2, 0.395]), np.array([0.67, 0.69, 0.69, 0.64]), "scheduled")
    pose = (-0.07, 0.0, -0.45, 0.0)
    steps = [(0, 0.5), (1, -0.5), (3, 0.04)]
    scn = stack_scenarios([step_scenario(pose, np.eye(4)[a] * w, measurement_delay=d, compensated_delay=d,
                                         max_delay=0.02, duration=1.2, record_every=600)
                           for a, w in steps for d in (0.0, 0.02)])
    change = {}
    for structure in ("predicted", "predicted_rate"):
        run = simulate_batch(params, gains, scn, config=ControllerConfig(structure=structure, cutoff_hz=25.0))
        assert not np.any(np.asarray(run.diverged))
        os_ = [np.asarray(run.dz_max[i, a] if w > 0 else -run.dz_min[i, a]) / (abs(w) / gains.kp[a]) - 1
               for i, (a, w) in enumerate(s for s in steps for _ in (0, 1))]
        change[structure] = np.array(os_[1::2]) - np.array(os_[0::2])
    assert np.all(change["predicted"] < -0.015)
    assert np.all(np.abs(change["predicted_rate"]) < 0.01)
