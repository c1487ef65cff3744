"""ragnar_jax.delay: the runner's delay estimator, scalar and vectorised, and its error."""

import numpy as np
import pytest

from ragnar_jax.delay import (ESTIMATE_ERROR_S, WINDOW_CYCLES, DelayEstimate, DelayEstimator,
                              EstimatorConfig, wandering_delay)

PERIOD = 2e-3


def _estimator(lower=0.0, upper=0.02, **kw):
    return DelayEstimator(EstimatorConfig(PERIOD, lower, upper, **kw))


def _scalar(est, measured, prior=None):
    state = est.init(measured[0] if prior is None else prior)
    out = []
    for m in measured:
        state, e = est.update(state, m)
        out.append(e)
    return np.array(out)


def _jittered(truth, seed, unseen=0.0, jitter=3e-4, late_every=50, late_by=4e-3):
    """What the runner measures of a true loop delay: the truth less the unseen part, uniform
    +- jitter, and a late frame (late_by more) about every late_every cycles (seeded)."""
    rng = np.random.default_rng(seed)
    m = truth - unseen + rng.uniform(-jitter, jitter, truth.shape)
    late = rng.random(truth.shape) < 1.0 / late_every
    return m + np.where(late, late_by, 0.0)


def test_stream_equals_the_scalar_estimator_value_for_value():
    """The vectorised estimator is the scalar one: rows with jitter, late frames, missing
    measurements (NaN), values outside the verified range and a jump, each equal to the
    scalar loop's output exactly; a (T,) stream gives the row of a (B, T) one."""
    est = _estimator(0.002, 0.015, window_cycles=7, slew_rate=0.05, unseen_delay_s=3e-4)
    rng = np.random.default_rng(1)
    rows = rng.uniform(0.0, 0.02, (5, 300))
    rows[1, 100:] += 0.01  # a jump past the upper end
    rows[2, rng.random(300) < 0.1] = np.nan
    rows[2, 0] = 0.004
    rows[3] = _jittered(np.full(300, 0.006), seed=3)
    got = est.stream(rows)
    for r in range(len(rows)):
        np.testing.assert_array_equal(got[r], _scalar(est, rows[r]))
        np.testing.assert_array_equal(est.stream(rows[r]), got[r])
    np.testing.assert_array_equal(est.stream(rows, prior=0.01)[0], _scalar(est, rows[0], 0.01))
    # clamped to the verified range, and once the window is full never faster than the slew
    # rate (row 2's gaps fill it later)
    assert got.min() >= 0.002 and got.max() <= 0.015
    steps = np.abs(np.diff(np.delete(got, 2, axis=0)[:, est.config.window_cycles - 1:], axis=1))
    assert steps.max() <= est.config.max_step_s * (1 + 1e-12)
    assert steps.max() > 0.5 * est.config.max_step_s  # the limit was reached, not idle
    # a missing measurement leaves the estimate where it was
    gaps = np.flatnonzero(np.isnan(rows[2]))
    np.testing.assert_array_equal(got[2, gaps], got[2, gaps - 1])


def test_the_median_ignores_late_frames_and_the_unseen_delay_is_added():
    est = _estimator(unseen_delay_s=5e-4)
    m = np.full(400, 0.004)
    m[1::10] = 0.012  # one late frame in ten
    loop = 0.004 + 5e-4  # the measured delay plus the unseen part
    got = est.stream(m)
    np.testing.assert_array_equal(got, np.full(400, loop))
    # a late first frame: the window is filling, its median outvotes it at the next cycle
    m[0], m[1] = 0.012, 0.004
    got = est.stream(m, prior=0.002)
    assert got[0] == 0.012 + 5e-4 and np.all(got[1:] == loop)
    state = est.init(0.002)
    assert state.estimate == 0.002 and est.update(state, float("nan"))[1] == 0.002


