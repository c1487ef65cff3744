"""A virtual run of the excitation (`ragnar_jax.excitation`: the spec, the safe multi-sine
reference and what the controller is sent), and prescribed motions for tests.

`simulate_log` runs the reference on a virtual robot: the impedance controller of
`ragnar_jax.controller` (with its own model, the prior) on quantised encoders, per-mille
torque commands, and an RK4 plant (with the plant's own, hidden parameters), each torque
acting `delay_s` after its sample. It returns the arrays of a HIL signal log
(`hil.loop.SignalLog`), so `ragnar identify` reads a virtual run and a real one alike; the
torque stays inside `torque_margin` of the drive limit or the run is refused. `ragnar hil
--excite` sends the drives the same commanded reference. The `with_*` helpers spoil a log
the way a real one can be spoilt (an encoder zero offset, encoder jitter).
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


def _closed_loop(plant, cparams, kp, zeta, config, ref, start, period, quantise, delay):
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

    def advance(z, zd, tau, dt):
        z1, zd1, disc = plant_step(plant, ar_p, tuple(z), tuple(zd), tau, (0.0, 0.0, 0.0, 0.0),
                                   dt)
        return soa_model.stack_rows(z1), soa_model.stack_rows(zd1), disc[0]

    def cycle(carry, r):
        z, zd, ctrl, before = carry
        theta = measure(z)
        ctrl, out = control_update(cparams, ar_c, "mass", col(kp), col(zeta), m_home, config,
                                   ctrl, theta, r[:, None], period)
        permille = out.tau / step
        permille = jnp.round(permille) if quantise else permille
        permille = jnp.clip(permille, -drive.max_torque_permille, drive.max_torque_permille)
        # the last command acts until this one takes effect, `delay` after the sample
        z1, zd1, disc = z, zd, jnp.inf
        if delay > 0:
            z1, zd1, disc = advance(z1, zd1, before * step, delay)
        if delay < period:
            z1, zd1, d2 = advance(z1, zd1, permille * step, period - delay)
            disc = jnp.minimum(disc, d2)
        ok = out.fk_ok[0] & (disc >= 0)
        return (z1, zd1, ctrl, permille), (theta[:, 0], out.tau[:, 0], permille[:, 0],
                                           ctrl.pose[:, 0], z[:, 0], ok)

    _, rows = jax.lax.scan(cycle, (z0, jnp.zeros_like(z0), ctrl0, jnp.zeros_like(z0)), ref)
    return rows


_closed_loop_jit = jax.jit(_closed_loop,
                          static_argnames=("config", "period", "quantise", "delay"))


def simulate_log(plant: RobotParams, controller_params: RobotParams, spec: ExcitationSpec,
                 quantise: bool = True, delay_s: float = 0.0) -> tuple[dict, dict]:
    """Run the excitation on a virtual robot whose true parameters are `plant`; the controller
    uses `controller_params`; each torque command takes effect `delay_s` (0..one period) after
    the sample it was computed from, as the loop's delay_s (SYNC to RPDO) of a paced run logs
    it. Returns (arrays, meta) in the layout of a HIL signal log
    (`ragnar_jax.io.save_signals` writes them); also `true_pose` (N, 4) in arrays, which a
    real log lacks. ValueError if the reference is unsafe, the run failed, or the torque
    went past the spec's margin."""
    if not 0.0 <= delay_s <= spec.period_s:
        raise ValueError(f"delay_s must lie in [0, period_s = {spec.period_s}] s, got {delay_s}")
    ref, ref_cmd = commanded_reference(controller_params, spec)
    kp = np.asarray(spec.kp, dtype=np.float64)
    config = ControllerConfig(fk_iterations=3, cutoff_hz=spec.velocity_cutoff_hz)
    theta, tau, permille, est, true_pose, ok = (np.asarray(a) for a in _closed_loop_jit(
        plant, controller_params, jnp.asarray(kp), jnp.full(4, spec.zeta), config,
        jnp.asarray(ref_cmd), jnp.asarray(ref[0]), spec.period_s,
        quantise, float(delay_s)))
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
        "tpdo_wait_s": np.zeros(n), "compute_s": np.zeros(n), "delay_s": np.full(n, delay_s),
        "counts": counts, "velocity_raw": np.zeros((n, 4), np.int64),
        "theta": counts / per_rad, "tau_cmd_nm": tau,
        "torque_permille": permille.astype(np.int64) if quantise else permille,
        "statusword": np.full((n, 4), 0x27, np.int64), "tpdo_fresh": np.ones((n, 4), bool),
        "pose": est, "true_pose": true_pose,
    }
    # paced: the plant runs in the log's time, so delay_s is when each torque acted
    meta = {"period_s": spec.period_s, "node_ids": np.array([1, 2, 3, 4]), "dry_run": False,
            "paced": True, "trip": "", "error": "",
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


def prescribed_log(plant: RobotParams, poses, period_s: float, quantise: bool = True,
                   arm_mass_offsets=None) -> tuple[dict, dict]:
    """A signal log of a prescribed motion: poses (N, 4) on a grid of period_s, driven by
    the torques the plant's inverse dynamics asks for (computed torque, perfect tracking;
    each command the mean of the torques at the start and the end of the cycle it is held
    over), encoders and torques quantised as the drives would. arm_mass_offsets (8,) kg:
    added to the proximal (0-3) and distal (4-7) mass of each arm, a plant the model (one
    mass of each) cannot represent. No controller and no integration: for tests whose point
    is a motion no closed loop makes exactly (an arm held still)."""
    from ragnar_jax.identification import arm_torques, per_arm_mass_torques_jit

    poses = np.asarray(poses, dtype=np.float64)
    pose_dot = np.gradient(poses, period_s, axis=0, edge_order=2)
    pose_ddot = np.gradient(pose_dot, period_s, axis=0, edge_order=2)
    motion = (jnp.asarray(poses), jnp.asarray(pose_dot), jnp.asarray(pose_ddot))
    at_sample = np.asarray(arm_torques(plant, *motion))
    if arm_mass_offsets is not None:
        at_sample = at_sample + np.asarray(per_arm_mass_torques_jit(plant, *motion)) @ np.asarray(
            arm_mass_offsets, dtype=np.float64)
    tau = np.concatenate([0.5 * (at_sample[:-1] + at_sample[1:]), at_sample[-1:]])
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
              "tpdo_fresh": np.ones((n, 4), bool), "pose": poses, "true_pose": poses,
              "delay_s": np.zeros(n)}
    meta = {"period_s": period_s, "dry_run": False, "trip": "", "paced": True,
            "torque_limit_permille": float(drive.max_torque_permille),
            "counts_per_rev": float(drive.counts_per_rev), "belt_ratio": float(drive.belt_ratio),
            "rated_torque_nm": float(drive.rated_torque),
            "zero_offset_counts": np.zeros(4, np.int64), "source": "prescribed motion"}
    return arrays, meta


