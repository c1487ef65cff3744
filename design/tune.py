"""Gradient-based gain design: uniform overshoot over the workspace and the bus delays.

The decision variables (kp on the free axes, zeta) are mapped from unconstrained numbers so
the gains stay valid: kp = exp(log kp_min + (log kp_max - log kp_min) sigmoid(u)) and
zeta = zeta_min + (zeta_max - zeta_min) sigmoid(v). The objective over the training
scenarios (poses x delays x one step per axis) is

    soft-max_s |OS_s - OS*| + mean_s |OS_s - OS*| + penalties - w_k mean(log kp)

with a soft maximum at `temperature`, and penalties for divergence, torque at the drive
limit and not settling within the horizon (final error outside the 2 % band).

Gradients: forward mode, so the memory does not grow with the horizon, where reverse mode
would store every step (or need checkpointing and a second pass). Every scenario runs under
its own copy of the parameters, once per tangent, so one jvp gives each run its own
tangents: by default
(`gradient = "axis"`) two, the stepped axis's kp and zeta, which leaves out how a step on one
axis depends on the other axes' gains (the diagonal law couples them only through M_z) and
costs two tangents instead of eight; `gradient = "full"` is one tangent per parameter, exact. The optimiser is optax: Adam with gradient clipping inside `apply_if_finite`, or
L-BFGS directions (`scale_by_lbfgs`) at a fixed step.

The deployed chain: training runs the loop as the drives will (encoder counts, per-mille
torque, the spec's velocity filter and controller structure), with every scenario compensating
its nominal delay and mismatch scenarios at the nominal delay +- delay_mismatch_s. Rounding has
a zero derivative, so training rounds with a straight-through tangent (`sampled.quantiser`: the
same values, tangent 1); the held-out check rounds exactly and compensates what the runner
will: its estimate of the delay it measures (the actual delay +- the stated estimate error, and
a delay that wanders during the run, `ragnar_jax.delay`) or the file's fixed delay; the exact
delay, ideal sensors and the actual delay outside the verified range run beside it, in the same
sweep (`Scenario.quantised` says which runs round).
Training integrates the plant at `train_dt` (by default one control period, half the
sequential steps of the held-out check's dt), a surrogate as the rounding's tangent is: the
held-out figures are always those of the plant at dt.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.stats import qmc

import ragnar_jax as rj
from ragnar_jax import delay as rd
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.integrate import has_friction
from ragnar_jax.simulate import Scenario, closed_loop
from ragnar_jax.sweep import batch_sharding, precompile, sweep
from ragnar_jax.workspace import reachable_poses

from .journals import REPORT_SIGNS
from .spec import TuneSpec


class ScenarioSet(NamedTuple):
    scenarios: Scenario  # batched
    axis: np.ndarray  # (S,) stepped axis
    step: np.ndarray  # (S,) signed step size on that axis (N or N m)
    pose_index: np.ndarray  # (S,)
    delay: np.ndarray  # (S,) s, the nominal delay (compensated by the predicting structures)
    poses: np.ndarray  # (P, 4)


class TuneResult(NamedTuple):
    gains: Gains
    history: list  # per step: {"loss", "worst", "mean", "kp", "zeta"}
    train_metrics: dict
    heldout_metrics: dict  # as the runner runs the file: the deployed chain (quantised as the
    # spec says) compensating the runner's delay estimate; per held-out row its worst case
    spec: TuneSpec
    heldout: ScenarioSet  # the held-out rows (poses x delays x axes), tau_c = d
    ideal_metrics: dict  # the held-out set with ideal sensors, tau_c = d
    mismatch_metrics: dict  # the actual delay delay_mismatch_s outside the verified range
    smallest_load: np.ndarray  # (4,) N, N, N, N m; inf where no tried load holds
    baseline_metrics: dict | None = None  # the `baseline` gains on the held-out set
    exact_metrics: dict | None = None  # the deployed chain with tau_c = d: the exact delay


def step_reach(spec: TuneSpec) -> np.ndarray:
    """(A, 4) how far a step of the spec's load moves a pose on each stepped axis, in its
    direction: max_deflection, plus 10 % for the overshoot."""
    out = np.zeros((len(spec.axes), 4))
    for i, a in enumerate(spec.axes):
        out[i, a] = 1.1 * REPORT_SIGNS[a] * float(spec.max_deflection[a])
    return out


def _with_margins(params, spec: TuneSpec, poses) -> np.ndarray:
    """The poses (n, 4) reachable with the spec's margins, and so each one's stepped pose."""
    keep = np.ones(len(poses), bool)
    for shift in np.concatenate([np.zeros((1, 4)), step_reach(spec)]):
        moved = poses + shift
        ok = reachable_poses(params, moved, serial_margin=spec.serial_margin,
                             parallel_margin=spec.parallel_margin).poses
        keep &= np.isin(moved.view([("", moved.dtype)] * 4).ravel(),
                        ok.view([("", ok.dtype)] * 4).ravel())
    return poses[keep]


def sample_poses(params, spec: TuneSpec, n: int, seed: int) -> np.ndarray:
    """n poses of the box, from a scrambled Sobol or Latin hypercube sample (deterministic in
    `seed`), where the pose and the pose a step of the load reaches (`step_reach`) are
    reachable with the spec's singularity margins: near the parallel-singular band the measure
    can fall from 0.1 to 0 within one 18 mm step, so the start pose's margin is not enough."""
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
        got = np.concatenate([got, _with_margins(params, spec, np.ascontiguousarray(cand))])
        if len(got) >= n:
            return got[:n]
    raise ValueError(f"only {len(got)} poses of the box {lo.tolist()}..{hi.tolist()} are reachable "
                     f"with serial margin {spec.serial_margin} and parallel margin "
                     f"{spec.parallel_margin}, before and after a step of max_deflection "
                     f"{list(spec.max_deflection)}; widen the box or lower the margins or the "
                     f"deflection")


