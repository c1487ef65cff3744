"""CiA 402 device control: the states once, as a (mask, value) table, and pure functions of them.

The host decodes statuswords with ``state_of``; the virtual drive steps its state with
``cia402_next`` and reports ``statusword_of`` (the table's value plus what a PD4-C sets besides).
"""

from __future__ import annotations

# Controlword commands.
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

MODE_PROFILE_TORQUE = 4

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"
# (state, mask, value): statusword & mask == value. ``value`` is also the state bits a drive reports.
STATES = (
    (NOT_READY, 0x4F, 0x00),
    (SWITCH_ON_DISABLED, 0x4F, 0x40),
    (READY_TO_SWITCH_ON, 0x6F, 0x21),
    (SWITCHED_ON, 0x6F, 0x23),
    (OPERATION_ENABLED, 0x6F, 0x27),
    (QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (FAULT, 0x4F, 0x08),
)
STATUSWORD_FOR = {name: (mask, value) for name, mask, value in STATES}
POWER_OFF_STATES = frozenset({NOT_READY, SWITCH_ON_DISABLED, READY_TO_SWITCH_ON, FAULT})
VOLTAGE_ENABLED_STATES = frozenset({READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE})
SW_FAULT_BIT = 0x0008
SW_VOLTAGE_ENABLED_BIT = 0x0010
SW_REMOTE_BIT = 0x0200


def state_of(statusword: int) -> str:
    """CiA 402 state name of a statusword."""
    for name, mask, value in STATES:
        if statusword & mask == value:
            return name
    return f"UNKNOWN (0x{statusword:04X})"


def is_power_off(statusword: int) -> bool:
    """True when the power stage is off: the drive cannot apply torque."""
    return state_of(statusword) in POWER_OFF_STATES


def is_fault(statusword: int) -> bool:
    return bool(statusword & SW_FAULT_BIT)


def describe_statusword(statusword: int | None) -> str:
    if statusword is None:
        return "none read"
    return f"0x{statusword:04X} ({state_of(statusword)})"


def statusword_of(state: str) -> int:
    """Statusword a PD4-C reports in ``state``: state bits, voltage enabled (bit 4), remote (bit 9)."""
    voltage = SW_VOLTAGE_ENABLED_BIT if state in VOLTAGE_ENABLED_STATES else 0
    return STATUSWORD_FOR[state][1] | voltage | SW_REMOTE_BIT


def cia402_step(state: str, controlword: int) -> str:
    """One transition of the CiA 402 device control for a controlword level (not the fault reset)."""
    if state in (FAULT, FAULT_REACTION_ACTIVE, NOT_READY) or controlword & 0x80:
        return state
    if not controlword & 0x02:  # disable voltage: 7, 9, 10, 12
        return SWITCH_ON_DISABLED if state in VOLTAGE_ENABLED_STATES else state
    if controlword & 0x06 == 0x02:  # quick stop: 7, 10, 11
        return {
            READY_TO_SWITCH_ON: SWITCH_ON_DISABLED,
            SWITCHED_ON: SWITCH_ON_DISABLED,
            OPERATION_ENABLED: QUICK_STOP_ACTIVE,
        }.get(state, state)
    if controlword & 0x07 == 0x06:  # shutdown: 2, 6, 8
        if state in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED):
            return READY_TO_SWITCH_ON
        return state
    if controlword & 0x0F == 0x07:  # switch on / disable operation: 3, 5
        if state in (READY_TO_SWITCH_ON, OPERATION_ENABLED):
            return SWITCHED_ON
        return state
    if controlword & 0x0F == 0x0F:  # switch on + enable operation: 3 then 4
        return {READY_TO_SWITCH_ON: SWITCHED_ON, SWITCHED_ON: OPERATION_ENABLED}.get(state, state)
    return state


def cia402_next(state: str, controlword: int, previous_controlword: int, fault_active: bool) -> str:
    """State after a controlword write: fault reset on the 0->1 edge of bit 7, else transitions
    for the controlword level until stable; a quick stop completes at once."""
    if state == FAULT:
        if controlword & 0x80 and not previous_controlword & 0x80 and not fault_active:
            return SWITCH_ON_DISABLED
        return state
    for _ in range(3):
        new = cia402_step(state, controlword)
        if new == QUICK_STOP_ACTIVE:
            new = SWITCH_ON_DISABLED
        if new == state:
            break
        state = new
    return state
