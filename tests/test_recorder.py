"""The recorder and the summary (quadcosim.cosim.run): results.csv byte for byte as a
row-by-row writer gives it, flushed as the run goes, flat memory without keeping; the
summary equal to a row-by-row evaluation of its definitions."""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import pytest

from quadcosim.cosim.master import Master, Observer
from quadcosim.cosim.run import COLUMNS, Recorder, summarize
from quadcosim.cosim.scenario import load

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


class RowWriter(Observer):
    """A second writer of results.csv: one line per communication point, formatted as it
    comes (``repr`` of each value, as Python's csv module would write the floats)."""

    def __init__(self, path: Path, columns=COLUMNS):
        self.path, self.columns = path, columns

    def on_start(self, master):
        units = [master.by_name[r.partition(".")[0]] for r in self.columns.values()]
        self.refs, self.idx = [], []  # an output, or else an input (the reference's columns)
        for u, r in zip(units, self.columns.values(), strict=True):
            var = r.partition(".")[2]
            out = var in u.OUTPUTS
            self.refs.append(u.outputs if out else u.inputs)
            self.idx.append(u.OUTPUTS.index(var) if out else u.INPUTS.index(var))
        self.f = open(self.path, "w", newline="")  # noqa: SIM115
        self.f.write(",".join(["time", *self.columns]) + "\r\n")
        self.rows = []

    def on_step(self, master, k, t):
        row = [t] + [values[i] for values, i in zip(self.refs, self.idx, strict=True)]
        self.rows.append(row)
        self.f.write(",".join(repr(v) for v in row) + "\n")

    def on_stop(self, master, result):
        self.f.close()


#: how a test's run writes its text: here (False), or by the helper (True)
BACKGROUND = [False, True]


def _run(name, tmp_path, *overrides, stop_time=None, flush_every=50, background=False):
    s = load(SCENARIOS / f"{name}.toml", list(overrides), stop_time=stop_time)
    units, conns = s.build()
    rec = Recorder(tmp_path / "results.csv", flush_every=flush_every, background=background)
    ref = RowWriter(tmp_path / "rows.csv")
    master = Master(units, conns, step=s.simulation.T, observers=[rec, ref])
    result = master.run(s.simulation.n_steps, script=s.script_runner(s.simulation.T))
    return s, rec, ref, result


