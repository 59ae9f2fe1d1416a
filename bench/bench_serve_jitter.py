#!/usr/bin/env python
"""Deadline jitter and telemetry rates of ``quadcosim serve`` (real time, T = 1/14 s),
alone and under a 10,000 message/s flood.

The vehicle is ``serve_scenario`` (scenarios/hover.toml, realtime 1.0, MAVLink 2 on
``udpout:127.0.0.1:PORT``) in a thread of this process. Two observers are added before
the run starts (through serve_scenario's ``on_ready``): one first among the master's
observers takes perf_counter() at each communication point k, one last takes it when
the observers of point k (recorder, bridge) are done. The start is the wall time of
point 0: the master's schedule starts there, after the units' set-up (point k is due at
start + k T), so the jitter is overestimated by point 0's few microseconds, if anything.

- jitter of point k: |wall time of point k - (start + k T)|, k >= 1, of the points in a
  phase's window: p50, p99, max. Targets: p99 < 2 ms alone, < 5 ms under the flood.
- work of point k: the recorder's and the bridge's on_step (the bridge handles there
  the messages queued since the last point); "misses" counts the points whose observers
  ended after the next point was due (an estimate of the master's deadline misses in the
  window; the run's RunResult.deadline_misses is printed at the end).
- telemetry rates: messages of system 1 received by the ground station, by name, over
  the window ((n - 1) / (last - first); NAMED_VALUE_FLOAT, two series SAT_THETA and
  SAT_PHI: (n - 2) / (last - first)), against the requested rates: bridge.STREAMS's
  defaults (twice for NAMED_VALUE_FLOAT) and 1 Hz for HEARTBEAT, and, in phase
  "interval", ATTITUDE at --attitude-hz after a MAV_CMD_SET_MESSAGE_INTERVAL (reset to
  the default at the end of the phase).
- the kernel's drops on the vehicle's socket (/proc/net/udp), per phase: datagrams
  lost before the bridge's receiver read them (the bridge cannot count those).
- the garbage collector's full (generation 2) collections in the window, and the longest
  one: they stop every thread of the vehicle's process. ``serve_scenario`` itself does
  gc.collect(); gc.freeze() before the run, so that they go through the objects made
  since, not the whole process; ``--gc-freeze`` does it once more from on_ready (an
  experiment, now redundant).

The ground station is a second process (``--flood-in thread``: a thread of this process,
which then shares the vehicle's GIL): bound to the port the vehicle sends to, it learns
the vehicle's address from its first datagram, counts what arrives from raw bytes (no
parsing, so that it keeps up with 10,000 PARAM_VALUEs a second), sends a harmless command
(MAV_CMD_DO_CHANGE_SPEED, speed -1: no change) every second and times its COMMAND_ACK,
and, in a flood phase, sends from another socket HEARTBEATs or PARAM_REQUEST_READs
addressed to system 1 at --rate messages per second, in batches paced on its clock (at
most 10 ms worth at a time, about 1 ms apart).

Phases (each --duration seconds): alone (default streams), interval (ATTITUDE at
--attitude-hz), flood-heartbeat, flood-param. (The vehicle answers at most 1,000 reads a
second from one source, bridge.READ_ANSWERS_PER_S_PER_SOURCE: in flood-param the rest
is dropped unparsed and counted, not answered.)

    python bench/bench_serve_jitter.py [--duration 60] [--rate 10000]
        [--flood-in process|thread] [--phases alone,interval,flood-heartbeat,flood-param]
        [--gc-freeze]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.dialects.v20 import development  # noqa: E402 (a superset of common)

from quadcosim.cosim.master import Observer  # noqa: E402
from quadcosim.cosim.scenario import load  # noqa: E402
from quadcosim.mavlink_bridge.bridge import STREAMS  # noqa: E402
from quadcosim.mavlink_bridge.serve import serve_scenario  # noqa: E402

HERE = Path(__file__).resolve().parent
SCENARIO = HERE.parent / "scenarios" / "hover.toml"
TARGET_ALONE, TARGET_FLOOD = 2e-3, 5e-3  # p99 jitter [s]
RATE_TOLERANCE = 0.05  # a measured rate within 5 % of the requested one is "ok"
PHASES = {
    "alone": {"flood": None, "attitude_hz": None},
    "interval": {"flood": None, "attitude_hz": "arg"},
    "flood-heartbeat": {"flood": "HEARTBEAT", "attitude_hz": None},
    "flood-param": {"flood": "PARAM_REQUEST_READ", "attitude_hz": None},
}
ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
#: streams that send more than one message each time (bridge._telemetry)
PER_EMISSION = {"NAMED_VALUE_FLOAT": 2}  # SAT_THETA and SAT_PHI


# ---- the ground station (a second process or a thread) ----------------------------------

def _msgid(d: bytes) -> int | None:
    if len(d) >= 12 and d[0] == mavlink.PROTOCOL_MARKER_V2:
        return d[7] | d[8] << 8 | d[9] << 16
    if len(d) >= 8 and d[0] == mavlink.PROTOCOL_MARKER_V1:
        return d[5]
    return None


def _command(mav, command, *params) -> bytes:
    p = list(params) + [0.0] * (7 - len(params))
    return bytes(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p).pack(mav))


class _Station:
    """The ground station's socket: counts arrivals by message id, finds ACKs."""

    def __init__(self, port: int):
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(5.0)
        try:
            _, self.vehicle = self.sock.recvfrom(1024)  # the vehicle's first datagram
        except TimeoutError:
            raise SystemExit("ground station: nothing from the vehicle in 5 s") from None
        self.sock.setblocking(False)
        self.counting = False
        self.arrivals: dict[int, list] = {}  # msgid -> [n, first, last]
        self.acks: list[tuple[float, int, int]] = []  # (time, command, result)
        self.received = 0

    def send(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.vehicle)

    def poll(self, limit=5000) -> None:
        for _ in range(limit):
            try:
                d = self.sock.recv(1024)
            except (BlockingIOError, InterruptedError):
                return
            now = time.perf_counter()
            self.received += 1
            msgid = _msgid(d)
            if msgid is None:
                continue
            if msgid == ACK:
                try:
                    m = self.mav.decode(bytearray(d))
                except mavlink.MAVError:
                    continue
                self.acks.append((now, m.command, m.result))
            if self.counting and len(d) > 5 and d[5] == 1:
                a = self.arrivals.get(msgid)
                if a is None:
                    self.arrivals[msgid] = [1, now, now]
                else:
                    a[0] += 1
                    a[2] = now

    def command(self, command, *params, timeout=3.0) -> int | None:
        """Send a command and wait for its ACK (reading everything meanwhile)."""
        n = len(self.acks)
        self.send(_command(self.mav, command, *params))
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            select.select([self.sock], [], [], 0.01)
            self.poll()
            for _, cmd, result in self.acks[n:]:
                if cmd == command:
                    return result
        return None


