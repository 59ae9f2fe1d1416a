"""The control law of section 3 against the paper's equations, written out here."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadcosim.cosim import controller as C

from helpers import J_matrix, coriolis_times_rate, motor_moments

G = 9.81
M = (2.0, 1.0, 0.2, 0.1)
finite = st.floats(-5.0, 5.0, allow_nan=False)


def sigma(s, m):
    return float(np.clip(s, -m, m))


def eq61(phi, phi_d, y, y_d, M):
    """(61) as printed."""
    inner4 = sigma(phi_d + 3 * phi + 3 * y_d / G + y / G, M[3])
    inner3 = sigma(2 * phi + phi_d + y_d / G + inner4, M[2])
    inner2 = sigma(phi + phi_d + inner3, M[1])
    return -sigma(phi_d + inner2, M[0])


def eq66(theta, theta_d, x, x_d, M):
    """(66) as printed."""
    inner4 = sigma(theta_d + 3 * theta - 3 * x_d / G - x / G, M[3])
    inner3 = sigma(2 * theta + theta_d - x_d / G + inner4, M[2])
    inner2 = sigma(theta + theta_d + inner3, M[1])
    return -sigma(theta_d + inner2, M[0])


@settings(max_examples=300, deadline=None)
@given(finite, finite, finite, finite)
def test_roll_and_pitch_laws_are_61_and_66(a, a_d, p, v):
    assert C.nested_saturation(a, a_d, p, v, G, M, 1.0) == pytest.approx(
        eq61(a, a_d, p, v, M), abs=1e-15)
    assert C.nested_saturation(a, a_d, p, v, G, M, -1.0) == pytest.approx(
        eq66(a, a_d, p, v, M), abs=1e-15)
    # |tau~| <= M1 always
    assert abs(C.nested_saturation(a, a_d, p, v, G, M, 1.0)) <= M[0]


def test_unsaturated_law_is_linear_with_poles_at_minus_one():
    """With every sigma inactive, (61) is -(4 phi_dot + 6 phi + 4 y_dot/g + y/g): the
    coefficients of (s + 1)^4 on the chain y/g -> phi."""
    rng = np.random.default_rng(61)
    for _ in range(50):
        phi, phi_d, y, y_d = rng.uniform(-1e-3, 1e-3, size=4)
        expected = -(4 * phi_d + 6 * phi + 4 * y_d / G + y / G)
        assert C.nested_saturation(phi, phi_d, y, y_d, G, M, 1.0) == pytest.approx(
            expected, rel=1e-12, abs=1e-18)


def test_chain_reports_the_nus_of_39_49_56():
    out = [0.0] * 7
    phi, phi_d, y, y_d = 0.01, -0.02, 0.3, 0.1
    C.nested_saturation(phi, phi_d, y, y_d, G, M, 1.0, out)
    nu1 = phi + phi_d  # (39)
    nu2 = nu1 + phi + y_d / G  # (49)
    nu3 = nu2 + 2 * y_d / G + phi + y / G  # (56)
    assert out[:3] == pytest.approx([nu1, nu2, nu3], abs=1e-15)


@pytest.mark.parametrize("M_bad, eq", [((1.0, 1.0, 0.2, 0.1), "(42)"),
                                       ((2.0, 1.0, 0.6, 0.1), "(47)"),
                                       ((2.0, 1.0, 0.2, 0.2), "(54)")])
def test_gains_that_break_the_m_inequalities_are_rejected(M_bad, eq):
    with pytest.raises(ValueError, match=r"M_phi\d = .* must be >= 2 M_phi\d = .*"
                                         + re.escape(eq)):
        C.Gains(1.0, 1.0, 1.0, 1.0, M_phi=M_bad).check()


def test_input_change_15_with_the_model_J_and_C():
    """tau = C eta_dot + J tau~ against J and C built in the tests from the rotation."""
    model = C.Model(Ixx=0.006, Iyy=0.009, Izz=0.013)
    inertia = (model.Ixx, model.Iyy, model.Izz)
    rng = np.random.default_rng(15)
    for _ in range(20):
        theta, phi = rng.uniform(-1.2, 1.2, size=2)
        eta_dot = rng.uniform(-2, 2, size=3)
        tt = rng.uniform(-2, 2, size=3)
        expected = coriolis_times_rate([0.4, theta, phi], eta_dot, inertia) + \
            J_matrix([0.4, theta, phi], inertia) @ tt
        got = C.input_change(C.trig(theta, phi), tuple(eta_dot), tuple(tt), model)
        assert got == pytest.approx(expected, abs=1e-9)


def test_allocation_inverts_5_and_7():
    model = C.Model()
    rng = np.random.default_rng(7)
    for _ in range(50):
        u = rng.uniform(3.0, 8.0)
        Mb = rng.uniform(-0.05, 0.05, size=2).tolist() + [rng.uniform(-0.002, 0.002)]
        w, flag = C.allocate(u, tuple(Mb), model)
        assert flag == 0
        assert model.k * sum(x * x for x in w) == pytest.approx(u, rel=1e-12)
        assert motor_moments(w, model.l, model.k, model.b) == pytest.approx(Mb, abs=1e-12)


def test_allocation_respects_thrust_bounds_and_gives_way_on_yaw_first():
    model = C.Model()
    f_max = model.k * model.w_max**2
    # a yaw demand that cannot be met alongside the thrust: yaw is reduced, roll kept
    u = 3.5 * f_max
    w, flag = C.allocate(u, (0.02, 0.0, 0.05), model)
    assert flag == 1
    assert all(0.0 <= x <= model.w_max + 1e-9 for x in w)
    Mb = motor_moments(w, model.l, model.k, model.b)
    assert model.k * sum(x * x for x in w) == pytest.approx(u, rel=1e-9)
    assert Mb[0] == pytest.approx(0.02, rel=1e-9)
    assert 0.0 <= Mb[2] < 0.05
    # a roll demand beyond what the motors can give: roll scaled, thrust kept
    w, flag = C.allocate(2.0, (5.0, 0.0, 0.0), model)
    assert flag == 2 and all(0.0 <= x <= model.w_max + 1e-9 for x in w)
    assert model.k * sum(x * x for x in w) == pytest.approx(2.0, rel=1e-9)


def _controller(**kw):
    gains = C.Gains(2.08, 2.08, 4.0, 4.0)
    return C.ControllerUnit(gains, C.Model(), 1 / 14, **kw)


def _sample(ctl, pose, ref=(0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0)):
    ctl.inputs[:13] = [*pose, *ref]  # the switches (armed, modes, manual) stay
    ctl.do_step(0, 0.0, 1 / 14)
    return dict(zip(ctl.OUTPUTS, ctl.outputs, strict=True))


def test_altitude_and_yaw_laws_24_to_26_with_67_derivatives():
    ctl = _controller()
    ctl.setup(0.0)
    T = 1 / 14
    _sample(ctl, (0.0, 0.0, 0.10, 0.20, 0.05, -0.04))
    out = _sample(ctl, (0.0, 0.0, 0.12, 0.19, 0.05, -0.04))
    z_dot, psi_dot = (0.12 - 0.10) / T, (0.19 - 0.20) / T  # (67)
    r1 = -2.08 * z_dot - 2.08 * (0.12 - 0.3)  # (25)
    assert out["z_dot"] == pytest.approx(z_dot)
    assert out["u"] == pytest.approx((r1 + 0.52 * 9.81) / (math.cos(0.05) * math.cos(-0.04)))
    assert out["tau_psi"] == pytest.approx(-4.0 * psi_dot - 4.0 * 0.19)  # (26)


def test_manual_axes_take_the_manual_value_section_4_1():
    ctl = _controller(modes={"throttle": "auto", "yaw": "manual", "pitch": "auto",
                             "roll": "manual"},
                      manual=C.ManualInputs(yaw=0.05, roll=-0.1))
    ctl.setup(0.0)
    out = _sample(ctl, (0.1, 0.2, 0.3, 0.4, 0.0, 0.0))
    assert out["tau_psi"] == 0.05 and out["tau_phi"] == -0.1
    assert out["tau_theta"] != 0.0  # pitch still automatic
    ctl.set_mode("yaw", "auto")
    out = _sample(ctl, (0.1, 0.2, 0.3, 0.4, 0.0, 0.0))
    assert out["tau_psi"] == pytest.approx(-4.0 * 0.4)
    with pytest.raises(ValueError, match="mode of 'yaw' must be 'auto' or 'manual'"):
        ctl.set_mode("yaw", "sport")


def test_horizontal_errors_are_taken_in_the_yaw_frame():
    """At psi = pi/2 an error along +y is, for the law, an error along the body x axis:
    pitch reacts, roll does not."""
    ctl = _controller()
    ctl.setup(0.0)
    psi = math.pi / 2
    out = _sample(ctl, (0.0, 0.1, 0.3, psi, 0.0, 0.0), ref=(0.0, 0.0, 0.3, psi, 0, 0, 0))
    assert abs(out["tau_phi"]) < 1e-12
    assert out["tau_theta"] > 0  # +x error in the yaw frame: pitch up to fly back, (18)


def test_W_is_singular_at_roll_pi_2_not_at_pitch_pi_2():
    """The plant's Rz(psi) Rx(-phi) Ry(-theta): det W = -cos(phi) whatever theta (the
    text's Z-Y-X sequence would make it singular at |theta| = pi/2 instead); the
    controller's W and J are those of tests/helpers.py, built from the rotation."""
    from helpers import W_matrix

    rng = np.random.default_rng(13)
    inertia = (C.Model.Ixx, C.Model.Iyy, C.Model.Izz)
    for _ in range(20):
        psi, theta, phi = rng.uniform(-1.5, 1.5, 3)
        W = np.array(C.W_matrix(theta, phi))
        np.testing.assert_allclose(W, W_matrix([psi, theta, phi]), atol=1e-15)
        assert np.linalg.det(W) == pytest.approx(-math.cos(phi), abs=1e-12)
        np.testing.assert_allclose(np.array(C.J_matrix(theta, phi, C.Model())),
                                   J_matrix([psi, theta, phi], inertia), atol=1e-15)
    assert abs(np.linalg.det(np.array(C.W_matrix(math.pi / 2, 0.3)))) > 0.9
    assert abs(np.linalg.det(np.array(C.W_matrix(0.3, math.pi / 2)))) < 1e-15


