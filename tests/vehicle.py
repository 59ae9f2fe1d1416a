"""A served vehicle for the MAVLink tests: `quadcosim serve` in a thread, on 127.0.0.1,
with a bounded lifetime; a pymavlink ground station; and an in-process vehicle stepped
one communication point at a time, at full speed, for tests of the bridge's handling."""

from __future__ import annotations

import os
import queue
import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from quadcosim.cosim.master import Master, Observer  # noqa: E402
from quadcosim.cosim.scenario import load  # noqa: E402
from quadcosim.mavlink_bridge.bridge import MavlinkBridge  # noqa: E402
from quadcosim.mavlink_bridge.serve import serve_scenario  # noqa: E402

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    """A running vehicle: .master, .bridge, .port, .urls; .result after stop()."""

    def __init__(self, urls, out_dir, scenario="hover", overrides=(), realtime=1.0,
                 max_seconds=120.0, **kw):
        self.urls = urls
        self.ready = threading.Event()
        self.result = None
        self.error = None
        s = load(SCENARIOS / f"{scenario}.toml", list(overrides))

        def on_ready(master, bridge):
            self.master, self.bridge = master, bridge
            self.ready.set()

        def target():
            try:
                self.result = serve_scenario(s, urls, out_dir=out_dir, realtime=realtime,
                                             stop_after=max_seconds, on_ready=on_ready, **kw)
            except BaseException as e:  # surfaced by stop()
                self.error = e
                self.ready.set()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()
        assert self.ready.wait(30), "the vehicle did not start"
        if self.error:
            raise self.error

    def stop(self):
        if self.thread.is_alive():
            self.master.request_stop("test finished")
            self.thread.join(15)
        if self.error:
            raise self.error
        return self.result


@contextmanager
def served(tmp_path, **kw):
    port = free_udp_port()
    v = Served([f"udpout:127.0.0.1:{port}"], tmp_path, **kw)
    v.port = port
    try:
        yield v
    finally:
        v.stop()


def wait_sim(bridge, seconds: float, timeout: float = 60.0) -> None:
    """Wait until the served vehicle's simulated time has advanced by `seconds` (bounded by
    `timeout` wall-clock seconds): a wait that means the same at any real-time factor."""
    end_t = bridge.snapshot.t + seconds
    end = time.monotonic() + timeout
    while bridge.snapshot.t < end_t:
        assert time.monotonic() < end, f"the vehicle did not reach t = {end_t:.2f} s"
        time.sleep(0.02)


class GCS:
    """A pymavlink ground station listening where the vehicle sends (udpin)."""

    def __init__(self, port: int, system=255, component=190, signing_key=None,
                 wait_heartbeat=True):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=system,
                                               source_component=component)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.mav = self.conn.mav
        self.pending: list = []
        if not wait_heartbeat:
            return
        hb = self.wait("HEARTBEAT", timeout=10)
        assert hb is not None, "no heartbeat from the vehicle"
        self.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _matches(self, m, types, cond):
        types = [types] if isinstance(types, str) else types
        return m.get_type() in types and (cond is None or cond(m))

    def wait(self, types, timeout=5.0, cond=None):
        """The first message of the given type(s) (that satisfies cond) within timeout;
        messages of other types read meanwhile are kept for later waits, in order."""
        for i, m in enumerate(self.pending):
            if self._matches(m, types, cond):
                del self.pending[: i + 1]
                return m
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=max(0.01, end - time.monotonic()))
            if m is None:
                continue
            if self._matches(m, types, cond):
                return m
            self.pending.append(m)
            del self.pending[:-5000]
        return None

    def collect(self, types, seconds):
        """Messages of the given type(s) arriving in the next seconds (fresh ones only)."""
        self.pending.clear()
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=max(0.01, end - time.monotonic()))
            if m is not None and self._matches(m, types, None):
                out.append(m)
        return out

    def command(self, cmd, *params, timeout=5.0):
        self.pending = [m for m in self.pending if m.get_type() != "COMMAND_ACK"]
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", timeout, cond=lambda m: m.command == cmd)

    def close(self):
        self.conn.close()


