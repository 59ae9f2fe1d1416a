"""The command protocol (COMMAND_LONG, COMMAND_INT, each answered by COMMAND_ACK): a
command for the vehicle becomes a vehicle command, queued and applied at the next
communication point, and is ACKed with the vehicle's result then; the transport's own
commands (message intervals and requests, capabilities, home) are answered at once. The
fields were range-checked before (wire.refusal)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from . import frames, ftp, metadata, modes, wire
from .streams import STREAM_IDS, STREAMS

C = mavlink
ACCEPTED, DENIED, UNSUPPORTED = C.MAV_RESULT_ACCEPTED, C.MAV_RESULT_DENIED, \
    C.MAV_RESULT_UNSUPPORTED
FORCE = 21196  # param2 of ARM_DISARM that arms or disarms anywhere
UNSET_INT = 2**31 - 1  # COMMAND_INT's x, y "not set"


def _arm(b, p, _gi):
    return ("arm" if p[0] >= 0.5 else "disarm"), {"force": p[1] == FORCE}


def _takeoff(b, p, _gi):
    alt, yaw = p[6], p[3]
    return "takeoff", {"altitude": None if math.isnan(alt) else alt - b.home[2],
                       "yaw": None if not math.isfinite(yaw) else frames.yaw_to_psi(
                           math.radians(math.remainder(yaw, 360.0)))}


def _land(b, p, _gi):
    return "land", {}


def _rtl(b, p, _gi):
    return "rtl", {}


def _mission_start(b, p, _gi):
    return "mission", {"first": int(p[0]) if math.isfinite(p[0]) else None}


def _reposition(b, p, global_int):
    """DO_REPOSITION: param 4 the yaw [rad], params 5-7 where to go; each NaN (or, in
    COMMAND_INT, INT32_MAX) keeps the vehicle's own: QGC's Pause sends all of them NaN,
    Change Altitude only the altitude, Change Heading only the yaw."""
    x, y, z = _global(b, p, global_int)
    yaw = p[3]
    return "goto", {"x": x, "y": y, "z": z, "psi": None if math.isnan(yaw) else
                    frames.yaw_to_psi(math.remainder(yaw, 2 * math.pi))}


def _global(b, p, global_int) -> tuple:
    """(x, y, z) in the paper's frame of params 5-7 (lat, lon, alt AMSL); each NaN (or, in
    COMMAND_INT, INT32_MAX) keeps the vehicle's own (None)."""
    lat, lon, alt = p[4], p[5], p[6]
    if global_int:
        lat = math.nan if lat == UNSET_INT else lat / 1e7
        lon = math.nan if lon == UNSET_INT else lon / 1e7
    n, e, d = frames.ned_from_global(b.home, 0.0 if math.isnan(lat) else lat,
                                     0.0 if math.isnan(lon) else lon,
                                     b.home[2] if math.isnan(alt) else alt)
    x, y, z = frames.paper_from_ned(n, e, d)
    return (None if math.isnan(lat) else x, None if math.isnan(lon) else y,
            None if math.isnan(alt) else z)


def _orbit(b, p, global_int):
    """DO_ORBIT: param 1 radius (negative: counter-clockwise), 2 speed (NaN: default),
    5-7 the centre (NaN: here)."""
    x, y, z = _global(b, p, global_int)
    return "orbit", {"x": x, "y": y, "z": z, "radius": abs(p[0]),
                     "speed": None if math.isnan(p[1]) else abs(p[1]), "clockwise": p[0] > 0}


def _set_home(b, p, global_int):
    """DO_SET_HOME: param 1 = 1, here; else params 5, 6 (the altitude stays)."""
    if p[0] >= 0.5:
        return "set_home", {}
    x, y, _ = _global(b, p, global_int)
    return "set_home", {"x": x, "y": y}


def _change_speed(b, p, _gi):
    return "speed", {"speed": p[1]}


