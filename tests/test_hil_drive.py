"""hil.drive: byte-exact CiA 402 bring-up and shutdown, and clear errors, on the virtual bus."""

import dataclasses
import os
import struct
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import Rig, drive_settings, frames  # noqa: E402

from hil.drive import (  # noqa: E402
    DriveError,
    DriveFaultError,
    DriveGroup,
    DriveSdoError,
    DriveSettings,
    DriveStateError,
)

FAST = drive_settings()
POWER_OFF = {"SWITCH ON DISABLED", "READY TO SWITCH ON", "FAULT", "NOT READY TO SWITCH ON"}


def w(index, sub, size, value):
    """Expedited SDO download request and its response (CiA 301)."""
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    head = struct.pack("<HB", index, sub)
    return bytes([command]) + head + (value & 0xFFFFFFFF).to_bytes(4, "little"), bytes([0x60]) + head + bytes(4)


def r(index, sub, size, value):
    """Expedited SDO upload request and its response."""
    head = struct.pack("<HB", index, sub)
    return bytes([0x40]) + head + bytes(4), bytes([0x43 | (4 - size) << 2]) + head + value.to_bytes(4, "little")


def expected_sdo(node_id, combined=False, consumer_ms=5000):
    """Every SDO request/response pair of node ``node_id`` from bring-up to OPERATION ENABLED.
    RPDO1 maps the target torque, and with ``combined`` the controlword too; else RPDO2 maps it."""
    n = node_id
    pairs = [r(0x6041, 0, 2, 0x0240), w(0x6071, 0, 2, 0),
             w(0x6060, 0, 1, 4), r(0x6061, 0, 1, 4),
             w(0x6072, 0, 2, 1000), r(0x6072, 0, 2, 1000),
             w(0x6087, 0, 4, 100_000), r(0x6087, 0, 4, 100_000)]
    if combined:
        pairs += [w(0x1400, 1, 4, 0x8000_0200 + n), w(0x1400, 2, 1, 255), w(0x1600, 0, 1, 0),
                  w(0x1600, 1, 4, 0x6071_0010), w(0x1600, 2, 4, 0x6040_0010), w(0x1600, 0, 1, 2),
                  w(0x1400, 1, 4, 0x200 + n)]
        pairs += [w(0x1400 + k, 1, 4, 0x8000_0000 + base + n) for k, base in ((1, 0x300), (2, 0x400), (3, 0x500))]
    else:
        pairs += [w(0x1400, 1, 4, 0x8000_0200 + n), w(0x1400, 2, 1, 255), w(0x1600, 0, 1, 0),
                  w(0x1600, 1, 4, 0x6071_0010), w(0x1600, 0, 1, 1), w(0x1400, 1, 4, 0x200 + n)]
        pairs += [w(0x1401, 1, 4, 0x8000_0300 + n), w(0x1401, 2, 1, 255), w(0x1601, 0, 1, 0),
                  w(0x1601, 1, 4, 0x6040_0010), w(0x1601, 0, 1, 1), w(0x1401, 1, 4, 0x300 + n)]
        pairs += [w(0x1400 + k, 1, 4, 0x8000_0000 + base + n) for k, base in ((2, 0x400), (3, 0x500))]
    pairs += [w(0x1800, 1, 4, 0x8000_0180 + n), w(0x1800, 2, 1, 1), w(0x1A00, 0, 1, 0),
              w(0x1A00, 1, 4, 0x6064_0020), w(0x1A00, 2, 4, 0x606C_0020), w(0x1A00, 0, 1, 2), w(0x1800, 1, 4, 0x180 + n)]
    pairs += [w(0x1801, 1, 4, 0x8000_0280 + n), w(0x1801, 2, 1, 255), w(0x1801, 3, 2, 0), r(0x1801, 3, 2, 0),
              w(0x1801, 5, 2, 50), r(0x1801, 5, 2, 50), w(0x1A01, 0, 1, 0),
              w(0x1A01, 1, 4, 0x6041_0010), w(0x1A01, 0, 1, 1), w(0x1801, 1, 4, 0x280 + n)]
    pairs += [w(0x1802, 1, 4, 0x8000_0380 + n), w(0x1803, 1, 4, 0x8000_0480 + n)]
    pairs += [w(0x1017, 0, 2, 100), r(0x1017, 0, 2, 100)]
    pairs += [w(0x1016, 1, 4, 127 << 16 | consumer_ms), r(0x1016, 1, 4, 127 << 16 | consumer_ms), w(0x6007, 0, 2, 3), r(0x6007, 0, 2, 3)]
    pairs += [r(0x6041, 0, 2, sw) for sw in (0x0240, 0x0231, 0x0233, 0x0237)]
    return pairs


