"""The parameter store's values at the wire, PX4's way: a REAL32 parameter as its float,
an INT32 one bytewise (its four bytes reinterpreted as the float field). A set arrives
with a type; an INT32 parameter set with type REAL32 (as MAVProxy sends) is read as a
number. The store itself (names, bounds, validation) is :mod:`quadcosim.cosim.params`.
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.params import GAIN_KEYS, INT32, REAL32, ParamSpec, ParamStore, specs

__all__ = ["GAIN_KEYS", "INT32", "REAL32", "ParamSpec", "ParamStore", "decode", "encode",
           "specs"]


def encode(spec: ParamSpec, value: float) -> float:
    """The float field of PARAM_VALUE for a value: INT32 bytewise, REAL32 as is."""
    if spec.type == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode(spec: ParamSpec, raw: float, wire_type: int) -> float:
    """The value of a PARAM_SET's float field, given the type it was sent with."""
    if spec.type == INT32 and wire_type in (INT32, mavlink.MAV_PARAM_TYPE_UINT32,
                                            mavlink.MAV_PARAM_TYPE_INT16,
                                            mavlink.MAV_PARAM_TYPE_UINT16,
                                            mavlink.MAV_PARAM_TYPE_INT8,
                                            mavlink.MAV_PARAM_TYPE_UINT8):
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)
