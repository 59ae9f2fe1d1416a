"""QGroundControl's connect sequence and Fly-view buttons against the served vehicle
(tests/qgc.py emulates what QGroundControl sends, from its source). One real-time session:
the vehicle runs REALTIME times faster than real time. QGroundControl's timeouts are
wall-clock and so are the vehicle's heartbeat and stream rates, so every timeout and
retry of the connect sequence means what it means against a real vehicle; only the
flight legs go faster. Each step asserts what QGroundControl would then show."""

from __future__ import annotations

import math
import time

import pytest
from qgc import FACT_TYPES, MISSION, PX4_CUSTOM, QGC, QGCError

from vehicle import served

#: CURRENT_MODE's message id
CURRENT_MODE_ID = 436

REALTIME = 6.0
TAKEOFF_ALT = 1.0  # m above home, the takeoff slider's value
ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND


def _heading_deg(q: QGC) -> float:
    return math.degrees(q.tm.yaw) % 360.0


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _settled(q: QGC, seconds: float, tol: float = 0.03):
    """Wait until the position moves less than ``tol`` over ``seconds`` of wall time."""
    last = q.position()
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            q.next(time.monotonic() + 0.05)
        now = q.position()
        if math.dist(now, last) < tol:
            return now
        last = now
    raise QGCError("the vehicle did not settle")


def _connected(q: QGC) -> None:
    """What the UI shows once the initial connect is complete."""
    # standard modes: the modes the Fly view switches to are in the vehicle's list
    for name in ("Takeoff", "Hold", "Mission", "Return", "Land", "Orbit", "Position"):
        assert PX4_CUSTOM[name] in q.available_modes, f"{name} not in AVAILABLE_MODES"
    # parameters and their metadata: every QC_ parameter described, with its range and
    # default, its value in range; units where it has some (as PX4's metadata, a unitless
    # one has none): a speed in m/s, a radius in m
    qc = [n for n in q.params if n.startswith("QC_")]
    assert qc, "no QC_ parameters"
    for name in qc:
        meta = q.param_metadata.get(name)
        assert meta is not None, f"{name}: no metadata"
        for key in ("shortDesc", "min", "max", "default"):
            assert key in meta, f"{name}: metadata without {key}"
        assert meta["shortDesc"], f"{name}: empty description"
        assert meta.get("units", "x"), f"{name}: empty units"
        assert meta["min"] <= q.params[name][0] <= meta["max"], f"{name} out of its range"
        assert meta["min"] <= meta["default"] <= meta["max"], f"{name}: default out of range"
    for name, (_value, mav_type, _index) in q.params.items():  # the fact's type is the wire's
        meta = q.param_metadata.get(name)
        if meta is not None:
            assert FACT_TYPES[meta["type"]] == mav_type, f"{name}: {meta['type']} in metadata"
    assert q.param_metadata["QC_MIS_SPEED"].get("units") == "m/s", "QC_MIS_SPEED units"
    assert q.param_metadata["QC_ACC_RAD"].get("units") == "m", "QC_ACC_RAD units"
    # setup pages
    setup = q.setup_complete()
    assert all(setup.values()), f"setup required: {[k for k, v in setup.items() if not v]}"
    assert q.main_status() == "Ready To Fly"


