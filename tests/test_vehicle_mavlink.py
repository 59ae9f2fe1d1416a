"""The MAVLink transport of the vehicle, without a socket: PX4's mode encoding, mission
items both ways, commands turned into the vehicle's commands; and that nothing but the
vehicle writes the controller's reference and switches (a reading of the source)."""

from __future__ import annotations

import ast
import math
import os
import time
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from quadcosim.cosim.vehicle import FlightMode, ItemKind, MissionItem  # noqa: E402
from quadcosim.mavlink_bridge import command_protocol, frames, mission_protocol, modes  # noqa: E402
from quadcosim.mavlink_bridge.bridge import DEFAULT_HOME  # noqa: E402

from vehicle import GCS, served  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
C = mavlink


# ---- nothing else writes them ----------------------------------------------------------

PROTECTED_ATTRS = {"armed", "reference", "manual", "modes"}
PROTECTED_CALLS = {"set_mode"}


def writes(path: Path) -> list[str]:
    """Assignments to x.armed, x.reference, x.manual..., x.modes..., and calls of
    x.set_mode(...) in a file (what would drive the controller's switches or a
    reference from outside the connection graph)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, ast.AugAssign | ast.AnnAssign) else []
        for t in targets:
            while isinstance(t, ast.Attribute | ast.Subscript):
                if isinstance(t, ast.Attribute) and t.attr in PROTECTED_ATTRS and \
                        not (isinstance(t.value, ast.Name) and t.value.id == "self"):
                    found.append(f"{path.name}:{node.lineno}: {ast.unparse(node)[:60]}")
                    break
                t = t.value
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                node.func.attr in PROTECTED_CALLS:
            found.append(f"{path.name}:{node.lineno}: {ast.unparse(node)[:60]}")
    return found


def test_only_the_vehicle_writes_the_reference_and_the_controllers_switches():
    files = sorted((ROOT / "mavlink_bridge").glob("*.py")) + [
        ROOT / "cosim" / n for n in ("master.py", "run.py", "units.py", "verify.py")]
    assert {p.name for p in files} >= {"bridge.py", "command_protocol.py", "setpoints.py"}
    found = [w for p in files for w in writes(p)]
    assert found == []
    # the check sees such a write (the bridge did this before the vehicle existed)
    probe = ROOT / "build" / "probe_writes.py"
    probe.parent.mkdir(exist_ok=True)
    probe.write_text("def f(b):\n    b.controller.armed = True\n"
                     "    b.reference.reference = 1\n    b.controller.set_mode('yaw', 'auto')\n"
                     "    b.controller.manual.yaw = 0.1\n")
    assert len(writes(probe)) == 4
    probe.unlink()


def test_bridge_py_is_the_threads_the_inbox_and_a_dispatch_table():
    text = (ROOT / "mavlink_bridge" / "bridge.py").read_text()
    assert len(text.splitlines()) <= 300
    assert '"plant"' in text and "by_name[plant]" in text  # names are arguments
    for name in (".reference", "Hold(", "Waypoints(", ".armed =", "set_mode("):
        assert name not in text


# ---- modes -------------------------------------------------------------------------------

def test_px4_modes_round_trip_and_return_is_4_5():
    for mode in FlightMode:
        cm = modes.custom_mode(mode)
        assert modes.from_px4((cm >> 16) & 0xFF, (cm >> 24) & 0xFF) is mode
    assert modes.from_px4(4, 5) is FlightMode.RTL and modes.from_px4(4, 3) is FlightMode.HOLD
    assert modes.from_px4(6, 9) is FlightMode.OFFBOARD  # the sub mode counts under 4 only
    assert modes.from_px4(4, 9) is None
    hb = modes.heartbeat(FlightMode.MISSION, True, C.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == (4 << 16) | (4 << 24)
    assert hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & C.MAV_MODE_FLAG_AUTO_ENABLED
    assert not modes.heartbeat(FlightMode.HOLD, False, 12).base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED
    assert modes.set_mode_command([1, 4, 5]) == ("mode", {"mode": FlightMode.RTL})
    assert modes.set_mode_command([0, 4, 5])[0] == C.MAV_RESULT_UNSUPPORTED
    assert modes.set_mode_command([1, 9, 9]) == (C.MAV_RESULT_DENIED, "Unknown mode 9/9")


# ---- commands ----------------------------------------------------------------------------

BRIDGE = SimpleNamespace(home=(49.0, 2.0, 100.0), after_ack=[])


def command(cmd, *p, global_int=False):
    return command_protocol.COMMANDS[cmd](BRIDGE, list(p) + [math.nan] * (7 - len(p)),
                                          global_int)


def test_commands_become_the_vehicles_commands():
    assert command(C.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0) == ("arm", {"force": False})
    assert command(C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == ("disarm", {"force": True})
    # takeoff: altitude AMSL -> above home; NaN -> the vehicle's MIS_TAKEOFF_ALT
    assert command(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 100.8) == \
        ("takeoff", {"altitude": pytest.approx(0.8), "yaw": None})
    name, args = command(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 90.0, 0, 0, math.nan)
    assert args == {"altitude": None, "yaw": pytest.approx(-math.pi / 2)}  # east: psi -90
    assert command(C.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ("rtl", {})
    assert command(C.MAV_CMD_MISSION_START, 2) == ("mission", {"first": 2})
    lat, lon, _ = frames.global_from_ned(BRIDGE.home, 0.3, -0.4, 0.0)
    name, args = command(C.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, frames.degE7(lat),
                         frames.degE7(lon), 100.7, global_int=True)
    assert name == "goto"
    assert (args["x"], args["y"], args["z"]) == pytest.approx((0.3, 0.4, 0.7), abs=0.02)
    assert command(C.MAV_CMD_DO_CHANGE_SPEED, 1, 0.4) == ("speed", {"speed": 0.4})


# ---- mission items -----------------------------------------------------------------------

def item_int(cmd, n=0.0, e=0.0, up=0.0, p1=0.0, p2=0.0, p4=math.nan, frame=None):
    lat, lon, _ = frames.global_from_ned(DEFAULT_HOME, n, e, 0.0)
    return SimpleNamespace(frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if frame is None else frame,
                           command=cmd, current=0, autocontinue=1, param1=p1, param2=p2,
                           param3=0.0, param4=p4, x=frames.degE7(lat), y=frames.degE7(lon),
                           z=up, mission_type=C.MAV_MISSION_TYPE_MISSION, seq=0)


def test_mission_items_become_the_vehicles_items():
    b = SimpleNamespace(home=DEFAULT_HOME)
    it = mission_protocol.item(b, item_int(C.MAV_CMD_NAV_WAYPOINT, 0.6, -0.5, 0.8, p1=2.0,
                                           p2=0.3, p4=90.0))
    assert (it.x, it.y, it.z) == pytest.approx((0.6, 0.5, 0.8), abs=0.02)  # north x, east -y
    assert (it.kind, it.loiter, it.acceptance_radius) == (ItemKind.WAYPOINT, 2.0, 0.3)
    assert it.yaw == pytest.approx(-math.pi / 2)
    it = mission_protocol.item(b, item_int(C.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, 0.5))
    assert it.acceptance_radius is None and it.loiter == 0.0 and it.yaw is None
    takeoff = item_int(C.MAV_CMD_NAV_TAKEOFF, up=1.0)
    takeoff.x = takeoff.y = 0
    it = mission_protocol.item(b, takeoff)
    assert (it.kind, it.x, it.y, it.z) == (ItemKind.TAKEOFF, None, None, 1.0)
    it = mission_protocol.item(b, item_int(C.MAV_CMD_NAV_LOITER_TIME, 0.2, 0.0, 0.5, p1=5.0))
    assert it.loiter == 5.0
    it = mission_protocol.item(b, item_int(C.MAV_CMD_NAV_LAND, 0.2, 0.0, 3.0))
    assert (it.kind, it.z) == (ItemKind.LAND, 0.0)
    speed = item_int(C.MAV_CMD_DO_CHANGE_SPEED, p2=0.5, frame=C.MAV_FRAME_MISSION)
    assert mission_protocol.item(b, speed) == MissionItem(kind=ItemKind.SPEED, speed=0.5)
    speed.param2 = -1.0
    assert mission_protocol.item(b, speed).speed is None  # no change
    # refused: too far, a local frame, a command the vehicle does not fly
    assert "out of range" in mission_protocol.item(b, item_int(C.MAV_CMD_NAV_WAYPOINT,
                                                                 5000.0, 0.0, 1.0))
    assert mission_protocol.item(b, item_int(C.MAV_CMD_NAV_WAYPOINT, frame=1)).code == \
        C.MAV_MISSION_UNSUPPORTED_FRAME
    assert mission_protocol.item(b, item_int(C.MAV_CMD_DO_JUMP)).code == \
        C.MAV_MISSION_UNSUPPORTED


def test_a_scenarios_mission_downloads_as_waypoints():
    items = [MissionItem(0.6, 0.5, 0.8, loiter=2.0, acceptance_radius=0.15, yaw=0.5),
             MissionItem(kind=ItemKind.SPEED, speed=0.4), MissionItem(1.0, 0.0, 1.0)]
    b = SimpleNamespace(home=DEFAULT_HOME, vehicle=SimpleNamespace(mission=items),
                        mission_raw=None, mission_made={})
    stored = mission_protocol.stored(b)
    assert [r["command"] for r in stored] == [C.MAV_CMD_NAV_WAYPOINT,
                                               C.MAV_CMD_DO_CHANGE_SPEED, C.MAV_CMD_NAV_WAYPOINT]
    back = [mission_protocol.item(b, SimpleNamespace(seq=i, **r)) for i, r in enumerate(stored)]
    assert back[1] == items[1]
    for got, sent in ((back[0], items[0]), (back[2], items[2])):
        assert (got.x, got.y, got.z) == pytest.approx((sent.x, sent.y, sent.z), abs=0.02)
        assert (got.loiter, got.acceptance_radius) == (sent.loiter, sent.acceptance_radius)
    assert back[0].yaw == pytest.approx(0.5) and back[2].yaw is None


def test_a_download_makes_a_scenarios_items_once_per_plan_and_home(monkeypatch):
    """A ground station downloads a fence item by item: the 500 vertices of a scenario's
    fence are made into items once, not once per item asked for; a new fence, or another
    home, makes them again, and what is sent is what the plan gives."""
    from quadcosim.cosim.vehicle import Fence, FenceZone

    def polygon(n, r):
        return Fence(zones=(FenceZone(True, tuple(
            (r * math.cos(2 * math.pi * i / n), r * math.sin(2 * math.pi * i / n))
            for i in range(n))),))

    made = []
    items = mission_protocol._items
    monkeypatch.setattr(mission_protocol, "_items",
                        lambda b, kind, current: made.append(kind) or items(b, kind, current))
    vehicle = SimpleNamespace(mission=[], fence=polygon(500, 20.0), rally=[],
                              mission_current=-1)
    b = SimpleNamespace(home=DEFAULT_HOME, vehicle=vehicle, mission_raw=None,
                        mission_made={})
    FENCE = mavlink.MAV_MISSION_TYPE_FENCE

    def download():
        sent = []
        link = SimpleNamespace(send=sent.append)
        msg = SimpleNamespace(mission_type=FENCE, get_srcSystem=lambda: 255,
                              get_srcComponent=lambda: 190)
        mission_protocol.on_request_list(b, link, msg)
        for seq in range(sent[0].count):
            mission_protocol.on_request_int(b, link, SimpleNamespace(**vars(msg), seq=seq))
        return [(m.seq, m.command, m.x, m.y, m.param1) for m in sent[1:]]

    def expected():
        return [(i, r["command"], r["x"], r["y"], r["param1"])
                for i, r in enumerate(items(b, FENCE, vehicle.fence))]

    assert download() == expected() and len(expected()) == 500
    assert made == [FENCE]  # once for the list and the 500 items
    vehicle.fence = polygon(4, 5.0)  # a new plan
    assert download() == expected() and len(made) == 2
    b.home = (DEFAULT_HOME[0] + 0.01, *DEFAULT_HOME[1:])  # another home: other latitudes
    assert download() == expected() and len(made) == 3


# ---- a served mission ----------------------------------------------------------------------

def test_a_served_mission_flies_as_it_runs_and_a_ground_station_sees_it(tmp_path):
    """scenarios/mission.toml served (8 times real time): its script runs live; a ground
    station downloads the scenario's mission and sees every item reached, the return and
    the landing."""
    with served(tmp_path, scenario="mission", realtime=8.0, max_seconds=30) as v:
        g = GCS(v.port)
        g.mav.mission_request_list_send(1, 1, C.MAV_MISSION_TYPE_MISSION)
        count = g.wait("MISSION_COUNT", 3)
        assert count is not None and count.count == 3
        got = []
        for i in range(3):
            g.mav.mission_request_int_send(1, 1, i, C.MAV_MISSION_TYPE_MISSION)
            got.append(g.wait("MISSION_ITEM_INT", 3, cond=lambda m, i=i: m.seq == i))
        for m, (x, y, z) in zip(got, [(1.0, 0.5, 0.8), (1.0, -0.5, 1.0), (0.0, -0.5, 0.8)],
                                strict=True):
            n, e, d = frames.ned_from_global(v.bridge.home, m.x / 1e7, m.y / 1e7,
                                             v.bridge.home[2] + m.z)
            assert (m.command, m.frame) == (C.MAV_CMD_NAV_WAYPOINT,
                                            C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            assert frames.paper_from_ned(n, e, d) == pytest.approx((x, y, z), abs=0.02)
        reached, texts = [], []
        end = time.monotonic() + 20
        while time.monotonic() < end and "Landing detected, disarmed" not in texts:
            m = g.wait(["MISSION_ITEM_REACHED", "STATUSTEXT"], 1)
            if m is not None and m.get_type() == "MISSION_ITEM_REACHED":
                reached.append(m.seq)
            elif m is not None:
                texts.append(m.text)
        assert reached == [0, 1, 2]
        assert texts[-3:] == ["Mission finished, holding", "Returning to launch",
                              "Landing detected, disarmed"], texts
        assert not v.bridge.vehicle.armed
        g.pending.clear()
        hb = g.wait("HEARTBEAT", 3)  # sent after the landing: disarmed
        assert hb is not None and not hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED
        g.close()


def test_orbit_and_set_home_become_the_vehicles_commands():
    lat, lon, _ = frames.global_from_ned(BRIDGE.home, 0.5, -0.2, 0.0)
    name, args = command(C.MAV_CMD_DO_ORBIT, 0.8, 0.3, 0, 0, lat, lon, 101.0)
    assert name == "orbit" and (args["radius"], args["speed"], args["clockwise"]) == \
        (0.8, 0.3, True)
    assert (args["x"], args["y"], args["z"]) == pytest.approx((0.5, 0.2, 1.0), abs=1e-6)
    # a negative radius turns counter-clockwise; NaN keeps the vehicle's own values
    name, args = command(C.MAV_CMD_DO_ORBIT, -0.8, math.nan, 0, 0, math.nan, math.nan,
                         math.nan)
    assert args == {"x": None, "y": None, "z": None, "radius": 0.8, "speed": None,
                    "clockwise": False}
    name, args = command(C.MAV_CMD_DO_ORBIT, 1.0, 0.2, 0, 0, 2**31 - 1, 2**31 - 1,
                         math.nan, global_int=True)  # COMMAND_INT: INT32_MAX is not set
    assert (args["x"], args["y"]) == (None, None)
    assert command(C.MAV_CMD_DO_SET_HOME, 1) == ("set_home", {})
    name, args = command(C.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, lat, lon, 100.0)
    assert (args["x"], args["y"]) == pytest.approx((0.5, 0.2), abs=1e-6)
    # out of range is refused before (wire.refusal): a radius of 500 m, a latitude of 95
    from quadcosim.mavlink_bridge import wire

    assert wire.refusal(mavlink.MAVLink_command_long_message(
        1, 1, C.MAV_CMD_DO_ORBIT, 0, 500.0, 0, 0, 0, 0, 0, 0)).field == "param1"
    assert wire.refusal(mavlink.MAVLink_command_long_message(
        1, 1, C.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 95.0, 0, 0)).field == "param5"


def test_orbit_set_home_and_return_over_mavlink_in_process():
    """A stepped vehicle (no socket): armed and up, DO_ORBIT is ACKed once applied, the
    heartbeat says PX4's orbit (3/1); DO_SET_HOME moves home; return (4/5) lands there."""
    from vehicle import SteppedVehicle

    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def cmd(command, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return bytes(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p).pack(gcs))

    def cmd_int(command, lat, lon, alt, *p):  # a position: degE7, as QGC sends it
        p = list(p) + [0.0] * (4 - len(p))
        return bytes(mavlink.MAVLink_command_int_message(
            1, 1, C.MAV_FRAME_GLOBAL, command, 0, 0, *p, frames.degE7(lat), frames.degE7(lon),
            alt).pack(gcs))

    def acks(sent, command):
        return [m.result for m in sent if m.get_type() == "COMMAND_ACK"
                and m.command == command]

    v = SteppedVehicle()
    try:
        assert acks(v.step(cmd(400, 1)), 400) == [C.MAV_RESULT_ACCEPTED]
        assert acks(v.step(cmd(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)), 22) == \
            [C.MAV_RESULT_ACCEPTED]
        v.run_for(4.0)
        home = v.bridge.home
        lat, lon, _ = frames.global_from_ned(home, 0.6, 0.0, 0.0)
        sent = v.step(cmd_int(C.MAV_CMD_DO_ORBIT, lat, lon, math.nan, 0.3, 0.2))
        assert acks(sent, C.MAV_CMD_DO_ORBIT) == [C.MAV_RESULT_ACCEPTED]
        assert v.bridge.mode == "orbit"
        v.run_for(1.2)
        assert v.bridge.telemetry.heartbeat().custom_mode == (3 << 16) | (1 << 24)
        cx, cy, cz, r, w, _ = v.bridge.vehicle._orbit
        assert (cx, cy, r, w) == pytest.approx((0.6, 0.0, 0.3, -0.2 / 0.3), abs=0.02)
        # ORBIT_EXECUTION_STATUS (QGroundControl draws the circle from it): the centre
        # and radius commanded, positive for clockwise (DO_ORBIT's positive velocity)
        status, = v.bridge.telemetry.messages("ORBIT_EXECUTION_STATUS")
        assert status.frame == C.MAV_FRAME_GLOBAL and status.radius == pytest.approx(0.3)
        assert (status.x, status.y) == (frames.degE7(lat), frames.degE7(lon))
        assert status.z == pytest.approx(home[2] + cz, abs=1e-6)
        lat, lon, _ = frames.global_from_ned(home, -0.3, 0.4, 0.0)
        sent = v.step(cmd_int(C.MAV_CMD_DO_SET_HOME, lat, lon, home[2]))
        assert acks(sent, C.MAV_CMD_DO_SET_HOME) == [C.MAV_RESULT_ACCEPTED]
        assert v.bridge.vehicle.home[:2] == pytest.approx((-0.3, -0.4), abs=0.02)
        assert acks(v.step(cmd(176, 1, 4, 5)), 176) == [C.MAV_RESULT_ACCEPTED]
        v.run_for(25.0)
        s = v.bridge.snapshot
        assert not v.bridge.armed and s.z == 0.0
        assert math.dist((s.x, s.y), (-0.3, -0.4)) < 0.05
        assert v.bridge.telemetry.messages("ORBIT_EXECUTION_STATUS") == []  # not orbiting
    finally:
        v.close()


