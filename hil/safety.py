"""Safety checks run every cycle. Each returns None (fine) or a reason string (trip).

Checks are pure functions of what the caller hands in, or small classes whose state is explicit
(``missed``, ``last_counts``, ``last_s``). ``Safety`` bundles them for the loop; every trip ends
the run with zero torque, quick stop and disable (see ``loop``). They run every cycle on four
values each, so they loop over Python lists (``tolist``): a numpy call on a (4,) array costs
more than the arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from hil.cia402 import OPERATION_ENABLED, SW_FAULT_BIT, describe_statusword, state_of
from hil.objects import NMT_STATE_OPERATIONAL
from hil.units import DriveUnits, arm_torque_to_permille, int32_diff


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box of validated poses [x, y, z, phi] (m, m, m, rad)."""

    lo: tuple[float, float, float, float]
    hi: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        if len(self.lo) != 4 or len(self.hi) != 4 or not all(a < b for a, b in zip(self.lo, self.hi)):
            raise ValueError(f"workspace box needs lo < hi on 4 axes, got lo={self.lo} hi={self.hi}")


@dataclass(frozen=True)
class SafetyConfig:
    torque_limit_permille: int = 1000  # software clamp; at most the drive's 0x6072
    watchdog_s: float = 0.005  # longest allowed time between two SYNCs (paced runs)
    max_missed_tpdo_cycles: int = 3  # consecutive cycles without a drive's TPDO1
    heartbeat_timeout_s: float = 0.35
    max_arm_speed_rad_s: float = 30.0  # an encoder step beyond this speed is a jump
    # A stuck encoder: a drive's position on one count for at least stuck_cycles fresh samples and
    # longer than a reversal allows after its motion before, while each of the other three arms
    # moved, together at least stuck_others_counts (see StuckEncoderMonitor).
    stuck_cycles: int = 3
    stuck_others_counts: int = 12
    workspace: WorkspaceBox | None = None
    # The gains file's singularity margins: the estimate's serial or parallel measure below its
    # margin trips (0: that measure is not checked).
    serial_margin: float = 0.0
    parallel_margin: float = 0.0
    # Paced runs: the delay the loop has (SYNC to the torque's RPDO). Its median over the last
    # delay_window_cycles cycles outside delay_range_s (the verified delays, min and max) trips;
    # more than delay_warn_s from compensated_delay_s is a warning. None: not checked.
    delay_range_s: tuple[float, float] | None = None
    compensated_delay_s: float | None = None
    delay_window_cycles: int = 101
    delay_warn_s: float = 0.005
    # A streamed reference (``ragnar hil --plan``): |z_hat - z_ref| beyond this bound on any axis
    # (m, m, m, rad; phi wrapped) trips. None: not checked (a held pose has no tracking error bound).
    tracking_bound: tuple[float, float, float, float] | None = None
    # The model's check of the encoders (see ModelCheck): an arm whose count stood still for at
    # least model_still_cycles while the model, the torques sent and the other arms put it more
    # than model_factor times the quantisation bound away, and at least model_floor_counts, trips
    # naming the node (model_factor 0: off).
    model_factor: float = 2.0
    model_floor_counts: float = 3.0
    model_still_cycles: int = 3

    def __post_init__(self) -> None:
        if not 0 < self.torque_limit_permille <= 0x7FFF:
            raise ValueError(f"torque_limit_permille must be in 1..32767, got {self.torque_limit_permille}")
        if self.watchdog_s <= 0 or self.heartbeat_timeout_s <= 0 or self.max_arm_speed_rad_s <= 0:
            raise ValueError("watchdog_s, heartbeat_timeout_s and max_arm_speed_rad_s must be positive")
        if self.max_missed_tpdo_cycles < 0:
            raise ValueError("max_missed_tpdo_cycles must be >= 0")
        if self.stuck_cycles < 2 or self.stuck_others_counts < 1:
            raise ValueError(f"stuck_cycles must be >= 2 and stuck_others_counts >= 1, got {self.stuck_cycles} and "
                             f"{self.stuck_others_counts}")
        for name in ("serial_margin", "parallel_margin"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ValueError(f"{name} must be a singularity measure in [0, 1) (0: not checked), got {value}")
        if self.delay_range_s is not None:
            lo, hi = self.delay_range_s
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"delay_range_s must be (min, max) delays with 0 <= min <= max, got "
                                 f"{self.delay_range_s}")
        if self.compensated_delay_s is not None and not (np.isfinite(self.compensated_delay_s)
                                                         and self.compensated_delay_s >= 0):
            raise ValueError(f"compensated_delay_s must be a delay >= 0 s, got {self.compensated_delay_s}")
        if self.tracking_bound is not None and not (
                len(self.tracking_bound) == 4 and all(math.isfinite(b) and b > 0 for b in self.tracking_bound)):
            raise ValueError(f"tracking_bound must be 4 bounds > 0 (x, y, z m, phi rad), got {self.tracking_bound}")
        if not (math.isfinite(self.model_factor) and (self.model_factor == 0 or self.model_factor >= 1)):
            raise ValueError(f"model_factor must be 0 (off) or a factor >= 1 on the quantisation bound, got "
                             f"{self.model_factor}")
        floor_ok = math.isfinite(self.model_floor_counts) and self.model_floor_counts >= 0
        if self.model_still_cycles < 1 or not floor_ok:
            raise ValueError(f"model_still_cycles must be >= 1 and model_floor_counts a count >= 0, got "
                             f"{self.model_still_cycles} and {self.model_floor_counts}")
        if self.delay_window_cycles < 1 or not self.delay_warn_s > 0:
            raise ValueError(f"delay_window_cycles must be >= 1 and delay_warn_s > 0, got {self.delay_window_cycles} "
                             f"and {self.delay_warn_s}")


