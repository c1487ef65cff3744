"""The delay the runner measures is the delay it compensates: the virtual bus's delay (hil.virtual
BusDelay, LockstepClock), the runner's estimate (hil.loop, ragnar_jax.delay) as the next cycle's
tau_c (hil.model), and `ragnar hil --virtual-delay-ms` against the offline simulation of it."""

import os
import sys
import uuid

import can
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import (LOCKSTEP_HEARTBEAT_TIMEOUT_S, LOCKSTEP_TPDO_TIMEOUT_S, DecoupledArms, PdGains,  # noqa: E402
                     drive_settings, make_pd, offline_lockstep)

from hil.cli import main  # noqa: E402
from hil.loop import Runner, RunnerConfig  # noqa: E402
from hil.safety import SafetyConfig  # noqa: E402
from hil.virtual import BusDelay, ClockedBus, LockstepClock, VirtualConfig, VirtualRagnar  # noqa: E402


def _lockstep_run(tmp_path, bus_delay, n_cycles, period_s=1e-3, wrench_at=20, on_delay=None, **runner):
    """A lockstep run of the decoupled test plant and a PD on the delaying bus: (the signal log,
    the report); ``runner``: RunnerConfig fields, on_delay: the Runner's."""
    channel = f"hil-delay-{uuid.uuid4().hex}"
    robot_bus, host_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    robot = VirtualRagnar(robot_bus, DecoupledArms(), VirtualConfig(period_s=period_s, bus_delay=bus_delay))
    clock = LockstepClock(period_s, bus_delay)
    clocked = ClockedBus(host_bus, clock)
    init_state, control_step = make_pd(PdGains(period_s=period_s))
    config = RunnerConfig(period_s=period_s, paced=False, tpdo_timeout_s=LOCKSTEP_TPDO_TIMEOUT_S,
                          drive=drive_settings(), signal_log=tmp_path / "run.npz",
                          safety=SafetyConfig(heartbeat_timeout_s=LOCKSTEP_HEARTBEAT_TIMEOUT_S), **runner)
    robot.start()
    robot.set_wrench(np.array([1.0, -0.5, 0.0, 0.0]), at_cycle=wrench_at)
    try:
        hooks = {} if on_delay is None else dict(on_delay=on_delay)
        report = Runner(clocked, config, control_step, init_state, clock=clock, **hooks).run(n_cycles * period_s)
    finally:
        robot.stop()
        for bus in (clocked, robot_bus, host_bus):
            bus.shutdown()
    assert report.trip is None and report.error is None, report.summary()
    return np.load(tmp_path / "run.npz"), report


def test_the_virtual_bus_applies_each_torque_its_delay_after_sync(tmp_path):
    """3 ms at a 1 ms period: the encoder counts are the offline lockstep's with the torque of
    cycle k in force from cycle k + 3, and the runner measures the delay less the unseen part."""
    bus = BusDelay(3e-3, unseen_s=0.5e-3)
    s, _ = _lockstep_run(tmp_path, bus, 120)
    init_state, control_step = make_pd(PdGains(period_s=1e-3))
    offline = offline_lockstep(DecoupledArms(), init_state, control_step, 120, 1e-3,
                               SafetyConfig().torque_limit_permille,
                               actions={20: [lambda p: p.set_wrench(np.array([1.0, -0.5, 0.0, 0.0]))]},
                               actuation_delay=3)
    assert np.abs(s["counts"]).max() > 0
    np.testing.assert_array_equal(s["counts"], offline)
    np.testing.assert_allclose(s["delay_s"], 2.5e-3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.diff(s["t_sync_s"]), 1e-3, rtol=0, atol=1e-12)  # on plant time


