"""`ragnar hil --plan` (hil.plan, hil.model's tracking controller and contact plant): the streamed
cycle is control_update with each cycle's row, compiled once; the virtual robot presses on the
plan's object; a tracking error beyond the bound trips in lockstep; malformed plans send no frame;
a full cycle on the virtual robot matches the offline simulation's place error."""

import logging
import os
import re
import sys
import time
import tomllib
import uuid

import can
import jax
import numpy as np
import pytest

import tomli_w

import ragnar_jax as rj
from ragnar_jax import contact as ct, io, plan as pl, soa_model, trajectory as tr
from ragnar_jax.contact import contact_wrench, object_at
from ragnar_jax.controller import ControllerConfig, Gains, control_update, home_masses
from ragnar_jax.controller import init_state as controller_init_state
from ragnar_jax.sampled import counts_per_arm_rad

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import LOCKSTEP_HEARTBEAT_TIMEOUT_S, LOCKSTEP_TPDO_TIMEOUT_S, drive_settings  # noqa: E402

from hil.cli import main  # noqa: E402
from hil.loop import Runner, RunnerConfig, reference_from_state  # noqa: E402
from hil.model import RagnarPlant, Schedule, make_controller, make_tracking_controller  # noqa: E402
from hil.safety import SafetyConfig  # noqa: E402
from hil.virtual import VirtualConfig, VirtualRagnar  # noqa: E402

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
# A short cycle that stays well clear of the singular surface (a count moves phi < 3 mrad at
# both ends), so the quantised runs stay comparable to the end.
PLACE = np.array([-0.12, 0.0, -0.45, 0.0])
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


def _press(params, cycles, **plant_kw):
    """The impedance controller holding a reference 3 mm into the object (its top 2 mm above the
    tool tip at PICK, k = 1000 N/m) from 2 mm above it, for `cycles`: (plant, reference, contact)."""
    contact = object_at(params, PICK)
    start, reference = PICK + [0.0, 0.0, 0.004, 0.0], PICK + [0.0, 0.0, -0.001, 0.0]
    plant = RagnarPlant(params, start, dt_s=PERIOD, contact=contact, **plant_kw)
    assert plant.contact_log == [(0.0, 0.0)]
    gains = Gains(np.array([400.0, 400.0, 1000.0, 5.0]), np.full(4, 0.8), "mass")
    init_state, control_step = make_controller(params, gains, PERIOD, reference=reference)
    state = init_state(plant.theta())
    for k in range(cycles):
        state, tau = control_step(state, plant.theta(), k * PERIOD)
        plant.step(tau, PERIOD)
    return plant, reference, contact


def test_the_virtual_robot_presses_on_the_plans_object(params):
    """The plant comes to rest where the controller's spring and the object's balance (springs
    in series, F = kp k / (kp + k) * 3 mm), and the log's force is contact_wrench's there."""
    plant, _, contact = _press(params, 800)
    t, force = np.asarray(plant.contact_log).T
    np.testing.assert_allclose(t, np.arange(801) * PERIOD, atol=1e-12)
    expected = np.asarray(contact_wrench(params, contact, plant.pose(), plant.pose_dot()))
    assert force[-1] == pytest.approx(float(expected[2]), rel=1e-12)
    k_obj = float(contact.stiffness)
    assert force[0] == 0.0 and force.max() > 0.5
    assert force[-1] == pytest.approx(1000.0 * k_obj / (1000.0 + k_obj) * 0.003, rel=0.01)


def test_the_virtual_object_is_gone_once_picked(params):
    """The same press, the object picked at 0.3 s (contact_until_s): the log's force is the
    object's until then and 0 N from then on, and the plant is released from it."""
    plant, reference, _ = _press(params, 400, contact_until_s=0.3)
    t, force = np.asarray(plant.contact_log).T
    assert force[t < 0.3 - 1e-9].max() > 0.5 and np.all(force[t >= 0.3 - 1e-9] == 0.0)
    # free of the object, the controller's spring pulls the tool down toward its reference
    assert plant.pose()[2] < float(reference[2]) + 2e-4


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
    config = RunnerConfig(period_s=PERIOD, paced=False, drive=drive_settings(), tpdo_timeout_s=LOCKSTEP_TPDO_TIMEOUT_S,
                          safety=SafetyConfig(tracking_bound=bound, heartbeat_timeout_s=LOCKSTEP_HEARTBEAT_TIMEOUT_S),
                          signal_log=tmp_path / f"{name}.npz")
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


# ---- ragnar hil --plan ----------------------------------------------------------------------

PLAN_PERIOD = 2e-3


