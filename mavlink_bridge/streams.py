"""Telemetry: the vehicle at the last communication point (a snapshot, in the paper's
frame and SI), and the registry of streams: message name -> default interval -> builder.
A builder turns the snapshot into messages, in MAVLink's frames and units
(frames.py converts, once per snapshot)."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.vehicle import FlightMode, LandedState

from . import frames, modes

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_FTP
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
LANDED = {LandedState.ON_GROUND: mavlink.MAV_LANDED_STATE_ON_GROUND,
          LandedState.TAKEOFF: mavlink.MAV_LANDED_STATE_TAKEOFF,
          LandedState.IN_AIR: mavlink.MAV_LANDED_STATE_IN_AIR,
          LandedState.LANDING: mavlink.MAV_LANDED_STATE_LANDING}


@dataclass
class Snapshot:
    """The vehicle at the last communication point (paper's frame, SI)."""

    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    psi: float = 0.0
    theta: float = 0.0
    phi: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0
    w: tuple = (0.0, 0.0, 0.0, 0.0)
    u: float = 0.0
    sat_theta: int = 0
    sat_phi: int = 0
    mode: FlightMode = FlightMode.HOLD
    armed: bool = False
    landed: int = mavlink.MAV_LANDED_STATE_ON_GROUND
    mission_seq: int = 0
    home: tuple = (0.0, 0.0, 0.0)  # the vehicle's home, paper's frame
    battery: float | None = None  # the vehicle's battery left (None: no vehicle)
    orbit: tuple | None = None  # the vehicle's circle in orbit mode (Vehicle.orbit)
    battery_ok: bool = True  # the battery allows arming (Vehicle.battery_refusal)


#: The registry: name -> default interval [s] (0: only on request), name -> builder
STREAMS: dict[str, float] = {}
BUILDERS: dict[str, Callable] = {}


def stream(name: str, interval: float):
    """Register a stream's builder(telemetry, snapshot) -> messages, at its rate."""
    def register(build):
        STREAMS[name], BUILDERS[name] = interval, build
        return build
    return register


class Telemetry:
    """Builds the streams' messages from the snapshot (the sender's thread reads it; the
    master's thread replaces it at each communication point)."""

    def __init__(self, origin, autopilot: int, w_max: float, u_max: float):
        self.origin = origin  # lat, lon, alt AMSL of the paper frame's origin
        self.autopilot = autopilot
        self.w_max, self.u_max = w_max, u_max
        self.snapshot = Snapshot()
        self._start_wall = time.monotonic()
        self._cache: tuple | None = None

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._start_wall) * 1000) & 0xFFFFFFFF

    def wire(self, s: Snapshot) -> tuple:
        """The snapshot in MAVLink's frames, converted once per snapshot: (n, e, d),
        (vn, ve, vd), (lat, lon, alt), (roll, pitch, yaw), FRD body rates."""
        cached = self._cache
        if cached is not None and cached[0] is s:
            return cached[1]
        n, e, d = frames.ned_from_paper(s.x, s.y, s.z)
        w = ((n, e, d), frames.ned_from_paper(s.vx, s.vy, s.vz),
             frames.global_from_ned(self.origin, n, e, d),
             frames.attitude_ned(s.psi, s.theta, s.phi), frames.body_rates_frd(s.p, s.q, s.r))
        self._cache = (s, w)
        return w

    def update(self, t: float, plant, controller, vehicle) -> None:
        """A new snapshot: the plant's state, the controller's saturations, the vehicle's
        mode, arming, landed state, mission item and home (none: armed as the
        controller is, on the ground below 1 cm)."""
        o = dict(zip(plant.OUTPUTS, plant.outputs, strict=True))
        c = dict(zip(controller.OUTPUTS, controller.outputs, strict=True))
        sat = [int(c.get(f"sat{i}_{a}", 0)) for a in ("theta", "phi") for i in range(1, 5)]
        battery, battery_ok = None, True
        if vehicle is not None:
            mode, armed, seq, home = vehicle.mode, vehicle.armed, vehicle.mission_current, \
                vehicle.home
            landed, battery, orbit = LANDED[vehicle.landed], vehicle.battery, vehicle.orbit
            battery_ok = vehicle.battery_refusal() is None
        else:
            mode, armed, seq, home = FlightMode.HOLD, getattr(controller, "armed", True), 0, \
                (0.0, 0.0, 0.0)
            landed = LANDED[LandedState.IN_AIR if o["z"] > 0.01 else LandedState.ON_GROUND]
            orbit = None
        self.snapshot = Snapshot(
            t, o["x"], o["y"], o["z"], o["psi"], o["theta"], o["phi"], o["vx"], o["vy"],
            o["vz"], o["p"], o["q"], o["r"], (o["w1"], o["w2"], o["w3"], o["w4"]), o["u"],
            sum(v << i for i, v in enumerate(sat[:4])), sum(v << i for i, v in enumerate(sat[4:])),
            mode, armed, landed, seq, home, battery, orbit, battery_ok)

    def heartbeat(self):
        s = self.snapshot
        return modes.heartbeat(s.mode, s.armed, self.autopilot)

    def messages(self, name: str) -> list:
        if name == "HEARTBEAT":
            return [self.heartbeat()]
        build = BUILDERS.get(name)
        return build(self, self.snapshot) if build else []

    def home_global(self, s: Snapshot | None = None) -> tuple[float, float, float]:
        s = s or self.snapshot
        return frames.global_from_ned(self.origin, *frames.ned_from_paper(*s.home))

    def battery(self) -> tuple[float, int]:
        """A simulated 3S battery: the vehicle's (QC_BAT_FLT_T), or, without a vehicle,
        draining with time (10 minutes to empty armed)."""
        s = self.snapshot
        remaining = s.battery if s.battery is not None else \
            max(0.0, 1.0 - s.t / 600.0) if s.armed else max(0.0, 1.0 - s.t / 6000.0)
        return 10.5 + 2.1 * remaining, int(round(100 * remaining))


