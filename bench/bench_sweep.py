#!/usr/bin/env python
"""Throughput of parameter sweeps (``quadcosim.cosim.sweep.run_sweep``): the local
process pool with 1 and 2 workers, and a dask.distributed cluster against the local pool.

Every sweep runs all its planned runs into a fresh temporary folder (nothing is reused),
with no progress bar and no figures. Within each section the configurations are
interleaved, one of each per repeat; the tables give the best and the median of the
repeats (best: the highest rate, the lowest time).

1. runs per second of --runs runs of scenarios/robustness.toml (Monte Carlo samples 0 ..
   N-1 of its seed; each run is a 30 s flight, 420 steps) on the local pool
   (``workers=1`` and ``workers=2``: processes forked from multiprocessing's forkserver,
   which imported the co-simulation once; the first pool of this process starts the
   forkserver, about 0.4 s, inside its sweep), and the speed-up 2-worker rate /
   1-worker rate. Target: speed-up >= 1.8 on two cores (verdict on the ratio of the best
   rates, start-up included). No Dask cluster is up during this section: its idle
   workers and the scheduler's thread in this process take CPU the pool would use (on
   two cores, whatever takes CPU slows a worker; section 2 shows by how much). Two rates
   for each sweep:

   * start-up included: the sweep's own ``summary["runs_per_second"]``, i.e. executed
     runs / ``summary["wall_time"]``, the time from the pool's creation (forking the
     workers, which then load the FMU) to its shutdown;
   * steady, start-up excluded: from the ``on_result`` callback (called in the parent
     with each finished record, which carries the worker's pid), per worker (n_w - 1)
     runs / (its last result - its first result), summed over the workers. This leaves
     out the start of the workers, each worker's first (cold) run and the tail where one
     worker has finished; it keeps everything the parent does between results (the
     runs.jsonl line, the next submission).

   Also given: the time from the call to the first result, the mean time of a run as
   measured inside the worker (``execute``'s wall time: it grows when the workers are
   short of CPU), and as a reference the rate of ``execute`` called serially in this
   process (no pool, no store; after one untimed run): what one core does.
2. the per-run overhead of the Dask path against the local pool with 2 workers: a real
   ``distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True)`` on
   127.0.0.1, configured as docs/sweeps.md advises for sweeps (``ADVISED``: the workers'
   statistical profiler off, the event loops' health check once a second instead of
   every 20 ms; --dask-defaults: Dask's defaults), started once after section 1 (its
   start is not counted) and warmed up by a first small sweep (timed and shown on its own: its
   workers import quadcosim and write the FMU to their cache). Each timed Dask sweep
   still connects a client and broadcasts the FMU and the base scenario, as
   ``run_sweep`` does. The local-pool baseline is measured again here, interleaved with
   the Dask sweeps, so beside the idle cluster, in --pairs pairs back to back (the local
   pool first in even pairs, Dask first in odd ones). Overhead in milliseconds of wall
   time per run: (Dask wall - local wall) / N with start-up (best: from the best of each;
   median: the median of the pairs' differences, which the machine's drift from one
   minute to the next disturbs least: the target's figure), and 1 / steady Dask rate -
   1 / steady local rate without; with 2 workers the cost per task in a worker is about
   twice that. The overhead is then split: the time per run in which the workers' cores
   ran no run's thread ((2 x wall - the runs' thread CPU time) / (2 N): start-up,
   waiting, and the event loops, the scheduler and this process taking the cores), which
   the machine's drift scales only by its own small size, and the ratio of a run's thread
   CPU time on Dask to the pool's, which carries the drift in full (the speed of these
   two shared cores moves by 10 % from one sweep to the next). The same for --short-runs
   runs of a spec written to a temporary folder (base scenarios/robust-hover.toml with
   ``simulation.stop_time = 1.0``: 14 steps, a few milliseconds a run), where the
   overhead shows most.

3. scale, in a process of its own (its peak resident memory is the figure): planning
   --plan-samples samples (default 100,000) of robustness.toml's 11 sampled axes (target:
   100,000 under 2 s), then a sweep of --scale-runs runs (default 2,000) of 2 s flights on
   a LocalCluster of 2 workers (as in section 2): its time, rate and the process's peak
   RSS (ru_maxrss, in MiB), and the time 100,000 runs would take at that rate; with
   --scale-runs 100000 (about 3 minutes more), the target: peak RSS under 1 GiB.

Timing is printed, never asserted: the script exits 0 unless a sweep fails (a run with
status "error", or fewer runs executed than planned). The whole default benchmark takes
about 5 minutes on two cores (the default --runs is the study's own 500 runs: with
fewer, the fixed cost of a sweep and the machine's noise weigh more; 200 runs gave
speed-ups from 1.76 to 2.01 over four runs of the benchmark).

    python bench/bench_sweep.py [--runs 500] [--short-runs 400] [--repeat 5] [--pairs 25]
                                [--dask-defaults] [--plan-samples 100000]
                                [--scale-runs 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

# Only what a pool worker imports anyway (where workers are spawned, not forked from the
# forkserver, they re-import this script's module).
from quadcosim.cosim.sweep import Sweep, execute, load_spec, run_sweep

HERE = Path(__file__).resolve().parent
SCENARIOS = HERE.parent / "scenarios"
SPEC = SCENARIOS / "robustness.toml"
SHORT_BASE = SCENARIOS / "robust-hover.toml"
SHORT_STOP = 1.0  # [s] simulated per short run
WORKERS = 2
WARMUP_RUNS = 4 * WORKERS  # the first sweep on the new cluster (short runs)
TARGET = 1.8


def write_short_spec(folder: Path, samples: int) -> Path:
    """A sweep spec of short runs: robust-hover.toml for SHORT_STOP s, one sampled axis.
    The spec's scenario is resolved relative to the spec file; an absolute path stays."""
    path = folder / f"short-{samples}.toml"
    path.write_text(f"""name = "short"
description = "robust-hover.toml for {SHORT_STOP:g} s: the per-run overhead of a sweep"
scenario = {json.dumps(str(SHORT_BASE.resolve()))}
seed = 1
samples = {samples}

[set]
"simulation.stop_time" = {SHORT_STOP!r}

[axes]
"initial.x" = {{ uniform = [-0.5, 0.5] }}
""", encoding="utf-8")
    return path


