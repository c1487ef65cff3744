"""Singularity-free regions and paths (ragnar_jax.regions): where det(J_a) changes sign, the
labels, the dense path check, and the planner, which bends or refuses but never returns a path
that comes under the margins or crosses the surface."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ragnar_jax import regions as rg

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PLACE = np.array([-0.02, 0.10, -0.45, 0.0])
UP = np.array([0.0, 0.0, 0.025, 0.0])


def test_surface_where_the_issue_measured_it(params):
    """On lines along x, det(J_a) changes sign once among the reachable poses, in the bands of
    issue 15 (each widened by half a grid step) for every y in {-0.1, 0, 0.1}, phi in {-0.3, 0, 0.3}."""
    bands = {-0.32: (0.005, 0.02), -0.38: (0.015, 0.035), -0.45: (0.03, 0.055), -0.52: (0.06, 0.105)}
    xs = np.arange(-0.15, 0.15 + 1e-9, 0.0025)
    lines = [(z, y, phi) for z in bands for y in (-0.1, 0.0, 0.1) for phi in (-0.3, 0.0, 0.3)]
    poses = np.array([[x, y, z, phi] for z, y, phi in lines for x in xs])
    r = rg.chunked_regions(params, poses, rg.Margins())
    side = r.side.reshape(len(lines), len(xs))
    for (z, y, phi), s in zip(lines, side):
        s = s[s != 0]  # reachable only
        xr = xs[side[lines.index((z, y, phi))] != 0]
        flips = np.flatnonzero(s[1:] != s[:-1])
        assert len(flips) == 1, (z, y, phi, xr[flips])
        assert s[0] == rg.POSITIVE  # the -x side is the positive one
        lo, hi = bands[z]
        assert lo <= xr[flips[0]] + 0.00125 <= hi, (z, y, phi, xr[flips[0]])


def test_labels(params):
    poses = np.array([PICK, PLACE, [0.12, 0.0, -0.40, 0.0], [0.04, 0.0, -0.45, 0.0],
                      [0.0, 0.0, -0.95, 0.0]])
    r = rg.pose_regions(params, poses)
    np.testing.assert_array_equal(r.label, [rg.POSITIVE, rg.POSITIVE, rg.NEGATIVE,
                                            rg.NEAR_SINGULAR, rg.UNREACHABLE])
    np.testing.assert_array_equal(r.reachable, [True, True, True, True, False])
    np.testing.assert_allclose(r.signed_parallel, r.side * r.parallel)
    assert float(r.signed_parallel[2]) < -0.06 < 0.06 < float(r.signed_parallel[1])
    # the label follows the margins: under a 0.1 parallel margin the place is too close
    assert int(rg.pose_regions(params, PLACE, rg.Margins(0.15, 0.1)).label) == rg.NEAR_SINGULAR
    assert rg.pose_regions(params, np.zeros((2, 3, 4)) + PICK).label.shape == (2, 3)


def test_region_map(params):
    """The x-z slice at y = phi = 0: positive on the -x side, negative on the +x side, a
    near-singular band between them that crosses every reachable row."""
    m = rg.region_map(params, shape=(11, 31))
    assert m.label.shape == (11, 31) and m.x[0] == -0.15 and m.z[-1] == -0.30
    for row, sp in zip(m.label, m.signed_parallel):
        seen = row != rg.UNREACHABLE
        assert sp[seen][0] > 0 > sp[seen][-1]  # each reachable row runs from + to -
        assert rg.NEAR_SINGULAR in row[seen]
    assert rg.NEGATIVE in m.label and rg.POSITIVE in m.label
    np.testing.assert_array_equal(np.sign(m.signed_parallel)[m.label == rg.POSITIVE], 1.0)


def test_benchmark_cycle_is_clear(params):
    """The issue's benchmark cycle (25 mm approach) stays inside the positive region with the
    default margins; its least parallel measure is at the place pose."""
    w = np.stack([PICK + UP, PICK, PICK + UP, PLACE + UP, PLACE, PLACE + UP, PICK + UP])
    c = rg.check_path(params, w)
    assert c.clear and c.reason is None and not c.crosses
    assert c.min_parallel == pytest.approx(0.0719, abs=5e-4)
    assert c.min_serial == pytest.approx(0.468, abs=1e-3)
    np.testing.assert_allclose(c.worst_parallel_pose, PLACE, atol=1e-9)
    np.testing.assert_array_equal(rg.plan_path(params, PICK + UP, PLACE + UP), [PICK + UP, PLACE + UP])


def test_check_path_finds_crossing_and_dip(params):
    a, b = np.array([-0.05, 0.0, -0.40, 0.0]), np.array([0.12, 0.0, -0.40, 0.0])
    c = rg.check_path(params, np.stack([a, b]))
    assert c.crosses and not c.clear and "crosses the parallel-singular surface" in c.reason
    assert c.min_parallel < 0.01
    # both ends positive, but the corner at x = 0.02 comes under the margin without crossing
    dip = np.array([[-0.05, 0.0, -0.45, 0.0], [0.02, 0.0, -0.45, 0.0], [-0.05, 0.05, -0.45, 0.0]])
    c = rg.check_path(params, dip)
    assert not c.clear and not c.crosses and "parallel measure falls to" in c.reason
    assert c.worst_parallel_pose[0] == pytest.approx(0.02, abs=1e-3)


def test_opposite_sides_refused(params):
    a, b = np.array([-0.05, 0.0, -0.40, 0.0]), np.array([0.12, 0.0, -0.40, 0.0])
    with pytest.raises(ValueError, match=r"opposite sides of the parallel-singular surface "
                                         r"\(det J_a signs \+/-.*no path avoids it"):
        rg.plan_path(params, a, b)


# both ends clear the default margins, the straight line does not (serial measure 0.145)
BEND_A = np.array([-0.041, -0.051, -0.314, -0.18])
BEND_B = np.array([-0.146, 0.064, -0.371, 0.088])


def test_bent_when_the_line_comes_too_close(params):
    straight = rg.check_path(params, np.stack([BEND_A, BEND_B]))
    assert not straight.clear and "serial measure falls to" in straight.reason
    path = rg.plan_path(params, BEND_A, BEND_B)
    assert path.shape == (3, 4)
    np.testing.assert_array_equal(path[[0, -1]], [BEND_A, BEND_B])
    bent = rg.check_path(params, path, spacing=2.5e-4)  # denser than the planner's own check
    assert bent.clear and bent.min_serial >= 0.15 and bent.min_parallel >= 0.06


def test_refused_when_no_candidate_clears(params, monkeypatch):
    """With only the straight line's midpoint to try, the bend fails: a ValueError, not a path."""
    monkeypatch.setattr(rg, "via_candidates", lambda a, b: ((a + b) / 2)[None])
    with pytest.raises(ValueError, match=r"no clear path .*serial measure falls to 0.14"):
        rg.plan_path(params, BEND_A, BEND_B)


