"""The closed loop on the FMU plant: hover; the FMU loop against the test's own
controller on the test's own integration of (13)-(14), and that comparison failing when
the flown law loses C or J of (15), the guard of (24) or a saturation level; the
one-step delay; convergence and the proof's bounds from random offsets; tracking;
uncertain mass."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from quadcosim.cosim.controller import ControllerUnit
from quadcosim.cosim.run import run_scenario
from quadcosim.cosim.scenario import load

from helpers import J_matrix, W_matrix, coriolis_times_rate, rotation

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


def _law(a, r, p, v, g, M, sign):
    """(61) (sign = +1, p = y) and (66) (sign = -1, p = x), written out as printed."""
    s1, s2, s3, s4 = (lambda q, m=m: min(max(q, -m), m) for m in M)
    v, p = sign * v / g, sign * p / g
    return -s1(r + s2(a + r + s3(2 * a + r + v + s4(r + 3 * a + 3 * v + p))))


class OwnLaw:
    """The test's own sampled controller: (67) backward differences, (24)-(26), (61),
    (66) on the errors turned into the yaw frame, and (15) with J and C from
    tests/helpers.py (J = W^T I W, C eta_dot from the Lagrangian by differences)."""

    def __init__(self, scenario):
        c = scenario.controller
        self.c, self.prev, self.g = c, None, c.g
        self.inertia = (c.Ixx, c.Iyy, c.Izz)

    def __call__(self, pose, ref):
        c, g = self.c, self.g
        prev = self.prev if self.prev is not None else pose
        rates = [(q - q0) / T for q, q0 in zip(pose, prev, strict=True)]  # (67)
        self.prev = list(pose)
        x, y, z, psi, th, ph = pose
        xd, yd, zd, psid, thd, phd = rates
        xr, yr, zr, psir, vxr, vyr, vzr = ref
        r1 = -c.a_z1 * (zd - vzr) - c.a_z2 * (z - zr)  # (25)
        u = (r1 + c.mass * g) / max(math.cos(th) * math.cos(ph), 0.5)  # (24), guarded
        t_psi = -c.a_psi1 * psid - c.a_psi2 * math.remainder(psi - psir, 2 * math.pi)  # (26)
        cs, sn = math.cos(psi), math.sin(psi)
        ex, ey = cs * (x - xr) + sn * (y - yr), -sn * (x - xr) + cs * (y - yr)
        evx, evy = cs * (xd - vxr) + sn * (yd - vyr), -sn * (xd - vxr) + cs * (yd - vyr)
        Mt = (c.M_theta1, c.M_theta2, c.M_theta3, c.M_theta4)
        Mp = (c.M_phi1, c.M_phi2, c.M_phi3, c.M_phi4)
        t_th = _law(th, thd, ex, evx, g, Mt, -1.0)  # (66)
        t_ph = _law(ph, phd, ey, evy, g, Mp, 1.0)  # (61)
        eta, eta_d = np.array([psi, th, ph]), np.array([psid, thd, phd])
        tau = coriolis_times_rate(eta, eta_d, self.inertia) + \
            J_matrix(eta, self.inertia) @ np.array([t_psi, t_th, t_ph])  # (15)
        # the motors hold moments about the body axes, M = W^-T tau at the sample
        return u, np.linalg.solve(W_matrix(eta).T, tau)


def _own_loop(scenario, n_steps):
    """The plant integrated independently: (13) with the thrust turned by
    R = Rz(psi) Rx(-phi) Ry(-theta) and (14), J eta_ddot = tau - C eta_dot, with J and C
    of tests/helpers.py (scipy, tight tolerances), closed by :class:`OwnLaw` with a
    zero-order hold of the thrust and the body moments (what motors hold) and the
    loop's one-step delay (the plant holds the hover thrust during the first step)."""
    i, p = scenario.initial, scenario.plant
    m, g = p.mass, 9.81
    inertia = (p.Ixx or 6.228e-3, p.Iyy or 6.228e-3, p.Izz or 1.121e-2)
    law = OwnLaw(scenario)
    ref = scenario.reference.build()

    def rhs(_t, s, u, moments):
        eta, eta_d = s[3:6], s[9:12]
        tau = W_matrix(eta).T @ moments  # the generalized forces of the held moments
        acc = rotation(*eta) @ np.array([0.0, 0.0, u]) / m - np.array([0.0, 0.0, g])  # (13)
        eta_dd = np.linalg.solve(J_matrix(eta, inertia),
                                 tau - coriolis_times_rate(eta, eta_d, inertia))  # (14)
        return np.concatenate([s[6:9], eta_d, acc, eta_dd])

    state = np.array([i.x, i.y, i.z, i.psi, i.theta, i.phi, i.vx, i.vy, i.vz,
                      i.psi_dot, i.theta_dot, i.phi_dot], float)
    applied = (m * g, np.zeros(3))
    poses = [state[:6].copy()]
    for k in range(n_steps):
        command = law(list(state[:6]), ref(k * T))
        sol = solve_ivp(rhs, (k * T, (k + 1) * T), state, args=applied, method="DOP853",
                        rtol=1e-10, atol=1e-12)
        state = sol.y[:, -1]
        applied = command  # the plant holds it from the next step on
        poses.append(state[:6].copy())
    return np.array(poses)


