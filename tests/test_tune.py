"""design.tune: the gradient-based gain design."""

import numpy as np

from design.spec import TuneSpec, closed_form_zeta
from design.tune import (heldout_set, metrics_on_set, sample_poses, scenario_set, smallest_load,
                         training_set, tune)
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.simulate import closed_loop_jit

HOME = np.array([0.0, 0.0, -0.45, 0.0])

# a spec CI can afford: 1 pose x 2 delays x 2 axes, 0.2 s, 2 steps, the deployed chain
SMALL = dict(poses=1, heldout_poses=1, delays_s=(0.0, 0.004), axes=(0, 3), horizon_s=0.2,
             steps=2, kp_init=(12.0, 8.0, 4.0, 0.05), load_scales=(0.5,), load_poses=1)


def test_tiny_spec_finds_the_closed_form_zeta(params):
    """One pose (home), no delay, the x axis (coupled to z by M_xz / sqrt(M_xx M_zz) = 0.006
    only), ideal sensors: the second-order answer for the target overshoot, using the apparent
    mass of the model, is the zeta the tune looks for (the `scheduled` law, kv = 2 zeta
    sqrt(kp M_xx(z_hat)), makes zeta the true damping ratio there), and the tune comes to it.

    The loss is about 2 |overshoot - target|, a V: Adam circles its minimum in steps that cross
    the root (8e-3 of zeta at the last crossing), and tune returns the best iterate, as near the
    root as one happened to land. So the model is checked at the closed-form zeta itself (scored
    beside the training as the baseline), and the optimiser to half such a crossing step."""
    target = 0.08
    spec = TuneSpec(damping_law="scheduled", controller="estimate", quantise=False,
                    velocity_cutoff_hz=None, delay_mismatch_s=0.0, poses=1, heldout_poses=1,
                    box_lower=tuple(HOME - 1e-9), box_upper=tuple(HOME + 1e-9),
                    serial_margin=0.0, parallel_margin=0.0,
                    delays_s=(0.0,), axes=(0,), wrench=(0.02, 0.2, 0.2, 0.01),
                    max_deflection=(0.02, 0.05, 0.05, 0.05), target_overshoot=(target,) * 4,
                    kp_init=(48.0, 8.0, 4.0, 0.25), kp_max=(60.0, 60.0, 60.0, 1.0),
                    kp_free=(False,) * 4, horizon_s=0.66, dt=2e-4, control_period_s=2e-4,
                    zeta_init=(0.5,) * 4, steps=30, learning_rate=0.3, patience=30,
                    temperature=1e-3, precision="float64")
    closed = Gains(np.asarray(spec.kp_init), np.full(4, closed_form_zeta(target)), "scheduled")
    res = tune(params, spec, progress=False, load_search=False,
               baseline=(closed, spec.controller_config()))
    # 5e-4 of overshoot is 1e-3 of zeta (d overshoot / d zeta = -0.53); measured 1.2e-4
    assert abs(res.baseline_metrics["overshoot"][0] - target) < 5e-4
    zeta = float(res.gains.zeta[0])
    assert abs(zeta - closed_form_zeta(target)) <= 5e-3, (zeta, closed_form_zeta(target))
    assert abs(res.train_metrics["overshoot"][0] - target) <= 3e-3  # 0.53 x 5e-3


def test_same_seed_same_gains_and_heldout_is_new(params):
    from design.tune import loss_and_gradient

    spec = TuneSpec(**SMALL)
    before, sweeps = loss_and_gradient._cache_size(), closed_loop_jit._cache_size()
    a = tune(params, spec, progress=False)
    compiled = loss_and_gradient._cache_size()
    # the held-out check (the deployed chain, ideal sensors, the delay mismatch, the training
    # poses and the load search) is one program
    assert closed_loop_jit._cache_size() - sweeps <= 1
    b = tune(params, spec, progress=False, baseline=(Gains.report(), ControllerConfig()))
    assert compiled - before <= 1 and loss_and_gradient._cache_size() == compiled  # compiled once
    # the baseline, scored beside the training, is the report's gains on the same held-out runs
    assert a.baseline_metrics is None
    want = metrics_on_set(params, Gains.report(), b.heldout, spec, ControllerConfig())
    np.testing.assert_array_equal(b.baseline_metrics["overshoot"], want["overshoot"])
    assert b.baseline_metrics["worst_abs_error"] == want["worst_abs_error"]
    np.testing.assert_array_equal(a.gains.kp, b.gains.kp)
    np.testing.assert_array_equal(a.gains.zeta, b.gains.zeta)
    np.testing.assert_array_equal(a.smallest_load, b.smallest_load)
    train = sample_poses(params, spec, spec.poses, seed=spec.seed)
    held = heldout_set(params, spec, train)
    d = np.linalg.norm(held.poses[:, None] - train[None], axis=-1)
    assert d.min() > 1e-3
    assert set(np.round(held.delay, 6)) == {0.0, 0.002, 0.004}  # the delays and midpoints
    assert len(a.history) == 2 and np.isfinite(a.history[0]["loss"])
    # trained on the quantised chain: the straight-through rounding passes the gradient (with
    # exact rounding it is 0 and Adam would not move)
    assert a.history[1]["zeta"] != a.history[0]["zeta"]
    # the stiffness bound of the load: kp >= |wrench| / max_deflection on every axis
    assert np.all(a.gains.kp >= spec.kp_lower() * (1 - 1e-9))
    # verified on the deployed chain (quantised) and beside it on ideal sensors and off-delay
    assert held.scenarios.quantise and not held.scenarios.straight_through
    for m in (a.heldout_metrics, a.ideal_metrics, a.mismatch_metrics):
        assert np.isfinite(m["worst_abs_error"])
    assert a.heldout_metrics["worst_abs_error"] != a.ideal_metrics["worst_abs_error"]


