"""MAVLink FTP (read-only) and component metadata, in-process at full speed
(tests/vehicle.py's SteppedVehicle: frames fed through the bridge's receiving path).

What is expected comes from the protocols, not from the server's code:

- the FTP payload as mavlink.io's FTP page lays it out (a 12-byte header: seq uint16,
  session, opcode, size, req_opcode, burst_complete, a pad byte, offset uint32; then
  data), its opcodes and NAK errors (pymavlink's MAV_FTP_* enums), the answer's seq being
  the request's + 1 (and + 2, + 3, ... within a burst), as QGroundControl's FTPManager
  and MAVProxy's ftp module check them; requests are packed here with this module's own
  struct format;
- the component metadata files against mavlink's parameter.schema.json and
  general.schema.json, re-expressed below as JSON schemas (validated with jsonschema),
  with QGroundControl's reading of them (CompInfoGeneral, CompInfoParam,
  FactMetaData::createFromJsonObject: version 1, a fileCrc, decimalPlaces);
- the parameters' names, types and defaults against the vehicle's PARAM_REQUEST_LIST
  answer, their ranges and values against what the parameter store accepts;
- the CRC32 as MAVLink's (PX4's generator of its metadata files): reflected polynomial
  0xEDB88320, from 0, no final complement, computed bit by bit here;
- COMPONENT_METADATA (397) and COMPONENT_INFORMATION (395) frames against the MAVLink C
  headers (payload layout, CRC extra 182 and 0), the CRC extras also derived from the
  message definitions the way MAVLink's generator does.
"""

from __future__ import annotations

import itertools
import json
import struct
import time

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.params import INT32
from quadcosim.mavlink_bridge import links

from helpers import mavlink_crc32
from vehicle import SteppedVehicle

C = mavlink
GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
WIRE_OUT = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
HEADER = "<HBBBBBBI"  # mavlink.io: seq, session, opcode, size, req_opcode, burst, pad, offset
ACK, NAK = 128, 129
NONE, TERMINATE, RESET, LIST, OPEN, READ = 0, 1, 2, 3, 4, 5
WRITES = {6: "CreateFile", 7: "WriteFile", 8: "RemoveFile", 9: "CreateDirectory",
          10: "RemoveDirectory", 11: "OpenFileWO", 12: "TruncateFile", 13: "Rename"}
BURST = 15
ERR = {"Fail": 1, "InvalidDataSize": 3, "InvalidSession": 4, "NoSessionsAvailable": 5,
       "EOF": 6, "UnknownCommand": 7, "FileNotFound": 10}
assert ERR == {"Fail": C.MAV_FTP_ERR_FAIL, "InvalidDataSize": C.MAV_FTP_ERR_INVALIDDATASIZE,
               "InvalidSession": C.MAV_FTP_ERR_INVALIDSESSION,
               "NoSessionsAvailable": C.MAV_FTP_ERR_NOSESSIONSAVAILABLE,
               "EOF": C.MAV_FTP_ERR_EOF, "UnknownCommand": C.MAV_FTP_ERR_UNKNOWNCOMMAND,
               "FileNotFound": C.MAV_FTP_ERR_FILENOTFOUND}


def request(seq, session, opcode, data=b"", size=None, offset=0) -> bytes:
    """A FILE_TRANSFER_PROTOCOL frame from the ground station (system 255)."""
    head = struct.pack(HEADER, seq, session, opcode, len(data) if size is None else size, 0, 0,
                       0, offset)
    payload = list((head + data).ljust(251, b"\0"))
    return bytes(C.MAVLink_file_transfer_protocol_message(0, 1, 1, payload).pack(GCS))


class Answer:
    def __init__(self, msg):
        raw = bytes(msg.payload)
        (self.seq, self.session, self.opcode, self.size, self.req_opcode, self.burst_complete,
         _, self.offset) = struct.unpack_from(HEADER, raw)
        self.data = raw[12:12 + self.size]
        self.msg = msg

    @property
    def error(self):
        assert self.opcode == NAK and self.size == 1, self  # QGC: a NAK has 1 byte
        return self.data[0]

    def __repr__(self):
        return (f"<{'ACK' if self.opcode == ACK else 'NAK'} seq={self.seq} s={self.session} "
                f"req={self.req_opcode} size={self.size} off={self.offset} "
                f"bc={self.burst_complete} {self.data[:24]!r}>")


@pytest.fixture(scope="module")
def vehicle():
    v = SteppedVehicle()
    yield v
    v.close()


