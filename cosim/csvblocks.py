"""results.csv text from blocks of float64 rows, in this process or in a helper process.

:func:`rows_text` makes the CSV lines of rows of floats, each value as ``repr`` of its
float (the shortest text that reads back to the same double: no quoting, nothing lost).
Python's ``repr`` of a float costs about half a microsecond, some 20 microseconds for a
row of results.csv, more than a step of the loop; orjson writes the same shortest digits
about 20 times faster, in a notation that differs from ``repr``'s in two places only: a
one-digit negative exponent (``1e-7`` for ``1e-07``) and the decade [1e-5, 1e-4), which
orjson writes positionally (``0.00001`` for ``1e-05``). :func:`rows_text` takes orjson's
text and rewrites those two cases as ``repr`` writes them; NaN and infinities (orjson's
``null``) are left to ``repr``. Whether orjson's text, so rewritten, is ``repr``'s is
checked once, on the first use, over a probe of every decade from the subnormals to the
largest doubles and random bit patterns: if it is not (another orjson, or none), every
block is made with ``repr``.

Run as a script (``python csvblocks.py PATH NCOLS``), this file is the helper: it reads
blocks from stdin until it closes (each an 8-byte little-endian length, then that many
bytes of native float64, rows of NCOLS values), appends each to PATH as text and flushes
it, syncs the file to disk every MiB and at the end, and exits without the interpreter's
teardown; a block cut short (its sender killed) is dropped. It imports the standard
library and orjson only, so that it starts in a few milliseconds.
"""

from __future__ import annotations

import os
import random
import re
import struct
import sys
import time
from array import array

try:
    import orjson
except ImportError:  # pragma: no cover - a dependency; without it, repr makes the text
    orjson = None

#: a one-digit negative exponent, as orjson writes it (repr writes two digits)
_SHORT_EXPONENT = re.compile(rb"e-(?=\d[\],])")
#: a value in [1e-5, 1e-4), positional in orjson's text: "0.0000" then the digits (the
#: "0." starts a value: it follows "[", "," or "-")
_POSITIONAL_E5 = re.compile(rb"0\.0000(?<=[\[,-]0\.0000)([1-9])(\d*)")


def _e5(m: re.Match) -> bytes:
    """d.ddde-05, as repr writes a value of [1e-5, 1e-4): the same digits."""
    return m[1] + b"." + m[2] + b"e-05" if m[2] else m[1] + b"e-05"


def rows_text_repr(rows: list[list[float]]) -> str:
    """CSV lines of rows of floats with ``repr``, in one pass over the whole block."""
    if not rows:
        return ""
    text = repr(rows)  # [[a, b, ...], [c, d, ...]]: repr of each float
    return text[2:-2].replace("], [", "\n").replace(", ", ",") + "\n"


def _rows_bytes_orjson(rows: list[list[float]]) -> bytes | None:
    """The CSV lines as bytes from orjson's text, or None where orjson cannot write a
    value as repr does (NaN, infinities)."""
    text = orjson.dumps(rows)  # [[a,b,...],[c,d,...]]
    if b"null" in text:
        return None
    if b"e-" in text:  # (a plain search is faster than the pattern's scan)
        text = _SHORT_EXPONENT.sub(b"e-0", text)
    if b"0.0000" in text:
        text = _POSITIONAL_E5.sub(_e5, text)
    return text[2:-2].replace(b"],[", b"\n") + b"\n"


def _probe() -> list[float]:
    """Doubles of every decade (several mantissas, both signs), the edges of repr's
    notations, and random bit patterns (a fixed seed)."""
    out = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
           1e-5, 1e-4, 1e15, 1e16, 1e17, 9999999999999998.0, 1e22, 0.1 + 0.2]
    for e in range(-323, 309):
        for m in (1.0, 1.2345678901234567):
            v = m * 10.0**e
            out += (v, -v)
    rng = random.Random(20260101)
    for _ in range(500):
        (v,) = struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))
        if v == v and abs(v) != float("inf"):
            out.append(v)
    out += [rng.uniform(-1e-3, 1e-3) for _ in range(200)]
    return [v for v in out if abs(v) != float("inf")]


_fast: bool | None = None  # orjson's rewritten text checked equal to repr's (None: not yet)


def fast_text_available() -> bool:
    """Whether :func:`rows_text` takes orjson's text (checked on the first call)."""
    global _fast
    if _fast is None:
        ok = orjson is not None
        if ok:
            probe = _probe()
            rows = [probe[i:i + 7] for i in range(0, len(probe), 7)]
            ok = _rows_bytes_orjson(rows) == rows_text_repr(rows).encode()
        _fast = ok
    return _fast


def rows_bytes(rows: list[list[float]]) -> bytes:
    """:func:`rows_text` as bytes (ASCII)."""
    if not rows:
        return b""
    if fast_text_available():
        text = _rows_bytes_orjson(rows)
        if text is not None:
            return text
    return rows_text_repr(rows).encode()


def rows_text(rows: list[list[float]]) -> str:
    """CSV lines of rows of floats, each value as ``repr`` writes it, one line per row."""
    return rows_bytes(rows).decode("ascii")


#: the helper's pause when its input is empty [s]. It sleeps instead of blocking in a
#: read, so that the run's writes do not wake it: Linux puts a reader that a write wakes
#: on the writer's processor, where its text then takes the loop's time (measured: the
#: loop's pipe writes cost 1-2 us a point with a blocking reader). The run's side of the
#: pipe is made large enough for the points of many pauses.
POLL = 0.004
#: the helper syncs the file to disk each time it has written this many bytes more, so
#: that the sync at the end, which the run waits for, has at most this much to write
SYNC_EVERY = 1 << 20


def main(path: str, ncols: int) -> int:
    fd = sys.stdin.fileno()
    try:
        os.set_blocking(fd, False)
    except (AttributeError, OSError):  # where a pipe cannot be made so: reads block
        pass
    pending = bytearray()
    unsynced = 0
    sync = getattr(os, "fdatasync", os.fsync)
    with open(path, "ab") as f:
        while True:
            try:
                chunk = os.read(fd, 1 << 20)
            except BlockingIOError:
                time.sleep(POLL)
                continue
            if not chunk:  # the run has closed its end (or died): a block cut short is
                break  # dropped
            pending += chunk
            at, wrote = 0, False
            while len(pending) - at >= 8:
                size = int.from_bytes(pending[at:at + 8], "little")
                if len(pending) - at - 8 < size:
                    break
                v = array("d", pending[at + 8:at + 8 + size]).tolist()
                at += 8 + size
                unsynced += f.write(rows_bytes([v[i:i + ncols]
                                                for i in range(0, len(v), ncols)]))
                wrote = True
            del pending[:at]
            if wrote:
                f.flush()
            if unsynced >= SYNC_EVERY:
                sync(f.fileno())
                unsynced = 0
        os.fsync(f.fileno())
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1], int(sys.argv[2]))
    # the file is synced and closed: the interpreter's teardown, which the run would
    # wait for, is left out
    sys.stderr.flush()
    os._exit(code)