def test_reposition_nan_keeps_the_current_value():
    """DO_REPOSITION's NaN (COMMAND_INT: INT32_MAX in x, y) keeps the current yaw,
    latitude, longitude or altitude, each on its own."""
    keep = math.nan
    assert command(C.MAV_CMD_DO_REPOSITION, -1, 1, 0, keep, keep, keep, keep) == \
        ("goto", {"x": None, "y": None, "z": None, "psi": None})
    u = command_protocol.UNSET_INT
    assert command(C.MAV_CMD_DO_REPOSITION, -1, 1, 0, keep, u, u, 100.9, global_int=True) == \
        ("goto", {"x": None, "y": None, "z": pytest.approx(0.9), "psi": None})
    name, args = command(C.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.pi / 2, u, u, keep,
                         global_int=True)
    assert args == {"x": None, "y": None, "z": None, "psi": pytest.approx(-math.pi / 2)}
    lat, _, _ = frames.global_from_ned(BRIDGE.home, 0.5, 0.0, 0.0)
    name, args = command(C.MAV_CMD_DO_REPOSITION, -1, 1, 0, keep, lat, keep, keep)
    assert (args["x"], args["y"], args["z"]) == (pytest.approx(0.5, abs=0.01), None, None)


def test_qgc_pause_change_altitude_and_change_heading_in_process():
    """QGroundControl's Pause, Change Altitude and Change Heading as it sends them (PX4
    plugin: COMMAND_INT, frame GLOBAL, param 1 -1, param 2 CHANGE_MODE, x and y INT32_MAX,
    z NaN or the new altitude AMSL, param 4 NaN or the yaw; older versions: COMMAND_LONG
    with NaN latitude and longitude): a pause mid-leg stops near where the vehicle was,
    a new altitude or heading leaves the rest as it was."""
    from vehicle import SteppedVehicle

    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    u, nan = command_protocol.UNSET_INT, math.nan

    def qgc(yaw, alt):
        return bytes(mavlink.MAVLink_command_int_message(
            1, 1, C.MAV_FRAME_GLOBAL, C.MAV_CMD_DO_REPOSITION, 0, 0, -1.0,
            C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, yaw, u, u, alt).pack(gcs))

    def cmd(command, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return bytes(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p).pack(gcs))

    def acks(sent):
        return [m.result for m in sent if m.get_type() == "COMMAND_ACK"
                and m.command == C.MAV_CMD_DO_REPOSITION]

    v = SteppedVehicle()
    try:
        veh = v.bridge.vehicle
        v.step(cmd(400, 1))
        v.step(cmd(22, 0, 0, 0, nan, nan, nan, nan))
        v.run_for(5.0)
        home = v.bridge.home
        x0, y0, z0 = veh.position
        lat, lon, _ = frames.global_from_ned(home, x0 + 1.5, -y0, 0.0)  # 1.5 m north
        assert acks(v.step(cmd(192, -1, 1, 0, nan, lat, lon, home[2] + z0))) == \
            [C.MAV_RESULT_ACCEPTED]
        v.run_for(3.0)
        xp, yp, zp = veh.position
        assert xp - x0 > 0.1, "under way"
        assert acks(v.step(qgc(nan, nan))) == [C.MAV_RESULT_ACCEPTED]  # Pause
        assert math.dist(veh.reference[:3], (xp, yp, zp)) < 0.05, "held where it was"
        assert veh.reference[4:7] == (0.0, 0.0, 0.0)
        v.run_for(10.0)  # the vehicle overshoots and comes back (its own dynamics)
        x, y, z = veh.position
        assert math.dist((x, y, z), (xp, yp, zp)) < 0.05, "paused short of the leg's end"
        xh, yh, zh = x, y, z
        assert acks(v.step(qgc(nan, home[2] + zh + 0.4))) == [C.MAV_RESULT_ACCEPTED]
        v.run_for(6.0)
        x, y, z = veh.position
        assert z == pytest.approx(zh + 0.4, abs=0.05)
        assert math.dist((x, y), (xh, yh)) < 0.05
        psi0 = veh.psi
        assert acks(v.step(qgc(math.pi / 2, nan))) == [C.MAV_RESULT_ACCEPTED]  # east
        v.run_for(6.0)
        x, y, z = veh.position
        assert veh.psi == pytest.approx(-math.pi / 2, abs=0.05) and abs(psi0 + math.pi / 2) > 1
        assert math.dist((x, y, z), (xh, yh, zh + 0.4)) < 0.05
        # COMMAND_LONG, NaN latitude and longitude: the altitude only
        assert acks(v.step(cmd(192, -1, 1, 0, nan, nan, nan, home[2] + zh))) == \
            [C.MAV_RESULT_ACCEPTED]
        v.run_for(6.0)
        x, y, z = veh.position
        assert z == pytest.approx(zh, abs=0.05) and math.dist((x, y), (xh, yh)) < 0.05
        assert veh.psi == pytest.approx(-math.pi / 2, abs=0.05)
    finally:
        v.close()


