"""The vehicle: a commander and a navigator, as one co-simulation unit.

The **commander** owns arming, the flight mode, the landed state (its landing detector)
and the failsafes (joystick loss, data link loss, geofence breach, each with the action
its parameter selects). The **navigator** turns the mode into a setpoint: hold, takeoff,
land, return to launch, reposition (go to), offboard setpoints, and the mission executive
(a straight leg to each item at its speed, the next once within its acceptance radius and
after its loiter time).

The unit's outputs are the controller's reference (position, yaw and reference velocity,
as ``x_ref ... vz_ref``) and its section 4.1 inputs: ``armed``, the mode of each control
input (1 manual, 0 automatic) and the manual values. Its inputs are the plant's position,
yaw and velocity. It is a feedthrough unit: at each communication point it first applies
the commands queued since the last one (:meth:`VehicleUnit.submit`, thread-safe), then
runs its logic on the state of that point, then sets its outputs, which the controller
samples at the same point. So every change, whoever asked for it (a scenario's script, a
MAVLink ground station, a test), takes effect at one communication point, and nothing
else writes the reference or the controller's arm, mode and manual inputs.

Everything here is in the paper's frame (z up, metres, radians, seconds of simulated
time); the transports (``quadcosim.mavlink_bridge``) convert at their wire.
"""

from __future__ import annotations

import inspect
import math
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, fields
from enum import Enum

from .controller import AXES
from .params import (
    ACTION_HOLD,
    ACTION_LAND,
    ACTION_NONE,
    ACTION_RETURN,
    ACTION_WARN,
    GAIN_KEYS,
    LINK_ACTIONS,
    ParamStore,
)
from .reference import Hold, Waypoints

#: Positions the vehicle accepts: within this horizontal distance of the origin [m] ...
MAX_RANGE = 1000.0
#: ... and at most this high [m]
MAX_ALT = 100.0
#: Takeoff altitudes [m] above home
TAKEOFF_MIN, TAKEOFF_MAX = 0.05, 20.0
#: The landing detector: below this height [m] and slower than this vertically [m/s] ...
GROUND_Z, GROUND_VZ = 0.01, 0.05
#: ... for COM_DISARM_LAND (then disarmed), or, if that is 0 or less, this long [s]
LAND_DETECT_S = 1.0
#: The battery's levels by index (Vehicle._battery_level_now): none, then BAT_LOW_THR,
#: BAT_CRIT_THR, BAT_EMERGEN_THR passed
BATTERY_LEVELS = ("fine", "low", "critical", "emergency")
#: A takeoff (and the climb of a return) is complete within this of its altitude [m]
ALT_REACHED = 0.05
#: A return descends once above home and slower than this horizontally [m/s]
SETTLED_SPEED = 0.05
#: How fast the vehicle descends to land at most [m/s]
LAND_SPEED_MAX = 0.3
#: Headings the vehicle takes, at most this far from 0 [rad]
MAX_YAW = 100.0
#: Orbit radii [m]
ORBIT_RADIUS = (0.1, 100.0)
#: The command log keeps this many entries (the rest are counted)
LOG_SIZE = 2000
#: Geofence circles' radii [m] at most
FENCE_RADIUS_MAX = 2 * MAX_RANGE
#: RTL_TYPE: return to the closest of home and the rally points, or to the closest rally
#: point (home if there is none)
RTL_CLOSEST, RTL_RALLY = 0, 1
#: GF_ACTION's actions by name (a run's report and [expect] fence_action)
FENCE_ACTIONS = {ACTION_NONE: "none", ACTION_WARN: "warning", ACTION_HOLD: "hold",
                 ACTION_RETURN: "return", ACTION_LAND: "land"}


class FlightMode(Enum):
    """The flight modes (PX4's, by name)."""

    MANUAL = "manual"
    STABILIZED = "stabilized"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    OFFBOARD = "offboard"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    RTL = "rtl"
    LAND = "land"
    ORBIT = "orbit"


#: Modes in which the joystick flies the axes that QC_MAN_* select
MANUAL_MODES = frozenset({FlightMode.MANUAL, FlightMode.STABILIZED, FlightMode.ALTCTL})
#: Modes the vehicle flies by itself (PX4's auto modes)
AUTO_MODES = frozenset({FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.MISSION,
                        FlightMode.RTL, FlightMode.LAND, FlightMode.ORBIT})


class LandedState(Enum):
    ON_GROUND = "on_ground"
    TAKEOFF = "takeoff"
    IN_AIR = "in_air"
    LANDING = "landing"


class ItemKind(Enum):
    WAYPOINT = "waypoint"  # fly there (and loiter, if the item says so)
    TAKEOFF = "takeoff"  # climb to z; x, y None: where the vehicle is
    LAND = "land"  # fly to x, y, then land there and disarm
    SPEED = "speed"  # set the mission speed (None: no change; no position): done at once


@dataclass(frozen=True)
class MissionItem:
    """One mission item, in the paper's frame.

    ``loiter`` [s] is how long the vehicle stays within the acceptance radius before the
    next item; ``acceptance_radius`` [m] (None: QC_ACC_RAD); ``speed`` [m/s] of the leg
    to this item (None: the mission speed, QC_MIS_SPEED); ``yaw`` [rad] flown on the leg
    and held at the item (None: the heading at the leg's start).
    """

    x: float | None = None
    y: float | None = None
    z: float = 0.0
    kind: ItemKind = ItemKind.WAYPOINT
    loiter: float = 0.0
    acceptance_radius: float | None = None
    speed: float | None = None
    yaw: float | None = None

    def problem(self) -> str | None:
        """Why the vehicle would refuse the item, or None."""
        if self.kind is ItemKind.SPEED:  # no speed: no change
            if self.speed is not None and not (math.isfinite(self.speed)
                                               and 0.01 <= self.speed <= 5.0):
                return f"speed = {self.speed:g} is outside [0.01, 5]"
            return None
        for name in ("x", "y"):
            v = getattr(self, name)
            if v is None and self.kind is not ItemKind.TAKEOFF:
                return f"{name} is missing"
            if v is not None and not math.isfinite(v):
                return f"{name} = {v} is not finite"
        if not math.isfinite(self.z):
            return f"z = {self.z} is not finite"
        if math.hypot(self.x or 0.0, self.y or 0.0) > MAX_RANGE:
            return f"position out of range (more than {MAX_RANGE:g} m away)"
        if not -0.01 <= self.z <= MAX_ALT:
            return f"z = {self.z:g} is outside [0, {MAX_ALT:g}] m"
        for name, lo, hi in (("loiter", 0.0, 3600.0), ("acceptance_radius", 0.01, 10.0),
                             ("speed", 0.01, 5.0)):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and lo <= v <= hi):
                return f"{name} = {v:g} is outside [{lo:g}, {hi:g}]"
        if self.yaw is not None and not abs(self.yaw) <= MAX_YAW:  # NaN fails too
            return f"yaw = {self.yaw:g} is outside [-{MAX_YAW:g}, {MAX_YAW:g}] rad"
        return None


