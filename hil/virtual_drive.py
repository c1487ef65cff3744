"""One emulated PD4-C: a ``canopen.LocalNode`` (SDO server, NMT slave with heartbeat producer, EMCY
producer) over ``objects.build_object_dictionary``, plus what the drive does with its objects.

``VirtualDrive`` owns its state: the CiA 402 state (``cia402.cia402_next``) driven by the
controlword, the PDO configuration the host wrote (CiA 301 rules for changing a mapping are
enforced) and the TPDO plan taken from it, the consumer heartbeat (host loss, 0x1016 / 0x6007),
and the torque it applies (only in OPERATION ENABLED, limited to 0x6072, rate-limited by 0x6087).
It does not own time or the bus: ``VirtualRagnar`` hands in its lock, its clock (``now``) and
``send`` (through the robot's frame faults), and calls it on SYNC, NMT, RPDO and heartbeat frames.
"""

from __future__ import annotations

import struct
import threading
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import canopen
import numpy as np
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
    PDO_COM_INDEX,
    PDO_DISABLED,
    PDO_MAP_INDEX,
    PDO_MAPPABLE,
    RPDO_COM,
    RPDO_MAP,
    STRUCT_CODE,
    TPDO_COM,
    TPDO_MAP,
    build_object_dictionary,
    variable,
)
from hil.units import int32_wrap

ABORT_VALUE_RANGE = 0x0609_0030
ABORT_CANNOT_MAP = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_DEVICE_STATE = 0x0800_0022


class PdoConfig(NamedTuple):
    valid: bool
    cob_id: int
    transmission_type: int
    inhibit_100us: int
    event_timer_ms: int
    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits)
    fmt: struct.Struct


@dataclass
class TpdoState:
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


