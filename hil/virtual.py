"""A virtual Ragnar: four emulated PD4-C drives on a python-can bus around an injected plant.

Each drive is a ``canopen.LocalNode`` (SDO server, NMT slave with heartbeat producer, EMCY
producer) over the object dictionary of ``objects.build_object_dictionary``, plus what a PD4-C does
with it: the CiA 402 state machine driven by the controlword, PDOs packed and unpacked from the
mapping the host wrote (CiA 301 rules for changing a mapping are enforced), torque applied only
in OPERATION ENABLED, limited to 0x6072 and rate-limited by 0x6087.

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

import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, NamedTuple, Protocol

import can
import canopen
import numpy as np
from canopen.objectdictionary import datatypes as od_types
from canopen.sdo import SdoAbortedError

from hil.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_QUICK_STOP,
    FAULT,
    FAULT_REACTION_ACTIVE,
    MODE_PROFILE_TORQUE,
    OPERATION_ENABLED,
    SWITCH_ON_DISABLED,
    cia402_next,
    statusword_of,
)
from hil.objects import (
    PDO_DISABLED,
    PDO_MAPPABLE,
    RPDO_COM,
    RPDO_MAP,
    TPDO_COM,
    TPDO_MAP,
    build_object_dictionary,
    variable,
)
from hil.units import DriveUnits, arm_rad_s_to_velocity_raw, arm_rad_to_counts, int32_wrap, permille_to_arm_torque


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
class VirtualConfig:
    node_ids: tuple[int, ...] = (1, 2, 3, 4)
    mode: str = "lockstep"  # "lockstep" or "realtime"
    period_s: float = 1e-3  # lockstep: plant time per SYNC
    realtime_tick_s: float = 1e-3  # realtime: plant thread tick
    units: DriveUnits = DriveUnits()

    def __post_init__(self) -> None:
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        if len(self.node_ids) != 4 or len(set(self.node_ids)) != 4:
            raise ValueError(f"the Ragnar has four distinct drives, got node ids {self.node_ids}")
        if self.period_s <= 0 or self.realtime_tick_s <= 0:
            raise ValueError("period_s and realtime_tick_s must be positive")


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


# ---- emulated drive -------------------------------------------------------------------------

_PDO_COM = {base + n: (kind, n) for kind, base in (("tpdo", TPDO_COM), ("rpdo", RPDO_COM)) for n in range(4)}
_PDO_MAP = {base + n: (kind, n) for kind, base in (("tpdo", TPDO_MAP), ("rpdo", RPDO_MAP)) for n in range(4)}
ABORT_VALUE_RANGE = 0x0609_0030
ABORT_CANNOT_MAP = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_DEVICE_STATE = 0x0800_0022


class _PdoConfig(NamedTuple):
    valid: bool
    cob_id: int
    transmission_type: int
    inhibit_100us: int
    event_timer_ms: int
    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits)
    fmt: struct.Struct


_STRUCT_CODE = {od_types.INTEGER8: "b", od_types.UNSIGNED8: "B", od_types.INTEGER16: "h",
                od_types.UNSIGNED16: "H", od_types.INTEGER32: "i", od_types.UNSIGNED32: "I"}


@dataclass
class _TpdoState:
    last_data: bytes | None = None
    last_time: float = -np.inf
    sync_count: int = 0


class HostLoss(NamedTuple):
    """A consumer-heartbeat expiry: the producer's last heartbeat, when the consumer time ran
    out after it, and when the drive took its 0x6007 reaction (clock seconds)."""

    last_seen_s: float
    expired_s: float
    acted_s: float
    state_before: str
    state_after: str


@dataclass
class _Drive:
    node: canopen.LocalNode
    index: int
    state: str = SWITCH_ON_DISABLED
    controlword: int = 0
    target_permille: int = 0
    applied_permille: float = 0.0
    counts: int = 0
    velocity_raw: int = 0
    frozen: bool = False
    fault_code: int = 0
    fault_active: bool = False  # the fault condition is still there: a reset does not clear it
    ignored_controlwords: frozenset[int] | None = frozenset()  # None: all
    heartbeat_stopped: bool = False
    tpdo: list[_TpdoState] = field(default_factory=lambda: [_TpdoState() for _ in range(4)])
    rpdo_cob_ids: dict[int, int] = field(default_factory=dict)  # cob id -> rpdo number 0..3
    pdo_cache: dict[tuple[str, int], Any] = field(default_factory=dict)  # _PdoConfig, and the TPDO plan
    max_torque_permille: int = 0  # 0x6072
    torque_slope_permille_per_s: int = 0  # 0x6087
    mode: int = 0  # 0x6060
    consumer_producer: int = 0  # 0x1016:01 bits 23..16: the node whose heartbeat is consumed (0: none)
    consumer_timeout_s: float = 0.0  # 0x1016:01 bits 15..0
    abort_option: int = 1  # 0x6007
    producer_seen_s: float | None = None  # last heartbeat of the consumed producer; None: not monitoring
    host_losses: list[HostLoss] = field(default_factory=list)

    @property
    def node_id(self) -> int:
        return self.node.id

    @property
    def statusword(self) -> int:
        return statusword_of(self.state)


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
        self._clock = clock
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
        self.drives: list[_Drive] = []
        for i, node_id in enumerate(config.node_ids):
            node = canopen.LocalNode(node_id, build_object_dictionary(node_id))
            self.network.add_node(node)
            drv = _Drive(node=node, index=i)
            node.add_read_callback(lambda index, subindex, od, drv=drv: self._on_read(drv, index, subindex))
            node.add_write_callback(
                lambda index, subindex, od, data, drv=drv: self._on_write(drv, index, subindex, data)
            )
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
                self._boot(drv)
        return self

    def stop(self) -> None:
        with self._lock:
            self._running = False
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

    def _drive(self, node_id: int) -> _Drive:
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
        self._at(at_cycle, lambda: self._enter_fault(drv, error_code, persistent))

    def stop_heartbeat(self, node_id: int, at_cycle: int | None = None) -> None:
        drv = self._drive(node_id)

        def action() -> None:
            drv.heartbeat_stopped = True
            drv.node.nmt.stop_heartbeat()

        self._at(at_cycle, action)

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
                    for task in list(self._tasks):
                        if now >= task.next_due:
                            task.next_due = max(task.next_due + task.period_s, now)
                            self._outgoing(task.can_id, task.data)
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
                            self._event_tpdos(drv)
                except Exception as exc:  # e.g. a bus send error: keep the clock running, keep the error
                    self.errors.append(f"clock thread: {exc!r}")
                due = [task.next_due for task in self._tasks]
                if self.config.mode == "realtime" and self._last_tick is not None:
                    due.append(self._last_tick + tick)
                due.extend(drv.producer_seen_s + drv.consumer_timeout_s for drv in self.drives
                           if drv.producer_seen_s is not None)
                wait = min(due) - self._clock() if due else 0.05
                self._wake.wait(min(max(wait, 0.0), 0.05))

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
                self._on_rpdo(drv, number, data)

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
            if drv.consumer_producer == producer and drv.consumer_timeout_s > 0:
                drv.producer_seen_s = now

    def _check_consumers(self, now: float) -> None:
        for drv in self.drives:
            seen = drv.producer_seen_s
            if seen is None or now - seen <= drv.consumer_timeout_s:
                continue
            drv.producer_seen_s = None  # monitoring starts again with the next heartbeat
            before = drv.state
            after = {1: FAULT,
                     2: cia402_next(before, CW_DISABLE_VOLTAGE, drv.controlword, False),
                     3: cia402_next(before, CW_QUICK_STOP, drv.controlword, False)}.get(drv.abort_option, before)
            drv.host_losses.append(HostLoss(seen, seen + drv.consumer_timeout_s, now, before, after))
            if after == FAULT:
                drv.fault_code, drv.fault_active = 0x8130, False
            self._set_state(drv, after)  # sets the state before sending: a bus without the host may refuse frames
            drv.node.emcy.send(0x8130, 0x11)  # heartbeat error; error register: generic + communication

    # ---- SYNC, NMT, RPDO ----------------------------------------------------------------

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._lock:
            self._check_consumers(self._clock())
            self._cycle += 1
            k = self._cycle
            if self.config.mode == "lockstep":
                if k > 0:
                    self._advance(self.config.period_s)
                self._virtual_time = k * self.config.period_s
                self._release_delayed(self._virtual_time)
            elif self._last_tick is None:
                self._last_tick = self._clock()  # the real-time plant clock starts at SYNC 0
                self._wake.notify_all()
            actions = self._scheduled.pop(k, [])
            for action in actions:
                action()
            if self.config.mode == "lockstep" or actions:
                self._sample()  # in real time the clock thread samples after every tick
            for drv in self.drives:
                if drv.node.nmt.state != "OPERATIONAL":
                    continue
                sync_plan, _ = self._tpdo_plan(drv)
                for n, tt in sync_plan:
                    st = drv.tpdo[n]
                    if tt == 0:
                        data_now = self._pack(drv, n)
                        if data_now != st.last_data:
                            self._send_tpdo(drv, n, data_now)
                        continue
                    st.sync_count += 1
                    if st.sync_count >= tt:
                        st.sync_count = 0
                        self._send_tpdo(drv, n, self._pack(drv, n))
                self._event_tpdos(drv)

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2:
            return
        command, target = data[0], data[1]
        with self._lock:
            for drv in self.drives:
                if target not in (0, drv.node_id):
                    continue
                if command in (0x81, 0x82):
                    self._reset(drv, application=command == 0x81)
                elif command == 0x01:
                    for st in drv.tpdo:
                        st.last_data, st.sync_count = None, 0
                    self._event_tpdos(drv)

    def _boot(self, drv: _Drive) -> None:
        drv.node.nmt.send_command(0x81)  # initialising: boot-up frame
        drv.node.nmt.send_command(0x80)  # pre-operational; heartbeat from 0x1017
        if drv.heartbeat_stopped:
            drv.node.nmt.stop_heartbeat()

    def _reset(self, drv: _Drive, application: bool) -> None:
        drv.node.nmt.stop_heartbeat()
        drv.consumer_producer, drv.consumer_timeout_s, drv.producer_seen_s = 0, 0.0, None  # 0x1016 is reset
        if application:
            drv.abort_option = 1
            drv.node.data_store.clear()
            drv.state, drv.controlword, drv.target_permille, drv.applied_permille = SWITCH_ON_DISABLED, 0, 0, 0.0
            drv.max_torque_permille = drv.torque_slope_permille_per_s = drv.mode = 0
        else:
            for index in [i for i in drv.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del drv.node.data_store[index]
        drv.pdo_cache.clear()
        drv.tpdo = [_TpdoState() for _ in range(4)]
        self._refresh_rpdo_subscriptions(drv)
        self._boot(drv)

    def _on_rpdo(self, drv: _Drive, number: int, data: bytes) -> None:
        """Apply a received PDO, mapped objects in map order; only in NMT operational."""
        if drv.node.nmt.state != "OPERATIONAL":
            return
        config = self._pdo(drv, "rpdo", number)
        if len(data) < config.fmt.size:
            drv.node.emcy.send(0x8210, 0x10)  # PDO not processed due to length error
            return
        for (index, _, _), value in zip(config.entries, config.fmt.unpack_from(data)):
            self._apply(drv, index, value)

    # ---- object access ------------------------------------------------------------------

    _LIVE = (0x6041, 0x6064, 0x606C, 0x6077, 0x6060, 0x6061, 0x6040, 0x6071)

    def _on_read(self, drv: _Drive, index: int, subindex: int):
        with self._lock:
            if index in self._LIVE:
                return self._live(drv, index)
            if index == 0x603F:
                return drv.fault_code
            if index == 0x1001:
                return 0x01 if drv.state in (FAULT, FAULT_REACTION_ACTIVE) else 0x00
            return None

    def _stored(self, drv: _Drive, index: int, subindex: int) -> int:
        obj = variable(drv.node.object_dictionary, index, subindex)
        raw = drv.node.data_store.get(index, {}).get(subindex)
        return obj.decode_raw(raw) if raw is not None else obj.default

    def _apply(self, drv: _Drive, index: int, value: int) -> None:
        """What the drive does with a new value of a PDO-writable object."""
        if index == 0x6040:
            previous = drv.controlword
            drv.controlword = value
            ignored = drv.ignored_controlwords is None or value in drv.ignored_controlwords
            if ignored or (value == previous and drv.state != FAULT):
                return  # the same level again: no new transition
            new_state = cia402_next(drv.state, value, previous, drv.fault_active)
            if drv.state == FAULT and new_state != FAULT:
                drv.fault_code = 0
                drv.node.emcy.reset()
            self._set_state(drv, new_state)
        elif index == 0x6071:
            drv.target_permille = int(value)
        elif index == 0x6060:
            if value not in (0, MODE_PROFILE_TORQUE):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            drv.mode = int(value)

    def _on_write(self, drv: _Drive, index: int, subindex: int, data: bytes) -> None:
        with self._lock:
            obj = variable(drv.node.object_dictionary, index, subindex)
            value = obj.decode_raw(bytes(data))
            if index in (0x6040, 0x6071, 0x6060):
                self._apply(drv, index, value)
            elif index == 0x6072:
                drv.max_torque_permille = int(value)
            elif index == 0x6087:
                drv.torque_slope_permille_per_s = int(value)
            elif index == 0x1016 and subindex == 1:
                drv.consumer_producer, drv.consumer_timeout_s = (value >> 16) & 0x7F, (value & 0xFFFF) / 1000
                drv.producer_seen_s = None
            elif index == 0x6007:
                drv.abort_option = int(value)
            elif index == 0x1017 and drv.heartbeat_stopped:
                drv.node.nmt.stop_heartbeat()
            elif index in _PDO_COM or index in _PDO_MAP:
                self._check_pdo_write(drv, index, subindex, value)

    def _check_pdo_write(self, drv: _Drive, index: int, subindex: int, value: int) -> None:
        if index in _PDO_COM:
            kind, n = _PDO_COM[index]
            if subindex == 1:
                was_valid = not self._stored(drv, index, 1) & PDO_DISABLED
                now_valid = not value & PDO_DISABLED
                if was_valid and now_valid and value != self._stored(drv, index, 1):
                    raise SdoAbortedError(ABORT_VALUE_RANGE)  # CiA 301: disable before changing the COB-ID
                drv.pdo_cache.clear()
                drv.node.data_store.setdefault(index, {})[1] = struct.pack("<I", value)
                self._refresh_rpdo_subscriptions(drv)
            return
        kind, n = _PDO_MAP[index]
        com = (TPDO_COM if kind == "tpdo" else RPDO_COM) + n
        if not self._stored(drv, com, 1) & PDO_DISABLED:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # mapping of a valid PDO cannot change
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            entries = [self._stored(drv, index, sub) for sub in range(1, value + 1)]
            total = 0
            for entry in entries:
                obj_index, obj_bits = entry >> 16, entry & 0xFF
                if obj_index not in PDO_MAPPABLE or len(drv.node.object_dictionary[obj_index]) != obj_bits:
                    raise SdoAbortedError(ABORT_CANNOT_MAP)
                total += obj_bits
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
        elif self._stored(drv, index, 0) != 0:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: set sub-index 0 to 0 first
        drv.pdo_cache.clear()

    def _refresh_rpdo_subscriptions(self, drv: _Drive) -> None:
        drv.rpdo_cob_ids = {}
        for n in range(4):
            config = self._pdo(drv, "rpdo", n)
            if config.valid:
                drv.rpdo_cob_ids[config.cob_id] = n

    def _pdo(self, drv: _Drive, kind: str, n: int) -> _PdoConfig:
        """A PDO's communication and mapping parameters, cached until the next PDO write."""
        key = (kind, n)
        config = drv.pdo_cache.get(key)
        if config is None:
            com = (TPDO_COM if kind == "tpdo" else RPDO_COM) + n
            base = (TPDO_MAP if kind == "tpdo" else RPDO_MAP) + n
            cob = int(self._stored(drv, com, 1))
            entries = tuple(
                (e >> 16, (e >> 8) & 0xFF, e & 0xFF)
                for e in (int(self._stored(drv, base, sub)) for sub in range(1, int(self._stored(drv, base, 0)) + 1))
            )
            codes = "".join(_STRUCT_CODE[drv.node.object_dictionary[index].data_type] for index, _, _ in entries)
            config = _PdoConfig(
                valid=not cob & PDO_DISABLED, cob_id=cob & 0x7FF,
                transmission_type=int(self._stored(drv, com, 2)), inhibit_100us=int(self._stored(drv, com, 3)),
                event_timer_ms=int(self._stored(drv, com, 5)),
                entries=entries, fmt=struct.Struct("<" + codes),
            )
            drv.pdo_cache[key] = config
        return config

    def _tpdo_transmission(self, drv: _Drive, n: int) -> int | None:
        config = self._pdo(drv, "tpdo", n)
        return config.transmission_type if config.valid else None

    def _live(self, drv: _Drive, index: int) -> int:
        if index == 0x6041:
            return drv.statusword
        if index == 0x6064:
            return drv.counts
        if index == 0x606C:
            return drv.velocity_raw
        if index == 0x6077:
            return int(round(drv.applied_permille))
        if index == 0x6061 or index == 0x6060:
            return drv.mode
        if index == 0x6040:
            return drv.controlword
        if index == 0x6071:
            return drv.target_permille
        raise KeyError(f"0x{index:04X} is not PDO-mappable here")

    def _pack(self, drv: _Drive, n: int) -> bytes:
        config = self._pdo(drv, "tpdo", n)
        return config.fmt.pack(*(self._live(drv, index) for index, _, _ in config.entries))

    def _send_tpdo(self, drv: _Drive, n: int, data: bytes) -> None:
        st = drv.tpdo[n]
        st.last_data, st.last_time = data, self._now()
        self._outgoing(self._pdo(drv, "tpdo", n).cob_id, data)

    def _tpdo_plan(self, drv: _Drive) -> tuple[tuple[tuple[int, int], ...], tuple[int, ...]]:
        """The valid TPDOs as ((n, transmission type) of the SYNC ones, n of the event-driven
        ones), cached with the PDO parameters."""
        plan = drv.pdo_cache.get(("plan", 0))
        if plan is None:
            types = [(n, self._tpdo_transmission(drv, n)) for n in range(4)]
            plan = drv.pdo_cache[("plan", 0)] = (
                tuple((n, tt) for n, tt in types if tt is not None and tt <= 240),
                tuple(n for n, tt in types if tt in (254, 255)))
        return plan

    def _event_tpdos(self, drv: _Drive) -> None:
        """Event-driven TPDOs (254/255): sent on a change of their data or when the event timer expires."""
        if drv.node.nmt.state != "OPERATIONAL":
            return
        for n in self._tpdo_plan(drv)[1]:
            data = self._pack(drv, n)
            st = drv.tpdo[n]
            config = self._pdo(drv, "tpdo", n)
            since = self._now() - st.last_time
            expired = config.event_timer_ms > 0 and since >= config.event_timer_ms / 1000.0
            inhibited = since < config.inhibit_100us * 1e-4
            if (data != st.last_data or expired) and not inhibited:
                self._send_tpdo(drv, n, data)

    # ---- drive physics ------------------------------------------------------------------

    def _set_state(self, drv: _Drive, state: str) -> None:
        drv.state = state
        if state != OPERATION_ENABLED:
            drv.applied_permille = 0.0
        self._event_tpdos(drv)

    def _enter_fault(self, drv: _Drive, error_code: int, persistent: bool) -> None:
        drv.fault_code, drv.fault_active = error_code, persistent
        drv.node.emcy.send(error_code, 0x01)
        self._set_state(drv, FAULT)

    def _advance(self, duration_s: float) -> None:
        if duration_s <= 0:
            return
        tau_permille = np.zeros(len(self.drives))
        for drv in self.drives:
            if drv.state == OPERATION_ENABLED:
                limit = drv.max_torque_permille
                target = min(max(drv.target_permille, -limit), limit)
                max_step = drv.torque_slope_permille_per_s * duration_s
                drv.applied_permille = min(max(target, drv.applied_permille - max_step), drv.applied_permille + max_step)
            else:
                drv.applied_permille = 0.0
            tau_permille[drv.index] = drv.applied_permille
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
                self._enter_fault(drv, 0xFF00, persistent=True)

    def _sample(self) -> None:
        units = self.config.units
        try:
            counts = arm_rad_to_counts(self.plant.theta(), units)
            velocity = arm_rad_s_to_velocity_raw(self.plant.theta_dot(), units)
        except Exception as exc:
            self._plant_failed(f"plant state unusable at cycle {self._cycle}: {exc}")
            return
        for drv in self.drives:
            if drv.frozen:
                drv.velocity_raw = 0
                continue
            drv.counts = int(int32_wrap(counts[drv.index]))
            drv.velocity_raw = int(velocity[drv.index])