def _pace(v, need=20):
    """Wait for this source's budget of read answers (links.READ_ANSWERS_*) to have room
    for a request, as a client's timeout would (the budget is not what is tested here)."""
    for bucket in list(v.bridge.reception._source_reads.values()):
        bucket.take(0)  # refill to now
        if bucket.tokens < need:
            time.sleep((need - bucket.tokens) / links.READ_ANSWERS_PER_S_PER_SOURCE + 0.01)


def exchange(v, *frames_) -> list[Answer]:
    """The FTP answers to frames (one communication point), each checked to be a frame
    pymavlink decodes, from the vehicle to the ground station."""
    _pace(v)
    out = []
    for m in v.step(*frames_):
        if m.get_type() != "FILE_TRANSFER_PROTOCOL":
            continue
        decoded = mavlink.MAVLink(None).decode(bytearray(m.pack(WIRE_OUT)))
        assert (decoded.target_system, decoded.target_component) == (255, 190)
        out.append(Answer(decoded))
    return out


def one(v, *args, **kw) -> Answer:
    (a,) = exchange(v, request(*args, **kw))
    assert a.seq == (args[0] + 1) % 65536 and a.req_opcode == args[2], a
    return a


_RESETS = itertools.count(1001, 2)


def reset(v):
    """ResetSessions, each time with a new seq (the same seq again would be taken for a
    retransmission, and answered without acting again)."""
    assert one(v, next(_RESETS) % 65536, 0, RESET).opcode == ACK


def open_ro(v, path, seq=10, session=0) -> tuple[int, int]:
    a = one(v, seq, session, OPEN, path.encode())
    assert a.opcode == ACK and a.size == 4, a
    return a.session, struct.unpack("<I", a.data)[0]


def read_all(v, path, chunk=239) -> bytes:
    """The file by ReadFile, chunk by chunk, until EOF."""
    reset(v)
    session, length = open_ro(v, path)
    data, seq = b"", 20
    for _ in range(200):
        a = one(v, seq, session, READ, size=chunk, offset=len(data))
        seq += 2
        if a.opcode == NAK:
            assert a.error == ERR["EOF"] and len(data) == length, (a, len(data), length)
            return data
        assert a.session == session and a.offset == len(data) and 0 < a.size <= chunk, a
        data += a.data
    raise AssertionError("no EOF")


def burst_all(v, path) -> tuple[bytes, list]:
    """The file by BurstReadFile, burst after burst as QGroundControl reads it: the
    next burst from where the last ended, until a NAK EOF in sequence."""
    reset(v)
    session, length = open_ro(v, path)
    data, seq, bursts = b"", 30, []
    for _ in range(50):
        answers = exchange(v, request(seq, session, BURST, size=239, offset=len(data)))
        bursts.append(answers)
        for i, a in enumerate(answers):
            assert a.seq == (seq + 1 + i) % 65536 and a.req_opcode == BURST, a
            assert a.session == session, a
            if a.opcode == NAK:
                assert a.error == ERR["EOF"] and i == len(answers) - 1, answers
                assert len(data) == length
                return data, bursts
            assert a.offset == len(data) and a.size > 0, (a, len(data))
            data += a.data
        assert answers[-1].burst_complete == 1, answers[-1]
        assert not any(a.burst_complete for a in answers[:-1])
        seq = answers[-1].seq + 1
    raise AssertionError("no EOF")


def qgc_path(uri: str) -> str:
    """The path QGroundControl's FTPManager::_parseURI makes of an mftp URI: the scheme
    off but its last slash kept, then "[;comp=N]" removed."""
    assert uri.startswith("mftp://")
    path = uri[len("mftp://") - 1:]
    assert path.startswith("/[;comp=1]") or path.startswith("/")
    return path.replace("[;comp=1]", "")


# ---- the FTP server ---------------------------------------------------------------------

def test_open_read_list_and_sessions(vehicle):
    v = vehicle
    reset(v)
    assert one(v, 1, 0, NONE).opcode == ACK  # None: always ACKed
    listing = one(v, 3, 0, LIST, b"/")
    assert listing.opcode == ACK
    entries = listing.data.split(b"\0")
    assert entries[-1] == b"" and len(entries) == 3, listing
    names = {}
    for e in entries[:-1]:
        kind, rest = e[:1], e[1:].decode()
        name, size = rest.split("\t")
        assert kind == b"F"
        names[name] = int(size)
    assert set(names) == {"general.json", "parameters.json"}
    for name, size in names.items():  # the listed size is the opened file's length
        session, length = open_ro(v, "/" + name, seq=5, session=0)
        assert length == size
        assert one(v, 7, session, TERMINATE).opcode == ACK
        a = one(v, 9, session, READ, size=10)  # terminated
        assert a.opcode == NAK and a.error == ERR["InvalidSession"]
    # a path without its leading slash, as MAVProxy may send it, is the same file
    assert open_ro(v, "general.json", seq=11)[1] == names["general.json"]
    reset(v)
    a = one(v, 13, 0, READ, size=10)  # ResetSessions closed it
    assert a.opcode == NAK and a.error == ERR["InvalidSession"]


