"""The served vehicle against a hostile or careless network: junk, absurd values, floods,
a ground station that goes away and comes back.

Everything runs on 127.0.0.1, each vehicle with a bounded lifetime (``served``), every
loop bounded in count and wall time. The vehicle sends from an ephemeral UDP port (it is
``udpout`` to the ground station's port): the ground station learns that address from the
vehicle's first heartbeat (``GCS.conn.clients``) and other peers send there too.

The ground station (tests/vehicle.py's GCS) and the fuzzer share the vehicle's process,
and so its GIL. During a flood the ground station is a second process, which also sends
the flood, as a real one would: the vehicle's GIL is then its own. Deadlines are checked
with ``RunResult.deadline_misses`` (the master counts a point whose step ended after the
next point was due) and with the wall time of each communication point, taken by an
observer placed first among the master's observers (its lateness is measured from the
earliest point, so the smallest wake-up latency, about 0.1 ms, is not in it).
"""

from __future__ import annotations

import json
import math
import os
import random
import select
import socket
import struct
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from quadcosim.cosim.master import Observer  # noqa: E402

from vehicle import GCS, served  # noqa: E402

mavlink = mavutil.mavlink
T = 1 / 14
#: deadline misses tolerated in a run (RunResult.deadline_misses): none (the master's
#: schedule starts at point 0, after the units' setup). The points are also checked with a
#: PointClock: none may be late by T / 2 or more.
ALLOWED_MISSES = 0
FUZZ_FRAMES = 3000
FUZZ_SEED = 20240611
FLOOD_RATE = 10_000  # messages per second
FLOOD_SECONDS = 5.0


# ---- frames ---------------------------------------------------------------------------

def _packer(system=255, component=190):
    return mavlink.MAVLink(None, srcSystem=system, srcComponent=component)


def frame(msg, mav=None) -> bytes:
    """A message as a MAVLink 2 frame (bytes on the wire)."""
    return bytes(msg.pack(mav or _packer()))


def command_long(command, *params, target=1):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target, 1, command, 0, *p)


def param_set(name: str, value: float, ptype=mavlink.MAV_PARAM_TYPE_REAL32, target=1):
    return mavlink.MAVLink_param_set_message(target, 1, name.encode(), value, ptype)


def setpoint_local(x, y, z, target=1):
    # type_mask: position only (velocity, acceleration, yaw and yaw rate ignored)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, target, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, x, y, z,
        0, 0, 0, 0, 0, 0, 0, 0)


def unknown_id_frame(rng: random.Random, seq: int) -> bytes:
    """A well-formed MAVLink 2 frame whose message id is not in the common dialect."""
    while True:
        msgid = rng.randrange(1 << 24)
        if msgid not in mavlink.mavlink_map:
            break
    payload = rng.randbytes(rng.randrange(1, 64))
    header = struct.pack("<BBBBBBBHB", mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0,
                         seq & 0xFF, 255, 190, msgid & 0xFFFF, msgid >> 16)
    crc = mavlink.x25crc(header[1:] + payload + bytes([rng.randrange(256)])).crc
    return header + payload + struct.pack("<H", crc)


def flip_bits(rng: random.Random, data: bytes, lo: int, hi: int, n: int) -> bytearray:
    out = bytearray(data)
    for _ in range(n):
        i = rng.randrange(lo, hi)
        out[i] ^= 1 << rng.randrange(8)
    return out


def recrc(buf: bytearray) -> bytes:
    """Recompute the CRC of a (mutated) MAVLink 2 frame of a known message id."""
    msgid = buf[7] | buf[8] << 8 | buf[9] << 16
    extra = mavlink.mavlink_map[msgid].crc_extra
    crc = mavlink.x25crc(bytes(buf[1:-2]) + bytes([extra])).crc
    return bytes(buf[:-2]) + struct.pack("<H", crc)


