"""The vehicle's parameters: the controller's gains and bounds, the takeoff, mission and
return settings, the failsafes, and the settings a PX4 ground station looks for.

One store serves a scenario (its ``[params]`` table), the vehicle (which reads its values
at each communication point) and the MAVLink parameter protocol. Names and meanings
follow PX4 where PX4 has the parameter; ``QC_*`` are the simulation's own.

Every set is validated (finite, within bounds, an integer where the type asks for one,
one of the listed choices where there are choices, and, for the saturation levels, the
inequalities (42), (47), (54)); a rejected set keeps the value and says why.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum


class ParamType(IntEnum):
    """A parameter's type. The numbers are MAVLink's MAV_PARAM_TYPE ones, so that a
    transport can send them as they are."""

    INT32 = 6
    REAL32 = 9


REAL32 = ParamType.REAL32
INT32 = ParamType.INT32


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: ParamType
    default: float
    min: float
    max: float
    description: str
    choices: tuple[int, ...] | None = None  # the values an enumerated INT32 may take

    @property
    def units(self) -> str:
        """SI, as ground stations spell them ("m", "m/s", "s"): :data:`UNITS`, else what
        the description states in brackets ("Takeoff altitude [m]"), else none."""
        stated = re.search(r"\[([^\]]+)\]", self.description)
        return UNITS.get(self.name) or (stated[1] if stated else "")


#: The units of parameters whose description states none: a gain of (25) or (26) in 1/s
#: or 1/s^2 (r1 and tau~psi are accelerations); "norm", a fraction of 1 (shown in percent).
UNITS = {
    "QC_A_Z1": "1/s", "QC_A_Z2": "1/s^2", "QC_A_PSI1": "1/s", "QC_A_PSI2": "1/s^2",
    "BAT_LOW_THR": "norm", "BAT_CRIT_THR": "norm", "BAT_EMERGEN_THR": "norm",
    "COM_ARM_BAT_MIN": "norm",
}


def _gain(name, default, desc, lo=1e-6, hi=1e3):
    return ParamSpec(name, REAL32, default, lo, hi, desc)


#: Controller parameters by name -> (scenario controller key)
GAIN_KEYS = {
    "QC_A_Z1": "a_z1", "QC_A_Z2": "a_z2", "QC_A_PSI1": "a_psi1", "QC_A_PSI2": "a_psi2",
    **{f"QC_M_THETA{i}": f"M_theta{i}" for i in range(1, 5)},
    **{f"QC_M_PHI{i}": f"M_phi{i}" for i in range(1, 5)},
}

#: Failsafe actions, numbered as PX4 numbers them (NAV_RCL_ACT, NAV_DLL_ACT, GF_ACTION).
ACTION_NONE, ACTION_WARN, ACTION_HOLD, ACTION_RETURN, ACTION_LAND = 0, 1, 2, 3, 5
#: NAV_RCL_ACT and NAV_DLL_ACT number their actions differently from GF_ACTION.
LINK_ACTIONS = {0: ACTION_NONE, 1: ACTION_HOLD, 2: ACTION_RETURN, 3: ACTION_LAND}


def specs(gains: Mapping[str, float]) -> list[ParamSpec]:
    """The parameter table, with the gains' defaults (flat names, Gains.as_mapping())."""
    gain_specs = [_gain(name, gains[key],
                        f"{key} of the paper's law ((25), (26), (61), (66))")
                  for name, key in GAIN_KEYS.items()]
    return gain_specs + [
        ParamSpec("MIS_TAKEOFF_ALT", REAL32, 0.5, 0.05, 20.0,
                  "Takeoff altitude above home [m] (a takeoff without altitude)"),
        ParamSpec("QC_MIS_SPEED", REAL32, 0.3, 0.01, 5.0,
                  "Speed along mission legs, repositioning, return and landing [m/s]"),
        ParamSpec("QC_ACC_RAD", REAL32, 0.1, 0.01, 10.0, "Waypoint acceptance radius [m]"),
        ParamSpec("QC_MAN_THR", INT32, 1, 0, 1, "Throttle from the joystick in manual modes"),
        ParamSpec("QC_MAN_YAW", INT32, 1, 0, 1, "Yaw from the joystick in manual modes"),
        ParamSpec("QC_MAN_PITCH", INT32, 1, 0, 1, "Pitch from the joystick in manual modes"),
        ParamSpec("QC_MAN_ROLL", INT32, 1, 0, 1, "Roll from the joystick in manual modes"),
        ParamSpec("QC_MAN_TAU_MAX", REAL32, 0.5, 0.0, 2.0,
                  "Full-stick yaw, pitch or roll input tau~ [rad/s^2]"),
        ParamSpec("COM_RC_LOSS_T", REAL32, 1.0, 0.1, 35.0,
                  "Joystick loss timeout [s]: then NAV_RCL_ACT"),
        ParamSpec("NAV_RCL_ACT", INT32, 1, 0, 3,
                  "Joystick loss action: 0 none, 1 hold, 2 return, 3 land", (0, 1, 2, 3)),
        ParamSpec("COM_DL_LOSS_T", INT32, 10, 5, 300,
                  "Data link loss timeout [s] (no ground station heartbeat): then "
                  "NAV_DLL_ACT"),
        ParamSpec("NAV_DLL_ACT", INT32, 0, 0, 3,
                  "Data link loss action in flight: 0 none, 1 hold, 2 return, 3 land",
                  (0, 1, 2, 3)),
        ParamSpec("GF_ACTION", INT32, 2, 0, 5,
                  "Geofence breach action: 0 none, 1 warning, 2 hold, 3 return, 5 land",
                  (0, 1, 2, 3, 5)),
        ParamSpec("GF_MAX_HOR_DIST", REAL32, 0.0, 0.0, 10000.0,
                  "Geofence: largest horizontal distance from home [m] (0: none)"),
        ParamSpec("GF_MAX_VER_DIST", REAL32, 0.0, 0.0, 10000.0,
                  "Geofence: largest height above home [m] (0: none)"),
        ParamSpec("RTL_RETURN_ALT", REAL32, 0.5, 0.05, 100.0,
                  "Return: the height above home it climbs to first, if lower [m]"),
        ParamSpec("RTL_TYPE", INT32, 0, 0, 1,
                  "Return destination: 0 the closest of home and the rally points, 1 the "
                  "closest rally point (home if none); direct path, lands there", (0, 1)),
        ParamSpec("COM_LOW_BAT_ACT", INT32, 0, 0, 3,
                  "Battery failsafe in flight: 0 warnings only, 2 land at BAT_CRIT_THR, 3 "
                  "return at BAT_CRIT_THR and land at BAT_EMERGEN_THR", (0, 2, 3)),
        ParamSpec("QC_BAT_FLT_T", REAL32, 600.0, 10.0, 36000.0,
                  "Simulated battery: time armed from full to empty [s] (ten times longer "
                  "disarmed)"),
        ParamSpec("COM_DISARM_LAND", REAL32, 1.0, -1.0, 20.0,
                  "Disarm this long after the landing detector sees the ground [s] (0 or "
                  "less: stay armed)"),
        ParamSpec("MPC_XY_VEL_MAX", REAL32, 5.0, 0.01, 20.0,
                  "Largest horizontal speed of a leg (mission, go to, return, orbit) [m/s]"),
        ParamSpec("CAL_GYRO0_ID", INT32, 1310988, 0, 2**31 - 1,
                  "Gyroscope calibrated (the simulated one: always)"),
        ParamSpec("CAL_ACC0_ID", INT32, 1310988, 0, 2**31 - 1,
                  "Accelerometer calibrated (the simulated one: always)"),
        ParamSpec("SYS_HAS_MAG", INT32, 0, 0, 1,
                  "Magnetometers (0: none; the heading comes from the pose tracker)"),
        ParamSpec("COM_RC_IN_MODE", INT32, 1, 0, 4, "Manual input source (1: MAVLink joystick)"),
        ParamSpec("SYS_AUTOSTART", INT32, 4001, 0, 9999999,
                  "Airframe (describes the simulation: a generic quadrotor)"),
        ParamSpec("SYS_AUTOCONFIG", INT32, 0, 0, 2, "Reset parameters on boot (not used)"),
        ParamSpec("MAV_SYS_ID", INT32, 1, 1, 250, "MAVLink system id (read at start)"),
        *_described(),
    ]


