"""Hostile field values, in-process: every message type the vehicle handles, with NaN,
+-inf, huge and out-of-range values in its fields, fed through the bridge's receiving
path (``MavlinkBridge._frame``, as the receiver thread feeds it) one communication point
at a time (tests/vehicle.py's SteppedVehicle, unpaced).

What is expected comes from MAVLink's message and command definitions and from what
docs/mavlink.md promises, not from the bridge's range table (mavlink_bridge/wire.py):

- no exception escapes and none is even caught (the bridge counts contained failures in
  ``counters["failures"]``): every hostile value is refused by a check, or is one the
  vehicle may take;
- the vehicle still answers (a parameter read, a command) after every example;
- its state stays sane (finite, within the documented bounds and flight envelope);
- every command is answered by one COMMAND_ACK, every parameter write by PARAM_VALUE
  or PARAM_ERROR;
- a hostile value in a field the vehicle uses (the cases below, each named after the
  MAVLink field) is refused with the protocol's refusal and changes nothing else.
"""

from __future__ import annotations

import logging
import math
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from quadcosim.mavlink_bridge import command_protocol, frames
from quadcosim.mavlink_bridge.bridge import DISPATCH, MavlinkBridge
from quadcosim.mavlink_bridge.links import READ_ANSWERS_BURST, READ_ANSWERS_PER_S_PER_SOURCE

from vehicle import SteppedVehicle

NAN, INF = math.nan, math.inf
F32_MAX = 3.4028234663852886e38
HUGE = [F32_MAX, -F32_MAX, 1e20, -1e20]
NON_FINITE = [NAN, INF, -INF]
HOSTILE_FLOATS = NON_FINITE + HUGE

#: The message types the vehicle takes (docs/mavlink.md)
HANDLED = ["HEARTBEAT", "REQUEST_DATA_STREAM", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST",
           "PARAM_SET", "MISSION_REQUEST_LIST", "COMMAND_LONG", "COMMAND_INT", "SET_MODE",
           "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_REQUEST",
           "MISSION_REQUEST_INT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
           "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "MANUAL_CONTROL",
           "FILE_TRANSFER_PROTOCOL"]
#: The commands it supports (docs/mavlink.md), by MAVLink number
COMMANDS = [400, 22, 21, 20, 176, 300, 192, 511, 512, 519, 520, 410, 178]
MODES = {"manual", "stabilized", "altctl", "posctl", "offboard", "takeoff", "hold", "mission",
         "rtl", "land"}
INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535),
              "int16_t": (-32768, 32767), "uint32_t": (0, 2**32 - 1),
              "int32_t": (-2**31, 2**31 - 1)}
REFUSED = {mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED,
           mavlink.MAV_RESULT_TEMPORARILY_REJECTED}

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def pack(msg) -> bytes:
    return bytes(msg.pack(GCS))


def cmd(command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(1, 1, command, 0, *p)


def cmd_int(command, frame, x, y, z, *params):
    p = list(params) + [0.0] * (4 - len(params))
    return mavlink.MAVLink_command_int_message(1, 1, frame, command, 0, 0, *p, x, y, z)


def acks(sent, command=None):
    return [m for m in sent if m.get_type() == "COMMAND_ACK"
            and (command is None or m.command == command)]


def of_type(sent, mtype):
    return [m for m in sent if m.get_type() == mtype]


# ---- the vehicle ----------------------------------------------------------------------

def take_off(v: SteppedVehicle):
    assert acks(v.step(pack(cmd(400, 1))), 400)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert acks(v.step(pack(cmd(22, 0, 0, 0, NAN, NAN, NAN, NAN))), 22)[0].result == 0
    for _ in range(400):
        v.step()
        if v.bridge.mode == "hold" and v.bridge.landed == mavlink.MAV_LANDED_STATE_IN_AIR:
            break
    assert v.bridge.mode == "hold" and abs(v.bridge.snapshot.z - 0.5) < 0.05


def waypoint(home, n, e, up, seq=0, command=mavlink.MAV_CMD_NAV_WAYPOINT, param1=0.0):
    lat, lon, _ = frames.global_from_ned(home, n, e, 0.0)
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1, param1, 0, 0,
        NAN, frames.degE7(lat), frames.degE7(lon), up, 0)


