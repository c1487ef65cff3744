"""hil.loop: the SYNC/PDO loop on the virtual Ragnar, closed loop and every way a run can end."""

import os
import signal
import struct
import sys
import threading

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import (  # noqa: E402
    HOST_SENT,
    DecoupledArms,
    PdGains,
    Rig,
    assert_log_complete,
    drive_settings,
    frames,
    last_rpdo,
    make_pd,
    offline_lockstep,
    read_log,
    rpdo_torques,
)

from hil.drive import DriveStateError  # noqa: E402
from hil.loop import ConfigError, Runner, RunnerConfig, pose_from_state  # noqa: E402
from hil.safety import SafetyConfig, WorkspaceBox  # noqa: E402
from hil.units import counts_to_arm_rad  # noqa: E402

PERIOD = 1e-3
FAST = drive_settings()
FAST_COMBINED = drive_settings(controlword_in_rpdo1=True)
POWER_OFF = {"SWITCH ON DISABLED", "READY TO SWITCH ON", "FAULT", "NOT READY TO SWITCH ON"}
NEAR_HOME = WorkspaceBox(lo=(-0.05, -0.05, -0.5, -0.2), hi=(0.05, 0.05, -0.4, 0.2))


def lockstep_config(tmp_path, name="run", ext=".blf", drive=FAST, **kw):
    # in lockstep a delayed or dropped TPDO never comes within its cycle; the wait only has to
    # outlast a loaded machine's answer to the ones that do come
    return RunnerConfig(paced=False, tpdo_timeout_s=0.5, drive=drive,
                        can_log=tmp_path / f"{name}{ext}", signal_log=tmp_path / f"{name}.npz", **kw)


class Outcome:
    def __init__(self, report, rig, config, error=None):
        self.report, self.error, self.config = report, error, config
        self.states = [rig.robot.state(n) for n in (1, 2, 3, 4)]
        self.targets = rig.robot.target_torque_permille()
        self.sniffed = list(rig.sniffed())
        self.log = read_log(config.can_log)
        self.signals = np.load(config.signal_log)
        self.robot_errors = list(rig.robot.errors)


def run(tmp_path, setup=None, control=None, duration=0.3, rig_kw=None, expect=None, **config_kw):
    config = lockstep_config(tmp_path, **config_kw)
    init_state, control_step = control if control is not None else make_pd()
    with Rig(**(rig_kw or {})) as rig:
        if setup is not None:
            setup(rig.robot)
        runner = Runner(rig.host_bus, config, control_step, init_state)
        if expect is None:
            return Outcome(runner.run(duration), rig, config)
        with pytest.raises(expect) as err:
            runner.run(duration)
        return Outcome(None, rig, config, err.value)


def assert_safe_end(out: Outcome, limit=1000, via_pdo=True):
    """Every drive disabled, last torque 0, log complete, no frame above the torque limit."""
    assert set(out.states) <= POWER_OFF, out.states
    assert not out.targets.any()
    for node_id in (1, 2, 3, 4):
        torque, controlword = last_rpdo(out.log, node_id)
        assert torque == 0
        if via_pdo:
            assert controlword == 0x06
    for node_id, torques in rpdo_torques(out.log).items():
        assert all(abs(t) <= limit for t in torques), f"node {node_id} torque beyond {limit}"
    assert_log_complete(out.log, out.sniffed)
    assert out.robot_errors == []
    report = out.report
    if report is not None:
        assert report.shutdown.all_power_off
        assert report.frames_logged == len(out.log)


def test_closed_loop_matches_the_offline_lockstep_exactly(tmp_path):
    wrench = np.array([1.0, -1.0, 0.5, 0.0])
    init_state, control_step = make_pd()
    out = run(tmp_path, setup=lambda robot: robot.set_wrench(wrench, at_cycle=50), duration=0.4)
    assert out.report.clean and out.report.cycles == 400, out.report.summary()
    offline = offline_lockstep(DecoupledArms(), init_state, control_step, 400, PERIOD, 1000,
                               actions={50: [lambda plant: plant.set_wrench(wrench)]})
    np.testing.assert_array_equal(out.signals["counts"], offline)
    # physics is right too: the static deflection is lever * w / kp
    theta = counts_to_arm_rad(out.signals["counts"], out.config.units)
    deflection = theta[-1] - theta[0]
    np.testing.assert_allclose(deflection, 0.3 * wrench / PdGains().kp, atol=2e-3)
    sent = out.signals["torque_permille"]
    assert np.abs(np.diff(sent, axis=0)).max() <= 100  # the 0x6087 slope never bound
    assert_safe_end(out)


