"""Singularity-free regions and singularity-aware paths (issue 15, item 2).

With this plate geometry det(J_a) changes sign on one surface that cuts the workspace box in two
(docs/model.md#validity; x ~ 0.01 m at z = -0.32, ~0.04 at z = -0.45, ~0.08 at z = -0.52): a
parallel (type II) singularity that no path from one side to the other avoids. A pose's *side* is
the sign of det(J_a); its *signed parallel measure* is that sign times the parallel measure of
`kinematics.singularity_measures`. A path is *clear* when every pose on it is reachable, on one
side, and keeps both measures at or above the margins, inside the workspace box. `plan_path`
returns the straight line when it is clear, else a line bent through one via point found by a
small search, else refuses.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .batching import as_batch, is_traced, per_configuration
from .kinematics import explain_unreachable, ik_full, jacobian_blocks, ik_core, singularity_core
from .types import Array, RobotParams
from .unrolled4x4 import inv4


class Margins(NamedTuple):
    """Least serial and parallel measures a path may reach (both in [0, 1])."""

    serial: float = 0.15  # the tuning spec's default margins (design.spec.TuneSpec)
    parallel: float = 0.06


# labels of `PoseRegion.label`
POSITIVE, NEGATIVE, NEAR_SINGULAR, UNREACHABLE = 1, -1, 0, 2


class PoseRegion(NamedTuple):
    reachable: Array  # (...,) bool
    serial: Array  # (...,) serial measure (0 where unreachable)
    parallel: Array  # (...,) parallel measure (0 where unreachable)
    side: Array  # (...,) int, sign of det(J_a): +1 or -1 (0 where unreachable)
    signed_parallel: Array  # (...,) side * parallel
    label: Array  # (...,) int: side where both measures clear the margins, NEAR_SINGULAR, UNREACHABLE


def region_core(params: RobotParams, pose, serial_margin, parallel_margin):
    """One pose (4,) -> (reachable, serial, parallel, side, signed parallel, label)."""
    geom = params.geometry
    ok = ik_full(geom, pose).reachable
    _, cos_t, sin_t, _, _ = ik_core(geom, pose)
    ja, _, _, _, _ = jacobian_blocks(geom, pose, cos_t, sin_t)
    _, det = inv4(ja)
    serial, parallel = singularity_core(geom, pose)
    serial, parallel = jnp.where(ok, serial, 0.0), jnp.where(ok, parallel, 0.0)
    side = jnp.where(ok, jnp.where(det >= 0, 1, -1), 0)
    clear = (serial >= serial_margin) & (parallel >= parallel_margin)
    label = jnp.where(ok, jnp.where(clear, side, NEAR_SINGULAR), UNREACHABLE)
    return ok, serial, parallel, side, side * parallel, label


@jax.jit
def _regions(params, pose, serial_margin, parallel_margin):
    return per_configuration(lambda p, z: region_core(p, z, serial_margin, parallel_margin))(params, pose)


def check_margins(margins: Margins) -> Margins:
    """Margins as floats in [0, 1), or a ValueError naming the one that is not."""
    out = []
    for name, m in zip(Margins._fields, margins):
        m = float(m)
        if not (np.isfinite(m) and 0.0 <= m < 1.0):
            raise ValueError(f"margins.{name}: expected a measure in [0, 1), got {m}")
        out.append(m)
    return Margins(*out)


def pose_regions(params: RobotParams, pose, margins: Margins = Margins()) -> PoseRegion:
    """The measures, the side of the parallel-singular surface and the region label of poses
    (..., 4): label POSITIVE / NEGATIVE inside a region, NEAR_SINGULAR under a margin."""
    m = check_margins(margins)
    return PoseRegion(*_regions(params, as_batch("pose", pose, 4), m.serial, m.parallel))


# ---------------------------------------------------------------- paths

def polyline(waypoints, samples_per_segment: int):
    """Poses along the straight segments between waypoints (n, 4): ((n - 1) k + 1, 4), k =
    samples_per_segment; the trajectory of `trajectory.through` drives exactly these lines.
    numpy in, numpy out (no compilation per path length); traced in, traced out."""
    xp = jnp if is_traced(waypoints) else np
    w = xp.asarray(waypoints)
    s = xp.linspace(0.0, 1.0, samples_per_segment + 1)[:-1, None]
    inner = w[:-1, None, :] + (w[1:] - w[:-1])[:, None, :] * s
    return xp.concatenate([inner.reshape(-1, 4), w[-1:]], axis=0)


def path_core(params: RobotParams, poses, serial_margin, parallel_margin):
    """Summary of a sampled path (n, 4), traceable: (reachable everywhere, min serial, min
    parallel, index of each minimum, crossing between neighbours, clear)."""
    ok, serial, parallel, side, _, _ = jax.vmap(
        lambda z: region_core(params, z, serial_margin, parallel_margin))(poses)
    return summarise(jnp, ok, serial, parallel, side, serial_margin, parallel_margin)


def summarise(xp, ok, serial, parallel, side, serial_margin, parallel_margin):
    """`path_core`'s summary from per-sample values, with xp = jnp (traced) or np."""
    all_ok = xp.all(ok)
    crosses = xp.any(side[1:] * side[:-1] < 0)
    clear = (all_ok & ~crosses & (xp.min(serial) >= serial_margin)
             & (xp.min(parallel) >= parallel_margin))
    return (all_ok, xp.min(serial), xp.min(parallel), xp.argmin(serial), xp.argmin(parallel),
            crosses, clear)


