"""The closed loop on the FMU plant: hover, an independent simulation of (18)-(23) with the
same sampled law, the one-step delay, convergence and the proof's bounds from random
offsets, tracking, uncertain mass."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from quadcosim.cosim.controller import ControllerUnit, ManualInputs
from quadcosim.cosim.run import run_scenario
from quadcosim.cosim.scenario import load

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
T = 1 / 14
POSE = ["x", "y", "z", "psi", "theta", "phi"]


def run(name, *overrides, stop_time=None):
    s = load(SCENARIOS / f"{name}.toml", list(overrides), stop_time=stop_time)
    return s, run_scenario(s, progress=False, figures=False)


def test_hover_reaches_and_holds_30_cm():
    """From an offset start on the ground: within 2 cm of (0, 0, 0.3 m) and |psi| < 0.01
    within 15 s, and it stays there."""
    _, out = run("hover")
    d, n = out.data, len(out.data["time"])
    assert out.result.status == "completed"
    assert d["z"][0] == 0.0 and abs(d["x"][0]) > 0.1  # it really started offset, on the ground
    k15 = int(round(15 / T))
    for i in range(k15, n):
        err = math.dist((d["x"][i], d["y"][i], d["z"][i]), (0.0, 0.0, 0.3))
        assert err < 0.02 and abs(d["psi"][i]) < 0.01, f"t = {d['time'][i]:.2f}"
    assert min(d["z"]) >= 0.0


def _ideal_loop(scenario, n_steps):
    """(18)-(23) integrated with scipy, closed by the same sampled law (a fresh
    ControllerUnit), with zero-order hold and the loop's one-step delay written out."""
    c, i = scenario.controller, scenario.initial
    model = c.model()
    ctl = ControllerUnit(c.gains(), model, T, modes=dict(c.modes.model_dump()),
                         manual=ManualInputs(**c.manual.model_dump()))
    ctl.setup(0.0)
    m, g = model.m, model.g
    ref = scenario.reference.build()

    def rhs(_t, s, u, tt):
        x, y, z, psi, th, ph, vx, vy, vz, *_ = s
        return [vx, vy, vz, s[9], s[10], s[11],
                -u * math.sin(th) / m,  # (18)
                u * math.cos(th) * math.sin(ph) / m,  # (19)
                u * math.cos(th) * math.cos(ph) / m - g,  # (20)
                tt[0], tt[1], tt[2]]  # (21)-(23)

    state = [i.x, i.y, i.z, i.psi, i.theta, i.phi, 0, 0, 0, 0, 0, 0]
    applied = (m * g, (0.0, 0.0, 0.0))  # the controller's initial data: hover thrust
    poses = [state[:6]]
    for k in range(n_steps):
        ctl.inputs[:13] = [*state[:6], *ref(k * T)]
        ctl.do_step(k, k * T, T)
        o = dict(zip(ctl.OUTPUTS, ctl.outputs, strict=True))
        sol = solve_ivp(rhs, (k * T, (k + 1) * T), state, args=applied, method="DOP853",
                        rtol=1e-10, atol=1e-12)
        state = list(sol.y[:, -1])
        applied = (o["u"], (o["tau_psi"], o["tau_theta"], o["tau_phi"]))  # used next step
        poses.append(state[:6])
    return np.array(poses)


def test_fmu_loop_matches_an_independent_simulation_of_18_to_23():
    """The FMU loop (rigid body, motors, (15) in the controller) against the ideal model
    (18)-(23) under the same sampled law: they differ only by what (15) cancels with
    rates estimated by (67); the stated bound is 1e-5 (m and rad) over 10 s."""
    scenario, out = run("hover", "initial.z=0.3", "initial.psi=0.0", "plant.tau_motor=0.0",
                        stop_time=10.0)
    fmu = np.array([out.data[v] for v in POSE]).T
    ideal = _ideal_loop(scenario, scenario.simulation.n_steps)
    assert fmu.shape == ideal.shape
    err = np.max(np.abs(fmu - ideal), axis=0)
    print("largest FMU-ideal differences (x y z psi theta phi):", err)
    assert err.max() < 1e-5, err
    assert np.max(np.abs(fmu[:, 0] - fmu[0, 0])) > 0.1  # it moved


