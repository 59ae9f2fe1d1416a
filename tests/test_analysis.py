"""The linear analysis of the loops (quadcosim.cosim.analysis) against the paper and
against expectations worked out here independently: the expansion of (61)/(66) by hand,
the closed form of pole placement on a double integrator, and a step-by-step numpy
simulation of the sampled loop (exact ZOH of the integrator chain, the backward
differences of (67), the Jacobi master's one step of delay)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from quadcosim.cosim import analysis

T = 1 / 14
G = 9.81
MASS = 0.52
M_LEVELS = {"M_theta1": 2.0, "M_theta2": 1.0, "M_theta3": 0.2, "M_theta4": 0.1,
            "M_phi1": 2.0, "M_phi2": 1.0, "M_phi3": 0.2, "M_phi4": 0.1}
# Section 4.2, as printed
PAPER = {"a_psi1": 2.374, "a_psi2": 0.08, "a_z1": 0.001, "a_z2": 0.002, **M_LEVELS}
# The pole-placement defaults, by the closed form (poles -2, -2): a1 = 4 m, a2 = 4 m
PP = {"a_z1": 4 * MASS, "a_z2": 4 * MASS, "a_psi1": 4.0, "a_psi2": 4.0, **M_LEVELS}


# --- the hand expansion of (61) and (66), sigmas the identity -------------------------------
# (61): tau = -(phi_d + (phi + phi_d) + (2 phi + phi_d + y_d/g)
#               + (phi_d + 3 phi + 3 y_d/g + y/g))
#           = -(y/g + 4 y_d/g + 6 phi + 4 phi_d)
# (66): the same with -x for y.  States (pos, vel, angle, rate).
def roll_K(g):
    return np.array([1 / g, 4 / g, 6.0, 4.0])


def pitch_K(g):
    return np.array([-1 / g, -4 / g, 6.0, 4.0])


# --- an independent model of the sampled loop -------------------------------------------
def zoh_chain4(x, u, c, T):
    """Exact step over T with u held, of p'' = c a, a'' = u (the chain is nilpotent, so the
    Taylor series ends): roll with c = g (33)-(34), pitch with c = -g (64)-(65)."""
    p, pd, a, ad = x
    return np.array([
        p + T * pd + c * (T**2 / 2 * a + T**3 / 6 * ad + T**4 / 24 * u),
        pd + c * (T * a + T**2 / 2 * ad + T**3 / 6 * u),
        a + T * ad + T**2 / 2 * u,
        ad + T * u,
    ])


def zoh_chain2(x, u, b, T):
    """Exact step of p'' = b u over T with u held."""
    p, v = x
    return np.array([p + T * v + T**2 / 2 * b * u, v + T * b * u])


class SampledLoop:
    """The sampled loop step by step. Augmented state: plant state, previous measured
    pose (for (67)), the d controls computed but not yet applied (most recent first)."""

    def __init__(self, plant_step, measured, Kp, Kv, T, delay=1, gain=1.0):
        self.plant_step, self.measured = plant_step, list(measured)
        self.Kp, self.Kv = np.asarray(Kp, float), np.asarray(Kv, float)
        self.T, self.d, self.gain = T, delay, gain
        self.n_plant = 2 * len(self.measured)

    def step(self, s, ref=0.0):
        n, m = self.n_plant, len(self.measured)
        x, q_prev, held = s[:n], s[n:n + m], list(s[n + m:])
        q = x[self.measured]
        q_dot = (q - q_prev) / self.T  # (67)
        err = q.copy()
        err[0] -= ref  # the law acts on position - setpoint
        c = -self.gain * (self.Kp @ err + self.Kv @ q_dot)
        if self.d == 0:
            u = c
        else:
            u = held[-1]  # computed d samples ago
            held = [c] + held[:-1]
        return np.concatenate([self.plant_step(x, u), q, held])

    def initial(self, x0):
        x0 = np.asarray(x0, float)
        # before its first sample the controller has no previous pose: q_prev = q_0
        return np.concatenate([x0, x0[self.measured], np.zeros(self.d)])

    def matrix(self):
        """The transition matrix, column by column from the step."""
        dim = self.n_plant + len(self.measured) + self.d
        return np.column_stack([self.step(e) for e in np.eye(dim)])

    def spectral_radius(self):
        return float(np.max(np.abs(np.linalg.eigvals(self.matrix()))))


def roll_loop(T=T, delay=1, gain=1.0, g=G):
    K = roll_K(g)
    return SampledLoop(lambda x, u: zoh_chain4(x, u, g, T), [0, 2], K[0::2], K[1::2], T,
                       delay, gain)


def pitch_loop(T=T, delay=1, gain=1.0, g=G):
    K = pitch_K(g)
    return SampledLoop(lambda x, u: zoh_chain4(x, u, -g, T), [0, 2], K[0::2], K[1::2], T,
                       delay, gain)


def altitude_loop(a1, a2, m, T=T, delay=1, gain=1.0):
    return SampledLoop(lambda x, u: zoh_chain2(x, u, 1 / m, T), [0], [a2], [a1], T, delay,
                       gain)


def rho(sys):
    """Spectral radius of a discrete system's state matrix."""
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(sys.A)))))