CHUNK = 2048  # poses per compiled call of a path check: one compilation for every path length


def chunked_regions(params: RobotParams, poses: np.ndarray, margins: Margins):
    """`pose_regions` of (n, 4) poses in fixed chunks (the last padded with its last pose), as
    numpy arrays: a path of any length reuses one compiled function."""
    n = len(poses)
    pad = (-n) % CHUNK
    full = np.concatenate([poses, np.repeat(poses[-1:], pad, axis=0)])
    parts = [_regions(params, full[k:k + CHUNK], margins.serial, margins.parallel)
             for k in range(0, len(full), CHUNK)]
    return PoseRegion(*(np.concatenate([np.asarray(p[i]) for p in parts])[:n] for i in range(6)))


class PathCheck(NamedTuple):
    clear: bool  # reachable, one side, both measures at or above the margins everywhere
    reachable: bool
    crosses: bool  # det(J_a) changes sign between two neighbouring samples
    min_serial: float
    min_parallel: float
    worst_serial_pose: np.ndarray  # (4,) where the serial measure is least
    worst_parallel_pose: np.ndarray  # (4,)
    samples: int
    reason: str | None  # why it is not clear, one sentence; None when clear


PATH_SPACING = 5e-4  # m (and rad / 0.1 m): the dense sampling of a path check


def segment_samples(waypoints: np.ndarray, spacing: float = PATH_SPACING) -> int:
    """Samples per segment so that neighbouring poses are at most `spacing` apart (phi counted
    as 0.1 m per rad, the tool offset's arc)."""
    d = np.abs(np.diff(waypoints, axis=0))
    longest = np.max(np.maximum(np.max(d[:, :3], axis=1), 0.1 * d[:, 3]))
    return max(int(np.ceil(longest / spacing)), 1)


def check_path(params: RobotParams, waypoints, margins: Margins = Margins(),
               spacing: float = PATH_SPACING) -> PathCheck:
    """Sample the straight segments through waypoints (n, 4) every `spacing` and report the
    least measures, where they occur, whether det(J_a) changes sign, and whether it is clear."""
    w = np.asarray(as_batch("waypoints", waypoints, 4), dtype=np.float64)
    if w.ndim != 2 or w.shape[0] < 2:
        raise ValueError(f"waypoints: expected shape (n, 4) with n >= 2, got {w.shape}")
    m = check_margins(margins)
    outside = outside_box(params, w)
    poses = polyline(w, segment_samples(w, spacing))
    r = chunked_regions(params, poses, m)
    ok, mins, minp, ks, kp, crosses, clear = summarise(np, r.reachable, r.serial, r.parallel,
                                                       r.side, m.serial, m.parallel)
    reason = None
    if outside is not None:
        clear, reason = False, outside
    elif not ok:
        reason = "the path leaves the reachable workspace"
    elif crosses:
        reason = (f"the path crosses the parallel-singular surface (det J_a changes sign; least "
                  f"parallel measure {float(minp):.3f} at {np.round(poses[kp], 4).tolist()})")
    elif minp < m.parallel:
        reason = (f"the parallel measure falls to {float(minp):.3f} < margin {m.parallel} at "
                  f"{np.round(poses[kp], 4).tolist()}")
    elif mins < m.serial:
        reason = (f"the serial measure falls to {float(mins):.3f} < margin {m.serial} at "
                  f"{np.round(poses[ks], 4).tolist()}")
    return PathCheck(bool(clear), bool(ok), bool(crosses), float(mins), float(minp),
                     poses[ks], poses[kp], len(poses), reason)


