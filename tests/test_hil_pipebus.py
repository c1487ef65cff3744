"""hil.pipebus: the point-to-point CAN link over a pipe, and the drives' process."""

import multiprocessing as mp
import os
import sys

import can
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import ragnar_jax as rj  # noqa: E402
from test_hil_support import drive_settings  # noqa: E402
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
