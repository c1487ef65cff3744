"""`ragnar identify`: fit the robot's masses, inertias and friction to logged runs.

Method: inverse-dynamics residual with parallel filtering. From each signal log, the arm
angles (encoder counts) are low-passed lightly (`prefilter_hz`, zero-phase Butterworth, well
above the excitation's frequencies), taken through forward kinematics and differentiated twice;
the torque the drives applied (the per-mille commands sent, through the belt, moved toward at
most the torque slope 0x6087 per cycle that the log states) goes through the same prefilter.
The residual is measured minus predicted arm torque at every cycle,

    tau - J^T (M(z) z_ddot + h(z, z_dot) + g(z)) - f(theta_dot),

evaluated on the differentiable structure-of-arrays model (`ragnar_jax.identification.arm_torques`).
Because it is linear in every parameter, low-passing the residual and each column of its
Jacobian with one zero-phase filter (`cutoff_hz`) leaves the equation exact while removing the
differentiated quantisation noise, and the nonlinear terms (Coulomb friction's sign, Coriolis
products) are formed before that filter, not from heavily filtered signals, which would bias
them (the filter of a product is not the product of the filtered signals).

Why an inverse-dynamics residual and not simulation error over windows: the robot is fully
actuated, so every logged sample gives four equations without integrating anything; the
residual is linear in every mass, inertia and friction coefficient, so the fit is a linear
least-squares problem with one minimum and its Jacobian gives the identifiability analysis
directly; and a simulation of the closed loop would need the controller, the delays and the
quantisation right too, and drifts (the impedance controller is soft) so that windows must be
short anyway.

The filtered samples are thinned to about two per cutoff period (`decimate`) so that the
residuals are roughly independent and the standard errors below are honest.

Identifiability: the Jacobian of the residual with respect to the physical parameters, its
columns scaled by each parameter's typical magnitude (`Parameter.scale`, or the prior if
larger), gives the Fisher information; its singular value decomposition gives the standard
errors. One noise level serves the selection, the fit's scaling and the report: the RMS
residual of the unbounded least-squares fit of every candidate, over the samples less the
numerical rank. Parameters whose relative standard error exceeds `max_rel_se` are dropped one
at a time, the worst first (a parameter with no information, such as friction on an arm that
never moved, has an infinite one), and keep their prior values.

Fit: the rest are fitted as what the problem is, a bounded linear least-squares problem
(masses and inertias at least `Parameter.lower`, friction at least 0), on the column-scaled,
noise-scaled Jacobian, by scipy's bounded-variable least squares (`lsq_linear`, method
"bvls": an active-set method that ends at the exact solution). A solve that does not reach
first-order optimality is an error, not a result. The report gives each parameter's standard
error, the correlations, and the singular directions of the scaled Jacobian (which
combinations the data pins down best and worst).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy import signal as sps
from scipy.optimize import lsq_linear

import ragnar_jax as rj
from ragnar_jax import identification as idn
from ragnar_jax.io import Signals, load_signals, save_params, staged_output
from ragnar_jax.kinematics import forward_kinematics, forward_kinematics_cold
from ragnar_jax.sampled import arm_nm_per_permille
from ragnar_jax.types import RobotParams


@dataclass(frozen=True)
class IdentifyOptions:
    """prefilter_hz: zero-phase low-pass (4th-order Butterworth) on angles and torques before
    differentiation; cutoff_hz: the same kind of filter on the residual and its Jacobian
    (parallel filtering); decimate: keep every n-th filtered sample (None: about two per
    cutoff period); edge_s: dropped at
    the start and end of a log and around stale feedback (filter transients); max_rel_se:
    largest relative standard error (against max(|prior|, typical scale)) of a parameter
    that is fitted; names: the candidate parameters (default: all of
    `identification.PARAMETERS`)."""

    cutoff_hz: float = 5.0
    prefilter_hz: float = 20.0
    decimate: int | None = None
    edge_s: float = 0.3
    max_rel_se: float = 0.1
    names: tuple = idn.PARAMETER_NAMES

    def check(self) -> "IdentifyOptions":
        if not self.cutoff_hz > 0:
            raise ValueError(f"cutoff_hz must be > 0, got {self.cutoff_hz}")
        if not self.prefilter_hz >= self.cutoff_hz:
            raise ValueError(f"prefilter_hz must be >= cutoff_hz ({self.cutoff_hz} Hz), got "
                             f"{self.prefilter_hz}")
        if self.decimate is not None and self.decimate < 1:
            raise ValueError(f"decimate must be >= 1, got {self.decimate}")
        if not self.max_rel_se > 0:
            raise ValueError(f"max_rel_se must be > 0, got {self.max_rel_se}")
        for name in self.names:
            idn.parameter(name)
        return self


@dataclass
class Prepared:
    """One log, ready for the residual: the prefiltered samples of every cycle, the filter
    applied to the residual, and the cycles the fit uses."""

    source: str
    sha256: str
    data: idn.MotionData  # every cycle, prefiltered
    keep: np.ndarray  # indices of the thinned cycles the fit uses
    t_s: np.ndarray  # the log's times of those cycles
    filter_ba: tuple  # (b, a) of the parallel filter
    cycles: int

    def filtered(self, x) -> np.ndarray:
        """x (cycles, ...) through the parallel filter along time, at the kept cycles."""
        return sps.filtfilt(*self.filter_ba, np.asarray(x), axis=0)[self.keep]

    @property
    def tau(self) -> np.ndarray:
        """The applied arm torque (N', 4) N m, filtered, at the kept cycles."""
        return self.filtered(self.data.tau)


def applied_permille(commands, slope_permille_per_s: float, period_s: float) -> np.ndarray:
    """The torque a drive applies (N, 4) per mille, from the commands it was sent: it moves
    toward each at most slope * period per cycle (0x6087, the profile-torque slope; 0: as sent)."""
    commands = np.asarray(commands, dtype=np.float64)
    if slope_permille_per_s <= 0:
        return commands
    max_step = slope_permille_per_s * period_s
    out = np.empty_like(commands)
    level = np.zeros(commands.shape[1:])  # enabled from zero torque
    for k, target in enumerate(commands):
        level = np.clip(target, level - max_step, level + max_step)
        out[k] = level
    return out


class FullRate(NamedTuple):
    """One log at every cycle: the applied arm torque held over each cycle (N, 4) and its
    filtered, centred form, the filtered angles, poses and their derivatives, and which
    cycles are clear of filter edges and stale feedback."""

    t_s: np.ndarray
    period_s: float
    tau_held: np.ndarray
    tau: np.ndarray
    theta: np.ndarray
    pose: np.ndarray
    pose_dot: np.ndarray
    pose_ddot: np.ndarray
    valid: np.ndarray


def full_rate(params: RobotParams, sig: Signals, opts: IdentifyOptions) -> FullRate:
    """The filtered and differentiated log at every cycle (see the module docstring).
    ValueError if the log is too short for the filter or FK fails on it."""
    t = sig.t_s
    period = float(np.median(np.diff(t)))
    if np.max(np.abs(np.diff(t) - period)) > 0.01 * period:
        raise ValueError(f"{sig.source}: cycles are not evenly spaced (period {period:g} s, "
                         f"steps {np.diff(t).min():g}..{np.diff(t).max():g} s); identify needs "
                         f"the nominal cycle times t_s = k * period")
    fs = 1.0 / period
    if opts.prefilter_hz >= 0.5 * fs:
        raise ValueError(f"prefilter {opts.prefilter_hz} Hz is above the Nyquist frequency "
                         f"{0.5 * fs:g} Hz of {sig.source}")
    edge = int(np.ceil(opts.edge_s * fs))
    n = t.size
    if n < 4 * edge + 10:
        raise ValueError(f"{sig.source}: {n} cycles ({n * period:.2f} s) is too short; "
                         f"identify needs well over {4 * opts.edge_s:.1f} s of motion")
    step = float(arm_nm_per_permille(params.drive.rated_torque, params.drive.belt_ratio))
    sent = applied_permille(sig.torque_permille, float(sig.meta.get("torque_slope_permille_per_s", 0.0)),
                            period) * step
    # a command is held for one cycle (zero-order hold): centred on the sample it lies
    # half a cycle later, so the sample at t_k sees the mean of commands k-1 and k
    tau = np.concatenate([sent[:1], 0.5 * (sent[1:] + sent[:-1])])
    b, a = sps.butter(4, opts.prefilter_hz / (0.5 * fs))
    theta_f = sps.filtfilt(b, a, sig.theta, axis=0)
    tau_f = sps.filtfilt(b, a, tau, axis=0)
    if np.all(np.isfinite(sig.pose)):
        # the controller's own estimate of every cycle warm-starts a batched FK
        fk = forward_kinematics(params, theta_f, sig.pose, iterations=8, tol=1e-8)
        pose, residual = np.asarray(fk.pose), np.asarray(fk.residual)
    else:  # no estimate logged: track the pose along the log from a cold start
        cold = forward_kinematics_cold(params, theta_f[0])
        if not bool(cold.converged):
            raise ValueError(f"{sig.source}: forward kinematics finds no pose for the first "
                             f"angles {sig.theta[0].tolist()} rad")
        pose, residual = (np.asarray(x) for x in idn.track_poses(params, theta_f, cold.pose))
    if not np.all(residual < 1e-8):
        k = int(np.argmax(~(residual < 1e-8)))
        raise ValueError(f"{sig.source}: forward kinematics lost the pose at cycle {k} "
                         f"(residual {residual[k]:.2e} m)")
    pose_dot = np.gradient(pose, period, axis=0)
    pose_ddot = np.gradient(pose_dot, period, axis=0)
    valid = np.ones(n, bool)
    valid[:edge] = valid[-edge:] = False
    stale = ~sig.tpdo_fresh.all(axis=1) | sig.late  # old feedback, or a command held over
    if str(np.asarray(sig.meta.get("trip", ""))):
        stale[-1] = True  # the cycle that tripped sent no torque
    for k in np.flatnonzero(stale):
        valid[max(0, k - edge): k + edge + 1] = False
    return FullRate(t, period, sent, tau_f, theta_f, pose, pose_dot, pose_ddot, valid)


def prepare(params: RobotParams, sig: Signals, opts: IdentifyOptions) -> Prepared:
    """Filtered, differentiated and thinned samples of one signal log (see the module
    docstring). ValueError if the log is too short for the filter or FK fails on it."""
    fr = full_rate(params, sig, opts)
    thin = opts.decimate or max(1, int(round(0.5 / (fr.period_s * opts.cutoff_hz))))
    keep = np.flatnonzero(fr.valid)[::thin]
    if keep.size < 20:
        raise ValueError(f"{sig.source}: only {keep.size} usable samples after dropping "
                         f"stale feedback and filter edges")
    data = idn.MotionData(fr.pose, fr.pose_dot, fr.pose_ddot, fr.tau)
    ba = sps.butter(4, opts.cutoff_hz / (0.5 / fr.period_s))
    return Prepared(sig.source, sig.sha256, data, keep, fr.t_s[keep], ba, fr.t_s.size)


class AnglePrediction(NamedTuple):
    """Measured arm angles (encoder counts as rad) and the angles each model predicts over
    windows, on the cycles of whole windows clear of edges and stale feedback, all (N, 4)."""

    t_s: np.ndarray
    measured: np.ndarray
    predicted: list  # one (N, 4) per model
    window_s: float


def predicted_angles(models, sig: Signals, opts: IdentifyOptions, window_s: float = 0.1
                     ) -> AnglePrediction:
    """Arm angles predicted by each of `models` (RobotParams) over windows of `window_s`:
    each window starts at the log's filtered state and integrates the model under the torques
    the drives applied (`identification.window_angles`). The filtered state comes from the
    first model, so every model starts each window at the same state."""
    fr = full_rate(models[0], sig, opts)
    length = max(2, int(round(window_s / fr.period_s)))
    n_win = fr.t_s.size // length
    starts = np.arange(n_win) * length
    whole = np.array([fr.valid[s:s + length].all() for s in starts], bool)
    starts = starts[whole]
    if starts.size == 0:
        raise ValueError(f"{sig.source}: no window of {window_s} s clear of edges and stale "
                         f"feedback to predict the angles on")
    idx = starts[:, None] + np.arange(length)[None, :]
    preds = [np.asarray(idn.window_angles(m, fr.pose[starts], fr.pose_dot[starts],
                                          fr.tau_held[idx], fr.period_s)).reshape(-1, 4)
             for m in models]
    flat = idx.reshape(-1)
    return AnglePrediction(fr.t_s[flat], np.asarray(sig.theta)[flat], preds, window_s)


# ---------------------------------------------------------------- fit and report

@dataclass
class Report:
    names: tuple  # candidate parameters
    prior: np.ndarray  # (n,)
    value: np.ndarray  # (n,) identified (prior where not identifiable)
    identifiable: np.ndarray  # (n,) bool
    std_error: np.ndarray  # (n,) of the identifiable set; inf otherwise
    rel_std_error: np.ndarray  # (n,) against max(|prior|, scale): the selection's (of a
    # dropped parameter, the one it was dropped for)
    correlation: np.ndarray  # (k, k) among the identifiable ones
    singular_values: np.ndarray  # of the column-scaled Jacobian of the identifiable set
    directions: np.ndarray  # (k, k) right singular vectors, rows
    rms_prior_nm: float  # torque residual RMS with the prior
    rms_fit_nm: float  # with the identified values
    samples: int  # thinned samples used (4 residuals each)
    solver_iterations: int  # of the bounded least-squares solver (0: the unbounded solution
    # was within the bounds, or nothing to fit)
    solver: str  # how the fit ended, e.g. "converged (lsq_linear bvls, ...)"
    wall_s: float
    params: RobotParams = field(repr=False, default=None)

    def table(self) -> str:
        lines = [f"{'parameter':<30}{'prior':>12}{'identified':>12}{'std err':>11}"
                 f"{'rel':>8}  status"]
        for j, name in enumerate(self.names):
            ok = self.identifiable[j]
            se = f"{self.std_error[j]:11.3g}" if ok else f"{'-':>11}"
            rel = (f"{100 * self.rel_std_error[j]:7.2f}%" if self.rel_std_error[j] < 10
                   else f"{'>1000%':>8}")
            lines.append(f"{name:<30}{self.prior[j]:12.5g}{self.value[j]:12.5g}{se}{rel}  "
                         f"{'identified' if ok else 'unidentifiable: kept prior'}")
        lines.append(f"torque residual RMS: {1e3 * self.rms_prior_nm:.2f} mN m with the prior, "
                     f"{1e3 * self.rms_fit_nm:.2f} mN m identified ({self.samples} samples x 4 "
                     f"arms; {self.solver})")
        ids = [n for n, ok in zip(self.names, self.identifiable) if ok]
        if len(ids) > 1:
            corr = self.correlation.copy()
            np.fill_diagonal(corr, 0.0)
            i, j = np.unravel_index(np.argmax(np.abs(corr)), corr.shape)
            lines.append(f"strongest correlation: {ids[i]} / {ids[j]} {corr[i, j]:+.3f}")
            sv = self.singular_values
            weak = self.directions[-1]
            top = np.argsort(-np.abs(weak))[:3]
            combo = " ".join(f"{weak[k]:+.2f} {ids[k]}" for k in top)
            lines.append(f"scaled Jacobian singular values {sv[0]:.3g} .. {sv[-1]:.3g} "
                         f"(condition {sv[0] / sv[-1]:.3g}); weakest combination: {combo}")
        return "\n".join(lines)

    def provenance(self) -> dict:
        ids = [n for n, ok in zip(self.names, self.identifiable) if ok]
        return {
            "fit_rms_nm": float(self.rms_fit_nm),
            "prior_rms_nm": float(self.rms_prior_nm),
            "samples": int(self.samples),
            "identified": ids,
            "unidentifiable": [n for n, ok in zip(self.names, self.identifiable) if not ok],
            "std_error": {n: float(self.std_error[j]) for j, n in enumerate(self.names)
                          if self.identifiable[j]},
        }


def _residual_and_jacobian(params, names, values, data):
    """(residual (m,), its Jacobian (m, n)) with respect to the physical values (n,)."""
    fn = lambda v: idn.torque_residual(params, names, v, data)  # noqa: E731
    jac = jax.jacfwd(fn)(values)
    return fn(values), jac


_residual_and_jacobian_jit = jax.jit(_residual_and_jacobian, static_argnums=(1,))


def _stacked(params, names, values, parts):
    """Filtered residual (m,) and Jacobian (m, n) of all logs at their kept cycles, one log at
    a time (logs of one length share one compiled function)."""
    rs, js = [], []
    for p in parts:
        r, jac = _residual_and_jacobian_jit(params, names, jnp.asarray(values),
                                            jax.tree_util.tree_map(jnp.asarray, p.data))
        rs.append(p.filtered(np.asarray(r).reshape(-1, 4)).reshape(-1))
        js.append(p.filtered(np.asarray(jac).reshape(-1, 4, len(names))).reshape(-1, len(names)))
    return np.concatenate(rs), np.concatenate(js)


def _reference_scale(names, prior):
    scales = np.array([idn.parameter(n).scale for n in names])
    return np.maximum(np.abs(prior), scales)


#: Singular values below this fraction of the largest carry no usable information: they set
#: the numerical rank of the noise estimate.
RANK_RCOND = 1e-8


def noise_level(jac_scaled, residual) -> float:
    """Noise standard deviation (the residual's unit) from the unbounded least-squares fit of
    every column of jac_scaled (m, n) to residual (m,): the RMS of what is left over m less
    the numerical rank. SVD, truncated at RANK_RCOND."""
    u, sv, _ = np.linalg.svd(jac_scaled, full_matrices=False)
    rank = int(np.sum(sv > RANK_RCOND * sv[0])) if sv.size and sv[0] > 0 else 0
    left = residual - u[:, :rank] @ (u[:, :rank].T @ residual)
    return float(np.linalg.norm(left) / np.sqrt(max(residual.size - rank, 1)))


def _scaled_covariance(jac_scaled):
    """(singular values (k,), right singular vectors (k, k) as rows, covariance (k, k)) of a
    column-scaled Jacobian (m, k), the covariance for unit noise: V diag(1 / (s^2 + eps)) V^T.
    eps, 1e-12 of the mean of s^2, gives a direction with no information an error of about
    1e6 times the noise to the parameters in it, and nothing to the others."""
    _, sv, vt = np.linalg.svd(jac_scaled, full_matrices=False)
    eps = 1e-12 * max(float(np.mean(sv ** 2)), 1e-300)
    return sv, vt, (vt.T / (sv ** 2 + eps)) @ vt


def _rel_std_errors(jac_scaled, sigma):
    """Relative standard errors (k,) from a column-scaled Jacobian (m, k) and the noise
    level sigma (see `_scaled_covariance`)."""
    if jac_scaled.shape[1] == 0:
        return np.zeros(0)
    return sigma * np.sqrt(np.diag(_scaled_covariance(jac_scaled)[2]))


def select_identifiable(jac, ref_scale, sigma, max_rel_se):
    """(mask (n,) bool, relative standard errors (n,)): drop the parameter with the largest
    relative standard error while any exceeds max_rel_se. jac (m, n) physical; ref_scale (n,).
    A kept parameter's error is that of the final set, a dropped one's the one it was dropped
    for (inf for a column with no information at all)."""
    keep = np.ones(jac.shape[1], bool)
    rel = np.full(jac.shape[1], np.inf)
    scaled = jac * ref_scale[None, :]
    # a column with no information at all (e.g. an arm that never moved) goes first
    norms = np.linalg.norm(scaled, axis=0)
    keep &= norms > 1e-12 * max(norms.max(), 1e-300)
    while keep.any():
        idx = np.flatnonzero(keep)
        rel_k = _rel_std_errors(scaled[:, idx], sigma)
        worst = int(np.argmax(rel_k))
        if rel_k[worst] <= max_rel_se:
            rel[idx] = rel_k
            break
        rel[idx[worst]] = rel_k[worst]
        keep[idx[worst]] = False
    return keep, rel


#: First-order optimality the bounded fit must reach: the largest KKT violation |a_j^T r|
#: relative to max_j |a_j| |b| (a cosine; rounding leaves about 1e-15).
LSQ_TOL = 1e-10
#: Active-set iterations the solver may take after its start (n <= 15 parameters).
LSQ_MAX_ITER = 200


class BoundedFit(NamedTuple):
    """The solution of `bounded_lstsq`: x (n,), the solver's iterations, its relative
    first-order optimality (see LSQ_TOL) and which variables ended at their lower bound."""

    x: np.ndarray
    iterations: int
    optimality: float
    at_bound: np.ndarray

    def summary(self) -> str:
        how = (f"{self.iterations} iterations, {int(self.at_bound.sum())} at a bound"
               if self.iterations else "the unbounded solution, within the bounds")
        return f"converged (lsq_linear bvls: {how}; optimality {self.optimality:.1e})"


def bounded_lstsq(a, b, lower, max_iter: int | None = None) -> BoundedFit:
    """x (n,) minimising |a x - b| subject to x >= lower (n,), for a (m, n), b (m,): scipy's
    bounded-variable least squares, to LSQ_TOL. ValueError if it did not converge."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    unit = max(float(np.max(np.linalg.norm(a, axis=0))) * float(np.linalg.norm(b)), 1e-300)
    res = lsq_linear(a, b, bounds=(np.asarray(lower, np.float64), np.inf), method="bvls",
                     tol=LSQ_TOL * unit, max_iter=LSQ_MAX_ITER if max_iter is None else max_iter)
    optimality = float(res.optimality) / unit
    if res.status <= 0 or not optimality <= LSQ_TOL:
        raise ValueError(f"the bounded least-squares fit did not converge ({res.message} "
                         f"after {res.nit} iterations, relative optimality {optimality:.2e}, "
                         f"needed {LSQ_TOL:g})")
    return BoundedFit(np.asarray(res.x), int(res.nit), optimality,
                      np.asarray(res.active_mask) != 0)


def identify(params: RobotParams, logs: list[Signals], opts: IdentifyOptions = IdentifyOptions()
             ) -> tuple[Report, list[Prepared]]:
    """Fit the identifiable parameters of `opts.names` to the logs; `params` is the prior.
    Returns (Report with the identified RobotParams, the prepared logs). ValueError if a log
    is unusable or the fit does not converge."""
    opts.check()
    t0 = time.perf_counter()
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
    parts = [prepare(params, sig, opts) for sig in logs]
    names = tuple(opts.names)
    prior = idn.values_of(params, names)
    ref = _reference_scale(names, prior)
    lower = np.array([idn.parameter(n).lower for n in names])
    m = sum(4 * int(p.keep.size) for p in parts)
    r_prior, jac = _stacked(params, names, prior, parts)
    sigma = noise_level(jac * ref[None, :], r_prior)
    keep, rel = select_identifiable(jac, ref, sigma, opts.max_rel_se)
    value = prior.copy()
    iterations, solver = 0, "nothing to fit"
    if keep.any():
        # The residual is linear in every candidate (masses, inertias and friction
        # coefficients enter M, h, g and f linearly), so r(p) = r(prior) + J (p - prior)
        # holds exactly: min |r| over the kept parameters x = p / ref is min |A x - b|, in
        # units of the noise. It is checked against the model at the solution below.
        a = jac[:, keep] * ref[keep][None, :] / sigma
        b = (a @ (prior[keep] / ref[keep])) - r_prior / sigma
        fit = bounded_lstsq(a, b, lower[keep] / ref[keep])
        value[keep] = np.maximum(fit.x * ref[keep], lower[keep])
        iterations, solver = fit.iterations, fit.summary()
    r_fit, _ = _stacked(params, names, value, parts)
    predicted = r_prior + jac @ (value - prior)
    if not np.allclose(r_fit, predicted, rtol=1e-6, atol=1e-9):
        raise RuntimeError("the torque residual is not linear in the fitted parameters "
                           f"(off by {np.max(np.abs(r_fit - predicted)):.3g} N m); "
                           "the linear fit does not apply")
    k = int(keep.sum())
    se = np.full(len(names), np.inf)
    corr = np.zeros((k, k))
    sv, vt = np.zeros(k), np.zeros((k, k))
    if k:
        # the covariance the selection used (same Jacobian, same noise level)
        sv, vt, cov = _scaled_covariance(jac[:, keep] * ref[keep][None, :])
        se[keep] = rel[keep] * ref[keep]
        d = np.sqrt(np.diag(cov))
        corr = cov / np.outer(d, d)
    identified = rj.validate_params(jax.tree_util.tree_map(
        np.asarray, idn.with_values(params, names, jnp.asarray(value))))
    report = Report(names, prior, value, keep, se, rel, corr, sv, vt,
                    float(np.sqrt(np.mean(r_prior ** 2))), float(np.sqrt(np.mean(r_fit ** 2))),
                    m // 4, iterations, solver, time.perf_counter() - t0, identified)
    return report, parts


def predicted_torques(params: RobotParams, part: Prepared) -> np.ndarray:
    """Model torques (N', 4) N m on a prepared log, through the parallel filter at the kept
    cycles: what `Prepared.tau` is compared with."""
    d = part.data
    return part.filtered(np.asarray(idn.arm_torques(params, *(jnp.asarray(x) for x in d[:3]))))


# ---------------------------------------------------------------- the command

def check_writable_file(path: Path) -> None:
    """ValueError naming `path` unless a file can be written there: it is not a folder, and
    the nearest folder above it that exists is a writable folder (missing ones are created
    when the file is written). Creates nothing."""
    path = Path(path)
    try:
        if path.is_dir():
            raise ValueError(f"cannot write the parameter file {path}: it is a folder; give a "
                             f"file path such as {path / 'identified.toml'}")
        above = next(p for p in (path.parent, *path.parent.parents) if p.exists())
        if not above.is_dir():
            raise ValueError(f"cannot write the parameter file {path}: {above} is a file, "
                             f"not a folder")
        with tempfile.TemporaryFile(dir=above):  # the real test of writability
            pass
    except OSError as err:
        raise ValueError(f"cannot write the parameter file {path}: "
                         f"{err.strerror or err}") from None


def run_identify(prior: RobotParams, signal_paths, out: Path, command: str,
                 plots: Path | None = None, opts: IdentifyOptions = IdentifyOptions()) -> Report:
    """Read the logs, identify, write `out` (ragnar-params/1 with [provenance]) and, if asked,
    the plots into the folder `plots`; print the report. Both outputs are checked for
    writability before any work, and nothing is written unless everything before succeeded
    (the plots are staged and replace their namesakes only at the end)."""
    out = Path(out)
    check_writable_file(out)
    with contextlib.ExitStack() as stack:
        stage = None if plots is None else stack.enter_context(staged_output(plots))
        logs = [load_signals(p, drive=prior.drive) for p in signal_paths]
        report, parts = identify(prior, logs, opts)
        print(report.table())
        if stage is not None:
            from . import identify_plots

            identify_plots.torque_fit(prior, report.params, parts[0],
                                      predicted_torques(prior, parts[0]),
                                      predicted_torques(report.params, parts[0]),
                                      stage / "identify_torques.png")
            angles = predicted_angles([prior, report.params], logs[0], opts)
            identify_plots.angle_fit(angles, stage / "identify_angles.png")
        provenance = {
            "tool": "ragnar identify", "tool_version": rj.__version__,
            "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "command": command,
            "signals": [{"file": str(p.source), "sha256": p.sha256, "cycles": int(p.cycles)}
                        for p in parts],
            **report.provenance(),
        }
        # last in the block: a failure here leaves the plots unstaged and `out` as it was
        out.parent.mkdir(parents=True, exist_ok=True)
        save_params(report.params, out, provenance=provenance)
    if plots is not None:
        for name in ("identify_torques.png", "identify_angles.png"):
            print(f"wrote {Path(plots) / name}")
    print(f"wrote {out}")
    return report
