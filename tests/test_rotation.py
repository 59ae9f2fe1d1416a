"""Rotation: the FMU's Newton-Euler rigid body against an integration of (14) itself,
J(eta) eta_ddot + C(eta, eta_dot) eta_dot = tau, and conservation laws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from quadcosim.fmu.plant import Plant

from conftest import DEFAULTS
from helpers import J_matrix, W_matrix, coriolis_times_rate, motor_moments, rotation

T = 1 / 14
INERTIA = (0.006, 0.009, 0.013)  # unequal, so that the coupling terms matter
ANGLES = ["psi", "theta", "phi"]
RATES = ["psi_dot", "theta_dot", "phi_dot"]
#: The comparison with (14) checks the equations, so the FMU integrates with 100 RK4 steps
#: per 1/14 s, whose truncation error (below 1e-8 here) is far inside the tolerances; the
#: accuracy of the default step is the subject of bench/bench_fmu_substeps.py.
FINE_STEP = T / 100


def lagrangian_rhs(moment_body, inertia):
    """(14) solved for eta_ddot; the generalized force is tau = W(eta)^T M_body."""

    def rhs(_t, s):
        eta, eta_dot = s[:3], s[3:]
        tau = W_matrix(eta).T @ moment_body
        eta_ddot = np.linalg.solve(J_matrix(eta, inertia),
                                   tau - coriolis_times_rate(eta, eta_dot, inertia))
        return np.concatenate([eta_dot, eta_ddot])

    return rhs


def test_tumbling_matches_lagrangian_14(fmu_path):
    rng = np.random.default_rng(14)
    eta0 = np.array([0.3, -0.2, 0.25])
    eta_dot0 = np.array([1.5, -1.0, 0.8])
    params = {"z0": 1e4, "g": 0.0, "tau_motor": 0.0, "Ixx": INERTIA[0], "Iyy": INERTIA[1],
              "Izz": INERTIA[2], "psi0": eta0[0], "theta0": eta0[1], "phi0": eta0[2],
              "psi_dot0": eta_dot0[0], "theta_dot0": eta_dot0[1], "phi_dot0": eta_dot0[2],
              "solver_step": FINE_STEP}
    n_steps = 42  # 3 s
    commands = rng.uniform(300.0, 800.0, size=(n_steps, 4))
    state = np.concatenate([eta0, eta_dot0])
    max_err = 0.0
    with Plant(params, fmu=fmu_path) as plant:
        for n in range(n_steps):
            plant.set_inputs(commands[n])
            plant.step_to((n + 1) * T)
            M = motor_moments(commands[n], DEFAULTS["l"], DEFAULTS["k"], DEFAULTS["b"])
            sol = solve_ivp(lagrangian_rhs(M, INERTIA), (n * T, (n + 1) * T), state,
                            method="DOP853", rtol=1e-11, atol=1e-12)
            state = sol.y[:, -1]
            got = np.array(plant.get(ANGLES + RATES))
            max_err = max(max_err, float(np.max(np.abs(got - state))))
            assert got[:3] == pytest.approx(state[:3], abs=1e-6), f"angles at step {n + 1}"
            assert got[3:] == pytest.approx(state[3:], abs=1e-5), f"rates at step {n + 1}"
        eta_final = np.array(plant.get(ANGLES))
    # the trajectory really tumbled
    assert np.max(np.abs(eta_final - eta0)) > 1.0
    assert max_err < 1e-6


def test_torque_free_motion_conserves_energy_and_momentum(fmu_path):
    params = {"z0": 1e4, "g": 0.0, "tau_motor": 0.0, "Ixx": INERTIA[0], "Iyy": INERTIA[1],
              "Izz": INERTIA[2], "theta0": 0.4, "phi0": -0.3, "psi_dot0": 0.5,
              "theta_dot0": 2.0, "phi_dot0": -1.0}
    inertia = np.array(INERTIA)
    with Plant(params, fmu=fmu_path) as plant:
        plant.set_inputs([0.0] * 4)

        def invariants():
            eta = plant.get(ANGLES)
            w = np.array(plant.get(["p", "q", "r"]))
            return 0.5 * w @ (inertia * w), rotation(*eta) @ (inertia * w)

        e0, L0 = invariants()
        for n in range(1, 71):  # 5 s
            plant.step_to(n * T)
            e, L = invariants()
            assert e == pytest.approx(e0, rel=1e-10)
            assert L == pytest.approx(L0, rel=1e-9, abs=1e-12)
        # body rates changed (intermediate-axis tumbling), so the check is not trivial
        assert not np.allclose(plant.get(["p", "q", "r"]), [0.0, 0.0, 0.0])


def test_euler_rates_agree_with_body_rates(fmu_path):
    """The outputs psi_dot, theta_dot, phi_dot and p, q, r satisfy w = W(eta) eta_dot."""
    params = {"z0": 1e4, "g": 0.0, "theta0": 0.5, "phi0": 0.7, "psi0": -1.0,
              "psi_dot0": 0.3, "theta_dot0": -0.4, "phi_dot0": 0.9}
    with Plant(params, fmu=fmu_path) as plant:
        plant.set_inputs([500.0, 650.0, 700.0, 400.0])
        for n in range(1, 8):
            plant.step_to(n * T)
            eta = plant.get(ANGLES)
            eta_dot = np.array(plant.get(RATES))
            w = np.array(plant.get(["p", "q", "r"]))
            assert W_matrix(eta) @ eta_dot == pytest.approx(w, abs=1e-8)


def test_W_is_the_derivative_of_the_rotation():
    """The helper's W(eta) against vee(R^T dR/deta_k) by central differences."""
    rng = np.random.default_rng(3)

    def vee(S):
        return np.array([S[2, 1], S[0, 2], S[1, 0]])

    for _ in range(10):
        eta, d = rng.uniform(-1.4, 1.4, 3), 1e-6
        R = rotation(*eta)
        cols = [vee(R.T @ (rotation(*(eta + e)) - rotation(*(eta - e))) / (2 * d))
                for e in np.eye(3) * d]
        assert np.array(cols).T == pytest.approx(W_matrix(eta), abs=1e-9)
