"""Tests for ragnar_jax.metrics against closed-form second-order step responses."""

import jax

jax.config.update("jax_enable_x64", True)

import math  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ragnar_jax import metrics  # noqa: E402

WN = 10.0  # rad/s
TARGET = 2e-3  # m, a 2 mm static deflection


def second_order(t, target, zeta, wn=WN):
    """Closed-form underdamped unit-DC-gain step response scaled by target."""
    wd = wn * math.sqrt(1.0 - zeta**2)
    env = np.exp(-zeta * wn * t)
    return target * (1.0 - env * (np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t)))


def analytic_overshoot(zeta):
    return math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2))


def brute_settling(t, dz, target, band):
    """Reference: walk back from the end while inside the band."""
    tol = band * abs(target)
    if not abs(dz[-1] - target) <= tol:
        return math.inf
    k = len(dz) - 1
    while k > 0 and abs(dz[k - 1] - target) <= tol:
        k -= 1
    return t[k] - t[0]


T_FINE = np.linspace(0.0, 6.0, 60001)  # dt = 1e-4 s
ZETAS = [0.1, 0.3, 0.5, 0.7]


@pytest.mark.parametrize("zeta", ZETAS)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_overshoot_matches_closed_form(zeta, sign):
    target = sign * TARGET
    dz = second_order(T_FINE, target, zeta)
    os_ = float(metrics.overshoot(dz, target))
    assert abs(os_ - analytic_overshoot(zeta)) < 1e-4
    info = metrics.step_info(T_FINE, dz, target)
    assert float(info.overshoot) == pytest.approx(os_)
    assert float(info.peak) == pytest.approx(TARGET * (1 + analytic_overshoot(zeta)), rel=1e-4)
    assert float(info.peak) > 0  # peak is along the step, whatever its sign


def test_negative_target_is_mirror_image():
    dz = second_order(T_FINE, TARGET, 0.3)
    pos = metrics.step_info(T_FINE, dz, TARGET)
    neg = metrics.step_info(T_FINE, -dz, -TARGET)
    assert float(neg.overshoot) == pytest.approx(float(pos.overshoot), abs=1e-12)
    assert float(neg.settling_time) == float(pos.settling_time)
    assert bool(neg.settled) and bool(pos.settled)
    # steady-state error is signed in axis coordinates: mirrored data flips it
    assert float(neg.steady_state_error) == pytest.approx(-float(pos.steady_state_error), abs=1e-12)
    assert float(metrics.soft_overshoot(-dz, -TARGET)) == pytest.approx(
        float(metrics.soft_overshoot(dz, TARGET)), abs=1e-12
    )
    # a response entirely against the step direction peaks at its start value 0
    assert float(metrics.overshoot(dz, -TARGET)) == -1.0


def test_overshoot_negative_when_target_never_reached():
    dz = 0.9 * TARGET * (1 - np.exp(-20 * T_FINE))  # first order, stops at 90 %
    assert float(metrics.overshoot(dz, TARGET)) == pytest.approx(0.9 * (1 - math.exp(-120)) - 1)


@pytest.mark.parametrize("zeta", ZETAS)
def test_settling_time_envelope_and_brute_force(zeta):
    band = 0.02
    dz = second_order(T_FINE, TARGET, zeta)
    ts = float(metrics.settling_time(T_FINE, dz, TARGET, band))
    assert ts == pytest.approx(brute_settling(T_FINE, dz, TARGET, band), abs=0)
    # Peaks of |error| sit at k*pi/wd with height exp(-zeta*wn*t); the error
    # is inside the envelope exp(-zeta*wn*t)/sqrt(1 - zeta^2).
    wd = WN * math.sqrt(1 - zeta**2)
    tau = math.log(1 / band) / (zeta * WN)
    tau_env = math.log(1 / (band * math.sqrt(1 - zeta**2))) / (zeta * WN)
    dt = T_FINE[1] - T_FINE[0]
    assert tau - math.pi / wd <= ts <= min(tau_env, tau + math.pi / wd) + dt
    # the classic 4/(zeta*wn) rule is within a half period as well
    assert abs(ts - 4 / (zeta * WN)) < math.pi / wd + 0.1 / (zeta * WN)


def test_settling_time_brute_force_random_and_edge_cases():
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 300)
    for _ in range(30):
        band = float(rng.uniform(0.01, 0.2))
        target = float(rng.choice([-1, 1]) * rng.uniform(0.1, 2.0))
        noise = rng.normal(0, 1, t.size) * np.exp(-rng.uniform(0, 10) * t)
        dz = target * (1 + 0.1 * noise)
        got = float(metrics.settling_time(t, dz, target, band))
        ref = brute_settling(t, dz, target, band)
        assert got == ref
        # in the sharp limit the surrogate is the exact one (record length if unsettled)
        soft = float(metrics.soft_settling_time(t, dz, target, band, sharpness=1e9))
        assert soft == pytest.approx(min(ref, t[-1] - t[0]), abs=1e-12)
    # always inside -> 0; last sample outside -> inf; NaN at the end -> inf
    assert float(metrics.settling_time(t, np.full(t.size, 1.0), 1.0)) == 0.0
    out = np.ones(t.size)
    out[-1] = 1.5
    assert math.isinf(float(metrics.settling_time(t, out, 1.0)))
    out[-1] = np.nan
    assert math.isinf(float(metrics.settling_time(t, out, 1.0)))
    # time is measured from t[0]
    assert float(metrics.settling_time(t + 100.0, dz, target, band)) == pytest.approx(
        brute_settling(t, dz, target, band)
    )