class VirtualDrive:
    """Drive ``index`` (0..3, its arm) with CANopen node id ``node_id``.

    ``lock`` guards the state against the SDO server's callbacks (the robot's lock, held by the
    robot whenever it calls in); ``now()`` is the drive's time (TPDO inhibit and event timers);
    ``send(cob_id, data)`` puts a frame on the bus.
    """

    # Objects read from the drive's state, not from the object dictionary's store.
    LIVE = (0x6041, 0x6064, 0x606C, 0x6077, 0x6060, 0x6061, 0x6040, 0x6071)

    def __init__(self, node_id: int, index: int, lock: threading.RLock, now: Callable[[], float],
                 send: Callable[[int, bytes], None]):
        self.node = canopen.LocalNode(node_id, build_object_dictionary(node_id))
        self.index = index
        self._lock, self._now, self._send = lock, now, send
        self.state = SWITCH_ON_DISABLED
        self.controlword = 0
        self.target_permille = 0
        self.applied_permille = 0.0
        self.counts = 0
        self.velocity_raw = 0
        self.frozen = False
        self.fault_code = 0
        self.fault_active = False  # the fault condition is still there: a reset does not clear it
        self.ignored_controlwords: frozenset[int] | None = frozenset()  # None: all
        self.heartbeat_stopped = False
        self.tpdo = [TpdoState() for _ in range(4)]
        self.rpdo_cob_ids: dict[int, int] = {}  # cob id -> rpdo number 0..3
        self.pdo_cache: dict[tuple[str, int], Any] = {}  # PdoConfig, and the TPDO plan
        self.max_torque_permille = 0  # 0x6072
        self.torque_slope_permille_per_s = 0  # 0x6087
        self.mode = 0  # 0x6060
        self.consumer_producer = 0  # 0x1016:01 bits 23..16: the node whose heartbeat is consumed (0: none)
        self.consumer_timeout_s = 0.0  # 0x1016:01 bits 15..0
        self.abort_option = 1  # 0x6007
        self.producer_seen_s: float | None = None  # last heartbeat of the consumed producer; None: not monitoring
        self.host_losses: list[HostLoss] = []
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    @property
    def node_id(self) -> int:
        return self.node.id

    @property
    def statusword(self) -> int:
        return statusword_of(self.state)

    # ---- NMT, SYNC, RPDO ----------------------------------------------------------------

    def boot(self) -> None:
        self.node.nmt.send_command(0x81)  # initialising: boot-up frame
        self.node.nmt.send_command(0x80)  # pre-operational; heartbeat from 0x1017
        if self.heartbeat_stopped:
            self.node.nmt.stop_heartbeat()

    def stop_heartbeat(self) -> None:
        """Stop producing heartbeats, and stay silent after any later reset (a failed drive)."""
        self.heartbeat_stopped = True
        self.node.nmt.stop_heartbeat()

    def reset(self, application: bool) -> None:
        """NMT reset: application (every object back to its default) or communication (0x1000..0x1FFF)."""
        self.node.nmt.stop_heartbeat()
        self.consumer_producer, self.consumer_timeout_s, self.producer_seen_s = 0, 0.0, None  # 0x1016 is reset
        if application:
            self.abort_option = 1
            self.node.data_store.clear()
            self.state, self.controlword, self.target_permille, self.applied_permille = SWITCH_ON_DISABLED, 0, 0, 0.0
            self.max_torque_permille = self.torque_slope_permille_per_s = self.mode = 0
        else:
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
        self.pdo_cache.clear()
        self.tpdo = [TpdoState() for _ in range(4)]
        self._refresh_rpdo_subscriptions()
        self.boot()

    def on_nmt_start(self) -> None:
        """NMT start: every TPDO counts as not yet sent."""
        for st in self.tpdo:
            st.last_data, st.sync_count = None, 0
        self.event_tpdos()

    def on_sync(self) -> None:
        """Send the TPDOs due on this SYNC (synchronous ones), then any event-driven one due."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        sync_plan, _ = self._tpdo_plan()
        for n, tt in sync_plan:
            st = self.tpdo[n]
            if tt == 0:
                data_now = self._pack(n)
                if data_now != st.last_data:
                    self._send_tpdo(n, data_now)
                continue
            st.sync_count += 1
            if st.sync_count >= tt:
                st.sync_count = 0
                self._send_tpdo(n, self._pack(n))
        self.event_tpdos()

    def on_rpdo(self, number: int, data: bytes) -> None:
        """Apply a received PDO, mapped objects in map order; only in NMT operational."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        config = self._pdo("rpdo", number)
        if len(data) < config.fmt.size:
            self.node.emcy.send(0x8210, 0x10)  # PDO not processed due to length error
            return
        for (index, _, _), value in zip(config.entries, config.fmt.unpack_from(data)):
            self._apply(index, value)

    def event_tpdos(self) -> None:
        """Event-driven TPDOs (254/255): sent on a change of their data or when the event timer expires."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        for n in self._tpdo_plan()[1]:
            data = self._pack(n)
            st = self.tpdo[n]
            config = self._pdo("tpdo", n)
            since = self._now() - st.last_time
            expired = config.event_timer_ms > 0 and since >= config.event_timer_ms / 1000.0
            inhibited = since < config.inhibit_100us * 1e-4
            if (data != st.last_data or expired) and not inhibited:
                self._send_tpdo(n, data)

    # ---- consumer heartbeat (host loss) -------------------------------------------------

    def on_heartbeat(self, producer: int, now: float) -> None:
        if self.consumer_producer == producer and self.consumer_timeout_s > 0:
            self.producer_seen_s = now

    def check_consumer(self, now: float) -> None:
        """Take the 0x6007 reaction if the consumed heartbeat is later than 0x1016:01's time."""
        seen = self.producer_seen_s
        if seen is None or now - seen <= self.consumer_timeout_s:
            return
        self.producer_seen_s = None  # monitoring starts again with the next heartbeat
        before = self.state
        after = {1: FAULT,
                 2: cia402_next(before, CW_DISABLE_VOLTAGE, self.controlword, False),
                 3: cia402_next(before, CW_QUICK_STOP, self.controlword, False)}.get(self.abort_option, before)
        self.host_losses.append(HostLoss(seen, seen + self.consumer_timeout_s, now, before, after))
        if after == FAULT:
            self.fault_code, self.fault_active = 0x8130, False
        self._set_state(after)  # sets the state before sending: a bus without the host may refuse frames
        self.node.emcy.send(0x8130, 0x11)  # heartbeat error; error register: generic + communication

    # ---- drive physics ------------------------------------------------------------------

    def enter_fault(self, error_code: int, persistent: bool) -> None:
        self.fault_code, self.fault_active = error_code, persistent
        self.node.emcy.send(error_code, 0x01)
        self._set_state(FAULT)

    def ramp_torque(self, duration_s: float) -> float:
        """Move the applied torque towards the target for ``duration_s``; returns it, per mille."""
        if self.state == OPERATION_ENABLED:
            limit = self.max_torque_permille
            target = min(max(self.target_permille, -limit), limit)
            max_step = self.torque_slope_permille_per_s * duration_s
            self.applied_permille = min(max(target, self.applied_permille - max_step), self.applied_permille + max_step)
        else:
            self.applied_permille = 0.0
        return self.applied_permille

    def sample(self, counts: int, velocity_raw: int) -> None:
        """The encoder reads the plant (position counts, velocity in 0x606C units), unless frozen."""
        if self.frozen:
            self.velocity_raw = 0
            return
        self.counts = int(int32_wrap(counts))
        self.velocity_raw = int(velocity_raw)

    def _set_state(self, state: str) -> None:
        self.state = state
        if state != OPERATION_ENABLED:
            self.applied_permille = 0.0
        self.event_tpdos()

    # ---- object access ------------------------------------------------------------------

    def _on_read(self, index: int, subindex: int, od):
        with self._lock:
            if index in self.LIVE:
                return self._live(index)
            if index == 0x603F:
                return self.fault_code
            if index == 0x1001:
                return 0x01 if self.state in (FAULT, FAULT_REACTION_ACTIVE) else 0x00
            return None

    def _stored(self, index: int, subindex: int) -> int:
        obj = variable(self.node.object_dictionary, index, subindex)
        raw = self.node.data_store.get(index, {}).get(subindex)
        return obj.decode_raw(raw) if raw is not None else obj.default

    def _apply(self, index: int, value: int) -> None:
        """What the drive does with a new value of a PDO-writable object."""
        if index == 0x6040:
            previous = self.controlword
            self.controlword = value
            ignored = self.ignored_controlwords is None or value in self.ignored_controlwords
            if ignored or (value == previous and self.state != FAULT):
                return  # the same level again: no new transition
            new_state = cia402_next(self.state, value, previous, self.fault_active)
            if self.state == FAULT and new_state != FAULT:
                self.fault_code = 0
                self.node.emcy.reset()
            self._set_state(new_state)
        elif index == 0x6071:
            self.target_permille = int(value)
        elif index == 0x6060:
            if value not in (0, MODE_PROFILE_TORQUE):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.mode = int(value)

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        with self._lock:
            value = variable(self.node.object_dictionary, index, subindex).decode_raw(bytes(data))
            if index in (0x6040, 0x6071, 0x6060):
                self._apply(index, value)
            elif index == 0x6072:
                self.max_torque_permille = int(value)
            elif index == 0x6087:
                self.torque_slope_permille_per_s = int(value)
            elif index == 0x1016 and subindex == 1:
                self.consumer_producer, self.consumer_timeout_s = (value >> 16) & 0x7F, (value & 0xFFFF) / 1000
                self.producer_seen_s = None
            elif index == 0x6007:
                self.abort_option = int(value)
            elif index == 0x1017 and self.heartbeat_stopped:
                self.node.nmt.stop_heartbeat()
            elif index in PDO_COM_INDEX or index in PDO_MAP_INDEX:
                self._check_pdo_write(index, subindex, value)

    def _check_pdo_write(self, index: int, subindex: int, value: int) -> None:
        if index in PDO_COM_INDEX:
            if subindex == 1:
                was_valid = not self._stored(index, 1) & PDO_DISABLED
                now_valid = not value & PDO_DISABLED
                if was_valid and now_valid and value != self._stored(index, 1):
                    raise SdoAbortedError(ABORT_VALUE_RANGE)  # CiA 301: disable before changing the COB-ID
                self.pdo_cache.clear()
                self.node.data_store.setdefault(index, {})[1] = struct.pack("<I", value)
                self._refresh_rpdo_subscriptions()
            return
        kind, n = PDO_MAP_INDEX[index]
        com = (TPDO_COM if kind == "tpdo" else RPDO_COM) + n
        if not self._stored(com, 1) & PDO_DISABLED:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # mapping of a valid PDO cannot change
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            entries = [self._stored(index, sub) for sub in range(1, value + 1)]
            total = 0
            for entry in entries:
                obj_index, obj_bits = entry >> 16, entry & 0xFF
                if obj_index not in PDO_MAPPABLE or len(self.node.object_dictionary[obj_index]) != obj_bits:
                    raise SdoAbortedError(ABORT_CANNOT_MAP)
                total += obj_bits
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
        elif self._stored(index, 0) != 0:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: set sub-index 0 to 0 first
        self.pdo_cache.clear()

    def _refresh_rpdo_subscriptions(self) -> None:
        self.rpdo_cob_ids = {}
        for n in range(4):
            config = self._pdo("rpdo", n)
            if config.valid:
                self.rpdo_cob_ids[config.cob_id] = n

    def _pdo(self, kind: str, n: int) -> PdoConfig:
        """A PDO's communication and mapping parameters, cached until the next PDO write."""
        key = (kind, n)
        config = self.pdo_cache.get(key)
        if config is None:
            com = (TPDO_COM if kind == "tpdo" else RPDO_COM) + n
            base = (TPDO_MAP if kind == "tpdo" else RPDO_MAP) + n
            cob = int(self._stored(com, 1))
            entries = tuple(
                (e >> 16, (e >> 8) & 0xFF, e & 0xFF)
                for e in (int(self._stored(base, sub)) for sub in range(1, int(self._stored(base, 0)) + 1))
            )
            codes = "".join(STRUCT_CODE[self.node.object_dictionary[index].data_type] for index, _, _ in entries)
            config = PdoConfig(
                valid=not cob & PDO_DISABLED, cob_id=cob & 0x7FF,
                transmission_type=int(self._stored(com, 2)), inhibit_100us=int(self._stored(com, 3)),
                event_timer_ms=int(self._stored(com, 5)),
                entries=entries, fmt=struct.Struct("<" + codes),
            )
            self.pdo_cache[key] = config
        return config

    def _tpdo_transmission(self, n: int) -> int | None:
        config = self._pdo("tpdo", n)
        return config.transmission_type if config.valid else None

    def _live(self, index: int) -> int:
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.counts
        if index == 0x606C:
            return self.velocity_raw
        if index == 0x6077:
            return int(round(self.applied_permille))
        if index == 0x6061 or index == 0x6060:
            return self.mode
        if index == 0x6040:
            return self.controlword
        if index == 0x6071:
            return self.target_permille
        raise KeyError(f"0x{index:04X} is not PDO-mappable here")

    def _pack(self, n: int) -> bytes:
        config = self._pdo("tpdo", n)
        return config.fmt.pack(*(self._live(index) for index, _, _ in config.entries))

    def _send_tpdo(self, n: int, data: bytes) -> None:
        st = self.tpdo[n]
        st.last_data, st.last_time = data, self._now()
        self._send(self._pdo("tpdo", n).cob_id, data)

    def _tpdo_plan(self) -> tuple[tuple[tuple[int, int], ...], tuple[int, ...]]:
        """The valid TPDOs as ((n, transmission type) of the SYNC ones, n of the event-driven
        ones), cached with the PDO parameters."""
        plan = self.pdo_cache.get(("plan", 0))
        if plan is None:
            types = [(n, self._tpdo_transmission(n)) for n in range(4)]
            plan = self.pdo_cache[("plan", 0)] = (
                tuple((n, tt) for n, tt in types if tt is not None and tt <= 240),
                tuple(n for n, tt in types if tt in (254, 255)))
        return plan
