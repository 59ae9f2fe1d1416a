"""results.csv text from blocks of float64 rows, in this process or in a helper process.

:func:`rows_text` makes the CSV lines of rows of floats, each value as ``repr`` of its
float (the shortest text that reads back to the same double: no quoting, nothing lost).

Run as a script (``python csvblocks.py PATH NCOLS``), this file is the helper: it reads
blocks from stdin until it closes (each an 8-byte little-endian length, then that many
bytes of native float64, rows of NCOLS values), appends each to PATH as text and flushes
it; a block cut short (its sender killed) is dropped. It imports the standard library
only, so that it starts in a few milliseconds.
"""

from __future__ import annotations

import os
import sys
from array import array


def rows_text(rows: list[list[float]]) -> str:
    """CSV lines of rows of floats, in one pass over the whole block."""
    if not rows:
        return ""
    text = repr(rows)  # [[a, b, ...], [c, d, ...]]: repr of each float
    return text[2:-2].replace("], [", "\n").replace(", ", ",") + "\n"


def main(path: str, ncols: int) -> int:
    inp = sys.stdin.buffer
    with open(path, "a", newline="") as f:
        while True:
            head = inp.read(8)
            if len(head) < 8:
                break
            size = int.from_bytes(head, "little")
            body = inp.read(size)
            if len(body) < size:
                break
            v = array("d", body).tolist()
            f.write(rows_text([v[i:i + ncols] for i in range(0, len(v), ncols)]))
            f.flush()
        os.fsync(f.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2])))