def upload(v: SteppedVehicle, items) -> list:
    sent = v.step(pack(mavlink.MAVLink_mission_count_message(1, 1, len(items), 0)))
    for it in items:
        sent += v.step(pack(it))
    return sent


@pytest.fixture
def flying():
    """Armed, holding 0.5 m above home, with a two-waypoint mission stored: one vehicle
    for all the examples of a test."""
    v = SteppedVehicle()
    take_off(v)
    home = v.bridge.home
    sent = upload(v, [waypoint(home, 0.5, 0, 0.5, 0), waypoint(home, 0.5, 0.5, 0.5, 1)])
    assert of_type(sent, "MISSION_ACK")[-1].type == mavlink.MAV_MISSION_ACCEPTED
    yield v
    v.close()


def state(b: MavlinkBridge):
    """What the vehicle does: everything a request may change."""
    c = b.controller
    return {"mode": b.mode, "armed": b.armed, "takeoff_alt": b.takeoff_alt, "landed": b.landed,
            "reference": id(b.vehicle.trajectory), "params": dict(b.params.values),
            "mission": (id(b.mission), len(b.mission)), "current": b.vehicle.mission_current,
            "intervals": dict(b.intervals), "manual": dict(b.vehicle.stick),
            "axes": dict(c.modes), "controller_armed": c.armed, "gains": c.gains}


def assert_sane(b: MavlinkBridge):
    assert b.counters["failures"] == 0, "a handler raised (contained)"
    assert b.mode in MODES
    ref = b.vehicle.trajectory
    pts = getattr(ref, "points", None) or [(ref.x, ref.y, ref.z)]
    for x, y, z in pts:
        assert all(math.isfinite(u) for u in (x, y, z)), ref
        assert math.hypot(x, y) <= 1000 + 1e-6 and -0.2 <= z <= 100, ref
    assert math.isfinite(ref.psi) and abs(ref.psi) < 100, ref
    for name, value in b.params.values.items():
        spec = b.params.specs[name]
        assert math.isfinite(value) and spec.min <= value <= spec.max, (name, value)
    assert b.takeoff_alt is None or 0.05 <= b.takeoff_alt <= 20.0
    for item in b.mission:
        assert item.problem() is None, item
        assert all(u is None or math.isfinite(u) for u in (item.x, item.y, item.z)), item
        assert 0 <= item.loiter <= 3600, item
    assert 0 <= b.vehicle.mission_current <= max(len(b.mission) - 1, 0)
    for name, interval in b.intervals.items():
        assert math.isfinite(interval) and 0 <= interval <= 3600, (name, interval)
    assert all(-1000 <= b.vehicle.stick[k] <= 1000 for k in ("x", "y", "z", "r")), \
        b.vehicle.stick


def assert_answers(v: SteppedVehicle):
    """A parameter read and a command are answered at the next point (the read once the
    source's budget of read answers allows it: see below)."""
    read = pack(mavlink.MAVLink_param_request_read_message(1, 1, b"SYS_AUTOSTART", -1))
    limited = v.bridge.counters["read_limited"]
    sent = v.step(read, pack(cmd(512, 148)))
    if not of_type(sent, "PARAM_VALUE") and v.bridge.counters["read_limited"] > limited:
        # the budget was spent to its last answers by the examples' parameter lists
        # without being exceeded by them: the read is answered once it has refilled
        time.sleep(READ_ANSWERS_BURST / READ_ANSWERS_PER_S_PER_SOURCE + 0.05)
        sent += v.step(read)
    assert [m.param_id for m in of_type(sent, "PARAM_VALUE")] == ["SYS_AUTOSTART"], sent
    assert [m.result for m in acks(sent, 512)] == [mavlink.MAV_RESULT_ACCEPTED], sent


def test_every_handled_type_is_in_the_fuzz():
    handlers = set(DISPATCH)
    assert handlers | {"HEARTBEAT", "REQUEST_DATA_STREAM"} == set(HANDLED)


# ---- any field, any value -------------------------------------------------------------

def _float():
    return st.one_of(st.sampled_from(HOSTILE_FLOATS + [0.0, 1.0, -1.0]),
                     st.floats(width=32))


