"""Sampled-data pieces (docs/model.md#sampling-delays-and-quantisation): encoders, torque commands, delay lines.

Arrays are in the structure-of-arrays layout: one row per joint, (4, B).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .types import Array, Drive


def counts_per_arm_rad(counts_per_rev, belt_ratio):
    """Encoder counts per radian of arm angle: counts_per_rev * K / (2 pi).

    Plain numbers or arrays: the simulation and `hil`'s drive units share this conversion.
    """
    return counts_per_rev * belt_ratio / (2.0 * math.pi)


@jax.custom_jvp
def round_straight_through(x):
    """jnp.round(x) in value; its tangent is the input's (a straight-through estimator), so
    forward-mode gradients pass through quantisation that jnp.round would stop (tangent 0)."""
    return jnp.round(x)


@round_straight_through.defjvp
def _round_straight_through_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return jnp.round(x), t


def quantiser(straight_through: bool):
    """The rounding of the quantised chain: exact (`jnp.round`, tangent 0), or with the
    straight-through tangent for training (same values)."""
    return round_straight_through if straight_through else jnp.round


def where_rounded(quantise, rounded, exact):
    """`rounded` where the chain rounds, else `exact`: quantise a Python bool, or a (B,)
    boolean array (one flag per batch column of (..., B) signals, as `Scenario.quantised`)."""
    if isinstance(quantise, bool):
        return rounded if quantise else exact
    return jnp.where(quantise, rounded, exact)


def encoder_theta(drive: Drive, theta, quantise, straight_through: bool = False):
    """What the encoders report, as arm angles (rad): rounded to whole counts where
    `quantise` (a bool or per column, see `where_rounded`; with the straight-through tangent
    if `straight_through`, see `quantiser`)."""
    if quantise is False:
        return theta
    scale = counts_per_arm_rad(drive.counts_per_rev, drive.belt_ratio)
    return where_rounded(quantise, quantiser(straight_through)(theta * scale) / scale, theta)


def arm_nm_per_permille(rated_torque_nm, belt_ratio):
    """Arm torque (N m) of one per-mille step of the drive's torque command: rated * K / 1000."""
    return rated_torque_nm * belt_ratio / 1000.0


def torque_command(drive: Drive, tau, quantise, straight_through: bool = False):
    """Arm torque the drive delivers for a request tau (N m): saturated at 0x6072, and
    rounded to whole per-mille steps of rated torque (0x6071 is INT16) where `quantise` (a
    bool or per column, see `where_rounded`).

    Saturation is on the per-mille value, as in the drive; returns arm torques (N m).
    straight_through: the rounding's tangent is 1 (see `quantiser`).
    """
    step = arm_nm_per_permille(drive.rated_torque, drive.belt_ratio)
    permille = tau / step
    if quantise is not False:
        permille = where_rounded(quantise, quantiser(straight_through)(permille), permille)
    limit = drive.max_torque_permille
    return jnp.clip(permille, -limit, limit) * step


# The torque slope (0x6087) the runner writes at bring-up, per mille of rated torque per second:
# full rated torque in 10 ms. `hil.drive` takes its default from here.
TORQUE_SLOPE_PERMILLE_PER_S = 100_000


def slope_step(drive: Drive, slope_permille_per_s, period: float):
    """The largest change (arm N m) of the applied torque over one control period at a slope
    of `slope_permille_per_s` (0x6087)."""
    return slope_permille_per_s * period * arm_nm_per_permille(drive.rated_torque, drive.belt_ratio)


def slew(applied, command, max_step):
    """The torque a drive applies over the next period: the command (arm N m, after
    `torque_command`), reached from `applied` by at most `max_step` (`slope_step`), as the
    drives (and hil's virtual drives) move toward a new target once per SYNC."""
    return applied + jnp.clip(command - applied, -max_step, max_step)


class DelayLine(NamedTuple):
    """Ring buffer of the last N samples of a (4, B) signal, one sample per plant step."""

    buffer: Array  # (N, 4, B)
    head: Array  # () int32, slot of the newest sample


def delay_line(length: int, value) -> DelayLine:
    """A line of `length` slots filled with `value` (4, B): the past is held constant."""
    return DelayLine(jnp.broadcast_to(value, (length,) + value.shape), jnp.zeros((), jnp.int32))


def delay_push(line: DelayLine, value) -> DelayLine:
    head = (line.head + 1) % line.buffer.shape[0]
    return DelayLine(line.buffer.at[head].set(value), head)


def delay_read(line: DelayLine, steps) -> Array:
    """The signal `steps` (B,) plant steps ago, linearly interpolated between samples.

    A whole number of steps returns a stored sample exactly; fractional delays interpolate,
    so the result is differentiable in `steps`. steps is clipped to [0, N - 2].
    """
    n = line.buffer.shape[0]
    steps = jnp.clip(steps, 0.0, n - 2.0)
    whole = jnp.floor(steps)
    frac = steps - whole
    i0 = (line.head - whole.astype(jnp.int32)) % n
    i1 = (i0 - 1) % n
    take = lambda idx: jnp.take_along_axis(  # noqa: E731
        line.buffer, jnp.broadcast_to(idx, (1,) + line.buffer.shape[1:]), axis=0)[0]
    newer, older = take(i0), take(i1)
    return newer + frac * (older - newer)
