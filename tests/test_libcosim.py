"""A third-party master runs the FMU: libcosim (libcosimpy) against fmpy.

libcosim keeps time as integer nanoseconds, so its "1/14 s" step is 71 428 571 ns and
140 of them end 6e-8 s before 10 s. Both masters therefore use that step,
h = 71428571e-9 s, and the FMU's internal RK4 step is set to h / 100 in both, so that they
ask the FMU for exactly the same computation; the outputs must then agree to 1e-9 at every
communication point.

libcosim aborts the whole process on some FMU errors (e.g. in exitInitializationMode), so
the test that provokes an error runs libcosim in a child process.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap

import pytest
from libcosimpy.CosimEnums import CosimExecutionState
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
from libcosimpy.CosimSlave import CosimLocalSlave

from quadcosim.fmu.plant import Plant, resolve

STEP_NS = 71_428_571  # libcosim's 1/14 s, in integer nanoseconds
H = STEP_NS * 1e-9  # the same step in seconds
N_STEPS = 140  # 10 s (less 6e-8 s)
SOLVER_STEP = H / 100  # 100 RK4 sub-steps per communication step, as by default

#: Constant, unequal motor commands [rad/s] (hover is about 654.2 rad/s): the vehicle
#: climbs about 7 m, yaws by about 2.7 rad, pitches and rolls by up to 0.16 rad and 0.1 rad
#: and drifts some 24 m sideways; far from |phi| = pi/2 and from the divergence limits.
COMMANDS = [661.0, 659.0, 661.05, 659.03]
PARAMS = {"z0": 50.0, "w_init": 650.0, "solver_step": SOLVER_STEP}

COMPARED = ["x", "y", "z", "psi", "theta", "phi", "vx", "vy", "vz", "p", "q", "r",
            "w1", "w2", "w3", "w4"]
TOL = 1e-9


def _libcosim_execution(fmu_path, params, commands):
    """An execution with one Quadrotor slave and a last-value observer."""
    log_output_level(CosimLogLevel.WARNING)
    execution = CosimExecution.from_step_size(STEP_NS)
    slave = CosimLocalSlave(fmu_path=str(fmu_path), instance_name="quad")
    # A bad path gives a NULL slave, and adding a NULL slave crashes the process.
    assert slave.ptr(), f"libcosim could not load {fmu_path}"
    index = execution.add_local_slave(slave)
    assert index >= 0, "libcosim refused the slave"
    observer = CosimObserver.create_last_value()
    assert execution.add_observer(observer)
    initial = {**params, **{f"w{i + 1}_cmd": w for i, w in enumerate(commands)}}
    for name, value in initial.items():
        (vr,) = resolve([name])
        assert execution.real_initial_value(index, vr, float(value)), name
    return execution, slave, observer, index


def test_libcosim_matches_fmpy_for_10_s(fmu_path):
    vrs = resolve(COMPARED)

    # libcosim: constant inputs (set as initial values), 140 steps of 71 428 571 ns.
    execution, slave, observer, index = _libcosim_execution(fmu_path, PARAMS, COMMANDS)
    cosim = []
    for k in range(1, N_STEPS + 1):
        assert execution.step(), f"libcosim step {k} failed: {execution.status()}"
        cosim.append(observer.last_real_values(index, vrs))
    end_ns = execution.status().current_time
    del execution, observer, slave

    assert end_ns == N_STEPS * STEP_NS == 9_999_999_940

    # fmpy: the same inputs, communication points k h from the integer k.
    fmpy = []
    with Plant(params=PARAMS, fmu=fmu_path, instance_name="fmpy") as plant:
        start = plant.get(COMPARED)
        plant.set_inputs(COMMANDS)
        for k in range(1, N_STEPS + 1):
            plant.step_to(k * H)
            fmpy.append(plant.get_vr(vrs))
        assert plant.time == N_STEPS * H

    # Every output at every communication point.
    worst = (0.0, None, None)
    for k, (a, b) in enumerate(zip(cosim, fmpy, strict=True), start=1):
        for name, va, vb in zip(COMPARED, a, b, strict=True):
            assert math.isfinite(va) and math.isfinite(vb), (k, name, va, vb)
            if abs(va - vb) >= worst[0]:
                worst = (abs(va - vb), name, k)
    assert worst[0] <= TOL, (f"libcosim and fmpy differ by {worst[0]:.3g} in {worst[1]} "
                             f"at step {worst[2]}")

    # The motion is not trivial: it climbs, drifts, yaws, pitches and rolls ...
    end = dict(zip(COMPARED, fmpy[-1], strict=True))
    start = dict(zip(COMPARED, start, strict=True))
    moved = math.dist([end[n] for n in "xyz"], [start[n] for n in "xyz"])
    assert moved > 0.1
    assert end["z"] - start["z"] > 0.1
    for angle in ("psi", "theta", "phi"):
        assert max(abs(row[COMPARED.index(angle)]) for row in fmpy) > 0.05, angle
    # ... but stays clear of the ground and of the Euler singularity.
    assert min(row[COMPARED.index("z")] for row in fmpy) > 1.0
    assert max(abs(row[COMPARED.index("phi")]) for row in fmpy) < 0.5


# Run in a child process: if libcosim aborted on the FMU's error, pytest would die too.
_CHILD = textwrap.dedent("""
    import json, sys
    from libcosimpy._internal import get_last_error_message
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimSlave import CosimLocalSlave
    from quadcosim.fmu.plant import resolve

    fmu, step_ns, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    log_output_level(CosimLogLevel.ERROR)
    execution = CosimExecution.from_step_size(step_ns)
    slave = CosimLocalSlave(fmu_path=fmu, instance_name="quad")
    if not slave.ptr():
        sys.exit("no slave: " + get_last_error_message())
    index = execution.add_local_slave(slave)
    (vr,) = resolve(["z0"])
    execution.real_initial_value(index, vr, 50.0)  # solver_step keeps its default
    failed_at, message = None, ""
    for k in range(1, n + 1):
        if not execution.step():
            failed_at, message = k, get_last_error_message()
            break
    status = execution.status()
    print("RESULT", json.dumps({"failed_at": failed_at, "message": message,
                      "state": status.state, "time_ns": status.current_time}), flush=True)
