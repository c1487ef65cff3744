"""The HIL control loop: SYNC -> 4 TPDOs -> controller -> 4 RPDOs, with safety on every path.

``Runner(bus, config, control_step, init_state).run(duration_s) -> RunReport``.

The controller is injected, optax-style, as two pure functions:
- ``init_state(theta0_rad) -> ctrl_state``, called once with the measured arm angles (4,) rad;
- ``control_step(ctrl_state, theta_rad, t_s) -> (ctrl_state, tau_arm)``, theta (4,) rad,
  t_s = k * period_s (nominal time of cycle k), tau_arm (4,) N·m.
tau_arm may also be (4, 1), the structure-of-arrays layout with one batch column. The pose estimate is read
from the state by ``pose_of`` (default ``pose_from_state``: a ``z_hat`` or ``pose`` field or key,
(4,) or (4, 1) [x, y, z, phi]); it goes to the signal log and the workspace check. Its
singularity measures are read by ``singularity_of`` (default ``singularity_from_state``: a
``singularity`` field or key, (serial, parallel)) for the margins check. A controller that
streams a reference gives ``reference_of`` (e.g. ``reference_from_state``: the cycle's reference
pose): it goes to the signal log and to the tracking-error check (``SafetyConfig.tracking_bound``);
without it (a held pose) neither is read.

Before any drive is enabled, control_step is called once with theta0 so a jitted controller is
compiled; its state is the start pose's, and the run stops before enabling (``StartRefused``)
when that pose is already below the singularity margins. Time is read from the injected
``clock`` (``SystemClock``: the monotonic clock; tests step a fake one). Each cycle k:
1. (paced) wait for t0 + k * period_s; watchdog on the time since the last cycle;
2. send SYNC and, when due, the host's heartbeat (the loop itself: a stalled host sends neither,
   so it cannot look alive, and the drives stop themselves when the heartbeat stops);
3. wait for every drive's TPDO1 until ``tpdo_deadline_s`` after SYNC (unpaced:
   ``tpdo_timeout_s``); a missing one keeps its last value and is counted. During the loop its
   own thread takes the frames off the bus (``DriveGroup.begin_polling``): no receive thread
   competes with the cycle; frames that came while it slept are handled at the cycle start;
4. safety checks on the feedback (EMCY, statusword, missing TPDOs, encoder jump, heartbeat);
5. control_step, torque clamp (units), pose check;
6. send the 4 RPDOs (zero torque in a dry run); the delay (SYNC to those RPDOs: how old the
   encoder sample is when its torque goes out) to the delay check (paced runs) and, with
   ``RunnerConfig.delay_estimator`` (a file that says compensated_delay = "measured"), to the
   runner's estimate of the loop delay (``ragnar_jax.delay``), which becomes the tau_c of the
   next cycle's control step (``on_delay``); log the cycle; write the frames logged so far.
A late cycle, one that started more than ``late_after_s`` behind its schedule (a stall shorter
than the watchdog) or whose TPDOs were not all in by the deadline, still runs every check and
the controller (its memory follows every sample), but sends again the last torque that passed
every check, and is counted in ``RunReport.late_cycles``.
On a trip, an exception, SIGINT/SIGTERM (a stop request checked at every cycle start while the
run owns the main thread), a KeyboardInterrupt raised by the controller, or the normal end:
zero torque, quick stop 0x02, disable 0x06 (``DriveGroup.shutdown``), then both logs are closed,
in a ``finally``.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import io
import os
import queue
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import can
import numpy as np

from ragnar_jax.delay import DelayEstimator, EstimatorConfig

from hil.bustime import BusTime, bus_time, pdo_cycle_payloads
from hil.cia402 import OPERATION_ENABLED, SWITCHED_ON
from hil.drive import (
    DriveGroup,
    DriveSettings,
    ShutdownReport,
    cyclic_payload_bytes,
    spin_until,
)
from hil.safety import Safety, SafetyConfig, clamp_torque
from hil.units import DriveUnits, counts_to_arm_rad

ControlStep = Callable[[Any, np.ndarray, float], tuple[Any, np.ndarray]]
InitState = Callable[[np.ndarray], Any]
PoseOf = Callable[[Any], "np.ndarray | None"]


def _as_vector4(x: Any) -> np.ndarray:
    """(4,) float64 from (4,) or the structure-of-arrays (4, B) layout with B = 1; other shapes unchanged."""
    x = np.asarray(x, dtype=np.float64)
    return x[:, 0] if x.shape == (4, 1) else x


class SystemClock:
    """The loop's time: the monotonic clock; ``sleep_until`` sleeps, then spins the last
    ``spin_s`` (a sleeping thread is woken late by up to a few hundred microseconds on a busy or
    virtual machine)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float, spin_s: float) -> None:
        remaining = t_s - time.monotonic()
        if remaining > spin_s:
            time.sleep(remaining - spin_s)
        spin_until(t_s)


