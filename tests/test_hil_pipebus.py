"""hil.pipebus: the point-to-point CAN link over a pipe, and the drives' process."""

import multiprocessing as mp
import os
import sys

import can
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import ragnar_jax as rj  # noqa: E402
from hil_rig import drive_settings  # noqa: E402
from hil.pipebus import PipeBus, VirtualRagnarProcess  # noqa: E402
from hil.virtual import VirtualConfig  # noqa: E402


def test_frames_cross_in_order_and_are_not_echoed():
    a_end, b_end = mp.Pipe(duplex=True)
    a, b = PipeBus(a_end, "a"), PipeBus(b_end, "b")
    sent = [can.Message(arbitration_id=0x180 + n, data=bytes(range(n)), is_extended_id=False) for n in range(1, 9)]
    for msg in sent:
        a.send(msg)
    got = [b.recv(0.5) for _ in sent]
    assert [(m.arbitration_id, bytes(m.data), m.dlc) for m in got] == [(m.arbitration_id, bytes(m.data), m.dlc)
                                                                       for m in sent]
    assert a.recv(0) is None and b.recv(0) is None  # nothing echoed, nothing left
    b.shutdown()
    with pytest.raises(can.CanOperationError):
        a.recv(0.1)  # the other end is closed
    a.shutdown()


def test_drives_process_answers_sync_and_reports_its_states():
    from hil.drive import DriveGroup, DriveSettings

    config = VirtualConfig(mode="realtime", period_s=2e-3)
    with VirtualRagnarProcess(rj.default_params(), rj.HOME_POSE, config, dt_s=1e-3) as robot:
        group = DriveGroup(robot.host_bus, settings=drive_settings())
        group.open()
        group.bring_up()
        group.feedback.begin_cycle()
        group.send_sync()
        assert group.feedback.wait_all_fresh(1.0)
        counts = group.feedback.snapshot().counts
        assert group.shutdown().all_power_off
        group.close()
    result = robot.result
    assert result.errors == [] and result.plant_error is None and result.cycles >= 1
    assert [(n, t) for n, _, t in result.states] == [(1, 0), (2, 0), (3, 0), (4, 0)]
    theta = np.asarray(rj.inverse_kinematics(rj.default_params(), np.asarray(rj.HOME_POSE)).theta)
    assert np.all(np.abs(counts - theta * 4000 * (60 / 14) / (2 * np.pi)) < 3)  # the home pose's encoders


def test_a_process_that_cannot_start_says_why():
    with pytest.raises(RuntimeError, match="virtual drives' process failed"):
        VirtualRagnarProcess(rj.default_params(), (0.0, 0.0, 5.0, 0.0), VirtualConfig(mode="realtime"))


def _host(conn, duration_s):
    """A host in its own process: the Runner on its end of the pipe, until killed."""
    from hil.loop import Runner, RunnerConfig
    from hil.safety import SafetyConfig
    from hil_rig import make_pd

    settings = drive_settings(consumer_heartbeat_ms=1000, host_heartbeat_ms=20)  # a loaded machine may stall the host
    config = RunnerConfig(paced=False, tpdo_timeout_s=0.5, drive=settings,
                          safety=SafetyConfig(max_missed_tpdo_cycles=10**6, heartbeat_timeout_s=60.0))
    init_state, control_step = make_pd()
    Runner(PipeBus(conn, "host"), config, control_step, init_state).run(duration_s)


def test_a_killed_host_leaves_every_drive_quick_stopped():
    """kill -9 of the host mid-run: nothing is sent any more, and each virtual drive, missing the
    host's heartbeat for its consumer time (0x1016, here 1 s), quick-stops by itself (0x6007 = 3)."""
    import signal
    import time

    from hil_rig import DecoupledArms
    from hil.virtual import VirtualRagnar

    ctx = mp.get_context("spawn")
    host_end, drives_end = ctx.Pipe(duplex=True)
    bus = PipeBus(drives_end, "drives")
    robot = VirtualRagnar(bus, DecoupledArms(), VirtualConfig(mode="realtime", period_s=1e-3))
    robot.start()
    host = ctx.Process(target=_host, args=(host_end, 600.0), daemon=True)
    host.start()
    host_end.close()
    try:
        def wait_for(condition, what, host_alive, guard_s=120.0):  # the guard only turns a hang into a failure
            deadline = time.monotonic() + guard_s
            while not condition():
                assert time.monotonic() < deadline and (host.is_alive() or not host_alive), what
                time.sleep(0.005)

        wait_for(lambda: all(robot.state(n) == "OPERATION ENABLED" and robot.consumer_seen(n) is not None
                             for n in (1, 2, 3, 4)) and robot.cycle > 50, "the host running its loop", True)
        os.kill(host.pid, signal.SIGKILL)
        host.join(10)
        wait_for(lambda: all(robot.state(n) != "OPERATION ENABLED" for n in (1, 2, 3, 4)), "the drives stopping", False)
        losses = [robot.host_loss(n) for n in (1, 2, 3, 4)]
    finally:
        if host.is_alive():
            host.kill()
        robot.stop()
        bus.shutdown()
    for loss in losses:
        assert len(loss) == 1, loss
        last_seen, expired, acted, before, after = loss[0]
        assert (before, after) == ("OPERATION ENABLED", "SWITCH ON DISABLED")
        # (the last heartbeat may still be in the pipe when the host dies, so it can be read after
        # the kill: when is the machine's, the consumer time is the drives')
        assert expired - last_seen == pytest.approx(1.0)  # the configured consumer time
        assert acted >= expired  # never before the consumer time has passed