def test_saturation_levels_are_numbered_as_the_Ms_1_to_4():
    """sigma_i is bounded by M_i for i = 1..4 (the text's "i = 0, 1, ..." is off by
    one): at rest and level, 0.5 g metres away, nu3 = 0.5 > M4 saturates level 4 alone
    (sigma4 = 0.1 then leaves every inner argument within its M)."""
    Ms = (2.0, 1.0, 0.2, 0.1)
    ctl = C.ControllerUnit(C.Gains(1.0, 1.0, 1.0, 1.0, Ms, Ms), C.Model(g=G), T=1 / 14)
    ctl.setup(0.0)
    ctl.inputs[:13] = [0.0, 0.5 * G, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    ctl.do_step(0, 0.0, 1 / 14)
    out = dict(zip(ctl.OUTPUTS, ctl.outputs, strict=True))
    assert [out[f"sat{i}_phi"] for i in range(1, 5)] == [0.0, 0.0, 0.0, 1.0]
    assert out["tau_phi"] == pytest.approx(-0.1)  # -sigma1(sigma2(sigma3(0.1)))


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_saturation_flags_on_both_sides_of_both_axes(side):
    """|s_i| > M_i flags level i whichever the sign: 0.5 g metres away along x (pitch,
    (66): nu3 = -x/g) and along y (roll, (61): nu3 = y/g), on either side, saturates
    level 4 alone, with tau~ = -/+ M4 as sigma4 gives it."""
    Ms = (2.0, 1.0, 0.2, 0.1)
    ctl = C.ControllerUnit(C.Gains(1.0, 1.0, 1.0, 1.0, Ms, Ms), C.Model(g=G), T=1 / 14)
    ctl.setup(0.0)
    d = side * 0.5 * G
    ctl.inputs[:13] = [d, d, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    ctl.do_step(0, 0.0, 1 / 14)
    out = dict(zip(ctl.OUTPUTS, ctl.outputs, strict=True))
    for axis in ("theta", "phi"):
        assert [out[f"sat{i}_{axis}"] for i in range(1, 5)] == [0.0, 0.0, 0.0, 1.0], axis
    assert out["nu3_phi"] == pytest.approx(side * 0.5)
    assert out["nu3_theta"] == pytest.approx(-side * 0.5)
    assert out["tau_phi"] == pytest.approx(-side * 0.1)
    assert out["tau_theta"] == pytest.approx(side * 0.1)
