"""hil.virtual: the emulated PD4-C drives (CiA 402, CiA 301 PDO rules, timing, fault injection)."""

import os
import struct
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import THETA0, DecoupledArms, Rig, drive_settings, frames  # noqa: E402

from hil.drive import DriveGroup, DriveSdoError  # noqa: E402
from hil.units import DriveUnits, arm_rad_to_counts, permille_to_arm_torque  # noqa: E402
from hil.virtual import FrameFault, VirtualConfig, frame_kind  # noqa: E402

SOD, FAULT = "SWITCH ON DISABLED", "FAULT"
FAST = drive_settings()


class RecordingArms(DecoupledArms):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.steps = []

    def step(self, tau_arm, duration_s):
        self.steps.append((np.array(tau_arm), duration_s))
        super().step(tau_arm, duration_s)


def up(rig, settings=FAST, enable=True, clock=time.monotonic):
    group = DriveGroup(rig.host_bus, settings=settings, clock=clock)
    group.open()
    group.bring_up()
    if enable:
        group.enable_operation()
    return group


# Waits that only detect a failure are long, so a loaded machine cannot fail a healthy run: the
# tests wait for what they expect (a frame, a state), never for a span of wall-clock time.
GUARD_S = 10.0


def sync_and_collect(group, n=1):
    """n SYNCs, each answered by every drive's TPDO1 (a missing one fails the test)."""
    out = []
    for _ in range(n):
        group.feedback.begin_cycle()
        group.send_sync()
        assert group.feedback.wait_all_fresh(GUARD_S), "a TPDO1 did not come"
        out.append(group.feedback.snapshot())
    return out


def wait_for(condition, what: str, guard_s: float = GUARD_S) -> None:
    """Poll ``condition`` (another thread makes it true); the guard only turns a hang into a failure."""
    deadline = time.monotonic() + guard_s
    while not condition():
        assert time.monotonic() < deadline, f"{what}: not within {guard_s:g} s"
        time.sleep(0.001)


def settled(rig, group):
    """Every frame sent before this call has been handled by the virtual drives: they handle frames
    in order, so once the answer to a later SDO read is in, the earlier frames were handled."""
    group.sdo_read(0, 0x6041, 0, "statusword")
    return frames(rig.sniffed())


def test_frame_kinds_and_rules():
    assert frame_kind(0x80) == ("sync", None) and frame_kind(0x183) == ("tpdo1", 3)
    assert frame_kind(0x302) == ("rpdo2", 2) and frame_kind(0x704) == ("heartbeat", 4) and frame_kind(0x82) == ("emcy", 2)
    rule = FrameFault("drop", kind="tpdo", node_id=2, remaining=1)
    assert rule.matches(0x182) and rule.matches(0x282) and not rule.matches(0x183) and not rule.matches(0x202)
    with pytest.raises(ValueError, match="unknown frame kind"):
        FrameFault("drop", kind="tpod1")
    with pytest.raises(ValueError):
        VirtualConfig(mode="fast")


def test_lockstep_plant_time_torque_limit_and_slope():
    plant = RecordingArms()
    with Rig(plant) as rig:
        group = up(rig, drive_settings(max_torque_permille=300, torque_slope_permille_per_s=100_000))
        sync_and_collect(group)  # SYNC 0: samples theta(0), no advance
        assert plant.steps == []
        group.send_torques([100, -300, 250, 0])
        sync_and_collect(group)  # SYNC 1: one period with the torque received before it
        group.send_torques([0, 0, 0, 0])
        group.send_controlwords(0x07, range(4))  # SWITCHED ON: torque off, whatever the target
        group.send_torques([50, 50, 50, 50])
        sync_and_collect(group, 2)
        group.shutdown()
        group.close()
    durations = [d for _, d in plant.steps]
    assert durations == [1e-3] * 3
    np.testing.assert_array_equal(plant.steps[0][0], permille_to_arm_torque(np.array([100, -100, 100, 0])))  # slope 100/ms
    assert not plant.steps[1][0].any() and not plant.steps[2][0].any()