def fuzz_frames(rng: random.Random, n: int):
    """n (kind, bytes): junk of every kind the receiver must count and drop, and valid
    frames with random field values."""
    mav = _packer(200, 1)
    bases = [lambda: command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 148),
             lambda: command_long(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7),
             lambda: param_set("MIS_TAKEOFF_ALT", 1.0),
             lambda: param_set("QC_MIS_SPEED", 0.5)]
    others = [lambda: command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target=7),
              lambda: param_set("MIS_TAKEOFF_ALT", 3.0, target=7),
              lambda: setpoint_local(1.0, 1.0, -1.0, target=7),
              lambda: mavlink.MAVLink_param_request_list_message(7, 1)]
    kinds = ["random", "truncated", "bad_crc", "unknown_id", "other_system", "bitflip",
             "mutated_valid"]
    for i in range(n):
        kind = kinds[i % len(kinds)] if i < len(kinds) else rng.choice(kinds)
        good = frame(rng.choice(bases)(), mav)
        if kind == "random":
            data = rng.randbytes(rng.randrange(1, 280))
        elif kind == "truncated":
            data = good[:rng.randrange(1, len(good) - 1)]
        elif kind == "bad_crc":
            data = good[:-2] + bytes(b ^ rng.randrange(1, 256) for b in good[-2:])
        elif kind == "unknown_id":
            data = unknown_id_frame(rng, i)
        elif kind == "other_system":
            data = frame(rng.choice(others)(), mav)
        elif kind == "bitflip":  # anywhere, the CRC left as it was
            data = bytes(flip_bits(rng, good, 0, len(good), rng.randrange(1, 4)))
        else:  # random flips in the payload, the CRC recomputed: a valid frame
            data = recrc(flip_bits(rng, good, 10, len(good) - 2, rng.randrange(1, 4)))
        yield kind, data


# ---- ground station helpers -----------------------------------------------------------

def vehicle_address(gcs: GCS):
    """Where the vehicle sends from (it is also where it listens)."""
    assert gcs.conn.clients, "the ground station has not heard the vehicle"
    return next(iter(gcs.conn.clients))


def drain(gcs: GCS, limit=100_000) -> int:
    """Read and drop what is waiting (stale replies to fuzzed requests), and what the
    ground station kept for later waits."""
    gcs.pending.clear()
    for n in range(limit):
        if gcs.conn.recv_match(blocking=False) is None:
            return n
    return limit


def gather(gcs: GCS, types, done, timeout):
    """Messages of the given types until done(messages) or timeout."""
    out, end = [], time.monotonic() + timeout
    while time.monotonic() < end and not done(out):
        m = gcs.conn.recv_match(type=types, blocking=True,
                                timeout=max(0.01, end - time.monotonic()))
        if m is not None:
            out.append(m)
    return out


def acks(msgs, cmd):
    return [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]


def answers_param_read(gcs: GCS, name="SYS_AUTOSTART", timeout=1.5):
    gcs.mav.param_request_read_send(1, 1, name.encode(), -1)
    return gcs.wait("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name)


def answers_request_message(gcs: GCS, timeout=1.5) -> bool:
    """MAV_CMD_REQUEST_MESSAGE for AUTOPILOT_VERSION: an accepting ACK and the message."""
    cmd = mavlink.MAV_CMD_REQUEST_MESSAGE
    gcs.mav.command_long_send(1, 1, cmd, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                              0, 0, 0, 0, 0, 0)
    got = gather(gcs, ["COMMAND_ACK", "AUTOPILOT_VERSION"],
                 lambda ms: acks(ms, cmd) and any(m.get_type() == "AUTOPILOT_VERSION"
                                                  for m in ms), timeout)
    ok = [m for m in acks(got, cmd) if m.result == mavlink.MAV_RESULT_ACCEPTED]
    return bool(ok) and any(m.get_type() == "AUTOPILOT_VERSION" for m in got)


class PointClock(Observer):
    """perf_counter() at each communication point, taken before the other observers."""

    def __init__(self):
        self.points: list[tuple[int, float]] = []

    def on_step(self, master, k, t):
        self.points.append((k, time.perf_counter()))


def attach_clock(master) -> PointClock:
    """Put a PointClock first among the running master's observers. The list is replaced,
    not changed in place, so the loop over the old one is not disturbed."""
    clock = PointClock()
    master.observers = [clock, *master.observers]
    return clock


def lateness(points, t_from=-math.inf, t_to=math.inf):
    """|wall time of point k - (start + k T)| of the points due within [t_from, t_to]
    (a point the master has not reached yet is missing from the list). The master sleeps
    until start + k T, never less, so start is estimated as the smallest (wall time -
    k T) of the points. Points 0 and 1 are left out: point 0 comes after the setup, and
    point 1 too when the setup took more than T (see ALLOWED_MISSES)."""
    points = [(k, w) for k, w in points if k >= 2]
    start = min(w - k * T for k, w in points)
    return sorted(abs(w - (start + k * T)) for k, w in points
                  if t_from <= start + k * T <= t_to)


def quantile(xs, q):
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))]


