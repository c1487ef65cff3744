"""The virtual Ragnar in a second process, joined to the host by a point-to-point CAN "bus".

In real time the emulated drives and their plant need CPU whenever the host loop does; in one
process they would share one interpreter lock and stall each other by milliseconds. Here they
run in a child process (``spawn``: a process running JAX threads is never forked), joined by
``PipeBus``, a python-can bus over a ``multiprocessing`` pipe (no dependency beyond python-can;
its udp_multicast interface would need msgpack, and vcan needs root and a kernel module).

    with VirtualRagnarProcess(params, start_pose, VirtualConfig(mode="realtime", ...),
                              wrench=w, wrench_at_cycle=k, cpu=1) as robot:
        Runner(robot.host_bus, ...).run(duration_s)
    robot.result  # errors, plant error, SYNCs seen, and each drive's final state and target torque
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

_FRAME = struct.Struct("<IB?")  # arbitration id, dlc, extended id; the payload follows


class PipeBus(can.BusABC):
    """One end of a two-node CAN link over a ``multiprocessing`` connection.

    What one end sends the other receives, in order; nothing is echoed back. Timestamps are the
    receiver's ``time.time()``. Sending is thread-safe; one thread receives at a time.
    """

    def __init__(self, conn, channel: str = "pipe", **kwargs):
        self._conn = conn
        self._send_lock = threading.Lock()
        self.channel_info = f"multiprocessing pipe {channel}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        frame = _FRAME.pack(msg.arbitration_id, msg.dlc, msg.is_extended_id) + bytes(msg.data)
        try:
            with self._send_lock:
                self._conn.send_bytes(frame)
        except (OSError, ValueError) as err:
            raise can.CanOperationError(f"pipe send failed: {err}") from err

    def _recv_internal(self, timeout: float | None):
        try:
            if not self._conn.poll(timeout):
                return None, False
            raw = self._conn.recv_bytes()
        except (EOFError, OSError) as err:
            raise can.CanOperationError(f"pipe closed: {err!r}") from err
        arbitration_id, dlc, extended = _FRAME.unpack_from(raw)
        msg = can.Message(timestamp=time.time(), arbitration_id=arbitration_id, is_extended_id=extended,
                          dlc=dlc, data=raw[_FRAME.size:], is_rx=True)
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self._conn.close()


def pin_to_cpu(cpu: int) -> str:
    """Pin the calling thread (and the threads it starts later) to one CPU; says what was done.
    Call it before JAX starts its threads, so they inherit the CPU set."""
    try:
        n = os.cpu_count() or 1
        os.sched_setaffinity(0, {cpu % n})
        return f"pinned to CPU {cpu % n}"
    except (AttributeError, OSError) as err:
        return f"not pinned ({err})"


def setup_process(switch_interval_s: float = 0.0) -> None:
    """JAX as ``ragnar hil`` sets it (``ragnar_jax.runtime.setup(sync_dispatch=True)``), and, if given, a shorter GIL switch
    interval: a thread woken by a frame gets the interpreter sooner from one that is computing.
    Call after ``pin_to_cpu`` and before JAX starts."""
    from ragnar_jax.runtime import setup

    if switch_interval_s > 0:
        sys.setswitchinterval(switch_interval_s)
    setup(sync_dispatch=True)


@dataclass
class VirtualResult:
    """What the drives' process reports when it stops."""

    errors: list[str] = field(default_factory=list)
    plant_error: str | None = None
    cycles: int = 0  # SYNCs seen
    states: list[tuple[int, str, int]] = field(default_factory=list)  # (node id, CiA 402 state, target torque)
    pinned: str = ""
    contact_log: list[tuple[float, float]] | None = None  # the plant's (time s, contact force N), with a contact


