"""A virtual Ragnar: four emulated PD4-C drives on a python-can bus around an injected plant.

Each drive is a ``virtual_drive.VirtualDrive`` (a ``canopen.LocalNode`` plus what a PD4-C does
with its objects: the CiA 402 state machine driven by the controlword, PDOs packed and unpacked
from the mapping the host wrote, torque applied only in OPERATION ENABLED, limited to 0x6072 and
rate-limited by 0x6087). ``VirtualRagnar`` owns the four drives, the plant, the frame faults and
the clock, and hands each drive its frames.

Timing (``mode="lockstep"``, deterministic). Let SYNC k be the k-th SYNC seen, k = 0, 1, ...,
and t_k = k * period_s. On SYNC k the emulator, in this order:
1. for k > 0, advances the plant by exactly one period, t_{k-1} -> t_k, holding the arm torque
   set by the last RPDO received before SYNC k (at most 0x6072, moved towards it by at most
   0x6087 * period_s, zero outside OPERATION ENABLED);
2. releases frames delayed by fault injection that are due by t_k;
3. runs the actions scheduled for cycle k (``at_cycle=k``);
4. samples the encoders (theta(t_k) rounded to counts) and sends the TPDOs.
So the torque the host computes from the sample at t_k acts on [t_k, t_{k+1}]: no measurement
delay, and the compute time counts as zero. The offline equivalent is a plant step of period_s,
controller period period_s, zero measurement and actuation delay, torque quantised to per mille.
Between SYNCs nothing moves, whatever the wall clock does; the plant is sampled once at start()
so 0x6064 read by SDO before the first SYNC is theta(0).

``mode="realtime"``: a clock thread advances the plant by the wall-clock time elapsed since its
last tick (ticks every realtime_tick_s, from the first SYNC on) with the torque applied at that
moment, in whole ticks (the remainder carries over); an RPDO takes effect at the next tick;
the encoders are read at every tick, so SYNC reports the plant as of its last tick (and is
answered without touching the plant).

A loaded bus and a slow host (``VirtualConfig.bus_delay``, a ``BusDelay``; lockstep only): the
torque of the RPDO that follows SYNC k is applied at t_k + D_k (D_k the cycle's delay, jitter
included, deterministic per cycle; never before the previous one's), so the period's substeps
before that hold the previous torque and a delay over one period spills into later periods;
controlwords act at once. The first torque after SYNC 0 is in force from t_0 until the next one
is due (the offline loop's delay line starts full of its first command). The host's clock is then ``LockstepClock`` (on plant time: t_k at
SYNC k, t_k + D_k - unseen_s when the torque RPDO leaves the host, through ``ClockedBus``), so
the runner measures the delay the bus applies less the part it cannot see; the emulator's
heartbeats run on plant time too, sent at the SYNCs at which they fall due.

Heartbeats are sent, and the host's heartbeat is consumed, on ``clock`` (the wall clock unless one
is injected) in both modes. A quick stop completes at once (option code 2 with an instantaneous
ramp): QUICK STOP ACTIVE passes straight to SWITCH ON DISABLED.

Host loss (CiA 301 consumer heartbeat 0x1016, CiA 402 0x6007): once 0x1016:01 names a producer
and a time, monitoring starts with that producer's first heartbeat; when the next one is later
than the time, the drive sends EMCY 0x8130 and takes the 0x6007 reaction (1 fault, 2 disable
voltage, 3 quick stop, 0 none). ``host_loss(node_id)`` says when it expired and when the drive
acted. TPDOs that are event-driven respect their inhibit time (sub-index 3, 100 us units).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Protocol

import can
import canopen
import numpy as np

from hil.units import DriveUnits, arm_rad_s_to_velocity_raw, arm_rad_to_counts, permille_to_arm_torque
from hil.virtual_drive import HostLoss, VirtualDrive


class ArmPlant(Protocol):
    """The robot as the drives see it. Arrays are (4,), arm side, SI units."""

    def theta(self) -> np.ndarray:
        """Arm angles, rad."""
        ...

    def theta_dot(self) -> np.ndarray:
        """Arm angular velocities, rad/s."""
        ...

    def step(self, tau_arm: np.ndarray, duration_s: float) -> None:
        """Advance by ``duration_s`` (any positive value; substep inside) holding arm torques N·m."""
        ...

    def set_wrench(self, w: np.ndarray) -> None:
        """External wrench on the platform [Fx, Fy, Fz, Mphi] (N, N·m), held until changed."""
        ...


@dataclass(frozen=True)
class BusDelay:
    """The delay from SYNC k to the drives applying the torque sent after it (s): delay_s plus
    a uniform +- jitter_s drawn per cycle from (seed, k), never below 0. unseen_s: the part of
    it after the host sent the frame (the frame's bus time, the drive's wait for its cycle),
    which the host's clock does not see: the host sends at t_k + max(D_k - unseen_s, 0).
    steps: ((from_cycle, delay_s), ...), increasing cycles: the delay changes to delay_s from
    SYNC from_cycle on (a bus that gets loaded mid-run)."""

    delay_s: float
    jitter_s: float = 0.0
    unseen_s: float = 0.0
    seed: int = 0
    steps: tuple = ()

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "unseen_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"bus delay: {name} must be a delay >= 0 s, got {value!r}")
        if self.jitter_s > 0 and self.delay_s == 0:
            raise ValueError("bus delay: a jitter needs a delay (jitter_s > 0 with delay_s = 0)")
        cycles = [k for k, _ in self.steps]
        if cycles != sorted(set(cycles)) or not all(
                isinstance(k, int) and k >= 0 and math.isfinite(d) and d >= 0 for k, d in self.steps):
            raise ValueError(f"bus delay: steps must be (cycle >= 0, delay >= 0 s) pairs in increasing cycles, got "
                             f"{self.steps!r}")

    def of_cycle(self, k: int) -> float:
        """D_k (s), the same for every caller."""
        base = float(self.delay_s)
        for start, delay in self.steps:
            if k >= start:
                base = float(delay)
        if not self.jitter_s:
            return base
        u = np.random.default_rng([int(self.seed), int(k)]).uniform(-self.jitter_s, self.jitter_s)
        return max(base + float(u), 0.0)

    def sent_after_sync(self, k: int) -> float:
        """When the host sends cycle k's torque, s after its SYNC: what it can measure."""
        return max(self.of_cycle(k) - self.unseen_s, 0.0)