# ---- pure checks ----------------------------------------------------------------------------


def clamp_torque(tau_arm_nm: np.ndarray, limit_permille: int, units: DriveUnits) -> tuple[np.ndarray, str | None]:
    """Arm torques (4,) N·m -> (per mille sent, reason). A non-finite torque trips and sends 0."""
    tau_arm_nm = np.asarray(tau_arm_nm, dtype=np.float64)
    if tau_arm_nm.shape != (4,) or not np.all(np.isfinite(tau_arm_nm)):
        return np.zeros(4, np.int64), f"controller returned an unusable torque {tau_arm_nm!r}"
    return arm_torque_to_permille(tau_arm_nm, limit_permille, units), None


def _values(x) -> list:
    return x.tolist() if isinstance(x, np.ndarray) else list(x)


def check_statusword(node_ids: Sequence[int], statusword: np.ndarray, expected_state: str) -> str | None:
    """Fault bit set, or the drive left the state the loop runs in."""
    for node_id, sw in zip(node_ids, _values(statusword)):
        sw = int(sw)
        if sw & SW_FAULT_BIT:
            return f"node {node_id}: statusword fault bit set, {describe_statusword(sw)}"
        if state_of(sw) != expected_state:
            return f"node {node_id}: left {expected_state}, statusword {describe_statusword(sw)}"
    return None


def check_statusword_age(node_ids: Sequence[int], age_s: np.ndarray, max_age_s: float) -> str | None:
    """No statusword (TPDO2 or SDO) for longer than ``max_age_s``: the drive's state is unknown."""
    for node_id, age in zip(node_ids, _values(age_s)):
        if not age <= max_age_s:
            return f"node {node_id}: no statusword for {1e3 * age:.1f} ms (limit {1e3 * max_age_s:.1f} ms)"
    return None


def check_emcy(emcy: Sequence[tuple[int, int, int]]) -> str | None:
    """Any EMCY other than 'error reset' (code 0x00xx) trips."""
    for node_id, code, register in emcy:
        if code & 0xFF00:
            return f"node {node_id}: EMCY error code 0x{code:04X}, error register 0x{register:02X}"
    return None


def check_heartbeat(node_ids: Sequence[int], age_s: np.ndarray, nmt_state: np.ndarray, timeout_s: float,
                    bootups: Sequence[int] = ()) -> str | None:
    """Heartbeat older than ``timeout_s``, a drive no longer NMT operational, or a boot-up."""
    if bootups:
        return f"node {bootups[0]}: boot-up message (the drive restarted)"
    for node_id, age, state in zip(node_ids, _values(age_s), _values(nmt_state)):
        if not age <= timeout_s:
            return f"node {node_id}: no heartbeat for {age:.3f} s (limit {timeout_s:g} s)"
        if state != NMT_STATE_OPERATIONAL:
            return f"node {node_id}: heartbeat reports NMT state 0x{int(state):02X}, not operational (0x05)"
    return None