def ground_station(port: int, seconds: float, rate: float = 0.0, kind: str | None = None,
                   attitude_hz: float | None = None, on_start=None) -> dict:
    """See the module's docstring. on_start() is called when the measuring starts."""
    st = _Station(port)
    st.send(bytes(mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 4).pack(st.mav)))
    interval_cmd = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    if attitude_hz:
        result = st.command(interval_cmd, mavlink.MAVLINK_MSG_ID_ATTITUDE, 1e6 / attitude_hz)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise SystemExit(f"ground station: SET_MESSAGE_INTERVAL answered {result}")
        time.sleep(0.3)
    fmav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    if kind == "HEARTBEAT":
        frames = [bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(fmav))
                  for _ in range(256)]
    elif kind == "PARAM_REQUEST_READ":
        frames = [bytes(mavlink.MAVLink_param_request_read_message(
            1, 1, b"SYS_AUTOSTART", -1).pack(fmav)) for _ in range(256)]
    else:
        frames, rate = [], 0.0
    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe = mavlink.MAV_CMD_DO_CHANGE_SPEED
    probe_buf = _command(st.mav, probe, 0, -1)  # speed -1: no change
    latencies: list[float | None] = []
    pending, next_probe = None, 0.5
    sent = send_errors = 0
    st.poll()
    st.counting = True
    if on_start is not None:
        on_start()
    t0 = time.perf_counter()
    n_acks = len(st.acks)
    while True:
        now = time.perf_counter() - t0
        if now >= seconds:
            break
        due = min(int(rate * now), sent + int(rate * 0.01))
        while sent < due:
            try:
                flood.sendto(frames[sent & 255], st.vehicle)
            except OSError:
                send_errors += 1
            sent += 1
        st.poll()
        if pending is not None:
            for t, cmd, _ in st.acks[n_acks:]:
                if cmd == probe:
                    latencies.append(t - t0 - pending)
                    pending, next_probe = None, now + 1.0
                    break
            n_acks = len(st.acks)
            if pending is not None and now - pending > 3.0:
                latencies.append(None)
                pending, next_probe = None, now + 1.0
        if pending is None and now >= next_probe:
            pending = time.perf_counter() - t0
            st.send(probe_buf)
        time.sleep(0.001)
    elapsed = time.perf_counter() - t0
    st.counting = False
    reset = None
    if attitude_hz:
        reset = st.command(interval_cmd, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)
    st.sock.close()
    flood.close()
    rates = {}
    for msgid, (n, first, last) in st.arrivals.items():
        cls = development.mavlink_map.get(msgid)  # common's and CURRENT_MODE
        name = cls.msgname if cls is not None else str(msgid)
        per = PER_EMISSION.get(name, 1)  # first to last spans (n - per) messages
        rates[name] = (n - per) / (last - first) if n > per and last > first else \
            n / elapsed
    return {"elapsed": elapsed, "sent": sent, "send_errors": send_errors, "rates": rates,
            "latencies": latencies, "received": st.received, "reset": reset}