class LockstepClock:
    """The host's clock in a lockstep run (``hil.loop.Runner``'s ``clock``), on plant time:
    SYNC k sent at t_k = k * period_s; with a ``BusDelay``, cycle k's torque RPDO1 sent at
    t_k + ``sent_after_sync(k)``. The host's frames reach it through ``ClockedBus``; the host's
    compute takes no time on it. A delay over one period sets it back at the next SYNC (the
    torque frames are still in flight when the next cycle starts), so each cycle measures its
    own delay."""

    def __init__(self, period_s: float, bus_delay: BusDelay | None = None):
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.period_s, self.bus_delay = float(period_s), bus_delay
        self._t, self._k = 0.0, -1

    def now(self) -> float:
        return self._t

    def sleep_until(self, t_s: float, spin_s: float) -> None:
        self._t = max(self._t, float(t_s))

    def host_sent(self, can_id: int) -> None:
        kind, _ = frame_kind(can_id)
        if kind == "sync":
            self._k += 1
            self._t = self._k * self.period_s
        elif kind == "rpdo1" and self._k >= 0 and self.bus_delay is not None:
            self._t = max(self._t, self._k * self.period_s + self.bus_delay.sent_after_sync(self._k))


class ClockedBus(can.BusABC):
    """The host's side of a lockstep bus: ``bus`` with every frame sent told to ``clock`` first
    (``LockstepClock.host_sent``). Receives from ``bus``; shutting it down leaves ``bus`` open."""

    def __init__(self, bus: can.BusABC, clock: LockstepClock, **kwargs):
        self._inner, self._lockstep = bus, clock
        super().__init__(channel=getattr(bus, "channel_info", "clocked"), **kwargs)
        self.channel_info = f"{getattr(bus, 'channel_info', 'bus')} (lockstep clock)"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._lockstep.host_sent(msg.arbitration_id)
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        return self._inner.recv(timeout), False