@dataclass(frozen=True)
class CommandResult:
    """What became of a command: accepted, or refused with the reason (the text that a
    ground station is told)."""

    accepted: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.accepted


OK = CommandResult(True)


def denied(reason: str) -> CommandResult:
    return CommandResult(False, reason)


@dataclass(frozen=True)
class FenceZone:
    """A geofence zone in the paper's frame: a polygon (``vertices``, (x, y) [m], at least
    three, not self-intersecting) or a circle (``center`` (x, y) and ``radius`` [m]). An
    inclusion zone is where the vehicle may fly, an exclusion zone where it may not."""

    inclusion: bool
    vertices: tuple[tuple[float, float], ...] = ()
    center: tuple[float, float] | None = None
    radius: float = 0.0

    @property
    def is_circle(self) -> bool:
        return self.center is not None

    def contains(self, x: float, y: float) -> bool:
        """Whether (x, y) is inside: a circle strictly within its radius, a polygon by the
        crossing-number test (PNPOLY, as PX4's geofence does it)."""
        if self.center is not None:
            cx, cy = self.center
            return (x - cx) ** 2 + (y - cy) ** 2 < self.radius ** 2
        inside = False
        v = self.vertices
        xj, yj = v[-1]
        for xi, yi in v:
            if (yi > y) != (yj > y) and x < (xj - xi) * (y - yi) / (yj - yi) + xi:
                inside = not inside
            xj, yj = xi, yi
        return inside

    def problem(self) -> str | None:
        """Why the vehicle would refuse the zone, or None."""
        if self.center is not None:
            if self.vertices:
                return "a zone is a polygon or a circle, not both"
            if not all(math.isfinite(c) for c in self.center):
                return "circle centre not finite"
            if math.hypot(*self.center) > MAX_RANGE:
                return f"circle centre more than {MAX_RANGE:g} m away"
            if not (math.isfinite(self.radius) and 0 < self.radius <= FENCE_RADIUS_MAX):
                return f"circle radius {self.radius:g} m outside (0, {FENCE_RADIUS_MAX:g}]"
            return None
        if len(self.vertices) < 3:
            return f"a polygon needs at least 3 vertices, got {len(self.vertices)}"
        for i, (x, y) in enumerate(self.vertices):
            if not (math.isfinite(x) and math.isfinite(y)):
                return f"vertex {i} not finite"
            if math.hypot(x, y) > MAX_RANGE:
                return f"vertex {i} more than {MAX_RANGE:g} m away"
        return None


@dataclass(frozen=True)
class Fence:
    """The geofence: its zones, and the fence return point (kept and reported, not flown
    to: PX4 stores it and does not use it either)."""

    zones: tuple[FenceZone, ...] = ()
    return_point: tuple[float, float, float] | None = None

    def inside(self, x: float, y: float) -> bool:
        """Inside every inclusion zone and outside every exclusion zone (PX4's
        Geofence::isInsidePolygonOrCircle; no zones: anywhere)."""
        return all(z.contains(x, y) is z.inclusion for z in self.zones)

    def problem(self) -> str | None:
        for i, z in enumerate(self.zones):
            why = z.problem() if isinstance(z, FenceZone) else "not a fence zone"
            if why:
                return f"zone {i}: {why}"
        r = self.return_point
        if r is not None and not (all(math.isfinite(c) for c in r)
                                  and math.hypot(r[0], r[1]) <= MAX_RANGE):
            return "return point not finite or out of range"
        return None


def rally_points(points) -> list[tuple[float, ...]]:
    """Rally points as tuples of floats (TypeError or ValueError where a coordinate is not
    a number); :func:`rally_problem` then says whether the vehicle takes them."""
    return [tuple(float(c) for c in p) for p in points]


def rally_problem(points) -> str | None:
    """Why the vehicle would refuse rally points ((x, y, z) [m]), or None."""
    for i, p in enumerate(points):
        if len(p) != 3 or not all(isinstance(c, int | float) and math.isfinite(c) for c in p):
            return f"rally point {i}: not three finite numbers"
        if math.hypot(p[0], p[1]) > MAX_RANGE or not 0.0 <= p[2] <= MAX_ALT:
            return f"rally point {i}: out of range"
    return None


@dataclass
class Pending:
    """A submitted command; ``result`` (and ``t``) once applied."""

    command: str
    args: dict
    on_result: Callable[[CommandResult], None] | None = None
    result: CommandResult | None = None
    t: float | None = None


@dataclass(frozen=True)
class Event:
    """Something the vehicle reports: ``kind`` "text" (``text``, ``severity`` "info" or
    "warning"), "reached" (mission item ``seq``), "current" (the item now flown, ``seq``)
    or "mode" (the new flight mode, in ``text``)."""

    t: float
    kind: str
    text: str = ""
    severity: str = "info"
    seq: int = -1


#: Commands: name -> (method, whether it goes into the command log). Setpoint streams,
#: the joystick and heartbeats arrive many times a second and are not logged.
COMMANDS = ("arm", "disarm", "takeoff", "land", "rtl", "hold", "goto", "mission", "mode",
            "set_mission", "clear_mission", "set_current", "setpoint", "manual_control",
            "axes", "param", "speed", "heartbeat", "orbit", "set_home", "set_fence",
            "clear_fence", "set_rally", "clear_rally")
UNLOGGED = frozenset({"setpoint", "manual_control", "heartbeat"})


