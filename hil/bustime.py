"""Bus-time model of one control cycle (docs/hardware.md#the-cycle-and-its-bus-time), on plain numbers.

Classic CAN, 11-bit identifiers. A data frame with n payload bytes is 47 + 8n bits, counting the
3-bit interframe space. Bit stuffing covers the 34 + 8n bits from start of frame to the end of
the CRC and adds at most floor((34 + 8n - 1) / 4) bits.

Per-cycle frame sets, at 1 Mbit/s:
- ``pdo_cycle()`` with the defaults is the runner's default mapping and the set of docs/hardware.md#the-cycle-and-its-bus-time:
  SYNC, 4 TPDO1 (position + velocity, 8 B) and 4 RPDO1 (target torque, 2 B). That is 0.743 ms
  nominal and 0.895 ms worst case. The controlword goes in RPDO2, only when it changes (enable,
  quick stop, disable), so it is not in the per-cycle budget.
- ``pdo_cycle(rpdo_bytes=4)`` is the runner's other layout, RPDO1 = target torque + controlword
  on every cycle: 0.807 / 0.975 ms.
- The statusword TPDO2 (2 B) is event-driven by default, so it is not in the per-cycle budget.
  If it were sent on every SYNC (``statusword_bytes=2``), it would add 0.252 / 0.300 ms, and
  the cycle would no longer fit 1 ms in the worst case (0.995 / 1.195 ms).
- ``sdo_cycle()`` is the report's Teensy scheme: per drive, a position read and a torque write,
  each an 8-byte request and an 8-byte response, so 16 frames. That is 1.776 / 2.160 ms.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence


class BusTime(NamedTuple):
    """Bus occupancy of one cycle."""

    frames: int
    bits_nominal: int
    bits_worst: int
    nominal_s: float
    worst_s: float


def frame_bits(payload_bytes: int, worst_case_stuffing: bool = False) -> int:
    """Bits one 11-bit data frame takes on the bus, interframe space included."""
    if not 0 <= payload_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, not {payload_bytes}")
    bits = 47 + 8 * payload_bytes
    if worst_case_stuffing:
        bits += (34 + 8 * payload_bytes - 1) // 4
    return bits


def bus_time(payloads: Sequence[int], bitrate_bps: float = 1_000_000.0) -> BusTime:
    """Bus time for a list of frame payload sizes (bytes), sent back to back."""
    if bitrate_bps <= 0:
        raise ValueError(f"bit rate must be positive, got {bitrate_bps}")
    nominal = sum(frame_bits(n) for n in payloads)
    worst = sum(frame_bits(n, worst_case_stuffing=True) for n in payloads)
    return BusTime(len(payloads), nominal, worst, nominal / bitrate_bps, worst / bitrate_bps)


def pdo_cycle_payloads(
    n_drives: int = 4, tpdo_bytes: int = 8, rpdo_bytes: int = 2, statusword_bytes: int = 0
) -> list[int]:
    """Payload sizes in one SYNC cycle: SYNC, per drive a TPDO (and a statusword TPDO if
    ``statusword_bytes`` > 0), then per drive an RPDO."""
    per_drive_tx = [tpdo_bytes] + ([statusword_bytes] if statusword_bytes else [])
    return [0] + per_drive_tx * n_drives + [rpdo_bytes] * n_drives


def pdo_cycle(
    bitrate_bps: float = 1_000_000.0,
    n_drives: int = 4,
    tpdo_bytes: int = 8,
    rpdo_bytes: int = 2,
    statusword_bytes: int = 0,
) -> BusTime:
    """Bus time of one SYNC/PDO cycle (see the module docstring for the frame sets)."""
    return bus_time(pdo_cycle_payloads(n_drives, tpdo_bytes, rpdo_bytes, statusword_bytes), bitrate_bps)


def sdo_cycle(bitrate_bps: float = 1_000_000.0, n_drives: int = 4) -> BusTime:
    """Bus time of the report's SDO loop: per drive, read position and write torque, each an
    expedited request and its response (8 bytes each)."""
    return bus_time([8] * (4 * n_drives), bitrate_bps)
