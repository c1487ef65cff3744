"""CiA 301 objects of a PD4-C as this project uses them: the object dictionary with a factory drive's
defaults, the PDO parameter indices and COB-ID bases, and the PDO maps with their struct layouts.

Data only (and ``variable``, the public lookup of one object); both the host (``drive``) and the
emulated drive (``virtual_drive``) build on it.
"""

from __future__ import annotations

import struct

import canopen
from canopen import objectdictionary as od
from canopen.objectdictionary import datatypes as od_types

NMT_STATE_OPERATIONAL = 0x05  # heartbeat state byte (CiA 301)

PDO_DISABLED = 0x8000_0000
TPDO_COM, TPDO_MAP, RPDO_COM, RPDO_MAP = 0x1800, 0x1A00, 0x1400, 0x1600
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)

_VARIABLES = (
    # index, name, type, access, default
    (0x1000, "Device type", od.UNSIGNED32, "ro", 0x0002_0192),
    (0x1001, "Error register", od.UNSIGNED8, "ro", 0),
    (0x1017, "Producer heartbeat time", od.UNSIGNED16, "rw", 0),
    (0x6007, "Abort connection option code", od.INTEGER16, "rw", 1),
    (0x603F, "Error code", od.UNSIGNED16, "ro", 0),
    (0x6040, "Controlword", od.UNSIGNED16, "rw", 0),
    (0x6041, "Statusword", od.UNSIGNED16, "ro", 0),
    (0x6060, "Modes of operation", od.INTEGER8, "rw", 0),
    (0x6061, "Modes of operation display", od.INTEGER8, "ro", 0),
    (0x6064, "Position actual value", od.INTEGER32, "ro", 0),
    (0x606C, "Velocity actual value", od.INTEGER32, "ro", 0),
    (0x6071, "Target torque", od.INTEGER16, "rw", 0),
    (0x6072, "Max torque", od.UNSIGNED16, "rw", 0),
    (0x6077, "Torque actual value", od.INTEGER16, "ro", 0),
    (0x6087, "Torque slope", od.UNSIGNED32, "rw", 0),
)
PDO_MAPPABLE = frozenset({0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6077})


def _variable(name, index, subindex, data_type, access, default) -> od.ODVariable:
    var = od.ODVariable(name, index, subindex)
    var.data_type, var.access_type, var.default = data_type, access, default
    var.pdo_mappable = index in PDO_MAPPABLE
    return var


def build_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """Object dictionary of one PD4-C, as far as this project uses it.

    Defaults are a factory drive's: 0x6072 and 0x6087 are 0 (no torque), TPDO1 sends the
    statusword on change, RPDO1 takes the controlword, heartbeat off.
    """
    if not 1 <= node_id <= 127:
        raise ValueError(f"node id {node_id} is outside 1..127")
    dictionary = canopen.ObjectDictionary()
    dictionary.node_id = node_id
    for index, name, data_type, access, default in _VARIABLES:
        dictionary.add_object(_variable(name, index, 0, data_type, access, default))
    factory_maps = {
        TPDO_MAP: [0x6041_0010],
        RPDO_MAP: [0x6040_0010],
    }
    consumer = od.ODArray("Consumer heartbeat time", 0x1016)
    consumer.add_member(_variable("Highest sub-index", 0x1016, 0, od.UNSIGNED8, "const", 1))
    consumer.add_member(_variable("Consumer heartbeat time 1", 0x1016, 1, od.UNSIGNED32, "rw", 0))
    dictionary.add_object(consumer)
    for com, mapping, bases, kind in (
        (TPDO_COM, TPDO_MAP, TPDO_BASE, "TPDO"),
        (RPDO_COM, RPDO_MAP, RPDO_BASE, "RPDO"),
    ):
        for n in range(4):
            rec = od.ODRecord(f"{kind}{n + 1} communication parameter", com + n)
            valid = 0 if n == 0 else PDO_DISABLED
            rec.add_member(_variable("Highest sub-index", com + n, 0, od.UNSIGNED8, "const", 5))
            rec.add_member(_variable("COB-ID", com + n, 1, od.UNSIGNED32, "rw", valid | (bases[n] + node_id)))
            rec.add_member(_variable("Transmission type", com + n, 2, od.UNSIGNED8, "rw", 255))
            rec.add_member(_variable("Inhibit time", com + n, 3, od.UNSIGNED16, "rw", 0))
            rec.add_member(_variable("Event timer", com + n, 5, od.UNSIGNED16, "rw", 0))
            dictionary.add_object(rec)
            rec = od.ODRecord(f"{kind}{n + 1} mapping parameter", mapping + n)
            entries = factory_maps[mapping] if n == 0 else []
            rec.add_member(_variable("Number of entries", mapping + n, 0, od.UNSIGNED8, "rw", len(entries)))
            for sub in range(1, 9):
                value = entries[sub - 1] if sub <= len(entries) else 0
                rec.add_member(_variable(f"Mapping entry {sub}", mapping + n, sub, od.UNSIGNED32, "rw", value))
            dictionary.add_object(rec)
    return dictionary


def variable(dictionary: canopen.ObjectDictionary, index: int, subindex: int = 0) -> od.ODVariable:
    """The variable at ``index``:``subindex`` (a plain variable has only sub-index 0)."""
    obj = dictionary[index]
    if isinstance(obj, od.ODVariable):
        return obj
    return obj[subindex]


# Communication and mapping parameter index of each PDO: index -> ("tpdo" or "rpdo", PDO number 0..3).
PDO_COM_INDEX = {base + n: (kind, n) for kind, base in (("tpdo", TPDO_COM), ("rpdo", RPDO_COM)) for n in range(4)}
PDO_MAP_INDEX = {base + n: (kind, n) for kind, base in (("tpdo", TPDO_MAP), ("rpdo", RPDO_MAP)) for n in range(4)}
STRUCT_CODE = {od_types.INTEGER8: "b", od_types.UNSIGNED8: "B", od_types.INTEGER16: "h",
               od_types.UNSIGNED16: "H", od_types.INTEGER32: "i", od_types.UNSIGNED32: "I"}

# (index, subindex, bits); the struct formats below follow these maps.
TPDO1_MAP = ((0x6064, 0, 32), (0x606C, 0, 32))
TPDO2_MAP = ((0x6041, 0, 16),)
RPDO1_MAP_COMBINED = ((0x6071, 0, 16), (0x6040, 0, 16))
RPDO1_MAP_TORQUE = ((0x6071, 0, 16),)
RPDO2_MAP_CONTROLWORD = ((0x6040, 0, 16),)
TPDO1_STRUCT = struct.Struct("<ii")
TPDO2_STRUCT = struct.Struct("<H")
RPDO_COMBINED_STRUCT = struct.Struct("<hH")
RPDO_TORQUE_STRUCT = struct.Struct("<h")
RPDO_CONTROLWORD_STRUCT = struct.Struct("<H")


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    return (index << 16) | (subindex << 8) | bits