# ---- measurements --------------------------------------------------------------------------

def timed_sweep(sweep: Sweep, out_dir: Path, *, workers: int | None = None,
                scheduler: str | None = None) -> dict:
    """Run every planned run into out_dir (fresh) and time it; see the module docstring."""
    arrivals: list[tuple[float, int | None, float | None]] = []
    cpu = []

    def on_result(rec: dict) -> None:
        arrivals.append((time.perf_counter(), rec.get("pid"), rec.get("wall_time")))
        cpu.append(rec.get("cpu_time") or 0.0)

    t0 = time.perf_counter()
    out = run_sweep(sweep, out_dir, workers=workers, scheduler=scheduler, progress=False,
                    figures=False, on_result=on_result)
    n = len(sweep.runs)
    what = f"sweep {sweep.name} ({scheduler or f'{workers} local worker(s)'})"
    if out.executed != n or out.reused or len(arrivals) != n:
        raise RuntimeError(f"{what}: {out.executed} runs executed, {out.reused} reused, "
                           f"{len(arrivals)} results, of {n} planned")
    errors = [r for r in out.rows if r["status"] == "error"]
    if errors:
        raise RuntimeError(f"{what}: {len(errors)} runs did not run, the first: "
                           f"run {errors[0]['run']}: {errors[0]['error']}")
    by_pid: dict[int | None, list[float]] = {}
    for t, pid, _ in arrivals:
        by_pid.setdefault(pid, []).append(t)
    steady = sum((len(ts) - 1) / (ts[-1] - ts[0]) for ts in by_pid.values()
                 if len(ts) > 1 and ts[-1] > ts[0])
    run_times = [w for _, _, w in arrivals if w is not None]
    slots = workers or WORKERS
    return {"wall": out.summary["wall_time"], "rate": out.summary["runs_per_second"],
            "steady": steady or None, "first": arrivals[0][0] - t0,
            "run": statistics.fmean(run_times) if run_times else None,
            "run_cpu": sum(cpu) / n,
            # wall time per run in which the workers' cores did not run a run's thread:
            # start-up, waiting for work, and whatever else took the cores meanwhile
            "lost": (slots * out.summary["wall_time"] - sum(cpu)) / (slots * n),
            "pids": len(by_pid)}