def _child_main(spec: str) -> int:
    kw = json.loads(spec)
    report = ground_station(on_start=lambda: print("start", flush=True), **kw)
    print(json.dumps(report), flush=True)
    return 0


def run_ground_station(mode: str, **kw) -> tuple[dict, float, float]:
    """Run the ground station (process or thread); (report, window start, window end)."""
    if mode == "thread":
        box: dict = {}

        def target():
            box["report"] = ground_station(
                on_start=lambda: box.__setitem__("t0", time.perf_counter()), **kw)

        th = threading.Thread(target=target, daemon=True)
        th.start()
        th.join(kw["seconds"] + 30)
        if "report" not in box:
            raise RuntimeError("the ground station thread did not finish")
        return box["report"], box["t0"], time.perf_counter()
    proc = subprocess.Popen([sys.executable, __file__, "--ground-station", json.dumps(kw)],
                            stdout=subprocess.PIPE, text=True)
    try:
        if not select.select([proc.stdout], [], [], 30)[0]:
            raise RuntimeError("the ground station did not start")
        line = proc.stdout.readline().strip()
        if line != "start":
            raise RuntimeError(f"the ground station said {line!r}")
        t0 = time.perf_counter()
        out, _ = proc.communicate(timeout=kw["seconds"] + 30)
        t1 = time.perf_counter()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    if proc.returncode != 0:
        raise RuntimeError(f"the ground station failed ({proc.returncode}): {out}")
    return json.loads(out), t0, t1


# ---- the vehicle ------------------------------------------------------------------------

class _Clock(Observer):
    def __init__(self):
        self.times: dict[int, float] = {}

    def on_step(self, master, k, t):
        self.times[k] = time.perf_counter()


class _GcWatch:
    """(start, duration) of each full collection (gc.callbacks; any thread)."""

    def __init__(self):
        self.full: list[tuple[float, float]] = []
        self._t0 = 0.0
        gc.callbacks.append(self)

    def __call__(self, phase, info):
        if info.get("generation") != 2:
            return
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.full.append((self._t0, time.perf_counter() - self._t0))

    def close(self):
        if self in gc.callbacks:
            gc.callbacks.remove(self)


