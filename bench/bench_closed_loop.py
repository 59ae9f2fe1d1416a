#!/usr/bin/env python
"""Cost of the closed loop (plant FMU + sensor + reference + disturbance + controller +
master exchange) against the bare Quadrotor FMU loop, all through fmpy, in one process.

Measured, each repeat interleaved with the others, best and median over the repeats:

1. real-time factor of scenarios/hover.toml run as fast as possible for --stop-time
   simulated seconds: a :class:`Master` without observers, and ``run_scenario`` with its
   recorder writing results.csv to a temporary folder (no figures, no progress bar). Both
   include the one-off setup (the master's wall time starts before the units' setup);
   garbage collection is left on, as in a real run.
2. microseconds per communication step (T = 1/14 s; the FMU's default RK4 sub-steps per
   T, or --substeps, the same in both loops: the bench checks the plant's solver_step)
   of the closed loop as a marginal cost: (wall time of a 2N-step run - wall time of an
   N-step run) / N, so that the setup does not count (best: from the best run of each
   length; median: from the medians); and of the bare fmpy loop of bench_fmu_step.py
   (set 4 inputs, doStep, get 12 outputs through :class:`quadcosim.fmu.plant.Plant`,
   after warm-up); and the closed loop again with the recorder writing results.csv as
   ``run_scenario`` sets it up, timed up to the file's last line. The closed loop is
   also timed in the loop, as the bare loop is: the 2N-step run's time from the
   observers' start (after the units' set-up) to their stop, over 2N (a difference of
   two runs carries the noise of both).
2c. the target, a closed-loop step with the recorder at most 1.3 x the bare loop's, on
   pairs: --pairs pairs of runs of --pair-steps steps, a bare loop
   and a closed loop with the recorder back to back (in alternating order), and the
   median of the pairs' ratios (with its quartiles). A shared machine's speed drifts by
   tens of percent from one second to the next; both runs of a pair see the same speed.
   Garbage collection is off during these runs, as in bench_fmu_step.py. The machine's
   other load shows most in the difference of two runs: compare the best and the
   median, and the breakdown's sum (section 4).
2b. the same marginals in CPU time (getrusage: this process, and the CSV helper process
   once it has ended), which other load on a shared machine disturbs far less than wall
   time: this process's figure is what the wall time is when the helper has a processor
   of its own, both processes' what it tends to when the machine has none to spare.
3. the one-off setup: ``PlantUnit.setup`` (FMU instantiation and initialization, as a run
   does it), two of its parts, and the scenario's load + build.
4. where a closed-loop step goes: a copy of ``Master.run``'s loop with
   ``time.perf_counter_ns`` around each call, averaged over N steps in hover, after the
   lift-off.

    python bench/bench_closed_loop.py [--stop-time 60] [--repeat 5] [--steps N]
                                      [--substeps S] [--pairs 31] [--pair-steps 20000]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import math
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from quadcosim.cosim.master import Master, Observer
from quadcosim.cosim.run import COLUMNS, Recorder, run_recorder, run_scenario
from quadcosim.cosim.scenario import Scenario, load
from quadcosim.cosim.units import check_finite
from quadcosim.fmu import build_fmu
from quadcosim.fmu.plant import native_exchange, unpacked
from quadcosim.fmu.variables import SUBSTEPS_PER_T, T_PAPER

HERE = Path(__file__).resolve().parent
SCENARIO = HERE.parent / "scenarios" / "hover.toml"
HOVER_AFTER = 20.0  # [s] the breakdown starts here: past lift-off and settling (15 s)


def _import_bench_fmu_step():
    """bench_fmu_step.py is a script, not a module of a package: load it by its path."""
    spec = importlib.util.spec_from_file_location("bench_fmu_step",
                                                  HERE / "bench_fmu_step.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fmu_step = _import_bench_fmu_step()


# ---- 1. real-time factor -------------------------------------------------------------------

def rtf_master(scenario: Scenario) -> float:
    """Real-time factor of the scenario through a bare Master (no observer)."""
    T = scenario.simulation.T
    units, connections = scenario.build()
    master = Master(units, connections, step=T)
    result = master.run(scenario.simulation.n_steps, script=scenario.script_runner(T))
    _check(result, master, "Master")
    return result.realtime_factor


def rtf_recorder(scenario: Scenario, out_dir: Path) -> tuple[float, float]:
    """(real-time factor of the run, real-time factor end to end: build, run, summary)."""
    t0 = time.perf_counter()
    out = run_scenario(scenario, out_dir, progress=False, figures=False)
    wall = time.perf_counter() - t0
    if out.result.status != "completed":
        raise RuntimeError(f"run_scenario: {out.result.status}: {out.result.reason}")
    rows = len(out.data["time"])
    if rows != scenario.simulation.n_steps + 1 or not (out_dir / "results.csv").stat().st_size:
        raise RuntimeError(f"run_scenario recorded {rows} rows")
    return out.result.realtime_factor, out.result.t_end / wall


def _check(result, master: Master, what: str) -> None:
    if result.status != "completed":
        raise RuntimeError(f"{what}: {result.status}: {result.reason}")
    z = master.value("plant.z")
    if not (math.isfinite(z) and 0.1 < z < 1.0):
        raise RuntimeError(f"{what}: the vehicle is not hovering at the end: z = {z}")


# ---- 2. closed loop against the bare FMU loop ----------------------------------------------

def _recorder(out_dir: Path, n: int) -> Recorder:
    """The recorder as run_scenario sets it up for a run of n steps as fast as possible."""
    return run_recorder(out_dir / "results.csv", COLUMNS, None, n)


def _cpu() -> tuple[float, float]:
    """(CPU seconds of this process, of its finished children: the CSV helper)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