def serial_rate(sweep: Sweep, fmu: str) -> float:
    """Runs per second of execute() called in this process, one run after the other."""
    context = {"base_text": sweep.base_text, "base_source": str(sweep.base_path), "fmu": fmu}
    execute(sweep.runs[0].overrides, context)  # imports and the first dlopen: not counted
    t0 = time.perf_counter()
    for run in sweep.runs:
        result = execute(run.overrides, context)
        if result["metrics"]["status"] == "error":
            raise RuntimeError(f"run {run.index}: {result['metrics']['error']}")
    return len(sweep.runs) / (time.perf_counter() - t0)


# ---- report --------------------------------------------------------------------------------

def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _col(results: list[dict], key: str) -> list[float]:
    return [r[key] for r in results if r[key] is not None]


def _bm(xs: list[float], *, high: bool) -> tuple[float, float]:
    """(best, median); best is the highest for a rate, else the lowest."""
    if not xs:
        return float("nan"), float("nan")
    return (max(xs) if high else min(xs)), statistics.median(xs)


def _row(what: str, best: float, median: float, fmt: str = ".1f") -> None:
    print(f"{what:<64} {best:>9{fmt}} {median:>9{fmt}}")


def _head(title: str, unit: str = "") -> int:
    head = f"{title:<64} {'best' + unit:>9} {'median' + unit:>9}"
    print(head)
    print("-" * len(head))
    return len(head)


def _sweep_rows(label: str, results: list[dict]) -> None:
    _row(f"{label}: runs/s, start-up included", *_bm(_col(results, "rate"), high=True))
    _row(f"{label}: runs/s, steady (start-up excluded)",
         *_bm(_col(results, "steady"), high=True))
    _row(f"{label}: s from the call to the first result",
         *_bm(_col(results, "first"), high=False), fmt=".3f")
    _row(f"{label}: ms per run inside the worker (mean)",
         *_bm([x * 1e3 for x in _col(results, "run")], high=False), fmt=".2f")


def _ratio(num: list[dict], den: list[dict], key: str) -> tuple[float, float]:
    """Ratio of the best rates and of the median rates."""
    (bn, mn), (bd, md) = _bm(_col(num, key), high=True), _bm(_col(den, key), high=True)
    return bn / bd, mn / md


def _quartiles(xs: list[float]) -> tuple[float, float]:
    """(first, third) quartile (the values themselves for fewer than two)."""
    if len(xs) < 2:
        return min(xs), max(xs)
    q1, _, q3 = statistics.quantiles(xs, n=4)
    return q1, q3


def _paired(dask: list[dict], local: list[dict], key: str) -> list[float]:
    return [d[key] - w[key] for d, w in zip(dask, local, strict=True)]


