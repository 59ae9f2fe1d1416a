"""MAVLink flight protocols with pymavlink: missions, the joystick on a manual axis,
COMMAND_INT, and MAVLink 2 signing."""

from __future__ import annotations

import hashlib
import math
import time

import pytest
from pymavlink.mavutil import mavlink

from quadcosim.mavlink_bridge import frames

from vehicle import GCS, Served, free_udp_port, served, wait_sim

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
NAN = float("nan")
#: flights whose checks are in simulated time run this many times faster than real time
FAST = 6.0


def _take_off(g, b, alt=0.5):
    assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert g.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN,
                     b.home[2] + alt).result == ACCEPTED
    assert g.wait("STATUSTEXT", 20, cond=lambda m: "Takeoff complete" in m.text) is not None


def _upload(g, items):
    g.mav.mission_count_send(1, 1, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
    for _ in range(len(items)):
        req = g.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST"], 3)
        assert req is not None
        frame, cmd, x, y, z = items[req.seq]
        g.mav.mission_item_int_send(1, 1, req.seq, frame, cmd, 0, 1, 0, 0, 0, NAN, x, y, z,
                                    mavlink.MAV_MISSION_TYPE_MISSION)
    return g.wait("MISSION_ACK", 3)


def test_mission_upload_download_fly(tmp_path):
    with served(tmp_path, realtime=FAST) as v:
        g, b = GCS(v.port), v.bridge
        home = b.home
        legs = [(0.6, 0.0, 0.6), (0.6, -0.5, 0.8), (0.0, -0.5, 0.6)]  # north, east, up [m]
        items = []
        for n, e, up in legs:
            lat, lon, _ = frames.global_from_ned(home, n, e, 0.0)
            items.append((mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
                          frames.degE7(lat), frames.degE7(lon), up))
        ack = _upload(g, items)
        assert ack.type == mavlink.MAV_MISSION_ACCEPTED
        # download: identical
        g.mav.mission_request_list_send(1, 1, mavlink.MAV_MISSION_TYPE_MISSION)
        count = g.wait("MISSION_COUNT", 3)
        assert count.count == 3
        for i in range(3):
            g.mav.mission_request_int_send(1, 1, i, mavlink.MAV_MISSION_TYPE_MISSION)
            it = g.wait("MISSION_ITEM_INT", 3, cond=lambda m, i=i: m.seq == i)
            assert (it.frame, it.command, it.x, it.y, it.z) == pytest.approx(items[i])
        g.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, 0)
        # an invalid item is refused with a reason
        bad = [(mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 1.0)]
        g.pending.clear()
        assert _upload(g, bad).type == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        assert len(b.mission) == 3  # the stored mission is kept
        # fly it: take off, start, every item reached, end at the last waypoint
        _take_off(g, b)
        assert g.command(mavlink.MAV_CMD_MISSION_START).result == ACCEPTED
        reached = set()
        end = time.monotonic() + 40
        while len(reached) < 3 and time.monotonic() < end:
            m = g.wait("MISSION_ITEM_REACHED", 2)
            if m is not None:
                reached.add(m.seq)
        assert reached == {0, 1, 2}
        assert g.wait("STATUSTEXT", 5, cond=lambda m: "Mission finished" in m.text)
        # it holds the last waypoint: within 0.2 m once the overshoot has died out
        def off():
            s = b.snapshot
            n, e, d = frames.ned_from_paper(s.x, s.y, s.z)
            return math.dist((n, e, -d), legs[-1])

        end = time.monotonic() + 15
        while off() > 0.05 and time.monotonic() < end:
            time.sleep(0.2)
        assert off() < 0.2
        # clear
        g.mav.mission_clear_all_send(1, 1, mavlink.MAV_MISSION_TYPE_MISSION)
        assert g.wait("MISSION_ACK", 3).type == mavlink.MAV_MISSION_ACCEPTED
        assert b.mission == []
        g.close()


