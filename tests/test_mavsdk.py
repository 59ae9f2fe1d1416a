"""Acceptance: MAVSDK-Python 4 (the native binding, asyncio API) against `quadcosim serve`.

One served vehicle (hover scenario, 4 times real time) and one MAVSDK instance for the whole
module; the tests run in file order, as one session of a ground station would: discovery,
info and telemetry on the ground, parameters, then a flight (arm, takeoff to the set
altitude, hold, a three-waypoint mission uploaded, downloaded, flown, land, disarm).

MAVSDK 4 wraps the C++ library through ctypes: there is no mavsdk_server and so no gRPC
port to choose; the only port is the vehicle's UDP one, a free one per module.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from types import SimpleNamespace

import pytest

pytest.importorskip("mavsdk", minversion="4")

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.geofence import (  # noqa: E402
    Circle,
    FenceType,
    GeofenceAsync,
    GeofenceData,
    Point,
    Polygon,
)
from mavsdk.asyncio.plugins.info import InfoAsync  # noqa: E402
from mavsdk.asyncio.plugins.mavlink_direct import (  # noqa: E402
    MavlinkDirectAsync,
)
from mavsdk.asyncio.plugins.mission import (  # noqa: E402
    MissionAsync,
    MissionItem,
    MissionPlan,
)
from mavsdk.asyncio.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ParamResult  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import (  # noqa: E402
    FixType,
    FlightMode,
    LandedState,
    TelemetryAsync,
)

from quadcosim.cosim.vehicle import ItemKind  # noqa: E402

from helpers import lat_lon, north_east  # noqa: E402
from vehicle import served  # noqa: E402

REALTIME = 4.0  # the vehicle runs 4 times as fast as the wall clock; MAVSDK copes
TAKEOFF_ALT = 0.7  # m above home, set through MAVSDK (the default MIS_TAKEOFF_ALT is 0.5)
SPEED = 0.3  # m/s, QC_MIS_SPEED's default
#: the mission's waypoints: (north, east, up) from home [m]
LEGS = [(0.6, 0.0, 0.7), (0.6, 0.6, 0.9), (0.0, 0.6, 0.7)]


# ---- helpers ---------------------------------------------------------------------------

def paper_position(bridge):
    """The vehicle's (north, east, up) from the bridge's snapshot (x north, y west, z up)."""
    s = bridge.snapshot
    return s.x, -s.y, s.z


def same_value(a, b, tol):
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=0, abs_tol=tol)
    return a == b


async def first(generator, cond=None):
    """The first value of a MAVSDK subscription (that satisfies cond); unsubscribes."""
    async with contextlib.aclosing(generator) as gen:
        async for value in gen:
            if cond is None or cond(value):
                return value
    raise AssertionError("subscription ended")


async def first_or_last(generator, cond, seconds):
    """The first value of a subscription that satisfies cond within `seconds`, else the
    last one seen (for the assertion to show)."""
    last = None
    async with contextlib.aclosing(generator) as gen:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(seconds):
                async for value in gen:
                    last = value
                    if cond(value):
                        return value
    return last


def sensors_ok(h):
    return (h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
            and h.is_magnetometer_calibration_ok and h.is_local_position_ok
            and h.is_global_position_ok and h.is_home_position_ok)


async def until(predicate, period=0.05):
    """Poll a plain predicate (bounded by the caller's wait_for)."""
    while not predicate():
        await asyncio.sleep(period)


async def settled(bridge, speed=0.005, hold=1.0):
    """Wait until the vehicle's speed stays below `speed` for `hold` wall-clock seconds."""
    since = None
    while True:
        s = bridge.snapshot
        if math.sqrt(s.vx ** 2 + s.vy ** 2 + s.vz ** 2) < speed:
            since = since or time.monotonic()
            if time.monotonic() - since >= hold:
                return
        else:
            since = None
        await asyncio.sleep(0.05)


# ---- fixtures --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def loop():
    lp = asyncio.new_event_loop()
    yield lp
    lp.run_until_complete(lp.shutdown_asyncgens())
    lp.close()


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    with served(tmp_path_factory.mktemp("mavsdk"), realtime=REALTIME, max_seconds=150) as v:
        yield v


@pytest.fixture(scope="module")
def drone(loop, vehicle):
    """MAVSDK as a ground station listening where the vehicle sends (udpin). MAVSDK logs
    to the standard output, which pytest shows with a failure."""
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    t0 = time.monotonic()

    async def connect():
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{vehicle.port}")
        return await mavsdk.first_autopilot(timeout_s=10.0)

    system = loop.run_until_complete(asyncio.wait_for(connect(), 15))
    d = SimpleNamespace(mavsdk=mavsdk, system=system,
                        discovery_s=time.monotonic() - t0)
    if system is not None:
        d.telemetry, d.info, d.param = TelemetryAsync(system), InfoAsync(system), ParamAsync(system)
        d.action, d.mission = ActionAsync(system), MissionAsync(system)
        d.direct = MavlinkDirectAsync(system)
        d.geofence, d.raw = GeofenceAsync(system), MissionRawAsync(system)
    d.run = lambda coro, timeout=10.0: loop.run_until_complete(asyncio.wait_for(coro, timeout))
    yield d
    for name in ("telemetry", "info", "param", "action", "mission", "direct", "geofence",
                 "raw"):
        if hasattr(d, name):
            getattr(d, name).destroy()
    mavsdk.destroy()


# ---- discovery, info, telemetry ----------------------------------------------------------
def test_discovers_the_autopilot(drone, vehicle):
    d = drone
    assert d.system is not None, "MAVSDK found no autopilot within 10 s"
    assert d.discovery_s < 5.0
    assert d.run(d.system.get_system_id()) == 1
    assert d.run(d.system.has_autopilot())
    assert d.run(d.system.is_connected())
    assert d.run(d.system.autopilot_type()) == Autopilot.PX4
    assert 1 in d.run(d.system.component_ids())
    # MAVSDK's own heartbeats (1 Hz) reach the vehicle
    d.run(until(lambda: vehicle.bridge.counters["gcs_heartbeats"] >= 1), timeout=3)


def test_info(drone):
    d = drone
    version = d.run(d.info.get_version())
    # AUTOPILOT_VERSION: flight_sw_version 1.15.0, release
    assert (version.flight_sw_major, version.flight_sw_minor, version.flight_sw_patch) == \
        (1, 15, 0)
    ident = d.run(d.info.get_identification())
    assert ident.legacy_uid == 0x5143534D  # "QCSM"
    d.run(d.info.get_product())


TELEMETRY = ("home", "position", "attitude_euler", "attitude_quaternion", "gps_info",
             "battery", "in_air", "landed_state", "armed", "flight_mode", "health")  # all arrive


def latest(d, names=TELEMETRY, timeout=10.0):
    """The next value of each telemetry subscription, waited for together."""
    async def together():
        return await asyncio.gather(*(first(getattr(d.telemetry, f"subscribe_{n}")())
                                      for n in names))

    return SimpleNamespace(**dict(zip(names, d.run(together(), timeout), strict=True)))


def test_telemetry_on_the_ground(drone, vehicle):
    d, b = drone, vehicle.bridge
    got = latest(d)
    home = got.home  # where the vehicle starts (and arms), as PX4 sets it
    hx, hy, _ = b.vehicle.home
    hlat, hlon = lat_lon(b.home, hx, -hy)  # north = x, east = -y
    assert home.latitude_deg == pytest.approx(hlat, abs=1e-7)
    assert home.longitude_deg == pytest.approx(hlon, abs=1e-7)
    assert home.absolute_altitude_m == pytest.approx(b.home[2], abs=1e-3)

    pos = got.position
    n, e, up = paper_position(b)  # on the ground and still: the snapshot is the position
    lat, lon = lat_lon(b.home, n, e)
    assert pos.latitude_deg == pytest.approx(lat, abs=2e-7)
    assert pos.longitude_deg == pytest.approx(lon, abs=2e-7)
    assert pos.relative_altitude_m == pytest.approx(up, abs=0.01)
    assert pos.absolute_altitude_m == pytest.approx(b.home[2] + up, abs=0.01)
    assert north_east(b.home, pos.latitude_deg, pos.longitude_deg) == \
        pytest.approx((n, e), abs=0.02)

    att, s = got.attitude_euler, b.snapshot
    assert att.yaw_deg == pytest.approx(-math.degrees(s.psi), abs=0.5)  # psi counter-clockwise
    assert abs(att.roll_deg) < 1.0 and abs(att.pitch_deg) < 1.0
    q = got.attitude_quaternion
    assert math.fsum(c * c for c in (q.w, q.x, q.y, q.z)) == pytest.approx(1.0, abs=1e-4)
    assert 2 * math.degrees(math.atan2(q.z, q.w)) == pytest.approx(att.yaw_deg, abs=0.5)

    assert got.gps_info.fix_type == FixType.FIX_3D and got.gps_info.num_satellites >= 6
    volt, remaining = b.telemetry.battery()
    assert got.battery.voltage_v == pytest.approx(volt, abs=0.01)
    assert got.battery.remaining_percent == pytest.approx(remaining, abs=1.0)

    assert got.in_air is False
    assert got.landed_state == LandedState.ON_GROUND
    assert got.armed is False
    assert got.flight_mode == FlightMode.HOLD  # the vehicle starts in hold

    # MAVSDK builds health from several messages: the first update may be partial
    health = d.run(first_or_last(d.telemetry.subscribe_health(), sensors_ok, 5.0))
    assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
    assert health.is_magnetometer_calibration_ok
    assert health.is_local_position_ok and health.is_global_position_ok
    assert health.is_home_position_ok
    assert health.is_armable  # SYS_STATUS carries a healthy pre-arm check on the ground


# ---- parameters ------------------------------------------------------------------------
def test_params_round_trip(drone, vehicle):
    d, b = drone, vehicle.bridge
    assert d.run(d.param.get_param_float("QC_A_Z1")) == pytest.approx(2.08, abs=1e-6)
    d.run(d.param.set_param_float("QC_A_Z1", 2.5))
    assert d.run(d.param.get_param_float("QC_A_Z1")) == pytest.approx(2.5, abs=1e-6)
    assert b.params.values["QC_A_Z1"] == pytest.approx(2.5, abs=1e-6)
    assert b.controller.gains.a_z1 == pytest.approx(2.5, abs=1e-6)  # the gain flies

    assert d.run(d.param.get_param_int("QC_MAN_YAW")) == 1
    d.run(d.param.set_param_int("QC_MAN_YAW", 0))  # INT32, bytewise (PX4 style)
    assert d.run(d.param.get_param_int("QC_MAN_YAW")) == 0
    assert b.params.values["QC_MAN_YAW"] == 0

    every = d.run(d.param.get_all_params(), timeout=15)
    ints = {p.name: p.value for p in every.int_params}
    floats = {p.name: p.value for p in every.float_params}
    assert set(ints) | set(floats) == set(b.params.order)
    assert ints["SYS_AUTOSTART"] == 4001 and ints["QC_MAN_YAW"] == 0
    assert floats["QC_A_Z1"] == pytest.approx(2.5, abs=1e-6)


def test_rejected_param_set(drone, vehicle):
    d, b = drone, vehicle.bridge
    before = b.controller.gains
    with pytest.raises(ParamError) as err:  # 5 breaks M_phi1 >= 2 M_phi2 (M_phi1 = 2)
        d.run(d.param.set_param_float("QC_M_PHI2", 5.0))
    assert d.run(d.param.get_param_float("QC_M_PHI2")) == pytest.approx(1.0, abs=1e-6)
    assert b.params.values["QC_M_PHI2"] == 1.0
    assert b.controller.gains == before and b.controller.gains.M_phi[1] == 1.0
    # the vehicle answers PARAM_ERROR: MAVSDK says why at once, rather than timing out
    assert err.value.result == ParamResult.VALUE_OUT_OF_RANGE


# ---- FTP ----------------------------------------------------------------------------------
def test_ftp_download_and_crc_compare(drone, vehicle, tmp_path):
    """MAVSDK's FTP plugin downloads general.json (bursts) byte for byte, and its
    are_files_identical, which compares MAVSDK's own CRC32 of the local file with the
    vehicle's CalcFileCRC32, says the same file is identical and another is not."""
    from mavsdk.asyncio.plugins.ftp import FtpAsync

    from quadcosim.mavlink_bridge import ftp as served_ftp

    ftp = FtpAsync(drone.system)
    try:
        async def download():
            async for _ in ftp.download("/general.json", str(tmp_path), True):
                pass

        drone.run(download(), timeout=20)
        local = tmp_path / "general.json"
        served = served_ftp.server(vehicle.bridge).files["general.json"]
        assert local.read_bytes() == served
        assert drone.run(ftp.are_files_identical(str(local), "/general.json"))
        other = tmp_path / "other.json"
        other.write_bytes(served[:-1] + b" ")
        assert not drone.run(ftp.are_files_identical(str(other), "/general.json"))
    finally:
        ftp.destroy()


def test_component_metadata_as_mavsdk_reads_it(drone, vehicle):
    """MAVSDK's component-metadata plugin (COMPONENT_METADATA, general.json over FTP, the
    parameter file by its URI) gets the parameter metadata: every parameter of the
    vehicle, with its range. MAVSDK keeps the files it got in a cache keyed by their CRC
    (~/.cache/mavsdk/component_metadata): a file found there is the same content."""
    import json

    from mavsdk.asyncio.plugins.component_metadata import ComponentMetadataAsync, MetadataType

    cm = ComponentMetadataAsync(drone.system)
    try:
        drone.run(cm.request_autopilot_component())

        async def parameters():
            for _ in range(100):
                try:
                    data = await cm.get_metadata(1, MetadataType.PARAMETER)
                except Exception:  # noqa: BLE001 - not there yet: MAVSDK is downloading
                    await asyncio.sleep(0.1)
                    continue
                if data.json_metadata:
                    return data.json_metadata
                await asyncio.sleep(0.1)
            return None

        text = drone.run(parameters(), timeout=20)
    finally:
        cm.destroy()
    assert text is not None, "MAVSDK did not get the parameter metadata"
    entries = {p["name"]: p for p in json.loads(text)["parameters"]}
    b = vehicle.bridge
    assert set(entries) == set(b.params.order)
    spec = b.params.specs["QC_A_Z1"]
    assert entries["QC_A_Z1"]["min"] == spec.min and entries["QC_A_Z1"]["max"] == spec.max


# ---- geofence and rally points ----------------------------------------------------------
def test_geofence_and_rally_points(drone, vehicle):
    """MAVSDK's geofence plugin (polygons and circles, in its own frames) and its raw
    rally points: uploaded, the vehicle's zones and points where MAVSDK put them (north,
    east from home by the test's own flat-earth formula), downloaded as sent, cleared."""
    d, b = drone, vehicle.bridge
    square = [(-1.0, -1.0), (2.0, -1.0), (2.0, 1.0), (-1.0, 1.0)]  # (north, east) [m]
    points = [Point(*lat_lon(b.home, n, e)) for n, e in square]
    centre = Point(*lat_lon(b.home, 1.0, 0.5))
    d.run(d.geofence.upload_geofence(GeofenceData(
        [Polygon(points, FenceType.INCLUSION)], [Circle(centre, 0.3, FenceType.EXCLUSION)])))
    (poly, circle) = b.vehicle.fence.zones
    assert poly.inclusion and [(x, -y) for x, y in poly.vertices] == [
        pytest.approx(p, abs=0.02) for p in square]
    assert not circle.inclusion and circle.radius == pytest.approx(0.3, abs=1e-6)
    assert (circle.center[0], -circle.center[1]) == pytest.approx((1.0, 0.5), abs=0.02)
    got = d.run(d.geofence.download_geofence())
    assert [(p.latitude_deg, p.longitude_deg) for p in got.polygons[0].points] == [
        pytest.approx((p.latitude_deg, p.longitude_deg), abs=2e-7) for p in points]
    assert got.polygons[0].fence_type == FenceType.INCLUSION
    assert got.circles[0].radius == pytest.approx(0.3, abs=1e-6)
    assert got.circles[0].fence_type == FenceType.EXCLUSION

    lat, lon = lat_lon(b.home, 1.5, 0.5)
    rally = [RawItem(0, 6, 5100, 0, 1, 0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 1.0,
                     2)]  # NAV_RALLY_POINT in GLOBAL_RELATIVE_ALT_INT
    d.run(d.raw.upload_rally_points(rally))
    ((x, y, z),) = b.vehicle.rally
    assert (x, -y, z) == pytest.approx((1.5, 0.5, 1.0), abs=0.02)
    (back,) = d.run(d.raw.download_rallypoints())
    assert (back.command, back.x, back.y, back.mission_type) == (5100, rally[0].x,
                                                                 rally[0].y, 2)
    d.run(d.geofence.clear_geofence())
    assert b.vehicle.fence.zones == () and d.run(d.geofence.download_geofence()).polygons == []
    b.vehicle.submit("clear_rally")  # MAVSDK uploads no empty list; the flight returns home


# ---- the flight ------------------------------------------------------------------------
def _arm(d, b):
    """Arm through MAVSDK (COMMAND_LONG 400 with param2..7 NaN, as MAVSDK sends it)."""
    d.run(d.action.arm(), timeout=15)


def _mission_items(home):
    items = []
    for n, e, up in LEGS:
        lat, lon = lat_lon(home, n, e)
        items.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=up,
                                 speed_m_s=SPEED, is_fly_through=False,
                                 acceptance_radius_m=0.1))
    return items