def compensate_delay(ctrl_state: Any, tau_c_s: float) -> Any:
    """The controller state with the delay its next step compensates: a state with a
    ``compensated_delay_s`` field (hil.model's) gets ``tau_c_s``; any other is returned as it is."""
    if hasattr(ctrl_state, "_replace") and "compensated_delay_s" in getattr(ctrl_state, "_fields", ()):
        return ctrl_state._replace(compensated_delay_s=float(tau_c_s))
    return ctrl_state


def pose_from_state(ctrl_state: Any) -> np.ndarray | None:
    """The controller's pose estimate [x, y, z, phi]: field or key ``z_hat``, else ``pose``
    (ragnar_jax's ControllerState), else None. (4,) or (4, 1) is returned as (4,)."""
    for name in ("z_hat", "pose"):
        value = ctrl_state.get(name) if isinstance(ctrl_state, dict) else getattr(ctrl_state, name, None)
        if value is not None:
            return _as_vector4(value)
    return None


def singularity_from_state(ctrl_state: Any) -> np.ndarray | None:
    """The (serial, parallel) singularity measures at the estimate: field or key
    ``singularity`` (hil.model's HilControllerState), else None."""
    value = ctrl_state.get("singularity") if isinstance(ctrl_state, dict) else getattr(ctrl_state, "singularity", None)
    return None if value is None else np.asarray(value, dtype=np.float64).reshape(2)


def reference_from_state(ctrl_state: Any) -> np.ndarray | None:
    """The cycle's reference pose [x, y, z, phi]: field or key ``reference`` (hil.model's
    HilControllerState), (4,) or (4, 1) returned as (4,), else None."""
    value = ctrl_state.get("reference") if isinstance(ctrl_state, dict) else getattr(ctrl_state, "reference", None)
    return None if value is None else _as_vector4(value)


class ConfigError(ValueError):
    """The run configuration cannot work; nothing was sent."""


class StartRefused(RuntimeError):
    """The drives were brought up but not enabled: the start pose fails a check."""


