"""Verification with the delay the runner measures: per-period delay streams in the closed loops
(`Scenario.delay_stream` / `compensated_stream`, `tracking.track` with streams) equal the
constant-delay runs where they are constant and follow a delay that changes."""

import numpy as np
import pytest

from ragnar_jax import contact as ct, delay as rd, plan as pl, tracking as tk, trajectory as tr
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.simulate import Scenario, simulate_batch

POSES = np.array([[0.0, 0.0, -0.45, 0.0], [0.05, -0.05, -0.42, 0.05]])
WRENCH = np.array([[0.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.04]])
GAINS = Gains(np.array([28.0, 26.0, 27.0, 0.39]), np.array([0.67, 0.69, 0.68, 0.63]), "scheduled")
CONFIG = ControllerConfig(structure="predicted_rate", cutoff_hz=25.0,
                          torque_rounding="error_feedback")


def _scenario(**kw):
    z = np.zeros(2)
    base = dict(duration=0.2, quantise=True, max_delay=0.012, record_every=5)
    return Scenario(POSES, POSES, WRENCH, z, np.array([0.004, 0.0105]), z, z,
                    np.array([0.004, 0.01]), **{**base, **kw}).check()


@pytest.fixture(scope="module")
def runs(params):
    """The same two steps with constant delays, as constant streams, and with a delay that
    changes mid-run (the runner's estimate of it compensated): one program for the streamed."""
    scn = _scenario()
    streamed = scn.with_streams()
    moving = np.array(streamed.delay_stream)
    moving[:, 50:] = 0.011  # the delay steps up 0.1 s into the run
    est = rd.DelayEstimator(rd.EstimatorConfig(scn.control_period, 0.0, 0.012, window_cycles=5,
                                               slew_rate=0.25, unseen_delay_s=0.0))
    history = 10
    comp = est.in_force(np.concatenate([np.repeat(moving[:, :1], history, 1), moving], 1), history)
    changed = streamed.replace(delay_stream=moving, compensated_stream=comp).check()
    return {name: simulate_batch(params, GAINS, s, config=CONFIG)
            for name, s in (("constant", scn), ("streams", streamed), ("changing", changed))}, comp


def test_constant_streams_equal_the_constant_delay_run(runs):
    out, _ = runs
    for field in out["constant"]._fields:
        np.testing.assert_array_equal(np.asarray(getattr(out["streams"], field)),
                                      np.asarray(getattr(out["constant"], field)), err_msg=field)


def test_a_delay_that_changes_is_the_loops_delay(runs):
    out, comp = runs
    a, b = np.asarray(out["constant"].pose), np.asarray(out["changing"].pose)
    t = np.asarray(out["constant"].t)
    # the same run up to the step where the estimate is the constant run's tau_c (row 0; row 1
    # compensates its actual 10.5 ms where the constant run had 10 ms), different after it
    np.testing.assert_array_equal(a[0, t < 0.1], b[0, t < 0.1])
    assert np.abs(a[1] - b[1])[t < 0.1].max() > 0
    assert np.abs(a - b)[:, t > 0.15].max() > 1e-7
    # the estimate followed the step, slew-limited: 0.25 s/s x 2 ms = 0.5 ms a cycle
    assert np.all(np.abs(np.diff(comp, axis=1)) <= 5e-4 + 1e-12)
    assert comp[0, -1] == pytest.approx(0.011) and comp[0, 50] == pytest.approx(0.004)


def test_streams_are_checked():
    scn = _scenario()
    periods = scn.periods
    with pytest.raises(ValueError, match="delay_stream: expected shape"):
        scn.replace(delay_stream=np.zeros((2, periods - 1))).check()
    with pytest.raises(ValueError, match="beyond max_delay"):
        scn.replace(delay_stream=np.full((2, periods), 0.02)).check()
    with pytest.raises(ValueError, match="compensated_stream: expected finite delays"):
        scn.replace(compensated_stream=np.full((2, periods), -1e-3)).check()


@pytest.fixture(scope="module")
def slow(params):
    pick, place = np.array([-0.10, -0.05, -0.45, 0.0]), np.array([-0.06, 0.00, -0.45, 0.0])
    lim = tr.default_limits()
    lim = tr.Limits(lim.velocity * 0.3, lim.acceleration * 0.09, lim.jerk * 0.027)
    cycle = tr.pick_and_place(pick, place, approach_height=0.01, dwell_pick=0.02,
                              dwell_place=0.02, limits=lim, params=params)
    return pl.check_plan(params, pl.build(cycle, ct.object_at(params, pick), kp=[20, 20, 20, 0.4],
                                          zeta=0.7, payload=0.3))


def test_tracking_streams(params, slow):
    """A plan tracked with its delays as constant streams (`per_period`) has the figures of the
    constant-delay run; a delay stream and the runner's estimate of it, as delay entries, run
    in the same compiled loop and differ from the constant run."""
    kw = dict(payloads=[0.3], quantise=True, config=ControllerConfig(cutoff_hz=25.0))
    plain = tk.track(params, slow, delays=[0.004, 0.008], **kw)
    streamed = tk.track(params, slow, delays=[0.004, 0.008], per_period=True, **kw)
    for field in ("place_error", "peak_force", "peak_torque_ratio", "tracking_error", "pose"):
        np.testing.assert_array_equal(np.asarray(getattr(streamed, field)),
                                      np.asarray(getattr(plain, field)), err_msg=field)
    n = tk.horizon(tk.stack_plans([slow]))
    wander = rd.wandering_delay(0.0, 0.008, 0.004, True, 0.005, slow.control_period, n + 40,
                                first_cycle=-40, jitter_s=2e-4, seed=1)
    est = rd.DelayEstimate(unseen_delay_s=0.0).estimator(slow.control_period, (0.0, 0.008))
    moving = tk.track(params, slow, delays=[0.004, wander[40:]],
                      compensated_delay=[0.0045, est.in_force(wander, 40)], **kw)
    assert np.asarray(moving.place_error)[0] != np.asarray(plain.place_error)[0]  # tau_c 0.5 ms off
    assert np.abs(np.asarray(moving.pose)[1] - np.asarray(plain.pose)[0]).max() > 1e-6
    with pytest.raises(ValueError, match="one entry per delay"):
        tk.track(params, slow, delays=[0.004, 0.008], compensated_delay=[0.004], **kw)