def run_ok(v):
    result = v.result[0]
    assert result.failure is None, result.reason
    assert result.status == "interrupted" and result.reason == "test finished", result
    return result


# ---- fuzz -----------------------------------------------------------------------------

@pytest.mark.alone  # its points' lateness is checked
def test_fuzz_junk_is_counted_and_the_vehicle_keeps_serving(tmp_path):
    with served(tmp_path, max_seconds=40) as v:
        b = v.bridge
        clock = attach_clock(v.master)
        gcs = GCS(v.port)
        addr = vehicle_address(gcs)

        # -- valid messages with absurd values, from the ground station, in order
        takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
        for i in range(7):
            for value in (math.nan, math.inf, -math.inf):
                p = [0.0] * 7
                p[i] = value
                gcs.mav.command_long_send(1, 1, takeoff, 0, *p)
        got = gather(gcs, "COMMAND_ACK", lambda ms: len(acks(ms, takeoff)) >= 21, 5)
        assert len(acks(got, takeoff)) == 21, "every absurd takeoff is acknowledged"
        # p7 NaN is "the default altitude" in MAVLink: accepted; +-inf: denied
        assert {m.result for m in acks(got, takeoff)} <= {mavlink.MAV_RESULT_ACCEPTED,
                                                          mavlink.MAV_RESULT_DENIED}

        assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6).result == \
            mavlink.MAV_RESULT_ACCEPTED  # offboard, so that setpoints are looked at
        ref = b.vehicle.trajectory
        before = len(b.statustexts)
        for sp in [(math.nan, 0, -1), (0, math.inf, -1), (0, 0, math.nan), (0, 0, -math.inf)]:
            gcs.mav.send(setpoint_local(*sp))
            time.sleep(2 * T)  # a stream: only the latest setpoint of a point is looked at
        values = dict(b.params.values)
        gcs.mav.send(param_set("MIS_TAKEOFF_ALT", math.nan))
        gcs.mav.send(param_set("QC_A_Z1", math.inf))
        gcs.mav.send(param_set("QC_MAN_THR", math.nan, mavlink.MAV_PARAM_TYPE_INT32))
        gcs.mav.send(param_set("QC_MIS_SPEED", -math.inf, mavlink.MAV_PARAM_TYPE_UINT8))
        echoes = gather(gcs, "PARAM_VALUE", lambda ms: len(ms) >= 4, 3)
        assert len(echoes) == 4, "a rejected PARAM_SET is answered with the kept value"
        assert all(math.isfinite(m.param_value) for m in echoes)
        assert b.params.values == values
        assert b.vehicle.trajectory is ref, "a non-finite setpoint must not be flown"
        texts = b.statustexts[before:]
        assert sum(s.startswith("setpoint rejected") and "not finite" in s
                   for s in texts) == 4, texts
        assert sum(s.startswith("param rejected") for s in texts) == 4, texts
        assert gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3).result == \
            mavlink.MAV_RESULT_ACCEPTED  # back to hold

        # -- junk from another peer, paced (about 3000 frames/s)
        c0 = dict(b.counters)
        rng = random.Random(FUZZ_SEED)
        sent: dict[str, int] = {}
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i, (kind, data) in enumerate(fuzz_frames(rng, FUZZ_FRAMES)):
                s.sendto(data, addr)
                sent[kind] = sent.get(kind, 0) + 1
                if i % 30 == 29:
                    time.sleep(0.01)
        time.sleep(0.5)  # let the receiver and the master catch up

        # -- the vehicle still answers (a GCS retries: see test_truncated_datagram_...)
        drain(gcs)
        assert any(answers_param_read(gcs) for _ in range(3)), "no PARAM_VALUE after fuzz"
        drain(gcs)
        assert any(answers_request_message(gcs) for _ in range(3)), \
            "no ACK or AUTOPILOT_VERSION after fuzz"

        # -- a takeoff to +inf is denied with a STATUSTEXT and changes nothing
        drain(gcs)
        state = (b.mode, b.armed, b.takeoff_alt, b.landed, b.vehicle.trajectory)
        hb0 = gcs.wait("HEARTBEAT", 2)
        gcs.mav.command_long_send(1, 1, takeoff, 0, 0, 0, 0, 0, 0, 0, math.inf)
        got = gather(gcs, ["COMMAND_ACK", "STATUSTEXT"], lambda ms: acks(ms, takeoff), 3)
        assert [m.result for m in acks(got, takeoff)] == [mavlink.MAV_RESULT_DENIED]
        assert any(m.get_type() == "STATUSTEXT" and "not finite" in m.text for m in got), got
        assert (b.mode, b.armed, b.takeoff_alt, b.landed, b.vehicle.trajectory) == state
        hb1 = gcs.wait("HEARTBEAT", 2)
        assert (hb1.base_mode, hb1.custom_mode) == (hb0.base_mode, hb0.custom_mode)
        counters = {k: b.counters[k] - c0.get(k, 0) for k in b.counters}
        gcs.close()
    result = run_ok(v)
    late = lateness(clock.points)
    print(f"fuzz: sent {sent}; counters {counters}; {result.deadline_misses} deadline misses;"
          f" lateness max {late[-1] * 1e3:.2f} ms")
    assert result.deadline_misses <= ALLOWED_MISSES, result
    assert late[-1] < 0.5 * T, f"a point {late[-1] * 1e3:.1f} ms late"
    # the junk was counted, by kind
    assert counters.get("bad_data", 0) >= sent["bad_crc"] // 2, (counters, sent)
    assert counters.get("unknown_id", 0) > 0, counters
    assert counters.get("other_system", 0) > 0, counters
    assert counters.get("bad_data", 0) + counters.get("unknown_id", 0) + \
        counters.get("other_system", 0) > FUZZ_FRAMES // 2, counters
    assert counters.get("dropped", 0) == 0, counters
    assert counters.get("parse_errors", 0) == 0, counters