@dataclass(frozen=True)
class RunnerConfig:
    node_ids: tuple[int, ...] = (1, 2, 3, 4)
    period_s: float = 1e-3
    paced: bool = True  # False: cycles back to back (lockstep with VirtualRagnar), watchdog off
    tpdo_deadline_s: float = 0.7e-3  # paced: TPDOs must be in this long after SYNC
    tpdo_timeout_s: float = 0.2  # unpaced: how long to wait for TPDOs each cycle
    dry_run: bool = False  # drives stay SWITCHED ON, zero torque is sent
    bitrate_bps: float = 1_000_000.0
    units: DriveUnits = DriveUnits()
    drive: DriveSettings = DriveSettings()
    safety: SafetyConfig = SafetyConfig()
    can_log: str | Path | None = None  # every frame; format from the suffix (.asc, .blf, .log)
    signal_log: str | Path | None = None  # .npz
    disable_gc: bool = True  # no garbage-collector pauses inside the loop (restored after)
    # paced: the loop sleeps until spin_s before each cycle, then spins. spin_s >= period_s: it never
    # sleeps, and polls the bus for the TPDOs without blocking (the lowest jitter: a thread woken
    # from sleep starts late and runs slow; this takes a CPU, pin the process to one)
    spin_s: float = 3e-4
    late_after_s: float | None = None  # paced: a cycle this far behind schedule is late (None: half a period)
    # where the run came from (input files, digests, command line), saved as the signal log's meta_* keys beside
    # the runner's own (RUNNER_META_KEYS); values are numbers, strings or arrays of them (no pickled objects)
    signal_meta: Mapping[str, Any] = field(default_factory=dict)
    # the runner compensates its estimate of the delay it measures (ragnar_jax.delay), from the
    # prior delay_prior_s; None: the controller's own fixed tau_c
    delay_estimator: EstimatorConfig | None = None
    delay_prior_s: float = 0.0

    @property
    def late_threshold_s(self) -> float:
        return 0.5 * self.period_s if self.late_after_s is None else self.late_after_s

    def check(self) -> BusTime:
        """Raise ConfigError if this cannot run; return the modelled bus time of one cycle."""
        if len(self.node_ids) != 4:
            raise ConfigError(f"the Ragnar has 4 drives, got node ids {self.node_ids}")
        if self.period_s <= 0:
            raise ConfigError(f"period_s must be positive, got {self.period_s}")
        if not self.spin_s >= 0:
            raise ConfigError(f"spin_s must be >= 0 s, got {self.spin_s}")
        if self.paced and not 0 < self.tpdo_deadline_s < self.period_s:
            raise ConfigError(f"tpdo_deadline_s {self.tpdo_deadline_s} must lie inside the period {self.period_s}")
        if not 0 < self.late_threshold_s < self.safety.watchdog_s:
            raise ConfigError(f"late_after_s {self.late_threshold_s} must be positive and below the watchdog "
                              f"{self.safety.watchdog_s} s")
        if self.drive.consumer_heartbeat_ms and self.drive.host_node_id in self.node_ids:
            raise ConfigError(f"the host's heartbeat node id {self.drive.host_node_id} is also a drive's "
                              f"({self.node_ids}); set DriveSettings.host_node_id to a free id")
        if self.safety.torque_limit_permille > self.drive.max_torque_permille:
            raise ConfigError(
                f"software torque limit {self.safety.torque_limit_permille} per mille exceeds the drive "
                f"limit 0x6072 = {self.drive.max_torque_permille}"
            )
        if self.delay_estimator is not None:
            try:
                self.delay_estimator.check()
            except ValueError as err:
                raise ConfigError(str(err)) from None
            if self.delay_estimator.period_s != self.period_s:
                raise ConfigError(f"the delay estimator's period {self.delay_estimator.period_s} s is not the loop's "
                                  f"{self.period_s} s")
        for key, value in self.signal_meta.items():
            if key in RUNNER_META_KEYS or not (isinstance(key, str) and key.isidentifier()):
                raise ConfigError(f"signal_meta key {key!r} must be a name other than the runner's own "
                                  f"{', '.join(RUNNER_META_KEYS)}")
            if np.asarray(value).dtype.kind not in "biufcUS":
                raise ConfigError(f"signal_meta[{key!r}] must be a number, a string or an array of them (the log "
                                  f"is read without pickle), got {type(value).__name__}")
        tpdo, rpdo, statusword = cyclic_payload_bytes(self.drive)
        busy = bus_time(pdo_cycle_payloads(len(self.node_ids), tpdo, rpdo, statusword), self.bitrate_bps)
        if busy.worst_s >= self.period_s:
            raise ConfigError(
                f"one cycle needs up to {1e3 * busy.worst_s:.3f} ms of bus time at {self.bitrate_bps:g} bit/s "
                f"({busy.frames} frames, worst-case bit stuffing; {1e3 * busy.nominal_s:.3f} ms nominal), more "
                f"than the {1e3 * self.period_s:g} ms period"
            )
        return busy


