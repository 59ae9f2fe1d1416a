"""MAVLink 2 signing as the specification has it: a frame's timestamp moves its stream
only once its signature verifies; replays, forged timestamps and wrong keys are refused
without locking the real ground station out.

The signed frames come from pymavlink's signer (``MAVLink.signing``), a second
implementation of the specification; the served tests use a pymavlink ground station on
127.0.0.1 and an attacker's socket beside it.
"""

from __future__ import annotations

import hashlib
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from quadcosim.mavlink_bridge.signing import EPOCH_2015, Verifier

from vehicle import GCS, served

KEY = hashlib.sha256(b"quadcosim signing test key").digest()
WRONG = hashlib.sha256(b"another key").digest()


def now() -> int:
    """The signing timestamp of the wall clock (10 us units since 2015)."""
    return int((time.time() - EPOCH_2015) * 100_000)


def signer(key=KEY, link_id=3, stamp=None, system=255, component=190):
    stamp = now() if stamp is None else stamp
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = stamp
    return mav


def heartbeat(mav) -> bytes:
    return bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav))


def forged(frame: bytes, stamp: int) -> bytes:
    """The frame with another timestamp and a random signature (the CRC still good: it
    does not cover the signature block)."""
    return frame[:-12] + stamp.to_bytes(6, "little") + os.urandom(6)


def test_frames_signed_by_pymavlink_verify_and_replays_do_not():
    v, mav = Verifier(KEY), signer()
    frames = [heartbeat(mav) for _ in range(3)]
    assert [v.check(f) for f in frames] == [None, None, None]
    assert v.check(frames[1]) == "replayed"
    assert v.check(frames[2]) == "replayed"  # the same timestamp again is a replay too
    assert v.check(heartbeat(mav)) is None


def test_a_forged_timestamp_does_not_move_the_stream():
    v, mav = Verifier(KEY), signer()
    assert v.check(heartbeat(mav)) is None
    assert v.check(forged(heartbeat(mav), 2**48 - 1)) == "bad_signature"
    assert v.check(heartbeat(mav)) is None, "the real sender is locked out"
    assert v.newest < 2**48 - 1


def test_a_wrong_key_with_a_later_timestamp_does_not_move_the_stream():
    v, mav = Verifier(KEY), signer()
    assert v.check(heartbeat(mav)) is None
    assert v.check(heartbeat(signer(WRONG, stamp=now() + 10**9))) == "bad_signature"
    assert v.check(heartbeat(mav)) is None


def test_unsigned_frames_and_old_new_streams_are_refused():
    v = Verifier(KEY)
    plain = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(
        mavlink.MAVLink(None, 255, 190)))
    assert v.check(plain) == "unsigned"
    # a new stream more than a minute behind the local timestamp is a replay of old traffic
    assert v.check(heartbeat(signer(stamp=now() - 61 * 100_000))) == "stale_stream"
    assert v.check(heartbeat(signer(stamp=now() - 50 * 100_000))) is None


def test_the_streams_kept_are_bounded():
    v = Verifier(KEY, max_streams=8)
    for link_id in range(40):
        assert v.check(heartbeat(signer(link_id=link_id))) is None
    assert len(v.streams) == 8


# ---- served ---------------------------------------------------------------------------

def _answered(gcs: GCS) -> bool:
    ack = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, timeout=1.0)
    return ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("attack", ["forged_timestamp", "wrong_key", "replay"])
def test_the_signed_station_is_answered_after_an_attack(tmp_path, attack):
    with served(tmp_path, max_seconds=30, signing_key=KEY) as v:
        gcs = GCS(v.port, signing_key=KEY)
        vehicle = next(iter(gcs.conn.clients))
        s = gcs.conn.mav.signing
        assert _answered(gcs)
        c = v.bridge.counters
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            if attack == "forged_timestamp":  # the station's stream, timestamp 2^48 - 1
                sample = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(gcs.mav))
                attacker.sendto(forged(sample, 2**48 - 1), vehicle)
            elif attack == "wrong_key":  # the station's stream, a later timestamp
                wrong = signer(WRONG, link_id=s.link_id, stamp=s.timestamp + 10**8)
                attacker.sendto(heartbeat(wrong), vehicle)
            else:  # one of the station's commands, again: refused, not executed twice
                command = bytes(mavlink.MAVLink_command_long_message(
                    1, 1, mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0
                ).pack(gcs.mav))
                gcs.conn.write(command)
                assert gcs.wait("COMMAND_ACK", 1.0) is not None
                attacker.sendto(command, vehicle)
                assert gcs.wait("COMMAND_ACK", 0.5) is None, "a replayed command was executed"
            time.sleep(0.1)
            assert _answered(gcs), f"the ground station is locked out ({attack})"
        expected = {"forged_timestamp": "bad_signature", "wrong_key": "bad_signature",
                    "replay": "replayed"}[attack]
        assert c[expected] >= 1, dict(c)
        gcs.close()
