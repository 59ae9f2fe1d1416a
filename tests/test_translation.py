"""Translation (13) and the motor model (5), (7) against the paper's formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadcosim.fmu.plant import Plant

from conftest import DEFAULTS, hover_speed
from helpers import motor_moments, rotation

OUT = ["ax", "ay", "az", "u", "tau_psi", "tau_theta", "tau_phi", "M_x", "M_y", "M_z"]


def _accelerations(fmu_path, psi, theta, phi, w, **extra):
    params = {"z0": 100.0, "psi0": psi, "theta0": theta, "phi0": phi, "tau_motor": 0.0,
              "w1_cmd": w[0], "w2_cmd": w[1], "w3_cmd": w[2], "w4_cmd": w[3], **extra}
    with Plant(params, fmu=fmu_path) as plant:
        return dict(zip(OUT, plant.get(OUT), strict=True))


def test_accelerations_at_zero_yaw_are_18_to_20(fmu_path):
    rng = np.random.default_rng(18)
    m, g, k = DEFAULTS["m"], DEFAULTS["g"], DEFAULTS["k"]
    for _ in range(40):
        theta, phi = rng.uniform(-1.2, 1.2, size=2)
        w = rng.uniform(0.0, 1000.0, size=4)
        a = _accelerations(fmu_path, 0.0, theta, phi, w)
        u = k * np.sum(w**2)  # (5)
        assert a["u"] == pytest.approx(u, rel=1e-14)
        assert a["ax"] == pytest.approx(-u * math.sin(theta) / m, abs=1e-12)  # (18)
        assert a["ay"] == pytest.approx(u * math.cos(theta) * math.sin(phi) / m, abs=1e-12)  # (19)
        assert a["az"] == pytest.approx(u * math.cos(theta) * math.cos(phi) / m - g,
                                        abs=1e-12)  # (20)


def test_horizontal_thrust_rotates_with_yaw(fmu_path):
    rng = np.random.default_rng(13)
    for _ in range(20):
        psi = rng.uniform(-math.pi, math.pi)
        theta, phi = rng.uniform(-0.8, 0.8, size=2)
        w = rng.uniform(300.0, 900.0, size=4)
        a0 = _accelerations(fmu_path, 0.0, theta, phi, w)
        a = _accelerations(fmu_path, psi, theta, phi, w)
        c, s = math.cos(psi), math.sin(psi)
        assert a["ax"] == pytest.approx(c * a0["ax"] - s * a0["ay"], abs=1e-12)
        assert a["ay"] == pytest.approx(s * a0["ax"] + c * a0["ay"], abs=1e-12)
        assert a["az"] == pytest.approx(a0["az"], abs=1e-12)
        # and it is R e3 u / m - g e3, with R of the documented convention
        expected = rotation(psi, theta, phi) @ [0, 0, a["u"]] / DEFAULTS["m"]
        expected[2] -= DEFAULTS["g"]
        assert [a["ax"], a["ay"], a["az"]] == pytest.approx(expected, abs=1e-12)


def test_external_force_adds_to_thrust(fmu_path):
    a0 = _accelerations(fmu_path, 0.3, 0.1, -0.2, [600.0] * 4)
    a = _accelerations(fmu_path, 0.3, 0.1, -0.2, [600.0] * 4,
                       F_ext_x=0.5, F_ext_y=-0.25, F_ext_z=1.0)
    m = DEFAULTS["m"]
    assert a["ax"] - a0["ax"] == pytest.approx(0.5 / m, abs=1e-12)
    assert a["ay"] - a0["ay"] == pytest.approx(-0.25 / m, abs=1e-12)
    assert a["az"] - a0["az"] == pytest.approx(1.0 / m, abs=1e-12)


def test_moments_are_the_corrected_7(fmu_path):
    """At level attitude the generalized moments are (7) with the erratum fixed:
    yaw = sum of motor couples, pitch = (f2 - f4) l, roll = (f3 - f1) l."""
    rng = np.random.default_rng(7)
    l, k, b = DEFAULTS["l"], DEFAULTS["k"], DEFAULTS["b"]
    for _ in range(20):
        w = rng.uniform(0.0, 1000.0, size=4)
        a = _accelerations(fmu_path, rng.uniform(-3, 3), 0.0, 0.0, w)
        f = k * w**2
        assert a["tau_theta"] == pytest.approx((f[1] - f[3]) * l, rel=1e-12, abs=1e-15)
        assert a["tau_phi"] == pytest.approx((f[2] - f[0]) * l, rel=1e-12, abs=1e-15)
        couples = b * (w[0] ** 2 - w[1] ** 2 + w[2] ** 2 - w[3] ** 2)
        assert a["tau_psi"] == pytest.approx(couples, rel=1e-12, abs=1e-15)
        # about the body axes, from the motors' geometry
        assert [a["M_x"], a["M_y"], a["M_z"]] == pytest.approx(
            motor_moments(w, l, k, b), rel=1e-12, abs=1e-15)


def test_moment_signs_move_the_vehicle_as_18_19_say(fmu_path):
    """Front faster than rear: theta grows (22), then x accelerates backwards (18).
    Motor 3 faster than motor 1: phi grows (23), then y accelerates to +y (19)."""
    wh = hover_speed()
    for cmd, angle, axis, sign in (([wh, wh + 20, wh, wh - 20], "theta", "x", -1.0),
                                   ([wh - 20, wh, wh + 20, wh], "phi", "y", 1.0)):
        with Plant({"z0": 50.0, "tau_motor": 0.0, "w_init": wh}, fmu=fmu_path) as plant:
            plant.set_inputs(cmd)
            plant.step_to(2 / 14)
            plant.set_inputs([wh] * 4)
            for n in range(3, 15):
                plant.step_to(n / 14)
            ang, pos = plant.get([angle, axis])
            assert ang > 0.01
            assert sign * pos > 0.001


def test_motor_lag_and_limits(fmu_path):
    """First-order lag w_dot = (clip(w_cmd) - w) / tau_motor, and thrust never negative.
    (Against the exact exponential to 1e-8, so with 100 RK4 steps per 1/14 s: their
    truncation error on this lag is 5e-10; the default step's accuracy is the subject of
    bench/bench_fmu_substeps.py.)"""
    tau = 0.05
    with Plant({"z0": 100.0, "tau_motor": tau, "w_init": 0.0, "w_max": 800.0,
                "solver_step": (1 / 14) / 100}, fmu=fmu_path) as plant:
        plant.set_inputs([500.0, 2000.0, -300.0, 800.0])
        plant.step_to(1 / 14)
        w = plant.get(["w1", "w2", "w3", "w4"])
        decay = 1.0 - math.exp(-(1 / 14) / tau)
        assert w[0] == pytest.approx(500.0 * decay, rel=1e-8)
        assert w[1] == pytest.approx(800.0 * decay, rel=1e-8)  # command clipped to w_max
        assert w[2] == 0.0  # clipped to w_min = 0: no negative speed, no negative thrust
        assert w[3] == pytest.approx(800.0 * decay, rel=1e-8)
        (u,) = plant.get(["u"])
        assert u == pytest.approx(DEFAULTS["k"] * sum(x * x for x in w), rel=1e-12)
