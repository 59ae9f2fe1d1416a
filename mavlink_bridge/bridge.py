"""The co-simulated rotorcraft as a MAVLink vehicle (system 1, component 1, MAVLink 2,
common dialect, PX4's conventions).

Three threads share the work:

- a receiver reads every link, cuts each datagram into frames, tells from each frame's
  header what it is (wire.py) and drops what the vehicle does not use before decoding
  it; it verifies signatures itself (signing.py), answers reads at once (within a budget
  of answers a second), and queues the rest per source (inbox.py);
- a sender keeps the heartbeat at 1 Hz of wall-clock time whatever the pacing, and the
  telemetry streams at their rates (changeable with MAV_CMD_SET_MESSAGE_INTERVAL), from a
  snapshot of the last communication point;
- the master's thread handles the queued messages at each communication point
  (:meth:`MavlinkBridge.on_step`), so that commands, setpoints and parameter changes
  take effect exactly at communication points, in order.

Every numeric field a handler uses is checked against its range first (wire.refusal);
a refused request gets the protocol's refusal (COMMAND_ACK DENIED, MISSION_ACK with the
field's error, PARAM_ERROR) and changes nothing. A handler that fails all the same is
contained: the failure is counted and logged once per kind, the requester answered
FAILED where the protocol allows, and the vehicle flies on.
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.controller import gains_from_mapping
from quadcosim.cosim.master import Master, Observer, RunResult
from quadcosim.cosim.reference import Hold, Waypoints

from . import frames, wire
from .bounded import LruDict, TokenBucket
from .inbox import Inbox
from .params import GAIN_KEYS, ParamStore, decode, encode, specs
from .signing import Verifier

SYSTEM_ID, COMPONENT_ID = 1, 1
log = logging.getLogger(__name__)

#: The inbox (inbox.py): sources with queued messages at most, control messages queued
#: per source at most (beyond: dropped and counted as "dropped").
INBOX_SOURCES = 16
LANE_SIZE = 256
#: Answers to reads (one per PARAM_REQUEST_READ or MISSION_REQUEST_LIST, one per
#: parameter for PARAM_REQUEST_LIST) a second, and in a burst, at most, in all and per
#: source (READ_SOURCES sources remembered); the excess requests are dropped unparsed and
#: counted ("read_limited").
READ_ANSWERS_PER_S = 5_000
READ_ANSWERS_BURST = 500
READ_ANSWERS_PER_S_PER_SOURCE = 1_000
READ_SOURCES = 256
#: udpin peers answered at most; a new one beyond waits until one is silent for
#: PEER_TIMEOUT (counted "peers_refused").
MAX_PEERS = 16
PEER_TIMEOUT = 10.0
#: Signing streams (link id, system, component) remembered per link at most.
MAX_SIGNING_STREAMS = 256
#: Warning STATUSTEXTs (refusals) sent a second, and in a burst, at most.
WARNINGS_PER_S = 20
WARNINGS_BURST = 100
#: Kinds of contained failures logged (each once) at most.
MAX_FAILURE_KINDS = 64
#: The .tlog: flushed this often at most; incoming messages logged at most this many a
#: second, and in a burst (beyond: counted "tlog_skipped"; what the vehicle sends is all
#: logged).
TLOG_FLUSH_S = 0.05
TLOG_IN_PER_S = 2_000
TLOG_IN_BURST = 2_000
SOCKET_BUFFER = 1 << 22  # SO_RCVBUF asked for (the kernel caps it at net.core.rmem_max)
STEP_BUDGET_MESSAGES = 400
STEP_BUDGET_S = 0.004
#: The receiver and the sender keep quiet from QUIET_BEFORE before a paced communication
#: point is due to QUIET_AFTER after: the master thread then wakes to a free interpreter
#: (under a flood the receiver would otherwise hold it), and the kernel buffers the
#: datagrams meanwhile.
QUIET_BEFORE = 0.0015
QUIET_AFTER = 0.0015
RECEIVE_BATCH = 25

# PX4 custom modes: custom_mode = main << 16 | sub << 24
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6,
            "STABILIZED": 7}
PX4_AUTO = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
#: our flight modes -> PX4 (main, sub)
MODES = {"manual": (1, 0), "stabilized": (7, 0), "altctl": (2, 0), "posctl": (3, 0),
         "offboard": (6, 0), "takeoff": (4, 2), "hold": (4, 3), "mission": (4, 4),
         "land": (4, 6)}
MODE_BY_PX4 = {v: k for k, v in MODES.items()}
MANUAL_MODES = {"manual", "stabilized", "altctl"}

#: Telemetry streams: message name -> default interval [s] (0: only on request)
STREAMS = {
    "SYS_STATUS": 1.0, "ATTITUDE": 0.1, "ATTITUDE_QUATERNION": 0.1,
    "LOCAL_POSITION_NED": 0.1, "GLOBAL_POSITION_INT": 0.2, "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 2.0, "EXTENDED_SYS_STATE": 1.0, "VFR_HUD": 0.25,
    "BATTERY_STATUS": 1.0, "SERVO_OUTPUT_RAW": 0.5, "NAMED_VALUE_FLOAT": 0.5,
    "MISSION_CURRENT": 1.0, "AUTOPILOT_VERSION": 0.0,
}
STREAM_IDS = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}"): n for n in STREAMS}
STREAM_IDS[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = "HEARTBEAT"

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)

DEFAULT_HOME = (49.4017, 2.7956, 0.0)  # Compiegne; altitude 0 m, so AMSL = height


class TlogWriter:
    """A .tlog: each message as an 8-byte big-endian microsecond timestamp and its bytes,
    in both directions (what MAVProxy and QGroundControl replay). Flushed every
    TLOG_FLUSH_S at most, and when closed: a session that dies keeps its log but for its
    last TLOG_FLUSH_S."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb")  # noqa: SIM115
        self._lock = threading.Lock()
        self._flushed = time.monotonic()

    def write(self, buf: bytes) -> None:
        with self._lock:
            if self._f is not None:
                self._f.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)
                now = time.monotonic()
                if now - self._flushed >= TLOG_FLUSH_S:
                    self._f.flush()
                    self._flushed = now

    def close(self) -> None:
        with self._lock:
            if self._f is not None:
                self._f.close()
                self._f = None


