import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax import metrics
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.simulate import Status, simulate, simulate_batch, stack_scenarios, step_scenario
from ragnar_jax.sweep import precompile, product, sweep

HOME = np.array([0.0, 0.0, -0.45, 0.0])
POSE = np.array([0.1, -0.1, -0.4, 0.1])
GAINS = Gains(np.array([12.0, 8.0, 4.0, 0.25]), np.full(4, 0.69), "mass")


def test_zero_wrench_holds_the_reference(params):
    for pose in (HOME, POSE):
        tr = simulate(params, GAINS, step_scenario(pose, **SHORT))
        assert int(tr.status) == Status.OK
        assert np.abs(np.asarray(tr.pose) - pose).max() <= 1e-9


@pytest.mark.parametrize("axis", range(4))
def test_each_axis_settles_to_wrench_over_kp(params, axis):
    w = np.zeros(4)
    w[axis] = [0.2, -0.2, -0.2, 0.01][axis]
    tr = simulate(params, GAINS, step_scenario(HOME, w, duration=6.0, record_every=10))
    target = w[axis] / GAINS.kp[axis]
    dz = np.asarray(tr.final_pose - HOME)
    assert abs(dz[axis] / target - 1) <= 0.005
    info = metrics.step_info(tr.t, np.asarray(tr.pose[:, axis] - HOME[axis]), target)
    assert bool(info.settled) and 0.0 < float(info.overshoot) < 0.2


# one set of static settings for most tests, so they share one compiled simulation
SHORT = dict(duration=0.4, record_every=1, max_delay=0.01)


def test_measurement_delay_of_k_periods_is_a_k_sample_shift(params):
    w = np.array([0.2, 0.0, 0.0, 0.0])
    for k in (0, 1, 3):
        tr = simulate(params, GAINS, step_scenario(POSE, w, measurement_delay=k * 2e-3, **SHORT))
        est, pose = np.asarray(tr.pose_estimate), np.asarray(tr.pose)
        # the estimate made at t_r is the FK of theta(t_r - k T_c): the pose k samples back
        np.testing.assert_allclose(est[k:], pose[: len(pose) - k], atol=1e-11)
        assert np.abs(est[k + 1:] - pose[: len(pose) - k - 1]).max() > 1e-6  # not any shift


def test_delay_changes_the_response_and_is_differentiable(params):
    w = np.array([0.2, 0.0, 0.0, 0.0])

    base = step_scenario(HOME, w, **SHORT)

    def os_x(delay):
        tr = simulate(params, GAINS, base.replace(measurement_delay=delay))
        return tr.dz_max[0] / (0.2 / 12.0) - 1.0

    d0 = 0.0035  # between samples: interpolated
    grad = float(jax.jacfwd(os_x)(d0))  # forward mode: memory independent of the horizon
    fd = (float(os_x(d0 + 1e-6)) - float(os_x(d0 - 1e-6))) / 2e-6
    assert np.isfinite(grad) and grad > 0  # delay adds overshoot
    np.testing.assert_allclose(grad, fd, rtol=1e-3)


def test_quantisation_and_saturation(params):
    from ragnar_jax import sampled

    step = float(sampled.arm_nm_per_permille(params.drive.rated_torque, params.drive.belt_ratio))
    assert abs(step - 0.015) < 1e-12  # 3.5 mN m at the motor, 15 mN m at the arm
    limit = float(rj.arm_torque_limit(params))
    tau = jnp.array([[0.0074], [0.0076], [20.0], [-20.0]])
    out = np.asarray(sampled.torque_command(params.drive, tau, True))[:, 0]
    np.testing.assert_allclose(out, [0.0, step, limit, -limit], atol=1e-15)
    cpr = float(sampled.counts_per_arm_rad(params.drive.counts_per_rev, params.drive.belt_ratio))
    theta = jnp.array([[0.1], [-0.2], [1.0], [1e-5]])
    q = np.asarray(sampled.encoder_theta(params.drive, theta, True))
    assert np.allclose(q * cpr, np.round(q * cpr)) and np.abs(q - np.asarray(theta)).max() <= 0.5 / cpr
    # in a quantised run every command is a whole number of per-mille steps within the limit
    s = step_scenario(POSE, [0.2, -0.2, -0.2, 0.0], duration=0.4, quantise=True)
    tr = simulate(params, GAINS, s)
    counts = np.asarray(tr.tau) / step
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    assert np.abs(np.asarray(tr.tau)).max() <= limit + 1e-12