def test_estimate_error_on_jittered_streams_is_within_the_stated_constant():
    """The stated ESTIMATE_ERROR_S against the estimator on synthetic bus delays: constant
    delays with +-0.3 ms uniform jitter and a 4 ms late frame every ~50 cycles, a 1 ms step
    and a ramp inside the range. Worst |estimate - truth| after settling (the window, plus the
    step over the slew rate), and the lag on a ramp, must be within it."""
    est = _estimator()
    c = est.config
    n = 4000
    worst = {}
    for k, level in enumerate((0.0005, 0.004, 0.012, 0.0195)):
        truth = np.full(n, level)
        got = est.stream(_jittered(truth, k, est.config.unseen_delay_s))
        settle = c.window_cycles  # from the first measurement (the window starts full of it)
        worst[f"constant {1e3 * level:g} ms"] = np.abs(got - truth)[settle:].max()
    truth = np.full(n, 0.006)
    truth[1000:] = 0.007
    got = est.stream(_jittered(truth, 7, est.config.unseen_delay_s))
    settle = 1000 + c.window_cycles + int(np.ceil(0.001 / c.max_step_s))
    worst["1 ms step"] = np.abs(got - truth)[settle:].max()
    rate = 0.8 * c.slew_rate  # a ramp the slew limit can follow
    truth = 0.002 + rate * PERIOD * np.arange(n)
    truth = np.minimum(truth, 0.018)
    got = est.stream(_jittered(truth, 8, est.config.unseen_delay_s))
    ramp = slice(2 * c.window_cycles, int((0.018 - 0.002) / (rate * PERIOD)))
    lag = (truth - got)[ramp]
    worst["ramp"] = np.abs(lag).max()
    # the median of the last N samples is (N - 1) / 2 cycles old on a ramp
    theory = (c.window_cycles - 1) / 2 * PERIOD * rate
    print("estimate error after settling (ms):",
          {k: round(1e3 * v, 4) for k, v in worst.items()},
          f"ramp at {1e3 * rate:g} ms/s: mean lag {1e3 * lag.mean():.4f} ms (theory "
          f"{1e3 * theory:.4f})")
    assert abs(lag.mean() - theory) < 0.25 * theory
    assert max(worst.values()) <= ESTIMATE_ERROR_S
    # a step the slew limit must follow: at most max_step per cycle, so it takes step / rate
    early = np.abs(est.stream(np.r_[np.full(100, 0.006), np.full(100, 0.009)]) - 0.009
                   - est.config.unseen_delay_s)
    assert early[100 + c.window_cycles // 2 + 10] > 1e-3


def test_in_force_runs_each_cycle_with_the_estimate_of_the_cycles_before():
    est = _estimator(window_cycles=1, slew_rate=10.0, unseen_delay_s=1e-3)
    loop = np.array([0.003, 0.003, 0.004, 0.005, 0.006])
    np.testing.assert_allclose(est.in_force(loop, history=2), [0.003, 0.004, 0.005])
    with pytest.raises(ValueError, match="history"):
        est.in_force(loop, history=5)


def test_delay_estimate_builds_the_runners_estimator_and_checks_its_numbers():
    e = DelayEstimate().check()
    est = e.estimator(0.002, [0.0, 0.005, 0.02])
    c = est.config
    assert (c.lower_s, c.upper_s, c.window_cycles) == (0.0, 0.02, WINDOW_CYCLES)
    assert est.init(0.03).estimate == 0.02  # clamped from the first cycle on
    for bad, match in ((dict(window_cycles=50), "odd"), (dict(window_cycles=0), "odd"),
                       (dict(slew_rate=0.0), "slew_rate"), (dict(unseen_delay_s=-1e-3), "unseen"),
                       (dict(error_s=float("nan")), "error_s")):
        with pytest.raises(ValueError, match=match):
            DelayEstimate(**bad).check()
    with pytest.raises(ValueError, match="lower_s <= upper_s"):
        EstimatorConfig(0.002, 0.01, 0.005).check()
    with pytest.raises(ValueError, match="finite"):
        est.init(float("nan"))


def test_wandering_delay_stays_in_its_range_at_its_rate():
    d = wandering_delay(0.0, 0.02, 0.015, False, 0.005, PERIOD, 4000, first_cycle=-100)
    assert d.min() >= 0.0 and d.max() <= 0.02
    assert np.isclose(d[100], 0.015)  # cycle 0
    assert d[101] < d[100]  # downward from there
    assert np.abs(np.diff(d)).max() <= 0.005 * PERIOD * (1 + 1e-9)
    assert d.max() > 0.0199 and d.min() < 1e-4  # it wanders over the whole range
    noisy = wandering_delay(0.0, 0.02, 0.0, True, 0.005, PERIOD, 1000, jitter_s=2e-4, seed=3)
    assert noisy.min() >= 0.0 and np.abs(noisy - wandering_delay(
        0.0, 0.02, 0.0, True, 0.005, PERIOD, 1000)).max() <= 2e-4