@dataclass
class RunReport:
    cycles: int = 0
    wall_s: float = 0.0
    period_mean_s: float = float("nan")
    period_p99_s: float = float("nan")
    period_max_s: float = float("nan")
    period_error_p99_s: float = float("nan")  # |period - period_s|
    missed_deadlines: int = 0  # paced: RPDOs went out after the next SYNC was due
    late_tpdo_cycles: int = 0  # some TPDO1 not in by the deadline
    late_cycles: int = 0  # started late or a TPDO late: the last safe torque was held
    compute_p99_s: float = float("nan")
    compute_max_s: float = float("nan")
    # SYNC to the RPDOs with the torque: the age of the encoder sample when its torque goes out
    delay_median_s: float = float("nan")
    delay_p99_s: float = float("nan")
    delay_max_s: float = float("nan")
    tpdo_wait_median_s: float = float("nan")  # SYNC to the last TPDO in: the bus and the drives' part of it
    tpdo_wait_p99_s: float = float("nan")
    tpdo_wait_max_s: float = float("nan")
    compensated_delay_s: float | None = None
    delay_range_s: tuple[float, float] | None = None
    # measured: the runner's estimate (tau_c) over the run, (median, min, max) s, and the unseen delay it adds
    estimate_s: tuple[float, float, float] | None = None
    unseen_delay_s: float | None = None
    warnings: list[str] = field(default_factory=list)
    trip: str | None = None
    error: str | None = None
    shutdown: ShutdownReport | None = None
    checks_off: tuple[str, ...] = ()
    bus_time: BusTime | None = None
    can_log: Path | None = None
    signal_log: Path | None = None  # where the signal log was written (the fallback if the target failed)
    signal_log_failed: str | None = None  # the configured signal log that could not be written, and why
    frames_logged: int = 0

    @property
    def clean(self) -> bool:
        return self.trip is None and self.error is None and self.shutdown is not None and self.shutdown.all_power_off

    def summary(self) -> str:
        ms = 1e3
        lines = [f"no cycle completed ({self.wall_s:.3f} s from the start to the shutdown)"] if self.cycles == 0 else [
            f"cycles {self.cycles} in {self.wall_s:.3f} s",
            f"period mean {ms * self.period_mean_s:.3f} ms, p99 {ms * self.period_p99_s:.3f} ms, "
            f"max {ms * self.period_max_s:.3f} ms, p99 error {ms * self.period_error_p99_s:.3f} ms",
            f"missed deadlines {self.missed_deadlines}, cycles with a late TPDO {self.late_tpdo_cycles}, "
            f"late cycles (last torque held) {self.late_cycles}",
            f"compute p99 {ms * self.compute_p99_s:.3f} ms, max {ms * self.compute_max_s:.3f} ms",
            f"delay (SYNC to torque RPDO) median {ms * self.delay_median_s:.3f} ms, p99 {ms * self.delay_p99_s:.3f} "
            f"ms, max {ms * self.delay_max_s:.3f} ms"
            + ("" if self.compensated_delay_s is None or self.unseen_delay_s is not None
               else f"; compensated {ms * self.compensated_delay_s:g} ms")
            + ("" if self.estimate_s is None else
               f"; compensated: the measured delay + the unseen {ms * self.unseen_delay_s:g} ms, estimate median "
               f"{ms * self.estimate_s[0]:.3f} ms, [{ms * self.estimate_s[1]:.3f}, {ms * self.estimate_s[2]:.3f}] ms "
               "over the run")
            + ("" if self.delay_range_s is None else
               f"; verified [{ms * self.delay_range_s[0]:g}, {ms * self.delay_range_s[1]:g}] ms"),
            f"SYNC to all TPDOs in median {ms * self.tpdo_wait_median_s:.3f} ms, p99 {ms * self.tpdo_wait_p99_s:.3f} "
            f"ms, max {ms * self.tpdo_wait_max_s:.3f} ms",
        ]
        if self.bus_time is not None:
            lines.append(f"bus time model {ms * self.bus_time.nominal_s:.3f} ms nominal, "
                         f"{ms * self.bus_time.worst_s:.3f} ms worst case per cycle")
        lines.extend(f"warning: {w}" for w in self.warnings)
        lines.append(f"trip: {self.trip or 'none'}" + (f"; error: {self.error}" if self.error else ""))
        if self.checks_off:
            lines.append(f"checks off: {', '.join(self.checks_off)}")
        if self.shutdown is not None:
            lines.append(f"shutdown: {self.shutdown.summary()}")
        if self.signal_log_failed is not None:
            lines.append(f"signal log: could not write {self.signal_log_failed}; "
                         + (f"written to {self.signal_log} instead" if self.signal_log is not None else "not written"))
        return "\n".join(lines)