class Vehicle:
    """serve_scenario in a thread, with a clock before and after the other observers."""

    def __init__(self, scenario: Path, port: int, out_dir: Path, max_seconds: float,
                 gc_freeze: bool = False):
        self.first, self.last = _Clock(), _Clock()
        self.gc = _GcWatch()
        self.ready = threading.Event()
        self.result = self.error = None
        s = load(scenario)

        def on_ready(master, bridge):
            self.master, self.bridge = master, bridge
            master.observers.insert(0, self.first)
            master.observers.append(self.last)
            self.T = master.T
            if gc_freeze:
                gc.collect()
                gc.freeze()
            self.start = time.perf_counter()  # replaced by point 0's wall time once known
            self.ready.set()

        def target():
            try:
                self.result = serve_scenario(s, [f"udpout:127.0.0.1:{port}"],
                                             out_dir=out_dir, realtime=1.0,
                                             stop_after=max_seconds, on_ready=on_ready)
            except BaseException as e:
                self.error = e
                self.ready.set()

        self.thread = threading.Thread(target=target, daemon=True, name="vehicle")
        self.thread.start()
        if not self.ready.wait(120) or self.error:
            raise RuntimeError(f"the vehicle did not start: {self.error}")

    def stop(self):
        if self.thread.is_alive():
            self.master.request_stop("bench finished")
            self.thread.join(30)
        self.gc.close()
        if self.error:
            raise self.error
        return self.result[0]

    def window(self, t0: float, t1: float, t_end: float) -> dict:
        """The points due within [t0, t1]. Called after the run: a point that came late,
        after t1, is there; one that never came (the run ended first) counts as late by
        t_end - its due time, and in "missing"."""
        first, last = dict(self.first.times), dict(self.last.times)
        start, T = first.get(0, self.start), self.T
        ks = range(max(1, math.ceil((t0 - start) / T)), math.floor((t1 - start) / T) + 1)
        jitter = sorted(abs(first[k] - (start + k * T)) if k in first
                        else t_end - (start + k * T) for k in ks)
        work = sorted(last[k] - first[k] for k in ks if k in first and k in last)
        misses = sum(1 for k in ks if k not in last or last[k] > start + (k + 1) * T)
        full = [d for t, d in list(self.gc.full) if t0 <= t <= t1]
        return {"n": len(ks), "missing": sum(1 for k in ks if k not in first),
                "jitter": jitter, "work": work, "misses": misses,
                "gc": (len(full), max(full, default=0.0))}

    def earliest(self) -> float:
        """min over k >= 1 of (wall time of point k - (start + k T)): the master never
        wakes early, so this is >= 0 and small (the wake-up latency) if start is right."""
        first = dict(self.first.times)
        start = first.get(0, self.start)
        return min(w - (start + k * self.T) for k, w in first.items() if k >= 1)

    def udp_drops(self) -> int | None:
        """The kernel's drop count of the vehicle's socket (Linux), or None."""
        try:
            port = self.bridge.links[0].conn.port.getsockname()[1]
            with open("/proc/net/udp") as f:
                for line in f.readlines()[1:]:
                    cols = line.split()
                    if int(cols[1].split(":")[1], 16) == port:
                        return int(cols[-1])
        except (OSError, ValueError, IndexError, AttributeError):
            return None
        return None


# ---- the bench -------------------------------------------------------------------------

def _q(xs, q):
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))] if xs else math.nan


def _ms(x):
    return f"{x * 1e3:8.3f}"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: streams sent only in some state, not in a hover
ONLY_WHEN = {"ORBIT_EXECUTION_STATUS": "orbiting"}


