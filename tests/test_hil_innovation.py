"""hil.innovation: the model's check of the encoders. Its pieces against the library's model, and
in lockstep on the virtual robot: a frozen encoder during a slow step trips by name within 20
cycles; the identification excitation, a plan with contact and a carried part, and the
rehearsal's wrench steps (loads the controller does not know) do not."""

import os
import sys
import uuid

import can
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ragnar_jax as rj
from ragnar_jax import contact as ct, io, plan as pl, soa_model, trajectory as tr
from ragnar_jax.controller import ControllerConfig, Gains

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import drive_settings  # noqa: E402

from hil.excite import excitation_controller  # noqa: E402
from hil.innovation import (HYPOTHESES, ObserverConfig, init_observer, joint_acceleration_bias,  # noqa: E402
                            load_directions, load_solver, model_terms, observe, observer_constants, observer_gains)
from hil.loop import Runner, RunnerConfig, reference_from_state  # noqa: E402
from hil.model import RagnarPlant, make_controller  # noqa: E402
from hil.plan import carried_part, object_gone_at, plan_controller, tracking_bound  # noqa: E402
from hil.safety import SafetyConfig, WorkspaceBox, innovation_from_state, record_sent  # noqa: E402
from hil.virtual import VirtualConfig, VirtualRagnar  # noqa: E402
from ragnar_jax.excitation import ExcitationSpec  # noqa: E402

OFF_HOME = np.array([0.1, -0.1, -0.4, 0.1])
REHEARSAL = np.array([-0.07, 0.0, -0.45, 0.0])  # make demo's start pose
TUNED = Gains(np.array([12.0, 8.0, 4.0, 0.05]), np.full(4, 0.69), "scheduled")
STIFF = Gains(np.array([400.0, 400.0, 400.0, 4.0]), np.full(4, 0.7), "mass")  # the excitation's gains
STEP_START = np.array([-0.06, 0.0, -0.42, 0.0])  # the excitation's centre
STEP = np.array([0.0, 0.003, 0.008, 0.0])  # the slow step: 8.5 mm, up and aside, in 0.2 s
COUNTS_PER_RAD = 4000 * 60 / 14 / (2 * np.pi)


def _ik(params, pose):
    return np.asarray(rj.inverse_kinematics(params, pose).theta)


# ---- the pieces -----------------------------------------------------------------------------


@pytest.mark.parametrize("period_s, hz", [(1e-3, 1.0), (1e-3, 30.0), (2e-3, 30.0)])
def test_the_gains_place_a_triple_pole(period_s, hz):
    gains = observer_gains(period_s, hz)
    a = np.array([[1.0, period_s, 0.5 * period_s ** 2], [0.0, 1.0, period_s], [0.0, 0.0, 1.0]])
    error = (np.eye(3) - np.outer(gains, [1.0, 0.0, 0.0])) @ a  # the corrected estimate's error
    pole = np.exp(-2 * np.pi * hz * period_s)
    np.testing.assert_allclose(np.poly(error), np.poly([pole] * 3), atol=1e-12)


def test_the_joint_bias_is_the_second_derivative_of_the_inverse_kinematics(params):
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    ar = soa_model.arms(pj)
    ik = lambda z: soa_model.joint_angles(soa_model.kinematics(pj, ar, z[:, None]))[:, 0]  # noqa: E731
    for pose, rate in ((OFF_HOME, [0.1, -0.2, 0.05, 1.0]), (REHEARSAL, [-0.3, 0.1, 0.2, -2.0])):
        z, zd = jnp.asarray(pose), jnp.asarray(rate)
        exact = jax.jvp(lambda q: jax.jvp(ik, (q,), (zd,))[1], (z,), (zd,))[1]
        bias = joint_acceleration_bias(pj, soa_model.kinematics(pj, ar, z[:, None]), zd[:, None])
        np.testing.assert_allclose(np.ravel(bias), exact, rtol=1e-10)


