"""`ragnar hil --plan` (hil.plan, hil.model's tracking controller and contact plant): the streamed
cycle is control_update with each cycle's row, compiled once; the virtual robot presses on the
plan's object; a tracking error beyond the bound trips in lockstep; malformed plans send no frame;
a full cycle on the virtual robot matches the offline simulation's place error."""

import logging
import os
import sys
import uuid

import can
import jax
import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax import soa_model
from ragnar_jax.contact import contact_wrench, object_at
from ragnar_jax.controller import ControllerConfig, Gains, control_update, home_masses
from ragnar_jax.controller import init_state as controller_init_state

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import drive_settings  # noqa: E402

from hil.loop import Runner, RunnerConfig, reference_from_state  # noqa: E402
from hil.model import RagnarPlant, Schedule, make_controller, make_tracking_controller  # noqa: E402
from hil.safety import SafetyConfig  # noqa: E402
from hil.virtual import VirtualConfig, VirtualRagnar  # noqa: E402

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PERIOD = 1e-3
col = lambda x: np.asarray(x, dtype=np.float64).reshape(4, 1)  # noqa: E731


def _rows(n, start=PICK):
    """A schedule of n rows that moves slowly in x and changes its gains every row."""
    k = np.arange(n)[:, None]
    pose = start + k * np.array([2e-5, -1e-5, 1e-5, 1e-4])
    return Schedule(pose=pose, velocity=np.tile([0.02, -0.01, 0.01, 0.1], (n, 1)),
                    feedforward=np.tile([0.1, -0.2, 9.0, 0.01], (n, 1)) + 0.01 * k,
                    kp=np.array([300.0, 300.0, 400.0, 2.0]) + 10.0 * k, zeta=np.full((n, 4), 0.7) + 0.01 * k)


