"""The mission protocol (upload, download, clear, set current; MISSION_CURRENT and
MISSION_ITEM_REACHED come from the vehicle's events), for its three mission types, each
stored apart, as PX4 does:

- missions: MAVLink items in global frames become the vehicle's MissionItems (paper's
  frame) and back. Flown: NAV_WAYPOINT (param1 hold time, param2 acceptance radius,
  param4 yaw), NAV_TAKEOFF, NAV_LOITER_TIME (param1), NAV_LAND, and DO_CHANGE_SPEED
  (param2) between them;
- the geofence (MAV_MISSION_TYPE_FENCE): NAV_FENCE_POLYGON_VERTEX_INCLUSION and
  _EXCLUSION (param1 the polygon's vertex count, the same on each of its consecutive
  vertices, at least 3), NAV_FENCE_CIRCLE_INCLUSION and _EXCLUSION (param1 the radius
  [m]), NAV_FENCE_RETURN_POINT (kept, not flown to); the vehicle's Fence;
- rally points (MAV_MISSION_TYPE_RALLY): NAV_RALLY_POINT, where a return may land.

An item of another type's command is refused MAV_MISSION_UNSUPPORTED, a polygon whose
vertex count is not kept MAV_MISSION_INVALID_PARAM1. A download sends the items as they
were uploaded, or, for what a scenario gave, items made from the vehicle's. Clearing
takes one type or MAV_MISSION_TYPE_ALL."""

from __future__ import annotations

import math
from types import SimpleNamespace

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.vehicle import Fence, FenceZone, ItemKind, MissionItem

from . import frames, wire

