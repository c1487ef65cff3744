"""ragnar_jax: a differentiable model of the Ragnar 3T1R parallel manipulator.

Modules, each importing only modules before it in this list: `types` (data: parameter
pytrees, AXES), `params` (defaults, checks), `batching` (input checks, batch layouts),
`unrolled4x4` (unrolled 4x4 algebra), `soa_model` (the structure-of-arrays model: IK, Jacobians,
M h g, FK Newton), `kinematics` (IK, FK, Jacobians for any batch shape), `dynamics`,
`integrate` (RK4), `sampled` (encoders, torque commands, delay lines), `controller`,
`simulate` (the closed loop), `sweep` (chunked, sharded), `excitation` (the identification
reference); beside them `metrics`, `workspace`, `identification`, `trajectory` (jerk-limited
moves), `feedforward`, `regions` (singularity-free regions and paths), `contact`, `plan` (a
task's Motion, phases and impedance schedule, sampled per control cycle),
`io` (the only module that touches files) and `runtime` (JAX settings for entry points).
Nothing here imports `design` or `hil`.

The model is meant for float64: call `jax.config.update("jax_enable_x64", True)` in your
entry point (the `ragnar` command and the tests do). Importing this package changes no
global JAX setting.
"""

from .types import Drive, Friction, Geometry, Inertia, RobotParams, Workspace
from .params import (HOME_POSE, arm_torque_limit, default_params, validate_params, with_payload,
                     with_report_friction)
from .kinematics import (ColdStart, FKResult, IKResult, check_reachable, cold_start, constraint_residual,
                         explain_unreachable, forward_kinematics, forward_kinematics_cold,
                         inverse_kinematics, link_points, passive_angles, singularity_measures,
                         task_jacobian)

__version__ = "0.1.0"
