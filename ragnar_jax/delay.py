"""The runner's estimate of the loop delay it compensates (tau_c), from the delay it measures.

Each cycle the runner measures the time from its SYNC to the torque RPDOs (`hil.loop`: how
old the encoder sample is when its torque goes out) and adds the part of the loop's delay it
cannot see (`unseen_delay_s`). The estimate is the median of the last `window_cycles` of
those delays (late frames and jitter do not move it), clamped to the delays the gains or plan
were verified for, and changing by at most `slew_rate` seconds of delay per second (a step of
the bus delay never kicks the arm). `DelayEstimator` is two pure functions, optax-style:
`init(prior_s) -> state` and `update(state, measured_s) -> (state, estimate_s)`, plain Python
floats in microseconds per cycle for the runner's loop; `stream` is the same estimator over a
(T,) or (B, T) array of measurements, equal to the scalar one value for value, for the
simulations that verify a design with the estimate the runner will form. numpy only: the
runner's loop imports it without JAX.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

#: Cycles in the running median: 51 cycles (0.1 s at 2 ms) outvote a burst of 25 late frames.
WINDOW_CYCLES = 51
#: The largest change of the estimate, s of delay per s: a 1 ms step of the bus delay is
#: followed in 0.2 s; at 2 ms a cycle that is 10 us of tau_c, 15 um of a reference moving at
#: 1.5 m/s (`tracking`: the plan is read at t - tau_c).
SLEW_RATE = 5e-3
#: The loop's delay the runner cannot measure (s), added to SYNC -> torque RPDO: the RPDOs'
#: own time on the bus after they leave the host (four 2-byte frames, about 0.25 ms at 1 Mbit/s)
#: and the drive's wait for its next internal cycle to apply the torque (about half of an
#: assumed 1 ms cycle; the PD4-C's is not stated here): 0.5 ms. The virtual drives differ:
#: in real time they sample the plant and apply a torque on 1 ms ticks (about one tick unseen);
#: in lockstep their plant time does not move while the host computes, so the true delay is 0
#: and the measured one overstates it by the host's compute time.
UNSEEN_DELAY_S = 0.5e-3
#: How far the estimate may be off the actual delay in steady state (s): what `ragnar tune` and
#: `ragnar plan` verify with (tau_c = actual +- this, clamped to the verified delays), and what
#: a measurement on the robot must stay within (tests/test_delay.py measures the estimator on
#: streams with +-0.3 ms jitter and late frames: after settling about 0.15 ms off a constant
#: delay or a step, 0.3 ms behind a ramp at 80 % of the slew rate).
ESTIMATE_ERROR_S = 0.5e-3
#: The uniform jitter (+- s) of the measured delay in the verification's wandering runs: the
#: estimator sees it every cycle, the plant a smooth delay (the drives latch the encoders on
#: the SYNC's regular schedule; the torque's jitter in time is a second-order effect).
WANDER_JITTER_S = 0.25e-3


@dataclass(frozen=True)
class EstimatorConfig:
    """A runner's delay estimator: control period (s), the verified delays' range [lower_s,
    upper_s] it clamps to, the median's window (odd, cycles), the slew rate (s of delay per s)
    and the unseen delay added to every measurement (s)."""

    period_s: float
    lower_s: float
    upper_s: float
    window_cycles: int = WINDOW_CYCLES
    slew_rate: float = SLEW_RATE
    unseen_delay_s: float = UNSEEN_DELAY_S

    def check(self) -> "EstimatorConfig":
        finite = lambda v: isinstance(v, (int, float)) and math.isfinite(v)  # noqa: E731
        if not (finite(self.period_s) and self.period_s > 0):
            raise ValueError(f"delay estimator: period_s must be > 0 s, got {self.period_s!r}")
        if not (finite(self.lower_s) and finite(self.upper_s)
                and 0 <= self.lower_s <= self.upper_s):
            raise ValueError(f"delay estimator: need 0 <= lower_s <= upper_s (the verified delays, "
                             f"s), got {self.lower_s!r}, {self.upper_s!r}")
        window = self.window_cycles
        if isinstance(window, bool) or not isinstance(window, int) or window < 1 or window % 2 == 0:
            raise ValueError(f"delay estimator: window_cycles must be an odd number of cycles >= 1 "
                             f"(its median is one of them), got {window!r}")
        if not (finite(self.slew_rate) and self.slew_rate > 0):
            raise ValueError(f"delay estimator: slew_rate must be > 0 s per s, got "
                             f"{self.slew_rate!r}")
        if not (finite(self.unseen_delay_s) and self.unseen_delay_s >= 0):
            raise ValueError(f"delay estimator: unseen_delay_s must be a delay >= 0 s, got "
                             f"{self.unseen_delay_s!r}")
        return self

    @property
    def max_step_s(self) -> float:
        """The largest change of the estimate in one cycle (s)."""
        return self.slew_rate * self.period_s


class EstimatorState(NamedTuple):
    """The last loop delays (measured + unseen, s; at most window_cycles), oldest first and
    sorted, and the estimate (s)."""

    window: tuple
    ordered: tuple
    estimate: float


class DelayEstimator:
    """The running median of the loop delay, clamped to the verified range and slew-limited.

    Until its window is full (the first window_cycles measurements: 0.1 s at 2 ms) the
    estimate is the median of what was measured, unlimited, so a late first frame is outvoted
    at once; the run starts at rest, where tau_c acts on nothing (the prediction z_hat + tau_c
    z_dot_hat and a held reference do not move). From then on it moves by at most slew_rate.
    """

    def __init__(self, config: EstimatorConfig):
        self.config = config.check()
        # plain floats read every cycle (attribute look-ups, not properties)
        self._lo, self._hi = float(config.lower_s), float(config.upper_s)
        self._step, self._unseen = float(config.max_step_s), float(config.unseen_delay_s)
        self._n = int(config.window_cycles)

    def init(self, prior_s: float) -> EstimatorState:
        """The state before any measurement: an empty window and the estimate `prior_s`
        (clamped), what the first cycle compensates (e.g. the file's compensated_delay_s)."""
        prior = float(prior_s)
        if not math.isfinite(prior):
            raise ValueError(f"delay estimator: the prior delay must be finite, got {prior_s!r}")
        return EstimatorState((), (), min(max(prior, self._lo), self._hi))

    def update(self, state: EstimatorState, measured_s: float) -> tuple[EstimatorState, float]:
        """One cycle's measured delay (s, SYNC -> torque RPDO) in: (the new state, the estimate
        to compensate from the next cycle on, s). A missing measurement (NaN) leaves the state
        as it was."""
        loop = float(measured_s) + self._unseen
        if loop != loop or loop in (math.inf, -math.inf):
            return state, state.estimate
        window, ordered, estimate = state
        full = len(window) == self._n
        if full:  # drop the oldest
            i = bisect_left(ordered, window[0])
            ordered, window = ordered[:i] + ordered[i + 1:], window[1:]
        j = bisect_right(ordered, loop)
        ordered = ordered[:j] + (loop,) + ordered[j:]
        lo, hi, step = self._lo, self._hi, self._step
        target = min(max(ordered[(len(ordered) - 1) // 2], lo), hi)  # the lower median
        if len(ordered) == self._n:
            estimate = min(max(estimate + min(max(target - estimate, -step), step), lo), hi)
        else:
            estimate = target
        return EstimatorState(window + (loop,), ordered, estimate), estimate

    def stream(self, measured, prior=None) -> np.ndarray:
        """The estimates after each of a stream of measured delays (s), (T,) or (B, T), as
        `update` forms them from `init(prior)` (default: each row's first measurement); numpy
        float64, the same values as the scalar functions."""
        c = self.config
        m = np.asarray(measured, dtype=np.float64)
        if m.ndim not in (1, 2) or m.shape[-1] < 1:
            raise ValueError(f"delay estimator: expected a (T,) or (B, T) stream of delays, got "
                             f"shape {m.shape}")
        rows = np.atleast_2d(m)
        b, n = rows.shape[0], self._n
        start = (rows[:, 0] if prior is None
                 else np.broadcast_to(np.asarray(prior, np.float64), (b,)))
        if not np.all(np.isfinite(start)):
            raise ValueError("delay estimator: the prior delay (default: the first measurement) "
                             "must be finite")
        clamp = lambda x: np.minimum(np.maximum(x, self._lo), self._hi)  # noqa: E731
        ring = np.full((b, n), np.inf)  # empty slots sort last: the median of what was measured
        count = np.zeros(b, dtype=np.int64)
        head = np.zeros(b, dtype=np.int64)  # the oldest slot, next to be replaced
        estimate = clamp(start)
        out = np.empty_like(rows)
        lanes = np.arange(b)
        step = self._step
        for t in range(rows.shape[1]):
            x = rows[:, t]
            ok = np.isfinite(x)
            ring[lanes[ok], head[ok]] = x[ok] + self._unseen
            head = np.where(ok, (head + 1) % n, head)
            count = np.where(ok, np.minimum(count + 1, n), count)
            target = clamp(np.sort(ring, axis=1)[lanes, np.maximum(count - 1, 0) // 2])
            moved = clamp(estimate + np.minimum(np.maximum(target - estimate, -step), step))
            estimate = np.where(ok, np.where(count == n, moved, target), estimate)
            out[:, t] = estimate
        return out.reshape(m.shape)

    def in_force(self, loop_delays, history: int) -> np.ndarray:
        """The tau_c each cycle runs with, from a stream of true loop delays (s, (..., history
        + T)): the runner measures each one less the unseen part, after its torque went out,
        so cycle k runs with the estimate of the cycles before it; the first `history`
        cycles fill the window (the runner was running before). Returns (..., T)."""
        loop = np.asarray(loop_delays, dtype=np.float64)
        if not 1 <= history < loop.shape[-1]:
            raise ValueError(f"delay estimator: history must be 1 .. {loop.shape[-1] - 1} cycles, "
                             f"got {history}")
        est = self.stream(loop - self.config.unseen_delay_s)
        return est[..., history - 1:-1]


@dataclass(frozen=True)
class DelayEstimate:
    """What a gains or plan file states of the runner's delay estimate ([controller]
    compensated_delay = "measured"): its median window (cycles), slew rate (s/s), the unseen
    delay it adds (s) and the error (s) the design was verified with (tau_c = actual +- it)."""

    window_cycles: int = WINDOW_CYCLES
    slew_rate: float = SLEW_RATE
    unseen_delay_s: float = UNSEEN_DELAY_S
    error_s: float = ESTIMATE_ERROR_S

    @classmethod
    def stated(cls, compensated_delay: str, unseen_delay_s: float,
               error_s: float) -> "DelayEstimate | None":
        """What a spec's compensated_delay ("measured" or "fixed") and its two numbers make a
        file state: the checked estimate, or None where the runner compensates a fixed delay."""
        if compensated_delay != "measured":
            return None
        return cls(unseen_delay_s=unseen_delay_s, error_s=error_s).check()

    def check(self) -> "DelayEstimate":
        self.config(1.0, (0.0,))  # the estimator's own checks
        if not (isinstance(self.error_s, (int, float)) and math.isfinite(self.error_s)
                and self.error_s >= 0):
            raise ValueError(f"delay estimate: error_s must be a delay >= 0 s, got "
                             f"{self.error_s!r}")
        return self

    def config(self, period_s: float, delays_s) -> EstimatorConfig:
        """The estimator a runner builds from the file: its control period, the range of its
        verified delays (validity.delays_s)."""
        d = [float(x) for x in delays_s]
        if not d:
            raise ValueError("delay estimate: the verified delays must not be empty")
        return EstimatorConfig(float(period_s), min(d), max(d), self.window_cycles,
                               float(self.slew_rate), float(self.unseen_delay_s)).check()

    def estimator(self, period_s: float, delays_s) -> DelayEstimator:
        return DelayEstimator(self.config(period_s, delays_s))


def wandering_delay(lower_s: float, upper_s: float, start_s: float, upward: bool, rate: float,
                    period_s: float, cycles: int, first_cycle: int = 0, jitter_s: float = 0.0,
                    seed=0) -> np.ndarray:
    """A loop delay that wanders over [lower_s, upper_s] as a triangle wave at `rate` s per s,
    at start_s (moving upward or not) at cycle 0, plus uniform +- jitter_s each cycle (seeded),
    kept within the range: (cycles,) s for cycles first_cycle, first_cycle + 1, ... (a negative
    first_cycle gives the history before cycle 0, `DelayEstimator.in_force`)."""
    if not 0 <= lower_s <= start_s <= upper_s:
        raise ValueError(f"wandering delay: need 0 <= lower <= start <= upper, got {lower_s}, "
                         f"{start_s}, {upper_s}")
    span = upper_s - lower_s
    t = (first_cycle + np.arange(cycles)) * period_s
    if span > 0:
        u0 = (start_s - lower_s) if upward else 2 * span - (start_s - lower_s)
        w = np.mod(u0 + rate * t, 2 * span)
        base = lower_s + np.where(w <= span, w, 2 * span - w)
    else:
        base = np.full(cycles, float(lower_s))
    noise = np.random.default_rng(seed).uniform(-jitter_s, jitter_s, cycles) if jitter_s else 0.0
    return np.clip(base + noise, lower_s, upper_s)