def test_the_model_terms_are_the_dynamics_in_joint_space(params):
    """theta_ddot = free + gain tau + per_wrench w is J^-1 z_ddot + bias for the library's
    z_ddot (torques, a wrench, joint friction); a force at the tool is the contact model's wrench."""
    params = params._replace(friction=params.friction._replace(coulomb=np.array([0.02, 0.03, 0.04, 0.05]),
                                                               viscous=np.full(4, 0.01)))
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    ar = soa_model.arms(pj)
    z, zd = jnp.asarray(OFF_HOME), jnp.asarray([0.1, -0.2, 0.05, 1.0])
    ik = lambda q: soa_model.joint_angles(soa_model.kinematics(pj, ar, q[:, None]))[:, 0]  # noqa: E731
    jac = jax.jacfwd(ik)(z)
    omega = jac @ zd
    free, gain, per_wrench, lever = model_terms(pj, ar, z[:, None], omega)
    tau, force = jnp.asarray([0.3, -0.2, 0.4, 0.1]), jnp.asarray([0.3, -0.5, 0.7])
    _, (dty, dtz) = ct.tool_tip(pj, *z)
    wrench = jnp.asarray([force[0], force[1], force[2], dty * force[1] + dtz * force[2]])
    np.testing.assert_allclose(load_directions("tool", lever) @ force, wrench, rtol=1e-14)
    col = lambda a: [a[i][None] for i in range(4)]  # noqa: E731
    zdd, _ = soa_model.acceleration(pj, ar, col(z), col(zd), col(tau), col(wrench))
    bias = jax.jvp(lambda q: jax.jvp(ik, (q,), (zd,))[1], (z,), (zd,))[1]
    want = jac @ jnp.concatenate(zdd) + bias
    np.testing.assert_allclose(free + gain @ tau + per_wrench @ wrench, want, rtol=1e-9)


@pytest.mark.parametrize("hypothesis", HYPOTHESES)
def test_a_load_of_its_kind_leaves_nothing_unexplained_and_the_bound_is_the_quantisation(params, hypothesis):
    """(I - P) G = 0; for a 3-component load I - P is n n^T with n^T G = 0, so the bound is
    1/2 sum |n_j| / |n_i|; and no count error of at most half a count exceeds it."""
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    _, _, per_wrench, lever = model_terms(pj, soa_model.arms(pj), jnp.asarray(OFF_HOME)[:, None], jnp.zeros(4))
    load_map = per_wrench @ load_directions(hypothesis, lever)
    _, explained = load_solver(load_map)
    rest = np.eye(4) - np.asarray(explained)
    np.testing.assert_allclose(rest @ np.asarray(load_map), 0.0, atol=1e-9)
    np.testing.assert_allclose(rest @ rest, rest, atol=1e-12)
    diag = np.diag(rest)
    bound = 0.5 * np.abs(rest).sum(axis=1) / diag
    if hypothesis != "moment":
        n = np.linalg.svd(np.asarray(load_map))[0][:, 3]
        np.testing.assert_allclose(bound, 0.5 * np.abs(n).sum() / np.abs(n), rtol=1e-9)
    worst = 0.5 * np.sign(rest)  # row i: the count errors that push arm i's displacement furthest
    np.testing.assert_allclose(np.abs(np.sum(rest * worst, axis=1)) / diag, bound, rtol=1e-12)
    errors = np.random.default_rng(0).uniform(-0.5, 0.5, (1000, 4))
    assert np.all(np.abs(errors @ rest.T) / diag <= bound + 1e-12)


