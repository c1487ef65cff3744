"""CiA 402 drives (Nanotec PD4-C) over CANopen, through the ``canopen`` library.

Layering, as in canopen: object dictionary and PDO maps (``hil.objects``) -> protocols (SDO client,
NMT, EMCY, heartbeat of ``canopen.RemoteNode``; PDO frames packed here, received into
``hil.feedback``) -> device profile (``DriveGroup``: bring-up, the CiA 402 states of ``hil.cia402``,
cyclic I/O, shutdown). The bus is handed in.

Bring-up, per node, every SDO write confirmed by the SDO response and the values below read back:
1. NMT pre-operational; read 0x6041 (presence); 0x6071 := 0; a drive found switched on is
   switched off (0x6040 := 0x00, disable voltage, by SDO) before anything is changed.
2. 0x6060 := 4 (profile torque), read back 0x6061 = 4; 0x6072 max torque and 0x6087 torque slope
   written and read back (the drive's defaults are 0).
3. PDO mapping, each PDO disabled (COB-ID bit 31) while its map is written (CiA 301):
   TPDO1 on every SYNC: 0x6064 position actual INT32 + 0x606C velocity actual INT32 (8 B);
   TPDO2: 0x6041 statusword, event-driven (on change, plus an event timer) by default;
   RPDO1: 0x6071 target torque INT16 (2 B) and RPDO2: 0x6040 controlword UINT16, sent when
   it changes (the frame set of docs/hardware.md#the-cycle-and-its-bus-time); or with ``controlword_in_rpdo1=True`` both in RPDO1 (4 B);
   every other PDO disabled.
   TPDO2's inhibit time (sub 3) and event timer (sub 5) are written and read back, so the
   statusword's latency is set here and not by the drive's defaults.
4. 0x1017 heartbeat producer written and read back; the host-loss reaction: 0x1016:01 consumer
   heartbeat (the host's node id and timeout) and 0x6007 abort connection option code (3: quick
   stop), written and read back; NMT operational; a heartbeat seen from each.
5. CiA 402: fault reset (0x00 then 0x80) if faulted, 0x06 -> 0x21, 0x07 -> 0x23, and
   ``enable_operation`` 0x0F -> 0x27 (statusword mask 0x6F). The controlword goes in the RPDO; each
   step is confirmed by reading 0x6041 by SDO within ``state_timeout_s``.

From ``enable_operation`` on the host produces its own heartbeat (``beat``, COB-ID 0x700 + host node
id, NMT state operational); the loop calls it every cycle. A drive that misses it for the consumer
time quick-stops by itself: a host that dies (crash, kill -9, cable) cannot leave torque on.

Shutdown never raises: torque 0, quick stop 0x02, disable 0x06 over the RPDO; any drive not
confirmed powered off is then commanded by SDO (0x6071 := 0, 0x6040 := 0x02, 0x00), and as a last
resort reset by NMT. Errors name the node, the step and what was expected.
"""


from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import can
import canopen
import numpy as np
from canopen import objectdictionary as od

from hil.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    MODE_PROFILE_TORQUE,
    OPERATION_ENABLED,
    READY_TO_SWITCH_ON,
    STATUSWORD_FOR,
    SWITCHED_ON,
    describe_statusword,
    is_fault,
    is_power_off,
)
from hil.feedback import Feedback
from hil.objects import (
    NMT_STATE_OPERATIONAL,
    PDO_DISABLED,
    RPDO1_MAP_COMBINED,
    RPDO1_MAP_TORQUE,
    RPDO2_MAP_CONTROLWORD,
    RPDO_BASE,
    RPDO_COM,
    RPDO_COMBINED_STRUCT,
    RPDO_CONTROLWORD_STRUCT,
    RPDO_MAP,
    RPDO_TORQUE_STRUCT,
    TPDO1_MAP,
    TPDO2_MAP,
    TPDO_BASE,
    TPDO_COM,
    TPDO_MAP,
    build_object_dictionary,
    mapping_entry,
)
from ragnar_jax.sampled import TORQUE_SLOPE_PERMILLE_PER_S


# --------------------------------------------------------------------------------------------
# Settings, and the cyclic payload they give.


