"""The co-simulated rotorcraft's MAVLink transport (system 1, component 1, MAVLink 2,
common dialect, PX4's conventions). The vehicle (cosim/vehicle.py) decides; the transport
speaks the protocols, a module each: links.py (links, reception, the .tlog), streams.py
(telemetry), param_protocol.py, mission_protocol.py, command_protocol.py, setpoints.py
(and the joystick), modes.py (PX4's custom modes), ftp.py; refusals.py answers refusals.

Three threads: a receiver reads every link, classifies each frame by its header (wire.py),
verifies signatures (signing.py), answers reads at once within a budget and queues the
rest per source (inbox.py); a sender keeps the heartbeat at 1 Hz of wall-clock time and
the telemetry streams at their rates, from a snapshot of the last communication point;
the master's thread handles the queued messages at each communication point
(:meth:`MavlinkBridge.on_step`), within a budget: what is for the vehicle is queued to it,
applied at the next communication point, then answered. Every numeric field a handler
uses is checked first (wire.refusal); a handler that fails all the same is contained.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.controller import Gains, Model, gains_from_mapping
from quadcosim.cosim.master import Master, Observer, RunResult
from quadcosim.cosim.params import ParamStore, specs
from quadcosim.cosim.vehicle import CommandResult

from . import command_protocol, mission_protocol, modes, param_protocol, refusals, setpoints, wire
from .bounded import LruDict, TokenBucket
from .ftp import on_message as ftp_message
from .inbox import Inbox
from .links import Link, Reception, TlogWriter, statustext_messages
from .streams import LANDED, STREAMS, Telemetry, event_messages

log = logging.getLogger(__name__)
_DEFAULT_GAINS = Gains(2.08, 2.08, 4.0, 4.0)  # the parameters of a controller not in Python

#: The inbox (inbox.py): sources with queued messages, and messages per source, at most
INBOX_SOURCES, LANE_SIZE = 16, 256
MAX_FAILURE_KINDS = 64  # kinds of contained failures logged (each once) at most
WARNINGS_PER_S, WARNINGS_BURST = 20, 100  # warning STATUSTEXTs (refusals) sent at most
STEP_BUDGET_MESSAGES, STEP_BUDGET_S = 400, 0.004  # handled at one point at most
VEHICLE_BUDGET = 100  # commands queued to the vehicle for one point at most
#: The receiver and the sender keep quiet from QUIET_BEFORE before a paced communication
#: point is due to QUIET_AFTER after: the master thread then wakes to a free interpreter
#: (under a flood the receiver would otherwise hold it); the kernel buffers meanwhile.
QUIET_BEFORE = QUIET_AFTER = 0.0015
DEFAULT_HOME = (49.4017, 2.7956, 0.0)  # Compiegne; altitude 0 m, so AMSL = height
NO_VEHICLE = "No vehicle in this run: the scenario's reference flies it"
SEVERITY = {"info": mavlink.MAV_SEVERITY_INFO, "warning": mavlink.MAV_SEVERITY_WARNING}

#: message type -> handler(bridge, link, msg)
DISPATCH = {
    "PARAM_REQUEST_LIST": param_protocol.on_request_list,
    "PARAM_REQUEST_READ": param_protocol.on_request_read,
    "PARAM_SET": param_protocol.on_set,
    "COMMAND_LONG": command_protocol.on_command,
    "COMMAND_INT": command_protocol.on_command,
    "SET_MODE": modes.on_set_mode,
    "MISSION_COUNT": mission_protocol.on_count,
    "MISSION_ITEM_INT": mission_protocol.on_item_int,
    "MISSION_ITEM": mission_protocol.on_item,
    "MISSION_REQUEST_LIST": mission_protocol.on_request_list,
    "MISSION_REQUEST_INT": mission_protocol.on_request_int,
    "MISSION_REQUEST": mission_protocol.on_request_int,
    "MISSION_CLEAR_ALL": mission_protocol.on_clear_all,
    "MISSION_SET_CURRENT": mission_protocol.on_set_current,
    "SET_POSITION_TARGET_LOCAL_NED": setpoints.on_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": setpoints.on_global_int,
    "MANUAL_CONTROL": setpoints.on_manual_control,
    "FILE_TRANSFER_PROTOCOL": ftp_message,
}


class MavlinkBridge(Observer):
    """Exposes a running co-simulation as a MAVLink vehicle on one or more links. The
    units are found by name: the plant (telemetry), the controller (its model, and its
    gains when there is no vehicle), and the vehicle, if the run has one (without one,
    the run streams telemetry and refuses what would fly it)."""

    def __init__(self, urls: list[str], *, home=DEFAULT_HOME, autopilot: str = "px4",
                 tlog: str | Path | None = None, signing_key: bytes | None = None,
                 plant: str = "plant", controller: str = "controller",
                 vehicle: str = "vehicle"):
        if autopilot not in ("px4", "generic"):
            raise ValueError(f"autopilot must be 'px4' or 'generic', got {autopilot!r}")
        self.urls = list(urls)
        self.home = tuple(home)  # the paper frame's origin: lat, lon [deg], alt AMSL [m]
        self.autopilot = (mavlink.MAV_AUTOPILOT_PX4 if autopilot == "px4"
                          else mavlink.MAV_AUTOPILOT_GENERIC)
        self.tlog_path = Path(tlog) if tlog else None
        self.signing_key = signing_key
        self.unit_names = (plant, controller, vehicle)
        self.counters: Counter = Counter()
        self.links: list[Link] = []
        self.inbox = Inbox(INBOX_SOURCES, LANE_SIZE)
        self._failures = LruDict(MAX_FAILURE_KINDS)  # contained failures, logged once each
        self._warnings = TokenBucket(WARNINGS_PER_S, WARNINGS_BURST)
        self.intervals = dict(STREAMS)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._text_id = 0
        self.statustexts: list[str] = []  # the latest texts (bounded, see statustext)
        self.after_ack: list = []
        self.mission_upload: dict | None = None
        self.mission_raw: dict | None = None  # mission type -> (the vehicle's, as uploaded)
        self.mission_made: dict = {}  # mission type -> (plan, home, items): see stored()
        self.gcs_seen = False

    # ---- observer hooks ------------------------------------------------------------
    def on_start(self, master: Master) -> None:
        self.master = master
        plant, controller, vehicle = self.unit_names
        self.plant, self.controller = master.by_name[plant], master.by_name[controller]
        self.vehicle = master.by_name.get(vehicle)
        gains = getattr(self.controller, "gains", None)  # a controller FMU has none here
        self.params = self.vehicle.params if self.vehicle is not None else ParamStore(
            specs((gains or _DEFAULT_GAINS).as_mapping()), lambda g: gains_from_mapping(g).check())
        model = getattr(self.controller, "model", None) or Model()
        self.telemetry = Telemetry(self.home, self.autopilot, model.w_max,
                                   4 * model.k * model.w_max ** 2)
        self.tlog = TlogWriter(self.tlog_path) if self.tlog_path else None
        for url in self.urls:
            self.links.append(Link(url, self.tlog, self.signing_key, self.counters))
        self.reception = Reception(self)
        self.telemetry.update(0.0, self.plant, self.controller, self.vehicle)
        self.statustext("quadcosim vehicle ready", mavlink.MAV_SEVERITY_INFO)

    def on_step(self, master: Master, k: int, t: float) -> None:
        """Forward what the vehicle reported, then handle queued messages within a budget
        of count and time, so that a flood cannot hold the master past its deadline."""
        self.sync(t)
        if not self._threads:  # from the first point on: the snapshot is the vehicle's
            for target in (self._receiver, self._sender):
                th = threading.Thread(target=target, daemon=True, name=target.__name__)
                th.start()
                self._threads.append(th)
        if self.gcs_seen and self.vehicle is not None:
            self.gcs_seen = False
            self.vehicle.submit("heartbeat")
        end = time.perf_counter() + STEP_BUDGET_S
        vehicle = self.vehicle
        for _ in range(STEP_BUDGET_MESSAGES):
            if vehicle is not None and vehicle.pending >= VEHICLE_BUDGET:
                break  # the rest waits in the inbox (round robin: every source has a turn)
            item = self.inbox.get()
            if item is None:
                break
            link, msg, raw = item
            if raw:  # a stream slot's frame, decoded now
                msg = self.reception.decode_late(link, msg)
                if msg is None:
                    continue
            self.handle(link, msg)
            if time.perf_counter() > end:
                self.counters["budget_exhausted"] += 1
                break

    def on_stop(self, master: Master, result: RunResult) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        for link in self.links:
            link.close()
        if self.tlog is not None:
            self.tlog.close()

    # ---- the vehicle ---------------------------------------------------------------
    def to_vehicle(self, command: str, args: dict, on_result=None) -> None:
        """Queue a command to the vehicle (applied at the next communication point); its
        texts go out before ``on_result`` answers the requester."""
        def done(result: CommandResult) -> None:
            self.forward()
            if on_result is not None:
                on_result(result)

        if self.vehicle is not None:
            self.vehicle.submit(command, done, **args)
            return
        if command not in ("setpoint", "manual_control"):  # streams: not told
            self.statustext(NO_VEHICLE, mavlink.MAV_SEVERITY_WARNING)
        done(CommandResult(False, NO_VEHICLE))

    def forward(self) -> None:
        """The vehicle's events on the wire: texts, items reached, the current item, the
        mode."""
        events = self.vehicle.events if self.vehicle is not None else ()
        while events:
            e = events.popleft()
            if e.kind == "text":
                self.statustext(e.text, SEVERITY[e.severity])
            else:  # items reached, the current item, CURRENT_MODE on a mode change
                for m in event_messages(e):
                    self.broadcast(m)

    def sync(self, t: float) -> None:
        """The snapshot of this point, and the vehicle's events on the wire."""
        self.telemetry.update(t, self.plant, self.controller, self.vehicle)
        self.forward()

    snapshot = property(lambda self: self.telemetry.snapshot)

    # the vehicle's state now (as the snapshot will have it)
    mode = property(lambda self: self.vehicle.mode.value if self.vehicle else "hold")
    armed = property(lambda self: self.vehicle.armed if self.vehicle else self.snapshot.armed)
    landed = property(lambda self: LANDED[self.vehicle.landed] if self.vehicle else
                      self.snapshot.landed)
    mission = property(lambda self: self.vehicle.mission if self.vehicle else [])
    takeoff_alt = property(lambda self: self.vehicle.takeoff_alt if self.vehicle else None)

    # ---- sending -------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def statustext(self, text: str, severity=mavlink.MAV_SEVERITY_INFO) -> None:
        """A STATUSTEXT (in chunks if longer than 50 bytes). Warnings (refusals) go out
        at most WARNINGS_PER_S a second (beyond: kept in ``statustexts``, counted)."""
        self.statustexts.append(text)
        if len(self.statustexts) > 4000:  # a flood of refusals must not grow it forever
            del self.statustexts[:2000]
        if severity <= mavlink.MAV_SEVERITY_WARNING and not self._warnings.take():
            self.counters["statustext_suppressed"] += 1
            return
        self._text_id = self._text_id % 65535 + 1
        for msg in statustext_messages(text, severity, self._text_id):
            self.broadcast(msg)

    # ---- threads -------------------------------------------------------------------
    def quiet(self) -> None:
        """Sleep through the quiet window around the master's next point, if in it."""
        due = getattr(self.master, "next_due", None)
        if due is None:
            return
        now = time.perf_counter()
        if due - QUIET_BEFORE <= now < due + QUIET_AFTER:
            time.sleep(due + QUIET_AFTER - now)

    def _receiver(self) -> None:
        while not self._stop.is_set():
            idle = True
            for link in self.links:
                try:  # bounded per pass, so that one flooding link cannot starve the others
                    if link.pump(self.reception.frame, 2000, self.quiet):
                        idle = False
                except Exception as e:
                    self.contained("receive", e)
            if idle:
                self._stop.wait(0.002)

    def _sender(self) -> None:
        next_hb = time.monotonic()
        last: dict[str, float] = {}
        while not self._stop.is_set():
            self.quiet()
            now = time.monotonic()
            if now >= next_hb:
                self.broadcast(self.telemetry.heartbeat())
                next_hb += 1.0
                if next_hb < now:
                    next_hb = now + 1.0
            for name, interval in list(self.intervals.items()):
                if interval and interval > 0 and now - last.get(name, -1e9) >= interval:
                    # keep the schedule (no drift from the polling delay), without bursts
                    last[name] = max(last.get(name, -1e9) + interval, now - interval)
                    for msg in self.telemetry.messages(name):
                        self.broadcast(msg)
            self._stop.wait(0.005)

    # ---- handling ------------------------------------------------------------------
    def handle(self, link: Link, msg) -> None:
        """Check the fields a handler uses (wire.refusal), then run it; contain failures."""
        mtype = msg.get_type()
        handler = DISPATCH.get(mtype)
        if handler is None:
            return
        try:
            refused = wire.refusal(msg)
            if refused is not None:
                refusals.refuse(self, link, msg, refused)
                return
            handler(self, link, msg)
        except Exception as e:
            self.contained(mtype, e)
            refusals.answer_failure(self, link, msg)

    def contained(self, kind: str, e: BaseException) -> None:
        """Count a failure; log it the first time its kind (where, exception type) occurs."""
        key = f"{kind}:{type(e).__name__}"
        self.counters["failures"] += 1
        if key in self._failures:
            self._failures[key] += 1
            return
        self._failures[key] = 1
        log.error("contained failure in %s (logged once): %r", kind, e, exc_info=e)
