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


def _lockstep_run(tmp_path, bus_delay, n_cycles, period_s=1e-3, wrench_at=20, **runner):
    """A lockstep run of the decoupled test plant and a PD on the delaying bus: the signal log."""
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
        report = Runner(clocked, config, control_step, init_state, clock=clock).run(n_cycles * period_s)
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
