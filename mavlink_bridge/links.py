"""MAVLink links and the .tlog: one pymavlink connection per URL, read as raw frames
(so that pymavlink's parser keeps no state per message name, id or source), written by
pymavlink (signed when the session is), every message in both directions in the .tlog."""

from __future__ import annotations

import errno
import socket
import struct
import threading
import time
from collections import Counter
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from . import wire
from .bounded import LruDict, TokenBucket
from .signing import Verifier

SYSTEM_ID, COMPONENT_ID = 1, 1
#: udpin peers answered at most; a new one beyond waits until one is silent for
#: PEER_TIMEOUT (counted "peers_refused").
MAX_PEERS = 16
PEER_TIMEOUT = 10.0
#: Signing streams (link id, system, component) remembered per link at most.
MAX_SIGNING_STREAMS = 256
#: The .tlog: flushed this often at most; incoming messages logged at most this many a
#: second, and in a burst (beyond: counted "tlog_skipped"; what the vehicle sends is all
#: logged).
TLOG_FLUSH_S = 0.05
TLOG_IN_PER_S = 2_000
TLOG_IN_BURST = 2_000
SOCKET_BUFFER = 1 << 22  # SO_RCVBUF asked for (the kernel caps it at net.core.rmem_max)
RECEIVE_BATCH = 25  # datagrams read between two looks at the master's quiet window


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


#: Answers to reads (one per PARAM_REQUEST_READ or MISSION_REQUEST_LIST, one per
#: parameter for PARAM_REQUEST_LIST) a second, and in a burst, at most, in all and per
#: source (READ_SOURCES sources remembered); the excess requests are dropped unparsed and
#: counted ("read_limited").
READ_ANSWERS_PER_S = 5_000
READ_ANSWERS_BURST = 500
READ_ANSWERS_PER_S_PER_SOURCE = 1_000
READ_SOURCES = 256


class Reception:
    """What arrives, frame by frame (the receiver's thread): classified by its header
    (wire.KINDS), its signature verified, then counted, answered, queued or dropped;
    decoded only if the vehicle uses it and there is room for it."""

    def __init__(self, bridge):
        self.bridge = bridge
        self.counters = bridge.counters
        self.inbox = bridge.inbox
        self._reads = TokenBucket(READ_ANSWERS_PER_S, READ_ANSWERS_BURST)
        self._source_reads = LruDict(READ_SOURCES)  # source -> TokenBucket
        self._decoder = mavlink.MAVLink(None)  # the master thread's (stream slots)
        self._tlog_in = TokenBucket(TLOG_IN_PER_S, TLOG_IN_BURST)

    def frame(self, link: Link, frame: bytes, addr) -> None:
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
            if msg_id == 0:
                c["gcs_heartbeats"] += 1
                self.bridge.gcs_seen = True  # for the vehicle's data link failsafe
            else:
                c["request_data_stream"] += 1
            self._log_in(link, frame)
            return
        if kind == "latest":
            self.inbox.put_latest(source, (msg_id, wire.target_byte(frame, msg_id)),
                                  (link, frame, True))
            return
        if kind == "read":
            cost = len(self.bridge.params.order) if msg_id == wire.PARAM_REQUEST_LIST_ID \
                else wire.read_cost(frame, msg_id)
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
        msg = self._decode(frame, link.decoder)
        if msg is None or not self._for_us(msg):
            return
        c["received"] += 1
        self._log_in(link, frame)
        if kind == "read":
            # reads change nothing: answered here at once, so that a flood of them never
            # queues up ahead of commands, nor costs the master thread its deadlines
            self.bridge.handle(link, msg)
        elif not self.inbox.put(source, (link, msg, False)):
            c["dropped"] += 1

    def decode_late(self, link: Link, frame: bytes):
        """A stream slot's frame, decoded by the master's thread when it takes it."""
        msg = self._decode(frame, self._decoder)
        if msg is None or not self._for_us(msg):
            return None
        self.counters["received"] += 1
        self._log_in(link, msg.get_msgbuf())
        return msg

    def _log_in(self, link: Link, frame) -> None:
        if link.tlog is not None:
            if self._tlog_in.take():
                link.tlog.write(frame)
            else:
                self.counters["tlog_skipped"] += 1

    def _decode(self, frame: bytes, decoder):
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


def statustext_messages(text: str, severity: int, text_id: int) -> list:
    """A STATUSTEXT, in chunks of 50 bytes with MAVLink 2's id and chunk_seq if longer
    (as clients reassemble them); at most 20 chunks."""
    data = text.encode()[:50 * 20]
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(severity, data)]
    chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
    if len(chunks[-1]) == 50:
        chunks.append(b"")  # a terminating empty chunk
    return [mavlink.MAVLink_statustext_message(severity, chunk, text_id, seq)
            for seq, chunk in enumerate(chunks)]