@dataclass(frozen=True)
class VirtualConfig:
    node_ids: tuple[int, ...] = (1, 2, 3, 4)
    mode: str = "lockstep"  # "lockstep" or "realtime"
    period_s: float = 1e-3  # lockstep: plant time per SYNC
    realtime_tick_s: float = 1e-3  # realtime: plant thread tick
    units: DriveUnits = DriveUnits()
    bus_delay: BusDelay | None = None  # lockstep: torque applied D_k after SYNC k (None: at once)

    def __post_init__(self) -> None:
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        if len(self.node_ids) != 4 or len(set(self.node_ids)) != 4:
            raise ValueError(f"the Ragnar has four distinct drives, got node ids {self.node_ids}")
        if self.period_s <= 0 or self.realtime_tick_s <= 0:
            raise ValueError("period_s and realtime_tick_s must be positive")
        if self.bus_delay is not None and self.mode != "lockstep":
            raise ValueError("a bus delay (VirtualConfig.bus_delay) runs in lockstep only")



# ---- frame classification and fault rules ---------------------------------------------------

_FUNCTION_KIND = {
    0x180: "tpdo1", 0x200: "rpdo1", 0x280: "tpdo2", 0x300: "rpdo2", 0x380: "tpdo3", 0x400: "rpdo3",
    0x480: "tpdo4", 0x500: "rpdo4", 0x580: "sdo_response", 0x600: "sdo_request", 0x700: "heartbeat",
}


_KINDS = frozenset(_FUNCTION_KIND.values()) | {"nmt", "sync", "emcy"}


def frame_kind(cob_id: int) -> tuple[str, int | None]:
    """(kind, node id) of an 11-bit COB-ID in the CiA 301 predefined connection set."""
    if cob_id == 0x000:
        return "nmt", None
    if cob_id == 0x080:
        return "sync", None
    if 0x081 <= cob_id <= 0x0FF:
        return "emcy", cob_id & 0x7F
    kind = _FUNCTION_KIND.get(cob_id & 0x780)
    if kind is None:
        return "other", None
    return kind, cob_id & 0x7F


@dataclass
class FrameFault:
    """Drop or delay frames matching a kind (prefix: "tpdo" matches tpdo1..4), node and/or COB-ID."""

    action: str  # "drop" or "delay"
    kind: str | None = None
    node_id: int | None = None
    cob_id: int | None = None
    delay_s: float = 0.0
    remaining: int | None = None  # frames still to affect; None: all

    def __post_init__(self) -> None:
        if self.action not in ("drop", "delay"):
            raise ValueError(f"action must be 'drop' or 'delay', got {self.action!r}")
        if self.kind is not None and not any(k.startswith(self.kind) for k in _KINDS):
            raise ValueError(f"unknown frame kind {self.kind!r}; kinds are {sorted(_KINDS)}")
        if self.delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {self.delay_s}")

    def matches(self, cob_id: int) -> bool:
        if self.remaining is not None and self.remaining <= 0:
            return False
        kind, node_id = frame_kind(cob_id)
        return (
            (self.cob_id is None or self.cob_id == cob_id)
            and (self.kind is None or kind.startswith(self.kind))
            and (self.node_id is None or self.node_id == node_id)
        )


class _PeriodicTask:
    """Stand-in for canopen's periodic task (heartbeat), run by the robot's clock thread."""

    def __init__(self, robot: "VirtualRagnar", can_id: int, data: bytes, period_s: float):
        self.robot, self.can_id, self.data, self.period_s = robot, can_id, bytes(data), period_s
        self.next_due = robot._clock()

    def stop(self) -> None:
        with self.robot._lock:
            if self in self.robot._tasks:
                self.robot._tasks.remove(self)

    def update(self, data: bytes) -> None:
        self.data = bytes(data)