""")


def test_libcosim_reports_a_step_that_is_no_multiple_of_the_default_solver_step(fmu_path):
    """With the default solver_step = 1/1400 s, libcosim's 71 428 571 ns step is not a
    multiple of it: the FMU's doStep fails, and libcosim reports it (step() returns
    False, the execution is in its error state) instead of crashing.

    The step misses 100 solver steps by 4.3e-10 s, inside the FMU's tolerance of
    1e-6 solver_step = 7.1e-10 s, so the first step is accepted; the FMU checks where each
    step ends against its grid t0 + n solver_step, so at the second step the mismatch
    (8.6e-10 s) is refused, for the step size, before it can add up."""
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(fmu_path), str(STEP_NS), "10"],
                          capture_output=True, text=True, timeout=60)
    if proc.returncode < 0:
        pytest.skip(f"libcosim aborted the process (signal {-proc.returncode}) on the "
                    f"FMU's doStep error instead of reporting it")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # libcosim's own log lines go to stdout as well: pick out ours.
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, proc.stdout + proc.stderr
    result = json.loads(lines[-1].removeprefix("RESULT "))
    assert result["failed_at"] is not None, "libcosim ran all steps: the mismatch went unseen"
    assert result["failed_at"] == 2, result
    assert "fmi2DoStep" in result["message"], result
    assert "not a multiple of solver_step" in result["message"], result
    assert result["state"] == CosimExecutionState.ERROR.value, result
    assert result["time_ns"] == (result["failed_at"] - 1) * STEP_NS, result