def test_the_observer_follows_the_model_to_a_small_part_of_a_count(params):
    """Fed the exact arm angles of the model under changing torques, ramped as the drives ramp
    them, with no load, every arm's implied displacement stays below 0.01 counts: the prediction
    (trapezoid over the period, each hypothesis's own rates) is not what the check measures."""
    period = 1e-3
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    ar = soa_model.arms(pj)
    constants = observer_constants(params, period, ObserverConfig())
    step = jax.jit(lambda *a: observe(pj, ar, constants, *a))
    plant = RagnarPlant(params, OFF_HOME, dt_s=period)
    state = init_observer(plant.theta())
    nm = constants.nm_per_permille
    kin = soa_model.kinematics(pj, ar, jnp.asarray(OFF_HOME)[:, None])
    hold = np.ravel(soa_model.joint_torques(kin, list(soa_model.gravity(pj, kin))))  # J^T g: held still
    sent, applied, worst = np.zeros(4), np.zeros(4), 0.0
    for k in range(300):
        permille = np.rint((hold + 0.05 * np.sin(0.03 * k + np.arange(4))) / nm)
        state, report = step(state, plant.theta(), plant.pose()[:, None], permille * nm, sent, float(k > 0), 0.0)
        slope = constants.slope_permille  # the drives ramp to a new target (hil.virtual_drive)
        applied = np.clip(permille, applied - slope, applied + slope)
        plant.step(applied * nm, period)  # the torque of cycle k acts until cycle k + 1
        sent = permille
        if k > 2:
            worst = max(worst, float(np.max(np.abs(np.asarray(report)[:4]))))
    moved = np.abs(plant.theta() - _ik(params, OFF_HOME)) * COUNTS_PER_RAD
    print(f"moved {np.round(moved, 1).tolist()} counts; largest implied displacement {worst:.2g} counts")
    assert moved.max() > 20 and worst < 0.01, (moved, worst)


def test_the_observer_config_is_checked():
    for config, match in ((ObserverConfig(load_hz=0.0), "load_hz must be a number > 0"),
                          (ObserverConfig(unexplained_hz=40.0), "unexplained_hz .* must be below load_hz"),
                          (ObserverConfig(load_hz=200.0), "too fast for a 2 ms period"),
                          (ObserverConfig(hypotheses=("tool", "tool")), "distinct names"),
                          (ObserverConfig(hypotheses=("wind",)), "distinct names from")):
        with pytest.raises(ValueError, match=match):
            config.check(2e-3)


def test_the_runner_hears_what_was_sent_and_reads_the_report(params):
    init_state, control_step = make_controller(params, TUNED, 2e-3, reference=OFF_HOME)
    state = init_state(_ik(params, OFF_HOME))
    assert state.sent is None and innovation_from_state(state) is None  # no cycle yet
    state, _ = control_step(state, _ik(params, OFF_HOME), 0.0)
    report = innovation_from_state(state)
    assert report.shape == (2, 4) and np.all(report[1] > 0)
    told = record_sent(state, np.array([1, -2, 3, -4]), 0.0004)
    np.testing.assert_array_equal(told.sent[0], [1.0, -2.0, 3.0, -4.0])
    assert told.sent[1] == 0.0004
    assert record_sent({"z_hat": OFF_HOME}, np.zeros(4), 0.0) == {"z_hat": OFF_HOME}  # another controller: as it is
    again, _ = control_step(told, _ik(params, OFF_HOME), 2e-3)
    assert again.sent is None  # each cycle's command is told once


# ---- in lockstep on the virtual robot -------------------------------------------------------


def _recording(control_step, log):
    """control_step that appends (theta, report) of every cycle to ``log``."""
    def step(state, theta, t_s):
        state, tau = control_step(state, theta, t_s)
        log.append((np.array(theta), innovation_from_state(state)))
        return state, tau
    return step


def _largest(log, safety: SafetyConfig = SafetyConfig()) -> float:
    """The largest implied displacement of a still arm over its limit (1: the check trips)."""
    theta = np.array([t for t, _ in log])
    report = np.array([r for _, r in log])
    still = np.zeros(theta.shape, int)
    for k in range(1, len(theta)):
        still[k] = np.where(theta[k] == theta[k - 1], still[k - 1] + 1, 0)
    limit = np.maximum(safety.model_factor * report[:, 1], safety.model_floor_counts)
    return float(np.max(np.where(still >= safety.model_still_cycles, np.abs(report[:, 0]) / limit, 0.0)))


