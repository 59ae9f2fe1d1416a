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
                        mission_raw=None)
    stored = mission_protocol.stored(b)
    assert [r["command"] for r in stored] == [C.MAV_CMD_NAV_WAYPOINT,
                                               C.MAV_CMD_DO_CHANGE_SPEED, C.MAV_CMD_NAV_WAYPOINT]
    back = [mission_protocol.item(b, SimpleNamespace(seq=i, **r)) for i, r in enumerate(stored)]
    assert back[1] == items[1]
    for got, sent in ((back[0], items[0]), (back[2], items[2])):
        assert (got.x, got.y, got.z) == pytest.approx((sent.x, sent.y, sent.z), abs=0.02)
        assert (got.loiter, got.acceptance_radius) == (sent.loiter, sent.acceptance_radius)
    assert back[0].yaw == pytest.approx(0.5) and back[2].yaw is None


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
        lat, lon, _ = frames.global_from_ned(home, -0.3, 0.4, 0.0)
        sent = v.step(cmd_int(C.MAV_CMD_DO_SET_HOME, lat, lon, home[2]))
        assert acks(sent, C.MAV_CMD_DO_SET_HOME) == [C.MAV_RESULT_ACCEPTED]
        assert v.bridge.vehicle.home[:2] == pytest.approx((-0.3, -0.4), abs=0.02)
        assert acks(v.step(cmd(176, 1, 4, 5)), 176) == [C.MAV_RESULT_ACCEPTED]
        v.run_for(25.0)
        s = v.bridge.snapshot
        assert not v.bridge.armed and s.z == 0.0
        assert math.dist((s.x, s.y), (-0.3, -0.4)) < 0.05
    finally:
        v.close()