def test_max_torque_0x6072_caps_the_applied_torque():
    plant = RecordingArms()
    with Rig(plant) as rig:
        group = up(rig, drive_settings(max_torque_permille=1000, torque_slope_permille_per_s=10**6))
        group.sdo_write(0, 0x6072, 0, 40, "max torque")  # an SDO write lowers the drive limit
        sync_and_collect(group)
        group.send_torques([900, -900, 30, 0])
        sync_and_collect(group)
        group.shutdown()
        group.close()
    np.testing.assert_array_equal(plant.steps[0][0], permille_to_arm_torque(np.array([40, -900, 30, 0])))


def test_tpdos_follow_the_mapping_and_nmt_state():
    plant = DecoupledArms()
    with Rig(plant) as rig:
        group = DriveGroup(rig.host_bus, settings=FAST)
        group.open()
        group.send_sync()  # pre-operational: no PDO
        assert not [c for c, _ in settled(rig, group) if 0x180 <= c < 0x500]
        group.bring_up()
        n = len(rig.sniffed())
        group.send_sync()
        tpdos = lambda: [(c, d) for c, d in frames(rig.sniffed()[n:]) if 0x181 <= c <= 0x184]  # noqa: E731
        wait_for(lambda: len(tpdos()) >= 4, "the TPDO1 of every drive")
        tpdo = tpdos()
        counts = arm_rad_to_counts(plant.theta(), DriveUnits())
        assert tpdo == [(0x180 + i, struct.pack("<ii", counts[i - 1], 0)) for i in (1, 2, 3, 4)]
        group.shutdown()
        group.close()


def test_cia301_pdo_mapping_rules_are_enforced():
    with Rig() as rig:
        group = up(rig, enable=False)
        with pytest.raises(DriveSdoError, match="0x08000022"):  # mapping of a valid PDO
            group.sdo_write(0, 0x1A00, 0, 0, "map")
        group.sdo_write(0, 0x1800, 1, 0x8000_0181, "disable")
        with pytest.raises(DriveSdoError, match="0x08000022"):  # sub-index 0 must be 0 first
            group.sdo_write(0, 0x1A00, 1, 0x6041_0010, "entry")
        group.sdo_write(0, 0x1A00, 0, 0, "count")
        group.sdo_write(0, 0x1A00, 1, 0x6072_0010, "entry")
        with pytest.raises(DriveSdoError, match="0x06040041"):  # 0x6072 is not mappable
            group.sdo_write(0, 0x1A00, 0, 1, "count")
        for sub in range(1, 4):
            group.sdo_write(0, 0x1A00, sub, 0x6064_0020, "entry")
        with pytest.raises(DriveSdoError, match="0x06040042"):  # 96 bits > 64
            group.sdo_write(0, 0x1A00, 0, 3, "count")
        group.shutdown()
        group.close()


def test_heartbeat_and_emcy():
    with Rig() as rig:
        group = up(rig, drive_settings(heartbeat_ms=20), enable=False)
        wait_for(lambda: sum(c == 0x703 for c, _ in frames(rig.sniffed())) >= 4, "node 3's heartbeats")
        rig.robot.set_fault(2, error_code=0x2310)
        emcy, fault = (0x82, bytes([0x10, 0x23, 0x01, 0, 0, 0, 0, 0])), (0x282, struct.pack("<H", 0x0208))
        wait_for(lambda: {emcy, fault} <= set(frames(rig.sniffed())), "node 2's EMCY and FAULT statusword")
        f = frames(rig.sniffed())
        group.shutdown()
        group.close()
    beats = [d for c, d in f if c == 0x703]
    assert len(beats) >= 4 and beats[-1] == bytes([0x05])
    assert emcy in f and fault in f