def test_signal_log_matches_the_frames(tmp_path):
    out = run(tmp_path, setup=lambda robot: robot.set_wrench([0.5, 0, 0, 0], at_cycle=5), duration=0.05)
    s = out.signals
    assert s["counts"].shape == (50, 4) and s["pose"].shape == (50, 4)
    np.testing.assert_allclose(s["t_s"], np.arange(50) * PERIOD)
    loop_rpdos = np.array(rpdo_torques(out.log)[1][-50 - 3:-3])  # 3 shutdown frames follow the loop
    np.testing.assert_array_equal(s["torque_permille"][:, 0], loop_rpdos)
    np.testing.assert_allclose(s["theta"], counts_to_arm_rad(s["counts"], out.config.units))
    assert np.all(s["statusword"] == 0x0237) and s["tpdo_fresh"].all()
    assert np.isfinite(s["compute_s"]).all() and str(s["meta_trip"]) == ""
    assert float(s["meta_period_s"]) == PERIOD
    assert_safe_end(out)


def test_one_period_actuation_delay_is_reproduced(tmp_path):
    init_state, control_step = make_pd()
    wrench = np.array([1.0, 0.0, -1.0, 0.0])

    def setup(robot):
        robot.delay_frames(PERIOD / 2, kind="rpdo1", at_cycle=0)
        robot.set_wrench(wrench, at_cycle=10)

    # torque and controlword in one RPDO, so the shutdown's controlwords are delayed too
    out = run(tmp_path, setup=setup, duration=0.2, drive=FAST_COMBINED)
    offline = offline_lockstep(DecoupledArms(), init_state, control_step, 200, PERIOD, 1000,
                               actions={10: [lambda plant: plant.set_wrench(wrench)]}, actuation_delay=1)
    np.testing.assert_array_equal(out.signals["counts"], offline)
    # the delayed shutdown RPDOs never arrive in lockstep: SDO switched the drives off
    assert {x.path for x in out.report.shutdown.nodes} == {"sdo"}
    assert_safe_end(out, via_pdo=False)


def test_one_period_measurement_delay_is_reproduced(tmp_path):
    init_state, control_step = make_pd()
    wrench = np.array([0.0, 1.0, 0.0, -1.0])

    def setup(robot):
        robot.delay_frames(PERIOD / 2, kind="tpdo1", at_cycle=0)
        robot.set_wrench(wrench, at_cycle=10)

    out = run(tmp_path, setup=setup, duration=0.2)
    offline = offline_lockstep(DecoupledArms(), init_state, control_step, 200, PERIOD, 1000,
                               actions={10: [lambda plant: plant.set_wrench(wrench)]}, measurement_delay=1)
    seen = out.signals["counts"]
    np.testing.assert_array_equal(seen[1:], offline[:-1])
    assert out.report.late_tpdo_cycles == 1 and out.report.trip is None
    assert_safe_end(out)


def test_dry_run_keeps_drives_switched_on_with_zero_torque(tmp_path):
    out = run(tmp_path, setup=lambda robot: robot.set_wrench([0, 0, 0, 0]), duration=0.1, dry_run=True)
    assert out.report.clean and out.report.cycles == 100
    assert all(t == 0 for torques in rpdo_torques(out.log).values() for t in torques)
    f = frames(out.sniffed)
    controlwords = [struct.unpack("<H", d)[0] for c, d in f if 0x301 <= c <= 0x304]  # RPDO2
    assert controlwords and 0x0F not in controlwords  # never "enable operation"
    assert not [d for c, d in f if 0x281 <= c <= 0x284 and struct.unpack("<H", d)[0] & 0x6F == 0x27]
    assert np.all(out.signals["statusword"] == 0x0233)
    assert np.all(out.signals["counts"] == out.signals["counts"][0])
    assert_safe_end(out)


def _blow_up_after(t_trip, value):
    init_state, control_step = make_pd()

    def step(state, theta, t_s):
        state, tau = control_step(state, theta, t_s)
        return state, (tau * value if t_s >= t_trip else tau)

    return init_state, step


