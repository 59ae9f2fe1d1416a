"""Scenario files (TOML): validation with errors that name the file, the key and what was
expected, and the system (units and connections) that a scenario describes.

See ``docs/scenarios.md`` for every key.
"""

from __future__ import annotations

import math
import re
import tomllib
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from quadcosim.fmu.variables import REALS as FMU_REALS

from . import vehicle as veh
from .controller import AXES, ControllerUnit, Gains, ManualInputs, Model, gains_from_mapping
from .params import GAIN_KEYS, ParamStore, specs
from .reference import Circle, Hold, Line, Waypoints
from .units import DisturbanceUnit, Gust, PlantUnit, ReferenceUnit, SensorUnit
from .vehicle import FlightMode, MissionItem, VehicleUnit

_FMU_BOUNDS = {v.name: (v.min, v.max) for v in FMU_REALS if v.causality == "parameter"}
_FMU_START = {v.name: v.start for v in FMU_REALS if v.causality == "parameter"}

#: Altitude and yaw gains by pole placement on the linearised loops (29), (30): a double
#: pole at s = -2 for m z_ddot = r1 gives a_z1 = 4 m, a_z2 = 4 m; for psi_ddot = tau~_psi,
#: a_psi1 = 4, a_psi2 = 4 (``quadcosim analyze`` recomputes them).
NOMINAL_MASS = 0.52
SI_GAINS = {"a_z1": 4 * NOMINAL_MASS, "a_z2": 4 * NOMINAL_MASS, "a_psi1": 4.0, "a_psi2": 4.0}
#: The paper's saturation levels (section 4.2).
PAPER_M = (2.0, 1.0, 0.2, 0.1)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Mode = Literal["auto", "manual"]

#: Bounds checked before a TOML text is parsed (the parser recurses on nesting, refuses
#: integers of more than 4300 digits with a ValueError, and is slow on very long dotted
#: keys): the size of a file, the nesting of tables and arrays, the parts of a dotted key,
#: and the length of one bare key or value.
MAX_TOML_BYTES = 1 << 20
MAX_NESTING = 32
MAX_KEY_PARTS = 32
MAX_WORD = 256
#: The longest run: communication steps (at T = 1/14 s, 19.8 h of simulated time;
#: results.csv takes about 1 kB a step, and the summary keeps every column in memory) and
#: RK4 steps of the plant (steps x substeps).
MAX_STEPS = 1_000_000
MAX_SOLVER_STEPS = 1_000_000_000
#: A scenario's name names its output folder (results/NAME), its reports and files.
MAX_NAME = 100


class ScenarioError(ValueError):
    """A scenario file is invalid; ``lines`` holds one message per problem."""

    def __init__(self, lines: list[str]):
        self.lines = lines
        super().__init__("\n".join(lines))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Simulation(_Strict):
    stop_time: Positive = 20.0
    step: Finite | str = "1/14"

    @field_validator("step")
    @classmethod
    def _step(cls, v):
        try:
            f = Fraction(v) if isinstance(v, str) else Fraction(v).limit_denominator(10**9)
        except (ValueError, ZeroDivisionError) as e:
            raise ValueError(f"a step in seconds, like 0.05 or \"1/14\" ({e})") from None
        if f <= 0:
            raise ValueError("the step must be positive")
        if f < Fraction(1, 10**9):
            raise ValueError("the step must be at least 1e-9 s")
        return str(f)

    @property
    def T(self) -> Fraction:
        return Fraction(self.step)

    @property
    def n_steps(self) -> int:
        return int(round(Fraction(self.stop_time).limit_denominator(10**9) / self.T))


class Initial(_Strict):
    """The plant's state at t0: the pose and (a vehicle thrown or released while moving)
    its velocities and Euler-angle rates, each within the FMU's own bounds."""

    x: Finite = 0.0
    y: Finite = 0.0
    z: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    psi: Finite = 0.0
    theta: Annotated[float, Field(ge=-1.5, le=1.5)] = 0.0
    phi: Annotated[float, Field(ge=-1.5, le=1.5)] = 0.0
    vx: Finite = 0.0
    vy: Finite = 0.0
    vz: Finite = 0.0
    psi_dot: Finite = 0.0
    theta_dot: Finite = 0.0
    phi_dot: Finite = 0.0

    @model_validator(mode="after")
    def _fmu_bounds(self):
        problems = []
        for key, v in self.model_dump().items():
            lo, hi = _FMU_BOUNDS[f"{key}0"]
            if not lo <= v <= hi:
                problems.append(f"{key} = {v:g} is outside the plant's [{lo:g}, {hi:g}]")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def fmu_params(self) -> dict[str, float]:
        """The FMU's start values: x -> x0, theta_dot -> theta_dot0, ..."""
        return {f"{key}0": v for key, v in self.model_dump().items()}


class HoldTrajectory(_Strict):
    type: Literal["hold"]


