"""Acceptance: MAVProxy (PyPI MAVProxy), headless, flies the served vehicle.

One MAVProxy session (module fixture, bounded in time) against ``quadcosim serve`` of the
hover scenario: it sees the vehicle, lists the parameters, sets a REAL32 and two INT32
ones, arms (``arm throttle``), takes off (``takeoff 0.5``), loads a QGC WPL 110 file of
three waypoints (``wp load``) and lists them back (``wp list``), then loads its ftp module
and reads the component metadata files (``ftp get``, ``ftp list``). A UDP relay between the
vehicle and MAVProxy records what each side sent. Each test then judges one step by
MAVProxy's output, by what went over the wire and by the vehicle's state. Last, the
vehicle's .tlog is read back with pymavlink (``mavlogdump.py`` and ``mavutil``) and
replayed into a second MAVProxy.

MAVProxy facts seen here (MAVProxy 1.8.75, pymavlink 2.4.50): for a PX4 heartbeat it
decodes INT32 parameters bytewise and sends them back bytewise with type INT32 (not as
REAL32, which it does for other autopilots); ``takeoff ALT`` is COMMAND_LONG NAV_TAKEOFF
with param1..6 = 0 and param7 = ALT; ``wp load`` sends MISSION_ITEM_INT (frame 3);
``mavproxy.py --master=FILE.tlog`` cannot replay a log (it tries to send its heartbeat
into the file), so the replay below feeds the log to ``--master=udpin:...``.
"""

from __future__ import annotations

import os
import re
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from quadcosim.mavlink_bridge import mission_protocol  # noqa: E402

from vehicle import free_udp_port, served  # noqa: E402

pytest.importorskip("MAVProxy")

mavlink = mavutil.mavlink
BIN = Path(sys.executable).parent
MODULES = "wp,param,arm,mode,cmdlong,misc,link"
HOME = (49.4017, 2.7956)
TAKEOFF_ALT = 0.5
#: (lat, lon, relative alt) of the three waypoints, a few metres around home
WAYPOINTS = [(HOME[0], HOME[1], 0.5), (HOME[0] + 1e-5, HOME[1] + 1e-5, 0.8),
             (HOME[0] + 2e-5, HOME[1], 1.0)]
#: a `wp list` line: command 16, frame 3, lat, lon, alt
WP_LINE = r"(?:^|> )16 3 (\S+) (\S+) (\S+) "
BUDGET = 60.0  # the whole module [s]


def mavproxy_cmd(port: int) -> list[str]:
    script = BIN / "mavproxy.py"
    head = [sys.executable, str(script)] if script.exists() else \
        [sys.executable, "-m", "MAVProxy.mavproxy"]
    return head + [f"--master=udpin:127.0.0.1:{port}", "--no-state",
                   f"--default-modules={MODULES}"]


class Relay:
    """UDP between the vehicle (which sends to ``vehicle_port``) and MAVProxy (udpin on
    ``gcs_port``), recording ``(monotonic time, message)`` in each direction."""

    def __init__(self, vehicle_port: int):
        self.gcs_port = free_udp_port()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", vehicle_port))
        self.vehicle_addr = None
        self.from_gcs: list = []
        self.from_vehicle: list = []
        self._parsers = {}
        for d in ("gcs", "vehicle"):
            p = mavlink.MAVLink(None)
            p.robust_parsing = True
            self._parsers[d] = p
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        gcs = ("127.0.0.1", self.gcs_port)
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.05)[0]:
                continue
            data, addr = self.sock.recvfrom(65535)
            now = time.monotonic()
            if addr == gcs:
                if self.vehicle_addr is not None:
                    self.sock.sendto(data, self.vehicle_addr)
                out, parser = self.from_gcs, self._parsers["gcs"]
            else:
                self.vehicle_addr = addr
                self.sock.sendto(data, gcs)
                out, parser = self.from_vehicle, self._parsers["vehicle"]
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append((now, m))

    def gcs_sent(self, mtype):
        return [m for _, m in self.from_gcs if m.get_type() == mtype]

    def vehicle_sent(self, mtype):
        return [m for _, m in self.from_vehicle if m.get_type() == mtype]

    def close(self):
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