@pytest.fixture(scope="module")
def pp_margins():
    return analysis.margins(PP, MASS, T)


@pytest.fixture(scope="module")
def pp_report():
    return analysis.report(PP, MASS, T)


@pytest.fixture(scope="module")
def paper_report():
    return analysis.report(PAPER, MASS, T)


# --- continuous loops ---------------------------------------------------------------------
@pytest.mark.parametrize("g", [9.81, 3.71, 24.8])
def test_roll_and_pitch_poles_are_s_plus_1_to_the_4th(g):
    loops = analysis.continuous_loops(PP, MASS, g=g)
    for name in ("roll", "pitch"):
        coeffs = np.poly(np.asarray(loops[name].A))
        np.testing.assert_allclose(coeffs, [1, 4, 6, 4, 1], atol=1e-9)


def test_linear_feedback_is_61_and_66_expanded_by_hand():
    K = analysis.linear_feedback(PP, MASS, g=G)
    np.testing.assert_allclose(K["roll"], roll_K(G), rtol=1e-15)
    np.testing.assert_allclose(K["pitch"], pitch_K(G), rtol=1e-15)
    np.testing.assert_allclose(K["altitude"], [PP["a_z2"], PP["a_z1"]])
    np.testing.assert_allclose(K["yaw"], [PP["a_psi2"], PP["a_psi1"]])


