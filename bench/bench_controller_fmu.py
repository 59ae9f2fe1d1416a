#!/usr/bin/env python
"""Cost of the controller as an FMU (pythonfmu, stepped through fmpy by the generic FMU
unit) against the built-in controller unit (plain Python on the master's hot path), in one
process, per communication step of scenarios/hover.toml.

Both loops are the same system: the plant FMU and the controller (with the reference and
the sensor), run by a :class:`Master` without observers. The built-in loop is the
scenario's own build (plant, sensor, reference, disturbance, controller); the FMU loop is
what ``quadcosim ssp export`` writes (plant + Controller.fmu, the pose one way, the motor
commands the other). Per step is the marginal cost: (wall time of a 2N-step run - wall time
of an N-step run) / N, so that the set-up does not count; runs are interleaved, best and
median over the repeats; garbage collection off during the runs. The two loops' final
states are printed: they agree to the last bit (the same law). pythonfmu 0.7's runtime
corrupts its host after some ten instantiations in one process, so each run of the FMU loop
(and the FMU controller's step alone) is a child process of this command, on the same
Controller.fmu, timed inside the child; the built-in loop runs here.

Also: the controller's own step alone (``ControllerUnit.do_step`` against
``FmuUnit.do_step`` of Controller.fmu, which sets 6 inputs, steps, gets 36 outputs).

    python bench/bench_controller_fmu.py [--steps 700] [--repeat 5]
"""

from __future__ import annotations

import argparse
import gc
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from quadcosim.cosim.controller_fmu import build_controller_fmu, scenario_parameters
from quadcosim.cosim.fmu_unit import FmuUnit
from quadcosim.cosim.master import Master
from quadcosim.cosim.scenario import load
from quadcosim.cosim.units import POSE, PlantUnit

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "hover.toml"


def builtin_system(scenario):
    return scenario.build()


def fmu_system(scenario, controller_fmu):
    units = [PlantUnit(scenario.fmu_params()),
             FmuUnit("controller", controller_fmu, scenario_parameters(scenario))]
    conns = [(f"plant.{v}", f"controller.{v}") for v in POSE]
    conns += [(f"controller.w{i}_cmd", f"plant.w{i}_cmd") for i in range(1, 5)]
    return units, conns


def timed_run(make, n):
    units, conns = make()
    master = Master(units, conns, step=load(SCENARIO).simulation.T)
    gc.disable()
    try:
        t0 = time.perf_counter()
        result = master.run(n)
        wall = time.perf_counter() - t0
    finally:
        gc.enable()
    assert result.status == "completed", result.reason
    plant = master.by_name["plant"]
    return wall, [plant.outputs[plant.OUTPUTS.index(v)] for v in POSE]


def controller_step_us(unit, n):
    unit.setup(0.0)
    unit.inputs[:6] = [0.01, -0.02, 0.25, 0.01, 0.002, -0.001]
    for _ in range(50):  # warm-up
        unit.do_step(0, 0.0, 1 / 14)
    t0 = time.perf_counter_ns()
    for k in range(n):
        unit.do_step(k, k / 14, 1 / 14)
    us = (time.perf_counter_ns() - t0) / n / 1e3
    unit.terminate()
    return us


def child(controller_fmu: str, steps: int) -> None:
    """In a child process, one instantiation of the controller FMU: a run of the FMU loop
    for ``steps`` steps (steps > 0) or the controller's step alone (steps < 0); JSON."""
    import json

    scenario = load(SCENARIO)
    if steps > 0:
        wall, pose = timed_run(lambda: fmu_system(scenario, controller_fmu), steps)
        print(json.dumps({"wall": wall, "pose": pose}))
    else:
        unit = FmuUnit("controller", controller_fmu, scenario_parameters(scenario))
        print(json.dumps({"step_us": controller_step_us(unit, -steps)}))


def main(argv=None) -> int:
    import json
    import subprocess

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=700, help="N (the long runs are 2N)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--child", metavar="FMU", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    n = args.steps
    if args.child:
        child(args.child, args.steps)
        return 0
    scenario = load(SCENARIO)
    print(f"python {sys.version.split()[0]} on {platform.machine()}, {n} and {2 * n} steps, "
          f"{args.repeat} repeats, scenario {SCENARIO.name}")
    with tempfile.TemporaryDirectory() as tmp:
        ctl = build_controller_fmu(Path(tmp) / "Controller.fmu")
        names = ("built-in controller", "controller FMU")
        walls = {name: {n: [], 2 * n: []} for name in names}
        final, fmu_step = {}, []
        for _ in range(args.repeat):
            for steps in (n, 2 * n):
                wall, final[names[0]] = timed_run(lambda: builtin_system(scenario), steps)
                walls[names[0]][steps].append(wall)
            for steps in (n, 2 * n, -5 * n):
                proc = subprocess.run([sys.executable, __file__, "--child", str(ctl),
                                       "--steps", str(steps)], capture_output=True,
                                      text=True, check=True)
                out = json.loads(proc.stdout)
                if steps > 0:
                    walls[names[1]][steps].append(out["wall"])
                    final[names[1]] = out["pose"]
                else:
                    fmu_step.append(out["step_us"])
        per_step = {}
        for name in names:
            w = walls[name]
            best = (min(w[2 * n]) - min(w[n])) / n * 1e6
            med = (statistics.median(w[2 * n]) - statistics.median(w[n])) / n * 1e6
            per_step[name] = (best, med)
            print(f"  {name:20s} {best:8.1f} us/step best, {med:8.1f} median")
        b, f = per_step[names[0]], per_step[names[1]]
        print(f"  ratio FMU / built-in: {f[0] / b[0]:.2f} (best), {f[1] / b[1]:.2f} (median)")
        same = final[names[0]] == final[names[1]]
        print(f"  final pose after {2 * n} steps equal in both loops: {same}")
        a = controller_step_us(scenario.build()[0][-1], 5 * n)
        c = min(fmu_step)
        print(f"  controller step alone: built-in {a:.1f} us, FMU {c:.1f} us (best of "
              f"{len(fmu_step)}; ratio {c / a:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