def test_a_delay_between_plant_steps_splits_the_period(tmp_path):
    """1.5 ms at a 1 ms period lies between the 1 ms and 2 ms runs' motion: the plant holds the
    previous torque for half of a period; the same bus gives the same run again."""
    def x_counts(delay_s, name):
        (tmp_path / name).mkdir()
        return _lockstep_run(tmp_path / name, BusDelay(delay_s), 80)[0]["counts"][:, 0].astype(float)

    lo, mid, hi = x_counts(1e-3, "1"), x_counts(1.5e-3, "1.5"), x_counts(2e-3, "2")
    np.testing.assert_array_equal(x_counts(1.5e-3, "1.5 again"), mid)
    lo, mid, hi = lo[25:], mid[25:], hi[25:]
    assert np.all(np.minimum(lo, hi) - 1 <= mid) and np.all(mid <= np.maximum(lo, hi) + 1)
    assert not np.array_equal(mid, lo) and not np.array_equal(mid, hi)


@pytest.mark.parametrize("flags, reason", [
    (["--virtual", "--virtual-delay-ms", "-1"], "--virtual-delay-ms must be a delay >= 0 ms"),
    (["--virtual", "--virtual-delay-ms", "nan"], "--virtual-delay-ms must be a delay >= 0 ms"),
    (["--virtual", "--virtual-delay-ms", "5", "--virtual-jitter-ms", "-0.1"], "--virtual-jitter-ms must be a delay"),
    (["--virtual", "--virtual-jitter-ms", "0.2"], "--virtual-jitter-ms needs a delay to jitter about"),
    (["--virtual", "--virtual-delay-ms", "1", "--virtual-jitter-ms", "2"], "--virtual-jitter-ms 2 exceeds"),
    (["--virtual-delay-ms", "5"], "--virtual-delay-ms applies to the virtual Ragnar only"),
    (["--interface", "virtual", "--virtual-jitter-ms", "1"], "--virtual-jitter-ms applies to the virtual Ragnar"),
    (["--virtual", "--realtime", "--virtual-delay-ms", "5"], "--virtual-delay-ms runs in lockstep only"),
])
def test_bad_virtual_delay_flags_are_refused(tmp_path, flags, reason, capsys):
    assert main(["--gains", str(tmp_path / "never read.toml")] + flags) == 2
    captured = capsys.readouterr()
    assert reason in captured.err and captured.out == ""


def test_bus_delay_refuses_what_no_bus_does():
    for kwargs, reason in ((dict(delay_s=-1e-3), "delay_s must be a delay"), (dict(delay_s=float("nan")), "delay_s"),
                           (dict(delay_s=0.0, jitter_s=1e-4), "a jitter needs a delay"),
                           (dict(delay_s=1e-3, steps=((5, 2e-3), (3, 1e-3))), "increasing cycles")):
        with pytest.raises(ValueError, match=reason):
            BusDelay(**kwargs)
    with pytest.raises(ValueError, match="lockstep only"):
        VirtualConfig(mode="realtime", bus_delay=BusDelay(1e-3))
    jittery = BusDelay(5e-3, jitter_s=1e-3, seed=3, steps=((10, 8e-3),))
    d = np.array([jittery.of_cycle(k) for k in range(20)])
    assert np.all(np.abs(d[:10] - 5e-3) <= 1e-3) and np.all(np.abs(d[10:] - 8e-3) <= 1e-3)
    assert np.std(d[:10]) > 0 and [jittery.of_cycle(k) for k in range(20)] == d.tolist()


def _overshoot(out):
    """(HIL, offline plant, offline estimate) overshoot of x, %, from the run's comparison line."""
    from test_hil_cli import OVERSHOOT_LINE

    found = OVERSHOOT_LINE.search(out)
    assert found, out
    return tuple(map(float, found.groups()))


def test_a_rehearsal_at_10_ms_overshoots_as_the_offline_simulation_of_the_same_delay(tmp_path, params, capsys):
    """A fixed-delay file on a bus that applies the torque 10 ms after SYNC: the log's overshoot
    is within 0.3 pp of simulate's with the same actuation delay."""
    from test_hil_cli import write_gains

    gains = write_gains(tmp_path / "g.toml", params)
    code = main(["--gains", str(gains), "--virtual", "--duration", "1.0", "--virtual-delay-ms", "10",
                 "--signals", str(tmp_path / "run.npz")])
    captured = capsys.readouterr()
    assert code == 0, captured.out + captured.err
    assert "torque applied 10 ms after SYNC (0.5 ms of it after the host sent it)" in captured.out
    assert "dt 1 ms, torque applied 10 ms after SYNC, quantised" in captured.out
    hil, offline_plant, offline_estimate = _overshoot(captured.out)
    assert abs(hil - offline_estimate) <= 0.3, captured.out
    s = np.load(tmp_path / "run.npz")
    np.testing.assert_allclose(s["delay_s"], 9.5e-3, rtol=0, atol=1e-12)  # the emulator's clock, not the host's


