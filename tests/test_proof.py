"""The proof of section 3.2 as checks that can fail (cosim/proof.py, docs/proof.md): the
bounds on T1, T2, T3 hold on an independent integration of the ideal chain of (23), (33)
closed by (61) and fail when (42) is broken; on the plant, the throw meets them and a
plant whose inertia the controller underestimates does not; the printed step after (47)
fails on the plant where its asymptotic correction holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from quadcosim.cosim import proof
from quadcosim.cosim.controller import nested_saturation
from quadcosim.cosim.run import run_scenario
from quadcosim.cosim.scenario import load
from quadcosim.cosim.verify import evaluate, format_table

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
PAPER_M = (2.0, 1.0, 0.2, 0.1)


def _law(a, r, V, P, M):
    """(61) written out for arrays (the test's own copy): sigma_i is np.clip."""
    s = [lambda v, m=m: np.clip(v, -m, m) for m in M]
    return -s[0](r + s[1](a + r + s[2](2 * a + r + V + s[3](r + 3 * a + 3 * V + P))))


def test_the_array_law_is_the_controllers():
    rng = np.random.default_rng(3)
    for a, r, V, P in rng.uniform(-1.5, 1.5, (50, 4)):
        g = 9.81
        assert _law(a, r, V, P, PAPER_M) == pytest.approx(
            nested_saturation(a, r, g * P, g * V, g, PAPER_M, 1.0), abs=1e-12)


def _ideal_entries(x0, M, t_end=60.0, dt=1e-3):
    """RK4 of phi_ddot = tau~ (23), y_ddot = g phi (33) in the scaled states
    (a, a_dot, V = y_dot/g, P = y/g) for many initial states at once; the entry times of
    |nu0| <= M2, |nu1| <= M3, |nu2| <= M4, each after the previous."""
    x = np.array(x0, float).T.copy()  # 4 x n

    def f(s):
        a, r, V, P = s
        return np.array([r, _law(a, r, V, P, M), a, V])

    n = int(round(t_end / dt))
    T = np.full((3, x.shape[1]), np.nan)
    start = np.zeros(x.shape[1])
    for k in range(n + 1):
        t = k * dt
        a, r, V, _ = x
        nus = (r, a + r, 2 * a + r + V)
        for i in range(3):
            hit = np.isnan(T[i]) & (np.abs(nus[i]) <= M[i + 1]) & \
                (i == 0 or ~np.isnan(T[i - 1])) & (t >= (start if i == 0 else T[i - 1]))
            T[i][hit] = t
        if not np.isnan(T[2]).any():
            break
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return T


def test_bounds_hold_on_the_ideal_chain():
    """From 60 random states (tumbling rates up to 2.5 rad/s, tilts, speeds, offsets),
    every measured T_i of the ideal loop is within the bound derived for it."""
    rng = np.random.default_rng(1407)
    x0 = np.column_stack([rng.uniform(-0.4, 0.4, 60), rng.uniform(-2.5, 2.5, 60),
                          rng.uniform(-0.3, 0.3, 60), rng.uniform(-1.5, 1.5, 60)])
    T = _ideal_entries(x0, PAPER_M)
    assert not np.isnan(T).any()
    tight = []
    for j, (a, r, V, P) in enumerate(x0):
        b = proof.a_priori_bounds(a, r, V, P, PAPER_M)
        for i in range(3):
            assert T[i, j] <= b[f"T{i + 1}"] + 1e-3, (j, i, T[:, j], b)  # dt of the grid
        tight.append(T[0, j] / b["T1"] if b["T1"] > 0 else 0.0)
    assert max(tight) > 0.7  # the T1 bound is not loose everywhere
    assert (T[0] > 0).sum() > 20  # phase 1 was not vacuous


def test_the_t1_bound_fails_when_M1_is_too_small_for_the_rate():
    """With M1 = 1.2 < 2 M2, breaking (42), the rate falls at M1 instead of 2 M2: from
    4 rad/s phase 1 lasts about 3 / 1.2 = 2.5 s, longer than the bound's 1.7 s; the same
    start with M1 = 2 meets it."""
    x0 = [(0.0, 4.0, 0.0, 0.0)]
    b = proof.a_priori_bounds(0.0, 4.0, 0.0, 0.0, PAPER_M)
    ok = _ideal_entries(x0, PAPER_M, t_end=5.0)
    bad = _ideal_entries(x0, (1.2, 1.0, 0.2, 0.1), t_end=5.0)
    assert b["T1"] == pytest.approx(0.2 + 3.0 / 2.0)
    assert ok[0, 0] <= b["T1"]
    assert bad[0, 0] > b["T1"] + 0.5


def test_phase_duration_lemma_by_hand():
    # inside: no phase
    assert proof.phase_duration(0.9, 5.0, 1.0, 0.2) == 0.0
    # rate 1.5, angle 0: 0.2 s until the angle reaches M3, then (1.5 - 1) / 2
    assert proof.phase_duration(1.5, 0.0, 1.0, 0.2) == pytest.approx(0.2 + 0.25)
    # the sign of x counts: w already past f
    assert proof.phase_duration(-1.5, -0.5, 1.0, 0.2) == pytest.approx(0.25)
    # level 3 needs w >= 0 only
    assert proof.phase_duration(0.3, -0.2, 0.1, 0.0) == pytest.approx(2.0 + 1.0)


def test_entry_time_and_saturation_stats_by_hand():
    t = np.arange(6) * 0.5
    x = np.array([3.0, 2.0, 1.5, 0.5, 2.0, 0.0])
    # |x| <= 1 first between t = 1.0 (1.5) and 1.5 (0.5): at 1.25
    assert proof.entry_time(t, x, 1.0, 0.0) == (pytest.approx(1.25), 3)
    assert proof.entry_time(t, x, 1.0, 1.6) == (pytest.approx(2.0 + 0.5 * 1.0 / 2.0), 5)
    assert proof.entry_time(t, x, 0.1, 0.0)[0] == pytest.approx(2.0 + 0.5 * 1.9 / 2.0)
    assert proof.entry_time(t, 5 + x, 1.0, 0.0) == (None, None)
    st = proof.saturation_stats(t, [0, 1, 1, 0, 1, 0], 0.5)
    # row k holds the sample at t_(k-1): samples 0.0, 0.5 and 1.5
    assert st == {"time": 1.5, "first": 0.0, "last": 1.5}
    assert proof.saturation_stats(t, [0] * 6, 0.5) == {"time": 0.0, "first": None,
                                                        "last": None}


@pytest.fixture(scope="module")
def throw():
    s = load(SCENARIOS / "throw.toml")
    return s, run_scenario(s, progress=False, figures=False)


def test_throw_saturates_levels_2_and_3_and_meets_the_bounds(throw):
    s, out = throw
    sm = out.summary
    for axis in ("theta", "phi"):
        for level in ("2", "3"):
            st = sm["saturation"][axis][level]
            assert st["time"] > 0.2 and st["last"] > st["first"]
        ph = sm["proof_phases"][axis]
        assert ph["T1"] > 0.1  # phase 1 is not vacuous: the rate starts above M2
        for i in (1, 2, 3):
            assert ph[f"T{i}"] <= ph["bound"][f"T{i}"]
    assert all(c.passed for c in evaluate(s, sm))


def test_a_plant_heavier_in_inertia_than_the_model_breaks_the_t1_bound():
    """The controller's (15) uses its model's J: with the plant's Ixx, Iyy 1.5 times the
    model's, tau~ = -M1 turns the rate by M1 / 1.5 only, the double integrator of (23)
    does not hold and phase 1 outlasts its bound."""
    s = load(SCENARIOS / "throw.toml", ["plant.Ixx=0.00934", "plant.Iyy=0.00934"])
    out = run_scenario(s, progress=False, figures=False)
    ph = out.summary["proof_phases"]["theta"]
    assert ph["T1"] > ph["bound"]["T1"]
    failed = [c.name for c in evaluate(s, out.summary) if not c.passed]
    assert "T1 of theta: |theta_dot| <= 1 reached [s]" in failed


def test_the_printed_step_after_47_fails_where_its_correction_holds(throw):
    """|nu1| <= M3 after T2, yet |theta| > M3 after T2 (the printed claim is false); the
    envelope M3 + (|a(T2)| - M3) exp(-(t - T2)) holds."""
    _, out = throw
    for axis in ("theta", "phi"):
        env = out.summary["proof_phases"][axis]["angle_after_T2"]
        assert env["printed_excess"] > 0.1
        assert env["excess"] <= 0.0


def test_verify_shows_a_vacuous_phase_and_the_saturation_times():
    s = load(SCENARIOS / "far.toml")
    out = run_scenario(s, progress=False, figures=False)
    table = format_table(evaluate(s, out.summary))
    line = next(ln for ln in table.splitlines() if "T1 of theta" in ln)
    assert "level 1 never saturated" in line
    line = next(ln for ln in table.splitlines() if "T3 of phi" in ln)
    assert "level 4 8." in line and "s saturated, last at" in line


def test_saturated_levels_fails_for_a_level_that_never_saturated():
    """far saturates level 4 only: asking for level 3 fails on both axes."""
    s = load(SCENARIOS / "far.toml", ["expect.saturated_levels=[3, 4]"])
    out = run_scenario(s, progress=False, figures=False)
    checks = {c.name: c for c in evaluate(s, out.summary)}
    for axis in ("theta", "phi"):
        assert not checks[f"level 3 of {axis} saturated [s]"].passed
        assert checks[f"level 3 of {axis} saturated [s]"].actual == "never saturated"
        assert checks[f"level 4 of {axis} saturated [s]"].passed