class Link:
    """One MAVLink connection (a pymavlink connection string). pymavlink opens it and
    sends on it; what arrives is read here, as raw bytes (``pump``), so that pymavlink's
    parser keeps no state per message name, id or source (``mavfile.post_message``)."""

    def __init__(self, url: str, tlog: TlogWriter | None, signing_key: bytes | None,
                 counters: Counter):
        self.url = url
        self.conn = mavutil.mavlink_connection(url, source_system=SYSTEM_ID,
                                               source_component=COMPONENT_ID,
                                               dialect="common", robust_parsing=True,
                                               autoreconnect=True)
        # MAVLink 2, common dialect, whatever pymavlink's global choice (MAVLINK20)
        self.conn.mav = mavlink.MAVLink(self.conn, srcSystem=SYSTEM_ID,
                                        srcComponent=COMPONENT_ID)
        self.decoder = mavlink.MAVLink(None)  # decodes only; never signs nor verifies
        port = getattr(self.conn, "port", None)
        if port is not None and hasattr(port, "setsockopt"):
            try:  # room for bursts: the kernel drops what does not fit, unseen
                port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
            except OSError:
                pass
        self.lock = threading.Lock()
        self.tlog = tlog
        self.counters = counters
        self.verifier = None
        if signing_key is not None:
            self.verifier = Verifier(signing_key, MAX_SIGNING_STREAMS)
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self._stream = bytearray()  # a byte stream's unparsed tail
        self.udp_server = bool(getattr(self.conn, "udp_server", False))  # udpin: answers peers

    @property
    def datagrams(self) -> bool:
        return isinstance(self.conn, mavutil.mavudp)

    def pump(self, on_frame, limit: int, quiet) -> int:
        """Read what waits on the link, at most ``limit`` datagrams or reads, and call
        on_frame(link, frame, address) for every frame; returns the reads done. On UDP
        each datagram is cut on its own: a datagram is whole frames or lost, and what a
        truncated one leaves must not swallow the next (from the same peer or another)."""
        counters = self.counters
        if not self.datagrams:
            data = self.conn.recv(4096)
            if not data:
                return 0
            buf = self._stream
            buf += data
            frames_, junk, used = wire.split(buf)
            del buf[:used]
            if len(buf) > wire.MAX_STREAM_BUFFER:
                junk += 1
                buf.clear()
            counters["bad_data"] += junk
            for f in frames_:
                on_frame(self, f, None)
            return 1
        sock = self.conn.port
        for i in range(limit):
            if i % RECEIVE_BATCH == 0:
                quiet()
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return i
            except OSError as e:  # ICMP errors of earlier sends: nothing to read
                if e.errno in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    continue
                raise
            n = len(data)
            if n >= 12 and data[0] == wire.V2 and \
                    n == 12 + data[1] + (13 if data[2] & wire.SIGNED else 0):
                on_frame(self, data, addr)  # one MAVLink 2 frame: the common case
                continue
            frames_, junk, used = wire.split(data)
            counters["bad_data"] += junk + (used < n)
            for f in frames_:
                on_frame(self, f, addr)
        return limit

    def note_peer(self, addr) -> None:
        """A udpin link answers the peers it heard from (pymavlink's ``clients``): at most
        MAX_PEERS, a new one taking the place of one silent for PEER_TIMEOUT."""
        conn = self.conn
        if addr is None or not self.udp_server:
            return
        alive = conn.clients_last_alive
        now = time.time()
        if addr in alive:
            alive[addr] = now
            return
        with self.lock:  # the sender iterates over conn.clients under this lock
            if len(conn.clients) >= MAX_PEERS:
                oldest = min(alive, key=alive.get)
                if now - alive[oldest] < PEER_TIMEOUT:
                    self.counters["peers_refused"] += 1
                    return
                conn.clients.discard(oldest)
                del alive[oldest]
            conn.clients.add(addr)
            alive[addr] = now

    def signed_from(self, stamp: int) -> None:
        """After a verified frame: our next timestamp is at least the sender's."""
        with self.lock:
            s = self.conn.mav.signing
            s.timestamp = max(s.timestamp, stamp)

    def send(self, msg) -> None:
        with self.lock:
            try:
                self.conn.mav.send(msg)
            except OSError:  # a client that is gone: keep serving the others
                self.counters["send_errors"] += 1
                return
            if self.tlog is not None:
                self.tlog.write(msg.get_msgbuf())

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: S110
            pass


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