def _divisor_near(n: int, x: float) -> int:
    """The divisor of n closest to x (at least 1)."""
    return min((d for d in range(1, n + 1) if n % d == 0), key=lambda d: abs(d - x))


def scenario_set(spec: TuneSpec, poses, delays, record: bool = False, *,
                 quantise: bool | None = None, straight_through: bool = False, mismatch: float = 0.0,
                 load_scale: float = 1.0, horizon_s: float | None = None,
                 dt: float | None = None, compensated=None,
                 max_delay: float | None = None) -> ScenarioSet:
    """Every pose x delay x stepped axis, one step at t = 0, reference held at the pose.
    record=True keeps about 100 samples of every run (for plots); otherwise one.

    Each scenario runs the actual delay max(d + mismatch, 0) and compensates its nominal delay
    d (tau_c = d), or compensated[i] for the i-th delay; quantise (default: the spec's) with
    straight-through rounding for training; the step is the spec's load times load_scale;
    horizon_s and the plant step dt default to the spec's. The delay lines are sized for
    max_delay (default: the largest delay plus the spec's mismatch), so every set of a spec
    has the same static fields.
    """
    rows = [(p, i, a) for p in range(len(poses)) for i in range(len(delays)) for a in spec.axes]
    pidx = np.array([r[0] for r in rows])
    didx = np.array([r[1] for r in rows], dtype=int)
    delay = np.asarray(delays, dtype=float)[didx]
    axis = np.array([r[2] for r in rows])
    step = (np.asarray(REPORT_SIGNS)[axis] * np.asarray(spec.wrench, float)[axis]
            * load_scale)  # +x -y -z +phi
    wrench = np.zeros((len(rows), 4))
    wrench[np.arange(len(rows)), axis] = step
    start = np.asarray(poses, float)[pidx]
    z = np.zeros(len(rows))
    actual = np.maximum(delay + mismatch, 0.0)
    tau_c = delay if compensated is None else np.asarray(compensated, dtype=float)[didx]
    periods = int(round((spec.horizon_s if horizon_s is None else horizon_s)
                        / spec.control_period_s))
    scn = Scenario(start, start, wrench, z, actual, z, z, tau_c,
                   dt=spec.dt if dt is None else dt,
                   control_period=spec.control_period_s,
                   duration=periods * spec.control_period_s,
                   quantise=spec.quantise if quantise is None else quantise,
                   straight_through=straight_through,
                   max_delay=(float(max(delays)) + spec.delay_mismatch_s if max_delay is None
                              else float(max_delay)),
                   record_every=periods).check()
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
    """kp within (spec.kp_lower(), kp_max): the load over the largest deflection bounds it."""
    return Transform(np.asarray(spec.kp_free, bool), np.log(spec.kp_lower()),
                     np.log(np.asarray(spec.kp_max, float)), spec.initial_kp(),
                     spec.zeta_min, spec.zeta_max, 1 if spec.damping_law == "modal" else 4,
                     spec.damping_law)


# ---------------------------------------------------------------- metrics and objective

def scenario_metrics(params, traj, start_pose, axis, step, kp, xp=jnp):
    """Exact step metrics per scenario from a run of scenarios starting at start_pose (S, 4),
    stepped on `axis` (S,) by `step` (S,), under kp (4,) or one row per scenario (S, 4):
    overshoot (fraction), final error (fraction of the static deflection), peak torque /
    limit, diverged. xp: the array namespace, jnp inside a traced objective, np on a finished
    sweep's numpy results (eager jnp would compile every operation for every batch size)."""
    s = xp.arange(len(axis))
    axis = xp.asarray(axis)
    kp = xp.asarray(kp)
    target = xp.asarray(step) / (kp[axis] if kp.ndim == 1 else kp[s, axis])  # (4,) or (S, 4)
    up = target > 0
    peak = xp.where(up, traj.dz_max[s, axis], -traj.dz_min[s, axis])
    overshoot = peak / xp.abs(target) - 1.0
    final = traj.final_pose[s, axis] - xp.asarray(start_pose)[s, axis]
    final_err = xp.abs(final - target) / xp.abs(target)
    torque = xp.max(traj.peak_tau, axis=-1) / xp.asarray(rj.arm_torque_limit(params))
    return overshoot, final_err, torque, traj.diverged