#: The comparison flight: the throw, tilted by 1.1 rad in pitch at release, pitching back
#: at 1.1 rad/s (so that the
#: guard of (24) is active: cos 1.1 = 0.45 < 0.5), with instantaneous motors that have
#: the headroom never to clip (the oracle has no motors), for 4 s.
COMPARE = ("initial.theta=1.1", "initial.theta_dot=-1.1", "plant.tau_motor=0.0",
           "plant.w_max=3000.0", "controller.w_max=3000.0")
#: The largest FMU-oracle difference (m, rad) over those 4 s that the loop must meet: the
#: two agree to about 6e-10 (RK4 at T/100 against DOP853, C by differences); removing
#: C or J from (15), the guard of (24) or sigma3 moves them by 0.1 to 20.
COMPARE_TOL = 1e-7


def _compare():
    scenario, out = run("throw", *COMPARE, stop_time=4.0)
    fmu = np.array([out.data[v] for v in POSE]).T
    own = _own_loop(scenario, scenario.simulation.n_steps)
    d = out.data
    tilt = np.cos(np.array(d["theta"])) * np.cos(np.array(d["phi"]))
    return float(np.max(np.abs(fmu - own))), out, tilt


def test_fmu_loop_matches_an_independent_controller_and_plant():
    """The FMU loop (rigid body, motors, ControllerUnit) against the test's own law on
    the test's own integration of (13)-(14): equal within COMPARE_TOL over a flight in
    which every saturation level of roll saturates (2 to 4 of pitch) and the tilt starts
    beyond the guard of (24)."""
    err, out, tilt = _compare()
    print("largest FMU-own difference:", err)
    assert err < COMPARE_TOL
    assert tilt.min() < 0.5  # the guard acts
    sat = out.summary["saturation"]
    assert all(sat["phi"][str(i)]["time"] > 0 for i in (1, 2, 3, 4))
    assert all(sat["theta"][str(i)]["time"] > 0 for i in (2, 3, 4))


def _zero_coriolis(tr, eta_dot, model):
    return (0.0, 0.0, 0.0)


def _identity_J(tr, model):
    return ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _no_guard(post_init):
    def patched(self):
        post_init(self)
        self.min_tilt_cos = 1e-9
    return patched


def _sigma3_removed(nested_saturation):
    """The law of (61) and (66) with sigma3 the identity: M3 = inf (sat(s, inf) is s)."""
    def without_sigma3(angle, rate, pos, vel, g, M, sign, out=None):
        return nested_saturation(angle, rate, pos, vel, g, (M[0], M[1], math.inf, M[3]),
                                 sign, out)
    return without_sigma3


#: What each break-it test removes from the flown law, and how (the controller module's
#: functions are looked up at call time, so patching them changes the running law).
BREAKS = {
    "C of (15)": ("_coriolis", lambda ctl: _zero_coriolis),
    "J of (15)": ("_J", lambda ctl: _identity_J),
    "guard of (24)": ("guard", None),
    "sigma3 of (61) and (66)": ("nested_saturation",
                                lambda ctl: _sigma3_removed(ctl.nested_saturation)),
}


@pytest.mark.parametrize("what", sorted(BREAKS))
def test_the_comparison_fails_when_the_flown_law_loses(what, monkeypatch):
    from quadcosim.cosim import controller as ctl

    name, make = BREAKS[what]
    if name == "guard":
        monkeypatch.setattr(ctl.ControllerUnit, "__post_init__",
                            _no_guard(ctl.ControllerUnit.__post_init__))
    else:
        monkeypatch.setattr(ctl, name, make(ctl))
    err, *_ = _compare()
    print(what, "removed: largest FMU-own difference:", err)
    assert err > 100 * COMPARE_TOL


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
    # T1, T2, T3 within the bounds derived from the start (docs/proof.md), and after T2
    # the angle within the envelope that |nu1| <= M3 gives (the printed |a| <= M3 is
    # only its limit)
    for a in ("theta", "phi"):
        ph = s["proof_phases"][a]
        for i in (1, 2, 3):
            assert ph[f"T{i}"] is not None and ph[f"T{i}"] <= ph["bound"][f"T{i}"], ph
        assert ph["angle_after_T2"]["excess"] <= 0.0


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