def test_the_streamed_cycle_is_control_update_with_each_row_and_compiles_once(params, caplog):
    schedule = _rows(3)
    init_state, control_step = make_tracking_controller(params, "mass", PERIOD, schedule)
    thetas = [np.asarray(rj.inverse_kinematics(params, PICK + [1e-4 * j, 0, 0, 0]).theta) for j in range(5)]
    state = init_state(thetas[0])
    np.testing.assert_allclose(state.pose, PICK, atol=1e-10)
    state, _ = control_step(state, thetas[0], 0.0)  # compiles
    ar, mass = soa_model.arms(params), home_masses(params)[:, None]
    ref = controller_init_state(params, col(PICK), col(thetas[0]))
    ref, _ = control_update(params, ar, "mass", col(schedule.kp[0]), col(schedule.zeta[0]), mass, ControllerConfig(),
                            ref, col(thetas[0]), col(schedule.pose[0]), PERIOD, 0.0, col(schedule.velocity[0]),
                            col(schedule.feedforward[0]))
    caplog.set_level(logging.WARNING)
    times, taus, refs = (PERIOD, 2 * PERIOD, 3 * PERIOD, 9 * PERIOD), [], []
    with jax.log_compiles():
        for j, t_s in enumerate(times, start=1):
            state, tau = control_step(state, thetas[j], t_s)
            taus.append(tau)
            refs.append(reference_from_state(state))
    assert not [r for r in caplog.records if "ompil" in r.getMessage()], [r.getMessage() for r in caplog.records]
    for j, (tau, streamed) in enumerate(zip(taus, refs), start=1):
        k = min(j, 2)  # after the schedule's end its last row is held
        ref, out = control_update(params, ar, "mass", col(schedule.kp[k]), col(schedule.zeta[k]), mass,
                                  ControllerConfig(), ref, col(thetas[j]), col(schedule.pose[k]), PERIOD, 0.0,
                                  col(schedule.velocity[k]), col(schedule.feedforward[k]))
        np.testing.assert_allclose(tau, np.asarray(out.tau)[:, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(streamed, schedule.pose[k])


def test_the_virtual_robot_presses_on_the_plans_object(params):
    """The impedance controller holding a reference 3 mm into the object from 2 mm above it: the
    plant comes to rest where the controller's spring and the object's balance (springs in
    series, F = kp k / (kp + k) * 3 mm), and the log's force is contact_wrench's there."""
    contact = object_at(params, PICK)  # its top 2 mm above the tool tip at PICK, k = 1000 N/m
    start, reference = PICK + [0.0, 0.0, 0.004, 0.0], PICK + [0.0, 0.0, -0.001, 0.0]
    plant = RagnarPlant(params, start, dt_s=PERIOD, contact=contact)
    assert plant.contact_log == []
    gains = Gains(np.array([400.0, 400.0, 1000.0, 5.0]), np.full(4, 0.8), "mass")
    init_state, control_step = make_controller(params, gains, PERIOD, reference=reference)
    state = init_state(plant.theta())
    for k in range(800):
        state, tau = control_step(state, plant.theta(), k * PERIOD)
        plant.step(tau, PERIOD)
    expected = np.asarray(contact_wrench(params, contact, plant.pose(), plant.pose_dot()))
    plant.step(tau, PERIOD)  # the force of a substep is the object's at its start
    t, force = np.asarray(plant.contact_log).T
    np.testing.assert_allclose(t, np.arange(801) * PERIOD, atol=1e-12)
    assert force[-1] == pytest.approx(float(expected[2]), rel=1e-12)
    k_obj = float(contact.stiffness)
    assert force[0] == 0.0 and force.max() > 0.5
    assert force[-1] == pytest.approx(1000.0 * k_obj / (1000.0 + k_obj) * 0.003, rel=0.01)


def _gravity_force(params, pose):
    """g(z) (4,): the task-space force that holds the platform at pose."""
    tm = soa_model.terms(params, soa_model.arms(params), col(pose), np.zeros((4, 1)))
    return np.array([float(g[0]) for g in tm.gravity])


def _hold_schedule(params, pose, n):
    return Schedule(pose=np.tile(pose, (n, 1)), velocity=np.zeros((n, 4)),
                    feedforward=np.tile(_gravity_force(params, pose), (n, 1)),
                    kp=np.tile([300.0, 300.0, 400.0, 2.0], (n, 1)), zeta=np.full((n, 4), 0.8))


def _lockstep(params, tmp_path, init_state, control_step, start, n_cycles, bound, wrench=None, at_cycle=0,
              contact=None, name="run"):
    channel = f"hil-plan-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    plant = RagnarPlant(params, start, dt_s=PERIOD, contact=contact)
    robot = VirtualRagnar(buses[0], plant, VirtualConfig(mode="lockstep", period_s=PERIOD))
    config = RunnerConfig(period_s=PERIOD, paced=False, drive=drive_settings(),
                          safety=SafetyConfig(tracking_bound=bound), signal_log=tmp_path / f"{name}.npz")
    try:
        robot.start()
        if wrench is not None:
            robot.set_wrench(np.asarray(wrench, dtype=np.float64), at_cycle=at_cycle)
        report = Runner(buses[1], config, control_step, init_state, reference_of=reference_from_state).run(
            n_cycles * PERIOD)
    finally:
        robot.stop()
        for bus in buses:
            bus.shutdown()
    return report, np.load(tmp_path / f"{name}.npz"), plant


def test_a_tracking_error_beyond_the_bound_trips_at_the_first_cycle_beyond_it(params, tmp_path):
    """A 1 N push in x at cycle 20 on the virtual robot (lockstep) deflects it ~3 mm from the held
    reference: a 1 mm bound trips, at the first logged cycle beyond it, naming x, and the drives
    end disabled; a 10 mm bound runs to the end (the same push, the same log up to the trip)."""
    n = 150
    init_state, control_step = make_tracking_controller(params, "mass", PERIOD, _hold_schedule(params, PICK, n))
    push = dict(wrench=[1.0, 0.0, 0.0, 0.0], at_cycle=20)
    tight, log, _ = _lockstep(params, tmp_path, init_state, control_step, PICK, n, (1e-3, 1e-3, 1e-3, 0.05),
                              name="tight", **push)
    loose, free, _ = _lockstep(params, tmp_path, init_state, control_step, PICK, n, (1e-2, 1e-2, 1e-2, 0.5),
                               name="loose", **push)
    assert loose.clean and loose.trip is None and loose.cycles == n, loose.summary()
    np.testing.assert_array_equal(free["reference"], np.tile(PICK, (n, 1)))
    error = np.abs(free["pose"] - free["reference"])
    assert error[:, 0].max() > 2e-3  # the push does move it beyond the tight bound
    first = int(np.argmax(error[:, 0] > 1e-3))
    assert tight.trip is not None and tight.trip.startswith("tracking error x +"), tight.summary()
    assert "beyond the bound 1 mm" in tight.trip
    assert tight.cycles == first and len(log["pose"]) == first + 1  # the tripping cycle is logged, its torque not sent
    np.testing.assert_array_equal(log["pose"], free["pose"][:first + 1])
    assert tight.shutdown is not None and tight.shutdown.all_power_off