class WaypointsTrajectory(_Strict):
    type: Literal["waypoints"]
    points: list[tuple[Finite, Finite, Finite]] = Field(min_length=1)
    speed: Positive
    start: NonNegative = 0.0


class LineTrajectory(_Strict):
    type: Literal["line"]
    start_point: tuple[Finite, Finite, Finite]
    end_point: tuple[Finite, Finite, Finite]
    speed: Positive
    start: NonNegative = 0.0


class CircleTrajectory(_Strict):
    type: Literal["circle"]
    center: tuple[Finite, Finite]
    radius: Positive
    period: Positive
    start: NonNegative = 0.0


Trajectory = Annotated[HoldTrajectory | WaypointsTrajectory | LineTrajectory | CircleTrajectory,
                       Field(discriminator="type")]


class Reference(_Strict):
    x: Finite = 0.0
    y: Finite = 0.0
    z: NonNegative = 0.3
    psi: Finite = 0.0
    trajectory: Trajectory | None = None

    def build(self):
        tr = self.trajectory
        if tr is None or tr.type == "hold":
            return Hold(self.x, self.y, self.z, self.psi)
        if tr.type == "waypoints":
            return Waypoints(tuple(tuple(p) for p in tr.points), tr.speed, tr.start, self.psi)
        if tr.type == "line":
            return Line(tr.start_point, tr.end_point, tr.speed, tr.start, self.psi)
        return Circle(tuple(tr.center), tr.radius, self.z, tr.period, tr.start, self.psi)


