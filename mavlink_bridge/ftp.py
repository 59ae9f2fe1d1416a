"""MAVLink FTP (FILE_TRANSFER_PROTOCOL), read-only, over a small tree held in memory: the
component metadata files (metadata.py). Nothing a client sends is ever joined to a path
of the machine's file system: a path is a key of that tree or it is not found.

Each request is a 12-byte header (seq uint16, session, opcode, size, req_opcode,
burst_complete, a pad byte, offset uint32) and up to 239 bytes of data; the answer is an
ACK (128) or a NAK (129, data[0] the error) with seq + 1, req_opcode the request's
opcode, and the request's session and offset. Served:

- OpenFileRO (path): a session on the file; the ACK's data is the file's length
  (uint32). The session's number is the one asked for if it is free (as ArduPilot does,
  and MAVProxy relies on), else the lowest free one; MAX_SESSIONS at most (then
  NoSessionsAvailable; a session unused for SESSION_IDLE_S is given to a new open);
- ReadFile (session, offset, size): up to size bytes from offset (EOF past the end);
- BurstReadFile (session, offset, size): packets of up to size bytes from offset, with
  seq + 1, seq + 2, ..., at most BURST_PACKETS of them; at the end of the file the burst
  ends with a NAK EOF (as PX4 ends one), else its last packet has burst_complete = 1;
- ListDirectory (path, offset = the entry to start from): entries "F<name>\\t<size>" and
  "D<name>", each ending with a NUL, as many as fit; EOF past the last;
- CalcFileCRC32 (path): the ACK's data is the file's CRC32 (uint32; the CRC of PX4's
  ``crc32part`` and of component metadata's ``fileCrc``), which MAVSDK's
  ``are_files_identical`` compares with its local file's; no session is needed;
- TerminateSession, ResetSessions; None (0) is ACKed;
- every other opcode (the writes among them: the tree is read-only) is NAKed
  UnknownCommand. An unknown path is FileNotFound, an unknown session InvalidSession, a
  size above 239 InvalidDataSize (checked before, by wire.refusal).

A request repeated with the same header and data (a client's retransmission after a lost
answer) gets the same answer again, from a cache of the last answer per source and
session, for RETRANSMIT_S (so a repeated OpenFileRO does not open a second session)."""

from __future__ import annotations

import struct
import threading
import time

from pymavlink.dialects.v20 import common as mavlink

from . import metadata, wire
from .bounded import LruDict

HEADER = struct.Struct("<HBBBBBxI")
HEADER_SIZE, DATA_MAX = HEADER.size, wire.FTP_DATA_MAX  # 12, 239
PAYLOAD_SIZE = HEADER_SIZE + DATA_MAX  # 251: FILE_TRANSFER_PROTOCOL.payload
MAX_SESSIONS = 4
SESSION_IDLE_S = 30.0
BURST_PACKETS = wire.FTP_BURST_PACKETS
ANSWERS_KEPT = 64  # (source, session) answers kept for retransmissions, each for
RETRANSMIT_S = 5.0  # at most (a client that starts again at seq 0 gets fresh answers)

C = mavlink
ACK, NAK = C.MAV_FTP_OPCODE_ACK, C.MAV_FTP_OPCODE_NAK
NONE, TERMINATE, RESET, LIST = (C.MAV_FTP_OPCODE_NONE, C.MAV_FTP_OPCODE_TERMINATESESSION,
                                C.MAV_FTP_OPCODE_RESETSESSION,
                                C.MAV_FTP_OPCODE_LISTDIRECTORY)
OPEN, READ, BURST = (C.MAV_FTP_OPCODE_OPENFILERO, C.MAV_FTP_OPCODE_READFILE,
                     C.MAV_FTP_OPCODE_BURSTREADFILE)
CRC32 = C.MAV_FTP_OPCODE_CALCFILECRC  # 14
EOF, INVALID_SESSION = C.MAV_FTP_ERR_EOF, C.MAV_FTP_ERR_INVALIDSESSION
NOT_FOUND, UNKNOWN = C.MAV_FTP_ERR_FILENOTFOUND, C.MAV_FTP_ERR_UNKNOWNCOMMAND


def packet(seq, session, opcode, req_opcode, offset=0, data=b"", burst_complete=0) -> bytes:
    """An answer's payload, padded to the field's 251 bytes."""
    head = HEADER.pack(seq & 0xFFFF, session, opcode, len(data), req_opcode, burst_complete,
                       offset)
    return (head + data).ljust(PAYLOAD_SIZE, b"\0")


def request_of(payload) -> tuple:
    """(seq, session, opcode, size, offset, data) of a request's payload."""
    raw = bytes(payload).ljust(PAYLOAD_SIZE, b"\0")[:PAYLOAD_SIZE]
    seq, session, opcode, size, _, _, offset = HEADER.unpack_from(raw)
    return seq, session, opcode, size, offset, raw[HEADER_SIZE:HEADER_SIZE + size]


def path_of(data: bytes) -> str:
    """A path as sent (up to its first NUL), without leading slashes: a key of the tree."""
    return data.split(b"\0", 1)[0].decode("utf-8", "replace").lstrip("/")