@stream("SYS_STATUS", 1.0)
def _sys_status(tm, s):
    sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
               | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
               | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    healthy = sensors
    if not s.armed and (s.landed != mavlink.MAV_LANDED_STATE_ON_GROUND or not s.battery_ok):
        healthy &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK  # cannot arm: in the air, battery
    volt, rem = tm.battery()
    return [mavlink.MAVLink_sys_status_message(sensors, sensors, healthy, 200,
                                               int(volt * 1000), int(s.u * 1.5 * 100), rem,
                                               0, 0, 0, 0, 0, 0)]


@stream("ATTITUDE", 0.1)
def _attitude(tm, s):
    _, _, _, (roll, pitch, yaw), (p, q, r) = tm.wire(s)
    return [mavlink.MAVLink_attitude_message(tm.time_boot_ms(), roll, pitch, yaw, p, q, r)]


@stream("ATTITUDE_QUATERNION", 0.1)
def _attitude_quaternion(tm, s):
    _, _, _, _, (p, q, r) = tm.wire(s)
    quat = frames.quaternion_ned(s.psi, s.theta, s.phi)
    return [mavlink.MAVLink_attitude_quaternion_message(tm.time_boot_ms(), *quat, p, q, r,
                                                        [0.0] * 4)]


@stream("LOCAL_POSITION_NED", 0.1)
def _local_position(tm, s):
    (n, e, d), (vn, ve, vd), _, _, _ = tm.wire(s)
    return [mavlink.MAVLink_local_position_ned_message(tm.time_boot_ms(), n, e, d, vn, ve, vd)]


@stream("GLOBAL_POSITION_INT", 0.2)
def _global_position(tm, s):
    (n, e, d), (vn, ve, vd), (lat, lon, alt), (_, _, yaw), _ = tm.wire(s)
    hdg = int(round(math.degrees(yaw) % 360 * 100)) % 36000
    return [mavlink.MAVLink_global_position_int_message(
        tm.time_boot_ms(), frames.degE7(lat), frames.degE7(lon), frames.mm(alt),
        frames.mm(-d), frames.cm_s(vn), frames.cm_s(ve), frames.cm_s(vd), hdg)]


@stream("GPS_RAW_INT", 1.0)
def _gps(tm, s):
    _, (vn, ve, _), (lat, lon, alt), _, _ = tm.wire(s)
    return [mavlink.MAVLink_gps_raw_int_message(
        int(time.time() * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, frames.degE7(lat),
        frames.degE7(lon), frames.mm(alt), 80, 100, frames.cm_s(math.hypot(vn, ve)),
        int(round(math.degrees(math.atan2(ve, vn)) % 360 * 100)) % 36000, 14)]


@stream("HOME_POSITION", 2.0)
def _home(tm, s):
    lat, lon, alt = tm.home_global(s)
    return [mavlink.MAVLink_home_position_message(
        frames.degE7(lat), frames.degE7(lon), frames.mm(alt), 0.0, 0.0, 0.0,
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)]


@stream("ORBIT_EXECUTION_STATUS", 0.5)
def _orbit_status(tm, s):
    """While orbiting (as PX4 sends it, and QGroundControl draws the circle from it): the
    centre in MAV_FRAME_GLOBAL (lat, lon degE7, altitude AMSL), the radius positive for
    clockwise."""
    if s.orbit is None:
        return []
    cx, cy, cz, r, clockwise = s.orbit
    lat, lon, alt = frames.global_from_ned(tm.origin, *frames.ned_from_paper(cx, cy, cz))
    return [mavlink.MAVLink_orbit_execution_status_message(
        int(time.time() * 1e6), r if clockwise else -r, mavlink.MAV_FRAME_GLOBAL,
        frames.degE7(lat), frames.degE7(lon), alt)]


@stream("EXTENDED_SYS_STATE", 1.0)
def _extended(tm, s):
    return [mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                       s.landed)]