def _loss_of_metrics(u, os, final_err, torque, div, axis, spec: TuneSpec):
    """The objective from the per-scenario metrics and the parameters u (the stiffness term)."""
    tr = transform_for(spec)
    dtype = os.dtype
    target = jnp.asarray(spec.target_overshoot, dtype)[axis]
    err = jnp.sqrt((os - target) ** 2 + 1e-10)
    soft = spec.temperature * jax.nn.logsumexp(err / spec.temperature)
    value = (soft + jnp.mean(err)
             + spec.divergence_weight * jnp.mean(div.astype(dtype))
             + spec.torque_weight * jnp.mean(jax.nn.relu(torque - 0.95))
             + spec.settle_weight * jnp.mean(jax.nn.relu(final_err - 0.02)))
    free = np.flatnonzero(tr.free)
    if len(free):
        value = value - spec.stiffness_weight * jnp.mean(jnp.log(tr.gains(u).kp[free]))
    return value, (jnp.max(err), jnp.mean(err), jnp.sum(div))


def _row_metrics(rows_u, params, scn: Scenario, axis, step, spec: TuneSpec,
                 config: ControllerConfig, friction: bool):
    """(overshoot, final error, torque ratio) per scenario, each run under its own parameter
    row rows_u (S, n); the divergence flags as aux."""
    tr = transform_for(spec)
    gains = jax.vmap(tr.gains)(rows_u)
    traj = closed_loop(params, params, gains, scn, config, friction)
    os, final_err, torque, div = scenario_metrics(params, traj, scn.start_pose, axis, step,
                                                  gains.kp)
    return (os, final_err, torque), div


def axis_tangents(spec: TuneSpec, axis) -> np.ndarray:
    """(2, S, n) one-hot tangents: each scenario's own axis's kp parameter (zero if that kp
    is fixed) and its zeta parameter (the one zeta of the modal law)."""
    tr = transform_for(spec)
    nf = int(tr.free.sum())
    n = nf + tr.n_zeta
    col = np.cumsum(tr.free) - 1  # parameter index of each free kp
    out = np.zeros((2, len(axis), n))
    for s, a in enumerate(np.asarray(axis)):
        if tr.free[a]:
            out[0, s, col[a]] = 1.0
        out[1, s, nf + (a if tr.n_zeta == 4 else 0)] = 1.0
    return out


@partial(jax.jit, static_argnames=("spec", "config", "friction"))
def loss_and_gradient(u, params, scn, axis, step, spec, config, friction=True):
    """Loss, its aux figures and its gradient by forward mode.

    The batch holds one copy of the scenarios per tangent, every run under its own copy of
    the parameters, so one jvp gives each run its derivative along its copy's tangent.
    gradient = "axis" (the default): two tangents, each run's own axis's kp and zeta; the
    derivatives of a run with respect to the other axes' gains (the coupling of the
    diagonal law through M_z) are left out. gradient = "full": one tangent per parameter,
    the exact gradient. (A doubled batch traces and compiles faster than a vmap of the jvp
    over the tangents, and runs as fast.)
    """
    n_rows = axis.shape[0]
    if spec.gradient == "axis":
        tangents = jnp.asarray(axis_tangents(spec, np.arange(4)), u.dtype)[:, axis]  # (k, S, n)
    else:
        eye = jnp.eye(u.shape[0], dtype=u.dtype)
        tangents = jnp.broadcast_to(eye[:, None, :], (u.shape[0], n_rows, u.shape[0]))
    k = tangents.shape[0]
    copies = lambda x: jnp.concatenate([x] * k)  # noqa: E731  (S, ...) -> (k S, ...)
    rows = jnp.broadcast_to(u, (k * n_rows, u.shape[0]))
    metrics, dmetrics, div = jax.jvp(
        lambda r: _row_metrics(r, params, jax.tree_util.tree_map(copies, scn), copies(axis),
                               copies(step), spec, config, friction),
        (rows,), (tangents.reshape(k * n_rows, -1),), has_aux=True)
    metrics = [m[:n_rows] for m in metrics]  # every copy runs the same primal
    div = div[:n_rows]
    # d metric_s / d u = sum over tangents of (the run's derivative along it) x (its direction)
    jac = [jnp.einsum("ks,ksn->sn", d.reshape(k, n_rows), tangents) for d in dmetrics]
    (val, aux), (g_u, *g_m) = jax.value_and_grad(
        lambda v, os, fe, tq: _loss_of_metrics(v, os, fe, tq, div, axis, spec),
        argnums=(0, 1, 2, 3), has_aux=True)(u, *metrics)
    grad = g_u + sum(gm @ j for gm, j in zip(g_m, jac))
    return val, aux, grad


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