CASES = [("hover", ()), ("gust", ()), ("noisy-sensor", ()), ("tracking", ()),
         ("hover", ("initial.x=3", "initial.y=-4", "initial.z=1", "initial.theta=0.3"))]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Each case's run with the recorder in this process (background=False), made once for
    the tests that look at different things of it (the file, the summary)."""
    done = {}

    def get(name, overrides):
        if (name, overrides) not in done:
            done[name, overrides] = _run(name, tmp_path_factory.mktemp(name), *overrides)
        return done[name, overrides]

    return get


@pytest.mark.parametrize("background", BACKGROUND)
@pytest.mark.parametrize(("name", "overrides"), CASES)
def test_results_csv_is_byte_identical_to_a_row_by_row_writer(tmp_path, name, overrides,
                                                              background, runs):
    if background:
        _, rec, ref, result = _run(name, tmp_path, *overrides, background=True)
    else:
        _, rec, ref, result = runs(name, overrides)
        tmp_path = rec.path.parent
    assert rec._writer is None  # the helper, if any, has finished
    assert rec.helper_started is background  # the helper wrote the file, if asked to
    assert result.status == "completed"
    new, old = (tmp_path / "results.csv").read_bytes(), (tmp_path / "rows.csv").read_bytes()
    assert new.count(b"\n") == result.steps + 2  # header + points 0..n
    assert new == old
    # and the recorder's columns are the values the units gave
    cols = ["time", *COLUMNS]
    assert rec.data == {c: [r[j] for r in ref.rows] for j, c in enumerate(cols)}


@pytest.mark.parametrize("background", BACKGROUND)
@pytest.mark.parametrize("flush_every", [1, 7, 50, 5000])
def test_the_file_does_not_depend_on_how_often_it_is_flushed(tmp_path, flush_every,
                                                             background):
    _run("gust", tmp_path, stop_time=8.0, flush_every=flush_every, background=background)
    assert (tmp_path / "results.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()


class FileWatcher(Observer):
    """Counts the complete lines on disk at each communication point."""

    def __init__(self, path):
        self.path, self.seen = path, []

    def on_step(self, master, k, t):
        self.seen.append((k, self.path.read_bytes().count(b"\n")))


@pytest.mark.parametrize("flush_every", [1, 14])
def test_a_live_file_is_flushed_as_the_run_goes(tmp_path, flush_every):
    s = load(SCENARIOS / "hover.toml", stop_time=3.0)
    units, conns = s.build()
    path = tmp_path / "results.csv"
    rec = Recorder(path, flush_every=flush_every, keep=False)
    watch = FileWatcher(path)
    Master(units, conns, step=s.simulation.T, observers=[rec, watch]).run(s.simulation.n_steps)
    for k, lines in watch.seen:  # header + the points flushed so far, at most flush_every behind
        assert k + 2 - flush_every <= lines <= k + 2, (k, lines)
    assert path.read_bytes().count(b"\n") == s.simulation.n_steps + 2


class Counter:
    """A stepped unit with a few outputs that change at every step."""

    name, feedthrough = "counter", False
    INPUTS = ()
    OUTPUTS = ("a", "b", "c", "d")

    def __init__(self):
        self.inputs, self.outputs = [], [0.0, 0.0, 0.0, 0.0]

    def setup(self, t0):
        pass

    def do_step(self, k, t, h):
        self.outputs[:] = (k * 0.1, math.sin(k), -k / 3, 1.0 / (k + 1))

    def terminate(self):
        pass


def _peak_memory(tmp_path, n, keep):
    rec = Recorder(tmp_path / f"c{n}{keep}.csv",
                   columns={c: f"counter.{c}" for c in Counter.OUTPUTS} | {
                       f"{c}{i}": f"counter.{c}" for c in Counter.OUTPUTS for i in range(12)},
                   flush_every=14, keep=keep)
    master = Master([Counter()], [], step=0.01, observers=[rec])
    tracemalloc.start()
    try:
        master.run(n)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_without_keep_memory_stays_flat(tmp_path):
    """keep=False: the peak does not grow with the length of the run (10 x the points:
    within 64 kB, where keeping as little as one pointer a point would add 144 kB);
    keep=True holds the table (52 doubles a point)."""
    short = _peak_memory(tmp_path, 2_000, keep=False)
    long = _peak_memory(tmp_path, 20_000, keep=False)
    assert long - short < 64_000, (short, long)
    kept = _peak_memory(tmp_path, 4_000, keep=True)
    assert kept > 4_000 * 52 * 8


def _summarize_by_rows(data, scenario, result):
    """summarize's definitions evaluated point by point (plain Python over lists)."""
    t = data["time"]
    exp = scenario.expect
    tol = exp.tolerance if exp else 0.02
    psi_tol = exp.psi_tolerance if exp else 0.01
    z_tol = exp.z_tolerance if exp else None
    n = len(t)

    def last_violation(ok):
        if not t or not ok[-1]:
            return None
        start = t[0]
        for ti, good in zip(t, ok, strict=True):
            if not good:
                start = None
            elif start is None:
                start = ti
        return start

    err = [math.dist((data["x"][i], data["y"][i], data["z"][i]),
                     (data["x_ref"][i], data["y_ref"][i], data["z_ref"][i])) for i in range(n)]
    herr = [math.dist((data["x"][i], data["y"][i]), (data["x_ref"][i], data["y_ref"][i]))
            for i in range(n)]
    psi_err = [abs(math.remainder(data["psi"][i] - data["psi_ref"][i], 2 * math.pi))
               for i in range(n)]
    if z_tol is None:
        settled = [err[i] <= tol and psi_err[i] <= psi_tol for i in range(n)]
    else:
        settled = [herr[i] <= tol and abs(data["z"][i] - data["z_ref"][i]) <= z_tol
                   and psi_err[i] <= psi_tol for i in range(n)]
    after = exp.tracking_after if exp else 0.0
    T = float(scenario.simulation.T)

    def peak(name):
        return max((abs(v) for v in data[name]), default=None)

    return {
        "settle_time": last_violation(settled),
        "final_error": err[-1] if n else None,
        "final_psi_error": psi_err[-1] if n else None,
        "max_tracking_error": max((herr[i] for i in range(n) if t[i] >= after), default=None),
        "peak": {k: peak(k) for k in ("theta", "phi", "psi", "tau_theta", "tau_phi",
                                      "tau_psi", "u")}
        | {"min_z": min(data["z"], default=None), "max_z": max(data["z"], default=None)},
        "saturation_time": {f"{a}{i}": T * sum(data[f"sat{i}_{a}"])
                            for a in ("theta", "phi") for i in range(1, 5)},
    }