class _VirtualNetwork(canopen.Network):
    NOTIFIER_CYCLE = 0.05

    def __init__(self, bus: can.BusABC, robot: "VirtualRagnar"):
        super().__init__(bus)
        self._robot = robot

    def raw_send(self, can_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        with self.send_lock:
            self.bus.send(msg)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._robot._outgoing(can_id, bytes(data))

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> _PeriodicTask:
        return self._robot._add_task(can_id, bytes(data or b""), period)

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._robot._incoming(can_id, bytes(data), timestamp)

    def dispatch(self, can_id: int, data: bytes, timestamp: float) -> None:
        super().notify(can_id, bytearray(data), timestamp)


class VirtualRagnar:
    """Four emulated PD4-C drives on ``bus`` around ``plant``. Start with ``start()`` or ``with``.

    Fault injection methods take ``at_cycle``: None applies now, k applies at SYNC k (step 3 of
    the timing in the module docstring), which is what makes lockstep tests deterministic.
    """

    def __init__(self, bus: can.BusABC, plant: ArmPlant, config: VirtualConfig = VirtualConfig(),
                 clock: Callable[[], float] = time.monotonic):
        self.bus, self.plant, self.config = bus, plant, config
        # with a bus delay the emulator's heartbeats and host-loss times run on plant time from
        # SYNC 0 on (bring-up, before it, on ``clock``: plant time stands still there)
        self._wall = clock
        self._clock = clock if config.bus_delay is None else self._plant_clock
        self._torque_due: list[tuple[float, int, int]] = []  # (plant time, drive index, per mille)
        self._last_due = -math.inf
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._tasks: list[_PeriodicTask] = []
        self._faults: list[FrameFault] = []
        self._delayed: list[tuple[float, str, int, bytes, float]] = []
        self._scheduled: dict[int, list[Callable[[], None]]] = {}
        self._cycle = -1
        self._virtual_time = 0.0
        self._last_tick: float | None = None
        self._running = False
        self._clock_thread: threading.Thread | None = None
        self.plant_error: str | None = None
        self.errors: list[str] = []  # exceptions raised while handling a frame (an emulator bug)
        self.network = _VirtualNetwork(bus, self)
        self.drives: list[VirtualDrive] = []
        for i, node_id in enumerate(config.node_ids):
            drv = VirtualDrive(node_id, i, self._lock, self._now, self._outgoing)
            self.network.add_node(drv.node)
            self.drives.append(drv)
        self.network.subscribe(0x080, self._on_sync)
        self.network.subscribe(0x000, self._on_nmt)

    # ---- life cycle ---------------------------------------------------------------------

    def start(self) -> "VirtualRagnar":
        with self._lock:
            self._running = True
            self._sample()
        self.network.connect()
        self._clock_thread = threading.Thread(target=self._clock_loop, name="virtual-ragnar-clock", daemon=True)
        self._clock_thread.start()
        with self._lock:
            for drv in self.drives:
                drv.boot()
        return self

    def stop(self) -> None:
        with self._lock:
            self._running = False
            for _, index, value in self._torque_due:  # the last torques sent are the drives' targets
                self.drives[index].target_permille = value
            self._torque_due.clear()
            self._wake.notify_all()
        if self._clock_thread is not None:
            self._clock_thread.join(1.0)
        if self.network.notifier is not None:
            self.network.notifier.stop(1.0)
            self.network.notifier = None

    def __enter__(self) -> "VirtualRagnar":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- observation --------------------------------------------------------------------

    def _drive(self, node_id: int) -> VirtualDrive:
        for drv in self.drives:
            if drv.node_id == node_id:
                return drv
        raise KeyError(f"no virtual drive with node id {node_id}; have {self.config.node_ids}")

    def state(self, node_id: int) -> str:
        with self._lock:
            return self._drive(node_id).state

    def statusword(self, node_id: int) -> int:
        with self._lock:
            return self._drive(node_id).statusword

    def nmt_state(self, node_id: int) -> str:
        with self._lock:
            return self._drive(node_id).node.nmt.state

    def target_torque_permille(self) -> np.ndarray:
        with self._lock:
            return np.array([drv.target_permille for drv in self.drives])

    def consumer_seen(self, node_id: int) -> float | None:
        """When the drive last saw the heartbeat it consumes (None: not monitoring)."""
        with self._lock:
            return self._drive(node_id).producer_seen_s

    def host_loss(self, node_id: int) -> list[HostLoss]:
        """Every consumer-heartbeat expiry of a drive so far."""
        with self._lock:
            return list(self._drive(node_id).host_losses)

    def applied_torque_permille(self) -> np.ndarray:
        with self._lock:
            return np.array([drv.applied_permille for drv in self.drives])

    @property
    def cycle(self) -> int:
        """Index of the last SYNC seen (-1 before the first)."""
        return self._cycle

    # ---- fault injection ----------------------------------------------------------------

    def _at(self, at_cycle: int | None, action: Callable[[], None]) -> None:
        with self._lock:
            if at_cycle is None:
                action()
            else:
                self._scheduled.setdefault(at_cycle, []).append(action)

    def drop_frames(self, kind: str | None = None, node_id: int | None = None, cob_id: int | None = None,
                    count: int | None = None, at_cycle: int | None = None) -> FrameFault:
        """Drop matching frames in either direction (``count`` of them, or all)."""
        rule = FrameFault("drop", kind, node_id, cob_id, remaining=count)
        self._at(at_cycle, lambda: self._faults.append(rule))
        return rule

    def delay_frames(self, delay_s: float, kind: str | None = None, node_id: int | None = None,
                     cob_id: int | None = None, count: int | None = None, at_cycle: int | None = None) -> FrameFault:
        """Delay matching frames by ``delay_s`` (lockstep: plant time, released at a SYNC)."""
        rule = FrameFault("delay", kind, node_id, cob_id, delay_s=delay_s, remaining=count)
        self._at(at_cycle, lambda: self._faults.append(rule))
        return rule

    def clear_frame_faults(self, at_cycle: int | None = None) -> None:
        self._at(at_cycle, self._faults.clear)

    def set_fault(self, node_id: int, error_code: int = 0x1000, persistent: bool = False,
                  at_cycle: int | None = None) -> None:
        """Put a drive into FAULT (torque off, EMCY sent). ``persistent``: a reset does not clear it."""
        drv = self._drive(node_id)
        self._at(at_cycle, lambda: drv.enter_fault(error_code, persistent))

    def stop_heartbeat(self, node_id: int, at_cycle: int | None = None) -> None:
        self._at(at_cycle, self._drive(node_id).stop_heartbeat)

    def freeze_encoder(self, node_id: int, frozen: bool = True, at_cycle: int | None = None) -> None:
        """Hold the drive's position actual at its last value (velocity reads 0)."""
        drv = self._drive(node_id)
        self._at(at_cycle, lambda: setattr(drv, "frozen", frozen))

    def ignore_controlword(self, node_id: int, controlwords: Iterable[int] | None = None,
                           at_cycle: int | None = None) -> None:
        """The drive stores these controlwords (None: every one) but its state machine does not
        react to them, so the host never sees the transition confirmed. ``()`` undoes it."""
        drv = self._drive(node_id)
        ignored = None if controlwords is None else frozenset(controlwords)
        self._at(at_cycle, lambda: setattr(drv, "ignored_controlwords", ignored))

    def set_wrench(self, w: np.ndarray, at_cycle: int | None = None) -> None:
        w = np.asarray(w, dtype=np.float64).copy()
        if w.shape != (4,):
            raise ValueError(f"wrench must be (4,) [Fx, Fy, Fz, Mphi], got shape {w.shape}")
        self._at(at_cycle, lambda: self.plant.set_wrench(w))

    # ---- clock --------------------------------------------------------------------------

    def _plant_clock(self) -> float:
        return self._virtual_time if self._cycle >= 0 else self._wall()

    def _now(self) -> float:
        return self._virtual_time if self.config.mode == "lockstep" else self._clock()

    def _add_task(self, can_id: int, data: bytes, period_s: float) -> _PeriodicTask:
        task = _PeriodicTask(self, can_id, data, period_s)
        with self._lock:
            self._tasks.append(task)
            self._wake.notify_all()
        return task

    def _clock_loop(self) -> None:
        tick = self.config.realtime_tick_s
        with self._lock:
            while self._running:
                now = self._clock()
                try:
                    self._check_consumers(now)
                    self._run_tasks(now)
                    if self.config.mode == "realtime" and self._last_tick is not None:
                        # whole ticks only (the rest carries over): one plant substep per tick
                        # when the tick is the plant's dt, instead of two short ones
                        n_ticks = int((now - self._last_tick) / tick)
                        if n_ticks > 0:
                            self._advance(n_ticks * tick)
                            self._last_tick += n_ticks * tick
                            self._sample()  # what the next SYNC reports: the plant as of now
                        self._release_delayed(now)
                        for drv in self.drives:
                            drv.event_tpdos()
                except Exception as exc:  # e.g. a bus send error: keep the clock running, keep the error
                    self.errors.append(f"clock thread: {exc!r}")
                due = [task.next_due for task in self._tasks]
                if self.config.mode == "realtime" and self._last_tick is not None:
                    due.append(self._last_tick + tick)
                due.extend(drv.producer_seen_s + drv.consumer_timeout_s for drv in self.drives
                           if drv.producer_seen_s is not None)
                wait = min(due) - self._clock() if due else 0.05
                self._wake.wait(min(max(wait, 0.0), 0.05))

    def _run_tasks(self, now: float) -> None:
        for task in list(self._tasks):
            if now >= task.next_due:
                task.next_due = max(task.next_due + task.period_s, now)
                self._outgoing(task.can_id, task.data)

    # ---- frames in and out --------------------------------------------------------------

    def _match_fault(self, cob_id: int) -> FrameFault | None:
        for rule in self._faults:
            if rule.matches(cob_id):
                if rule.remaining is not None:
                    rule.remaining -= 1
                return rule
        return None

    def _outgoing(self, can_id: int, data: bytes) -> None:
        with self._lock:
            rule = self._match_fault(can_id)
            if rule is not None:
                if rule.action == "delay":
                    self._delayed.append((self._now() + rule.delay_s, "tx", can_id, data, 0.0))
                return
            self.network.raw_send(can_id, data)

    def _incoming(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._lock:
            try:
                rule = self._match_fault(can_id)
                if rule is not None:
                    if rule.action == "delay":
                        self._delayed.append((self._now() + rule.delay_s, "rx", can_id, data, timestamp))
                    return
                self._dispatch(can_id, data, timestamp)
            except Exception as exc:  # canopen's listener would only log it; keep it for the tests
                self.errors.append(f"frame 0x{can_id:03X} {data.hex()}: {exc!r}")
                raise

    def _dispatch(self, can_id: int, data: bytes, timestamp: float) -> None:
        kind, node_id = frame_kind(can_id)
        if kind == "heartbeat":
            self._on_heartbeat(node_id)
        if kind == "sdo_request":
            drv = next((x for x in self.drives if x.node_id == node_id), None)
            if drv is not None and drv.node.nmt.state == "STOPPED":
                return  # no SDO in NMT stopped
        self.network.dispatch(can_id, data, timestamp)
        for drv in self.drives:
            number = drv.rpdo_cob_ids.get(can_id)
            if number is not None:
                if self.config.bus_delay is not None and self._cycle >= 0:
                    self._delayed_rpdo(drv, number, data)
                else:
                    drv.on_rpdo(number, data)

    def _delayed_rpdo(self, drv: VirtualDrive, number: int, data: bytes) -> None:
        """An RPDO after SYNC k on a delaying bus: its controlword acts now, its torque from
        t_k + D_k (not before the torque sent before it)."""
        queued = [value for _, index, value in self._torque_due if index == drv.index]
        before = drv.target_permille
        drv.target_permille = queued[-1] if queued else before  # what the frame overwrites
        latest = drv.target_permille
        drv.on_rpdo(number, data)
        value, drv.target_permille = drv.target_permille, before
        k = self._cycle
        if k == 0 and not queued:  # the delay line starts full of the first torque, as offline
            drv.target_permille = value
        if value == latest:
            return  # no torque in it, or the same again
        due = max(k * self.config.period_s + self.config.bus_delay.of_cycle(k), self._last_due)
        self._last_due = due
        self._torque_due.append((due, drv.index, int(value)))

    def _release_delayed(self, now: float) -> None:
        due = sorted((item for item in self._delayed if item[0] <= now), key=lambda item: item[0])
        self._delayed = [item for item in self._delayed if item[0] > now]
        for _, direction, can_id, data, timestamp in due:
            if direction == "tx":
                self.network.raw_send(can_id, data)
            else:
                self._dispatch(can_id, data, timestamp)

    # ---- consumer heartbeat (host loss) -------------------------------------------------

    def _on_heartbeat(self, producer: int) -> None:
        now = self._clock()
        self._check_consumers(now)  # a heartbeat that comes too late does not undo the expiry
        for drv in self.drives:
            drv.on_heartbeat(producer, now)

    def _check_consumers(self, now: float) -> None:
        for drv in self.drives:
            drv.check_consumer(now)

    # ---- SYNC, NMT ----------------------------------------------------------------------

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._lock:
            self._check_consumers(self._clock())
            self._cycle += 1
            k = self._cycle
            if self.config.mode == "lockstep":
                if k > 0:
                    self._advance_delayed((k - 1) * self.config.period_s, k * self.config.period_s)
                self._virtual_time = k * self.config.period_s
                self._release_delayed(self._virtual_time)
                if self.config.bus_delay is not None:
                    if k == 0:  # the heartbeats move to plant time: one now, then on its schedule
                        for task in self._tasks:
                            task.next_due = 0.0
                        for drv in self.drives:
                            if drv.producer_seen_s is not None:
                                drv.producer_seen_s = 0.0
                    self._run_tasks(self._virtual_time)
            elif self._last_tick is None:
                self._last_tick = self._clock()  # the real-time plant clock starts at SYNC 0
                self._wake.notify_all()
            actions = self._scheduled.pop(k, [])
            for action in actions:
                action()
            if self.config.mode == "lockstep" or actions:
                self._sample()  # in real time the clock thread samples after every tick
            for drv in self.drives:
                drv.on_sync()

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2:
            return
        command, target = data[0], data[1]
        with self._lock:
            for drv in self.drives:
                if target not in (0, drv.node_id):
                    continue
                if command in (0x81, 0x82):
                    drv.reset(application=command == 0x81)
                elif command == 0x01:
                    drv.on_nmt_start()

    # ---- plant --------------------------------------------------------------------------

    def _advance_delayed(self, t0: float, t1: float) -> None:
        """The plant from t0 to t1, each delayed torque applied at its time (1 ns early counts)."""
        t = t0
        while self._torque_due and self._torque_due[0][0] < t1 - 1e-9:
            due, index, value = self._torque_due.pop(0)
            if due > t + 1e-9:
                self._advance(due - t)
                t = due
            self.drives[index].target_permille = value
        self._advance(t1 - t)

    def _advance(self, duration_s: float) -> None:
        if duration_s <= 0:
            return
        tau_permille = np.zeros(len(self.drives))
        for drv in self.drives:
            tau_permille[drv.index] = drv.ramp_torque(duration_s)
        if self.plant_error is not None:
            return  # the plant failed: the robot stands still, every drive is in FAULT
        try:
            self.plant.step(permille_to_arm_torque(tau_permille, self.config.units), duration_s)
        except Exception as exc:
            self._plant_failed(f"plant step failed at cycle {self._cycle}: {exc!r}")

    def _plant_failed(self, reason: str) -> None:
        """A broken plant is a broken robot: every drive faults with EMCY 0xFF00; kept in plant_error."""
        if self.plant_error is None:
            self.plant_error = reason
            for drv in self.drives:
                drv.enter_fault(0xFF00, persistent=True)

    def _sample(self) -> None:
        units = self.config.units
        try:
            counts = arm_rad_to_counts(self.plant.theta(), units)
            velocity = arm_rad_s_to_velocity_raw(self.plant.theta_dot(), units)
        except Exception as exc:
            self._plant_failed(f"plant state unusable at cycle {self._cycle}: {exc}")
            return
        for drv in self.drives:
            drv.sample(counts[drv.index], velocity[drv.index])