FAULTS = {
    "tpdo dropped": (dict(setup=lambda r: r.drop_frames(kind="tpdo1", node_id=2, at_cycle=20)),
                     "node 2: no position TPDO for 4 cycles"),
    "tpdo delayed": (dict(setup=lambda r: r.delay_frames(3.5 * PERIOD, kind="tpdo1", node_id=4, at_cycle=20)),
                     "node 4: no position TPDO for 4 cycles"),
    "fault bit": (dict(setup=lambda r: (r.drop_frames(kind="emcy"), r.set_fault(3, at_cycle=30))),
                  "node 3: statusword fault bit set, 0x0208 (FAULT)"),
    "emcy": (dict(setup=lambda r: (r.drop_frames(kind="tpdo2"), r.set_fault(1, error_code=0x2310, at_cycle=30))),
             "node 1: EMCY error code 0x2310"),
    "heartbeat stopped": (dict(setup=lambda r: r.stop_heartbeat(2, at_cycle=10), duration=2.0,
                               drive=drive_settings(heartbeat_ms=20),
                               safety=SafetyConfig(heartbeat_timeout_s=0.08)),
                          "node 2: no heartbeat for"),
    "encoder frozen": (dict(setup=lambda r: (r.freeze_encoder(2, at_cycle=10), r.set_wrench([0, 20, 0, 0], at_cycle=20),
                                             r.freeze_encoder(2, False, at_cycle=120))),
                       "node 2: encoder jump of"),
    "leaves workspace": (dict(setup=lambda r: r.set_wrench([30, 0, 0, 0], at_cycle=10),
                              safety=SafetyConfig(workspace=NEAR_HOME)),
                         "pose x = 0.05"),
    "nan torque": (dict(control=_blow_up_after(0.03, np.nan)), "controller returned an unusable torque"),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_every_fault_trips_and_ends_disabled(tmp_path, name):
    kwargs, reason = FAULTS[name]
    out = run(tmp_path, **kwargs)
    assert out.report.trip is not None and reason in out.report.trip, out.report.trip
    assert 0 < out.report.cycles < 2000
    assert str(out.signals["meta_trip"]) == out.report.trip
    assert out.signals["counts"].shape[0] == out.report.cycles + 1  # the tripping cycle is logged
    assert_safe_end(out)


def test_saturating_controller_never_sends_beyond_the_limit(tmp_path):
    limited = drive_settings(max_torque_permille=300)
    out = run(tmp_path, control=_blow_up_after(0.0, 1e4), setup=lambda r: r.set_wrench([0.1, 0, 0, -0.1], at_cycle=1),
              duration=0.05, drive=limited, safety=SafetyConfig(torque_limit_permille=300))
    torques = [t for ts in rpdo_torques(out.log).values() for t in ts]
    assert max(abs(t) for t in torques) == 300
    assert_safe_end(out, limit=300)


def test_lost_rpdos_end_disabled_through_sdo(tmp_path):
    def setup(robot):
        robot.drop_frames(kind="rpdo1", node_id=3, at_cycle=20)  # torque
        robot.drop_frames(kind="rpdo2", node_id=3, at_cycle=20)  # controlword

    out = run(tmp_path, setup=setup, duration=0.1)
    assert out.report.trip is None
    paths = [x.path for x in out.report.shutdown.nodes]
    assert paths == ["pdo", "pdo", "sdo", "pdo"]
    assert_safe_end(out, via_pdo=False)


def test_workspace_box_without_a_pose_estimate_trips(tmp_path):
    init_state, control_step = make_pd()
    no_pose = (lambda th: {"ref": th, "prev": th}, lambda s, th, t: (s, np.zeros(4)))
    out = run(tmp_path, control=no_pose, safety=SafetyConfig(workspace=NEAR_HOME), duration=0.05)
    assert out.report.trip == "a workspace box is set but the controller state exposes no pose estimate"
    assert_safe_end(out)


def test_controller_exception_propagates_after_shutdown(tmp_path):
    init_state, control_step = make_pd()

    def step(state, theta, t_s):
        if t_s >= 0.03:
            raise RuntimeError("controller blew up")
        return control_step(state, theta, t_s)

    out = run(tmp_path, control=(init_state, step), expect=RuntimeError)
    assert "controller blew up" in str(out.error)
    assert any("shutdown: node 1: 0x0231 (READY TO SWITCH ON) via pdo" in note for note in out.error.__notes__)
    assert out.signals["counts"].shape[0] == 30 and str(out.signals["meta_error"]).startswith("RuntimeError")
    assert_safe_end(out)


def test_keyboard_interrupt_in_the_loop_ends_like_a_trip(tmp_path):
    init_state, control_step = make_pd()

    def step(state, theta, t_s):
        if t_s >= 0.02:
            raise KeyboardInterrupt
        return control_step(state, theta, t_s)

    out = run(tmp_path, control=(init_state, step))
    assert out.report.trip == "interrupted (KeyboardInterrupt)" and out.report.cycles == 20
    assert_safe_end(out)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_end_the_run_safely(tmp_path, signum):
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    timer = threading.Timer(0.4, lambda: os.kill(os.getpid(), signum))
    timer.start()
    try:
        out = run(tmp_path, duration=10.0)
    finally:
        timer.cancel()
    assert out.report.trip == f"interrupted ({signal.Signals(signum).name})"
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers
    assert_safe_end(out)


class FlakyBus(VirtualBus):
    """Fails one send (an ENOBUFS-like transmit error) at the n-th RPDO."""

    fail_at = 60

    def send(self, msg, timeout=None):
        if 0x201 <= msg.arbitration_id <= 0x204:
            self.rpdos = getattr(self, "rpdos", 0) + 1
            if self.rpdos == self.fail_at:
                raise can.CanOperationError("transmit buffer full")
        super().send(msg, timeout)


def test_bus_error_propagates_after_shutdown(tmp_path):
    out = run(tmp_path, rig_kw=dict(host_bus_class=FlakyBus), expect=can.CanOperationError)
    assert "transmit buffer full" in str(out.error)
    assert_safe_end(out)


class DeafBus(VirtualBus):
    """Receiving fails for good after the 50th SYNC sent (a controller gone bus-off, say)."""

    def send(self, msg, timeout=None):
        if msg.arbitration_id == 0x080:
            self.syncs = getattr(self, "syncs", 0) + 1
        super().send(msg, timeout)

    def _recv_internal(self, timeout):
        if getattr(self, "syncs", 0) >= 50:
            raise can.CanOperationError("receive: bus off")
        return super()._recv_internal(timeout)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the receive thread dies too
def test_receive_error_in_the_loop_propagates_and_the_drives_still_end_disabled(tmp_path):
    from hil.drive import DriveError

    out = run(tmp_path, rig_kw=dict(host_bus_class=DeafBus), expect=DriveError)
    assert "CAN bus receive failed" in str(out.error) and "bus off" in str(out.error)
    assert out.signals["counts"].shape[0] == 49  # cycle 50 failed while waiting for its TPDOs
    # the host still sends: zero torque, quick stop and disable reach the drives (unconfirmed)
    assert set(out.states) <= POWER_OFF and not out.targets.any()
    for node_id in (1, 2, 3, 4):
        assert last_rpdo(out.log, node_id) == (0, 0x06)


def test_drive_that_never_confirms_stops_the_run_before_any_torque(tmp_path):
    out = run(tmp_path, setup=lambda r: r.ignore_controlword(3), expect=DriveStateError)
    assert str(out.error).startswith("node 3: ready to switch on (controlword 0x06)")
    assert out.signals["counts"].shape[0] == 0
    assert all(t == 0 for torques in rpdo_torques(out.log).values() for t in torques)
    assert not [c for c, _ in frames(out.sniffed) if c == 0x80]  # no SYNC: the loop never started
    assert_safe_end(out)


@pytest.mark.parametrize("ext", [".asc", ".blf", ".log"])
def test_every_log_format_is_complete(tmp_path, ext):
    out = run(tmp_path, ext=ext, duration=0.03)
    assert out.report.frames_logged == len(out.log) > 100
    assert_safe_end(out)


def test_bad_configuration_sends_nothing(tmp_path):
    with Rig() as rig:
        with pytest.raises(ConfigError, match="exceeds the drive limit"):
            Runner(rig.host_bus, RunnerConfig(safety=SafetyConfig(torque_limit_permille=2000)), *make_pd()[::-1])
        with pytest.raises(ConfigError, match="shorter than one period"):
            Runner(rig.host_bus, lockstep_config(tmp_path), make_pd()[1], make_pd()[0]).run(1e-4)
        assert [f for f in frames(rig.sniffed()) if HOST_SENT(f[0])] == []  # the drives' boot-ups only


@pytest.mark.parametrize("spin_s", [3e-4, PERIOD])  # sleeping between cycles; never sleeping
def test_paced_run_on_the_realtime_robot(tmp_path, spin_s):
    """A 1 kHz paced run on the wall clock stops cleanly; a stall of this shared machine may trip
    it (watchdog, heartbeat), and the timing is bench_hil's to measure, so only the safe end is asserted."""
    config = RunnerConfig(drive=FAST, can_log=tmp_path / "rt.blf", signal_log=tmp_path / "rt.npz", spin_s=spin_s,
                          safety=SafetyConfig(watchdog_s=0.2, max_missed_tpdo_cycles=10_000))
    init_state, control_step = make_pd()
    with Rig(mode="realtime") as rig:
        report = Runner(rig.host_bus, config, control_step, init_state).run(0.3)
        states = [rig.robot.state(n) for n in (1, 2, 3, 4)]
    assert report.trip is not None or report.cycles == 300, report.summary()
    assert report.period_max_s >= report.period_p99_s and report.shutdown.all_power_off
    assert set(states) <= POWER_OFF
    assert "bus time model 0.743 ms nominal, 0.895 ms worst case" in report.summary()


def test_controller_in_the_structure_of_arrays_layout(tmp_path):
    """A (4, 1) torque and a NamedTuple state with a (4, 1) ``pose`` work as (4,)."""
    from typing import NamedTuple

    class State(NamedTuple):
        pose: np.ndarray
        inner: dict

    init_pd, step_pd = make_pd()

    def init_state(theta0):
        inner = init_pd(theta0)
        return State(inner["z_hat"][:, None], inner)

    def control_step(state, theta, t_s):
        inner, tau = step_pd(state.inner, theta, t_s)
        return State(inner["z_hat"][:, None], inner), tau[:, None]

    assert pose_from_state(init_state(np.zeros(4))).shape == (4,)
    assert pose_from_state({"z_hat": [1, 2, 3, 4]}).tolist() == [1, 2, 3, 4] and pose_from_state(object()) is None
    out = run(tmp_path, control=(init_state, control_step), setup=lambda r: r.set_wrench([1, 0, 0, 0], at_cycle=5),
              duration=0.05, safety=SafetyConfig(workspace=NEAR_HOME))
    assert out.report.clean and np.isfinite(out.signals["pose"]).all()
    assert np.abs(out.signals["torque_permille"]).max() > 0
    assert_safe_end(out)


def _factory_inhibit_10ms(robot):
    """Drives whose TPDO2 inhibit time defaults to 10 ms (100 x 100 us), as some firmware ships."""
    for drv in robot.drives:
        drv.node.object_dictionary[0x1801][3].default = 100


def test_a_statusword_only_fault_trips_on_its_own_cycle(tmp_path):
    """Bring-up writes TPDO2's inhibit time (0) and event timer and reads them back, so a fault that
    only the statusword shows (EMCY lost) trips on the cycle it happens, whatever the drive's default."""
    def setup(robot):
        _factory_inhibit_10ms(robot)
        robot.drop_frames(kind="emcy")
        robot.set_fault(3, at_cycle=4)  # 4 ms after the enable's statusword: inside a 10 ms inhibit

    out = run(tmp_path, setup=setup)
    assert out.report.trip == "node 3: statusword fault bit set, 0x0208 (FAULT)"
    assert out.report.cycles == 4  # cycles 0..3 ran; cycle 4's feedback tripped
    sdo = [(cob, data) for cob, data in frames(out.sniffed) if cob == 0x603]
    assert (0x603, bytes([0x2B, 0x01, 0x18, 0x03, 0, 0, 0, 0])) in sdo  # 0x1801:03 := 0
    assert (0x603, bytes([0x40, 0x01, 0x18, 0x03, 0, 0, 0, 0])) in sdo  # and read back
    assert_safe_end(out)


class StepClock:
    """The loop's clock in a test: ``sleep_until`` jumps to the time asked, ``stall`` adds time."""

    def __init__(self):
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, t_s: float, spin_s: float) -> None:
        self.t_s = max(self.t_s, t_s)

    def stall(self, s: float) -> None:
        self.t_s += s