def test_protocol_version_and_standard_modes_on_request_in_process():
    """REQUEST_MESSAGE as QGroundControl sends it on connecting: PROTOCOL_VERSION (its
    frame checked against the MAVLink C headers: id 300, CRC extra 217, MAVLink 2.0 at
    most), then AVAILABLE_MODES one index at a time until mode_index reaches
    number_modes, then CURRENT_MODE; decoded by pymavlink's ``all`` dialect. The standard
    modes and custom modes expected are PX4's (px4_custom_mode.h, mode_util)."""
    import struct

    from pymavlink import mavutil
    from pymavlink.dialects.v20 import all as full

    from vehicle import SteppedVehicle

    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    wire_out = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    decoder = full.MAVLink(None)

    def request(msg_id, *p):
        p = list(p) + [0.0] * (6 - len(p))
        return bytes(mavlink.MAVLink_command_long_message(
            1, 1, C.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, *p).pack(gcs))

    def answer(sent, msg_id):
        acks = [m.result for m in sent if m.get_type() == "COMMAND_ACK"
                and m.command == C.MAV_CMD_REQUEST_MESSAGE]
        frames_ = [bytes(m.pack(wire_out)) for m in sent if m.get_msgId() == msg_id]
        return acks, frames_

    # (name: main, sub, standard mode) for PX4 on a multicopter
    px4 = {"Manual": (1, 0, 0), "Stabilized": (7, 0, 0), "Altitude": (2, 0, 4),
           "Position": (3, 0, 1), "Offboard": (6, 0, 0), "Takeoff": (4, 2, 8),
           "Hold": (4, 3, 0), "Mission": (4, 4, 6), "Return": (4, 5, 5), "Land": (4, 6, 7),
           "Orbit": (3, 1, 2)}
    v = SteppedVehicle()
    try:
        acks, (frame,) = answer(v.step(request(300)), 300)
        assert acks == [C.MAV_RESULT_ACCEPTED]
        assert frame[0] == 0xFD and int.from_bytes(frame[7:10], "little") == 300
        n = frame[1]
        crc = mavutil.x25crc(frame[1:10 + n])
        crc.accumulate(bytes([217]))
        assert int.from_bytes(frame[10 + n:12 + n], "little") == crc.crc
        payload = frame[10:10 + n] + bytes(22 - n)
        assert struct.unpack_from("<HHH", payload) == (200, 100, 200)
        sent = v.step(bytes(mavlink.MAVLink_command_long_message(  # the older request
            1, 1, C.MAV_CMD_REQUEST_PROTOCOL_VERSION, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs)))
        assert [m.get_msgId() for m in sent if m.get_msgId() in (77, 300)] == [77, 300]

        seen, index = {}, 1
        for _ in range(40):  # bounded: QGroundControl's loop
            acks, (frame,) = answer(v.step(request(435, index)), 435)
            assert acks == [C.MAV_RESULT_ACCEPTED]
            m = decoder.parse_char(frame)
            assert m.get_type() == "AVAILABLE_MODES" and m.mode_index == index
            name = m.mode_name.rstrip("\0")
            seen[name] = ((m.custom_mode >> 16) & 0xFF, m.custom_mode >> 24, m.standard_mode)
            assert not m.properties & full.MAV_MODE_PROPERTY_NOT_USER_SELECTABLE
            if m.mode_index >= m.number_modes:
                break
            index += 1
        assert seen == px4
        acks, all_frames = answer(v.step(request(435, 0)), 435)  # 0: all of them
        assert acks == [C.MAV_RESULT_ACCEPTED] and len(all_frames) == len(px4)
        for bad in (12, 2.5, math.nan):
            acks, none = answer(v.step(request(435, bad)), 435)
            assert acks == [C.MAV_RESULT_DENIED] and none == []

        # the 0.5 Hz stream off (the sender's wall clock would add one now and then): each
        # CURRENT_MODE below is the one requested
        v.bridge.intervals["CURRENT_MODE"] = 0.0
        acks, (frame,) = answer(v.step(request(436)), 436)
        m = decoder.parse_char(frame)
        assert (m.custom_mode, m.standard_mode) == ((4 << 16) | (3 << 24), 0)  # hold
        v.step(bytes(mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)
                     .pack(gcs)))  # position (its CURRENT_MODE goes out with this step)
        acks, (frame,) = answer(v.step(request(436)), 436)
        m = decoder.parse_char(frame)
        assert (m.custom_mode, m.standard_mode) == (3 << 16, 1)
    finally:
        v.close()


