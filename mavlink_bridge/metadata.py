"""Component metadata (MAVLink's component information service): the files the vehicle
serves over MAVLink FTP (ftp.py), and the messages that point to them.

- ``general.json`` (COMP_METADATA_TYPE_GENERAL): version 1, and the metadata types the
  vehicle has, each with its URI and the CRC of its file: here type 1 (parameters);
- ``parameters.json`` (COMP_METADATA_TYPE_PARAMETER, mavlink's parameter.schema.json in
  the version 1 that QGroundControl reads): every parameter of the store with its type,
  description, units, range, default, group (the name's prefix, in the category
  "Standard", as QGroundControl groups PX4's) and, for an enumerated one, its values;
- ``COMPONENT_METADATA`` (397) and the older ``COMPONENT_INFORMATION`` (395), answered to
  MAV_CMD_REQUEST_MESSAGE: the URI of general.json (``mftp://[;comp=1]general.json``) and
  its CRC. QGroundControl asks for 397 first and for 395 when 397 is refused.

The CRC is MAVLink's CRC32 (as PX4 computes its files' CRCs): the reflected polynomial
0xEDB88320, starting at 0, without a final complement. Plain JSON (not .xz): QGroundControl
inflates a file only when it is compressed. pymavlink's dialects lack both messages; they
are defined here from the MAVLink C headers' layout (id, CRC extra, fields in wire order).
"""

from __future__ import annotations

import json
import re
import struct
import zlib

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.params import INT32, ParamSpec

GENERAL, PARAMETERS = "general.json", "parameters.json"
URI_PREFIX = "mftp://[;comp=1]"  # QGC keeps the "/" of "mftp://": "/general.json"
TYPE_GENERAL, TYPE_PARAMETER = 0, 1  # COMP_METADATA_TYPE
JSON_TYPES = {INT32: "Int32"}  # else (REAL32) "Float"
VENDOR, MODEL = "quadcosim", "Castillo-Dzul-Lozano quadrotor (co-simulated)"


def crc32(data: bytes) -> int:
    """MAVLink's CRC32 of data (zlib's CRC-32 starts at and ends with the complement)."""
    return zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


def _dump(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=True).encode()


def _decimals(value: float) -> int:
    """Decimal places that show a default as it is (2 at least, 6 at most)."""
    for d in range(2, 7):
        if abs(round(value, d) - value) < 1e-9:
            return d
    return 6


def value_labels(spec: ParamSpec) -> dict[int, str]:
    """An enumerated parameter's values and their names, read from its description
    ("...: 0 none, 1 hold, 2 return, 3 land"); a value not named there is its number."""
    tail = spec.description.split(":", 1)[-1]
    named = {int(v): label.strip() for v, label in re.findall(r"(-?\d+) ([^,;()]+)", tail)}
    return {v: named.get(v, str(v)) for v in spec.choices or ()}


def parameter_entry(spec: ParamSpec) -> dict:
    integer = spec.type == INT32
    number = int if integer else float
    entry = {"name": spec.name, "type": JSON_TYPES.get(spec.type, "Float"),
             "shortDesc": spec.description, "category": "Standard",
             "group": spec.name.split("_", 1)[0],
             "default": number(spec.default), "min": number(spec.min),
             "max": number(spec.max)}
    if spec.units:
        entry["units"] = spec.units
    if not integer:
        entry["decimalPlaces"] = _decimals(spec.default)
    if spec.choices:
        entry["values"] = [{"value": v, "description": label}
                           for v, label in value_labels(spec).items()]
    return entry


def files(table: list[ParamSpec]) -> dict[str, bytes]:
    """The served files (name -> content) for a parameter table."""
    params = _dump({"version": 1, "parameters": [parameter_entry(s) for s in table]})
    general = _dump({"version": 1, "vendorName": VENDOR, "modelName": MODEL,
                     "metadataTypes": [{"type": TYPE_PARAMETER,
                                        "uri": URI_PREFIX + PARAMETERS,
                                        "fileCrc": crc32(params)}]})
    return {GENERAL: general, PARAMETERS: params}


class _Message(mavlink.MAVLink_message):
    """A message pymavlink's common dialect lacks: id, name, CRC extra, and its fields in
    wire order (name, struct format, array length); char arrays are bytes."""

    id = 0
    msgname = ""
    crc_extra = 0
    fields: tuple = ()

    def __init__(self, **values):
        super().__init__(self.id, self.msgname)
        self._fieldnames = [f[0] for f in self.fields]
        self._instance_field, self._instance_offset = None, -1
        for name, fmt, _ in self.fields:
            setattr(self, name, values.get(name, b"" if fmt.endswith("s") else 0))

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        fmt = "<" + "".join(f[1] for f in self.fields)
        payload = struct.pack(fmt, *(getattr(self, f[0]) for f in self.fields))
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class ComponentMetadata(_Message):
    """COMPONENT_METADATA (397, CRC extra 182, 108 bytes)."""

    id, msgname, crc_extra = 397, "COMPONENT_METADATA", 182
    fields = (("time_boot_ms", "I", 0), ("file_crc", "I", 0), ("uri", "100s", 100))


class ComponentInformation(_Message):
    """COMPONENT_INFORMATION (395, CRC extra 0, 212 bytes), deprecated by 397."""

    id, msgname, crc_extra = 395, "COMPONENT_INFORMATION", 0
    fields = (("time_boot_ms", "I", 0), ("general_metadata_file_crc", "I", 0),
              ("peripherals_metadata_file_crc", "I", 0),
              ("general_metadata_uri", "100s", 100), ("peripherals_metadata_uri", "100s", 100))


REQUESTABLE = (ComponentMetadata.id, ComponentInformation.id)


def message(msg_id: int, served: dict[str, bytes], time_boot_ms: int):
    """The requested message (397 or 395) pointing to general.json."""
    uri, crc = (URI_PREFIX + GENERAL).encode(), crc32(served[GENERAL])
    if msg_id == ComponentMetadata.id:
        return ComponentMetadata(time_boot_ms=time_boot_ms, file_crc=crc, uri=uri)
    return ComponentInformation(time_boot_ms=time_boot_ms, general_metadata_file_crc=crc,
                                general_metadata_uri=uri)
