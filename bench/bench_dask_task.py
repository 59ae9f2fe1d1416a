#!/usr/bin/env python
"""Processor time a Dask task of a sweep costs outside its runs, per process, with the
chunk's overrides and results sent as lists or as one pickle each (what
``quadcosim.cosim.sweep.worker.execute_chunk`` does).

A scheduler and two workers (1 thread each, no nanny) run as processes of their own on
127.0.0.1, configured as docs/sweeps.md advises (bench_sweep.ADVISED); this process is
the client. Each task stands for a chunk of --runs runs of the study and does no
co-simulation: it takes a chunk of overrides like the study's (11 assignments a run) and
returns results like ``execute``'s (the table's metrics, wall and CPU time, pid). Tasks
are submitted as ``_run_dask`` does: two per worker thread in flight, the next one
submitted when one is done, its result fetched and released, depending on one scattered
context of 80 kB (the FMU's size). For each way, --tasks tasks, in --repeat interleaved
rounds; the figure is the processor time (user + system) each process took per task,
the median of the rounds, and the ratio of the totals, one pickle / lists. Printed,
never asserted.

    python bench/bench_dask_task.py [--tasks 300] [--runs 80] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_sweep import ADVISED

from quadcosim.cosim.sweep.worker import METRICS, pack, unpack

#: ADVISED as the scheduler's and the workers' environment (Dask reads DASK_A__B__C as
#: the key a.b.c)
ADVISED_ENV = {"DASK_" + key.upper().replace(".", "__").replace("-", "_"): str(value)
               for key, value in ADVISED.items()}


def _result() -> dict:
    metrics = {k: (1.25 if t == "float64" else 420 if t == "int64" else
                   True if t == "bool" else "completed" if k == "status" else "")
               for k, t in METRICS.items()}
    return {"metrics": metrics, "wall_time": 0.0105, "cpu_time": 0.0102, "pid": os.getpid()}


def as_lists(chunk: list, context: dict) -> list[dict]:
    return [_result() for _ in chunk]


def as_pickle(chunk: bytes, context: dict) -> bytes:
    return pack([_result() for _ in unpack(chunk)])


def _overrides(i: int) -> tuple[str, ...]:
    return tuple(f"axis.name_{k}={0.1234567 * (i + k)!r}" for k in range(11))


def _start(tmp: Path) -> tuple[list[subprocess.Popen], str]:
    env = dict(os.environ, **ADVISED_ENV)
    file = tmp / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(file)], env=env,
                              stderr=subprocess.DEVNULL)]
    deadline = time.monotonic() + 30
    while not (file.exists() and file.stat().st_size) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.2)  # the file is written before the scheduler listens
    address = json.loads(file.read_text())["address"]
    procs += [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                                "--no-dashboard"], env=env, stderr=subprocess.DEVNULL)
              for _ in range(2)]
    return procs, address


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        p.terminate()
    for p in reversed(procs):
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)


def _cpu(ps) -> list[float]:
    return [sum(p.cpu_times()[:2]) for p in ps]


def one_way(client, ctx, way: str, tasks: int, runs: int, ps) -> list[float]:
    """Processor seconds per task of each process (scheduler, workers, this one)."""
    from distributed import as_completed

    chunk = [_overrides(i) for i in range(runs)]
    fn, arg = (as_lists, chunk) if way == "lists" else (as_pickle, pack(chunk))
    read = (lambda r: r) if way == "lists" else unpack
    pending = as_completed()
    n = 0

    def submit() -> None:
        nonlocal n
        pending.add(client.submit(fn, arg, ctx, key=f"bench-{way}-{time.time_ns()}-{n}",
                                  pure=False))
        n += 1

    c0 = _cpu(ps)
    for _ in range(4):
        submit()
    got = 0
    for fut in pending:
        got += len(read(fut.result()))
        fut.release()
        if n < tasks:
            submit()
    c1 = _cpu(ps)
    if got != tasks * runs:
        raise RuntimeError(f"{way}: {got} results of {tasks * runs}")
    return [(b - a) / tasks for a, b in zip(c0, c1, strict=True)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", type=int, default=300, help="tasks per way and round")
    ap.add_argument("--runs", type=int, default=80, help="runs a chunk stands for")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds")
    args = ap.parse_args(argv)
    if args.tasks < 5 or args.runs < 1 or args.repeat < 1:
        ap.error("--tasks at least 5, --runs and --repeat at least 1")
    import psutil
    from distributed import Client

    names = ("scheduler", "worker 1", "worker 2", "client")
    res: dict[str, list[list[float]]] = {"lists": [], "one pickle": []}
    with tempfile.TemporaryDirectory(prefix="bench_dask_task-") as tmp:
        procs, address = _start(Path(tmp))
        try:
            with Client(address, timeout="30s") as client:
                client.wait_for_workers(2, timeout=60)
                ps = [psutil.Process(p.pid) for p in procs] + [psutil.Process()]
                ctx = client.scatter({"fmu": os.urandom(80_000)}, broadcast=True)
                one_way(client, ctx, "one pickle", 20, args.runs, ps)  # warm-up
                for i in range(args.repeat):
                    for way in (("lists", "one pickle") if i % 2 == 0 else
                                ("one pickle", "lists")):
                        res[way].append(one_way(client, ctx, way, args.tasks, args.runs, ps))
        finally:
            _stop(procs)
    print(f"Dask task of a sweep's chunk ({args.runs} runs' overrides and results, no "
          f"co-simulation): processor time per task, ms; {args.tasks} tasks x "
          f"{args.repeat} interleaved rounds, medians")
    print(f"{'':<12}" + "".join(f"{n:>11}" for n in names) + f"{'total':>11}")
    totals = {}
    for way, rounds in res.items():
        med = [statistics.median(r[j] for r in rounds) * 1e3 for j in range(len(names))]
        totals[way] = statistics.median(sum(r) for r in rounds) * 1e3
        print(f"{way:<12}" + "".join(f"{x:>11.2f}" for x in med) + f"{totals[way]:>11.2f}")
    print(f"ratio of the totals, one pickle / lists: "
          f"{totals['one pickle'] / totals['lists']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