@pytest.fixture(scope="module")
def plan_path(params, tmp_path_factory):
    cycle = tr.pick_and_place(PICK, PLACE, params=params)
    plan = pl.build(cycle, ct.object_at(params, PICK),
                    kp={"default": [400.0, 400.0, 400.0, 20.0], "contact": [80.0, 80.0, 60.0, 10.0]},
                    zeta=0.7, payload=0.1, control_period=PLAN_PERIOD)
    pf = io.PlanFile(plan, (0.0, 0.01, 0.02), (0.0, 0.5), io.params_digest(params), rj.__version__,
                     "2026-12-16T00:00:00Z", "test", {"worst_place_error_m": 8e-4, "worst_peak_force_n": 4.0,
                                                      "worst_tracking_error_m": 4e-3},
                     ControllerConfig(cutoff_hz=60.0), 0.0)
    path = tmp_path_factory.mktemp("plan") / "plan.toml"
    io.save_plan(path, pf)
    return path


def _edited(plan_path, tmp_path, edit):
    data = tomllib.loads(plan_path.read_text())
    edit(data)
    out = tmp_path / "bad.toml"
    out.write_text(tomli_w.dumps(data))
    return out


def _across(d):  # the place on the other side of the parallel-singular surface
    for k in (5, 6, 7):
        d["waypoints"]["pose"][k][0] = 0.10


PLAN_REFUSALS = {
    "bad schema": (lambda d: d.update(schema="ragnar-plan/0"), "schema must be 'ragnar-plan/1'"),
    "non-monotonic time": (lambda d: d["timing"]["phase_start_s"].__setitem__(3, 0.0), "is not monotonic"),
    "nan": (lambda d: d["waypoints"]["pose"][3].__setitem__(0, float("nan")), "not finite"),
    "out of the box": (lambda d: d["waypoints"]["pose"][5].__setitem__(0, 0.5), "outside the workspace box"),
    "through a singularity": (_across, "crosses the parallel-singular surface"),
}


def _sniffed(argv):
    """main(argv + a virtual bus) and every frame a sniffer on that bus saw."""
    channel = f"hil-plan-{uuid.uuid4().hex}"
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        code = main([*argv, "--interface", "virtual", "--channel", channel])
        time.sleep(0.1)
        seen = []
        while (msg := sniffer.recv(0)) is not None:
            seen.append(msg)
    finally:
        sniffer.shutdown()
    return code, seen


@pytest.mark.parametrize("case", list(PLAN_REFUSALS))
def test_a_malformed_plan_is_refused_before_any_frame(plan_path, tmp_path, capsys, case):
    edit, reason = PLAN_REFUSALS[case]
    code, seen = _sniffed(["--plan", str(_edited(plan_path, tmp_path, edit)), "--period-ms", "2"])
    err = capsys.readouterr().err
    assert code == 2 and reason in err and "nothing was sent" in err, err
    assert seen == []


def test_a_good_plan_on_the_same_bus_starts_bring_up(plan_path, capsys):
    """The positive control of the refusals: the unedited plan is accepted and bring-up starts
    (no drive answers on this bus, so it stops with an SDO error, exit 1, before any SYNC)."""
    code, seen = _sniffed(["--plan", str(plan_path), "--period-ms", "2"])
    err = capsys.readouterr().err
    assert code == 1 and "DriveSdoError" in err, err
    assert (seen[0].arbitration_id, bytes(seen[0].data)) == (0x000, bytes([0x80, 1]))  # NMT pre-operational
    assert not any(m.arbitration_id == 0x080 for m in seen)


def test_a_plan_run_at_another_period_or_away_from_its_start_is_refused(plan_path, capsys):
    code, seen = _sniffed(["--plan", str(plan_path), "--period-ms", "1"])
    err = capsys.readouterr().err
    assert code == 2 and seen == [] and "runs at a 2 ms control period (control_period_s), this run is 1 ms" in err, err
    start = np.asarray(tr.pick_and_place(PICK, PLACE).motion.waypoints[0])
    away = [str(v) for v in start + [0.01, 0.0, 0.0, 0.0]]
    assert main(["--plan", str(plan_path), "--period-ms", "2", "--virtual", "--start-pose", *away]) == 2
    err = capsys.readouterr().err
    assert f"the plan starts at its first waypoint {start.tolist()}" in err and "nothing was sent" in err
    near = [str(v) for v in start + [0.003, 0.0, 0.0, 0.0]]  # inside 5 mm, outside a 2 mm tracking bound
    assert main(["--plan", str(plan_path), "--period-ms", "2", "--virtual", "--start-pose", *near,
                 "--tracking-bound", "0.002", "0.002", "0.002", "0.1"]) == 2
    assert "(allowed [0.002, 0.002, 0.002, 0.02] m/rad)" in capsys.readouterr().err
    assert main(["--plan", str(plan_path), "--period-ms", "2", "--virtual", "--duration", "1"]) == 2
    assert "--duration does not apply to --plan" in capsys.readouterr().err


FIGURES = re.compile(r"place error (\d+\.\d+) mm, peak contact force (\d+\.\d+) N \(the virtual plant's, over")