def test_flight(drone, vehicle, loop):
    d, b, tel = drone, vehicle.bridge, drone.telemetry
    assert d.run(first(tel.subscribe_armed())) is False
    assert d.run(first(tel.subscribe_in_air())) is False
    d.run(d.action.set_takeoff_altitude(TAKEOFF_ALT))  # writes MIS_TAKEOFF_ALT
    assert d.run(d.action.get_takeoff_altitude()) == pytest.approx(TAKEOFF_ALT, abs=1e-6)
    assert b.params.values["MIS_TAKEOFF_ALT"] == pytest.approx(TAKEOFF_ALT, abs=1e-6)

    # arm, take off to the set altitude: in the air, then hold
    _arm(d, b)
    assert d.run(first(tel.subscribe_armed(), bool), timeout=5) is True
    assert b.armed
    d.run(d.action.takeoff())
    d.run(first(tel.subscribe_in_air(), bool), timeout=10)
    d.run(first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD), timeout=20)
    d.run(settled(b), timeout=20)
    got = latest(d, ("position", "in_air", "landed_state", "flight_mode"))
    assert got.position.relative_altitude_m == pytest.approx(TAKEOFF_ALT, abs=0.1)
    assert got.position.relative_altitude_m == pytest.approx(b.snapshot.z, abs=0.01)
    assert got.in_air is True and got.landed_state == LandedState.IN_AIR
    assert got.flight_mode == FlightMode.HOLD

    # hold: accepted, HOLD, and the vehicle stays where it is
    here = paper_position(b)
    d.run(d.action.hold())
    assert d.run(first(tel.subscribe_flight_mode())) == FlightMode.HOLD
    assert math.dist(paper_position(b), here) < 0.03

    # the mission: uploaded, stored as sent, downloaded identical
    items = _mission_items(b.home)
    d.run(d.mission.upload_mission(MissionPlan(items)), timeout=15)
    points = [(it.x, it.y, it.z) for it in b.mission if it.kind is not ItemKind.SPEED]
    assert len(points) == 3
    for (x, y, z), (n, e, up) in zip(points, LEGS, strict=True):
        assert (x, -y, z) == pytest.approx((n, e, up), abs=0.01)
    down = d.run(d.mission.download_mission(), timeout=15).mission_items
    assert len(down) == len(items)
    for i, (sent, got) in enumerate(zip(items, down, strict=True)):
        for key, value in vars(sent).items():
            tol = 1e-7 if key in ("latitude_deg", "longitude_deg") else 1e-5
            assert same_value(value, getattr(got, key), tol), (i, key, value, getattr(got, key))

    # started: MISSION; flown to its last waypoint; finished
    reached = []

    async def watch_reached():
        async for m in d.direct.subscribe_message("MISSION_ITEM_REACHED"):
            reached.append(json.loads(m.fields_json)["seq"])

    watcher = loop.create_task(watch_reached())
    d.run(d.mission.start_mission())
    d.run(first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION), timeout=5)
    assert d.run(d.mission.mission_progress()).total == 3
    last, closest = LEGS[-1], [math.inf] * 3

    async def fly():
        """True once MAVSDK reports the mission finished; False if the vehicle came to rest
        near the last waypoint and MAVSDK still had not 2 s later."""
        still = None
        while not await d.mission.is_mission_finished():
            p, s = paper_position(b), b.snapshot
            for i, leg in enumerate(LEGS):
                closest[i] = min(closest[i], math.dist(p, leg))
            if math.dist(p, last) < 0.2 and math.hypot(s.vx, s.vy, s.vz) < 0.01:
                still = still or time.monotonic()
                if time.monotonic() - still > 2.0:
                    return False
            else:
                still = None
            await asyncio.sleep(0.02)
        return True

    finished = d.run(fly(), timeout=40)
    watcher.cancel()
    progress = d.run(d.mission.mission_progress())
    d.run(settled(b), timeout=15)
    got = latest(d, ("position", "flight_mode"))
    n, e = north_east(b.home, got.position.latitude_deg, got.position.longitude_deg)
    off = math.dist((n, e, got.position.relative_altitude_m), last)
    assert off < 0.2, (n, e, got.position)
    assert math.dist(paper_position(b), last) < 0.2
    # MAVSDK sees the mission finish (every MAVLink item reached, MAVSDK's DO_CHANGE_SPEED
    # ones included), and the vehicle holds the last waypoint itself
    assert finished, (f"progress {progress.current}/{progress.total}, reached "
                      f"{sorted(set(reached))} of {len(b.mission)} items, closest "
                      f"{', '.join(f'{c:.3f}' for c in closest)} m")
    assert progress.current == progress.total == 3
    assert got.flight_mode == FlightMode.HOLD
    assert off < 0.05, f"holds {off:.3f} m from the last waypoint"

    # land: on the ground, disarmed by the landing detector
    d.run(d.action.land())
    assert d.run(first(tel.subscribe_armed(), lambda a: not a), timeout=30) is False
    assert not b.armed
    got = latest(d, ("position", "in_air", "landed_state"))
    assert got.landed_state == LandedState.ON_GROUND and got.in_air is False
    assert got.position.relative_altitude_m == pytest.approx(0.0, abs=0.05)
    assert b.snapshot.z < 0.02