def _int(ctype):
    lo, hi = INT_RANGES[ctype]
    edges = [lo, hi, 0, 1, hi - 1] + ([-1] if lo < 0 else [])
    return st.one_of(st.sampled_from(edges), st.integers(lo, hi))


FRAMES = st.sampled_from([0, 1, 2, 3, 5, 6, 8, 10, 11, 255])
SPECIAL = {
    "target_system": st.sampled_from([1, 1, 1, 0, 7]),
    "target_component": st.sampled_from([1, 1, 1, 0, 190]),
    "target": st.sampled_from([1, 1, 0, 7]),
    "command": st.sampled_from(COMMANDS + [31999, 0, 65535]),
    "frame": FRAMES, "coordinate_frame": FRAMES,
    "mission_type": st.sampled_from([0, 0, 1, 2, 255, 9]),
    "param_id": st.one_of(st.sampled_from([b"MIS_TAKEOFF_ALT", b"QC_A_Z1", b"QC_MAN_THR",
                                           b"QC_M_PHI2", b"COM_RC_LOSS_T", b"QC_MIS_SPEED"]),
                          st.binary(max_size=16)),
    "param_type": st.one_of(st.integers(1, 10), st.integers(0, 255)),
    "seq": st.one_of(st.sampled_from([0, 0, 1, 65535]), st.integers(0, 65535)),
    "type_mask": st.one_of(st.sampled_from([0, 0b110111111000, 0b100111111000, 65535]),
                           st.integers(0, 65535)),
    "custom_mode": st.one_of(st.sampled_from([4 << 16 | 3 << 24, 6 << 16, 4 << 16 | 4 << 24,
                                              4 << 16 | 6 << 24, 2**32 - 1]),
                             st.integers(0, 2**32 - 1)),
    "base_mode": st.sampled_from([1, 0, 129, 255]),
}


@st.composite
def hostile_message(draw, mtype=None):
    mtype = mtype or draw(st.sampled_from(HANDLED))
    cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{mtype}")]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = []
    for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        if name in SPECIAL:
            values.append(draw(SPECIAL[name]))
        elif ctype == "char":
            values.append(draw(st.binary(max_size=lengths[name])))
        elif lengths[name]:
            elem = _float() if ctype == "float" else _int(ctype)
            values.append(draw(st.lists(elem, min_size=lengths[name], max_size=lengths[name])))
        else:
            values.append(draw(_float() if ctype == "float" else _int(ctype)))
    return cls(*values)


def for_us(msg) -> bool:
    target = getattr(msg, "target_system", getattr(msg, "target", 0))
    return target in (0, 1) and getattr(msg, "target_component", 0) in (0, 1)


@settings(max_examples=600, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(hostile_message(), min_size=1, max_size=3))
def test_any_value_in_any_field_is_contained_and_the_vehicle_answers(flying, msgs):
    v, b = flying, flying.bridge
    frames_ = [pack(m) for m in msgs]
    limited = b.counters["read_limited"]
    if any(m.get_type() in ("MISSION_ITEM", "MISSION_ITEM_INT") for m in msgs):
        v.step(pack(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)))  # an upload is on
    sent = v.step(*frames_) + v.step()
    assert_sane(b)
    for m in msgs:
        if not for_us(m):
            continue
        if m.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
            assert acks(sent, m.command), f"no COMMAND_ACK for {m}"
        if m.get_type() == "PARAM_SET":
            assert of_type(sent, "PARAM_VALUE") or of_type(sent, "PARAM_ERROR"), m
        if m.get_type() == "FILE_TRANSFER_PROTOCOL" and \
                b.counters["read_limited"] == limited:  # an ACK or a NAK (MAVLink FTP)
            assert of_type(sent, "FILE_TRANSFER_PROTOCOL"), m
    if b.counters["read_limited"] > limited:
        # the examples' parameter lists (one answer per parameter each) spent this
        # source's budget of read answers (links.READ_ANSWERS_*): the read below is
        # answered once the budget has refilled, as a ground station's retry would be
        time.sleep(READ_ANSWERS_BURST / READ_ANSWERS_PER_S_PER_SOURCE + 0.05)
    assert_answers(v)
    if b.mode != "hold":  # back to holding, where the vehicle was
        v.step(pack(cmd(176, 1, 4, 3)))