@pytest.mark.parametrize("busy", [False, True])
def test_polled_reception_leaves_frames_queued_until_drained(busy):
    """While polling no receive thread runs: heartbeats wait on the bus until drain(); wait_tpdos
    receives the TPDOs itself; end_polling() starts the thread again."""
    with Rig() as rig:
        group = up(rig, drive_settings(heartbeat_ms=10), enable=False)
        group.begin_polling()
        assert group.network.notifier is None
        before = group.feedback.heartbeat_times().copy()
        seen = len(rig.sniffed())
        # the bus hands every frame to each receiver's queue at once: what the sniffer has, the
        # host's queue holds
        wait_for(lambda: {c for c, _ in frames(rig.sniffed()[seen:])} >= {0x701, 0x702, 0x703, 0x704},
                 "a heartbeat of every drive")
        assert np.array_equal(group.feedback.heartbeat_times(), before)  # queued, not handled
        assert group.drain() >= 4
        assert np.all(group.feedback.heartbeat_times() > before)
        group.feedback.begin_cycle()
        group.send_sync()
        assert group.wait_tpdos(GUARD_S, busy=busy)
        assert group.feedback.snapshot().fresh.all()
        group.feedback.begin_cycle()
        assert not group.wait_tpdos(0.005, busy=busy)  # no SYNC, no TPDO: the deadline ends the wait
        group.end_polling()
        assert group.network.notifier is not None
        report = group.shutdown()
        group.close()
    assert report.all_power_off


def test_freeze_encoder_and_scheduled_actions():
    plant = DecoupledArms(damping=0.0)
    plant.w[:] = 1.0  # all arms turning at 1 rad/s
    with Rig(plant) as rig:
        group = up(rig, enable=False)
        rig.robot.freeze_encoder(3, at_cycle=2)
        snaps = sync_and_collect(group, 5)
        group.shutdown()
        group.close()
    counts = np.array([s.counts for s in snaps])
    assert np.all(np.diff(counts[:, [0, 1, 3]], axis=0) > 0)
    assert counts[2, 2] == counts[1, 2] and np.all(counts[2:, 2] == counts[1, 2])
    assert snaps[3].velocity_raw[2] == 0 and snaps[3].velocity_raw[0] > 0


def test_dropping_a_counted_number_of_frames():
    with Rig() as rig:
        group = up(rig, enable=False)
        rig.robot.drop_frames(kind="tpdo1", node_id=1, count=2)
        snaps = []
        for _ in range(4):
            group.feedback.begin_cycle()
            group.send_sync()
            # the drives answer a SYNC in node order: once nodes 2-4 are in, node 1's is too, or
            # it was dropped
            wait_for(lambda: group.feedback.snapshot().fresh[1:].all(), "the TPDO1s of nodes 2-4")
            snaps.append(group.feedback.snapshot())
        group.shutdown()
        group.close()
    assert [bool(s.fresh[0]) for s in snaps] == [False, False, True, True]
    assert all(s.fresh[1:].all() for s in snaps)


def test_nmt_reset_node_restores_factory_defaults():
    with Rig() as rig:
        group = up(rig, enable=True)
        n = len(rig.sniffed())
        group.nodes[1].nmt.send_command(0x81)
        wait_for(lambda: (0x702, bytes([0])) in frames(rig.sniffed()[n:]), "node 2's boot-up")
        assert rig.robot.state(2) == SOD and rig.robot.nmt_state(2) == "PRE-OPERATIONAL"
        assert group.sdo_read(1, 0x6072, 0, "max torque") == 0
        assert (0x702, bytes([0])) in frames(rig.sniffed()[n:])
        group.shutdown()
        group.close()


class Exploding(DecoupledArms):
    def step(self, tau_arm, duration_s):
        self.th = self.th * np.nan


class Raising(DecoupledArms):
    def step(self, tau_arm, duration_s):
        raise FloatingPointError("singular mass matrix")


