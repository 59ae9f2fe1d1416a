"""A ground station that connects to the vehicle and flies it the way QGroundControl does,
written from QGroundControl's source (mavlink/qgroundcontrol; each constant names the file
it comes from). QGroundControl cannot run here; this is its behaviour on the wire, not
its code: the initial-connect sequence in its order with its timeouts and retry counts,
what its setup pages and toolbar then show, and the Fly view's buttons as its PX4 plugin
sends them.

Every wait is bounded (wall-clock, as QGroundControl's timers are). Where QGroundControl
would fall back (MAVLink 1 for a missing PROTOCOL_VERSION, assumed capabilities for a
missing AUTOPILOT_VERSION, the deprecated COMPONENT_INFORMATION, skipping the geofence or
rally load of a vehicle without their capability bits, built-in modes when AVAILABLE_MODES
fails) or show an error (a parameter it could not load, a command the vehicle did not
answer or refused), this station raises :class:`QGCError` instead.

Sources (read from the `code` corpus):
- src/Vehicle/InitialConnectStateMachine.{h,cc}: the order of the connect steps;
- src/Vehicle/Vehicle.{h,cc}: sendMavCommand's retries, requestMessage, readyToFly;
- src/Vehicle/StandardModes.cc; src/Vehicle/ComponentInformation/
  ComponentInformationManager.cc, CompInfoGeneral.cc; src/Vehicle/FTPManager.{h,cc};
- src/FactSystem/ParameterManager.{h,cc}; src/MissionManager/PlanManager.{h,cc};
- src/AutoPilotPlugins/PX4/*Component.cc (setupComplete); src/UI/toolbar/
  MainStatusIndicator.qml ("Ready To Fly");
- src/FirmwarePlugin/FirmwarePlugin.cc, src/FirmwarePlugin/PX4/PX4FirmwarePlugin.cc: the
  guided actions, mode changes and arming of the Fly view.
"""

from __future__ import annotations

import gzip
import json
import lzma
import math
import socket
import struct
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import development as mavlink

from helpers import lat_lon, north_east

C = mavlink

# ---- constants, each from the QGroundControl file named ---------------------------------
QGC_SYSTEM_ID = 255  # MAVLinkProtocol: QGroundControl's default system id
QGC_COMPONENT_ID = C.MAV_COMP_ID_MISSIONPLANNER  # MAVLinkProtocol::getComponentId()
GCS_HEARTBEAT_S = 1.0  # MAVLinkProtocol / MultiVehicleManager: the GCS heartbeat, 1 Hz
# Vehicle.h: _mavCommandMaxRetryCount, _mavCommandAckTimeoutMSecs,
# _mavCommandResponseCheckTimeoutMSecs (the ack timeout is checked every 500 ms)
MAV_CMD_MAX_TRIES = 3
MAV_CMD_ACK_TIMEOUT_S = 3.0
MAV_CMD_RESPONSE_CHECK_S = 0.5
# Vehicle.cc (_sendMavCommandFromList, requestMessage): after the ACK, the requested message
# is waited for 1000 ms
REQUEST_MESSAGE_WAIT_S = 1.0
# ParameterManager.cc / .h: _initialRequestTimeoutTimer 5000 ms, _maxInitialRequestListRetry
# 4, _waitingParamTimeoutTimer 3000 ms, maxBatchSize 10 (_fillIndexBatchQueue),
# _maxInitialLoadRetrySingleParam 5, kParamRequestReadRetryCount 2,
# kWaitForParamValueAckMs 1000
PARAM_INITIAL_REQUEST_TIMEOUT_S = 5.0
PARAM_MAX_INITIAL_REQUEST_LIST_RETRY = 4
PARAM_WAITING_TIMEOUT_S = 3.0
PARAM_MAX_BATCH = 10
PARAM_MAX_RETRY_SINGLE = 5
PARAM_REQUEST_READ_RETRIES = 2
PARAM_VALUE_ACK_S = 1.0
# PlanManager.h: _ackTimeoutMilliseconds 1500, _retryTimeoutMilliseconds 250,
# _maxRetryCount 5
PLAN_ACK_TIMEOUT_S = 1.5
PLAN_RETRY_TIMEOUT_S = 0.25
PLAN_MAX_RETRY = 5
# FTPManager.h: _ackOrNakTimeoutMsecs 1000, _maxRetry 3
FTP_ACK_TIMEOUT_S = 1.0
FTP_MAX_RETRY = 3
# FirmwarePlugin.cc: _setFlightModeAndValidate tries 3 times, waiting 13 x 100 ms each;
# _armVehicleAndValidate sends once and waits 15 x 100 ms
MODE_TRIES, MODE_WAIT_S = 3, 1.3
ARM_WAIT_S = 1.5
# PX4FirmwarePlugin.cc (_handleAutopilotVersion): QGroundControl warns below PX4 1.4.1
PX4_MIN_VERSION = (1, 4, 1)
# PlanManager / QGCMAVLink: MAV_MISSION_TYPE
MISSION, FENCE, RALLY = (C.MAV_MISSION_TYPE_MISSION, C.MAV_MISSION_TYPE_FENCE,
                         C.MAV_MISSION_TYPE_RALLY)
# GeoFenceManager.cc (_planManagerLoadComplete): the fence items it takes
FENCE_COMMANDS = {C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                  C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                  C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                  C.MAV_CMD_NAV_FENCE_RETURN_POINT}
# ComponentInformationManager / CompInfo: COMP_METADATA_TYPE
COMP_METADATA_TYPE_GENERAL, COMP_METADATA_TYPE_PARAMETER = 0, 1
COMP_METADATA_TYPE_EVENTS, COMP_METADATA_TYPE_ACTUATORS = 4, 5
# FactMetaData::stringToType: the metadata's types; and the PARAM_VALUE type of each
FACT_TYPES = {"Uint8": C.MAV_PARAM_TYPE_UINT8, "Int8": C.MAV_PARAM_TYPE_INT8,
              "Uint16": C.MAV_PARAM_TYPE_UINT16, "Int16": C.MAV_PARAM_TYPE_INT16,
              "Uint32": C.MAV_PARAM_TYPE_UINT32, "Int32": C.MAV_PARAM_TYPE_INT32,
              "Uint64": C.MAV_PARAM_TYPE_UINT64, "Int64": C.MAV_PARAM_TYPE_INT64,
              "Float": C.MAV_PARAM_TYPE_REAL32, "Double": C.MAV_PARAM_TYPE_REAL64}
