"""Data only: the robot's parameters as frozen pytrees (docs/model.md#geometry, #dynamics, #sampling-delays-and-quantisation).

Every leaf is a float array, so parameters can be vmapped over (load studies) and
differentiated. Shapes are given per field; units are SI unless the name says otherwise.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

Array = np.ndarray  # a jax.Array or numpy array; used only in annotations

AXES = ("x", "y", "z", "phi")  # the task coordinates, in the order of a pose (docs/model.md#frames-and-coordinates)


class Geometry(NamedTuple):
    """Kinematic parameters, docs/model.md#geometry."""

    base: Array  # (4, 3) m, base points a_i
    alpha: Array  # (4,) rad, motor-axis rotation about z
    beta: Array  # (4,) rad, motor-axis tilt about y
    crank: Array  # (4, 3) m, h_i: shaft to sub-platform, rotates with phi
    attach: Array  # (4, 3) m, r_i: sub-platform to distal attachment C_i
    proximal_length: Array  # () m, l_p
    distal_length: Array  # () m, l_d
    tool: Array  # (3,) m, end-effector offset e, rotates with phi
    branch: Array  # (4,) +-1, IK branch s_i


class Inertia(NamedTuple):
    """Mass model, docs/model.md#dynamics."""

    proximal_mass: Array  # () kg, m_p, centre at (a_i + B_i)/2
    proximal_inertia: Array  # () kg m^2, I_p about its centre, axis parallel to the motor
    distal_mass: Array  # () kg, m_d, point mass at (B_i + C_i)/2
    subplatform_mass: Array  # (2,) kg, arms (1,2) and (3,4)
    effector_mass: Array  # () kg, m_e at p + Rx(phi) e
    effector_inertia: Array  # () kg m^2, I_e about the shaft (x) axis
    gravity: Array  # () m/s^2, along -z


class Friction(NamedTuple):
    """Joint friction c sign(w)(1 - exp(-rate |w|)) + b w, docs/model.md#dynamics (zero by default)."""

    coulomb: Array  # (4,) N m
    viscous: Array  # (4,) N m s/rad
    rate: Array  # () s/rad


class Drive(NamedTuple):
    """Encoders and torque path, docs/model.md#sampling-delays-and-quantisation."""

    counts_per_rev: Array  # () encoder counts per motor revolution
    belt_ratio: Array  # () K: motor angle = arm angle * K, arm torque = motor torque * K
    rated_torque: Array  # () N m at the motor, 1000 per mille
    max_torque_permille: Array  # () per mille of rated torque (object 0x6072)


class Workspace(NamedTuple):
    """Task-space box [x, y, z, phi] (m, m, m, rad) used for sampling and divergence checks."""

    lower: Array  # (4,)
    upper: Array  # (4,)


class RobotParams(NamedTuple):
    """Everything the model needs. Build with `default_params()` or `io.load_params`."""

    geometry: Geometry
    inertia: Inertia
    friction: Friction
    drive: Drive
    workspace: Workspace


#: Shapes of every field, used to validate files and user input.
SHAPES: dict[str, dict[str, tuple[int, ...]]] = {
    "geometry": {
        "base": (4, 3), "alpha": (4,), "beta": (4,), "crank": (4, 3), "attach": (4, 3),
        "proximal_length": (), "distal_length": (), "tool": (3,), "branch": (4,),
    },
    "inertia": {
        "proximal_mass": (), "proximal_inertia": (), "distal_mass": (),
        "subplatform_mass": (2,), "effector_mass": (), "effector_inertia": (), "gravity": (),
    },
    "friction": {"coulomb": (4,), "viscous": (4,), "rate": ()},
    "drive": {"counts_per_rev": (), "belt_ratio": (), "rated_torque": (), "max_torque_permille": ()},
    "workspace": {"lower": (4,), "upper": (4,)},
}

#: Fields that must be strictly positive (lengths, masses, inertias, ratios).
POSITIVE = {
    "geometry": {"proximal_length", "distal_length"},
    "inertia": {"proximal_mass", "proximal_inertia", "distal_mass", "subplatform_mass",
                "effector_mass", "effector_inertia"},
    "friction": set(),
    "drive": {"counts_per_rev", "belt_ratio", "rated_torque", "max_torque_permille"},
    "workspace": set(),
}

#: Fields that must be non-negative.
NON_NEGATIVE = {"inertia": {"gravity"}, "friction": {"coulomb", "viscous", "rate"}}

SECTIONS = {"geometry": Geometry, "inertia": Inertia, "friction": Friction, "drive": Drive,
            "workspace": Workspace}
