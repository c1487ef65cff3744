"""`ragnar identify`: fit the robot's masses, inertias and friction to logged runs, and say
which of them the logs determine.

Method: inverse-dynamics residual with parallel filtering. From each signal log, the arm
angles (encoder counts) are low-passed lightly (`prefilter_hz`, zero-phase Butterworth, well
above the excitation's frequencies), taken through forward kinematics and differentiated twice.
The torque that acted is rebuilt from the per-mille commands sent (through the belt, moved
toward at most the torque slope 0x6087 per cycle that the log states), each acting from its
cycle's sample time plus the log's measured delay `delay_s` (SYNC to RPDO) until the next one
took over, averaged over the cycle centred on each sample; it goes through the same prefilter.
The residual is measured minus predicted arm torque at every cycle,

    tau - J^T (M(z) z_ddot + h(z, z_dot) + g(z)) - f(theta_dot),

evaluated on the differentiable structure-of-arrays model (`ragnar_jax.identification.arm_torques`).
It is linear in every parameter, so low-passing it and each column of its Jacobian with one
zero-phase filter (`cutoff_hz`) leaves the equation exact while removing the differentiated
quantisation noise; the nonlinear terms (Coulomb friction's sign, Coriolis products) are formed
before that filter. The filtered samples are thinned to about two per cutoff period
(`decimate`) so that the residuals are roughly independent.

Fit: a bounded linear least-squares problem (masses and inertias at least `Parameter.lower`,
friction at least 0) on the column- and noise-scaled Jacobian, solved by scipy's
bounded-variable least squares (`lsq_linear`, "bvls") to first-order optimality, or an error.

What the logs determine (`assess`). Every candidate has a prior with a stated uncertainty
(`prior_rel_sd`: 30 % of the prior for masses and inertias, 100 % of max(|prior|, typical
scale) for friction). A candidate is identified only if its total standard error is at most
`max_rel_se` of max(|value|, floor), where the total is, in quadrature:
- the noise: sigma^2 (A_K^T A_K)^-1, sigma the RMS residual of the unbounded fit of every
  candidate (over the samples less the rank);
- the prior of every candidate that is not fitted, carried through the fit: G S_D G^T with
  G = (A_K^T A_K)^-1 A_K^T A_D, what the fitted ones absorb when a frozen one is off by its
  prior uncertainty (so a value that moves with the prior is not identified);
- the encoders' zeros: what the fit moves by when an encoder reads a constant offset of one
  standard deviation (`encoder_zero_sd`: the zero's own, and the rounding of an arm that stays
  within a count, which is an unknown constant, not noise);
- errors in the regressor: rho^2 max(|value|, prior sd), the attenuation bias of a column
  whose own noise (rho: its RMS change under a dither of one encoder count and one per-mille
  step, over its RMS) is not small (an arm that barely moves has rho near 1).
The floor of a parameter is the smaller of its prior uncertainty and the torque resolution's
equivalent: the value whose torque, on the arm it loads most, is the RMS of the drives'
rounding to a per-mille step (step / sqrt(12), 4.3 mN m at the arm by default); so a friction
coefficient of 0 is identified when its error is a tenth of that value. Candidates are dropped
one at a time, the worst ratio of error to allowance first, and keep their priors. For what is
dropped the report gives the combinations the logs do determine (a singular value
decomposition of their prior-scaled regressor, the fitted ones projected out), and it says
when the arms barely move (`MIN_SPEED_SNR`).

Fit quality (the gate). Per arm, the RMS residual of every candidate fitted (what the model can
fit, identifiable or not) against the noise floor the log implies: the RMS change of the
residual when the encoder counts and the per-mille torques are dithered by one step (uniform,
seeded), i.e. what their quantisation alone leaves. An arm above `max_residual_ratio` times its
floor means the model does not fit the log (an encoder zero offset, per-arm mass differences
the model lacks, a delay the log does not state, unmodelled friction): nothing is then
reported identified, and `run_identify` writes nothing unless told to write anyway.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import sys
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
from ragnar_jax.kinematics import forward_kinematics, forward_kinematics_cold, task_jacobian
from ragnar_jax.sampled import arm_nm_per_permille, counts_per_arm_rad
from ragnar_jax.types import RobotParams

#: The command that records a log rich enough to identify from.
EXCITE_HINT = "record an excitation that moves every arm: ragnar hil --excite SPEC --signals LOG"


@dataclass(frozen=True)
class IdentifyOptions:
    """prefilter_hz: zero-phase low-pass (4th-order Butterworth) on angles and torques before
    differentiation; cutoff_hz: the same kind of filter on the residual and its Jacobian
    (parallel filtering); decimate: keep every n-th filtered sample (None: about two per
    cutoff period); edge_s: dropped at the start and end of a log and around stale feedback
    (filter transients); max_rel_se: largest total relative standard error (against
    max(|value|, floor)) of a parameter reported identified; names: the candidate parameters
    (default: all of `identification.PARAMETERS`); prior_rel_sd: the prior's stated
    uncertainty of a mass or inertia, relative to it; prior_rel_sd_friction: the same for
    friction, relative to max(|prior|, typical scale); max_residual_ratio: largest per-arm
    RMS residual of the fit over the log's quantisation noise floor; per_arm_masses: fit one
    proximal and one distal mass per arm (`identification.PER_ARM_MASSES`) instead of one of
    each (names must hold both); dither_seed: seeds the dither of the noise floor;
    zero_sd_counts: the standard deviation of each encoder's zero, in counts (default 0: the
    log's zeros are exact; the rounding of an arm that stays within a count is counted
    anyway, see `encoder_zero_sd`)."""

    cutoff_hz: float = 5.0
    prefilter_hz: float = 20.0
    decimate: int | None = None
    edge_s: float = 0.3
    max_rel_se: float = 0.1
    names: tuple = idn.PARAMETER_NAMES
    prior_rel_sd: float = 0.3
    prior_rel_sd_friction: float = 1.0
    max_residual_ratio: float = 3.0
    per_arm_masses: bool = False
    dither_seed: int = 0
    zero_sd_counts: float = 0.0

    def check(self) -> "IdentifyOptions":
        if not self.cutoff_hz > 0:
            raise ValueError(f"cutoff_hz must be > 0, got {self.cutoff_hz}")
        if not self.prefilter_hz >= self.cutoff_hz:
            raise ValueError(f"prefilter_hz must be >= cutoff_hz ({self.cutoff_hz} Hz), got "
                             f"{self.prefilter_hz}")
        if self.decimate is not None and self.decimate < 1:
            raise ValueError(f"decimate must be >= 1, got {self.decimate}")
        for key in ("max_rel_se", "prior_rel_sd", "prior_rel_sd_friction"):
            if not getattr(self, key) > 0:
                raise ValueError(f"{key} must be > 0, got {getattr(self, key)}")
        if not self.zero_sd_counts >= 0:
            raise ValueError(f"zero_sd_counts must be >= 0, got {self.zero_sd_counts}")
        if not self.max_residual_ratio > 1:
            raise ValueError(f"max_residual_ratio must be > 1 (the residual of a fitting model "
                             f"is its noise floor), got {self.max_residual_ratio}")
        for name in self.names:
            idn.parameter(name)
        if self.per_arm_masses:
            missing = [n for n in ("inertia.proximal_mass", "inertia.distal_mass")
                       if n not in self.names]
            if missing:
                raise ValueError(f"per_arm_masses fits the proximal and distal masses per arm; "
                                 f"names lacks {missing}")
        return self

    def prior_sd(self, names, prior) -> np.ndarray:
        """The prior's standard deviation (n,) of each named candidate, SI."""
        out = []
        for name, value in zip(names, prior):
            p = candidate(name)
            if p.kind == "positive":
                out.append(self.prior_rel_sd * abs(value))
            else:
                out.append(self.prior_rel_sd_friction * max(abs(value), p.scale))
        return np.asarray(out)