def _lockstep(params, plant, period_s, n_cycles, init_state, control_step, setup=lambda robot: None, **kw):
    """The Runner on ``plant`` behind the virtual drives in lockstep, with the workspace box:
    (report, the largest still arm's statistic over its limit)."""
    channel = f"hil-innovation-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    robot = VirtualRagnar(buses[0], plant, VirtualConfig(mode="lockstep", period_s=period_s))
    box = WorkspaceBox(tuple(np.asarray(params.workspace.lower)), tuple(np.asarray(params.workspace.upper)))
    reference_of = kw.pop("reference_of", None)
    config = RunnerConfig(period_s=period_s, paced=False, drive=drive_settings(),
                          safety=SafetyConfig(workspace=box, **kw))
    log = []
    try:
        robot.start()
        setup(robot)
        report = Runner(buses[1], config, _recording(control_step, log), init_state,
                        reference_of=reference_of).run(n_cycles * period_s)
    finally:
        robot.stop()
        for bus in buses:
            bus.shutdown()
    return report, _largest(log)


def _slow_step(params, period_s):
    """The stiff controller stepping 10 mm up in 0.2 s (smoothstep from 50 ms), and the cycles."""
    init_state, inner = make_controller(params, STIFF, period_s, reference=STEP_START,
                                        config=ControllerConfig(cutoff_hz=40.0))

    def control_step(state, theta, t_s):
        s = float(np.clip((t_s - 0.05) / 0.2, 0.0, 1.0))
        return inner(state._replace(reference=(STEP_START + s * s * (3 - 2 * s) * STEP).reshape(4, 1)), theta, t_s)

    return init_state, control_step, int(round(0.35 / period_s))


@pytest.mark.parametrize("period_s", [1e-3, 2e-3])
def test_a_frozen_encoder_during_a_slow_step_trips_by_name_within_20_cycles(params, period_s):
    """Node 2 frozen halfway up the step (its arm at 0.85 counts a cycle at 1 ms, too slow for the
    stuck check): the model's check names it within 20 cycles (measured 12 at 1 ms, 5 at 2 ms);
    without the freeze the same step runs clean (largest statistic 0.35 and 0.28 of its limit)."""
    init_state, control_step, n = _slow_step(params, period_s)
    frozen_at = int(round(0.15 / period_s))
    report, _ = _lockstep(params, RagnarPlant(params, STEP_START, dt_s=1e-3), period_s, n, init_state, control_step,
                          lambda robot: robot.freeze_encoder(2, at_cycle=frozen_at))
    assert report.trip is not None and report.trip.startswith("node 2: encoder disagrees with the model"), report.trip
    print(f"{1e3 * period_s:g} ms: tripped {report.cycles - frozen_at} cycles after the freeze: {report.trip}")
    assert frozen_at < report.cycles <= frozen_at + 20 and report.shutdown.all_power_off, report.summary()
    healthy, largest = _lockstep(params, RagnarPlant(params, STEP_START, dt_s=1e-3), period_s, n, init_state,
                                 control_step)
    print(f"{1e3 * period_s:g} ms: the step unfrozen, largest statistic / limit {largest:.2f}")
    assert healthy.clean and healthy.cycles == n and largest < 1.0, healthy.summary()


def test_an_encoder_frozen_before_a_slow_step_is_caught_by_the_model_not_the_box(params):
    """The issue's case: node 2 frozen at rest, then the rehearsal's 0.5 N step at 2 ms. The
    estimate runs off on the wrong count until it leaves the workspace box (the model's check
    off: cycle 168); the model's check names node 2 well before (measured: cycle 84)."""
    period = 2e-3
    init_state, control_step = make_controller(params, TUNED, period, reference=REHEARSAL)

    def setup(robot):
        robot.freeze_encoder(2, at_cycle=40)
        robot.set_wrench(np.array([0.5, 0.0, 0.0, 0.0]), at_cycle=50)

    boxed, _ = _lockstep(params, RagnarPlant(params, REHEARSAL, dt_s=1e-3), period, 500, init_state, control_step,
                         setup, model_factor=0.0)
    assert boxed.trip is not None and boxed.trip.startswith("pose phi"), boxed.trip
    report, _ = _lockstep(params, RagnarPlant(params, REHEARSAL, dt_s=1e-3), period, 500, init_state, control_step,
                          setup)
    print(f"the box at cycle {boxed.cycles}; the model at cycle {report.cycles}: {report.trip}")
    assert report.trip.startswith("node 2: encoder disagrees with the model"), report.trip
    assert report.cycles < boxed.cycles - 40, (report.cycles, boxed.cycles)