def test_not_settled_within_record():
    dz = second_order(T_FINE, TARGET, 0.01)  # 4/(zeta*wn) = 40 s >> 6 s record
    info = metrics.step_info(T_FINE, dz, TARGET)
    assert not bool(info.settled)
    assert math.isinf(float(info.settling_time))
    soft = float(metrics.soft_settling_time(T_FINE, dz, TARGET))
    assert soft == pytest.approx(T_FINE[-1] - T_FINE[0], rel=1e-3)  # saturates at record length


def test_soft_overshoot_approaches_exact():
    dz = second_order(T_FINE, TARGET, 0.3)
    exact = float(metrics.overshoot(dz, TARGET))
    errs = []
    for temp in [1e-2, 1e-3, 1e-4, 1e-5]:
        soft = float(metrics.soft_overshoot(dz, TARGET, temperature=temp))
        assert 0.0 <= soft - exact <= temp * math.log(dz.size) + 1e-15
        errs.append((soft - exact) / exact)
    assert all(a > b for a, b in zip(errs, errs[1:]))
    assert errs[1] < 0.02 and errs[-1] < 1e-4


def test_soft_overshoot_gradients_match_finite_differences():
    t = np.linspace(0.0, 1.0, 200)
    rng = np.random.default_rng(1)
    dz = second_order(t, TARGET, 0.3) + 1e-5 * rng.normal(size=t.size)
    temp = 1e-2
    f = lambda d, w: metrics.soft_overshoot(d, w, temperature=temp)  # noqa: E731
    g_dz, g_w = jax.jit(jax.grad(f, argnums=(0, 1)))(dz, TARGET)
    assert np.all(np.isfinite(g_dz)) and np.isfinite(g_w)
    # soft-max weights: s/|target| times a softmax that sums to one
    assert float(jnp.sum(g_dz)) == pytest.approx(1 / TARGET, rel=1e-9)
    v = rng.normal(size=t.size) * 1e-5
    h = 1e-3
    fd = (float(f(dz + h * v, TARGET)) - float(f(dz - h * v, TARGET))) / (2 * h)
    assert float(jnp.dot(g_dz, v)) == pytest.approx(fd, rel=1e-6)
    hw = 1e-9
    fd_w = (float(f(dz, TARGET + hw)) - float(f(dz, TARGET - hw))) / (2 * hw)
    assert float(g_w) == pytest.approx(fd_w, rel=1e-6)


def test_soft_settling_time_approaches_exact():
    zeta = 0.25
    dz = second_order(T_FINE, TARGET, zeta)
    exact = float(metrics.settling_time(T_FINE, dz, TARGET))
    dt = T_FINE[1] - T_FINE[0]
    errs = []
    for sharp in [3.0, 10.0, 30.0, 100.0, 1e3, 1e4, 1e6]:
        soft = float(metrics.soft_settling_time(T_FINE, dz, TARGET, sharpness=sharp))
        assert 0.0 <= soft <= T_FINE[-1] - T_FINE[0]
        errs.append(abs(soft - exact))
    # shrinks with sharpness until it reaches the sampling resolution of the exact one
    assert all(a > b for a, b in zip(errs[:4], errs[1:4]))
    assert errs[1] / exact < 0.05 and errs[3] / exact < 1e-4
    assert max(errs[3:]) < dt and errs[-1] < 1e-9


def test_soft_settling_time_gradients_finite():
    t = np.linspace(0.0, 2.0, 400)
    dz = second_order(t, TARGET, 0.3)
    grad = jax.jit(jax.grad(metrics.soft_settling_time, argnums=(1, 2)))
    g_dz, g_w = grad(t, dz, TARGET)
    assert np.all(np.isfinite(g_dz)) and np.isfinite(g_w)
    assert float(jnp.max(jnp.abs(g_dz))) > 0  # it actually carries a signal
    # a NaN sample must not poison the gradient of the other samples
    bad = dz.copy()
    bad[10] = np.nan
    g_bad, _ = grad(t, bad, TARGET)
    assert np.all(np.isfinite(g_bad))
    assert float(metrics.soft_settling_time(t, bad, TARGET)) >= float(
        metrics.soft_settling_time(t, dz, TARGET)
    )