def candidate(name: str) -> idn.Parameter:
    """A parameter of the model (`identification.parameter`) or a per-arm mass."""
    for p in idn.PER_ARM_MASSES:
        if p.name == name:
            return p
    return idn.parameter(name)


def true_values(plant: RobotParams, names, arm_mass_offsets=np.zeros(8)) -> np.ndarray:
    """The values (n,) of the candidates `names` in `plant`; a per-arm mass is the plant's
    plus its offset (kg, in the order of `identification.PER_ARM_MASSES`): what an
    identification of a log of `plant` should find."""
    out = []
    for name in names:
        p = candidate(name)
        if p in idn.PER_ARM_MASSES:
            out.append(float(np.asarray(getattr(plant.inertia, p.key)))
                       + arm_mass_offsets[idn.PER_ARM_MASSES.index(p)])
        else:
            out.append(float(idn.values_of(plant, [name])[0]))
    return np.asarray(out)


@dataclass
class Prepared:
    """One log, ready for the residual: the prefiltered samples of every cycle (also with the
    encoders and torques dithered by one step), the filter applied to the residual, and the
    cycles the fit uses."""

    source: str
    sha256: str
    data: idn.MotionData  # every cycle, prefiltered
    dithered: idn.MotionData  # the same, counts and per-mille torques dithered
    keep: np.ndarray  # indices of the thinned cycles the fit uses
    t_s: np.ndarray  # the log's times of those cycles
    filter_ba: tuple  # (b, a) of the parallel filter
    cycles: int
    delay_s: float  # the median delay applied to the torques
    delay_note: str  # where that delay came from
    speed: np.ndarray  # (N', 4) rad/s filtered arm speeds at the kept cycles
    speed_dithered: np.ndarray  # the same from the dithered log
    zero_shifted: tuple = ()  # per arm, the log with that arm's encoder one count higher
    slow: np.ndarray = None  # (N', 4) bool: the arm moves less than a count per cutoff period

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


