"""hil.model: the ragnar_jax plant behind the virtual drives and the controller in the loop."""

import os
import sys
import uuid

import can
import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax.controller import STRUCTURES, ControllerConfig, Gains, control_update, home_masses
from ragnar_jax.controller import init_state as controller_init_state
from ragnar_jax import soa_model
from ragnar_jax.integrate import PlantState, rk4_step
from ragnar_jax.metrics import overshoot
from ragnar_jax.simulate import simulate, step_scenario

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import assert_log_complete, drive_settings, last_rpdo, read_log, rpdo_torques  # noqa: E402

from hil.loop import Runner, RunnerConfig, StartRefused  # noqa: E402
from hil.model import (AmbiguousStartPose, EstimateLost, PlantLeftReachableSet, RagnarPlant,  # noqa: E402
                       make_controller, start_pose)
from hil.safety import SafetyConfig, WorkspaceBox  # noqa: E402
from hil.virtual import VirtualConfig, VirtualRagnar  # noqa: E402

HOME = np.array([0.0, 0.0, -0.45, 0.0])
OFF_HOME = np.array([0.1, -0.1, -0.4, 0.1])
TUNED = Gains(np.array([12.0, 8.0, 4.0, 0.05]), np.full(4, 0.69), "scheduled")
PERIOD = 2e-3
FAST = drive_settings()


def test_plant_step_is_the_library_rk4(params):
    """Two substeps of 1 ms are ragnar_jax's rk4_step twice; theta is the IK of the pose and
    theta_dot its derivative along the motion."""
    tau, wrench = np.array([0.3, -0.2, 0.1, 0.4]), np.array([0.5, -0.3, 0.2, 0.01])
    plant = RagnarPlant(params, OFF_HOME, pose_dot=[0.01, 0.02, -0.01, 0.1], dt_s=1e-3)
    plant.set_wrench(wrench)
    plant.step(tau, 2e-3)
    state = PlantState(OFF_HOME, np.array([0.01, 0.02, -0.01, 0.1]))
    for _ in range(2):
        state, disc = rk4_step(params, state, tau, wrench, 1e-3)
        assert float(disc) > 0
    np.testing.assert_allclose(plant.pose(), np.asarray(state.pose), rtol=0, atol=1e-13)
    np.testing.assert_allclose(plant.pose_dot(), np.asarray(state.pose_dot), rtol=0, atol=1e-11)
    assert plant.time_s == pytest.approx(2e-3)
    ik = lambda z: np.asarray(rj.inverse_kinematics(params, z).theta)  # noqa: E731
    np.testing.assert_allclose(plant.theta(), ik(plant.pose()), atol=1e-13)
    eps = 1e-6
    fd = (ik(plant.pose() + eps * plant.pose_dot()) - ik(plant.pose() - eps * plant.pose_dot())) / (2 * eps)
    np.testing.assert_allclose(plant.theta_dot(), fd, rtol=1e-6, atol=1e-9)


def test_plant_splits_any_duration_into_equal_substeps(params):
    plant = RagnarPlant(params, HOME, dt_s=1e-3)
    plant.step(np.zeros(4), 1.5e-3)  # two substeps of 0.75 ms
    state = PlantState(HOME, np.zeros(4))
    for _ in range(2):
        state, _ = rk4_step(params, state, np.zeros(4), np.zeros(4), 0.75e-3)
    np.testing.assert_allclose(plant.pose(), np.asarray(state.pose), atol=1e-14)
    assert plant.pose()[2] < HOME[2]  # it falls


def test_plant_that_falls_to_full_stretch_says_so_and_stays_put(params):
    """No torque: the robot falls from home and its arms reach full stretch after about 0.33 s
    (MODEL.md section 4); the step that crosses it raises, and the state stays the last valid one."""
    plant = RagnarPlant(params, HOME, dt_s=1e-3)
    with pytest.raises(PlantLeftReachableSet, match="left the reachable set at t = 0.3") as err:
        for _ in range(1000):
            plant.step(np.zeros(4), 1e-3)
    assert "full stretch" in str(err.value)
    assert 0.3 <= plant.time_s < 0.4
    pose = plant.pose()
    assert np.all(np.isfinite(pose)) and np.all(np.isfinite(plant.theta()))
    with pytest.raises(PlantLeftReachableSet):
        plant.step(np.zeros(4), 1e-3)
    np.testing.assert_array_equal(plant.pose(), pose)


