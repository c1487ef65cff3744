"""hil.safety: every check trips on what it guards and stays quiet otherwise."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.feedback import Snapshot
from hil.safety import (
    DelayMonitor,
    EncoderJumpMonitor,
    ModelCheck,
    Safety,
    StuckEncoderMonitor,
    SafetyConfig,
    TpdoMonitor,
    Watchdog,
    WorkspaceBox,
    check_emcy,
    check_heartbeat,
    check_singularity,
    check_statusword,
    check_tracking,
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
    assert safety.checks_off == ("watchdog", "statusword age", "singularity margins", "delay")
    assert safety.check_feedback(_snapshot()) is None
    assert "EMCY" in safety.check_feedback(_snapshot(emcy=[(1, 0x1000, 1)], statusword=np.full(4, 0x0208)))
    assert "malformed" in safety.check_feedback(_snapshot(malformed=["node 1: TPDO1 has 6 bytes"]))
    assert safety.check_pose(None) == "a workspace box is set but the controller state exposes no pose estimate"
    assert safety.check_pose(np.array([0.0, 0.0, -0.45, 0.0])) is None
    no_box = Safety(SafetyConfig(), NODES, 1e-3, DriveUnits(), paced=True, heartbeat=False, statusword_max_age_s=0.1)
    assert no_box.checks_off == ("heartbeat", "workspace", "singularity margins", "delay")
    assert no_box.check_pose(None) is None
    assert no_box.check_feedback(_snapshot(statusword_age_s=np.array([0.0, 0.0, 0.12, 0.0]))) == (
        "node 3: no statusword for 120.0 ms (limit 100.0 ms)")


def test_singularity_margins_name_the_measure_its_value_the_margin_and_the_pose():
    pose = np.array([0.042, 0.007, -0.457, 0.101])
    assert check_singularity([0.3, 0.07], 0.05, 0.06, pose) is None
    assert check_singularity([0.3, 0.0412], 0.05, 0.06, pose) == (
        "parallel singularity measure 0.0412 below the gains file's margin 0.06 at pose [0.042, 0.007, -0.457, 0.101] "
        "(the gains were verified only above it)")
    assert check_singularity([0.01, 0.5], 0.05, 0.06).startswith("serial singularity measure 0.0100 below")
    assert check_singularity([0.3, np.nan], 0.05, 0.06).startswith("parallel singularity measure nan")
    assert check_singularity([0.0, 0.0], 0.0, 0.0) is None  # margins 0 (a /1 file): no check
    safety = Safety(SafetyConfig(parallel_margin=0.06), NODES, 1e-3, DriveUnits())
    assert "singularity margins" not in safety.checks_off
    assert safety.check_pose(pose, None) == (
        "singularity margins are set but the controller state exposes no singularity measures")
    assert safety.check_pose(pose, np.array([0.3, 0.05])).startswith("parallel singularity measure 0.0500 below")
    assert Safety(SafetyConfig(workspace=BOX, parallel_margin=0.06), NODES, 1e-3, DriveUnits()).check_pose(
        np.array([0.3, 0.0, -0.45, 0.0]), np.array([0.3, 0.5])).startswith("pose x = 0.3000 outside")


def test_tracking_error_beyond_the_bound_trips_naming_the_axis_and_phi_wraps():
    bound = (0.002, 0.002, 0.005, 0.02)
    ref = np.array([0.01, -0.02, -0.45, 3.13])
    assert check_tracking(ref + [0.0019, -0.0019, 0.0049, 0.0199], ref, bound) is None
    assert check_tracking(ref + [0.0, 0.0021, 0.0, 0.0], ref, bound) == (
        "tracking error y +2.10 mm beyond the bound 2 mm (estimate [0.01, -0.0179, -0.45, 3.13], reference "
        "[0.01, -0.02, -0.45, 3.13])")
    assert check_tracking(ref - [0.0, 0.0, 0.0051, 0.0], ref, bound).startswith("tracking error z -5.10 mm beyond")
    wrapped = ref.copy()
    wrapped[3] = 3.13 + 0.015 - 2 * np.pi  # 15 mrad from the reference across +-pi
    assert check_tracking(wrapped, ref, bound) is None
    assert check_tracking(ref + [0.0, 0.0, 0.0, 0.021], ref, bound).startswith("tracking error phi +21.00 mrad")
    assert check_tracking(ref + [np.nan, 0, 0, 0], ref, bound).startswith("tracking error x +nan mm")
    safety = Safety(SafetyConfig(tracking_bound=bound), NODES, 1e-3, DriveUnits())
    assert safety.check_pose(ref, None, ref + [0.003, 0, 0, 0]).startswith("tracking error x -3.00 mm")
    assert safety.check_pose(ref, None, ref) is None
    assert safety.check_pose(ref, None, None) == (
        "a tracking bound is set but the controller state exposes no pose estimate or reference")
    assert Safety(SafetyConfig(), NODES, 1e-3, DriveUnits()).check_pose(ref, None, ref + 1.0) is None  # no bound
    with pytest.raises(ValueError, match="tracking_bound must be 4 bounds > 0"):
        SafetyConfig(tracking_bound=(0.01, 0.01, 0.0, 0.1))


def test_delay_median_over_the_window_trips_and_single_late_cycles_do_not():
    monitor = DelayMonitor((0.0, 0.02), 0.01, window=5, warn_s=0.005)
    delays = [0.011, 0.5, 0.012, 0.011, 0.6, 0.012, 0.013, 0.010]  # two late cycles in any five
    assert [monitor.check(d, k) for k, d in enumerate(delays)] == [None] * len(delays)
    assert monitor.warnings == []
    assert monitor.check(0.5, 8) is None and monitor.check(0.03, 9) is None  # two of the last five out
    reason = monitor.check(0.04, 10)  # three of five: the median, 30 ms, is out
    assert reason == ("measured delay (SYNC to the torque's RPDO) median 30.00 ms over the last 5 cycles is outside "
                      "the gains file's verified delays [0, 20] ms (cycle 10)")


def test_delay_far_from_the_compensated_one_warns_once_and_runs_on():
    monitor = DelayMonitor((0.0, 0.02), 0.015, window=3, warn_s=0.005)
    assert [monitor.check(0.002, k) for k in range(6)] == [None] * 6
    assert monitor.warnings == ["measured delay median 2.00 ms over the last 3 cycles differs from the compensated "
                                "delay 15 ms by more than 5 ms (cycle 2)"]
    short = DelayMonitor((0.0, 0.0), 0.0, window=101, warn_s=0.005)
    for k in range(10):
        assert short.check(0.007, k) is None  # fewer cycles than the window: judged at the end
    short.finish()
    assert short.warnings == [
        "measured delay (SYNC to the torque's RPDO) median 7.00 ms over the run's 10 cycles (shorter than the "
        "101-cycle window) is outside the gains file's verified delays [0, 0] ms (cycle 9)",
        "measured delay median 7.00 ms over the run's 10 cycles (shorter than the 101-cycle window) differs from "
        "the compensated delay 0 ms by more than 5 ms (cycle 9)"]


@given(st.lists(st.floats(0.0, 0.05), min_size=1, max_size=40), st.integers(1, 9))
def test_delay_verdict_is_the_window_median(delays, window):
    """Odd windows: the check trips exactly when the median of the last `window` delays is out."""
    window = 2 * (window // 2) + 1
    monitor = DelayMonitor((0.01, 0.03), None, window=window, warn_s=0.005)
    for k, d in enumerate(delays):
        tripped = monitor.check(d, k) is not None
        median = np.median(delays[max(0, k + 1 - window):k + 1])
        assert tripped == (k + 1 >= window and not 0.01 <= median <= 0.03)
        if tripped:
            break


def test_config_validation():
    with pytest.raises(ValueError):
        SafetyConfig(torque_limit_permille=0)
    with pytest.raises(ValueError):
        SafetyConfig(watchdog_s=0)
    with pytest.raises(ValueError, match="parallel_margin must be a singularity measure in"):
        SafetyConfig(parallel_margin=-0.1)
    with pytest.raises(ValueError, match="delay_range_s must be"):
        SafetyConfig(delay_range_s=(0.02, 0.0))
    with pytest.raises(ValueError, match="model_factor must be 0 \\(off\\) or a factor >= 1"):
        SafetyConfig(model_factor=0.5)
    with pytest.raises(ValueError, match="model_still_cycles must be >= 1 and model_floor_counts a count >= 0"):
        SafetyConfig(model_floor_counts=-1.0)


def _report(displacement, bound):
    return np.array([displacement, bound], dtype=np.float64)


def test_the_model_check_names_a_still_arm_the_model_puts_beyond_its_limit():
    check = ModelCheck(NODES, factor=2.0, still_cycles=3, floor=3.0)
    fresh = np.ones(4, bool)
    bound = [1.6, 2.6, 2.6, 1.6]  # limits 3.2 (the floor 3 below it), 5.2, 5.2, 3.2
    moving = np.array([100, 200, 300, 400])
    for k in range(4):  # every arm moving: whatever the model says, no arm stood still
        check.observe(moving + k, fresh)
        assert check.check(_report([9.0, 9.0, 9.0, 9.0], bound)) is None
    frozen = moving + 3
    for k in range(1, 3):  # node 2 still for 1, then 2 cycles: not yet still_cycles
        check.observe(frozen + np.array([k, 0, -k, k]), fresh)
        assert check.check(_report([0.0, 9.0, 0.0, 0.0], bound)) is None
    check.observe(frozen + np.array([3, 0, -3, 3]), fresh)
    assert check.check(_report([0.0, 5.2, 0.0, 0.0], bound)) is None  # at the limit, not beyond
    assert check.check(_report([0.0, -5.3, 0.0, 0.0], bound)) == (
        "node 2: encoder disagrees with the model: its count stood still for 3 cycles while the torques sent and the "
        "other arms' motion put the arm -5.3 counts away (limit 5.2: 2 x the quantisation bound 2.6, at least 3)")
    assert check.check(_report([9.0, 0.0, 0.0, 0.0], bound)) is None  # arm 1 beyond, but it moved
    assert check.check(_report([0.0, np.nan, 0.0, 0.0], bound)).startswith("node 2: encoder disagrees")  # unusable
    assert check.check(None) is None  # a controller without the report: nothing to check
    tight = ModelCheck(NODES, factor=2.0, still_cycles=1, floor=3.0)
    tight.observe(moving, fresh)
    tight.observe(moving, fresh)  # all four still one cycle
    assert tight.check(_report([0.0, 0.0, 0.0, 2.9], [0.5] * 4)) is None  # 2 x 0.5 is below the floor 3
    beyond = tight.check(_report([0.0, 0.0, 0.0, 3.1], [0.5] * 4))
    assert "limit 3.0: 2 x the quantisation bound 0.5, at least 3" in beyond


def test_the_model_check_names_the_arm_still_the_longest_and_restarts_on_a_missing_tpdo():
    check = ModelCheck(NODES, factor=2.0, still_cycles=3)
    fresh = np.ones(4, bool)
    counts = np.array([100, 200, 300, 400])
    check.observe(counts, fresh)
    for k in range(1, 6):  # node 3 still from the start, node 2 from cycle 2
        check.observe(counts + np.array([k, min(k, 2), 0, k]), fresh)
    assert check.still == [0, 3, 5, 0]
    assert check.check(_report([0.0, 9.0, -9.0, 0.0], [1.0] * 4)).startswith("node 3: encoder disagrees")
    check.observe(counts + np.array([6, 2, 0, 6]), np.array([True, True, False, True]))  # node 3's TPDO missing
    assert check.still == [0, 4, 0, 0]
    assert check.check(_report([0.0, 9.0, -9.0, 0.0], [1.0] * 4)).startswith("node 2: encoder disagrees")


def test_the_model_check_is_on_by_default_and_off_in_a_dry_run_or_at_factor_0():
    assert "model check" not in Safety(SafetyConfig(), NODES, 1e-3, DriveUnits()).checks_off
    dry = Safety(SafetyConfig(), NODES, 1e-3, DriveUnits(), expected_state="SWITCHED ON")  # no torque is sent
    off = Safety(SafetyConfig(model_factor=0.0), NODES, 1e-3, DriveUnits())
    for safety in (dry, off):
        assert "model check" in safety.checks_off
        safety.check_feedback(_snapshot())
        assert safety.check_model(_report([99.0] * 4, [1.0] * 4)) is None
    on = Safety(SafetyConfig(), NODES, 1e-3, DriveUnits(), paced=False)
    for _ in range(4):  # the counts go through check_feedback, the report through check_model
        assert on.check_feedback(_snapshot()) is None
    assert on.check_model(_report([0.0, 6.0, 0.0, 0.0], [2.6] * 4)).startswith("node 2: encoder disagrees")