def outside_box(params: RobotParams, waypoints: np.ndarray) -> str | None:
    """Which waypoint (n, 4) lies outside the workspace box, or None. The box is convex, so a
    polyline whose waypoints are inside stays inside (where `simulate` watches for divergence)."""
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    out = np.flatnonzero(np.any((waypoints < lo) | (waypoints > hi), axis=1))
    if len(out) == 0:
        return None
    return (f"waypoint {int(out[0])} {np.round(waypoints[out[0]], 4).tolist()} lies outside the "
            f"workspace box [{lo.tolist()}, {hi.tolist()}]")


def endpoint_problem(params: RobotParams, name: str, pose, margins: Margins) -> str | None:
    """Why a path cannot start or end at `pose` (unreachable or under a margin), or None."""
    msg = explain_unreachable(params, pose)
    if msg is not None:
        return f"{name}: {msg}"
    msg = outside_box(params, np.asarray(pose)[None])
    if msg is not None:
        return f"{name}: " + msg.replace("waypoint 0 ", "")
    r = pose_regions(params, pose, margins)
    if float(r.parallel) < margins.parallel or float(r.serial) < margins.serial:
        return (f"{name} {np.asarray(pose).tolist()} is itself too close to a singularity: serial "
                f"measure {float(r.serial):.3f} (margin {margins.serial}), parallel "
                f"{float(r.parallel):.3f} (margin {margins.parallel})")
    return None


