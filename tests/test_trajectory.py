"""Jerk-limited task-space references (ragnar_jax.trajectory): continuity and limits over random
waypoints, ruckig as the independent time-optimal solution, gradients in the durations, batches,
the pick-and-place cycle and the input checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ragnar_jax import trajectory as tr

ruckig = pytest.importorskip("ruckig")

LIM = tr.default_limits()
_eval = jax.jit(tr.evaluate)


def ruckig_reference(delta, limits, times):
    """ruckig's phase-synchronised rest-to-rest move from 0 to delta: duration, (n, 12) p/v/a."""
    inp = ruckig.InputParameter(4)
    inp.current_position = [0.0] * 4
    inp.target_position = list(map(float, delta))
    inp.max_velocity = limits.velocity.tolist()
    inp.max_acceleration = limits.acceleration.tolist()
    inp.max_jerk = limits.jerk.tolist()
    inp.synchronization = ruckig.Synchronization.Phase
    traj = ruckig.Trajectory(4)
    assert ruckig.Ruckig(4).calculate(inp, traj) in (ruckig.Result.Working, ruckig.Result.Finished)
    return traj.duration, np.array([np.concatenate(traj.at_time(float(t))) for t in times])


# one move per branch of the closed form: cruise at v_max, no cruise, a_max never reached
@pytest.mark.parametrize("delta", [[0.30, -0.10, 0.05, 0.2], [0.04, 0.01, -0.02, 0.0],
                                   [2e-4, -1e-4, 0.0, 1e-4], [0.0, 0.0, 0.0, 1.5]])
def test_matches_ruckig(delta):
    motion = tr.through(np.stack([np.zeros(4), delta]), LIM)
    total = float(tr.motion_duration(motion))
    times = np.linspace(0.0, total, 41)
    duration, expected = ruckig_reference(delta, LIM, times)
    assert total == pytest.approx(duration, rel=1e-9)
    ref = _eval(motion, times)
    got = np.concatenate([ref.pose, ref.velocity, ref.acceleration], axis=-1)
    np.testing.assert_allclose(got, expected, atol=1e-9 * np.max(np.abs(delta)) * 1e3)


def test_branches_are_covered():
    """The parametrised moves above reach each case of `time_optimal_unit`."""
    cases = set()
    for d in ([0.30, -0.10, 0.05, 0.2], [0.04, 0.01, -0.02, 0.0], [2e-4, -1e-4, 0.0, 1e-4]):
        tj, ta, tv = (float(x) for x in tr.time_optimal(np.array(d), LIM))
        cases.add((tv > 0, ta > 0))
    assert cases == {(True, True), (False, True), (False, False)}


WAYPOINT = st.tuples(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(-0.55, -0.30),
                     st.floats(-0.3, 0.3))
N_TIMES = 4001


@settings(max_examples=30, deadline=None, derandomize=True)  # the same examples every run
@given(st.lists(WAYPOINT, min_size=4, max_size=4), st.floats(0.2, 5.0), st.floats(0.2, 5.0),
       st.floats(0.2, 5.0), st.lists(st.floats(0.0, 0.05), min_size=3, max_size=3))
def test_continuous_and_within_limits(points, sv, sa, sj, dwell):
    """Over a dense clock plus both sides of every phase boundary: |dp| <= v dt, |dv| <= a dt,
    |da| <= j dt between neighbouring samples (continuity with the limits as Lipschitz bounds),
    |v|, |a|, |jerk| within the limits, at rest on every waypoint."""
    lim = tr.Limits(LIM.velocity * sv, LIM.acceleration * sa, LIM.jerk * sj)
    w = np.asarray(points)
    w[2] = w[1] if dwell[0] > 0.04 else w[2]  # sometimes a pause (a repeated waypoint)
    motion = tr.through(w, lim, dwell=dwell)
    starts = np.asarray(tr.segment_starts(motion))
    tj, ta, tv = (np.asarray(x) for x in (motion.t_jerk, motion.t_acc, motion.t_cruise))
    offsets = np.cumsum(np.stack([np.zeros(3), tj, ta, tj, tv, tj, ta, tj], -1), -1)
    edges = (starts[:-1, None] + offsets).ravel()
    eps = 1e-7
    times = np.sort(np.concatenate([np.linspace(-0.01, starts[-1] + 0.01, N_TIMES - 2 * 24),
                                    edges - eps, edges + eps]))
    ref = jax.tree_util.tree_map(np.asarray, _eval(motion, times))
    dt = np.diff(times)[:, None]
    tol = 1 + 1e-6
    slack = 1e-12
    assert np.all(np.abs(np.diff(ref.pose, axis=0)) <= lim.velocity * dt * tol + slack)
    assert np.all(np.abs(np.diff(ref.velocity, axis=0)) <= lim.acceleration * dt * tol + slack)
    assert np.all(np.abs(np.diff(ref.acceleration, axis=0)) <= lim.jerk * dt * tol + slack)
    assert np.all(np.abs(ref.velocity) <= lim.velocity * tol)
    assert np.all(np.abs(ref.acceleration) <= lim.acceleration * tol)
    assert np.all(np.abs(ref.jerk) <= lim.jerk * tol)
    at = jax.tree_util.tree_map(np.asarray, _eval(motion, starts))
    np.testing.assert_allclose(at.pose, w, atol=1e-12)
    np.testing.assert_allclose(at.velocity, 0.0, atol=1e-12)
    np.testing.assert_allclose(at.acceleration, 0.0, atol=1e-9)
    # the derivatives are those of the pose: central differences at the dense times
    mid = times[2:] - times[:-2]
    keep = mid > 1e-6  # the pairs around a boundary are 2e-7 apart: too close for a difference
    fd = (ref.pose[2:] - ref.pose[:-2])[keep] / mid[keep, None]
    np.testing.assert_allclose(fd, ref.velocity[1:-1][keep], atol=float(np.max(lim.acceleration)) * 1e-3)