def check_workspace(pose: np.ndarray, box: WorkspaceBox) -> str | None:
    """Pose (4,) [x, y, z, phi] outside the validated box, or not finite."""
    pose = np.asarray(pose, dtype=np.float64)
    values = pose.tolist()
    if pose.shape != (4,) or not all(math.isfinite(v) for v in values):
        return f"pose estimate unusable: {pose!r}"
    for name, value, lo, hi in zip(("x", "y", "z", "phi"), values, box.lo, box.hi):
        if not lo <= value <= hi:
            return f"pose {name} = {value:.4f} outside the validated workspace [{lo:g}, {hi:g}]"
    return None


SINGULARITY_MEASURES = ("serial", "parallel")


def check_singularity(measures, serial_margin: float, parallel_margin: float, pose=None) -> str | None:
    """The estimate's (serial, parallel) singularity measures (2,) against the margins (0: off);
    a measure below its margin, or not finite, trips, naming the measure, its value, the margin
    and the pose."""
    for name, value, margin in zip(SINGULARITY_MEASURES, _values(measures), (serial_margin, parallel_margin)):
        if margin > 0 and not value >= margin:
            at = "" if pose is None else f" at pose {(np.round(np.asarray(pose, dtype=np.float64), 4) + 0.0).tolist()}"
            return (f"{name} singularity measure {float(value):.4f} below the gains file's margin {margin:g}{at} "
                    "(the gains were verified only above it)")
    return None


AXES = ("x", "y", "z", "phi")


def check_tracking(pose, reference, bound) -> str | None:
    """|z_hat - z_ref| (4,) against ``bound`` (4,) m, m, m, rad, per axis (phi wrapped to
    (-pi, pi]); a larger error, or a non-finite one, trips naming the axis, the error, the bound
    and both poses."""
    errors = [p - r for p, r in zip(_values(pose), _values(reference))]
    errors[3] = math.remainder(errors[3], 2.0 * math.pi) if math.isfinite(errors[3]) else errors[3]
    for name, error, limit in zip(AXES, errors, bound):
        if not abs(error) <= limit:
            unit, scale = ("mrad", 1e3) if name == "phi" else ("mm", 1e3)
            rounded = lambda v: (np.round(np.asarray(v, dtype=np.float64), 4) + 0.0).tolist()  # noqa: E731
            return (f"tracking error {name} {scale * error:+.2f} {unit} beyond the bound {scale * limit:g} {unit} "
                    f"(estimate {rounded(pose)}, reference {rounded(reference)})")
    return None


# ---- checks with state ----------------------------------------------------------------------


@dataclass
class Watchdog:
    """The time between two cycle starts must not exceed ``max_interval_s``."""

    max_interval_s: float
    last_s: float | None = None

    def check(self, now_s: float) -> str | None:
        last, self.last_s = self.last_s, now_s
        if last is not None and now_s - last > self.max_interval_s:
            return f"loop watchdog: {1e3 * (now_s - last):.2f} ms between cycles (limit {1e3 * self.max_interval_s:g} ms)"
        return None


@dataclass
class TpdoMonitor:
    """Counts consecutive cycles without a drive's position TPDO."""

    node_ids: tuple[int, ...]
    max_missed: int

    missed: list[int] = field(init=False)

    def __post_init__(self) -> None:
        self.missed = [0] * len(self.node_ids)

    def check(self, fresh: np.ndarray) -> str | None:
        self.missed = [0 if f else m + 1 for f, m in zip(_values(fresh), self.missed)]
        worst = max(self.missed)
        if worst > self.max_missed:
            node = self.node_ids[self.missed.index(worst)]
            return f"node {node}: no position TPDO for {worst} cycles (limit {self.max_missed})"
        return None