# the box's interior, where most poses are reachable
WAYPOINT = st.tuples(st.floats(-0.15, 0.15), st.floats(-0.12, 0.12), st.floats(-0.52, -0.34),
                     st.floats(-0.25, 0.25))


def plan_is_clear_or_refused(params, a, b):
    """Any start and goal: either a ValueError, or a path from start to goal that a check twice
    as dense finds clear (reachable, one side, both measures above the margins)."""
    a, b = np.array(a), np.array(b)
    try:
        path = rg.plan_path(params, a, b)
    except ValueError as e:
        assert any(k in str(e) for k in ("unreachable", "too close to a singularity",
                                         "opposite sides", "no clear path")), str(e)
        return False
    np.testing.assert_array_equal(path[[0, -1]], [a, b])
    c = rg.check_path(params, path, spacing=2.5e-4)
    assert c.clear, c.reason
    return True


@settings(max_examples=25, deadline=None, derandomize=True)  # the same examples every run
@given(WAYPOINT, WAYPOINT)
def test_plan_is_clear_or_refused(params, a, b):
    plan_is_clear_or_refused(params, a, b)


def test_plan_on_fixed_pairs(params):
    """The same property on fixed random pairs: 8 inside the positive region (planned), 8 with
    one end on each side (refused)."""
    rng = np.random.default_rng(7)
    lo, hi = np.array([-0.15, -0.12, -0.52, -0.25]), np.array([0.15, 0.12, -0.34, 0.25])
    cand = rng.uniform(lo, hi, (600, 4))
    label = np.asarray(rg.pose_regions(params, cand).label)
    pos, neg = cand[label == rg.POSITIVE], cand[label == rg.NEGATIVE]
    assert len(pos) >= 16 and len(neg) >= 8
    planned = [plan_is_clear_or_refused(params, pos[2 * k], pos[2 * k + 1]) for k in range(8)]
    assert sum(planned) >= 6, planned
    for k in range(8):
        with pytest.raises(ValueError, match="opposite sides"):
            rg.plan_path(params, pos[k], neg[k])


def test_bad_input(params):
    with pytest.raises(ValueError, match="start: expected finite values"):
        rg.plan_path(params, [np.nan, 0, -0.4, 0], PLACE)
    with pytest.raises(ValueError, match=r"goal: expected shape \(\.\.\., 4\)"):
        rg.plan_path(params, PICK, [0, 0, -0.4])
    with pytest.raises(ValueError, match="margins.parallel: expected a measure in"):
        rg.pose_regions(params, PICK, rg.Margins(0.1, 1.5))
    with pytest.raises(ValueError, match="goal: .*unreachable"):
        rg.plan_path(params, PICK, [0.0, 0.0, -0.95, 0.0])
    with pytest.raises(ValueError, match="goal .* is itself too close to a singularity"):
        rg.plan_path(params, PICK, [0.04, 0.0, -0.45, 0.0])
    with pytest.raises(ValueError, match=r"waypoints: expected shape \(n, 4\) with n >= 2"):
        rg.check_path(params, [PICK])
    with pytest.raises(ValueError, match=r"goal: .*outside the workspace box"):
        rg.plan_path(params, PICK, [-0.13, 0.10, -0.56, 0.0])
    c = rg.check_path(params, [PICK, [-0.13, -0.10, -0.29, 0.0]])
    assert not c.clear and "waypoint 1 [-0.13, -0.1, -0.29, 0.0] lies outside the workspace box" in c.reason
