"""Shared helpers for the hil tests: a test-double plant, a PD controller, a virtual bus rig.

``DecoupledArms`` is a test double, not the robot model: four independent arm inertias with
viscous damping, and an external "wrench" that simply adds ``lever_m * w[i]`` to arm i.
The ragnar_jax plant plugs into ``VirtualRagnar`` the same way.
"""

from __future__ import annotations

import struct
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from hil.drive import DriveSettings
from hil.units import DriveUnits, arm_rad_to_counts, arm_torque_to_permille, counts_to_arm_rad, permille_to_arm_torque
from hil.virtual import VirtualConfig, VirtualRagnar

# Timeouts that only detect a failure are generous, so a loaded machine cannot fail a healthy run;
# the host-loss time is long for the same reason (the tests of host loss set their own).
ROBUST = dict(sdo_timeout_s=1.0, state_timeout_s=2.0, shutdown_timeout_s=1.0, consumer_heartbeat_ms=5000)


def drive_settings(**kw) -> DriveSettings:
    """DriveSettings for the tests: ROBUST, then ``kw``."""
    return DriveSettings(**{**ROBUST, **kw})


# An unpaced (lockstep) run's cycle waits for its TPDOs; a loaded machine can stall it past the
# runner's real-time defaults (0.2 s for the TPDOs, 0.35 s without a heartbeat), which would
# change the run (a stale sample) or trip it. Lockstep tests wait this long instead.
LOCKSTEP_TPDO_TIMEOUT_S = 10.0
LOCKSTEP_HEARTBEAT_TIMEOUT_S = 60.0


THETA0 = np.array([1.5298, 1.6513, -1.6513, -1.5298])  # about the home pose angles, rad
HOME_POSE = np.array([0.0, 0.0, -0.45, 0.0])


class DecoupledArms:
    """Test double: J theta_ddot = tau + lever_m * w - b theta_dot per arm, fixed substeps."""

    def __init__(self, theta0=THETA0, inertia=0.05, damping=0.05, lever_m=0.3, substep_s=2.5e-4):
        self.th = np.array(theta0, dtype=np.float64)
        self.w = np.zeros(4)
        self.wrench = np.zeros(4)
        self.inertia, self.damping, self.lever_m, self.substep_s = inertia, damping, lever_m, substep_s

    def theta(self):
        return self.th.copy()

    def theta_dot(self):
        return self.w.copy()

    def step(self, tau_arm, duration_s):
        n = max(1, int(np.ceil(duration_s / self.substep_s - 1e-9)))
        h = duration_s / n
        tau = np.asarray(tau_arm, dtype=np.float64) + self.lever_m * self.wrench
        for _ in range(n):
            self.w = self.w + h * (tau - self.damping * self.w) / self.inertia
            self.th = self.th + h * self.w

    def set_wrench(self, w):
        self.wrench = np.asarray(w, dtype=np.float64).copy()


@dataclass(frozen=True)
class PdGains:
    kp: float = 20.0  # N·m/rad
    kd: float = 1.0  # N·m·s/rad
    period_s: float = 1e-3
    lever_m: float = 0.3


def make_pd(gains: PdGains = PdGains()):
    """(init_state, control_step) of a joint-space PD about theta0, with a fake pose estimate."""

    def init_state(theta0):
        theta0 = np.asarray(theta0, dtype=np.float64)
        return {"ref": theta0.copy(), "prev": theta0.copy(), "z_hat": HOME_POSE.copy()}

    def control_step(state, theta, t_s):
        theta = np.asarray(theta, dtype=np.float64)
        tau = gains.kp * (state["ref"] - theta) - gains.kd * (theta - state["prev"]) / gains.period_s
        z_hat = HOME_POSE + gains.lever_m * (theta - state["ref"])
        return {"ref": state["ref"], "prev": theta.copy(), "z_hat": z_hat}, tau

    return init_state, control_step


