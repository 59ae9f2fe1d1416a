"""Where a sweep's runs run: a local process pool, or a dask.distributed cluster."""

from __future__ import annotations

import contextlib
import os
import signal
import statistics
from collections import deque
from collections.abc import Callable
from pathlib import Path

from .spec import Run, SpecError
from .worker import (
    WorkerMismatch,
    _error_metrics,
    _pool_execute_chunk,
    _pool_init,
    execute,
    execute_chunk,
    pack,
    unpack,
)

#: A worker process that dies while running a run: this many attempts, then an error row.
MAX_ATTEMPTS = 3
#: How long to try to reach a Dask scheduler [s].
CONNECT_TIMEOUT = 10


Done = Callable[[Run, dict], None]


def local_workers(workers: int | None = None) -> int:
    """The local pool's size: as asked, else one process per core."""
    return workers or os.cpu_count() or 1


def _run_local(runs: list[Run], context: dict, workers: int, done: Done,
               log: Callable[[str], None]) -> None:
    """A process pool on this machine. A task carries a chunk of runs (:func:`chunk_size`
    with LOCAL_TASK_SECONDS: one run per task until a run's time is known). A pool whose
    worker died is replaced and the runs it held are retried after the others, each on
    its own (nothing else in flight), so that a run which kills its worker is the only
    one blamed: MAX_ATTEMPTS deaths and it is an error row."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = list(reversed(runs))  # pop() from the end: run order
    attempts: dict[str, int] = {}
    times = _recent_times()
    ctx = _mp_context()

    def suspect(run: Run) -> bool:
        return bool(attempts.get(run.key))

    while queue:
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_init,
                                   initargs=(context,))
        inflight: dict = {}
        broken = False
        try:
            while queue or inflight:
                while queue and len(inflight) < 2 * workers and not broken:
                    if suspect(queue[-1]) and inflight:
                        break  # a suspect runs alone
                    chunk = _take_chunk(queue, times, workers, len(runs), LOCAL_TASK_SECONDS,
                                        suspect)
                    try:
                        fut = pool.submit(_pool_execute_chunk, [r.overrides for r in chunk])
                    except BrokenProcessPool:
                        queue.extend(reversed(chunk))
                        broken = True
                    else:
                        inflight[fut] = chunk
                if not inflight:
                    break
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    chunk = inflight.pop(fut)
                    try:
                        results = fut.result()
                    except WorkerMismatch as e:
                        raise SpecError([str(e)]) from None
                    except BrokenProcessPool:
                        broken = True
                        for run in chunk:
                            attempts[run.key] = attempts.get(run.key, 0) + 1
                            if attempts[run.key] >= MAX_ATTEMPTS:
                                done(run, _died(f"its worker process died {MAX_ATTEMPTS} "
                                                "times while running it"))
                            else:
                                queue.insert(0, run)  # after the others
                        continue
                    for run, result in zip(chunk, results, strict=True):
                        if result.get("wall_time") is not None:
                            times.append(result["wall_time"])
                        done(run, result)
                if broken and not inflight:
                    break
        except BaseException:
            _stop_pool(pool)
            raise
        if broken:
            log("a worker process died; retrying its runs in a new pool")
        pool.shutdown(wait=True)


def _mp_context():
    """Workers forked from a server process that has imported the co-simulation once
    (POSIX), else spawned; never forked from this process, whose threads (the progress
    bar's) a fork would copy mid-flight."""
    import multiprocessing
    import threading

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["quadcosim.cosim.sweep.worker", "quadcosim.cosim.run",
                                "quadcosim.cosim.verify"])
    if threading.current_thread() is threading.main_thread():
        # the server and the workers it forks start with Ctrl-C ignored (an ignored signal
        # stays ignored across exec): the terminal's SIGINT is the sweep's to handle
        from multiprocessing import forkserver

        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            forkserver.ensure_running()
        finally:
            signal.signal(signal.SIGINT, previous)
    return ctx


def _stop_pool(pool) -> None:
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()