def test_the_law_analysed_is_the_law_flown():
    """The linear feedback is that of ControllerUnit's own law: for random states within
    every level's linear range, the flown tau~ (the unit's output) equals -K state."""
    from quadcosim.cosim.controller import ControllerUnit, Gains, Model

    K = analysis.linear_feedback(PP, MASS, g=G)
    big = (1e6, 5e5, 2e5, 1e5)  # no level binds
    ctl = ControllerUnit(Gains(1.0, 1.0, 1.0, 1.0, big, big), Model(g=G), T=1 / 14)
    rng = np.random.default_rng(66)
    for _ in range(20):
        x, y, th, ph, xd, yd, thd, phd = rng.uniform(-0.5, 0.5, 8)
        ctl.setup(0.0)
        T = ctl.T
        # two samples so that (67) gives the rates exactly (constant-rate motion)
        ctl.inputs[:13] = [x - xd * T, y - yd * T, 1.0, 0.0, th - thd * T, ph - phd * T,
                         0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
        ctl.do_step(0, 0.0, T)
        ctl.inputs[:13] = [x, y, 1.0, 0.0, th, ph, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
        ctl.do_step(1, T, T)
        out = dict(zip(ctl.OUTPUTS, ctl.outputs, strict=True))
        assert out["tau_phi"] == pytest.approx(-K["roll"] @ [y, yd, ph, phd], abs=1e-9)
        assert out["tau_theta"] == pytest.approx(-K["pitch"] @ [x, xd, th, thd], abs=1e-9)


def test_the_analysis_follows_a_change_of_the_flown_law(monkeypatch):
    """analysis linearises controller.nested_saturation itself: change the flown law
    (an extra -a in tau~) and the poles move off (s+1)^4."""
    from quadcosim.cosim import controller

    real = controller.nested_saturation

    def changed(angle, rate, pos, vel, g, M, sign, out=None):
        return real(angle, rate, pos, vel, g, M, sign, out) - controller.sat(angle, M[1])

    monkeypatch.setattr(controller, "nested_saturation", changed)
    loops = analysis.continuous_loops(PP, MASS, g=G)
    coeffs = np.poly(np.asarray(loops["roll"].A))
    assert not np.allclose(coeffs, [1, 4, 6, 4, 1], atol=1e-6)


def test_altitude_and_yaw_are_29_and_30():
    loops = analysis.continuous_loops(PAPER, MASS)
    a1, a2 = PAPER["a_z1"], PAPER["a_z2"]
    np.testing.assert_allclose(np.poly(np.asarray(loops["altitude"].A)),
                               [1, a1 / MASS, a2 / MASS], rtol=1e-12)
    np.testing.assert_allclose(np.poly(np.asarray(loops["yaw"].A)),
                               [1, PAPER["a_psi1"], PAPER["a_psi2"]], rtol=1e-12)


def test_continuous_setpoint_is_reached():
    loops = analysis.continuous_loops(PP, MASS)
    for name in analysis.LOOPS:
        sys_ = loops[name]
        # steady state of x' = A x + B r: x = -A^-1 B r, position first
        x_ss = -np.linalg.solve(np.asarray(sys_.A), np.asarray(sys_.B)).ravel()
        np.testing.assert_allclose(x_ss, np.eye(len(x_ss))[0], atol=1e-9, err_msg=name)


# --- pole placement -----------------------------------------------------------------------
@pytest.mark.parametrize("m", [0.52, 1.5, 0.03])
@pytest.mark.parametrize("poles", [(-2.0, -2.0), (-1.0, -3.0), (-1 + 2j, -1 - 2j),
                                   (-0.5, -7.0)])
def test_pole_placement_matches_the_closed_form(m, poles):
    p1, p2 = poles
    gains = analysis.pole_placement_gains(m, altitude_poles=poles, yaw_poles=poles[::-1])
    # m z'' = -a1 z' - a2 z  <=>  m (s - p1)(s - p2) = m s^2 + a1 s + a2
    assert gains["a_z1"] == pytest.approx((-m * (p1 + p2)).real, rel=1e-10)
    assert gains["a_z2"] == pytest.approx((m * p1 * p2).real, rel=1e-10)
    assert gains["a_psi1"] == pytest.approx((-(p1 + p2)).real, rel=1e-10)
    assert gains["a_psi2"] == pytest.approx((p1 * p2).real, rel=1e-10)
    assert all(isinstance(v, float) and v > 0 for v in gains.values())


def test_pole_placement_defaults():
    gains = analysis.pole_placement_gains(MASS)
    assert gains == pytest.approx({k: PP[k] for k in ("a_z1", "a_z2", "a_psi1", "a_psi2")})


@pytest.mark.parametrize("kw", [{"altitude_poles": (-1.0, 1.0)},
                                {"yaw_poles": (-1 + 1j, -1 + 1j)},
                                {"yaw_poles": (-1.0,)},
                                {"altitude_poles": (0.0, -1.0)}])
def test_pole_placement_rejects_bad_poles(kw):
    with pytest.raises(ValueError):
        analysis.pole_placement_gains(MASS, **kw)


# --- sampled loops ------------------------------------------------------------------------
def test_discrete_loops_are_stable_for_the_default_gains():
    loops = analysis.discrete_loops(PP, MASS, T)
    for name in analysis.LOOPS:
        assert loops[name].dt == pytest.approx(T)
        assert rho(loops[name]) < 1, name
    # the state counts: plant + previous pose of (67) + one held control
    assert [loops[n].nstates for n in analysis.LOOPS] == [7, 7, 4, 4]


@pytest.mark.parametrize("make, name", [(roll_loop, "roll"), (pitch_loop, "pitch")])
def test_sampled_decay_rate_matches_the_spectral_radius(make, name):
    """Simulate the linear sampled loop from an offset and read the decay rate off the
    response's envelope; it must be the spectral radius of the module's closed loop."""
    loop = make()
    s = loop.initial([0.5, 0.0, 0.02, 0.0])
    norms = []
    for _ in range(800):
        s = loop.step(s)
        norms.append(np.linalg.norm(s))
    norms = np.array(norms)
    k1, k2, w = 200, 600, 100  # windows longer than the slow oscillation's period
    rate = (norms[k2:k2 + w].max() / norms[k1:k1 + w].max()) ** (1 / (k2 - k1))
    module_rho = rho(analysis.discrete_loops(PP, MASS, T)[name])
    assert rate == pytest.approx(module_rho, abs=5e-4)
    # and the whole spectrum agrees with the transition matrix built from the step
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(loop.matrix())),
        np.sort_complex(np.linalg.eigvals(np.asarray(
            analysis.discrete_loops(PP, MASS, T)[name].A))), atol=1e-7)


