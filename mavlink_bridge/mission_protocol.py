"""The mission protocol (upload, download, clear, set current; MISSION_CURRENT and
MISSION_ITEM_REACHED come from the vehicle's events): MAVLink items in global frames
become the vehicle's MissionItems (paper's frame) and back. Flown: NAV_WAYPOINT (param1
hold time, param2 acceptance radius, param4 yaw), NAV_TAKEOFF, NAV_LOITER_TIME (param1),
NAV_LAND, and DO_CHANGE_SPEED (param2) between them."""

from __future__ import annotations

import math
from types import SimpleNamespace

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.vehicle import ItemKind, MissionItem

from . import frames, wire

C = mavlink
RELATIVE = frozenset({C.MAV_FRAME_GLOBAL_RELATIVE_ALT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
MAX_ITEMS = 500
RAW = ("frame", "command", "current", "autocontinue", "param1", "param2", "param3",
       "param4", "x", "y", "z", "mission_type")


def _ack(link, src, code: int, mission_type: int = 0) -> None:
    link.send(C.MAVLink_mission_ack_message(*src, code, mission_type))


def _src(msg) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


def _finite(v, default=None):
    return v if isinstance(v, float | int) and math.isfinite(v) else default


def item(b, msg) -> MissionItem | wire.Refusal | str:
    """The vehicle's item for a MISSION_ITEM_INT (degE7), or why it is refused."""
    refused = wire.item_refusal(msg, float_form=False)
    if refused is not None:
        return refused
    cmd = msg.command
    if cmd == C.MAV_CMD_DO_CHANGE_SPEED:
        return MissionItem(kind=ItemKind.SPEED, speed=msg.param2 if msg.param2 > 0 else None)
    alt = msg.z + (b.home[2] if msg.frame in RELATIVE else 0.0)
    x, y, z = frames.paper_from_ned(*frames.ned_from_global(b.home, msg.x / 1e7,
                                                            msg.y / 1e7, alt))
    yaw = _finite(msg.param4)
    yaw = None if yaw is None else frames.yaw_to_psi(math.radians(math.remainder(yaw, 360.0)))
    kind, loiter, radius = ItemKind.WAYPOINT, 0.0, None
    if cmd == C.MAV_CMD_NAV_WAYPOINT:
        loiter = max(_finite(msg.param1, 0.0), 0.0)
        r = _finite(msg.param2, 0.0)
        radius = min(max(r, 0.01), 10.0) if r > 0 else None
    elif cmd == C.MAV_CMD_NAV_LOITER_TIME:
        loiter = msg.param1
    elif cmd == C.MAV_CMD_NAV_LAND:
        kind, z = ItemKind.LAND, 0.0
    elif cmd == C.MAV_CMD_NAV_TAKEOFF:
        kind = ItemKind.TAKEOFF
        if msg.x == 0 and msg.y == 0:
            x = y = None
    it = MissionItem(x, y, z, kind, min(loiter, 3600.0), radius, None, yaw)
    why = it.problem()
    return it if why is None else why


def on_count(b, link, msg) -> None:
    if msg.mission_type != C.MAV_MISSION_TYPE_MISSION:
        _ack(link, _src(msg), C.MAV_MISSION_UNSUPPORTED, msg.mission_type)
        return
    if msg.count > MAX_ITEMS:
        _ack(link, _src(msg), C.MAV_MISSION_NO_SPACE)
        return
    b.mission_upload = {"count": msg.count, "items": [], "raw": [], "link": link,
                        "src": _src(msg)}
    if msg.count == 0:
        _finish(b)
    else:
        link.send(C.MAVLink_mission_request_int_message(*_src(msg), 0, 0))


def on_item_int(b, link, msg) -> None:
    up = b.mission_upload
    if up is None or msg.seq != len(up["items"]):
        return
    it = item(b, msg)
    if not isinstance(it, MissionItem):
        code = it.code if isinstance(it, wire.Refusal) else C.MAV_MISSION_INVALID
        _ack(link, up["src"], code)
        b.statustext(it.text("Mission item") if isinstance(it, wire.Refusal) else
                     f"Mission rejected: {it}", C.MAV_SEVERITY_WARNING)
        b.mission_upload = None
        return
    up["items"].append(it)
    up["raw"].append({k: getattr(msg, k) for k in RAW})
    if len(up["items"]) == up["count"]:
        _finish(b)
    else:
        link.send(C.MAVLink_mission_request_int_message(*up["src"], len(up["items"]), 0))


def on_item(b, link, msg) -> None:
    """The older float form (degrees): taken as MISSION_ITEM_INT would be."""
    up = b.mission_upload
    if up is None or msg.seq != len(up["items"]):
        return
    refused = wire.item_refusal(msg, float_form=True)
    if refused is not None:  # x, y are degrees here: checked before conversion
        _ack(link, up["src"], refused.code)
        b.statustext(refused.text("Mission item"), C.MAV_SEVERITY_WARNING)
        b.mission_upload = None
        return
    fields = {k: getattr(msg, k) for k in ("seq", *RAW) if k not in ("x", "y")}
    if msg.command in wire.NAV_ITEMS:  # a global frame (item_refusal): degrees
        fields.update(x=frames.degE7(msg.x), y=frames.degE7(msg.y))
    else:  # not used: kept if it fits MISSION_ITEM_INT's int32, else 0
        fields.update({k: int(v) if math.isfinite(v) and abs(v) < 2**31 else 0
                       for k, v in (("x", msg.x), ("y", msg.y))})
    on_item_int(b, link, SimpleNamespace(**fields))


def _finish(b) -> None:
    up = b.mission_upload
    b.mission_upload = None

    def done(result) -> None:
        if result.accepted:
            b.mission_raw = (b.vehicle.mission, up["raw"])
        _ack(up["link"], up["src"], C.MAV_MISSION_ACCEPTED if result.accepted
             else C.MAV_MISSION_INVALID)

    b.to_vehicle("set_mission", {"items": up["items"]}, on_result=done)


def stored(b) -> list[dict]:
    """The mission as MISSION_ITEM_INT fields: as uploaded, or (a scenario's mission)
    its waypoints in GLOBAL_RELATIVE_ALT_INT."""
    mission = b.vehicle.mission if b.vehicle is not None else []
    if b.mission_raw is not None and b.mission_raw[0] is mission:
        return b.mission_raw[1]
    out = []
    for it in mission:
        if it.kind is ItemKind.SPEED:
            out.append(dict(frame=C.MAV_FRAME_MISSION, command=C.MAV_CMD_DO_CHANGE_SPEED,
                            current=0, autocontinue=1, param1=1.0,
                            param2=it.speed or -1.0, param3=-1.0, param4=0.0, x=0, y=0,
                            z=0.0, mission_type=0))
            continue
        n, e, d = frames.ned_from_paper(it.x or 0.0, it.y or 0.0, it.z)
        lat, lon, _ = frames.global_from_ned(b.home, n, e, d)
        cmd = {ItemKind.WAYPOINT: C.MAV_CMD_NAV_WAYPOINT, ItemKind.TAKEOFF:
               C.MAV_CMD_NAV_TAKEOFF, ItemKind.LAND: C.MAV_CMD_NAV_LAND}[it.kind]
        yaw = math.nan if it.yaw is None else math.degrees(-it.yaw)  # NED yaw, degrees
        out.append(dict(frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=cmd, current=0,
                        autocontinue=1, param1=it.loiter,
                        param2=it.acceptance_radius or 0.0, param3=0.0, param4=yaw,
                        x=0 if it.x is None else frames.degE7(lat),
                        y=0 if it.y is None else frames.degE7(lon), z=it.z, mission_type=0))
    return out


def on_request_list(b, link, msg) -> None:
    count = len(stored(b)) if msg.mission_type == C.MAV_MISSION_TYPE_MISSION else 0
    link.send(C.MAVLink_mission_count_message(*_src(msg), count, msg.mission_type))


def on_request_int(b, link, msg) -> None:
    items = stored(b)
    if not 0 <= msg.seq < len(items):
        _ack(link, _src(msg), C.MAV_MISSION_INVALID_SEQUENCE)
        return
    r = items[msg.seq]
    current = b.vehicle.mission_current if b.vehicle is not None else 0
    link.send(C.MAVLink_mission_item_int_message(
        *_src(msg), msg.seq, r["frame"], r["command"], int(msg.seq == current),
        r["autocontinue"], r["param1"], r["param2"], r["param3"], r["param4"], r["x"],
        r["y"], r["z"], 0))


def on_clear_all(b, link, msg) -> None:
    if msg.mission_type not in (C.MAV_MISSION_TYPE_MISSION, C.MAV_MISSION_TYPE_ALL):
        _ack(link, _src(msg), C.MAV_MISSION_ACCEPTED, msg.mission_type)  # no fence, rally
        return
    b.to_vehicle("clear_mission", {}, on_result=lambda r: _ack(link, _src(msg),
                                                                C.MAV_MISSION_ACCEPTED))


def on_set_current(b, link, msg) -> None:
    b.to_vehicle("set_current", {"seq": msg.seq})  # the vehicle says MISSION_CURRENT