def test_plant_refuses_an_unreachable_start(params):
    with pytest.raises(ValueError, match="unreachable: arm"):
        RagnarPlant(params, [0.0, 0.0, -0.1, 0.0])


def test_controller_is_control_update_and_holds_the_robot(params):
    """At rest at the reference the torque is the static holding torque: the same numbers as
    ragnar_jax's control_update, and it keeps the plant still."""
    theta = np.asarray(rj.inverse_kinematics(params, OFF_HOME).theta)
    init_state, control_step = make_controller(params, TUNED, PERIOD, reference=OFF_HOME)
    state = init_state(theta)
    np.testing.assert_allclose(state.pose, OFF_HOME, atol=1e-10)
    state, tau = control_step(state, theta, 0.0)
    assert tau.shape == (4,) and isinstance(tau, np.ndarray)
    ar = soa_model.arms(params)
    col = lambda x: np.asarray(x, dtype=np.float64).reshape(4, 1)  # noqa: E731
    ref_state = controller_init_state(params, col(OFF_HOME), col(theta))
    _, out = control_update(params, ar, "scheduled", col(TUNED.kp), col(TUNED.zeta), home_masses(params)[:, None],
                            ControllerConfig(), ref_state, col(theta), col(OFF_HOME), PERIOD)
    np.testing.assert_allclose(tau, np.asarray(out.tau)[:, 0], rtol=1e-9, atol=1e-12)
    plant = RagnarPlant(params, OFF_HOME)
    for _ in range(100):
        plant.step(tau, 1e-3)
    np.testing.assert_allclose(plant.pose(), OFF_HOME, atol=1e-9)


def test_controller_estimate_starts_cold_and_is_carried(params):
    """Without a reference the start estimate is a cold-start FK, and it becomes the reference."""
    theta = np.asarray(rj.inverse_kinematics(params, OFF_HOME).theta)
    init_state, control_step = make_controller(params, TUNED, PERIOD)
    state = init_state(theta)
    np.testing.assert_allclose(state.pose, OFF_HOME, atol=1e-9)
    np.testing.assert_allclose(np.asarray(state.reference)[:, 0], state.pose)
    moved = np.asarray(rj.inverse_kinematics(params, OFF_HOME + [0.001, 0, 0, 0]).theta)
    state, tau = control_step(state, moved, 0.0)
    np.testing.assert_allclose(state.pose, OFF_HOME + [0.001, 0, 0, 0], atol=1e-9)
    state, tau_again = control_step(state, moved, PERIOD)
    assert np.all(np.isfinite(tau)) and not np.allclose(tau, tau_again)  # the velocity estimate is carried


def test_controller_says_when_it_loses_the_pose(params):
    init_state, control_step = make_controller(params, TUNED, PERIOD)
    with pytest.raises(EstimateLost, match="no pose found for the measured arm angles"):
        init_state(np.array([1.5, -1.6, 1.6, -1.5]))  # no pose below the base on these IK branches
    state = init_state(np.asarray(rj.inverse_kinematics(params, HOME).theta))
    with pytest.raises(EstimateLost, match="forward kinematics lost the pose at t = 0.0100 s"):
        control_step(state, np.array([0.2, 0.3, -0.2, -0.3]), 0.01)


