"""MAVLink 2 message signing, verified as the specification says (mavlink.io, "Message
Signing"), on the raw frame and before anything else reads it.

A signed frame ends in a 13-byte block: link id (1 byte), timestamp (6 bytes, little
endian, units of 10 us since 2015-01-01 00:00 UTC), signature (6 bytes). The signature
is the first 6 bytes of SHA-256(secret key + header + payload + CRC + link id +
timestamp), that is of the key and the whole frame but its last 6 bytes.

A frame is accepted when, in this order:

1. it is a MAVLink 2 frame with the signed flag (else "unsigned");
2. its timestamp is later than the last accepted one of its stream, the triple (link id,
   system, component) (else "replayed"); a stream not seen yet must not be more than one
   minute behind the local timestamp (else "stale_stream");
3. its signature verifies (else "bad_signature").

Only then does its timestamp become the stream's last one and raise the local timestamp
(the later of the clock and every accepted timestamp). A frame that fails any step leaves
no trace, so a forged or wrong-key frame with a timestamp far in the future cannot make
the real sender's frames look old (pymavlink 2.4's ``check_signature`` saves the stream's
timestamp before it checks the signature, which lets one such frame lock a ground
station out). The streams kept are bounded (``max_streams``, least recently used
evicted); only frames that verify create one, so only holders of the key fill it.
"""

from __future__ import annotations

import hashlib
import hmac
import time

from .bounded import LruDict

EPOCH_2015 = 1420070400  # 2015-01-01 00:00:00 UTC, Unix time
UNITS_PER_S = 100_000  # the timestamp's unit is 10 us
NEW_STREAM_WINDOW = 60 * UNITS_PER_S  # a new stream may be one minute behind
SIGNED_FLAG = 0x01  # MAVLINK_IFLAG_SIGNED
BLOCK = 13
V2_MIN = 12  # header 10 + CRC 2


def timestamp_now(clock=time.time) -> int:
    """The signing timestamp of the wall clock (10 us units since 2015)."""
    return int((max(clock(), EPOCH_2015) - EPOCH_2015) * UNITS_PER_S)


def signature(key: bytes, frame_without_signature: bytes) -> bytes:
    return hashlib.sha256(key + frame_without_signature).digest()[:6]


class Verifier:
    """Checks the signed frames of one link with one secret key."""

    def __init__(self, key: bytes, max_streams: int = 256, clock=time.time):
        if len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        self.key = bytes(key)
        self.streams: LruDict = LruDict(max_streams)  # (link id, sys, comp) -> timestamp
        self.newest = 0  # the latest accepted timestamp
        self._clock = clock

    def local_timestamp(self) -> int:
        return max(timestamp_now(self._clock), self.newest)

    def check(self, frame: bytes) -> str | None:
        """None if the frame is accepted (and its stream updated), else why not."""
        if len(frame) < V2_MIN + BLOCK or frame[0] != 0xFD or not frame[2] & SIGNED_FLAG:
            return "unsigned"
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None:
            if stamp <= last:
                return "replayed"
        elif stamp + NEW_STREAM_WINDOW < self.local_timestamp():
            return "stale_stream"
        if not hmac.compare_digest(signature(self.key, frame[:-6]), frame[-6:]):
            return "bad_signature"
        self.streams[stream] = stamp
        if stamp > self.newest:
            self.newest = stamp
        return None