MSG_ID_PROTOCOL_VERSION, MSG_ID_COMPONENT_INFORMATION, MSG_ID_COMPONENT_METADATA = 300, 395, 397
# PX4FirmwarePlugin.cc: _modeEnumToString (PX4's custom mode: main << 16 | sub << 24)
PX4_MODES = {(1, 0): "Manual", (2, 0): "Altitude", (3, 0): "Position", (3, 1): "Orbit",
             (4, 1): "Ready", (4, 2): "Takeoff", (4, 3): "Hold", (4, 4): "Mission",
             (4, 5): "Return", (4, 6): "Land", (4, 7): "Return to Groundstation",
             (4, 8): "Follow Me", (4, 9): "Precision Land", (5, 0): "Acro",
             (6, 0): "Offboard", (7, 0): "Stabilized", (8, 0): "Rattitude"}
PX4_CUSTOM = {name: (main << 16) | (sub << 24) for (main, sub), name in PX4_MODES.items()}
# FTPManager / MavlinkFTP: opcodes and errors
FTP_TERMINATE, FTP_RESET, FTP_OPEN_RO, FTP_READ, FTP_BURST = 1, 2, 4, 5, 15
FTP_ACK, FTP_NAK = 128, 129
FTP_ERR_EOF = 6
FTP_HEADER = struct.Struct("<HBBBBBxI")  # seq, session, opcode, size, req_opcode, burst, offset
FTP_DATA = 239
#: A bound of each transfer as a whole (this station's, far past QGroundControl's own
#: timeouts, which a vehicle answering wrongly for ever could otherwise keep renewing)
OPERATION_BOUND_S = 60.0


class QGCError(AssertionError):
    """What QGroundControl would show as an error, or where it would fall back."""


@dataclass
class Telemetry:
    """What QGroundControl's Vehicle keeps from the streams."""

    base_mode: int = 0
    custom_mode: int | None = None
    heartbeats: int = 0
    lat: float | None = None
    lon: float | None = None
    alt_amsl: float | None = None
    alt_rel: float | None = None
    heading: float | None = None  # deg, GLOBAL_POSITION_INT.hdg
    yaw: float | None = None  # rad, ATTITUDE
    home: tuple | None = None  # lat, lon, alt AMSL (HOME_POSITION)
    landed_state: int | None = None
    sys_status: object = None
    reached: list = field(default_factory=list)
    mission_current: int | None = None
    #: Vehicle::_handleOrbitExecutionStatus: the orbit circle on the map (centre lat, lon,
    #: |radius|, clockwise when the radius is positive) and "orbit active"
    orbit: tuple | None = None

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)


def payload(m) -> bytes:
    """The payload of a message pymavlink does not know (MAVLink 2: zero-truncated)."""
    buf = bytes(m.get_msgbuf())
    hdr = 10 if buf[0] == 0xFD else 6
    return buf[hdr:hdr + buf[1]]


