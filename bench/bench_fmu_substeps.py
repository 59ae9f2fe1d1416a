#!/usr/bin/env python
"""Accuracy study of the plant FMU's internal step: RK4 sub-steps per 1/14 s.

For each scenario (hover and tracking, both starting on the ground, so that lift-off is
in every run; and hover started in the air, without ground contact, as a control) and
each count of RK4 sub-steps per communication step (``[plant] substeps``, i.e.
solver_step = T / substeps), the closed loop runs without figures and its trajectory is
compared, at every communication point, with that of 1000 sub-steps (the reference): the
largest position error |p - p_ref| [m] and attitude error (largest of the psi, theta, phi
differences) [rad] over the whole run, and the position error at the end.

Speed, in the same process: the whole closed-loop run, and the bare FMU loop alone (set
4 commands, one communication step of 1/14 s, read the pose: the plant's share of the
loop), each the best of --repeat runs interleaved over the counts, and each as a ratio to
100 sub-steps (--base).

    python bench/bench_fmu_substeps.py [--counts 1000,200,100,...] [--repeat R]

A run that fails (RK4 is unstable on the 20 ms motor lag at 1 sub-step) is reported as
such.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from quadcosim.cosim.run import run_scenario
from quadcosim.cosim.scenario import load
from quadcosim.fmu import build_fmu
from quadcosim.fmu.plant import Plant, PlantError, resolve
from quadcosim.fmu.variables import SUBSTEPS_PER_T, T_PAPER

ROOT = Path(__file__).resolve().parent.parent
#: (label, scenario file, overrides): hover and tracking as they are (on the ground at the
#: start), and hover started in the air at its set point, with no ground contact: the
#: control that shows what the RK4 steps alone contribute.
CASES = (("hover", "hover", []), ("tracking", "tracking", []),
         ("hover, in the air", "hover", ["initial.z=0.3"]))
REFERENCE = 1000
COUNTS = (REFERENCE, 200, 100, 50, 40, 30, 25, 20, 15, 10, 5, 4, 3, 2, 1)


def run(case, substeps: int, fmu):
    """(columns or None, status, wall seconds) of one closed-loop run."""
    _, name, overrides = case
    sc = load(ROOT / "scenarios" / f"{name}.toml", [*overrides, f"plant.substeps={substeps}"])
    start = time.perf_counter()
    out = run_scenario(sc, None, progress=False, figures=False, fmu=fmu)
    wall = time.perf_counter() - start
    status = out.result.status
    if status != "completed":
        return None, f"{status}: {out.result.reason}", wall
    return {k: np.asarray(v) for k, v in out.data.items()}, status, wall


def errors(data, ref) -> tuple[float, float, float]:
    """Largest position error [m], attitude error [rad] over the run, and the position
    error at the end [m]."""
    pos = np.sqrt(sum((data[v] - ref[v]) ** 2 for v in ("x", "y", "z")))
    ang = np.max([np.abs(data[v] - ref[v]) for v in ("psi", "theta", "phi")], axis=0)
    return float(pos.max()), float(ang.max()), float(pos[-1])


def bare_loop(substeps: int, fmu, steps: int) -> float:
    """Seconds per communication step of the bare FMU loop (set the 4 commands, one step
    of 1/14 s, read the pose) in flight at hover; NaN if it diverged."""
    wh = math.sqrt(0.52 * 9.81 / (4 * 2.98e-6))
    vrs = resolve(POSE)
    cmds = [[wh + 0.5 * math.sin(0.05 * k)] * 4 for k in range(steps)]
    with Plant({"z0": 100.0, "w_init": wh, "solver_step": T_PAPER / substeps},
               fmu=fmu, instance_name="bench") as plant:
        t0 = time.perf_counter()
        try:
            for k in range(steps):
                plant.set_inputs(cmds[k])
                plant.step_to((k + 1) * T_PAPER)
                plant.get_vr(vrs)
        except PlantError:
            return math.nan
        return (time.perf_counter() - t0) / steps


POSE = ("x", "y", "z", "psi", "theta", "phi")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default=",".join(map(str, COUNTS)),
                    help="sub-step counts (the first is the reference)")
    ap.add_argument("--repeat", type=int, default=5,
                    help="timed repeats, interleaved over the counts (the best is kept)")
    ap.add_argument("--bare-steps", type=int, default=2000,
                    help="communication steps of the bare FMU loop per repeat")
    ap.add_argument("--base", type=int, default=100,
                    help="the sub-step count that the ratios compare with")
    args = ap.parse_args(argv)
    counts = [int(c) for c in args.counts.split(",")]
    base_n = args.base if args.base in counts else counts[0]
    fmu = build_fmu()
    print(f"# {platform.python_implementation()} {platform.python_version()}, "
          f"{platform.machine()}, {os.cpu_count()} cpus; the default: "
          f"{SUBSTEPS_PER_T} sub-steps per 1/14 s; reference: {counts[0]}; "
          f"times: best of {args.repeat}, interleaved; ratios to {base_n}")

    bare = {n: math.inf for n in counts}
    for _ in range(args.repeat):
        for n in counts:
            bare[n] = min(bare[n], bare_loop(n, fmu, args.bare_steps))  # diverged: inf
    for case in CASES:
        ref, status, _ = run(case, counts[0], fmu)
        if ref is None:
            print(f"{case[0]}: the reference run did not complete: {status}")
            return 1
        results, wall = {}, {n: math.inf for n in counts}
        for _ in range(args.repeat):
            for n in counts:
                data, status, w = run(case, n, fmu)
                wall[n] = min(wall[n], w)
                results[n] = errors(data, ref) if data is not None else status
        steps = len(ref["time"]) - 1
        print(f"\n{case[0]} ({steps} communication steps, {steps * T_PAPER:.0f} s)")
        print(f"{'substeps':>8} {'max |dp| m':>11} {'max |deta| rad':>14} {'end |dp| m':>11} "
              f"{'run ms':>7} {'run/' + str(base_n):>8} {'fmu us/step':>11} "
              f"{'fmu/' + str(base_n):>8}")
        failed = []
        for n in counts:
            r = results[n]
            if isinstance(r, tuple):
                err = f"{r[0]:>11.2e} {r[1]:>14.2e} {r[2]:>11.2e}"
            else:
                failed.append(f"  {n} sub-steps: {r}")
                err = f"{'the run failed (below)':>38}"
            fmu_cost = (f"{'diverged':>20}" if not math.isfinite(bare[n]) else
                        f"{bare[n] * 1e6:>11.1f} {bare[n] / bare[base_n]:>8.2f}")
            print(f"{n:>8} {err} {wall[n] * 1e3:>7.1f} {wall[n] / wall[base_n]:>8.2f} "
                  f"{fmu_cost}")
        print("\n".join(failed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
