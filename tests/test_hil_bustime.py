"""hil.bustime against the figures of MODEL.md section 9 and the report's SDO loop."""

import pytest

from hil.bustime import bus_time, frame_bits, pdo_cycle, sdo_cycle
from hil.drive import DriveSettings
from hil.loop import ConfigError, RunnerConfig


def test_frame_bits():
    assert frame_bits(0) == 47 and frame_bits(8) == 111
    assert frame_bits(0, worst_case_stuffing=True) == 47 + 8
    assert frame_bits(8, worst_case_stuffing=True) == 111 + 24
    assert frame_bits(2, worst_case_stuffing=True) == 63 + 12
    with pytest.raises(ValueError):
        frame_bits(9)


def test_model_frame_set_is_0_74_to_0_90_ms():
    t = pdo_cycle(rpdo_bytes=2)  # SYNC + 4 x TPDO(8 B) + 4 x RPDO(2 B)
    assert t.frames == 9
    assert (t.bits_nominal, t.bits_worst) == (743, 895)
    assert t.nominal_s == pytest.approx(0.743e-3) and t.worst_s == pytest.approx(0.895e-3)


def test_sdo_scheme_is_1_78_to_2_16_ms():
    t = sdo_cycle()
    assert t.frames == 16
    assert t.nominal_s == pytest.approx(1.776e-3) and t.worst_s == pytest.approx(2.160e-3)


def test_runner_layout_and_statusword_every_sync():
    ours = pdo_cycle()  # RPDO1 = torque, 2 B
    assert (ours.bits_nominal, ours.bits_worst) == (743, 895)
    combined = pdo_cycle(rpdo_bytes=4)  # RPDO1 = torque + controlword, 4 B
    assert (combined.bits_nominal, combined.bits_worst) == (807, 975)
    every_sync = pdo_cycle(statusword_bytes=2)
    assert every_sync.nominal_s == pytest.approx(0.995e-3) and every_sync.worst_s == pytest.approx(1.195e-3)
    assert bus_time([8] * 4, 500_000).nominal_s == pytest.approx(4 * 111 / 500_000)


def test_runner_refuses_a_cycle_that_does_not_fit_the_bus():
    too_much = RunnerConfig(drive=DriveSettings(statusword_transmission_type=1))  # 0.995 ms nominal
    with pytest.raises(ConfigError, match="up to 1.195 ms of bus time"):
        too_much.check()
    default = RunnerConfig().check()  # RPDO1 torque only: the frame set of MODEL.md section 9
    assert (default.nominal_s, default.worst_s) == (pytest.approx(0.743e-3), pytest.approx(0.895e-3))
    assert RunnerConfig(drive=DriveSettings(controlword_in_rpdo1=True)).check().worst_s == pytest.approx(0.975e-3)
    with pytest.raises(ConfigError):
        RunnerConfig(bitrate_bps=500_000).check()