def test_sampled_step_response_matches_the_simulation():
    """The module's discrete closed loop (input: setpoint) against the step-by-step loop."""
    import control

    n = 300
    loops = analysis.discrete_loops(PP, MASS, T)
    cases = [("roll", roll_loop(), 0), ("pitch", pitch_loop(), 0),
             ("altitude", altitude_loop(PP["a_z1"], PP["a_z2"], MASS), 0)]
    for name, loop, idx in cases:
        resp = control.forced_response(loops[name], T=np.arange(n) * T, U=np.ones(n))
        y_mod = np.asarray(resp.outputs)[0]
        s = np.zeros(loop.n_plant + len(loop.measured) + loop.d)
        y_sim = []
        for _ in range(n):
            y_sim.append(s[idx])
            s = loop.step(s, ref=1.0)
        np.testing.assert_allclose(y_mod, y_sim, atol=1e-9, err_msg=name)
        assert y_sim[-1] == pytest.approx(1.0, abs=0.05)


def test_jacobi_delay_is_one_step():
    """With a step in the setpoint at k = 0 the plant moves at the earliest in the third
    sample: the control of sample 0 is applied during [t_1, t_2)."""
    import control

    sys_ = analysis.discrete_loops(PP, MASS, T)["yaw"]
    resp = control.forced_response(sys_, T=np.arange(4) * T, U=np.ones(4))
    psi, u = np.asarray(resp.outputs)
    assert psi[0] == psi[1] == 0.0 and psi[2] > 0
    assert u[0] == 0.0 and u[1] == pytest.approx(PP["a_psi2"])
    sys0 = analysis.discrete_loops(PP, MASS, T, delay_steps=0)["yaw"]
    psi0 = np.asarray(control.forced_response(sys0, T=np.arange(3) * T,
                                              U=np.ones(3)).outputs)[0]
    assert psi0[0] == 0.0 and psi0[1] > 0


def test_sampled_poles_tend_to_the_continuous_ones():
    """Without delay and with T small, the two slow poles are close to exp(p T)."""
    Ts = 1e-3
    gains = {**PP, **analysis.pole_placement_gains(MASS, (-1.0, -3.0), (-1.0, -3.0))}
    loops = analysis.discrete_loops(gains, MASS, Ts, delay_steps=0)
    for name in ("altitude", "yaw"):
        z = np.linalg.eigvals(np.asarray(loops[name].A))
        slow = sorted(np.log(z[np.abs(z) > 0.5]).real / Ts)
        assert slow == pytest.approx([-3.0, -1.0], rel=0.01)


def test_paper_gains_give_a_barely_moving_altitude_loop(paper_report):
    loops = analysis.discrete_loops(PAPER, MASS, T)
    assert 0.999 < rho(loops["altitude"]) < 1.0
    assert altitude_loop(PAPER["a_z1"], PAPER["a_z2"], MASS).spectral_radius() > 0.999
    cont = paper_report["loops"]["altitude"]["continuous"]
    # m s^2 + a1 s + a2: wn = sqrt(a2/m), zeta = a1 / (2 sqrt(m a2))
    wn = math.sqrt(PAPER["a_z2"] / MASS)
    assert cont["wn_rad_s"][0] == pytest.approx(wn, rel=1e-9)
    assert cont["min_zeta"] == pytest.approx(PAPER["a_z1"] / (2 * math.sqrt(MASS * PAPER["a_z2"])),
                                             rel=1e-9)
    assert cont["time_constant_s"] > 600  # 2 m / a_z1 = 1040 s
    assert paper_report["loops"]["altitude"]["discrete"]["spectral_radius"] > 0.999


