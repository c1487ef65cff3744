"""hil.cia402: the statusword table and the pure CiA 402 transitions."""

import pytest

from hil.cia402 import cia402_next, is_power_off, state_of, statusword_of

SOD, RTSO, SO, OE, QSA, FAULT = (
    "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT")


@pytest.mark.parametrize("state, cw, expected", [
    (SOD, 0x06, RTSO), (RTSO, 0x07, SO), (SO, 0x0F, OE),  # 2, 3, 4
    (RTSO, 0x0F, OE),  # 3 then 4 for the same level
    (OE, 0x07, SO), (SO, 0x06, RTSO), (OE, 0x06, RTSO),  # 5, 6, 8
    (RTSO, 0x00, SOD), (OE, 0x00, SOD), (SO, 0x00, SOD),  # 7, 9, 10
    (OE, 0x02, SOD),  # 11 then 12 at once (quick stop option code 2, instantaneous ramp)
    (RTSO, 0x02, SOD), (SO, 0x02, SOD),  # 7, 10
    (SOD, 0x07, SOD), (SOD, 0x0F, SOD), (SO, 0x80, SO),  # no such transition
])
def test_cia402_transitions(state, cw, expected):
    assert cia402_next(state, cw, previous_controlword=0x00, fault_active=False) == expected


def test_fault_reset_needs_a_rising_edge_and_a_cleared_fault():
    assert cia402_next(FAULT, 0x80, 0x00, fault_active=False) == SOD
    assert cia402_next(FAULT, 0x80, 0x80, fault_active=False) == FAULT
    assert cia402_next(FAULT, 0x80, 0x00, fault_active=True) == FAULT
    assert cia402_next(FAULT, 0x0F, 0x00, fault_active=False) == FAULT


def test_statuswords():
    assert [statusword_of(s) for s in (SOD, RTSO, SO, OE, QSA, FAULT)] == [0x0240, 0x0231, 0x0233, 0x0237, 0x0217, 0x0208]


def test_statusword_decoding():
    assert state_of(0x0237) == "OPERATION ENABLED" and state_of(0x0208) == "FAULT"
    assert state_of(0x0007) == "QUICK STOP ACTIVE" and state_of(0x0040) == "SWITCH ON DISABLED"
    assert is_power_off(0x0231) and is_power_off(0x0208) and not is_power_off(0x0233) and not is_power_off(0x0007)