def _overhead_rows(dask: list[dict], local: list[dict], n: int) -> tuple[float, float]:
    """ms of wall time per run, Dask minus the local pool; returns the median of the
    pairs' overheads as a share of the local pool's median wall time per run, and the
    same of the time per run in which the workers' cores ran no run."""
    walls_d, walls_l = _col(dask, "wall"), _col(local, "wall")
    per_run = statistics.median(walls_l) / n
    best = (min(walls_d) - min(walls_l)) / n
    diffs = _paired(dask, local, "wall")
    med = statistics.median(diffs) / n
    _row("overhead, ms per run, start-up included: (Dask - local wall) / N",
         best * 1e3, med * 1e3, fmt=".2f")
    q1, q3 = _quartiles(diffs)
    print(f"  (median: of the {len(walls_d)} pairs' differences; their quartiles "
          f"{q1 / n * 1e3:.2f} .. {q3 / n * 1e3:.2f})")
    _row("local pool, ms of wall time per run", min(walls_l) / n * 1e3, per_run * 1e3,
         fmt=".2f")
    (bd, md), (bl, ml) = (_bm(_col(dask, "steady"), high=True),
                          _bm(_col(local, "steady"), high=True))
    _row("overhead, ms per run, steady: 1 / Dask rate - 1 / local rate",
         (1 / bd - 1 / bl) * 1e3, (1 / md - 1 / ml) * 1e3, fmt=".2f")
    for label, rows in (("local pool", local), ("Dask      ", dask)):
        _row(f"{label}: ms per run of the cores' time not in a run",
             *_bm([r["lost"] * 1e3 for r in rows], high=False), fmt=".2f")
    lost_diffs = _paired(dask, local, "lost")
    lost = statistics.median(lost_diffs)
    q1, q3 = _quartiles(lost_diffs)
    print(f"{'  Dask - local pool (median of the pairs)':<64} {'':>9} {lost * 1e3:>9.2f}")
    print(f"  (quartiles {q1 * 1e3:.2f} .. {q3 * 1e3:.2f}; the cores' time not in a run: "
          f"{WORKERS} x wall - the runs' thread CPU time, per run and core)")
    ratios = [d["run_cpu"] / w["run_cpu"] for d, w in zip(dask, local, strict=True)]
    q1, q3 = _quartiles(ratios)
    print(f"  a run's thread CPU time, Dask / local pool: median of the pairs "
          f"{statistics.median(ratios):.3f} (quartiles {q1:.3f} .. {q3:.3f})")
    return med / per_run, lost / per_run


# ---- 3. scale ------------------------------------------------------------------------------

SCALE_STOP = 2.0  # [s] simulated per run of the scale sweep


def write_scale_spec(folder: Path, samples: int) -> Path:
    """robustness.toml's 11 sampled axes on its base scenario, flights of SCALE_STOP s."""
    text = SPEC.read_text(encoding="utf-8")
    text = text.replace('scenario = "robust-hover.toml"',
                        f"scenario = {json.dumps(str(SHORT_BASE.resolve()))}")
    text = text.replace("samples = 500", f"samples = {samples}")
    text = text.replace("[axes]", f'[set]\n"simulation.stop_time" = {SCALE_STOP!r}\n\n[axes]')
    path = folder / f"scale-{samples}.toml"
    path.write_text(text, encoding="utf-8")
    return path


#: The Dask configuration docs/sweeps.md advises for a sweep's cluster: no statistical
#: profiler (a look at the running task's stack every 10 ms), and the event loop's health
#: check (the "tick", which also warns of a blocked loop) once a second, not every 20 ms.
ADVISED = {"distributed.worker.profile.enabled": False,
           "distributed.admin.tick.interval": "1s"}


def local_cluster(advised: bool):
    """A LocalCluster of WORKERS processes x 1 thread on 127.0.0.1, configured as
    ADVISED, else with Dask's defaults."""
    import dask
    from distributed import LocalCluster

    with dask.config.set(ADVISED if advised else {}):
        return LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True,
                            host="127.0.0.1", dashboard_address=None)


