"""Hardware-in-the-loop runner for the Ragnar over CANopen (CiA 402, Nanotec PD4-C).

Modules, each using only those before it (as canopen: data -> protocols -> device profile):
``units`` (raw drive values <-> SI) -> ``cia402`` (the states as a (mask, value) table, pure
transitions) and ``objects`` (object dictionary, PDO maps and layouts) -> ``feedback`` (what the
drives sent) -> ``drive`` (``DriveGroup``: bring-up, cyclic PDO I/O, shutdown through ``canopen``)
-> ``safety`` (per-cycle checks) -> ``loop`` (``Runner``). The emulator: ``virtual_drive`` (one
PD4-C that owns its state) -> ``virtual`` (``VirtualRagnar``: four drives, the plant, frame faults,
the clock); ``pipebus`` runs it in a second process joined by a pipe (real time). ``bustime`` is the
bus-time model, ``model`` puts ``ragnar_jax`` behind the drives and in the loop, ``excite`` and
``plan`` stream an identification excitation and a pick-and-place plan to it, ``cli`` is ``ragnar
hil``. The bus is always handed in as a ``can.BusABC``; nothing here imports ``design``.
"""

from hil.bustime import BusTime, bus_time, frame_bits, pdo_cycle, sdo_cycle
from hil.cia402 import describe_statusword, state_of
from hil.drive import DriveError, DriveFaultError, DriveGroup, DriveSdoError, DriveSettings, DriveStateError
from hil.feedback import Feedback, Snapshot
from hil.loop import (ConfigError, Runner, RunnerConfig, RunReport, StartRefused, pose_from_state, reference_from_state,
                      singularity_from_state)
from hil.objects import build_object_dictionary
from hil.safety import SafetyConfig, WorkspaceBox
from hil.units import DriveUnits
from hil.virtual import ArmPlant, VirtualConfig, VirtualRagnar
from hil.virtual_drive import HostLoss, VirtualDrive

__all__ = [
    "ArmPlant",
    "BusTime",
    "ConfigError",
    "DriveError",
    "DriveFaultError",
    "DriveGroup",
    "DriveSdoError",
    "DriveSettings",
    "DriveStateError",
    "DriveUnits",
    "Feedback",
    "HostLoss",
    "RunReport",
    "Runner",
    "RunnerConfig",
    "SafetyConfig",
    "Snapshot",
    "StartRefused",
    "VirtualConfig",
    "VirtualDrive",
    "VirtualRagnar",
    "WorkspaceBox",
    "build_object_dictionary",
    "bus_time",
    "describe_statusword",
    "frame_bits",
    "pdo_cycle",
    "pose_from_state",
    "reference_from_state",
    "sdo_cycle",
    "singularity_from_state",
    "state_of",
]