def concat_sets(sets) -> ScenarioSet:
    """One ScenarioSet of several with the same static fields (pose indices kept per set)."""
    cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
    scn = jax.tree_util.tree_map(cat, *[s.scenarios for s in sets])
    return ScenarioSet(scn, cat(*[s.axis for s in sets]), cat(*[s.step for s in sets]),
                       cat(*[s.pose_index for s in sets]), cat(*[s.delay for s in sets]),
                       sets[0].poses)


def metrics_on_set(params, gains: Gains, sset: ScenarioSet, spec: TuneSpec,
                   config: ControllerConfig | None = None, progress: bool = False) -> dict:
    """Exact metrics of gains on a scenario set (numpy), plus summary figures; "trajectory"
    holds the runs. config defaults to the spec's controller."""
    return metrics_on_sets(params, gains, [sset], spec, config, progress)[0]


def metrics_on_sets(params, gains: Gains, sets, spec: TuneSpec,
                    config: ControllerConfig | None = None, progress: bool = False) -> list:
    """`metrics_on_set` on each of several scenario sets with the same static settings, in one
    sweep (one compilation)."""
    config = spec.controller_config() if config is None else config
    scn, chunk = _sweep_of(sets)
    traj = sweep(params, gains, scn, config=config, progress=progress, chunk=chunk)
    out, start = [], 0
    for sset in sets:
        sl = slice(start, start + len(sset.axis))
        start = sl.stop
        part = traj._replace(**{k: v[sl] for k, v in traj._asdict().items() if k != "t"})
        out.append(summarise(params, gains, sset, spec, part))
    return out


def _sweep_of(sets) -> tuple:
    """The scenarios of sets taken together, and the chunk size they run in: the fewest
    chunks of at most 4096, with the least padding."""
    scn = concat_sets(sets).scenarios
    n = len(scn.start_pose)
    return scn, math.ceil(n / math.ceil(n / 4096))


def summarise(params, gains: Gains, sset: ScenarioSet, spec: TuneSpec, traj) -> dict:
    os, final_err, torque, div = scenario_metrics(params, traj, sset.scenarios.start_pose,
                                                  sset.axis, sset.step, gains.kp, xp=np)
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


def merge_metrics(parts) -> dict:
    """The summary figures over several metric dicts taken together (worst of the worsts)."""
    over = np.concatenate([p["overshoot"] for p in parts])
    err = np.concatenate([p["abs_error"] for p in parts])
    final = np.concatenate([p["final_error"] for p in parts])
    ok = np.isfinite(err)
    return {"worst_abs_error": float(np.max(err[ok])) if ok.any() else float("inf"),
            "mean_abs_error": float(np.mean(err[ok])) if ok.any() else float("inf"),
            "spread": float(np.ptp(over[ok])) if ok.any() else float("inf"),
            "divergences": int(sum(p["divergences"] for p in parts)),
            "peak_torque_over_limit": max(p["peak_torque_over_limit"] for p in parts),
            "settled": float(np.mean(final[ok] <= 0.02)) if ok.any() else 0.0,
            "axis": np.concatenate([p["axis"] for p in parts]), "abs_error": err,
            "overshoot": over, "diverged": np.concatenate([p["diverged"] for p in parts])}


def per_axis(m: dict, spec: TuneSpec, percentiles=(50, 90, 99, 100)) -> dict:
    """Per stepped axis: percentiles and the mean of |OS - OS*| (fraction) over the runs that
    did not diverge, and the divergences: {axis name: {"p50": ..., "mean": ..., "divergences":
    n}}."""
    from ragnar_jax.types import AXES

    out = {}
    for a in spec.axes:
        sel = np.asarray(m["axis"]) == a
        err = np.asarray(m["abs_error"])[sel]
        err = err[np.isfinite(err)]
        row = {f"p{q}": (float(np.percentile(err, q)) if err.size else float("inf"))
               for q in percentiles}
        row["mean"] = float(np.mean(err)) if err.size else float("inf")
        row["divergences"] = int(np.asarray(m["diverged"])[sel].sum())
        out[AXES[a]] = row
    return out


def heldout_poses(params, spec: TuneSpec, train_poses) -> np.ndarray:
    """New poses: another scramble of the sampler, none of them a training pose."""
    poses = sample_poses(params, spec, spec.heldout_poses, seed=spec.seed + 7919)
    dist = np.min(np.linalg.norm(poses[:, None, :] - np.asarray(train_poses)[None], axis=-1))
    assert dist > 0, "held-out poses must differ from the training poses"
    return poses


def heldout_delays(spec: TuneSpec) -> list:
    """The training delays plus their midpoints."""
    d = sorted(set(spec.delays_s))
    return sorted(d + [(a + b) / 2 for a, b in zip(d[:-1], d[1:])])