def test_truncated_datagram_from_one_peer_does_not_swallow_the_next(tmp_path):
    with served(tmp_path, max_seconds=15) as v:
        gcs = GCS(v.port)
        truncated = frame(command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 148))[:10]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(truncated, vehicle_address(gcs))
        time.sleep(0.2)
        answer = answers_param_read(gcs, timeout=1.0)
        gcs.close()
    assert answer is not None, "the datagram after a truncated one was lost"


# Commands whose integer parameters were converted with int() without a finiteness check:
# an infinite one raised OverflowError out of the master thread (the run stopped, the
# vehicle was gone), a NaN one raised ValueError, caught, but no COMMAND_ACK was sent.
# Whatever the result (+inf is not the force-arm number 21196, so arming on the ground is
# accepted), a command must be answered and the vehicle keep running.
@pytest.mark.parametrize("command, params", [
    (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, math.inf)),
    (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, math.nan)),
    (mavlink.MAV_CMD_DO_SET_MODE, (1.0, -math.inf)),
    (mavlink.MAV_CMD_DO_SET_MODE, (math.nan, 4.0, 3.0)),
], ids=["arm-p2-inf", "disarm-p2-nan", "set_mode-p2-minus-inf", "set_mode-p1-nan"])
def test_non_finite_integer_params_are_answered(tmp_path, command, params):
    with served(tmp_path, max_seconds=15) as v:
        gcs = GCS(v.port)
        ack = gcs.command(command, *params, timeout=1.5)
        alive = answers_param_read(gcs) is not None
        gcs.close()
    run_ok(v)  # raises the OverflowError of a run that stopped
    assert ack is not None, "no COMMAND_ACK"
    assert alive


# ---- flood ----------------------------------------------------------------------------