def _fixed(name, type_, value, desc):
    """A parameter that describes what the simulation is: it cannot be set otherwise."""
    return ParamSpec(name, type_, value, value, value, desc)


def _described() -> list[ParamSpec]:
    """What PX4 ground stations read on their setup pages and toolbar. The RC mapping,
    mode slots, battery pack and return delay describe the simulation (fixed values);
    the battery thresholds are settable: the levels of the battery failsafe
    (COM_LOW_BAT_ACT)."""
    no_rc = "no RC channel (the joystick comes as MANUAL_CONTROL, COM_RC_IN_MODE 1)"
    return [
        *(_fixed(f"RC_MAP_{axis}", INT32, 0, f"{axis.title()} RC channel: 0, {no_rc}")
          for axis in ("ROLL", "PITCH", "YAW", "THROTTLE")),
        _fixed("RC_MAP_FLTMODE", INT32, 0, f"Mode switch RC channel: 0, {no_rc}"),
        *(_fixed(f"COM_FLTMODE{i}", INT32, -1, "Mode of switch slot: -1, unassigned (no RC)")
          for i in range(1, 7)),
        _fixed("BAT1_N_CELLS", INT32, 3, "Battery cells in series (the simulated 3S pack)"),
        _fixed("BAT1_V_CHARGED", REAL32, 4.2, "Cell voltage when full [V] (simulated pack)"),
        _fixed("BAT1_V_EMPTY", REAL32, 3.5, "Cell voltage when empty [V] (simulated pack)"),
        ParamSpec("BAT_LOW_THR", REAL32, 0.15, 0.12, 0.5,
                  "Low battery level (fraction): a warning"),
        ParamSpec("BAT_CRIT_THR", REAL32, 0.07, 0.05, 0.25,
                  "Critical battery level (fraction): COM_LOW_BAT_ACT acts"),
        ParamSpec("BAT_EMERGEN_THR", REAL32, 0.05, 0.03, 0.1,
                  "Emergency battery level (fraction): it lands"),
        ParamSpec("COM_ARM_BAT_MIN", REAL32, 0.0, 0.0, 0.9,
                  "Minimum battery level to arm (fraction): 0, none; below "
                  "BAT_CRIT_THR it never arms"),
        _fixed("RTL_LAND_DELAY", REAL32, 0.0, "Return: wait over home before landing [s]: 0, "
               "it lands at once"),
    ]