def test_straight_through_rounding_has_the_exact_values_and_a_unit_tangent(params):
    """The training surrogate of quantisation: the same values as jnp.round (so a quantised
    run is the same run), the input's tangent instead of 0 (so forward-mode gradients pass)."""
    from ragnar_jax import sampled

    x = jnp.asarray(np.concatenate([np.random.default_rng(0).normal(0, 300, 1000),
                                    [-2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 1e6 + 0.5]]))
    st = sampled.round_straight_through
    np.testing.assert_array_equal(np.asarray(st(x)), np.asarray(jnp.round(x)))
    _, tan = jax.jvp(st, (x,), (jnp.ones_like(x),))
    np.testing.assert_array_equal(np.asarray(tan), 1.0)
    _, tan0 = jax.jvp(jnp.round, (x,), (jnp.ones_like(x),))
    assert not np.any(np.asarray(tan0))  # what the surrogate replaces
    tau = jnp.array([[0.0074], [0.0076], [20.0], [-3.3]])
    drive = params.drive
    np.testing.assert_array_equal(np.asarray(sampled.torque_command(drive, tau, True, True)),
                                  np.asarray(sampled.torque_command(drive, tau, True)))
    theta = jnp.array([[0.1], [-0.2], [1.0], [1e-5]])
    np.testing.assert_array_equal(np.asarray(sampled.encoder_theta(drive, theta, True, True)),
                                  np.asarray(sampled.encoder_theta(drive, theta, True)))
    # a whole quantised closed loop (test_quantisation_and_saturation's): the same trajectory,
    # bit for bit on any CPU, as both compile to the same program (straight_through changes only
    # the tangent rule, and no tangent is asked for)
    s = step_scenario(POSE, [0.2, -0.2, -0.2, 0.0], duration=0.4, quantise=True)
    exact = simulate(params, GAINS, s)
    surrogate = simulate(params, GAINS, s.replace(straight_through=True))
    for a, b in zip(exact, surrogate):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_rounding_per_scenario_runs_each_chain_as_its_own_sweep_would(params):
    """Scenario.quantised: one batch where some rows round and some run ideal sensors gives
    each row the run its own chain gives (with the residual-carrying torque rounding, a
    delay line and the velocity filter, every place the chain rounds)."""
    cfg = ControllerConfig(structure="predicted_rate", cutoff_hz=25.0,
                           torque_rounding="error_feedback")
    kw = dict(duration=0.3, measurement_delay=0.004, max_delay=0.006, compensated_delay=0.004)
    rows = [step_scenario(q, [0.2, -0.2, -0.2, 0.02], **kw) for q in (POSE, HOME, POSE)]
    quantised = stack_scenarios(rows).replace(quantise=True)
    ideal = quantised.replace(quantise=False)
    mixed = quantised.replace(quantised=np.array([True, False, False]))
    got = simulate_batch(params, GAINS, mixed.check(), config=cfg)
    want_q = simulate_batch(params, GAINS, quantised, config=cfg)
    want_i = simulate_batch(params, GAINS, ideal, config=cfg)
    assert not np.allclose(np.asarray(want_q.pose[0]), np.asarray(want_i.pose[0]), atol=1e-7)
    # Two programs, so their last bits may differ; that could flip a count and part the rounded
    # runs, but no rounding here comes near a half step: gravity moved by 1e-8 flips none, 1e-7
    # the first. So equal up to float64 rounding on any CPU.
    for name in ("pose", "tau", "dz_max", "final_pose"):
        g = np.asarray(getattr(got, name))
        np.testing.assert_allclose(g[0], np.asarray(getattr(want_q, name))[0], rtol=1e-9,
                                   atol=1e-12)
        np.testing.assert_allclose(g[1:], np.asarray(getattr(want_i, name))[1:], rtol=1e-9,
                                   atol=1e-12)
    from ragnar_jax import sampled

    step = float(sampled.arm_nm_per_permille(params.drive.rated_torque, params.drive.belt_ratio))
    counts = np.asarray(got.tau) / step
    np.testing.assert_allclose(counts[0], np.round(counts[0]), atol=1e-9)  # the rounded row
    assert not np.allclose(counts[1], np.round(counts[1]), atol=1e-6)
    with pytest.raises(ValueError, match="quantise is off"):
        ideal.replace(quantised=np.array([True, False, False])).check()
    with pytest.raises(ValueError, match=r"expected shape \(3,\)"):
        quantised.replace(quantised=np.array([True, False])).check()


