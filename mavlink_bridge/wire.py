"""What the vehicle takes from the wire: frames cut from datagrams and byte streams, the
message kinds it handles (read from the header, before any decoding), and the range of
every numeric field it uses, checked before use.

Kinds (by message id, from the frame's header):

- ``count``: HEARTBEAT, REQUEST_DATA_STREAM: counted, never decoded;
- ``read``: PARAM_REQUEST_READ, PARAM_REQUEST_LIST, MISSION_REQUEST_LIST, and MAVLink FTP
  (FILE_TRANSFER_PROTOCOL, read-only): answered by the receiver at once, within a budget
  of answers a second (``READ_ANSWERS_PER_S``; an FTP burst read costs its answers);
- ``control``: commands, mode changes, parameter writes, the mission protocol: queued in
  arrival order per source (system, component) for the master's thread (inbox.py);
- ``latest``: setpoints and the joystick: only the latest frame per source is kept, and
  decoded when the master's thread takes it;

every other message id is counted ("unused", or "unknown_id" outside the common dialect)
and dropped unparsed, so that nothing is kept per name, id or source for it.

``refusal(msg)`` checks a decoded message's fields against ``FIELDS`` and the command
tables; it returns None or a :class:`Refusal` (field, value, the protocol's answer code).
Fields that MAVLink lets be NaN for "not set" (``Range.unset``) may be NaN; every other
float must be finite and within its range; integer fields are checked where their type
allows values the vehicle cannot take.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

V2, V1 = mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1  # 0xFD, 0xFE
SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
MAX_STREAM_BUFFER = 1 << 16  # bytes kept of a byte stream's unparsed tail at most

KINDS_BY_NAME = {
    "HEARTBEAT": "count", "REQUEST_DATA_STREAM": "count",
    "PARAM_REQUEST_READ": "read", "PARAM_REQUEST_LIST": "read", "MISSION_REQUEST_LIST": "read",
    "FILE_TRANSFER_PROTOCOL": "read",
    "COMMAND_LONG": "control", "COMMAND_INT": "control", "SET_MODE": "control",
    "PARAM_SET": "control", "MISSION_COUNT": "control", "MISSION_ITEM": "control",
    "MISSION_ITEM_INT": "control", "MISSION_REQUEST": "control",
    "MISSION_REQUEST_INT": "control", "MISSION_CLEAR_ALL": "control",
    "MISSION_SET_CURRENT": "control",
    "SET_POSITION_TARGET_LOCAL_NED": "latest", "SET_POSITION_TARGET_GLOBAL_INT": "latest",
    "MANUAL_CONTROL": "latest",
}
KINDS = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}"): k for n, k in KINDS_BY_NAME.items()}
NAMES = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}"): n for n in KINDS_BY_NAME}
PARAM_REQUEST_LIST_ID = mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST
#: MAVLink FTP: data bytes of a request or answer at most (251 - the 12-byte header), and
#: the answers to one burst read at most (what a burst request costs of the read budget)
FTP_DATA_MAX, FTP_BURST_PACKETS = 239, 16
FTP_ID, FTP_BURST = mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL, 15


def payload_byte(frame, offset: int) -> int:
    """Byte ``offset`` of a frame's payload (0 where MAVLink 2 truncated the payload's
    trailing zeros)."""
    start = 10 if frame[0] == V2 else 6
    i = start + offset
    return frame[i] if i < start + frame[1] else 0


#: the FTP header's opcode in FILE_TRANSFER_PROTOCOL's payload: after the target
#: network, system and component (1 byte each), the sequence (2) and the session (1)
FTP_OPCODE_OFFSET = 6


def read_cost(frame, msg_id: int) -> int:
    """The answers a read other than PARAM_REQUEST_LIST may take: an FTP burst's
    FTP_BURST_PACKETS (its opcode read from the frame's payload), else 1."""
    if msg_id == FTP_ID and payload_byte(frame, FTP_OPCODE_OFFSET) == FTP_BURST:
        return FTP_BURST_PACKETS
    return 1


#: Where the target system byte of a ``latest`` message is in its payload (MAVLink orders
#: fields by size): a slot is kept per message and target, so that setpoints for another
#: vehicle on the same link do not replace this vehicle's.
TARGET_OFFSET = {mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: 50,
                 mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: 50,
                 mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL: 10}


def target_byte(frame, msg_id: int) -> int:
    """The target system of a ``latest`` frame, read from its payload (0 where MAVLink 2
    truncated the payload's trailing zeros)."""
    return payload_byte(frame, TARGET_OFFSET[msg_id])


def frame_length(buf, i: int) -> int:
    """The length of the frame starting at buf[i] (a marker), 0 if its header is not all
    there yet."""
    if buf[i] == V2:
        if len(buf) - i < 10:
            return 0
        return 12 + buf[i + 1] + (13 if buf[i + 2] & SIGNED else 0)
    if len(buf) - i < 6:
        return 0
    return 8 + buf[i + 1]


def split(buf) -> tuple[list, int, int]:
    """Cut buf into frames: (frames, junk runs skipped, bytes used). Bytes before a
    marker are junk; a frame not all there is left unused (a datagram's tail is junk, a
    stream's waits for more bytes). The CRC is not checked here."""
    frames, junk, i, n = [], 0, 0, len(buf)
    while i < n:
        if buf[i] != V2 and buf[i] != V1:
            j2, j1 = buf.find(V2, i), buf.find(V1, i)
            j = min(x for x in (j2, j1, n) if x >= 0)
            junk += 1
            i = j
            continue
        length = frame_length(buf, i)
        if length == 0 or n - i < length:
            break
        frames.append(bytes(buf[i:i + length]))
        i += length
    return frames, junk, i


# ---- field ranges ---------------------------------------------------------------------

@dataclass(frozen=True)
class Range:
    """A numeric field's accepted values: lo <= v <= hi, an integer if ``integer``, NaN
    only if ``unset`` (MAVLink's "not set")."""

    lo: float
    hi: float
    unset: bool = False
    integer: bool = False

    def ok(self, v) -> bool:
        if isinstance(v, float) and math.isnan(v):
            return self.unset
        if not self.lo <= v <= self.hi:  # +-inf fails here, the bounds being finite
            return False
        return not self.integer or v == int(v)


@dataclass(frozen=True)
class Refusal:
    field: str
    value: object
    code: int | None = None  # the protocol's answer code (MAV_RESULT, MAV_MISSION_RESULT)

    def text(self, what: str, verb: str = "rejected") -> str:
        v = self.value
        shown = f"{v:.6g}" if isinstance(v, float) else repr(v)
        why = "not finite" if isinstance(v, float) and not math.isfinite(v) else "out of range"
        return f"{what} {verb}: {self.field} = {shown}, {why}"[:200]


ANY = Range(-math.inf, math.inf, unset=True)  # compared only, never computed with
BYTE = Range(0, 255, integer=True)
LAT, LON = Range(-90.0, 90.0), Range(-180.0, 180.0)
LAT_E7, LON_E7 = Range(-90e7, 90e7), Range(-180e7, 180e7)
ALT = Range(-1000.0, 10000.0)  # m
MSG_ID = Range(0, (1 << 24) - 1, integer=True)

C = mavlink
#: Commands: param index (0-6 for param1-7) -> range; COMMAND_INT's x, y (4, 5) are
#: integers (degE7 in global frames, GLOBAL_INT_PARAMS). A parameter not listed is not
#: used by the vehicle.
COMMAND_PARAMS = {
    C.MAV_CMD_COMPONENT_ARM_DISARM: {0: Range(0, 1, integer=True), 1: ANY},  # 21196: force
    C.MAV_CMD_NAV_TAKEOFF: {6: Range(-1000.0, 10000.0, unset=True)},  # NaN: MIS_TAKEOFF_ALT
    C.MAV_CMD_NAV_LAND: {},
    C.MAV_CMD_DO_SET_MODE: {0: BYTE, 1: BYTE, 2: BYTE},
    C.MAV_CMD_MISSION_START: {0: Range(0, 65535, unset=True, integer=True)},
    # NaN: keep the current yaw, latitude, longitude, altitude (QGC's Pause, Change
    # Altitude and Change Heading); yaw in rad
    C.MAV_CMD_DO_REPOSITION: {3: Range(-2 * math.pi, 2 * math.pi, unset=True),
                              4: Range(-90.0, 90.0, unset=True),
                              5: Range(-180.0, 180.0, unset=True),
                              6: Range(-1000.0, 10000.0, unset=True)},
    C.MAV_CMD_SET_MESSAGE_INTERVAL: {0: MSG_ID, 1: Range(-1, 3.6e9)},  # us; -1 off, 0 default
    C.MAV_CMD_REQUEST_MESSAGE: {0: MSG_ID},
    C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: {}, C.MAV_CMD_REQUEST_PROTOCOL_VERSION: {},
    C.MAV_CMD_GET_HOME_POSITION: {},
    C.MAV_CMD_DO_CHANGE_SPEED: {1: Range(-2.0, 1000.0)},  # m/s; -1, 0: no change
    C.MAV_CMD_DO_ORBIT: {0: Range(-100.0, 100.0), 1: Range(-5.0, 5.0, unset=True),
                         4: Range(-90.0, 90.0, unset=True), 5: Range(-180.0, 180.0, unset=True),
                         6: Range(-1000.0, 10000.0, unset=True)},
    C.MAV_CMD_DO_SET_HOME: {0: Range(0, 1, integer=True), 4: Range(-90.0, 90.0, unset=True),
                            5: Range(-180.0, 180.0, unset=True),
                            6: Range(-1000.0, 10000.0, unset=True)},
}
_LAT_E7_OR_UNSET = Range(-90e7, 2**31 - 1)  # INT32_MAX: not set (checked by the handler)
_LON_E7_OR_UNSET = Range(-180e7, 2**31 - 1)
GLOBAL_INT_PARAMS = {C.MAV_CMD_DO_REPOSITION: {4: _LAT_E7_OR_UNSET, 5: _LON_E7_OR_UNSET},
                     C.MAV_CMD_DO_ORBIT: {4: _LAT_E7_OR_UNSET, 5: _LON_E7_OR_UNSET},
                     C.MAV_CMD_DO_SET_HOME: {4: _LAT_E7_OR_UNSET, 5: _LON_E7_OR_UNSET}}
GLOBAL_FRAMES = frozenset({C.MAV_FRAME_GLOBAL, C.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           C.MAV_FRAME_GLOBAL_INT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
#: Commands whose position is in the command's frame (COMMAND_INT)
POSITION_COMMANDS = frozenset({C.MAV_CMD_DO_REPOSITION, C.MAV_CMD_DO_ORBIT,
                               C.MAV_CMD_DO_SET_HOME})

#: Mission items the vehicle flies: their position (x, y in the message's unit) and z
NAV_ITEMS = frozenset({C.MAV_CMD_NAV_WAYPOINT, C.MAV_CMD_NAV_TAKEOFF,
                       C.MAV_CMD_NAV_LOITER_TIME, C.MAV_CMD_NAV_LAND})
#: Fence items (all positional): polygon vertices (param1 the polygon's vertex count),
#: circles (param1 the radius [m]) and the fence return point; rally points
POLYGON_ITEMS = frozenset({C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                           C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION})
CIRCLE_ITEMS = frozenset({C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                          C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION})
#: mission type -> the commands its items may be
TYPE_COMMANDS = {
    C.MAV_MISSION_TYPE_MISSION: NAV_ITEMS | {C.MAV_CMD_DO_CHANGE_SPEED},
    C.MAV_MISSION_TYPE_FENCE: POLYGON_ITEMS | CIRCLE_ITEMS | {C.MAV_CMD_NAV_FENCE_RETURN_POINT},
    C.MAV_MISSION_TYPE_RALLY: frozenset({C.MAV_CMD_NAV_RALLY_POINT}),
}
POSITIONAL = NAV_ITEMS | TYPE_COMMANDS[C.MAV_MISSION_TYPE_FENCE] | \
    TYPE_COMMANDS[C.MAV_MISSION_TYPE_RALLY]
MAX_ITEMS = 500  # the items of a mission, fence or rally upload at most
MAX_VERTICES = MAX_ITEMS  # a polygon's (its vertices are items of one upload)
_VERTICES = (Range(3, MAX_VERTICES, integer=True), C.MAV_MISSION_INVALID_PARAM1)
_RADIUS = (Range(0.01, 2000.0), C.MAV_MISSION_INVALID_PARAM1)  # m
ITEM_PARAMS = {  # command -> {field: (range, MAV_MISSION_RESULT if refused)}
    C.MAV_CMD_NAV_LOITER_TIME: {"param1": (Range(0.0, 86400.0), C.MAV_MISSION_INVALID_PARAM1)},
    C.MAV_CMD_DO_CHANGE_SPEED: {"param2": (Range(-2.0, 1000.0), C.MAV_MISSION_INVALID_PARAM2)},
    **dict.fromkeys(POLYGON_ITEMS, {"param1": _VERTICES}),
    **dict.fromkeys(CIRCLE_ITEMS, {"param1": _RADIUS}),
}

#: Messages other than commands and mission items: field -> range, and the condition
#: under which the field is used (None: always).
SETPOINT_POSITION_IGNORED = 0b111  # type_mask bits of x, y, z
SETPOINT_YAW_IGNORED = 1024
FIELDS = {
    "SET_POSITION_TARGET_LOCAL_NED": {
        "coordinate_frame": (Range(C.MAV_FRAME_LOCAL_NED, C.MAV_FRAME_LOCAL_NED), None),
        "x": (Range(-1000.0, 1000.0), "position"), "y": (Range(-1000.0, 1000.0), "position"),
        "z": (Range(-100.0, 100.0), "position"),
        "yaw": (Range(-2 * math.pi, 2 * math.pi), "yaw")},
    "SET_POSITION_TARGET_GLOBAL_INT": {
        "lat_int": (LAT_E7, "position"), "lon_int": (LON_E7, "position"),
        "alt": (ALT, "position")},
    "MANUAL_CONTROL": {k: (Range(-1000, 1000), None) for k in ("x", "y", "z", "r")},
    "MISSION_COUNT": {"count": (Range(0, MAX_ITEMS), None)},
    "SET_MODE": {}, "PARAM_SET": {}, "PARAM_REQUEST_READ": {}, "PARAM_REQUEST_LIST": {},
    "MISSION_REQUEST_LIST": {}, "MISSION_REQUEST": {}, "MISSION_REQUEST_INT": {},
    "MISSION_CLEAR_ALL": {}, "MISSION_SET_CURRENT": {}, "HEARTBEAT": {},
    "REQUEST_DATA_STREAM": {},
    "FILE_TRANSFER_PROTOCOL": {},  # the header inside the payload: FTP_HEADER
    # commands and mission items: COMMAND_PARAMS, ITEM_PARAMS, item_refusal
    "COMMAND_LONG": {}, "COMMAND_INT": {}, "MISSION_ITEM": {}, "MISSION_ITEM_INT": {},
}
SETPOINT_GLOBAL_FRAMES = frozenset({C.MAV_FRAME_GLOBAL_INT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                    C.MAV_FRAME_GLOBAL, C.MAV_FRAME_GLOBAL_RELATIVE_ALT})
MISSION_CODES = {"count": C.MAV_MISSION_NO_SPACE}
#: MAVLink FTP's header fields (byte offset in the payload, range, the NAK's error); the
#: opcode, session and offset are answered by the server (UnknownCommand, InvalidSession,
#: EOF)
FTP_HEADER = {"size": (4, Range(0, FTP_DATA_MAX), C.MAV_FTP_ERR_INVALIDDATASIZE)}


def _used(msg, when) -> bool:
    if when is None:
        return True
    if when == "position":
        return not msg.type_mask & SETPOINT_POSITION_IGNORED
    return not msg.type_mask & SETPOINT_YAW_IGNORED  # "yaw"


def command_params(msg) -> list:
    """A COMMAND_LONG's or COMMAND_INT's seven parameters (COMMAND_INT: x, y, z last)."""
    if msg.get_type() == "COMMAND_INT":
        return [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
    return [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
            msg.param7]


def refusal(msg) -> Refusal | None:
    """The first field of msg outside its range, None if all are in range. Commands that
    the vehicle does not support are not refused here (they are answered UNSUPPORTED)."""
    mtype = msg.get_type()
    if mtype in ("COMMAND_LONG", "COMMAND_INT"):
        table = COMMAND_PARAMS.get(msg.command)
        if table is None:
            return None
        if mtype == "COMMAND_INT":
            if msg.command in POSITION_COMMANDS and msg.frame not in GLOBAL_FRAMES:
                return Refusal("frame", msg.frame, C.MAV_RESULT_DENIED)
            table = {**table, **GLOBAL_INT_PARAMS.get(msg.command, {})}
        p = command_params(msg)
        for i, rng in table.items():
            if not rng.ok(p[i]):
                name = ("x", "y", "z")[i - 4] if mtype == "COMMAND_INT" and i >= 4 else \
                    f"param{i + 1}"
                return Refusal(name, p[i], C.MAV_RESULT_DENIED)
        return None
    if mtype == "FILE_TRANSFER_PROTOCOL":
        for name, (at, rng, code) in FTP_HEADER.items():
            v = msg.payload[at] if len(msg.payload) > at else 0
            if not rng.ok(v):
                return Refusal(name, v, code)
        return None
    for name, (rng, when) in FIELDS.get(mtype, {}).items():
        if _used(msg, when):
            v = getattr(msg, name)
            if not rng.ok(v):
                return Refusal(name, v, MISSION_CODES.get(name))
    if mtype == "SET_POSITION_TARGET_GLOBAL_INT" and \
            msg.coordinate_frame not in SETPOINT_GLOBAL_FRAMES:
        return Refusal("coordinate_frame", msg.coordinate_frame)
    return None


def item_refusal(msg, float_form: bool) -> Refusal | None:
    """A mission item's (MISSION_ITEM_INT, or MISSION_ITEM if float_form) first field
    outside its range, with the MAV_MISSION_RESULT to answer: a command that is not one of
    its mission type's (a waypoint in a fence, a fence vertex in a mission) is
    MAV_MISSION_UNSUPPORTED."""
    commands = TYPE_COMMANDS.get(msg.mission_type)
    if commands is None:
        return Refusal("mission_type", msg.mission_type, C.MAV_MISSION_UNSUPPORTED)
    if msg.command not in commands:
        return Refusal("command", msg.command, C.MAV_MISSION_UNSUPPORTED)
    if msg.command in POSITIONAL:
        if msg.frame not in GLOBAL_FRAMES:
            return Refusal("frame", msg.frame, C.MAV_MISSION_UNSUPPORTED_FRAME)
        lat, lon = (LAT, LON) if float_form else (LAT_E7, LON_E7)
        for name, rng, code in (("x", lat, C.MAV_MISSION_INVALID_PARAM5_X),
                                ("y", lon, C.MAV_MISSION_INVALID_PARAM6_Y),
                                ("z", ALT, C.MAV_MISSION_INVALID_PARAM7)):
            if not rng.ok(getattr(msg, name)):
                return Refusal(name, getattr(msg, name), code)
    for name, (rng, code) in ITEM_PARAMS.get(msg.command, {}).items():
        if not rng.ok(getattr(msg, name)):
            return Refusal(name, getattr(msg, name), code)
    return None


def param_id(msg) -> str | None:
    """A parameter name as sent (printable ASCII, at most 16 characters), else None."""
    name = msg.param_id
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    if not name or len(name) > 16 or not all(" " < ch < "\x7f" for ch in name):
        return None
    return name