@stream("VFR_HUD", 0.25)
def _vfr_hud(tm, s):
    _, (vn, ve, vd), (_, _, alt), (_, _, yaw), _ = tm.wire(s)
    u_max = tm.u_max
    return [mavlink.MAVLink_vfr_hud_message(
        math.hypot(vn, ve), math.hypot(vn, ve), int(math.degrees(yaw) % 360),
        int(round(100 * s.u / u_max)) if u_max > 0 else 0, alt, -vd)]


@stream("BATTERY_STATUS", 1.0)
def _battery(tm, s):
    volt, rem = tm.battery()
    cells = [int(volt * 1000 / 3)] * 3 + [65535] * 7
    return [mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500, cells,
        int(s.u * 1.5 * 100), -1, -1, rem)]


@stream("SERVO_OUTPUT_RAW", 0.5)
def _servo(tm, s):
    wmax = tm.w_max or 1.0
    pwm = [int(1000 + 1000 * min(max(w / wmax, 0.0), 1.0)) for w in s.w]
    return [mavlink.MAVLink_servo_output_raw_message(int(time.time() * 1e6) & 0xFFFFFFFF, 0,
                                                     *pwm, 0, 0, 0, 0)]


@stream("NAMED_VALUE_FLOAT", 0.5)
def _saturation(tm, s):
    tb = tm.time_boot_ms()
    return [mavlink.MAVLink_named_value_float_message(tb, b"SAT_THETA", float(s.sat_theta)),
            mavlink.MAVLink_named_value_float_message(tb, b"SAT_PHI", float(s.sat_phi))]


@stream("MISSION_CURRENT", 1.0)
def _mission_current(tm, s):
    return [mavlink.MAVLink_mission_current_message(s.mission_seq)]


@stream("AUTOPILOT_VERSION", 0.0)
def _autopilot_version(tm, s):
    return [mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES, (1 << 24) | (15 << 16) | (0 << 8) | 255, 0, 0, 0, [0] * 8, [0] * 8,
        [0] * 8, 0, 0, 0x5143534D)]


class ProtocolVersion(mavlink.MAVLink_message):
    """PROTOCOL_VERSION (id 300, CRC extra 217, 22 bytes: version, min_version,
    max_version as uint16, then two 8-byte hashes), which pymavlink's dialects lack: the
    MAVLink versions the vehicle speaks (x 100). QGroundControl requests it on connecting
    and speaks MAVLink 1 to a vehicle that does not answer."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash",
                  "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name: dict = {}
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8s8s")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int,
                 spec_version_hash: bytes = bytes(8), library_version_hash: bytes = bytes(8)):
        super().__init__(ProtocolVersion.id, ProtocolVersion.msgname)
        self._fieldnames = ProtocolVersion.fieldnames
        self._instance_field, self._instance_offset = None, -1
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash = spec_version_hash
        self.library_version_hash = library_version_hash

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.version, self.min_version, self.max_version, self.spec_version_hash,
            self.library_version_hash), force_mavlink1=force_mavlink1)


@stream("PROTOCOL_VERSION", 0.0)
def _protocol_version(tm, s):
    return [ProtocolVersion(200, 100, 200)]


@stream("CURRENT_MODE", 2.0)
def _current_mode(tm, s):
    return [modes.current_mode(s.mode)]


def event_messages(e) -> list:
    """The messages of a vehicle's event (other than a text): MISSION_ITEM_REACHED,
    MISSION_CURRENT, and CURRENT_MODE when the mode changes (MAVLink asks for it on every
    change and at a low rate: the CURRENT_MODE stream's 0.5 Hz)."""
    if e.kind == "reached":
        return [mavlink.MAVLink_mission_item_reached_message(e.seq)]
    if e.kind == "current":
        return [mavlink.MAVLink_mission_current_message(e.seq)]
    if e.kind == "mode":
        return [modes.current_mode(FlightMode(e.text))]
    return []


STREAM_IDS = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}", None): n for n in STREAMS}
STREAM_IDS[ProtocolVersion.id] = "PROTOCOL_VERSION"
STREAM_IDS[modes.dev.MAVLINK_MSG_ID_CURRENT_MODE] = "CURRENT_MODE"
STREAM_IDS.pop(None)
STREAM_IDS[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = "HEARTBEAT"