@dataclass
class EncoderJumpMonitor:
    """A position step (modulo 2^32) larger than ``max_step_counts`` per elapsed cycle trips."""

    node_ids: tuple[int, ...]
    max_step_counts: float
    last_counts: list[int] | None = None  # each drive's last fresh position
    cycles_since: list[int] | None = None  # cycles since it

    @staticmethod
    def step_limit_counts(max_arm_speed_rad_s: float, period_s: float, units: DriveUnits) -> float:
        return max_arm_speed_rad_s * period_s * units.counts_per_arm_rad()

    def check(self, counts: np.ndarray, fresh: np.ndarray) -> str | None:
        counts = [int(c) for c in _values(counts)]
        if self.last_counts is None:
            self.last_counts, self.cycles_since = counts, [0] * len(counts)
            return None
        fresh = _values(fresh)
        self.cycles_since = since = [n + 1 for n in self.cycles_since]
        for i, (new, old, is_fresh) in enumerate(zip(counts, self.last_counts, fresh)):
            if is_fresh:
                step, allowed = abs(int32_diff(new, old)), self.max_step_counts * since[i]
                if step > allowed:
                    return (f"node {self.node_ids[i]}: encoder jump of {step} counts in {since[i]} cycle(s) "
                            f"(limit {allowed:.0f})")
        self.last_counts = [new if f else old for new, old, f in zip(counts, self.last_counts, fresh)]
        self.cycles_since = [0 if f else n for n, f in zip(since, fresh)]
        return None


def reversal_dwell_cycles(entry_counts: int, entry_cycles: int) -> float:
    """The longest a real arm can stay on one count after moving ``entry_counts`` counts over the
    ``entry_cycles`` cycles before: decelerating at a constant rate a (counts/cycle^2) from v, it
    stops within the count (v^2 / 2a < 1) and comes back in 2 v / a cycles. The counts give the
    distance to within one count, so the slowest entry consistent with them is assumed."""
    m = float(entry_cycles)
    speed = (entry_counts - 1) / m  # counts per cycle, averaged over the entry
    if speed <= 0:
        return math.inf
    # the average speed is v_end + a m / 2, and a >= v_end^2 / 2: the slowest end speed allowed
    v_end = 2.0 * (math.sqrt(1.0 + m * speed) - 1.0) / m
    return 2.0 * v_end / (2.0 * (speed - v_end) / m)


@dataclass
class StuckEncoderMonitor:
    """A position that stops on one count while the others say the robot moves.

    With four encoders for four degrees of freedom the kinematics alone cannot tell a frozen
    encoder from a motion along that arm's level set, nor from an arm reversing (it dwells on a
    count while the others move). Arm i trips, naming the node, when it stays on one count for
    longer than ``margin`` times the longest dwell a reversal allows after its entry motion
    (``reversal_dwell_cycles`` over the ``entry_cycles`` before), and at least ``window``
    cycles, while each of the other three arms moved, ``others_counts`` or more together.
    A fast arm that stops dead is caught in a few cycles; a slow one late or not at all.
    """

    node_ids: tuple[int, ...]
    window: int
    others_counts: int
    entry_cycles: int = 2
    margin: float = 1.5
    recent: list[list[int]] = field(default_factory=list)  # the last entry_cycles + 1 fresh samples
    still: list[int] | None = None  # per arm: cycles on its present count
    entry: list[int] | None = None  # per arm: counts moved over the entry_cycles before that count
    others: list[int] | None = None  # per arm: counts the others moved since
    others_moved: list[list[bool]] | None = None  # per arm: which arms moved since (4 x 4)

    def check(self, counts: np.ndarray, fresh: np.ndarray) -> str | None:
        if not all(_values(fresh)):  # a missing TPDO is the TPDO monitor's; start afresh
            self.recent.clear()
            self.still = None
            return None
        counts = [int(c) for c in _values(counts)]
        n = len(counts)
        if self.still is None or not self.recent:
            self.recent = [counts]
            self.still, self.entry, self.others = [0] * n, [0] * n, [0] * n  # arriving unseen: no entry, no trip
            self.others_moved = [[False] * n for _ in range(n)]
            return None
        step = [abs(int32_diff(new, old)) for new, old in zip(counts, self.recent[-1])]
        moved = [s != 0 for s in step]
        total = sum(step)
        back = self.recent[max(0, len(self.recent) - self.entry_cycles)]
        entered = len(self.recent) >= self.entry_cycles
        for i in range(n):
            if moved[i]:
                self.still[i] = 0
                self.entry[i] = abs(int32_diff(counts[i], back[i])) if entered else 0
                self.others[i] = 0
                self.others_moved[i] = [False] * n
            else:
                self.still[i] += 1
                self.others[i] += total
                self.others_moved[i] = [a or b for a, b in zip(self.others_moved[i], moved)]
        self.recent.append(counts)
        del self.recent[:-(self.entry_cycles + 1)]
        long_still = [i for i, s in enumerate(self.still) if s >= self.window]
        if len(long_still) != 1:  # at rest, or not one encoder alone
            return None
        i = long_still[0]
        limit = max(float(self.window), self.margin * reversal_dwell_cycles(self.entry[i], self.entry_cycles))
        all_others = all(m for j, m in enumerate(self.others_moved[i]) if j != i)
        if self.still[i] > limit and all_others and self.others[i] >= self.others_counts:
            return (f"node {self.node_ids[i]}: encoder stuck: position unchanged for {self.still[i]} cycles "
                    f"after moving {self.entry[i]} counts in {self.entry_cycles} (a reversal dwells at most "
                    f"{limit:.1f}), while the other arms moved {self.others[i]} counts")
        return None