class FrameLog:
    """Every frame through a ``can.Logger``. ``record`` from any thread; ``flush`` and ``close``
    from the loop thread, so file writing happens in the cycle's slack time. Timestamps are made
    non-decreasing in logging order; all frames are logged on the writer's default channel."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._queue: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._writer = can.Logger(self.path)
        self._last_ts = 0.0
        self.count = 0

    def record(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def flush(self) -> None:
        while True:
            try:
                msg = self._queue.get_nowait()
            except queue.Empty:
                return
            self._last_ts = msg.timestamp = max(msg.timestamp, self._last_ts)
            msg.channel = None  # one bus per log; a channel name like "robot-1234567" must not become a number
            self._writer.on_message_received(msg)
            self.count += 1

    def close(self) -> None:
        self.flush()
        self._writer.stop()


class SignalLog:
    """Per-cycle signals, preallocated; saved as NPZ."""

    def __init__(self, n_cycles: int, n_drives: int):
        self.n = 0
        z = lambda *shape, dtype=np.float64, fill=np.nan: np.full((n_cycles, *shape), fill, dtype)  # noqa: E731
        self.arrays = {
            "t_s": z(),
            "t_sync_s": z(),
            "cycle_period_s": z(),
            "tpdo_wait_s": z(),
            "compute_s": z(),
            "delay_s": z(),
            "compensated_delay_s": z(),  # the tau_c this cycle's control step ran with (measured; nan: fixed)
            "counts": z(n_drives, dtype=np.int64, fill=0),
            "velocity_raw": z(n_drives, dtype=np.int64, fill=0),
            "theta": z(n_drives),
            "tau_cmd_nm": z(n_drives),
            "torque_permille": z(n_drives, dtype=np.int64, fill=0),
            "statusword": z(n_drives, dtype=np.int64, fill=0),
            "tpdo_fresh": z(n_drives, dtype=bool, fill=False),
            "pose": z(4),
            "reference": z(4),
            "singularity": z(2),
            "late": z(dtype=bool, fill=False),
        }

    def record(self, **values: Any) -> None:
        for key, value in values.items():
            if value is not None:
                self.arrays[key][self.n] = value
        self.n += 1

    def save(self, path: Path, meta: Mapping[str, Any]) -> None:
        """The cycles so far and ``meta`` (as meta_* keys) to ``path``, atomically: a failed write
        leaves no partial file. OSError if it cannot be written."""
        from ragnar_jax.io import write_atomic  # lazily: the loop itself runs without JAX

        data = {key: value[: self.n] for key, value in self.arrays.items()}
        data.update({f"meta_{key}": np.asarray(value) for key, value in meta.items()})
        buf = io.BytesIO()
        np.savez(buf, **data)
        write_atomic(path, buf.getvalue())


#: The signal log's meta_* keys the runner writes itself (``RunnerConfig.signal_meta`` adds others).
RUNNER_META_KEYS = ("period_s", "node_ids", "dry_run", "paced", "trip", "error", "torque_limit_permille",
                    "torque_slope_permille_per_s", "counts_per_rev", "belt_ratio", "rated_torque_nm",
                    "zero_offset_counts")


def _runner_meta(cfg: RunnerConfig, report: RunReport) -> dict[str, Any]:
    """The run's own meta (RUNNER_META_KEYS): how it was configured and how it ended."""
    return {
        "period_s": cfg.period_s, "node_ids": np.asarray(cfg.node_ids), "dry_run": cfg.dry_run,
        "paced": cfg.paced, "trip": report.trip or "", "error": report.error or "",
        "torque_limit_permille": cfg.safety.torque_limit_permille,
        "torque_slope_permille_per_s": cfg.drive.torque_slope_permille_per_s,
        "counts_per_rev": cfg.units.counts_per_rev, "belt_ratio": cfg.units.belt_ratio,
        "rated_torque_nm": cfg.units.rated_torque_nm,
        "zero_offset_counts": np.asarray(cfg.units.zero_offset_counts),
    }


def save_signal_log(signals: SignalLog, cfg: RunnerConfig, report: RunReport) -> None:
    """The signal log to ``cfg.signal_log``; if that cannot be written, to a file in the system
    temp folder, with ``report.signal_log_failed`` saying what failed. ``report.signal_log`` is
    where it went (None if nowhere). Never raises OSError: the run's data is kept where it can be."""
    meta = {**cfg.signal_meta, **_runner_meta(cfg, report)}
    target = Path(cfg.signal_log)
    try:
        signals.save(target, meta)
        report.signal_log = target
        return
    except OSError as err:
        report.signal_log_failed = f"{target} ({err.strerror or err})"
    fallback = Path(tempfile.gettempdir()) / f"ragnar-hil-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-{target.name}"
    try:
        signals.save(fallback, meta)
        report.signal_log = fallback
    except OSError as err:
        report.signal_log_failed += f"; nor the fallback {fallback} ({err.strerror or err})"
        report.signal_log = None


