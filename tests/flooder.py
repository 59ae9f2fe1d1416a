"""A hostile peer and a ground station in one process (run as a script by the flood
tests and bench/bench_fuzz_serve.py), so that the vehicle's process keeps its own GIL.

    python tests/flooder.py GCS_PORT KIND COUNT RATE [SEED]

The ground station binds GCS_PORT (where the vehicle sends: udpout) and learns the
vehicle's address from its first datagram. Then COUNT datagrams of KIND go to the vehicle
from another socket at RATE a second (paced in batches of at most 1 ms worth; 0: as fast
as possible), and, with KIND "mixed", the ground station sends a command 0.2 s after the
last one was answered during the flood, and three at once right after it, each timed
from its first sending to its COMMAND_ACK (1.5 s at most). As MAVLink's command protocol
has it, an unanswered command is sent again (every 0.25 s, ``confirmation`` counting
up): a datagram the kernel dropped under the flood is not the vehicle's refusal. The
commands cycle through harmless ones, so that a late ACK is not taken for the next.
What arrives is counted from raw bytes; only COMMAND_ACKs are decoded. The report is one
JSON line.

Kinds: NAMED_VALUE_FLOAT (a new name each), PARAM_VALUE (a new id each), mixed (heartbeats,
unused messages, commands and setpoints for the vehicle and for other systems, parameter
reads and writes, junk), fuzz (mixed frames with random bytes flipped, random field
values, truncations and junk, from the seed).
"""

from __future__ import annotations

import json
import os
import random
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

ACK_ID = b"\x4d\x00\x00"


def unique(kind: str, mav, i: int) -> bytes:
    if kind == "NAMED_VALUE_FLOAT":
        msg = mavlink.MAVLink_named_value_float_message(i & 0xFFFFFFFF, f"N{i:09d}".encode(),
                                                        float(i))
    else:
        msg = mavlink.MAVLink_param_value_message(f"P{i:015d}".encode(), float(i),
                                                  mavlink.MAV_PARAM_TYPE_REAL32, 65535, i & 0xFFFF)
    return bytes(msg.pack(mav))


def mixed_frames(rng: random.Random) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    m = mavlink
    msgs = [
        m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        m.MAVLink_named_value_float_message(0, b"FLOOD", 1.0),
        m.MAVLink_param_value_message(b"FLOOD", 1.0, 9, 1, 0),
        m.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_command_long_message(7, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                       0, 0, 0),
        m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111111000, 0, 0, -1,
                                                        0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0),
        m.MAVLink_param_request_read_message(1, 1, b"SYS_AUTOSTART", -1),
        m.MAVLink_param_set_message(1, 1, b"FLOOD", 1.0, 9),
        m.MAVLink_mission_count_message(1, 1, 600, 0),
    ]
    out = []
    for i in range(256):
        mav.srcSystem = 200 + i % 50  # forged ids: they cost nothing
        out.append(bytes(msgs[i % len(msgs)].pack(mav)))
    out += [rng.randbytes(rng.randrange(1, 100)) for _ in range(26)]
    rng.shuffle(out)
    return out


def fuzzed(rng: random.Random, frames: list[bytes]) -> bytes:
    f = bytearray(rng.choice(frames))
    r = rng.random()
    if r < 0.4 and len(f) > 12:  # flipped payload bytes, the CRC recomputed: valid frames
        for _ in range(rng.randrange(1, 4)):
            f[rng.randrange(10, len(f) - 2)] = rng.randrange(256)
        msgid = f[7] | f[8] << 8 | f[9] << 16
        if msgid in mavlink.mavlink_map:
            crc = mavlink.x25crc(bytes(f[1:-2]) + bytes([mavlink.mavlink_map[msgid].crc_extra]))
            f[-2:] = crc.crc.to_bytes(2, "little")
    elif r < 0.6 and len(f) > 1:
        f = f[:rng.randrange(1, len(f))]
    elif r < 0.8:
        f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
    else:
        f = bytearray(rng.randbytes(rng.randrange(1, 280)))
    return bytes(f)