def is_subsequence(needles, haystack):
    it = iter(haystack)
    return all(any(x == y for y in it) for x in needles)


def sdo_channel(sniffed, node_id):
    return [(cob, data) for cob, data in frames(sniffed) if cob in (0x600 + node_id, 0x580 + node_id)]


def rpdo(n, torque, controlword, combined, controlword_changed=True):
    """The frames of one RPDO update: RPDO1 torque + controlword, or RPDO1 torque and, when the
    controlword changed, RPDO2."""
    if combined:
        return [(0x200 + n, struct.pack("<hH", torque, controlword))]
    return [(0x200 + n, struct.pack("<h", torque))] + (
        [(0x300 + n, struct.pack("<H", controlword))] if controlword_changed else [])


@pytest.mark.parametrize("combined", [False, True], ids=["torque-rpdo1", "combined-rpdo1"])
def test_bring_up_and_shutdown_frames_are_byte_exact(combined):
    with Rig() as rig:
        group = DriveGroup(rig.host_bus, settings=drive_settings(controlword_in_rpdo1=combined))
        group.open()
        group.bring_up()
        group.enable_operation()
        assert [rig.robot.state(n) for n in (1, 2, 3, 4)] == ["OPERATION ENABLED"] * 4
        n_enable = len(rig.sniffed())
        report = group.shutdown()
        group.close()
        sniffed = rig.sniffed()
    for n in (1, 2, 3, 4):
        sdo = sdo_channel(sniffed[:n_enable], n)
        want = [frame for req, resp in expected_sdo(n, combined) for frame in ((0x600 + n, req), (0x580 + n, resp))]
        assert sdo == want, f"node {n}"
        # NMT pre-operational first, start after the configuration, statusword confirmations in between
        cycle = [(0x000, bytes([0x80, n])), (0x600 + n, r(0x6041, 0, 2, 0)[0]), (0x000, bytes([0x01, n]))]
        for controlword, statusword in ((0x06, 0x0231), (0x07, 0x0233), (0x0F, 0x0237)):
            cycle += rpdo(n, 0, controlword, combined)
            cycle += [(0x280 + n, struct.pack("<H", statusword)), (0x580 + n, r(0x6041, 0, 2, statusword)[1])]
        # shutdown: zero torque, quick stop, disable; confirmed READY TO SWITCH ON; NMT pre-operational
        cycle += rpdo(n, 0, 0x0F, combined, controlword_changed=False)
        cycle += rpdo(n, 0, 0x02, combined) + rpdo(n, 0, 0x06, combined)
        cycle += [(0x580 + n, r(0x6041, 0, 2, 0x0231)[1]), (0x000, bytes([0x80, n]))]
        assert is_subsequence(cycle, frames(sniffed)), f"node {n}"
    assert report.all_power_off and {x.path for x in report.nodes} == {"pdo"}


def test_drive_that_never_confirms_names_node_step_and_statusword():
    with Rig() as rig:
        rig.robot.ignore_controlword(3)
        group = DriveGroup(rig.host_bus, settings=FAST)
        group.open()
        with pytest.raises(DriveStateError) as err:
            group.bring_up()
        report = group.shutdown()
        group.close()
        states = [rig.robot.state(n) for n in (1, 2, 3, 4)]
    message = str(err.value)
    assert message.startswith("node 3: ready to switch on (controlword 0x06): expected statusword & 0x6F == 0x21")
    assert "within 2 s, last statusword 0x0240 (SWITCH ON DISABLED)" in message
    assert err.value.node_id == 3 and err.value.last_statusword == 0x0240
    assert set(states) <= POWER_OFF and report.all_power_off


def test_failed_enable_leaves_every_drive_disabled():
    with Rig() as rig:
        rig.robot.ignore_controlword(2, controlwords={0x0F})
        group = DriveGroup(rig.host_bus, settings=FAST)
        group.open()
        group.bring_up()
        with pytest.raises(DriveStateError, match=r"node 2: enable operation \(controlword 0x0F\).*0x0233 \(SWITCHED ON\)"):
            group.enable_operation()
        assert rig.robot.state(1) == "OPERATION ENABLED"  # enabled before node 2 failed
        report = group.shutdown()
        group.close()
        assert all(rig.robot.state(n) in POWER_OFF for n in (1, 2, 3, 4))
        assert np.all(rig.robot.target_torque_permille() == 0)
    assert report.all_power_off