#: A second process: the ground station (bound to its port, where the vehicle sends)
#: while another socket of it floods the vehicle, paced in batches of at most 10 ms so
#: that the rate is right. Every ~0.3 s it sends MAV_CMD_DO_CHANGE_SPEED (speed -1: no
#: change) and times the COMMAND_ACK; what else arrives is counted by raw bytes (the
#: vehicle's HEARTBEATs among them), not parsed, so that 10,000 PARAM_VALUEs a second
#: (the answers to a PARAM_REQUEST_READ flood) cost it little.
FLOODER = r"""
import json, os, socket, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink
gcs_port, rate, seconds, kind = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), \
    sys.argv[4]
mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
gcs_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
def make():
    if kind == "HEARTBEAT":
        return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    return mavlink.MAVLink_param_request_read_message(1, 1, b"SYS_AUTOSTART", -1)
frames = [bytes(make().pack(mav)) for _ in range(256)]
command = mavlink.MAV_CMD_DO_CHANGE_SPEED  # speed -1: no change, no other message
def cmd_frame():
    return bytes(mavlink.MAVLink_command_long_message(1, 1, command, 0, 0, -1, 0, 0, 0, 0,
                                                      0).pack(gcs_mav))
gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
gcs.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
gcs.bind(("127.0.0.1", gcs_port))
gcs.settimeout(5.0)
_, vehicle = gcs.recvfrom(512)  # the vehicle's first datagram: its address
gcs.setblocking(False)
flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("start", flush=True)
t0 = time.perf_counter()
sent = received = heartbeats = 0
latencies, pending, next_cmd = [], None, 0.2
while True:
    now = time.perf_counter() - t0
    if now >= seconds:
        break
    due = min(int(rate * now), sent + int(rate * 0.01))
    while sent < due:
        try:
            flood.sendto(frames[sent & 255], vehicle)
        except OSError:
            pass
        sent += 1
    for _ in range(5000):
        try:
            d = gcs.recv(512)
        except (BlockingIOError, InterruptedError):
            break
        received += 1
        if d[0] == 0xFD and d[5] == 1 and d[7:10] == b"\x00\x00\x00":
            heartbeats += 1
        if pending is not None and d[0] == 0xFD and d[7:10] == b"\x4d\x00\x00":
            m = gcs_mav.decode(bytearray(d))
            if m.command == command and m.result == mavlink.MAV_RESULT_ACCEPTED:
                latencies.append(time.perf_counter() - t0 - pending)
                pending, next_cmd = None, now + 0.3
    if pending is None and now >= next_cmd:
        gcs.sendto(cmd_frame(), vehicle)
        pending = time.perf_counter() - t0
    elif pending is not None and now - pending > 2.0:
        latencies.append(None)
        pending, next_cmd = None, now + 0.3
    time.sleep(0.001)
print(json.dumps({"sent": sent, "elapsed": time.perf_counter() - t0,
                  "latencies": latencies, "received": received,
                  "heartbeats": heartbeats}), flush=True)
"""


def flood(gcs_port: int, kind: str, rate=FLOOD_RATE, seconds=FLOOD_SECONDS):
    """Run the flooding ground station; returns (its report, wall start, wall stop)."""
    proc = subprocess.Popen([sys.executable, "-c", FLOODER, str(gcs_port), str(rate),
                             str(seconds), kind], stdout=subprocess.PIPE, text=True)
    try:
        assert select.select([proc.stdout], [], [], 20)[0], "the flooder did not start"
        assert proc.stdout.readline().strip() == "start"
        t_start = time.perf_counter()
        out, _ = proc.communicate(timeout=seconds + 15)
        t_stop = time.perf_counter()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, out
    return json.loads(out), t_start, t_stop