def test_joystick_drives_the_manual_yaw_axis_and_loss_returns_to_hold(tmp_path):
    # 3 times real time: the stick's 0.1 s of wall time apart are 0.3 s of simulated time,
    # well within COM_RC_LOSS_T (1 s)
    with served(tmp_path, realtime=3.0) as v:
        g, b = GCS(v.port), v.bridge
        _take_off(g, b)
        for p, val in (("QC_MAN_THR", 0), ("QC_MAN_PITCH", 0), ("QC_MAN_ROLL", 0)):
            g.mav.param_set_send(1, 1, p.encode(), float(val), mavlink.MAV_PARAM_TYPE_REAL32)
        time.sleep(0.3)
        # stabilized: yaw from the stick, the other three automatic
        assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 7, 0).result == ACCEPTED
        psi0 = b.snapshot.psi
        for _ in range(20):  # 2 s of full right yaw stick
            g.mav.manual_control_send(1, 0, 0, 500, 1000, 0)
            time.sleep(0.1)
        c = b.controller
        assert c.modes["yaw"] == "manual" and c.modes["pitch"] == "auto"
        assert b.snapshot.psi < psi0 - 0.2  # right stick: clockwise, psi decreases
        z = b.snapshot.z
        assert z == pytest.approx(0.5, abs=0.05)  # throttle stayed automatic
        # the stick goes silent: after COM_RC_LOSS_T the axis returns to automatic hold
        assert g.wait("STATUSTEXT", 4, cond=lambda m: "Manual control lost" in m.text)
        assert c.modes["yaw"] == "auto"
        g.close()


def test_command_int_reposition_and_out_of_range(tmp_path):
    with served(tmp_path, realtime=FAST) as v:
        g, b = GCS(v.port), v.bridge
        _take_off(g, b)
        lat, lon, _ = frames.global_from_ned(b.home, 0.3, 0.3, 0.0)

        def cmd_int(x, y, z):
            g.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_DO_REPOSITION,
                                   0, 0, -1, 0, 0, NAN, x, y, z)
            return g.wait("COMMAND_ACK", 3, cond=lambda m: m.command == 192)

        assert cmd_int(frames.degE7(lat), frames.degE7(lon), b.home[2] + 0.7).result == ACCEPTED
        wait_sim(b, 8.0)
        n, e, d = frames.ned_from_paper(b.snapshot.x, b.snapshot.y, b.snapshot.z)
        assert (n, e, -d) == pytest.approx((0.3, 0.3, 0.7), abs=0.05)
        assert cmd_int(frames.degE7(lat), frames.degE7(lon), b.home[2] + 500).result == DENIED
        g.close()


def test_signing_ignores_unsigned_commands_and_signs_telemetry(tmp_path):
    key = hashlib.sha256(b"quadcosim test key").digest()
    port = free_udp_port()
    v = Served([f"udpout:127.0.0.1:{port}"], tmp_path, signing_key=key, max_seconds=60)
    try:
        signed = GCS(port, signing_key=key)
        hb = signed.conn.messages["HEARTBEAT"]  # the one the station waited for
        assert hb.get_signed()  # telemetry goes out signed
        assert signed.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == ACCEPTED
        signed.close()
        plain = GCS(port)
        # an answer comes within milliseconds (the signed station's above): none in 1 s
        assert plain.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, timeout=1) is None
        assert v.bridge.counters["unsigned_rejected"] > 0
        plain.close()
        # a wrong key: its commands are ignored (and it cannot verify the telemetry)
        wrong = GCS(port, signing_key=hashlib.sha256(b"wrong").digest(), wait_heartbeat=False)
        wrong.conn.recv_match(blocking=True, timeout=2)  # learn the vehicle's address
        before = v.bridge.counters["received"]
        junk = v.bridge.counters["bad_signature"]
        for _ in range(3):
            wrong.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148,
                                        0, 0, 0, 0, 0, 0)
            time.sleep(0.2)
        assert v.bridge.counters["received"] == before
        assert v.bridge.counters["bad_signature"] >= junk + 3
        wrong.close()
    finally:
        v.stop()
