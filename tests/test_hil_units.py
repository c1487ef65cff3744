"""hil.units: raw drive values <-> arm SI units."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.units import (
    INT32_MAX,
    INT32_MIN,
    DriveUnits,
    arm_rad_s_to_velocity_raw,
    arm_rad_to_counts,
    arm_torque_to_permille,
    counts_to_arm_rad,
    int32_diff,
    int32_wrap,
    permille_to_arm_torque,
    velocity_raw_to_arm_rad_s,
)

UNITS = DriveUnits(zero_offset_counts=(120, -7, 0, 40000))
angles = st.lists(st.floats(-20.0, 20.0, allow_nan=False), min_size=4, max_size=4).map(np.array)
counts = st.lists(st.integers(-(10**8), 10**8), min_size=4, max_size=4).map(lambda c: np.array(c, np.int64))
int32s = st.integers(INT32_MIN, INT32_MAX)


def test_scale_factors_match_model_section_6():
    units = DriveUnits()
    # one motor revolution is 4000 counts and 14/60 of an arm revolution
    assert arm_rad_to_counts(np.full(4, 2 * math.pi * 14 / 60), units).tolist() == [4000] * 4
    # one count over a 2 ms period is about 0.18 rad/s at the arm
    assert counts_to_arm_rad(np.ones(4, np.int64), units)[0] / 2e-3 == pytest.approx(0.1833, abs=1e-4)
    # one per mille step: 3.5 mN·m at the motor, 15 mN·m at the arm
    assert permille_to_arm_torque(np.ones(4), units)[0] == pytest.approx(3.5e-3 * 60 / 14)
    assert permille_to_arm_torque(np.ones(4), units)[0] == pytest.approx(0.015, abs=1e-4)


def test_zero_offset_is_per_arm():
    assert counts_to_arm_rad(np.array(UNITS.zero_offset_counts), UNITS).tolist() == [0.0] * 4
    assert arm_rad_to_counts(np.zeros(4), UNITS).tolist() == list(UNITS.zero_offset_counts)


@given(angles)
def test_angle_round_trip_within_half_a_count(theta):
    back = counts_to_arm_rad(arm_rad_to_counts(theta, UNITS), UNITS)
    assert np.all(np.abs(back - theta) <= 0.5 / UNITS.counts_per_arm_rad() + 1e-12)


@given(counts)
def test_counts_round_trip_exact(c):
    assert np.array_equal(arm_rad_to_counts(counts_to_arm_rad(c, UNITS), UNITS), c)


@given(st.lists(st.floats(-100.0, 100.0, allow_nan=False), min_size=4, max_size=4).map(np.array),
       st.integers(0, 1000))
def test_torque_never_beyond_limit_and_nearest(tau, limit):
    permille = arm_torque_to_permille(tau, limit, UNITS)
    assert permille.dtype == np.int64
    assert np.all(np.abs(permille) <= limit)
    exact = tau / UNITS.arm_nm_per_permille()
    inside = np.abs(exact) <= limit
    assert np.all(np.abs(permille[inside] - exact[inside]) <= 0.5 + 1e-9)
    assert np.all(permille[~inside] == np.sign(exact[~inside]) * limit)


@given(st.lists(st.integers(-1000, 1000), min_size=4, max_size=4).map(np.array))
def test_torque_round_trip_exact_on_the_grid(permille):
    tau = permille_to_arm_torque(permille, UNITS)
    assert np.array_equal(arm_torque_to_permille(tau, 1000, UNITS), permille)


def test_rounding_is_half_to_even_like_jnp_round():
    step = UNITS.arm_nm_per_permille()
    assert arm_torque_to_permille(np.array([0.5, 1.5, -0.5, -2.5]) * step, 1000, UNITS).tolist() == [0, 2, 0, -2]


def test_non_finite_values_never_become_raw_values():
    with pytest.raises(ValueError, match="non-finite arm torque"):
        arm_torque_to_permille(np.array([0.0, np.nan, 0.0, 0.0]), 1000, UNITS)
    with pytest.raises(ValueError, match="non-finite arm angle"):
        arm_rad_to_counts(np.array([0.0, np.inf, 0.0, 0.0]), UNITS)
    with pytest.raises(ValueError, match="INT32"):
        arm_rad_to_counts(np.full(4, 1e6), UNITS)
    with pytest.raises(ValueError, match="torque limit"):
        arm_torque_to_permille(np.zeros(4), 40000, UNITS)
    with pytest.raises(ValueError, match="zero_offset_counts"):
        counts_to_arm_rad(np.zeros(3, np.int64), UNITS)


@given(int32s, st.integers(-(2**31), 2**31 - 1))
def test_int32_diff_recovers_any_step_across_the_wrap(start, delta):
    new = int32_wrap(start + delta)  # what the drive reports after moving by delta
    assert INT32_MIN <= new <= INT32_MAX
    assert int32_diff(new, start) == delta


def test_int32_diff_at_the_boundary():
    assert int32_diff(np.int64(INT32_MIN), np.int64(INT32_MAX)) == 1
    assert int32_diff(np.int64(INT32_MAX), np.int64(INT32_MIN)) == -1
    assert int32_wrap(2**31) == INT32_MIN


@settings(max_examples=50)
@given(st.lists(st.floats(-50.0, 50.0, allow_nan=False), min_size=4, max_size=4).map(np.array))
def test_velocity_round_trip_within_one_unit(theta_dot):
    raw = arm_rad_s_to_velocity_raw(theta_dot, UNITS)
    one_unit = velocity_raw_to_arm_rad_s(np.ones(1), UNITS)[0]
    assert np.all(np.abs(velocity_raw_to_arm_rad_s(raw, UNITS) - theta_dot) <= 0.5 * one_unit + 1e-12)