def _stalling(clock, stalls):
    """make_pd, with the clock jumping by stalls[k] s inside cycle k's compute."""
    init_state, control_step = make_pd(PdGains(period_s=1.0))

    def step(state, theta, t_s):
        clock.stall(stalls.get(int(round(t_s)), 0.0))
        return control_step(state, theta, t_s)

    return init_state, step


def _paced_on(clock, tmp_path, stalls, watchdog_s=5.0, **safety):
    """A paced run of 1 s periods on ``clock`` (the lockstep robot answers at once): the schedule,
    the late cycles, the watchdog and the measured delay follow ``clock`` only."""
    drive = drive_settings(heartbeat_ms=0, consumer_heartbeat_ms=0, statusword_event_timer_ms=0)
    config = RunnerConfig(period_s=1.0, tpdo_deadline_s=0.9, drive=drive,
                          safety=SafetyConfig(watchdog_s=watchdog_s, **safety),
                          can_log=tmp_path / "paced.blf", signal_log=tmp_path / "paced.npz")
    init_state, control_step = _stalling(clock, stalls)
    with Rig(period_s=0.01) as rig:  # the plant moves 10 ms a SYNC
        rig.robot.set_wrench([5.0, -5.0, 2.0, 1.0], at_cycle=3)  # every arm of the double moves
        report = Runner(rig.host_bus, config, control_step, init_state, clock=clock).run(20.0)
        states = [rig.robot.state(n) for n in (1, 2, 3, 4)]
    return report, np.load(config.signal_log), states