def test_seed_tangents_is_the_identity_and_passes_every_tangent():
    """batching.seed_tangents: the value, the tangents it was given (zeros where a leaf had
    none, an integer leaf's float0), and reverse mode through it."""
    from ragnar_jax.batching import seed_tangents

    def f(a):
        out = seed_tangents((jnp.zeros(3), jnp.zeros((), jnp.int32), 2.0 * a), a)
        return out[0] + out[2], out[1]

    (value, count), (tangent, _) = jax.jvp(f, (1.5,), (1.0,))
    np.testing.assert_array_equal(np.asarray(value), 3.0)
    np.testing.assert_array_equal(np.asarray(tangent), 2.0)
    assert int(count) == 0
    assert float(jax.grad(lambda a: seed_tangents(a * a, a))(3.0)) == 6.0


def test_known_unstable_case_is_flagged_not_nan(params):
    """MODEL.md section 5: the listing law, kp = (12, 8, 4, 4), zeta 0.8, 2 ms, no delay."""
    s = step_scenario(POSE, 0.2 * np.array([1.0, -1.0, -1.0, 1.0]), duration=2.0)
    bad = simulate(params, Gains(np.array([12.0, 8, 4, 4]), np.full(4, 0.8), "listing"), s)
    assert bool(bad.diverged) and int(bad.status) != Status.OK and float(bad.t_diverged) < 2.0
    for leaf in bad[1:]:
        assert np.all(np.isfinite(np.asarray(leaf)[np.isfinite(np.asarray(leaf))]))
    assert np.all(np.isfinite(bad.pose)) and np.all(np.isfinite(bad.tau))
    assert np.abs(np.asarray(bad.tau)).max() <= float(rj.arm_torque_limit(params)) + 1e-12
    good = simulate(params, Gains.report(), s)
    assert not bool(good.diverged)


def _scenarios():
    w = np.array([[0.2, 0, 0, 0], [0, -0.2, 0, 0], [0, 0, -0.2, 0], [0, 0, 0, 0.01]])
    poses = np.array([HOME, POSE, [0.0, 0.1, -0.4, -0.1], [0.05, 0.0, -0.35, 0.0]])
    return [step_scenario(p, wi, measurement_delay=d, **SHORT)
            for p, wi, d in zip(poses, w, (0.0, 0.002, 0.0031, 0.004))]


def test_vmap_and_batch_equal_the_loop(params):
    scen = _scenarios()
    loop = [simulate(params, GAINS, s) for s in scen]
    stacked = stack_scenarios(scen)
    batch = simulate_batch(params, GAINS, stacked)
    vm = jax.vmap(lambda s: simulate(params, GAINS, s))(stacked)
    for i, one in enumerate(loop):
        for name in ("pose", "pose_estimate", "dz_max", "final_pose", "status"):
            a = np.asarray(getattr(one, name))
            np.testing.assert_allclose(np.asarray(getattr(batch, name))[i], a, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(np.asarray(getattr(vm, name))[i], a, rtol=1e-12, atol=1e-12)
        # tau differentiates the pose estimate over one period (x 1/T_c) and goes through J^T,
        # so the last-bit differences of vectorised and scalar code show up about 1e3 larger
        np.testing.assert_allclose(np.asarray(batch.tau)[i], one.tau, rtol=0, atol=1e-9)


def test_sweep_chunks_and_pads(params):
    stacked = stack_scenarios(_scenarios()[:3])
    full = simulate_batch(params, GAINS, stacked)
    chunked = sweep(params, GAINS, stacked, chunk=2, progress=False)
    np.testing.assert_allclose(chunked.pose, full.pose, rtol=1e-12, atol=1e-12)
    g, s = product(Gains(np.stack([GAINS.kp, 2 * GAINS.kp]), np.stack([GAINS.zeta] * 2), "mass"),
                   stacked)
    both = sweep(params, g, s, progress=False)
    assert both.pose.shape[0] == 6
    np.testing.assert_allclose(both.pose[:3], full.pose, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="rows for"):
        sweep(params, Gains(np.ones((2, 4)), np.ones((2, 4))), stacked)


_COMPILE_EVENTS: list = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: _COMPILE_EVENTS.append(name) if name.startswith("/jax/core/compile/")
    else None)


