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
    # two compiled programs: equal up to last-bit differences, which flip an encoder or torque
    # rounding only within ~1e-16 of its boundary (no flip in these runs below a 1e-8 change)
    for field in out["constant"]._fields:
        np.testing.assert_allclose(np.asarray(getattr(out["streams"], field), float),
                                   np.asarray(getattr(out["constant"], field), float),
                                   rtol=1e-12, atol=1e-12, err_msg=field)


def test_a_delay_that_changes_is_the_loops_delay(runs):
    out, comp = runs
    a, b = np.asarray(out["constant"].pose), np.asarray(out["changing"].pose)
    t = np.asarray(out["constant"].t)
    # the same run up to the step where the estimate is the constant run's tau_c (row 0; row 1
    # compensates its actual 10.5 ms where the constant run had 10 ms), different after it
    np.testing.assert_allclose(a[0, t < 0.1], b[0, t < 0.1], rtol=0, atol=1e-12)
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
        np.testing.assert_allclose(np.asarray(getattr(streamed, field), float),
                                   np.asarray(getattr(plain, field), float), rtol=1e-12,
                                   atol=1e-12, err_msg=field)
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


# ---------------------------------------------------------------- ragnar tune and ragnar plan

SMALL = dict(poses=1, heldout_poses=4, delays_s=(0.0, 0.004), axes=(0, 3), horizon_s=0.2,
             steps=2, kp_init=(12.0, 8.0, 4.0, 0.05), load_scales=(0.5,), load_poses=1)


def test_heldout_sets_are_what_the_runner_runs(params):
    """The held-out check of a "measured" spec: the exact delay (tau_c = d), d +- the estimate's
    error clamped to the verified range (only where it differs from d), a delay that wanders
    over the range with the estimator's own output as tau_c (within the stated error of the
    actual delay), each case's rows mapped to its pose, delay and axis; the mismatch at the
    range's end with the estimate clamped there. A "fixed" spec: the file's delay everywhere."""
    from design.spec import TuneSpec
    from design.tune import sample_poses, verification_sets

    spec = TuneSpec(**SMALL)
    train = sample_poses(params, spec, spec.poses, seed=spec.seed)
    sets = verification_sets(params, spec, train)
    lay = sets.layout
    assert sets.exact_deployed and sets.cases[0][0] is lay
    e = spec.delay_estimate_error_s
    tau = {round(1e3 * float(d), 6): [] for d in lay.delay}
    for k, (sset, rows) in enumerate(sets.cases):
        np.testing.assert_array_equal(sset.axis, lay.axis[rows])
        np.testing.assert_array_equal(sset.scenarios.start_pose, lay.scenarios.start_pose[rows])
        np.testing.assert_array_equal(sset.delay, lay.delay[rows])
        if k == len(sets.cases) - 1:
            continue  # the wandering delay (its start delay is its row's)
        for d, c in zip(sset.delay, np.asarray(sset.scenarios.compensated_delay)):
            tau[round(1e3 * float(d), 6)].append(round(1e3 * float(c), 6))
    assert sorted(set(tau[0.0])) == [0.0, 0.5]  # -E clamps to 0, the exact run
    assert sorted(set(tau[2.0])) == [1.5, 2.0, 2.5]
    assert {4.0, 3.5} <= set(tau[4.0]) and max(tau[4.0]) == 4.0  # +E clamps to 4 ms
    wander, rows = sets.cases[-1]
    scn = wander.scenarios
    actual, comp = np.asarray(scn.delay_stream), np.asarray(scn.compensated_stream)
    assert actual.shape == (len(rows), scn.periods)
    assert actual.min() >= 0.0 and actual.max() <= 0.004 and np.ptp(actual, axis=1).min() > 5e-4
    assert comp.min() >= 0.0 and comp.max() <= 0.004
    assert np.abs(comp - actual).max() <= e  # the estimator within the error it states
    (end,) = sets.mismatch
    np.testing.assert_allclose(end.scenarios.measurement_delay, 0.009)
    np.testing.assert_allclose(end.scenarios.compensated_delay, 0.004)
    assert {s.scenarios.max_delay for s, _ in sets.cases} == {end.scenarios.max_delay}

    fixed = verification_sets(params, spec.replace(compensated_delay="fixed"), train)
    assert not fixed.exact_deployed
    for sset, _ in fixed.cases:
        np.testing.assert_array_equal(np.unique(np.asarray(sset.scenarios.compensated_delay)),
                                      [spec.compensated_delay_s])
    assert np.all(np.asarray(fixed.cases[-1][0].scenarios.compensated_stream)
                  == spec.compensated_delay_s)