def test_training_set_compensates_the_nominal_delay_and_trains_the_mismatch(params):
    spec = TuneSpec(**SMALL)
    poses = sample_poses(params, spec, 1, seed=0)
    ts = training_set(spec, poses)
    scn = ts.scenarios
    assert scn.quantise and scn.straight_through
    # the training's plant steps once per control period, the held-out check at dt
    assert scn.dt == spec.control_period_s and scn.substeps == 1
    assert heldout_set(params, spec, poses).scenarios.dt == spec.dt
    np.testing.assert_array_equal(scn.compensated_delay, ts.delay)  # tau_c = the nominal delay
    off = np.round(np.asarray(scn.measurement_delay) - ts.delay, 9)
    # nominal, +5 ms everywhere, -5 ms where the nominal delay is > 0 (clipped at 0)
    assert sorted(set(off.tolist())) == [-0.004, 0.0, 0.005]
    assert len(ts.axis) == 2 * 2 + 2 * 2 + 1 * 2
    assert np.all(np.asarray(scn.measurement_delay) >= 0)
    assert scn.max_delay == max(spec.delays_s) + spec.delay_mismatch_s
    half = scenario_set(spec, poses, [0.0], load_scale=0.5)
    np.testing.assert_allclose(np.abs(half.step), 0.5 * np.abs(np.asarray(spec.wrench))[half.axis])


def test_axis_tangents_are_each_runs_own_axis_gains():
    """The default gradient: every run's derivative along its own axis's kp and zeta."""
    from design.tune import axis_tangents

    spec = TuneSpec(kp_free=(True, False, True, True))  # y's kp fixed: no kp parameter
    t = axis_tangents(spec, np.array([0, 1, 2, 3, 0]))
    # parameters: kp x, kp z, kp phi, zeta x, y, z, phi
    assert t.shape == (2, 5, 7)
    np.testing.assert_array_equal(np.argmax(t[0], axis=1)[[0, 2, 3, 4]], [0, 1, 2, 0])
    assert not t[0, 1].any()  # the fixed kp has no tangent
    np.testing.assert_array_equal(np.argmax(t[1], axis=1), [3, 4, 5, 6, 3])
    np.testing.assert_array_equal(t.sum(axis=2), [[1, 0, 1, 1, 1], [1] * 5])
    modal = axis_tangents(spec.replace(damping_law="modal"), np.array([0, 3]))
    np.testing.assert_array_equal(np.argmax(modal[1], axis=1), [3, 3])  # the one zeta


def test_smallest_load_is_the_smallest_scale_that_holds_up_to_the_spec_load():
    spec = TuneSpec(axes=(0, 1, 2), load_scales=(0.1, 0.2, 0.5), hold_tolerance=0.02,
                    wrench=(1.0, 1.0, 1.0, 0.02))
    axis = np.array([0, 1, 2])

    def m(errs, div=(False, False, False)):
        return {"axis": axis, "abs_error": np.array(errs, float), "diverged": np.array(div)}

    by_scale = {0.1: m([0.05, 0.01, 0.05], (False, False, True)),
                0.2: m([0.01, 0.03, 0.05]),  # y fails at 0.2: 0.1 does not count for y
                0.5: m([0.01, 0.01, 0.03]),
                1.0: m([0.01, 0.01, 0.01])}
    load = smallest_load(spec, by_scale)
    np.testing.assert_allclose(load, [0.2, 0.5, 1.0, 0.0])  # x, y, z; phi not stepped
    by_scale[1.0] = m([0.01, 0.01, 0.5])
    assert smallest_load(spec, by_scale)[2] == np.inf  # z holds at no tried load
