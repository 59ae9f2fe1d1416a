"""Several links at once (UDP and TCP), the generic-autopilot option, and global
setpoints."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil
from pymavlink.mavutil import mavlink

from quadcosim.mavlink_bridge import frames

from vehicle import GCS, Served, free_tcp_port, free_udp_port, wait_sim

NAN = float("nan")


def test_udp_and_tcp_clients_at_once_and_the_generic_dialect(tmp_path):
    udp, tcp = free_udp_port(), free_tcp_port()
    v = Served([f"udpout:127.0.0.1:{udp}", f"tcpin:127.0.0.1:{tcp}"], tmp_path,
               autopilot="generic", max_seconds=60)
    try:
        a = GCS(udp)
        b = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=254,
                                       source_component=190)
        hb = b.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
        assert a.wait("HEARTBEAT", 3).autopilot == mavlink.MAV_AUTOPILOT_GENERIC
        # each client is answered on its own link
        b.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        ack = b.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert a.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == \
            mavlink.MAV_RESULT_ACCEPTED
        b.close()
        a.close()
    finally:
        v.stop()


def test_global_setpoint_in_offboard(tmp_path):
    port = free_udp_port()
    v = Served([f"udpout:127.0.0.1:{port}"], tmp_path, realtime=6.0, max_seconds=90)
    try:
        g, b = GCS(port), v.bridge
        assert g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert g.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN).result == 0
        assert g.wait("STATUSTEXT", 20, cond=lambda m: "Takeoff complete" in m.text)
        assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
        lat, lon, _ = frames.global_from_ned(b.home, -0.3, 0.4, 0.0)
        g.mav.set_position_target_global_int_send(
            0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
            frames.degE7(lat), frames.degE7(lon), 0.8, 0, 0, 0, 0, 0, 0, 0, 0)
        wait_sim(b, 9.0)
        s = b.snapshot
        assert frames.ned_from_paper(s.x, s.y, s.z) == pytest.approx((-0.3, 0.4, -0.8),
                                                                     abs=0.05)
        # outside offboard mode a setpoint is ignored (and counted)
        assert g.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3).result == 0
        g.mav.set_position_target_global_int_send(
            0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
            frames.degE7(b.home[0]), frames.degE7(b.home[1]), 0.5, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.5)
        assert b.vehicle.counters["setpoint_not_offboard"] >= 1
        g.close()
    finally:
        v.stop()


def test_a_tcp_peer_that_goes_away_is_retried_once_a_second_without_blocking(tmp_path,
                                                                            capfd):
    """`--mavlink tcp:` to a ground station that closes its end and listens again later:
    the vehicle reconnects when it is back, attempting at most once a second meanwhile
    (neither a busy loop nor a blocking wait), and its UDP link is served throughout."""
    import socket

    udp, tcp = free_udp_port(), free_tcp_port()
    server = socket.create_server(("127.0.0.1", tcp))
    server.settimeout(10)
    v = Served([f"udpout:127.0.0.1:{udp}", f"tcp:127.0.0.1:{tcp}"], tmp_path, max_seconds=60)
    try:
        a = GCS(udp)
        peer, _ = server.accept()
        peer.close()  # the ground station goes away ...
        server.close()
        capfd.readouterr()
        t0 = time.monotonic()
        for _ in range(6):  # ... and the UDP link is answered meanwhile, at once
            sent = time.monotonic()
            assert a.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == \
                mavlink.MAV_RESULT_ACCEPTED
            assert time.monotonic() - sent < 0.5
            time.sleep(0.4)
        waited = time.monotonic() - t0
        attempts = capfd.readouterr().out.count("Attempting reconnect")
        assert 1 <= attempts <= waited + 2, (attempts, waited)
        server = socket.create_server(("127.0.0.1", tcp))  # back
        server.settimeout(5)
        peer, _ = server.accept()
        peer.settimeout(5)
        data = b""
        end = time.monotonic() + 5
        while b"\xfd" not in data and time.monotonic() < end:
            data += peer.recv(4096)  # MAVLink 2 frames flow again
        assert b"\xfd" in data
        peer.close()
        a.close()
    finally:
        server.close()
        v.stop()
