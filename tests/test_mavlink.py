"""The vehicle on the wire, with pymavlink as the ground station: heartbeat, telemetry,
rates, parameters, commands, setpoints, missions, the joystick, signing, the tlog."""

from __future__ import annotations

import math
import statistics
import time

import pytest
from pymavlink.mavutil import mavlink  # noqa: E402

from quadcosim.mavlink_bridge import frames
from quadcosim.mavlink_bridge.params import encode

from vehicle import GCS, served, wait_sim

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
NAN = float("nan")


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    # 6 times real time: the heartbeat and the streams keep their wall-clock rates; the
    # flight's waits count simulated seconds
    with served(tmp_path_factory.mktemp("serve"), realtime=6.0, max_seconds=200) as v:
        gcs = GCS(v.port)
        v.gcs = gcs
        yield v
        gcs.close()


def test_heartbeat_identity_and_wall_clock_rate(vehicle):
    hbs = vehicle.gcs.collect("HEARTBEAT", 4.5)
    # 1 Hz of wall-clock time, not of the simulation's (6 times as fast): the median gap
    # between arrivals, which one heartbeat made late by the machine's load (a long gap,
    # then a short one) does not move
    gaps = [b._timestamp - a._timestamp for a, b in zip(hbs, hbs[1:], strict=False)]
    assert len(hbs) >= 4 and 0.8 <= statistics.median(gaps) <= 1.2, gaps
    hb = hbs[-1]
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.mavlink_version == 3


def test_autopilot_version_and_unsupported_requests(vehicle):
    g = vehicle.gcs
    ack = g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACCEPTED
    av = g.wait("AUTOPILOT_VERSION", 3)
    for cap in ("MAVLINK2", "MISSION_INT", "COMMAND_INT", "PARAM_FLOAT",
                "SET_POSITION_TARGET_LOCAL_NED"):
        assert av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
    ack = g.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert g.command(31999).result == mavlink.MAV_RESULT_UNSUPPORTED  # no such command


def test_message_interval_changes_a_stream_rate(vehicle):
    g = vehicle.gcs
    ack = g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 25000)
    assert ack.result == ACCEPTED
    n = len(g.collect("ATTITUDE", 1.0))
    assert 30 <= n <= 50  # 40 Hz requested (the default is 10 Hz)
    g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)
    g.collect("ATTITUDE", 0.2)
    assert len(g.collect("ATTITUDE", 0.5)) == 0  # disabled (10 Hz would send 5)
    g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)
    assert 7 <= len(g.collect("ATTITUDE", 1.0)) <= 13  # back to the default 10 Hz
    bad = g.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, NAN)
    assert bad.result == DENIED


def test_parameter_list_is_complete(vehicle):
    g = vehicle.gcs
    g.mav.param_request_list_send(1, 1)
    seen = {}
    end = time.monotonic() + 5
    while time.monotonic() < end:
        m = g.wait("PARAM_VALUE", 1)
        if m is None:
            break
        seen[m.param_index] = m
        if len(seen) == m.param_count:
            break
    table = vehicle.bridge.params
    assert len(seen) == len(table.order)
    assert {m.param_id for m in seen.values()} >= {"MIS_TAKEOFF_ALT", "SYS_AUTOSTART",
                                                  "SYS_AUTOCONFIG", "COM_RC_IN_MODE",
                                                  "QC_A_Z1", "QC_M_PHI4"}
    # INT32 values travel bytewise, PX4 style
    m = next(m for m in seen.values() if m.param_id == "SYS_AUTOSTART")
    assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert m.param_value == pytest.approx(encode(table.specs["SYS_AUTOSTART"], 4001), nan_ok=True)


def _set(g, name, value, ptype=mavlink.MAV_PARAM_TYPE_REAL32):
    g.mav.param_set_send(1, 1, name.encode(), value, ptype)
    return g.wait("PARAM_VALUE", 3, cond=lambda m: m.param_id == name)