def test_a_late_cycle_holds_the_last_torque_and_is_counted(tmp_path):
    clock = StepClock()
    report, s, states = _paced_on(clock, tmp_path, {8: 1.6, 14: 0.4})
    assert report.trip is None and report.cycles == 20, report.summary()
    # cycle 9 starts 0.6 s late (over half a period): late; cycle 15 starts 0.4 s late: on time
    assert report.late_cycles == 1 and np.flatnonzero(s["late"]).tolist() == [9]
    torque = s["torque_permille"]
    np.testing.assert_array_equal(torque[9], torque[8])  # held
    assert np.any(torque[10] != torque[9]) and np.any(torque[8] != torque[7])  # the robot moves: torques change
    assert "late cycles (last torque held) 1" in report.summary()
    assert set(states) <= POWER_OFF


def test_a_stall_beyond_the_watchdog_trips(tmp_path):
    clock = StepClock()
    report, s, states = _paced_on(clock, tmp_path, {6: 5.5})
    assert report.trip == "loop watchdog: 5500.00 ms between cycles (limit 5000 ms)"  # cycle 6 to 7
    assert report.cycles == 7 and set(states) <= POWER_OFF


def test_a_sustained_delay_outside_the_verified_range_trips(tmp_path):
    """From cycle 5 on every cycle's torque goes out 0.6 s after its SYNC, the file was verified
    for 0-0.5 s: the median of the last 5 cycles is out at cycle 7 (three of five), and the run
    stops there with the drives disabled; the delay of every cycle is in the signal log."""
    clock = StepClock()
    stalls = {k: 0.6 for k in range(5, 20)}
    report, s, states = _paced_on(clock, tmp_path, stalls, delay_range_s=(0.0, 0.5), compensated_delay_s=0.2,
                                  delay_window_cycles=5, delay_warn_s=0.5)
    assert report.trip == ("measured delay (SYNC to the torque's RPDO) median 600.00 ms over the last 5 cycles is "
                           "outside the gains file's verified delays [0, 500] ms (cycle 7)"), report.summary()
    assert report.cycles == 8 and set(states) <= POWER_OFF
    np.testing.assert_allclose(s["delay_s"], [0.0] * 5 + [0.6] * 3, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s["delay_s"], s["compute_s"])  # this clock moves in the compute only
    assert report.delay_median_s == 0.0 and report.delay_max_s == pytest.approx(0.6)
    assert report.tpdo_wait_max_s == 0.0  # the TPDOs were in at once: the delay is the loop's own
    assert "delay (SYNC to torque RPDO) median 0.000 ms, p99 600.000 ms, max 600.000 ms; compensated 200 ms; " \
           "verified [0, 500] ms" in report.summary()