def test_the_setup_parameters_describe_the_simulation_in_process():
    """The PX4 parameters QGroundControl's setup pages and toolbar read: the battery pack
    they describe is the one the telemetry reports (full: N_CELLS x V_CHARGED, empty:
    N_CELLS x V_EMPTY, in BATTERY_STATUS's cells); the descriptive fixed values (no RC
    channel, no mode-switch slot, the pack, landing at once on return) refuse another
    value with PARAM_VALUE keeping theirs; the battery thresholds take PX4's range."""
    import struct

    from vehicle import SteppedVehicle

    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def read(name):
        return bytes(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1)
                     .pack(gcs))

    def put(name, value, ptype):
        raw = struct.unpack("<f", struct.pack("<i", value))[0] if ptype == 6 else value
        return bytes(mavlink.MAVLink_param_set_message(1, 1, name.encode(), raw, ptype)
                     .pack(gcs))

    def value(sent, name):
        (m,) = [m for m in sent if m.get_type() == "PARAM_VALUE" and m.param_id == name]
        if m.param_type == 6:
            return struct.unpack("<i", struct.pack("<f", m.param_value))[0]
        return m.param_value

    v = SteppedVehicle()
    try:
        got = {n: value(v.step(read(n)), n) for n in
               ("BAT1_N_CELLS", "BAT1_V_CHARGED", "BAT1_V_EMPTY", "RC_MAP_ROLL",
                "RC_MAP_THROTTLE", "RC_MAP_FLTMODE", "COM_FLTMODE1", "COM_FLTMODE6",
                "BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR", "RTL_LAND_DELAY")}
        assert got["RC_MAP_ROLL"] == got["RC_MAP_THROTTLE"] == got["RC_MAP_FLTMODE"] == 0
        assert got["COM_FLTMODE1"] == got["COM_FLTMODE6"] == -1
        assert got["BAT_LOW_THR"] > got["BAT_CRIT_THR"] > got["BAT_EMERGEN_THR"] > 0
        (bat,) = v.bridge.telemetry.messages("BATTERY_STATUS")  # as streamed
        cells = [c for c in bat.voltages if c != 65535]
        assert len(cells) == got["BAT1_N_CELLS"]
        assert bat.battery_remaining == 100
        assert sum(cells) / 1000 == pytest.approx(got["BAT1_N_CELLS"] * got["BAT1_V_CHARGED"],
                                                  abs=0.01)
        tm = v.bridge.telemetry
        empty = tm.snapshot.__class__(t=600.0, armed=True)  # ten minutes of flight
        tm.snapshot, kept = empty, tm.snapshot
        volt, remaining = tm.battery()
        tm.snapshot = kept
        assert remaining == 0
        assert volt == pytest.approx(got["BAT1_N_CELLS"] * got["BAT1_V_EMPTY"], abs=0.01)
        for name, new, ptype in (("RC_MAP_ROLL", 1, 6), ("COM_FLTMODE1", 2, 6),
                                 ("BAT1_N_CELLS", 4, 6), ("RTL_LAND_DELAY", 5.0, 9)):
            sent = v.step(put(name, new, ptype))
            sent += v.step()
            assert value(sent, name) == got[name], name
        sent = v.step(put("BAT_LOW_THR", 0.2, 9))
        sent += v.step()
        assert value(sent, "BAT_LOW_THR") == pytest.approx(0.2)
        sent = v.step(put("BAT_LOW_THR", 0.6, 9))
        sent += v.step()
        assert value(sent, "BAT_LOW_THR") == pytest.approx(0.2)
    finally:
        v.close()