@dataclass(frozen=True)
class DriveSettings:
    """What bring-up writes to each drive, and how long each confirmation may take."""

    max_torque_permille: int = 1000  # 0x6072, per mille of rated motor torque
    torque_slope_permille_per_s: int = TORQUE_SLOPE_PERMILLE_PER_S  # 0x6087
    heartbeat_ms: int = 100  # 0x1017
    # TPDO2 (statusword) transmission type: 255 = on change plus event timer; 1..240 = every
    # n-th SYNC (1 every cycle: it then no longer fits 1 ms at 1 Mbit/s, see bustime).
    statusword_transmission_type: int = 255
    statusword_event_timer_ms: int = 50
    # TPDO2 inhibit time in CiA 301's 100 us unit: 0 sends a statusword change at once, so a fault
    # reaches the host by the next cycle (a drive's own default, e.g. 10 ms, would delay it).
    statusword_inhibit_100us: int = 0
    # The host's heartbeat, which each drive consumes (0x1016): after consumer_heartbeat_ms without
    # one it takes the 0x6007 reaction (3 = quick stop). consumer_heartbeat_ms = 0 turns it off.
    host_node_id: int = 127
    host_heartbeat_ms: int = 20
    consumer_heartbeat_ms: int = 100
    abort_connection_option: int = 3
    # False: RPDO1 = torque (2 B), RPDO2 = controlword, sent only when it changes; this is the
    # 0.74-0.90 ms frame set of docs/hardware.md#the-cycle-and-its-bus-time. True: RPDO1 = torque + controlword (4 B).
    controlword_in_rpdo1: bool = False
    sdo_timeout_s: float = 0.1
    state_timeout_s: float = 0.5
    shutdown_timeout_s: float = 0.2
    poll_interval_s: float = 0.001

    def __post_init__(self) -> None:
        if not 0 < self.max_torque_permille <= 0x7FFF:
            raise ValueError(f"max_torque_permille must be in 1..32767, got {self.max_torque_permille}")
        if not 0 < self.torque_slope_permille_per_s <= 0xFFFF_FFFF:
            raise ValueError("torque_slope_permille_per_s must be positive (the drive default 0 means no torque)")
        if not 0 <= self.heartbeat_ms <= 0xFFFF:
            raise ValueError(f"heartbeat_ms must be in 0..65535, got {self.heartbeat_ms}")
        tt = self.statusword_transmission_type
        if not (1 <= tt <= 240 or tt in (254, 255)):
            raise ValueError(f"statusword_transmission_type must be 1..240, 254 or 255, got {tt}")
        if not 0 <= self.statusword_event_timer_ms <= 0xFFFF:
            raise ValueError("statusword_event_timer_ms must be in 0..65535")
        if not 0 <= self.statusword_inhibit_100us <= 0xFFFF:
            raise ValueError("statusword_inhibit_100us must be in 0..65535")
        if not 1 <= self.host_node_id <= 127:
            raise ValueError(f"host_node_id must be in 1..127, got {self.host_node_id}")
        if not 0 <= self.consumer_heartbeat_ms <= 0xFFFF:
            raise ValueError(f"consumer_heartbeat_ms must be in 0..65535, got {self.consumer_heartbeat_ms}")
        if self.consumer_heartbeat_ms and not 0 < 2 * self.host_heartbeat_ms <= self.consumer_heartbeat_ms:
            raise ValueError(f"host_heartbeat_ms ({self.host_heartbeat_ms}) must be positive and at most half of "
                             f"consumer_heartbeat_ms ({self.consumer_heartbeat_ms}), so one lost beat does not stop "
                             "the drives")
        if not -0x8000 <= self.abort_connection_option <= 3:
            raise ValueError("abort_connection_option must be 0..3 (CiA 402: 0 none, 1 fault, 2 disable voltage, "
                             f"3 quick stop) or a negative manufacturer code, got {self.abort_connection_option}")
        for name in ("sdo_timeout_s", "state_timeout_s", "shutdown_timeout_s", "poll_interval_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")


def cyclic_payload_bytes(settings: DriveSettings) -> tuple[int, int, int]:
    """(TPDO bytes, RPDO bytes, statusword bytes on every SYNC or 0) per drive and cycle."""
    rpdo = 4 if settings.controlword_in_rpdo1 else 2
    statusword = 2 if settings.statusword_transmission_type == 1 else 0
    return 8, rpdo, statusword