def heldout_set(params, spec: TuneSpec, train_poses, **kw) -> ScenarioSet:
    """New poses x the delays and their midpoints (keywords: `scenario_set`'s)."""
    return scenario_set(spec, heldout_poses(params, spec, train_poses), heldout_delays(spec),
                        record=True, **kw)


def training_set(spec: TuneSpec, poses) -> ScenarioSet:
    """Nominal delays, and the actual delay off by +- delay_mismatch_s (the minus side only
    where the nominal delay is > 0, else it repeats the nominal run); the deployed chain with
    straight-through rounding, over the training horizon at the training's plant step."""
    delays = list(spec.delays_s)
    kw = dict(straight_through=True, horizon_s=spec.training_horizon(), dt=spec.training_dt())
    sets = [scenario_set(spec, poses, delays, **kw)]
    if spec.delay_mismatch_s > 0:
        sets.append(scenario_set(spec, poses, delays, mismatch=spec.delay_mismatch_s, **kw))
        positive = [d for d in delays if d > 0]
        if positive:
            sets.append(scenario_set(spec, poses, positive, mismatch=-spec.delay_mismatch_s,
                                     **kw))
    return concat_sets(sets)


def delay_estimate(spec: TuneSpec) -> rd.DelayEstimate | None:
    """What the gains file states of the runner's delay estimate (its [controller]
    compensated_delay = "measured"); None where the runner compensates the fixed
    compensated_delay_s."""
    return rd.DelayEstimate.stated(spec.compensated_delay, spec.unseen_delay_s,
                                   spec.delay_estimate_error_s)


class HeldOut(NamedTuple):
    """The sets of the held-out check, all on the same held-out poses."""

    layout: ScenarioSet  # poses x delays x axes with tau_c = d: the exact-delay runs, and the
    # rows the deployed figures are kept in (one per pose, delay and axis)
    cases: list  # (ScenarioSet, rows (S,) into layout): the runs as the runner runs the file
    exact_deployed: bool  # the layout's runs are among the cases (tau_c = d is within the error)
    mismatch: list  # ScenarioSets: the actual delay delay_mismatch_s outside the verified range
    ideal: ScenarioSet | None  # ideal sensors, tau_c = d (None: the spec's chain is ideal)


class Verification(NamedTuple):
    heldout: ScenarioSet  # the layout (`HeldOut.layout`)
    deployed: dict  # per layout row the worst run of the cases: as the runner runs the file
    ideal: dict  # ideal sensors, tau_c = d
    mismatch: dict  # the spec's chain, actual delay delay_mismatch_s outside the range (merged)
    extra: list  # metrics of the extra sets, in order
    exact: dict  # the spec's chain, tau_c = d: a controller that knows the exact delay


def wander_set(spec: TuneSpec, poses, delays, max_delay: float):
    """Each held-out pose x axis with a delay that wanders over the verified delays as a
    triangle wave at the estimator's slew rate (`delay.wandering_delay`), from one of the
    held-out delays (pose by pose in turn, upward and downward), compensated as the runner
    would: its estimate (`delay.DelayEstimator.in_force`, after a history that fills its
    window) of that delay as it measures it, with +- `delay.WANDER_JITTER_S` every cycle
    (seeded per run), or the fixed compensated_delay_s. Returns (ScenarioSet, the layout row
    of each run's pose, start delay and axis), or None where the verified delays are one
    value."""
    lo, hi = min(delays), max(delays)
    if not hi > lo:
        return None
    n_d, n_a = len(delays), len(spec.axes)
    starts = [(0, True)] + [(i, up) for i in range(1, n_d - 1) for up in (True, False)] \
        + [(n_d - 1, False)]
    base = scenario_set(spec, poses, [delays[0]], record=True, max_delay=max_delay)
    periods = base.scenarios.periods
    estimate = delay_estimate(spec)
    # as fast as the estimator follows (its slew rate), after a history that fills its window
    used = rd.DelayEstimate() if estimate is None else estimate
    history = 2 * used.window_cycles
    start = [starts[p % len(starts)] for p in base.pose_index]
    wander = lambda i, up, **kw: rd.wandering_delay(  # noqa: E731
        lo, hi, delays[i], up, used.slew_rate, spec.control_period_s, history + periods,
        first_cycle=-history, **kw)
    actual = np.stack([wander(i, up)[history:] for i, up in start])
    if estimate is None:
        comp = np.full_like(actual, spec.compensated_delay_s)
    else:  # what the runner measures jitters about the loop's delay
        seen = np.stack([wander(i, up, jitter_s=rd.WANDER_JITTER_S, seed=[spec.seed, r])
                         for r, (i, up) in enumerate(start)])
        comp = estimate.estimator(spec.control_period_s, delays).in_force(seen, history)
    scn = base.scenarios.replace(measurement_delay=actual[:, 0], compensated_delay=comp[:, 0],
                                 delay_stream=actual, compensated_stream=comp).check()
    first = np.array([i for i, _ in start])
    rows = (base.pose_index * n_d + first) * n_a + np.tile(np.arange(n_a), len(poses))
    return base._replace(scenarios=scn, delay=np.asarray(delays, float)[first]), rows


