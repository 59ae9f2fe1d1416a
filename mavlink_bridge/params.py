"""The vehicle's MAVLink parameters: the controller's gains and bounds, the takeoff
altitude, and the settings a PX4 ground station looks for.

Values travel PX4's way: a REAL32 parameter as its float, an INT32 one bytewise (its
four bytes reinterpreted as the float field). A set arrives with a type; an INT32
parameter set with type REAL32 (as MAVProxy sends) is read as a number. Every set is
validated (finite, within bounds, and, for the saturation levels, the inequalities (42),
(47), (54)); a rejected set keeps the value.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: int
    default: float
    min: float
    max: float
    description: str


def _gain(name, default, desc, lo=1e-6, hi=1e3):
    return ParamSpec(name, REAL32, default, lo, hi, desc)


#: Controller parameters by name -> (scenario controller key)
GAIN_KEYS = {
    "QC_A_Z1": "a_z1", "QC_A_Z2": "a_z2", "QC_A_PSI1": "a_psi1", "QC_A_PSI2": "a_psi2",
    **{f"QC_M_THETA{i}": f"M_theta{i}" for i in range(1, 5)},
    **{f"QC_M_PHI{i}": f"M_phi{i}" for i in range(1, 5)},
}


def specs(gains: dict[str, float]) -> list[ParamSpec]:
    """The parameter table, with the gains' defaults (flat names, Gains.as_mapping())."""
    gain_specs = [_gain(name, gains[key],
                   f"{key} of the paper's law ((25), (26), (61), (66))")
             for name, key in GAIN_KEYS.items()]
    return gain_specs + [
        ParamSpec("MIS_TAKEOFF_ALT", REAL32, 0.5, 0.05, 20.0,
                  "Takeoff altitude above home [m] (NAV_TAKEOFF without altitude)"),
        ParamSpec("QC_MIS_SPEED", REAL32, 0.3, 0.01, 5.0,
                  "Speed along mission legs, repositioning and landing [m/s]"),
        ParamSpec("QC_ACC_RAD", REAL32, 0.1, 0.01, 10.0, "Waypoint acceptance radius [m]"),
        ParamSpec("QC_MAN_THR", INT32, 1, 0, 1, "Throttle from the joystick in manual modes"),
        ParamSpec("QC_MAN_YAW", INT32, 1, 0, 1, "Yaw from the joystick in manual modes"),
        ParamSpec("QC_MAN_PITCH", INT32, 1, 0, 1, "Pitch from the joystick in manual modes"),
        ParamSpec("QC_MAN_ROLL", INT32, 1, 0, 1, "Roll from the joystick in manual modes"),
        ParamSpec("QC_MAN_TAU_MAX", REAL32, 0.5, 0.0, 2.0,
                  "Full-stick yaw, pitch or roll input tau~ [rad/s^2]"),
        ParamSpec("COM_RC_LOSS_T", REAL32, 1.0, 0.1, 35.0,
                  "Joystick loss timeout: manual axes return to automatic hold [s]"),
        ParamSpec("COM_RC_IN_MODE", INT32, 1, 0, 4, "Manual input source (1: MAVLink joystick)"),
        ParamSpec("SYS_AUTOSTART", INT32, 4001, 0, 9999999,
                  "Airframe (describes the simulation: a generic quadrotor)"),
        ParamSpec("SYS_AUTOCONFIG", INT32, 0, 0, 2, "Reset parameters on boot (not used)"),
        ParamSpec("MAV_SYS_ID", INT32, 1, 1, 250, "MAVLink system id (read at start)"),
    ]


def encode(spec: ParamSpec, value: float) -> float:
    """The float field of PARAM_VALUE for a value: INT32 bytewise, REAL32 as is."""
    if spec.type == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode(spec: ParamSpec, raw: float, wire_type: int) -> float:
    """The value of a PARAM_SET's float field, given the type it was sent with."""
    if spec.type == INT32 and wire_type in (INT32, mavlink.MAV_PARAM_TYPE_UINT32,
                                            mavlink.MAV_PARAM_TYPE_INT16,
                                            mavlink.MAV_PARAM_TYPE_UINT16,
                                            mavlink.MAV_PARAM_TYPE_INT8,
                                            mavlink.MAV_PARAM_TYPE_UINT8):
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


class ParamStore:
    """The values, with validation; ``gains_check(candidate)`` checks the M inequalities."""

    def __init__(self, table: list[ParamSpec], gains_check):
        self.specs = {s.name: s for s in table}
        self.order = [s.name for s in table]
        self.values = {s.name: float(s.default) for s in table}
        self._gains_check = gains_check

    def index(self, name: str) -> int:
        return self.order.index(name)

    def validate(self, name: str, value: float) -> str | None:
        """None if the set is acceptable, else the reason."""
        spec = self.specs.get(name)
        if spec is None:
            return f"unknown parameter {name}"
        if not math.isfinite(value):
            return f"{name}: {value} is not a finite number"
        if spec.type == INT32 and value != int(value):
            return f"{name}: {value:g} is not an integer"
        if not spec.min <= value <= spec.max:
            return f"{name}: {value:g} is outside [{spec.min:g}, {spec.max:g}]"
        if name in GAIN_KEYS:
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