class MAVProxy:
    """mavproxy.py as a subprocess: commands on stdin, stdout lines collected."""

    def __init__(self, port: int, cwd: Path, deadline: float | None = None):
        self.deadline = deadline if deadline is not None else time.monotonic() + BUDGET
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(mavproxy_cmd(port), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, cwd=cwd, env=env)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.returncode = None
        self.killed = False

    def _read(self):
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    @property
    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def mark(self) -> int:
        with self._cond:
            return len(self.lines)

    def send(self, command: str) -> int:
        """Feed one command; returns the output mark from which to expect its answer."""
        start = self.mark()
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return start

    def show(self, name: str, value: str, tries: int = 3) -> str | None:
        """``param show NAME`` until it prints ``value`` (the echo may be on its way)."""
        line = None
        for _ in range(tries):
            line = self.expect(rf"{name}\s+\S+", 2, self.send(f"param show {name}"))
            if line and re.search(rf"{name}\s+{value}", line):
                return line
            time.sleep(0.3)
        return line

    def find(self, pattern: str, start: int = 0) -> list[re.Match]:
        """Every match of ``pattern`` in the lines from ``start``."""
        rx = re.compile(pattern)
        with self._cond:
            return [m for m in map(rx.search, self.lines[start:]) if m]

    def expect(self, pattern: str, timeout: float, start: int = 0) -> str | None:
        """The first line from ``start`` matching ``pattern`` within ``timeout``, or None."""
        rx = re.compile(pattern)
        end = min(time.monotonic() + timeout, self.deadline)
        with self._cond:
            i = start
            while True:
                while i < len(self.lines):
                    if rx.search(self.lines[i]):
                        return self.lines[i]
                    i += 1
                left = end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None and i >= len(self.lines):
                    return None
                self._cond.wait(min(left, 0.1))

    def close(self):
        """Terminate, then kill if it does not go within 5 s."""
        if self.proc.poll() is None:
            self.proc.terminate()  # sets its stop event; its main thread waits for a line
            try:
                self.proc.stdin.write("\n")
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.killed = True
                self.proc.wait(5)
        self.returncode = self.proc.returncode
        self.reader.join(2)

    def until(self, cond, timeout: float, every: float = 0.05) -> bool:
        """Poll ``cond`` for up to ``timeout`` (within the deadline)."""
        return wait_until(cond, min(timeout, self.deadline - time.monotonic()), every)