def test_the_plan_controller_runs_the_offline_controller(params, plan_path):
    """hil.plan's controller is the offline one with the file's controller: fed the plan's own
    poses (perfect tracking, tau_c = 0) its torque is the stream's feedforward alone, J^T f,
    because its reference velocity has the velocity estimate's low-pass (the file's 60 Hz);
    without it the damping would push by the filter's lag."""
    from hil.plan import plan_controller, plan_schedule

    pf = io.load_plan(plan_path)
    assert pf.controller.cutoff_hz == 60.0
    init_state, control_step, sampled = plan_controller(params, pf, PLAN_PERIOD)
    n = 120  # the descent, from rest
    theta = np.asarray(rj.inverse_kinematics(params, sampled.pose[:n]).theta)
    state = init_state(theta[0])
    taus = []
    for k in range(n):
        state, tau = control_step(state, theta[k], k * PLAN_PERIOD)
        taus.append(tau)
    _, cin = pl.cycle_inputs(params, pf.plan, 0.0, velocity_cutoff_hz=60.0)
    kin = soa_model.kinematics(params, soa_model.arms(params), sampled.pose[:n].T)
    want = np.stack(soa_model.joint_torques(kin, [cin.feedforward[:n, i] for i in range(4)]), -1)
    assert np.abs(want[:, :3] - want[0, :3]).max() > 0.05  # N m: the descent accelerates
    np.testing.assert_allclose(np.asarray(taus), want, rtol=0, atol=1e-6)
    # the schedule runs on past the plan's end until the filtered reference velocity is at rest
    # (at the last sample it is not: the return brakes to rest there)
    _, schedule = plan_schedule(params, pf.plan, PLAN_PERIOD, 0.0, 60.0)
    assert len(schedule.velocity) > len(sampled.t)
    assert np.abs(schedule.velocity[len(sampled.t) - 1]).max() > 1e-3  # measured 7.3 mm/s
    np.testing.assert_allclose(schedule.velocity[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(schedule.pose[-1], pf.plan.motion.waypoints[-1], atol=1e-12)  # the end, held


def test_a_full_cycle_on_the_virtual_robot_matches_the_offline_simulation(params, plan_path, tmp_path, capsys):
    """`ragnar hil --plan --virtual` (lockstep) runs the whole cycle; its log holds the streamed
    reference and the plant's contact force, and the place error read from it is the offline
    simulation's of the same run, to the few encoder counts two quantised runs may part by."""
    signals = tmp_path / "run.npz"
    code = main(["--plan", str(plan_path), "--period-ms", "2", "--virtual", "--signals", str(signals)])
    out = capsys.readouterr().out
    assert code == 0, out
    pf = io.load_plan(plan_path)
    sampled = pl.sample(pf.plan, PLAN_PERIOD)
    log = np.load(signals)
    n = len(sampled.t)
    assert len(log["pose"]) == n and str(log["meta_trip"]) == ""
    np.testing.assert_allclose(log["reference"], sampled.pose, rtol=0, atol=1e-12)  # tau_c = 0: the plan's pose
    force = log["contact_force_n"]
    assert np.all(np.isfinite(force)) and force.max() > 1.0  # it pressed on the object
    phase = np.asarray(sampled.phase)
    assert force[phase == pf.plan.phase_index("contact")].min() > 0.5  # held on the object while picking
    assert np.all(force[phase >= pf.plan.phase_index("transfer")] == 0.0)  # and away from it after
    place, peak = (float(v) for v in FIGURES.search(out).groups())
    offline = re.search(r"offline simulation \(ragnar_jax.tracking, no delay, quantised, the drives' torque slope \d+ "
                        r"per mille/s, \d+ cycles\): place error "
                        r"(\d+\.\d+) mm \(plant pose\), peak contact force (\d+\.\d+) N", out)
    assert offline is not None, out
    off_place, off_peak = (float(v) for v in offline.groups())
    print(f"place error: HIL log {place:.3f} mm, offline {off_place:.3f} mm; peak force: HIL {peak:.3f} N, "
          f"offline {off_peak:.3f} N")
    # Two quantised runs (two programs) that part somewhere along the cycle, a systematic, not
    # a last-bit difference (the virtual plant's gravity moved by 1e-9 changes no figure), and
    # end as two realisations of the same motion: with its gravity moved by 1e-7 to 3e-5 the
    # plant ends 0.13 to 0.47 mm from the place (0.38 mm offline). Four counts of the arm that
    # moves the tool most there bound that.
    drive = params.drive
    per_rad = float(counts_per_arm_rad(drive.counts_per_rev, drive.belt_ratio))
    jac = np.asarray(rj.task_jacobian(params, PLACE)[0])
    count_mm = 1e3 * np.linalg.norm(jac[:3], axis=0).max() / per_rad  # 0.15 mm
    assert abs(place - off_place) <= 4 * count_mm, (place, off_place, count_mm)
    assert peak == pytest.approx(off_peak, rel=0.1)
    assert "the plan file's figures (its verification, over its held-out tasks, delays and payloads): worst place " \
           "error 0.800 mm; worst peak force 4.000 N; worst tracking error 4.000 mm" in out
