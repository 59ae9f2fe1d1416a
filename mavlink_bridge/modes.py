"""Flight modes at the wire: PX4's custom-mode encoding (custom_mode = main << 16 |
sub << 24; the auto sub-modes under main mode 4), the heartbeat's base-mode flags, and
the two ways a ground station asks for a mode (MAV_CMD_DO_SET_MODE, the legacy SET_MODE
message)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.dialects.v20 import development as dev  # the standard-modes messages

from quadcosim.cosim.vehicle import AUTO_MODES, MANUAL_MODES, FlightMode

M = FlightMode
#: PX4's (main, sub) of each flight mode
PX4 = {M.MANUAL: (1, 0), M.ALTCTL: (2, 0), M.POSCTL: (3, 0), M.OFFBOARD: (6, 0),
       M.STABILIZED: (7, 0), M.TAKEOFF: (4, 2), M.HOLD: (4, 3), M.MISSION: (4, 4),
       M.RTL: (4, 5), M.LAND: (4, 6), M.ORBIT: (3, 1)}
BY_PX4 = {v: k for k, v in PX4.items()}
#: MAVLink's standard mode of each flight mode, as PX4 maps its modes on a multicopter
#: (mode_util::getStandardModeFromNavState); the rest are NON_STANDARD
STANDARD = {M.POSCTL: dev.MAV_STANDARD_MODE_POSITION_HOLD, M.ORBIT: dev.MAV_STANDARD_MODE_ORBIT,
            M.ALTCTL: dev.MAV_STANDARD_MODE_ALTITUDE_HOLD,
            M.RTL: dev.MAV_STANDARD_MODE_SAFE_RECOVERY, M.MISSION: dev.MAV_STANDARD_MODE_MISSION,
            M.LAND: dev.MAV_STANDARD_MODE_LAND, M.TAKEOFF: dev.MAV_STANDARD_MODE_TAKEOFF}
#: The names PX4 gives its modes (AVAILABLE_MODES.mode_name), in the order listed
NAMES = {M.MANUAL: "Manual", M.STABILIZED: "Stabilized", M.ALTCTL: "Altitude",
         M.POSCTL: "Position", M.OFFBOARD: "Offboard", M.TAKEOFF: "Takeoff", M.HOLD: "Hold",
         M.MISSION: "Mission", M.RTL: "Return", M.LAND: "Land", M.ORBIT: "Orbit"}
AVAILABLE = tuple(NAMES)  # AVAILABLE_MODES.mode_index - 1 -> mode
GUIDED = AUTO_MODES | {M.OFFBOARD, M.POSCTL}


def custom_mode(mode: FlightMode) -> int:
    main, sub = PX4[mode]
    return (main << 16) | (sub << 24)


def from_px4(main: int, sub: int) -> FlightMode | None:
    """The flight mode of PX4's (main, sub); the sub mode counts under main modes 4 (auto)
    and 3 (position: sub mode 1 is orbit)."""
    if main == 3:
        return M.ORBIT if sub == 1 else M.POSCTL
    return BY_PX4.get((main, sub if main == 4 else 0))


def heartbeat(mode: FlightMode, armed: bool, autopilot: int):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if mode in MANUAL_MODES:
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if mode in GUIDED:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if mode in AUTO_MODES:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    state = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base,
                                             custom_mode(mode), state, 3)


def available_modes(index: int) -> list:
    """AVAILABLE_MODES for mode ``index`` (1 to the number of modes; 0: all of them)."""
    chosen = range(1, len(AVAILABLE) + 1) if index == 0 else (index,)
    return [dev.MAVLink_available_modes_message(
        len(AVAILABLE), i, STANDARD.get(AVAILABLE[i - 1], dev.MAV_STANDARD_MODE_NON_STANDARD),
        custom_mode(AVAILABLE[i - 1]), 0, NAMES[AVAILABLE[i - 1]].encode()) for i in chosen]


def current_mode(mode: FlightMode):
    """CURRENT_MODE (the intended mode is not known apart: 0)."""
    return dev.MAVLink_current_mode_message(
        STANDARD.get(mode, dev.MAV_STANDARD_MODE_NON_STANDARD), custom_mode(mode), 0)


def set_mode_command(p) -> tuple[str, dict] | tuple[int, str]:
    """MAV_CMD_DO_SET_MODE(base, main, sub): the vehicle's command, or (result, why)."""
    if not all(math.isfinite(v) for v in p[:3]):
        return mavlink.MAV_RESULT_DENIED, "Mode denied: mode numbers not finite"
    base, main, sub = int(p[0]), int(p[1]), int(p[2])
    if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return mavlink.MAV_RESULT_UNSUPPORTED, "Only custom (PX4) modes are supported"
    mode = from_px4(main, sub)
    if mode is None:
        return mavlink.MAV_RESULT_DENIED, f"Unknown mode {main}/{sub}"
    return "mode", {"mode": mode}


def on_set_mode(bridge, link, msg) -> None:
    """The legacy SET_MODE message (MAVProxy's ``mode``): no answer but the heartbeat."""
    mode = from_px4((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
    if mode is None:
        bridge.statustext(f"Unknown mode {(msg.custom_mode >> 16) & 0xFF}/"
                          f"{(msg.custom_mode >> 24) & 0xFF}", mavlink.MAV_SEVERITY_WARNING)
        return
    bridge.to_vehicle("mode", {"mode": mode})