# --- margins ------------------------------------------------------------------------------
def test_continuous_roll_margins_by_hand(pp_margins):
    """L(s) = (4 s^3 + 6 s^2 + 4 s + 1) / s^4. On s = jw, L = N(jw)/w^4 with
    N = 1 - 6 w^2 + j (4 w - 4 w^3): real (and negative) at w = 1, L(j) = -5, so the loop
    goes unstable when its gain drops to 1/5; no upper limit."""
    for name in ("roll", "pitch"):
        m = pp_margins[name]["continuous"]
        assert m["gain_margin"] is None
        assert m["gain_margin_lower"] == pytest.approx(0.2, rel=1e-9)
        assert m["phase_crossover_lower_rad_s"] == pytest.approx(1.0, rel=1e-6)
        # |N(jw)|^2 = w^8: (1 - 6 w^2)^2 + 16 w^2 (1 - w^2)^2 - w^8 = 0, in w
        poly = (np.polynomial.Polynomial([1, 0, -6]) ** 2
                + 16 * np.polynomial.Polynomial([0, 1]) ** 2
                * np.polynomial.Polynomial([1, 0, -1]) ** 2
                - np.polynomial.Polynomial([0] * 8 + [1]))
        r = poly.roots()
        wc = max(x.real for x in r if abs(x.imag) < 1e-9 and x.real > 0)
        N = 1 - 6 * wc**2 + 1j * (4 * wc - 4 * wc**3)
        assert m["gain_crossover_rad_s"] == pytest.approx(wc, rel=1e-8)
        assert m["phase_margin_deg"] == pytest.approx(180 + math.degrees(np.angle(N)), abs=1e-6)


def test_continuous_altitude_margins_by_hand(pp_margins):
    """L = (a1 s + a2)/(m s^2): phase above -180 everywhere (no gain margin); the
    crossover solves m^2 w^4 = a1^2 w^2 + a2^2."""
    a1, a2 = PP["a_z1"], PP["a_z2"]
    w2 = (a1**2 + math.sqrt(a1**4 + 4 * MASS**2 * a2**2)) / (2 * MASS**2)
    wc = math.sqrt(w2)
    m = pp_margins["altitude"]["continuous"]
    assert m["gain_margin"] is None and m["gain_margin_lower"] is None
    assert m["gain_crossover_rad_s"] == pytest.approx(wc, rel=1e-8)
    assert m["phase_margin_deg"] == pytest.approx(math.degrees(math.atan2(a1 * wc, a2)), abs=1e-6)


@pytest.mark.parametrize("name, make", [("roll", roll_loop), ("pitch", pitch_loop)])
def test_discrete_gain_margins_bound_the_stable_gains(pp_margins, name, make):
    """Scaling the independent sampled loop's gain just inside / outside the reported
    margins keeps it stable / makes it unstable."""
    m = pp_margins[name]["discrete"]
    up, low = m["gain_margin"], m["gain_margin_lower"]
    assert up is not None and low is not None and low < 1 < up
    assert make(gain=up * (1 - 1e-6)).spectral_radius() < 1
    assert make(gain=up * (1 + 1e-6)).spectral_radius() > 1
    assert make(gain=low * (1 + 1e-6)).spectral_radius() < 1
    assert make(gain=low * (1 - 1e-6)).spectral_radius() > 1


def test_discrete_altitude_gain_margin_bounds_the_stable_gains(pp_margins):
    m = pp_margins["altitude"]["discrete"]
    up = m["gain_margin"]
    assert m["gain_margin_lower"] is None
    loop = lambda k: altitude_loop(PP["a_z1"], PP["a_z2"], MASS, gain=k)  # noqa: E731
    assert loop(up * (1 - 1e-6)).spectral_radius() < 1 < loop(up * (1 + 1e-6)).spectral_radius()
    assert loop(1e-3).spectral_radius() < 1  # no lower limit