# ---- geofence and rally points -------------------------------------------------------------

GCS_MAV = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
FENCE, RALLY = C.MAV_MISSION_TYPE_FENCE, C.MAV_MISSION_TYPE_RALLY


def pack(msg) -> bytes:
    return bytes(msg.pack(GCS_MAV))


def plan_item(cmd, x=0.0, y=0.0, z=0.0, p1=0.0, frame=C.MAV_FRAME_GLOBAL, kind=FENCE):
    """A MISSION_ITEM_INT's fields at (x, y) of the paper's frame (north x, west y) [m]."""
    lat, lon, _ = frames.global_from_ned(DEFAULT_HOME, x, -y, 0.0)
    return dict(frame=frame, command=cmd, param1=p1, x=frames.degE7(lat), y=frames.degE7(lon),
                z=z, mission_type=kind)


def upload(v, kind, items):
    """Upload items as a ground station does (MISSION_COUNT, then each MISSION_ITEM_INT
    the vehicle requests); the MISSION_ACK and the texts sent meanwhile."""
    sent, texts = v.step(pack(C.MAVLink_mission_count_message(1, 1, len(items), kind))), []
    for _ in range(len(items) + 5):  # bounded
        texts += [m.text for m in sent if m.get_type() == "STATUSTEXT"]
        acks = [m for m in sent if m.get_type() == "MISSION_ACK"]
        if acks:
            return acks[0], texts
        out = []
        for r in (m for m in sent if m.get_type() == "MISSION_REQUEST_INT"):
            assert r.mission_type == kind
            it = items[r.seq]
            out.append(pack(C.MAVLink_mission_item_int_message(
                1, 1, r.seq, it["frame"], it["command"], 0, 1, it["param1"], 0.0, 0.0, 0.0,
                it["x"], it["y"], it["z"], it["mission_type"])))
        sent = v.step(*out)
    raise AssertionError("no MISSION_ACK")