class Server:
    """The FTP server of one vehicle: ``answer(payload, source)`` -> answer payloads."""

    def __init__(self, files: dict[str, bytes], clock=time.monotonic):
        self.files = dict(files)  # name (no slashes: one directory) -> content
        self.clock = clock
        self.sessions: dict[int, list] = {}  # number -> [file name, last used]
        self._answers = LruDict(ANSWERS_KEPT)  # (source, session) -> (request, answers)

    def answer(self, payload, source=None) -> list[bytes]:
        req = request_of(payload)
        key, raw = (source, req[1]), bytes(payload)[:HEADER_SIZE + req[3]]
        kept, now = self._answers.get(key), self.clock()
        if kept is not None and kept[0] == raw and now - kept[2] < RETRANSMIT_S:
            return kept[1]
        out = self._answer(*req)
        self._answers[key] = (raw, out, now)
        return out

    def _answer(self, seq, session, opcode, size, offset, data) -> list[bytes]:
        def ack(body=b"", at=offset, sess=session):
            return [packet(seq + 1, sess, ACK, opcode, at, body)]

        def nak(error):
            return [packet(seq + 1, session, NAK, opcode, offset, bytes([error]))]

        if size > DATA_MAX:
            return nak(C.MAV_FTP_ERR_INVALIDDATASIZE)
        if opcode == NONE:
            return ack()
        if opcode == RESET:
            self.sessions.clear()
            return ack()
        if opcode == LIST:
            return self._list(path_of(data), offset, ack, nak)
        if opcode == CRC32:  # no session: the file's CRC32, as PX4's crc32part makes it
            name = path_of(data)
            if name not in self.files:
                return nak(NOT_FOUND)
            return ack(struct.pack("<I", metadata.crc32(self.files[name])))
        if opcode == OPEN:
            name = path_of(data)
            if name not in self.files:
                return nak(NOT_FOUND)
            number = self._open(session, name)
            if number is None:
                return nak(C.MAV_FTP_ERR_NOSESSIONSAVAILABLE)
            return ack(struct.pack("<I", len(self.files[name])), 0, number)
        if opcode not in (TERMINATE, READ, BURST):
            return nak(UNKNOWN)
        open_ = self.sessions.get(session)
        if open_ is None:
            return nak(INVALID_SESSION)
        open_[1] = self.clock()
        if opcode == TERMINATE:
            del self.sessions[session]
            return ack()
        content = self.files[open_[0]]
        if offset >= len(content):
            return nak(EOF)
        n = size if 0 < size <= DATA_MAX else DATA_MAX
        if opcode == READ:
            return ack(content[offset:offset + n])
        out = []
        for i in range(BURST_PACKETS):
            at = offset + i * n
            if at >= len(content):  # the end of the file ends the burst
                out.append(packet(seq + 1 + i, session, NAK, opcode, len(content),
                                  bytes([EOF]), 1))
                break
            last = i == BURST_PACKETS - 1
            out.append(packet(seq + 1 + i, session, ACK, opcode, at, content[at:at + n],
                              int(last)))
        return out

    def _open(self, wanted: int, name: str) -> int | None:
        """A new session on name: the number asked for if free, else the lowest free one;
        None if all are in use (one unused for SESSION_IDLE_S is taken back first)."""
        now = self.clock()
        if len(self.sessions) >= MAX_SESSIONS:
            idle = min(self.sessions, key=lambda s: self.sessions[s][1])
            if now - self.sessions[idle][1] < SESSION_IDLE_S:
                return None
            del self.sessions[idle]
        number = wanted if wanted not in self.sessions else \
            next(s for s in range(256) if s not in self.sessions)
        self.sessions[number] = [name, now]
        return number

    def _list(self, path: str, offset: int, ack, nak) -> list[bytes]:
        if path not in ("", "."):
            return nak(C.MAV_FTP_ERR_FAIL if path in self.files else NOT_FOUND)
        entries = [f"F{name}\t{len(content)}".encode() + b"\0"
                   for name, content in sorted(self.files.items())]
        if offset >= len(entries):
            return nak(EOF)
        body = b""
        for e in entries[offset:]:
            if len(body) + len(e) > DATA_MAX:
                break
            body += e
        return ack(body)


_MADE = threading.Lock()


def server(b) -> Server:
    """The bridge's FTP server, made at its first use (by the receiver's thread for a
    request, or the master's for COMPONENT_METADATA: whichever comes first); its files do
    not change while the vehicle runs (the parameter table is fixed)."""
    with _MADE:
        s = getattr(b, "ftp_server", None)
        if s is None:
            table = [b.params.specs[n] for n in b.params.order]
            s = b.ftp_server = Server(metadata.files(table))
    return s


def send(link, msg, answers) -> None:
    for p in answers:
        link.send(C.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(p)))


def on_message(b, link, msg) -> None:
    """FILE_TRANSFER_PROTOCOL: answered on the link it came from, to its sender."""
    source = (id(link), msg.get_srcSystem(), msg.get_srcComponent())
    send(link, msg, server(b).answer(msg.payload, source))


def nak(b, link, msg, error: int) -> None:
    """A NAK with error to a request (a refused field, a failed handler)."""
    seq, session, opcode, _, offset, _ = request_of(msg.payload)
    send(link, msg, [packet(seq + 1, session, NAK, opcode, offset, bytes([error]))])
