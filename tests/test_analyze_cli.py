"""`quadcosim analyze` and the scenarios' SI gains."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from quadcosim.cosim.analysis import pole_placement_gains
from quadcosim.cosim.scenario import NOMINAL_MASS, SI_GAINS, load

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def test_default_gains_are_the_pole_placement_gains():
    """What docs/scenarios.md says: the default altitude and yaw gains come from pole
    placement (double poles at s = -2) on the linearised loops."""
    placed = pole_placement_gains(NOMINAL_MASS, (-2.0, -2.0), (-2.0, -2.0))
    assert placed == pytest.approx(SI_GAINS, rel=1e-12)
    hover = load(SCENARIOS / "hover.toml").controller
    assert {k: getattr(hover, k) for k in SI_GAINS} == pytest.approx(SI_GAINS, rel=1e-12)


def test_analyze_prints_poles_and_writes_json(tmp_path):
    out = tmp_path / "analysis.json"
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "analyze",
                           str(SCENARIOS / "hover.toml"), "--json", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "roll      continuous yes" in proc.stdout
    assert "pole placement, double pole at s = -2" in proc.stdout
    rep = json.loads(out.read_text())
    assert set(rep["report"]["loops"]) == {"roll", "pitch", "altitude", "yaw"}
    assert rep["pole_placement"] == pytest.approx(SI_GAINS, rel=1e-12)


def test_analyze_rejects_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nM_phi1 = 1.0\nM_phi2 = 1.0\n")
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "analyze", str(bad)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "M_phi1 = 1 must be >= 2 M_phi2 = 2" in proc.stderr
    assert "Traceback" not in proc.stderr