def wait_until(cond, timeout: float, every: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(every)
    return bool(cond())


def write_mission(path: Path) -> Path:
    """A QGC WPL 110 file: seq, current, frame, command, p1..p4, lat, lon, alt, autocontinue."""
    rows = ["QGC WPL 110"]
    for seq, (lat, lon, alt) in enumerate(WAYPOINTS):
        rows.append("\t".join(str(v) for v in (
            seq, int(seq == 0), mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, f"{lat:.7f}", f"{lon:.7f}", alt, 1)))
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Run the whole MAVProxy session once; yields what was seen (a dict)."""
    t0 = time.monotonic()
    tmp = tmp_path_factory.mktemp("mavproxy")
    wp_file = write_mission(tmp / "three.waypoints")
    rec: dict = {"t0": t0, "tmp": tmp, "steps": {}}
    with served(tmp, realtime=1.0, max_seconds=BUDGET) as v:
        b = v.bridge
        relay = Relay(v.port)
        mp = MAVProxy(relay.gcs_port, tmp, deadline=t0 + BUDGET - 15)  # 15 s for the rest
        steps = rec["steps"]
        try:
            steps["detected"] = mp.expect(r"Detected vehicle 1:1", 20)
            steps["params"] = mp.expect(r"Received \d+ parameters", 15)
            if not steps["params"]:
                pytest.fail(f"MAVProxy did not get the parameters:\n{mp.text}")
            n = mp.send("param show QC_A_Z1")
            steps["show_a_z1"] = mp.expect(r"QC_A_Z1\s+\S+", 5, n)
            # a REAL32 parameter
            mp.send("param set QC_A_Z1 2.5")
            steps["set_a_z1"] = mp.until(lambda: b.params.values["QC_A_Z1"] == 2.5, 5)
            steps["show_a_z1_after"] = mp.show("QC_A_Z1", r"2\.5\b")
            # INT32 parameters: a 0/1 switch, and one whose bytes differ from its float
            mp.send("param set QC_MAN_YAW 0")
            steps["set_man_yaw"] = mp.until(lambda: b.params.values["QC_MAN_YAW"] == 0, 5)
            mp.send("param set SYS_AUTOSTART 4002")
            steps["set_autostart"] = mp.until(
                lambda: b.params.values["SYS_AUTOSTART"] == 4002, 5)
            steps["show_man_yaw"] = mp.show("QC_MAN_YAW", r"0\b")
            steps["show_autostart"] = mp.show("SYS_AUTOSTART", r"4002\b")
            # arm, then take off
            rec["z_before_takeoff"] = b.snapshot.z
            n = mp.send("arm throttle")
            steps["arm_ack"] = mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: \w+", 5, n)
            steps["armed"] = mp.until(lambda: b.armed, 5)
            steps["mavproxy_armed"] = mp.expect(r"(^|> )ARMED$", 3, n)  # from the heartbeat
            n = mp.send(f"takeoff {TAKEOFF_ALT}")
            steps["takeoff_ack"] = mp.expect(r"Got COMMAND_ACK: NAV_TAKEOFF: \w+", 5, n)
            zs, end = [], time.monotonic() + 8.0
            while time.monotonic() < end:  # the climb, and 3 s of hold after it
                zs.append(b.snapshot.z)
                if "Takeoff complete" in b.statustexts and len(zs) > 1 and \
                        end - time.monotonic() > 3.0:
                    end = time.monotonic() + 3.0
                time.sleep(0.2)
            rec["z"] = zs
            rec["mode_after_takeoff"] = b.mode
            steps["takeoff_complete"] = mp.expect(r"AP: Takeoff complete", 1, n)
            steps["mode_takeoff"] = mp.expect(r"Mode TAKEOFF", 1, n)
            # the mission
            n = mp.send(f"wp load {wp_file}")
            steps["wp_sent"] = mp.expect(r"Sent all \d+ waypoints", 10, n)
            steps["wp_ack"] = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: \w+", 5, n)
            mp.until(lambda: len(b.mission) == len(WAYPOINTS), 2)
            rec["mission"] = list(b.mission)
            rec["mission_raw"] = mission_protocol.stored(b)  # what a download sends
            n = mp.send("wp list")
            steps["wp_list"] = mp.expect(r"Requesting \d+ waypoints", 5, n)
            mp.until(lambda: len(mp.find(WP_LINE, n)) >= len(WAYPOINTS), 5)
            rec["wp_list_lines"] = mp.find(WP_LINE, n)
            # the same file as MISSION_ITEM (float) messages, as older MAVProxy setups send
            mp.send("set wp_use_mission_int 0")
            n = mp.send(f"wp load {wp_file}")
            steps["wp_float_sent"] = mp.expect(r"Sent all \d+ waypoints", 4, n)
            steps["wp_float_ack"] = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: \w+", 1, n)
            rec["mission_upload_pending"] = b.mission_upload is not None
            # MAVLink FTP: the component metadata files (the module loaded only now, so
            # that the parameters above came by PARAM_REQUEST_LIST, not by its FTP attempt)
            mp.send("module load ftp")
            for name in ("general.json", "parameters.json"):
                n = mp.send(f"ftp get /{name} {tmp / name}")
                steps[f"ftp_{name}"] = mp.expect(rf"Wrote \d+ bytes to \S*{name}", 5, n)
            n = mp.send("ftp list /")
            steps["ftp_list"] = mp.expect(r"Total size", 3, n)
            rec["ftp_list"] = mp.find(r"^\s+(\S+)\t(\d+)$", n)
            rec["armed_at_end"] = b.armed
            rec["params"] = dict(b.params.values)
            rec["statustexts"] = list(b.statustexts)
        finally:
            mp.close()
            relay.close()
        rec["mavproxy_output"] = mp.text
        rec["mavproxy_rc"], rec["mavproxy_killed"] = mp.returncode, mp.killed
        rec["relay"] = relay
        rec["bridge"] = b
    rec["tlog"] = b.tlog_path
    rec["session_s"] = time.monotonic() - t0
    yield rec
    rec["total_s"] = time.monotonic() - t0
    assert rec["total_s"] < BUDGET, f"the MAVProxy tests took {rec['total_s']:.1f} s"


def test_mavproxy_sees_the_vehicle_and_lists_params(session):
    s = session["steps"]
    out = session["mavproxy_output"]
    assert s["detected"], out
    n = len(session["bridge"].params.order)
    assert s["params"] == f"Received {n} parameters", out
    assert re.search(r"QC_A_Z1\s+2\.07999", s["show_a_z1"]), s["show_a_z1"]
    relay = session["relay"]
    assert relay.gcs_sent("PARAM_REQUEST_LIST")
    values = relay.vehicle_sent("PARAM_VALUE")
    assert {m.param_id for m in values} >= {"QC_A_Z1", "MIS_TAKEOFF_ALT", "QC_MAN_YAW"}
    hb = relay.vehicle_sent("HEARTBEAT")[0]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.get_srcSystem() == 1


def test_param_set_real32_and_int32(session):
    s, relay, p = session["steps"], session["relay"], session["params"]
    # REAL32
    assert s["set_a_z1"] and p["QC_A_Z1"] == 2.5
    assert re.search(r"QC_A_Z1\s+2\.5\b", s["show_a_z1_after"]), s["show_a_z1_after"]
    sets = {m.param_id: m for m in relay.gcs_sent("PARAM_SET")}
    assert sets["QC_A_Z1"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    # INT32: MAVProxy sends them bytewise, typed INT32, to a PX4 heartbeat
    assert s["set_man_yaw"] and p["QC_MAN_YAW"] == 0
    assert s["set_autostart"] and p["SYS_AUTOSTART"] == 4002
    assert re.search(r"QC_MAN_YAW\s+0\b", s["show_man_yaw"]), s["show_man_yaw"]
    assert re.search(r"SYS_AUTOSTART\s+4002\b", s["show_autostart"]), s["show_autostart"]
    assert sets["SYS_AUTOSTART"].param_type in (mavlink.MAV_PARAM_TYPE_INT32,
                                                mavlink.MAV_PARAM_TYPE_REAL32)
    # each set was echoed with the stored type, and none was rejected
    echoed = {m.param_id: m for m in relay.vehicle_sent("PARAM_VALUE")
              if m.param_id in sets}
    assert echoed["QC_MAN_YAW"].param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert not [t for t in session["statustexts"] if "param rejected" in t]


def test_arm_throttle(session):
    s, relay = session["steps"], session["relay"]
    assert s["arm_ack"].endswith("Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED"), \
        session["mavproxy_output"]
    assert s["armed"] and session["armed_at_end"]
    assert s["mavproxy_armed"], session["mavproxy_output"]
    arm = [m for m in relay.gcs_sent("COMMAND_LONG")
           if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(arm) == 1 and arm[0].param1 == 1 and arm[0].target_system == 1


def test_takeoff_is_accepted_and_climbs(session):
    s, relay = session["steps"], session["relay"]
    # what MAVProxy sends for `takeoff 0.5`: NAV_TAKEOFF, param7 = 0.5, everything else 0;
    # the vehicle reads param7 as AMSL (PX4), the same here, as home is at 0 m
    to = [m for m in relay.gcs_sent("COMMAND_LONG") if m.command == mavlink.MAV_CMD_NAV_TAKEOFF]
    assert len(to) == 1
    assert to[0].param7 == pytest.approx(TAKEOFF_ALT) and to[0].target_component in (0, 1)
    assert [to[0].param1, to[0].param4, to[0].param5, to[0].param6] == [0, 0, 0, 0]
    acks = [m for m in relay.vehicle_sent("COMMAND_ACK")
            if m.command == mavlink.MAV_CMD_NAV_TAKEOFF]
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED]
    # the console's prompt ("LOITER> ") can land in front of the line
    assert s["takeoff_ack"].endswith("Got COMMAND_ACK: NAV_TAKEOFF: ACCEPTED"), s["takeoff_ack"]
    assert s["mode_takeoff"] and s["takeoff_complete"], session["mavproxy_output"]
    zs = session["z"]
    assert session["z_before_takeoff"] < 0.01
    peak = max(zs)
    climb = zs[: zs.index(peak) + 1]
    assert all(b >= a - 1e-3 for a, b in zip(climb, climb[1:], strict=False))  # climbing
    assert TAKEOFF_ALT - 0.1 < peak < TAKEOFF_ALT + 0.1
    assert zs[-1] == pytest.approx(TAKEOFF_ALT, abs=0.1)
    assert "Takeoff complete" in session["statustexts"]
    assert session["mode_after_takeoff"] == "hold"


def test_takeoff_holds_the_takeoff_altitude(session):
    # (seen before the bridge's fix: the hold took the height at which |z - alt| < 0.05
    # was first met, and the vehicle stayed at 0.45 m for a 0.5 m takeoff)
    zs = session["z"]
    assert zs[-1] == pytest.approx(TAKEOFF_ALT, abs=0.02)
    assert max(zs) < TAKEOFF_ALT + 0.05


def test_wp_load_is_accepted_and_stored(session):
    s, relay = session["steps"], session["relay"]
    assert s["wp_sent"] == f"Sent all {len(WAYPOINTS)} waypoints", session["mavproxy_output"]
    assert s["wp_ack"].endswith("Got MISSION_ACK: TYPE_MISSION: ACCEPTED")
    acks = relay.vehicle_sent("MISSION_ACK")
    assert acks and acks[0].type == mavlink.MAV_MISSION_ACCEPTED
    assert relay.gcs_sent("MISSION_COUNT")[0].count == len(WAYPOINTS)
    items = relay.gcs_sent("MISSION_ITEM_INT")
    assert sorted(m.seq for m in items) == list(range(len(WAYPOINTS)))
    mission = session["mission"]
    assert len(mission) == len(WAYPOINTS)
    for item, raw, (lat, lon, alt) in zip(mission, session["mission_raw"], WAYPOINTS,
                                          strict=True):
        assert raw["command"] == mavlink.MAV_CMD_NAV_WAYPOINT
        assert raw["frame"] == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
        assert raw["x"] == round(lat * 1e7) and raw["y"] == round(lon * 1e7)
        assert raw["z"] == pytest.approx(alt, abs=1e-6)
        assert item.z == pytest.approx(alt, abs=1e-6)  # home at 0 m AMSL
    # and `wp list` reads them back
    lines = session["wp_list_lines"]
    assert len(lines) == len(WAYPOINTS), session["mavproxy_output"]
    for m, (lat, lon, alt) in zip(lines, WAYPOINTS, strict=True):
        assert float(m[1]) == pytest.approx(lat, abs=1e-7)
        assert float(m[2]) == pytest.approx(lon, abs=1e-7)
        assert float(m[3]) == pytest.approx(alt, abs=1e-6)


def test_wp_load_as_mission_item_floats(session):
    """MISSION_ITEM (degrees as floats), what MAVProxy sends with wp_use_mission_int 0."""
    s, relay = session["steps"], session["relay"]
    assert len(relay.gcs_sent("MISSION_ITEM")) >= 1  # MAVProxy did send the float form
    assert s["wp_float_sent"] == f"Sent all {len(WAYPOINTS)} waypoints"
    assert s["wp_float_ack"].endswith("Got MISSION_ACK: TYPE_MISSION: ACCEPTED")
    assert not session["mission_upload_pending"]


def test_the_vehicle_took_everything_mavproxy_sent(session):
    c, relay = session["bridge"].counters, session["relay"]
    for k in ("other_system", "other_component", "bad_data", "unknown_id", "parse_errors",
              "handler_errors", "dropped", "send_errors"):
        assert c[k] == 0, (k, c)
    assert c["received"] == len(relay.from_gcs)
    unsupported = [m for m in relay.vehicle_sent("COMMAND_ACK")
                   if m.result != mavlink.MAV_RESULT_ACCEPTED]
    assert not unsupported
    assert session["mavproxy_killed"] is False  # SIGTERM and a newline end it


def test_mavproxy_ftp_reads_the_component_metadata(session):
    """``ftp get`` of general.json and of the parameter file it names, ``ftp list /``:
    MAVProxy's own FTP client (the ftp module) against the vehicle's server."""
    import json

    from helpers import mavlink_crc32

    s, tmp, out = session["steps"], session["tmp"], session["mavproxy_output"]
    assert s["ftp_general.json"] and s["ftp_parameters.json"], out
    general = (tmp / "general.json").read_bytes()
    params = (tmp / "parameters.json").read_bytes()
    (entry,) = json.loads(general)["metadataTypes"]
    assert entry["uri"].endswith("parameters.json")
    assert entry["fileCrc"] == mavlink_crc32(params)
    # the parameters MAVProxy listed over the parameter protocol, with their types
    values = {m.param_id: m.param_type for m in session["relay"].vehicle_sent("PARAM_VALUE")}
    meta = {p["name"]: p["type"] for p in json.loads(params)["parameters"]}
    assert values and set(meta) == set(values)
    assert all(meta[n] == ("Int32" if t == mavlink.MAV_PARAM_TYPE_INT32 else "Float")
               for n, t in values.items())
    assert s["ftp_list"], out
    assert {m[1]: int(m[2]) for m in session["ftp_list"]} == {
        "general.json": len(general), "parameters.json": len(params)}
    ftp = session["relay"].gcs_sent("FILE_TRANSFER_PROTOCOL")
    assert ftp and all(m.target_system == 1 for m in ftp)


def read_tlog(path: Path):
    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            out.append(m)
    log.close()
    return out


def test_the_tlog_reads_back(session):
    path = session["tlog"]
    assert path is not None and path.stat().st_size > 0
    # pymavlink's mavlogdump.py
    script = BIN / "mavlogdump.py"
    if not script.exists():
        pytest.skip("mavlogdump.py is not installed")
    r = subprocess.run([sys.executable, str(script), "--types", "HEARTBEAT,ATTITUDE", str(path)],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, r.stderr
    rows = [re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d+): (\w+) ", x)
            for x in r.stdout.splitlines()]
    rows = [m.groups() for m in rows if m]
    assert {t for _, t in rows} == {"HEARTBEAT", "ATTITUDE"}
    stamps = [s for s, _ in rows]
    assert stamps == sorted(stamps)
    # mavutil: all of it, in time order, with what MAVProxy sent
    msgs = read_tlog(path)
    ts = [m._timestamp for m in msgs]
    assert all(b >= a for a, b in zip(ts, ts[1:], strict=False))
    types = {m.get_type() for m in msgs}
    assert {"HEARTBEAT", "ATTITUDE", "COMMAND_LONG", "COMMAND_ACK", "PARAM_SET",
            "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK"} <= types
    sent = [m.command for m in session["relay"].gcs_sent("COMMAND_LONG")]
    logged = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
    assert [m.command for m in logged] == sent == [mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                   mavlink.MAV_CMD_NAV_TAKEOFF]
    assert all(m.get_srcSystem() == 255 for m in logged)
    assert logged[1].param7 == pytest.approx(TAKEOFF_ALT)
    # each command before its answer
    order = [(m.get_type(), m.command) for m in msgs
             if m.get_type() in ("COMMAND_LONG", "COMMAND_ACK")]
    arm, to = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF
    assert order == [("COMMAND_LONG", arm), ("COMMAND_ACK", arm), ("COMMAND_LONG", to),
                     ("COMMAND_ACK", to)]


def test_mavproxy_replays_the_tlog(session):
    """The vehicle's side of the .tlog, fed at 10x to ``mavproxy.py --master=udpin:``."""
    msgs = [m for m in read_tlog(session["tlog"])
            if m.get_srcSystem() == 1 and m.get_srcComponent() == 1]
    assert msgs
    port = free_udp_port()
    mp = MAVProxy(port, session["tmp"], deadline=time.monotonic() + 12)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert mp.expect(r"Waiting for heartbeat", 15), mp.text
        t_log, t_wall = msgs[0]._timestamp, time.monotonic()
        for m in msgs:
            delay = (m._timestamp - t_log) / 10.0 - (time.monotonic() - t_wall)
            if delay > 0:
                time.sleep(delay)
            sock.sendto(m.get_msgbuf(), ("127.0.0.1", port))
        assert mp.expect(r"Detected vehicle 1:1", 2), mp.text
        assert mp.expect(r"(^|> )ARMED$", 2), mp.text
        assert mp.expect(r"^TAKEOFF> |Mode TAKEOFF", 2), mp.text
        assert mp.expect(r"AP: Takeoff complete", 2), mp.text
    finally:
        sock.close()
        mp.close()