def test_sdo_abort_and_missing_response_name_node_and_object():
    with Rig() as rig:
        group = DriveGroup(rig.host_bus, settings=FAST)
        group.open()
        with pytest.raises(DriveSdoError, match=r"node 2: write modes of operation 0x6060:00 = 7 \(0x7\): SDO abort 0x06090030"):
            group.sdo_write(1, 0x6060, 0, 7, "modes of operation")
        rig.robot.drop_frames(kind="sdo_response", node_id=3)
        with pytest.raises(DriveSdoError, match=r"node 3: read statusword 0x6041:00: no valid SDO response within 1 s.*is node 3 powered"):
            group.bring_up()
        report = group.shutdown()  # never raises; says what it could not confirm
        group.close()
    assert not report.all_power_off
    assert [x.power_off for x in report.nodes] == [True, True, False, True]
    assert "node 3" in report.summary() and "no valid SDO response" in report.summary()


def test_drive_found_enabled_is_switched_off_before_configuration():
    with Rig() as rig:
        # without the host-loss reaction (0x1016 off): the drive keeps OPERATION ENABLED
        first = DriveGroup(rig.host_bus, settings=dataclasses.replace(FAST, consumer_heartbeat_ms=0))
        first.open()
        first.bring_up()
        first.enable_operation()
        first.send_torques([50, 0, 0, 0])
        first.close()  # the host "dies" without shutting down
        assert rig.robot.state(1) == "OPERATION ENABLED"
        n_before = len(rig.sniffed())
        second = DriveGroup(rig.host_bus, settings=FAST)
        second.open()
        second.bring_up()
        sdo = sdo_channel(rig.sniffed()[n_before:], 1)
        second.shutdown()
        second.close()
    want = [r(0x6041, 0, 2, 0x0237), w(0x6071, 0, 2, 0), w(0x6040, 0, 2, 0x00), r(0x6041, 0, 2, 0x0240)]
    assert sdo[:8] == [f for req, resp in want for f in ((0x601, req), (0x581, resp))]


def test_fault_is_reset_at_bring_up_unless_it_persists():
    with Rig() as rig:
        rig.robot.set_fault(2, error_code=0x2310)
        group = DriveGroup(rig.host_bus, settings=FAST)
        group.open()
        group.bring_up()
        assert rig.robot.state(2) == "SWITCHED ON"
        sniffed = frames(rig.sniffed())
        assert is_subsequence([(0x302, bytes([0x00, 0])), (0x302, bytes([0x80, 0])), (0x82, bytes(8))], sniffed)
        rig.robot.set_fault(4, error_code=0x2310, persistent=True)
        with pytest.raises(DriveFaultError, match=r"node 4: fault reset \(controlword 0x80\).*0x0208 \(FAULT\), error code 0x2310"):
            group.bring_up()
        assert group.shutdown().all_power_off
        group.close()


def test_missing_heartbeat_at_bring_up():
    with Rig() as rig:
        rig.robot.drop_frames(kind="heartbeat", node_id=4)
        group = DriveGroup(rig.host_bus, settings=drive_settings(heartbeat_ms=20))
        group.open()
        with pytest.raises(DriveError, match=r"node 4: heartbeat after 0x1017 and NMT start: no heartbeat within"):
            group.bring_up()
        assert group.shutdown().all_power_off
        group.close()


def test_split_layout_sends_the_controlword_only_on_change():
    with Rig() as rig:
        group = DriveGroup(rig.host_bus, settings=drive_settings(controlword_in_rpdo1=False))
        group.open()
        group.bring_up()
        group.enable_operation()
        for _ in range(5):
            group.send_torques([10, -10, 20, -20])
        group.shutdown()
        group.close()
        f = frames(rig.sniffed())
    rpdo1 = [data for cob, data in f if cob == 0x201]
    rpdo2 = [data for cob, data in f if cob == 0x301]
    assert all(len(d) == 2 for d in rpdo1) and struct.pack("<h", 10) in rpdo1
    assert [struct.unpack("<H", d)[0] for d in rpdo2] == [0x06, 0x07, 0x0F, 0x02, 0x06]
    assert rpdo1[-1] == bytes(2)


def test_torque_beyond_the_limit_is_never_sent():
    with Rig() as rig:
        group = DriveGroup(rig.host_bus, settings=drive_settings(max_torque_permille=500))
        group.open()
        group.bring_up()
        before = len(rig.sniffed())
        with pytest.raises(ValueError, match="exceeds the limit 500; not sent"):
            group.send_torques([0, 501, 0, 0])
        assert not [c for c, _ in frames(rig.sniffed()[before:]) if 0x200 < c < 0x280]
        group.shutdown()
        group.close()


def test_settings_validation():
    with pytest.raises(ValueError, match="torque_slope"):
        DriveSettings(torque_slope_permille_per_s=0)
    with pytest.raises(ValueError, match="statusword_transmission_type"):
        DriveSettings(statusword_transmission_type=250)