def test_commands_lag_the_samples_by_one_step():
    """Jacobi: the command that the plant holds on [t_k, t_k+1) is the law evaluated on
    the pose sampled at t_k-1."""
    scenario, out = run("hover", stop_time=3.0)
    d = out.data
    c = scenario.controller
    ctl = ControllerUnit(c.gains(), c.model(), T)
    ctl.setup(0.0)
    ref = scenario.reference.build()
    n = len(d["time"])
    hover = ctl.outputs[:4]
    assert [d[f"w{j}_cmd"][0] for j in range(1, 5)] == hover  # initial data at t_0
    for k in range(n - 1):
        ctl.inputs[:13] = [*(d[v][k] for v in POSE), *ref(k * T)]
        ctl.do_step(k, k * T, T)
        recorded = [d[f"w{j}_cmd"][k + 1] for j in range(1, 5)]
        assert recorded == pytest.approx(ctl.outputs[:4], rel=1e-12), f"k = {k}"


#: Envelope of initial offsets for which convergence is claimed (docs/scenarios.md).
ENVELOPE = {"x": 1.0, "y": 1.0, "psi": 0.5, "theta": 0.1, "phi": 0.1}


@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(x=st.floats(-1.0, 1.0), y=st.floats(-1.0, 1.0), z=st.floats(0.2, 1.0),
       psi=st.floats(-0.5, 0.5), theta=st.floats(-0.1, 0.1), phi=st.floats(-0.1, 0.1))
def test_converges_from_random_offsets_with_the_proofs_bounds(x, y, z, psi, theta, phi):
    scenario, out = run("hover", f"initial.x={x}", f"initial.y={y}", f"initial.z={z}",
                        f"initial.psi={psi}", f"initial.theta={theta}", f"initial.phi={phi}",
                        stop_time=40.0)
    d, s = out.data, out.summary
    assert out.result.status == "completed"
    assert s["final_error"] < 0.02
    c = scenario.controller
    # |tau~_theta|, |tau~_phi| <= M1 always
    assert max(abs(v) for v in d["tau_theta"]) <= c.M_theta1
    assert max(abs(v) for v in d["tau_phi"]) <= c.M_phi1
    # after T1, T2, T3: |a_dot| <= M2, |a| <= M3 (via |nu1| <= M3), |nu2| <= M4
    for a in ("theta", "phi"):
        ph = s["proof_phases"][a]
        M2, M3, M4 = ph["M"][1:]
        assert None not in (ph["T1"], ph["T2"], ph["T3"])
        assert max(ph["T1"], ph["T2"], ph["T3"]) < 30.0
        t = np.array(d["time"])
        assert np.all(np.abs(np.array(d[f"{a}_dot"]))[t >= ph["T1"]] <= M2)
        assert np.all(np.abs(np.array(d[f"nu1_{a}"]))[t >= ph["T2"]] <= M3)
        assert np.all(np.abs(np.array(d[a]))[t >= ph["T2"]] <= M3 + 0.05 * M3)
        assert np.all(np.abs(np.array(d[f"nu2_{a}"]))[t >= ph["T3"]] <= M4)


def test_large_offsets_saturate_and_still_converge():
    """2 m away the outer levels saturate (the nested saturations at work)."""
    _, out = run("hover", "initial.x=2.0", "initial.y=-2.0", stop_time=45.0)
    s = out.summary
    assert s["saturation_time"]["theta4"] > 0.5 and s["saturation_time"]["phi4"] > 0.5
    assert s["final_error"] < 0.02


def test_tracking_error_stays_under_its_bound():
    scenario, out = run("tracking")
    d = out.data
    t = np.array(d["time"])
    err = np.hypot(np.array(d["x"]) - d["x_ref"], np.array(d["y"]) - d["y_ref"])
    after = t >= scenario.expect.tracking_after
    assert err[after].max() < scenario.expect.max_tracking_error
    # the reference really moved around the circle
    assert np.ptp(np.array(d["x_ref"])[after]) > 0.5


def test_uncertain_mass_settles_at_the_predicted_altitude_offset():
    """(24)-(25) without integral action: dm g = -a_z2 (z - z_d) at equilibrium."""
    scenario, out = run("uncertain-mass")
    dm = scenario.plant.mass - scenario.controller.mass
    expected = scenario.reference.z - dm * scenario.controller.g / scenario.controller.a_z2
    assert out.data["z"][-1] == pytest.approx(expected, rel=0.01)
    assert math.hypot(out.data["x"][-1], out.data["y"][-1]) < 0.005