# ---- a hostile value in a field the vehicle uses --------------------------------------

def _home_e7(v):
    lat, lon, _ = frames.global_from_ned(v.bridge.home, 0.2, 0.2, 0.0)
    return frames.degE7(lat), frames.degE7(lon)


def _item(v, **fields):
    lat, lon = _home_e7(v)
    f = {"frame": mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
         "command": mavlink.MAV_CMD_NAV_WAYPOINT, "param1": 0.0, "x": lat, "y": lon, "z": 0.6}
    f.update(fields)
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, 0, f["frame"], f["command"], 0, 1, f["param1"], 0, 0, NAN, f["x"], f["y"], f["z"],
        0)


def _item_float(v, frame, **fields):
    lat, lon, _ = frames.global_from_ned(v.bridge.home, 0.2, 0.2, 0.0)
    f = {"x": lat, "y": lon, "z": 0.6}
    f.update(fields)
    return mavlink.MAVLink_mission_item_message(
        1, 1, 0, frame, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, NAN, f["x"], f["y"], f["z"],
        0)


def _setpoint(x=0.2, y=0.1, z=-0.6, yaw=0.0, mask=0b100111111000):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0)


def _setpoint_global(v, lat=None, lon=None, alt=0.6):
    la, lo = _home_e7(v)
    return mavlink.MAVLink_set_position_target_global_int_message(
        0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
        la if lat is None else lat, lo if lon is None else lon, alt, 0, 0, 0, 0, 0, 0, 0, 0)


def _reposition(v, lat=None, lon=None, alt=None, yaw=NAN):
    la, lo = _home_e7(v)
    return cmd(192, -1, 0, 0, yaw, la / 1e7 if lat is None else lat,
               lo / 1e7 if lon is None else lon, v.bridge.home[2] + 0.6 if alt is None else alt)