class MavlinkBridge(Observer):
    """Exposes a running co-simulation (controller unit "controller", reference unit
    "reference", plant unit "plant") as a MAVLink vehicle on one or more links."""

    def __init__(self, urls: list[str], *, home=DEFAULT_HOME, autopilot: str = "px4",
                 tlog: str | Path | None = None, signing_key: bytes | None = None,
                 armed: bool = False, take_reference: bool = True):
        if autopilot not in ("px4", "generic"):
            raise ValueError(f"autopilot must be 'px4' or 'generic', got {autopilot!r}")
        self.urls = list(urls)
        self.home = tuple(home)
        self.autopilot = (mavlink.MAV_AUTOPILOT_PX4 if autopilot == "px4"
                          else mavlink.MAV_AUTOPILOT_GENERIC)
        self.tlog_path = Path(tlog) if tlog else None
        self.signing_key = signing_key
        self.take_reference = take_reference  # False: the scenario's reference flies it
        self.counters: Counter = Counter()
        self.links: list[Link] = []
        # bounded: under a flood the excess is dropped (and counted), not buffered
        self.inbox = Inbox(INBOX_SOURCES, LANE_SIZE)
        self._reads = TokenBucket(READ_ANSWERS_PER_S, READ_ANSWERS_BURST)
        self._source_reads = LruDict(READ_SOURCES)  # source -> TokenBucket
        self._warnings = TokenBucket(WARNINGS_PER_S, WARNINGS_BURST)
        self._tlog_in = TokenBucket(TLOG_IN_PER_S, TLOG_IN_BURST)
        self._failures = LruDict(MAX_FAILURE_KINDS)  # contained failures, logged once each
        self._decoder = mavlink.MAVLink(None)  # the master thread's (stream slots)
        self.snapshot = Snapshot()
        self.intervals = dict(STREAMS)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._start_wall = time.monotonic()
        # vehicle state (master thread)
        self.armed = armed
        self.mode = "hold"
        self.landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        self.takeoff_alt: float | None = None
        self.mission: list = []
        self.mission_current = 0
        self.mission_upload: dict | None = None
        self.manual = {"x": 0.0, "y": 0.0, "z": 500.0, "r": 0.0, "t": None}
        self._ground_since: float | None = None
        self._after_ack: list = []
        self._wire_cache: tuple | None = None
        self._text_id = 0
        self._loiter_until: float | None = None
        self.statustexts: list[str] = []  # the latest texts (bounded, see statustext)

    # ---- observer hooks ------------------------------------------------------------
    def on_start(self, master: Master) -> None:
        self.master = master
        self.controller = master.by_name["controller"]
        self.reference = master.by_name["reference"]
        self.plant = master.by_name["plant"]
        self.params = ParamStore(specs(self.controller.gains.as_mapping()),
                                 lambda g: gains_from_mapping(g).check())
        self.controller.armed = self.armed
        tlog = TlogWriter(self.tlog_path) if self.tlog_path else None
        self.tlog = tlog
        for url in self.urls:
            self.links.append(Link(url, tlog, self.signing_key, self.counters))
        self._update_snapshot(0.0)
        if self.take_reference:
            self._hold_here()
        else:
            self.landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.snapshot.z > 0.01 else \
                mavlink.MAV_LANDED_STATE_ON_GROUND
        for target in (self._receiver, self._sender):
            th = threading.Thread(target=target, daemon=True, name=target.__name__)
            th.start()
            self._threads.append(th)
        self.statustext("quadcosim vehicle ready", mavlink.MAV_SEVERITY_INFO)

    def on_step(self, master: Master, k: int, t: float) -> None:
        """Handle queued messages, within a budget of count and time per communication
        point, so that a flood cannot hold the master past its deadline."""
        self._update_snapshot(t)
        end = time.perf_counter() + STEP_BUDGET_S
        for _ in range(STEP_BUDGET_MESSAGES):
            item = self.inbox.get()
            if item is None:
                break
            link, msg, raw = item
            if raw:  # a stream slot's frame, decoded now
                msg = self._decode(link, msg, self._decoder)
                if msg is None or not self._for_us(msg):
                    continue
                self.counters["received"] += 1
                self._log_in(link, msg.get_msgbuf())
            self._handle(link, msg)
            if time.perf_counter() > end:
                self.counters["budget_exhausted"] += 1
                break
        try:
            self._vehicle_logic(t)
        except Exception as e:  # contained as a handler's failure is
            self._contained("vehicle_logic", e)

    def on_stop(self, master: Master, result: RunResult) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        for link in self.links:
            link.close()
        if self.tlog is not None:
            self.tlog.close()

    # ---- threads -------------------------------------------------------------------
    def _quiet(self) -> None:
        """Sleep through the quiet window around the master's next point, if in it."""
        due = getattr(self.master, "next_due", None)
        if due is None:
            return
        now = time.perf_counter()
        if due - QUIET_BEFORE <= now < due + QUIET_AFTER:
            time.sleep(due + QUIET_AFTER - now)

    def _receiver(self) -> None:
        while not self._stop.is_set():
            idle = True
            for link in self.links:
                try:  # bounded per pass, so that one flooding link cannot starve the others
                    if link.pump(self._frame, 2000, self._quiet):
                        idle = False
                except Exception as e:
                    self._contained("receive", e)
            if idle:
                self._stop.wait(0.002)

    def _frame(self, link: Link, frame: bytes, addr) -> None:
        """One frame as it came: classified by its header (wire.KINDS), signature
        verified, then counted, answered, queued or dropped; decoded only if the vehicle
        uses it and there is room for it."""
        c = self.counters
        if frame[0] == wire.V2:  # the header's ids (this runs for every frame of a flood)
            msg_id, system, component = frame[7] | frame[8] << 8 | frame[9] << 16, frame[5], \
                frame[6]
        else:
            msg_id, system, component = frame[5], frame[3], frame[4]
        if system == SYSTEM_ID and component == COMPONENT_ID:
            c["own_echo"] += 1
            return
        if link.verifier is not None:
            why = link.verifier.check(frame)
            if why is not None:
                c["unsigned_rejected" if why == "unsigned" else why] += 1
                return
            link.signed_from(link.verifier.newest)
        kind = wire.KINDS.get(msg_id)
        if kind is None:
            c["unused" if msg_id in mavlink.mavlink_map else "unknown_id"] += 1
            return
        if link.udp_server:
            link.note_peer(addr)
        source = (id(link), addr)  # see inbox.py: an address, not forgeable ids
        if kind == "count":  # HEARTBEAT, REQUEST_DATA_STREAM: counted only
            c["received"] += 1
            c["gcs_heartbeats" if msg_id == 0 else "request_data_stream"] += 1
            self._log_in(link, frame)
            return
        if kind == "latest":
            self.inbox.put_latest(source, (msg_id, wire.target_byte(frame, msg_id)),
                                  (link, frame, True))
            return
        if kind == "read":
            cost = len(self.params.order) if msg_id == wire.PARAM_REQUEST_LIST_ID else 1
            bucket = self._source_reads.get(source)
            if bucket is None:
                bucket = self._source_reads[source] = TokenBucket(
                    READ_ANSWERS_PER_S_PER_SOURCE, READ_ANSWERS_BURST)
            if not (bucket.take(cost) and self._reads.take(cost)):
                c["read_limited"] += 1
                return
        elif not self.inbox.room(source):
            c["dropped"] += 1
            return
        msg = self._decode(link, frame, link.decoder)
        if msg is None or not self._for_us(msg):
            return
        c["received"] += 1
        self._log_in(link, frame)
        if kind == "read":
            # reads change nothing: answered here at once, so that a flood of them never
            # queues up ahead of commands, nor costs the master thread its deadlines
            self._handle(link, msg)
        elif not self.inbox.put(source, (link, msg, False)):
            c["dropped"] += 1

    def _log_in(self, link: Link, frame) -> None:
        if link.tlog is not None:
            if self._tlog_in.take():
                link.tlog.write(frame)
            else:
                self.counters["tlog_skipped"] += 1

    def _decode(self, link: Link, frame: bytes, decoder):
        try:
            return decoder.decode(bytearray(frame))
        except Exception:  # a bad CRC, a bad length: pymavlink's MAVError and the like
            self.counters["bad_data"] += 1
            return None

    def _for_us(self, msg) -> bool:
        c = self.counters
        target = getattr(msg, "target_system", 0)
        if msg.get_type() == "MANUAL_CONTROL":
            target = msg.target
        if target not in (0, SYSTEM_ID):
            c["other_system"] += 1
            return False
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            c["other_component"] += 1
            return False
        return True

    def _contained(self, kind: str, e: BaseException) -> None:
        """Count a failure and log it the first time its kind (where, exception type)
        occurs; the vehicle goes on."""
        key = f"{kind}:{type(e).__name__}"
        self.counters["failures"] += 1
        if key in self._failures:
            self._failures[key] += 1
            return
        self._failures[key] = 1
        log.error("contained failure in %s (logged once): %r", kind, e, exc_info=e)

    def _sender(self) -> None:
        next_hb = time.monotonic()
        last: dict[str, float] = {}
        while not self._stop.is_set():
            self._quiet()
            now = time.monotonic()
            if now >= next_hb:
                self._broadcast(self._heartbeat())
                next_hb += 1.0
                if next_hb < now:
                    next_hb = now + 1.0
            for name, interval in list(self.intervals.items()):
                if interval and interval > 0 and now - last.get(name, -1e9) >= interval:
                    # keep the schedule (no drift from the polling delay), without bursts
                    last[name] = max(last.get(name, -1e9) + interval, now - interval)
                    for msg in self._telemetry(name):
                        self._broadcast(msg)
            self._stop.wait(0.005)

    # ---- sending -------------------------------------------------------------------
    def _broadcast(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def statustext(self, text: str, severity=mavlink.MAV_SEVERITY_INFO) -> None:
        """A STATUSTEXT; a text longer than 50 bytes goes out in chunks (MAVLink 2 id and
        chunk_seq), as clients reassemble them. Warnings (refusals) go out at most
        WARNINGS_PER_S a second (beyond: kept in ``statustexts``, counted, not sent)."""
        self.statustexts.append(text)
        if len(self.statustexts) > 4000:  # a flood of refusals must not grow it forever
            del self.statustexts[:2000]
        if severity <= mavlink.MAV_SEVERITY_WARNING and not self._warnings.take():
            self.counters["statustext_suppressed"] += 1
            return
        data = text.encode()[:50 * 20]
        if len(data) <= 50:
            self._broadcast(mavlink.MAVLink_statustext_message(severity, data))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # a terminating empty chunk
        for seq, chunk in enumerate(chunks):
            self._broadcast(mavlink.MAVLink_statustext_message(severity, chunk,
                                                               self._text_id, seq))

    def _heartbeat(self):
        main, sub = MODES[self.mode]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in MANUAL_MODES:
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in ("takeoff", "hold", "mission", "land", "offboard", "posctl"):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode in ("takeoff", "hold", "mission", "land"):
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, self.autopilot, base, (main << 16) | (sub << 24),
            state, 3)

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._start_wall) * 1000) & 0xFFFFFFFF

    def _wire(self, s: Snapshot) -> tuple:
        """The snapshot in MAVLink's frames, converted once per snapshot (the streams ask
        for it far more often than it changes): (n, e, d), (vn, ve, vd), (lat, lon, alt),
        (roll, pitch, yaw), FRD body rates."""
        cached = self._wire_cache
        if cached is not None and cached[0] is s:
            return cached[1]
        n, e, d = frames.ned_from_paper(s.x, s.y, s.z)
        w = ((n, e, d), frames.ned_from_paper(s.vx, s.vy, s.vz),
             frames.global_from_ned(self.home, n, e, d),
             frames.attitude_ned(s.psi, s.theta, s.phi), frames.body_rates_frd(s.p, s.q, s.r))
        self._wire_cache = (s, w)
        return w

    def _telemetry(self, name: str) -> list:
        s = self.snapshot
        tb = self._time_boot_ms()
        (n, e, d), (vn, ve, vd), (lat, lon, alt), (roll, pitch, yaw), \
            (prate, qrate, rrate) = self._wire(s)
        if name == "ATTITUDE":
            return [mavlink.MAVLink_attitude_message(tb, roll, pitch, yaw, prate, qrate, rrate)]
        if name == "ATTITUDE_QUATERNION":
            q = frames.quaternion_ned(s.psi, s.theta, s.phi)
            return [mavlink.MAVLink_attitude_quaternion_message(tb, *q, prate, qrate, rrate,
                                                                [0.0] * 4)]
        if name == "LOCAL_POSITION_NED":
            return [mavlink.MAVLink_local_position_ned_message(tb, n, e, d, vn, ve, vd)]
        if name == "GLOBAL_POSITION_INT":
            hdg = int(round(math.degrees(yaw) % 360 * 100)) % 36000
            return [mavlink.MAVLink_global_position_int_message(
                tb, frames.degE7(lat), frames.degE7(lon), frames.mm(alt), frames.mm(-d),
                frames.cm_s(vn), frames.cm_s(ve), frames.cm_s(vd), hdg)]
        if name == "GPS_RAW_INT":
            return [mavlink.MAVLink_gps_raw_int_message(
                int(time.time() * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, frames.degE7(lat),
                frames.degE7(lon), frames.mm(alt), 80, 100, frames.cm_s(math.hypot(vn, ve)),
                int(round(math.degrees(math.atan2(ve, vn)) % 360 * 100)) % 36000, 14)]
        if name == "HOME_POSITION":
            return [self._home_position()]
        if name == "EXTENDED_SYS_STATE":
            return [mavlink.MAVLink_extended_sys_state_message(
                mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed)]
        if name == "VFR_HUD":
            u_max = 4 * self.controller.model.k * self.controller.model.w_max ** 2
            return [mavlink.MAVLink_vfr_hud_message(
                math.hypot(vn, ve), math.hypot(vn, ve), int(math.degrees(yaw) % 360),
                int(round(100 * s.u / u_max)) if u_max > 0 else 0, alt, -vd)]
        if name == "SYS_STATUS":
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
                       | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
                       | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                       | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            healthy = sensors
            if self.landed != mavlink.MAV_LANDED_STATE_ON_GROUND and not self.armed:
                healthy &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK  # cannot arm in the air
            volt, rem = self._battery()
            return [mavlink.MAVLink_sys_status_message(
                sensors, sensors, healthy, 200, int(volt * 1000), int(s.u * 1.5 * 100), rem,
                0, 0, 0, 0, 0, 0)]
        if name == "BATTERY_STATUS":
            volt, rem = self._battery()
            cells = [int(volt * 1000 / 3)] * 3 + [65535] * 7
            return [mavlink.MAVLink_battery_status_message(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                cells, int(s.u * 1.5 * 100), -1, -1, rem)]
        if name == "SERVO_OUTPUT_RAW":
            wmax = self.controller.model.w_max or 1.0
            pwm = [int(1000 + 1000 * min(max(w / wmax, 0.0), 1.0)) for w in s.w]
            return [mavlink.MAVLink_servo_output_raw_message(
                int(time.time() * 1e6) & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)]
        if name == "NAMED_VALUE_FLOAT":
            return [mavlink.MAVLink_named_value_float_message(tb, b"SAT_THETA",
                                                               float(s.sat_theta)),
                    mavlink.MAVLink_named_value_float_message(tb, b"SAT_PHI", float(s.sat_phi))]
        if name == "MISSION_CURRENT":
            return [mavlink.MAVLink_mission_current_message(self.mission_current)]
        if name == "AUTOPILOT_VERSION":
            return [mavlink.MAVLink_autopilot_version_message(
                CAPABILITIES, (1 << 24) | (15 << 16) | (0 << 8) | 255, 0, 0, 0,
                [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5143534D)]
        return []

    def _home_position(self):
        lat, lon, alt = self.home
        return mavlink.MAVLink_home_position_message(
            frames.degE7(lat), frames.degE7(lon), frames.mm(alt), 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _battery(self) -> tuple[float, int]:
        """A simulated 3S battery draining with time in the air (10 minutes to empty)."""
        remaining = max(0.0, 1.0 - self.snapshot.t / 600.0) if self.armed else \
            max(0.0, 1.0 - self.snapshot.t / 6000.0)
        return 10.5 + 2.1 * remaining, int(round(100 * remaining))

    # ---- state ---------------------------------------------------------------------
    def _update_snapshot(self, t: float) -> None:
        o = dict(zip(self.plant.OUTPUTS, self.plant.outputs, strict=True))
        c = dict(zip(self.controller.OUTPUTS, self.controller.outputs, strict=True))
        sat_t = sum(int(c[f"sat{i}_theta"]) << (i - 1) for i in range(1, 5))
        sat_p = sum(int(c[f"sat{i}_phi"]) << (i - 1) for i in range(1, 5))
        self.snapshot = Snapshot(t, o["x"], o["y"], o["z"], o["psi"], o["theta"], o["phi"],
                                 o["vx"], o["vy"], o["vz"], o["p"], o["q"], o["r"],
                                 (o["w1"], o["w2"], o["w3"], o["w4"]), o["u"], sat_t, sat_p)

    def _hold_here(self, z: float | None = None) -> None:
        s = self.snapshot
        self.reference.reference = Hold(s.x, s.y, s.z if z is None else z, s.psi)

    def _set_mode(self, mode: str) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        # every axis automatic; in a manual mode the joystick's axes turn manual while
        # MANUAL_CONTROL keeps coming (see _manual_inputs)
        for axis in self.controller.modes:
            self.controller.set_mode(axis, "auto")
        manual = mode in MANUAL_MODES
        if mode in ("hold", "posctl", "offboard") or manual:
            self._hold_here()
        elif mode == "land":
            s = self.snapshot
            speed = self.params.values["QC_MIS_SPEED"]
            self.reference.reference = Waypoints(((s.x, s.y, s.z), (s.x, s.y, -0.1)),
                                                 min(speed, 0.3), s.t, s.psi)
            self.landed = mavlink.MAV_LANDED_STATE_LANDING
        elif mode == "mission":
            self._start_mission()
        elif mode == "takeoff":
            self._start_takeoff()

    def _start_takeoff(self) -> None:
        alt = self.takeoff_alt if self.takeoff_alt is not None else \
            self.params.values["MIS_TAKEOFF_ALT"]
        self.takeoff_alt = alt
        if self.armed:
            s = self.snapshot
            self.reference.reference = Hold(s.x, s.y, alt, s.psi)
            self.landed = mavlink.MAV_LANDED_STATE_TAKEOFF

    def _start_mission(self) -> None:
        """Fly to the current item: a straight leg from where the vehicle is, at
        QC_MIS_SPEED; the next leg starts once the item is reached."""
        self._loiter_until = None
        while self.mission_current < len(self.mission):
            item = self.mission[self.mission_current]
            raw = item["raw"]
            if item["point"] is not None:
                break
            if raw["command"] == mavlink.MAV_CMD_DO_CHANGE_SPEED and raw["param2"] > 0:
                self.params.set("QC_MIS_SPEED", raw["param2"])
            # a DO item is done as soon as it is applied: reached, as MAVSDK counts it
            self._broadcast(mavlink.MAVLink_mission_item_reached_message(self.mission_current))
            self.mission_current += 1
        if self.mission_current >= len(self.mission):
            self._mission_done()
            return
        s = self.snapshot
        self.reference.reference = Waypoints(((s.x, s.y, max(s.z, 0.0)), self._target()),
                                             self.params.values["QC_MIS_SPEED"], s.t, s.psi)
        self._broadcast(mavlink.MAVLink_mission_current_message(self.mission_current))

    def _target(self) -> tuple[float, float, float]:
        """The current item's point (a takeoff without a position climbs where it is)."""
        x, y, z = self.mission[self.mission_current]["point"]
        s = self.snapshot
        return (s.x if x is None else x, s.y if y is None else y, z)

    def _mission_done(self) -> None:
        """Hold at the last waypoint (not where the vehicle happens to be)."""
        last = next((it["point"] for it in reversed(self.mission)
                     if it["point"] is not None), None)
        self.mission_current = max(len(self.mission) - 1, 0)
        self.statustext("Mission finished, holding")
        self._set_mode("hold")
        if last is not None:
            s = self.snapshot
            self.reference.reference = Hold(s.x if last[0] is None else last[0],
                                            s.y if last[1] is None else last[1], last[2], s.psi)

    def _vehicle_logic(self, t: float) -> None:
        s = self.snapshot
        on_ground = s.z < 0.01 and abs(s.vz) < 0.05
        if self.mode == "takeoff" and self.armed and self.takeoff_alt is not None:
            self.landed = mavlink.MAV_LANDED_STATE_TAKEOFF
            if abs(s.z - self.takeoff_alt) < 0.05:
                self.landed = mavlink.MAV_LANDED_STATE_IN_AIR
                target = self.reference.reference  # keep holding the takeoff point
                self.takeoff_alt = None
                self.statustext("Takeoff complete")
                self._set_mode("hold")
                self.reference.reference = target
        elif self.mode == "land":
            if on_ground:
                if self._ground_since is None:
                    self._ground_since = t
                elif t - self._ground_since >= 1.0:
                    self.landed = mavlink.MAV_LANDED_STATE_ON_GROUND
                    self._disarm("Landing detected, disarmed")
                    self._set_mode("hold")
            else:
                self._ground_since = None
        elif self.armed and self.landed != mavlink.MAV_LANDED_STATE_TAKEOFF:
            self.landed = (mavlink.MAV_LANDED_STATE_ON_GROUND if on_ground
                           else mavlink.MAV_LANDED_STATE_IN_AIR)
        if self.mode == "mission":
            self._mission_progress(s)
        if self.mode in MANUAL_MODES:
            self._manual_inputs(t)

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.controller.armed = False
        self._ground_since = None
        self.statustext(text)

    # ---- handlers (master thread) --------------------------------------------------
    def _handle(self, link: Link, msg) -> None:
        """Check the fields a handler uses (wire.refusal), then run it; any failure is
        contained (counted, logged once per kind, answered FAILED where the protocol
        has an answer)."""
        name = f"_on_{msg.get_type().lower()}"
        handler = getattr(self, name, None)
        if handler is None:
            return
        try:
            refused = wire.refusal(msg)
            if refused is not None:
                self._refuse(link, msg, refused)
                return
            handler(link, msg)
        except Exception as e:
            self._contained(name, e)
            self._answer_failure(link, msg)

    def _refuse(self, link: Link, msg, r: wire.Refusal) -> None:
        """A request with a field out of range: refused as the protocol says, if it says."""
        mtype = msg.get_type()
        self.counters["refused"] += 1
        self.counters[f"refused:{mtype}"] += 1  # handled types only: bounded
        if mtype == "MANUAL_CONTROL":
            self.counters["manual_out_of_range"] += 1
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._ack(link, msg.command, r.code, r.text(f"Command {msg.command}", "denied"),
                      msg)
            return
        text = r.text("setpoint" if mtype.startswith("SET_POSITION_TARGET") else mtype)
        self.statustext(text, mavlink.MAV_SEVERITY_WARNING)
        if r.code is not None and mtype.startswith("MISSION_"):
            link.send(mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), r.code,
                getattr(msg, "mission_type", 0)))

    def _answer_failure(self, link: Link, msg) -> None:
        mtype = msg.get_type()
        try:
            if mtype in ("COMMAND_LONG", "COMMAND_INT"):
                self._ack(link, msg.command, mavlink.MAV_RESULT_FAILED, None, msg)
            elif mtype.startswith("MISSION_"):
                self.mission_upload = None
                link.send(mavlink.MAVLink_mission_ack_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ERROR, 0))
        except Exception as e:
            self._contained("answer_failure", e)

    def _param_error(self, link: Link, msg, name: str, index: int, error: int) -> None:
        link.send(mavlink.MAVLink_param_error_message(
            msg.get_srcSystem(), msg.get_srcComponent(), name.encode()[:16], index, error))

    # parameters
    def _param_value(self, name: str):
        spec = self.params.specs[name]
        return mavlink.MAVLink_param_value_message(
            name.encode(), encode(spec, self.params.values[name]), spec.type,
            len(self.params.order), self.params.index(name))

    def _on_param_request_list(self, link, msg):
        for name in self.params.order:
            link.send(self._param_value(name))

    def _on_param_request_read(self, link, msg):
        name = wire.param_id(msg) if msg.param_index < 0 else None
        if name is None and 0 <= msg.param_index < len(self.params.order):
            name = self.params.order[msg.param_index]
        if name in self.params.specs:
            link.send(self._param_value(name))
        else:
            self._param_error(link, msg, wire.param_id(msg) or "", msg.param_index,
                              mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)

    def _on_param_set(self, link, msg):
        name = wire.param_id(msg)
        spec = self.params.specs.get(name)
        if spec is None:
            self.statustext(f"unknown parameter {name or repr(msg.param_id)}"[:100],
                            mavlink.MAV_SEVERITY_WARNING)
            self._param_error(link, msg, name or "", -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        value = decode(spec, msg.param_value, msg.param_type)
        reason = self.params.set(name, value)
        if reason is not None:
            self.statustext(f"param rejected: {reason}", mavlink.MAV_SEVERITY_WARNING)
        elif name in GAIN_KEYS:
            v = self.params.values
            self.controller.set_gains(gains_from_mapping({GAIN_KEYS[k]: v[k] for k in GAIN_KEYS}))
        self._broadcast(self._param_value(name))
        if reason is not None:  # the value kept (above), and why (PARAM_ERROR, as PX4 does)
            link.send(mavlink.MAVLink_param_error_message(
                msg.get_srcSystem(), msg.get_srcComponent(), name.encode(),
                self.params.index(name), mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE))

    # commands
    def _ack(self, link, cmd: int, result: int, text: str | None = None, msg=None):
        if text:
            self.statustext(text, mavlink.MAV_SEVERITY_WARNING
                            if result != mavlink.MAV_RESULT_ACCEPTED else mavlink.MAV_SEVERITY_INFO)
        link.send(mavlink.MAVLink_command_ack_message(
            cmd, result, 0, 0, msg.get_srcSystem() if msg else 0,
            msg.get_srcComponent() if msg else 0))

    def _on_command_long(self, link, msg):
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
             msg.param7]
        self._command(link, msg, msg.command, p, global_int=False)

    def _on_command_int(self, link, msg):
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        self._command(link, msg, msg.command, p, global_int=True, frame=msg.frame)

    def _command(self, link, msg, cmd, p, global_int, frame=None):
        handler = COMMANDS.get(cmd)
        if handler is None:
            self._ack(link, cmd, mavlink.MAV_RESULT_UNSUPPORTED, msg=msg)
            return
        self._after_ack = []
        try:
            result, text = handler(self, p, global_int)
        except (ValueError, OverflowError, TypeError) as e:  # e.g. NaN where an int is due
            result, text = mavlink.MAV_RESULT_DENIED, f"Command {cmd} denied: {e}"
        self._ack(link, cmd, result, text, msg)
        for m in self._after_ack:  # requested messages follow the ACK, as PX4 does
            self._broadcast(m)

    def _cmd_arm(self, p, _gi):
        arm = p[0] >= 0.5
        force = p[1] == 21196  # NaN (as MAVSDK sends) is not the magic number
        if arm:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED, None
            if self.landed != mavlink.MAV_LANDED_STATE_ON_GROUND and not force:
                return mavlink.MAV_RESULT_DENIED, "Arming denied: not on the ground"
            if self.mode in MANUAL_MODES and self.manual["z"] > 100 and \
                    self.params.values["QC_MAN_THR"]:
                return mavlink.MAV_RESULT_DENIED, "Arming denied: throttle not low"
            self.armed = True
            self.controller.armed = True
            self._hold_here(0.0 if self.landed == mavlink.MAV_LANDED_STATE_ON_GROUND else None)
            if self.mode == "takeoff":
                self._start_takeoff()
            return mavlink.MAV_RESULT_ACCEPTED, "Armed"
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, None
        if self.landed not in (mavlink.MAV_LANDED_STATE_ON_GROUND,) and not force:
            return mavlink.MAV_RESULT_DENIED, "Disarming denied: in the air"
        self._disarm("Disarmed")
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _relative_alt(self, alt_amsl: float) -> float:
        return alt_amsl - self.home[2]

    def _cmd_takeoff(self, p, _gi):
        alt = p[6]
        if math.isnan(alt):
            rel = self.params.values["MIS_TAKEOFF_ALT"]
        elif not math.isfinite(alt):
            return mavlink.MAV_RESULT_DENIED, "Takeoff denied: altitude not finite"
        else:
            rel = self._relative_alt(alt)
        if not 0.05 <= rel <= 20.0:
            return mavlink.MAV_RESULT_DENIED, f"Takeoff denied: altitude {rel:.2f} m"
        self.takeoff_alt = rel
        self.mode = "takeoff"
        self._start_takeoff()
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_land(self, p, _gi):
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Land denied: not armed"
        self._set_mode("land")
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_set_mode(self, p, _gi):
        if not all(math.isfinite(v) for v in p[:3]):
            return mavlink.MAV_RESULT_DENIED, "Mode denied: mode numbers not finite"
        base, main, sub = int(p[0]), int(p[1]), int(p[2])
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED, "Only custom (PX4) modes are supported"
        mode = MODE_BY_PX4.get((main, sub if main == 4 else 0))
        if mode is None:
            return mavlink.MAV_RESULT_DENIED, f"Unknown mode {main}/{sub}"
        return self._switch_mode(mode)

    def _switch_mode(self, mode):
        if mode == "mission" and not self.mission:
            return mavlink.MAV_RESULT_DENIED, "Mission denied: no mission"
        if mode == "takeoff":
            return self._cmd_takeoff([math.nan] * 7, False)
        if mode == "land" and not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Land denied: not armed"
        self._set_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_mission_start(self, p, _gi):
        if not self.mission:
            return mavlink.MAV_RESULT_DENIED, "Mission denied: no mission"
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Mission denied: not armed"
        first = int(p[0]) if math.isfinite(p[0]) else 0
        if 0 <= first < len(self.mission):
            self.mission_current = first
        self.mode = "hold"
        self._set_mode("mission")
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_reposition(self, p, global_int):
        lat, lon, alt = p[4], p[5], p[6]
        if global_int:
            lat, lon = lat / 1e7, lon / 1e7
        if not all(math.isfinite(v) for v in (lat, lon, alt)):
            return mavlink.MAV_RESULT_DENIED, "Reposition denied: position not finite"
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED, "Reposition denied: not armed"
        n, e, d = frames.ned_from_global(self.home, lat, lon, alt)
        x, y, z = frames.paper_from_ned(n, e, d)
        if math.hypot(x, y) > 1000 or not 0.05 <= z <= 100:
            return mavlink.MAV_RESULT_DENIED, "Reposition denied: out of range"
        s = self.snapshot
        self.mode = "hold"
        self.reference.reference = Waypoints(((s.x, s.y, s.z), (x, y, z)),
                                             self.params.values["QC_MIS_SPEED"], s.t, s.psi)
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_message_interval(self, p, _gi):
        name = STREAM_IDS.get(int(p[0])) if math.isfinite(p[0]) else None
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, None
        if name == "HEARTBEAT":
            return mavlink.MAV_RESULT_DENIED, "The heartbeat stays at 1 Hz"
        us = p[1]
        if not math.isfinite(us) or us < -1:
            return mavlink.MAV_RESULT_DENIED, "Message interval denied: bad interval"
        self.intervals[name] = STREAMS[name] if us == 0 else (0.0 if us == -1 else us / 1e6)
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_request_message(self, p, _gi):
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        name = STREAM_IDS.get(msg_id)
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, None
        self._after_ack += [self._heartbeat()] if name == "HEARTBEAT" else \
            self._telemetry(name)
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_capabilities(self, p, _gi):
        self._after_ack += self._telemetry("AUTOPILOT_VERSION")
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_home(self, p, _gi):
        self._after_ack.append(self._home_position())
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _cmd_change_speed(self, p, _gi):
        speed = p[1]
        if speed == -1 or (math.isfinite(speed) and speed == 0):
            return mavlink.MAV_RESULT_ACCEPTED, None
        reason = self.params.set("QC_MIS_SPEED", speed) if math.isfinite(speed) else "speed"
        if reason:
            return mavlink.MAV_RESULT_DENIED, f"Speed denied: {reason}"
        return mavlink.MAV_RESULT_ACCEPTED, None

    # legacy SET_MODE message (MAVProxy's mode command)
    def _on_set_mode(self, link, msg):
        main = (msg.custom_mode >> 16) & 0xFF
        sub = (msg.custom_mode >> 24) & 0xFF
        mode = MODE_BY_PX4.get((main, sub if main == 4 else 0))
        if mode is None:
            self.statustext(f"Unknown mode {main}/{sub}", mavlink.MAV_SEVERITY_WARNING)
            return
        self._switch_mode(mode)

    # setpoints
    def _offboard_target(self, msg) -> bool:
        """Whether a position setpoint is to be looked at (offboard mode, position used)."""
        if self.mode != "offboard":
            self.counters["setpoint_not_offboard"] += 1
            return False
        return not msg.type_mask & 0b111  # only position setpoints are used

    def _hold_setpoint(self, x: float, y: float, z: float, psi: float) -> None:
        """Hold a setpoint (paper's frame), unless it is not finite or out of range."""
        if not all(math.isfinite(v) for v in (x, y, z, psi)):
            self.statustext("setpoint rejected: not finite", mavlink.MAV_SEVERITY_WARNING)
        elif z < 0 or z > 100 or math.hypot(x, y) > 1000:
            self.statustext("setpoint rejected: out of range", mavlink.MAV_SEVERITY_WARNING)
        else:
            self.reference.reference = Hold(x, y, z, psi)

    def _on_set_position_target_local_ned(self, link, msg):
        if not self._offboard_target(msg):
            return
        x, y, z = frames.paper_from_ned(msg.x, msg.y, msg.z)
        psi = self.snapshot.psi if msg.type_mask & 1024 or not math.isfinite(msg.yaw) \
            else frames.yaw_to_psi(msg.yaw)
        self._hold_setpoint(x, y, z, psi)

    def _on_set_position_target_global_int(self, link, msg):
        if not self._offboard_target(msg):
            return
        alt = msg.alt
        if msg.coordinate_frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            alt += self.home[2]
        n, e, d = frames.ned_from_global(self.home, msg.lat_int / 1e7, msg.lon_int / 1e7, alt)
        self._hold_setpoint(*frames.paper_from_ned(n, e, d), self.snapshot.psi)

    # joystick
    def _on_manual_control(self, link, msg):
        vals = (msg.x, msg.y, msg.z, msg.r)
        if not all(-1000 <= v <= 1000 for v in vals):
            self.counters["manual_out_of_range"] += 1
            return
        self.manual.update({"x": msg.x, "y": msg.y, "z": msg.z, "r": msg.r,
                            "t": self.snapshot.t})

    def _manual_inputs(self, t: float) -> None:
        c, m = self.controller, self.manual
        if m["t"] is None or t - m["t"] > self.params.values["COM_RC_LOSS_T"]:
            if any(v == "manual" for v in c.modes.values()):
                for axis in c.modes:
                    c.set_mode(axis, "auto")
                self._hold_here()
                self.statustext("Manual control lost: holding", mavlink.MAV_SEVERITY_WARNING)
            return
        tau = self.params.values["QC_MAN_TAU_MAX"]
        model = c.model
        c.manual.throttle = max(0.0, m["z"] / 500.0 * model.m * model.g)  # mid-stick hovers
        c.manual.yaw = -m["r"] / 1000.0 * tau  # stick right: clockwise, psi decreases
        c.manual.pitch = -m["x"] / 1000.0 * tau  # stick forward: nose down, towards +x
        c.manual.roll = -m["y"] / 1000.0 * tau  # stick right: right side down, towards -y
        for axis, pname in (("throttle", "QC_MAN_THR"), ("yaw", "QC_MAN_YAW"),
                            ("pitch", "QC_MAN_PITCH"), ("roll", "QC_MAN_ROLL")):
            c.set_mode(axis, "manual" if self.params.values[pname] else "auto")

    # missions
    def _on_mission_count(self, link, msg):
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            link.send(mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(),
                mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type))
            return
        if msg.count > 500:
            link.send(mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_NO_SPACE, 0))
            return
        self.mission_upload = {"count": msg.count, "items": [], "link": link,
                               "src": (msg.get_srcSystem(), msg.get_srcComponent())}
        if msg.count == 0:
            self._finish_upload()
        else:
            link.send(mavlink.MAVLink_mission_request_int_message(
                *self.mission_upload["src"], 0, 0))

    def _on_mission_item_int(self, link, msg):
        up = self.mission_upload
        if up is None or msg.seq != len(up["items"]):
            return
        item = self._mission_item(msg)
        if isinstance(item, wire.Refusal | str):
            code = item.code if isinstance(item, wire.Refusal) else mavlink.MAV_MISSION_INVALID
            link.send(mavlink.MAVLink_mission_ack_message(*up["src"], code, 0))
            text = item.text("Mission item") if isinstance(item, wire.Refusal) else \
                f"Mission rejected: {item}"
            self.statustext(text, mavlink.MAV_SEVERITY_WARNING)
            self.mission_upload = None
            return
        up["items"].append(item)
        if len(up["items"]) == up["count"]:
            self._finish_upload()
        else:
            link.send(mavlink.MAVLink_mission_request_int_message(*up["src"],
                                                                  len(up["items"]), 0))

    def _on_mission_item(self, link, msg):
        """The older float form (degrees): stored as MISSION_ITEM_INT would be."""
        from types import SimpleNamespace

        up = self.mission_upload
        if up is None or msg.seq != len(up["items"]):
            return
        refused = wire.item_refusal(msg, float_form=True)
        if refused is not None:  # x, y are degrees here: checked before conversion
            link.send(mavlink.MAVLink_mission_ack_message(*up["src"], refused.code, 0))
            self.statustext(refused.text("Mission item"), mavlink.MAV_SEVERITY_WARNING)
            self.mission_upload = None
            return
        fields = {k: getattr(msg, k) for k in ("seq", "frame", "command", "current",
                                                "autocontinue", "param1", "param2", "param3",
                                                "param4", "z", "mission_type")}
        if msg.command in wire.NAV_ITEMS:  # a global frame (item_refusal): degrees
            fields.update(x=frames.degE7(msg.x), y=frames.degE7(msg.y))
        else:  # not used: kept if it fits MISSION_ITEM_INT's int32, else 0
            fields.update({k: int(v) if math.isfinite(v) and abs(v) < 2**31 else 0
                           for k, v in (("x", msg.x), ("y", msg.y))})
        self._on_mission_item_int(link, SimpleNamespace(**fields))

    def _finish_upload(self):
        up = self.mission_upload
        self.mission = up["items"]
        self.mission_current = 0
        self.mission_upload = None
        up["link"].send(mavlink.MAVLink_mission_ack_message(
            *up["src"], mavlink.MAV_MISSION_ACCEPTED, 0))

    def _mission_item(self, msg):
        """A stored item: the raw fields (for download) and the point it flies to; or why
        it is refused (a wire.Refusal, or a text: out of the flight envelope)."""
        refused = wire.item_refusal(msg, float_form=False)
        if refused is not None:
            return refused
        raw = {k: getattr(msg, k) for k in ("frame", "command", "current", "autocontinue",
                                            "param1", "param2", "param3", "param4", "x", "y",
                                            "z", "mission_type")}
        point = None
        if msg.command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF,
                           mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LAND):
            if msg.frame not in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
                return f"frame {msg.frame} not supported"
            alt = msg.z + (self.home[2] if msg.frame in (
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) else 0.0)
            if not (math.isfinite(msg.z) and -90e7 <= msg.x <= 90e7 and -180e7 <= msg.y <= 180e7):
                return "position out of range"
            n, e, d = frames.ned_from_global(self.home, msg.x / 1e7, msg.y / 1e7, alt)
            x, y, z = frames.paper_from_ned(n, e, d)
            if msg.command == mavlink.MAV_CMD_NAV_LAND:
                z = 0.0
            if msg.command == mavlink.MAV_CMD_NAV_TAKEOFF and (msg.x == 0 and msg.y == 0):
                x = y = None
            if math.hypot(x or 0.0, y or 0.0) > 1000 or not -0.01 <= z <= 100:
                return "position out of range"
            point = (x, y, z)
        elif msg.command not in (mavlink.MAV_CMD_DO_CHANGE_SPEED,):
            return f"command {msg.command} not supported"
        return {"raw": raw, "point": point}

    def _on_mission_request_list(self, link, msg):
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            link.send(mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))
            return
        link.send(mavlink.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), len(self.mission), 0))

    def _on_mission_request_int(self, link, msg):
        if not 0 <= msg.seq < len(self.mission):
            link.send(mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_INVALID_SEQUENCE,
                0))
            return
        r = self.mission[msg.seq]["raw"]
        link.send(mavlink.MAVLink_mission_item_int_message(
            msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, r["frame"], r["command"],
            int(msg.seq == self.mission_current), r["autocontinue"], r["param1"], r["param2"],
            r["param3"], r["param4"], r["x"], r["y"], r["z"], 0))

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, link, msg):
        if msg.mission_type not in (mavlink.MAV_MISSION_TYPE_MISSION,
                                    mavlink.MAV_MISSION_TYPE_ALL):  # no fence, no rally
            link.send(mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED,
                msg.mission_type))
            return
        self.mission = []
        self.mission_current = 0
        if self.mode == "mission":
            self._set_mode("hold")
        link.send(mavlink.MAVLink_mission_ack_message(
            msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, 0))

    def _on_mission_set_current(self, link, msg):
        if 0 <= msg.seq < len(self.mission):
            self.mission_current = msg.seq
            if self.mode == "mission":
                self._start_mission()
        self._broadcast(mavlink.MAVLink_mission_current_message(self.mission_current))

    def _mission_progress(self, s: Snapshot) -> None:
        if self.mission_current >= len(self.mission):
            return
        item = self.mission[self.mission_current]
        if math.dist((s.x, s.y, s.z), self._target()) > self.params.values["QC_ACC_RAD"]:
            return
        raw = item["raw"]
        if raw["command"] == mavlink.MAV_CMD_NAV_LOITER_TIME:
            if self._loiter_until is None:
                self._loiter_until = s.t + max(0.0, raw["param1"])
            if s.t < self._loiter_until:
                return
        self._broadcast(mavlink.MAVLink_mission_item_reached_message(self.mission_current))
        self.mission_current += 1
        if raw["command"] == mavlink.MAV_CMD_NAV_LAND:
            self._set_mode("land")
            return
        if self.mission_current >= len(self.mission):
            self._mission_done()
        else:
            self._start_mission()


COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: MavlinkBridge._cmd_arm,
    mavlink.MAV_CMD_NAV_TAKEOFF: MavlinkBridge._cmd_takeoff,
    mavlink.MAV_CMD_NAV_LAND: MavlinkBridge._cmd_land,
    mavlink.MAV_CMD_DO_SET_MODE: MavlinkBridge._cmd_set_mode,
    mavlink.MAV_CMD_MISSION_START: MavlinkBridge._cmd_mission_start,
    mavlink.MAV_CMD_DO_REPOSITION: MavlinkBridge._cmd_reposition,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: MavlinkBridge._cmd_message_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: MavlinkBridge._cmd_request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MavlinkBridge._cmd_capabilities,
    mavlink.MAV_CMD_GET_HOME_POSITION: MavlinkBridge._cmd_home,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: MavlinkBridge._cmd_change_speed,
}
