"""results.csv's text of floats (quadcosim.cosim.csvblocks): each value exactly as
Python's repr writes it, whichever way the text is made."""

from __future__ import annotations

import math
import random
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from quadcosim.cosim import csvblocks


def oracle(rows) -> str:
    """One line per row, each value repr'd on its own (as a csv writer of floats does)."""
    return "".join(",".join(repr(v) for v in row) + "\n" for row in rows)


def _edge_values() -> list[float]:
    out = [0.0, -0.0, 1.0, -1.0, 0.3, 1e-5, -1e-5, 1.5e-5, 9.999999999999999e-05, 1e-4,
           1.0001e-4, 10.00001, -10.00002, 100.000012, 0.00001234, 1e-7, -2.5e-9, 1e-10,
           1e15, 1e16, -1e16, 1.2345678901234567e17, 1e22, 5e-324, -5e-324,
           1.7976931348623157e308, 2.2250738585072014e-308, math.nan, math.inf, -math.inf]
    for e in range(-30, 30):  # every decade near 1, several digit counts
        for m in (1.0, 2.5, 3.141592653589793, 9.87654321):
            out += (m * 10.0**e, -m * 10.0**e)
    rng = random.Random(7)
    out += [struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]
            for _ in range(2000)]
    out += [rng.gauss(0.0, 1e-4) for _ in range(2000)]  # many in [1e-5, 1e-4) and below
    return out


def test_the_fast_text_is_in_use():
    """orjson is installed and its rewritten text passed the probe (else every test
    below would check repr against itself)."""
    assert csvblocks.fast_text_available()


def test_rows_text_is_repr_of_every_value():
    values = _edge_values()
    rows = [values[i:i + 47] for i in range(0, len(values), 47)]
    assert csvblocks.rows_text(rows) == oracle(rows)
    for row in rows:  # one row per block, too (a block of NaN falls back alone)
        assert csvblocks.rows_text([row]) == oracle([row])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1,
                         max_size=12), min_size=1, max_size=8))
def test_rows_text_is_repr_for_any_floats(rows):
    assert csvblocks.rows_text(rows) == oracle(rows)


def test_a_text_that_differs_from_repr_is_found_by_the_probe(monkeypatch):
    """Should orjson's notation change, the probe sees it and repr makes the text."""
    real = csvblocks._rows_bytes_orjson

    def changed(rows):  # e.g. a new orjson that writes 1e16 as 1e16, not 1e+16
        text = real(rows)
        return text.replace(b"e+", b"e") if text is not None else None

    monkeypatch.setattr(csvblocks, "_rows_bytes_orjson", changed)
    monkeypatch.setattr(csvblocks, "_fast", None)
    assert not csvblocks.fast_text_available()
    rows = [[1e16, 0.5, -2e-7], [1e-5, 3.0, 1e300]]
    assert csvblocks.rows_text(rows) == oracle(rows)
