"""Flight modes at the wire: PX4's custom-mode encoding (custom_mode = main << 16 |
sub << 24; the auto sub-modes under main mode 4), the heartbeat's base-mode flags, and
the two ways a ground station asks for a mode (MAV_CMD_DO_SET_MODE, the legacy SET_MODE
message)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.vehicle import AUTO_MODES, MANUAL_MODES, FlightMode

M = FlightMode
#: PX4's (main, sub) of each flight mode
PX4 = {M.MANUAL: (1, 0), M.ALTCTL: (2, 0), M.POSCTL: (3, 0), M.OFFBOARD: (6, 0),
       M.STABILIZED: (7, 0), M.TAKEOFF: (4, 2), M.HOLD: (4, 3), M.MISSION: (4, 4),
       M.RTL: (4, 5), M.LAND: (4, 6), M.ORBIT: (3, 1)}
BY_PX4 = {v: k for k, v in PX4.items()}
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
