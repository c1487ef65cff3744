"""ragnar_jax: a differentiable model of the Ragnar 3T1R parallel manipulator.

The model is meant for float64: call `jax.config.update("jax_enable_x64", True)` in your
entry point (the `ragnar` command and the tests do). Importing this package changes no
global JAX setting.
"""

from .types import Drive, Friction, Geometry, Inertia, RobotParams, Workspace
from .params import HOME_POSE, arm_torque_limit, default_params, validate_params, with_report_friction
from .kinematics import (ColdStart, FKResult, IKResult, check_reachable, cold_start, constraint_residual,
                         explain_unreachable, forward_kinematics, forward_kinematics_cold,
                         inverse_kinematics, link_points, passive_angles, singularity_measures,
                         task_jacobian)

__version__ = "0.1.0"
