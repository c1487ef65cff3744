"""What the drives sent: ``Feedback`` is updated by the receive side (TPDOs, SDO statusword reads,
heartbeats, EMCY) and read by the loop as a ``Snapshot``."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from hil.objects import TPDO1_STRUCT, TPDO2_STRUCT


@dataclass
class Snapshot:
    """Feedback at one instant; arrays are (n_drives,)."""

    counts: np.ndarray
    velocity_raw: np.ndarray
    fresh: np.ndarray  # TPDO1 received since begin_cycle()
    statusword: np.ndarray
    statusword_age_s: np.ndarray  # since the last statusword (TPDO2 or SDO), inf before the first
    heartbeat_age_s: np.ndarray  # inf before the first heartbeat
    heartbeat_state: np.ndarray  # NMT state byte of the last heartbeat, -1 before the first
    emcy: list[tuple[int, int, int]]  # (node id, error code, error register) since the last snapshot
    bootups: list[int]  # node ids that sent a boot-up since the last snapshot
    malformed: list[str]


class Feedback:
    def __init__(self, node_ids: Sequence[int], clock: Callable[[], float] = time.monotonic):
        n = len(node_ids)
        self.node_ids = tuple(node_ids)
        self._clock = clock
        self._lock = threading.Lock()
        self._all_fresh = threading.Event()
        self._counts = np.zeros(n, np.int64)
        self._velocity = np.zeros(n, np.int64)
        self._fresh = np.zeros(n, bool)
        self._n_fresh = 0
        self._statusword = np.zeros(n, np.int64)
        self._sw_seq = np.zeros(n, np.int64)
        self._sw_time = np.full(n, -np.inf)
        self._hb_time = np.full(n, -np.inf)
        self._hb_state = np.full(n, -1, np.int64)
        self._emcy: list[tuple[int, int, int]] = []
        self._bootups: list[int] = []
        self._malformed: list[str] = []

    def on_tpdo1(self, i: int, data: bytes) -> None:
        if len(data) != TPDO1_STRUCT.size:
            with self._lock:
                self._malformed.append(f"node {self.node_ids[i]}: TPDO1 has {len(data)} bytes, expected 8")
            return
        position, velocity = TPDO1_STRUCT.unpack(data)
        with self._lock:
            self._counts[i], self._velocity[i] = position, velocity
            if not self._fresh[i]:
                self._fresh[i] = True
                self._n_fresh += 1
                if self._n_fresh == len(self.node_ids):
                    self._all_fresh.set()

    def set_counts(self, counts: np.ndarray) -> None:
        with self._lock:
            self._counts[:] = counts

    def on_statusword(self, i: int, statusword: int) -> None:
        with self._lock:
            self._statusword[i] = statusword
            self._sw_seq[i] += 1
            self._sw_time[i] = self._clock()

    def on_tpdo2(self, i: int, data: bytes) -> None:
        if len(data) != TPDO2_STRUCT.size:
            with self._lock:
                self._malformed.append(f"node {self.node_ids[i]}: TPDO2 has {len(data)} bytes, expected 2")
            return
        self.on_statusword(i, TPDO2_STRUCT.unpack(data)[0])

    def on_heartbeat(self, i: int, state: int) -> None:
        with self._lock:
            self._hb_time[i] = self._clock()
            self._hb_state[i] = state
            if state == 0:
                self._bootups.append(self.node_ids[i])

    def on_emcy(self, i: int, code: int, register: int) -> None:
        with self._lock:
            self._emcy.append((self.node_ids[i], code, register))

    def heartbeat_times(self) -> np.ndarray:
        with self._lock:
            return self._hb_time.copy()

    def begin_cycle(self) -> None:
        with self._lock:
            self._fresh[:] = False
            self._n_fresh = 0
            self._all_fresh.clear()

    def wait_all_fresh(self, timeout_s: float) -> bool:
        """Block until every TPDO1 of this cycle is in (another thread receives); False on timeout."""
        return self._all_fresh.wait(max(timeout_s, 0.0))

    def all_fresh(self) -> bool:
        return self._all_fresh.is_set()

    def snapshot(self) -> Snapshot:
        now = self._clock()
        with self._lock:
            snap = Snapshot(
                counts=self._counts.copy(),
                velocity_raw=self._velocity.copy(),
                fresh=self._fresh.copy(),
                statusword=self._statusword.copy(),
                statusword_age_s=now - self._sw_time,
                heartbeat_age_s=now - self._hb_time,
                heartbeat_state=self._hb_state.copy(),
                emcy=self._emcy,
                bootups=self._bootups,
                malformed=self._malformed,
            )
            self._emcy, self._bootups, self._malformed = [], [], []
        return snap