OFFBOARD = [cmd(176, 1, 6, 0)]
INT32 = [2**31 - 1, -2**31]
FLOAT_ITEM_FRAMES = [mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                     mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT]
#: name -> (set-up messages, the request with a value in the named field, the values
#: that MAVLink gives no meaning to there, the answer expected: "ack" a refusing
#: COMMAND_ACK, "mission" a refusing MISSION_ACK, "param" PARAM_ERROR, "text" a STATUSTEXT,
#: None no answer (MANUAL_CONTROL has none))
CASES = {
    "ARM_DISARM.param1": ([], lambda v, x: cmd(400, x), HOSTILE_FLOATS + [0.5, 2.0], "ack"),
    "NAV_TAKEOFF.param7": ([], lambda v, x: cmd(22, 0, 0, 0, NAN, NAN, NAN, x), [INF, -INF] + HUGE,
                           "ack"),
    "DO_SET_MODE.param1": ([], lambda v, x: cmd(176, x, 6, 0), HOSTILE_FLOATS, "ack"),
    "DO_SET_MODE.param2": ([], lambda v, x: cmd(176, 1, x, 0), HOSTILE_FLOATS + [6.5], "ack"),
    "DO_SET_MODE.param3": ([], lambda v, x: cmd(176, 1, 4, x), HOSTILE_FLOATS, "ack"),
    "DO_REPOSITION.param5": ([], lambda v, x: _reposition(v, lat=x), [INF, -INF] + HUGE, "ack"),
    "DO_REPOSITION.param6": ([], lambda v, x: _reposition(v, lon=x), [INF, -INF] + HUGE, "ack"),
    "DO_REPOSITION.param7": ([], lambda v, x: _reposition(v, alt=x), [INF, -INF] + HUGE, "ack"),
    "DO_REPOSITION.param4": ([], lambda v, x: _reposition(v, yaw=x), [INF, -INF] + HUGE, "ack"),
    # COMMAND_INT: INT32_MAX in x, y and NaN in z keep the current value (QGC's Pause)
    "COMMAND_INT.DO_REPOSITION.x": ([], lambda v, x: cmd_int(192, 0, x, _home_e7(v)[1], 0.6),
                                    [-2**31, 2**31 - 2], "ack"),
    "COMMAND_INT.DO_REPOSITION.y": ([], lambda v, x: cmd_int(192, 0, _home_e7(v)[0], x, 0.6),
                                    [-2**31, 2**31 - 2], "ack"),
    "COMMAND_INT.DO_REPOSITION.z": ([], lambda v, x: cmd_int(192, 0, *_home_e7(v), x),
                                    [INF, -INF] + HUGE, "ack"),
    "SET_MESSAGE_INTERVAL.param1": ([], lambda v, x: cmd(511, x, 50000), HOSTILE_FLOATS + [-1.0],
                                    "ack"),
    "SET_MESSAGE_INTERVAL.param2": ([], lambda v, x: cmd(511, 30, x), HOSTILE_FLOATS + [-5.0],
                                    "ack"),
    "REQUEST_MESSAGE.param1": ([], lambda v, x: cmd(512, x), HOSTILE_FLOATS + [-148.0], "ack"),
    "REQUEST_MESSAGE.AVAILABLE_MODES.param2": ([], lambda v, x: cmd(512, 435, x),
                                               HOSTILE_FLOATS + [-1.0, 2.5, 12.0], "ack"),
    "DO_CHANGE_SPEED.param2": ([], lambda v, x: cmd(178, 1, x), HOSTILE_FLOATS, "ack"),
    "MISSION_START.param1": ([], lambda v, x: cmd(300, x), [INF, -INF] + HUGE + [-5.0], "ack"),
    "SET_POSITION_TARGET_LOCAL_NED.x": (OFFBOARD, lambda v, x: _setpoint(x=x), HOSTILE_FLOATS,
                                        "text"),
    "SET_POSITION_TARGET_LOCAL_NED.y": (OFFBOARD, lambda v, x: _setpoint(y=x), HOSTILE_FLOATS,
                                        "text"),
    "SET_POSITION_TARGET_LOCAL_NED.z": (OFFBOARD, lambda v, x: _setpoint(z=x), HOSTILE_FLOATS,
                                        "text"),
    "SET_POSITION_TARGET_LOCAL_NED.yaw": (OFFBOARD, lambda v, x: _setpoint(yaw=x),
                                          HOSTILE_FLOATS, "text"),
    "SET_POSITION_TARGET_GLOBAL_INT.lat_int": (OFFBOARD, lambda v, x: _setpoint_global(v, lat=x),
                                               INT32, "text"),
    "SET_POSITION_TARGET_GLOBAL_INT.lon_int": (OFFBOARD, lambda v, x: _setpoint_global(v, lon=x),
                                               INT32, "text"),
    "SET_POSITION_TARGET_GLOBAL_INT.alt": (OFFBOARD, lambda v, x: _setpoint_global(v, alt=x),
                                           HOSTILE_FLOATS, "text"),
    "MISSION_ITEM_INT.x": ("upload", lambda v, x: _item(v, x=x), INT32, "mission"),
    "MISSION_ITEM_INT.y": ("upload", lambda v, x: _item(v, y=x), INT32, "mission"),
    "MISSION_ITEM_INT.z": ("upload", lambda v, x: _item(v, z=x), HOSTILE_FLOATS, "mission"),
    "MISSION_ITEM_INT.LOITER_TIME.param1": (
        "upload", lambda v, x: _item(v, command=mavlink.MAV_CMD_NAV_LOITER_TIME, param1=x),
        HOSTILE_FLOATS + [-1.0], "mission"),
    **{f"MISSION_ITEM.frame{fr}.{name}": (
        "upload", lambda v, x, fr=fr, name=name: _item_float(v, fr, **{name: x}),
        HOSTILE_FLOATS, "mission") for fr in FLOAT_ITEM_FRAMES for name in ("x", "y", "z")},
    "PARAM_SET.param_value": ([], lambda v, x: mavlink.MAVLink_param_set_message(
        1, 1, b"MIS_TAKEOFF_ALT", x, mavlink.MAV_PARAM_TYPE_REAL32), HOSTILE_FLOATS, "param"),
    **{f"MANUAL_CONTROL.{k}": ([], lambda v, x, k=k: mavlink.MAVLink_manual_control_message(
        1, **{"x": 0, "y": 0, "z": 500, "r": 0, "buttons": 0, k: x}), [32767, -32768, 1001],
        None) for k in ("x", "y", "z", "r")},
}