def test_lockstep_step_response_is_the_offline_simulate(params, tmp_path):
    """A 0.2 N step on x at home with tuned-like gains, over the virtual bus in lockstep: the
    logged pose estimates are simulate's (same period, no delay, quantised), and the overshoot
    is within 1 percentage point of the offline plant's."""
    n_cycles, k_wrench, wrench = 700, 50, np.array([0.2, 0.0, 0.0, 0.0])
    channel = f"hil-model-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    robot = VirtualRagnar(buses[0], RagnarPlant(params, HOME, dt_s=1e-3),
                          VirtualConfig(mode="lockstep", period_s=PERIOD))
    config = RunnerConfig(period_s=PERIOD, paced=False, drive=FAST, can_log=tmp_path / "run.blf",
                          signal_log=tmp_path / "run.npz")
    init_state, control_step = make_controller(params, TUNED, PERIOD, reference=HOME)
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        robot.start()
        robot.set_wrench(wrench, at_cycle=k_wrench)
        report = Runner(buses[1], config, control_step, init_state).run(n_cycles * PERIOD)
        states = [robot.state(n) for n in (1, 2, 3, 4)]
    finally:
        robot.stop()
        sniffed = []
        while (msg := sniffer.recv(0)) is not None:
            sniffed.append(msg)
        for bus in (*buses, sniffer):
            bus.shutdown()
    assert report.clean and report.cycles == n_cycles, report.summary()
    assert set(states) == {"READY TO SWITCH ON"}

    scenario = step_scenario(HOME, wrench, wrench_time=k_wrench * PERIOD, control_period=PERIOD, dt=1e-3,
                             duration=n_cycles * PERIOD, quantise=True, record_every=1)
    traj = simulate(params, TUNED, scenario)
    signals = np.load(tmp_path / "run.npz")
    np.testing.assert_allclose(signals["pose"], np.asarray(traj.pose_estimate), atol=1e-9)
    target = wrench[0] / TUNED.kp[0]
    hil = float(overshoot(signals["pose"][:, 0] - signals["pose"][0, 0], target))
    offline = float(overshoot(np.asarray(traj.pose)[:, 0] - HOME[0], target))
    assert 0.01 < offline < 0.2  # a real overshoot, not a flat line
    assert abs(hil - offline) <= 0.01, (hil, offline)

    log = read_log(tmp_path / "run.blf")
    assert_log_complete(log, sniffed)
    for node_id, torques in rpdo_torques(log).items():
        assert max(abs(t) for t in torques) <= 1000
        assert last_rpdo(log, node_id) == (0, 0x06)


def test_lockstep_is_the_offline_simulate_for_a_predicting_structure(params, tmp_path):
    """The whole law at the pose predicted 4 ms ahead with the damping for a rate that late, a
    40 Hz low-pass, the friction of a robot with joint friction compensated, the torque rounded
    with error feedback: the logged estimates are simulate's with the same structure,
    compensated delay, friction compensation and rounding."""
    n_cycles, k_wrench, wrench = 300, 20, np.array([0.0, 0.3, 0.0, 0.0])
    config = ControllerConfig(structure="predicted_rate", cutoff_hz=40.0, friction_compensation=True,
                              torque_rounding="error_feedback")
    params = params._replace(friction=params.friction._replace(
        coulomb=np.array([0.02, 0.03, 0.04, 0.05]), viscous=np.full(4, 0.01)))
    channel = f"hil-model-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    robot = VirtualRagnar(buses[0], RagnarPlant(params, OFF_HOME, dt_s=1e-3),
                          VirtualConfig(mode="lockstep", period_s=PERIOD))
    run_config = RunnerConfig(period_s=PERIOD, paced=False, drive=FAST, signal_log=tmp_path / "run.npz")
    init_state, control_step = make_controller(params, TUNED, PERIOD, reference=OFF_HOME, config=config,
                                               compensated_delay_s=0.004)
    try:
        robot.start()
        robot.set_wrench(wrench, at_cycle=k_wrench)
        report = Runner(buses[1], run_config, control_step, init_state).run(n_cycles * PERIOD)
    finally:
        robot.stop()
        for bus in buses:
            bus.shutdown()
    assert report.clean and report.cycles == n_cycles, report.summary()
    scenario = step_scenario(OFF_HOME, wrench, wrench_time=k_wrench * PERIOD, control_period=PERIOD, dt=1e-3,
                             duration=n_cycles * PERIOD, quantise=True, record_every=1, compensated_delay=0.004)
    traj = simulate(params, TUNED, scenario, config=config)
    assert not bool(traj.diverged)
    np.testing.assert_allclose(np.load(tmp_path / "run.npz")["pose"], np.asarray(traj.pose_estimate), atol=1e-9)
    other = simulate(params, TUNED, scenario.replace(compensated_delay=np.asarray(0.0)), config=config)
    assert np.abs(np.asarray(other.pose_estimate) - np.asarray(traj.pose_estimate)).max() > 1e-6  # it matters
    nearest = simulate(params, TUNED, scenario, config=config.replace(torque_rounding="nearest"))
    assert np.abs(np.asarray(nearest.pose_estimate) - np.asarray(traj.pose_estimate)).max() > 1e-6  # so does this