def test_precompile_leaves_the_sweep_nothing_to_compile(params):
    # a duration no other test uses, so the first trace of this shape is precompile's
    def scenarios(poses, w):
        return stack_scenarios([step_scenario(q, w, duration=0.038) for q in poses])

    _COMPILE_EVENTS.clear()
    precompile(params, GAINS, scenarios([HOME, POSE, HOME], [0.2, 0.0, 0.0, 0.0]), chunk=2)
    assert "/jax/core/compile/jaxpr_trace_duration" in _COMPILE_EVENTS
    # other values of the same shapes: the sweep traces and compiles nothing
    other = scenarios([POSE, HOME, POSE], [0.0, -0.2, 0.1, 0.0])
    gains = Gains(2 * GAINS.kp, np.full(4, 0.5), GAINS.damping_law)
    _COMPILE_EVENTS.clear()
    got = sweep(params, gains, other, chunk=2, progress=False)
    assert _COMPILE_EVENTS == []
    want = simulate_batch(params, gains, other)
    np.testing.assert_allclose(got.pose, np.asarray(want.pose), rtol=1e-12, atol=1e-12)


SHARD_SCRIPT = r"""
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
assert jax.device_count() == 2, jax.devices()
import ragnar_jax as rj
from ragnar_jax.controller import Gains
from ragnar_jax.simulate import simulate_batch, stack_scenarios, step_scenario
from ragnar_jax.sweep import sweep
p = rj.default_params()
poses = np.array([[0.0, 0.0, -0.45, 0.0], [0.1, -0.1, -0.4, 0.1], [0.0, 0.1, -0.4, -0.1]])
s = stack_scenarios([step_scenario(q, [0.2, -0.2, 0.0, 0.0], duration=0.2) for q in poses])
g = Gains(np.array([12.0, 8.0, 4.0, 0.25]), np.full(4, 0.69), "mass")
a = sweep(p, g, s, progress=False)
b = simulate_batch(p, g, s)
assert np.array_equal(a.status, np.asarray(b.status))
np.testing.assert_allclose(a.pose, np.asarray(b.pose), rtol=1e-12, atol=1e-13)
print("sharded ok")
"""


def test_two_device_sharded_sweep_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "sharded ok" in out.stdout


@pytest.mark.parametrize("law", ["mass", "modal"])
def test_gradients_of_overshoot_match_finite_differences(params, law):
    w = np.array([0.2, 0.0, 0.0, 0.0])
    s = step_scenario(HOME, w, duration=2.0, record_every=10)

    def os_x(kp_x, zeta_x):
        zeta = (jnp.full(4, 1.0) * zeta_x if law == "modal"  # the modal law takes one zeta
                else jnp.array([1.0, 0, 0, 0]) * zeta_x + jnp.array([0.0, 0.69, 0.69, 0.69]))
        g = Gains(jnp.array([1.0, 0, 0, 0]) * kp_x + jnp.array([0.0, 8, 4, 0.25]), zeta, law)
        tr = simulate(params, g, s)
        return metrics.overshoot(tr.pose[:, 0] - HOME[0], 0.2 / kp_x)

    x0 = (12.0, 0.5)
    grads = jax.jacfwd(os_x, argnums=(0, 1))(*x0)
    for i, h in enumerate((1e-4, 1e-6)):
        up = list(x0)
        dn = list(x0)
        up[i] += h
        dn[i] -= h
        fd = (float(os_x(*up)) - float(os_x(*dn))) / (2 * h)
        assert np.isfinite(float(grads[i]))
        np.testing.assert_allclose(float(grads[i]), fd, rtol=1e-4)