def test_list_directory_with_offsets(vehicle):
    v = vehicle
    first = one(v, 1, 0, LIST, b"/", offset=0).data.split(b"\0")[:-1]
    second = one(v, 3, 0, LIST, b"/", offset=1).data.split(b"\0")[:-1]
    assert second == first[1:] and len(first) == 2
    a = one(v, 5, 0, LIST, b"/", offset=2)
    assert a.opcode == NAK and a.error == ERR["EOF"]
    a = one(v, 7, 0, LIST, b"/nowhere")
    assert a.opcode == NAK and a.error == ERR["FileNotFound"]


def test_read_and_burst_read_give_the_same_file(vehicle):
    v = vehicle
    by_read = read_all(v, "/parameters.json")
    by_burst, bursts = burst_all(v, "/parameters.json")
    assert by_burst == by_read
    assert len(by_read) > 3 * 239  # larger than one payload, and than one burst
    assert len(bursts) >= 2 and len(bursts[0]) > 1
    json.loads(by_read)
    # ReadFile with a smaller size gives that many bytes
    assert read_all(v, "/general.json", chunk=50) == by_general(v)


def by_general(v) -> bytes:
    return burst_all(v, "/general.json")[0]


def test_every_nak(vehicle):
    v = vehicle
    reset(v)
    for path in ("/nope.json", "@PARAM/param.pck?withdefaults=1", "/../../etc/passwd",
                 "/etc/passwd", "/tmp", "", "/general.json/x"):
        a = one(v, 1, 0, OPEN, path.encode())
        assert a.opcode == NAK and a.error == ERR["FileNotFound"], (path, a)
    for op in (READ, BURST, TERMINATE):
        a = one(v, 3, 7, op, size=10)
        assert a.opcode == NAK and a.error == ERR["InvalidSession"], a
    session, length = open_ro(v, "/general.json", seq=5)
    for op in (READ, BURST):
        a = one(v, 7, session, op, size=10, offset=length)
        assert a.opcode == NAK and a.error == ERR["EOF"], a
        a = one(v, 9, session, op, size=10, offset=2**32 - 1)
        assert a.opcode == NAK and a.error == ERR["EOF"], a
    before = read_all(v, "/general.json")
    for op, name in WRITES.items():  # the tree is read-only
        a = one(v, 11, 0, op, b"/general.json")
        assert a.opcode == NAK and a.error == ERR["UnknownCommand"], (name, a)
    assert read_all(v, "/general.json") == before  # unchanged, still there
    for op in (16, 127, 128, 129, 255):  # no opcode at all
        a = one(v, 13, 0, op)
        assert a.opcode == NAK and a.error == ERR["UnknownCommand"], a
    a = one(v, 15, 0, OPEN, size=240)  # more data than a payload has
    assert a.opcode == NAK and a.error == ERR["InvalidDataSize"], a
    a = one(v, 17, 0, LIST, b"/general.json")  # a file is no directory
    assert a.opcode == NAK and a.error == ERR["Fail"], a
    assert v.bridge.counters["failures"] == 0


def test_calc_file_crc32_gives_each_files_crc(vehicle):
    """CalcFileCRC32 (14): the file's CRC32 as PX4 computes it (the bitwise crc32part
    above), without a session; an unknown path is FileNotFound. pymavlink's FTP client
    takes the answer."""
    from pymavlink import mavftp

    reset(vehicle)
    for name in ("/general.json", "/parameters.json"):
        a = one(vehicle, 30, 0, 14, name.encode())
        assert a.opcode == ACK and a.size == 4, a
        assert struct.unpack("<I", a.data)[0] == mavlink_crc32(read_all(vehicle, name))
    a = one(vehicle, 32, 0, 14, b"/nope.json")
    assert a.opcode == NAK and a.error == ERR["FileNotFound"], a
    client = mavftp.MAVFTP(_Master(vehicle), 1, 1)
    assert client.cmd_crc(["/general.json"]).error_code == 0


