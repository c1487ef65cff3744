"""A virtual run of the excitation (`ragnar_jax.excitation`: the spec, the safe multi-sine
reference and what the controller is sent), and prescribed motions for tests.

`simulate_log` runs the reference on a virtual robot: the impedance controller of
`ragnar_jax.controller` (with its own model, the prior) on quantised encoders, per-mille
torque commands, and an RK4 plant (with the plant's own, hidden parameters). It returns the
arrays of a HIL signal log (`hil.loop.SignalLog`), so `ragnar identify` reads a virtual run
and a real one alike; the torque stays inside `torque_margin` of the drive limit or the run
is refused. `ragnar hil --excite` sends the drives the same commanded reference.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ragnar_jax import sampled, soa_model
from ragnar_jax.controller import ControllerConfig, control_update, home_masses, init_state
from ragnar_jax.excitation import ExcitationSpec, commanded_reference, reference
from ragnar_jax.integrate import plant_step
from ragnar_jax.kinematics import inverse_kinematics, singularity_measures
from ragnar_jax.types import RobotParams


def _closed_loop(plant, cparams, kp, zeta, config, ref, start, period, quantise):
    ar_p, ar_c = soa_model.arms(plant), soa_model.arms(cparams)
    drive = plant.drive
    step = sampled.arm_nm_per_permille(drive.rated_torque, drive.belt_ratio)
    m_home = home_masses(cparams)[:, None]
    col = lambda v: jnp.asarray(v)[:, None]  # noqa: E731

    def measure(z):
        theta = soa_model.joint_angles(soa_model.kinematics(plant, ar_p, z))
        return sampled.encoder_theta(drive, theta, quantise)

    z0 = col(start)
    theta0 = measure(z0)
    # the controller starts from the FK of the measured angles, as `ragnar hil` does
    pose0, _ = soa_model.fk_newton(cparams, ar_c, jnp.cos(theta0), jnp.sin(theta0), tuple(z0),
                                   config.fk_iterations + 5)
    ctrl0 = init_state(cparams, jnp.stack(pose0), theta0)

    def cycle(carry, r):
        z, zd, ctrl = carry
        theta = measure(z)
        ctrl, out = control_update(cparams, ar_c, "mass", col(kp), col(zeta), m_home, config,
                                   ctrl, theta, r[:, None], period)
        permille = out.tau / step
        permille = jnp.round(permille) if quantise else permille
        permille = jnp.clip(permille, -drive.max_torque_permille, drive.max_torque_permille)
        z1, zd1, disc = plant_step(plant, ar_p, tuple(z), tuple(zd), permille * step,
                                   (0.0, 0.0, 0.0, 0.0), period)
        z1, zd1 = soa_model.stack_rows(z1), soa_model.stack_rows(zd1)
        ok = out.fk_ok[0] & (disc[0] >= 0)
        return (z1, zd1, ctrl), (theta[:, 0], out.tau[:, 0], permille[:, 0], ctrl.pose[:, 0],
                                 z[:, 0], ok)

    _, rows = jax.lax.scan(cycle, (z0, jnp.zeros_like(z0), ctrl0), ref)
    return rows


_closed_loop_jit = jax.jit(_closed_loop, static_argnames=("config", "period", "quantise"))


def simulate_log(plant: RobotParams, controller_params: RobotParams, spec: ExcitationSpec,
                 quantise: bool = True) -> tuple[dict, dict]:
    """Run the excitation on a virtual robot whose true parameters are `plant`; the controller
    uses `controller_params`. Returns (arrays, meta) in the layout of a HIL signal log
    (`ragnar_jax.io.save_signals` writes them); also `true_pose` (N, 4) in arrays, which a
    real log lacks. ValueError if the reference is unsafe, the run failed, or the torque
    went past the spec's margin."""
    ref, ref_cmd = commanded_reference(controller_params, spec)
    kp = np.asarray(spec.kp, dtype=np.float64)
    config = ControllerConfig(fk_iterations=3, cutoff_hz=spec.velocity_cutoff_hz)
    theta, tau, permille, est, true_pose, ok = (np.asarray(a) for a in _closed_loop_jit(
        plant, controller_params, jnp.asarray(kp), jnp.full(4, spec.zeta), config,
        jnp.asarray(ref_cmd), jnp.asarray(ref[0]), spec.period_s,
        quantise))
    if not ok.all():
        k = int(np.argmin(ok))
        raise ValueError(f"virtual excitation failed at t = {k * spec.period_s:.3f} s "
                         f"(FK lost or singular)")
    limit = float(plant.drive.max_torque_permille)
    peak = float(np.max(np.abs(permille)))
    if peak > spec.torque_margin * limit:
        raise ValueError(f"excitation needs {peak:.0f} per mille, more than "
                         f"{spec.torque_margin:.0%} of the {limit:.0f} per mille limit")
    drive = plant.drive
    per_rad = float(sampled.counts_per_arm_rad(drive.counts_per_rev, drive.belt_ratio))
    counts = np.rint(theta * per_rad).astype(np.int64)
    n = theta.shape[0]
    t = spec.times()
    arrays = {
        "t_s": t, "t_sync_s": t, "cycle_period_s": np.full(n, spec.period_s),
        "tpdo_wait_s": np.zeros(n), "compute_s": np.zeros(n),
        "counts": counts, "velocity_raw": np.zeros((n, 4), np.int64),
        "theta": counts / per_rad, "tau_cmd_nm": tau,
        "torque_permille": permille.astype(np.int64) if quantise else permille,
        "statusword": np.full((n, 4), 0x27, np.int64), "tpdo_fresh": np.ones((n, 4), bool),
        "pose": est, "true_pose": true_pose,
    }
    meta = {"period_s": spec.period_s, "node_ids": np.array([1, 2, 3, 4]), "dry_run": False,
            "paced": False, "trip": "", "error": "",
            "torque_limit_permille": limit, "counts_per_rev": float(drive.counts_per_rev),
            "belt_ratio": float(drive.belt_ratio), "rated_torque_nm": float(drive.rated_torque),
            "zero_offset_counts": np.zeros(4, np.int64), "source": "virtual excitation"}
    return arrays, meta


