"""ragnar_jax.tracking: with the model feedforward and no delay a slow move is tracked to well
within 0.1 mm (the feedforward is right), with or without the velocity low-pass; with a wrong
model of the carried part it is not; a run in a fixed compiled shape (calls of padded lanes, a
longer horizon) gives its own figures. One compilation of the stream and one of the loop per
controller configuration."""

import numpy as np
import pytest

from ragnar_jax import contact as ct, plan as pl, tracking as tk, trajectory as tr
from ragnar_jax.controller import ControllerConfig
from ragnar_jax.params import arm_torque_limit

PICK = np.array([-0.10, -0.05, -0.45, 0.0])
PLACE = np.array([-0.06, 0.00, -0.45, 0.0])


@pytest.fixture(scope="module")
def slow(params):
    lim = tr.default_limits()
    lim = tr.Limits(lim.velocity * 0.3, lim.acceleration * 0.09, lim.jerk * 0.027)
    cycle = tr.pick_and_place(PICK, PLACE, approach_height=0.01, dwell_pick=0.02,
                              dwell_place=0.02, limits=lim, params=params)
    return pl.check_plan(params, pl.build(cycle, ct.object_at(params, PICK), kp=[20, 20, 20, 0.4],
                                          zeta=0.7, payload=0.3))


def test_slow_move_is_tracked_with_feedforward(params, slow):
    out = tk.track(params, slow, delays=[0.0], payloads=[0.0, 0.3])
    err = np.asarray(out.tracking_error)
    print(f"tracking error {err} m, place error {np.asarray(out.place_error)} m")
    assert np.all(err < 1e-4), err  # measured about 1e-6 m
    assert np.all(np.asarray(out.place_error) < 1e-4)
    assert not np.any(np.asarray(out.diverged))
    force = np.asarray(out.peak_force)
    assert np.all(force > 0.5) and np.all(force < 5.0), force  # the object was pressed, gently
    # the records: the contact phase presses, the transfer does not
    ph = np.asarray(out.phase[0])
    f = np.asarray(out.force[0])
    assert f[ph == slow.phase_index("contact")].min() > 0.5
    assert f[ph == slow.phase_index("transfer")].max() == 0.0
    assert np.all(np.asarray(out.peak_torque_ratio) < 1.0)
    # a feedforward that does not know the 0.3 kg part: the same move misses by millimetres
    wrong = tk.track(params, slow, delays=[0.0], payloads=[0.0, 0.3], known_payload=0.0)
    err = np.asarray(wrong.tracking_error)
    assert err[0] < 1e-4 < 1e-3 < err[1], err


def test_the_velocity_low_pass_does_not_cost_tracking(params, slow):
    # the controller's 25 Hz low-pass lags z_dot_hat by 6.4 ms; the stream gives the reference
    # velocity the same lag, so the damping does not fight it (with the unfiltered reference
    # velocity this move was tracked to 0.92 mm, placed to 0.39 mm)
    out = tk.track(params, slow, delays=[0.0], payloads=[0.0, 0.3],
                   config=ControllerConfig(cutoff_hz=25.0))
    err = np.asarray(out.tracking_error)
    print(f"with the low-pass: tracking error {err} m, place error {np.asarray(out.place_error)} m")
    assert np.all(err < 1e-4), err  # measured 2.6e-5 m
    assert np.all(np.asarray(out.place_error) < 2e-5)  # measured 4e-6 m
    assert not np.any(np.asarray(out.diverged))


def test_bad_input(params, slow):
    with pytest.raises(ValueError, match="delays"):
        tk.track(params, slow, delays=[-0.01])
    with pytest.raises(ValueError, match="lack 'contact'"):
        tk.track(params, slow.replace(phase_names=("a",) * 9))


def test_the_drives_torque_slope_limits_the_applied_torque(params, slow):
    import jax.numpy as jnp

    from ragnar_jax import sampled

    # the stage: at most slope x period per cycle, exactly as hil's virtual drives ramp
    step = sampled.slope_step(params.drive, 100_000, 0.002)
    np.testing.assert_allclose(step, 200 * sampled.arm_nm_per_permille(
        params.drive.rated_torque, params.drive.belt_ratio))
    got = sampled.slew(jnp.array([0.0, 1.0]), jnp.array([10.0, 1.0 - 0.5 * step]), step)
    np.testing.assert_allclose(got, [step, 1.0 - 0.5 * step])
    # the loop: a slope the runner writes leaves the slow move as it was; one 500 times smaller
    # (full torque in 5 s) cannot follow the carried part's weight at once, and the move sags
    fast = tk.track(params, slow, delays=[0.0], payloads=[0.3],
                    torque_slope=sampled.TORQUE_SLOPE_PERMILLE_PER_S)
    slow_drive = tk.track(params, slow, delays=[0.0], payloads=[0.3], torque_slope=200)
    assert float(fast.tracking_error[0]) < 1e-4
    assert float(slow_drive.tracking_error[0]) > 1e-3, np.asarray(slow_drive.tracking_error)


def test_runs_in_a_fixed_shape_give_the_runs_own_figures(params, slow):
    # the shape the first test compiled, (2 scenarios, the horizon): three scenarios run in two
    # calls, the last padded with a copy of the third, which must reach no result
    n = tk.horizon(tk.stack_plans([slow]), settle=0.1)
    shape = tk.LoopShape(2, n)
    three = tk.track(params, slow, delays=[0.0], payloads=[0.0, 0.3, 0.15], shape=shape)
    pair = tk.track(params, slow, delays=[0.0], payloads=[0.0, 0.3])
    alone = tk.track(params, slow, delays=[0.0], payloads=[0.15, 0.0])
    for name in tk.Outcome._fields:
        got = np.asarray(getattr(three, name))
        if name == "t":
            np.testing.assert_array_equal(got, np.asarray(pair.t))
            continue
        assert got.shape[0] == 3, (name, got.shape)
        np.testing.assert_array_equal(got[:2], np.asarray(getattr(pair, name)), err_msg=name)
        np.testing.assert_array_equal(got[2], np.asarray(getattr(alone, name))[0], err_msg=name)
    # a shorter run in the same shape: only its own periods count (it stops before the
    # release, so no place error), and its records are the first k of the full run
    k = int(np.asarray(slow.phase_starts)[slow.phase_index("release")] / slow.control_period) - 5
    short = tk.track(params, slow, delays=[0.0], payloads=[0.0, 0.3], periods=k, shape=shape)
    assert np.asarray(short.pose).shape[1] == k and np.asarray(short.t).shape == (k,)
    for name in ("pose", "reference", "tau", "force", "phase"):
        np.testing.assert_array_equal(np.asarray(getattr(short, name)),
                                      np.asarray(getattr(pair, name))[:, :k], err_msg=name)
    np.testing.assert_array_equal(np.asarray(short.place_error), 0.0)
    assert np.all(np.asarray(pair.place_error) > 0.0)
    tau = np.max(np.abs(np.asarray(pair.tau)[:, :k]), axis=(1, 2)) / float(arm_torque_limit(params))
    np.testing.assert_allclose(np.asarray(short.peak_torque_ratio), tau, rtol=1e-12)
    err = np.sqrt(np.sum((np.asarray(pair.pose) - np.asarray(pair.reference))[:, :k, :3] ** 2, -1))
    np.testing.assert_allclose(np.asarray(short.tracking_error), err.max(axis=1), rtol=1e-12)
    assert np.all(np.asarray(short.tracking_error) <= np.asarray(pair.tracking_error))
    with pytest.raises(ValueError, match="lanes"):
        tk.chunk_rows(3, 0)