def verification_sets(params, spec: TuneSpec, train_poses) -> HeldOut:
    """The sets `verify` runs, on the held-out poses (drawn once for all of them) x the
    held-out delays (the verified range [lo, hi]) x axes. The runner's cases, with spec
    compensated_delay = "measured": tau_c = d and clamp(d +- delay_estimate_error_s, lo, hi)
    (each only where it differs from d), and a delay that wanders (`wander_set`); "fixed":
    tau_c = compensated_delay_s at every actual delay, and the wandering one. The mismatch: the
    actual delay delay_mismatch_s above hi (and below lo where lo > 0), where the runner's
    estimate stays clamped at the range's end (or the fixed delay)."""
    poses, delays = heldout_poses(params, spec, train_poses), heldout_delays(spec)
    lo, hi = min(delays), max(delays)
    top = hi + spec.delay_mismatch_s
    held = lambda ds, **kw: scenario_set(spec, poses, ds, record=True, max_delay=top, **kw)  # noqa
    layout = held(delays)
    n_d, n_a = len(delays), len(spec.axes)

    def rows_of(idx):  # the layout rows of a set over the delays delays[idx]
        return np.array([(p * n_d + i) * n_a + k for p in range(len(poses)) for i in idx
                         for k in range(n_a)])

    measured = spec.compensated_delay == "measured"
    fixed = spec.compensated_delay_s
    if measured:
        cases = [(layout, np.arange(len(layout.axis)))]
        for sign in (1.0, -1.0):
            tau_c = np.clip(np.asarray(delays) + sign * spec.delay_estimate_error_s, lo, hi)
            idx = [i for i in range(n_d) if tau_c[i] != delays[i]]
            if idx:
                cases.append((held([delays[i] for i in idx], compensated=tau_c[idx]),
                              rows_of(idx)))
    else:
        cases = [(held(delays, compensated=[fixed] * n_d), np.arange(len(layout.axis)))]
    wander = wander_set(spec, poses, delays, top)
    if wander is not None:
        cases.append(wander)
    mismatch = []
    if spec.delay_mismatch_s > 0:
        mismatch.append(held([hi], mismatch=spec.delay_mismatch_s,
                             compensated=[hi if measured else fixed]))
        if lo > 0:  # below 0 there is no delay to mismatch
            mismatch.append(held([lo], mismatch=-spec.delay_mismatch_s,
                                 compensated=[lo if measured else fixed]))
    ideal = held(delays, quantise=False) if spec.quantise else None
    return HeldOut(layout, cases, measured, mismatch, ideal)


def rounding_per_row(sset: ScenarioSet, rounded: bool) -> ScenarioSet:
    """sset with its rounding set per scenario (`Scenario.quantised`), so that quantised and
    ideal sets run in one sweep, under one compiled program."""
    scn = sset.scenarios.replace(quantise=True, quantised=np.full(len(sset.axis), rounded))
    return sset._replace(scenarios=scn)


def _sweep_sets(sets: HeldOut, extra) -> list:
    """The sets `verify` runs in its one sweep: the layout, the other cases, the mismatch, the
    extra sets, and the ideal set last (each row rounding or not as its set says; every set's
    delays as per-period streams where one set's change during the run)."""
    others = [c for c, _ in sets.cases[1:]] if sets.exact_deployed else [c for c, _ in sets.cases]
    group = [sets.layout] + others + list(sets.mismatch) + list(extra)
    if sets.ideal is not None:
        group = [rounding_per_row(s, True) for s in group] + [rounding_per_row(sets.ideal, False)]
    if any(s.scenarios.delay_stream is not None for s in group):
        group = [s._replace(scenarios=s.scenarios.with_streams()) for s in group]
    return group


def worst_of_cases(params, gains: Gains, spec: TuneSpec, layout: ScenarioSet, parts) -> dict:
    """The figures of the layout's rows, each row its worst run over the cases `parts`
    ((metrics, rows into layout) each): the largest |OS - OS*|, a divergence above all.
    Divergences count the rows where a run diverged; the torque is the largest of every run."""
    key = np.concatenate([np.where(m["diverged"], np.inf, np.nan_to_num(m["abs_error"], nan=0.0))
                          for m, _ in parts])
    rows = np.concatenate([r for _, r in parts])
    order = np.lexsort((key, rows))  # by row, then by key: the last of each row is its worst
    last = np.r_[rows[order][1:] != rows[order][:-1], True]
    picked, covered = order[last], rows[order][last]
    if not np.array_equal(covered, np.arange(len(layout.axis))):
        raise ValueError("the deployed cases must cover every held-out row")
    trajs = [m["trajectory"] for m, _ in parts]
    take = lambda f: np.concatenate([np.asarray(getattr(t, f)) for t in trajs])[picked]  # noqa
    traj = trajs[0]._replace(**{f: take(f) for f in trajs[0]._fields if f != "t"})
    out = summarise(params, gains, layout, spec, traj)
    out["peak_torque_over_limit"] = max(m["peak_torque_over_limit"] for m, _ in parts)
    out["runs"] = len(key)
    return out


