"""What a refused or failed request is answered: as its protocol says, if it says (a
COMMAND_ACK, a MISSION_ACK with the field's error, an FTP NAK; a STATUSTEXT saying why)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from . import command_protocol, ftp, wire


def refuse(b, link, msg, r: wire.Refusal) -> None:
    """A request with a field out of range: refused as the protocol says, if it says."""
    mtype = msg.get_type()
    b.counters["refused"] += 1
    b.counters[f"refused:{mtype}"] += 1  # handled types only: bounded
    if mtype == "MANUAL_CONTROL":
        b.counters["manual_out_of_range"] += 1
        return
    if mtype in ("COMMAND_LONG", "COMMAND_INT"):
        command_protocol.ack(b, link, msg, r.code, r.text(f"Command {msg.command}", "denied"))
        return
    if mtype == "FILE_TRANSFER_PROTOCOL":  # the client is told by the NAK
        ftp.nak(b, link, msg, r.code)
        return
    text = r.text("setpoint" if mtype.startswith("SET_POSITION_TARGET") else mtype)
    b.statustext(text, mavlink.MAV_SEVERITY_WARNING)
    if r.code is not None and mtype.startswith("MISSION_"):
        link.send(mavlink.MAVLink_mission_ack_message(
            msg.get_srcSystem(), msg.get_srcComponent(), r.code,
            getattr(msg, "mission_type", 0)))


def answer_failure(b, link, msg) -> None:
    """A handler failed: FAILED or MAV_MISSION_ERROR where the protocol has an answer."""
    mtype = msg.get_type()
    try:
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            command_protocol.ack(b, link, msg, mavlink.MAV_RESULT_FAILED)
        elif mtype == "FILE_TRANSFER_PROTOCOL":
            ftp.nak(b, link, msg, mavlink.MAV_FTP_ERR_FAIL)
        elif mtype.startswith("MISSION_"):
            b.mission_upload = None
            link.send(mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ERROR,
                getattr(msg, "mission_type", 0)))
    except Exception as e:
        b.contained("answer_failure", e)