@dataclass
class ModelCheck:
    """An encoder the model disagrees with (``hil.innovation``): the controller's observer reports
    per arm the displacement (counts) the torques sent and the other arms' motion imply if that
    encoder alone were wrong, and its quantisation bound (counts). An arm whose fresh count stood
    still for at least ``still_cycles`` and whose implied displacement exceeds ``factor`` times
    its bound, and ``floor`` counts (for what the model gets wrong), trips, naming the node; of
    several, the one still the longest. Only a still arm is named: the signature of a frozen
    encoder is a count that stays while the model says the arm left it."""

    node_ids: tuple[int, ...]
    factor: float
    still_cycles: int
    floor: float = 0.0
    still: list[int] = field(init=False)  # per arm: cycles on its present count
    last: list[int] | None = None

    def __post_init__(self) -> None:
        self.still = [0] * len(self.node_ids)

    def observe(self, counts: np.ndarray, fresh: np.ndarray) -> None:
        """Each cycle's counts; a missing TPDO (the TPDO monitor's) starts the count afresh."""
        counts = [int(c) for c in _values(counts)]
        if self.last is None:
            self.last = counts
            return
        self.still = [n + 1 if f and c == o else 0
                      for n, f, c, o in zip(self.still, _values(fresh), counts, self.last)]
        self.last = counts

    def check(self, innovation) -> str | None:
        """innovation (2, 4): implied displacements and their bounds (counts), or None (not checked)."""
        if innovation is None:
            return None
        displacement, bound = (row.tolist() for row in np.asarray(innovation, dtype=np.float64).reshape(2, 4))
        limits = [max(self.factor * b, self.floor) for b in bound]
        beyond = [i for i, (d, limit, n) in enumerate(zip(displacement, limits, self.still))
                  if n >= self.still_cycles and not abs(d) <= limit]
        if not beyond:
            return None
        i = max(beyond, key=lambda j: self.still[j])
        return (f"node {self.node_ids[i]}: encoder disagrees with the model: its count stood still for "
                f"{self.still[i]} cycles while the torques sent and the other arms' motion put the arm "
                f"{displacement[i]:+.1f} counts away (limit {limits[i]:.1f}: {self.factor:g} x the quantisation bound "
                f"{bound[i]:.1f}, at least {self.floor:g})")


def innovation_from_state(ctrl_state: Any) -> np.ndarray | None:
    """The model check's report (2, 4): per arm the implied displacement and its quantisation
    bound (counts), field or key ``innovation`` (hil.model's HilControllerState), else None."""
    value = ctrl_state.get("innovation") if isinstance(ctrl_state, dict) else getattr(ctrl_state, "innovation", None)
    return None if value is None else np.asarray(value, dtype=np.float64).reshape(2, 4)


def record_sent(ctrl_state: Any, torque_permille: np.ndarray, delay_s: float) -> Any:
    """The controller state told what the runner sent this cycle (per mille (4,)) and when (s
    after SYNC; 0 in lockstep), which the model check predicts the arms under: a state with a
    ``sent`` field (hil.model's) keeps it for its next cycle; any other is returned as it is."""
    if hasattr(ctrl_state, "_replace") and "sent" in getattr(ctrl_state, "_fields", ()):
        return ctrl_state._replace(sent=(np.asarray(torque_permille, dtype=np.float64).reshape(4), float(delay_s)))
    return ctrl_state


