"""The FMU takes any positive communication step.

Sub-steps break at the points of the solver grid t0 + n solver_step and at the
communication points (a shorter first sub-step back to the grid, whole solver steps, a
shorter last one). The reference in each test is the exact-multiple path: the same
communication points and inputs with a solver_step that divides every communication step,
so that only whole steps are taken. The two differ by the RK4 truncation error of two
slightly different step sequences, which is of the order of the default step's own
truncation error (a mistake in the off-grid sub-steps, such as a wrong length or a lost
sub-step, shows as an error of the size of the step's effect, far above it).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy import simulate_fmu

from quadcosim.fmu.plant import Plant
from quadcosim.fmu.variables import SUBSTEPS_PER_T

T = 1 / 14
HS = T / SUBSTEPS_PER_T  # the default solver_step
STATE = ["x", "y", "z", "vx", "vy", "vz", "psi", "theta", "phi", "p", "q", "r",
         "w1", "w2", "w3", "w4"]
#: Constant, unequal motor commands: the vehicle climbs, yaws, pitches, rolls and drifts
#: (as in tests/test_libcosim.py), far from the ground and the Euler singularity.
COMMANDS = [661.0, 659.0, 661.05, 659.03]
START = {"z0": 50.0, "w_init": 650.0}
#: Stated tolerances against the exact-multiple path (docs/model.md), absolute, SI units:
#: the pose and velocities (x .. phi) to 1e-7 (measured: at most 1e-8 over 10 s), every
#: state to 1e-4 (measured: at most 1.4e-5, in the motor speeds of about 650 rad/s during
#: their first transient). Both paths are RK4 with steps of at most solver_step; they
#: differ by truncation error, of the order of the default step's own: 2.7e-8 in the pose
#: and 1e-5 to 2e-5 in the motor speeds (against RK4 at 1e-5 s).
TOL_POSE, TOL = 1e-7, 1e-4
POSE = slice(0, 9)


def _check(got: np.ndarray, exact: np.ndarray, what: str) -> None:
    err = np.abs(got - exact)
    worst = err.max(axis=0)
    print(f"{what}: error against the exact-multiple path {worst[POSE].max():.2e} "
          f"(pose and velocities), {worst.max():.2e} (all, in {STATE[worst.argmax()]})")
    assert worst[POSE].max() <= TOL_POSE, dict(zip(STATE, worst, strict=True))
    assert worst.max() <= TOL, dict(zip(STATE, worst, strict=True))


def _points(dt: float, stop: float) -> list[float]:
    """Communication points as a master computes them: k dt from the integer k (fmpy's
    simulate_fmu and libcosim do so), up to the stop time."""
    return [k * dt for k in range(1, math.floor(stop / dt + 1e-9) + 1)]


def _substeps(dt: float) -> int:
    """Whole RK4 steps per communication step on the exact-multiple path: the fewest that
    are no longer than the default solver_step."""
    return math.ceil(dt / HS - 1e-9)


def _run(fmu, points, params) -> np.ndarray:
    """The state at each communication point, constant COMMANDS from START."""
    with Plant({**START, **params}, fmu=fmu) as plant:
        plant.set_inputs(COMMANDS)
        rows = []
        for t in points:
            plant.step_to(t)
            rows.append(plant.get(STATE))
        assert plant.time == points[-1]
    return np.array(rows)


def test_a_multiple_step_is_whole_solver_steps_bit_for_bit(fmu_path):
    """At the paper's 1/14 s with the default solver_step the step is SUBSTEPS_PER_T whole
    RK4 steps: it equals, bit for bit, as many communication steps of one solver_step each
    (a spurious short sub-step at a grid point, or sub-steps of h / n instead of
    solver_step, would change the last bits)."""
    n = SUBSTEPS_PER_T
    one = _run(fmu_path, [k * T for k in range(1, 29)], {})
    many = _run(fmu_path, [k * HS for k in range(1, 28 * n + 1)], {})[n - 1::n]
    assert np.array_equal(one, many)


@pytest.mark.parametrize("dt", [0.001, 0.0123, 71_428_571e-9, 0.3 * HS, 2.5 * HS])
def test_any_step_agrees_with_the_exact_multiple_path(fmu_path, dt):
    """Steps that are no multiple of the default solver_step end where the exact-multiple
    path (solver_step = dt / ceil(dt / default)) ends, within the stated tolerances."""
    points = _points(dt, 10.0 if dt > HS else 0.5)
    _check(_run(fmu_path, points, {}), _run(fmu_path, points, {"solver_step": dt / _substeps(dt)}),
           f"dt = {dt:.9g} s, {len(points)} steps")


def test_a_short_step_and_back_onto_the_grid(fmu_path):
    """A step of 0.3 solver_step leaves the FMU between two grid points; the next step,
    ending on the grid, brings it back: afterwards the state is that of one whole step
    within 1e-8 in the pose and 1e-5 in the motor speeds (the split RK4 step differs from
    the whole one only by truncation: measured 4e-10 and 5e-7; a lost or mis-sized
    sub-step of 1 ms moves the motor speeds by about 0.5 rad/s)."""
    split = _run(fmu_path, [0.3 * HS, T, 2 * T], {})
    whole = _run(fmu_path, [T, 2 * T], {})
    err = np.abs(split[1:] - whole).max(axis=0)
    print(f"split step: {err[POSE].max():.1e} (pose), {err.max():.1e} (all)")
    assert err[POSE].max() < 1e-8 and err.max() < 1e-5, dict(zip(STATE, err, strict=True))


@pytest.mark.parametrize("interval", [0.001, 0.0123, 0.1])
def test_fmpy_simulate_fmu_at_any_output_interval(fmu_path, interval):
    """fmpy's simulate_fmu with the default parameters runs 10 s at each output interval
    (0.0123 s: the last step is cut at the stop time) and agrees with the exact-multiple
    path."""
    start = {**START, **{f"w{i + 1}_cmd": w for i, w in enumerate(COMMANDS)}}
    res = simulate_fmu(str(fmu_path), fmi_type="CoSimulation", start_values=start,
                       output=STATE, stop_time=10.0, output_interval=interval)
    assert res["time"][-1] == pytest.approx(10.0, abs=1e-12)
    points = [float(t) for t in res["time"][1:]]
    n = _substeps(interval)
    # every step but a cut last one divides by the exact-multiple solver step
    steps = np.diff([0.0, *points])
    whole = np.isclose(steps, interval, rtol=0, atol=1e-12)
    if not whole[-1]:
        points = points[:-1]
    exact = _run(fmu_path, points, {"solver_step": interval / n})
    got = np.array([[res[name][i + 1] for name in STATE] for i in range(len(points))])
    _check(got, exact, f"output interval {interval} s")