# ---- the runner compensates the delay it measures ----------------------------------------------

def _estimator(period_s=2e-3, lower_s=0.0, upper_s=0.02):
    from ragnar_jax.delay import EstimatorConfig

    return EstimatorConfig(period_s, lower_s, upper_s)


def test_the_compensated_delay_follows_the_injected_delay_and_its_step(tmp_path):
    """4 ms, then 5 ms from cycle 100: the next cycle's tau_c is the measured delay plus the unseen
    0.5 ms once the median has it, and follows the step at the estimator's slew rate."""
    seen = []
    bus = BusDelay(4e-3, unseen_s=0.5e-3, steps=((100, 5e-3),))
    s, report = _lockstep_run(tmp_path, bus, 300, period_s=2e-3, delay_estimator=_estimator(), delay_prior_s=2e-3,
                              on_delay=lambda state, tau_c: seen.append(tau_c) or state)
    tau_c = s["compensated_delay_s"]
    assert tau_c[0] == 2e-3  # the prior, before anything was measured
    np.testing.assert_allclose(tau_c[1:101], 4e-3, rtol=0, atol=1e-12)
    step = _estimator().max_step_s
    assert np.all(np.abs(np.diff(tau_c)[1:]) <= step * (1 + 1e-9))
    assert tau_c[130] < 5e-3 - 0.5e-3 and tau_c[-1] == pytest.approx(5e-3, abs=1e-12)
    np.testing.assert_array_equal(seen[1:len(tau_c)], tau_c[1:])  # what the controller was given
    assert report.estimate_s[1] == 2e-3 and report.estimate_s[2] == pytest.approx(5e-3, abs=1e-12)
    assert "compensated: the measured delay + the unseen 0.5 ms" in report.summary()


def test_the_estimate_of_a_jittery_bus_stays_within_the_stated_error(tmp_path):
    """10 ms +- 1 ms of jitter per cycle: after the window filled, the estimate stays within the
    error the tune verifies with (ragnar_jax.delay.ESTIMATE_ERROR_S) of the mean delay."""
    from ragnar_jax.delay import ESTIMATE_ERROR_S

    bus = BusDelay(10e-3, jitter_s=1e-3, unseen_s=0.5e-3, seed=7)
    s, _ = _lockstep_run(tmp_path, bus, 400, period_s=2e-3, delay_estimator=_estimator(), delay_prior_s=10e-3,
                         on_delay=lambda state, tau_c: state)
    assert np.std(s["delay_s"]) > 0.3e-3  # the jitter is there
    settled = s["compensated_delay_s"][60:]
    assert np.max(np.abs(settled - 10e-3)) <= ESTIMATE_ERROR_S


def _measured_gains(tmp_path, params, name="measured.toml", **fields):
    """A gains file that says compensated_delay = "measured", for a predicting structure."""
    from ragnar_jax.controller import ControllerConfig
    from ragnar_jax.delay import DelayEstimate
    from test_hil_cli import write_gains

    return write_gains(tmp_path / name, params, controller=ControllerConfig(structure="predicted_gravity"),
                       compensated_delay_s=0.005, delay_estimate=DelayEstimate(), **fields)


