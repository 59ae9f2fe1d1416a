#!/usr/bin/env python
"""Cost of one communication step of the bare Quadrotor FMU loop: fmpy against libcosim.

A communication step is h = 1/14 s (the paper's sampling period) with the default
SUBSTEPS_PER_T internal RK4 sub-steps. Each loop, per step, sets the 4 motor commands,
advances the FMU and reads 12 outputs (position, velocity, Euler angles, body rates):

* fmpy: through :class:`quadcosim.fmu.plant.Plant` (``set_inputs``, ``step_to``,
  ``get_vr`` with value references resolved once); h = 1/14 s, default solver_step.
* libcosim (libcosimpy): an override manipulator sets the commands, ``step()`` advances,
  a last-value observer reads the outputs. libcosim's time is integer nanoseconds, so its
  step is 71 428 571 ns and solver_step is set to 71428571e-9 s / SUBSTEPS_PER_T, the
  same number of RK4 sub-steps.

Also timed: the step alone (fmpy ``step_to``, libcosim ``step()`` with no manipulator or
observer). Both masters run in this process, interleaved, each repeat on a fresh
instance; the table gives the best and the median of the repeats.

    python bench/bench_fmu_step.py [--steps N] [--repeat R] [--fmu PATH]
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import statistics
import sys
import time
from importlib import metadata

from quadcosim.fmu import REALS, build_fmu
from quadcosim.fmu.plant import MOTOR_INPUTS, Plant, resolve
from quadcosim.fmu.variables import SUBSTEPS_PER_T, T_PAPER

OUTPUTS = ("x", "y", "z", "vx", "vy", "vz", "psi", "theta", "phi", "p", "q", "r")
STEP_NS = 71_428_571  # libcosim's 1/14 s
H_NS = STEP_NS * 1e-9
WARMUP = 50  # steps run before the clock starts

_DEFAULTS = {v.name: v.start for v in REALS if v.causality == "parameter"}
HOVER = math.sqrt(_DEFAULTS["m"] * _DEFAULTS["g"] / (4.0 * _DEFAULTS["k"]))
# High above the ground (no contact, which would shortcut the dynamics), at hover speed.
PARAMS = {"z0": 100.0, "w_init": HOVER}


def commands(n: int) -> list[list[float]]:
    """Motor commands that change every step (a small, zero-mean climb-and-sink)."""
    return [[HOVER + 0.5 * math.sin(0.05 * k)] * 4 for k in range(n)]


# ---- fmpy ----------------------------------------------------------------------------------

def fmpy_loop(fmu, cmds, *, io: bool) -> float:
    """Seconds per step of the fmpy loop (io=False: step_to alone)."""
    h = T_PAPER
    out_vrs = resolve(OUTPUTS)
    with Plant(params=PARAMS, fmu=fmu, instance_name="bench") as plant:
        plant.set_inputs(cmds[0])
        for k in range(1, WARMUP + 1):
            plant.step_to(k * h)
        n = len(cmds)
        set_inputs, step_to, get_vr = plant.set_inputs, plant.step_to, plant.get_vr
        gc.disable()
        try:
            if io:
                t0 = time.perf_counter()
                for k in range(n):
                    set_inputs(cmds[k])
                    step_to((WARMUP + 1 + k) * h)
                    get_vr(out_vrs)
                dt = time.perf_counter() - t0
            else:
                t0 = time.perf_counter()
                for k in range(n):
                    step_to((WARMUP + 1 + k) * h)
                dt = time.perf_counter() - t0
        finally:
            gc.enable()
        z = plant.get(["z"])[0]
    if not (math.isfinite(z) and z > 1.0):
        raise RuntimeError(f"fmpy run left the flight envelope: z = {z}")
    return dt / n


# ---- libcosim ------------------------------------------------------------------------------

def libcosim_available() -> str | None:
    """None if libcosimpy can be used here, else the reason why not."""
    try:
        from libcosimpy.CosimExecution import CosimExecution  # noqa: F401
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

        log_output_level(CosimLogLevel.WARNING)
    except Exception as e:  # not installed, or no binary for this platform
        return f"{type(e).__name__}: {e}"
    return None


def libcosim_loop(fmu, cmds, *, io: bool) -> float:
    """Seconds per step of the libcosim loop (io=False: step() alone)."""
    from libcosimpy._internal import get_last_error_message
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    execution = CosimExecution.from_step_size(STEP_NS)
    slave = CosimLocalSlave(fmu_path=str(fmu), instance_name="bench")
    if not slave.ptr():  # adding a NULL slave would crash the process
        raise RuntimeError(f"libcosim could not load {fmu}: {get_last_error_message()}")
    index = execution.add_local_slave(slave)
    if index < 0:
        raise RuntimeError(f"libcosim refused the slave: {get_last_error_message()}")
    observer = manipulator = None
    if io:
        observer = CosimObserver.create_last_value()
        manipulator = CosimManipulator.create_override()
        if not (execution.add_observer(observer) and execution.add_manipulator(manipulator)):
            raise RuntimeError(get_last_error_message())
    motor_vrs, out_vrs = resolve(MOTOR_INPUTS), resolve(OUTPUTS)
    initial = {**PARAMS, "solver_step": H_NS / SUBSTEPS_PER_T,
               **dict(zip(MOTOR_INPUTS, cmds[0], strict=True))}
    for name, value in initial.items():
        if not execution.real_initial_value(index, resolve([name])[0], float(value)):
            raise RuntimeError(f"libcosim could not set {name}: {get_last_error_message()}")
    if not execution.step(WARMUP):  # the first step also initializes the FMU
        raise RuntimeError(f"libcosim failed: {get_last_error_message()}")

    n = len(cmds)
    step = execution.step
    ok = True
    gc.disable()
    try:
        if io:
            set_real, last = manipulator.slave_real_values, observer.last_real_values
            t0 = time.perf_counter()
            for k in range(n):
                set_real(index, motor_vrs, cmds[k])
                ok = step() and ok
                last(index, out_vrs)
            dt = time.perf_counter() - t0
        else:
            t0 = time.perf_counter()
            for _ in range(n):
                ok = step() and ok
            dt = time.perf_counter() - t0
    finally:
        gc.enable()
    if not ok:
        raise RuntimeError(f"libcosim step failed: {get_last_error_message()}")
    end_ns = execution.status().current_time
    if end_ns != (WARMUP + n) * STEP_NS:
        raise RuntimeError(f"libcosim ended at {end_ns} ns, not {(WARMUP + n) * STEP_NS}")
    if io:
        z = observer.last_real_values(index, resolve(["z"]))[0]
        if not (math.isfinite(z) and z > 1.0):
            raise RuntimeError(f"libcosim run left the flight envelope: z = {z}")
    del execution, manipulator, observer, slave
    return dt / n


# ---- report --------------------------------------------------------------------------------

def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=10_000,
                    help="communication steps timed per run (default 10000)")
    ap.add_argument("--repeat", type=int, default=5, help="runs of each loop (default 5)")
    ap.add_argument("--fmu", help="a Quadrotor.fmu (default: the one build_fmu() returns)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeat < 1:
        ap.error("--steps and --repeat must be positive")

    fmu = args.fmu or str(build_fmu())
    cmds = commands(args.steps)
    why_not = libcosim_available()

    loops = [("fmpy", "set 4 inputs + doStep + get 12 outputs", fmpy_loop, True),
             ("fmpy", "doStep only (Plant.step_to)", fmpy_loop, False)]
    if why_not is None:
        loops += [("libcosim", "set 4 inputs + step + get 12 outputs", libcosim_loop, True),
                  ("libcosim", "step only (no manipulator, no observer)", libcosim_loop,
                   False)]
    times: dict[int, list[float]] = {i: [] for i in range(len(loops))}
    for _ in range(args.repeat):  # interleaved, so that drifts in clock speed are shared
        for i, (_master, _what, fn, io) in enumerate(loops):
            times[i].append(fn(fmu, cmds, io=io))

    print(f"Quadrotor FMU, one communication step = h of {SUBSTEPS_PER_T} RK4 sub-steps "
          f"(fmpy h = 1/14 s; libcosim h = {STEP_NS} ns)")
    print(f"{args.steps} steps per run, {args.repeat} runs per loop, after {WARMUP} warm-up "
          f"steps; FMU {fmu}")
    print(f"Python {platform.python_version()}, fmpy {_version('fmpy')}, libcosimpy "
          f"{_version('libcosimpy')}, {platform.machine()}, {os.cpu_count()} CPUs")
    print()
    head = f"{'master':<9} {'loop':<42} {'best us/step':>13} {'median us/step':>15}"
    print(head)
    print("-" * len(head))
    best = {}
    for i, (master, what, _fn, io) in enumerate(loops):
        b, m = min(times[i]) * 1e6, statistics.median(times[i]) * 1e6
        best[(master, io)] = b
        print(f"{master:<9} {what:<42} {b:>13.2f} {m:>15.2f}")
    print("-" * len(head))
    if why_not is None:
        print(f"{'ratio':<9} {'libcosim / fmpy, full loop (best)':<42} "
              f"{best[('libcosim', True)] / best[('fmpy', True)]:>13.2f}")
        print(f"{'ratio':<9} {'libcosim / fmpy, step only (best)':<42} "
              f"{best[('libcosim', False)] / best[('fmpy', False)]:>13.2f}")
    else:
        print(f"libcosim not measured: {why_not}")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