def precompile_verification(params, gains: Gains, spec: TuneSpec, sets: HeldOut, config=None,
                            extra=()) -> None:
    """Compile the sweep `verify` runs, for gains of this shape and law (their values do not
    matter), without running it; a thread can do it while the tuner trains."""
    config = spec.controller_config() if config is None else config
    scn, chunk = _sweep_of(_sweep_sets(sets, extra))
    precompile(params, gains, scn, config=config, chunk=chunk)


def verify(params, gains: Gains, spec: TuneSpec, sets: HeldOut, config=None,
           progress: bool = False, extra=()) -> Verification:
    """The held-out check on `verification_sets`, in one sweep: the runner's cases (deployed:
    each held-out row its worst), the exact delay, ideal sensors and the mismatch, on the same
    held-out poses and delays. `extra` sets (the spec's chain, recorded, as
    `scenario_set(..., record=True)` makes them) run in the same sweep."""
    got = metrics_on_sets(params, gains, _sweep_sets(sets, extra), spec, config, progress)
    exact, got = got[0], got[1:]
    n_cases = len(sets.cases) - int(sets.exact_deployed)
    cases, got = ([exact] if sets.exact_deployed else []) + got[:n_cases], got[n_cases:]
    mismatch, got = got[:len(sets.mismatch)], got[len(sets.mismatch):]
    more, got = got[:len(extra)], got[len(extra):]
    ideal = got[0] if sets.ideal is not None else exact
    deployed = worst_of_cases(params, gains, spec, sets.layout,
                              [(m, r) for m, (_, r) in zip(cases, sets.cases)])
    mismatch = merge_metrics(mismatch) if mismatch else merge_metrics([deployed])
    return Verification(sets.layout, deployed, ideal, mismatch, more, exact)


def load_sets(spec: TuneSpec, poses) -> tuple:
    """The scales below or above 1 of the smallest-load search, and their scenario sets at
    `poses` x the held-out delays (recorded, so they share the held-out sweep)."""
    scales = [s for s in sorted(set(spec.load_scales)) if s != 1.0]
    return scales, [scenario_set(spec, poses, heldout_delays(spec), record=True, load_scale=s)
                    for s in scales]


def smallest_load(spec: TuneSpec, by_scale: dict) -> np.ndarray:
    """Per axis, the smallest load (spec.wrench times a scale of `by_scale`, {scale: metrics},
    which must hold 1.0) at which the gains hold the target (worst |OS - OS*| <=
    hold_tolerance and no divergence) and also at every tried scale above it up to the spec's
    load; above 1 only if the spec's load does not hold. (4,) N, N, N, N m: inf where none
    holds, 0 on axes not stepped."""
    scales = sorted(by_scale)
    load = np.zeros(4)
    wrench = np.abs(np.asarray(spec.wrench, float))
    for a in spec.axes:
        holds = {}
        for s in scales:
            m = by_scale[s]
            sel = np.asarray(m["axis"]) == a
            err = np.asarray(m["abs_error"])[sel]
            holds[s] = bool(np.all(np.isfinite(err)) and not np.asarray(m["diverged"])[sel].any()
                            and np.max(err) <= spec.hold_tolerance)
        below = [s for s in scales if s <= 1.0 and all(holds[t] for t in scales if s <= t <= 1.0)]
        above = [s for s in scales if s > 1.0 and holds[s]]
        best = min(below) if below else (min(above) if above else np.inf)
        load[a] = best * wrench[a]
    return load


def first_poses(m: dict, n_rows: int) -> dict:
    """The figures smallest_load reads, of the first n_rows runs of a metrics dict."""
    return {k: np.asarray(m[k])[:n_rows] for k in ("axis", "abs_error", "diverged")}


# ---------------------------------------------------------------- the tuner