def test_discrete_phase_margin_from_an_independent_frequency_response(pp_margins):
    """L(z) = z^-1 K(z) C (zI - Ad)^-1 Bd, with K(z) = Kp + Kv (1 - 1/z)/T, written here."""
    Ad = np.column_stack([zoh_chain4(e, 0.0, G, T) for e in np.eye(4)])
    Bd = zoh_chain4(np.zeros(4), 1.0, G, T)
    K = roll_K(G)

    def L(w):
        z = np.exp(1j * w * T)
        X = np.linalg.solve(z * np.eye(4) - Ad, Bd)
        Kz = K[0::2] + K[1::2] * (1 - 1 / z) / T
        return (Kz[0] * X[0] + Kz[1] * X[2]) / z

    m = pp_margins["roll"]["discrete"]
    wc = m["gain_crossover_rad_s"]
    assert abs(L(wc)) == pytest.approx(1.0, abs=1e-9)
    assert m["phase_margin_deg"] == pytest.approx(180 + math.degrees(np.angle(L(wc))), abs=1e-6)
    # the crossover is the only one: |L| decreases through 1 on a grid
    w = np.logspace(-3, math.log10(math.pi / T) - 1e-9, 4000)
    mag = np.abs([L(x) for x in w])
    assert np.count_nonzero(np.diff(np.sign(mag - 1))) == 1
    # the delay margin: the extra whole steps of delay within it keep the loop stable
    extra = int(m["delay_margin_s"] // T)
    assert roll_loop(delay=1 + extra).spectral_radius() < 1
    assert roll_loop(delay=2 + extra).spectral_radius() > 1


def test_the_delay_costs_phase(pp_margins):
    m0 = analysis.margins(PP, MASS, T, delay_steps=0)
    for name in analysis.LOOPS:
        c, d1, d0 = (pp_margins[name]["continuous"], pp_margins[name]["discrete"],
                     m0[name]["discrete"])
        assert c["phase_margin_deg"] > d0["phase_margin_deg"] > d1["phase_margin_deg"] > 20


# --- report -------------------------------------------------------------------------------
def test_report_is_json_and_consistent(pp_report, paper_report):
    for rep in (pp_report, paper_report):
        json.dumps(rep, allow_nan=False)
        assert rep["T"] == pytest.approx(T) and rep["delay_steps"] == 1
        assert rep["saturation"]["roll"] == [2.0, 1.0, 0.2, 0.1]
        for name in analysis.LOOPS:
            for dom in ("continuous", "discrete"):
                r = rep["loops"][name][dom]
                poles = np.array([complex(*p) for p in r["poles"]])
                if dom == "continuous":
                    assert r["stable"] == bool(poles.real.max() < 0)
                else:
                    assert r["stable"] == bool(np.abs(poles).max() < 1)
                    assert r["spectral_radius"] == pytest.approx(np.abs(poles).max())
                assert len(r["zeta"]) == len(r["wn_rad_s"]) == len(poles)
                assert r["stable"], (name, dom)
    roll = pp_report["loops"]["roll"]
    np.testing.assert_allclose([complex(*p) for p in roll["continuous"]["poles"]], -1.0,
                               atol=1e-3)
    assert roll["discrete"]["spectral_radius"] == pytest.approx(roll_loop().spectral_radius(),
                                                                rel=1e-9)


def test_format_report(pp_report):
    text = analysis.format_report(pp_report)
    for word in (*analysis.LOOPS, "continuous", "discrete", "PM", "GM"):
        assert word in text
    assert len(text.splitlines()) > 10


def test_bad_arguments():
    with pytest.raises(KeyError, match="a_z1"):
        analysis.continuous_loops({"a_z2": 1.0, "a_psi1": 1.0, "a_psi2": 1.0}, MASS)
    with pytest.raises(ValueError):
        analysis.discrete_loops(PP, MASS, T=0.0)
    with pytest.raises(ValueError):
        analysis.discrete_loops(PP, MASS, delay_steps=-1)
    with pytest.raises(ValueError):
        analysis.continuous_loops(PP, -1.0)


def test_python_control_loads_with_the_analysis_only():
    code = ("import sys, quadcosim.cosim; assert 'control' not in sys.modules; "
            "import quadcosim.cosim.analysis; assert 'control' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