def test_single_late_cycles_do_not_trip_the_delay_and_a_mismatch_warns(tmp_path):
    """Two cycles at 2 s in a window of 5 do not trip; a delay of 0.4 s every cycle against a
    compensated 0.1 s (warning 0.005 s off) warns once and runs on."""
    clock = StepClock()
    stalls = {**{k: 0.4 for k in range(20)}, 6: 0.9, 9: 0.9}
    report, s, states = _paced_on(clock, tmp_path, stalls, delay_range_s=(0.0, 0.5), compensated_delay_s=0.1,
                                  delay_window_cycles=5)
    assert report.trip is None and report.cycles == 20, report.summary()
    assert report.warnings == ["measured delay median 400.00 ms over the last 5 cycles differs from the compensated "
                               "delay 100 ms by more than 5 ms (cycle 4)"]
    assert "warning: measured delay median 400.00 ms" in report.summary()
    assert report.delay_median_s == pytest.approx(0.4) and report.delay_max_s == pytest.approx(0.9)
    assert set(states) <= POWER_OFF


def test_lockstep_runs_record_the_delay_but_do_not_check_it(tmp_path):
    """Unpaced, the emulator's plant time stands still while the loop waits: no physical delay."""
    out = run(tmp_path, duration=0.05, safety=SafetyConfig(delay_range_s=(0.0, 0.0), compensated_delay_s=0.0,
                                                           delay_window_cycles=3))
    assert out.report.clean and "delay" in out.report.checks_off and out.report.warnings == []
    assert np.all(np.isfinite(out.signals["delay_s"])) and np.all(out.signals["delay_s"] >= 0)


