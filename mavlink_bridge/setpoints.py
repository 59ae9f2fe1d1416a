"""Offboard setpoints (SET_POSITION_TARGET_LOCAL_NED, SET_POSITION_TARGET_GLOBAL_INT:
position, and yaw unless the type mask ignores it) and the joystick (MANUAL_CONTROL), as
the vehicle's ``setpoint`` and ``manual_control`` commands. Only position setpoints are
used; the vehicle takes them in offboard mode only."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from . import frames, wire

RELATIVE = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                      mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT})


def on_local_ned(b, link, msg) -> None:
    if msg.type_mask & wire.SETPOINT_POSITION_IGNORED:
        return
    x, y, z = frames.paper_from_ned(msg.x, msg.y, msg.z)
    psi = None if msg.type_mask & wire.SETPOINT_YAW_IGNORED or not math.isfinite(msg.yaw) \
        else frames.yaw_to_psi(msg.yaw)
    b.to_vehicle("setpoint", {"x": x, "y": y, "z": z, "psi": psi})


def on_global_int(b, link, msg) -> None:
    if msg.type_mask & wire.SETPOINT_POSITION_IGNORED:
        return
    alt = msg.alt + (b.home[2] if msg.coordinate_frame in RELATIVE else 0.0)
    n, e, d = frames.ned_from_global(b.home, msg.lat_int / 1e7, msg.lon_int / 1e7, alt)
    x, y, z = frames.paper_from_ned(n, e, d)
    b.to_vehicle("setpoint", {"x": x, "y": y, "z": z, "psi": None})


def on_manual_control(b, link, msg) -> None:
    b.to_vehicle("manual_control", {"x": msg.x, "y": msg.y, "z": msg.z, "r": msg.r})