def download(v, kind) -> list:
    sent = v.step(pack(C.MAVLink_mission_request_list_message(1, 1, kind)))
    (count,) = [m for m in sent if m.get_type() == "MISSION_COUNT"]
    assert count.mission_type == kind
    out = []
    for i in range(count.count):
        sent = v.step(pack(C.MAVLink_mission_request_int_message(1, 1, i, kind)))
        (m,) = [m for m in sent if m.get_type() == "MISSION_ITEM_INT"]
        assert (m.seq, m.mission_type) == (i, kind)
        out.append(m)
    return out


def clear(v, kind):
    sent = v.step(pack(C.MAVLink_mission_clear_all_message(1, 1, kind)))
    sent += v.step()
    (ack,) = [m for m in sent if m.get_type() == "MISSION_ACK"]
    return ack


SQUARE = [(-1.0, -1.0), (2.0, -1.0), (2.0, 1.0), (-1.0, 1.0)]
FENCE_ITEMS = [plan_item(C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, x, y, p1=4)
               for x, y in SQUARE] + [
    plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 1.0, 0.5, p1=0.3),
    plan_item(C.MAV_CMD_NAV_FENCE_RETURN_POINT, 0.0, 0.0, 2.0,
              frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT)]
RALLY_ITEMS = [plan_item(C.MAV_CMD_NAV_RALLY_POINT, 1.5, -0.5, 1.0, kind=RALLY,
                         frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT),
               plan_item(C.MAV_CMD_NAV_RALLY_POINT, -2.0, 0.0, 0.0, kind=RALLY,
                         frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)]