def test_qgc_connects_and_flies_the_fly_view(tmp_path):
    started = time.monotonic()
    with served(tmp_path, realtime=REALTIME, max_seconds=400) as v:
        q = QGC(v.port)
        try:
            q.connect()
            assert q.plans[MISSION] == [], "a mission on a fresh vehicle"
            _connected(q)
            q.wait("home position", lambda tm: tm.home and tm.lat is not None, 5.0)
            assert q.flight_mode == "Hold" and not q.tm.armed

            # Arm, Disarm (on the ground)
            q.arm()
            q.wait("armed", lambda tm: tm.armed, 3.0)
            assert q.main_status() == "Armed"
            q.disarm()
            q.wait("disarmed", lambda tm: not tm.armed, 3.0)

            # Takeoff: NAV_TAKEOFF, then the arming it triggers. The Takeoff mode may come
            # and go between two heartbeats: CURRENT_MODE, sent at each change, says so
            changes: list = []
            q._watched[CURRENT_MODE_ID] = changes
            q.takeoff(TAKEOFF_ALT)
            q.wait("armed by takeoff", lambda tm: tm.armed, 3.0)
            q.wait("takeoff altitude", lambda tm: abs(tm.alt_rel - TAKEOFF_ALT) < 0.05, 30.0)
            q.wait("Hold after takeoff", lambda tm: q.flight_mode == "Hold", 10.0)
            del q._watched[CURRENT_MODE_ID]
            seen = [m.custom_mode for m in changes]
            assert PX4_CUSTOM["Takeoff"] in seen, seen
            q.wait("Flying", lambda tm: q.main_status() == "Flying", 3.0)
            n0, e0, _ = _settled(q, 0.3)

            # Go to location, paused mid-leg: stops short of the target, where it was
            target = (n0 + 2.5, e0)
            q.goto(*target)
            q.wait("under way", lambda tm: q.position()[0] - n0 > 0.3, 20.0)
            q.pause()
            paused_at = q.position()
            assert q.flight_mode == "Hold"
            held = _settled(q, 0.3)
            assert math.dist(held[:2], paused_at[:2]) < 0.5, f"paused at {paused_at}, went on"
            assert math.dist(held[:2], target) > 0.8, "the pause did not stop the leg"

            # Change Altitude: +0.5 m, the position kept
            q.change_altitude(0.5)
            q.wait("new altitude", lambda tm: abs(tm.alt_rel - (held[2] + 0.5)) < 0.05, 20.0)
            now = _settled(q, 0.3)
            assert math.dist(now[:2], held[:2]) < 0.1, "Change Altitude moved the vehicle"

            # Change Heading: towards a point east of the vehicle (90 deg), the rest kept
            assert _angle_diff(_heading_deg(q), 90.0) > 30.0
            q.change_heading(now[0], now[1] + 5.0)
            q.wait("heading east", lambda tm: _angle_diff(_heading_deg(q), 90.0) < 5.0, 20.0)
            after = _settled(q, 0.3)
            assert math.dist(after, now) < 0.1, "Change Heading moved the vehicle"

            # Go to location: the rest of the leg
            q.goto(*target)
            q.wait("at the target", lambda tm: math.dist(q.position()[:2], target) < 0.15, 30.0)
            assert abs(q.position()[2] - now[2]) < 0.1, "Go to changed the altitude"
            _settled(q, 0.3)

            # Orbit: radius 1 m about a centre 1 m east
            n, e, z = q.position()
            centre, radius = (n, e + 1.0), 1.0
            q.orbit(*centre, radius)
            q.wait("Orbit mode", lambda tm: q.flight_mode == "Orbit", 3.0)
            # the orbit circle QGroundControl draws (and "orbit active"): the one commanded
            shown = q.wait("the orbit circle (ORBIT_EXECUTION_STATUS)",
                           lambda tm: tm.orbit, 3.0)
            assert math.dist(q.north_east(*shown[:2]), centre) < 0.05, shown
            assert shown[2:] == (pytest.approx(radius), radius > 0), shown
            start = math.atan2(n - centre[0], e - centre[1])
            swept, last = 0.0, start
            end = time.monotonic() + 30.0
            while swept < math.pi / 2:
                assert time.monotonic() < end, f"orbit swept {math.degrees(swept):.0f} deg"
                q.next(time.monotonic() + 0.1)
                pn, pe, pz = q.position()
                r = math.hypot(pn - centre[0], pe - centre[1])
                a = math.atan2(pn - centre[0], pe - centre[1])
                swept += abs(math.remainder(a - last, 2 * math.pi))
                last = a
                assert abs(r - radius) < 0.3, f"off the circle: r = {r:.2f} m"
                assert abs(pz - z) < 0.15, "the orbit changed the altitude"

            # Mission upload and start
            wps = [(n0 + 1.5, e0 + 0.5, TAKEOFF_ALT), (n0 + 0.8, e0, TAKEOFF_ALT)]
            q.upload_mission(wps)
            assert len(q.plan_read(MISSION)) == len(wps), "the uploaded mission reads back"
            q.tm.reached.clear()
            q.start_mission()
            q.wait("Mission mode", lambda tm: q.flight_mode == "Mission", 3.0)
            q.wait("both items reached", lambda tm: tm.reached[-1:] == [len(wps) - 1], 60.0)
            assert q.tm.reached[:len(wps)] == list(range(len(wps))), q.tm.reached
            q.wait("at the last waypoint", lambda tm: math.dist(q.position()[:2], wps[-1][:2])
                   < 0.15 and abs(tm.alt_rel - wps[-1][2]) < 0.1, 10.0)
            assert q.flight_mode in ("Mission", "Hold")

            # Return: home, and lands there
            q.return_to_launch()
            q.wait("landed at home", lambda tm: tm.landed_state == ON_GROUND
                   and tm.alt_rel < 0.05 and math.hypot(*q.position()[:2]) < 0.15, 60.0)

            # Takeoff again, then Land where it hovers
            q.takeoff(TAKEOFF_ALT)
            q.wait("armed by takeoff", lambda tm: tm.armed, 3.0)
            q.wait("takeoff altitude", lambda tm: abs(tm.alt_rel - TAKEOFF_ALT) < 0.05, 30.0)
            q.wait("Hold after takeoff", lambda tm: q.flight_mode == "Hold", 10.0)
            hover = _settled(q, 0.3)
            q.land()
            q.wait("landed", lambda tm: tm.landed_state == ON_GROUND and tm.alt_rel < 0.05,
                   60.0)
            assert math.dist(q.position()[:2], hover[:2]) < 0.15, "landed away from below"

            # Disarm (if the vehicle has not disarmed on landing)
            if q.tm.armed:
                q.disarm()
            q.wait("disarmed", lambda tm: not tm.armed, 5.0)
            assert q.main_status() == "Ready To Fly"
            assert not q.problems, f"error messages: {q.problems}"
        except QGCError as e:
            raise AssertionError(f"{e}\nsteps: {q.log[-12:]}\ntexts: {q.texts[-8:]}") from e
        finally:
            q.close()
    print(f"QGC session: {time.monotonic() - started:.1f} s wall")