@pytest.mark.parametrize(("name", "overrides"), CASES)
def test_summary_equals_a_point_by_point_evaluation(name, overrides, runs):
    s, rec, _, result = runs(name, overrides)
    got = summarize(rec.arrays, s, result)
    want = _summarize_by_rows(rec.data, s, result)
    for key, value in want.items():
        assert got[key] == value, key
    assert got == summarize(rec.data, s, result)  # lists or arrays alike
    if overrides:  # the far start saturates: the sums are exercised
        assert any(v for v in got["saturation_time"].values())
    # every number a plain float (summary.json)
    assert all(type(v) is float for v in got["peak"].values())


def test_summary_of_no_points(tmp_path):
    s = load(SCENARIOS / "hover.toml")
    units, conns = s.build()
    rec = Recorder(None)
    master = Master(units, conns, step=s.simulation.T, observers=[rec])
    rec.on_start(master)
    result = type("R", (), {"status": "failed", "reason": "", "steps": 0, "t_end": 0.0,
                            "wall_time": 0.0, "realtime_factor": 0.0, "deadline_misses": 0})
    got = summarize(rec.arrays, s, result)
    assert got["settle_time"] is None and got["final_error"] is None
    assert got["peak"]["u"] is None and got["peak"]["min_z"] is None
    assert got["max_tracking_error"] is None


KILLED = """
import os, sys
from pathlib import Path
from quadcosim.cosim.master import Master, Observer
from quadcosim.cosim.run import Recorder

class Counter:
    name, feedthrough, INPUTS, OUTPUTS = "counter", False, (), ("a", "b")
    def __init__(self):
        self.inputs, self.outputs = [], [0.0, 0.0]
    def setup(self, t0): pass
    def do_step(self, k, t, h): self.outputs[:] = (k / 7, -k * 0.1)
    def terminate(self): pass

class Die(Observer):
    def on_step(self, master, k, t):
        if k == 1000:
            os.kill(os.getpid(), 9)

rec = Recorder(Path(sys.argv[1]), columns={"a": "counter.a", "b": "counter.b"},
               flush_every=64, background=True)
Master([Counter()], [], step=0.5, observers=[rec, Die()]).run(5000)
"""


def test_the_helper_writes_every_block_it_received_when_the_run_is_killed(tmp_path):
    import subprocess
    import sys
    import time

    path = tmp_path / "results.csv"
    proc = subprocess.run([sys.executable, "-c", KILLED, str(path)], timeout=60)
    assert proc.returncode == -9
    # point k shows the outputs of step k - 1 (point 0: the initial outputs)
    want = ["time,a,b", "0.0,0.0,0.0"] + [f"{k * 0.5!r},{(k - 1) / 7!r},{-(k - 1) * 0.1!r}"
                                         for k in range(1, 1001)]
    deadline = time.monotonic() + 20
    while True:  # the helper finishes on its own once its input closes
        lines = path.read_text().split("\n")
        if len(lines) - 1 >= 1 + 15 * 64 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert lines[-1] == ""  # no torn line
    # the 15 blocks of 64 points sent before point 1000 (the 16th was still being gathered)
    assert lines[:-1] == want[:1 + 15 * 64]


def test_a_run_writes_its_text_where_its_pace_and_length_ask(tmp_path):
    """Paced: every point on disk at once, in the run's process. As fast as possible: the
    helper, from the start, in a long run; a short run (the main job's 281 points, or
    one that would end before a helper is ready) writes its text itself."""
    from quadcosim.cosim.run import LONG_RUN, run_recorder

    path = tmp_path / "results.csv"
    paced = run_recorder(path, COLUMNS, 1.0, 10 * LONG_RUN)
    assert (paced.flush_every, paced.background) == (1, False)
    for n in (281, LONG_RUN - 1):
        assert not run_recorder(path, COLUMNS, None, n).background
    for n in (LONG_RUN, None):  # None: until stopped
        long = run_recorder(path, COLUMNS, None, n)
        assert long.background


def test_a_runs_lists_are_made_when_asked_for_and_hold_the_file(tmp_path):
    """run_scenario hands back the recorder, not its columns as lists (a sweep's runs
    only read the summary); out.data makes them on first use, and they are the columns
    of results.csv as numpy reads the file back."""
    import numpy as np

    from quadcosim.cosim.run import run_scenario

    s = load(SCENARIOS / "hover.toml", stop_time=2.0)
    out = run_scenario(s, tmp_path, progress=False, figures=False)
    assert out.recorder._lists is None  # nothing converted by the run itself
    table = np.genfromtxt(tmp_path / "results.csv", delimiter=",", names=True)
    assert list(out.data) == list(table.dtype.names)
    for name in table.dtype.names:
        assert out.data[name] == table[name].tolist(), name
    assert out.data is out.data  # made once