class ParamStore:
    """The values, with validation; ``gains_check(candidate)`` checks the M inequalities
    (it raises ValueError with the reason)."""

    def __init__(self, table: list[ParamSpec],
                 gains_check: Callable[[dict[str, float]], None] | None = None):
        self.specs = {s.name: s for s in table}
        self.order = [s.name for s in table]
        self._index = {name: i for i, name in enumerate(self.order)}
        self.values = {s.name: float(s.default) for s in table}
        self._gains_check = gains_check

    def index(self, name: str) -> int:
        return self._index[name]

    def validate(self, name: str, value: float) -> str | None:
        """None if the set is acceptable, else the reason."""
        spec = self.specs.get(name)
        if spec is None:
            return f"unknown parameter {name}"
        if not isinstance(value, int | float) or isinstance(value, bool):
            return f"{name}: {value!r} is not a number"
        if not math.isfinite(value):
            return f"{name}: {value} is not a finite number"
        if spec.type == INT32 and value != int(value):
            return f"{name}: {value:g} is not an integer"
        if not spec.min <= value <= spec.max:
            return f"{name}: {value:g} is outside [{spec.min:g}, {spec.max:g}]"
        if spec.choices is not None and int(value) not in spec.choices:
            return f"{name}: {value:g} is not one of {', '.join(map(str, spec.choices))}"
        if name in GAIN_KEYS and self._gains_check is not None:
            candidate = dict(self.values)
            candidate[name] = value
            try:
                self._gains_check({GAIN_KEYS[k]: candidate[k] for k in GAIN_KEYS})
            except ValueError as e:
                return f"{name}: {e}"
        return None

    def set(self, name: str, value: float) -> str | None:
        """Set a value; returns the reason if rejected (the value is then kept)."""
        reason = self.validate(name, value)
        if reason is None:
            self.values[name] = float(value)
        return reason

    def gains(self) -> dict[str, float]:
        """The gains as flat controller names (a_z1, ..., M_phi4)."""
        return {key: self.values[name] for name, key in GAIN_KEYS.items()}


__all__ = ["GAIN_KEYS", "INT32", "REAL32", "UNITS", "ParamSpec", "ParamStore", "ParamType",
           "specs"]