def _recount(arrays: dict, meta: dict, counts) -> dict:
    """`arrays` with new encoder counts (N, 4) and the angles they read as."""
    per_rad = meta["counts_per_rev"] * meta["belt_ratio"] / (2 * np.pi)
    offset = np.asarray(meta.get("zero_offset_counts", np.zeros(4)), dtype=np.float64)
    counts = np.asarray(counts, dtype=np.int64)
    return {**arrays, "counts": counts, "theta": (counts - offset) / per_rad}


def with_encoder_offset(arrays: dict, meta: dict, arm: int, counts: int) -> dict:
    """The log's arrays with arm `arm`'s (0..3) encoder reading `counts` more than it did
    (a zero offset that the log's meta does not know): counts and angles agree, and are
    wrong."""
    new = np.array(arrays["counts"], dtype=np.int64)
    new[:, arm] += int(counts)
    return _recount(arrays, meta, new)


def with_encoder_jitter(arrays: dict, meta: dict, fraction: float, seed: int = 0,
                        counts: int = 1) -> dict:
    """The log's arrays with `counts` of encoder jitter (either sign) on a random `fraction`
    of the samples of every arm, seeded: measurement noise beyond the quantisation."""
    rng = np.random.default_rng(seed)
    shape = np.shape(arrays["counts"])
    hit = rng.random(shape) < fraction
    sign = rng.choice([-1, 1], size=shape)
    return _recount(arrays, meta, np.asarray(arrays["counts"]) + counts * hit * sign)