def scale_child(samples: int, sweep_runs: int, out: Path, advised: bool) -> None:
    """In a process of its own (its peak RSS is the figure): plan `samples` runs; then, if
    sweep_runs, plan and run that many on a LocalCluster of WORKERS workers."""
    import resource

    tmp = out.parent
    t0 = time.perf_counter()
    sweep = load_spec(write_scale_spec(tmp, samples))
    res = {"plan_s": time.perf_counter() - t0, "planned": len(sweep.runs),
           "plan_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if sweep_runs:
        del sweep
        sweep = load_spec(write_scale_spec(tmp, sweep_runs))
        with local_cluster(advised) as cluster:
            t = timed_sweep(sweep, Path(tempfile.mkdtemp(dir=tmp, prefix="scale-out-")),
                            scheduler=cluster.scheduler_address)
        res.update(sweep_runs=sweep_runs, sweep_s=t["wall"], rate=t["rate"],
                   run_s=t["run"],
                   sweep_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    out.write_text(json.dumps(res))


def scale(samples: int, sweep_runs: int, advised: bool) -> dict:
    import subprocess

    with tempfile.TemporaryDirectory(prefix="bench_sweep-scale-") as tmp:
        out = Path(tmp) / "scale.json"
        subprocess.run([sys.executable, __file__, "--scale-child", str(samples),
                        str(sweep_runs), str(out), str(int(advised))], check=True)
        return json.loads(out.read_text())


def _pid_note(label: str, results: list[dict], expected: int) -> None:
    short = [r["pids"] for r in results if r["pids"] < expected]
    if short:
        print(f"note: {label}: {len(short)} sweep(s) had results from fewer than "
              f"{expected} workers")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=500,
                    help="runs of scenarios/robustness.toml per sweep (default 500, the "
                         "study's own)")
    ap.add_argument("--short-runs", type=int, default=400,
                    help=f"runs of {SHORT_STOP:g} s per short sweep (default 400)")
    ap.add_argument("--repeat", type=int, default=5,
                    help="repeats of every sweep of section 1, interleaved (default 5)")
    ap.add_argument("--pairs", type=int, default=25,
                    help="pairs of local-pool and Dask sweeps in section 2 (default 25)")
    ap.add_argument("--dask-defaults", action="store_true",
                    help="the clusters with Dask's default configuration, not the one "
                         "docs/sweeps.md advises for sweeps (ADVISED)")
    ap.add_argument("--plan-samples", type=int, default=100_000,
                    help="samples planned in section 3 (default 100000)")
    ap.add_argument("--scale-runs", type=int, default=2000,
                    help=f"runs of {SCALE_STOP:g} s swept on a LocalCluster in section 3 "
                         "(default 2000; 0: none)")
    ap.add_argument("--scale-child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.scale_child:
        n, m, out, advised = args.scale_child
        scale_child(int(n), int(m), Path(out), bool(int(advised)))
        return 0
    if args.runs < 2 or args.short_runs < 2 or args.repeat < 1 or args.pairs < 1:
        ap.error("--runs and --short-runs must be at least 2, --repeat and --pairs at "
                 "least 1")

    from quadcosim.fmu.build import build_fmu

    t_start = time.perf_counter()
    load_before = os.getloadavg()
    fmu = str(build_fmu())
    long_sweep = load_spec(SPEC, samples=args.runs, fmu=fmu)
    r: dict[str, list] = {k: [] for k in ("serial", "local1", "local2", "local2c", "dask",
                                          "short_local", "short_dask")}
    with tempfile.TemporaryDirectory(prefix="bench_sweep-") as tmp:
        tmp = Path(tmp)
        short_sweep = load_spec(write_short_spec(tmp, args.short_runs), fmu=fmu)
        warm_sweep = load_spec(write_short_spec(tmp, WARMUP_RUNS), fmu=fmu)
        # 1: no cluster up (its idle workers and scheduler would take CPU from the pool)
        for i in range(args.repeat):  # interleaved, so that drifts are shared
            r["serial"].append(serial_rate(long_sweep, fmu))
            r["local1"].append(timed_sweep(long_sweep, tmp / f"local1-{i}", workers=1))
            r["local2"].append(timed_sweep(long_sweep, tmp / f"local2-{i}", workers=WORKERS))
        # 2
        t0 = time.perf_counter()
        with local_cluster(not args.dask_defaults) as cluster:
            cluster_start = time.perf_counter() - t0
            address = cluster.scheduler_address
            warm = timed_sweep(warm_sweep, tmp / "dask-warmup", scheduler=address)
            for i in range(args.pairs):  # pairs back to back, in alternating order
                for key, spec, local in (("local2c", long_sweep, True),
                                         ("dask", long_sweep, False),
                                         ("short_local", short_sweep, True),
                                         ("short_dask", short_sweep, False))[::1 - 2 * (i % 2)]:
                    r[key].append(timed_sweep(spec, tmp / f"{key}-{i}",
                                              **({"workers": WORKERS} if local else
                                                 {"scheduler": address})))
    sc = scale(args.plan_samples, args.scale_runs, not args.dask_defaults)
    total = time.perf_counter() - t_start

    print(f"Sweeps through quadcosim.cosim.sweep.run_sweep: {SPEC.name}, {args.runs} runs "
          f"(30 s flights); short spec on {SHORT_BASE.name}, {args.short_runs} runs "
          f"({SHORT_STOP:g} s flights)")
    print(f"section 1: {args.repeat} repeats, interleaved; section 2: {args.pairs} pairs; "
          f"fresh output folder per sweep; no progress bar, no figures; FMU {fmu}")
    print(f"Python {platform.python_version()}, numpy {_version('numpy')}, fmpy "
          f"{_version('fmpy')}, distributed {_version('distributed')}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, {platform.platform()}")
    load_after = os.getloadavg()
    print(f"load average (1 min) before: {load_before[0]:.2f}, after: {load_after[0]:.2f}; "
          f"whole benchmark {total:.0f} s")

    # 1
    print()
    width = _head(f"1. local process pool, {args.runs} runs of {SPEC.name}, no cluster up")
    _row("reference: execute() serially in this process, runs/s",
         *_bm(r["serial"], high=True))
    _sweep_rows("1 worker ", r["local1"])
    _sweep_rows(f"{WORKERS} workers", r["local2"])
    print("-" * width)
    inc = _ratio(r["local2"], r["local1"], "rate")
    ste = _ratio(r["local2"], r["local1"], "steady")
    print(f"{'speed-up ' + str(WORKERS) + ' / 1 workers, start-up included':<64} "
          f"{inc[0]:>9.2f} {inc[1]:>9.2f}")
    print(f"{'speed-up ' + str(WORKERS) + ' / 1 workers, steady':<64} "
          f"{ste[0]:>9.2f} {ste[1]:>9.2f}")
    sb, sm = _bm(r["serial"], high=True)
    for label, key in (("1 worker ", "local1"), (f"{WORKERS} workers", "local2")):
        k = 1 if key == "local1" else WORKERS
        b, m = _bm(_col(r[key], "steady"), high=True)
        _row(f"{label}: steady rate / ({k} x serial in-process rate)", b / (k * sb),
             m / (k * sm), fmt=".2f")
    print("(best speed-up = best 2-worker rate / best 1-worker rate, median likewise)")
    for key in ("local1", "local2"):
        _pid_note(key, r[key], 1 if key == "local1" else WORKERS)
    verdict = "PASS" if inc[0] >= TARGET else "FAIL"
    print(f"target: speed-up >= {TARGET} with {WORKERS} workers on {os.cpu_count()} CPUs "
          f"(of the bests, start-up included): {verdict} (steady: {ste[0]:.2f})")

    # 2
    print()
    config = "Dask's defaults" if args.dask_defaults else f"configured as ADVISED: {ADVISED}"
    print(f"2. Dask LocalCluster ({WORKERS} worker processes x 1 thread, 127.0.0.1, "
          f"{config}) against the local pool of {WORKERS} workers")
    print(f"cluster start (not counted): {cluster_start:.2f} s; first sweep on the new "
          f"cluster ({WARMUP_RUNS} short runs, not counted): {warm['wall']:.2f} s")
    for title, n, dask, local in (
            (f"long runs: {args.runs} x {SPEC.name}", args.runs, r["dask"], r["local2c"]),
            (f"short runs: {args.short_runs} x {SHORT_STOP:g} s of {SHORT_BASE.name}",
             args.short_runs, r["short_dask"], r["short_local"])):
        print()
        width = _head(title)
        _sweep_rows("local pool", local)
        _sweep_rows("Dask      ", dask)
        print("-" * width)
        share, lost = _overhead_rows(dask, local, n)
        if n == args.runs:
            verdict = "PASS" if share <= 0.10 else "FAIL"
            print(f"target: Dask's overhead per run at most 10 % of the local pool's time "
                  f"per run (median of the pairs, start-up included): {100 * share:.1f} %: "
                  f"{verdict}")
            print(f"  of which the cores' time not in a run: {100 * lost:.1f} % (the rest: "
                  "the runs' own CPU time, which the machine's drift moves most)")
        ratio = _ratio(dask, local, "rate")
        _row("rate Dask / local pool, start-up included", *ratio, fmt=".2f")
        _pid_note("local pool", local, WORKERS)
        _pid_note("Dask", dask, WORKERS)
    print(f"(overhead in wall time of the {WORKERS}-worker sweep; per task in a worker it is "
          f"about {WORKERS} x that)")
    print()
    (b1, m1), (b2, m2) = (_bm(_col(r["local2"], "rate"), high=True),
                          _bm(_col(r["local2c"], "rate"), high=True))
    print(f"local pool, {WORKERS} workers, long runs, runs/s with start-up: {b1:.1f} best, "
          f"{m1:.1f} median with no cluster up (section 1);\n{b2:.1f} best, {m2:.1f} median "
          f"beside the idle cluster (section 2, the baseline above): ratio {b2 / b1:.2f}")

    # 3
    print()
    width = _head(f"3. scale: {SPEC.name}'s 11 sampled axes, {SCALE_STOP:g} s flights, "
                  "each in a process of its own")
    print(f"planning {sc['planned']:,} runs: {sc['plan_s']:.2f} s, peak RSS "
          f"{sc['plan_rss_mb']:.0f} MiB")
    print(f"target: planning 100,000 runs under 2 s: "
          f"{'PASS' if sc['planned'] >= 100_000 and sc['plan_s'] < 2 else 'FAIL'}")
    if args.scale_runs:
        per = sc["sweep_s"] / sc["sweep_runs"]
        print(f"a sweep of {sc['sweep_runs']:,} runs on a LocalCluster ({WORKERS} x 1 "
              f"thread): {sc['sweep_s']:.1f} s ({sc['rate']:.0f} runs/s, "
              f"{sc['run_s'] * 1e3:.1f} ms a run in a worker), peak RSS of the sweep's "
              f"process {sc['sweep_rss_mb']:.0f} MiB (planning {sc['plan_rss_mb']:.0f} MiB of "
              f"{sc['planned']:,} runs included)")
        if sc["sweep_runs"] >= 100_000:
            print(f"target: a 100,000-run sweep with a peak RSS under 1 GiB, planning "
                  f"included: "
                  f"{'PASS' if sc['sweep_rss_mb'] < 1024 else 'FAIL'}")
        else:
            print(f"at that rate 100,000 runs take {100_000 * per / 60:.0f} min "
                  f"(extrapolated, not run; --scale-runs 100000 runs them)")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