class DelayMonitor:
    """The delay the loop has (s per cycle, SYNC to the torque's RPDO) against the verified range.

    Over the last ``window`` cycles, more than half above the range's top (or below its bottom)
    trips: the window's median is outside (for an odd window, exactly), so a few late cycles do
    not. Counts are kept as the ring buffer turns, O(1) a cycle. The same statistic more than
    ``warn_s`` from ``compensated_s`` appends one warning to ``warnings`` and runs on. A run
    shorter than the window is judged by ``finish``, on the median of all its cycles, as warnings.
    """

    def __init__(self, delay_range_s: tuple[float, float] | None, compensated_s: float | None, window: int,
                 warn_s: float, warnings: list[str] | None = None):
        self.range_s, self.compensated_s, self.window = delay_range_s, compensated_s, int(window)
        lo, hi = delay_range_s if delay_range_s is not None else (-np.inf, np.inf)
        c = compensated_s if compensated_s is not None else np.nan
        self.bounds = (lo, hi, c - warn_s, c + warn_s)  # below, above, warn below, warn above
        self.ring = [np.nan] * self.window
        self.ring_flags = [(False, False, False, False)] * self.window
        self.counts = [0, 0, 0, 0]
        self.seen = 0
        self.warnings = [] if warnings is None else warnings
        self.warned = False

    def flags(self, d: float) -> tuple[bool, bool, bool, bool]:
        lo, hi, wlo, whi = self.bounds
        return d < lo, d > hi, d < wlo, d > whi

    def median_s(self) -> float:
        return float(np.nanmedian(self.ring))

    def check(self, delay_s: float, cycle: int) -> str | None:
        i = self.seen % self.window
        new = self.flags(delay_s)
        gone, self.ring_flags[i], self.ring[i] = self.ring_flags[i], new, float(delay_s)
        self.seen += 1
        self.counts = [n + a - b for n, a, b in zip(self.counts, new, gone)]
        if self.seen < self.window:
            return None
        half = self.window // 2
        low, high, warn_low, warn_high = (n > half for n in self.counts)
        if low or high:
            return self.outside(self.median_s(), f"over the last {self.window} cycles", cycle)
        if (warn_low or warn_high) and not self.warned:
            self.warn(self.median_s(), f"over the last {self.window} cycles", cycle)
        return None

    def outside(self, median_s: float, over: str, cycle: int) -> str:
        lo, hi = self.range_s
        return (f"measured delay (SYNC to the torque's RPDO) median {1e3 * median_s:.2f} ms {over} is outside the "
                f"gains file's verified delays [{1e3 * lo:g}, {1e3 * hi:g}] ms (cycle {cycle})")

    def warn(self, median_s: float, over: str, cycle: int) -> None:
        self.warned = True
        self.warnings.append(f"measured delay median {1e3 * median_s:.2f} ms {over} differs from the compensated "
                             f"delay {1e3 * self.compensated_s:g} ms by more than "
                             f"{1e3 * (self.bounds[3] - self.compensated_s):g} ms (cycle {cycle})")

    def finish(self) -> None:
        """A run shorter than the window: its median over every cycle, as warnings only."""
        if not 0 < self.seen < self.window:
            return
        median = self.median_s()
        lo, hi, wlo, whi = self.bounds
        over = f"over the run's {self.seen} cycles (shorter than the {self.window}-cycle window)"
        if not lo <= median <= hi:
            self.warnings.append(self.outside(median, over, self.seen - 1))
        if (median < wlo or median > whi) and not self.warned:
            self.warn(median, over, self.seen - 1)