def same_items(got, sent) -> None:
    """Downloaded items equal the uploaded ones, field by field (floats as float32)."""
    assert len(got) == len(sent)
    for m, it in zip(got, sent, strict=True):
        assert (m.frame, m.command, m.x, m.y, m.mission_type) == \
            (it["frame"], it["command"], it["x"], it["y"], it["mission_type"])
        assert (m.param1, m.z) == pytest.approx((it["param1"], it["z"]), rel=1e-6, abs=1e-6)


def test_fence_and_rally_upload_download_and_clear_in_process():
    """Each mission type is stored apart (as PX4 does): a fence (a 4-vertex inclusion
    polygon, an exclusion circle, a return point) and rally points upload with their
    mission type on every request and ACK, become the vehicle's zones and points in
    metres, download as sent, and clear per type and all together."""
    from vehicle import SteppedVehicle

    waypoint = [dict(plan_item(C.MAV_CMD_NAV_WAYPOINT, 0.5, 0.0, 1.0, kind=0),
                     frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)]
    v = SteppedVehicle()
    try:
        assert download(v, FENCE) == [] and download(v, RALLY) == []
        assert upload(v, 0, waypoint)[0].type == C.MAV_MISSION_ACCEPTED
        ack, _ = upload(v, FENCE, FENCE_ITEMS)
        assert (ack.type, ack.mission_type) == (C.MAV_MISSION_ACCEPTED, FENCE)
        ack, _ = upload(v, RALLY, RALLY_ITEMS)
        assert (ack.type, ack.mission_type) == (C.MAV_MISSION_ACCEPTED, RALLY)
        fence = v.bridge.vehicle.fence
        (poly, circle) = fence.zones
        assert poly.inclusion and not poly.is_circle
        assert [c for p in poly.vertices for c in p] == \
            pytest.approx([c for p in SQUARE for c in p], abs=0.02)
        assert not circle.inclusion and circle.radius == pytest.approx(0.3)
        assert circle.center == pytest.approx((1.0, 0.5), abs=0.02)
        assert fence.return_point == pytest.approx((0.0, 0.0, 2.0), abs=0.02)
        assert [c for p in v.bridge.vehicle.rally for c in p] == \
            pytest.approx([1.5, -0.5, 1.0, -2.0, 0.0, 0.0], abs=0.02)
        same_items(download(v, FENCE), FENCE_ITEMS)
        same_items(download(v, RALLY), RALLY_ITEMS)
        same_items(download(v, 0), waypoint)  # the mission is untouched
        ack = clear(v, FENCE)
        assert (ack.type, ack.mission_type) == (C.MAV_MISSION_ACCEPTED, FENCE)
        assert download(v, FENCE) == [] and v.bridge.vehicle.fence.zones == ()
        same_items(download(v, RALLY), RALLY_ITEMS)
        same_items(download(v, 0), waypoint)
        ack = clear(v, C.MAV_MISSION_TYPE_ALL)
        assert (ack.type, ack.mission_type) == (C.MAV_MISSION_ACCEPTED, C.MAV_MISSION_TYPE_ALL)
        assert download(v, RALLY) == [] and download(v, 0) == []
        assert v.bridge.vehicle.rally == [] and v.bridge.vehicle.mission == []
    finally:
        v.close()


V_IN, V_EX = C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, \
    C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
BAD_PLANS = [  # (mission type, items, MAV_MISSION_RESULT)
    (FENCE, [plan_item(C.MAV_CMD_NAV_WAYPOINT)], C.MAV_MISSION_UNSUPPORTED),
    (FENCE, [plan_item(C.MAV_CMD_NAV_RALLY_POINT)], C.MAV_MISSION_UNSUPPORTED),
    (RALLY, [plan_item(V_IN, p1=3, kind=RALLY)] * 3, C.MAV_MISSION_UNSUPPORTED),
    (0, [plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, p1=1.0, kind=0)],
     C.MAV_MISSION_UNSUPPORTED),
    (FENCE, [plan_item(V_IN, x, 0.0, p1=2) for x in (0.0, 1.0)], C.MAV_MISSION_INVALID_PARAM1),
    (FENCE, [plan_item(V_IN, x, y, p1=4) for x, y in SQUARE[:3]] +
     [plan_item(V_IN, -1.0, 1.0, p1=3)], C.MAV_MISSION_INVALID_PARAM1),  # 4, 4, 4, then 3
    (FENCE, [plan_item(V_IN, x, y, p1=4) for x, y in SQUARE[:3]],
     C.MAV_MISSION_INVALID_PARAM1),  # a 4-vertex polygon ends after 3
    (FENCE, [plan_item(V_IN, x, y, p1=4) for x, y in SQUARE[:3]] +
     [plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, p1=1.0)], C.MAV_MISSION_INVALID_PARAM1),
    (FENCE, [plan_item(V_IN, x, y, p1=4) for x, y in SQUARE[:2]] +
     [plan_item(V_EX, x, y, p1=4) for x, y in SQUARE[2:]], C.MAV_MISSION_INVALID_PARAM1),
    (FENCE, [plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, p1=0.0)],
     C.MAV_MISSION_INVALID_PARAM1),
    (FENCE, [plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, p1=1.0, kind=0)],
     C.MAV_MISSION_ERROR),  # an item of another mission type
    (FENCE, [dict(plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, p1=1.0),
                  frame=C.MAV_FRAME_LOCAL_NED)], C.MAV_MISSION_UNSUPPORTED_FRAME),
    (RALLY, [dict(plan_item(C.MAV_CMD_NAV_RALLY_POINT, kind=RALLY), x=95 * 10**7)],
     C.MAV_MISSION_INVALID_PARAM5_X),
]