def test_deployed_figures_are_each_rows_worst_case(params):
    """`worst_of_cases`: per held-out row the case with the largest |OS - OS*|, a divergence
    above all, on made-up runs."""
    import jax

    from design.spec import TuneSpec
    from design.tune import scenario_set, summarise, worst_of_cases
    from ragnar_jax.simulate import Trajectory

    spec = TuneSpec(axes=(0,), delays_s=(0.0, 0.01))
    poses = np.array([[0.0, 0.0, -0.45, 0.0], [0.02, 0.0, -0.45, 0.0]])
    lay = scenario_set(spec, poses, [0.0, 0.01], record=True)  # 4 rows: pose x delay
    gains = Gains(np.array([25.0, 25.0, 24.0, 0.4]), np.full(4, 0.7), "scheduled")
    target = lay.step / 25.0  # the static deflection on x

    def runs(overshoot, diverged, rows):
        """Made-up runs of layout rows `rows` with these overshoots: (metrics, rows)."""
        n, rows = len(rows), np.asarray(rows)
        peak = np.zeros((n, 4))
        peak[:, 0] = (1 + np.asarray(overshoot)) * target[rows]
        final = np.asarray(lay.scenarios.start_pose)[rows]
        final[:, 0] += target[rows]
        z = np.zeros((n, 4))
        traj = Trajectory(np.zeros(1), np.zeros((n, 1, 4)), np.zeros((n, 1, 4)),
                          np.zeros((n, 1, 4)), np.zeros(n, np.int32), np.asarray(diverged),
                          np.full(n, np.inf), peak, z, np.full((n, 4), 0.1), final, z)
        part = lay._replace(scenarios=jax.tree_util.tree_map(lambda x: np.asarray(x)[rows],
                                                             lay.scenarios),
                            axis=lay.axis[rows], step=lay.step[rows],
                            pose_index=lay.pose_index[rows], delay=lay.delay[rows])
        return summarise(params, gains, part, spec, traj), rows

    exact = runs([0.05, 0.06, 0.04, 0.05], [False] * 4, [0, 1, 2, 3])
    plus = runs([0.08, 0.03], [False, False], [0, 2])
    wander = runs([0.05, 0.05], [False, True], [1, 3])
    got = worst_of_cases(params, gains, spec, lay, [exact, plus, wander])
    # |OS - 5 %|: row 0 3 pp (+E), row 1 1 pp (exact), row 2 2 pp (+E), row 3 diverged
    np.testing.assert_allclose(got["overshoot"][:3], [0.08, 0.06, 0.03])
    assert np.isnan(got["overshoot"][3]) and list(got["diverged"]) == [False, False, False, True]
    assert got["divergences"] == 1 and got["runs"] == 8
    assert got["worst_abs_error"] == pytest.approx(0.03)
    with pytest.raises(ValueError, match="cover every held-out row"):
        worst_of_cases(params, gains, spec, lay, [plus])


def test_plan_cases_and_their_fold(params):
    """`planning.delay_cases`: the exact runs, d +- the error where it differs, and two
    wandering delays with the runner's estimate of them (within the stated error); `fold_cases`
    keeps each (task, delay, payload) its worst case, on a made-up Outcome."""
    from design import planning as dp

    spec = dp.PlanSpec(delays_s=(0.0, 0.02), compensated_delay="measured")
    delays = dp.held_out_delays(spec)
    cases = dp.delay_cases(spec, delays, 300)
    streams = [c for c in cases if isinstance(c.actual, np.ndarray)]
    assert [c.row for c in streams] == [0, len(delays) - 1] and all(c.deployed for c in cases)
    for c in streams:
        assert c.actual.shape == c.compensated.shape == (300,)
        assert np.abs(c.compensated - c.actual).max() <= spec.delay_estimate_error_s
    const = [(round(1e3 * c.actual, 6), round(1e3 * c.compensated, 6)) for c in cases
             if not isinstance(c.actual, np.ndarray)]
    assert sorted(const) == [(0.0, 0.0), (0.0, 0.5), (10.0, 9.5), (10.0, 10.0), (10.0, 10.5),
                             (20.0, 19.5), (20.0, 20.0)]  # clamped to 0 .. 20 ms: no -0.5, 20.5
    fixed = dp.delay_cases(dp.PlanSpec(delays_s=(0.0, 0.02), compensated_delay="fixed",
                                       compensated_delay_s=0.002), delays, 300)
    assert {c.compensated for c in fixed if c.deployed and not isinstance(c.actual, np.ndarray)} \
        == {0.002}
    assert all(not c.deployed for c in fixed[:len(delays)])  # tau_c = d: exact-delay figures

    # two tasks x four cases (rows 0, 0, 1, 1) x one payload
    small = [dp.DelayCase(0.0, 0.0, 0, True), dp.DelayCase(0.0, 5e-4, 0, True),
             dp.DelayCase(0.01, 0.01, 1, True), dp.DelayCase(0.01, 0.0095, 1, True)]
    place = np.array([1e-4, 3e-4, 2e-4, 1e-4, 5e-4, 4e-4, 1e-4, 9e-4])
    div = np.array([False, False, False, False, False, True, False, False])
    n, r = 8, 3
    out = tk.Outcome(place, np.full(n, 0.1), np.full(n, 0.05), place, div, div.astype(np.int32),
                     np.zeros(n, bool), np.arange(r) * 0.002,
                     np.arange(n)[:, None, None] * np.ones((n, r, 4)), np.zeros((n, r, 4)),
                     np.zeros((n, r, 4)), np.zeros((n, r)), np.zeros((n, r), np.int32))
    got = dp.fold_cases(out, 2, 1, small, [True] * 4, 2, spec)
    np.testing.assert_allclose(got.place_error, [3e-4, 2e-4, 5e-4, 9e-4])
    assert list(got.diverged) == [False, False, True, False]
    np.testing.assert_array_equal(got.pose[:, 0, 0], [1, 2, 5, 7])  # the worst case's records
    exact = dp.fold_cases(out, 2, 1, small, [True, False, True, False], 2, spec)
    np.testing.assert_allclose(exact.place_error, [1e-4, 2e-4, 5e-4, 1e-4])