def acting_torque(sent, t_s, delay_s, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The torque that acted, from the torque sent at each cycle (N, 4), which takes effect at
    t_s + delay_s (N,) and holds until the next one does (zero before the first). Returns
    (its mean over the cycle centred on each sample time (N, 4), its mean over each cycle
    [t_k, t_k+1) (N, 4)). With no delay these are the mean of commands k-1 and k, and command
    k itself."""
    sent = np.asarray(sent, np.float64)
    start = np.maximum.accumulate(np.asarray(t_s, np.float64) + np.asarray(delay_s, np.float64))
    cum = np.concatenate([np.zeros((1,) + sent.shape[1:]),
                          np.cumsum(sent[:-1] * np.diff(start)[:, None], axis=0)])

    def integral(x):  # of the acting torque from -inf to each x (N,), piecewise linear
        j = np.searchsorted(start, x, side="right") - 1
        jj = np.maximum(j, 0)
        return np.where((j >= 0)[:, None], cum[jj] + sent[jj] * (x - start[jj])[:, None], 0.0)

    t = np.asarray(t_s, np.float64)
    half = 0.5 * period_s
    centred = (integral(t + half) - integral(t - half)) / period_s
    held = (integral(t + period_s) - integral(t)) / period_s
    return centred, held


def log_delay(sig: Signals) -> tuple[np.ndarray, str]:
    """The delay (N,) s from each sample to its torque taking effect, and where it came from:
    the log's delay_s (SYNC to RPDO; a cycle without one takes the median) in a paced run. A
    lockstep run (meta paced false: the virtual robot steps its plant on the SYNCs, so the
    torque acts from its sample on) and a log without delay_s get zero."""
    n = sig.t_s.size
    paced = bool(np.asarray(sig.meta.get("paced", True)))
    finite = np.isfinite(sig.delay_s)
    if not paced:
        return np.zeros(n), "0 (lockstep run: the torque acts from its sample on)"
    if not finite.any():
        return np.zeros(n), "0 (the log has no delay_s; assumed to act at once)"
    median = float(np.median(sig.delay_s[finite]))
    delay = np.where(finite, sig.delay_s, median)
    return delay, (f"the log's delay_s, median {1e3 * median:.3f} ms, max "
                   f"{1e3 * float(delay.max()):.3f} ms")


class FullRate(NamedTuple):
    """One log at every cycle: the acting arm torque over each cycle (N, 4) and its filtered,
    sample-centred form, the filtered angles and their rates, poses and their derivatives, and
    which cycles are clear of filter edges and stale feedback."""

    t_s: np.ndarray
    period_s: float
    tau_held: np.ndarray
    tau: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    pose: np.ndarray
    pose_dot: np.ndarray
    pose_ddot: np.ndarray
    valid: np.ndarray
    delay_note: str
    delay_s: float


def full_rate(params: RobotParams, sig: Signals, opts: IdentifyOptions, dither=None,
              guess=None) -> FullRate:
    """The filtered and differentiated log at every cycle (see the module docstring).
    dither: (counts (N, 4), per mille (N, 4)) added to the encoders and the commands; guess:
    poses (N, 4) that start the FK (default: the controller's estimates in the log).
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
    drive = params.drive
    step = float(arm_nm_per_permille(drive.rated_torque, drive.belt_ratio))
    theta, permille = np.asarray(sig.theta), np.asarray(sig.torque_permille, np.float64)
    if dither is not None:
        count = 1.0 / float(counts_per_arm_rad(drive.counts_per_rev, drive.belt_ratio))
        theta, permille = theta + dither[0] * count, permille + dither[1]
    sent = applied_permille(permille, float(sig.meta.get("torque_slope_permille_per_s", 0.0)),
                            period) * step
    delay, note = log_delay(sig)
    tau, held = acting_torque(sent, t, delay, period)
    b, a = sps.butter(4, opts.prefilter_hz / (0.5 * fs))
    theta_f = sps.filtfilt(b, a, theta, axis=0)
    tau_f = sps.filtfilt(b, a, tau, axis=0)
    start = sig.pose if guess is None else guess
    if np.all(np.isfinite(start)):
        # the controller's own estimate of every cycle warm-starts a batched FK
        fk = forward_kinematics(params, theta_f, start, iterations=8, tol=1e-8)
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
    return FullRate(t, period, held, tau_f, theta_f, np.gradient(theta_f, period, axis=0),
                    pose, pose_dot, pose_ddot, valid, note, float(np.median(delay)))


def dither_of(sig: Signals, seed) -> tuple[np.ndarray, np.ndarray]:
    """(counts, per mille), each (N, 4) uniform in [-1/2, 1/2): one quantisation step of
    noise on the encoders and on the commands, seeded."""
    rng = np.random.default_rng(seed)
    shape = np.shape(sig.theta)
    return rng.uniform(-0.5, 0.5, shape), rng.uniform(-0.5, 0.5, shape)


def prepare(params: RobotParams, sig: Signals, opts: IdentifyOptions, index: int = 0
            ) -> Prepared:
    """Filtered, differentiated and thinned samples of one signal log, and the same log
    dithered by one quantisation step (seeded by opts.dither_seed and `index`). ValueError if
    the log is too short for the filter or FK fails on it."""
    fr = full_rate(params, sig, opts)
    fd = full_rate(params, sig, opts, dither=dither_of(sig, (opts.dither_seed, index)),
                   guess=fr.pose)
    thin = opts.decimate or max(1, int(round(0.5 / (fr.period_s * opts.cutoff_hz))))
    keep = np.flatnonzero(fr.valid)[::thin]
    if keep.size < 20:
        raise ValueError(f"{sig.source}: only {keep.size} usable samples after dropping "
                         f"stale feedback and filter edges")
    ba = sps.butter(4, opts.cutoff_hz / (0.5 / fr.period_s))
    part = Prepared(sig.source, sig.sha256,
                    idn.MotionData(fr.pose, fr.pose_dot, fr.pose_ddot, fr.tau),
                    idn.MotionData(fd.pose, fd.pose_dot, fd.pose_ddot, fd.tau),
                    keep, fr.t_s[keep], ba, fr.t_s.size, fr.delay_s, fr.delay_note,
                    np.zeros(0), np.zeros(0))
    part.speed = part.filtered(fr.theta_dot)
    part.speed_dithered = part.filtered(fd.theta_dot)
    count = 1.0 / float(counts_per_arm_rad(params.drive.counts_per_rev, params.drive.belt_ratio))
    part.slow = np.abs(fr.theta_dot[keep]) < count * opts.cutoff_hz
    # a constant offset passes the prefilter unchanged; the poses move by the task Jacobian's
    # column (linearised: smooth, where a second FK would add its own rounding, differentiated)
    jac = np.asarray(task_jacobian(params, fr.pose)[0])  # (N, 4, 4): dz / dtheta
    shifted = []
    for arm in range(4):
        pose = fr.pose + count * jac[:, :, arm]
        pose_dot = np.gradient(pose, fr.period_s, axis=0)
        shifted.append(idn.MotionData(pose, pose_dot, np.gradient(pose_dot, fr.period_s, axis=0),
                                      fr.tau))
    part.zero_shifted = tuple(shifted)
    return part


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
    that acted over each cycle (`identification.window_angles`). The filtered state comes from
    the first model, so every model starts each window at the same state."""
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


# ---------------------------------------------------------------- what the logs determine

#: Singular values below this fraction of the largest carry no usable information: they set
#: the numerical rank of the noise estimate.
RANK_RCOND = 1e-8
#: A combination of the parameters that are not identified is reported when the logs pin it
#: down to this fraction of its prior uncertainty or better.
COMBINATION_GAIN = 10.0
#: An arm whose RMS speed is below this many times the RMS speed its encoder quantisation
#: alone gives barely moves (a log of it says "too little motion").
MIN_SPEED_SNR = 10.0
#: Weight of the prior in the fit, relative to the largest singular value of the scaled
#: Jacobian (see `_fit_kept`).
RIDGE = 1e-6


def noise_level(jac_scaled, residual) -> float:
    """Noise standard deviation (the residual's unit) from the unbounded least-squares fit of
    every column of jac_scaled (m, n) to residual (m,): the RMS of what is left over m less
    the numerical rank. SVD, truncated at RANK_RCOND."""
    u, sv, _ = np.linalg.svd(jac_scaled, full_matrices=False)
    rank = int(np.sum(sv > RANK_RCOND * sv[0])) if sv.size and sv[0] > 0 else 0
    left = residual - u[:, :rank] @ (u[:, :rank].T @ residual)
    return float(np.linalg.norm(left) / np.sqrt(max(residual.size - rank, 1)))


def _inverse_gram(a):
    """(A^T A)^-1 of a (m, k) by its SVD, each direction regularised by 1e-12 of the mean
    squared singular value (a direction with no information gets an error of about 1e6 times
    the noise, and the others nothing), and (singular values, right singular vectors)."""
    _, sv, vt = np.linalg.svd(a, full_matrices=False)
    eps = 1e-12 * max(float(np.mean(sv ** 2)), 1e-300)
    return (vt.T / (sv ** 2 + eps)) @ vt, sv, vt


class ErrorBudget(NamedTuple):
    """Standard errors (n,) in the scaled units of `assess`, by cause: the noise, the priors of
    the candidates not fitted, the encoders' zeros, noise in the regressor; and their
    quadrature sum."""

    noise: np.ndarray
    prior: np.ndarray
    zero: np.ndarray
    regressor: np.ndarray

    @property
    def total(self) -> np.ndarray:
        return np.sqrt(self.noise ** 2 + self.prior ** 2 + self.zero ** 2 + self.regressor ** 2)


def error_budget(a, keep, sigma, x, sd, rho, zero_dr) -> tuple[ErrorBudget, np.ndarray]:
    """The errors of the kept candidates (mask keep (n,)) fitted with the others at their
    priors: a (m, n) the scaled Jacobian, sigma the noise, x (n,) the values, sd (n,) the
    priors' uncertainty, rho (n,) the regressor noise ratios (all scaled), zero_dr (z, m) the
    residual's change for one standard deviation of each encoder's zero. Returns (budget,
    with zeros off keep; the kept ones' covariance of noise, priors and zeros (k, k))."""
    n = a.shape[1]
    noise, prior, zero, reg = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    hinv, _, _ = _inverse_gram(a[:, keep])
    g = hinv @ (a[:, keep].T @ a[:, ~keep])  # what the fitted ones absorb of a frozen one
    cov_noise = sigma ** 2 * hinv
    cov_prior = (g * sd[~keep] ** 2) @ g.T
    shift = hinv @ (a[:, keep].T @ np.asarray(zero_dr).T)  # (k, z): what a zero moves
    cov_zero = shift @ shift.T
    noise[keep] = np.sqrt(np.diag(cov_noise))
    prior[keep] = np.sqrt(np.diag(cov_prior))
    zero[keep] = np.sqrt(np.diag(cov_zero))
    reg[keep] = (rho ** 2 * np.maximum(np.abs(x), sd))[keep]
    return ErrorBudget(noise, prior, zero, reg), cov_noise + cov_prior + cov_zero


class Assessment(NamedTuple):
    """What `assess` found: the identified mask, the values (scaled; priors where not
    identified), each candidate's error budget (of the final set where identified, of the set
    it was dropped from otherwise), its allowance max_rel_se max(|value|, floor), the kept
    ones' covariance, and the bounded fit."""

    keep: np.ndarray
    x: np.ndarray
    budget: ErrorBudget
    allowance: np.ndarray
    covariance: np.ndarray
    fit: "BoundedFit | None"
    no_information: np.ndarray  # (n,) bool: a column of zeros


def _fit_kept(a, r0, sigma, x0, lower, keep):
    """Bounded least squares of the kept candidates, the others at their priors (scaled)."""
    x = x0.copy()
    if not keep.any():
        return x, None
    # The residual is linear in every candidate, so r(x) = r0 + A (x - x0) exactly: min |r|
    # over the kept ones is min |A_K x_K - b|, in units of the noise.
    ak = a[:, keep] / sigma
    b = ak @ x0[keep] - r0 / sigma
    # rows pulling toward the prior, at RIDGE of the largest singular value: they pin the
    # directions without information (the selection passes through rank-deficient sets)
    # and move the others by about RIDGE^2 of their condition
    k = int(keep.sum())
    weight = RIDGE * float(np.linalg.norm(ak, 2))
    fit = bounded_lstsq(np.vstack([ak, weight * np.eye(k)]),
                        np.concatenate([b, weight * x0[keep]]), lower[keep])
    x[keep] = np.maximum(fit.x, lower[keep])
    return x, fit


def assess(a, da, r0, sigma, x0, sd, floor, lower, max_rel_se, zero_dr=None) -> Assessment:
    """Choose what the logs determine (module docstring), all in scaled units: a (m, n) the
    Jacobian of the residual r0 (m,) at the priors x0 (n,), da (m, n) its change under the
    dither, sd (n,) the priors' uncertainty, floor (n,), lower (n,) the bounds, zero_dr
    (z, m) the residual's change for one standard deviation of each encoder zero (None:
    exact zeros). Drops the candidate with the largest ratio of total error to allowance,
    one at a time, until every kept one is within its allowance."""
    zero_dr = np.zeros((0, a.shape[0])) if zero_dr is None else np.asarray(zero_dr)
    n = a.shape[1]
    norms = np.linalg.norm(a, axis=0)
    no_info = ~(norms > 1e-12 * max(float(norms.max()), 1e-300))
    rho = np.where(no_info, np.inf, np.linalg.norm(da, axis=0) / np.where(no_info, 1.0, norms))
    keep = ~no_info
    inf = np.full(n, np.inf)
    budget = ErrorBudget(np.where(no_info, np.inf, 0.0), np.zeros(n), np.zeros(n), np.zeros(n))
    noise, prior, zero, reg = (np.array(v) for v in budget)
    allowance = max_rel_se * np.maximum(np.abs(x0), floor)
    while True:
        x, fit = _fit_kept(a, r0, sigma, x0, lower, keep)
        if not keep.any():
            cov = np.zeros((0, 0))
            break
        b, cov = error_budget(a, keep, sigma, x, sd, rho, zero_dr)
        allow = max_rel_se * np.maximum(np.abs(x), floor)
        ratio = np.where(keep, b.total / allow, -inf)
        worst = int(np.argmax(ratio))
        for mine, theirs in zip((noise, prior, zero, reg), b):
            mine[keep] = theirs[keep]
        allowance[keep] = allow[keep]
        if ratio[worst] <= 1.0:
            break
        keep = keep.copy()
        keep[worst] = False
    x = np.where(keep, x, x0)
    return Assessment(keep, x, ErrorBudget(noise, prior, zero, reg), allowance, cov, fit,
                      no_info)


class Combination(NamedTuple):
    """sum_j coefficient_j value_j = value +- std_error, over parameters that are not
    identified alone: what the logs determine of them. Coefficients are scaled so the largest
    is 1."""

    names: tuple
    coefficients: np.ndarray
    value: float
    std_error: float

    def describe(self) -> str:
        terms = " ".join(f"{c:+.3g} {n}" for n, c in zip(self.names, self.coefficients)
                         if abs(c) >= 0.02)
        return f"{terms} = {self.value:.5g} +- {self.std_error:.2g}"


def determined_combinations(a, r_fit, sigma, sd, ref, prior, keep, names, zero_dr=None,
                            limit: int = 4) -> list[Combination]:
    """The combinations of the parameters not kept that the logs determine to 1 /
    COMBINATION_GAIN of their prior uncertainty or better, best first (at most `limit`): the
    singular directions of their regressor scaled by the priors' uncertainty, with the kept
    columns projected out. a (m, n) scaled Jacobian, r_fit (m,) the residual of the fit
    (those at their priors), sd (n,) scaled, ref (n,) SI per scaled unit, prior (n,) SI,
    zero_dr (z, m) as for `assess`: its part is in each combination's standard error."""
    drop = ~keep
    if not drop.any():
        return []
    zero_dr = np.zeros((0, a.shape[0])) if zero_dr is None else np.asarray(zero_dr)
    au, r, dz = a[:, drop], r_fit, zero_dr.T
    if keep.any():
        q, _ = np.linalg.qr(a[:, keep])
        au, r, dz = au - q @ (q.T @ au), r - q @ (q.T @ r), dz - q @ (q.T @ dz)
    w, sv, vt = np.linalg.svd(au * sd[drop] / sigma, full_matrices=False)
    sd_si = (sd * ref)[drop]
    out = []
    for k in range(min(limit, sv.size)):
        if not sv[k] >= COMBINATION_GAIN:
            break
        y = -(w[:, k] @ r) / sigma / sv[k]  # the data's value of v_k^T (p - prior) / sd
        y_zero = (w[:, k] @ dz) / sigma / sv[k]  # what each encoder zero moves it by
        c = vt[k] / sd_si
        scale = c[np.argmax(np.abs(c))]
        value = (y + c @ prior[drop]) / scale
        se = np.sqrt(1.0 / sv[k] ** 2 + float(y_zero @ y_zero)) / abs(scale)
        out.append(Combination(tuple(np.asarray(names)[drop]), c / scale, float(value),
                               float(se)))
    return out


# ---------------------------------------------------------------- fit and report

@dataclass
class Report:
    names: tuple  # candidate parameters
    prior: np.ndarray  # (n,)
    value: np.ndarray  # (n,) fitted where the errors allow (see `selected`), prior otherwise
    identifiable: np.ndarray  # (n,) bool: within its allowance and the fit passed the gate
    std_error: np.ndarray  # (n,) total standard error (noise, priors, regressor), SI; of a
    # parameter not kept, the one it was dropped for (inf: no information at all)
    rel_std_error: np.ndarray  # (n,) std_error over max(|value|, floor), the value as the
    # selection had it (of a parameter not kept, its fitted value when it was dropped): what
    # max_rel_se bounds
    correlation: np.ndarray  # (k, k) among the selected ones (noise, priors and zeros)
    singular_values: np.ndarray  # of the column-scaled Jacobian of the kept set
    directions: np.ndarray  # (k, k) right singular vectors, rows
    rms_prior_nm: float  # torque residual RMS with the prior
    rms_fit_nm: float  # with the identified values
    samples: int  # thinned samples used (4 residuals each)
    solver_iterations: int  # of the bounded least-squares solver (0: the unbounded solution
    # was within the bounds, or nothing to fit)
    solver: str  # how the fit ended, e.g. "converged (lsq_linear bvls, ...)"
    wall_s: float
    params: RobotParams = field(repr=False, default=None)
    selected: np.ndarray = None  # (n,) bool: within its allowance (before the gate)
    prior_sd: np.ndarray = None  # (n,) SI: the prior's stated uncertainty
    floor: np.ndarray = None  # (n,) SI
    errors: ErrorBudget = None  # SI, by cause
    no_information: np.ndarray = None  # (n,) bool
    combinations: list = field(default_factory=list)
    arm_rms_nm: np.ndarray = None  # (4,) per arm, the residual of every candidate fitted
    # (what the model can fit, identifiable or not)
    arm_floor_nm: np.ndarray = None  # (4,) the quantisation noise floor per arm
    max_residual_ratio: float = 3.0
    max_rel_se: float = 0.1
    arm_speed_snr: np.ndarray = None  # (4,) RMS arm speed over its quantisation noise
    delays: tuple = ()  # per log: where its torque delay came from
    notes: tuple = ()  # e.g. the per-arm masses' means written to the file

    @property
    def residual_ratio(self) -> np.ndarray:
        return self.arm_rms_nm / self.arm_floor_nm

    @property
    def fit_ok(self) -> bool:
        """The fit passed the gate: every arm's residual within max_residual_ratio of its floor."""
        return bool(np.all(self.residual_ratio <= self.max_residual_ratio))

    @property
    def ok(self) -> bool:
        """The logs were good enough: the fit passed the gate, every arm moved well above its
        quantisation noise and something was identified. A candidate the logs leave
        undetermined then keeps its prior, with a warning (`problems`), as in any fit."""
        return (self.fit_ok and bool(np.all(self.arm_speed_snr >= MIN_SPEED_SNR))
                and bool(self.identifiable.any()))

    def _why(self, j) -> str:
        if self.no_information[j]:
            return "no information in the logs"
        e = self.errors
        parts = {"noise": e.noise[j], "moves with the prior of others": e.prior[j],
                 "moves with the encoders' zeros": e.zero[j],
                 "its regressor is encoder noise": e.regressor[j]}
        return max(parts, key=parts.get)

    def problems(self) -> list[str]:
        """Why the logs were not good enough, one line each (empty when `ok`)."""
        out = []
        for i in np.flatnonzero(self.residual_ratio > self.max_residual_ratio):
            out.append(
                f"arm {i + 1}: the model fitted to the logs leaves "
                f"{1e3 * self.arm_rms_nm[i]:.3g} mN m RMS, "
                f"{self.residual_ratio[i]:.3g} x the noise floor {1e3 * self.arm_floor_nm[i]:.3g}"
                f" mN m that the encoder and torque quantisation imply (allowed "
                f"{self.max_residual_ratio:g} x): the model does not fit this arm. Likely "
                f"causes: an encoder zero offset on it (meta zero_offset_counts, homing), "
                f"per-arm differences of the masses (try per_arm_masses), a torque delay "
                f"the log does not state (delay_s), a payload whose centre of mass is off "
                f"the tool axis, friction the model lacks")
        if not self.fit_ok:
            out.append("no value is reported identified while the model does not fit")
        missing = [n for n, ok in zip(self.names, self.selected) if not ok]
        if missing:
            out.append(f"not identified (kept their priors): {', '.join(missing)}")
            slow = np.flatnonzero(self.arm_speed_snr < MIN_SPEED_SNR)
            if slow.size:
                out.append("too little motion: arm(s) "
                           + ", ".join(f"{i + 1} (speed {self.arm_speed_snr[i]:.2g} x its "
                                       f"quantisation noise)" for i in slow)
                           + f" barely move; {EXCITE_HINT}")
            else:
                out.append(f"the logs do not separate them; {EXCITE_HINT}, or a longer one")
        return out

    def table(self) -> str:
        lines = [f"{'parameter':<30}{'prior':>12}{'identified':>12}{'std err':>11}"
                 f"{'rel':>9}  status"]
        for j, name in enumerate(self.names):
            rel = (f"{100 * self.rel_std_error[j]:8.2f}%" if self.rel_std_error[j] < 10
                   else f"{'>1000%':>9}")
            se = (f"{self.std_error[j]:11.3g}" if np.isfinite(self.std_error[j])
                  else f"{'inf':>11}")
            if self.identifiable[j]:
                status = "identified"
            elif self.selected[j]:
                status = "fit rejected (see below)"
            else:
                status = f"not identified, kept prior: {self._why(j)}"
            lines.append(f"{name:<30}{self.prior[j]:12.5g}{self.value[j]:12.5g}{se}{rel}  "
                         f"{status}")
        lines.append(f"std err: the noise, the priors' stated uncertainty of what is not "
                     f"fitted, the encoders' zeros and the regressor's noise, in quadrature; "
                     f"rel: against max(|value|, floor), allowed {100 * self.max_rel_se:g} %")
        lines.append(f"torque residual RMS: {1e3 * self.rms_prior_nm:.3g} mN m with the prior, "
                     f"{1e3 * self.rms_fit_nm:.3g} mN m identified ({self.samples} samples x 4 "
                     f"arms; {self.solver})")
        lines.append("per arm, residual of every candidate fitted / noise floor (mN m): "
                     + ", ".join(
            f"{i + 1}: {1e3 * r:.3g} / {1e3 * f:.3g}"
            for i, (r, f) in enumerate(zip(self.arm_rms_nm, self.arm_floor_nm)))
                     + f" (allowed {self.max_residual_ratio:g} x)")
        for d in self.delays:
            lines.append(f"torque delay: {d}")
        ids = [n for n, ok in zip(self.names, self.selected) if ok]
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
        if self.combinations:
            lines.append("what the logs determine of the parameters not identified:")
            lines += [f"  {c.describe()}" for c in self.combinations]
        lines += list(self.notes)
        problems = self.problems()
        if problems:
            lines.append("NOT GOOD ENOUGH:")
            lines += [f"  {p}" for p in problems]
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
            "values": {n: float(self.value[j]) for j, n in enumerate(self.names)},
            "prior_sd": {n: float(self.prior_sd[j]) for j, n in enumerate(self.names)},
            "arm_fit_rms_nm": [float(x) for x in self.arm_rms_nm],
            "arm_noise_floor_nm": [float(x) for x in self.arm_floor_nm],
            "combinations": [c.describe() for c in self.combinations],
            "good_enough": self.ok,
            "problems": self.problems(),
        }


def _residual_and_jacobian(params, names, values, data):
    """(residual (m,), its Jacobian (m, n)) with respect to the physical values (n,)."""
    fn = lambda v: idn.torque_residual(params, names, v, data)  # noqa: E731
    jac = jax.jacfwd(fn)(values)
    return fn(values), jac


_residual_and_jacobian_jit = jax.jit(_residual_and_jacobian, static_argnums=(1,))
_residual_jit = jax.jit(idn.torque_residual, static_argnums=(1,))


def _on_device(data):
    return jax.tree_util.tree_map(jnp.asarray, data)


def _stacked(params, names, values, parts, dithered=False, per_arm=False):
    """Filtered residual (m,) and Jacobian (m, n) of all logs at their kept cycles, one log at
    a time (logs of one length share one compiled function); with per_arm also the
    Jacobian (m, 8) of the per-arm masses (`identification.PER_ARM_MASSES`)."""
    rs, js, ps = [], [], []
    for p in parts:
        data = _on_device(p.dithered if dithered else p.data)
        r, jac = _residual_and_jacobian_jit(params, names, jnp.asarray(values), data)
        rs.append(p.filtered(np.asarray(r).reshape(-1, 4)).reshape(-1))
        js.append(p.filtered(np.asarray(jac).reshape(-1, 4, len(names))).reshape(-1, len(names)))
        if per_arm:  # the residual's derivative is minus the torque per kg
            cols = -np.asarray(idn.per_arm_mass_torques_jit(params, data.pose, data.pose_dot,
                                                            data.pose_ddot))
            ps.append(p.filtered(cols).reshape(-1, cols.shape[-1]))
    return (np.concatenate(rs), np.concatenate(js),
            np.concatenate(ps) if per_arm else None)


def _residual_stacked(params, names, values, parts, shifted=None):
    """Filtered residual (m,) of all logs at their kept cycles (with arm `shifted`'s encoder
    one count higher, if given)."""
    return np.concatenate([
        p.filtered(np.asarray(_residual_jit(
            params, names, jnp.asarray(values),
            _on_device(p.data if shifted is None else p.zero_shifted[shifted]))).reshape(-1, 4)
        ).reshape(-1) for p in parts])


#: First-order optimality the bounded fit must reach: the largest KKT violation |a_j^T r|
#: relative to max_j |a_j| |b| (a cosine; rounding leaves about 1e-15).
LSQ_TOL = 1e-10
#: Active-set iterations the solver may take after its start (n <= 21 parameters).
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
    # solved on a / max column norm and b / |b|: the solver's tolerance (on the relative cost
    # change and on first-order optimality alike) is then LSQ_TOL for both
    col = max(float(np.max(np.linalg.norm(a, axis=0))), 1e-300)
    nb = max(float(np.linalg.norm(b)), 1e-300)
    res = lsq_linear(a / col, b / nb, bounds=(np.asarray(lower, np.float64) * col / nb, np.inf),
                     method="bvls", tol=LSQ_TOL,
                     max_iter=LSQ_MAX_ITER if max_iter is None else max_iter)
    optimality = float(res.optimality)
    if res.status <= 0 or not optimality <= LSQ_TOL:
        raise ValueError(f"the bounded least-squares fit did not converge ({res.message} "
                         f"after {res.nit} iterations, relative optimality {optimality:.2e}, "
                         f"needed {LSQ_TOL:g})")
    return BoundedFit(np.asarray(res.x) * nb / col, int(res.nit), optimality,
                      np.asarray(res.active_mask) != 0)


def encoder_zero_sd(parts, opts: IdentifyOptions) -> np.ndarray:
    """The standard deviation (4,) in counts of the constant error of each encoder over the
    logs: the zero's own (opts.zero_sd_counts) and the rounding of an arm that does not move.
    An arm that stays within a count over the residual filter's memory reads an unknown but
    constant fraction of a count (uniform, 1 / sqrt(12) counts), not noise; an arm that moves
    rounds differently every cycle. So the rounding counts with the share of the samples at
    which the arm moves less than a count per cutoff period."""
    slow = np.concatenate([p.slow for p in parts]).mean(axis=0)
    return np.sqrt(opts.zero_sd_counts ** 2 + slow ** 2 / 12.0)


def _per_arm_rms(r) -> np.ndarray:
    return np.sqrt(np.mean(np.square(np.asarray(r).reshape(-1, 4)), axis=0))


def _candidates(names, opts: IdentifyOptions) -> tuple:
    """The fitted candidates: `names`, with the proximal and distal masses per arm if asked."""
    if not opts.per_arm_masses:
        return tuple(names)
    scalar = ("inertia.proximal_mass", "inertia.distal_mass")
    return tuple(n for n in names if n not in scalar) + tuple(p.name for p in idn.PER_ARM_MASSES)


def _model_values(names, cands, cand_values) -> np.ndarray:
    """The model's parameter vector for `names` from the candidates' values: a per-arm mass
    enters its scalar field as the mean over the arms."""
    by_name = dict(zip(cands, cand_values))
    out = []
    for name in names:
        if name in by_name:
            out.append(by_name[name])
        else:
            key = name.split(".")[1]
            out.append(float(np.mean([by_name[p.name] for p in idn.PER_ARM_MASSES
                                      if p.key == key])))
    return np.asarray(out)


def _candidate_columns(names, cands, jac_model, per_arm) -> np.ndarray:
    """The Jacobian (m, len(cands)) of the candidates from the model's (m, len(names)) and
    the per-arm masses' (m, 8) or None. RuntimeError unless the per-arm columns add up to
    the model's mass columns (the bodies one at a time are the model)."""
    cols = {n: jac_model[:, j] for j, n in enumerate(names)}
    if per_arm is not None:
        for k, key in enumerate(("inertia.proximal_mass", "inertia.distal_mass")):
            total = cols[key]
            if not np.allclose(per_arm[:, 4 * k:4 * k + 4].sum(axis=1), total, rtol=1e-9,
                               atol=1e-9 * np.abs(total).max()):
                raise RuntimeError(f"the per-arm columns of {key} do not add up to the model's")
        cols.update({p.name: per_arm[:, j] for j, p in enumerate(idn.PER_ARM_MASSES)})
    return np.stack([cols[n] for n in cands], axis=1)


def _resolution_equivalent(jac, drive) -> np.ndarray:
    """Per candidate (n,), the value whose torque, on the arm it loads most, is the RMS of
    the drives' rounding to a per-mille step (step / sqrt(12)); jac (m, n), 4 arms per
    sample."""
    step = float(arm_nm_per_permille(drive.rated_torque, drive.belt_ratio))
    col_rms = np.sqrt(np.max(np.mean(jac.reshape(-1, 4, jac.shape[1]) ** 2, axis=0), axis=0))
    with np.errstate(divide="ignore"):
        return np.where(col_rms > 0, step / np.sqrt(12.0) / col_rms, np.inf)


def _zero_residuals(params, names, values, parts, zero_sd) -> np.ndarray:
    """(4, m): the residual's change at the model values (n,) when each arm's encoder reads
    zero_sd[arm] counts more (linear in the offset)."""
    base = _residual_stacked(params, names, values, parts)
    return np.stack([zero_sd[arm] * (_residual_stacked(params, names, values, parts,
                                                       shifted=arm) - base)
                     for arm in range(4)])


def _check_linear(params, names, parts, prior, value, r_prior, jac) -> None:
    """RuntimeError unless the model's residual at `value` is r_prior + jac (value - prior):
    the linear fit relies on it."""
    off = np.max(np.abs(_residual_stacked(params, names, value, parts)
                        - r_prior - jac @ (value - prior)))
    if not off <= 1e-9 + 1e-6 * np.max(np.abs(r_prior)):
        raise RuntimeError(f"the torque residual is not linear in the fitted parameters (off "
                           f"by {off:.3g} N m); the linear fit does not apply")


def identify(params: RobotParams, logs: list[Signals], opts: IdentifyOptions = IdentifyOptions()
             ) -> tuple[Report, list[Prepared]]:
    """Fit what the logs determine of `opts.names` (module docstring); `params` is the prior.
    Returns (Report with the identified RobotParams, the prepared logs). ValueError if a log
    is unusable or the fit does not converge."""
    opts.check()
    t0 = time.perf_counter()
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
    parts = [prepare(params, sig, opts, index=k) for k, sig in enumerate(logs)]
    names = tuple(opts.names)
    model_prior = idn.values_of(params, names)
    r_prior, jac_model, per_arm = _stacked(params, names, model_prior, parts,
                                           per_arm=opts.per_arm_masses)
    rd, jd_model, per_arm_d = _stacked(params, names, model_prior, parts, dithered=True,
                                       per_arm=opts.per_arm_masses)
    cands = _candidates(names, opts)
    jac, jac_d = (_candidate_columns(names, cands, j, pa)
                  for j, pa in ((jac_model, per_arm), (jd_model, per_arm_d)))
    prior = np.array([model_prior[names.index(n)] if n in names
                      else model_prior[names.index(f"inertia.{candidate(n).key}")]
                      for n in cands])
    ref = np.maximum(np.abs(prior), [candidate(n).scale for n in cands])
    sd = opts.prior_sd(cands, prior)
    lower = np.array([candidate(n).lower for n in cands])
    floor = np.minimum(_resolution_equivalent(jac, params.drive), sd)
    a, da = jac * ref, (jac_d - jac) * ref
    sigma = noise_level(a, r_prior)
    norms = np.linalg.norm(a, axis=0)
    # every candidate fitted (the priors where the logs say nothing): where the encoders'
    # zeros are judged, and what the gate asks of the model
    best, _ = _fit_kept(a, r_prior, sigma, prior / ref, lower / ref,
                        norms > 1e-12 * max(float(norms.max()), 1e-300))
    zero_dr = _zero_residuals(params, names, _model_values(names, cands, best * ref), parts,
                              encoder_zero_sd(parts, opts))
    found = assess(a, da, r_prior, sigma, prior / ref, sd / ref, floor / ref, lower / ref,
                   opts.max_rel_se, zero_dr)
    value = found.x * ref
    keep = found.keep
    r_fit = r_prior + jac @ (value - prior)
    model_value = _model_values(names, cands, value)
    _check_linear(params, names, parts, model_prior, model_value, r_prior, jac_model)
    # the gate asks whether the model can fit the logs at all: the residual of every
    # candidate fitted (identifiable or not), against the quantisation noise floor: what
    # one step of dither on the encoders and the commands changes in the residual at the
    # values reported
    r_best = r_prior + a @ (best - prior / ref)
    floor_r = (rd - r_prior) + (jac_d - jac) @ (value - prior)
    # with the constant rounding of the arms that do not move, which is not noise
    arm_floor = np.sqrt(_per_arm_rms(floor_r) ** 2
                        + sum(_per_arm_rms(dr) ** 2 for dr in zero_dr))
    arm_rms = _per_arm_rms(r_best)
    k = int(keep.sum())
    corr = np.zeros((k, k))
    sv, vt = np.zeros(k), np.zeros((k, k))
    if k:
        _, sv, vt = _inverse_gram(a[:, keep])
        d = np.sqrt(np.diag(found.covariance))
        corr = found.covariance / np.outer(d, d)
    errors = ErrorBudget(*(e * ref for e in found.budget))
    se = errors.total
    rel = se * opts.max_rel_se / (found.allowance * ref)  # as the selection judged it
    speed = np.concatenate([p.speed for p in parts])
    speed_noise = np.concatenate([p.speed_dithered - p.speed for p in parts])
    snr = _per_arm_rms(speed) / np.maximum(_per_arm_rms(speed_noise), 1e-300)
    combos = determined_combinations(a, r_fit, sigma, sd / ref, ref, prior, keep, cands,
                                     zero_dr)
    notes = ()
    if opts.per_arm_masses:
        notes = (f"per-arm masses: the parameter file holds one proximal and one distal mass; "
                 f"written their means over the arms (proximal "
                 f"{model_value[names.index('inertia.proximal_mass')]:.5g} kg, distal "
                 f"{model_value[names.index('inertia.distal_mass')]:.5g} kg)",)
    identified = rj.validate_params(jax.tree_util.tree_map(
        np.asarray, idn.with_values(params, names, jnp.asarray(model_value))))
    fit = found.fit
    report = Report(
        cands, prior, value, np.zeros(len(cands), bool), se, rel, corr, sv, vt,
        float(np.sqrt(np.mean(r_prior ** 2))), float(np.sqrt(np.mean(r_fit ** 2))),
        r_prior.size // 4,
        0 if fit is None else fit.iterations, "nothing to fit" if fit is None else fit.summary(),
        0.0, identified, selected=keep, prior_sd=sd, floor=floor, errors=errors,
        no_information=found.no_information, combinations=combos, arm_rms_nm=arm_rms,
        arm_floor_nm=arm_floor, max_residual_ratio=opts.max_residual_ratio,
        max_rel_se=opts.max_rel_se, arm_speed_snr=snr,
        delays=tuple(f"{Path(p.source).name}: {p.delay_note}" for p in parts), notes=notes)
    report.identifiable = keep & report.fit_ok
    if not report.fit_ok:  # a model that does not fit determines no combination either
        report.combinations = []
    report.wall_s = time.perf_counter() - t0
    return report, parts


def predicted_torques(params: RobotParams, part: Prepared) -> np.ndarray:
    """Model torques (N', 4) N m on a prepared log, through the parallel filter at the kept
    cycles: what `Prepared.tau` is compared with."""
    d = part.data
    return part.filtered(np.asarray(idn.arm_torques(params, *(jnp.asarray(x) for x in d[:3]))))


# ---------------------------------------------------------------- the command

class NotGoodEnough(ValueError):
    """The logs did not determine every candidate, or the model does not fit them: nothing
    was written (`run_identify(write_anyway=True)` writes anyway)."""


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
                 plots: Path | None = None, opts: IdentifyOptions = IdentifyOptions(),
                 write_anyway: bool = False) -> Report:
    """Read the logs, identify, print the report, and write `out` (ragnar-params/1 with
    [provenance]) and, if asked, the plots into the folder `plots`. Both outputs are checked
    for writability before any work, and nothing is written unless everything before
    succeeded (the plots are staged and replace their namesakes only at the end). When the
    logs were not good enough (`Report.ok`) it raises NotGoodEnough and writes nothing,
    unless `write_anyway` (the file then keeps the priors of what was not identified, and its
    provenance lists the problems)."""
    out = Path(out)
    check_writable_file(out)
    with contextlib.ExitStack() as stack:
        stage = None if plots is None else stack.enter_context(staged_output(plots))
        logs = [load_signals(p, drive=prior.drive) for p in signal_paths]
        report, parts = identify(prior, logs, opts)
        print(report.table())
        if report.ok:
            for line in report.problems():
                print(f"ragnar identify: warning: {line}", file=sys.stderr)
        elif not write_anyway:
            raise NotGoodEnough("the logs were not good enough to identify the robot: "
                                + "; ".join(report.problems())
                                + ". Nothing was written (write anyway: --write-anyway)")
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
    if not report.ok:
        print("written anyway (write_anyway): the logs were not good enough, see above")
    print(f"wrote {out}")
    return report