class _StopRequest:
    """While a run owns the main thread, SIGINT and SIGTERM only ask the loop to stop: it ends at
    the next cycle like a trip. No KeyboardInterrupt can then land inside a log write or an SDO
    transfer. Elsewhere (another thread) nothing is installed."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.signal_name = signal.Signals(signum).name

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._on_signal)

    def uninstall(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


@contextlib.contextmanager
def _timer_slack(slack_ns: int):
    """Linux: the calling thread's timer slack (how late the kernel may end its sleeps, 50 us by
    default) set to ``slack_ns`` inside the block, restored after; elsewhere nothing."""
    libc, previous = None, -1
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            previous = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
            if previous < 0 or libc.prctl(_PR_SET_TIMERSLACK, max(int(slack_ns), 1), 0, 0, 0) != 0:
                previous = -1
        except (OSError, AttributeError):
            previous = -1
    try:
        yield
    finally:
        if previous >= 0:
            libc.prctl(_PR_SET_TIMERSLACK, previous, 0, 0, 0)


def _statusword_max_age_s(cfg: RunnerConfig) -> float | None:
    """Paced runs: the oldest a statusword may be, two event-timer periods and a cycle (an
    event-driven TPDO2 is sent at least once per event timer). None where nothing bounds it."""
    s = cfg.drive
    if not cfg.paced or s.statusword_transmission_type < 254 or not s.statusword_event_timer_ms:
        return None
    return 2 * s.statusword_event_timer_ms / 1000 + cfg.period_s


class Runner:
    """Runs ``control_step`` on the drives behind ``bus`` (any python-can bus: socketcan, PCAN,
    virtual). The bus belongs to the caller and stays open."""

    def __init__(self, bus: can.BusABC, config: RunnerConfig, control_step: ControlStep, init_state: InitState,
                 pose_of: PoseOf = pose_from_state, clock: SystemClock | None = None,
                 singularity_of: PoseOf = singularity_from_state, reference_of: PoseOf | None = None,
                 innovation_of: PoseOf | None = None, on_sent: Callable[[Any, np.ndarray, float], Any] | None = None,
                 on_delay: Callable[[Any, float], Any] = compensate_delay):
        """innovation_of reads the model's check of the encoders from the controller state (default
        ``hil.safety.innovation_from_state``); on_sent(state, per mille (4,), delay s) -> state
        tells it what was sent each cycle and when after SYNC, 0 in lockstep (default
        ``hil.safety.record_sent``)."""
        from hil.safety import innovation_from_state, record_sent

        self.bus_time = config.check()
        if config.safety.tracking_bound is not None and reference_of is None:
            raise ConfigError("a tracking bound is set (SafetyConfig.tracking_bound) but no reference_of reads the "
                              "controller's reference")
        self.bus, self.config = bus, config
        self.control_step, self.init_state, self.pose_of = control_step, init_state, pose_of
        self.singularity_of, self.reference_of = singularity_of, reference_of
        self.innovation_of = innovation_from_state if innovation_of is None else innovation_of
        self.on_sent = record_sent if on_sent is None else on_sent
        self.on_delay = on_delay  # (state, tau_c s) -> state: the next step compensates tau_c
        self.clock = SystemClock() if clock is None else clock

    def run(self, duration_s: float) -> RunReport:
        """Bring up, run ``duration_s`` (rounded to whole cycles), shut down. A trip, SIGINT or
        SIGTERM ends the run early and is in ``RunReport.trip``; an exception propagates after the
        shutdown, with the report summary attached as a note. A signal during bring-up takes
        effect when the loop would start, so at most after bring-up's own timeouts."""
        cfg = self.config
        n_cycles = int(round(duration_s / cfg.period_s))
        if n_cycles < 1:
            raise ConfigError(f"duration {duration_s} s is shorter than one period {cfg.period_s} s")
        report = RunReport(bus_time=self.bus_time, compensated_delay_s=cfg.safety.compensated_delay_s,
                           delay_range_s=cfg.safety.delay_range_s,
                           unseen_delay_s=None if cfg.delay_estimator is None else cfg.delay_estimator.unseen_delay_s)
        frame_log = FrameLog(cfg.can_log) if cfg.can_log is not None else None
        signals = SignalLog(n_cycles, len(cfg.node_ids))
        drives = DriveGroup(self.bus, cfg.node_ids, cfg.drive, on_frame=frame_log.record if frame_log else None,
                            clock=self.clock.now)
        gc_was_enabled = gc.isenabled()
        t_begin = self.clock.now()
        in_flight: BaseException | None = None
        stop = _StopRequest()
        try:
            stop.install()
            drives.open()
            drives.bring_up()
            theta0 = counts_to_arm_rad(drives.read_positions_counts(), cfg.units)
            ctrl_state = self.init_state(theta0)
            safety = Safety(cfg.safety, cfg.node_ids, cfg.period_s, cfg.units,
                            SWITCHED_ON if cfg.dry_run else OPERATION_ENABLED, cfg.paced,
                            heartbeat=cfg.drive.heartbeat_ms > 0,
                            statusword_max_age_s=_statusword_max_age_s(cfg))
            report.checks_off, report.warnings = safety.checks_off, safety.warnings
            at_start, tau0 = self.control_step(ctrl_state, theta0, 0.0)  # compiles it before enabling
            np.asarray(tau0)
            pose0 = self.pose_of(at_start)
            reason = safety.check_singularity(self.singularity_of(at_start), pose0)
            if reason is not None:
                raise StartRefused(f"not enabling: at the start pose the {reason}; move the robot away from the "
                                   "singularity, or use gains verified with smaller margins")
            if cfg.disable_gc:  # before enabling: a collection must not delay the host's heartbeat
                gc.collect()
                gc.disable()
            if cfg.dry_run:
                drives.beat(force=True)  # the drives stay switched on, and watch the host all the same
            else:
                drives.enable_operation()
            drives.feedback.snapshot()  # boot-ups and EMCYs from before the loop were dealt with by bring-up
            if frame_log is not None:
                frame_log.flush()
            drives.begin_polling()  # the loop's thread receives; shutdown restarts the receive thread
            with _timer_slack(1_000) if cfg.paced else contextlib.nullcontext():
                self._loop(drives, safety, ctrl_state, n_cycles, signals, frame_log, report, stop)
        except KeyboardInterrupt:
            report.trip = "interrupted (KeyboardInterrupt)"
        except BaseException as exc:
            report.error = f"{type(exc).__name__}: {exc}"
            in_flight = exc
            raise
        finally:
            try:
                self._finish(drives, frame_log, signals, report, t_begin, gc_was_enabled)
            finally:
                stop.uninstall()
            if in_flight is not None:
                in_flight.add_note(report.summary())
        return report

    def _finish(self, drives: DriveGroup, frame_log: FrameLog | None, signals: SignalLog, report: RunReport,
                t_begin: float, gc_was_enabled: bool) -> None:
        """Shutdown and logs; runs on every exit path and never raises before the logs are closed."""
        cfg = self.config
        try:
            report.shutdown = drives.shutdown()
            drives.close()
        finally:
            if gc_was_enabled:
                gc.enable()
            report.wall_s = self.clock.now() - t_begin
            self._statistics(signals, report, cfg.period_s)
            try:
                if cfg.signal_log is not None:
                    save_signal_log(signals, cfg, report)
            finally:  # the CAN log is closed whatever the signal log did
                if frame_log is not None:
                    frame_log.close()
                    report.can_log, report.frames_logged = frame_log.path, frame_log.count

    def _loop(self, drives: DriveGroup, safety: Safety, ctrl_state: Any, n_cycles: int, signals: SignalLog,
              frame_log: FrameLog | None, report: RunReport, stop: "_StopRequest") -> None:
        cfg = self.config
        period = cfg.period_s
        limit = cfg.safety.torque_limit_permille
        feedback = drives.feedback
        clock = self.clock
        t_next = t_loop0 = clock.now()
        t_last_sync = None
        held = np.zeros(4, np.int64)  # the last torque that passed every check
        estimator = None if cfg.delay_estimator is None else DelayEstimator(cfg.delay_estimator)
        if estimator is not None:
            estimate = estimator.init(cfg.delay_prior_s)
            tau_c = estimate.estimate
            ctrl_state = self.on_delay(ctrl_state, tau_c)
        for k in range(n_cycles):
            if cfg.paced:
                clock.sleep_until(t_next, cfg.spin_s)
            t_cycle = clock.now()
            if stop.signal_name is not None:
                report.trip = f"interrupted ({stop.signal_name})"
                break
            reason = safety.check_cycle_start(t_cycle)
            drives.drain()  # heartbeats, EMCYs, late TPDOs: before this cycle's freshness starts
            feedback.begin_cycle()
            drives.send_sync()
            drives.beat()
            t_sync = clock.now()
            wait = t_sync + cfg.tpdo_deadline_s - clock.now() if cfg.paced else cfg.tpdo_timeout_s
            all_in = drives.wait_tpdos(wait, busy=cfg.paced and cfg.spin_s >= period)
            t_feedback = clock.now()
            snap = feedback.snapshot()
            report.late_tpdo_cycles += not all_in
            late = not all_in or (cfg.paced and t_cycle - t_next > cfg.late_threshold_s)
            theta = counts_to_arm_rad(snap.counts, cfg.units)
            row = dict(
                t_s=k * period, t_sync_s=t_sync - t_loop0,
                cycle_period_s=None if t_last_sync is None else t_sync - t_last_sync,
                tpdo_wait_s=t_feedback - t_sync, counts=snap.counts, velocity_raw=snap.velocity_raw,
                compensated_delay_s=None if estimator is None else tau_c,
                theta=theta, statusword=snap.statusword, tpdo_fresh=snap.fresh, torque_permille=0, late=late,
            )
            t_last_sync = t_sync
            reason = reason or safety.check_feedback(snap)
            if reason is not None:
                report.trip = reason
                signals.record(**row)
                break
            t0 = clock.now()
            ctrl_state, tau = self.control_step(ctrl_state, theta, k * period)
            tau = _as_vector4(tau)
            row["compute_s"] = clock.now() - t0
            pose = self.pose_of(ctrl_state)
            singularity = self.singularity_of(ctrl_state)
            reference = None if self.reference_of is None else self.reference_of(ctrl_state)
            innovation = self.innovation_of(ctrl_state)
            if k == 0 and innovation is None and safety.model is not None:
                report.checks_off += ("model check",)  # this controller reports none
            row["tau_cmd_nm"], row["pose"], row["singularity"] = tau if tau.shape == (4,) else None, pose, singularity
            row["reference"] = reference
            permille, reason = clamp_torque(tau, limit, cfg.units)
            reason = reason or safety.check_pose(pose, singularity, reference) or safety.check_model(innovation)
            if reason is not None:
                report.trip = reason
                signals.record(**row)
                break
            if late:
                report.late_cycles += 1
            else:
                held = np.zeros(4, np.int64) if cfg.dry_run else permille
            drives.send_torques(held)
            t_sent = clock.now()
            ctrl_state = self.on_sent(ctrl_state, held, t_sent - t_sync if cfg.paced else 0.0)
            row["torque_permille"], row["delay_s"] = held, t_sent - t_sync
            if estimator is not None:  # the delay this torque went out with: the next cycle's tau_c
                estimate, tau_c = estimator.update(estimate, t_sent - t_sync)
                ctrl_state = self.on_delay(ctrl_state, tau_c)
            if cfg.paced and t_sent > t_sync + period:
                report.missed_deadlines += 1
            signals.record(**row)
            report.cycles = k + 1
            reason = safety.check_delay(t_sent - t_sync, k)
            if reason is not None:  # this cycle's torque went out: the shutdown follows at once
                report.trip = reason
                break
            if frame_log is not None:
                frame_log.flush()
            t_next += period
            if cfg.paced and clock.now() > t_next + period:
                t_next = clock.now()  # more than a period behind: restart the schedule, no burst
        safety.finish()

    @staticmethod
    def _statistics(signals: SignalLog, report: RunReport, period_s: float) -> None:
        n = signals.n
        periods = signals.arrays["cycle_period_s"][:n]
        periods = periods[np.isfinite(periods)]
        if periods.size:
            report.period_mean_s = float(periods.mean())
            report.period_p99_s = float(np.percentile(periods, 99))
            report.period_max_s = float(periods.max())
            report.period_error_p99_s = float(np.percentile(np.abs(periods - period_s), 99))
        compute = signals.arrays["compute_s"][:n]
        compute = compute[np.isfinite(compute)]
        if compute.size:
            report.compute_p99_s = float(np.percentile(compute, 99))
            report.compute_max_s = float(compute.max())
        tau_c = signals.arrays["compensated_delay_s"][:n]
        tau_c = tau_c[np.isfinite(tau_c)]
        if tau_c.size:
            report.estimate_s = (float(np.median(tau_c)), float(tau_c.min()), float(tau_c.max()))
        for key, name in (("delay_s", "delay"), ("tpdo_wait_s", "tpdo_wait")):
            values = signals.arrays[key][:n]
            values = values[np.isfinite(values)]
            if values.size:
                setattr(report, f"{name}_median_s", float(np.median(values)))
                setattr(report, f"{name}_p99_s", float(np.percentile(values, 99)))
                setattr(report, f"{name}_max_s", float(values.max()))