def _drives_process(conn, ready, failed, stop, result, params, start_pose, config, dt_s, wrench, wrench_at_cycle,
                    cpu, switch_interval_s, contact=None, carried=None, contact_until_s=math.inf) -> None:
    """The virtual drives, in their own process, until ``stop`` is set."""
    pinned = pin_to_cpu(cpu) if cpu is not None else ""
    setup_process(switch_interval_s)
    import gc

    from hil.model import RagnarPlant
    from hil.virtual import VirtualRagnar

    bus = PipeBus(conn, "drives")
    out = VirtualResult(pinned=pinned)
    try:
        plant = RagnarPlant(params, start_pose, dt_s=dt_s, contact=contact, carried=carried,
                            contact_until_s=contact_until_s)
        robot = VirtualRagnar(bus, plant, config)
        if wrench is not None:
            robot.set_wrench(np.asarray(wrench), at_cycle=wrench_at_cycle)
        robot.start()
        gc.collect()
        gc.freeze()  # nothing allocated so far is ever collected: shorter pauses while running
        ready.set()
        stop.wait()
        robot.stop()
        out.errors, out.plant_error, out.cycles = list(robot.errors), robot.plant_error, robot.cycle + 1
        targets = robot.target_torque_permille()
        out.states = [(n, robot.state(n), int(targets[i])) for i, n in enumerate(config.node_ids)]
        out.contact_log = plant.contact_log
    except Exception as exc:  # reported to the host, which raises it
        out.errors.append(f"virtual drives' process: {exc!r}")
        failed.set()
        ready.set()
    finally:
        result.put(out)
        bus.shutdown()


class VirtualRagnarProcess:
    """``VirtualRagnar`` around ``RagnarPlant(params, start_pose, dt_s, contact, carried, contact_until_s)`` in a child process;
    ``host_bus`` is the host's end of the link. ``cpu`` pins the child to that CPU (None: not
    pinned). ``stop()`` (or leaving the ``with``) ends the child and fills ``result``."""

    def __init__(self, params, start_pose, config, dt_s: float = 1e-3, wrench=None, wrench_at_cycle: int | None = None,
                 cpu: int | None = None, switch_interval_s: float = 1e-4, start_timeout_s: float = 120.0,
                 contact=None, carried=None, contact_until_s: float = math.inf):
        import jax

        params = jax.tree_util.tree_map(np.asarray, params)  # plain arrays across the process boundary
        ctx = mp.get_context("spawn")
        host_end, drives_end = ctx.Pipe(duplex=True)
        self._ready, self._failed, self._stop, self._result = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Queue()
        self._child = ctx.Process(
            target=_drives_process, name="virtual-ragnar", daemon=True,
            args=(drives_end, self._ready, self._failed, self._stop, self._result, params,
                  np.asarray(start_pose, np.float64),
                  config, dt_s, None if wrench is None else np.asarray(wrench, np.float64), wrench_at_cycle, cpu,
                  switch_interval_s, None if contact is None else jax.tree_util.tree_map(np.asarray, contact),
                  carried, float(contact_until_s)))
        self._child.start()
        drives_end.close()
        self.host_bus = PipeBus(host_end, "host")
        self.result: VirtualResult | None = None
        if not self._ready.wait(start_timeout_s) or self._failed.is_set():
            started = self._ready.is_set()
            self.stop()
            raise RuntimeError("the virtual drives' process " + (
                f"failed: {'; '.join(self.result.errors)}" if started else
                f"did not start within {start_timeout_s:g} s"))

    def stop(self, timeout_s: float = 30.0) -> VirtualResult:
        if self.result is None:
            self._stop.set()
            try:
                self.result = self._result.get(timeout=timeout_s)
            except Exception:  # the child died: say so instead of hanging
                self.result = VirtualResult(errors=[f"the virtual drives' process ended with code "
                                                    f"{self._child.exitcode}"])
            self._child.join(timeout_s)
            if self._child.is_alive():
                self._child.kill()
            self.host_bus.shutdown()
        return self.result

    def __enter__(self) -> "VirtualRagnarProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