def tune(params, spec: TuneSpec = TuneSpec(), *, config: ControllerConfig | None = None,
         progress: bool = True, load_search: bool = True, baseline: tuple | None = None
         ) -> TuneResult:
    """Find kp and zeta for uniform overshoot; verify on a held-out set with exact metrics
    (the deployed chain, ideal sensors and the delay mismatch), and find the smallest load
    that holds (`load_search`; else inf). config defaults to the spec's controller.
    baseline (gains, config), e.g. the report's gains under today's controller: scored on
    the same held-out set and chain, into `baseline_metrics`."""
    spec = spec.check()
    config = spec.controller_config() if config is None else config
    train_poses = sample_poses(params, spec, spec.poses, seed=spec.seed)
    train = training_set(spec, train_poses)
    sets = verification_sets(params, spec, train_poses)
    extra = [scenario_set(spec, train_poses, list(spec.delays_s), record=True)]
    sub = sets.layout.poses[: spec.load_poses]  # the first held-out poses
    scales, loads = load_sets(spec, sub) if load_search else ([], [])
    extra += loads
    # XLA compiles the training's objective on one core: meanwhile a thread scores the
    # baseline, which needs nothing of the tune, and compiles the verification's sweep
    # (it needs the gains' shape, not their values). The baseline goes first: a run holds
    # the devices, so it must be done before the training's steps start.
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="beside-training")
    like = Gains(np.ones(4), np.full(4, 0.7), spec.damping_law)  # any values of this shape
    base = (pool.submit(metrics_on_set, params, baseline[0], sets.layout, spec, baseline[1])
            if baseline is not None else None)
    compiled = pool.submit(precompile_verification, params, like, spec, sets, config, extra)
    try:
        gains, history = _train(params, spec, train, config, progress)
        compiled.result()  # re-raises what failed in the thread
        base = base.result() if base is not None else None
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    check = verify(params, gains, spec, sets, config, progress, extra)
    train_metrics = check.extra[0]
    load = np.full(4, np.inf)
    if load_search:
        rows = len(sub) * len(heldout_delays(spec)) * len(spec.axes)
        by_scale = dict(zip(scales, check.extra[1:]))
        # the load search's scales run with the exact delay: so does its spec's load (the
        # held-out poses come first)
        by_scale[1.0] = first_poses(check.exact, rows)
        load = smallest_load(spec, by_scale)
    return TuneResult(gains, history, train_metrics, check.deployed, spec, check.heldout,
                      check.ideal, check.mismatch, load, base, check.exact)


def _train(params, spec: TuneSpec, train: ScenarioSet, config: ControllerConfig,
           progress: bool) -> tuple:
    """The optimiser's loop on the training set: (the best gains, the history)."""
    from tqdm.auto import tqdm

    tr = transform_for(spec)
    value_and_grad = make_objective(params, spec, train, config)
    u = jnp.asarray(tr.inverse(spec.initial_kp(), spec.initial_zeta()))
    opt = optimizer_for(spec)
    state = opt.init(u)

    @jax.jit  # one compile for the update and the gains, not one per eager operation
    def advance(grad, state, u):
        updates, state = opt.update(grad, state, u)
        return optax.apply_updates(u, updates), state

    @jax.jit
    def gains_of(u):
        g = tr.gains(u)
        return g.kp, g.zeta
    history, best = [], (np.inf, u)
    stale = 0
    bar = tqdm(range(spec.steps), desc=f"tune {spec.damping_law}/{config.structure}",
               disable=not progress)
    for step in bar:
        val, (worst, mean, ndiv), grad = value_and_grad(u)
        val = float(val)
        kp, zeta = gains_of(u)
        history.append({"loss": val, "worst": float(worst), "mean": float(mean),
                        "divergences": int(ndiv), "kp": np.asarray(kp).tolist(),
                        "zeta": np.asarray(zeta).tolist()})
        bar.set_postfix(loss=f"{val:.4f}", worst=f"{100 * float(worst):.2f}pp",
                        div=int(ndiv))
        if np.isfinite(val) and val < best[0] - 1e-5:
            best, stale = (val, u), 0
        else:
            stale += 1
            if stale >= spec.patience:
                break
        # host copies: the inputs keep one sharding, so `advance` compiles once
        u, state = jax.device_get(advance(np.asarray(grad), state, u))
    bar.close()
    g = tr.gains(best[1])
    return (Gains(np.asarray(g.kp, np.float64), np.asarray(g.zeta, np.float64),
                  spec.damping_law), history)


def summary_row(name: str, gains: Gains, m: dict) -> dict:
    return {"gains": name, "law": gains.damping_law,
            "kp": [round(float(k), 4) for k in np.asarray(gains.kp)],
            "zeta": [round(float(z), 4) for z in np.asarray(gains.zeta)],
            "worst_pp": 100 * m["worst_abs_error"], "mean_pp": 100 * m["mean_abs_error"],
            "spread_pp": 100 * m["spread"], "divergences": m["divergences"],
            "settled": m["settled"], "torque_over": m["peak_torque_over_limit"]}


def format_table(rows) -> str:
    head = (f"{'gains':16s} {'law':10s} {'kp':>30s} {'zeta':>22s} {'worst':>8s} {'mean':>7s} "
            f"{'spread':>8s} {'div':>4s} {'settled':>8s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        kp = "(" + ", ".join(f"{k:.3g}" for k in r["kp"]) + ")"
        zeta = "(" + ", ".join(f"{z:.2f}" for z in r["zeta"]) + ")"
        lines.append(f"{r['gains']:16s} {r['law']:10s} {kp:>30s} {zeta:>22s} "
                     f"{r['worst_pp']:7.2f}pp {r['mean_pp']:6.2f}pp {r['spread_pp']:7.2f}pp "
                     f"{r['divergences']:4d} {100 * r['settled']:7.0f}%")
    return "\n".join(lines)
