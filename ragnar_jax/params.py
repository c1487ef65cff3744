"""The built-in robot (docs/model.md) and small helpers to vary it."""

from __future__ import annotations

import numpy as np

from .types import (NON_NEGATIVE, POSITIVE, SECTIONS, SHAPES, Drive, Friction, Geometry,
                    Inertia, RobotParams, Workspace)

_DEG = np.pi / 180.0

#: Home pose [x, y, z, phi] (m, rad): where the `mass` damping law reads its masses.
HOME_POSE = np.array([0.0, 0.0, -0.45, 0.0])


def default_params() -> RobotParams:
    """The published Ragnar parameter set (docs/model.md#geometry, #dynamics, #sampling-delays-and-quantisation), as float64 numpy leaves."""
    f = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    geometry = Geometry(
        base=f([[0.280, 0.114, 0.0], [-0.280, 0.114, 0.0], [-0.280, -0.114, 0.0],
                [0.280, -0.114, 0.0]]),
        alpha=f([-15.0, 15.0, -15.0, 15.0]) * _DEG,
        beta=f([-45.0, 45.0, 45.0, -45.0]) * _DEG,
        crank=f([[0.0, 0.048, 0.024259], [0.0, 0.048, 0.024259], [0.0, -0.048, 0.024259],
                 [0.0, -0.048, 0.024259]]),
        attach=f([[0.080, 0.022, 0.024], [-0.060, 0.057, 0.024], [-0.060, -0.057, 0.024],
                  [0.080, -0.022, 0.024]]),
        proximal_length=f(0.300),
        distal_length=f(0.600),
        tool=f([0.0, 0.0, -0.100]),
        branch=f([-1.0, 1.0, -1.0, 1.0]),
    )
    inertia = Inertia(
        proximal_mass=f(0.160), proximal_inertia=f(0.0035), distal_mass=f(0.126),
        subplatform_mass=f([0.050, 0.050]), effector_mass=f(0.100), effector_inertia=f(1e-4),
        gravity=f(9.81),
    )
    friction = Friction(coulomb=np.zeros(4), viscous=np.zeros(4), rate=f(3.0))
    drive = Drive(counts_per_rev=f(4000.0), belt_ratio=f(60.0 / 14.0), rated_torque=f(3.5),
                  max_torque_permille=f(1000.0))
    workspace = Workspace(lower=f([-0.15, -0.15, -0.55, -0.3]), upper=f([0.15, 0.15, -0.30, 0.3]))
    return RobotParams(geometry, inertia, friction, drive, workspace)


def with_report_friction(params: RobotParams) -> RobotParams:
    """The report's per-joint Coulomb and viscous friction (docs/model.md#dynamics)."""
    friction = params.friction._replace(
        coulomb=np.array([0.6841, 0.8224, 0.6646, 0.6911]),
        viscous=np.array([0.0098, 0.018, 0.0188, 0.0259]))
    return params._replace(friction=friction)


def with_payload(params: RobotParams, mass) -> RobotParams:
    """The robot carrying `mass` kg more at the effector (a payload or a carried part); mass may
    be traced or batched. A concrete mass must be finite and >= 0 (ValueError)."""
    from .batching import is_traced

    if not is_traced(mass):
        m = np.asarray(mass, dtype=np.float64)
        if not (np.all(np.isfinite(m)) and np.all(m >= 0)):
            raise ValueError(f"payload: expected a finite mass >= 0 kg, got {m.tolist()}")
    inr = params.inertia
    return params._replace(inertia=inr._replace(effector_mass=inr.effector_mass + mass))


def arm_torque_limit(params: RobotParams):
    """Largest arm-side torque the drive delivers (N m): rated * max per mille / 1000 * K."""
    d = params.drive
    return d.rated_torque * d.max_torque_permille / 1000.0 * d.belt_ratio


def validate_params(params: RobotParams) -> RobotParams:
    """Check shapes, finiteness and signs of every leaf; returns float64 numpy leaves.

    Raises ValueError naming the field and what was expected.
    """
    sections = {}
    for name, cls in SECTIONS.items():
        section = getattr(params, name)
        values = {}
        for key, shape in SHAPES[name].items():
            values[key] = check_leaf(f"{name}.{key}", getattr(section, key), shape,
                                     positive=key in POSITIVE[name],
                                     non_negative=key in NON_NEGATIVE.get(name, ()))
        sections[name] = cls(**values)
    out = RobotParams(**sections)
    if np.any(out.workspace.lower >= out.workspace.upper):
        raise ValueError(f"workspace.lower must be below workspace.upper on every axis, got "
                         f"lower={out.workspace.lower.tolist()} upper={out.workspace.upper.tolist()}")
    if not np.all(np.abs(out.geometry.branch) == 1.0):
        raise ValueError(f"geometry.branch must hold -1 or +1 per arm, got "
                         f"{out.geometry.branch.tolist()}")
    return out


def check_leaf(key: str, value, shape: tuple[int, ...], *, positive: bool = False,
               non_negative: bool = False) -> np.ndarray:
    """One numeric field as a float64 array of the given shape, or a ValueError naming `key`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{key}: expected numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise ValueError(f"{key}: expected shape {shape}, got shape {arr.shape} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{key}: expected finite numbers, got {arr.tolist()}")
    if positive and not np.all(arr > 0):
        raise ValueError(f"{key}: expected values > 0, got {arr.tolist()}")
    if non_negative and not np.all(arr >= 0):
        raise ValueError(f"{key}: expected values >= 0, got {arr.tolist()}")
    return arr
