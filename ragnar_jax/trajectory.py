"""Task-space reference trajectories: jerk-limited rest-to-rest moves through waypoints, and the
pick-and-place cycle built from them (issue 15, item 1).

A `Motion` is a chain of straight segments between waypoints (x, y, z, phi). Each segment is a
seven-phase (double-S) profile: the pose moves as `w_k + (w_{k+1} - w_k) s(tau)`, with one
normalised profile s: [0, T] -> [0, 1] for all four axes, so every axis starts and stops together
and the path is exactly the straight line (phase synchronisation; what the singularity check of
`regions` verifies is what is driven). The profile is set by three durations per segment:

    t_jerk (jerk +-J), t_acc (constant acceleration A = J t_jerk), t_cruise (velocity V),
    T = 4 t_jerk + 2 t_acc + t_cruise,  J = 1 / (t_jerk (t_jerk + t_acc) (2 t_jerk + t_acc + t_cruise))

(the last makes s(T) = 1). Position, velocity and acceleration are continuous, the jerk is
piecewise constant, and everything is a smooth function of the durations, so an optimiser can
choose the timing by gradient. A segment whose two waypoints coincide is a dwell of duration T.
`time_optimal` gives the shortest durations under per-axis velocity, acceleration and jerk
limits (closed form; the tests hold it to ruckig's phase-synchronised solution).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .kinematics import explain_unreachable
from .types import AXES, Array, RobotParams


class Limits(NamedTuple):
    """Per-axis bounds on |velocity|, |acceleration|, |jerk| (m, rad and s), each (4,) in AXES order."""

    velocity: Array
    acceleration: Array
    jerk: Array


def default_limits() -> Limits:
    """Conservative defaults for a first cycle: 1 m/s, 10 m/s^2, 500 m/s^3 in x, y, z and
    6 rad/s, 60 rad/s^2, 3000 rad/s^3 in phi. The torque limit, not these, is the real bound;
    the optimiser (issue 15, item 5) replaces them."""
    f = lambda v: np.asarray(v, dtype=np.float64)  # noqa: E731
    return Limits(f([1.0, 1.0, 1.0, 6.0]), f([10.0, 10.0, 10.0, 60.0]),
                  f([500.0, 500.0, 500.0, 3000.0]))


class Motion(NamedTuple):
    """Rest-to-rest segments one after another; leaves may carry leading batch axes (...)."""

    waypoints: Array  # (..., S + 1, 4) poses the segments join
    t_jerk: Array  # (..., S) s, each of the four jerk phases
    t_acc: Array  # (..., S) s, each of the two constant-acceleration phases
    t_cruise: Array  # (..., S) s, the constant-velocity phase (a dwell's whole length)


class Reference(NamedTuple):
    """z_d and its derivatives at the requested times, each (..., 4)."""

    pose: Array
    velocity: Array
    acceleration: Array
    jerk: Array


# ---------------------------------------------------------------- the normalised profile

def segment_durations(t_jerk, t_acc, t_cruise):
    """T = 4 t_jerk + 2 t_acc + t_cruise, elementwise."""
    return 4.0 * t_jerk + 2.0 * t_acc + t_cruise


def peak_jerk(t_jerk, t_acc, t_cruise):
    """J of the unit profile (1/s^3): s(T) = 1; 0 where the product of durations is 0 (a dwell)."""
    den = t_jerk * (t_jerk + t_acc) * (2.0 * t_jerk + t_acc + t_cruise)
    pos = den > 0
    return jnp.where(pos, 1.0 / jnp.where(pos, den, 1.0), 0.0)  # double where: finite gradients


def unit_profile(t_jerk, t_acc, t_cruise, tau):
    """s, s', s'', s''' of the unit double-S profile at local time tau in [0, T] (broadcast).

    Evaluated on the first half and mirrored: s(tau) = D - s(T - tau), s' even, s'' odd, s'''
    even about T/2, where D = s(T) (1 for a move, 0 for a dwell).
    """
    tj, ta, tv = t_jerk, t_acc, t_cruise
    big_j = peak_jerk(tj, ta, tv)
    acc = big_j * tj
    vel = acc * (tj + ta)
    t3 = 2.0 * tj + ta  # end of the acceleration phases
    s_acc = 0.5 * vel * t3  # distance covered while accelerating (velocity symmetric about V/2)
    total = segment_durations(tj, ta, tv)
    mirror = tau > 0.5 * total
    u = jnp.where(mirror, total - tau, tau)
    w2 = u - tj  # time into the constant-acceleration phase
    w3 = t3 - u  # time left in the jerk-down phase
    ph1, ph2, ph3 = u < tj, u < tj + ta, u < t3
    s = jnp.where(ph1, big_j * u ** 3 / 6.0,
                  jnp.where(ph2, big_j * tj ** 3 / 6.0 + 0.5 * big_j * tj ** 2 * w2 + 0.5 * acc * w2 ** 2,
                            jnp.where(ph3, s_acc - vel * w3 + big_j * w3 ** 3 / 6.0,
                                      s_acc + vel * (u - t3))))
    v = jnp.where(ph1, 0.5 * big_j * u ** 2,
                  jnp.where(ph2, 0.5 * big_j * tj ** 2 + acc * w2,
                            jnp.where(ph3, vel - 0.5 * big_j * w3 ** 2, vel)))
    a = jnp.where(ph1, big_j * u, jnp.where(ph2, acc, jnp.where(ph3, big_j * w3, 0.0)))
    j = jnp.where(ph1, big_j, jnp.where(ph2, 0.0, jnp.where(ph3, -big_j, 0.0)))
    reach = 2.0 * s_acc + vel * tv
    return (jnp.where(mirror, reach - s, s), v, jnp.where(mirror, -a, a), j)


def time_optimal_unit(v, a, j):
    """Shortest (t_jerk, t_acc, t_cruise) of a unit rest-to-rest move with |s'| <= v,
    |s''| <= a, |s'''| <= j (elementwise; inf limits allowed where another one binds)."""
    # 1: the velocity limit is reached (with or without a constant-acceleration phase)
    reaches_a = v * j >= a * a
    tj1 = jnp.where(reaches_a, a / j, jnp.sqrt(v / j))
    ta1 = jnp.where(reaches_a, v / a - a / j, 0.0)
    tv1 = 1.0 / v - (2.0 * tj1 + ta1)
    # 2: no cruise, the acceleration limit is reached: a (tj + ta)(2 tj + ta) = 1
    tj2 = a / j
    ta2 = 0.5 * (-3.0 * tj2 + jnp.sqrt(tj2 * tj2 + 4.0 / a))
    # 3: neither: 2 j tj^3 = 1
    tj3 = (0.5 / j) ** (1.0 / 3.0)
    case1, case2 = tv1 >= 0, ta2 >= 0
    tj = jnp.where(case1, tj1, jnp.where(case2, tj2, tj3))
    ta = jnp.where(case1, ta1, jnp.where(case2, ta2, 0.0))
    tv = jnp.where(case1, tv1, 0.0)
    return tj, ta, tv


def time_optimal(delta, limits: Limits):
    """Shortest phase-synchronised durations of straight rest-to-rest moves: delta (..., 4) ->
    (t_jerk, t_acc, t_cruise), each (...). Axis k scales the unit profile by delta_k, so the unit
    limits are min_k limit_k / |delta_k|. A zero move gets zero durations. Traceable."""
    delta = jnp.asarray(delta)
    size = jnp.abs(delta)
    moving = size > 0
    safe = jnp.where(moving, size, 1.0)

    def unit_limit(lim):
        return jnp.min(jnp.where(moving, jnp.asarray(lim) / safe, jnp.inf), axis=-1)

    any_move = jnp.any(moving, axis=-1)
    v, a, j = (jnp.where(any_move, unit_limit(x), 1.0) for x in limits)
    tj, ta, tv = time_optimal_unit(v, a, j)
    zero = lambda x: jnp.where(any_move, x, 0.0)  # noqa: E731
    return zero(tj), zero(ta), zero(tv)


class Peaks(NamedTuple):
    """Largest |velocity|, |acceleration|, |jerk| of every segment per axis, each (..., S, 4)."""

    velocity: Array
    acceleration: Array
    jerk: Array


def segment_peaks(motion: Motion) -> Peaks:
    """Closed-form peaks of a Motion (V = J t_jerk (t_jerk + t_acc), A = J t_jerk, J, scaled by
    each axis' displacement): the limits as smooth functions of the durations, for an
    optimiser's constraints. Traceable."""
    big_j = peak_jerk(motion.t_jerk, motion.t_acc, motion.t_cruise)[..., None]
    tj, ta = motion.t_jerk[..., None], motion.t_acc[..., None]
    w = jnp.asarray(motion.waypoints)
    size = jnp.abs(w[..., 1:, :] - w[..., :-1, :])
    return Peaks(size * big_j * tj * (tj + ta), size * big_j * tj, size * big_j)


# ---------------------------------------------------------------- evaluation

def motion_duration(motion: Motion):
    """Total duration (...) s of a Motion."""
    return jnp.sum(segment_durations(motion.t_jerk, motion.t_acc, motion.t_cruise), axis=-1)


def segment_starts(motion: Motion):
    """Start time of every segment and the end time, (..., S + 1) s."""
    dur = segment_durations(motion.t_jerk, motion.t_acc, motion.t_cruise)
    zero = jnp.zeros(dur.shape[:-1] + (1,), dur.dtype)
    return jnp.concatenate([zero, jnp.cumsum(dur, axis=-1)], axis=-1)


def evaluate_core(motion: Motion, t) -> Reference:
    """One Motion (no batch axes: waypoints (S + 1, 4)) at times t of any shape -> Reference
    with leaves t.shape + (4,). Before 0 it holds the first waypoint, after the end the last."""
    t = jnp.asarray(t)
    motion = Motion(*(jnp.asarray(x) for x in motion))  # numpy leaves cannot take traced indices
    starts = segment_starts(motion)
    n_seg = motion.t_jerk.shape[-1]
    idx = jnp.clip(jnp.searchsorted(starts, t, side="right") - 1, 0, n_seg - 1)
    tj, ta, tv = motion.t_jerk[idx], motion.t_acc[idx], motion.t_cruise[idx]
    tau = jnp.clip(t - starts[idx], 0.0, segment_durations(tj, ta, tv))
    s, sd, sdd, sddd = unit_profile(tj, ta, tv, tau)
    w0 = motion.waypoints[idx]
    delta = motion.waypoints[idx + 1] - w0
    col = lambda x: x[..., None]  # noqa: E731
    return Reference(w0 + delta * col(s), delta * col(sd), delta * col(sdd), delta * col(sddd))


def evaluate(motion: Motion, t) -> Reference:
    """Reference at times t for a Motion with leading batch axes L (waypoints L + (S + 1, 4)):
    t is (n,) shared by every motion, or L + (n,); the leaves are L + (n, 4). Traceable; with
    no batch axes this is `evaluate_core`."""
    lead = jnp.shape(motion.waypoints)[:-2]
    if not lead:
        return evaluate_core(motion, t)
    t = jnp.asarray(t)
    shared = t.ndim == 1
    flat = jax.tree_util.tree_map(
        lambda x: jnp.reshape(x, (-1,) + jnp.shape(x)[len(lead):]), motion)
    tt = t if shared else jnp.reshape(t, (-1,) + t.shape[len(lead):])
    out = jax.vmap(evaluate_core, in_axes=(0, None if shared else 0))(flat, tt)
    return jax.tree_util.tree_map(lambda x: jnp.reshape(x, lead + x.shape[1:]), out)


# ---------------------------------------------------------------- building (Python boundary)

def check_limits(limits: Limits) -> Limits:
    """Limits as float64 (4,) arrays, or a ValueError naming the field that is not > 0."""
    out = []
    for name, lim in zip(Limits._fields, limits):
        arr = np.asarray(lim, dtype=np.float64)
        if arr.shape != (4,) or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
            raise ValueError(f"limits.{name}: expected 4 finite values > 0 (axes {AXES}), got {lim!r}")
        out.append(arr)
    return Limits(*out)


def check_waypoints(waypoints, params: RobotParams | None = None) -> np.ndarray:
    """Waypoints as a float64 (n, 4) array, n >= 2, finite (and reachable when params are
    given), or a ValueError that names the waypoint."""
    try:
        w = np.asarray(waypoints, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"waypoints: expected an array of shape (n, 4), got {waypoints!r}") from None
    if w.ndim != 2 or w.shape[1] != 4 or w.shape[0] < 2:
        raise ValueError(f"waypoints: expected shape (n, 4) with n >= 2 (x, y, z, phi per row), "
                         f"got {w.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(w), axis=1))
    if len(bad):
        raise ValueError(f"waypoints: row {int(bad[0])} is not finite: {w[bad[0]].tolist()}")
    if params is not None:
        for k, pose in enumerate(w):
            msg = explain_unreachable(params, pose)
            if msg is not None:
                raise ValueError(f"waypoint {k}: {msg}")
    return w


def check_motion(motion: Motion) -> Motion:
    """A concrete Motion with float64 leaves, or a ValueError: waypoints (S + 1, 4) finite, the
    durations (S,) finite and >= 0, and t_jerk > 0 on every segment that moves."""
    w = check_waypoints(motion.waypoints)
    n_seg = w.shape[0] - 1
    leaves = []
    for name in ("t_jerk", "t_acc", "t_cruise"):
        arr = np.asarray(getattr(motion, name), dtype=np.float64)
        if arr.shape != (n_seg,):
            raise ValueError(f"{name}: expected shape ({n_seg},), one per segment, got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name}: expected finite durations >= 0 s, got {arr.tolist()}")
        leaves.append(arr)
    moves = np.any(w[1:] != w[:-1], axis=1)
    stuck = np.flatnonzero(moves & (leaves[0] <= 0))
    if len(stuck):
        raise ValueError(f"segment {int(stuck[0])} moves but its t_jerk is 0: a move needs "
                         f"t_jerk > 0 (an infinite jerk otherwise)")
    return Motion(w, *leaves)


def through(waypoints, limits: Limits | None = None, *, dwell=None,
            params: RobotParams | None = None) -> Motion:
    """A time-optimal Motion through waypoints (n, 4), stopping at each: one segment per pair.

    dwell: optional (n - 1,) s added as constant-velocity time to each segment (0 keeps the
    segment time-optimal); a repeated waypoint with a dwell is a pause. params: if given, every
    waypoint must be reachable.
    """
    w = check_waypoints(waypoints, params)
    lim = check_limits(default_limits() if limits is None else limits)
    tj, ta, tv = (np.asarray(x) for x in time_optimal(w[1:] - w[:-1], lim))
    if dwell is not None:
        d = np.asarray(dwell, dtype=np.float64)
        if d.shape != tv.shape or not np.all(np.isfinite(d)) or np.any(d < 0):
            raise ValueError(f"dwell: expected {tv.shape[0]} finite values >= 0 s, got {dwell!r}")
        tv = tv + d
    return Motion(w, tj, ta, tv)


#: The segments of a pick-and-place cycle, in order (docs/planning.md#the-pieces): `pick_and_place`.
CYCLE_SEGMENTS = ("approach", "descend_pick", "contact", "lift", "transfer", "descend_place",
                  "release", "retreat", "return")


class Cycle(NamedTuple):
    """A pick-and-place cycle: its Motion and the name of every segment."""

    motion: Motion
    names: tuple  # one str per segment: CYCLE_SEGMENTS, "transfer" repeated per via point


def pick_and_place(pick, place, *, approach_height: float = 0.025, limits: Limits | None = None,
                   dwell_pick: float = 0.1, dwell_place: float = 0.1, home=None, via=None,
                   params: RobotParams | None = None) -> Cycle:
    """The cycle home -> above pick -> pick (dwell: contact) -> above pick -> [via...] ->
    above place -> place (dwell: release) -> above place -> home, time-optimal per segment.

    pick, place: poses (4,); "above" is approach_height (m) higher in z. home defaults to the
    point above the pick, so the cycle is periodic (its approach is then empty, duration 0).
    via: optional (m, 4) intermediate transfer waypoints (from `regions.plan_path`).
    """
    pick = np.asarray(pick, dtype=np.float64)
    place = np.asarray(place, dtype=np.float64)
    for name, p in (("pick", pick), ("place", place)):
        if p.shape != (4,) or not np.all(np.isfinite(p)):
            raise ValueError(f"{name}: expected a finite pose (x, y, z, phi), got {p.tolist()}")
    if not (np.isfinite(approach_height) and approach_height >= 0):
        raise ValueError(f"approach_height: expected a finite height >= 0 m, got {approach_height}")
    for name, d in (("dwell_pick", dwell_pick), ("dwell_place", dwell_place)):
        if not (np.isfinite(d) and d >= 0):
            raise ValueError(f"{name}: expected a finite duration >= 0 s, got {d}")
    up = np.array([0.0, 0.0, approach_height, 0.0])
    above_pick, above_place = pick + up, place + up
    home = above_pick if home is None else np.asarray(home, dtype=np.float64)
    vias = np.zeros((0, 4)) if via is None else np.asarray(via, dtype=np.float64).reshape(-1, 4)
    w = np.concatenate([[home, above_pick, pick, pick, above_pick], vias,
                        [above_place, place, place, above_place, home]])
    names = (CYCLE_SEGMENTS[:4] + ("transfer",) * (len(vias) + 1) + CYCLE_SEGMENTS[5:])
    dwell = np.zeros(len(w) - 1)
    dwell[names.index("contact")] = dwell_pick
    dwell[names.index("release")] = dwell_place
    return Cycle(through(w, limits, dwell=dwell, params=params), names)


def sample_times(motion: Motion, rate_hz: float) -> np.ndarray:
    """Times 0, 1/rate, ... up to the end of one concrete Motion, (n,) s: a control clock."""
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz: expected a finite rate > 0 Hz, got {rate_hz}")
    total = float(motion_duration(check_motion(motion)))
    return np.arange(int(np.floor(total * rate_hz + 1e-9)) + 1) / rate_hz