class _LoopClock(Observer):
    """The wall time of a run's loop: from the observers' start (after the units' set-up)
    to the end of the observers' stop before it (with a recorder: the helper has written
    results.csv's last line). Observers are called in order: this one comes last."""

    def on_start(self, master) -> None:
        self.t0 = time.perf_counter()

    def on_stop(self, master, result) -> None:
        self.wall = time.perf_counter() - self.t0


def closed_loop_wall(scenario: Scenario, n: int, out_dir: Path | None = None,
                     cpu: list | None = None, loop: list | None = None) -> float:
    """Wall time [s] of Master.run(n) on a fresh system (setup included); with out_dir,
    with the recorder writing results.csv there, up to the file's last line. ``cpu``,
    if given, receives the CPU seconds of the run: this process's, and the helper's;
    ``loop`` the seconds per step of the loop alone (:class:`_LoopClock`)."""
    T = scenario.simulation.T
    units, connections = scenario.build()
    clock = _LoopClock()
    master = Master(units, connections, step=T,
                    observers=[_recorder(out_dir, n), clock] if out_dir else [clock])
    script = scenario.script_runner(T)
    gc.disable()
    try:
        c0 = _cpu()
        t0 = time.perf_counter()
        result = master.run(n, script=script)
        wall = time.perf_counter() - t0
        c1 = _cpu()
    finally:
        gc.enable()
    if cpu is not None:
        cpu.append((c1[0] - c0[0], c1[1] - c0[1]))
    if loop is not None:
        loop.append(clock.wall / n)
    _check(result, master, f"closed loop, {n} steps")
    return wall if out_dir else result.wall_time


def paired(fmu: str, scenario: Scenario, pairs: int, n: int, tmp: Path) -> list[tuple]:
    """(bare loop, closed loop with the recorder) seconds per step of ``pairs`` pairs of
    n-step runs made back to back, in alternating order (bare first in the even pairs),
    so that both runs of a pair see the machine at the same speed: the ratio of a pair
    holds where the machine's speed drifts from second to second. The closed loop is
    timed in the loop (:class:`_LoopClock`), its recorder set up as run_scenario sets up
    a run of n steps."""
    cmds = fmu_step.commands(n)
    out = []
    for i in range(pairs):
        loop: list[float] = []
        if i % 2 == 0:
            bare = fmu_step.fmpy_loop(fmu, cmds, io=True)
            closed_loop_wall(scenario, n, tmp / f"pair-{i}", loop=loop)
        else:
            closed_loop_wall(scenario, n, tmp / f"pair-{i}", loop=loop)
            bare = fmu_step.fmpy_loop(fmu, cmds, io=True)
        out.append((bare, loop[0]))
    return out