def main() -> None:
    gcs_port, kind, count, rate = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), \
        float(sys.argv[4])
    rng = random.Random(int(sys.argv[5]) if len(sys.argv) > 5 else 1)
    gcs_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    gcs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    gcs.bind(("127.0.0.1", gcs_port))
    gcs.settimeout(10.0)
    _, vehicle = gcs.recvfrom(512)
    gcs.setblocking(False)
    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    frames = mixed_frames(rng)
    print("start", flush=True)

    received, acks = 0, {}

    def poll():
        nonlocal received
        for _ in range(10000):
            try:
                d = gcs.recv(512)
            except (BlockingIOError, InterruptedError):
                return
            received += 1
            if len(d) >= 12 and d[0] == 0xFD and d[7:10] == ACK_ID:
                try:
                    m = gcs_mav.decode(bytearray(d))
                except Exception:
                    continue
                if m.target_system == 255:
                    acks.setdefault(m.command, []).append((time.perf_counter(), m.result))

    timed = []  # [command, first sent at, "during" | "after", params, sendings, last sent]

    def send(c):
        c[4] += 1
        c[5] = time.perf_counter()
        gcs.sendto(bytes(mavlink.MAVLink_command_long_message(1, 1, c[0], c[4] - 1, *c[3])
                         .pack(gcs_mav)), vehicle)

    def command(cmd, *p, when="during"):
        c = [cmd, time.perf_counter(), when, list(p) + [0.0] * (7 - len(p)), 0, 0.0]
        timed.append(c)
        send(c)

    def resend():
        for c in timed:
            now = time.perf_counter()
            if not _answered(acks, c) and now - c[5] >= 0.25 and now - c[1] < 1.5:
                send(c)

    cycle = [(178, 0, -1), (410,), (520, 1), (512, 148)]  # no speed change, home, caps, ...

    t0 = time.perf_counter()
    sent, next_cmd, wait_from = 0, t0 + 0.1, None
    while sent < count:
        now = time.perf_counter()
        due = count if rate <= 0 else min(count, int(rate * (now - t0)) + 1)
        due = min(due, sent + (int(rate * 0.001) + 1 if rate > 0 else 1000))
        while sent < due:
            if kind == "mixed":
                data = frames[sent % len(frames)]
            elif kind == "fuzz":
                data = fuzzed(rng, frames)
            else:
                data = unique(kind, mav, sent)
            try:
                flood.sendto(data, vehicle)
            except OSError:
                pass
            sent += 1
        poll()
        if kind == "mixed":
            resend()
            last = timed[-1] if timed else None
            if last is not None and wait_from is None and \
                    (_answered(acks, last) or now - last[1] > 1.5):
                wait_from = now
            if (last is None and now >= next_cmd) or \
                    (wait_from is not None and now - wait_from >= 0.2):
                command(*cycle[len(timed) % len(cycle)])
                wait_from = None
        if rate > 0:
            time.sleep(0.0005)
    elapsed = time.perf_counter() - t0
    if kind == "mixed":
        # not in the cycle; each changes nothing: ATTITUDE's default rate, hold (the mode
        # it is in), land (denied: not armed)
        command(511, 30, 0, when="after")
        command(176, 1, 4, 3, when="after")
        command(21, when="after")
    # the commands' answers (1.5 s at most); a flood of unique names has no commands
    end = time.perf_counter() + (1.5 if timed or kind == "fuzz" else 0.0)
    while time.perf_counter() < end:
        poll()
        resend()
        time.sleep(0.001)
    latencies = {"during": [], "after": []}
    used = set()
    for cmd, at, when, _, _, _ in timed:  # each takes the first ACK of its kind after it
        answer = next(((i, t - at) for i, (t, _) in enumerate(acks.get(cmd, []))
                       if t >= at and (cmd, i) not in used), None)
        if answer is not None:
            used.add((cmd, answer[0]))
        latencies[when].append(None if answer is None else round(answer[1], 4))
    print(json.dumps({"sent": sent, "elapsed": elapsed, "received": received,
                      "latencies": latencies, "sendings": [c[4] for c in timed]}), flush=True)


def _answered(acks, c) -> bool:
    return any(t >= c[1] for t, _ in acks.get(c[0], []))


if __name__ == "__main__":
    main()