def test_files_state_the_runners_delay_estimate(params):
    """A gains or plan file with the runner's delay estimate writes [controller] compensated_delay
    = "measured" and its four numbers, and reads them back; without one it is the fixed delay
    as before; a half-stated estimate is refused naming the key."""
    import copy

    from ragnar_jax.io import GainsFile, gains_file_from_dict, gains_file_to_dict, params_digest

    est = rd.DelayEstimate()
    gf = GainsFile(GAINS, 2e-3, (0.0, 0.02), (-0.1,) * 4, (0.1,) * 4, params_digest(params), "0",
                   "now", "test", controller=CONFIG, compensated_delay_s=0.002,
                   delay_estimate=est, metrics={"exact_delay_worst_abs_error": 0.012})
    data = gains_file_to_dict(gf)
    assert data["controller"]["compensated_delay"] == "measured"
    assert data["controller"]["delay_window_cycles"] == est.window_cycles
    back = gains_file_from_dict(data)
    assert back.delay_estimate == est and back.edited == ()
    assert back.metrics["exact_delay_worst_abs_error"] == 0.012
    plain = gains_file_to_dict(GainsFile(GAINS, 2e-3, (0.0,), (-0.1,) * 4, (0.1,) * 4,
                                         params_digest(params), "0", "now", "test"))
    assert "compensated_delay" not in plain["controller"]
    assert gains_file_from_dict(plain).delay_estimate is None
    half = copy.deepcopy(data)
    del half["controller"]["unseen_delay_s"]
    with pytest.raises(ValueError, match="missing key 'unseen_delay_s'"):
        gains_file_from_dict(half, source="g.toml")
    fixed = copy.deepcopy(data)
    fixed["controller"]["compensated_delay"] = "fixed"
    with pytest.raises(ValueError, match="states a delay estimate"):
        gains_file_from_dict(fixed, source="g.toml")
    # the runner's estimator, as the file states it
    runner = back.delay_estimate.estimator(back.control_period_s, back.delays_s)
    assert (runner.config.lower_s, runner.config.upper_s) == (0.0, 0.02)


def test_tune_verifies_as_the_runner_runs_the_file(params):
    """`ragnar tune`'s held-out figures are the runner's: every held-out row scores its worst
    case (the exact delay among them, so never better than the exact-delay figure beside it),
    over more runs than rows; the mismatch is the range's end; one verification program."""
    from design.spec import TuneSpec
    from design.tune import tune
    from ragnar_jax.simulate import closed_loop_jit

    # tests/test_tune.py's small spec: its compiled programs serve here too
    spec = TuneSpec(poses=1, heldout_poses=1, delays_s=(0.0, 0.004), axes=(0, 3), horizon_s=0.2,
                    steps=2, kp_init=(12.0, 8.0, 4.0, 0.05), load_scales=(0.5,), load_poses=1)
    before = closed_loop_jit._cache_size()
    res = tune(params, spec, progress=False)
    assert closed_loop_jit._cache_size() - before <= 1
    dep, exact = res.heldout_metrics, res.exact_metrics
    assert len(dep["axis"]) == len(exact["axis"]) == len(res.heldout.axis)
    np.testing.assert_array_equal(dep["axis"], res.heldout.axis)
    assert np.all(np.nan_to_num(dep["abs_error"], nan=np.inf) >= exact["abs_error"])
    assert dep["runs"] > len(dep["axis"]) and dep["divergences"] == 0
    assert dep["worst_abs_error"] >= exact["worst_abs_error"]
    assert len(res.mismatch_metrics["axis"]) == len(spec.axes)  # one pose x 9 ms x axes
