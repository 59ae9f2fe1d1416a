"""The master: wiring errors, failures, interruption, the recorder, pacing, time."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import pytest

from quadcosim.cosim.master import ConnectionError_, Master, Observer
from quadcosim.cosim.run import run_scenario
from quadcosim.cosim.scenario import load

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def hover(*overrides, stop_time=2.0):
    return load(SCENARIOS / "hover.toml", list(overrides), stop_time=stop_time)


def test_a_wrong_connection_lists_the_valid_names():
    units, conns = hover().build()
    with pytest.raises(ConnectionError_, match="unit 'plant' has no output 'altitude'; its "
                                               "outputs: x, y, z"):
        Master(units, [*conns, ("plant.altitude", "controller.z")])
    with pytest.raises(ConnectionError_, match="no unit 'tracker'; units: plant, sensor"):
        Master(units, [*conns, ("tracker.x", "controller.x")])
    with pytest.raises(ConnectionError_, match="input 'controller.x' is connected twice"):
        Master(units, [*conns, ("plant.y", "controller.x")])


def test_time_is_an_integer_count_of_steps():
    units, conns = hover().build()
    m = Master(units, conns, step=Fraction(1, 14))
    assert m.time_of(14) == 1.0 and m.time_of(14 * 3600) == 3600.0
    assert m.time_of(7) == 0.5


class StopAt(Observer):
    def __init__(self, k):
        self.k = k

    def on_step(self, master, k, t):
        if k == self.k:
            master.request_stop("stopped by the test")


def test_an_interrupted_run_keeps_every_step(tmp_path):
    out = run_scenario(hover(stop_time=10.0), tmp_path, progress=False, figures=False,
                       observers=[StopAt(20)])
    assert out.result.status == "interrupted" and out.result.steps == 20
    rows = list(csv.reader(open(tmp_path / "results.csv")))
    assert len(rows) == 1 + 21  # header, t_0 .. t_20
    assert float(rows[-1][0]) == pytest.approx(20 / 14)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["reason"] == "stopped by the test"


def test_a_failing_unit_stops_the_run_naming_unit_time_and_variable(tmp_path):
    # a feather-light roll inertia: full differential thrust spins the plant out of bounds
    s = hover("plant.Ixx=1e-9", "controller.modes.roll='manual'", "controller.manual.roll=2.0",
              "initial.z=1.0", stop_time=5.0)
    out = run_scenario(s, tmp_path, progress=False, figures=False)
    r = out.result
    assert r.status == "failed"
    assert r.failure.unit == "plant" and r.failure.variable in ("p", "phi", "psi")
    assert "unit 'plant' failed at t = " in r.reason and "diverged" in r.reason \
        or "singularity" in r.reason
    rows = list(csv.reader(open(tmp_path / "results.csv")))
    assert len(rows) - 1 == r.steps + 1  # every communication point up to the failure
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "failed" and "plant" in summary["reason"]


def test_cli_exit_code_and_message_on_failure(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "run",
                           str(SCENARIOS / "hover.toml"), "--out", str(tmp_path),
                           "--no-figures", "--no-progress", "--stop-time", "5",
                           "--set", "plant.Ixx=1e-9", "--set", "controller.modes.roll=manual",
                           "--set", "controller.manual.roll=2.0", "--set", "initial.z=1.0"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "unit 'plant' failed at t = " in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout


def test_realtime_pacing_reports_its_factor():
    s = hover(stop_time=1.0)
    units, conns = s.build()
    m = Master(units, conns, step=s.simulation.T, realtime=20.0)
    r = m.run(s.simulation.n_steps)
    assert r.status == "completed"
    # paced: one simulated second at 20x takes at least 1/20 s of wall-clock time
    assert r.wall_time >= 1.0 / 20.0
    assert r.realtime_factor <= 20.0 * 1.05
    assert r.deadline_misses >= 0


def test_commands_apply_at_the_next_communication_point():
    s = hover(stop_time=2.0)
    units, conns = s.build()
    applied = []

    class Probe(Observer):
        def on_step(self, master, k, t):
            if k == 5:
                master.submit(lambda mm: applied.append(mm.k))

    m = Master(units, conns, step=s.simulation.T, observers=[Probe()])
    m.run(10)
    assert applied == [6]


class _Source:
    name, feedthrough = "src", False
    INPUTS = ()
    OUTPUTS = tuple(f"o{i}" for i in range(8))

    def __init__(self):
        self.inputs, self.outputs = [], [float(10 + i) for i in range(8)]

    def setup(self, t0):
        pass

    def do_step(self, k, t, h):
        self.outputs[:] = [float(100 * (k + 1) + i) for i in range(8)]

    def terminate(self):
        pass


class _Sink(_Source):
    name = "dst"
    INPUTS = tuple(f"i{i}" for i in range(8))

    def __init__(self):
        super().__init__()
        self.inputs, self.outputs = [0.0] * 8, []

    def do_step(self, k, t, h):
        pass


def test_every_connection_moves_its_own_value():
    """Connections in any order, runs and gaps and crossings: at each point every input
    holds the value of the output it is connected to, the others are left alone."""
    pairs = [(0, 0), (1, 1), (2, 2), (5, 3), (4, 4), (6, 6), (7, 7), (3, 5)]
    conns = [(f"src.o{s}", f"dst.i{d}") for s, d in reversed(pairs) if d != 6]
    src, dst = _Source(), _Sink()
    dst.inputs[6] = -1.0
    seen = []

    class Check(Observer):
        def on_step(self, master, k, t):
            seen.append(list(dst.inputs))

    Master([src, dst], conns, step=0.1, observers=[Check()]).run(3)
    for k, inputs in enumerate(seen):
        outs = [float(10 + i) for i in range(8)] if k == 0 else \
            [float(100 * k + i) for i in range(8)]
        want = [-1.0] * 8
        for s, d in pairs:
            if d != 6:
                want[d] = outs[s]
        assert inputs == want, k
