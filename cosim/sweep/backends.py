"""Where a sweep's runs run: a local process pool, or a dask.distributed cluster."""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Callable
from pathlib import Path

from .spec import Run, SpecError
from .worker import WorkerMismatch, _error_metrics, _pool_execute, _pool_init, execute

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
    """A process pool on this machine. A pool whose worker died is replaced and the runs
    it held are retried after the others, each on its own (nothing else in flight), so
    that a run which kills its worker is the only one blamed: MAX_ATTEMPTS deaths and it
    is an error row."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = list(reversed(runs))  # pop() from the end: run order
    attempts: dict[str, int] = {}
    ctx = _mp_context()
    while queue:
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_init,
                                   initargs=(context,))
        inflight: dict = {}
        broken = False
        try:
            while queue or inflight:
                while queue and len(inflight) < 2 * workers and not broken:
                    if attempts.get(queue[-1].key) and inflight:
                        break  # a suspect runs alone
                    run = queue.pop()
                    try:
                        inflight[pool.submit(_pool_execute, run.overrides)] = run
                    except BrokenProcessPool:
                        queue.append(run)
                        broken = True
                if not inflight:
                    break
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    run = inflight.pop(fut)
                    try:
                        result = fut.result()
                    except WorkerMismatch as e:
                        raise SpecError([str(e)]) from None
                    except BrokenProcessPool:
                        broken = True
                        attempts[run.key] = attempts.get(run.key, 0) + 1
                        if attempts[run.key] >= MAX_ATTEMPTS:
                            done(run, {"metrics": _error_metrics(
                                f"its worker process died {MAX_ATTEMPTS} times while "
                                "running it"), "wall_time": None, "pid": None,
                                "retry": True})
                        else:
                            queue.insert(0, run)  # after the others
                        continue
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
    worker once; the scheduler retries the runs of a worker that dies."""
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
        by_key = {}
        for run in runs:
            fut = client.submit(execute, run.overrides, ctx_future,
                                key=f"quadcosim-run-{run.key}", pure=False)
            by_key[fut.key] = (fut, run)
        try:
            for fut in as_completed([f for f, _ in by_key.values()]):
                _, run = by_key.pop(fut.key)
                try:
                    result = fut.result()
                except KilledWorker as e:  # the scheduler gave up on it: rerun retries
                    result = {"metrics": _error_metrics(f"its workers died while running it "
                                                        f"({e})"),
                              "wall_time": None, "pid": None, "retry": True}
                except Exception as e:  # the cluster, not the run: stop, keep what is done
                    raise SpecError([f"--scheduler {address}: {type(e).__name__}: {e}"]) \
                        from None
                fut.release()
                done(run, result)
        except BaseException:
            with contextlib.suppress(Exception):
                client.cancel([f for f, _ in by_key.values()], force=True)
            raise