def _lockstep_run(params, tmp_path, pose, setup, n_cycles, init_state, control_step, **safety):
    """The Runner over the virtual bus on RagnarPlant at ``pose`` in lockstep; ``setup(robot)``
    schedules the faults. Returns (report or the exception raised, drive states, frames seen)."""
    channel = f"hil-model-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    robot = VirtualRagnar(buses[0], RagnarPlant(params, pose, dt_s=1e-3), VirtualConfig(mode="lockstep", period_s=PERIOD))
    box = WorkspaceBox(tuple(np.asarray(params.workspace.lower)), tuple(np.asarray(params.workspace.upper)))
    config = RunnerConfig(period_s=PERIOD, paced=False, drive=FAST, signal_log=tmp_path / "run.npz",
                          safety=SafetyConfig(workspace=box, **safety))
    try:
        robot.start()
        setup(robot)
        try:
            outcome = Runner(buses[1], config, control_step, init_state).run(n_cycles * PERIOD)
        except Exception as exc:  # the Runner shut the drives down first
            outcome = exc
        states = [robot.state(n) for n in (1, 2, 3, 4)]
    finally:
        robot.stop()
        sniffed = []
        while (msg := buses[2].recv(0)) is not None:
            sniffed.append(msg)
        for bus in buses:
            bus.shutdown()
    return outcome, states, sniffed


def test_a_frozen_encoder_trips_within_a_few_cycles_naming_the_node(params, tmp_path):
    """A 3 N x step, node 2's position frozen at cycle 100 while its arm moves at 3-4 counts a
    cycle: the stuck-encoder check alone (the model's check off) trips within a few cycles
    (without either the estimate runs off until it leaves the workspace box); the model's check,
    on by default, names node 2 no later; the same motion unfrozen runs clean."""
    def setup(frozen):
        def apply(robot):
            robot.set_wrench(np.array([3.0, 0.0, 0.0, 0.0]), at_cycle=50)
            if frozen:
                robot.freeze_encoder(2, at_cycle=100)
        return apply

    stiff = Gains(np.array([30.0, 20.0, 10.0, 0.1]), np.full(4, 0.69), "scheduled")
    controller = make_controller(params, stiff, PERIOD, reference=HOME)
    report, states, _ = _lockstep_run(params, tmp_path, HOME, setup(True), 400, *controller, model_factor=0.0)
    assert report.trip.startswith("node 2: encoder stuck: position unchanged for"), report.trip
    assert 100 <= report.cycles <= 106 and set(states) == {"READY TO SWITCH ON"}, (report.cycles, report.trip)
    modelled, states, _ = _lockstep_run(params, tmp_path, HOME, setup(True), 400, *controller)
    assert modelled.trip.startswith("node 2: encoder"), modelled.trip
    assert 100 <= modelled.cycles <= report.cycles and set(states) == {"READY TO SWITCH ON"}, modelled.summary()
    healthy, states, _ = _lockstep_run(params, tmp_path, HOME, setup(False), 400, *controller)
    assert healthy.clean and healthy.cycles == 400, healthy.summary()  # the same motion, no false trip


AMBIGUOUS = np.array([0.0154322718717817, 0.03552934139849215, -0.3471903425305878, 0.048951457391391284])


def test_the_cold_start_refuses_a_pose_with_two_in_box_solutions(params):
    theta = np.asarray(rj.inverse_kinematics(params, AMBIGUOUS).theta)
    found = rj.cold_start(params, theta)
    assert bool(found.ambiguous) and bool(found.in_box)
    with pytest.raises(AmbiguousStartPose, match=r"fit two distinct poses inside the workspace box.*"
                                                 r"Give the pose with --start-pose X Y Z PHI, or move the robot away"):
        start_pose(params, theta)
    pose, residual = start_pose(params, theta, guess=AMBIGUOUS + [0.002, 0.0, 0.0, 0.01])  # the user's hint
    np.testing.assert_allclose(pose, AMBIGUOUS, atol=1e-9)
    with pytest.raises(EstimateLost, match="not near the given start pose"):
        start_pose(params, theta, guess=HOME)


def test_an_ambiguous_power_on_pose_is_never_enabled(params, tmp_path):
    """On the virtual robot at that pose the runner stops before enabling, with the reason."""
    init_state, control_step = make_controller(params, TUNED, PERIOD)  # no reference: the cold start
    error, states, sniffed = _lockstep_run(params, tmp_path, AMBIGUOUS, lambda robot: None, 50, init_state, control_step)
    assert isinstance(error, AmbiguousStartPose), error  # the encoders' counts: on the singular band
    assert "not enabling" in str(error) and "--start-pose" in str(error)
    assert set(states) <= {"READY TO SWITCH ON", "SWITCH ON DISABLED"}
    controlwords = [bytes(m.data) for m in sniffed if 0x301 <= m.arbitration_id <= 0x304]
    assert controlwords and bytes([0x0F, 0x00]) not in controlwords  # enable operation was never sent