def test_a_signal_log_that_cannot_be_written_goes_to_the_temp_folder(tmp_path, monkeypatch):
    """The target's folder is a regular file: the run's signals go to the system temp folder, the
    report and its summary say so, and the CAN log is closed all the same."""
    from dataclasses import replace

    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    (tmp_path / "a_file").write_text("not a folder")
    target = tmp_path / "a_file" / "run.npz"
    config = replace(lockstep_config(tmp_path), signal_log=target)
    init_state, control_step = make_pd()
    with Rig() as rig:
        report = Runner(rig.host_bus, config, control_step, init_state).run(0.05)
    assert report.clean and report.cycles == 50, report.summary()
    assert report.signal_log is not None and report.signal_log.parent == tmp_path and report.signal_log != target
    assert report.signal_log_failed.startswith(f"{target} (")
    assert (f"signal log: could not write {report.signal_log_failed}; written to {report.signal_log} instead"
            in report.summary())
    s = np.load(report.signal_log, allow_pickle=False)
    assert s["counts"].shape == (50, 4) and float(s["meta_period_s"]) == PERIOD
    assert len(read_log(config.can_log)) == report.frames_logged > 0


def test_the_signal_log_carries_the_configured_meta_beside_the_runners_own(tmp_path):
    from hil.loop import RUNNER_META_KEYS

    provenance = {"command": "ragnar hil --gains g.toml", "input_sha256": "ab" * 32, "start_pose": np.zeros(4),
                  "virtual": True}
    out = run(tmp_path, duration=0.02, signal_meta=provenance)
    assert out.report.clean, out.report.summary()
    with np.load(out.config.signal_log, allow_pickle=False) as s:
        meta = {key[5:] for key in s.files if key.startswith("meta_")}
        assert meta == set(provenance) | set(RUNNER_META_KEYS)
        assert str(s["meta_command"]) == provenance["command"] and s["meta_start_pose"].shape == (4,)
        assert float(s["meta_period_s"]) == PERIOD


@pytest.mark.parametrize("meta, reason", [({"period_s": 1.0}, "the runner's own"),
                                          ({"gains": {"kp": 1.0}}, "read without pickle"),
                                          ({"not a name": 1}, "must be a name")])
def test_signal_meta_the_log_could_not_hold_is_refused(meta, reason):
    with pytest.raises(ConfigError) as err:
        RunnerConfig(signal_meta=meta).check()
    assert reason in str(err.value)


def test_a_report_without_cycles_prints_no_timing():
    from hil.loop import RunReport

    text = RunReport(wall_s=0.25, trip="interrupted (SIGINT)").summary()
    assert text.splitlines()[0] == "no cycle completed (0.250 s from the start to the shutdown)"
    assert "nan" not in text and "trip: interrupted (SIGINT)" in text