def test_a_measured_file_compensates_the_delay_and_a_fixed_one_keeps_its_own(tmp_path, params, capsys):
    """The same rehearsal at 10 ms: a file that says "measured" runs tau_c = its estimate, which
    converges to the bus's 10 ms, and the log overshoots within 0.3 pp of simulate's; a file
    without the key runs its fixed 5 ms throughout."""
    from ragnar_jax.controller import ControllerConfig
    from test_hil_cli import write_gains

    runs = {}
    for name, gains in (("measured", _measured_gains(tmp_path, params)),
                        ("fixed", write_gains(tmp_path / "fixed.toml", params, compensated_delay_s=0.005,
                                              controller=ControllerConfig(structure="predicted_gravity")))):
        signals = tmp_path / f"{name}.npz"
        code = main(["--gains", str(gains), "--virtual", "--duration", "1.0", "--virtual-delay-ms", "10",
                     "--signals", str(signals)])
        captured = capsys.readouterr()
        assert code == 0, captured.out + captured.err
        runs[name] = captured.out, np.load(signals)
    out, s = runs["measured"]
    assert "compensated delay measured (the median of the last 51 SYNC-to-torque delays plus the unseen 0.5 ms" in out
    tau_c = s["compensated_delay_s"]
    assert tau_c[0] == 5e-3 and np.all(tau_c[1:] == pytest.approx(10e-3, abs=1e-12))
    assert "compensating the runner's estimate (5.000 .. 10.000 ms)" in out
    hil, _, offline_estimate = _overshoot(out)
    assert abs(hil - offline_estimate) <= 0.3, out
    out, s = runs["fixed"]
    assert "compensated delay 5 ms, velocity" in out and "; compensated 5 ms; verified [0, 20] ms" in out
    assert np.all(np.isnan(s["compensated_delay_s"]))
    assert "predicted_gravity compensating 5 ms):" in out


def test_an_override_runs_its_fixed_delay_and_says_it_is_not_the_files_estimate(tmp_path, params, capsys):
    code = main(["--gains", str(_measured_gains(tmp_path, params)), "--virtual", "--duration", "0.1",
                 "--compensated-delay-ms", "3"])
    captured = capsys.readouterr()
    assert code == 0, captured.out + captured.err
    assert ("this run differs from the verified design: a fixed compensated delay 3 ms instead of the runner's "
            "estimate of the delay it measures, as the file says (--compensated-delay-ms)") in captured.err
    assert "compensated delay 3 ms, velocity" in captured.out and "; compensated 3 ms; verified [0, 20] ms" in captured.out


def _ragnar_run(tmp_path, params, bus_delay, n_cycles, estimator):
    """A lockstep run of the ragnar_jax plant and controller (predicted_gravity) on the bus, a
    0.3 N x step at cycle 40, the runner compensating its estimate: the signal log."""
    import ragnar_jax as rj
    from ragnar_jax.controller import ControllerConfig
    from test_hil_cli import TUNED

    from hil.model import RagnarPlant, make_controller

    period = 2e-3
    channel = f"hil-delay-{uuid.uuid4().hex}"
    robot_bus, host_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    plant = RagnarPlant(params, rj.HOME_POSE, dt_s=1e-3)
    robot = VirtualRagnar(robot_bus, plant, VirtualConfig(period_s=period, bus_delay=bus_delay))
    clock = LockstepClock(period, bus_delay)
    clocked = ClockedBus(host_bus, clock)
    init_state, control_step = make_controller(params, TUNED, period, reference=rj.HOME_POSE,
                                               config=ControllerConfig(structure="predicted_gravity"),
                                               compensated_delay_s=4e-3)
    config = RunnerConfig(period_s=period, paced=False, tpdo_timeout_s=LOCKSTEP_TPDO_TIMEOUT_S,
                          drive=drive_settings(), signal_log=tmp_path / "run.npz", delay_estimator=estimator,
                          delay_prior_s=4e-3, safety=SafetyConfig(heartbeat_timeout_s=LOCKSTEP_HEARTBEAT_TIMEOUT_S))
    robot.start()
    robot.set_wrench(np.array([0.3, 0.0, 0.0, 0.0]), at_cycle=40)
    try:
        report = Runner(clocked, config, control_step, init_state, clock=clock).run(n_cycles * period)
    finally:
        robot.stop()
        for bus in (clocked, robot_bus, host_bus):
            bus.shutdown()
    assert report.trip is None and report.error is None, report.summary()
    return np.load(tmp_path / "run.npz")