class VehicleUnit:
    """The vehicle as a feedthrough co-simulation unit (see the module's docstring).

    Parameters
    ----------
    params : the parameter store (shared with the transports)
    hover_thrust : the controller's model's m g [N]: mid-stick throttle
    armed : armed at the start (a vehicle that starts flying)
    hold : the point (x, y, z, psi) held at the start; None: where the vehicle is
    modes, manual : the start values of the controller's section 4.1 inputs
    mission : a stored mission (flown on the "mission" command)
    fence : the geofence's zones (with GF_MAX_HOR_DIST, GF_MAX_VER_DIST)
    rally : rally points (x, y, z) [m], where a return may land (RTL_TYPE)
    on_gains : called with the gains (flat names) when a gain parameter is set
    """

    feedthrough = True
    INPUTS = ("x", "y", "z", "psi", "vx", "vy", "vz")
    OUTPUTS = ("x_ref", "y_ref", "z_ref", "psi_ref", "vx_ref", "vy_ref", "vz_ref",
               "armed", "mode_throttle", "mode_yaw", "mode_pitch", "mode_roll",
               "manual_throttle", "manual_yaw", "manual_pitch", "manual_roll",
               "flight_mode", "landed_state", "mission_seq")
    #: the outputs that the controller takes (the rest describe the vehicle's state)
    CONTROL = OUTPUTS[:16]

    def __init__(self, params: ParamStore, *, hover_thrust: float, armed: bool = False,
                 hold: tuple[float, float, float, float] | None = None,
                 modes: Mapping[str, str] | None = None,
                 manual: Mapping[str, float] | None = None,
                 mission: Iterable[MissionItem] = (),
                 fence: Fence = Fence(),
                 rally: Iterable[tuple[float, float, float]] = (),
                 on_gains: Callable[[dict[str, float]], None] | None = None,
                 name: str = "vehicle"):
        self.name = name
        self.params = params
        self.hover_thrust = hover_thrust
        self.on_gains = on_gains
        self._start_armed = armed
        self._start_hold = hold
        self._start_modes = {a: (modes or {}).get(a, "auto") == "manual" for a in AXES}
        self._start_manual = {a: float((manual or {}).get(a, 0.0)) for a in AXES}
        self._initial_mission = list(mission)
        for i, item in enumerate(self._initial_mission):
            why = item.problem()
            if why:
                raise ValueError(f"mission item {i}: {why}")
        self._initial_fence = fence
        self._initial_rally = rally_points(rally)
        why = fence.problem() or rally_problem(self._initial_rally)
        if why:
            raise ValueError(why)
        self.inputs = [0.0] * len(self.INPUTS)
        self.outputs = [0.0] * len(self.OUTPUTS)
        self._pending: deque[Pending] = deque()
        #: what the vehicle reports (texts, items reached, ...), drained by transports;
        #: bounded: a transport that never drains it loses the oldest
        self.events: deque[Event] = deque(maxlen=4000)
        self._reset()

    # ---- the unit ------------------------------------------------------------------
    def _reset(self) -> None:
        self.events.clear()
        self.t = 0.0
        self.armed = self._start_armed
        self.mode = FlightMode.HOLD
        self.landed = LandedState.ON_GROUND
        self.home = (0.0, 0.0, 0.0)
        self.axis_manual = dict(self._start_modes)
        self.manual_values = dict(self._start_manual)
        self.mission: list[MissionItem] = list(self._initial_mission)
        self.mission_current = 0
        self.mission_speed: float | None = None  # a SPEED item's speed (None: QC_MIS_SPEED)
        self.takeoff_alt: float | None = None
        self.takeoff_yaw: float | None = None
        self._ref: Callable[[float], tuple] = Hold(0.0, 0.0, 0.0, 0.0)
        self._target: tuple[float, float, float] | None = None  # the leg's end
        self._loiter_until: float | None = None
        self._ground_since: float | None = None
        self._rtl_phase: str | None = None  # "climb", "return", "land"
        self._orbit: tuple | None = None  # centre x, y, z, radius, rate, start angle
        self.stick = {"x": 0.0, "y": 0.0, "z": 500.0, "r": 0.0, "t": None}
        self._link_t: float | None = None  # the last ground station heartbeat
        self._link_lost = False
        self._fence_breached = False
        #: every geofence breach (the first LOG_SIZE): {"t", "action"}
        self.fence_breaches: list[dict] = []
        self.fence: Fence = self._initial_fence
        self.rally: list[tuple[float, float, float]] = list(self._initial_rally)
        self._rtl_dest: tuple[float, float] = (0.0, 0.0)  # where a return lands
        #: the simulated battery: the fraction left, and the worst level reached (0 fine,
        #: 1 low, 2 critical, 3 emergency)
        self.battery = 1.0
        self._battery_level = 0
        self._battery_t: float | None = None
        self._started = False
        #: every logged command: {"t", "command", "args", "accepted", "reason"}
        self.log: list[dict] = []
        self.log_dropped = 0
        #: every text the vehicle sent (the first LOG_SIZE): {"t", "text", "severity"}
        self.texts: list[dict] = []
        #: mission items reached: [(seq, t)]
        self.reached: list[tuple[int, float]] = []
        self.counters: dict[str, int] = {}

    def setup(self, t0: float) -> None:
        self._reset()
        self.t = t0
        if self._start_hold is not None:
            self._ref = Hold(*self._start_hold)
        self._write(t0)

    def evaluate(self, k: int, t: float) -> None:
        self.t = t
        if not self._started:
            self._start()
        pending = self._pending
        while pending:
            self._apply(pending.popleft())
        self._logic(t)
        self._write(t)

    def terminate(self) -> None:
        pass

    def _start(self) -> None:
        """At the first point: the state the plant starts in."""
        self._started = True
        x, y, z, psi = self.inputs[:4]
        self.home = (x, y, 0.0)
        self.landed = LandedState.IN_AIR if z > GROUND_Z else LandedState.ON_GROUND
        if self._start_hold is None:
            self._ref = Hold(x, y, z, psi)

    def _write(self, t: float) -> None:
        o = self.outputs
        o[0:7] = self._ref(t)
        o[7] = 1.0 if self.armed else 0.0
        am, mv = self.axis_manual, self.manual_values
        o[8:12] = (float(am["throttle"]), float(am["yaw"]), float(am["pitch"]),
                   float(am["roll"]))
        o[12:16] = (mv["throttle"], mv["yaw"], mv["pitch"], mv["roll"])
        o[16] = float(_MODE_INDEX[self.mode])
        o[17] = float(_LANDED_INDEX[self.landed])
        o[18] = float(self.mission_current)

    # ---- the state as the vehicle sees it --------------------------------------------
    @property
    def position(self) -> tuple[float, float, float]:
        return self.inputs[0], self.inputs[1], self.inputs[2]

    @property
    def psi(self) -> float:
        return self.inputs[3]

    @property
    def trajectory(self) -> Callable[[float], tuple]:
        """What the navigator flies now: t -> (x, y, z, psi, vx, vy, vz)."""
        return self._ref

    @property
    def orbit(self) -> tuple[float, float, float, float, bool] | None:
        """The circle flown in orbit mode: centre x, y, z [m], radius [m], clockwise seen
        from above; None in any other mode."""
        if self.mode is not FlightMode.ORBIT or self._orbit is None:
            return None
        cx, cy, cz, r, w, _ = self._orbit
        return cx, cy, cz, r, w < 0  # the paper's z is up: a negative rate is clockwise

    @property
    def reference(self) -> tuple:
        """The reference now: (x, y, z, psi, vx, vy, vz)."""
        return tuple(self.outputs[0:7])

    # ---- commands --------------------------------------------------------------------
    def submit(self, command: str, on_result: Callable[[CommandResult], None] | None = None,
               **args) -> Pending:
        """Queue a command (thread-safe); it is applied at the next communication point,
        before the vehicle's logic runs there. ``on_result`` is then called (in the
        master's thread) with the :class:`CommandResult`, which ``Pending.result`` also
        holds. Commands and their arguments:

        - ``arm(force=False)``, ``disarm(force=False)``: arming on the ground only (and,
          in a manual mode with the joystick's throttle, with the stick low); disarming
          on the ground only; ``force`` does either anywhere;
        - ``takeoff(altitude=None, yaw=None)``: climb to altitude [m] above home
          (None: MIS_TAKEOFF_ALT), then hold; accepted disarmed (it climbs once armed);
        - ``land()``, ``rtl()``, ``hold()``;
        - ``goto(x=None, y=None, z=None, psi=None)``: fly a straight leg there at
          QC_MIS_SPEED and hold; a coordinate left None keeps the current one;
        - ``mission(first=None)``: fly the stored mission from item ``first`` (or the
          current item); ``set_mission(items)``, ``clear_mission()``, ``set_current(seq)``;
        - ``mode(mode)``: a :class:`FlightMode` or its name;
        - ``setpoint(x, y, z, psi=None)``: the offboard setpoint (offboard mode only);
        - ``manual_control(x, y, z, r)``: the joystick, -1000..1000 (z: throttle 0..1000);
        - ``axes(modes={}, manual={})``: section 4.1's switches, by axis;
        - ``orbit(x=None, y=None, z=None, radius=1.0, speed=None, clockwise=True)``: fly
          to the circle around (x, y) at height z (None: here), then round it at speed
          (None: QC_MIS_SPEED), clockwise seen from above unless told otherwise;
        - ``set_home(x=None, y=None)``: home (where a return lands) moves there (None: here);
        - ``set_fence(fence)`` (a :class:`Fence`), ``clear_fence()``; ``set_rally(points)``
          ((x, y, z) each), ``clear_rally()``;
        - ``param(name, value)``, ``speed(speed)``, ``heartbeat()`` (of a ground station).
        """
        if command not in COMMANDS:
            raise ValueError(f"unknown vehicle command {command!r}; commands: "
                             f"{', '.join(COMMANDS)}")
        p = Pending(command, args, on_result)
        self._pending.append(p)
        return p

    @property
    def pending(self) -> int:
        """How many submitted commands wait for the next communication point."""
        return len(self._pending)

    def _apply(self, p: Pending) -> None:
        try:
            _SIGNATURES[p.command].bind(self, **p.args)
        except TypeError as e:  # wrong or missing arguments
            result = denied(f"{p.command}: {e}")
        else:
            result = getattr(self, f"_cmd_{p.command}")(**p.args)
        p.result, p.t = result, self.t
        if p.command not in UNLOGGED:
            if len(self.log) < LOG_SIZE:
                self.log.append({"t": self.t, "command": p.command,
                                 "args": {k: _plain(v) for k, v in p.args.items()},
                                 "accepted": result.accepted, "reason": result.reason})
            else:
                self.log_dropped += 1
        if not result.accepted and result.reason and p.command not in UNLOGGED:
            self._text(result.reason, "warning")
        if p.on_result is not None:
            p.on_result(result)

    def _count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    def _text(self, text: str, severity: str = "info") -> None:
        self.events.append(Event(self.t, "text", text, severity))
        if len(self.texts) < LOG_SIZE:
            self.texts.append({"t": self.t, "text": text, "severity": severity})

    # arming
    def _cmd_arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return OK
        if self.landed is not LandedState.ON_GROUND and not force:
            return denied("Arming denied: not on the ground")
        if self.mode in MANUAL_MODES and self.stick["z"] > 100 and \
                self.params.values["QC_MAN_THR"]:
            return denied("Arming denied: throttle not low")
        if self.params.values["GF_ACTION"] != ACTION_NONE and \
                not self.fence.inside(*self.position[:2]):
            return denied("Arming denied: vehicle outside geofence")  # as PX4
        battery = self.battery_refusal()
        if battery is not None:
            return denied(f"Arming denied: {battery}")
        self.armed = True
        x, y, z = self.position
        if self.landed is LandedState.ON_GROUND:
            self.home = (x, y, 0.0)  # home is where the vehicle arms (as PX4 sets it)
            self._hold_here(0.0)
        else:
            self._hold_here()
        self._text("Armed")
        if self.mode is FlightMode.TAKEOFF:
            self._start_takeoff()
        return OK

    def _cmd_disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return OK
        if self.landed is not LandedState.ON_GROUND and not force:
            return denied("Disarming denied: in the air")
        self._disarm("Disarmed")
        return OK

    def _disarm(self, text: str) -> None:
        self.armed = False
        self._ground_since = None
        self._text(text)

    # navigation commands
    def _cmd_takeoff(self, altitude: float | None = None, yaw: float | None = None) \
            -> CommandResult:
        if altitude is None:
            altitude = self.params.values["MIS_TAKEOFF_ALT"]
        elif not math.isfinite(altitude):
            return denied("Takeoff denied: altitude not finite")
        if not TAKEOFF_MIN <= altitude <= TAKEOFF_MAX:
            return denied(f"Takeoff denied: altitude {altitude:.2f} m")
        if yaw is not None and not math.isfinite(yaw):
            return denied("Takeoff denied: yaw not finite")
        if yaw is not None and abs(yaw) > MAX_YAW:
            return denied("Takeoff denied: yaw out of range")
        self.takeoff_alt, self.takeoff_yaw = altitude, yaw
        self._enter(FlightMode.TAKEOFF)
        self._start_takeoff()
        return OK

    def _cmd_land(self) -> CommandResult:
        if not self.armed:
            return denied("Land denied: not armed")
        self._set_mode(FlightMode.LAND)
        return OK

    def _cmd_rtl(self) -> CommandResult:
        if not self.armed:
            return denied("Return denied: not armed")
        if self.landed is LandedState.ON_GROUND:
            return denied("Return denied: landed")
        self._set_mode(FlightMode.RTL)
        return OK

    def _cmd_hold(self) -> CommandResult:
        """Hold here (also in hold mode, flying a leg to a go-to point: it stops)."""
        if self.mode is FlightMode.HOLD:
            self._hold_here()
        self._set_mode(FlightMode.HOLD)
        return OK

    def _cmd_goto(self, x: float | None = None, y: float | None = None,
                  z: float | None = None, psi: float | None = None) -> CommandResult:
        if not all(v is None or math.isfinite(v) for v in (x, y, z, psi)):
            return denied("Reposition denied: position not finite")
        if not self.armed:
            return denied("Reposition denied: not armed")
        sx, sy, sz = self.position
        x = sx if x is None else x
        y = sy if y is None else y
        z = sz if z is None else z
        if math.hypot(x, y) > MAX_RANGE or not 0.05 <= z <= MAX_ALT or \
                (psi is not None and abs(psi) > MAX_YAW):
            return denied("Reposition denied: out of range")
        self._enter(FlightMode.HOLD)
        self._leg((x, y, z), self.params.values["QC_MIS_SPEED"],
                  self.psi if psi is None else psi)
        return OK

    def _cmd_mode(self, mode: FlightMode | str) -> CommandResult:
        try:
            mode = FlightMode(mode)
        except ValueError:
            return denied(f"Unknown mode {mode!r}")
        command = {FlightMode.MISSION: self._cmd_mission, FlightMode.TAKEOFF: self._cmd_takeoff,
                   FlightMode.LAND: self._cmd_land, FlightMode.RTL: self._cmd_rtl,
                   FlightMode.HOLD: self._cmd_hold, FlightMode.ORBIT: self._cmd_orbit}.get(mode)
        if command is not None:  # a mode that starts a task: that task's command
            return command()
        self._set_mode(mode)
        return OK

    # missions
    def _cmd_mission(self, first: int | None = None) -> CommandResult:
        if not self.mission:
            return denied("Mission denied: no mission")
        if not self.armed:
            return denied("Mission denied: not armed")
        if first is not None and 0 <= first < len(self.mission):
            self.mission_current = first
        self._enter(FlightMode.HOLD)
        self._set_mode(FlightMode.MISSION)
        return OK

    def _cmd_set_mission(self, items: Iterable[MissionItem]) -> CommandResult:
        items = list(items)
        for i, item in enumerate(items):
            why = item.problem() if isinstance(item, MissionItem) else "not a mission item"
            if why:
                return denied(f"Mission rejected: item {i}: {why}")
        self.mission = items
        self.mission_current = 0
        self.mission_speed = None
        if self.mode is FlightMode.MISSION:
            self._start_mission()
        return OK

    def _cmd_clear_mission(self) -> CommandResult:
        self.mission = []
        self.mission_current = 0
        if self.mode is FlightMode.MISSION:
            self._set_mode(FlightMode.HOLD)
        return OK

    def _cmd_set_current(self, seq: int) -> CommandResult:
        if not 0 <= seq < len(self.mission):
            self._event("current", self.mission_current)
            return denied(f"Mission item {seq} does not exist")
        self.mission_current = seq
        if self.mode is FlightMode.MISSION:
            self._start_mission()
        self._event("current", self.mission_current)
        return OK

    # setpoints and the joystick
    def _cmd_setpoint(self, x: float, y: float, z: float, psi: float | None = None) \
            -> CommandResult:
        if self.mode is not FlightMode.OFFBOARD:
            self._count("setpoint_not_offboard")
            return denied("Setpoint ignored: not in offboard mode")
        psi = self.psi if psi is None else psi
        if not all(math.isfinite(v) for v in (x, y, z, psi)):
            self._text("setpoint rejected: not finite", "warning")
            return denied("setpoint rejected: not finite")
        if z < 0 or z > MAX_ALT or math.hypot(x, y) > MAX_RANGE or abs(psi) > MAX_YAW:
            self._text("setpoint rejected: out of range", "warning")
            return denied("setpoint rejected: out of range")
        self._ref = Hold(x, y, z, psi)
        return OK

    def _cmd_manual_control(self, x: float, y: float, z: float, r: float) -> CommandResult:
        if not all(-1000 <= v <= 1000 for v in (x, y, z, r)):  # NaN fails too
            self._count("manual_out_of_range")
            return denied("Manual control out of range")
        self.stick.update({"x": x, "y": y, "z": z, "r": r, "t": self.t})
        return OK

    def _cmd_axes(self, modes: Mapping[str, str] | None = None,
                  manual: Mapping[str, float] | None = None) -> CommandResult:
        for axis, m in (modes or {}).items():
            if axis not in AXES or m not in ("auto", "manual"):
                return denied(f"mode of {axis!r} must be 'auto' or 'manual', got {m!r}")
        for axis, v in (manual or {}).items():
            if axis not in AXES or not math.isfinite(v):
                return denied(f"manual {axis!r} must be a finite number, got {v!r}")
        for axis, m in (modes or {}).items():
            self.axis_manual[axis] = m == "manual"
        for axis, v in (manual or {}).items():
            self.manual_values[axis] = float(v)
        return OK

    def _cmd_param(self, name: str, value: float) -> CommandResult:
        reason = self.params.set(name, value)
        if reason is not None:
            return denied(f"param rejected: {reason}")
        if name in GAIN_KEYS and self.on_gains is not None:
            self.on_gains(self.params.gains())
        return OK

    def _cmd_speed(self, speed: float) -> CommandResult:
        if speed == -1 or (math.isfinite(speed) and speed == 0):
            return OK  # "no change"
        reason = self.params.set("QC_MIS_SPEED", speed) if math.isfinite(speed) else \
            "speed not finite"
        if reason:
            return denied(f"Speed denied: {reason}")
        self.mission_speed = None
        return OK

    def _cmd_orbit(self, x: float | None = None, y: float | None = None,
                   z: float | None = None, radius: float = 1.0, speed: float | None = None,
                   clockwise: bool = True) -> CommandResult:
        if not all(v is None or math.isfinite(v) for v in (x, y, z, radius, speed)):
            return denied("Orbit denied: not finite")
        if not self.armed:
            return denied("Orbit denied: not armed")
        if self.landed is LandedState.ON_GROUND:
            return denied("Orbit denied: landed")
        if not ORBIT_RADIUS[0] <= radius <= ORBIT_RADIUS[1]:
            return denied(f"Orbit denied: radius {radius:g} m outside "
                          f"[{ORBIT_RADIUS[0]:g}, {ORBIT_RADIUS[1]:g}]")
        if speed is not None and not 0.01 <= speed <= 5.0:
            return denied(f"Orbit denied: speed {speed:g} m/s outside [0.01, 5]")
        sx, sy, sz = self.position
        cx, cy, cz = (sx if x is None else x), (sy if y is None else y), (sz if z is None else z)
        if math.hypot(cx, cy) > MAX_RANGE or not 0.05 <= cz <= MAX_ALT:
            return denied("Orbit denied: out of range")
        self._set_mode(FlightMode.ORBIT)
        v = self.params.values["QC_MIS_SPEED"] if speed is None else speed
        angle = math.atan2(sy - cy, sx - cx) if math.hypot(sx - cx, sy - cy) > 1e-9 else 0.0
        self._orbit = (cx, cy, cz, radius, -v / radius if clockwise else v / radius, angle)
        self._leg((cx + radius * math.cos(angle), cy + radius * math.sin(angle), cz),
                  self.params.values["QC_MIS_SPEED"], self.psi)
        return OK

    def _cmd_set_home(self, x: float | None = None, y: float | None = None) -> CommandResult:
        sx, sy, _ = self.position
        x, y = (sx if x is None else x), (sy if y is None else y)
        if not (math.isfinite(x) and math.isfinite(y)) or math.hypot(x, y) > MAX_RANGE:
            return denied("Set home denied: position not finite or out of range")
        self.home = (x, y, 0.0)
        return OK

    def _cmd_set_fence(self, fence: Fence) -> CommandResult:
        """A new geofence; in flight with a fence action, refused if the vehicle is not
        inside it (as PX4 refuses it)."""
        why = fence.problem() if isinstance(fence, Fence) else "not a fence"
        if why:
            return denied(f"Geofence rejected: {why}")
        x, y, _ = self.position
        if self.params.values["GF_ACTION"] != ACTION_NONE and \
                self.landed is not LandedState.ON_GROUND and not fence.inside(x, y):
            return denied("Geofence invalid, doesn't contain current vehicle position")
        self.fence = fence
        self._fence_breached = False
        return OK

    def _cmd_clear_fence(self) -> CommandResult:
        self.fence = Fence()
        self._fence_breached = False
        return OK

    def _cmd_set_rally(self, points: Iterable[tuple[float, float, float]]) -> CommandResult:
        try:
            points = rally_points(points)
        except (TypeError, ValueError):
            return denied("Rally points rejected: not numbers")
        why = rally_problem(points)
        if why:
            return denied(f"Rally points rejected: {why}")
        self.rally = points
        return OK

    def _cmd_clear_rally(self) -> CommandResult:
        self.rally = []
        return OK

    def _cmd_heartbeat(self) -> CommandResult:
        self._link_t = self.t
        if self._link_lost:
            self._link_lost = False
            self._text("Data link regained")
        return OK

    # ---- the navigator ---------------------------------------------------------------
    def _enter(self, mode: FlightMode) -> None:
        """Take the mode without its entry action (the caller sets the setpoint)."""
        if mode is not self.mode:
            self.mode = mode
            self._event("mode", text=mode.value)

    def _event(self, kind: str, seq: int = -1, text: str = "") -> None:
        self.events.append(Event(self.t, kind, text, "info", seq))

    def _hold_here(self, z: float | None = None) -> None:
        x, y, sz = self.position
        self._ref = Hold(x, y, sz if z is None else z, self.psi)
        self._target = None

    def _leg(self, target: tuple[float, float, float], speed: float, psi: float) -> None:
        """A straight leg from where the vehicle is to target at speed (its horizontal
        part at most MPC_XY_VEL_MAX), then hold."""
        x, y, z = self.position
        start = (x, y, max(z, 0.0))
        d, dh = math.dist(start, target), math.hypot(target[0] - x, target[1] - y)
        vmax = self.params.values["MPC_XY_VEL_MAX"]
        if dh > 0 and speed * dh / d > vmax:
            speed = vmax * d / dh
        self._ref = Waypoints((start, target), speed, self.t, psi)
        self._target = target

    def _set_mode(self, mode: FlightMode) -> None:
        """Switch mode, with its entry action; every axis becomes automatic (in a manual
        mode the joystick's axes turn manual while the stick keeps coming)."""
        if mode is self.mode:
            return
        self._enter(mode)
        for axis in AXES:
            self.axis_manual[axis] = False
        self._rtl_phase = None
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.OFFBOARD) or \
                mode in MANUAL_MODES:
            self._hold_here()
        elif mode is FlightMode.LAND:
            self._start_descent()
        elif mode is FlightMode.MISSION:
            self._start_mission()
        elif mode is FlightMode.TAKEOFF:
            self._start_takeoff()
        elif mode is FlightMode.RTL:
            self._start_return()

    def _start_takeoff(self) -> None:
        alt = self.takeoff_alt if self.takeoff_alt is not None else \
            self.params.values["MIS_TAKEOFF_ALT"]
        self.takeoff_alt = alt
        if self.armed:
            x, y, _ = self.position
            psi = self.psi if self.takeoff_yaw is None else self.takeoff_yaw
            self._ref = Hold(x, y, alt, psi)
            self.landed = LandedState.TAKEOFF

    def _start_descent(self, at: tuple[float, float] | None = None) -> None:
        """Descend to the ground here (or above ``at``), for the landing detector."""
        x, y, z = self.position
        if at is not None:
            x, y = at
        speed = min(self.params.values["QC_MIS_SPEED"], LAND_SPEED_MAX)
        self._ref = Waypoints(((x, y, z), (x, y, -0.1)), speed, self.t, self.psi)
        self._target = None
        self.landed = LandedState.LANDING

    def _return_destination(self) -> tuple[int | None, tuple[float, float]]:
        """Where a return lands, by RTL_TYPE (PX4's numbering): 0, the closest of home and
        the rally points; 1, the closest rally point (home if there is none). Returns
        (the rally point's index or None for home, (x, y))."""
        x, y, _ = self.position
        home = (None, self.home[:2])
        rally = [(i, (p[0], p[1])) for i, p in enumerate(self.rally)]
        if int(self.params.values["RTL_TYPE"]) == RTL_RALLY:
            choices = rally or [home]
        else:
            choices = [home, *rally]
        return min(choices, key=lambda c: math.hypot(c[1][0] - x, c[1][1] - y))

    def _start_return(self) -> None:
        """Return: climb to RTL_RETURN_ALT if lower, fly to home or a rally point
        (RTL_TYPE), land there."""
        _, _, z = self.position
        alt = max(z, self.params.values["RTL_RETURN_ALT"])
        which, self._rtl_dest = self._return_destination()
        self._text("Returning to launch" if which is None else
                   f"Returning to rally point {which}")
        x, y, _ = self.position
        if z < alt - ALT_REACHED:
            self._rtl_phase = "climb"
            self._leg((x, y, alt), self.params.values["QC_MIS_SPEED"], self.psi)
        else:
            self._return_leg(alt)

    def _return_leg(self, alt: float) -> None:
        self._rtl_phase = "return"
        hx, hy = self._rtl_dest
        self._leg((hx, hy, alt), self.params.values["QC_MIS_SPEED"], self.psi)

    def _item_speed(self, item: MissionItem) -> float:
        if item.speed is not None:
            return item.speed
        if self.mission_speed is not None:
            return self.mission_speed
        return self.params.values["QC_MIS_SPEED"]

    def _item_point(self, item: MissionItem) -> tuple[float, float, float]:
        """The item's point (a takeoff without a position climbs where it is)."""
        x, y, _ = self.position
        return (x if item.x is None else item.x, y if item.y is None else item.y, item.z)

    def _start_mission(self) -> None:
        """Fly to the current item: a straight leg from where the vehicle is; the next
        leg starts once the item is reached."""
        self._loiter_until = None
        while self.mission_current < len(self.mission):
            item = self.mission[self.mission_current]
            if item.kind is not ItemKind.SPEED:
                break
            if item.speed is not None:
                self.mission_speed = item.speed
            # an item without a position is done once applied: reached
            self._reached(self.mission_current)
            self.mission_current += 1
        if self.mission_current >= len(self.mission):
            self._mission_done()
            return
        item = self.mission[self.mission_current]
        self._leg(self._item_point(item), self._item_speed(item),
                  self.psi if item.yaw is None else item.yaw)
        self._event("current", self.mission_current)

    def _reached(self, seq: int) -> None:
        self.reached.append((seq, self.t))
        self._event("reached", seq)

    def _mission_done(self) -> None:
        """Hold at the last waypoint (not where the vehicle happens to be)."""
        last = next((it for it in reversed(self.mission) if it.kind is not ItemKind.SPEED),
                    None)
        self.mission_current = max(len(self.mission) - 1, 0)
        self._text("Mission finished, holding")
        self._set_mode(FlightMode.HOLD)
        if last is not None:
            x, y, z = self._item_point(last)
            self._ref = Hold(x, y, z, self.psi if last.yaw is None else last.yaw)

    def _mission_progress(self) -> None:
        if self.mission_current >= len(self.mission):
            return
        item = self.mission[self.mission_current]
        radius = item.acceptance_radius if item.acceptance_radius is not None else \
            self.params.values["QC_ACC_RAD"]
        if math.dist(self.position, self._item_point(item)) > radius:
            return
        if item.loiter > 0:
            if self._loiter_until is None:
                self._loiter_until = self.t + item.loiter
            if self.t < self._loiter_until:
                return
        self._reached(self.mission_current)
        self.mission_current += 1
        if item.kind is ItemKind.LAND:
            self._set_mode(FlightMode.LAND)
            return
        if self.mission_current >= len(self.mission):
            self._mission_done()
        else:
            self._start_mission()

    def _return_progress(self) -> None:
        target = self._target
        if self._rtl_phase == "climb":
            if abs(self.position[2] - target[2]) < ALT_REACHED:
                self._return_leg(target[2])
        elif self._rtl_phase == "return":
            # above home, and nearly still: then down (a vehicle still moving would land
            # beside home)
            _, _, _, _, vx, vy, _ = self.inputs
            if math.dist(self.position, target) <= self.params.values["QC_ACC_RAD"] and \
                    math.hypot(vx, vy) < SETTLED_SPEED:
                self._rtl_phase = "land"
                self._start_descent(at=self._rtl_dest)

    # ---- the commander ---------------------------------------------------------------
    def _logic(self, t: float) -> None:
        x, y, z, _psi, _vx, _vy, vz = self.inputs
        on_ground = z < GROUND_Z and abs(vz) < GROUND_VZ
        mode = self.mode
        descending = mode is FlightMode.LAND or (mode is FlightMode.RTL
                                                 and self._rtl_phase == "land")
        if mode is FlightMode.TAKEOFF and self.armed and self.takeoff_alt is not None:
            self.landed = LandedState.TAKEOFF
            if abs(z - self.takeoff_alt) < ALT_REACHED:
                self.landed = LandedState.IN_AIR
                target = self._ref  # keep holding the takeoff point
                self.takeoff_alt = self.takeoff_yaw = None
                self._text("Takeoff complete")
                self._set_mode(FlightMode.HOLD)
                self._ref = target
        elif descending:
            if on_ground:
                if self._touched_down(t):
                    self._set_mode(FlightMode.HOLD)
            else:
                self._ground_since = None
        elif self.armed and self.landed is not LandedState.TAKEOFF:
            if not on_ground:
                self.landed = LandedState.IN_AIR
                self._ground_since = None
            elif self.landed is LandedState.IN_AIR:
                # down after a flight in any other mode (a manual landing, a hold or a go
                # to at the ground): landed, and disarmed, as after a descent (PX4's land
                # detector acts in every mode); the mode stays
                self._touched_down(t)
            else:
                self.landed = LandedState.ON_GROUND
        if self.mode is FlightMode.MISSION:
            self._mission_progress()
        elif self.mode is FlightMode.RTL:
            self._return_progress()
        elif self.mode is FlightMode.ORBIT and self._target is not None:
            if math.dist(self.position, self._target) <= self.params.values["QC_ACC_RAD"]:
                cx, cy, cz, r, w, a = self._orbit  # on the circle: round it from here
                self._ref = Circling(cx, cy, cz, r, w, t, a, self.psi)
                self._target = None
        flying = self.armed and self.landed is not LandedState.ON_GROUND
        self._drain_battery(t, flying)
        if flying:
            self._check_link(t)
            self._check_fence(x, y, z)
        if self.mode in MANUAL_MODES:
            self._manual_inputs(t)

    def _touched_down(self, t: float) -> bool:
        """On the ground at t (below GROUND_Z, slower than GROUND_VZ): landed once that
        has lasted COM_DISARM_LAND seconds, and disarmed ("Landing detected, disarmed"),
        or, COM_DISARM_LAND 0 or less, once it has lasted LAND_DETECT_S, armed still
        ("Landing detected"). True when it has landed."""
        if self._ground_since is None:
            self._ground_since = t
        held, delay = t - self._ground_since, self.params.values["COM_DISARM_LAND"]
        if held < (delay if delay > 0 else LAND_DETECT_S):
            return False
        self.landed = LandedState.ON_GROUND
        self._ground_since = None
        if delay > 0:
            self._disarm("Landing detected, disarmed")
        else:
            self._text("Landing detected")
        return True

    def _failsafe(self, action: int, what: str) -> None:
        """Take a failsafe action (PX4's GF_ACTION numbering), with its text."""
        if action == ACTION_NONE:
            return
        if action == ACTION_WARN:
            self._text(what, "warning")
            return
        if action == ACTION_RETURN and self.landed is not LandedState.ON_GROUND:
            self._text(f"{what}: returning", "warning")
            for axis in AXES:
                self.axis_manual[axis] = False
            self._set_mode(FlightMode.RTL)
        elif action == ACTION_LAND:
            self._text(f"{what}: landing", "warning")
            for axis in AXES:
                self.axis_manual[axis] = False
            self._set_mode(FlightMode.LAND)
        else:  # hold: here (also when the mode already was hold, flying a leg)
            self._text(f"{what}: holding", "warning")
            self._set_mode(FlightMode.HOLD)
            self._hold_here()

    def _battery_level_now(self) -> int:
        """The battery's level (an index of BATTERY_LEVELS): below BAT_EMERGEN_THR 3,
        below BAT_CRIT_THR 2, below BAT_LOW_THR 1, else 0."""
        v, b = self.params.values, self.battery
        return 3 if b < v["BAT_EMERGEN_THR"] else 2 if b < v["BAT_CRIT_THR"] else \
            1 if b < v["BAT_LOW_THR"] else 0

    def battery_refusal(self) -> str | None:
        """Why the battery forbids arming now, or None; as PX4's battery check: at or below
        the critical level (BAT_CRIT_THR) never, below COM_ARM_BAT_MIN (if set) not
        either; at the low level only it warns and arms."""
        v = self.params.values
        level = self._battery_level_now()
        if level >= 2:
            return f"battery {BATTERY_LEVELS[level]} ({100 * self.battery:.0f} %)"
        if v["COM_ARM_BAT_MIN"] > 0 and self.battery < v["COM_ARM_BAT_MIN"]:
            return (f"battery {100 * self.battery:.0f} %, below COM_ARM_BAT_MIN "
                    f"({100 * v['COM_ARM_BAT_MIN']:.0f} %)")
        return None

    def _drain_battery(self, t: float, flying: bool) -> None:
        """The simulated pack: empty after QC_BAT_FLT_T seconds armed (ten times that
        disarmed). Below BAT_LOW_THR a warning; below BAT_CRIT_THR and BAT_EMERGEN_THR,
        in flight, COM_LOW_BAT_ACT's action (PX4's: 0 warnings only, 2 land at
        critical, 3 return at critical and land at emergency); each level once."""
        v = self.params.values
        if self._battery_t is not None:
            rate = 1.0 if self.armed else 0.1
            self.battery = max(0.0, self.battery - (t - self._battery_t) * rate
                               / v["QC_BAT_FLT_T"])
        self._battery_t = t
        level = self._battery_level_now()
        if level <= self._battery_level:
            return
        self._battery_level = level
        what = f"Battery {BATTERY_LEVELS[level]}"
        act = int(v["COM_LOW_BAT_ACT"])
        if level == 1 or act == 0 or not flying:
            self._text(what, "warning")
        elif level == 2 and act == 3:
            self._failsafe(ACTION_RETURN, what)
        else:
            self._failsafe(ACTION_LAND, what)

    def _check_link(self, t: float) -> None:
        if self._link_t is None or self._link_lost:
            return
        if t - self._link_t > self.params.values["COM_DL_LOSS_T"]:
            self._link_lost = True
            action = LINK_ACTIONS[int(self.params.values["NAV_DLL_ACT"])]
            self._failsafe(action, "Data link lost")

    def _check_fence(self, x: float, y: float, z: float) -> None:
        """Breached: beyond GF_MAX_HOR_DIST from home or GF_MAX_VER_DIST above it (each 0:
        none), or outside the fence's zones (:meth:`Fence.inside`); the action is
        GF_ACTION's, once per breach."""
        v = self.params.values
        hor, ver = v["GF_MAX_HOR_DIST"], v["GF_MAX_VER_DIST"]
        if hor <= 0 and ver <= 0 and not self.fence.zones:
            return
        hx, hy, hz = self.home
        out = (hor > 0 and math.hypot(x - hx, y - hy) > hor) or (ver > 0 and z - hz > ver) \
            or not self.fence.inside(x, y)
        if out and not self._fence_breached:
            self._fence_breached = True
            action = int(v["GF_ACTION"])
            if len(self.fence_breaches) < LOG_SIZE:
                self.fence_breaches.append({"t": self.t, "action": FENCE_ACTIONS[action]})
            self._failsafe(action, "Geofence breached")
        elif not out:
            self._fence_breached = False

    def _manual_inputs(self, t: float) -> None:
        s, v = self.stick, self.params.values
        if s["t"] is None or t - s["t"] > v["COM_RC_LOSS_T"]:
            if any(self.axis_manual.values()):
                action = LINK_ACTIONS[int(v["NAV_RCL_ACT"])]
                if action == ACTION_NONE:
                    return  # the last stick stays
                for axis in AXES:
                    self.axis_manual[axis] = False
                if action == ACTION_HOLD:  # the mode stays; the axes hold automatically
                    self._hold_here()
                    self._text("Manual control lost: holding", "warning")
                else:
                    self._failsafe(action, "Manual control lost")
            return
        tau = v["QC_MAN_TAU_MAX"]
        mv = self.manual_values
        mv["throttle"] = max(0.0, s["z"] / 500.0 * self.hover_thrust)  # mid-stick hovers
        mv["yaw"] = -s["r"] / 1000.0 * tau  # stick right: clockwise, psi decreases
        mv["pitch"] = -s["x"] / 1000.0 * tau  # stick forward: nose down, towards +x
        mv["roll"] = -s["y"] / 1000.0 * tau  # stick right: right side down, towards -y
        for axis, pname in (("throttle", "QC_MAN_THR"), ("yaw", "QC_MAN_YAW"),
                            ("pitch", "QC_MAN_PITCH"), ("roll", "QC_MAN_ROLL")):
            self.axis_manual[axis] = bool(v[pname])

    # ---- what a run reports -------------------------------------------------------------
    def report(self) -> dict:
        """The vehicle at the end of a run, the commands and what became of them, the
        mission items reached and the texts (for summary.json)."""
        x, y, z = self.position
        hx, hy, _ = self.home
        return {
            "armed": self.armed, "mode": self.mode.value, "landed": self.landed.value,
            "position": [x, y, z], "home": list(self.home),
            "distance_from_home": math.hypot(x - hx, y - hy),
            "battery": self.battery,
            "mission_items": len(self.mission), "fence_zones": len(self.fence.zones),
            "rally_points": len(self.rally), "fence_breaches": self.fence_breaches,
            "reached": [{"seq": s, "t": t} for s, t in self.reached],
            "commands": self.log, "commands_not_logged": self.log_dropped,
            "texts": self.texts,
        }