def test_the_identification_excitation_does_not_trip(params):
    """The multi-sine with its stiff gains (kp 400 N/m), 1.5 s at 1 ms: clean, the largest
    statistic well inside its limit (measured 0.30)."""
    spec = ExcitationSpec(duration_s=1.5, fade_s=0.5)
    init_state, control_step, _ = excitation_controller(params, spec)
    n = int(round(spec.duration_s / spec.period_s))
    report, largest = _lockstep(params, RagnarPlant(params, np.asarray(spec.centre), dt_s=spec.period_s),
                                spec.period_s, n, init_state, control_step)
    print(f"excitation: largest statistic / limit {largest:.2f}")
    assert report.clean and report.cycles == n and largest < 0.6, report.summary()


def test_a_plan_with_contact_and_a_carried_part_does_not_trip(params):
    """A pick and place at 2 ms: the tool presses on the object (2.4 N) and carries 0.1 kg, loads
    the observer's model does not have: clean, the largest statistic well inside (measured 0.38)."""
    period = 2e-3
    pick, place = np.array([-0.13, -0.10, -0.45, 0.0]), np.array([-0.12, 0.0, -0.45, 0.0])
    plan = pl.build(tr.pick_and_place(pick, place, params=params), ct.object_at(params, pick),
                    kp={"default": [400.0, 400.0, 400.0, 20.0], "contact": [80.0, 80.0, 60.0, 10.0]},
                    zeta=0.7, payload=0.1, control_period=period)
    pf = io.PlanFile(plan, (0.0, 0.01, 0.02), (0.0, 0.5), io.params_digest(params), rj.__version__,
                     "2026-12-16T00:00:00Z", "test", {"worst_tracking_error_m": 4e-3}, ControllerConfig(cutoff_hz=60.0),
                     0.0)
    init_state, control_step, sampled = plan_controller(params, pf, period)
    plant = RagnarPlant(params, np.asarray(plan.motion.waypoints[0]), dt_s=1e-3, contact=plan.contact,
                        carried=carried_part(plan, sampled), contact_until_s=object_gone_at(plan, sampled))
    report, largest = _lockstep(params, plant, period, len(sampled.t), init_state, control_step,
                                reference_of=reference_from_state, tracking_bound=tracking_bound(pf)[0])
    peak = max(force for _, force in plant.contact_log)
    print(f"plan: largest statistic / limit {largest:.2f}, peak contact force {peak:.2f} N")
    assert report.clean and report.cycles == len(sampled.t) and largest < 0.6, report.summary()
    assert peak > 1.0  # it did press on the object


@pytest.mark.parametrize("start, wrench", [
    (REHEARSAL, [0.5, 0.0, 0.0, 0.0]),  # make demo's rehearsal
    (OFF_HOME, [0.0, 0.3, 0.0, 0.0]),  # a push at the platform centre: a moment about the tool
    (OFF_HOME, [0.0, 0.0, 0.0, 0.04]),  # the design's phi load, as a step
])
def test_a_wrench_step_the_controller_does_not_know_does_not_trip(params, start, wrench):
    period = 2e-3
    init_state, control_step = make_controller(params, TUNED, period, reference=start)
    report, largest = _lockstep(params, RagnarPlant(params, start, dt_s=1e-3), period, 400, init_state, control_step,
                                lambda robot: robot.set_wrench(np.asarray(wrench), at_cycle=25))
    print(f"wrench {wrench} at {start.tolist()}: largest statistic / limit {largest:.2f}")
    assert report.trip is None or report.trip.startswith("pose phi"), report.trip  # a soft phi may leave the box
    assert largest < 1.0