@pytest.mark.parametrize("plant, reason", [(Exploding(), "non-finite arm angle"), (Raising(), "singular mass matrix")])
def test_a_failing_plant_faults_every_drive(plant, reason):
    with Rig(plant) as rig:
        group = up(rig, enable=True)
        group.send_sync()
        group.send_sync()  # SYNC 1 advances the plant, which fails
        wait_for(lambda: [rig.robot.state(n) for n in (1, 2, 3, 4)] == [FAULT] * 4, "every drive in FAULT")
        assert reason in rig.robot.plant_error
        assert (0x81, bytes([0x00, 0xFF, 0x01, 0, 0, 0, 0, 0])) in frames(rig.sniffed())
        group.shutdown()
        group.close()
        assert rig.robot.errors == []


def test_rpdo_shorter_than_its_mapping_is_refused_with_emcy():
    with Rig() as rig:
        group = up(rig, enable=True)
        group.network.send_message(0x201, bytes([0x10]))  # RPDO1 maps the INT16 target torque
        wait_for(lambda: (0x81, bytes([0x10, 0x82, 0x10, 0, 0, 0, 0, 0])) in frames(rig.sniffed()), "node 1's EMCY")
        assert rig.robot.target_torque_permille()[0] == 0
        group.shutdown()
        group.close()


class StepClock:
    """A clock the test moves: ``now()`` is what it was set to."""

    def __init__(self, t_s: float = 0.0):
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def test_realtime_mode_advances_with_its_clock():
    plant = RecordingArms()
    clock = StepClock(100.0)
    with Rig(plant, mode="realtime", clock=clock) as rig:
        group = up(rig, enable=False, clock=clock)
        clock.t_s += 0.05
        assert plant.steps == []  # the plant clock starts at the first SYNC
        group.send_sync()
        wait_for(lambda: rig.robot.cycle == 0, "the SYNC reaching the robot")
        clock.t_s += 0.2035  # 203 whole ticks of 1 ms; the rest carries over
        wait_for(lambda: sum(d for _, d in plant.steps) >= 0.203 - 1e-9, "the clock thread advancing the plant")
        group.shutdown()
        group.close()
    assert sum(d for _, d in plant.steps) == pytest.approx(0.203, abs=1e-9)


def test_a_flood_of_frames_cannot_hold_the_polling_loop():
    """drain() takes a bounded number of frames; wait_tpdos() ends at its deadline however many
    other frames keep coming."""
    import can

    class Ticks:
        """A clock that moves 1 ms each time it is read: a flood cannot be outrun by a fast machine."""

        t_s = 0.0

        def __call__(self) -> float:
            self.t_s += 1e-3
            return self.t_s

    with Rig() as rig:
        group = up(rig, enable=False)
        group.clock = Ticks()
        group.begin_polling()
        babbler = can.Bus(interface="virtual", channel=rig.channel)
        for _ in range(5000):
            babbler.send(can.Message(arbitration_id=0x7E0, data=b"\x00", is_extended_id=False))
        assert group.drain(max_frames=256) == 256
        group.feedback.begin_cycle()  # no SYNC sent: no TPDO can come
        for busy in (True, False):
            assert not group.wait_tpdos(0.01, busy=busy)  # 10 ms = 10 reads of the clock, then it ends
        assert group.drain(max_frames=10_000) > 4000  # the waits ended with the frames still queued
        babbler.shutdown()
        group.end_polling()
        assert group.shutdown().all_power_off
        group.close()