# ---- in-process ------------------------------------------------------------------------

class RecordingLink:
    """Stands in for a bridge Link: what the vehicle sends is kept (as message objects),
    frames are fed through the bridge's receiving path (``links.Reception.frame``)."""

    url = "recording"
    tlog = None
    verifier = None
    udp_server = False

    def __init__(self):
        self.decoder = mavutil.mavlink.MAVLink(None)
        self.lock = threading.Lock()
        self.sent: list = []

    def pump(self, on_frame, limit, quiet):
        return 0  # frames are fed by SteppedVehicle.step, in the master's thread

    def note_peer(self, addr):
        pass

    def signed_from(self, stamp):
        pass

    def send(self, msg):
        self.sent.append(msg)

    def close(self):
        pass


class _Gate(Observer):
    def __init__(self):
        self.jobs: queue.Queue = queue.Queue()
        self.done: queue.Queue = queue.Queue()
        self.frames = ()

    def on_step(self, master, k, t):
        job = self.jobs.get(timeout=120)
        if job is None:
            master.request_stop("test finished")
            self.frames = ()
            return
        self.frames = job


class _Feed(Observer):
    """Feeds the frames of the point just before the bridge handles its inbox."""

    def __init__(self, gate, bridge, link):
        self.gate, self.bridge, self.link = gate, bridge, link

    def on_step(self, master, k, t):
        for f in self.gate.frames:
            self.bridge.reception.frame(self.link, bytes(f), ("127.0.0.1", 14550))


class _Done(Observer):
    def __init__(self, gate, bridge):
        self.gate, self.bridge = gate, bridge

    def on_step(self, master, k, t):
        if k:  # the end of the job taken at the point before
            self.bridge.sync(t)  # what the bridge's on_step does first: snapshot, events
            self.gate.done.put(k)


class SteppedVehicle:
    """The served vehicle (hover.toml, on the ground, disarmed, as ``serve`` starts it)
    with no sockets: ``step(*frames)`` runs one communication point, the frames arriving
    at its start (the bridge queues what is for the vehicle, which applies it at the next
    point), and returns what the vehicle sent until the next point's exchange is over
    (the answers to the frames). The master runs unpaced
    in a thread; each point waits for the next ``step``."""

    def __init__(self, scenario="hover"):
        s = load(SCENARIOS / f"{scenario}.toml")
        s = s.model_copy(update={"initial": s.initial.model_copy(
            update={"z": 0.0, "theta": 0.0, "phi": 0.0}), "script": []})
        units, conns = s.build(vehicle=True)
        self.bridge = MavlinkBridge([])
        self.link = RecordingLink()
        self.gate = _Gate()
        self.master = Master(units, conns, step=s.simulation.T,
                             observers=[_Done(self.gate, self.bridge), self.gate,
                                        _Feed(self.gate, self.bridge, self.link), self.bridge])
        self.result = None
        self.error = None

        def run():
            try:
                self.result = self.master.run(None)
            except BaseException as e:  # an escaped exception: the vehicle is gone
                self.error = e
            finally:
                self.gate.done.put(None)

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        self.step()  # point 0: on_start has run
        self.bridge.links.append(self.link)  # broadcasts (STATUSTEXT, ...) are seen too

    @property
    def alive(self) -> bool:
        return self.thread.is_alive() and self.error is None

    def step(self, *frames, timeout=30.0) -> list:
        """One communication point; the messages the vehicle sent during it."""
        if not self.alive:
            raise RuntimeError(f"the vehicle is gone: {self.error!r}")
        self.link.sent = []
        self.gate.jobs.put(frames)
        k = self.gate.done.get(timeout=timeout)
        if k is None:
            raise RuntimeError(f"the vehicle stopped: {self.error!r}")
        return list(self.link.sent)

    def run_for(self, seconds: float) -> list:
        out = []
        for _ in range(int(round(seconds / self.master.T))):
            out += self.step()
        return out

    def close(self):
        if self.thread.is_alive():
            self.gate.jobs.put(None)
            self.thread.join(30)
