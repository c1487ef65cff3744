"""The torque-limited time-optimal bound of a path (issue 15, benchmark): toppra's
time-optimal path parametrisation of each straight segment, rest to rest, under the arm torque
limit of `ragnar_jax.params.arm_torque_limit`, with this model's inverse dynamics
(`ragnar_jax.feedforward`) as the torque constraint. Perfect tracking and unlimited jerk are
assumed, so no controller does better: it is the bound a planned cycle time is compared with.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ragnar_jax import trajectory as tr
from ragnar_jax.feedforward import feedforward
from ragnar_jax.params import arm_torque_limit, with_payload
from ragnar_jax.types import RobotParams


class Bound(NamedTuple):
    duration: float  # s, the whole path, dwells included
    segment_durations: np.ndarray  # (S,) s; a dwell keeps its own duration
    times: np.ndarray  # (n,) s, a sampled clock of the bound's trajectory
    pose: np.ndarray  # (n, 4) the reference along it
    velocity: np.ndarray  # (n, 4)
    acceleration: np.ndarray  # (n, 4)
    torque: np.ndarray  # (n, 4) N m, the feedforward along it (at the limit somewhere)


def segment_bound(params: RobotParams, start, goal, gridpoints: int = 201):
    """toppra on one straight segment from rest to rest: the jointspace-like trajectory object
    of toppra (callable at t, with derivatives) and its duration."""
    import toppra
    import toppra.algorithm as algorithm
    import toppra.constraint as constraint

    limit = float(arm_torque_limit(params))
    path = toppra.SplineInterpolator([0.0, 0.5, 1.0], np.stack([start, (start + goal) / 2, goal]))

    def inverse_dynamics(q, qd, qdd):
        return np.asarray(feedforward(params, q, qd, qdd))

    torque = constraint.JointTorqueConstraint(
        inverse_dynamics, np.tile([-limit, limit], (4, 1)), np.zeros(4),
        discretization_scheme=constraint.DiscretizationType.Interpolation)
    solver = algorithm.TOPPRA([torque], path, gridpoints=np.linspace(0.0, 1.0, gridpoints),
                              parametrizer="ParametrizeConstAccel")
    traj = solver.compute_trajectory(0.0, 0.0)
    if traj is None:
        raise ValueError(f"toppra found no feasible parametrisation from {np.asarray(start).tolist()} "
                         f"to {np.asarray(goal).tolist()} under the torque limit {limit:.2f} N m "
                         f"(cannot even hold the pose?)")
    return traj, float(traj.duration)


def torque_limited_bound(params: RobotParams, motion: tr.Motion, payload: float = 0.0,
                         rate_hz: float = 1000.0, gridpoints: int = 201) -> Bound:
    """The time-optimal bound of a Motion's path (its waypoints; segments rest to rest, its
    dwells kept), sampled at rate_hz."""
    motion = tr.check_motion(motion)
    plant = with_payload(params, payload)
    w = motion.waypoints
    own = np.asarray(tr.segment_durations(motion.t_jerk, motion.t_acc, motion.t_cruise))
    durations, pieces = [], []
    for k in range(len(w) - 1):
        if np.all(w[k] == w[k + 1]):
            durations.append(float(own[k]))
            pieces.append(None)
        else:
            traj, d = segment_bound(plant, w[k], w[k + 1], gridpoints)
            durations.append(d)
            pieces.append(traj)
    durations = np.array(durations)
    starts = np.concatenate([[0.0], np.cumsum(durations)])
    times = np.arange(int(np.floor(starts[-1] * rate_hz)) + 1) / rate_hz
    idx = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(durations) - 1)
    out = np.zeros((3, len(times), 4))
    for k, traj in enumerate(pieces):
        sel = idx == k
        if traj is None:
            out[0, sel] = w[k]
            continue
        local = np.clip(times[sel] - starts[k], 0.0, durations[k])
        out[:, sel] = [traj(local), traj(local, 1), traj(local, 2)]
    # point by point, the shape toppra's constraint compiled: the bound's length adds no compile
    torque = np.stack([np.asarray(feedforward(plant, *row)) for row in zip(*out)])
    return Bound(float(starts[-1]), durations, times, out[0], out[1], out[2], torque)