def test_sessions_are_bounded_and_numbered_as_asked(vehicle):
    v = vehicle
    reset(v)
    opened = []
    for i, wanted in enumerate((5, 9, 200, 5)):  # the last one's number is taken
        session, _ = open_ro(v, "/general.json", seq=20 + 2 * i, session=wanted)
        opened.append(session)
    assert opened[:3] == [5, 9, 200] and opened[3] not in opened[:3]
    a = one(v, 40, 0, OPEN, b"/general.json")
    assert a.opcode == NAK and a.error == ERR["NoSessionsAvailable"], a
    assert one(v, 42, 9, TERMINATE).opcode == ACK
    assert open_ro(v, "/parameters.json", seq=44, session=9)[0] == 9
    for s in opened:
        assert one(v, 46, s, READ, size=4).opcode == ACK  # each one reads
    reset(v)


def test_an_idle_session_is_taken_back_for_a_new_open():
    """With every session open, one unused for SESSION_IDLE_S goes to a new open (a client
    that vanished mid-download does not keep the server full); sooner, none does."""
    from quadcosim.mavlink_bridge import ftp

    now = [0.0]
    server = ftp.Server({"f": b"x" * 10}, clock=lambda: now[0])

    def ask(seq, session, opcode, data=b"", size=None):
        (a,) = (Answer(type("M", (), {"payload": p})) for p in server.answer(
            struct.pack(HEADER, seq, session, opcode, len(data) if size is None else size,
                        0, 0, 0, 0) + data, "src"))
        return a

    for s in range(ftp.MAX_SESSIONS):
        assert ask(2 * s, s, OPEN, b"f").session == s
        now[0] += 1.0
    now[0] = ftp.SESSION_IDLE_S - 0.5  # session 0 (opened at 0) idle for just under
    assert ask(20, 9, OPEN, b"f").error == ERR["NoSessionsAvailable"]
    assert ask(22, 1, READ, size=4).opcode == ACK  # session 1 used: 0 is the idlest
    now[0] += 1.5
    assert ask(24, 9, OPEN, b"f").session == 9
    assert ask(26, 0, READ, size=4).error == ERR["InvalidSession"]  # taken back
    assert ask(28, 1, READ, size=4).opcode == ACK


def test_a_repeated_request_gets_the_same_answer(vehicle):
    """A client that lost an answer sends the request again with the same seq: the
    vehicle answers the same, and does not act twice (QGC, MAVProxy, pymavlink retry so)."""
    v = vehicle
    reset(v)
    first = exchange(v, request(50, 0, OPEN, b"/parameters.json"))
    again = exchange(v, request(50, 0, OPEN, b"/parameters.json"))
    assert [a.msg.payload for a in again] == [a.msg.payload for a in first]
    assert first[0].session == 0  # one session opened, not two
    other = one(v, 52, 0, OPEN, b"/parameters.json")  # a new request: a new session
    assert other.opcode == ACK and other.session != 0
    b1 = exchange(v, request(54, 0, BURST, size=100, offset=100))
    b2 = exchange(v, request(54, 0, BURST, size=100, offset=100))
    assert [a.msg.payload for a in b1] == [a.msg.payload for a in b2] and len(b1) > 1
    assert one(v, 56, 0, TERMINATE).opcode == ACK
    assert exchange(v, request(56, 0, TERMINATE))[0].opcode == ACK  # the same answer
    assert one(v, 58, 0, TERMINATE).error == ERR["InvalidSession"]  # a new one: closed


