"""A third-party master runs the FMU: libcosim (libcosimpy) against fmpy.

libcosim keeps time as integer nanoseconds, so its "1/14 s" step is 71 428 571 ns and
140 of them end 6e-8 s before 10 s. The first test has both masters use that step,
h = 71428571e-9 s, with the FMU's internal RK4 step set to h / SUBSTEPS_PER_T in both, so
that they ask the FMU for exactly the same computation; the outputs must then agree to
1e-9 at every communication point. The second runs libcosim with the default parameters,
where h is no multiple of the solver step, against the exact-multiple path.

libcosim aborts the whole process on some FMU errors (e.g. in exitInitializationMode), so
the second test, which would see such an error if the FMU refused the step, runs libcosim
in a child process.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap

from libcosimpy.CosimEnums import CosimExecutionState
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
from libcosimpy.CosimSlave import CosimLocalSlave

from quadcosim.fmu.plant import Plant, resolve
from quadcosim.fmu.variables import SUBSTEPS_PER_T

STEP_NS = 71_428_571  # libcosim's 1/14 s, in integer nanoseconds
H = STEP_NS * 1e-9  # the same step in seconds
N_STEPS = 140  # 10 s (less 6e-8 s)
SOLVER_STEP = H / SUBSTEPS_PER_T  # RK4 sub-steps per communication step, as by default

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


# Run in a child process: if libcosim aborted on an FMU error, pytest would die too.
_CHILD = textwrap.dedent("""
    import json, sys
    from libcosimpy._internal import get_last_error_message
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave
    from quadcosim.fmu.plant import resolve

    fmu, step_ns, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    initial, names = json.loads(sys.argv[4]), json.loads(sys.argv[5])
    log_output_level(CosimLogLevel.ERROR)
    execution = CosimExecution.from_step_size(step_ns)
    slave = CosimLocalSlave(fmu_path=fmu, instance_name="quad")
    if not slave.ptr():
        sys.exit("no slave: " + get_last_error_message())
    index = execution.add_local_slave(slave)
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    for name, value in initial.items():  # solver_step keeps its default
        (vr,) = resolve([name])
        execution.real_initial_value(index, vr, float(value))
    failed_at, message, rows = None, "", []
    for k in range(1, n + 1):
        if not execution.step():
            failed_at, message = k, get_last_error_message()
            break
        rows.append(observer.last_real_values(index, resolve(names)))
    status = execution.status()
    print("RESULT", json.dumps({"failed_at": failed_at, "message": message, "rows": rows,
                      "state": status.state, "time_ns": status.current_time}), flush=True)
""")


def test_libcosim_steps_the_default_fmu_at_its_integer_nanosecond_step(fmu_path):
    """With the default parameters (solver_step = 1/14 s / SUBSTEPS_PER_T) libcosim's 1/14 s
    step of 71 428 571 ns is no multiple of the solver step: the FMU takes it anyway
    (sub-steps split at the solver grid and at the communication points), for all 140
    steps, and ends where the exact-multiple path (solver_step = 71 428 571 ns /
    SUBSTEPS_PER_T, driven by fmpy at the same communication points) ends: to 1e-7 in pose
    and velocities and 1e-4 in every state, the tolerances of docs/model.md (measured:
    6e-10 and 7e-9)."""
    initial = {"z0": 50.0, "w_init": 650.0,
               **{f"w{i + 1}_cmd": w for i, w in enumerate(COMMANDS)}}
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(fmu_path), str(STEP_NS),
                           str(N_STEPS), json.dumps(initial), json.dumps(COMPARED)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # libcosim's own log lines go to stdout as well: pick out ours.
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, proc.stdout + proc.stderr
    result = json.loads(lines[-1].removeprefix("RESULT "))
    assert result["failed_at"] is None, result["message"]
    assert result["state"] != CosimExecutionState.ERROR.value
    assert result["time_ns"] == N_STEPS * STEP_NS

    with Plant(params={"z0": 50.0, "w_init": 650.0, "solver_step": SOLVER_STEP},
               fmu=fmu_path) as plant:
        plant.set_inputs(COMMANDS)
        exact = []
        for k in range(1, N_STEPS + 1):
            plant.step_to(k * H)
            exact.append(plant.get(COMPARED))
    err = {name: max(abs(a[i] - b[i]) for a, b in zip(result["rows"], exact, strict=True))
           for i, name in enumerate(COMPARED)}
    print("libcosim at the default solver_step against the exact-multiple path:",
          {k: f"{v:.1e}" for k, v in err.items()})
    pose = ["x", "y", "z", "vx", "vy", "vz", "psi", "theta", "phi"]
    assert max(err[k] for k in pose) <= 1e-7, err
    assert max(err.values()) <= 1e-4, err