class QGC:
    """QGroundControl's side of one UDP link to the vehicle at 127.0.0.1: it listens on
    ``port`` (where ``quadcosim serve`` sends with udpout) and answers the sender."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.mav = C.MAVLink(None, srcSystem=QGC_SYSTEM_ID, srcComponent=QGC_COMPONENT_ID)
        self.mav.robust_parsing = True
        self.peer = None
        self.sysid = None
        self.compid = None
        self.tm = Telemetry()
        self.queue: list = []
        self.problems: list[str] = []  # error STATUSTEXTs (severity <= WARNING)
        self.texts: list[str] = []
        self._next_hb = 0.0
        self._watched: dict[int, list] = {}
        self.capabilities = None
        self.max_proto_version = None
        self.available_modes: dict[int, str] = {}
        self.params: dict[str, tuple] = {}  # name -> (value, type, index)
        self.param_count = None
        self.param_metadata: dict[str, dict] = {}
        self.general_metadata = None
        self.plans: dict[int, list] = {}
        self._ftp_seq = 0  # FTPManager::_expectedIncomingSeqNumber (kept across operations)
        self.log: list[str] = []  # the steps, for the report of a failure
        self._t0 = time.monotonic()

    # ---- the link ---------------------------------------------------------------------
    def note(self, text: str) -> None:
        """A step, with the wall-clock seconds since this station started."""
        self.log.append(f"{time.monotonic() - self._t0:6.2f} {text}")

    def close(self):
        self.sock.close()

    def send(self, msg) -> None:
        if self.peer is not None:
            self.sock.sendto(msg.pack(self.mav), self.peer)

    def _heartbeat(self, now: float) -> None:
        if self.peer is not None and now >= self._next_hb:
            self._next_hb = now + GCS_HEARTBEAT_S
            self.send(C.MAVLink_heartbeat_message(C.MAV_TYPE_GCS, C.MAV_AUTOPILOT_INVALID,
                                                  C.MAV_MODE_MANUAL_ARMED, 0,
                                                  C.MAV_STATE_ACTIVE, 3))

    def next(self, deadline: float):
        """The next message from the vehicle, or None at ``deadline`` (wall clock);
        every message updates the telemetry first."""
        while True:
            if self.queue:
                return self.queue.pop(0)
            now = time.monotonic()
            self._heartbeat(now)
            if now >= deadline:
                return None
            self.sock.settimeout(max(0.001, min(deadline, self._next_hb) - now))
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            if self.peer is None:
                self.peer = addr
            for m in self.mav.parse_buffer(data) or ():
                if self._observe(m):
                    self.queue.append(m)

    def _observe(self, m) -> bool:
        if m.get_type() == "BAD_DATA":
            return False
        t, tm = m.get_type(), self.tm
        if self.sysid is not None and _source(m)[0] != self.sysid:
            return False
        mid = int(t[8:]) if t.startswith("UNKNOWN_") else m.get_msgId()
        if mid in self._watched:
            self._watched[mid].append(m)
        if t == "HEARTBEAT" and m.get_srcComponent() == self.compid:
            tm.base_mode, tm.custom_mode = m.base_mode, m.custom_mode
            tm.heartbeats += 1
        elif t == "GLOBAL_POSITION_INT":
            tm.lat, tm.lon = m.lat / 1e7, m.lon / 1e7
            tm.alt_amsl, tm.alt_rel = m.alt / 1000.0, m.relative_alt / 1000.0
            tm.heading = m.hdg / 100.0 if m.hdg != 65535 else None
        elif t == "ATTITUDE":
            tm.yaw = m.yaw
        elif t == "HOME_POSITION":
            tm.home = (m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)
        elif t == "EXTENDED_SYS_STATE":
            tm.landed_state = m.landed_state
        elif t == "SYS_STATUS":
            tm.sys_status = m
        elif t == "MISSION_ITEM_REACHED":
            tm.reached.append(m.seq)
        elif t == "MISSION_CURRENT":
            tm.mission_current = m.seq
        elif t == "ORBIT_EXECUTION_STATUS":
            tm.orbit = (m.x / 1e7, m.y / 1e7, abs(m.radius), m.radius > 0)
        elif t == "STATUSTEXT":
            text = m.text.rstrip("\x00") if isinstance(m.text, str) else m.text.decode(
                errors="replace").rstrip("\x00")
            self.texts.append(text)
            if m.severity <= C.MAV_SEVERITY_WARNING:
                self.problems.append(f"[{m.severity}] {text}")
        return True

    def wait(self, what: str, cond, timeout: float):
        """Pump until ``cond(telemetry)`` holds (bounded); the condition's value."""
        end = time.monotonic() + timeout
        while True:
            v = cond(self.tm)
            if v:
                return v
            if time.monotonic() >= end:
                raise QGCError(f"{what}: not seen within {timeout:g} s")
            self.next(min(end, time.monotonic() + 0.05))

    # ---- geometry (QGeoCoordinate's spherical earth) -----------------------------------
    def north_east(self, lat, lon) -> tuple[float, float]:
        return north_east(self.tm.home, lat, lon)

    def coordinate(self, north: float, east: float) -> tuple[float, float]:
        return lat_lon(self.tm.home, north, east)

    def position(self) -> tuple[float, float, float]:
        """North, east [m] from home and the altitude above home [m]."""
        n, e = self.north_east(self.tm.lat, self.tm.lon)
        return n, e, self.tm.alt_rel

    @property
    def flight_mode(self) -> str:
        """Vehicle::flightMode(): PX4FirmwarePlugin's name of the heartbeat's custom mode."""
        cm = self.tm.custom_mode
        if cm is None:
            return ""
        return PX4_MODES.get(((cm >> 16) & 0xFF, (cm >> 24) & 0xFF), f"Unknown {cm}")

    # ---- commands (Vehicle::sendMavCommand, requestMessage) ----------------------------
    def _command_message(self, cmd, p, frame):
        if frame is None:
            return C.MAVLink_command_long_message(self.sysid, self.compid, cmd, 0, *p)
        # Vehicle::_sendMavCommandFromList: COMMAND_INT's x, y are param 5, 6 x 1e7 in a
        # global frame
        x, y = (int(p[4]), int(p[5])) if frame == C.MAV_FRAME_MISSION else (
            _e7(p[4]), _e7(p[5]))
        return C.MAVLink_command_int_message(self.sysid, self.compid, frame, cmd, 0, 0,
                                             p[0], p[1], p[2], p[3], x, y, p[6])

    def command(self, cmd: int, *params: float, frame: int | None = None,
                watch: list | None = None) -> int:
        """Send a command as Vehicle::sendMavCommand(Int) does: MAV_CMD_MAX_TRIES sends,
        each waiting MAV_CMD_ACK_TIMEOUT_S (checked every MAV_CMD_RESPONSE_CHECK_S); the
        ACK's result. ``watch`` (requestMessage): a message arriving first ends it."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        name = C.enums["MAV_CMD"][cmd].name if cmd in C.enums["MAV_CMD"] else str(cmd)
        for _ in range(MAV_CMD_MAX_TRIES):
            self.send(self._command_message(cmd, p, frame))
            sent = time.monotonic()
            # the check runs every 500 ms: a resend comes at the first check past 3000 ms
            deadline = sent + MAV_CMD_ACK_TIMEOUT_S + MAV_CMD_RESPONSE_CHECK_S
            while True:
                m = self.next(deadline)
                if watch:
                    return C.MAV_RESULT_ACCEPTED
                if m is None:
                    break
                if m.get_type() == "COMMAND_ACK" and m.command == cmd and \
                        m.get_srcComponent() == self.compid:
                    if m.result == C.MAV_RESULT_IN_PROGRESS:
                        continue
                    self.note(f"{name}: {C.enums['MAV_RESULT'][m.result].name}")
                    return m.result
        raise QGCError(f"Vehicle did not respond to command: {name}")

    def command_accepted(self, cmd: int, *params: float, frame: int | None = None) -> None:
        """A Fly-view command (show error): anything but ACCEPTED is an error QGC shows."""
        r = self.command(cmd, *params, frame=frame)
        if r != C.MAV_RESULT_ACCEPTED:
            raise QGCError(f"{C.enums['MAV_CMD'][cmd].name} command "
                           f"{C.enums['MAV_RESULT'][r].name}")

    def request_message(self, msg_id: int, param2: float = 0.0, what: str = ""):
        """Vehicle::requestMessage: REQUEST_MESSAGE with sendMavCommand's retries, then
        the message within REQUEST_MESSAGE_WAIT_S of the ACK (it may come first)."""
        what = what or str(msg_id)
        got: list = []
        self._watched[msg_id] = got
        try:
            r = self.command(C.MAV_CMD_REQUEST_MESSAGE, msg_id, param2, watch=got)
            if got:
                return got[0]
            if r != C.MAV_RESULT_ACCEPTED:
                raise QGCError(f"REQUEST_MESSAGE {what}: command error "
                               f"({C.enums['MAV_RESULT'][r].name})")
            end = time.monotonic() + REQUEST_MESSAGE_WAIT_S
            while not got:
                if self.next(end) is None:
                    raise QGCError(f"REQUEST_MESSAGE {what}: command acked but message "
                                   "never received")
            return got[0]
        except QGCError as e:
            if "did not respond" in str(e):
                raise QGCError(f"REQUEST_MESSAGE {what}: command never acked") from e
            raise
        finally:
            del self._watched[msg_id]

    # ---- the initial connect (InitialConnectStateMachine) ------------------------------
    def connect(self, timeout: float = 10.0) -> None:
        """Heartbeat, then InitialConnectStateMachine's states in its order
        (_rgStates): AUTOPILOT_VERSION, PROTOCOL_VERSION, standard modes, component
        information, parameters, mission, geofence, rally points."""
        end = time.monotonic() + timeout
        while self.sysid is None:
            m = self.next(end)
            if m is None:
                raise QGCError("no heartbeat from the vehicle")
            if m.get_type() == "HEARTBEAT" and m.type != C.MAV_TYPE_GCS:
                if m.autopilot != C.MAV_AUTOPILOT_PX4:
                    raise QGCError(f"autopilot {m.autopilot}: not PX4 (the generic plugin "
                                   "has no guided actions)")
                self.sysid, self.compid = m.get_srcSystem(), m.get_srcComponent()
                self.tm.base_mode, self.tm.custom_mode = m.base_mode, m.custom_mode
        self.note(f"vehicle {self.sysid}/{self.compid}")
        self.request_autopilot_version()
        self.request_protocol_version()
        self.request_standard_modes()
        self.request_component_information()
        self.load_parameters()
        # Vehicle::_parametersReady -> _sendQGCTimeToVehicle
        self.send(C.MAVLink_system_time_message(int(time.time() * 1e6), 0))
        for mission_type in (MISSION, FENCE, RALLY):
            self.plan_read(mission_type)

    def request_autopilot_version(self) -> None:
        """_stateRequestAutopilotVersion: a failure sets assumed capabilities (a fallback)."""
        try:
            m = self.request_message(C.MAVLINK_MSG_ID_AUTOPILOT_VERSION, what="AUTOPILOT_VERSION")
        except QGCError as e:
            raise QGCError(f"{e}: QGC would assume capabilities (fall-back)") from e
        self.capabilities = m.capabilities
        v = m.flight_sw_version
        version = ((v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF)
        if v == 0 or version < PX4_MIN_VERSION:
            raise QGCError(f"PX4 version {version}: QGC warns it supports 1.4.1 and above")
        self.note(f"AUTOPILOT_VERSION {version} capabilities {m.capabilities:#x}")

    def request_protocol_version(self) -> None:
        """_stateRequestProtocolVersion: without it QGC falls back to MAVLink 1."""
        try:
            m = self.request_message(MSG_ID_PROTOCOL_VERSION, what="PROTOCOL_VERSION")
        except QGCError as e:
            raise QGCError(f"{e}: QGC would fall back to MAVLink 1") from e
        version, min_version, max_version = struct.unpack("<HHH", payload(m)[:6].ljust(6, b"\0"))
        self.max_proto_version = max_version
        if max_version < 200:
            raise QGCError(f"PROTOCOL_VERSION max_version {max_version}: MAVLink 1 only")

    def request_standard_modes(self) -> None:
        """StandardModes::request (the daily build; a release build skips it): AVAILABLE_MODES
        by index from 1 until mode_index >= number_modes; a failure leaves QGC's own list."""
        index = 1
        for _ in range(256):
            try:
                m = self.request_message(C.MAVLINK_MSG_ID_AVAILABLE_MODES, index,
                                         what=f"AVAILABLE_MODES {index}")
            except QGCError as e:
                raise QGCError(f"{e}: failed to retrieve available modes (fall-back)") from e
            name = m.mode_name.rstrip("\x00") if isinstance(m.mode_name, str) else \
                m.mode_name.decode(errors="replace").rstrip("\x00")
            self.available_modes[m.custom_mode] = name
            if m.mode_index >= m.number_modes:
                return
            index = m.mode_index + 1
        raise QGCError("AVAILABLE_MODES: no end")

    def request_component_information(self) -> None:
        """ComponentInformationManager: COMPONENT_METADATA (else the deprecated
        COMPONENT_INFORMATION: a fall-back), the general metadata over MAVLink FTP, then
        each metadata type it lists (the parameter metadata)."""
        try:
            m = self.request_message(MSG_ID_COMPONENT_METADATA, what="COMPONENT_METADATA")
        except QGCError as e:
            raise QGCError(f"{e}: QGC would try COMPONENT_INFORMATION (fall-back)") from e
        body = payload(m).ljust(108, b"\0")
        _t, _crc = struct.unpack("<II", body[:8])
        uri = body[8:108].split(b"\0")[0].decode()
        if not uri.lower().startswith("mftp://"):
            raise QGCError(f"COMPONENT_METADATA uri {uri!r}: not MAVLink FTP")
        general = self._json(uri, self.ftp_download(uri))
        # CompInfoGeneral::setJson
        if general.get("version") != 1 or not isinstance(general.get("metadataTypes"), list):
            raise QGCError("general metadata: version 1 and metadataTypes required")
        types = {}
        for t in general["metadataTypes"]:
            if isinstance(t, dict) and "type" in t and t.get("uri") and "fileCrc" in t:
                types[t["type"]] = t
        self.general_metadata = general
        if COMP_METADATA_TYPE_PARAMETER not in types:
            raise QGCError("general metadata lists no parameter metadata (uri and fileCrc)")
        uri = types[COMP_METADATA_TYPE_PARAMETER]["uri"]
        params = self._json(uri, self.ftp_download(uri))
        if params.get("version") != 1 or not isinstance(params.get("parameters"), list):
            raise QGCError("parameter metadata: version 1 and parameters required")
        # CompInfoParam::setJson -> FactMetaData::createFromJsonObject: name and type
        # required, the type one of FactMetaData's
        for p in params["parameters"]:
            if not isinstance(p, dict) or "name" not in p or p.get("type") not in FACT_TYPES:
                raise QGCError(f"parameter metadata: entry without a name or a known type: "
                               f"{str(p)[:80]}")
        self.param_metadata = {p["name"]: p for p in params["parameters"]}
        # the other types the general metadata lists, in ComponentInformationManager's
        # order (events, actuators): downloaded too
        for t in (COMP_METADATA_TYPE_EVENTS, COMP_METADATA_TYPE_ACTUATORS):
            if t in types:
                uri = types[t]["uri"]
                self._json(uri, self.ftp_download(uri))

    @staticmethod
    def _json(uri: str, data: bytes):
        """QGCCompression::decompressIfNeeded, then the JSON."""
        if uri.endswith(".xz"):
            data = lzma.decompress(data)
        elif uri.endswith(".gz"):
            data = gzip.decompress(data)
        try:
            return json.loads(data)
        except ValueError as e:
            raise QGCError(f"{uri}: not JSON ({e})") from e

    # ---- MAVLink FTP (FTPManager::download) --------------------------------------------
    def _ftp_send(self, comp, opcode, session=0, offset=0, size=0, data=b"") -> None:
        """_sendRequestExpectAck: the sequence number is one past the last incoming."""
        seq = (self._ftp_seq + 1) & 0xFFFF
        self._ftp_seq = (self._ftp_seq + 2) & 0xFFFF
        body = FTP_HEADER.pack(seq, session, opcode, size, 0, 0, offset) + data
        self.send(C.MAVLink_file_transfer_protocol_message(
            0, self.sysid, comp, list(body.ljust(251, b"\0"))))

    def _ftp_reply(self, deadline):
        while True:
            m = self.next(deadline)
            if m is None:
                return None
            if m.get_type() != "FILE_TRANSFER_PROTOCOL" or m.target_system != QGC_SYSTEM_ID:
                continue
            raw = bytes(m.payload)
            seq, session, opcode, size, req, burst, offset = FTP_HEADER.unpack(raw[:12])
            return dict(seq=seq, session=session, opcode=opcode, size=size, req=req,
                        burst=burst, offset=offset, data=raw[12:12 + size])

    def ftp_download(self, uri: str) -> bytes:
        """OpenFileRO, BurstReadFile (holes noted), ReadFile for the holes, ResetSessions;
        the size must match what OpenFileRO said (checksize)."""
        path, comp = uri[len("mftp://"):], self.compid
        if path.startswith("[;comp="):
            comp, path = int(path[7:path.index("]")]), path[path.index("]") + 1:]
        self.note(f"FTP {path}")
        # OpenFileRO: a timeout fails the download (no retry)
        self._ftp_send(comp, FTP_OPEN_RO, size=len(path.encode()), data=path.encode())
        end = time.monotonic() + FTP_ACK_TIMEOUT_S
        while True:
            r = self._ftp_reply(end)
            if r is None:
                raise QGCError(f"FTP {path}: OpenFileRO timed out")
            if r["req"] == FTP_OPEN_RO and r["seq"] == self._ftp_seq:
                break
        if r["opcode"] != FTP_ACK or r["size"] != 4:
            raise QGCError(f"FTP {path}: OpenFileRO refused ({_nak(r)})")
        session, file_size = r["session"], struct.unpack("<I", r["data"][:4])[0]
        buf = bytearray(file_size)
        missing: list[list[int]] = []
        written = 0
        expected_offset = 0
        retries = 0

        def burst(first: bool):
            nonlocal retries
            if first:
                retries = 0
            else:
                self._ftp_seq = (self._ftp_seq - 2) & 0xFFFF
            self._ftp_send(comp, FTP_BURST, session, expected_offset, FTP_DATA)

        burst(True)
        end = time.monotonic() + FTP_ACK_TIMEOUT_S
        bound = time.monotonic() + OPERATION_BOUND_S
        while True:
            _within(bound, f"FTP {path}")
            r = self._ftp_reply(end)
            if r is None:
                retries += 1
                if retries > FTP_MAX_RETRY:
                    raise QGCError(f"FTP {path}: burst read retries exceeded")
                burst(False)
                end = time.monotonic() + FTP_ACK_TIMEOUT_S
                continue
            if r["req"] != FTP_BURST or r["session"] != session:
                continue
            if r["opcode"] == FTP_ACK:
                if r["seq"] < self._ftp_seq:
                    continue
                if r["offset"] != expected_offset:
                    if r["offset"] < expected_offset:
                        end = time.monotonic() + FTP_ACK_TIMEOUT_S
                        continue
                    missing.append([expected_offset, r["offset"] - expected_offset])
                if r["offset"] + r["size"] > file_size:
                    raise QGCError(f"FTP {path}: data past the size OpenFileRO gave")
                buf[r["offset"]:r["offset"] + r["size"]] = r["data"]
                written += r["size"]
                expected_offset = r["offset"] + r["size"]
                if r["burst"]:
                    self._ftp_seq = r["seq"]
                    burst(True)
                else:
                    self._ftp_seq = (r["seq"] + 1) & 0xFFFF
                end = time.monotonic() + FTP_ACK_TIMEOUT_S
            elif r["opcode"] == FTP_NAK:
                if r["data"][:1] == bytes([FTP_ERR_EOF]):
                    if r["seq"] != self._ftp_seq:
                        self._ftp_seq = r["seq"]
                        burst(True)
                        end = time.monotonic() + FTP_ACK_TIMEOUT_S
                        continue
                    break
                raise QGCError(f"FTP {path}: burst read refused ({_nak(r)})")
        # _fillMissingBlocks: ReadFile for each hole
        while missing:
            _within(bound, f"FTP {path}")
            offset, count = missing[0]
            n = min(FTP_DATA, count)
            retries = 0
            self._ftp_send(comp, FTP_READ, session, offset, n)
            end = time.monotonic() + FTP_ACK_TIMEOUT_S
            while True:
                _within(bound, f"FTP {path}")
                r = self._ftp_reply(end)
                if r is None or (r["req"] == FTP_READ and r["seq"] == self._ftp_seq
                                 and r["session"] == session and r["opcode"] == FTP_ACK
                                 and r["offset"] != offset):
                    retries += 1
                    if retries > FTP_MAX_RETRY:
                        raise QGCError(f"FTP {path}: read of a missing block failed")
                    self._ftp_seq = (self._ftp_seq - 2) & 0xFFFF
                    self._ftp_send(comp, FTP_READ, session, offset, n)
                    end = time.monotonic() + FTP_ACK_TIMEOUT_S
                    continue
                if r["req"] != FTP_READ or r["seq"] != self._ftp_seq or \
                        r["session"] != session:
                    continue
                if r["opcode"] != FTP_ACK:
                    raise QGCError(f"FTP {path}: read of a missing block refused ({_nak(r)})")
                buf[offset:offset + r["size"]] = r["data"]
                written += r["size"]
                missing[0] = [offset + r["size"], count - r["size"]]
                if missing[0][1] <= 0:
                    missing.pop(0)
                break
        if written != file_size:
            raise QGCError(f"FTP {path}: {written} bytes of {file_size}")
        # ResetSessions: its timeout or NAK still completes the download
        self._ftp_send(comp, FTP_RESET)
        end = time.monotonic() + FTP_ACK_TIMEOUT_S
        while (r := self._ftp_reply(end)) is not None:
            if r["req"] == FTP_RESET and r["seq"] == self._ftp_seq:
                break
        return bytes(buf)

    # ---- parameters (ParameterManager) --------------------------------------------------
    def _param_read(self, index: int) -> None:
        self.send(C.MAVLink_param_request_read_message(self.sysid, self.compid, b"", index))

    def load_parameters(self) -> None:
        """refreshAllParameters and the initial load: PARAM_REQUEST_LIST (to all
        components), retried while nothing comes; then, when PARAM_VALUEs stop for
        PARAM_WAITING_TIMEOUT_S, the missing indices re-requested by PARAM_REQUEST_READ in
        batches; "parameters ready" when nothing is missing and the default component's
        parameters are in, with "missing parameters" if any index was given up."""
        def send_list():
            self.send(C.MAVLink_param_request_list_message(self.sysid, 0))

        send_list()
        initial_active, initial_deadline, initial_retries = True, \
            time.monotonic() + PARAM_INITIAL_REQUEST_TIMEOUT_S, 0
        waiting: dict[int, dict[int, int]] = {}  # comp -> index -> retries
        counts: dict[int, int] = {}
        values: dict[int, dict[str, tuple]] = {}
        failed: list[tuple[int, int]] = []
        batch: list[int] = []
        batch_active = False
        waiting_deadline = None
        waiting_for_default = False
        reads: dict[int, list] = {}  # index -> [deadline, sends left] (PARAM_REQUEST_READ)

        def fill_batch(timeout: bool) -> bool:
            if not batch_active:
                return False
            if timeout:
                batch.clear()
            for comp, idxs in waiting.items():
                for idx in sorted(idxs):
                    if idx in batch:
                        continue
                    if len(batch) > PARAM_MAX_BATCH:
                        break
                    idxs[idx] += 1
                    if idxs[idx] > PARAM_MAX_RETRY_SINGLE:
                        failed.append((comp, idx))
                        del idxs[idx]
                    else:
                        batch.append(idx)
                        self._param_read(idx)
                        reads[idx] = [time.monotonic() + PARAM_VALUE_ACK_S,
                                      PARAM_REQUEST_READ_RETRIES]
            return bool(batch)

        def complete() -> bool:
            return all(not w for w in waiting.values()) and self.compid in values

        end = time.monotonic() + 2 * OPERATION_BOUND_S  # the whole load, far past QGC's
        while True:
            timers = [t for t in (initial_deadline if initial_active else None,
                                  waiting_deadline, end) if t is not None]
            timers += [r[0] for r in reads.values()]
            m = self.next(min(timers))
            now = time.monotonic()
            if now >= end:
                raise QGCError("parameters: the load did not end")
            if m is not None and m.get_type() == "PARAM_VALUE":
                name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else \
                    m.param_id.decode(errors="replace").rstrip("\x00")
                if m.param_index == 65535 and name != "_HASH_CHECK" and initial_active:
                    continue  # unrequested, before the list's first answer
                initial_active = False
                if name == "_HASH_CHECK":
                    continue  # the PX4 parameter cache (no cache here)
                waiting_deadline = None
                comp = m.get_srcComponent()
                if comp not in counts:
                    counts[comp] = m.param_count
                    waiting[comp] = {i: 0 for i in range(m.param_count)}
                if m.param_index in waiting[comp]:
                    del waiting[comp][m.param_index]
                    if m.param_index in batch:
                        batch.remove(m.param_index)
                    fill_batch(False)
                reads.pop(m.param_index, None)
                values.setdefault(comp, {})[name] = (_param_value(m), m.param_type,
                                                     m.param_index)
                if any(waiting.values()) or self.compid not in values:
                    waiting_deadline = now + PARAM_WAITING_TIMEOUT_S
                if complete():
                    break
                continue
            for idx, r in list(reads.items()):
                if now >= r[0]:
                    if r[1] > 0:
                        r[1] -= 1
                        r[0] = now + PARAM_VALUE_ACK_S
                        self._param_read(idx)
                    else:
                        del reads[idx]
            if initial_active and now >= initial_deadline:
                initial_retries += 1
                if initial_retries > PARAM_MAX_INITIAL_REQUEST_LIST_RETRY:
                    raise QGCError(f"Vehicle {self.sysid} did not respond to request for "
                                   "parameters")
                send_list()
                initial_deadline = now + PARAM_INITIAL_REQUEST_TIMEOUT_S
            if waiting_deadline is not None and now >= waiting_deadline:
                waiting_deadline = None
                batch_active = True
                requested = fill_batch(True)
                if not requested and not waiting_for_default and self.compid not in values:
                    waiting_deadline, waiting_for_default = now + PARAM_WAITING_TIMEOUT_S, True
                    continue
                waiting_for_default = False
                if complete():
                    break
                if requested:
                    waiting_deadline = now + PARAM_WAITING_TIMEOUT_S
        if failed:
            raise QGCError(f"QGC was unable to retrieve the full set of parameters from "
                           f"vehicle {self.sysid}: indices {failed[:10]} given up after "
                           f"{PARAM_MAX_RETRY_SINGLE} retries")
        self.params = values[self.compid]
        self.param_count = counts[self.compid]
        if len(self.params) != self.param_count:
            raise QGCError(f"{len(self.params)} parameter names for {self.param_count} "
                           "indices")
        self.note(f"{self.param_count} parameters")

    def param(self, name: str) -> float:
        """ParameterManager::getParameter: a missing one is reported (an error here)."""
        if name not in self.params:
            raise QGCError(f"parameter {name} missing from the vehicle")
        return self.params[name][0]

    def has_param(self, name: str) -> bool:
        return name in self.params

    # ---- plans (PlanManager) ------------------------------------------------------------
    def plan_read(self, mission_type: int) -> list:
        """PlanManager::loadFromVehicle. The geofence and rally loads run only if the
        vehicle has their capability bit (GeoFenceManager/RallyPointManager::supported):
        skipped, they are a failure here."""
        label = {MISSION: "mission", FENCE: "geofence", RALLY: "rally points"}[mission_type]
        if mission_type != MISSION:
            bit = C.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE if mission_type == FENCE else \
                C.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
            if not (self.capabilities or 0) & bit or (self.max_proto_version or 0) < 200:
                raise QGCError(f"{label} load skipped: not supported by the vehicle "
                               "(capability bit)")
        retry, expected = 0, "count"
        to_read: list[int] = []
        items: dict[int, object] = {}

        def request_list():
            self.send(C.MAVLink_mission_request_list_message(self.sysid, self.compid,
                                                             mission_type))
            return time.monotonic() + PLAN_ACK_TIMEOUT_S

        def request_item():
            self.send(C.MAVLink_mission_request_int_message(self.sysid, self.compid,
                                                            to_read[0], mission_type))
            return time.monotonic() + PLAN_RETRY_TIMEOUT_S

        def ack():
            self.send(C.MAVLink_mission_ack_message(self.sysid, self.compid,
                                                    C.MAV_MISSION_ACCEPTED, mission_type))

        deadline = request_list()
        bound = time.monotonic() + OPERATION_BOUND_S
        while True:
            _within(bound, f"{label} load")
            m = self.next(deadline)
            if m is None:
                if retry > PLAN_MAX_RETRY:
                    raise QGCError(f"{label}: " + ("Mission request list failed" if expected
                                                    == "count" else "Mission read failed")
                                   + ", maximum retries exceeded.")
                retry += 1
                deadline = request_list() if expected == "count" else request_item()
                continue
            t = m.get_type()
            if t not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK") or \
                    m.mission_type != mission_type:
                continue
            if t == "MISSION_ACK":
                raise QGCError(f"{label}: the vehicle answered MISSION_ACK "
                               f"{C.enums['MAV_MISSION_RESULT'][m.type].name}")
            if t == "MISSION_COUNT" and expected == "count":
                retry = 0
                if m.count == 0:
                    ack()
                    break
                to_read = list(range(m.count))
                expected = "item"
                deadline = request_item()
            elif t == "MISSION_ITEM_INT" and expected == "item":
                if m.seq in to_read:
                    to_read.remove(m.seq)
                    items[m.seq] = m
                    retry = 0
                    if not to_read:
                        ack()
                        break
                    deadline = request_item()
                else:
                    deadline = time.monotonic() + PLAN_RETRY_TIMEOUT_S
        plan = [items[i] for i in sorted(items)]
        # GeoFenceManager / RallyPointManager: what they take from the items loaded
        allowed = {FENCE: FENCE_COMMANDS, RALLY: {C.MAV_CMD_NAV_RALLY_POINT}}.get(mission_type)
        for it in plan:
            if allowed is not None and it.command not in allowed:
                raise QGCError(f"{label} load: Unsupported command {it.command}")
        self.plans[mission_type] = plan
        self.note(f"{label}: {len(items)} items")
        return plan

    def plan_write(self, mission_type: int, items: list[dict]) -> None:
        """PlanManager::writeMissionItems (PX4: no home item): MISSION_COUNT, each
        MISSION_REQUEST(_INT) answered by MISSION_ITEM_INT, the final MISSION_ACK."""
        n = len(items)
        to_write = list(range(n))
        retry = 0

        def count():
            self.send(C.MAVLink_mission_count_message(self.sysid, self.compid, n,
                                                      mission_type))
            return time.monotonic() + PLAN_ACK_TIMEOUT_S

        deadline = count()
        bound = time.monotonic() + OPERATION_BOUND_S
        while True:
            _within(bound, "mission upload")
            m = self.next(deadline)
            if m is None:
                if not to_write:
                    raise QGCError("Mission write failed, vehicle failed to send final ack.")
                if to_write[0] == 0:
                    if retry > PLAN_MAX_RETRY:
                        raise QGCError("Mission write mission count failed, maximum retries "
                                       "exceeded.")
                    retry += 1
                    deadline = count()
                    continue
                raise QGCError("Vehicle did not request all items from ground station")
            t = m.get_type()
            if t not in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK") or \
                    m.mission_type != mission_type:
                continue
            if t == "MISSION_ACK":
                if m.type == C.MAV_MISSION_ACCEPTED and not to_write:
                    break
                raise QGCError(f"mission upload: MISSION_ACK "
                               f"{C.enums['MAV_MISSION_RESULT'][m.type].name}")
            if m.seq > n - 1:
                raise QGCError(f"Vehicle requested item outside range, count:request "
                               f"{n}:{m.seq}")
            if m.seq in to_write:
                to_write.remove(m.seq)
            it = items[m.seq]
            self.send(C.MAVLink_mission_item_int_message(
                self.sysid, self.compid, m.seq, it["frame"], it["command"], int(m.seq == 0),
                1, *it["params"][:4], _e7(it["params"][4]), _e7(it["params"][5]),
                it["params"][6], mission_type))
            deadline = time.monotonic() + PLAN_ACK_TIMEOUT_S
        self.note(f"uploaded {n} items")

    # ---- what the UI shows -----------------------------------------------------------
    def setup_complete(self) -> dict[str, bool]:
        """AutoPilotPlugin::setupComplete: each PX4 component's setupComplete
        (AirframeComponent, RadioComponent, SensorsComponent, FlightModesComponent,
        PowerComponent; SafetyComponent requires no setup but its page reads its
        parameters)."""
        p, has = self.param, self.has_param
        joystick_only = p("COM_RC_IN_MODE") == 1
        mag = p("SYS_HAS_MAG") if has("SYS_HAS_MAG") else 1
        power = True
        if all(has(f"BAT1_{k}") for k in ("SOURCE", "V_CHARGED", "V_EMPTY", "N_CELLS")):
            power = p("BAT1_SOURCE") == -1 or (p("BAT1_V_CHARGED") != 0 and
                                               p("BAT1_V_EMPTY") != 0 and p("BAT1_N_CELLS") != 0)
        for name in ("RTL_RETURN_ALT", "COM_DL_LOSS_T", "NAV_DLL_ACT", "NAV_RCL_ACT",
                     "GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "RTL_LAND_DELAY",
                     # the toolbar's battery indicator (PX4BatteryIndicator.qml)
                     "BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR",
                     # the takeoff slider's minimum, Change Max Ground Speed
                     # (PX4FirmwarePlugin: minimumTakeoffAltitudeMeters,
                     # maximumHorizontalSpeedMultirotor)
                     "MIS_TAKEOFF_ALT", "MPC_XY_VEL_MAX"):
            p(name)  # the Safety page's parameters, and the toolbar's and Fly view's
        return {
            "Airframe": p("SYS_AUTOSTART") != 0,
            "Radio": joystick_only or all(p(f"RC_MAP_{a}") != 0 for a in
                                          ("ROLL", "PITCH", "YAW", "THROTTLE")),
            "Sensors": p("CAL_GYRO0_ID") != 0 and p("CAL_ACC0_ID") != 0 and
                       (not mag or p("CAL_MAG0_ID") != 0),
            "Flight Modes": joystick_only or p("RC_MAP_MODE_SW") != 0 or
                            (has("RC_MAP_FLTMODE") and p("RC_MAP_FLTMODE") != 0),
            "Power": power,
        }

    def ready_to_fly(self) -> bool:
        """MainStatusIndicator: with no health-and-arming-checks report (that needs PX4's
        EVENT messages: this vehicle sends none), readyToFly from SYS_STATUS's
        MAV_SYS_STATUS_PREARM_CHECK (Vehicle::_handleSysStatus) when it is enabled; else
        all sensors healthy and setup complete."""
        s = self.wait("SYS_STATUS", lambda tm: tm.sys_status, 5.0)
        pre = C.MAV_SYS_STATUS_PREARM_CHECK
        if s.onboard_control_sensors_enabled & pre:
            return bool(s.onboard_control_sensors_health & pre)
        healthy = (s.onboard_control_sensors_enabled & s.onboard_control_sensors_health) == \
            s.onboard_control_sensors_enabled
        return healthy and all(self.setup_complete().values())

    def main_status(self) -> str:
        """The toolbar's main status (MainStatusIndicator.qml): armed, Flying or Landing
        from EXTENDED_SYS_STATE (Vehicle::_handleExtendedSysState), else Armed; disarmed,
        Ready To Fly or Not Ready."""
        if self.tm.armed:
            if self.tm.landed_state == C.MAV_LANDED_STATE_LANDING:
                return "Landing"
            if self.tm.landed_state in (C.MAV_LANDED_STATE_TAKEOFF, C.MAV_LANDED_STATE_IN_AIR):
                return "Flying"
            return "Armed"
        return "Ready To Fly" if self.ready_to_fly() else "Not Ready"

    # ---- the Fly view (GuidedActionsController -> Vehicle -> PX4FirmwarePlugin) --------
    def set_flight_mode(self, name: str) -> None:
        """FirmwarePlugin::_setFlightModeAndValidate: Vehicle::setFlightMode (PX4 does not
        take MAV_CMD_DO_SET_MODE in QGC: the SET_MODE message), validated by the
        heartbeat, MODE_TRIES times."""
        for _ in range(MODE_TRIES):
            if self.flight_mode == name:
                return
            base = (self.tm.base_mode & ~C.MAV_MODE_FLAG_DECODE_POSITION_CUSTOM_MODE) | \
                C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            self.send(C.MAVLink_set_mode_message(self.sysid, base, PX4_CUSTOM[name]))
            end = time.monotonic() + MODE_WAIT_S
            while self.flight_mode != name and time.monotonic() < end:
                self.next(min(end, time.monotonic() + 0.1))
            if self.flight_mode == name:
                self.note(f"mode {name}")
                return
        raise QGCError(f"Vehicle not changing to {name} flight mode (it shows "
                       f"{self.flight_mode})")

    def _arm_and_validate(self) -> None:
        """FirmwarePlugin::_armVehicleAndValidate: one ARM_DISARM, ARM_WAIT_S for the
        heartbeat."""
        if self.tm.armed:
            return
        self.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        end = time.monotonic() + ARM_WAIT_S
        while not self.tm.armed and time.monotonic() < end:
            self.next(min(end, time.monotonic() + 0.1))
        if not self.tm.armed:
            raise QGCError("Vehicle rejected arming")

    def arm(self) -> None:
        """The Arm button: Vehicle::setArmed(true, showError)."""
        self.command_accepted(C.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def disarm(self) -> None:
        """The Disarm button: Vehicle::setArmed(false, showError)."""
        self.command_accepted(C.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    def takeoff(self, altitude_rel: float) -> None:
        """PX4FirmwarePlugin::guidedModeTakeoff: NAV_TAKEOFF (-1, 0, 0, NaN yaw, NaN lat,
        NaN lon, the altitude AMSL = vehicle AMSL + altitude); accepted, it arms
        (_mavCommandResult: setArmedShowError)."""
        if self.tm.alt_amsl is None:
            raise QGCError("Unable to takeoff, vehicle position not known.")
        nan = math.nan
        self.command_accepted(C.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan,
                              self.tm.alt_amsl + altitude_rel)
        if not self.tm.armed:
            self.arm()

    def pause(self) -> None:
        """PX4FirmwarePlugin::pauseVehicle: DO_REPOSITION (-1, CHANGE_MODE, 0, NaN x 4)."""
        nan = math.nan
        self.command_accepted(C.MAV_CMD_DO_REPOSITION, -1.0,
                              C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, nan, nan, nan, nan)

    def change_altitude(self, change: float) -> None:
        """PX4FirmwarePlugin::guidedModeChangeAltitude (pauseVehicle true): a pause, then
        DO_REPOSITION with NaN yaw, latitude, longitude and the new altitude AMSL = home
        altitude + altitude above home + change."""
        if self.tm.home is None:
            raise QGCError("Unable to change altitude, home position unknown.")
        new_amsl = self.tm.home[2] + self.tm.alt_rel + change
        self.pause()
        nan = math.nan
        self.command_accepted(C.MAV_CMD_DO_REPOSITION, -1.0,
                              C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, nan, nan, nan,
                              new_amsl)

    def change_heading(self, north: float, east: float) -> None:
        """PX4FirmwarePlugin::guidedModeChangeHeading: DO_REPOSITION with param 4 the
        azimuth [rad] from the vehicle to the point clicked, NaN position."""
        n, e, _ = self.position()
        radians = math.atan2(east - e, north - n) % (2 * math.pi)
        nan = math.nan
        self.command_accepted(C.MAV_CMD_DO_REPOSITION, -1.0,
                              C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, radians, nan, nan, nan)

    def goto(self, north: float, east: float) -> None:
        """PX4FirmwarePlugin::guidedModeGotoLocation (COMMAND_INT capable): DO_REPOSITION
        in MAV_FRAME_GLOBAL, NaN yaw, the point clicked, the vehicle's altitude AMSL."""
        lat, lon = self.coordinate(north, east)
        if not (self.capabilities or 0) & C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT:
            raise QGCError("no COMMAND_INT capability")
        self.command_accepted(C.MAV_CMD_DO_REPOSITION, -1.0,
                              C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, math.nan, lat, lon,
                              self.tm.alt_amsl, frame=C.MAV_FRAME_GLOBAL)

    def orbit(self, north: float, east: float, radius: float) -> None:
        """Vehicle::guidedModeOrbit (COMMAND_INT capable): DO_ORBIT in MAV_FRAME_GLOBAL,
        the radius, NaN velocity, ORBIT_YAW_BEHAVIOUR_UNCHANGED, NaN orbits, the centre,
        the altitude AMSL."""
        lat, lon = self.coordinate(north, east)
        self.command_accepted(C.MAV_CMD_DO_ORBIT, radius, math.nan,
                              C.ORBIT_YAW_BEHAVIOUR_UNCHANGED, math.nan, lat, lon,
                              self.tm.alt_amsl, frame=C.MAV_FRAME_GLOBAL)

    def upload_mission(self, waypoints: list[tuple[float, float, float]]) -> None:
        """The Plan view's upload: NAV_WAYPOINT items in MAV_FRAME_GLOBAL_RELATIVE_ALT
        (hold 0, acceptance 0, pass-through 0, yaw NaN, latitude, longitude, altitude above
        home), PX4 taking no home item."""
        items = []
        for north, east, alt in waypoints:
            lat, lon = self.coordinate(north, east)
            items.append({"frame": C.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                          "command": C.MAV_CMD_NAV_WAYPOINT,
                          "params": [0.0, 0.0, 0.0, math.nan, lat, lon, alt]})
        self.plan_write(MISSION, items)

    def start_mission(self) -> None:
        """PX4FirmwarePlugin::startMission: mode Mission, then arm if not armed."""
        self.set_flight_mode("Mission")
        self._arm_and_validate()

    def return_to_launch(self) -> None:
        """PX4FirmwarePlugin::guidedModeRTL: mode Return."""
        self.set_flight_mode("Return")

    def land(self) -> None:
        """PX4FirmwarePlugin::guidedModeLand: mode Land."""
        self.set_flight_mode("Land")


def _within(bound: float, what: str) -> None:
    if time.monotonic() > bound:
        raise QGCError(f"{what}: not over after {OPERATION_BOUND_S:g} s")


def _source(m) -> tuple[int, int]:
    """(system, component) of a message, also of one pymavlink does not know."""
    if m.get_type().startswith("UNKNOWN_"):
        buf = bytes(m.get_msgbuf())
        return (buf[5], buf[6]) if buf[0] == 0xFD else (buf[3], buf[4])
    return m.get_srcSystem(), m.get_srcComponent()


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _nak(r) -> str:
    return f"NAK {r['data'][:1].hex()}" if r["opcode"] == FTP_NAK else f"opcode {r['opcode']}"


def _param_value(m) -> float:
    """ParameterManager::_mavlinkParamUnionToVariant: the float field's bytes as the type
    says (PX4 encodes integers bytewise)."""
    raw = struct.pack("<f", m.param_value)
    t = m.param_type
    if t == C.MAV_PARAM_TYPE_REAL32:
        return m.param_value
    fmt = {C.MAV_PARAM_TYPE_INT32: "<i", C.MAV_PARAM_TYPE_UINT32: "<I",
           C.MAV_PARAM_TYPE_INT16: "<h", C.MAV_PARAM_TYPE_UINT16: "<H",
           C.MAV_PARAM_TYPE_INT8: "<b", C.MAV_PARAM_TYPE_UINT8: "<B"}.get(t)
    if fmt is None:
        raise QGCError(f"parameter {m.param_id}: unsupported type {t}")
    return float(struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0])