@st.composite
def hostile_request(draw):
    name = draw(st.sampled_from(sorted(CASES)))
    return name, draw(st.sampled_from(CASES[name][2]))


def _prepare(v, setup):
    if setup == "upload":
        sent = v.step(pack(mavlink.MAVLink_mission_count_message(1, 1, 1, 0)))
        assert of_type(sent, "MISSION_REQUEST_INT"), sent
    else:
        for m in setup:
            assert acks(v.step(pack(m)))[0].result == mavlink.MAV_RESULT_ACCEPTED
    v.step()


@settings(max_examples=250, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(hostile_request())
def test_a_hostile_value_in_a_used_field_is_refused_and_changes_nothing(flying, case):
    name, value = case
    v, b = flying, flying.bridge
    setup, build, _, answer = CASES[name]
    _prepare(v, setup)
    before = state(b)
    sent = v.step(pack(build(v, value))) + v.step()
    after = state(b)
    assert after == before, {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    if answer == "ack":
        assert [m.result for m in acks(sent)] and all(m.result in REFUSED for m in acks(sent)), \
            (name, value, sent)
    elif answer == "mission":
        assert [m.type for m in of_type(sent, "MISSION_ACK")] and \
            all(m.type != mavlink.MAV_MISSION_ACCEPTED for m in of_type(sent, "MISSION_ACK"))
        assert b.mission_upload is None  # the refused upload is over
    elif answer == "param":
        assert of_type(sent, "PARAM_ERROR"), sent
    elif answer == "text":  # STATUSTEXT (sent unless too many warnings come at once)
        assert "rejected" in b.statustexts[-1], b.statustexts[-3:]
    assert_sane(b)
    assert_answers(v)
    if b.mode != "hold":
        v.step(pack(cmd(176, 1, 4, 3)))


def test_the_requests_of_the_cases_are_accepted_with_sane_values():
    """The base request of every case above is one the vehicle takes (so the cases test
    the hostile value, not a request refused for another reason)."""
    sane = {"ARM_DISARM.param1": 1.0, "NAV_TAKEOFF.param7": 1.0, "DO_SET_MODE.param1": 1.0,
            "DO_SET_MODE.param2": 6.0, "DO_SET_MODE.param3": 3.0}
    v = SteppedVehicle()
    try:
        take_off(v)
        home = v.bridge.home
        upload(v, [waypoint(home, 0.5, 0, 0.5, 0), waypoint(home, 0.5, 0.5, 0.5, 1)])
        for name, (_setup, build, _, answer) in sorted(CASES.items()):
            if answer != "ack" or name.startswith(("ARM_", "MISSION_START")):
                continue
            default = {"DO_REPOSITION.param4": None, "DO_REPOSITION.param5": None,
                       "DO_REPOSITION.param6": None, "DO_REPOSITION.param7": None}
            if name in default:
                msg = _reposition(v)
            elif name.startswith("COMMAND_INT"):
                msg = cmd_int(192, 0, *_home_e7(v), home[2] + 0.6)
            elif name.startswith("SET_MESSAGE_INTERVAL"):
                msg = cmd(511, 30, 100000)
            elif name.startswith("REQUEST_MESSAGE.AVAILABLE_MODES"):
                msg = cmd(512, 435, 3.0)
            elif name.startswith("REQUEST_MESSAGE"):
                msg = cmd(512, 148)
            elif name.startswith("DO_CHANGE_SPEED"):
                msg = cmd(178, 1, 0.4)
            else:
                msg = build(v, sane[name])
            assert acks(v.step(pack(msg)))[0].result == mavlink.MAV_RESULT_ACCEPTED, name
            v.step(pack(cmd(176, 1, 4, 3)))
        _prepare(v, OFFBOARD)
        ref = v.bridge.vehicle.trajectory
        v.step(pack(_setpoint()))
        v.step()
        assert v.bridge.vehicle.trajectory is not ref, "a sane setpoint is flown"
        ref = v.bridge.vehicle.trajectory
        v.step(pack(_setpoint_global(v)))
        v.step()
        assert v.bridge.vehicle.trajectory is not ref, "a sane global setpoint is flown"
        v.step(pack(cmd(176, 1, 4, 3)))
        for build in (lambda: _item(v), lambda: _item(v, command=19, param1=2.0),
                      *[lambda fr=fr: _item_float(v, fr) for fr in FLOAT_ITEM_FRAMES]):
            _prepare(v, "upload")
            acks_ = of_type(v.step(pack(build())), "MISSION_ACK")
            assert [a.type for a in acks_] == [mavlink.MAV_MISSION_ACCEPTED], acks_
        assert not of_type(v.step(pack(mavlink.MAVLink_param_set_message(
            1, 1, b"MIS_TAKEOFF_ALT", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))), "PARAM_ERROR")
        assert v.bridge.params.values["MIS_TAKEOFF_ALT"] == 1.0
        assert v.bridge.counters["failures"] == 0
    finally:
        v.close()


# ---- the findings, by name ------------------------------------------------------------

def test_mission_item_frame_6_with_infinite_x_is_refused_and_serve_flies_on():
    """MISSION_ITEM (float form), frame 6, x = +inf: OverflowError in _on_mission_item
    stopped serve."""
    v = SteppedVehicle()
    try:
        upload_start = v.step(pack(mavlink.MAVLink_mission_count_message(1, 1, 1, 0)))
        assert of_type(upload_start, "MISSION_REQUEST_INT")
        sent = v.step(pack(mavlink.MAVLink_mission_item_message(
            1, 1, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
            0, 1, 0, 0, 0, 0, INF, 2.7956, 1.0, 0)))
        assert v.alive, v.error
        assert [m.type for m in of_type(sent, "MISSION_ACK")] == \
            [mavlink.MAV_MISSION_INVALID_PARAM5_X]
        assert v.bridge.mission == []
        assert_answers(v)
    finally:
        v.close()


def test_a_failing_handler_is_contained_counted_logged_once_and_answered(caplog,
                                                                         monkeypatch):
    v = SteppedVehicle()
    try:
        def broken(bridge, p, global_int):
            raise RuntimeError("broken on purpose")

        monkeypatch.setitem(command_protocol.COMMANDS, mavlink.MAV_CMD_GET_HOME_POSITION,
                            broken)
        monkeypatch.setitem(DISPATCH, "MISSION_SET_CURRENT", lambda b, link, msg: 1 / 0)
        caplog.set_level(logging.ERROR, logger="quadcosim.mavlink_bridge.bridge")
        for _ in range(3):
            sent = v.step(pack(cmd(410)))
            assert [m.result for m in acks(sent, 410)] == [mavlink.MAV_RESULT_FAILED]
            sent = v.step(pack(mavlink.MAVLink_mission_set_current_message(1, 1, 0)))
            assert [m.type for m in of_type(sent, "MISSION_ACK")] == [mavlink.MAV_MISSION_ERROR]
        assert v.alive
        assert v.bridge.counters["failures"] == 6
        logged = sorted(r.getMessage().split("(")[0] for r in caplog.records
                        if "contained failure" in r.getMessage())
        assert logged == ["contained failure in COMMAND_LONG ",
                          "contained failure in MISSION_SET_CURRENT "], logged
        assert_answers(v)
    finally:
        v.close()


def test_only_the_latest_setpoint_of_a_point_is_flown_and_not_another_vehicles():
    """Setpoints are a stream: of those arriving between two points, the latest for this
    vehicle is flown; one for another vehicle on the same link, after it, does not
    replace it."""
    v = SteppedVehicle()
    try:
        take_off(v)
        _prepare(v, OFFBOARD)
        other = _setpoint(x=0.9)
        other.target_system = 7
        v.step(pack(_setpoint(x=0.1)), pack(_setpoint(x=0.3)), pack(other))
        ref = v.bridge.vehicle.trajectory
        assert (ref.x, ref.y, ref.z) == pytest.approx((0.3, -0.1, 0.6)), ref
        assert v.bridge.counters["other_system"] == 1
    finally:
        v.close()