class PlantSection(_Strict):
    """The plant FMU's parameters (the truth the controller may not know)."""

    mass: Positive = NOMINAL_MASS
    Ixx: Positive | None = None
    Iyy: Positive | None = None
    Izz: Positive | None = None
    l: Positive | None = None
    k: Positive | None = None
    b: NonNegative | None = None
    tau_motor: NonNegative | None = None
    w_min: NonNegative | None = None
    w_max: Positive | None = None
    g: NonNegative | None = None
    substeps: Annotated[int, Field(ge=1, le=100000)] = 20

    @model_validator(mode="after")
    def _fmu_bounds(self):
        """The FMU's own bounds (fmu/variables.py), so that a run never starts with a
        value the plant would refuse."""
        problems = []
        for name, v in self.fmu_params().items():
            lo, hi = _FMU_BOUNDS[name]
            if not lo <= v <= hi:
                key = "mass" if name == "m" else name
                problems.append(f"{key} = {v:g} is outside the plant's [{lo:g}, {hi:g}]")
        w_min = self.w_min if self.w_min is not None else _FMU_START["w_min"]
        w_max = self.w_max if self.w_max is not None else _FMU_START["w_max"]
        if w_min > w_max:
            problems.append(f"w_min = {w_min:g} must be <= w_max = {w_max:g}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def fmu_params(self) -> dict[str, float]:
        p = {"m": self.mass}
        for name in ("Ixx", "Iyy", "Izz", "l", "k", "b", "tau_motor", "w_min", "w_max", "g"):
            v = getattr(self, name)
            if v is not None:
                p[name] = v
        return p


class ModesSection(_Strict):
    throttle: Mode = "auto"
    yaw: Mode = "auto"
    pitch: Mode = "auto"
    roll: Mode = "auto"


class ManualSection(_Strict):
    throttle: NonNegative = 0.0
    yaw: Finite = 0.0
    pitch: Finite = 0.0
    roll: Finite = 0.0


class ControllerSection(_Strict):
    a_z1: Positive = SI_GAINS["a_z1"]
    a_z2: Positive = SI_GAINS["a_z2"]
    a_psi1: Positive = SI_GAINS["a_psi1"]
    a_psi2: Positive = SI_GAINS["a_psi2"]
    M_theta1: Positive = PAPER_M[0]
    M_theta2: Positive = PAPER_M[1]
    M_theta3: Positive = PAPER_M[2]
    M_theta4: Positive = PAPER_M[3]
    M_phi1: Positive = PAPER_M[0]
    M_phi2: Positive = PAPER_M[1]
    M_phi3: Positive = PAPER_M[2]
    M_phi4: Positive = PAPER_M[3]
    # the controller's model of the vehicle
    mass: Positive = NOMINAL_MASS
    Ixx: Positive = Model.Ixx
    Iyy: Positive = Model.Iyy
    Izz: Positive = Model.Izz
    l: Positive = Model.l
    k: Positive = Model.k
    b: NonNegative = Model.b
    g: Positive = Model.g
    w_min: NonNegative = Model.w_min
    w_max: Positive = Model.w_max
    modes: ModesSection = ModesSection()
    manual: ManualSection = ManualSection()

    @field_validator("b")
    @classmethod
    def _yaw_couple(cls, v):
        if v == 0:
            raise ValueError("b = 0 gives the model no reaction couple, (7): no motor speeds "
                             "would make a yaw moment, so the allocation cannot invert it; "
                             "give the model a b > 0 (the plant's [plant] b may be 0)")
        return v

    @model_validator(mode="after")
    def _motor_limits(self):
        if self.w_min > self.w_max:
            raise ValueError(f"w_min = {self.w_min:g} must be <= w_max = {self.w_max:g}")
        return self

    def gains(self) -> Gains:
        return Gains(self.a_z1, self.a_z2, self.a_psi1, self.a_psi2,
                     (self.M_theta1, self.M_theta2, self.M_theta3, self.M_theta4),
                     (self.M_phi1, self.M_phi2, self.M_phi3, self.M_phi4))

    def model(self) -> Model:
        return Model(m=self.mass, Ixx=self.Ixx, Iyy=self.Iyy, Izz=self.Izz, l=self.l,
                     k=self.k, b=self.b, g=self.g, w_min=self.w_min, w_max=self.w_max)


class SensorSection(_Strict):
    noise_position: NonNegative = 0.0  # standard deviation [m]
    noise_angle: NonNegative = 0.0  # standard deviation [rad]
    seed: int = 0


class GustSection(_Strict):
    start: NonNegative
    duration: Positive
    force: tuple[Finite, Finite, Finite]
    rise: NonNegative = 0.0


class DisturbanceSection(_Strict):
    gusts: list[GustSection] = []


#: The vehicle's commands a script may give, and the arguments each takes
COMMAND_ARGS = {"arm": ("force",), "disarm": ("force",), "takeoff": ("altitude", "psi"),
                "land": (), "rtl": (), "hold": (), "goto": ("x", "y", "z", "psi"),
                "mission": (), "mode": ("mode",)}
Command = Literal["arm", "disarm", "takeoff", "land", "rtl", "hold", "goto", "mission", "mode"]
ModeName = Literal[tuple(m.value for m in FlightMode)]
Altitude = Annotated[float, Field(ge=veh.TAKEOFF_MIN, le=veh.TAKEOFF_MAX, allow_inf_nan=False)]


class ScriptEvent(_Strict):
    time: NonNegative
    modes: dict[Literal["throttle", "yaw", "pitch", "roll"], Mode] = {}
    manual: dict[Literal["throttle", "yaw", "pitch", "roll"], Finite] = {}
    reference: dict[Literal["x", "y", "z", "psi"], Finite] = {}
    # a command to the vehicle, and its arguments
    command: Command | None = None
    altitude: Altitude | None = None  # takeoff: above home [m]
    x: Finite | None = None  # goto [m]
    y: Finite | None = None
    z: Annotated[float, Field(ge=0.05, le=veh.MAX_ALT, allow_inf_nan=False)] | None = None
    psi: Finite | None = None  # goto, takeoff: the heading [rad]
    mode: ModeName | None = None
    force: bool | None = None  # arm, disarm: anywhere

    @model_validator(mode="after")
    def _arguments(self):
        given = [k for k in ("altitude", "x", "y", "z", "psi", "mode", "force")
                 if getattr(self, k) is not None]
        cmd = self.command
        if cmd is None:
            if given:
                raise ValueError(f"{', '.join(given)} without a command (command = ...)")
            return self
        allowed = COMMAND_ARGS[cmd]
        extra = [k for k in given if k not in allowed]
        if extra:
            takes = ", ".join(allowed) if allowed else "no arguments"
            raise ValueError(f"command '{cmd}' takes {takes}, not {', '.join(extra)}")
        if cmd == "goto":
            missing = [k for k in ("x", "y", "z") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"command 'goto' needs x, y and z (missing {', '.join(missing)})")
            if math.hypot(self.x, self.y) > veh.MAX_RANGE:
                raise ValueError(f"command 'goto': x, y more than {veh.MAX_RANGE:g} m away")
        if cmd == "mode" and self.mode is None:
            raise ValueError("command 'mode' needs mode = one of "
                             + ", ".join(m.value for m in FlightMode))
        return self

    def vehicle_command(self) -> tuple[str, dict]:
        """The command as the vehicle takes it: (name, arguments)."""
        cmd = self.command
        if cmd in ("arm", "disarm"):
            return cmd, {"force": bool(self.force)}
        if cmd == "takeoff":
            return cmd, {"altitude": self.altitude, "yaw": self.psi}
        if cmd == "goto":
            return cmd, {"x": self.x, "y": self.y, "z": self.z, "psi": self.psi}
        if cmd == "mode":
            return cmd, {"mode": self.mode}
        return cmd, {}


Speed = Annotated[float, Field(ge=0.01, le=5.0, allow_inf_nan=False)]


class MissionItemSection(_Strict):
    """A waypoint, in the paper's frame."""

    x: Finite
    y: Finite
    z: Annotated[float, Field(ge=0, le=veh.MAX_ALT, allow_inf_nan=False)]
    loiter: Annotated[float, Field(ge=0, le=3600, allow_inf_nan=False)] = 0.0  # [s]
    acceptance_radius: Annotated[float, Field(ge=0.01, le=10.0, allow_inf_nan=False)] | None \
        = None  # [m]; default QC_ACC_RAD
    speed: Speed | None = None  # of the leg to this item [m/s]
    psi: Finite | None = None  # heading on the leg and at the item [rad]

    @model_validator(mode="after")
    def _range(self):
        if math.hypot(self.x, self.y) > veh.MAX_RANGE:
            raise ValueError(f"x, y more than {veh.MAX_RANGE:g} m away")
        return self


class MissionSection(_Strict):
    items: list[MissionItemSection] = Field(min_length=1)
    speed: Speed | None = None  # of every leg without its own [m/s]; default QC_MIS_SPEED

    def build(self) -> list[MissionItem]:
        return [MissionItem(it.x, it.y, it.z, loiter=it.loiter,
                            acceptance_radius=it.acceptance_radius,
                            speed=it.speed if it.speed is not None else self.speed,
                            yaw=it.psi) for it in self.items]




Coordinate = Annotated[float, Field(ge=-veh.MAX_RANGE, le=veh.MAX_RANGE, allow_inf_nan=False)]


class _ZoneSection(_Strict):
    """A zone of the geofence, refused with the vehicle's reason where it has one."""

    @model_validator(mode="after")
    def _zone(self):
        why = self.zone().problem()
        if why:
            raise ValueError(why)
        return self


class FencePolygonSection(_ZoneSection):
    """A polygon zone: its vertices (x, y) [m] in order, at least three."""

    inclusion: bool = True
    vertices: list[tuple[Coordinate, Coordinate]] = Field(min_length=3)

    def zone(self) -> veh.FenceZone:
        return veh.FenceZone(self.inclusion, tuple((x, y) for x, y in self.vertices))


class FenceCircleSection(_ZoneSection):
    """A circle zone: its centre (x, y) and radius [m]."""

    inclusion: bool = True
    x: Coordinate
    y: Coordinate
    radius: Annotated[float, Field(gt=0, le=veh.FENCE_RADIUS_MAX, allow_inf_nan=False)]

    def zone(self) -> veh.FenceZone:
        return veh.FenceZone(self.inclusion, center=(self.x, self.y), radius=self.radius)


class FenceSection(_Strict):
    """``[fence]``: the geofence's zones (with GF_MAX_HOR_DIST, GF_MAX_VER_DIST in
    [params]); a breach takes GF_ACTION."""

    polygons: list[FencePolygonSection] = []
    circles: list[FenceCircleSection] = []

    @model_validator(mode="after")
    def _some(self):
        if not self.polygons and not self.circles:
            raise ValueError("a [fence] needs polygons or circles")
        return self

    def build(self) -> veh.Fence:
        return veh.Fence(tuple(z.zone() for z in (*self.polygons, *self.circles)))


class RallyPointSection(_Strict):
    x: Coordinate
    y: Coordinate
    z: Annotated[float, Field(ge=0, le=veh.MAX_ALT, allow_inf_nan=False)] = 0.0


class RallySection(_Strict):
    """``[rally]``: points a return may land at (RTL_TYPE)."""

    points: list[RallyPointSection] = Field(min_length=1)

    @model_validator(mode="after")
    def _points(self):  # the vehicle's own reason (each coordinate within, not both)
        why = veh.rally_problem(self.build())
        if why:
            raise ValueError(why)
        return self

    def build(self) -> list[tuple[float, float, float]]:
        return [(p.x, p.y, p.z) for p in self.points]


class Expect(_Strict):
    """Pass/fail criteria that ``quadcosim verify`` checks."""

    settle_time: Positive | None = None  # within tolerance (and psi_tolerance) from then on
    tolerance: Positive = 0.02  # position error [m] (horizontal, if z_tolerance is given)
    z_tolerance: Positive | None = None  # altitude band for settling [m] (default: 3-D)
    psi_tolerance: Positive = 0.01  # [rad]
    final_error: Positive | None = None  # position error at the end [m]
    max_abs_theta: Positive | None = None
    max_abs_phi: Positive | None = None
    max_abs_psi: Positive | None = None
    min_abs_psi: Positive | None = None  # the largest |psi| is at least this (a turn)
    min_z: Finite | None = None
    max_z: Finite | None = None
    tau_within_M1: bool = False  # |tau~_theta| <= M_theta1, |tau~_phi| <= M_phi1 always
    proof_phases: bool = False  # T1, T2, T3 of section 3.2 within their derived bounds
    saturated_levels: list[Annotated[int, Field(ge=1, le=4)]] = []  # must saturate, both axes
    max_tracking_error: Positive | None = None  # horizontal error after tracking_after
    tracking_after: NonNegative = 0.0
    completes: bool = True  # the run ends without a unit failing
    # the vehicle's mission
    mission_reached: bool = False  # every [mission] item reached, in order
    mission_within: Positive | None = None  # the last item reached by then [s]
    home_within: Positive | None = None  # ends landed and disarmed, this near home [m]
    # the first geofence breach took this action (GF_ACTION's), or there was none
    fence_action: Literal["no breach", "none", "warning", "hold", "return", "land"] | None \
        = None


#: what makes a vehicle fly a scenario (Scenario.has_vehicle), in its messages
_VEHICLE_MAKERS = "script command, [mission], [fence], [rally] or [params]"

_UNSAFE_NAME = re.compile(r"[\x00-\x1f\x7f/\\]")


def check_name(v: str) -> str:
    """A name that is safe as one folder or file name (results/NAME)."""
    if not v or len(v) > MAX_NAME or v in (".", "..") or _UNSAFE_NAME.search(v):
        raise ValueError(f"the name of the output folder (results/NAME) and of the reports "
                         f"must be 1 to {MAX_NAME} characters, without '/', '\\' or control "
                         f"characters, and not '.' or '..'")
    return v


#: A name that names an output folder.
FolderName = Annotated[str, AfterValidator(check_name)]


class UnitSection(_Strict):
    """``[units.NAME]``: an FMI 2.0 co-simulation FMU as a unit (a built-in name replaces
    the built-in unit)."""

    fmu: str = Field(min_length=1)  # relative to the scenario file
    parameters: dict[str, bool | int | Finite | str] = {}  # start values by variable name


class ConnectionSection(_Strict):
    """``[[connections]]``: from = "unit.output", to = "unit.input"."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    from_: str = Field(alias="from", pattern=r"^[^.\s]+\.\S+$")
    to: str = Field(pattern=r"^[^.\s]+\.\S+$")


class Scenario(_Strict):
    name: FolderName = ""
    description: str = ""
    simulation: Simulation = Simulation()
    initial: Initial = Initial()
    reference: Reference = Reference()
    plant: PlantSection = PlantSection()
    controller: ControllerSection = ControllerSection()
    sensor: SensorSection = SensorSection()
    disturbance: DisturbanceSection = DisturbanceSection()
    script: list[ScriptEvent] = []
    mission: MissionSection | None = None
    fence: FenceSection | None = None
    rally: RallySection | None = None
    params: dict[str, float] = {}
    expect: Expect | None = None
    units: dict[Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")], UnitSection] = {}
    connections: list[ConnectionSection] = []
    #: the folder that [units] FMU paths are relative to (the scenario file's)
    _base_dir: Path | None = PrivateAttr(default=None)
    #: warnings found when the system was checked (unconnected inputs)
    _warnings: list[str] = PrivateAttr(default_factory=list)

    @field_validator("params")
    @classmethod
    def _params(cls, v):
        store = ParamStore(specs(dict.fromkeys(GAIN_KEYS.values(), 1.0)))
        problems = []
        for name, value in v.items():
            if name in GAIN_KEYS:
                problems.append(f"{name} is a gain of the law: set "
                                f"controller.{GAIN_KEYS[name]}")
            else:
                why = store.validate(name, value)
                if why:
                    problems.append(why)
        if problems:
            raise ValueError("; ".join(problems))
        return v

    # ---- the vehicle ---------------------------------------------------------------
    @property
    def has_vehicle(self) -> bool:
        """Whether a vehicle unit flies the scenario: it has a [mission], [fence], [rally],
        [params] or a script command (_VEHICLE_MAKERS)."""
        return self.mission is not None or self.fence is not None or \
            self.rally is not None or bool(self.params) or \
            any(ev.command is not None for ev in self.script)

    def vehicle_problems(self) -> list[tuple[str, str]]:
        """What a scenario with a vehicle cannot also have (and the vehicle's criteria
        without one), as (key, message)."""
        e = self.expect
        if not self.has_vehicle:
            none = f"there is no vehicle (no {_VEHICLE_MAKERS})"
            if e is not None and e.home_within is not None:
                return [("expect.home_within", f"{none} to land")]
            if e is not None and e.fence_action is not None:
                return [("expect.fence_action", f"{none} to breach a fence")]
            return []
        out = []
        if self.reference.trajectory is not None:
            out.append(("reference.trajectory", "the vehicle flies this scenario (it has "
                        f"a {_VEHICLE_MAKERS}): give the path as a [mission]"))
        e = self.expect
        if e is not None and self.mission is None:
            for key in ("mission_reached", "mission_within"):
                if getattr(e, key):
                    out.append((f"expect.{key}", "there is no [mission] to check"))
        for i, ev in enumerate(self.script):
            if ev.reference:
                out.append((f"script.{i}.reference", "the vehicle flies this scenario: "
                            "move it with command = \"goto\""))
        return out

    def params_store(self) -> ParamStore:
        """The vehicle's parameters: the [controller]'s gains and the [params] table."""
        store = ParamStore(specs(self.controller.gains().as_mapping()),
                           lambda g: gains_from_mapping(g).check())
        for name, value in self.params.items():
            store.set(name, value)
        return store

    # ---- the system it describes ---------------------------------------------------
    def fmu_params(self) -> dict[str, float]:
        i = self.initial
        p = self.plant.fmu_params()
        p.update(i.fmu_params())
        p["solver_step"] = float(self.simulation.T) / self.plant.substeps
        if i.z > 0:
            # a vehicle that starts in the air is flying: its motors turn at its hover speed
            d = Model()
            m, g, k = p["m"], p.get("g", d.g), p.get("k", d.k)
            p["w_init"] = math.sqrt(m * g / (4 * k))
        return p

    def build(self, fmu=None, vehicle: bool | None = None):
        """(units, connections) of the closed loop: the built-in units wired as always, or
        the scenario's [units] and [[connections]] (see :mod:`quadcosim.cosim.system`);
        with a vehicle unit if ``vehicle`` (None: if the scenario has one,
        :attr:`has_vehicle`)."""
        from .system import build_system

        system = build_system(self, fmu=fmu, vehicle=vehicle)
        return system.units, system.connections

    def builtin_units(self, fmu=None, vehicle: bool | None = None):
        """(units, connections): the built-in units and their default wiring (the vehicle
        in place of the reference, if ``vehicle``; None: if the scenario has one)."""
        T = self.simulation.T
        c = self.controller
        plant = PlantUnit(self.fmu_params(), fmu=fmu)
        sensor = SensorUnit(self.sensor.noise_position, self.sensor.noise_angle,
                            self.sensor.seed)
        reference = ReferenceUnit(self.reference.build())
        disturbance = DisturbanceUnit(tuple(Gust(g.start, g.duration, tuple(g.force), g.rise)
                                            for g in self.disturbance.gusts))
        controller = ControllerUnit(c.gains(), c.model(), float(T),
                                    modes=dict(c.modes.model_dump()),
                                    manual=ManualInputs(**c.manual.model_dump()))
        pose = ("x", "y", "z", "psi", "theta", "phi")
        conns = [(f"plant.{v}", f"sensor.{v}") for v in pose]
        conns += [(f"sensor.{v}", f"controller.{v}") for v in pose]
        conns += [(f"controller.w{i}_cmd", f"plant.w{i}_cmd") for i in range(1, 5)]
        conns += [(f"disturbance.{v}", f"plant.{v}") for v in DisturbanceUnit.OUTPUTS]
        if not (self.has_vehicle if vehicle is None else vehicle):
            conns += [(f"reference.{v}", f"controller.{v}") for v in ReferenceUnit.OUTPUTS]
            return [plant, sensor, reference, disturbance, controller], conns
        # the vehicle drives the reference and the controller's switches; it knows the
        # plant's position, yaw and velocity (an ideal estimate)
        flying = self.initial.z > 0
        r = self.reference
        unit = VehicleUnit(
            self.params_store(), hover_thrust=c.mass * c.g, armed=flying,
            hold=(r.x, r.y, r.z, r.psi) if flying else None,
            modes=c.modes.model_dump(), manual=c.manual.model_dump(),
            mission=self.mission.build() if self.mission else (),
            fence=self.fence.build() if self.fence else veh.Fence(),
            rally=self.rally.build() if self.rally else (),
            on_gains=lambda g: controller.set_gains(gains_from_mapping(g)))
        controller.armed = flying
        conns += [(f"plant.{v}", f"vehicle.{v}") for v in VehicleUnit.INPUTS]
        conns += [(f"vehicle.{v}", f"controller.{v}") for v in VehicleUnit.CONTROL]
        return [plant, sensor, unit, disturbance, controller], conns

    def script_runner(self, T: Fraction):
        """script(master, k): apply the scenario's events at their communication points."""
        by_step: dict[int, list[ScriptEvent]] = {}
        for ev in self.script:
            k = int(round(Fraction(ev.time).limit_denominator(10**9) / T))
            by_step.setdefault(k, []).append(ev)

        if self.has_vehicle:
            def command(master, k):
                vehicle = master.by_name["vehicle"]
                for ev in by_step.get(k, ()):  # applied by the vehicle at this point
                    if ev.modes or ev.manual:
                        vehicle.submit("axes", modes=dict(ev.modes), manual=dict(ev.manual))
                    if ev.command is not None:
                        name, args = ev.vehicle_command()
                        vehicle.submit(name, **args)

            return command if by_step else None

        def run(master, k):
            for ev in by_step.get(k, ()):
                ctl = master.by_name["controller"]
                for axis, mode in ev.modes.items():
                    ctl.set_mode(axis, mode)
                for axis, v in ev.manual.items():
                    setattr(ctl.manual, axis, v)
                if ev.reference:
                    ref = master.by_name["reference"]
                    now = ref.reference(master.time_of(k))
                    cur = dict(zip(("x", "y", "z", "psi"), now[:4], strict=True))
                    cur.update(ev.reference)
                    ref.reference = Hold(cur["x"], cur["y"], cur["z"], cur["psi"])

        return run if by_step else None


# ---- loading -------------------------------------------------------------------------

def _index(node: list, part: str, key: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ScenarioError([f"--set {key}: {part!r} is not an index of a list of "
                             f"{len(node)} (0 to {len(node) - 1})"])
    return int(part)


def _set_dotted(d: dict, key: str, value: Any) -> None:
    """Set a dotted key; a number indexes an existing list (``disturbance.gusts.0.force.0``
    is the x force of the first gust)."""
    parts = key.split(".")
    node: Any = d
    for p in parts[:-1]:
        if isinstance(node, list):
            node = node[_index(node, p, key)]
        else:
            node = node.setdefault(p, {})
        if not isinstance(node, dict | list):
            raise ScenarioError([f"--set {key}: {p!r} is not a table"])
    if isinstance(node, list):
        node[_index(node, parts[-1], key)] = value
    else:
        node[parts[-1]] = value


def parse_assignment(text: str) -> tuple[str, Any]:
    """'controller.a_z1=2.5' -> ('controller.a_z1', 2.5); values are TOML (strings may be
    bare), bounded as files are (see :func:`toml_problem`)."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ScenarioError([f"--set {text[:80]!r}: expected KEY=VALUE, e.g. "
                             "controller.a_z1=2.5"])
    if key.count(".") >= MAX_KEY_PARTS or len(key) > MAX_WORD:
        raise ScenarioError([f"--set {key[:40]}...: a key of more than {MAX_KEY_PARTS} parts "
                             f"or {MAX_WORD} characters"])
    problem = toml_problem(raw)
    if problem:
        raise ScenarioError([f"--set {key}: {problem}"])
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except (ValueError, RecursionError) as e:  # what toml_problem does not foresee
        raise ScenarioError([f"--set {key}: cannot be parsed: {type(e).__name__}"]) from None
    return key, value


_SPECIAL = re.compile(r"[\"'#\[\]{}=,\n.]")
_LONG_WORD = re.compile(r"[^\s\"'#\[\]{}=,.]" + f"{{{MAX_WORD + 1},}}")


def _escaped(text: str, j: int) -> bool:
    n = 0
    while j - n - 1 >= 0 and text[j - n - 1] == "\\":
        n += 1
    return n % 2 == 1


def _string_end(text: str, i: int) -> int:
    """The index after the string that starts at i, or -1 if it does not end."""
    q = text[i]
    if text.startswith(q * 3, i):  # multi-line
        j = i + 3
        while True:
            j = text.find(q * 3, j)
            if j < 0:
                return -1
            if q == '"' and _escaped(text, j):
                j += 1
                continue
            j += 3
            for _ in range(2):  # up to two quotes of the content before the delimiter
                if text.startswith(q, j):
                    j += 1
            return j
    j = i + 1
    while True:
        k = text.find(q, j)
        nl = text.find("\n", j, k if k >= 0 else len(text))
        if k < 0 or nl >= 0:
            return -1
        if q == '"' and _escaped(text, k):
            j = k + 1
            continue
        return k + 1


def toml_problem(text: str) -> str | None:
    """What makes a TOML text unsafe to hand to the parser, or None: more than
    MAX_TOML_BYTES characters, tables and arrays nested deeper than MAX_NESTING, a dotted
    key of more than MAX_KEY_PARTS parts, a bare key or value (such as an integer) longer
    than MAX_WORD characters. Strings and comments are skipped; what is not TOML is left
    to the parser to report."""
    if len(text) > MAX_TOML_BYTES:
        return f"more than {MAX_TOML_BYTES:,} characters"

    def at(pos):
        return f"line {text.count(chr(10), 0, pos) + 1}"

    depth = dots = 0
    i, n = 0, len(text)
    while True:
        m = _SPECIAL.search(text, i)
        end = m.start() if m else n
        w = _LONG_WORD.search(text, i, end)
        if w:
            return (f"a bare key or value longer than {MAX_WORD} characters, at {at(w.start())} "
                    f"({w.group()[:20]}...)")
        if m is None:
            return None
        c, i = m.group(), m.end()
        if c in "\"'":
            i = _string_end(text, m.start())
            if i < 0:
                return None  # not TOML: the parser says where
        elif c == "#":
            i = text.find("\n", i)
            if i < 0:
                return None
        elif c in "[{":
            depth += 1
            if depth > MAX_NESTING:
                return f"tables or arrays nested deeper than {MAX_NESTING}, at {at(m.start())}"
        elif c in "]}":
            depth = max(depth - 1, 0)
        elif c == ".":
            dots += 1
            if dots >= MAX_KEY_PARTS:
                return f"a dotted key of more than {MAX_KEY_PARTS} parts, at {at(m.start())}"
        else:  # = , newline
            dots = 0


def parse_toml(text: str, source: str) -> dict:
    """tomllib.loads, bounded by :func:`toml_problem` first; every problem is one
    ScenarioError line that names ``source``."""
    problem = toml_problem(text)
    if problem:
        raise ScenarioError([f"{source}: {problem}"])
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError([f"{source}: not valid TOML: {e}"]) from None
    except (ValueError, RecursionError, MemoryError) as e:  # what the bounds do not foresee
        raise ScenarioError([f"{source}: cannot be parsed: {type(e).__name__}"]) from None


def read_text(path: str | Path) -> str:
    """A file's text (UTF-8, at most MAX_TOML_BYTES), or ScenarioError in one line."""
    source = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError:
        raise ScenarioError([f"{source}: no such file"]) from None
    except IsADirectoryError:
        raise ScenarioError([f"{source}: is a folder, not a scenario file"]) from None
    except OSError as e:
        raise ScenarioError([f"{source}: cannot be read: {e.strerror or e}"]) from None
    except ValueError as e:  # a NUL in the path
        raise ScenarioError([f"{source!r}: cannot be read: {e}"]) from None
    if len(data) > MAX_TOML_BYTES:
        raise ScenarioError([f"{source}: larger than {MAX_TOML_BYTES:,} bytes"])
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError([f"{source}: not UTF-8 text ({e.reason} at byte {e.start})"]) \
            from None


def read_toml(path: str | Path, error: type[ScenarioError] = ScenarioError) -> dict:
    """A TOML file, read and parsed within the bounds of :func:`toml_problem`; problems
    raise ``error`` (a ScenarioError), one line each."""
    try:
        return parse_toml(read_text(path), str(path))
    except ScenarioError as e:
        if error is ScenarioError:
            raise
        raise error(e.lines) from None


def _short(value: Any, n: int = 80) -> str:
    r = repr(value)
    return r if len(r) <= n else r[:n - 3] + "..."


def _format_errors(source: str, e: ValidationError) -> list[str]:
    lines = []
    for err in e.errors():
        loc = [str(p) for p in err["loc"] if not str(p).startswith("function-")]
        # drop union/tag branch names that pydantic puts into the location
        loc = [p for p in loc if p not in ("hold", "waypoints", "line", "circle")
               or p == loc[-1]]
        key = ".".join(loc) if loc else "(top level)"
        if len(key) > 100:
            key = key[:97] + "..."
        msg = err["msg"].removeprefix("Value error, ")
        got = err.get("input")
        if err["type"] == "extra_forbidden":
            lines.append(f"{source}: unknown key '{key}'")
        elif err["type"] == "missing":
            lines.append(f"{source}: missing key '{key}'")
        else:
            shown = "" if isinstance(got, dict | list) else f" (got {_short(got)})"
            lines.append(f"{source}: key '{key}': {msg}{shown}")
    return lines


def load(path: str | Path, overrides: list[str] | None = None,
         stop_time: float | None = None) -> Scenario:
    """Read and validate a scenario file; ScenarioError lists every problem, one a line."""
    path = Path(path)
    return loads(read_text(path), str(path), overrides, stop_time=stop_time, name=path.stem,
                 base_dir=path.parent)


def loads(text: str, source: str = "<scenario>", overrides: list[str] | None = None, *,
          stop_time: float | None = None, name: str | None = None,
          base_dir: str | Path | None = None) -> Scenario:
    """Validate a scenario given as TOML text (``source`` names it in the errors; ``name``
    is used when the text has none)."""
    data = parse_toml(text, source)
    for assignment in overrides or ():
        _set_dotted(data, *parse_assignment(assignment))
    if stop_time is not None:
        _set_dotted(data, "simulation.stop_time", stop_time)
    data.setdefault("name", name or Path(source).stem)
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(_format_errors(source, e)) from None
    problems = [(f"controller.{key}", msg) for key, msg in scenario.controller.gains().problems()]
    problems += scenario.vehicle_problems()
    if problems:
        raise ScenarioError([f"{source}: key '{key}': {msg}" for key, msg in problems])
    sim = scenario.simulation
    n = sim.n_steps
    if n > MAX_STEPS:
        many = f"{n:.3g}" if n.bit_length() < 1000 else \
            f"about 10^{int(n.bit_length() * math.log10(2))}"
        raise ScenarioError([f"{source}: key 'simulation.stop_time': {sim.stop_time:g} s is "
                             f"{many} steps of {sim.step} s; at most {MAX_STEPS:,} steps "
                             f"({float(MAX_STEPS * sim.T):.6g} s) in one run"])
    work = n * scenario.plant.substeps
    if work > MAX_SOLVER_STEPS:
        raise ScenarioError([f"{source}: key 'plant.substeps': {n:,} "
                             f"steps of {scenario.plant.substeps:,} substeps are {work:.3g} "
                             f"RK4 steps, more than {MAX_SOLVER_STEPS:.0e} in one run"])
    if base_dir is None and Path(source).is_file():  # the text of a file (a sweep's base)
        base_dir = Path(source).parent
    scenario._base_dir = Path(base_dir) if base_dir is not None else None
    if scenario.units or scenario.connections:  # [units], [[connections]]: check them now
        from .system import SystemError_, build_system

        try:
            build_system(scenario)
        except SystemError_ as e:
            raise ScenarioError([f"{source}: {line}" for line in e.lines]) from None
    return scenario


__all__ = ["AXES", "Scenario", "ScenarioError", "check_name", "load", "loads",
           "parse_assignment", "parse_toml", "read_toml"]