def _run_dask(runs: list[Run], context: dict, address: str, done: Done,
              log: Callable[[str], None]) -> None:
    """An existing dask.distributed cluster: the FMU and the base scenario go to every
    worker once; a task carries a chunk of runs (:func:`chunk_size`: one run per task
    until a run's time is known); the scheduler retries the tasks of a worker that dies,
    and a chunk that it gives up on is run again one run per task."""
    try:
        from distributed import Client, as_completed
        from distributed.scheduler import KilledWorker
    except ImportError:
        raise SpecError(["--scheduler needs dask.distributed: pip install "
                         "'quadcosim[dask]'"]) from None
    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT}s")
    except (OSError, ValueError, TypeError) as e:
        raise SpecError([f"--scheduler {address}: cannot connect within "
                         f"{CONNECT_TIMEOUT} s: {e}"]) from None
    with client:
        shared = dict(context)
        shared["fmu"] = Path(context["fmu"]).read_bytes()
        ctx_future = client.scatter(shared, broadcast=True)
        slots = max(1, sum(w.get("nthreads", 1) for w in
                           client.scheduler_info().get("workers", {}).values()))
        queue = list(reversed(runs))  # pop() from the end: run order
        inflight: dict[str, tuple] = {}  # future key -> (future, runs)
        pending = as_completed()
        times = _recent_times()

        def submit(chunk: list[Run]) -> None:
            if len(chunk) == 1:
                fut = client.submit(execute, chunk[0].overrides, ctx_future,
                                    key=f"quadcosim-run-{chunk[0].key}", pure=False)
            else:
                fut = client.submit(execute_chunk, pack([r.overrides for r in chunk]), ctx_future,
                                    key=f"quadcosim-runs-{chunk[0].key}-{len(chunk)}",
                                    pure=False)
            inflight[fut.key] = (fut, chunk)
            pending.add(fut)

        def refill() -> None:
            # first one run per task, to time a run; then chunks of about TASK_SECONDS of
            # work (the scheduler's cost per task shared by the runs of a chunk), small
            # enough that every worker has several tasks to take
            while queue and len(inflight) < 2 * slots:
                submit(_take_chunk(queue, times, slots, len(runs), TASK_SECONDS))

        try:
            refill()
            for fut in pending:
                _, chunk = inflight.pop(fut.key)
                try:
                    result = fut.result()
                except KilledWorker as e:  # the scheduler gave up on it
                    if len(chunk) > 1:  # blame only the run that kills its worker
                        for run in chunk:
                            submit([run])
                        continue
                    result = _died(f"its workers died while running it ({e})")
                except Exception as e:  # the cluster, not the run: stop, keep what is done
                    raise SpecError([f"--scheduler {address}: {type(e).__name__}: {e}"]) \
                        from None
                fut.release()
                results = unpack(result) if len(chunk) > 1 else [result]
                for run, res in zip(chunk, results, strict=True):
                    if res.get("wall_time") is not None:
                        times.append(res["wall_time"])
                    done(run, res)
                refill()
        except BaseException:
            with contextlib.suppress(Exception):
                client.cancel([f for f, _ in inflight.values()], force=True)
            raise


def _died(message: str) -> dict:
    """The result of a run whose workers died: an error row, to be retried by a rerun."""
    return {"metrics": _error_metrics(message), "wall_time": None, "cpu_time": None,
            "pid": None, "retry": True}


#: The chunk sizes follow the median time of this many of the latest runs.
RECENT_RUNS = 1000


def _recent_times() -> deque[float]:
    """Where a backend keeps its runs' times for :func:`_take_chunk`: the latest
    RECENT_RUNS. The median of every time so far, sorted again for each task, took the
    sweep's process 19 s over a 100,000-run local sweep of 2.9 ms runs (0.2 s so)."""
    return deque(maxlen=RECENT_RUNS)


def _take_chunk(queue: list[Run], times: deque[float], slots: int, planned: int,
                seconds: float, suspect: Callable[[Run], bool] | None = None) -> list[Run]:
    """The next task's runs, popped from the end of ``queue``: one run until ``slots`` runs
    (or all ``planned``) have their time in ``times``, then :func:`chunk_size` of their
    median. A run for which ``suspect`` holds ends a chunk, and is taken alone when it
    comes first."""
    if suspect is not None and suspect(queue[-1]):
        return [queue.pop()]
    size = chunk_size(statistics.median(times), len(queue), slots, seconds) \
        if len(times) >= min(slots, planned) else 1
    chunk: list[Run] = []
    while queue and len(chunk) < size and not (suspect is not None and suspect(queue[-1])):
        chunk.append(queue.pop())
    return chunk


#: A Dask task carries about this much work [s] once a run's time is known: a task costs
#: the scheduler, the client and the worker some 11 ms of processor time together
#: (bench/bench_dask_task.py; see chunk_size), and Ctrl-C loses the runs of the tasks in
#: flight (two per worker thread).
TASK_SECONDS = 1.0
#: A local pool's task: less, so that Ctrl-C loses little (the runs of the chunks in
#: flight) and the progress bar moves; enough that the pool's queues and pipes cost a
#: run a few hundredths of a millisecond instead of half of one.
LOCAL_TASK_SECONDS = 0.1


def chunk_size(run_seconds: float, remaining: int, slots: int,
               seconds: float = TASK_SECONDS) -> int:
    """Runs per task: about ``seconds`` of work; toward the end at most half the remaining
    runs per worker thread (each holds two tasks), so that the last tasks spread over the
    workers, but not less than an eighth of ``seconds`` of work, nor leaving less than
    that behind: a task costs the scheduler, the client and the worker some 11 ms of
    processor time together on Dask (about as much as a run of the study), which a tail
    of one-run tasks would pay again and again. At least 1, at most ``remaining``."""
    by_time = int(seconds / max(run_seconds, 1e-6))
    least = by_time // 8
    size = max(1, min(by_time, max(remaining // (2 * slots), least), remaining))
    return remaining if remaining - size < least else size