def test_a_step_of_the_delay_mid_run_does_not_kick_the_arm(tmp_path, params):
    """4 ms, then 6 ms from cycle 60 (while the arm moves under the step): the estimate moves at
    its slew rate, and no cycle's torque changes by more than one per-mille step beyond the
    largest change of the same run at a constant 4 ms."""
    estimator = _estimator(lower_s=0.0, upper_s=0.02)
    runs = {}
    for name, bus in (("constant", BusDelay(4e-3, unseen_s=0.5e-3)),
                      ("step", BusDelay(4e-3, unseen_s=0.5e-3, steps=((60, 6e-3),)))):
        (tmp_path / name).mkdir()
        runs[name] = _ragnar_run(tmp_path / name, params, bus, 250, estimator)
    tau_c = runs["step"]["compensated_delay_s"]
    assert tau_c[59] == pytest.approx(4e-3, abs=1e-12) and tau_c[-1] > 4.5e-3  # it follows the step
    assert np.all(np.abs(np.diff(tau_c)[1:]) <= estimator.max_step_s * (1 + 1e-9))
    np.testing.assert_allclose(runs["constant"]["compensated_delay_s"][1:], 4e-3, rtol=0, atol=1e-12)
    jump = {name: np.abs(np.diff(s["torque_permille"].astype(np.int64), axis=0)).max(axis=0)
            for name, s in runs.items()}
    assert np.any(jump["constant"] > 0)  # the law moves the torque
    assert np.all(jump["step"] <= jump["constant"] + 1), jump


def test_the_law_at_a_given_tau_c_is_the_compiled_constant_law_and_does_not_recompile(params, caplog):
    """hil.model's cycle takes tau_c as an argument: at 4 ms and then 7 ms it gives the torque of
    control_update with that delay folded in as a constant, and the second delay compiles nothing."""
    import logging

    import jax
    import ragnar_jax as rj
    from ragnar_jax import soa_model
    from ragnar_jax.controller import ControllerConfig, control_update, home_masses
    from ragnar_jax.controller import init_state as controller_init_state
    from test_hil_cli import TUNED

    from hil.model import make_controller

    config, period = ControllerConfig(structure="predicted_gravity"), 2e-3
    init_state, control_step = make_controller(params, TUNED, period, reference=rj.HOME_POSE, config=config,
                                               compensated_delay_s=4e-3)
    theta = [np.asarray(rj.inverse_kinematics(params, rj.HOME_POSE + [2e-4 * j, -1e-4 * j, 3e-4 * j, 0.0]).theta)
             for j in range(3)]
    state = init_state(theta[0])
    assert state.compensated_delay_s == 4e-3
    state, _ = control_step(state, theta[0], 0.0)  # compiles
    col = lambda x: np.asarray(x, dtype=np.float64).reshape(4, 1)  # noqa: E731
    ar, mass = soa_model.arms(params), home_masses(params)[:, None]
    ref = controller_init_state(params, col(rj.HOME_POSE), col(theta[0]))
    ref, _ = control_update(params, ar, TUNED.damping_law, col(TUNED.kp), col(TUNED.zeta), mass, config, ref,
                            col(theta[0]), col(rj.HOME_POSE), period, 4e-3)
    caplog.set_level(logging.WARNING)
    for j, tau_c in ((1, 4e-3), (2, 7e-3)):
        constant = jax.jit(lambda s, th, d=tau_c: control_update(params, ar, TUNED.damping_law, col(TUNED.kp),
                                                                 col(TUNED.zeta), mass, config, s, th,
                                                                 col(rj.HOME_POSE), period, d))
        ref, out = constant(ref, col(theta[j]))
        with jax.log_compiles():
            state, tau = control_step(state._replace(compensated_delay_s=tau_c), theta[j], j * period)
        assert state.compensated_delay_s == tau_c
        np.testing.assert_allclose(tau, np.asarray(out.tau)[:, 0], rtol=1e-12, atol=1e-12)
    assert not [r for r in caplog.records if "ompil" in r.getMessage() and "cycle" in r.getMessage()], \
        [r.getMessage() for r in caplog.records]
