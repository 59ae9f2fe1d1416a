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


#: the plant unit's ports, as the closed loop exchanges them
_IN = ("w1_cmd", "w2_cmd", "w3_cmd", "w4_cmd", "F_ext_x", "F_ext_y", "F_ext_z")
_OUT = ("x", "y", "z", "vx", "vy", "vz", "psi", "theta", "phi", "p", "q", "r", "w1", "u")


def _exchange_run(fmu_path, native: bool | None, steps: int = 120) -> list[list[float]]:
    """A flight from the ground (contact, lift-off, a gust) through Plant.exchanger."""
    from quadcosim.fmu.plant import resolve

    wh = hover_speed()
    out = []
    with Plant({"z0": 0.0}, fmu=fmu_path) as plant:
        exchange = plant.exchanger(resolve(_IN), resolve(_OUT), native=native)
        for k in range(steps):
            w = wh * (1.05 + 0.1 * math.sin(0.3 * k))
            gust = 0.4 if 40 <= k < 60 else 0.0
            out.append(exchange([w, w * 0.999, w, w * 1.001, gust, 0.0, 0.0], (k + 1) * T))
        out.append([plant.time])
    return out


def test_the_c_exchange_gives_the_python_calls_values_bit_for_bit(fmu_path):
    """fmu/c/exchange.c makes fmi2SetReal, fmi2DoStep and fmi2GetReal in one call: the
    same values as the three calls made from Python, on the ground, in lift-off and in a
    gust, and the plant's time kept alike."""
    from quadcosim.fmu.plant import native_exchange

    assert native_exchange()[0] is not None, native_exchange()[1]  # a C compiler is here
    native, python = _exchange_run(fmu_path, True), _exchange_run(fmu_path, False)
    assert native == python
    assert python[-1] == [120 * T] and max(row[2] for row in python[:-1]) > 0.05  # it flew


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("call", ["fmi2SetReal", "fmi2DoStep", "fmi2GetReal"])
def test_a_failing_call_of_the_exchange_names_the_call_and_the_fmus_message(
        fmu_path, native, call):
    """Each of the three calls failing (a NaN input; a step past the longest one; an
    unknown value reference) raises PlantError naming that call with the FMU's own
    message, by either path; the plant's time moves only when its step was made."""
    from quadcosim.fmu.plant import resolve

    wh = hover_speed()
    values = [wh] * 4 + [0.0] * 3
    get = resolve(_OUT)
    t_next, match = T, None
    if call == "fmi2SetReal":
        values[1], match = math.nan, "w2_cmd = nan"
    elif call == "fmi2DoStep":
        t_next, match = 1e6, "longer than the largest step"
    else:
        get, match = [*get[:3], 10**6], "unknown value reference 1000000"
    with Plant({"z0": 1.0, "w_init": wh}, fmu=fmu_path) as plant:
        exchange = plant.exchanger(resolve(_IN), get, native=native)
        with pytest.raises(PlantError, match=match) as err:
            exchange(values, t_next)
        assert err.value.function == call
        assert plant.time == (t_next if call == "fmi2GetReal" else 0.0)


def test_without_the_c_exchange_the_plant_makes_the_calls_itself(fmu_path, monkeypatch):
    """Where exchange.c cannot be built (no C compiler), a run still runs, by the three
    calls from Python; asking for the C exchange then says why it cannot be had."""
    import quadcosim.fmu.plant as plant_module
    from quadcosim.fmu.plant import resolve

    by_c = _exchange_run(fmu_path, True, steps=30)
    monkeypatch.setattr(plant_module, "_native", (None, "BuildError: no C compiler", None))
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        with pytest.raises(PlantError, match="the C exchange failed: BuildError: no C"):
            plant.exchanger(resolve(_IN), resolve(_OUT), native=True)
    assert _exchange_run(fmu_path, None, steps=30) == by_c  # the same values, from Python
