#!/usr/bin/env python
"""Memory of ``quadcosim serve`` under 10^6 fuzzed datagrams.

The vehicle is ``serve_scenario`` (scenarios/hover.toml, realtime 1.0, MAVLink 2 on
``udpout:127.0.0.1:PORT``) in a thread of this process, so its RSS is this process's
(/proc/self/statm, after gc.collect()). The fuzzer is a second process
(tests/flooder.py, kind "fuzz"): the frames of a hostile mix (heartbeats, unused
messages, commands and setpoints for this vehicle and others, parameter reads and
writes, mission counts, junk) with bytes flipped (CRC recomputed: valid frames with
random values), truncated, bit-flipped or replaced by random bytes, from a seed.

Phases: warm-up (--warmup datagrams: the allocator's pools, the tlog's buffer), idle (the
vehicle alone for --idle seconds: the baseline drift of RSS), fuzz (--count datagrams at
--rate a second). Printed: the RSS rise of each phase, the rise per million datagrams,
what the bridge counted, the kernel's drops on the vehicle's socket, and the run's
deadline misses. Target: a rise under 5 MB for 10^6 datagrams.

    python bench/bench_fuzz_serve.py [--count 1000000] [--rate 50000] [--idle 10]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from quadcosim.cosim.scenario import load  # noqa: E402
from quadcosim.mavlink_bridge.serve import serve_scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
SCENARIO = HERE.parent / "scenarios" / "hover.toml"
FLOODER = HERE.parent / "tests" / "flooder.py"
MB = 1 << 20
TARGET = 5 * MB


def rss() -> int:
    gc.collect()
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def udp_drops(port: int) -> int | None:
    try:
        with open("/proc/net/udp") as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if int(cols[1].split(":")[1], 16) == port:
                    return int(cols[-1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fuzz(port: int, count: int, rate: float, seed: int) -> dict:
    proc = subprocess.Popen([sys.executable, str(FLOODER), str(port), "fuzz", str(count),
                             str(rate), str(seed)], stdout=subprocess.PIPE, text=True)
    try:
        if not select.select([proc.stdout], [], [], 30)[0] or \
                proc.stdout.readline().strip() != "start":
            raise SystemExit("the fuzzer did not start")
        out, _ = proc.communicate(timeout=count / max(rate, 1000) * 3 + 60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    return json.loads(out)


def settle(counters, timeout=20.0) -> None:
    """Until the bridge's counts stop moving (the receiver has caught up)."""
    end, last = time.monotonic() + timeout, None
    while time.monotonic() < end:
        now = sum(counters.values())
        if now == last:
            return
        last = now
        time.sleep(0.5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1_000_000)
    ap.add_argument("--rate", type=float, default=50_000.0)
    ap.add_argument("--warmup", type=int, default=100_000)
    ap.add_argument("--idle", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=20261216)
    args = ap.parse_args()

    port = free_port()
    ready = threading.Event()
    box = {}

    def on_ready(master, bridge):
        box["master"], box["bridge"] = master, bridge
        ready.set()

    out = tempfile.mkdtemp(prefix="bench_fuzz_serve_")
    scenario = load(SCENARIO)
    limit = args.idle + (args.count + args.warmup) / args.rate * 3 + 120
    th = threading.Thread(target=lambda: box.setdefault("result", serve_scenario(
        scenario, [f"udpout:127.0.0.1:{port}"], out_dir=out, stop_after=limit,
        on_ready=on_ready)), daemon=True)
    th.start()
    if not ready.wait(30):
        raise SystemExit("the vehicle did not start")
    bridge = box["bridge"]
    for _ in range(100):
        if bridge.links:
            break
        time.sleep(0.1)
    own = bridge.links[0].conn.port.getsockname()[1]
    print(f"quadcosim serve under fuzzed datagrams: {SCENARIO.name}, realtime 1.0; Python "
          f"{sys.version.split()[0]}, {os.cpu_count()} CPUs; fuzzer in a process, seed "
          f"{args.seed}")

    fuzz(port, args.warmup, args.rate, args.seed + 1)
    settle(bridge.counters)
    r0 = rss()
    time.sleep(args.idle)
    r1 = rss()
    c0, d0 = dict(bridge.counters), udp_drops(own)
    t0 = time.perf_counter()
    report = fuzz(port, args.count, args.rate, args.seed)
    settle(bridge.counters)
    wall = time.perf_counter() - t0
    r2 = rss()
    counts = {k: bridge.counters[k] - c0.get(k, 0) for k in bridge.counters}
    drops = None if d0 is None else udp_drops(own) - d0
    box["master"].request_stop("bench finished")
    th.join(30)
    result = box.get("result", (None,))[0]

    idle_rise, rise = r1 - r0, r2 - r1
    per_million = rise / max(report["sent"], 1) * 1e6
    print(f"  RSS after warm-up ({args.warmup} datagrams): {r0 / MB:.1f} MB")
    print(f"  idle {args.idle:.0f} s (baseline): RSS {idle_rise / MB:+.2f} MB")
    print(f"  fuzz: {report['sent']} datagrams in {report['elapsed']:.1f} s "
          f"({report['sent'] / report['elapsed']:.0f}/s), taken in {wall:.1f} s; kernel drops "
          f"at the vehicle {drops}")
    print(f"  fuzz: RSS {rise / MB:+.2f} MB ({per_million / MB:+.2f} MB per million; the idle "
          f"baseline {idle_rise / MB:+.2f} MB); target < {TARGET / MB:.0f} MB: "
          f"{'ok' if rise < TARGET else 'FAIL'}")
    print(f"  bridge counted: {dict(sorted(counts.items()))}")
    if result is not None:
        print(f"  run: {result.steps} steps, deadline misses {result.deadline_misses}, "
              f"status {result.status}")


if __name__ == "__main__":
    main()
