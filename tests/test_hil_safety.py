"""hil.safety: every check trips on what it guards and stays quiet otherwise."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.feedback import Snapshot
from hil.safety import (
    EncoderJumpMonitor,
    Safety,
    StuckEncoderMonitor,
    SafetyConfig,
    TpdoMonitor,
    Watchdog,
    WorkspaceBox,
    check_emcy,
    check_heartbeat,
    check_statusword,
    check_workspace,
    clamp_torque,
)
from hil.units import INT32_MAX, DriveUnits, int32_wrap

NODES = (1, 2, 3, 4)
BOX = WorkspaceBox(lo=(-0.2, -0.2, -0.55, -0.5), hi=(0.2, 0.2, -0.3, 0.5))


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4).map(np.array),
       st.integers(1, 1000))
def test_clamp_never_beyond_limit_and_non_finite_trips(tau, limit):
    permille, reason = clamp_torque(tau, limit, DriveUnits())
    assert np.all(np.abs(permille) <= limit)
    if np.all(np.isfinite(tau)):
        assert reason is None
    else:
        assert "unusable torque" in reason and not permille.any()


def test_clamp_rejects_a_wrong_shape():
    permille, reason = clamp_torque(np.zeros(3), 1000, DriveUnits())
    assert reason is not None and permille.shape == (4,) and not permille.any()


def test_statusword_fault_bit_and_state():
    enabled = np.array([0x0237] * 4)
    assert check_statusword(NODES, enabled, "OPERATION ENABLED") is None
    faulted = enabled.copy()
    faulted[2] = 0x0208
    assert "node 3: statusword fault bit set, 0x0208 (FAULT)" in check_statusword(NODES, faulted, "OPERATION ENABLED")
    dropped = enabled.copy()
    dropped[1] = 0x0240
    assert "node 2: left OPERATION ENABLED" in check_statusword(NODES, dropped, "OPERATION ENABLED")
    assert check_statusword(NODES, np.array([0x0233] * 4), "SWITCHED ON") is None


def test_emcy_error_reset_does_not_trip():
    assert check_emcy([(2, 0x0000, 0)]) is None
    assert check_emcy([(2, 0x0000, 0), (4, 0x2310, 0x03)]) == "node 4: EMCY error code 0x2310, error register 0x03"


def test_heartbeat_age_state_and_bootup():
    ok_state = np.full(4, 5)
    assert check_heartbeat(NODES, np.full(4, 0.05), ok_state, 0.3) is None
    assert "node 3: no heartbeat for 0.400 s" in check_heartbeat(NODES, np.array([0.0, 0.0, 0.4, 0.0]), ok_state, 0.3)
    assert "node 1: no heartbeat for inf" in check_heartbeat(NODES, np.array([np.inf, 0, 0, 0]), ok_state, 0.3)
    assert "NMT state 0x7F" in check_heartbeat(NODES, np.zeros(4), np.array([5, 127, 5, 5]), 0.3)
    assert "node 2: boot-up" in check_heartbeat(NODES, np.zeros(4), ok_state, 0.3, bootups=[2])


def test_workspace_box():
    assert check_workspace(np.array([0.0, 0.0, -0.45, 0.0]), BOX) is None
    assert "pose z = -0.2500 outside" in check_workspace(np.array([0.0, 0.0, -0.25, 0.0]), BOX)
    assert "unusable" in check_workspace(np.array([0.0, np.nan, -0.45, 0.0]), BOX)
    with pytest.raises(ValueError):
        WorkspaceBox(lo=(0, 0, 0, 0), hi=(1, 1, 0, 1))


def test_watchdog():
    dog = Watchdog(0.005)
    assert dog.check(10.0) is None and dog.check(10.004) is None
    assert "6.00 ms between cycles" in dog.check(10.010)


def test_tpdo_monitor_counts_consecutive_misses_only():
    mon = TpdoMonitor(NODES, max_missed=2)
    fresh, miss2 = np.ones(4, bool), np.array([True, False, True, True])
    assert mon.check(miss2) is None and mon.check(miss2) is None and mon.check(fresh) is None
    assert mon.check(miss2) is None and mon.check(miss2) is None
    assert mon.check(miss2) == "node 2: no position TPDO for 3 cycles (limit 2)"


def test_encoder_jump_modulo_2_32():
    mon = EncoderJumpMonitor(NODES, max_step_counts=100)
    fresh = np.ones(4, bool)
    near_wrap = np.array([INT32_MAX - 10, 0, 0, 0])
    assert mon.check(near_wrap, fresh) is None
    assert mon.check(int32_wrap(near_wrap + np.array([50, 0, 0, 0])), fresh) is None  # crosses the INT32 wrap
    assert "node 1: encoder jump of 200 counts" in mon.check(int32_wrap(near_wrap + np.array([250, 0, 0, 0])), fresh)


def test_encoder_jump_allows_for_missed_samples():
    mon = EncoderJumpMonitor(NODES, max_step_counts=100)
    assert mon.check(np.zeros(4), np.ones(4, bool)) is None
    stale = np.array([True, False, True, True])
    assert mon.check(np.zeros(4), stale) is None
    assert mon.check(np.array([0, 150, 0, 0]), np.ones(4, bool)) is None  # 2 cycles: 200 allowed
    assert mon.check(np.array([0, 351, 0, 0]), np.ones(4, bool)) is not None


def test_reversal_dwell_bound():
    from hil.safety import reversal_dwell_cycles

    assert reversal_dwell_cycles(1, 2) == np.inf  # one count in two cycles: could be nearly at rest
    assert reversal_dwell_cycles(4, 2) == pytest.approx(4.0)  # 1.5 counts/cycle: stops within 4 cycles
    bounds = [reversal_dwell_cycles(c, 2) for c in range(2, 12)]
    assert all(a > b for a, b in zip(bounds, bounds[1:]))  # faster arrivals dwell shorter


def test_stuck_encoder_trips_only_while_the_others_move():
    mon = StuckEncoderMonitor(NODES, window=3, others_counts=12)
    fresh = np.ones(4, bool)
    still = np.array([100, 200, 300, 400])
    move = np.array([2, 3, -2, 2])  # counts per cycle, every arm
    for _ in range(10):  # a robot at rest: every encoder still, nothing trips
        assert mon.check(still, fresh) is None
    mon = StuckEncoderMonitor(NODES, window=3, others_counts=12)
    for k in range(3):  # all four move
        assert mon.check(still + move * k, fresh) is None
    frozen = still + move * 2  # node 2 stops dead at cycle 2 (after 6 counts in 2 cycles); the others go on
    others = np.array([2, 0, -2, 2])
    for k in range(1, 5):  # a reversal after that entry dwells at most 2.76 cycles: 4.1 with the margin
        assert mon.check(frozen + others * k, fresh) is None
    assert mon.check(frozen + others * 5, fresh) == (
        "node 2: encoder stuck: position unchanged for 5 cycles after moving 6 counts in 2 (a reversal dwells at "
        "most 4.1), while the other arms moved 30 counts")
    turn = StuckEncoderMonitor(NODES, window=3, others_counts=12)
    arm2 = [200, 203, 205, 206, 206, 206, 206, 206, 205, 203]  # node 2 slows to a stop and turns back
    for k, c in enumerate(arm2):  # a reversal, however fast the others move: no trip
        assert turn.check(np.array([100 + 5 * k, c, 300 - 5 * k, 400 + 5 * k]), fresh) is None
    slow = StuckEncoderMonitor(NODES, window=3, others_counts=12)
    for k in range(12):  # node 2 arrives slowly (1 count in 2 cycles) and stands while the others race
        assert slow.check(still + np.array([5 * k, min(k, 3) // 2, -5 * k, 5 * k]), fresh) is None
    one = StuckEncoderMonitor(NODES, window=3, others_counts=12)
    for k in range(8):  # one arm moving alone (three still): not one encoder stuck
        assert one.check(still + np.array([9, 0, 0, 0]) * k, fresh) is None
    gap = StuckEncoderMonitor(NODES, window=3, others_counts=12)
    for k in range(3):
        assert gap.check(still + move * k, fresh) is None
    assert gap.check(still, np.array([True, True, False, True])) is None  # a missing TPDO starts afresh
    for k in range(1, 8):  # node 2 then stands: it was not seen arriving, so no entry motion, no trip
        assert gap.check(frozen + others * k, fresh) is None


def test_jump_limit_from_arm_speed():
    limit = EncoderJumpMonitor.step_limit_counts(30.0, 1e-3, DriveUnits())
    assert limit == pytest.approx(30.0 * 1e-3 * 4000 * 60 / 14 / (2 * np.pi))


def _snapshot(**overrides):
    base = dict(counts=np.zeros(4, np.int64), velocity_raw=np.zeros(4, np.int64), fresh=np.ones(4, bool),
                statusword=np.full(4, 0x0237), statusword_age_s=np.zeros(4), heartbeat_age_s=np.zeros(4), heartbeat_state=np.full(4, 5),
                emcy=[], bootups=[], malformed=[])
    base.update(overrides)
    return Snapshot(**base)


def test_safety_bundle_reports_first_reason_and_checks_off():
    safety = Safety(SafetyConfig(workspace=BOX), NODES, 1e-3, DriveUnits(), paced=False)
    assert safety.checks_off == ("watchdog", "statusword age")
    assert safety.check_feedback(_snapshot()) is None
    assert "EMCY" in safety.check_feedback(_snapshot(emcy=[(1, 0x1000, 1)], statusword=np.full(4, 0x0208)))
    assert "malformed" in safety.check_feedback(_snapshot(malformed=["node 1: TPDO1 has 6 bytes"]))
    assert safety.check_pose(None) == "a workspace box is set but the controller state exposes no pose estimate"
    assert safety.check_pose(np.array([0.0, 0.0, -0.45, 0.0])) is None
    no_box = Safety(SafetyConfig(), NODES, 1e-3, DriveUnits(), paced=True, heartbeat=False, statusword_max_age_s=0.1)
    assert no_box.checks_off == ("heartbeat", "workspace") and no_box.check_pose(None) is None
    assert no_box.check_feedback(_snapshot(statusword_age_s=np.array([0.0, 0.0, 0.12, 0.0]))) == (
        "node 3: no statusword for 120.0 ms (limit 100.0 ms)")


def test_config_validation():
    with pytest.raises(ValueError):
        SafetyConfig(torque_limit_permille=0)
    with pytest.raises(ValueError):
        SafetyConfig(watchdog_s=0)