@pytest.mark.alone
@pytest.mark.parametrize("kind", ["HEARTBEAT", "PARAM_REQUEST_READ"])
def test_flood_keeps_the_deadlines(tmp_path, kind):
    """10,000 msg/s for FLOOD_SECONDS: the run does not fail, the vehicle's 1 Hz
    heartbeat goes on, no deadline is missed, no point is late by T / 2 or more, every
    command sent during the flood is answered, nothing is dropped from the bridge's inbox,
    and a command after the flood is answered.

    What makes it hold (mavlink_bridge): reads (heartbeats, parameter reads) are answered
    by the receiver thread and never queue ahead of commands; the master thread handles
    the inbox within a budget per point; ``serve`` freezes the start-up objects out of the
    garbage collector's full passes (they stopped every thread for about 100 ms) and hands
    the interpreter over every millisecond.
    """
    with served(tmp_path, max_seconds=40) as v:
        b = v.bridge
        clock = attach_clock(v.master)
        GCS(v.port).close()  # the vehicle is up; the flooder is the ground station now
        c0 = dict(b.counters)
        report, t_start, t_stop = flood(v.port, kind)
        counters = {k: b.counters[k] - c0.get(k, 0) for k in b.counters}
        gcs = GCS(v.port)
        after = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
        gcs.close()
    result = run_ok(v)
    late = lateness(clock.points, t_start + 0.1, t_stop) or [math.inf]
    lat = report["latencies"]
    figures = (f"{kind} flood: {report['sent']} sent in {report['elapsed']:.2f} s, "
               f"{len(late)} points, lateness p50 {quantile(late, 0.5) * 1e3:.2f} ms, "
               f"p99 {quantile(late, 0.99) * 1e3:.2f} ms, max {late[-1] * 1e3:.2f} ms; "
               f"{result.deadline_misses} deadline misses; "
               f"ACK latencies [ms] {[None if x is None else round(x * 1e3) for x in lat]}; "
               f"vehicle heartbeats {report['heartbeats']}; counters {counters}")
    print(figures)
    assert report["sent"] >= 0.95 * FLOOD_RATE * FLOOD_SECONDS, figures
    assert report["heartbeats"] >= FLOOD_SECONDS - 1, figures
    assert after is not None and after.result == mavlink.MAV_RESULT_ACCEPTED, figures
    problems = []
    if result.deadline_misses > ALLOWED_MISSES:
        problems.append(f"{result.deadline_misses} deadline misses")
    if len(late) < 0.9 * FLOOD_SECONDS / T or late[-1] >= 0.5 * T:
        problems.append(f"{len(late)} points, one {late[-1] * 1e3:.0f} ms late")
    if len(lat) < 5 or None in lat:
        problems.append(f"{len(lat)} commands, {lat.count(None)} unanswered")
    if counters.get("dropped", 0):
        problems.append(f"{counters['dropped']} dropped from the inbox")
    assert not problems, figures


# ---- reconnection ---------------------------------------------------------------------

def test_a_ground_station_that_vanishes_and_comes_back_is_served(tmp_path):
    with served(tmp_path, max_seconds=30) as v:
        gcs = GCS(v.port)
        assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == \
            mavlink.MAV_RESULT_ACCEPTED
        gcs.close()  # the vehicle keeps sending to a closed port (ECONNREFUSED)
        time.sleep(2.0)
        assert v.thread.is_alive()
        gcs = GCS(v.port)  # asserts a heartbeat within 10 s
        hbs = gcs.collect("HEARTBEAT", 2.2)
        ack = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
        param = answers_param_read(gcs)
        gcs.close()
    run_ok(v)
    assert len(hbs) >= 2, "the heartbeat is 1 Hz"
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert param is not None


def test_several_frames_in_one_datagram_and_mavlink_1_frames_are_read(tmp_path):
    """Some senders pack several frames into one datagram; MAVLink 1 frames are valid
    input too (the vehicle answers in MAVLink 2)."""
    from pymavlink.dialects.v10 import common as mavlink1

    with served(tmp_path, max_seconds=20) as v:
        gcs = GCS(v.port)
        addr = vehicle_address(gcs)
        two = frame(mavlink.MAVLink_param_request_read_message(1, 1, b"QC_ACC_RAD", -1)) + \
            frame(command_long(mavlink.MAV_CMD_GET_HOME_POSITION))
        v1 = bytes(mavlink1.MAVLink_param_request_read_message(1, 1, b"COM_RC_LOSS_T", -1)
                   .pack(mavlink1.MAVLink(None, 255, 190)))
        assert v1[0] == mavlink.PROTOCOL_MARKER_V1
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(two, addr)
            s.sendto(b"\x00junk" + v1, addr)
        got = gather(gcs, ["PARAM_VALUE", "COMMAND_ACK"],
                     lambda ms: len(ms) >= 3, 3)
        gcs.close()
    names = sorted(m.param_id for m in got if m.get_type() == "PARAM_VALUE")
    assert names == ["COM_RC_LOSS_T", "QC_ACC_RAD"], got
    assert acks(got, mavlink.MAV_CMD_GET_HOME_POSITION), got