def test_a_bad_fence_or_rally_upload_is_refused_with_the_protocols_code_in_process():
    """Each refused upload is answered its MAV_MISSION_RESULT (with its mission type) and
    a warning saying why; the fence and rally points stored before stay."""
    from vehicle import SteppedVehicle

    v = SteppedVehicle()
    try:
        assert upload(v, FENCE, FENCE_ITEMS)[0].type == C.MAV_MISSION_ACCEPTED
        assert upload(v, RALLY, RALLY_ITEMS)[0].type == C.MAV_MISSION_ACCEPTED
        fence, rally = v.bridge.vehicle.fence, v.bridge.vehicle.rally
        for kind, items, code in BAD_PLANS:
            ack, texts = upload(v, kind, items)
            assert (ack.type, ack.mission_type) == (code, kind), (items, texts)
            assert "rejected" in "".join(texts), texts
            assert v.bridge.vehicle.fence is fence and v.bridge.vehicle.rally is rally
            assert v.bridge.mission_upload is None
        same_items(download(v, FENCE), FENCE_ITEMS)
    finally:
        v.close()


def test_the_fence_and_rally_capability_bits_in_process():
    from vehicle import SteppedVehicle

    v = SteppedVehicle()
    try:
        sent = v.step(pack(C.MAVLink_command_long_message(
            1, 1, C.MAV_CMD_REQUEST_MESSAGE, 0, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0)))
        (av,) = [m for m in sent if m.get_type() == "AUTOPILOT_VERSION"]
        assert av.capabilities & C.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
        assert av.capabilities & C.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
        assert av.capabilities & C.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # as before
    finally:
        v.close()


def _custom(main, sub=0):
    return (main << 16) | (sub << 24)


def test_current_mode_is_sent_when_the_mode_changes_in_process():
    """CURRENT_MODE goes out at the point the mode changes (its 0.5 Hz stream turned off
    here, so that only the change sends it), and not while the mode stays."""
    from vehicle import SteppedVehicle

    v = SteppedVehicle()
    try:
        v.bridge.intervals["CURRENT_MODE"] = 0.0
        v.run_for(0.5)
        sent = v.step(pack(C.MAVLink_command_long_message(
            1, 1, C.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)))  # position
        modes_sent = [m for m in sent if m.get_type() == "CURRENT_MODE"]
        assert [(m.custom_mode, m.standard_mode) for m in modes_sent] == [(_custom(3), 1)]
        assert [m for m in v.run_for(1.0) if m.get_type() == "CURRENT_MODE"] == []
        sent = v.step(pack(C.MAVLink_set_mode_message(1, 1, _custom(4, 3))))  # hold
        assert [m.custom_mode for m in sent if m.get_type() == "CURRENT_MODE"] == \
            [_custom(4, 3)]
    finally:
        v.close()


def test_a_fence_breach_over_mavlink_says_so_and_returns_in_process():
    """Armed and up, an inclusion circle of 0.5 m around the origin is uploaded (one that leaves
    the vehicle outside is refused); GF_ACTION = 3 (return, set over MAVLink); a
    DO_REPOSITION 1.2 m north breaches it: the STATUSTEXT, CURRENT_MODE and the heartbeat
    say Return (4/5), and the vehicle lands at home."""
    import struct

    from vehicle import SteppedVehicle

    def cmd(command, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return pack(C.MAVLink_command_long_message(1, 1, command, 0, *p))

    v = SteppedVehicle()
    try:
        raw = struct.unpack("<f", struct.pack("<i", 3))[0]
        v.step(pack(C.MAVLink_param_set_message(1, 1, b"GF_ACTION", raw, 6)))
        v.step(cmd(400, 1))
        v.step(cmd(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan))
        v.run_for(4.0)
        assert v.bridge.vehicle.params.values["GF_ACTION"] == 3
        away = [plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 5.0, 5.0, p1=1.0)]
        ack, texts = upload(v, FENCE, away)
        assert ack.type == C.MAV_MISSION_ERROR
        assert "Geofence invalid, doesn't contain current vehicle position" in "".join(texts)
        ack, _ = upload(v, FENCE, [plan_item(C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, p1=0.5)])
        assert ack.type == C.MAV_MISSION_ACCEPTED
        lat, lon, _ = frames.global_from_ned(v.bridge.home, 1.2, 0.0, 0.0)
        v.step(pack(C.MAVLink_command_int_message(
            1, 1, C.MAV_FRAME_GLOBAL, C.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, math.nan,
            frames.degE7(lat), frames.degE7(lon), math.nan)))
        for _ in range(200):  # bounded: 14 s of simulated time
            sent = v.step()
            texts = [m.text for m in sent if m.get_type() == "STATUSTEXT"]
            if any(t.startswith("Geofence") for t in texts):
                break
        assert texts[0] == "Geofence breached: returning"
        s = v.bridge.snapshot  # just past the circle (0.3 m/s: 2 cm a point)
        assert 0.5 <= math.hypot(s.x, s.y) < 0.53
        assert [m.custom_mode for m in sent if m.get_type() == "CURRENT_MODE"][-1] == \
            _custom(4, 5)
        assert v.bridge.telemetry.heartbeat().custom_mode == _custom(4, 5)
        v.run_for(20.0)
        s = v.bridge.snapshot
        home = v.bridge.vehicle.home  # where it armed
        assert not v.bridge.armed and s.z == 0.0 and math.dist((s.x, s.y), home[:2]) < 0.05
    finally:
        v.close()