def test_bad_inputs_are_value_errors(params):
    with pytest.raises(ValueError, match="kp: expected values > 0"):
        Gains(np.array([12.0, -8, 4, 4]), np.full(4, 0.8))
    with pytest.raises(ValueError, match="zeta: expected finite"):
        Gains(np.full(4, 1.0), np.array([0.8, np.nan, 0.8, 0.8]))
    with pytest.raises(ValueError, match="damping_law must be one of"):
        Gains(np.full(4, 1.0), np.full(4, 0.8), "critical")
    with pytest.raises(ValueError, match="modal law takes one damping ratio"):
        Gains(np.full(4, 1.0), np.array([0.5, 0.6, 0.7, 0.8]), "modal")
    with pytest.raises(ValueError, match="whole multiple of dt"):
        step_scenario(HOME, control_period=2.5e-3)
    with pytest.raises(ValueError, match="exceeds max_delay"):
        step_scenario(HOME, measurement_delay=0.01, max_delay=0.005)
    # a float32 delay equal to max_delay is float32(0.004) = 0.0040000002: not "beyond" it
    as_f32 = step_scenario(HOME, max_delay=0.004).replace(measurement_delay=np.float32(0.004))
    assert as_f32.check() is as_f32
    with pytest.raises(ValueError, match="exceeds max_delay"):
        as_f32.replace(measurement_delay=np.float32(0.00401)).check()
    with pytest.raises(ValueError, match="start_pose: expected finite"):
        step_scenario([0.0, np.nan, -0.4, 0.0])
    with pytest.raises(ValueError, match="velocity must be one of"):
        ControllerConfig(velocity="kalman")


def test_controller_options_run(params):
    s = step_scenario(POSE, [0.2, 0.0, 0.0, 0.0], **SHORT)
    for cfg in (ControllerConfig(velocity="jacobian"), ControllerConfig(cutoff_hz=100.0)):
        tr = simulate(params, GAINS, s, config=cfg)
        assert not bool(tr.diverged)
    mismatch = params._replace(inertia=params.inertia._replace(effector_mass=np.float64(0.2)))
    tr = simulate(params, GAINS, step_scenario(POSE, **SHORT), controller_params=mismatch)
    assert np.abs(np.asarray(tr.final_pose) - POSE).max() > 1e-4  # wrong gravity model sags


def test_float32_sweep_is_single_precision_throughout_and_close(params):
    stacked = stack_scenarios(_scenarios())
    ref = simulate_batch(params, GAINS, stacked)
    f32 = sweep(params, GAINS, stacked, dtype=np.float32, progress=False)
    assert f32.pose.dtype == np.float32 and f32.tau.dtype == np.float32
    np.testing.assert_array_equal(f32.status, np.asarray(ref.status))
    os64 = np.asarray(ref.dz_max)[:, 0] / (0.2 / 12.0)
    os32 = f32.dz_max[:, 0] / (0.2 / 12.0)
    np.testing.assert_allclose(os32[0], os64[0], atol=1e-3)  # the x step: 0.1 point
    np.testing.assert_allclose(f32.pose, np.asarray(ref.pose), atol=2e-5)


def test_frictionless_plants_skip_the_friction_terms_exactly(params):
    """`has_friction` is False only for concrete zero coefficients; leaving the terms out of
    such a plant changes nothing."""
    from ragnar_jax.integrate import has_friction
    from ragnar_jax.simulate import closed_loop_jit

    assert not has_friction(params)
    assert has_friction(rj.params.with_report_friction(params))
    scn = step_scenario(POSE, (0.2, 0.0, 0.0, 0.0), duration=0.1, measurement_delay=0.004)
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], scn)
    g1 = Gains(GAINS.kp[None], GAINS.zeta[None], GAINS.damping_law)
    with_terms = closed_loop_jit(params, params, g1, one, ControllerConfig(), True)
    without = closed_loop_jit(params, params, g1, one, ControllerConfig(), False)
    # two programs, the same arithmetic but for terms that add 0: equal up to rounding (bit for
    # bit on this CPU); the friction itself moves the pose by 1e-3
    np.testing.assert_allclose(np.asarray(without.pose), np.asarray(with_terms.pose), rtol=0,
                               atol=1e-12)
    rough = simulate(rj.params.with_report_friction(params), GAINS, scn)
    assert np.abs(np.asarray(rough.pose) - np.asarray(without.pose[0])).max() > 1e-6