# --------------------------------------------------------------------------------------------
# Errors.


class DriveError(RuntimeError):
    """A drive did not do what bring-up, the cycle or shutdown expected of it."""

    def __init__(self, node_id: int | None, step: str, detail: str):
        self.node_id, self.step, self.detail = node_id, step, detail
        who = f"node {node_id}" if node_id is not None else "drives"
        super().__init__(f"{who}: {step}: {detail}")


class DriveSdoError(DriveError):
    """An SDO transfer was aborted by the drive or got no response."""


class DriveStateError(DriveError):
    """The statusword did not confirm a CiA 402 transition in time."""

    def __init__(self, node_id: int, step: str, expected: str, last_statusword: int | None, timeout_s: float):
        self.last_statusword = last_statusword
        super().__init__(
            node_id,
            step,
            f"expected {expected} within {timeout_s:g} s, last statusword {describe_statusword(last_statusword)}",
        )


class DriveFaultError(DriveError):
    """The drive is in FAULT and a fault reset did not clear it."""


# --------------------------------------------------------------------------------------------
# Network with a frame tap: every frame sent and received goes to ``on_frame``.


class _FrameTap(can.Listener):
    def __init__(self, on_frame: Callable[[can.Message], None]):
        self._on_frame = on_frame

    def on_message_received(self, msg: can.Message) -> None:
        self._on_frame(msg)

    def stop(self) -> None:  # the log is closed by its owner, not by the notifier
        pass


