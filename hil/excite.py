"""An identification excitation on the drives: the commanded reference of
``ragnar_jax.excitation`` streamed to the impedance controller, one sample per cycle.

``excitation_controller`` wraps ``hil.model.make_controller`` with the spec's stiff gains (the
``mass`` damping law, its velocity low-pass): ``init_state`` refuses to start unless the robot
stands at the spec's centre (where the reference starts), and ``control_step`` sets cycle k's
reference to the commanded sample k (the last one, the centre, after the end).
"""

from __future__ import annotations

import numpy as np

import ragnar_jax as rj
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.excitation import ExcitationSpec, commanded_reference
from ragnar_jax.io import GainsFile, params_digest
from ragnar_jax.types import RobotParams

from hil.model import EstimateLost, make_controller

START_TOLERANCE = (0.005, 0.005, 0.005, 0.02)  # m, m, m, rad: how far from a streamed reference's start a run may start
# The excitation's gains are not designed over bus delays; the runner holds it to the range
# `ragnar tune` verifies by default.
EXCITATION_DELAYS_S = (0.0, 0.02)


def require_start(pose, start, what: str, where: str, tolerance=START_TOLERANCE) -> None:
    """EstimateLost unless the estimate ``pose`` (4,) is within ``tolerance`` (4,) m, m, m, rad
    of ``start`` (4,), where a streamed reference begins: ``what`` says what starts there,
    ``where`` names it."""
    start = np.asarray(start, dtype=np.float64)
    if np.any(np.abs(np.asarray(pose) - start) > np.asarray(tolerance)):
        raise EstimateLost(f"{what} {start.tolist()}, the robot is at {np.round(pose, 4).tolist()} (allowed "
                           f"{[float(t) for t in tolerance]} m/rad); move it to {where} first")


def excitation_gains(spec: ExcitationSpec) -> Gains:
    """The spec's gains: kp, one zeta on every axis, the `mass` damping law."""
    return Gains(np.asarray(spec.kp, dtype=np.float64), np.full(4, float(spec.zeta)), "mass")


def excitation_config(spec: ExcitationSpec, fk_iterations: int = 3) -> ControllerConfig:
    """The controller the excitation runs: the estimate structure, the spec's velocity low-pass."""
    return ControllerConfig(fk_iterations=fk_iterations, cutoff_hz=spec.velocity_cutoff_hz)


def excitation_gains_file(params: RobotParams, spec: ExcitationSpec, command: str) -> GainsFile:
    """What the runner checks an excitation against, as a gains file would state it: its gains
    and controller, the robot's workspace box, the spec's singularity margins and
    EXCITATION_DELAYS_S."""
    return GainsFile(
        gains=excitation_gains(spec), control_period_s=spec.period_s, delays_s=EXCITATION_DELAYS_S,
        workspace_lower=tuple(np.asarray(params.workspace.lower, float).tolist()),
        workspace_upper=tuple(np.asarray(params.workspace.upper, float).tolist()),
        params_sha256=params_digest(params), tool_version=rj.__version__, created="", command=command,
        controller=excitation_config(spec), serial_margin=float(spec.serial_margin),
        parallel_margin=float(spec.parallel_margin))


def excitation_controller(params: RobotParams, spec: ExcitationSpec, fk_iterations: int = 3):
    """``(init_state, control_step, reference (N, 4))`` for ``hil.loop.Runner``; ValueError if the
    reference is unsafe for `params` (outside the box, unreachable, near a singularity)."""
    _, commanded = commanded_reference(params, spec)
    config = excitation_config(spec, fk_iterations)
    centre = np.asarray(spec.centre, dtype=np.float64)
    init_inner, step_inner = make_controller(params, excitation_gains(spec), spec.period_s,
                                             reference=centre, config=config)
    rows = [np.asarray(r, dtype=np.float64).reshape(4, 1) for r in commanded]

    def init_state(theta0):
        state = init_inner(theta0)
        require_start(state.pose, centre, "the excitation starts at its centre", "the centre")
        return state

    def control_step(state, theta, t_s):
        k = min(int(round(t_s / spec.period_s)), len(rows) - 1)
        return step_inner(state._replace(reference=rows[k]), theta, t_s)

    return init_state, control_step, commanded
