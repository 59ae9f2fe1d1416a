"""Bounded work in the FMU: a corrupt saved state and a huge communication step are
errors within a second, not a hang.

Each case runs in a child process with a timeout, because a call into the FMU's binary
cannot be interrupted: a regression shows as a failed test, not a stuck test run. The
child measures the time of the calls themselves (import and instantiation excluded).

The saved-state fields are found in the serialized bytes by value (a distinctive start
time, the step count, the time), each asserted to occur exactly once, so the tests do
not depend on the layout of the state.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from quadcosim.fmu.variables import SUBSTEPS_PER_T

T = 1 / 14
T0 = 0.123456789  # a start time whose bytes occur nowhere else in a state
STEPS = 3  # communication steps before the state is taken
SUBSTEPS = SUBSTEPS_PER_T  # RK4 steps per T with the default solver_step
MAX_SUBSTEPS = 1_000_000  # the largest number of RK4 steps one fmi2DoStep takes
BOUND_S = 1.0  # the acceptance bound on the time until the error

_CHILD = textwrap.dedent("""
    import ctypes, json, struct, sys, time
    from quadcosim.fmu.plant import Plant, PlantError

    fmu, case, T0, steps, substeps = sys.argv[1], sys.argv[2], *map(float, sys.argv[3:6])
    T = 1 / 14
    hs = T / substeps  # the default solver_step, as the FMU computes it
    nsteps = int(steps * substeps)

    def d(x):
        return struct.pack("<d", x)

    def patch(data, old, new):
        assert data.count(old) == 1, f"{case}: {data.count(old)} matches in the state"
        return data.replace(old, new)

    result = {"case": case}
    with Plant({"z0": 1.0}, fmu=fmu, start_time=T0) as plant:
        for n in range(1, int(steps) + 1):
            plant.step_to(T0 + n * T)
        t_end = plant.time
        state = plant.get_state()
        data = plant.serialize(state)
        if case in ("t0", "memory"):  # the start time 1.8e8 solver steps back, on its grid
            bad = patch(data, d(T0), d(T0 - 1.8e8 * hs))
        elif case == "nsteps":
            bad = patch(data, struct.pack("<q", nsteps), struct.pack("<q", 10**12))
        elif case == "time":
            bad = patch(data, d(T0 + nsteps * hs), d(T0 + nsteps * hs + 5.0))
        start = time.monotonic()
        try:
            if case == "memory":  # fmi2SetFMUstate on a state whose memory was changed
                ctypes.memmove(state, bad, len(bad))  # the state is a flat copy
                plant.set_state(state, t_end)
                plant.step(T)
            elif case in ("t0", "nsteps", "time"):
                plant.set_state(plant.deserialize(bad), t_end)
                plant.step(T)
            else:
                plant.step(float(case))
            result["error"] = None
        except PlantError as e:
            result["error"] = str(e)
        result["elapsed"] = time.monotonic() - start
    print("RESULT " + json.dumps(result), flush=True)
""")


def _run_child(fmu_path, case: str) -> dict:
    try:
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(fmu_path), case, repr(T0),
                               str(STEPS), str(SUBSTEPS)],
                              capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"case {case}: the FMU was still busy after 30 s (a hang)")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout + proc.stderr
    return json.loads(lines[-1].removeprefix("RESULT "))


@pytest.mark.parametrize("field", ["t0", "nsteps", "time"])
def test_deserialized_state_whose_times_disagree_is_refused(fmu_path, field):
    """A serialized state with its start time, step count or time changed is refused by
    fmi2DeSerializeFMUstate (the three must satisfy time = t0 + nsteps solver_step),
    within a second; before, a changed t0 was accepted and the next step ran 1.8e8 RK4
    steps."""
    r = _run_child(fmu_path, field)
    assert r["error"] is not None, r
    assert "fmi2DeSerializeFMUstate" in r["error"] and "times disagree" in r["error"], r
    assert r["elapsed"] < BOUND_S, r


def test_set_fmu_state_checks_the_times_too(fmu_path):
    """fmi2SetFMUstate checks a state in memory as fmi2DeSerializeFMUstate checks bytes."""
    r = _run_child(fmu_path, "memory")
    assert r["error"] is not None, r
    assert "fmi2SetFMUstate" in r["error"] and "times disagree" in r["error"], r
    assert r["elapsed"] < BOUND_S, r


@pytest.mark.parametrize("h", ["1e4", "1e20", "1e308"])
def test_huge_step_is_refused_at_once_naming_the_largest_step(fmu_path, h):
    """One fmi2DoStep takes at most MAX_SUBSTEPS RK4 steps; a longer step is refused at
    once, and the message gives the largest step (before: doStep(1e4) ran 4.6 s, and
    h = 1e20 was called "not a multiple")."""
    r = _run_child(fmu_path, h)
    assert r["error"] is not None, r
    err = r["error"]
    largest = MAX_SUBSTEPS * T / SUBSTEPS
    assert f"at most {MAX_SUBSTEPS} RK4 steps" in err, err
    assert f"{largest:.6g} s" in err, err
    assert "not a multiple" not in err, err
    assert r["elapsed"] < BOUND_S, r


def test_the_largest_step_is_taken_and_one_solver_step_more_is_not(fmu_path):
    """The limit is where it is stated: MAX_SUBSTEPS solver steps in one call are taken
    (the vehicle falls and rests on the ground), one more is refused."""
    from quadcosim.fmu.plant import Plant, PlantError

    hs = T / SUBSTEPS
    with Plant({"z0": 1.0}, fmu=fmu_path) as plant:
        plant.step(MAX_SUBSTEPS * hs)
        assert plant.in_contact() and plant.get(["z"]) == [0.0]
        with pytest.raises(PlantError, match="longer than the largest step"):
            plant.step((MAX_SUBSTEPS + 1) * hs)


def test_the_model_description_states_the_largest_step(fmu_path):
    """Other tools' users read the limit in modelDescription.xml (solver_step's
    description), in the numbers that the test above finds in the binary."""
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    (solver_step,) = [v for v in md.modelVariables if v.name == "solver_step"]
    assert f"at most {MAX_SUBSTEPS} RK4 steps" in solver_step.description
    assert f"({MAX_SUBSTEPS * T / SUBSTEPS:.0f} s at the default)" in solver_step.description