def via_candidates(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """One-via-point candidates: points at 1/4, 1/2, 3/4 of the line, moved on a grid in x
    (+-0.12 m), y (+-0.06 m), z (+-0.08 m) and phi (+-0.2 rad): (945, 4)."""
    base = start + (goal - start) * np.array([0.25, 0.5, 0.75])[:, None]
    grid = np.stack(np.meshgrid(np.linspace(-0.12, 0.12, 9), [-0.06, 0.0, 0.06],
                                np.linspace(-0.08, 0.08, 5), [-0.2, 0.0, 0.2], indexing="ij"),
                    -1).reshape(-1, 4)
    grid = grid[np.any(grid != 0, axis=1)]
    return (base[:, None, :] + grid[None]).reshape(-1, 4)


SEARCH_SAMPLES = 48  # per segment for the coarse search; the result is checked densely


@jax.jit
def _search(params, start, goal, vias, serial_margin, parallel_margin):
    def one(via):
        poses = polyline(jnp.stack([start, via, goal]), SEARCH_SAMPLES)
        ok, mins, minp, _, _, crosses, _ = path_core(params, poses, serial_margin, parallel_margin)
        # the worse of the two measures against its margin (> 0: clear)
        slack = jnp.minimum(mins - serial_margin, minp - parallel_margin)
        return jnp.where(ok & ~crosses, slack, -jnp.inf)
    return jax.vmap(one)(vias)


def path_length(waypoints: np.ndarray) -> float:
    """Length of a polyline in m, phi counted as 0.1 m per rad (as in `segment_samples`)."""
    d = np.diff(waypoints, axis=0)
    return float(np.sum(np.sqrt(np.sum(d[:, :3] ** 2, axis=1) + (0.1 * d[:, 3]) ** 2)))


def plan_path(params: RobotParams, start, goal, margins: Margins = Margins(),
              spacing: float = PATH_SPACING) -> np.ndarray:
    """Waypoints (n, 4) from start to goal that keep both measures at or above the margins:
    the straight line [start, goal] if it is clear, else the shortest clear line through one
    via point of `via_candidates`. Every returned path has passed `check_path` at `spacing`.

    Raises ValueError, naming the reason, when an endpoint is unreachable or too close to a
    singularity, when start and goal lie on opposite sides of the parallel-singular surface (no
    path avoids it), or when no candidate path is clear.
    """
    start = np.asarray(as_batch("start", start, 4), dtype=np.float64).reshape(4)
    goal = np.asarray(as_batch("goal", goal, 4), dtype=np.float64).reshape(4)
    m = check_margins(margins)
    for name, pose in (("start", start), ("goal", goal)):
        problem = endpoint_problem(params, name, pose, m)
        if problem is not None:
            raise ValueError(problem)
    # one pose at a time: the shape `endpoint_problem` compiled
    sides = [float(pose_regions(params, p, m).signed_parallel) for p in (start, goal)]
    if np.sign(sides[0]) != np.sign(sides[1]):
        raise ValueError(
            f"start {start.tolist()} and goal {goal.tolist()} lie on opposite sides of the "
            f"parallel-singular surface (det J_a signs {'+' if sides[0] > 0 else '-'}/"
            f"{'+' if sides[1] > 0 else '-'}, signed parallel measures {sides[0]:+.3f}/"
            f"{sides[1]:+.3f}): no path avoids it; keep a task inside one region")
    straight = np.stack([start, goal])
    first = check_path(params, straight, m, spacing)
    if first.clear:
        return straight
    vias = via_candidates(start, goal)
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    slack = np.asarray(_search(params, start, goal, vias, m.serial, m.parallel))
    # the path stays in the box (masked, not filtered: one compiled search for every call)
    slack = np.where(np.all((vias >= lo) & (vias <= hi), axis=1), slack, -np.inf)
    lengths = np.array([path_length(np.stack([start, v, goal])) for v in vias])
    order = [k for k in np.argsort(lengths) if slack[k] > 0]
    for k in order[:20]:  # the shortest coarse-clear candidates, each checked densely
        path = np.stack([start, vias[k], goal])
        if check_path(params, path, m, spacing).clear:
            return path
    best = float(np.max(slack)) if np.any(np.isfinite(slack)) else -np.inf
    raise ValueError(
        f"no clear path from {start.tolist()} to {goal.tolist()}: the straight line fails "
        f"({first.reason}) and none of {len(vias)} paths bent through one via point keeps the "
        f"margins (serial {m.serial}, parallel {m.parallel}; best shortfall {-best:.3f}); "
        f"lower the margins or move the endpoints")


class RegionMap(NamedTuple):
    """An x-z slice of the workspace box at fixed y and phi, for drawing the regions."""

    x: np.ndarray  # (nx,) m
    z: np.ndarray  # (nz,) m
    signed_parallel: np.ndarray  # (nz, nx), 0 where unreachable
    label: np.ndarray  # (nz, nx) POSITIVE, NEGATIVE, NEAR_SINGULAR or UNREACHABLE


def region_map(params: RobotParams, y: float = 0.0, phi: float = 0.0,
               margins: Margins = Margins(), shape: tuple[int, int] = (51, 61)) -> RegionMap:
    """Labels and signed parallel measure on an (nz, nx) grid over the box's x and z at (y, phi):
    the two regions, the near-singular band between them (under the margins) and the unreachable
    corners."""
    if not (np.isfinite(y) and np.isfinite(phi)):
        raise ValueError(f"region_map: y and phi must be finite, got y={y}, phi={phi}")
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    xs, zs = np.linspace(lo[0], hi[0], shape[1]), np.linspace(lo[2], hi[2], shape[0])
    gx, gz = np.meshgrid(xs, zs)
    poses = np.stack([gx, np.full_like(gx, y), gz, np.full_like(gx, phi)], -1).reshape(-1, 4)
    r = chunked_regions(params, poses, check_margins(margins))
    return RegionMap(xs, zs, r.signed_parallel.reshape(gx.shape), r.label.reshape(gx.shape))