def offline_lockstep(plant, init_state, control_step, n_cycles, period_s, limit_permille, units=DriveUnits(),
                     actions=None, measurement_delay=0, actuation_delay=0):
    """The lockstep timing of hil.virtual written out with no bus: returns counts (n, 4).

    On cycle k: advance the plant one period with the torque in force, run ``actions[k]``,
    sample counts, compute the controller's per-mille torque. The torque computed on cycle j is
    in force from t_{j + actuation_delay}; the controller on cycle k sees the sample of cycle
    max(k - measurement_delay, 0).
    """
    actions = actions or {}
    samples, commands = [], []
    in_force = np.zeros(4)
    state = init_state(counts_to_arm_rad(arm_rad_to_counts(plant.theta(), units), units))
    for k in range(n_cycles):
        if k > 0:
            plant.step(permille_to_arm_torque(in_force, units), period_s)
        for action in actions.get(k, []):
            action(plant)
        samples.append(arm_rad_to_counts(plant.theta(), units))
        seen = samples[max(k - measurement_delay, 0)]
        state, tau = control_step(state, counts_to_arm_rad(seen, units), k * period_s)
        commands.append(arm_torque_to_permille(tau, limit_permille, units))
        j = k + 1 - actuation_delay  # the command in force over [t_k, t_{k+1}]
        in_force = commands[j - 1] if j >= 1 else np.zeros(4)
    return np.array(samples)


class Rig:
    """A virtual channel with the emulated robot, a host bus and a sniffer that sees every frame."""

    def __init__(self, plant=None, mode="lockstep", period_s=1e-3, host_bus_class=None, clock=time.monotonic):
        self.channel = f"hil-test-{uuid.uuid4().hex}"
        self.plant = plant if plant is not None else DecoupledArms()
        self.sniffer = can.Bus(interface="virtual", channel=self.channel)
        self.robot_bus = can.Bus(interface="virtual", channel=self.channel)
        if host_bus_class is None:
            self.host_bus = can.Bus(interface="virtual", channel=self.channel)
        else:
            self.host_bus = host_bus_class(channel=self.channel)
        self.robot = VirtualRagnar(self.robot_bus, self.plant, VirtualConfig(mode=mode, period_s=period_s), clock=clock)
        self._sniffed: list[can.Message] = []

    def __enter__(self):
        self.robot.start()
        return self

    def __exit__(self, *exc):
        self.robot.stop()
        for bus in (self.sniffer, self.robot_bus, self.host_bus):
            bus.shutdown()

    def sniffed(self) -> list[can.Message]:
        while (msg := self.sniffer.recv(0)) is not None:
            self._sniffed.append(msg)
        return self._sniffed


# ---- frame helpers --------------------------------------------------------------------------

HOST_HEARTBEAT = 0x700 + DriveSettings().host_node_id


def HOST_SENT(cob: int) -> bool:
    """COB-IDs only the host sends: NMT, SYNC, RPDOs, SDO requests, its heartbeat."""
    return cob in (0x000, 0x080, HOST_HEARTBEAT) or (cob & 0x780) in (0x200, 0x300, 0x400, 0x500, 0x600)


def frames(messages) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in messages if not m.is_error_frame]


def read_log(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path)))


def rpdo_torques(messages, node_ids=(1, 2, 3, 4)):
    """Every RPDO1 torque per node, in order (either layout: the torque is its first INT16)."""
    out = {n: [] for n in node_ids}
    for cob, data in frames(messages):
        if 0x201 <= cob <= 0x27F and cob - 0x200 in out:
            out[cob - 0x200].append(struct.unpack_from("<h", data)[0])
    return out


def last_rpdo(messages, node_id):
    """(torque, controlword) last sent to a node: RPDO1 <hH, or RPDO1 <h plus RPDO2 <H."""
    torque = controlword = None
    for cob, data in reversed(frames(messages)):
        if cob == 0x200 + node_id and torque is None:
            torque = struct.unpack_from("<h", data)[0]
            if len(data) == 4 and controlword is None:
                controlword = struct.unpack_from("<H", data, 2)[0]
        elif cob == 0x300 + node_id and controlword is None:
            controlword = struct.unpack("<H", data)[0]
        if torque is not None and controlword is not None:
            return torque, controlword
    return None


def assert_log_complete(log_messages, sniffed):
    """Tx frames in the log are exactly the host's frames on the bus, in order; every frame the
    drives sent is in the log as Rx, except heartbeats that came after the host closed."""
    log_tx = [(m.arbitration_id, bytes(m.data)) for m in log_messages if not m.is_rx]
    log_rx = [(m.arbitration_id, bytes(m.data)) for m in log_messages if m.is_rx]
    bus_host = [f for f in frames(sniffed) if HOST_SENT(f[0])]
    bus_drive = [f for f in frames(sniffed) if not HOST_SENT(f[0])]
    assert log_tx == bus_host
    missing = Counter(bus_drive) - Counter(log_rx)
    assert not Counter(log_rx) - Counter(bus_drive), "log holds received frames nobody sent"
    assert all(0x701 <= cob <= 0x77F for cob, _ in missing.elements()), f"missing from the log: {missing}"