C = mavlink
RELATIVE = frozenset({C.MAV_FRAME_GLOBAL_RELATIVE_ALT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
MAX_ITEMS = wire.MAX_ITEMS
RAW = ("frame", "command", "current", "autocontinue", "param1", "param2", "param3",
       "param4", "x", "y", "z", "mission_type")
MISSION, FENCE, RALLY = (C.MAV_MISSION_TYPE_MISSION, C.MAV_MISSION_TYPE_FENCE,
                         C.MAV_MISSION_TYPE_RALLY)
TYPES = (MISSION, FENCE, RALLY)
NAMES = {MISSION: "Mission", FENCE: "Geofence", RALLY: "Rally points"}
#: fence commands -> inclusion (True) or exclusion
POLYGON = {C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION: True,
           C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION: False}
CIRCLE = {C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION: True,
          C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION: False}
#: the vehicle's command that takes an upload of each type, and its argument's name
TAKE = {MISSION: ("set_mission", "items"), FENCE: ("set_fence", "fence"),
        RALLY: ("set_rally", "points")}
CLEAR = {MISSION: "clear_mission", FENCE: "clear_fence", RALLY: "clear_rally"}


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
    x, y, z = _paper(b, msg.frame, msg.x, msg.y, msg.z)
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


def _paper(b, frame: int, x: int, y: int, z: float) -> tuple[float, float, float]:
    """(x, y, z) in the paper's frame of an item's x, y (degE7) and z (in its frame)."""
    alt = z + (b.home[2] if frame in RELATIVE else 0.0)
    return frames.paper_from_ned(*frames.ned_from_global(b.home, x / 1e7, y / 1e7, alt))


def _position(b, r) -> tuple[float, float, float]:
    """A stored item's (x, y, z) in the paper's frame (:func:`_paper` of its fields)."""
    return _paper(b, r["frame"], r["x"], r["y"], r["z"])


def on_count(b, link, msg) -> None:
    kind = msg.mission_type
    if kind not in TYPES:
        _ack(link, _src(msg), C.MAV_MISSION_UNSUPPORTED, kind)
        return
    if msg.count > MAX_ITEMS:
        _ack(link, _src(msg), C.MAV_MISSION_NO_SPACE, kind)
        return
    b.mission_upload = {"type": kind, "count": msg.count, "items": [], "raw": [],
                        "link": link, "src": _src(msg), "polygon": None}
    if msg.count == 0:
        _finish(b)
    else:
        link.send(C.MAVLink_mission_request_int_message(*_src(msg), 0, kind))


def _polygon_problem(up, r, last: bool) -> str | None:
    """Whether a fence item keeps the polygon being read: consecutive vertices of one
    command, each with the polygon's vertex count (param1), as many as it says."""
    poly = up["polygon"]  # [command, vertex count, vertices so far] or None
    if r["command"] in POLYGON:
        n = int(r["param1"])
        if poly is None:
            poly = up["polygon"] = [r["command"], n, 0]
        elif poly[0] != r["command"] or poly[1] != n:
            return (f"vertex {poly[2]} of a {poly[1]}-vertex polygon says "
                    f"{n} vertices" + ("" if poly[0] == r["command"] else
                                        " and the other zone kind"))
        poly[2] += 1
        if poly[2] == poly[1]:
            up["polygon"] = poly = None
    elif poly is not None:
        return f"a {poly[1]}-vertex polygon ends after {poly[2]} vertices"
    if last and poly is not None:
        return f"a {poly[1]}-vertex polygon ends after {poly[2]} vertices"
    return None


def _refuse_upload(b, up, code: int, text: str) -> None:
    _ack(up["link"], up["src"], code, up["type"])
    b.statustext(text, C.MAV_SEVERITY_WARNING)
    b.mission_upload = None


def on_item_int(b, link, msg) -> None:
    up = b.mission_upload
    if up is None or msg.seq != len(up["raw"]):
        return
    kind = up["type"]
    if msg.mission_type != kind:
        _refuse_upload(b, up, C.MAV_MISSION_ERROR, f"{NAMES[kind]} rejected: an item of "
                       f"mission type {msg.mission_type} in its upload")
        return
    r = {k: getattr(msg, k) for k in RAW}
    if kind == MISSION:
        it = item(b, msg)
        if not isinstance(it, MissionItem):
            code = it.code if isinstance(it, wire.Refusal) else C.MAV_MISSION_INVALID
            _refuse_upload(b, up, code, it.text("Mission item") if isinstance(
                it, wire.Refusal) else f"Mission rejected: {it}")
            return
        up["items"].append(it)
    else:
        refused = wire.item_refusal(msg, float_form=False)
        if refused is not None:
            _refuse_upload(b, up, refused.code, refused.text(f"{NAMES[kind]} item"))
            return
        why = _polygon_problem(up, r, last=len(up["raw"]) + 1 == up["count"])
        if why:
            _refuse_upload(b, up, C.MAV_MISSION_INVALID_PARAM1,
                           f"Geofence rejected: item {msg.seq}: {why}")
            return
    up["raw"].append(r)
    if len(up["raw"]) == up["count"]:
        _finish(b)
    else:
        link.send(C.MAVLink_mission_request_int_message(*up["src"], len(up["raw"]), kind))


def on_item(b, link, msg) -> None:
    """The older float form (degrees): taken as MISSION_ITEM_INT would be."""
    up = b.mission_upload
    if up is None or msg.seq != len(up["raw"]):
        return
    refused = wire.item_refusal(msg, float_form=True)
    if refused is not None:  # x, y are degrees here: checked before conversion
        _refuse_upload(b, up, refused.code, refused.text(f"{NAMES[up['type']]} item"))
        return
    fields = {k: getattr(msg, k) for k in ("seq", *RAW) if k not in ("x", "y")}
    if msg.command in wire.POSITIONAL:  # a global frame (item_refusal): degrees
        fields.update(x=frames.degE7(msg.x), y=frames.degE7(msg.y))
    else:  # not used: kept if it fits MISSION_ITEM_INT's int32, else 0
        fields.update({k: int(v) if math.isfinite(v) and abs(v) < 2**31 else 0
                       for k, v in (("x", msg.x), ("y", msg.y))})
    on_item_int(b, link, SimpleNamespace(**fields))


def fence_of(b, raw: list[dict]) -> Fence:
    """The vehicle's Fence of fence items (their polygons checked on upload)."""
    zones, ret, i = [], None, 0
    while i < len(raw):
        r = raw[i]
        if r["command"] in POLYGON:
            n = int(r["param1"])
            zones.append(FenceZone(POLYGON[r["command"]], tuple(
                _position(b, v)[:2] for v in raw[i:i + n])))
            i += n
            continue
        if r["command"] in CIRCLE:
            zones.append(FenceZone(CIRCLE[r["command"]], center=_position(b, r)[:2],
                                   radius=float(r["param1"])))
        else:  # the return point
            ret = _position(b, r)
        i += 1
    return Fence(tuple(zones), ret)


def _finish(b) -> None:
    up = b.mission_upload
    b.mission_upload = None
    kind = up["type"]
    taken = {MISSION: lambda: up["items"], FENCE: lambda: fence_of(b, up["raw"]),
             RALLY: lambda: [_position(b, r) for r in up["raw"]]}[kind]()

    def done(result) -> None:
        if result.accepted:
            b.mission_raw = {**(b.mission_raw or {}), kind: (plan(b, kind), up["raw"])}
        _ack(up["link"], up["src"], C.MAV_MISSION_ACCEPTED if result.accepted else
             C.MAV_MISSION_INVALID if kind == MISSION else C.MAV_MISSION_ERROR, kind)

    command, arg = TAKE[kind]
    b.to_vehicle(command, {arg: taken}, on_result=done)


def plan(b, kind: int):
    """The vehicle's mission, fence or rally points (None without a vehicle)."""
    v = b.vehicle
    if v is None:
        return None
    return getattr(v, {MISSION: "mission", FENCE: "fence", RALLY: "rally"}[kind])


def _global_xy(b, x: float, y: float, z: float) -> tuple[int, int]:
    """A point of the paper's frame [m] (from home) as an item's x and y: latitude and
    longitude in degE7."""
    lat, lon, _ = frames.global_from_ned(b.home, *frames.ned_from_paper(x, y, z))
    return frames.degE7(lat), frames.degE7(lon)


def _global_item(b, command: int, frame: int, position, param1: float = 0.0,
                 kind: int = FENCE) -> dict:
    x, y, z = position
    lat, lon = _global_xy(b, x, y, z)
    return dict(frame=frame, command=command, current=0, autocontinue=1, param1=param1,
                param2=0.0, param3=0.0, param4=0.0, x=lat, y=lon, z=z, mission_type=kind)


def _fence_items(b, fence: Fence) -> list[dict]:
    """A fence's items (polygons and circles in MAV_FRAME_GLOBAL, as QGC sends them)."""
    out = []
    by_kind = {v: k for k, v in POLYGON.items()}, {v: k for k, v in CIRCLE.items()}
    for z in fence.zones:
        if z.is_circle:
            out.append(_global_item(b, by_kind[1][z.inclusion], C.MAV_FRAME_GLOBAL,
                                    (*z.center, 0.0), z.radius))
        else:
            out += [_global_item(b, by_kind[0][z.inclusion], C.MAV_FRAME_GLOBAL, (*v, 0.0),
                                 float(len(z.vertices))) for v in z.vertices]
    if fence.return_point is not None:
        out.append(_global_item(b, C.MAV_CMD_NAV_FENCE_RETURN_POINT,
                                C.MAV_FRAME_GLOBAL_RELATIVE_ALT, fence.return_point))
    return out


def stored(b, kind: int = MISSION) -> list[dict]:
    """The mission (fence, rally points) as MISSION_ITEM_INT fields: as uploaded, or
    made from the vehicle's (a scenario's): waypoints in GLOBAL_RELATIVE_ALT_INT, fence
    zones in GLOBAL, rally points in GLOBAL_RELATIVE_ALT."""
    current = plan(b, kind)
    raw = (b.mission_raw or {}).get(kind)
    if raw is not None and raw[0] is current:
        return raw[1]
    # a download asks for every item in turn (a fence of 500 vertices, 500 times): the
    # items are made once per plan (a vehicle's plan is replaced, never changed, when it
    # changes) and home; a race of two threads makes them twice, with the same result
    made = b.mission_made.get(kind)
    if made is not None and made[0] is current and made[1] == b.home:
        return made[2]
    items = _items(b, kind, current)
    b.mission_made[kind] = (current, b.home, items)
    return items


def _items(b, kind: int, current) -> list[dict]:
    """:func:`stored`'s items made from the vehicle's plan."""
    if kind == FENCE:
        return _fence_items(b, current) if current is not None else []
    if kind == RALLY:
        return [_global_item(b, C.MAV_CMD_NAV_RALLY_POINT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                             p, kind=RALLY) for p in current or ()]
    mission = current if current is not None else []
    out = []
    for it in mission:
        if it.kind is ItemKind.SPEED:
            out.append(dict(frame=C.MAV_FRAME_MISSION, command=C.MAV_CMD_DO_CHANGE_SPEED,
                            current=0, autocontinue=1, param1=1.0,
                            param2=it.speed or -1.0, param3=-1.0, param4=0.0, x=0, y=0,
                            z=0.0, mission_type=0))
            continue
        lat, lon = _global_xy(b, it.x or 0.0, it.y or 0.0, it.z)
        cmd = {ItemKind.WAYPOINT: C.MAV_CMD_NAV_WAYPOINT, ItemKind.TAKEOFF:
               C.MAV_CMD_NAV_TAKEOFF, ItemKind.LAND: C.MAV_CMD_NAV_LAND}[it.kind]
        yaw = math.nan if it.yaw is None else math.degrees(-it.yaw)  # NED yaw, degrees
        out.append(dict(frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=cmd, current=0,
                        autocontinue=1, param1=it.loiter,
                        param2=it.acceptance_radius or 0.0, param3=0.0, param4=yaw,
                        x=0 if it.x is None else lat, y=0 if it.y is None else lon, z=it.z,
                        mission_type=0))
    return out


def on_request_list(b, link, msg) -> None:
    kind = msg.mission_type
    if kind not in TYPES:
        _ack(link, _src(msg), C.MAV_MISSION_UNSUPPORTED, kind)
        return
    link.send(C.MAVLink_mission_count_message(*_src(msg), len(stored(b, kind)), kind))


def on_request_int(b, link, msg) -> None:
    kind = msg.mission_type
    items = stored(b, kind) if kind in TYPES else []
    if not 0 <= msg.seq < len(items):
        _ack(link, _src(msg), C.MAV_MISSION_INVALID_SEQUENCE, kind)
        return
    r = items[msg.seq]
    current = b.vehicle.mission_current if b.vehicle is not None and kind == MISSION else -1
    link.send(C.MAVLink_mission_item_int_message(
        *_src(msg), msg.seq, r["frame"], r["command"], int(msg.seq == current),
        r["autocontinue"], r["param1"], r["param2"], r["param3"], r["param4"], r["x"],
        r["y"], r["z"], kind))


def on_clear_all(b, link, msg) -> None:
    """Clear one mission type, or all three (MAV_MISSION_TYPE_ALL): ACKed once the
    vehicle has applied it."""
    kind = msg.mission_type
    if kind not in (*TYPES, C.MAV_MISSION_TYPE_ALL):
        _ack(link, _src(msg), C.MAV_MISSION_UNSUPPORTED, kind)
        return
    kinds = TYPES if kind == C.MAV_MISSION_TYPE_ALL else (kind,)
    for k in kinds[:-1]:
        b.to_vehicle(CLEAR[k], {})
    b.to_vehicle(CLEAR[kinds[-1]], {}, on_result=lambda r: _ack(link, _src(msg),
                                                                 C.MAV_MISSION_ACCEPTED, kind))


def on_set_current(b, link, msg) -> None:
    b.to_vehicle("set_current", {"seq": msg.seq})  # the vehicle says MISSION_CURRENT