def hold_arm_poses(params: RobotParams, spec: ExcitationSpec, arm: int) -> np.ndarray:
    """The spec's reference (N, 4) with z re-solved at every sample so that arm `arm` (0..3)
    keeps its starting angle: x, y and phi move, that arm never does."""
    ref = reference(spec, spec.times())
    theta0 = np.asarray(inverse_kinematics(params, ref[0]).theta)[arm]

    def angle(pose):
        return inverse_kinematics(params, pose).theta[..., arm]

    def newton(pose, _):
        f = angle(pose) - theta0
        df = jax.vmap(jax.grad(lambda p: angle(p)))(pose)[:, 2]
        return pose.at[:, 2].add(-f / df), None

    poses, _ = jax.lax.scan(newton, jnp.asarray(ref), None, length=8)
    poses = np.asarray(poses)
    ik = inverse_kinematics(params, poses)
    serial, parallel = (np.asarray(m) for m in singularity_measures(params, poses))
    if (not bool(np.all(np.asarray(ik.reachable)))
            or np.max(np.abs(np.asarray(ik.theta)[:, arm] - theta0)) > 1e-9
            or serial.min() < spec.serial_margin or parallel.min() < spec.parallel_margin):
        raise ValueError(f"no safe motion of this spec keeps arm {arm + 1} still")
    return poses


def prescribed_log(plant: RobotParams, poses, period_s: float, quantise: bool = True
                   ) -> tuple[dict, dict]:
    """A signal log of a prescribed motion: poses (N, 4) on a grid of period_s, driven by
    exactly the torques the plant's inverse dynamics asks for (computed torque, perfect
    tracking), encoders and torques quantised as the drives would. No controller and no
    integration: for tests whose point is a motion no closed loop makes exactly (an arm
    held still)."""
    from ragnar_jax.identification import arm_torques

    poses = np.asarray(poses, dtype=np.float64)
    pose_dot = np.gradient(poses, period_s, axis=0, edge_order=2)
    pose_ddot = np.gradient(pose_dot, period_s, axis=0, edge_order=2)
    tau = np.asarray(arm_torques(plant, jnp.asarray(poses), jnp.asarray(pose_dot),
                                 jnp.asarray(pose_ddot)))
    drive = plant.drive
    step = float(sampled.arm_nm_per_permille(drive.rated_torque, drive.belt_ratio))
    permille = np.clip(np.rint(tau / step) if quantise else tau / step,
                       -float(drive.max_torque_permille), float(drive.max_torque_permille))
    theta = np.asarray(inverse_kinematics(plant, poses).theta)
    per_rad = float(sampled.counts_per_arm_rad(drive.counts_per_rev, drive.belt_ratio))
    counts = np.rint(theta * per_rad).astype(np.int64)
    n = poses.shape[0]
    t = np.arange(n) * period_s
    arrays = {"t_s": t, "counts": counts, "theta": counts / per_rad, "tau_cmd_nm": tau,
              "torque_permille": permille.astype(np.int64) if quantise else permille,
              "tpdo_fresh": np.ones((n, 4), bool), "pose": poses, "true_pose": poses}
    meta = {"period_s": period_s, "dry_run": False, "trip": "",
            "counts_per_rev": float(drive.counts_per_rev), "belt_ratio": float(drive.belt_ratio),
            "rated_torque_nm": float(drive.rated_torque),
            "zero_offset_counts": np.zeros(4, np.int64), "source": "prescribed motion"}
    return arrays, meta
