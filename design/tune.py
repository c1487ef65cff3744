"""Gradient-based gain design: uniform overshoot over the workspace and the bus delays.

The decision variables (kp on the free axes, zeta) are mapped from unconstrained numbers so
the gains stay valid: kp = exp(log kp_min + (log kp_max - log kp_min) sigmoid(u)) and
zeta = zeta_min + (zeta_max - zeta_min) sigmoid(v). The objective over the training
scenarios (poses x delays x one step per axis) is

    soft-max_s |OS_s - OS*| + mean_s |OS_s - OS*| + penalties - w_k mean(log kp)

with a soft maximum at `temperature`, and penalties for divergence, torque at the drive
limit and not settling within the horizon (final error outside the 2 % band).

Gradients: forward mode. There are at most eight parameters, so a batch of jvps (one per
parameter) costs a fixed multiple of one simulation and its memory does not grow with the
horizon, where reverse mode would store every step (or need checkpointing and a second
pass). The optimiser is optax: Adam with gradient clipping inside `apply_if_finite`, or
L-BFGS directions (`scale_by_lbfgs`) at a fixed step.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.stats import qmc

import ragnar_jax as rj
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.integrate import has_friction
from ragnar_jax.simulate import Scenario, closed_loop
from ragnar_jax.sweep import batch_sharding, sweep
from ragnar_jax.workspace import reachable_poses

from .journals import REPORT_SIGNS
from .spec import TuneSpec


class ScenarioSet(NamedTuple):
    scenarios: Scenario  # batched
    axis: np.ndarray  # (S,) stepped axis
    step: np.ndarray  # (S,) signed step size on that axis (N or N m)
    pose_index: np.ndarray  # (S,)
    delay: np.ndarray  # (S,) s
    poses: np.ndarray  # (P, 4)


class TuneResult(NamedTuple):
    gains: Gains
    history: list  # per step: {"loss", "worst", "mean", "kp", "zeta"}
    train_metrics: dict
    heldout_metrics: dict
    spec: TuneSpec
    heldout: ScenarioSet


def sample_poses(params, spec: TuneSpec, n: int, seed: int) -> np.ndarray:
    """n reachable poses of the box with the spec's singularity margins, from a scrambled
    Sobol or Latin hypercube sample (deterministic in `seed`)."""
    lo = np.asarray(spec.box_lower if spec.box_lower is not None else params.workspace.lower)
    hi = np.asarray(spec.box_upper if spec.box_upper is not None else params.workspace.upper)
    if spec.sampler == "sobol":
        sampler = qmc.Sobol(d=4, scramble=True, seed=seed)
    else:
        sampler = qmc.LatinHypercube(d=4, seed=seed)
    got = np.zeros((0, 4))
    for _ in range(8):
        m = max(64, 8 * n)
        cand = qmc.scale(sampler.random(2 ** math.ceil(math.log2(m)) if spec.sampler == "sobol"
                                        else m), lo, hi)
        keep = reachable_poses(params, cand, serial_margin=spec.serial_margin,
                               parallel_margin=spec.parallel_margin).poses
        got = np.concatenate([got, keep])
        if len(got) >= n:
            return got[:n]
    raise ValueError(f"only {len(got)} poses of the box {lo.tolist()}..{hi.tolist()} are reachable "
                     f"with serial margin {spec.serial_margin} and parallel margin "
                     f"{spec.parallel_margin}; widen the box or lower the margins")


def _divisor_near(n: int, x: float) -> int:
    """The divisor of n closest to x (at least 1)."""
    return min((d for d in range(1, n + 1) if n % d == 0), key=lambda d: abs(d - x))


def scenario_set(spec: TuneSpec, poses, delays, record: bool = False) -> ScenarioSet:
    """Every pose x delay x stepped axis, one step at t = 0, reference held at the pose.
    record=True keeps about 100 samples of every run (for plots); otherwise one."""
    rows = [(p, d, a) for p in range(len(poses)) for d in delays for a in spec.axes]
    pidx = np.array([r[0] for r in rows])
    delay = np.array([r[1] for r in rows], dtype=float)
    axis = np.array([r[2] for r in rows])
    step = np.asarray(REPORT_SIGNS)[axis] * np.asarray(spec.wrench, float)[axis]  # +x -y -z +phi
    wrench = np.zeros((len(rows), 4))
    wrench[np.arange(len(rows)), axis] = step
    start = np.asarray(poses, float)[pidx]
    z = np.zeros(len(rows))
    periods = int(round(spec.horizon_s / spec.control_period_s))
    scn = Scenario(start, start, wrench, z, delay, z, z, dt=spec.dt,
                   control_period=spec.control_period_s,
                   duration=periods * spec.control_period_s, quantise=False,
                   max_delay=float(max(delays)), record_every=periods).check()
    if record:  # about 100 samples per run, for plots (the metrics need none)
        scn = scn.replace(record_every=_divisor_near(periods, periods / 100)).check()
    return ScenarioSet(scn, axis, step, pidx, delay, np.asarray(poses, float))


# ---------------------------------------------------------------- parametrisation

class Transform(NamedTuple):
    free: np.ndarray  # (4,) bool
    log_lo: np.ndarray
    log_hi: np.ndarray
    kp_fixed: np.ndarray
    zeta_lo: float
    zeta_hi: float
    n_zeta: int  # 4, or 1 for the modal law
    law: str

    def gains(self, u) -> Gains:
        nf = int(self.free.sum())
        kp = jnp.asarray(self.kp_fixed)
        if nf:
            sig = jax.nn.sigmoid(u[:nf])
            idx = np.flatnonzero(self.free)
            kp = kp.at[idx].set(jnp.exp(self.log_lo[idx] + (self.log_hi[idx] - self.log_lo[idx]) * sig))
        zeta = self.zeta_lo + (self.zeta_hi - self.zeta_lo) * jax.nn.sigmoid(u[nf:])
        zeta = jnp.broadcast_to(zeta, (4,)) if self.n_zeta == 1 else zeta
        return Gains(kp, zeta, self.law)

    def inverse(self, kp, zeta) -> np.ndarray:
        logit = lambda p: np.log(p) - np.log1p(-p)  # noqa: E731
        kp = np.asarray(kp, float)
        frac = (np.log(kp) - self.log_lo) / (self.log_hi - self.log_lo)
        u_kp = logit(np.clip(frac[self.free], 1e-6, 1 - 1e-6))
        z = np.asarray(zeta, float)[: self.n_zeta]
        u_z = logit(np.clip((z - self.zeta_lo) / (self.zeta_hi - self.zeta_lo), 1e-6, 1 - 1e-6))
        return np.concatenate([u_kp, u_z])


def transform_for(spec: TuneSpec) -> Transform:
    return Transform(np.asarray(spec.kp_free, bool), np.log(np.asarray(spec.kp_min, float)),
                     np.log(np.asarray(spec.kp_max, float)), np.asarray(spec.kp_init, float),
                     spec.zeta_min, spec.zeta_max, 1 if spec.damping_law == "modal" else 4,
                     spec.damping_law)


# ---------------------------------------------------------------- metrics and objective

def scenario_metrics(params, traj, start_pose, axis, step, kp):
    """Exact step metrics per scenario from a run of scenarios starting at start_pose (S, 4),
    stepped on `axis` (S,) by `step` (S,): overshoot (fraction), final error (fraction of the
    static deflection), peak torque / limit, diverged."""
    s = jnp.arange(len(axis))
    axis = jnp.asarray(axis)
    target = jnp.asarray(step) / kp[axis]
    up = target > 0
    peak = jnp.where(up, traj.dz_max[s, axis], -traj.dz_min[s, axis])
    overshoot = peak / jnp.abs(target) - 1.0
    final = traj.final_pose[s, axis] - jnp.asarray(start_pose)[s, axis]
    final_err = jnp.abs(final - target) / jnp.abs(target)
    torque = jnp.max(traj.peak_tau, axis=-1) / rj.arm_torque_limit(params)
    return overshoot, final_err, torque, traj.diverged


def _loss(u, params, scn: Scenario, axis, step, spec: TuneSpec, config: ControllerConfig,
          friction: bool = True):
    tr = transform_for(spec)
    gains = tr.gains(u)
    traj = closed_loop(params, params, gains, scn, config, friction)
    os, final_err, torque, div = scenario_metrics(params, traj, scn.start_pose, axis, step,
                                                  gains.kp)
    target = jnp.asarray(spec.target_overshoot)[axis]
    err = jnp.sqrt((os - target) ** 2 + 1e-10)
    soft = spec.temperature * jax.nn.logsumexp(err / spec.temperature)
    value = (soft + jnp.mean(err)
             + spec.divergence_weight * jnp.mean(div)
             + spec.torque_weight * jnp.mean(jax.nn.relu(torque - 0.95))
             + spec.settle_weight * jnp.mean(jax.nn.relu(final_err - 0.02)))
    free = np.flatnonzero(tr.free)
    if len(free):
        value = value - spec.stiffness_weight * jnp.mean(jnp.log(gains.kp[free]))
    return value, (jnp.max(err), jnp.mean(err), jnp.sum(div))


@partial(jax.jit, static_argnames=("spec", "config", "friction"))
def loss_and_gradient(u, params, scn, axis, step, spec, config, friction=True):
    """Loss, its aux figures and its gradient by forward mode: one jvp per parameter."""
    def jvp(t):
        return jax.jvp(lambda v: _loss(v, params, scn, axis, step, spec, config, friction),
                       (u,), (t,))

    (val, aux), (tan, _) = jax.vmap(jvp)(jnp.eye(u.shape[0], dtype=u.dtype))
    return val[0], jax.tree_util.tree_map(lambda a: a[0], aux), tan


def make_objective(params, spec: TuneSpec, sset: ScenarioSet,
                   config: ControllerConfig = ControllerConfig()):
    """u -> (loss, (worst, mean, divergences), gradient), compiled once per spec and shape."""
    dtype = np.float32 if spec.precision == "float32" else np.float64
    scn = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), sset.scenarios)
    axis, step = np.asarray(sset.axis), np.asarray(sset.step, dtype)
    devices = jax.devices()
    if len(devices) > 1 and len(axis) % len(devices) == 0:
        # the scenarios split over every device (one per core on a CPU); the loss's sums
        # over scenarios become a cross-device reduction
        rows = batch_sharding(devices)
        put = lambda x: jax.device_put(x, rows)  # noqa: E731
    else:
        put = jnp.asarray
    scn = jax.tree_util.tree_map(put, scn)
    axis, step = put(axis), put(step)
    friction = has_friction(params)
    # u goes in as a host array: after an optimiser step it is replicated over the devices,
    # and a new input sharding would compile the objective a second time
    return lambda u: loss_and_gradient(np.asarray(u), params, scn, axis, step, spec, config,
                                     friction)


def optimizer_for(spec: TuneSpec):
    if spec.optimizer == "adam":
        # the step decays to 1/20: Adam's fixed-size steps would otherwise circle the optimum
        lr = optax.cosine_decay_schedule(spec.learning_rate, spec.steps, alpha=0.05)
        inner = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    else:
        inner = optax.chain(optax.clip_by_global_norm(1.0), optax.scale_by_lbfgs(),
                            optax.scale(-spec.learning_rate))
    return optax.apply_if_finite(inner, max_consecutive_errors=5)


# ---------------------------------------------------------------- evaluation

def metrics_on_set(params, gains: Gains, sset: ScenarioSet, spec: TuneSpec,
             config: ControllerConfig = ControllerConfig(), progress: bool = False) -> dict:
    """Exact metrics of gains on a scenario set (numpy), plus summary figures; "trajectory"
    holds the runs."""
    return metrics_on_sets(params, gains, [sset], spec, config, progress)[0]


def metrics_on_sets(params, gains: Gains, sets, spec: TuneSpec,
                  config: ControllerConfig = ControllerConfig(), progress: bool = False) -> list:
    """`metrics_on_set` on each of several scenario sets with the same static settings, in one
    sweep (one compilation)."""
    scn = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]),
                                 *[s.scenarios for s in sets])
    traj = sweep(params, gains, scn, config=config, progress=progress)
    out, start = [], 0
    for sset in sets:
        sl = slice(start, start + len(sset.axis))
        start = sl.stop
        part = traj._replace(**{k: v[sl] for k, v in traj._asdict().items() if k != "t"})
        out.append(_summary(params, gains, sset, spec, part))
    return out


def _summary(params, gains: Gains, sset: ScenarioSet, spec: TuneSpec, traj) -> dict:
    os, final_err, torque, div = (np.asarray(x) for x in
                                  scenario_metrics(params, traj, sset.scenarios.start_pose,
                                                   sset.axis, sset.step, jnp.asarray(gains.kp)))
    target = np.asarray(spec.target_overshoot)[sset.axis]
    err = np.abs(os - target)
    ok = ~div
    return {
        "overshoot": np.where(ok, os, np.nan), "abs_error": np.where(ok, err, np.nan),
        "final_error": final_err, "torque_ratio": torque, "diverged": div,
        "axis": sset.axis, "delay": sset.delay, "pose_index": sset.pose_index,
        "worst_abs_error": float(np.max(err[ok])) if ok.any() else float("inf"),
        "mean_abs_error": float(np.mean(err[ok])) if ok.any() else float("inf"),
        "spread": float(np.ptp(os[ok])) if ok.any() else float("inf"),
        "divergences": int(div.sum()),
        "peak_torque_over_limit": float(max(0.0, np.max(torque) - 1.0)),
        "settled": float(np.mean(final_err[ok] <= 0.02)) if ok.any() else 0.0,
        "trajectory": traj,
    }


def heldout_set(params, spec: TuneSpec, train_poses) -> ScenarioSet:
    """New poses (another scramble of the sampler) and the delays plus their midpoints."""
    poses = sample_poses(params, spec, spec.heldout_poses, seed=spec.seed + 7919)
    d = sorted(set(spec.delays_s))
    mids = [(a + b) / 2 for a, b in zip(d[:-1], d[1:])]
    dist = np.min(np.linalg.norm(poses[:, None, :] - np.asarray(train_poses)[None], axis=-1))
    assert dist > 0, "held-out poses must differ from the training poses"
    return scenario_set(spec, poses, sorted(d + mids), record=True)


# ---------------------------------------------------------------- the tuner

def tune(params, spec: TuneSpec = TuneSpec(), *, config: ControllerConfig = ControllerConfig(),
         progress: bool = True) -> TuneResult:
    """Find kp and zeta for uniform overshoot; verify on a held-out set with exact metrics."""
    from tqdm.auto import tqdm

    spec = spec.check()
    train_poses = sample_poses(params, spec, spec.poses, seed=spec.seed)
    train = scenario_set(spec, train_poses, list(spec.delays_s))
    tr = transform_for(spec)
    value_and_grad = make_objective(params, spec, train, config)
    u = jnp.asarray(tr.inverse(spec.kp_init, spec.initial_zeta()))
    opt = optimizer_for(spec)
    state = opt.init(u)
    history, best = [], (np.inf, u)
    stale = 0
    bar = tqdm(range(spec.steps), desc=f"tune {spec.damping_law}", disable=not progress)
    for step in bar:
        val, (worst, mean, ndiv), grad = value_and_grad(u)
        val = float(val)
        g = tr.gains(u)
        history.append({"loss": val, "worst": float(worst), "mean": float(mean),
                        "divergences": int(ndiv), "kp": np.asarray(g.kp).tolist(),
                        "zeta": np.asarray(g.zeta).tolist()})
        bar.set_postfix(loss=f"{val:.4f}", worst=f"{100 * float(worst):.2f}pp",
                        div=int(ndiv))
        if np.isfinite(val) and val < best[0] - 1e-5:
            best, stale = (val, u), 0
        else:
            stale += 1
            if stale >= spec.patience:
                break
        updates, state = opt.update(grad, state, u)
        u = optax.apply_updates(u, updates)
    bar.close()
    g = tr.gains(best[1])
    gains = Gains(np.asarray(g.kp, np.float64), np.asarray(g.zeta, np.float64), spec.damping_law)
    held = heldout_set(params, spec, train_poses)
    train_rec = scenario_set(spec, train_poses, list(spec.delays_s), record=True)
    train_metrics, heldout_metrics = metrics_on_sets(params, gains, [train_rec, held], spec, config,
                                                   progress=progress)
    return TuneResult(gains, history, train_metrics, heldout_metrics, spec, held)


def summary_row(name: str, gains: Gains, m: dict) -> dict:
    return {"gains": name, "law": gains.damping_law,
            "kp": [round(float(k), 4) for k in np.asarray(gains.kp)],
            "zeta": [round(float(z), 4) for z in np.asarray(gains.zeta)],
            "worst_pp": 100 * m["worst_abs_error"], "mean_pp": 100 * m["mean_abs_error"],
            "spread_pp": 100 * m["spread"], "divergences": m["divergences"],
            "settled": m["settled"], "torque_over": m["peak_torque_over_limit"]}


def format_table(rows) -> str:
    head = (f"{'gains':12s} {'law':10s} {'kp':>30s} {'zeta':>22s} {'worst':>8s} {'mean':>7s} "
            f"{'spread':>8s} {'div':>4s} {'settled':>8s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        kp = "(" + ", ".join(f"{k:.3g}" for k in r["kp"]) + ")"
        zeta = "(" + ", ".join(f"{z:.2f}" for z in r["zeta"]) + ")"
        lines.append(f"{r['gains']:12s} {r['law']:10s} {kp:>30s} {zeta:>22s} "
                     f"{r['worst_pp']:7.2f}pp {r['mean_pp']:6.2f}pp {r['spread_pp']:7.2f}pp "
                     f"{r['divergences']:4d} {100 * r['settled']:7.0f}%")
    return "\n".join(lines)
