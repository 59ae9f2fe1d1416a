"""Bad input gives fmi2Error with a message that names the variable, never a crash."""

from __future__ import annotations

import math
import re

import pytest

from quadcosim.fmu.plant import Plant, PlantError
from quadcosim.fmu.variables import SUBSTEPS_PER_T

from conftest import hover_speed

T = 1 / 14


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["w1_cmd", "w4_cmd", "F_ext_z"])
def test_non_finite_input(fmu_path, name, value):
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        with pytest.raises(PlantError, match=rf"{name} = .* not a finite number"):
            plant.set({name: value})


@pytest.mark.parametrize("name, value", [("m", -1.0), ("m", 0.0), ("Ixx", -1e-3),
                                         ("tau_motor", -0.1), ("z0", -0.5),
                                         ("phi0", 2.0), ("solver_step", 0.0),
                                         ("g", math.nan), ("k", math.inf)])
def test_parameter_outside_its_bounds(fmu_path, name, value):
    with pytest.raises(PlantError, match=rf"{name} = "):
        Plant({name: value}, fmu=fmu_path)


def test_inconsistent_motor_limits(fmu_path):
    with pytest.raises(PlantError, match="w_min = 900 rad/s is above w_max = 800"):
        Plant({"w_min": 900.0, "w_max": 800.0}, fmu=fmu_path)


def test_parameter_after_initialization_and_outputs(fmu_path):
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        with pytest.raises(PlantError, match="parameter m can only be set before"):
            plant.set({"m": 1.0})
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        with pytest.raises(PlantError, match="z is an output"):
            plant.set({"z": 1.0})


def test_unknown_name_lists_the_valid_ones(fmu_path):
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        with pytest.raises(KeyError, match="no Real variable 'altitude'.*valid names: .*w1_cmd"):
            plant.get(["altitude"])


@pytest.mark.parametrize("h, match", [(-T, "must be positive"), (0.0, "must be positive"),
                                      (-1e-300, "must be positive"),
                                      (math.nan, "must be finite"),
                                      (math.inf, "must be finite")])
def test_bad_communication_steps(fmu_path, h, match):
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        with pytest.raises(PlantError, match=match):
            plant.step(h)


def test_wrong_communication_point(fmu_path):
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        plant.time = 1.0  # the master's clock disagrees with the FMU's
        with pytest.raises(PlantError, match="currentCommunicationPoint = 1, expected 0"):
            plant.step(T)


def test_wrong_communication_point_between_grid_points(fmu_path):
    """After a step that ends between two points of the solver grid the FMU expects the
    next step where that one ended, not on the grid."""
    hs = T / SUBSTEPS_PER_T  # the default solver_step
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        plant.step(0.3 * hs)
        plant.time = 0.0
        expected = f"{0.3 * hs:.17g}"[:12]
        with pytest.raises(PlantError, match=r"currentCommunicationPoint = 0, expected "
                                             + re.escape(expected)):
            plant.step(T)


def test_near_multiples_are_taken_and_the_clock_does_not_drift(fmu_path):
    """Steps a hair off a multiple of solver_step (1/14 s truncated to nanoseconds, as
    libcosim steps) are taken for 100 s; at each call the FMU's time must match the
    master's k h within 1e-6 solver_step, so a clock kept on the solver grid (or one that
    drifted by the 4.3e-10 s by which each step misses the grid) would be refused."""
    h = 0.071428571
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        for n in range(1, 1401):
            plant.step_to(n * h)
        assert plant.time == 1400 * h


def test_diverged_state_is_an_error_naming_the_state(fmu_path):
    # a tiny inertia and full differential thrust spin the body past any sane rate
    params = {"z0": 100.0, "Ixx": 1e-9, "tau_motor": 0.0, "w_max": 1e5}
    with Plant(params, fmu=fmu_path) as plant:
        plant.set_inputs([1e5, 0.0, 0.0, 0.0])
        with pytest.raises(PlantError, match=r"state (p|psi|phi) (diverged|= .*singularity)"):
            for n in range(1, 50):
                plant.step_to(n * T)


def test_error_state_then_reset_by_a_new_instance_is_clean(fmu_path):
    """After an error the process and other instances are unharmed."""
    wh = hover_speed()
    with Plant({"z0": 1.0, "w_init": wh}, fmu=fmu_path) as good:
        good.set_inputs([wh] * 4)
        with Plant({"z0": 1.0}, fmu=fmu_path, instance_name="bad") as bad:
            with pytest.raises(PlantError, match="bad|w2_cmd"):
                bad.set({"w2_cmd": math.nan})
            with pytest.raises(PlantError, match="not allowed in state Error"):
                bad.step(T)
        good.step(T)
        assert good.get(["z"]) == pytest.approx([1.0], abs=1e-12)
