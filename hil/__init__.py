"""Hardware-in-the-loop runner for the Ragnar over CANopen (CiA 402, Nanotec PD4-C).

Layers, each using only those before it: ``units`` (raw drive values <-> SI) -> ``drive``
(object dictionary, bring-up, state machine, PDO I/O through ``canopen``) -> ``safety``
(per-cycle checks) -> ``loop`` (``Runner``). ``virtual`` emulates the four drives around an
injected plant on a python-can bus, and ``pipebus`` runs it in a second process joined by a pipe
(real time); ``bustime`` is the bus-time model. The bus is always handed
in as a ``can.BusABC``; nothing here imports ``design``.
"""

from hil.bustime import BusTime, bus_time, frame_bits, pdo_cycle, sdo_cycle
from hil.drive import DriveError, DriveFaultError, DriveGroup, DriveSdoError, DriveSettings, DriveStateError
from hil.loop import ConfigError, Runner, RunnerConfig, RunReport, pose_from_state
from hil.safety import SafetyConfig, WorkspaceBox
from hil.units import DriveUnits
from hil.virtual import ArmPlant, VirtualConfig, VirtualRagnar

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
    "RunReport",
    "Runner",
    "RunnerConfig",
    "SafetyConfig",
    "VirtualConfig",
    "VirtualRagnar",
    "WorkspaceBox",
    "bus_time",
    "frame_bits",
    "pdo_cycle",
    "sdo_cycle",
    "pose_from_state",
]