@pytest.mark.parametrize("structure", STRUCTURES)
def test_the_cycle_gives_the_singularity_measures_at_the_estimate(params, structure):
    """The packed measures are ragnar_jax.singularity_measures at the cycle's pose estimate,
    whatever the structure evaluates the law at (here 20 ms ahead, the robot moving)."""
    config = ControllerConfig(structure=structure)
    init_state, control_step = make_controller(params, TUNED, PERIOD, config=config, compensated_delay_s=0.02)
    path = [HOME + [0.004 * k, -0.002 * k, 0.001 * k, 0.01 * k] for k in range(6)]
    state = init_state(np.asarray(rj.inverse_kinematics(params, path[0]).theta))
    np.testing.assert_allclose(state.singularity, np.ravel(rj.singularity_measures(params, state.pose)), rtol=1e-12)
    for k, pose in enumerate(path[1:]):
        state, _ = control_step(state, np.asarray(rj.inverse_kinematics(params, pose).theta), k * PERIOD)
        expected = np.array([float(m) for m in rj.singularity_measures(params, state.pose)])
        np.testing.assert_allclose(state.singularity, expected, rtol=1e-12, atol=1e-15)
    assert state.singularity[1] < 0.03  # from 0.057 at home: the measures follow the estimate


TOWARDS_BAND = np.array([-0.03, 0.0, -0.45, 0.0])  # parallel measure 0.10; it falls to 0 near x = 0.04


def test_an_estimate_in_the_box_below_the_singularity_margin_trips(params, tmp_path):
    """A 0.5 N push along +x from x = -0.03 m (kp_x 12 N/m: to x = +0.012, parallel measure 0.04)
    on the virtual robot: the estimate stays inside the workspace box, but the cycle its parallel
    measure falls below the file's margin 0.06 trips, with the measure, the margin and the pose;
    the drives end disabled."""
    controller = make_controller(params, TUNED, PERIOD, reference=TOWARDS_BAND)
    push = lambda robot: robot.set_wrench(np.array([0.5, 0.0, 0.0, 0.0]), at_cycle=10)  # noqa: E731
    report, states, sniffed = _lockstep_run(params, tmp_path, TOWARDS_BAND, push, 600, *controller,
                                            serial_margin=0.05, parallel_margin=0.06)
    assert report.trip is not None and report.trip.startswith("parallel singularity measure 0.05"), report.trip
    assert "below the gains file's margin 0.06 at pose [" in report.trip
    signals = np.load(tmp_path / "run.npz")
    pose, measures = signals["pose"][-1], signals["singularity"]
    assert measures[-1, 1] < 0.06 <= measures[-2, 1] and np.all(measures[:-1, 1] >= 0.06)  # the first cycle below
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    assert np.all(lo < pose) and np.all(pose < hi)  # inside the box
    assert f"{(np.round(pose, 4) + 0.0).tolist()}" in report.trip
    assert set(states) == {"READY TO SWITCH ON"}
    for node_id in (1, 2, 3, 4):
        assert last_rpdo(sniffed, node_id) == (0, 0x06)
    free, _, _ = _lockstep_run(params, tmp_path, TOWARDS_BAND, push, 600, *controller)  # margins 0: no check
    assert free.trip is None and free.cycles == 600 and "singularity margins" in free.checks_off, free.summary()


def test_a_start_pose_below_the_singularity_margin_is_never_enabled(params, tmp_path):
    """Home's parallel measure is 0.057: with a margin of 0.06 the runner stops before enabling."""
    init_state, control_step = make_controller(params, TUNED, PERIOD, reference=HOME)
    error, states, sniffed = _lockstep_run(params, tmp_path, HOME, lambda robot: None, 50, init_state, control_step,
                                           parallel_margin=0.06)
    assert isinstance(error, StartRefused), error
    assert str(error).startswith("not enabling: at the start pose the parallel singularity measure 0.0571 below "
                                 "the gains file's margin 0.06 at pose [0.0, 0.0, -0.45, 0.0]"), str(error)
    assert set(states) <= {"READY TO SWITCH ON", "SWITCH ON DISABLED"}
    controlwords = [bytes(m.data) for m in sniffed if 0x301 <= m.arbitration_id <= 0x304]
    assert controlwords and bytes([0x0F, 0x00]) not in controlwords  # enable operation was never sent