@dataclass(frozen=True)
class Circling:
    """A horizontal circle at height z, angular rate w [rad/s] (positive: counter-clockwise
    seen from above), at angle a0 at time t0: t -> (x, y, z, psi, vx, vy, vz)."""

    cx: float
    cy: float
    z: float
    r: float
    w: float
    t0: float
    a0: float
    psi: float

    def __call__(self, t: float) -> tuple:
        a = self.a0 + self.w * (t - self.t0)
        c, s = math.cos(a), math.sin(a)
        return (self.cx + self.r * c, self.cy + self.r * s, self.z, self.psi,
                -self.r * self.w * s, self.r * self.w * c, 0.0)


_SIGNATURES = {c: inspect.signature(getattr(VehicleUnit, f"_cmd_{c}")) for c in COMMANDS}
_MODE_INDEX = {m: i for i, m in enumerate(FlightMode)}
_LANDED_INDEX = {s: i for i, s in enumerate(LandedState)}


def _plain(v):
    """A command's argument as JSON can hold it."""
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, MissionItem | Fence | FenceZone):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


__all__ = ["AXES", "COMMANDS", "CommandResult", "Event", "Fence", "FenceZone", "FlightMode",
           "ItemKind",
           "LandedState", "MANUAL_MODES", "MissionItem", "Pending", "VehicleUnit"]