def requested_rates(attitude_hz: float | None) -> dict[str, float]:
    req = {name: PER_EMISSION.get(name, 1) / iv for name, iv in STREAMS.items()
           if iv > 0 and name not in ONLY_WHEN}
    req["HEARTBEAT"] = 1.0
    if attitude_hz:
        req["ATTITUDE"] = attitude_hz
    return req


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0,
                    help="seconds measured in each phase (default 60)")
    ap.add_argument("--rate", type=float, default=10_000.0,
                    help="flood rate, messages per second (default 10000)")
    ap.add_argument("--flood-in", choices=("process", "thread"), default="process",
                    help="where the ground station and the flood run (default process)")
    ap.add_argument("--attitude-hz", type=float, default=20.0,
                    help="ATTITUDE rate requested in phase 'interval' (default 20)")
    ap.add_argument("--phases", default=",".join(PHASES),
                    help=f"comma-separated, among {', '.join(PHASES)}")
    ap.add_argument("--gc-freeze", action="store_true",
                    help="gc.collect(); gc.freeze() before the run (an experiment)")
    ap.add_argument("--scenario", type=Path, default=SCENARIO)
    ap.add_argument("--ground-station", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ground_station:
        return _child_main(args.ground_station)
    phases = [p.strip() for p in args.phases.split(",") if p.strip()]
    unknown = [p for p in phases if p not in PHASES]
    if unknown or not phases:
        ap.error(f"unknown phases {unknown}; choose among {', '.join(PHASES)}")
    if not args.duration > 0:
        ap.error("--duration must be positive")

    print(f"quadcosim serve jitter and telemetry rates: {args.scenario.name}, realtime 1.0; "
          f"Python {platform.python_version()}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs; ground station in a {args.flood_in}; "
          f"{args.duration:g} s per phase; flood {args.rate:g} msg/s"
          + ("; gc.freeze() before the run" if args.gc_freeze else ""))
    port = free_udp_port()
    max_seconds = len(phases) * (args.duration + 40) + 60
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        vehicle = Vehicle(args.scenario, port, Path(tmp), max_seconds, args.gc_freeze)
        try:
            time.sleep(1.0)  # past the first points (setup, the first heartbeat)
            for name in phases:
                spec = PHASES[name]
                hz = args.attitude_hz if spec["attitude_hz"] else None
                kind = spec["flood"]
                c0, d0 = dict(vehicle.bridge.counters), vehicle.udp_drops()
                print(f"  phase {name} ...", flush=True)
                report, t0, t1 = run_ground_station(
                    args.flood_in, port=port, seconds=args.duration,
                    rate=args.rate if kind else 0.0, kind=kind, attitude_hz=hz)
                d1 = vehicle.udp_drops()
                counters = {k: vehicle.bridge.counters[k] - c0.get(k, 0)
                            for k in vehicle.bridge.counters}
                results.append({"name": name, "kind": kind, "hz": hz, "report": report,
                                "t": (t0, t1), "counters": counters,
                                "drops": None if d0 is None or d1 is None else d1 - d0})
                time.sleep(0.5)  # let the queue drain between phases
        finally:
            result = vehicle.stop()
        t_end = time.perf_counter()
        for r in results:
            r["window"] = vehicle.window(*r["t"], t_end)
        earliest = vehicle.earliest()

    print()
    head = (f"{'phase':<16} {'points':>6} {'p50 [ms]':>8} {'p99 [ms]':>8} {'max [ms]':>8} "
            f"{'target':>8} {'verdict':>7} | {'work p50':>8} {'work max':>8} {'misses':>6} "
            f"| {'full GCs':>8} {'GC max':>8}")
    print("Deadline jitter |t_k - (start + k T)| of the communication points due in each "
          "phase, and the observers' work per point [ms]")
    print(head)
    print("-" * len(head))
    for r in results:
        w = r["window"]
        target = TARGET_FLOOD if r["kind"] else TARGET_ALONE
        p99 = _q(w["jitter"], 0.99)
        verdict = "PASS" if p99 < target else "FAIL"
        print(f"{r['name']:<16} {w['n']:>6} {_ms(_q(w['jitter'], 0.5))} {_ms(p99)} "
              f"{_ms(w['jitter'][-1] if w['jitter'] else math.nan)} {_ms(target)} "
              f"{verdict:>7} | {_ms(_q(w['work'], 0.5))} "
              f"{_ms(w['work'][-1] if w['work'] else math.nan)} {w['misses']:>6} "
              f"| {w['gc'][0]:>8} {_ms(w['gc'][1])}")
    for r in results:
        if r["window"]["missing"]:
            print(f"  {r['name']}: {r['window']['missing']} points due were never reached "
                  "(counted as late until the end of the run)")
    print(f"run: {result.steps} steps, deadline misses {result.deadline_misses}, "
          f"real-time factor {result.realtime_factor:.4f}, status {result.status}; "
          f"earliest point {earliest * 1e6:.0f} us after its due time (start check)")

    print()
    print("Flood, commands and counters")
    for r in results:
        rep, c = r["report"], r["counters"]
        lat = [x for x in rep["latencies"] if x is not None]
        lost = sum(1 for x in rep["latencies"] if x is None)
        flood = (f"flood {rep['sent']} sent ({rep['sent'] / rep['elapsed']:.0f}/s), "
                 if r["kind"] else "")
        print(f"  {r['name']:<16} {flood}bridge received {c.get('received', 0)}, "
              f"dropped {c.get('dropped', 0)}, kernel drops {r['drops']}; "
              f"ACKs {len(lat)} (max {max(lat, default=math.nan) * 1e3:.0f} ms), "
              f"unanswered {lost}; ground station read {rep['received']} datagrams")

    print()
    shown = results
    reqs = [requested_rates(r["hz"]) for r in shown]
    names = sorted(set().union(*reqs))
    head = f"{'message':<22}" + "".join(f" | {r['name'][:16]:>16} {'req':>6}" for r in shown)
    print("Telemetry rates [Hz]: measured, requested; * outside "
          f"{RATE_TOLERANCE:.0%} of the request")
    print(head)
    print("-" * len(head))
    for name in names:
        line = f"{name:<22}"
        for r, req in zip(shown, reqs, strict=True):
            want = req.get(name)
            got = r["report"]["rates"].get(name, 0.0)
            flag = "*" if want and abs(got / want - 1) > RATE_TOLERANCE else " "
            line += f" | {got:>15.2f}{flag} {want if want else math.nan:>6.2f}"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
