"""Floods on 127.0.0.1: memory stays flat under 200,000 unique names or parameter ids,
and a ground station's commands are answered within 1 s during and right after a
300,000-datagram flood of hostile traffic.

The vehicle is ``serve`` in a thread of this process (its RSS is this process's); the
flood and the ground station are a second process (tests/flooder.py), so that the
vehicle's GIL is its own. Each flood is bounded in count and time.
"""

from __future__ import annotations

import gc
import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.mavutil import mavlink

from vehicle import GCS, served

FLOODER = Path(__file__).with_name("flooder.py")
MB = 1 << 20
FLOOD_RATE = 60_000  # datagrams a second: 300,000 in 5 s
UNIQUE_RATE = 100_000  # datagrams a second: 200,000 unique names in 2 to 3 s


def rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def flood(gcs_port: int, kind: str, count: int, rate: float, timeout=60.0) -> dict:
    proc = subprocess.Popen([sys.executable, str(FLOODER), str(gcs_port), kind, str(count),
                             str(rate)], stdout=subprocess.PIPE, text=True)
    try:
        assert select.select([proc.stdout], [], [], 20)[0], "the flooder did not start"
        assert proc.stdout.readline().strip() == "start"
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, out
    return json.loads(out)


def udp_drops(port: int) -> int:
    """The kernel's count of datagrams dropped on the 127.0.0.1 socket bound to port."""
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            cols = line.split()
            if int(cols[1].split(":")[1], 16) == port:
                return int(cols[-1])
    return 0


def settle(counters, key, timeout=10.0):
    """Wait until counters[key] stops growing (the receiver has caught up)."""
    end, last = time.monotonic() + timeout, -1
    while time.monotonic() < end and counters[key] != last:
        last = counters[key]
        time.sleep(0.3)


@pytest.mark.parametrize("kind", ["NAMED_VALUE_FLOAT", "PARAM_VALUE"])
def test_a_flood_of_unique_names_leaves_memory_flat(tmp_path, kind):
    """pymavlink's post_message kept a copy of every message per name, parameter id and
    source: 200,000 unique NAMED_VALUE_FLOAT names took RSS from 72 MB to 424 MB."""
    with served(tmp_path, max_seconds=90) as v:
        b = v.bridge
        port = v.port
        flood(port, kind, 20_000, UNIQUE_RATE)  # warm-up: the allocator's pools, the tlog buffer
        settle(b.counters, "unused")
        gc.collect()
        before, unused0 = rss(), b.counters["unused"]
        report = flood(port, kind, 200_000, UNIQUE_RATE)
        settle(b.counters, "unused")
        gc.collect()
        rise = rss() - before
        seen = b.counters["unused"] - unused0
        gcs = GCS(port)
        ack = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, timeout=2.0)
        gcs.close()
    print(f"{kind}: {report['sent']} sent in {report['elapsed']:.1f} s, {seen} taken in, "
          f"RSS +{rise / MB:.1f} MB")
    assert rise < 10 * MB, f"RSS rose by {rise / MB:.1f} MB"
    assert seen >= 0.9 * report["sent"], "most of the flood was lost before the vehicle"
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED


@pytest.mark.alone
def test_commands_during_and_right_after_a_flood_are_answered_within_1_s(tmp_path):
    """300,000 datagrams (heartbeats, unused messages, commands and setpoints for this
    vehicle and others, parameter reads and writes, junk) from one hostile peer forging
    50 system ids: the ground station's commands, one at a time during the flood and
    three at once right after it, are each answered within 1 s of their first sending
    (the ground station sends a command again after 0.25 s without an answer, as MAVLink's
    command protocol has it: under a flood the kernel may drop a datagram before the
    vehicle sees it). Before: the three after a 300,000-datagram flood were never
    answered, the inbox full of the flood's."""
    with served(tmp_path, max_seconds=60) as v:
        b = v.bridge
        GCS(v.port).close()  # the vehicle is up; the flooder is the ground station now
        c0 = dict(b.counters)
        own = b.links[0].conn.port.getsockname()[1]
        drops0 = udp_drops(own)
        report = flood(v.port, "mixed", 300_000, FLOOD_RATE)
        counters = {k: b.counters[k] - c0.get(k, 0) for k in b.counters}
        drops = udp_drops(own) - drops0
    result = v.result[0]
    lat = report["latencies"]
    figures = (f"{report['sent']} sent in {report['elapsed']:.2f} s; ACK latencies [s] "
               f"during {lat['during']}, after {lat['after']} (sendings of each "
               f"{report['sendings']}); {result.deadline_misses} "
               f"deadline misses; kernel drops at the vehicle {drops}; counters {counters}")
    print(figures)
    assert result.failure is None, result.reason
    assert report["sent"] == 300_000
    assert len(lat["during"]) >= 5 and len(lat["after"]) == 3, figures
    assert all(x is not None and x < 1.0 for x in lat["during"] + lat["after"]), figures