class Safety:
    """All per-cycle checks for one run. ``check_feedback`` before the controller, ``check_pose``
    after it. Each returns the first trip reason or None."""

    def __init__(self, config: SafetyConfig, node_ids: Sequence[int], period_s: float, units: DriveUnits,
                 expected_state: str = OPERATION_ENABLED, paced: bool = True, heartbeat: bool = True,
                 statusword_max_age_s: float | None = None):
        self.config = config
        self.node_ids = tuple(node_ids)
        self.expected_state = expected_state
        self.watchdog = Watchdog(config.watchdog_s) if paced else None
        self.tpdo = TpdoMonitor(self.node_ids, config.max_missed_tpdo_cycles)
        self.encoder = EncoderJumpMonitor(
            self.node_ids, EncoderJumpMonitor.step_limit_counts(config.max_arm_speed_rad_s, period_s, units))
        self.stuck = StuckEncoderMonitor(self.node_ids, config.stuck_cycles, config.stuck_others_counts)
        self.heartbeat = heartbeat
        self.statusword_max_age_s = statusword_max_age_s
        singular = config.serial_margin > 0 or config.parallel_margin > 0
        timed = paced and (config.delay_range_s is not None or config.compensated_delay_s is not None)
        # unpaced (lockstep) cycles wait on an emulator whose plant time stands still: no physical delay
        self.warnings: list[str] = []
        self.delay = DelayMonitor(config.delay_range_s, config.compensated_delay_s, config.delay_window_cycles,
                                  config.delay_warn_s, self.warnings) if timed else None
        # the model predicts the robot under the torques sent: not in a dry run, which sends none
        modelled = config.model_factor > 0 and expected_state == OPERATION_ENABLED
        self.model = (ModelCheck(self.node_ids, config.model_factor, config.model_still_cycles,
                                 config.model_floor_counts) if modelled else None)
        self.checks_off = tuple(
            name for name, on in (("watchdog", paced), ("heartbeat", heartbeat), ("workspace", config.workspace is not None),
                                  ("statusword age", statusword_max_age_s is not None),
                                  ("singularity margins", singular), ("delay", timed), ("model check", modelled))
            if not on
        )

    def check_cycle_start(self, now_s: float) -> str | None:
        return self.watchdog.check(now_s) if self.watchdog is not None else None

    def check_feedback(self, snap) -> str | None:
        """``snap`` is a ``feedback.Snapshot``."""
        if snap.malformed:
            return f"malformed frame: {snap.malformed[0]}"
        if self.model is not None:
            self.model.observe(snap.counts, snap.fresh)
        for reason in (
            check_emcy(snap.emcy),
            check_statusword(self.node_ids, snap.statusword, self.expected_state),
            self.tpdo.check(snap.fresh),
            self.encoder.check(snap.counts, snap.fresh),
            self.stuck.check(snap.counts, snap.fresh),
            check_statusword_age(self.node_ids, snap.statusword_age_s, self.statusword_max_age_s)
            if self.statusword_max_age_s is not None else None,
            check_heartbeat(self.node_ids, snap.heartbeat_age_s, snap.heartbeat_state,
                            self.config.heartbeat_timeout_s, snap.bootups) if self.heartbeat else None,
        ):
            if reason is not None:
                return reason
        return None

    def check_pose(self, pose: np.ndarray | None, singularity=None, reference=None) -> str | None:
        """The estimate inside the workspace box, its singularity measures (serial, parallel)
        above the margins, and (with a tracking bound) within it of the cycle's reference."""
        cfg = self.config
        if cfg.workspace is not None:
            if pose is None:
                return "a workspace box is set but the controller state exposes no pose estimate"
            reason = check_workspace(pose, cfg.workspace)
            if reason is not None:
                return reason
        reason = self.check_singularity(singularity, pose)
        if reason is None and cfg.tracking_bound is not None:
            if pose is None or reference is None:
                return "a tracking bound is set but the controller state exposes no pose estimate or reference"
            reason = check_tracking(pose, reference, cfg.tracking_bound)
        return reason

    def check_singularity(self, singularity, pose=None) -> str | None:
        cfg = self.config
        if cfg.serial_margin <= 0 and cfg.parallel_margin <= 0:
            return None
        if singularity is None:
            return "singularity margins are set but the controller state exposes no singularity measures"
        return check_singularity(singularity, cfg.serial_margin, cfg.parallel_margin, pose)

    def check_model(self, innovation) -> str | None:
        """The model's check of the encoders on the controller's report (2, 4) (``ModelCheck``);
        None (no report, or the check off) checks nothing."""
        return self.model.check(innovation) if self.model is not None else None

    def check_delay(self, delay_s: float, cycle: int) -> str | None:
        return self.delay.check(delay_s, cycle) if self.delay is not None else None

    def finish(self) -> None:
        """At the end of the loop: what only a whole run can show (``warnings``)."""
        if self.delay is not None:
            self.delay.finish()