def _message_interval(b, p, _gi):
    name = STREAM_IDS.get(int(p[0]))
    if name is None:
        return UNSUPPORTED, None
    if name == "HEARTBEAT":
        return DENIED, "The heartbeat stays at 1 Hz"
    us = p[1]
    b.intervals[name] = STREAMS[name] if us == 0 else (0.0 if us == -1 else us / 1e6)
    return ACCEPTED, None


def _request_message(b, p, _gi):
    """REQUEST_MESSAGE: param 1 the message id; for AVAILABLE_MODES, param 2 the mode's
    index (1 to the number of modes; 0: all); component metadata (metadata.py)."""
    if int(p[0]) == modes.dev.MAVLINK_MSG_ID_AVAILABLE_MODES:
        index = p[1]
        if not (math.isfinite(index) and index == int(index)
                and 0 <= index <= len(modes.AVAILABLE)):
            return DENIED, f"No mode of index {index:g}"[:50]
        b.after_ack += modes.available_modes(int(index))
        return ACCEPTED, None
    if int(p[0]) in metadata.REQUESTABLE:  # COMPONENT_METADATA, COMPONENT_INFORMATION
        b.after_ack.append(metadata.message(int(p[0]), ftp.server(b).files,
                                            b.telemetry.time_boot_ms()))
        return ACCEPTED, None
    name = STREAM_IDS.get(int(p[0]))
    if name is None:
        return UNSUPPORTED, None
    b.after_ack += b.telemetry.messages(name)
    return ACCEPTED, None


def _protocol_version(b, p, _gi):
    b.after_ack += b.telemetry.messages("PROTOCOL_VERSION")
    return ACCEPTED, None


def _capabilities(b, p, _gi):
    b.after_ack += b.telemetry.messages("AUTOPILOT_VERSION")
    return ACCEPTED, None


def _home(b, p, _gi):
    b.after_ack += b.telemetry.messages("HOME_POSITION")
    return ACCEPTED, None


#: command -> handler(bridge, params, global_int): a vehicle command (name, args), or an
#: answer now (result, text or None)
COMMANDS = {
    C.MAV_CMD_COMPONENT_ARM_DISARM: _arm,
    C.MAV_CMD_NAV_TAKEOFF: _takeoff,
    C.MAV_CMD_NAV_LAND: _land,
    C.MAV_CMD_NAV_RETURN_TO_LAUNCH: _rtl,
    C.MAV_CMD_DO_SET_MODE: lambda b, p, _gi: modes.set_mode_command(p),
    C.MAV_CMD_MISSION_START: _mission_start,
    C.MAV_CMD_DO_REPOSITION: _reposition,
    C.MAV_CMD_DO_CHANGE_SPEED: _change_speed,
    C.MAV_CMD_DO_ORBIT: _orbit,
    C.MAV_CMD_DO_SET_HOME: _set_home,
    C.MAV_CMD_SET_MESSAGE_INTERVAL: _message_interval,
    C.MAV_CMD_REQUEST_MESSAGE: _request_message,
    C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _capabilities,
    C.MAV_CMD_REQUEST_PROTOCOL_VERSION: _protocol_version,
    C.MAV_CMD_GET_HOME_POSITION: _home,
}


def ack(b, link, msg, result: int, text: str | None = None) -> None:
    if text:
        b.statustext(text, C.MAV_SEVERITY_WARNING if result != ACCEPTED else
                     C.MAV_SEVERITY_INFO)
    link.send(C.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                            msg.get_srcComponent()))


def on_command(b, link, msg) -> None:
    """COMMAND_LONG and COMMAND_INT."""
    handler = COMMANDS.get(msg.command)
    if handler is None:
        ack(b, link, msg, UNSUPPORTED)
        return
    b.after_ack = []
    answer = handler(b, wire.command_params(msg), msg.get_type() == "COMMAND_INT")
    if isinstance(answer[0], str):  # for the vehicle: ACKed once it is applied
        b.to_vehicle(*answer, on_result=lambda r: ack(b, link, msg, ACCEPTED if r.accepted
                                                      else DENIED))
        return
    ack(b, link, msg, *answer)
    for m in b.after_ack:  # requested messages follow the ACK, as PX4 does
        b.broadcast(m)
