"""The torque-limited bound (design.plan): toppra's time-optimal parametrisation is feasible,
reaches the torque limit, keeps the straight path, and slows down with a payload."""

import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax import trajectory as tr

pytest.importorskip("toppra")
from design.plan import torque_limited_bound  # noqa: E402
from ragnar_jax.params import with_payload  # noqa: E402

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PLACE = np.array([-0.02, 0.10, -0.45, 0.0])
UP = np.array([0.0, 0.0, 0.025, 0.0])


@pytest.fixture(scope="module")
def transfer():
    return tr.through(np.stack([PICK + UP, PLACE + UP, PLACE + UP]), dwell=[0.0, 0.05])


def test_bound_is_feasible_and_tight(params, transfer):
    b = torque_limited_bound(params, transfer, gridpoints=101)
    limit = float(rj.arm_torque_limit(params))
    peak = np.max(np.abs(b.torque))
    assert limit * 0.97 < peak < limit * 1.02, peak  # time-optimal: an arm at its limit
    assert b.segment_durations[1] == pytest.approx(0.05)  # the dwell is kept
    assert b.duration == pytest.approx(b.segment_durations.sum())
    # faster than the jerk-limited move under the default limits, which the torque never bounds
    assert b.segment_durations[0] < float(tr.motion_duration(transfer)) - 0.05
    # on the straight line, from rest to rest
    s = (b.pose[:, 0] - PICK[0]) / (PLACE[0] - PICK[0])
    np.testing.assert_allclose(b.pose, (PICK + UP) + s[:, None] * (PLACE - PICK), atol=1e-6)
    np.testing.assert_allclose(b.velocity[[0, -1]], 0.0, atol=1e-6)


def test_payload_slows_it(params, transfer):
    light = torque_limited_bound(params, transfer, gridpoints=101)
    heavy = torque_limited_bound(params, transfer, payload=0.5, gridpoints=101)
    assert heavy.duration > light.duration + 1e-3
    with pytest.raises(ValueError, match="payload"):
        with_payload(params, -0.1)
