"""Drive units: the only place raw PD4-C values are turned into SI and back.

Raw values are what travels in CANopen objects:
- 0x6064 position actual, INT32 encoder counts on the motor shaft;
- 0x606C velocity actual, INT32 in ``velocity_unit_rpm`` motor rpm per unit;
- 0x6071 target torque, INT16 per mille of the rated motor torque.

SI values are on the arm, after the belt: motor angle = arm angle * K, arm torque = motor torque * K.
Rounding is round-half-to-even (``np.rint``), the same as ``jnp.round``, so an offline simulation
that quantises with jax gives the same integers.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ragnar_jax.sampled import arm_nm_per_permille, counts_per_arm_rad

INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class DriveUnits(NamedTuple):
    """Scale factors between raw drive values and arm SI units (one set for all four arms)."""

    counts_per_rev: int = 4000
    belt_ratio: float = 60 / 14
    rated_torque_nm: float = 3.5
    zero_offset_counts: tuple[int, int, int, int] = (0, 0, 0, 0)
    # One unit of 0x606C in motor rpm (Nanotec default velocity unit: 1 rpm).
    velocity_unit_rpm: float = 1.0

    def counts_per_arm_rad(self) -> float:
        return counts_per_arm_rad(self.counts_per_rev, self.belt_ratio)

    def arm_nm_per_permille(self) -> float:
        return arm_nm_per_permille(self.rated_torque_nm, self.belt_ratio)


def _offsets(units: DriveUnits, n: int) -> np.ndarray:
    offsets = np.asarray(units.zero_offset_counts, dtype=np.int64)
    if offsets.shape != (n,):
        raise ValueError(f"zero_offset_counts has shape {offsets.shape}, the data has {n} arms")
    return offsets


def counts_to_arm_rad(counts: np.ndarray, units: DriveUnits = DriveUnits()) -> np.ndarray:
    """Position actual (4,) INT32 counts -> arm angles (4,) rad."""
    counts = np.asarray(counts, dtype=np.int64)
    return (counts - _offsets(units, counts.shape[-1])) / units.counts_per_arm_rad()


def arm_rad_to_counts(theta_rad: np.ndarray, units: DriveUnits = DriveUnits()) -> np.ndarray:
    """Arm angles (4,) rad -> position counts (4,) int64, rounded to the nearest count.

    Raises ValueError on a non-finite angle or one outside the INT32 range.
    """
    theta_rad = np.asarray(theta_rad, dtype=np.float64)
    if not np.all(np.isfinite(theta_rad)):
        raise ValueError(f"non-finite arm angle {theta_rad}")
    counts = np.rint(theta_rad * units.counts_per_arm_rad()).astype(np.int64)
    counts = counts + _offsets(units, theta_rad.shape[-1])
    if np.any(counts < INT32_MIN) or np.any(counts > INT32_MAX):
        raise ValueError(f"arm angle {theta_rad} rad is outside the INT32 count range")
    return counts


def velocity_raw_to_arm_rad_s(velocity_raw: np.ndarray, units: DriveUnits = DriveUnits()) -> np.ndarray:
    """Velocity actual (4,) raw units -> arm angular velocity (4,) rad/s."""
    motor_rpm = np.asarray(velocity_raw, dtype=np.float64) * units.velocity_unit_rpm
    return motor_rpm * (2.0 * math.pi / 60.0) / units.belt_ratio


def arm_rad_s_to_velocity_raw(theta_dot: np.ndarray, units: DriveUnits = DriveUnits()) -> np.ndarray:
    """Arm angular velocity (4,) rad/s -> velocity actual (4,) int64 raw units, rounded."""
    motor_rpm = np.asarray(theta_dot, dtype=np.float64) * units.belt_ratio * 60.0 / (2.0 * math.pi)
    raw = np.rint(motor_rpm / units.velocity_unit_rpm)
    return np.clip(np.nan_to_num(raw), INT32_MIN, INT32_MAX).astype(np.int64)


def arm_torque_to_permille(
    tau_arm_nm: np.ndarray, limit_permille: int, units: DriveUnits = DriveUnits()
) -> np.ndarray:
    """Arm torques (4,) N·m -> target torque (4,) int64 per mille, rounded, saturated at +-limit.

    The result never exceeds ``limit_permille`` in magnitude (itself at most INT16 max).
    Raises ValueError on a non-finite torque: it must never reach the bus.
    """
    if not 0 <= limit_permille <= INT16_MAX:
        raise ValueError(f"torque limit {limit_permille} per mille is outside 0..{INT16_MAX}")
    tau_arm_nm = np.asarray(tau_arm_nm, dtype=np.float64)
    if not np.all(np.isfinite(tau_arm_nm)):
        raise ValueError(f"non-finite arm torque {tau_arm_nm}")
    with np.errstate(over="ignore"):  # a huge torque saturates like any other
        permille = np.rint(tau_arm_nm / units.arm_nm_per_permille())
    return np.clip(permille, -limit_permille, limit_permille).astype(np.int64)


def permille_to_arm_torque(torque_permille: np.ndarray, units: DriveUnits = DriveUnits()) -> np.ndarray:
    """Target torque (4,) per mille -> arm torques (4,) N·m."""
    return np.asarray(torque_permille, dtype=np.float64) * units.arm_nm_per_permille()


def int32_wrap(value):
    """Any integer -> the INT32 it reads as on the bus (two's complement, modulo 2^32). A Python
    int gives an int (the per-cycle checks' scalar path), anything else an int64 array."""
    if not isinstance(value, int):
        value = np.asarray(value, dtype=np.int64)
    return ((value - INT32_MIN) % 2**32) + INT32_MIN


def int32_diff(counts_new, counts_old):
    """INT32 position difference ``new - old`` taken modulo 2^32, as a signed int64 (an int for
    two Python ints).

    Correct across the INT32 wrap as long as the true difference is within +-2^31.
    """
    if isinstance(counts_new, int) and isinstance(counts_old, int):
        return int32_wrap(counts_new - counts_old)
    return int32_wrap(np.asarray(counts_new, dtype=np.int64) - np.asarray(counts_old, dtype=np.int64))