def test_batching_equals_loop_and_jit_vmap():
    t = T_FINE
    zetas = np.array([[0.1, 0.3, 0.5], [0.2, 0.4, 0.7]])
    targets = np.array([[1e-3, -2e-3, 5e-4], [-1e-3, 3e-3, 2e-3]])
    dz = np.stack(
        [np.stack([second_order(t, w, z) for w, z in zip(wr, zr)]) for wr, zr in zip(targets, zetas)]
    )
    assert dz.shape == (2, 3, t.size)
    batched = metrics.step_info(t, dz, targets)
    vmapped = jax.vmap(jax.vmap(metrics.step_info, (None, 0, 0)), (None, 0, 0))(t, dz, targets)
    soft_b = metrics.soft_settling_time(t, dz, targets)
    softo_b = metrics.soft_overshoot(dz, targets)
    for i in range(2):
        for j in range(3):
            w = float(targets[i, j])
            one = metrics.step_info(t, dz[i, j], w)
            for name in metrics.StepInfo._fields:
                for res in (batched, vmapped):
                    assert np.asarray(getattr(res, name))[i, j] == pytest.approx(float(getattr(one, name)))
            assert float(soft_b[i, j]) == pytest.approx(float(metrics.soft_settling_time(t, dz[i, j], w)))
            assert float(softo_b[i, j]) == pytest.approx(float(metrics.soft_overshoot(dz[i, j], w)))
    assert np.all(np.asarray(batched.settled))


def test_steady_state_error_known_offset():
    dz = second_order(T_FINE, TARGET, 0.3) * 1.03  # settles 3 % above the target
    assert float(metrics.steady_state_error(dz, TARGET)) == pytest.approx(0.03, abs=1e-6)
    # negative step that falls 5 % short: mean - target = +0.05*|target|
    dz_neg = second_order(T_FINE, -TARGET, 0.3) * 0.95
    assert float(metrics.steady_state_error(dz_neg, -TARGET)) == pytest.approx(0.05, abs=1e-6)
    # tail selects samples: only the last 10 % carry the offset
    x = np.zeros(100)
    x[-10:] = 1.2
    assert float(metrics.steady_state_error(x, 1.0, tail=0.1)) == pytest.approx(0.2)
    assert float(metrics.steady_state_error(x, 1.0, tail=0.2)) == pytest.approx(-0.4)
    assert float(metrics.steady_state_error(x, 1.0, tail=0.0)) == pytest.approx(0.2)  # >= 1 sample


def test_peak_torque_ratio_hand_built():
    tau = np.zeros((2, 5, 4))
    tau[0, 3, 2] = -3.0
    tau[1, 1, 0] = 1.0
    tau[1, 4, 3] = 0.5
    np.testing.assert_allclose(metrics.peak_torque_ratio(tau, 2.0), [1.5, 0.5])
    limit = np.array([0.5, 1.0, 6.0, 0.25])
    np.testing.assert_allclose(metrics.peak_torque_ratio(tau, limit), [0.5, 2.0])
    for temp in [1e-2, 1e-3]:
        soft = np.asarray(metrics.soft_peak_torque_ratio(tau, limit, temperature=temp))
        assert np.all(soft >= [0.5, 2.0]) and np.all(soft <= np.array([0.5, 2.0]) + temp * math.log(20))
    g = jax.grad(lambda x: metrics.soft_peak_torque_ratio(x, limit)[0])(jnp.asarray(tau))
    assert np.all(np.isfinite(g)) and float(g[0, 3, 2]) == pytest.approx(-1 / 6.0, rel=1e-6)


def test_diverged_hand_built():
    x = np.zeros((3, 10))
    x[1, 4] = np.nan
    x[2, 9] = -np.inf
    assert list(np.asarray(metrics.diverged(x))) == [False, True, True]
    traj = np.zeros((2, 10, 4))
    traj[1, 2, 3] = np.inf
    assert list(np.asarray(metrics.diverged(traj, ndim=2))) == [False, True]
    y = np.zeros((3, 10))
    y[0, 0] = 5.0
    assert list(np.asarray(metrics.diverged(y, bound=1.0))) == [True, False, False]
    assert list(np.asarray(metrics.diverged(y, flag=np.array([False, False, True])))) == [False, False, True]
    assert bool(jax.jit(metrics.diverged)(x[1]))


def test_zero_target_gives_finite_values():
    t = T_FINE
    dz = 1e-3 * np.sin(t)
    for val in [
        metrics.overshoot(dz, 0.0),
        metrics.soft_overshoot(dz, 0.0),
        metrics.steady_state_error(dz, 0.0),
        metrics.soft_settling_time(t, dz, 0.0),
    ]:
        assert np.isfinite(float(val))
    assert not math.isnan(float(metrics.settling_time(t, dz, 0.0)))
    g = jax.grad(metrics.soft_overshoot, argnums=(0, 1))(dz[:200], 0.0)
    assert all(np.all(np.isfinite(x)) for x in g)