def bare_cpu(fmu: str, cmds) -> float:
    """CPU seconds of fmu_step.fmpy_loop over cmds (its set-up included)."""
    c0 = _cpu()[0]
    fmu_step.fmpy_loop(fmu, cmds, io=True)
    return _cpu()[0] - c0


# ---- 3. setup ------------------------------------------------------------------------------

def setup_costs(scenario_path: Path, stop_time: float) -> dict[str, float]:
    """Seconds of the one-off work of a run."""
    from quadcosim.fmu.plant import identity

    out = {}
    t0 = time.perf_counter()
    scenario = load(scenario_path, stop_time=stop_time)
    units, _ = scenario.build()
    out["build"] = time.perf_counter() - t0
    plant = units[0]
    t0 = time.perf_counter()
    plant.setup(0.0)
    out["setup"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    plant.terminate()
    out["terminate"] = time.perf_counter() - t0
    # two parts of Plant.__init__, done again on every instantiation
    t0 = time.perf_counter()
    fmu = build_fmu()
    out["build_fmu"] = time.perf_counter() - t0
    xml = str(unpacked(fmu) / "modelDescription.xml")
    t0 = time.perf_counter()
    identity(xml)
    out["md"] = time.perf_counter() - t0
    return out


# ---- 4. breakdown --------------------------------------------------------------------------

PARTS = (
    ("time_of", "t_k = t0 + k num / den (Master.time_of written out)"),
    ("exchange", "Master._exchange ({n_ft} feedthrough units, {n_c} connections)"),
    ("plant", "PlantUnit.do_step: set {n_in}, fmi2DoStep, get {n_out} ({calls})"),
    ("controller", "ControllerUnit.do_step"),
    ("check", "finite outputs (sum test), plant + controller"),
    ("recorder", "Recorder.on_step, writing results.csv"),
)
NO_RECORDER = tuple(key for key, _ in PARTS if key != "recorder")


def timer_overhead_ns(n: int = 200_000) -> float:
    """Mean ns between two consecutive perf_counter_ns() calls (what each timed part
    carries on top of its own cost)."""
    ns = time.perf_counter_ns
    best = math.inf
    for _ in range(3):
        t0 = ns()
        for _ in range(n):
            ns()
        best = min(best, (ns() - t0) / n)
    return best


def _no_observer(master, k, t) -> None:
    pass


def breakdown(scenario: Scenario, n: int,
              out_dir: Path | None) -> tuple[dict[str, float], dict]:
    """ns per step of each part of the closed loop, over n steps from HOVER_AFTER on.

    A copy of Master.run's loop (no script, no queued commands; as observer a Recorder
    writing to out_dir as run_scenario sets it up, or with out_dir None an empty call).
    """
    T = scenario.simulation.T
    units, connections = scenario.build()
    master = Master(units, connections, step=T)
    plant, controller = master.by_name["plant"], master.by_name["controller"]
    if master.stepped != [plant, controller] or scenario.script_runner(T) is not None:
        raise RuntimeError("the breakdown's copy of the loop no longer matches the system")
    recorder = _recorder(out_dir, n) if out_dir else None
    info = {"n_ft": len(master.feedthrough_order), "n_c": len(master.connections),
            "n_in": len(plant.INPUTS), "n_out": len(plant.OUTPUTS),
            "calls": "one C call" if native_exchange()[0] else "3 calls from Python"}
    n_warm = int(round(HOVER_AFTER / master.T))
    acc = dict.fromkeys((key for key, _ in PARTS), 0)
    ns = time.perf_counter_ns
    h = master.T
    t0, num, den = master.t0, master._num, master._den
    isfinite = math.isfinite
    for u in units:
        u.setup(master.t0)
    master._plan()
    if recorder:
        recorder.on_start(master)
    observe = recorder.on_step if recorder else _no_observer  # the run's, after its start
    gc.disable()
    try:
        for k in range(n_warm + n):
            a = ns()
            t = t0 + k * num / den if den else t0 + k * h
            master.k = k
            b = ns()
            master._exchange(k, t)
            c = ns()
            observe(master, k, t)
            d = ns()
            plant.do_step(k, t, h)
            g = ns()
            if not isfinite(sum(plant.outputs)):
                check_finite(plant, t)
            i = ns()
            controller.do_step(k, t, h)
            j = ns()
            if not isfinite(sum(controller.outputs)):
                check_finite(controller, t)
            m = ns()
            if k >= n_warm:
                acc["time_of"] += b - a
                acc["exchange"] += c - b
                acc["recorder"] += d - c
                acc["plant"] += g - d
                acc["check"] += (i - g) + (m - j)
                acc["controller"] += j - i
    finally:
        gc.enable()
        if recorder:
            recorder.on_stop(master, None)
        for u in reversed(units):
            u.terminate()
    z = plant.outputs[plant.OUTPUTS.index("z")]
    if not (math.isfinite(z) and 0.1 < z < 1.0):
        raise RuntimeError(f"breakdown: the vehicle is not hovering at the end: z = {z}")
    return {key: v / n for key, v in acc.items()}, info


# ---- report --------------------------------------------------------------------------------

def _bm(xs, *, high: bool = False) -> tuple[float, float]:
    """(best, median); best is the highest for a real-time factor, else the lowest."""
    return (max(xs) if high else min(xs)), statistics.median(xs)


def _section(title: str, *columns) -> str:
    """Print a table's heading (the title in 62 characters, then each column right-aligned
    in 9, or in the width given as (name, width)) and its rule; the rule, for later."""
    cols = [c if isinstance(c, tuple) else (c, 9) for c in columns]
    head = f"{title:<62}" + "".join(f" {name:>{width}}" for name, width in cols)
    print(head)
    rule = "-" * len(head)
    print(rule)
    return rule

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stop-time", type=float, default=60.0,
                    help="simulated seconds of the real-time-factor runs (default 60)")
    ap.add_argument("--repeat", type=int, default=5, help="repeats of everything (default 5)")
    ap.add_argument("--steps", type=int, default=10_000,
                    help="N: the marginal cost is (run(2N) - run(N)) / N, the bare loop and "
                         "the breakdown time N steps (default 10000)")
    ap.add_argument("--scenario", type=Path, default=SCENARIO,
                    help="scenario file (default scenarios/hover.toml)")
    ap.add_argument("--pairs", type=int, default=31,
                    help="pairs of section 2c, each a bare loop and a closed loop with the "
                         "recorder, back to back (default 31)")
    ap.add_argument("--pair-steps", type=int, default=20_000,
                    help="steps of each run of section 2c (default 20000: a long run, "
                         "whose recorder has the CSV helper)")
    ap.add_argument("--substeps", type=int, default=SUBSTEPS_PER_T,
                    help="RK4 sub-steps per T of the plant, in both loops (default: the "
                         f"FMU's, {SUBSTEPS_PER_T})")
    args = ap.parse_args(argv)
    if (args.steps < 1 or args.repeat < 1 or not args.stop_time > 0 or args.substeps < 1
            or args.pairs < 1 or args.pair_steps < 1):
        ap.error("--steps, --repeat, --stop-time, --substeps, --pairs and --pair-steps "
                 "must be positive")

    fmu = str(build_fmu())
    scenario = load(args.scenario, [f"plant.substeps={args.substeps}"],
                    stop_time=args.stop_time)
    # the same RK4 step in both loops: the bare loop's solver_step is the scenario's
    solver_step = scenario.build()[0][0].params["solver_step"]
    fmu_step.PARAMS = {**fmu_step.PARAMS, "solver_step": T_PAPER / args.substeps}
    if solver_step != fmu_step.PARAMS["solver_step"]:
        raise RuntimeError(f"solver_step: closed loop {solver_step!r}, bare loop "
                           f"{fmu_step.PARAMS['solver_step']!r}")
    cmds = fmu_step.commands(args.steps)
    cmds2 = fmu_step.commands(2 * args.steps)
    n = args.steps

    r: dict[str, list] = {key: [] for key in
                          ("rtf", "rtf_rec", "rtf_e2e", "w2n", "wn", "w2n_rec", "wn_rec",
                           "bare", "setup", "cpu2n", "cpun", "cpu2n_rec", "cpun_rec",
                           "bare_cpu2n", "bare_cpun", "loop", "loop_rec",
                           "parts", "parts_rec")}
    with tempfile.TemporaryDirectory(prefix="bench_closed_loop-") as tmp:
        tmp = Path(tmp)
        for i in range(args.repeat):  # interleaved, so that drifts in clock speed are shared
            r["setup"].append(setup_costs(args.scenario, args.stop_time))
            r["bare"].append(fmu_step.fmpy_loop(fmu, cmds, io=True))
            r["bare_cpu2n"].append(bare_cpu(fmu, cmds2))
            r["bare_cpun"].append(bare_cpu(fmu, cmds))
            r["w2n"].append(closed_loop_wall(scenario, 2 * n, cpu=r["cpu2n"],
                                             loop=r["loop"]))
            r["wn"].append(closed_loop_wall(scenario, n, cpu=r["cpun"]))
            r["w2n_rec"].append(closed_loop_wall(scenario, 2 * n, tmp / f"w2n-{i}",
                                                 cpu=r["cpu2n_rec"], loop=r["loop_rec"]))
            r["wn_rec"].append(closed_loop_wall(scenario, n, tmp / f"wn-{i}",
                                                cpu=r["cpun_rec"]))
            parts, info = breakdown(scenario, n, None)
            r["parts"].append(parts)
            r["parts_rec"].append(breakdown(scenario, n, tmp / f"breakdown-{i}")[0])
            r["rtf"].append(rtf_master(scenario))
            rec, e2e = rtf_recorder(scenario, tmp / f"run-{i}")
            r["rtf_rec"].append(rec)
            r["rtf_e2e"].append(e2e)
        pairs = paired(fmu, scenario, args.pairs, args.pair_steps, tmp)
    timer_ns = timer_overhead_ns()

    print(f"Closed loop of {args.scenario.name} against the bare Quadrotor FMU loop, fmpy, "
          f"T = 1/14 s, {args.substeps} RK4 sub-steps per step in both (solver_step "
          f"{solver_step:.6g} s)")
    print(f"{args.repeat} repeats, interleaved; N = {n} steps; FMU {fmu}")
    print(f"Python {platform.python_version()}, fmpy {fmu_step._version('fmpy')}, "
          f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}")

    # 1
    print()
    rule = _section(f"1. real-time factor, {args.stop_time:g} s simulated", "best", "median")
    for key, what in (("rtf", "Master.run, no observer (setup included)"),
                      ("rtf_rec", "run_scenario, recorder -> results.csv (setup included)"),
                      ("rtf_e2e", "  same, end to end: build + run + summary.json")):
        b, m = _bm(r[key], high=True)
        print(f"{what:<62} {b:>9.0f} {m:>9.0f}")

    # 2
    print()
    rule = _section("2. cost of one communication step", "best us", "median us")
    def marginal(two, one):
        """(best, median) of (run(2N) - run(N)) / N, from the best and the median runs:
        each best is the run least disturbed (the best of the per-repeat differences
        would favour a disturbed N run)."""
        return (min(two) - min(one)) / n, (statistics.median(two) - statistics.median(one)) / n

    cb, cm = marginal(r["w2n"], r["wn"])
    rb, rm = marginal(r["w2n_rec"], r["wn_rec"])
    bb, bm = _bm(r["bare"])
    print(f"{'closed loop, marginal (run(2N) - run(N)) / N':<62} {cb * 1e6:>9.2f} "
          f"{cm * 1e6:>9.2f}")
    print(f"{'  same, with the recorder writing results.csv':<62} {rb * 1e6:>9.2f} "
          f"{rm * 1e6:>9.2f}")
    print(f"{'bare fmpy loop: set 4 inputs + doStep + get 12 outputs':<62} {bb * 1e6:>9.2f} "
          f"{bm * 1e6:>9.2f}")
    print(f"{'co-simulation overhead, closed - bare':<62} {(cb - bb) * 1e6:>9.2f} "
          f"{(cm - bm) * 1e6:>9.2f}")
    print("(closed loop: best = best 2N run - best N run, median likewise; a difference of two "
          "runs,\n it is the figure most sensitive to other load on the machine)")
    lb, lm = _bm(r["loop"])
    qb, qm = _bm(r["loop_rec"])
    print(f"{'closed loop, timed in the loop (2N steps, set-up left out)':<62} {lb * 1e6:>9.2f} "
          f"{lm * 1e6:>9.2f}")
    print(f"{'  same, with the recorder, up to results.csv last line':<62} {qb * 1e6:>9.2f} "
          f"{qm * 1e6:>9.2f}")
    print("(timed in the loop: from the observers' start, after the units' set-up, to their\n"
          " stop; with the recorder that includes the text of the points written before the\n"
          " CSV helper takes over, and the wait for the helper's last line)")
    print(rule)
    ratio = cb / bb
    print(f"{'ratio closed / bare, marginal: of the bests':<62} {ratio:>9.2f}")
    print(f"{'ratio closed / bare, marginal: of the medians':<62} {cm / bm:>9.2f}")
    print(f"{'ratio closed with the recorder / bare, marginal: bests':<62} {rb / bb:>9.2f}")
    print(f"{'ratio closed with the recorder / bare, marginal: medians':<62} {rm / bm:>9.2f}")
    print(f"{'ratio closed / bare, in the loop: of the bests':<62} {lb / bb:>9.2f}")
    print(f"{'ratio closed / bare, in the loop: of the medians':<62} {lm / bm:>9.2f}")
    print(f"{'ratio closed with the recorder / bare, in the loop: bests':<62} {qb / bb:>9.2f}")
    print(f"{'ratio closed with the recorder / bare, in the loop: medians':<62} {qm / bm:>9.2f}")
    by_repeat = statistics.median(q / b for q, b in zip(r["loop_rec"], r["bare"], strict=True))
    print(f"{'  same, median of the ratios repeat by repeat':<62} {by_repeat:>9.2f}")
    print("(the verdict is on the pairs of section 2c: the ratio of two medians taken a\n"
          " minute apart carries the machine's drift between them)")

    # 2c: paired runs, which a machine whose speed drifts by the second disturbs least
    print()
    rule = _section(f"2c. {len(pairs)} pairs of runs of {args.pair_steps} steps, back to back",
                    "median", "quartiles", ("", 6))
    ratios = sorted(q / b for b, q in pairs)
    q1, q2, q3 = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else ratios * 3
    print(f"{'bare fmpy loop, us per step':<62} "
          f"{statistics.median(b for b, _ in pairs) * 1e6:>9.2f}")
    print(f"{'closed loop with the recorder (in the loop), us per step':<62} "
          f"{statistics.median(q for _, q in pairs) * 1e6:>9.2f}")
    print(f"{'ratio closed with the recorder / bare, pair by pair':<62} {q2:>9.2f} "
          f"{q1:>5.2f}-{q3:.2f}")
    print(rule)
    verdict = "PASS" if q2 <= 1.3 else "FAIL"
    print(f"target: a closed-loop step with the recorder at most 1.3 x the bare loop's, on "
          f"the median of the pairs' ratios (timed in the loop, as the bare loop is): "
          f"{verdict}")

    # 2b: CPU time, which other load on the machine disturbs far less than wall time
    print()
    rule = _section("2b. CPU time of one communication step, marginal", "best us", "median us")

    cpu = {
        "loop": marginal([c[0] for c in r["cpu2n"]], [c[0] for c in r["cpun"]]),
        "rec": marginal([c[0] for c in r["cpu2n_rec"]], [c[0] for c in r["cpun_rec"]]),
        "helper": marginal([c[1] for c in r["cpu2n_rec"]], [c[1] for c in r["cpun_rec"]]),
        "both": marginal([sum(c) for c in r["cpu2n_rec"]], [sum(c) for c in r["cpun_rec"]]),
        "bare": marginal(r["bare_cpu2n"], r["bare_cpun"]),
    }
    for key, what in (("loop", "closed loop"),
                      ("rec", "  with the recorder: this process"),
                      ("helper", "  with the recorder: the CSV helper process"),
                      ("both", "  with the recorder: both processes"),
                      ("bare", "bare fmpy loop")):
        print(f"{what:<62} {cpu[key][0] * 1e6:>9.2f} {cpu[key][1] * 1e6:>9.2f}")
    print(rule)
    for key, what in (("loop", "ratio closed / bare"),
                      ("rec", "ratio closed with the recorder, this process / bare"),
                      ("both", "ratio closed with the recorder, both processes / bare")):
        print(f"{what + ' (of the bests, medians)':<62} {cpu[key][0] / cpu['bare'][0]:>9.2f} "
              f"{cpu[key][1] / cpu['bare'][1]:>9.2f}")
    print("(this process's figure is the wall time's when the helper has a processor of its "
          "own;\n"
          " both processes' when the machine has none to spare)")

    # 3
    print()
    rule = _section("3. one-off setup", "best ms", "median ms")
    for key, what in (("setup", "PlantUnit.setup: FMU instantiation + initialization"),
                      ("build_fmu", "  of which build_fmu() (cache lookup: source hash)"),
                      ("md", "  of which the guid and model identifier (XML, identity)"),
                      ("terminate", "PlantUnit.terminate"),
                      ("build", "scenario load + build (TOML, pydantic, units)")):
        b, m = _bm([s[key] for s in r["setup"]])
        print(f"{what:<62} {b * 1e3:>9.2f} {m * 1e3:>9.2f}")
    print(f"first instantiation in this process (imports, first dlopen): "
          f"{r['setup'][0]['setup'] * 1e3:.2f} ms")

    # 4
    print()
    rule = _section("4. breakdown of a closed-loop step (hover, N steps)", "best us",
                    "median us", ("share", 6))
    med = {key: statistics.median(p[key] for p in r["parts"]) for key, _ in PARTS}
    total = sum(med[key] for key in NO_RECORDER)
    for key, what in PARTS:
        if key == "recorder":
            continue
        b = min(p[key] for p in r["parts"])
        print(f"{what.format(**info):<62} {b / 1e3:>9.2f} {med[key] / 1e3:>9.2f} "
              f"{100 * med[key] / total:>5.0f}%")
    print(rule)
    sums = [("exchange + master + checks", ("time_of", "exchange", "check")),
            ("sum: closed loop without recorder", NO_RECORDER)]
    for what, keys in sums:
        b = min(sum(p[k] for k in keys) for p in r["parts"])
        m = sum(med[k] for k in keys)
        print(f"{what:<62} {b / 1e3:>9.2f} {m / 1e3:>9.2f} {100 * m / total:>5.0f}%")
    print(f"{'  timer overhead in the sum: 6 perf_counter_ns intervals, estimated':<62} "
          f"{6 * timer_ns / 1e3:>9.2f}")
    print(f"{'  uninstrumented marginal (section 2)':<62} {cb * 1e6:>9.2f} {cm * 1e6:>9.2f}")
    print(f"{'  ratio of that marginal to PlantUnit.do_step (the FMU calls)':<62} "
          f"{cb * 1e9 / min(p['plant'] for p in r['parts']):>9.2f} "
          f"{cm * 1e9 / med['plant']:>9.2f}")
    print()
    print("The same loop with the recorder writing results.csv (as run_scenario does):")
    rb, rm = _bm([p["recorder"] for p in r["parts_rec"]])
    print(f"{PARTS[-1][1]:<62} {rb / 1e3:>9.2f} {rm / 1e3:>9.2f}")
    ob, om = _bm([sum(p[k] for k in NO_RECORDER) for p in r["parts_rec"]])
    print(f"{'sum of the other parts, with the recorder in the loop':<62} {ob / 1e3:>9.2f} "
          f"{om / 1e3:>9.2f}")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