def test_limit_binds():
    """Time-optimal: on a long move each of v, a and j reaches its limit on the binding axis."""
    motion = tr.through(np.array([[0.0, 0, -0.4, 0], [0.3, 0.05, -0.4, 0]]), LIM)
    ref = _eval(motion, np.linspace(0, float(tr.motion_duration(motion)), 2001))
    assert np.max(np.abs(ref.velocity[:, 0])) == pytest.approx(LIM.velocity[0], rel=1e-9)
    assert np.max(np.abs(ref.acceleration[:, 0])) == pytest.approx(LIM.acceleration[0], rel=1e-3)
    assert np.max(np.abs(ref.jerk[:, 0])) == pytest.approx(LIM.jerk[0], rel=1e-9)
    # the straight line: y moves in proportion to x
    np.testing.assert_allclose(ref.pose[:, 1], ref.pose[:, 0] / 6.0, atol=1e-15)


def test_segment_peaks():
    """The closed-form peaks equal the sampled maxima of each segment, and stay in the limits."""
    motion = tr.through(np.array([[0.0, 0, -0.4, 0], [0.3, 0.05, -0.4, 0.1], [0.29, 0.0, -0.45, 0.0]]),
                        LIM)
    peaks = tr.segment_peaks(motion)
    starts = np.asarray(tr.segment_starts(motion))
    for k in range(2):
        ref = _eval(motion, starts[k] + (starts[k + 1] - starts[k]) * np.linspace(1e-9, 1 - 1e-9, 4001))
        for got, sampled in zip(peaks, (ref.velocity, ref.acceleration, ref.jerk)):
            np.testing.assert_allclose(got[k], np.max(np.abs(sampled), axis=0), rtol=1e-5, atol=1e-12)
        for got, lim in zip(peaks, LIM):
            assert np.all(got[k] <= lim * (1 + 1e-12))
        assert np.max(peaks.jerk[k] / LIM.jerk) == pytest.approx(1.0)  # time-optimal: j binds


def test_gradient_in_durations():
    """d(pose at a time)/d(durations) by autodiff equals a central difference."""
    cycle = tr.pick_and_place([-0.13, -0.10, -0.45, 0.0], [-0.02, 0.10, -0.45, 0.0])
    m = cycle.motion
    times = jnp.linspace(0.0, float(tr.motion_duration(m)), 37)

    def f(durs):
        mm = m._replace(t_jerk=durs[0], t_acc=durs[1], t_cruise=durs[2])
        ref = tr.evaluate(mm, times)
        return jnp.sum(ref.pose * jnp.array([1.0, 2.0, 3.0, 0.5])) + jnp.sum(ref.velocity ** 2)

    f = jax.jit(f)
    durs = jnp.stack([jnp.asarray(m.t_jerk), jnp.asarray(m.t_acc), jnp.asarray(m.t_cruise)])
    grad = jax.jit(jax.grad(f))(durs)
    assert np.all(np.isfinite(grad)) and np.any(grad != 0)
    h = 1e-7
    for idx in [(0, 1), (1, 4), (2, 4), (2, 2), (0, 5)]:
        e = jnp.zeros_like(durs).at[idx].set(h)
        fd = (f(durs + e) - f(durs - e)) / (2 * h)
        assert float(grad[idx]) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)