class _HostNetwork(canopen.Network):
    NOTIFIER_CYCLE = 0.05  # lets close() return quickly

    def __init__(self, bus: can.BusABC, on_frame: Callable[[can.Message], None] | None):
        super().__init__(bus)
        self._on_frame = on_frame
        if on_frame is not None:
            self.listeners.append(_FrameTap(on_frame))

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.send_pdo(can_id, data, remote)
        self.check()  # canopen's rule: a failed receive thread fails the protocols (SDO, NMT)

    def send_pdo(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send without checking the receive thread: SYNC and RPDOs (zero torque, quick stop,
        disable) must reach the drives even when receiving has failed."""
        msg = can.Message(
            arbitration_id=can_id,
            data=bytes(data),
            is_extended_id=can_id > 0x7FF,
            is_remote_frame=remote,
            is_rx=False,
        )
        with self.send_lock:
            msg.timestamp = time.time()
            self.bus.send(msg)
        if self._on_frame is not None:
            self._on_frame(msg)


# --------------------------------------------------------------------------------------------
# The four drives.


@dataclass
class NodeShutdown:
    node_id: int
    power_off: bool
    statusword: int | None
    path: str  # "pdo", "sdo", "nmt reset" or "unconfirmed"
    errors: list[str] = field(default_factory=list)


@dataclass
class ShutdownReport:
    nodes: list[NodeShutdown]

    @property
    def all_power_off(self) -> bool:
        return all(n.power_off for n in self.nodes)

    def summary(self) -> str:
        return "; ".join(
            f"node {n.node_id}: {describe_statusword(n.statusword)} via {n.path}"
            + (f" ({' / '.join(n.errors)})" if n.errors else "")
            for n in self.nodes
        )


BUSY_POLL_S = 2e-5  # wait_tpdos(busy=True): time between two receive polls


def spin_until(t_s: float, clock: Callable[[], float] = time.monotonic) -> None:
    """Spin until ``clock()`` reaches ``t_s`` without sleeping. While other threads of this process
    exist, hand them the interpreter lock at every turn (``sleep(0)``); alone, no system call."""
    share = threading.active_count() > 1
    while clock() < t_s:
        if share:
            time.sleep(0)


class DriveGroup:
    """The robot's drives on one bus: bring-up, cyclic SYNC/PDO I/O and shutdown.

    ``on_frame`` receives every frame sent or received (from two threads; it must be
    thread-safe and quick). The bus is not shut down by ``close()``: its owner does that.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_ids: Sequence[int] = (1, 2, 3, 4),
        settings: DriveSettings = DriveSettings(),
        on_frame: Callable[[can.Message], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if len(set(node_ids)) != len(node_ids):
            raise ValueError(f"node ids must be distinct, got {tuple(node_ids)}")
        if settings.consumer_heartbeat_ms and settings.host_node_id in node_ids:
            raise ValueError(f"the host's heartbeat node id {settings.host_node_id} is also a drive's "
                             f"({tuple(node_ids)}); choose another host_node_id")
        self.node_ids = tuple(node_ids)
        self.settings = settings
        self.clock = clock  # the cyclic phase's time: TPDO deadlines, feedback ages, host heartbeat
        self.network = _HostNetwork(bus, on_frame)
        self.nodes: list[canopen.RemoteNode] = []
        self.feedback = Feedback(self.node_ids, clock)
        self._last_beat: float | None = None
        self._controlword = [CW_DISABLE_VOLTAGE] * len(node_ids)
        self._last_torque = [0] * len(node_ids)
        self._sent_rpdo2 = [None] * len(node_ids)
        self._operational = False
        self._open = False
        self._polling = False

    # ---- connection ---------------------------------------------------------------------

    def open(self) -> None:
        for i, node_id in enumerate(self.node_ids):
            node = canopen.RemoteNode(node_id, build_object_dictionary(node_id))
            node.sdo.RESPONSE_TIMEOUT = self.settings.sdo_timeout_s
            self.network.add_node(node)
            node.nmt.add_heartbeat_callback(lambda state, i=i: self.feedback.on_heartbeat(i, state))
            node.emcy.add_callback(lambda e, i=i: self.feedback.on_emcy(i, e.code, e.register))
            self.network.subscribe(TPDO_BASE[0] + node_id, lambda _id, d, _t, i=i: self.feedback.on_tpdo1(i, d))
            self.network.subscribe(TPDO_BASE[1] + node_id, lambda _id, d, _t, i=i: self.feedback.on_tpdo2(i, d))
            self.nodes.append(node)
        self.network.connect()
        self._open = True

    def close(self) -> None:
        """Stop receiving; leaves the bus open."""
        self._stop_notifier()
        self._open = self._polling = False

    def check_bus(self) -> None:
        """Raise the receive thread's exception, if the bus failed."""
        if self.network.notifier is not None and self.network.notifier.exception is not None:
            raise DriveError(None, "receive", f"CAN bus receive failed: {self.network.notifier.exception!r}")

    def _stop_notifier(self) -> None:
        if self.network.notifier is not None:
            self.network.notifier.stop(1.0)
            self.network.notifier = None

    # ---- polled reception: the cyclic phase -----------------------------------------------
    # Between begin_polling() and end_polling() no receive thread runs: the loop's own thread
    # takes the frames off the bus (drain, wait_tpdos) and hands them to the same canopen
    # listeners, so nothing competes with the cycle for the interpreter lock. Frames that
    # arrive while the loop sleeps wait in the bus's receive queue until the next drain().

    def begin_polling(self) -> None:
        """Stop the receive thread; the caller's thread receives from now on."""
        self.check_bus()
        self._stop_notifier()
        self._polling = True

    def end_polling(self) -> None:
        """Hand what is queued to the listeners and start the receive thread again."""
        if not self._polling:
            return
        self._polling = False
        if self._open:
            try:
                self.drain()
            finally:
                self.network.notifier = can.Notifier(self.network.bus, self.network.listeners,
                                                     self.network.NOTIFIER_CYCLE)

    def _receive(self, timeout_s: float) -> can.Message | None:
        try:
            return self.network.bus.recv(max(timeout_s, 0.0))
        except can.CanError as exc:
            raise DriveError(None, "receive", f"CAN bus receive failed: {exc!r}") from exc

    def _dispatch(self, msg: can.Message) -> None:
        for listener in self.network.listeners:
            listener.on_message_received(msg)

    def drain(self, max_frames: int = 256) -> int:
        """(Polling) dispatch the frames already received, at most ``max_frames`` (a babbling
        node cannot hold the loop here); returns how many."""
        n = 0
        while n < max_frames and (msg := self._receive(0.0)) is not None:
            self._dispatch(msg)
            n += 1
        return n

    def wait_tpdos(self, timeout_s: float, busy: bool = False) -> bool:
        """(Polling) receive and dispatch frames until every drive's TPDO1 of this cycle is in,
        or ``timeout_s`` has passed (then False). ``busy``: poll without blocking (the thread
        never sleeps, so it is not woken late, nor with cold caches). Deadlines are on ``clock``."""
        deadline = self.clock() + timeout_s
        while not self.feedback.all_fresh():
            now = self.clock()
            if now >= deadline:  # checked before every frame: a flood of others cannot hold the loop
                break
            msg = self._receive(0.0 if busy else deadline - now)
            if msg is not None:
                self._dispatch(msg)
            elif busy:  # a few us between polls, not a system call in a tight loop
                spin_until(min(now + BUSY_POLL_S, deadline), self.clock)
            else:
                break  # the receive waited out the whole remaining time
        self.drain(max_frames=2 * len(self.nodes))  # what is already in counts as in time
        return self.feedback.all_fresh()

    # ---- SDO with clear errors ----------------------------------------------------------

    def _sdo_var(self, i: int, index: int, subindex: int):
        node = self.nodes[i]
        if isinstance(node.object_dictionary[index], od.ODVariable):
            return node.sdo[index]
        return node.sdo[index][subindex]

    def _sdo_call(self, i: int, step: str, fn):
        node_id = self.node_ids[i]
        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            raise DriveSdoError(node_id, step, f"SDO abort 0x{exc.code:08X} ({exc})") from exc
        except canopen.SdoCommunicationError as exc:
            raise DriveSdoError(
                node_id, step, f"no valid SDO response within {self.settings.sdo_timeout_s:g} s ({exc}); "
                f"is node {node_id} powered, on this bus and at this bit rate?"
            ) from exc
        except can.CanError as exc:
            raise DriveSdoError(node_id, step, f"CAN error: {exc}") from exc

    def sdo_write(self, i: int, index: int, subindex: int, value: int, what: str) -> None:
        step = f"write {what} 0x{index:04X}:{subindex:02X} = {value} (0x{value & 0xFFFFFFFF:X})"
        var = self._sdo_var(i, index, subindex)
        self._sdo_call(i, step, lambda: setattr(var, "raw", value))

    def sdo_read(self, i: int, index: int, subindex: int, what: str) -> int:
        var = self._sdo_var(i, index, subindex)
        return int(self._sdo_call(i, f"read {what} 0x{index:04X}:{subindex:02X}", lambda: var.raw))

    def sdo_write_checked(self, i: int, index: int, value: int, what: str, readback_index: int | None = None) -> None:
        self.sdo_write(i, index, 0, value, what)
        rb_index = index if readback_index is None else readback_index
        got = self.sdo_read(i, rb_index, 0, f"{what} read-back")
        if got != value:
            raise DriveError(
                self.node_ids[i], f"read back {what} 0x{rb_index:04X}", f"wrote {value}, drive reports {got}"
            )

    def sdo_write_verified(self, i: int, index: int, subindex: int, value: int, what: str) -> None:
        """Write a sub-index and read it back."""
        self.sdo_write(i, index, subindex, value, what)
        got = self.sdo_read(i, index, subindex, f"{what} read-back")
        if got != value:
            raise DriveError(self.node_ids[i], f"read back {what} 0x{index:04X}:{subindex:02X}",
                             f"wrote {value}, drive reports {got}")

    def read_statusword(self, i: int) -> int:
        statusword = self.sdo_read(i, 0x6041, 0, "statusword")
        self.feedback.on_statusword(i, statusword)
        return statusword

    def read_positions_counts(self) -> np.ndarray:
        """0x6064 of every drive by SDO (no SYNC needed), (n,) int64 counts; also the feedback's
        starting value, so a first missing TPDO holds a real position."""
        counts = np.array([self.sdo_read(i, 0x6064, 0, "position actual") for i in range(len(self.nodes))], np.int64)
        self.feedback.set_counts(counts)
        return counts

    # ---- bring-up -----------------------------------------------------------------------

    def bring_up(self) -> None:
        """Configure every drive and take it to SWITCHED ON (torque not applied yet)."""
        s = self.settings
        self._last_torque = [0] * len(self.nodes)
        self._sent_rpdo2 = [None] * len(self.nodes)  # the split layout resends the controlword
        for node in self.nodes:
            node.nmt.send_command(0x80)  # enter pre-operational
        for i in range(len(self.nodes)):
            statusword = self.read_statusword(i)
            self.sdo_write(i, 0x6071, 0, 0, "target torque")
            if not is_power_off(statusword):
                # Found switched on (an earlier session died): switch it off before changing anything.
                self.sdo_write(i, 0x6040, 0, CW_DISABLE_VOLTAGE, "controlword")
                self._wait_statusword(
                    [i], "switch off the drive found switched on", lambda sw: is_power_off(sw),
                    "power stage off", s.state_timeout_s,
                )
        for i in range(len(self.nodes)):
            self._configure(i)
        t_heartbeat_start = self.clock()  # the feedback's heartbeat times are on this clock
        for node in self.nodes:
            node.nmt.send_command(0x01)  # start: PDOs are processed from now on
        self._operational = True
        if s.heartbeat_ms:
            self._wait_heartbeats(t_heartbeat_start)
        faulted = [i for i in range(len(self.nodes)) if is_fault(self.read_statusword(i))]
        if faulted:
            self.send_controlwords(CW_DISABLE_VOLTAGE, faulted)
            self.send_controlwords(CW_FAULT_RESET, faulted)
            self._wait_statusword(faulted, "fault reset (controlword 0x80)", lambda sw: not is_fault(sw),
                                  "fault bit 3 cleared", s.state_timeout_s, error=DriveFaultError)
        self._transition(CW_SHUTDOWN, READY_TO_SWITCH_ON, "ready to switch on (controlword 0x06)")
        self._transition(CW_SWITCH_ON, SWITCHED_ON, "switch on (controlword 0x07)")

    def enable_operation(self) -> None:
        """SWITCHED ON -> OPERATION ENABLED on every drive; torque is applied from now on. The host's
        heartbeat starts first: from here on a host that goes silent is stopped by the drives."""
        self.beat(force=True)
        self._transition(CW_ENABLE_OPERATION, OPERATION_ENABLED, "enable operation (controlword 0x0F)")

    def beat(self, force: bool = False) -> bool:
        """Send the host's heartbeat (CiA 301, state operational) if ``host_heartbeat_ms`` has passed
        since the last one on ``clock``; ``force`` sends it now, and the first forced beat starts
        the series (``enable_operation`` does that). True if sent."""
        s = self.settings
        if not s.consumer_heartbeat_ms or (self._last_beat is None and not force):
            return False
        now = self.clock()
        if not force and now - self._last_beat < s.host_heartbeat_ms / 1000:
            return False
        self.network.send_pdo(0x700 + s.host_node_id, bytes([NMT_STATE_OPERATIONAL]))
        self._last_beat = now
        return True

    def _configure(self, i: int) -> None:
        s = self.settings
        node_id = self.node_ids[i]
        self.sdo_write_checked(i, 0x6060, MODE_PROFILE_TORQUE, "modes of operation", readback_index=0x6061)
        self.sdo_write_checked(i, 0x6072, s.max_torque_permille, "max torque")
        self.sdo_write_checked(i, 0x6087, s.torque_slope_permille_per_s, "torque slope")
        if s.controlword_in_rpdo1:
            rpdos = [(RPDO1_MAP_COMBINED, 255, 0)]
        else:
            rpdos = [(RPDO1_MAP_TORQUE, 255, 0), (RPDO2_MAP_CONTROLWORD, 255, 0)]
        tpdos = [(TPDO1_MAP, 1, 0), (TPDO2_MAP, s.statusword_transmission_type, s.statusword_event_timer_ms)]
        for com, mapping, bases, pdos in ((RPDO_COM, RPDO_MAP, RPDO_BASE, rpdos), (TPDO_COM, TPDO_MAP, TPDO_BASE, tpdos)):
            for n in range(4):
                cob_id = bases[n] + node_id
                self.sdo_write(i, com + n, 1, PDO_DISABLED | cob_id, "PDO COB-ID (disable)")
                if n >= len(pdos):
                    continue
                entries, transmission_type, event_timer_ms = pdos[n]
                self.sdo_write(i, com + n, 2, transmission_type, "PDO transmission type")
                if transmission_type >= 254 and com == TPDO_COM:
                    self.sdo_write_verified(i, com + n, 3, s.statusword_inhibit_100us, "PDO inhibit time (100 us)")
                    self.sdo_write_verified(i, com + n, 5, event_timer_ms, "PDO event timer (ms)")
                self.sdo_write(i, mapping + n, 0, 0, "PDO number of mapped objects")
                for sub, entry in enumerate(entries, start=1):
                    self.sdo_write(i, mapping + n, sub, mapping_entry(*entry), "PDO mapping entry")
                self.sdo_write(i, mapping + n, 0, len(entries), "PDO number of mapped objects")
                self.sdo_write(i, com + n, 1, cob_id, "PDO COB-ID (enable)")
        self.sdo_write_checked(i, 0x1017, s.heartbeat_ms, "producer heartbeat time")
        consumer = (s.host_node_id << 16) | s.consumer_heartbeat_ms if s.consumer_heartbeat_ms else 0
        self.sdo_write_verified(i, 0x1016, 1, consumer, "consumer heartbeat time (host node id, ms)")
        self.sdo_write_checked(i, 0x6007, s.abort_connection_option, "abort connection option code")

    def _wait_heartbeats(self, since: float) -> None:
        timeout = 3 * self.settings.heartbeat_ms / 1000 + self.settings.state_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            late = [self.node_ids[i] for i, t in enumerate(self.feedback.heartbeat_times()) if t < since]
            if not late:
                return
            if time.monotonic() > deadline:
                raise DriveError(
                    late[0], "heartbeat after 0x1017 and NMT start",
                    f"no heartbeat within {timeout:g} s (nodes without one: {late})",
                )
            time.sleep(self.settings.poll_interval_s)

    def _transition(self, controlword: int, state: str, step: str) -> None:
        mask, value = STATUSWORD_FOR[state]
        self.send_controlwords(controlword, range(len(self.nodes)))
        self._wait_statusword(
            range(len(self.nodes)), step, lambda sw: sw & mask == value,
            f"statusword & 0x{mask:02X} == 0x{value:02X} ({state})", self.settings.state_timeout_s,
        )

    def _wait_statusword(self, indices: Iterable[int], step: str, ok: Callable[[int], bool], expected: str,
                         timeout_s: float, error: type[DriveError] = DriveStateError) -> list[int]:
        deadline = time.monotonic() + timeout_s
        out = []
        for i in indices:
            while True:
                statusword = self.read_statusword(i)
                if ok(statusword):
                    out.append(statusword)
                    break
                self.beat()
                if time.monotonic() > deadline:
                    if error is DriveStateError:
                        raise DriveStateError(self.node_ids[i], step, expected, statusword, timeout_s)
                    raise error(self.node_ids[i], step,
                                f"expected {expected} within {timeout_s:g} s, last statusword "
                                f"{describe_statusword(statusword)}, error code {self._error_code(i)}")
                time.sleep(self.settings.poll_interval_s)
        return out

    def _error_code(self, i: int) -> str:
        """0x603F as text for an error message; an unreadable code is said so, not hidden."""
        try:
            return f"0x{self.sdo_read(i, 0x603F, 0, 'error code'):04X}"
        except DriveError as exc:
            return f"unreadable ({exc.detail})"

    # ---- cyclic I/O ---------------------------------------------------------------------

    def send_sync(self) -> None:
        self.network.send_pdo(0x80, b"")

    def send_controlwords(self, controlword: int, indices: Iterable[int]) -> None:
        """Set the controlword of the given drives (torque stays at its last value)."""
        for i in indices:
            self._controlword[i] = controlword
            self._send_rpdo(i, self._last_torque[i])

    def send_torques(self, torque_permille: Sequence[int]) -> None:
        """One RPDO per drive with the target torque (per mille) and the current controlword.

        Refuses (ValueError, nothing sent) any value beyond ``max_torque_permille``: the last
        check before the bus, whatever the caller clamped.
        """
        limit = self.settings.max_torque_permille
        values = [int(t) for t in torque_permille]
        if len(values) != len(self.nodes):
            raise ValueError(f"{len(values)} torques for {len(self.nodes)} drives")
        if any(abs(t) > limit for t in values):
            raise ValueError(f"torque {values} per mille exceeds the limit {limit}; not sent")
        for i, t in enumerate(values):
            self._last_torque[i] = t
            self._send_rpdo(i, t)

    def _send_rpdo(self, i: int, torque_permille: int) -> None:
        node_id, controlword = self.node_ids[i], self._controlword[i]
        if self.settings.controlword_in_rpdo1:
            self.network.send_pdo(RPDO_BASE[0] + node_id, RPDO_COMBINED_STRUCT.pack(torque_permille, controlword))
            return
        self.network.send_pdo(RPDO_BASE[0] + node_id, RPDO_TORQUE_STRUCT.pack(torque_permille))
        if self._sent_rpdo2[i] != controlword:
            self.network.send_pdo(RPDO_BASE[1] + node_id, RPDO_CONTROLWORD_STRUCT.pack(controlword))
            self._sent_rpdo2[i] = controlword

    # ---- shutdown -----------------------------------------------------------------------

    def shutdown(self) -> ShutdownReport:
        """Zero torque, quick stop 0x02, disable 0x06; then SDO and NMT reset for any drive not
        confirmed powered off. Never raises; the report says what each drive ended in."""
        n = len(self.nodes)
        results = [NodeShutdown(node_id, False, None, "unconfirmed") for node_id in self.node_ids]
        if not self._open:
            for r in results:
                r.errors.append("network was not open")
            return ShutdownReport(results)
        all_nodes = list(range(n))

        def attempt(step: str, fn) -> bool:
            try:
                fn()
                return True
            except Exception as exc:  # recorded in the report, never hidden
                for r in results:
                    r.errors.append(f"{step}: {exc}")
                return False

        if self._operational:
            attempt("zero torque (RPDO)", lambda: self.send_torques([0] * n))
        attempt("receive thread restart", self.end_polling)  # the confirmations below need it
        if self._operational:
            attempt("quick stop 0x02 (RPDO)", lambda: self.send_controlwords(CW_QUICK_STOP, all_nodes))
            time.sleep(self.settings.poll_interval_s)
            attempt("disable 0x06 (RPDO)", lambda: self.send_controlwords(CW_SHUTDOWN, all_nodes))
            self._confirm_power_off(all_nodes, results, "pdo")
        pending = [i for i in all_nodes if not results[i].power_off]
        for i in pending:
            try:
                self.sdo_write(i, 0x6071, 0, 0, "target torque")
                self.sdo_write(i, 0x6040, 0, CW_QUICK_STOP, "controlword quick stop")
                self.sdo_write(i, 0x6040, 0, CW_DISABLE_VOLTAGE, "controlword disable voltage")
                self._controlword[i] = CW_DISABLE_VOLTAGE
            except Exception as exc:
                results[i].errors.append(str(exc))
        self._confirm_power_off(pending, results, "sdo")
        for i in [i for i in all_nodes if not results[i].power_off]:
            try:
                self.nodes[i].nmt.send_command(0x81)  # reset node: the drive restarts powered off
                results[i].path = "nmt reset (unconfirmed)"
            except Exception as exc:
                results[i].errors.append(f"NMT reset: {exc}")
        for node in self.nodes:
            try:
                node.nmt.send_command(0x80)  # pre-operational: no PDO is processed any more
            except Exception as exc:
                results[self.nodes.index(node)].errors.append(f"NMT pre-operational: {exc}")
        self._operational = False
        return ShutdownReport(results)

    def _confirm_power_off(self, indices: list[int], results: list[NodeShutdown], path: str) -> None:
        deadline = time.monotonic() + self.settings.shutdown_timeout_s
        for i in indices:
            while True:
                try:
                    statusword = self.read_statusword(i)
                except Exception as exc:
                    results[i].errors.append(f"{path}: {exc}")
                    break
                results[i].statusword = statusword
                self.beat()
                if is_power_off(statusword):
                    results[i].power_off, results[i].path = True, path
                    break
                if time.monotonic() > deadline:
                    results[i].errors.append(f"{path}: still {describe_statusword(statusword)}")
                    break
                time.sleep(self.settings.poll_interval_s)