def test_a_drive_that_loses_the_host_heartbeat_quick_stops_at_the_consumer_time():
    """0x1016 / 0x6007 as bring-up writes them; time on a clock the test moves (lockstep drives
    check the consumer at every SYNC)."""
    clock = StepClock(8.0)  # times in binary fractions: comparisons exact
    settings = drive_settings(consumer_heartbeat_ms=100, host_heartbeat_ms=20)
    with Rig(clock=clock) as rig:
        group = up(rig, settings, enable=True, clock=clock)  # enable_operation sends the first beat at 8.0
        assert [rig.robot.state(n) for n in (1, 2, 3, 4)] == ["OPERATION ENABLED"] * 4
        clock.t_s = 8.0625
        assert group.beat()  # 62.5 ms after the last: due
        assert not group.beat()  # not due again yet
        wait_for(lambda: all(rig.robot.consumer_seen(n) == 8.0625 for n in (1, 2, 3, 4)), "the beat reaching the drives")
        for t, expected in ((8.15625, "OPERATION ENABLED"), (8.1640625, "SWITCH ON DISABLED")):
            clock.t_s = t
            sync_and_collect(group, 1)  # the drives check the consumer on the SYNC
            assert [rig.robot.state(n) for n in (1, 2, 3, 4)] == [expected] * 4, t
        losses = [rig.robot.host_loss(n) for n in (1, 2, 3, 4)]
        f = frames(rig.sniffed())
        group.shutdown()
        group.close()
    for loss in losses:
        assert len(loss) == 1
        (last, expired, acted, before, after), = loss
        assert (last, expired, before, after) == (8.0625, pytest.approx(8.1625), "OPERATION ENABLED", "SWITCH ON DISABLED")
        assert acted == 8.1640625
    assert sum(cob == 0x77F and data == b"\x05" for cob, data in f) == 2  # the host's two beats
    for n in (1, 2, 3, 4):  # heartbeat error, error register generic + communication
        assert (0x80 + n, bytes([0x30, 0x81, 0x11, 0, 0, 0, 0, 0])) in f


def test_host_loss_reaction_follows_0x6007():
    clock = StepClock(0.0)
    for option, state in ((1, "FAULT"), (2, "SWITCH ON DISABLED"), (0, "OPERATION ENABLED")):
        with Rig(clock=clock) as rig:
            settings = drive_settings(consumer_heartbeat_ms=100, abort_connection_option=option)
            group = up(rig, settings, enable=True, clock=clock)
            clock.t_s += 0.2
            sync_and_collect(group, 1)
            assert rig.robot.state(3) == state, option
            assert len(rig.robot.host_loss(3)) == 1
            group.shutdown()
            group.close()


def test_tpdo_inhibit_time_holds_back_a_statusword_change():
    """An event-driven TPDO is not sent again within its inhibit time (0x1801:03, 100 us)."""
    with Rig() as rig:
        group = up(rig, drive_settings(statusword_inhibit_100us=100), enable=True)  # 10 ms
        assert group.sdo_read(1, 0x1801, 3, "inhibit") == 100
        sync_and_collect(group, 2)  # SYNC 0 at t = 0 (the enable's statusword went out at t = 0), SYNC 1 at 1 ms
        rig.robot.set_fault(2, at_cycle=3)
        snaps = sync_and_collect(group, 12)  # SYNC 2..13, t = 2..13 ms
        group.shutdown()
        group.close()
    faulted = [k for k, snap in enumerate(snaps, start=2) if snap.statusword[1] & 0x0008]
    assert faulted[0] == 10  # the fault at 3 ms reached the host with the 10 ms TPDO after the last


def test_test_double_keeps_a_constant_torque_motion_exact():
    """The double integrates J w' = tau exactly enough: with no damping, w(t) = tau t / J, and its
    semi-implicit Euler substeps give theta(t) = theta0 + tau t^2 / 2J (1 + 1/n) for n substeps."""
    arms = DecoupledArms(damping=0.0)
    tau = np.array([0.1, -0.2, 0.0, 0.05])
    arms.step(tau, 0.1)
    n = 400  # 0.1 s in substeps of 0.25 ms
    np.testing.assert_allclose(arms.theta_dot(), tau * 0.1 / 0.05, rtol=1e-12)
    # each substep rounds theta (under 2 rad) by at most half an ulp; the 1/n term is 2.5e-6 rad
    np.testing.assert_allclose(arms.theta() - THETA0, tau * 0.1**2 / 0.1 * (1 + 1 / n), rtol=0,
                               atol=n * np.spacing(2.0))