def test_batched_motions_and_times():
    rng = np.random.default_rng(3)
    lo, hi = np.array([-0.1, -0.1, -0.5, -0.2]), np.array([0.1, 0.1, -0.35, 0.2])
    motions = [tr.through(rng.uniform(lo, hi, (3, 4)), LIM) for _ in range(5)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *motions)
    times = np.linspace(0.0, 0.6, 50)
    shared = _eval(batch, times)
    own = _eval(batch, np.stack([times * (1 + 0.1 * k) for k in range(5)]))
    assert shared.pose.shape == (5, 50, 4)
    for k, m in enumerate(motions):
        np.testing.assert_allclose(shared.pose[k], _eval(m, times).pose, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(own.velocity[k], _eval(m, times * (1 + 0.1 * k)).velocity,
                                   rtol=1e-13, atol=1e-15)
    # a (2, 3) grid of times for one motion keeps its shape
    assert _eval(motions[0], times[:6].reshape(2, 3)).pose.shape == (2, 3, 4)
    # timing inside jit, from traced deltas
    tj, _, _ = jax.jit(tr.time_optimal)(jnp.asarray(batch.waypoints[:, 1] - batch.waypoints[:, 0]), LIM)
    np.testing.assert_allclose(tj, batch.t_jerk[:, 0])


def test_pick_and_place_cycle():
    pick, place = np.array([-0.13, -0.10, -0.45, 0.0]), np.array([-0.02, 0.10, -0.45, 0.0])
    cycle = tr.pick_and_place(pick, place, approach_height=0.025, dwell_pick=0.2, dwell_place=0.15)
    assert cycle.names == tr.CYCLE_SEGMENTS
    m = cycle.motion
    starts = np.asarray(tr.segment_starts(m))
    seg = dict(zip(cycle.names, range(len(cycle.names))))
    assert starts[seg["contact"] + 1] - starts[seg["contact"]] == pytest.approx(0.2)
    inside = np.linspace(starts[seg["contact"]], starts[seg["contact"] + 1], 7)
    np.testing.assert_allclose(tr.evaluate(m, inside).pose, np.tile(pick, (7, 1)), atol=1e-15)
    above = pick + [0, 0, 0.025, 0]
    np.testing.assert_allclose(m.waypoints[0], above)
    np.testing.assert_allclose(m.waypoints[-1], above)  # periodic
    assert starts[1] == 0.0  # empty approach from the default home
    with_via = tr.pick_and_place(pick, place, via=[[-0.08, 0.0, -0.40, 0.0]])
    assert with_via.names.count("transfer") == 2
    times = tr.sample_times(m, 500.0)
    assert times[1] == pytest.approx(0.002) and times[-1] <= float(tr.motion_duration(m))


def test_bad_input(params):
    with pytest.raises(ValueError, match="row 1 is not finite"):
        tr.through([[0, 0, -0.4, 0], [np.nan, 0, -0.4, 0]])
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        tr.through([[0, 0, -0.4], [0, 0, -0.3]])
    with pytest.raises(ValueError, match=r"n >= 2"):
        tr.through([[0, 0, -0.4, 0]])
    with pytest.raises(ValueError, match="waypoint 1: .*unreachable"):
        tr.through([[0, 0, -0.4, 0], [0, 0, -0.95, 0]], params=params)
    with pytest.raises(ValueError, match="limits.jerk"):
        tr.through([[0, 0, -0.4, 0], [0, 0, -0.3, 0]], LIM._replace(jerk=[1, 1, 0, 1]))
    with pytest.raises(ValueError, match="dwell"):
        tr.through([[0, 0, -0.4, 0], [0, 0, -0.3, 0]], dwell=[-1.0])
    good = tr.through([[0, 0, -0.4, 0], [0, 0, -0.3, 0], [0, 0.1, -0.3, 0]])
    with pytest.raises(ValueError, match="t_cruise: expected finite durations >= 0"):
        tr.check_motion(good._replace(t_cruise=np.array([0.1, -0.2])))
    with pytest.raises(ValueError, match="segment 1 moves but its t_jerk is 0"):
        tr.check_motion(good._replace(t_jerk=np.array([0.02, 0.0])))
    with pytest.raises(ValueError, match=r"t_acc: expected shape \(2,\)"):
        tr.check_motion(good._replace(t_acc=np.zeros(3)))
    with pytest.raises(ValueError, match="approach_height"):
        tr.pick_and_place([0, 0, -0.45, 0], [0, 0.1, -0.45, 0], approach_height=-0.01)
    with pytest.raises(ValueError, match="rate_hz"):
        tr.sample_times(good, 0.0)