def test_parameter_sets_apply_or_are_rejected_with_a_reason(vehicle):
    g, b = vehicle.gcs, vehicle.bridge
    assert _set(g, "QC_A_Z1", 2.5).param_value == pytest.approx(2.5)
    time.sleep(0.2)
    assert b.controller.gains.a_z1 == pytest.approx(2.5)
    # NaN, out of range, and a set that breaks M_phi1 >= 2 M_phi2 (42): value kept
    for name, value, why in (("QC_A_Z2", NAN, "not a finite"), ("MIS_TAKEOFF_ALT", 500.0,
                             "outside"), ("QC_M_PHI2", 5.0, ">= 2 M_phi2")):
        before = b.params.values[name]
        reply = _set(g, name, value)
        assert reply.param_value == pytest.approx(before)
        text = g.wait("STATUSTEXT", 3, cond=lambda m: "rejected" in m.text)
        assert text is not None and why.split()[0] in text.text
    # an INT32 parameter, bytewise (PX4) and as a plain number in REAL32 (MAVProxy)
    spec = b.params.specs["QC_MAN_YAW"]
    _set(g, "QC_MAN_YAW", encode(spec, 0), mavlink.MAV_PARAM_TYPE_INT32)
    time.sleep(0.2)
    assert b.params.values["QC_MAN_YAW"] == 0
    _set(g, "QC_MAN_YAW", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    time.sleep(0.2)
    assert b.params.values["QC_MAN_YAW"] == 1
    _set(g, "QC_A_Z1", 2.08)


def test_bad_commands_are_denied_and_change_nothing(vehicle):
    g, b = vehicle.gcs, vehicle.bridge
    mode = b.mode
    ack = g.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, float("inf"))
    assert ack.result == DENIED
    ack = g.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 500.0)
    assert ack.result == DENIED
    assert g.wait("STATUSTEXT", 3, cond=lambda m: "Takeoff denied" in m.text) is not None
    ack = g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 9, 9)
    assert ack.result == DENIED
    ack = g.command(mavlink.MAV_CMD_MISSION_START)
    assert ack.result == DENIED
    time.sleep(0.2)
    assert b.mode == mode and not b.armed


def test_frames_on_the_wire_follow_the_plant(vehicle):
    g, b = vehicle.gcs, vehicle.bridge
    g.pending.clear()
    lp = g.wait("LOCAL_POSITION_NED", 3)
    s = b.snapshot
    assert (lp.x, lp.y, lp.z) == pytest.approx(frames.ned_from_paper(s.x, s.y, s.z), abs=1e-3)
    gp = g.wait("GLOBAL_POSITION_INT", 3)
    lat, lon, _ = frames.global_from_ned(b.home, lp.x, lp.y, lp.z)
    assert gp.lat == pytest.approx(lat * 1e7, abs=2) and gp.lon == pytest.approx(lon * 1e7, abs=2)
    home = g.wait("HOME_POSITION", 4)  # where the vehicle arms, at first where it starts
    hlat, hlon, halt = frames.global_from_ned(b.home, *frames.ned_from_paper(*b.vehicle.home))
    assert (home.latitude, home.longitude, home.altitude) == \
        (frames.degE7(hlat), frames.degE7(hlon), frames.mm(halt))


def test_arm_takeoff_offboard_setpoint_and_land(vehicle):
    g, b = vehicle.gcs, vehicle.bridge
    # PX4: a takeoff is accepted while disarmed; the vehicle climbs once armed
    assert g.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN).result == ACCEPTED
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    hb = g.wait("HEARTBEAT", 3, cond=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and (hb.custom_mode >> 16) & 0xFF == 4
    assert g.wait("STATUSTEXT", 20, cond=lambda m: "Takeoff complete" in m.text) is not None
    wait_sim(b, 4.0)
    target = b.params.values["MIS_TAKEOFF_ALT"]
    assert b.snapshot.z == pytest.approx(target, abs=0.1)
    g.pending.clear()
    ext = g.wait("EXTENDED_SYS_STATE", 3)
    assert ext.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    # disarming in the air is denied
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == DENIED
    # offboard: a local NED setpoint 0.4 m north, 0.2 m east, 0.7 m up
    assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == ACCEPTED
    x0 = b.snapshot.x
    for _ in range(5):
        g.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                 0b110111111000, x0 + 0.4, -b.snapshot.y + 0.2,
                                                 -0.7, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.1)
    # a NaN setpoint is refused and changes nothing
    g.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                             0b110111111000, NAN, 0, -0.7, 0, 0, 0, 0, 0, 0,
                                             0, 0)
    assert g.wait("STATUSTEXT", 3, cond=lambda m: "setpoint rejected" in m.text) is not None
    wait_sim(b, 9.0)
    s = b.snapshot
    assert s.x == pytest.approx(x0 + 0.4, abs=0.05) and s.z == pytest.approx(0.7, abs=0.03)
    # land, then the vehicle disarms by itself
    assert g.command(mavlink.MAV_CMD_NAV_LAND).result == ACCEPTED
    assert g.wait("STATUSTEXT", 25, cond=lambda m: "disarmed" in m.text) is not None
    assert not b.armed and b.snapshot.z < 0.01


def test_the_session_writes_a_tlog(vehicle):
    path = vehicle.bridge.tlog_path
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path))
    types, last = set(), 0.0
    for _ in range(100000):
        m = log.recv_match()
        if m is None:
            break
        types.add(m.get_type())
        assert m._timestamp >= last - 1e-6
        last = m._timestamp
    assert {"HEARTBEAT", "ATTITUDE", "COMMAND_LONG", "COMMAND_ACK", "PARAM_SET"} <= types
    assert not math.isnan(last)
