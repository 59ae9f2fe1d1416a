"""The parameter protocol (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET, answered
by PARAM_VALUE, or PARAM_ERROR as PX4 does) over the vehicle's parameter store
(cosim/params.py). A set goes to the vehicle as its ``param`` command (so that it applies
at a communication point); the value kept or set is broadcast."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from quadcosim.cosim.controller import gains_from_mapping
from quadcosim.cosim.vehicle import CommandResult

from . import wire
from .params import GAIN_KEYS, decode, encode


def value(b, name: str):
    params = b.params
    spec = params.specs[name]
    return mavlink.MAVLink_param_value_message(
        name.encode(), encode(spec, params.values[name]), spec.type, len(params.order),
        params.index(name))


def error(link, msg, name: str, index: int, code: int) -> None:
    link.send(mavlink.MAVLink_param_error_message(
        msg.get_srcSystem(), msg.get_srcComponent(), name.encode()[:16], index, code))


def on_request_list(b, link, msg) -> None:
    for name in b.params.order:
        link.send(value(b, name))


def on_request_read(b, link, msg) -> None:
    params = b.params
    name = wire.param_id(msg) if msg.param_index < 0 else None
    if name is None and 0 <= msg.param_index < len(params.order):
        name = params.order[msg.param_index]
    if name in params.specs:
        link.send(value(b, name))
    else:
        error(link, msg, wire.param_id(msg) or "", msg.param_index,
              mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)


def on_set(b, link, msg) -> None:
    name = wire.param_id(msg)
    spec = b.params.specs.get(name)
    if spec is None:
        b.statustext(f"unknown parameter {name or repr(msg.param_id)}"[:100],
                     mavlink.MAV_SEVERITY_WARNING)
        error(link, msg, name or "", -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
        return

    def done(result) -> None:
        b.broadcast(value(b, name))
        if not result.accepted:  # the value kept (above), and why
            error(link, msg, name, b.params.index(name),
                  mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)

    v = decode(spec, msg.param_value, msg.param_type)
    if b.vehicle is not None:
        b.to_vehicle("param", {"name": name, "value": v}, on_result=done)
        return
    reason = b.params.set(name, v)  # a run without a vehicle: the gains apply here
    if reason is None and name in GAIN_KEYS and hasattr(b.controller, "set_gains"):
        b.controller.set_gains(gains_from_mapping(b.params.gains()))
    elif reason is not None:
        b.statustext(f"param rejected: {reason}", mavlink.MAV_SEVERITY_WARNING)
    done(CommandResult(reason is None, reason or ""))