def test_ftp_requests_spend_the_read_budget():
    """FTP requests are reads (answered by the receiver at once) within the per-source
    budget of read answers (links.READ_ANSWERS_BURST): a burst read costs the 16 answers
    it may take, any other request one; the rest are dropped unanswered and counted."""
    v = SteppedVehicle()
    try:
        budget = links.READ_ANSWERS_BURST
        session, _ = open_ro(v, "/parameters.json")
        reads = [request(100 + 2 * i, session, READ, size=10, offset=i) for i in range(200)]
        answered = exchange(v, *reads)
        assert len(answered) == 200 and v.bridge.counters["read_limited"] == 0
        time.sleep(budget / links.READ_ANSWERS_PER_S_PER_SOURCE + 0.05)  # refilled
        bursts = [request(1000 + 40 * i, session, BURST, size=239) for i in range(60)]
        t0 = time.monotonic()
        answered = exchange(v, *bursts)
        refilled = (time.monotonic() - t0) * links.READ_ANSWERS_PER_S_PER_SOURCE  # meanwhile
        n_bursts = len({a.seq - a.offset // 239 for a in answered})
        assert budget // 16 <= n_bursts <= (budget + refilled) // 16, (n_bursts, refilled)
        assert v.bridge.counters["read_limited"] == 60 - n_bursts
    finally:
        v.close()


OPCODES = st.one_of(st.sampled_from([READ, BURST, LIST, OPEN, TERMINATE, RESET, NONE]),
                    st.sampled_from(list(range(16)) + [128, 129, 255]), st.integers(0, 255))
EDGES_8 = st.one_of(st.sampled_from([0, 1, 238, 239, 240, 255]), st.integers(0, 255))
EDGES_32 = st.one_of(st.sampled_from([0, 1, 187, 188, 239, 2**31, 2**32 - 1]),
                     st.integers(0, 2**32 - 1))


@st.composite
def hostile_payload(draw):
    """A payload with any header (seq, session, opcode, size, req_opcode, burst_complete,
    pad, offset: edge values and any) and any data, or any bytes at all."""
    head = struct.pack(HEADER, draw(st.integers(0, 65535)), draw(EDGES_8), draw(OPCODES),
                       draw(EDGES_8), draw(EDGES_8), draw(EDGES_8), draw(EDGES_8),
                       draw(EDGES_32))
    body = draw(st.one_of(st.sampled_from([b"/general.json", b"/parameters.json", b"/",
                                           b"/general.json\0junk", b"../" * 80]),
                          st.binary(max_size=239)))
    return head + body if draw(st.integers(0, 4)) else draw(st.binary(max_size=251))


def _edge(opcode, size, offset, data=b""):
    return struct.pack(HEADER, 7, 3, opcode, size, 0, 0, 0, offset) + data


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(hostile_payload(), st.sampled_from([0, 0, 1, 255]))
@example(_edge(READ, 0, 2**32 - 1), 0)
@example(_edge(BURST, 239, 2**32 - 1), 0)
@example(_edge(READ, 255, 0), 0)
@example(_edge(BURST, 0, 0), 0)
@example(_edge(BURST, 1, 187), 0)
@example(_edge(LIST, 0, 2**32 - 1), 0)
@example(_edge(OPEN, 0, 0), 0)
def test_a_hostile_payload_gets_a_nak_or_an_ack_never_an_exception(vehicle, payload, net):
    """After opening a session numbered as the payload's (so that reads reach a file),
    any payload is answered: an ACK or a NAK, in sequence, or a burst of them."""
    v = vehicle
    raw = payload.ljust(12, b"\0")
    seq, session, opcode = struct.unpack_from("<H", raw)[0], raw[2], raw[3]
    reset(v)
    open_ro(v, "/general.json", seq=seq ^ 0x5555, session=session)
    frame = bytes(C.MAVLink_file_transfer_protocol_message(
        net, 1, 1, list(payload.ljust(251, b"\0"))).pack(GCS))
    answers = exchange(v, frame)
    assert v.bridge.counters["failures"] == 0
    assert 1 <= len(answers) <= 17, answers  # one, or a burst of 16 and its EOF
    for i, a in enumerate(answers):
        assert a.opcode in (ACK, NAK) and a.req_opcode == opcode, a
        assert a.seq == (seq + 1 + i) % 65536 and a.size <= 239
        if a.opcode == NAK:
            assert a.size == 1 and a.data[0] in ERR.values(), a
    if raw[4] > 239:
        assert answers[0].error == ERR["InvalidDataSize"]


class _Master:
    """What pymavlink's MAVFTP client needs of a connection, over the in-process vehicle:
    each frame it writes is one communication point; the answers wait for recv_match."""

    source_system, source_component = 255, 190

    def __init__(self, v):
        self.v = v
        self.mav = mavlink.MAVLink(self, 255, 190)
        self.answers: list = []
        self.parser = mavlink.MAVLink(None)

    def write(self, buf):
        _pace(self.v)
        for m in self.v.step(bytes(buf)):
            if m.get_type() == "FILE_TRANSFER_PROTOCOL":
                self.answers.append(self.parser.decode(bytearray(m.pack(WIRE_OUT))))

    def recv_match(self, type=None, blocking=False, timeout=None):
        return self.answers.pop(0) if self.answers else None


def test_pymavlink_mavftp_client_reads_and_lists(vehicle):
    """pymavlink's own FTP client (pymavlink.mavftp.MAVFTP: bursts of 80 bytes, its own
    session and gap handling) gets both files and lists the directory."""
    from pymavlink import mavftp

    reset(vehicle)
    client = mavftp.MAVFTP(_Master(vehicle), 1, 1)
    got = {}
    for name in ("general.json", "parameters.json"):
        client.cmd_get([f"/{name}", "-"], callback=lambda fh, n=name: got.update({n: fh.read()}))
        assert client.process_ftp_reply("OpenFileRO", timeout=10).error_code == 0
    assert got["general.json"] == by_general(vehicle)
    assert got["parameters.json"] == burst_all(vehicle, "/parameters.json")[0]
    assert client.cmd_list(["/"]).error_code == 0
    assert {(e.name, e.size_b) for e in client.list_result} == {
        ("general.json", len(got["general.json"])),
        ("parameters.json", len(got["parameters.json"]))}
    assert json.loads(got["general.json"])["metadataTypes"][0]["fileCrc"] == \
        mavlink_crc32(got["parameters.json"])


# ---- the metadata ------------------------------------------------------------------------

#: mavlink's component_metadata/parameter.schema.json, re-expressed (its "version" has a
#: minimum of 2 there, yet QGroundControl takes version 1 only: CompInfoParam::setJson)
PARAMETER_SCHEMA = {
    "type": "object", "required": ["version", "parameters"], "additionalProperties": False,
    "properties": {
        "version": {"const": 1},
        "translation": {"type": "object"},
        "parameters": {"type": "array", "items": {
            "type": "object", "required": ["name", "type"], "additionalProperties": False,
            "properties": {
                "name": {"type": "string", "pattern": r"^[\.\-a-zA-Z0-9_\{\}]{1,16}$"},
                "type": {"enum": ["Uint8", "Int8", "Uint16", "Int16", "Uint32", "Int32",
                                  "Float"]},
                "shortDesc": {"type": "string"}, "longDesc": {"type": "string"},
                "units": {"type": "string"}, "default": {"type": "number"},
                "decimalPlaces": {"type": "integer", "minimum": 0},
                "min": {"type": "number"}, "max": {"type": "number"},
                "increment": {"type": "number"}, "rebootRequired": {"type": "boolean"},
                "group": {"type": "string"}, "category": {"type": "string"},
                "volatile": {"type": "boolean"},
                "values": {"type": "array", "items": {"type": "object", "properties": {
                    "value": {"type": "number"}, "description": {"type": "string"}}}},
                "bitmask": {"type": "array", "items": {"type": "object", "properties": {
                    "index": {"type": "integer"}, "description": {"type": "string"}}}},
            }}},
    }}
#: mavlink's component_metadata/general.schema.json, re-expressed; "fileCrc", optional
#: there, is required by QGroundControl (CompInfoGeneral::setJson skips a type without)
GENERAL_SCHEMA = {
    "type": "object", "required": ["version", "metadataTypes"], "additionalProperties": False,
    "properties": {
        "version": {"const": 1}, "vendorName": {"type": "string"},
        "modelName": {"type": "string"},
        "firmwareVersion": {"type": "string", "pattern": r"^\d+\.\d+\.\d+(\.\d+)?$"},
        "hardwareVersion": {"type": "string", "pattern": r"^\d+\.\d+\.\d+(\.\d+)?$"},
        "metadataTypes": {"type": "array", "items": {
            "type": "object", "required": ["type", "uri", "fileCrc"],
            "additionalProperties": False,
            "properties": {
                "type": {"type": "integer"}, "uri": {"type": "string"},
                "fileCrc": {"type": "integer", "minimum": 0, "maximum": 2**32 - 1},
                "uriFallback": {"type": "string"}, "fileCrcFallback": {"type": "integer"},
                "translationUri": {"type": "string"},
                "translationUriFallback": {"type": "string"}}}},
    }}


def param_list(v) -> dict:
    """name -> (MAV_PARAM_TYPE, value) from the vehicle's PARAM_REQUEST_LIST answer (INT32
    bytewise, as PX4 sends them)."""
    _pace(v, len(v.bridge.params.order) + 20)
    sent = [m for m in v.step(bytes(C.MAVLink_param_request_list_message(1, 1).pack(GCS)))
            if m.get_type() == "PARAM_VALUE"]
    out = {}
    for m in sent:
        value = m.param_value
        if m.param_type == C.MAV_PARAM_TYPE_INT32:
            value = struct.unpack("<i", struct.pack("<f", value))[0]
        out[m.param_id] = (m.param_type, value)
    assert out and len(out) == sent[0].param_count
    return out


@pytest.fixture(scope="module")
def served(vehicle):
    """general.json and the parameter file as a client reads them: the parameter file
    found through general.json's URI."""
    general_bytes = by_general(vehicle)
    general = json.loads(general_bytes)
    (entry,) = general["metadataTypes"]
    params_bytes = burst_all(vehicle, qgc_path(entry["uri"]))[0]
    return {"general_bytes": general_bytes, "general": general,
            "params_bytes": params_bytes, "params": json.loads(params_bytes)}


def test_general_json_lists_the_parameter_file_with_its_crc(served):
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(served["general"], GENERAL_SCHEMA)
    (entry,) = served["general"]["metadataTypes"]
    assert entry["type"] == 1  # COMP_METADATA_TYPE_PARAMETER
    assert entry["uri"].startswith("mftp://")
    assert entry["fileCrc"] == mavlink_crc32(served["params_bytes"])


def test_parameter_json_follows_the_schema_and_qgc(served):
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(served["params"], PARAMETER_SCHEMA)
    for p in served["params"]["parameters"]:
        assert p["shortDesc"], p
        if p["type"] == "Float":  # QGC shows no decimals without decimalPlaces
            assert p["decimalPlaces"] >= 1, p
        assert p["min"] <= p["default"] <= p["max"], p


def test_parameter_json_is_the_parameter_list(vehicle, served):
    """Names, types and defaults (the values at start) as PARAM_REQUEST_LIST gives them."""
    listed = param_list(vehicle)
    meta = {p["name"]: p for p in served["params"]["parameters"]}
    assert list(meta) == list(listed)
    types = {C.MAV_PARAM_TYPE_INT32: "Int32", C.MAV_PARAM_TYPE_REAL32: "Float"}
    for name, (ptype, value) in listed.items():
        assert meta[name]["type"] == types[ptype], name
        assert meta[name]["default"] == pytest.approx(value, rel=1e-6), name
        if ptype == C.MAV_PARAM_TYPE_INT32:
            assert isinstance(meta[name]["default"], int)


def test_parameter_ranges_and_values_are_what_the_vehicle_accepts(vehicle, served):
    params = vehicle.bridge.params
    for p in served["params"]["parameters"]:
        name, lo, hi = p["name"], p["min"], p["max"]
        if name.startswith("QC_M_"):  # the M levels are also bound by (42), (47), (54)
            continue
        assert params.validate(name, lo) is None and params.validate(name, hi) is None, p
        step = 1 if p["type"] == "Int32" else max(abs(hi), 1.0) * 1e-3
        assert params.validate(name, lo - step) is not None, p
        assert params.validate(name, hi + step) is not None, p
        if p["type"] == "Int32" and hi - lo <= 10:
            accepted = [x for x in range(int(lo), int(hi) + 1)
                        if params.validate(name, x) is None]
            if "values" in p:
                assert [e["value"] for e in p["values"]] == accepted, p
                assert all(e["description"] and not e["description"].isdigit()
                           for e in p["values"]), \
                    f"{name}: name its values in its description (': 0 none, 1 hold')"
            else:
                assert accepted == list(range(int(lo), int(hi) + 1)), p


#: Units as PX4's parameter reference gives them for its parameters, and for the
#: simulation's own: the gains of (25), (26) (r1 and tau~psi are accelerations: a_1
#: multiplies a rate, a_2 an error), speeds, distances, the stick's tau~
UNITS = {"MIS_TAKEOFF_ALT": "m", "MPC_XY_VEL_MAX": "m/s", "COM_RC_LOSS_T": "s",
         "COM_DL_LOSS_T": "s", "GF_MAX_HOR_DIST": "m", "GF_MAX_VER_DIST": "m",
         "RTL_RETURN_ALT": "m", "RTL_LAND_DELAY": "s", "BAT1_V_CHARGED": "V",
         "BAT1_V_EMPTY": "V", "BAT_LOW_THR": "norm", "BAT_CRIT_THR": "norm",
         "BAT_EMERGEN_THR": "norm", "QC_A_Z1": "1/s", "QC_A_Z2": "1/s^2", "QC_A_PSI1": "1/s",
         "QC_A_PSI2": "1/s^2", "QC_MIS_SPEED": "m/s", "QC_ACC_RAD": "m",
         "QC_MAN_TAU_MAX": "rad/s^2"}
UNITLESS = ["NAV_RCL_ACT", "GF_ACTION", "SYS_AUTOSTART", "QC_MAN_THR", "CAL_GYRO0_ID",
            "BAT1_N_CELLS", "COM_FLTMODE1"]


def test_units_and_descriptions(vehicle, served):
    meta = {p["name"]: p for p in served["params"]["parameters"]}
    assert {n: meta[n].get("units") for n in UNITS} == UNITS
    assert [meta[n].get("units") for n in UNITLESS] == [None] * len(UNITLESS)
    assert {e["value"]: e["description"] for e in meta["NAV_RCL_ACT"]["values"]} == \
        {0: "none", 1: "hold", 2: "return", 3: "land"}
    specs = vehicle.bridge.params.specs
    assert {n for n, s in specs.items() if s.type == INT32 and s.choices} == \
        {n for n, p in meta.items() if "values" in p}


# ---- COMPONENT_METADATA, COMPONENT_INFORMATION, the capability ---------------------------

def crc_extra(name: str, fields) -> int:
    """A message's CRC extra as MAVLink's generator computes it: the name, then each
    field's type and name in wire order (arrays: their length)."""
    crc = mavutil.x25crc((name + " ").encode())
    for ctype, fname, length in fields:
        crc.accumulate((ctype + " " + fname + " ").encode())
        if length:
            crc.accumulate(bytes([length]))
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def test_crc_extras_from_the_definitions():
    assert crc_extra("COMPONENT_METADATA", [("uint32_t", "time_boot_ms", 0),
                                            ("uint32_t", "file_crc", 0),
                                            ("char", "uri", 100)]) == 182
    assert crc_extra("COMPONENT_INFORMATION", [
        ("uint32_t", "time_boot_ms", 0), ("uint32_t", "general_metadata_file_crc", 0),
        ("uint32_t", "peripherals_metadata_file_crc", 0),
        ("char", "general_metadata_uri", 100), ("char", "peripherals_metadata_uri", 100)]) == 0
    # the same computation gives pymavlink's for a message it has
    cls = C.MAVLink_file_transfer_protocol_message
    assert crc_extra("FILE_TRANSFER_PROTOCOL", [("uint8_t", "target_network", 0),
                                                ("uint8_t", "target_system", 0),
                                                ("uint8_t", "target_component", 0),
                                                ("uint8_t", "payload", 251)]) == cls.crc_extra


def requested(v, msg_id) -> tuple[list, bytes]:
    sent = v.step(bytes(C.MAVLink_command_long_message(
        1, 1, C.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0).pack(GCS)))
    acks = [m.result for m in sent if m.get_type() == "COMMAND_ACK"]
    (frame,) = [bytes(m.pack(WIRE_OUT)) for m in sent if m.get_msgId() == msg_id]
    assert frame[0] == 0xFD and int.from_bytes(frame[7:10], "little") == msg_id
    n = frame[1]
    crc = mavutil.x25crc(frame[1:10 + n])
    crc.accumulate(bytes([{397: 182, 395: 0}[msg_id]]))  # the C headers' CRC extras
    assert int.from_bytes(frame[10 + n:12 + n], "little") == crc.crc
    return acks, frame[10:10 + n] + bytes({397: 108, 395: 212}[msg_id] - n)


def test_component_metadata_points_to_general_json(vehicle, served):
    acks, payload = requested(vehicle, 397)
    assert acks == [C.MAV_RESULT_ACCEPTED]
    _, file_crc, uri = struct.unpack("<II100s", payload)
    uri = uri.split(b"\0")[0].decode()
    assert uri == "mftp://[;comp=1]general.json"  # as QGC parses it: /general.json
    assert qgc_path(uri) == "/general.json"
    assert file_crc == mavlink_crc32(served["general_bytes"])
    # what the URI names is the file served
    assert burst_all(vehicle, qgc_path(uri))[0] == served["general_bytes"]


def test_component_information_for_older_ground_stations(vehicle, served):
    acks, payload = requested(vehicle, 395)
    assert acks == [C.MAV_RESULT_ACCEPTED]
    _, general_crc, peripherals_crc, uri, peripherals = struct.unpack("<III100s100s", payload)
    assert uri.split(b"\0")[0] == b"mftp://[;comp=1]general.json"
    assert general_crc == mavlink_crc32(served["general_bytes"])
    assert peripherals.strip(b"\0") == b"" and peripherals_crc == 0


def test_autopilot_version_has_the_ftp_capability(vehicle):
    sent = vehicle.step(bytes(C.MAVLink_command_long_message(
        1, 1, C.MAV_CMD_REQUEST_MESSAGE, 0, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0,
        0).pack(GCS)))
    (av,) = [m for m in sent if m.get_type() == "AUTOPILOT_VERSION"]
    assert av.capabilities & C.MAV_PROTOCOL_CAPABILITY_FTP
