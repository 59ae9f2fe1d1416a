"""One run of a sweep, in a worker process: the co-simulation of the base scenario with
the run's overrides, and the metrics of its table row."""

from __future__ import annotations

import hashlib
import os
import pickle
import signal
import time
from pathlib import Path
from typing import Any

from ..scenario import ScenarioError, loads
from .spec import code_digest, fmu_digest

#: The table's metric columns (after ``run``, ``key`` and the axes) and their types.
METRICS: dict[str, str] = {
    "status": "string",          # completed | failed (a unit failed) | error (no run)
    "passed": "bool",            # every [expect] check held (completed, if none)
    "checks_failed": "string",   # the names of the checks that did not hold, "; "-joined
    "settle_time": "float64",
    "final_error": "float64",
    "final_psi_error": "float64",
    "max_tracking_error": "float64",
    "max_abs_theta": "float64",
    "max_abs_phi": "float64",
    "max_abs_psi": "float64",
    "max_abs_tau_theta": "float64",
    "max_abs_tau_phi": "float64",
    "max_u": "float64",
    "min_z": "float64",
    "max_z": "float64",
    "t_end": "float64",
    "steps": "int64",
    "error": "string",           # why a run failed or did not run
}

_FMU_FILES: dict[str, str] = {}
#: The last FMU given as bytes and its file: a Dask worker hands every task the one object
#: it was sent, which is then not hashed again (held here, so its id is not reused).
_LAST_FMU: tuple[bytes, str] | None = None
_CONTEXT: dict[str, Any] = {}


def _fmu_file(fmu: str | bytes) -> str:
    """A path to the FMU: as given, or the bytes written once into this machine's cache."""
    global _LAST_FMU
    if isinstance(fmu, str | os.PathLike):
        return str(fmu)
    if _LAST_FMU is not None and _LAST_FMU[0] is fmu:
        return _LAST_FMU[1]
    sha = hashlib.sha256(fmu).hexdigest()
    if sha not in _FMU_FILES:
        from quadcosim.fmu.build import cache_dir

        target = cache_dir() / f"sweep-{sha[:16]}.fmu"
        if not target.exists() or fmu_digest(target) != sha:
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.{os.getpid()}")
            tmp.write_bytes(fmu)
            os.replace(tmp, target)
        _FMU_FILES[sha] = str(target)
    _LAST_FMU = (fmu, _FMU_FILES[sha])
    return _FMU_FILES[sha]


def _metrics(summary: dict, checks) -> dict:
    peak = summary["peak"]
    failed = [c.name for c in checks if not c.passed]
    return {
        "status": summary["status"],
        "passed": (not failed) and summary["status"] == "completed",
        "checks_failed": "; ".join(failed),
        "settle_time": summary["settle_time"],
        "final_error": summary["final_error"],
        "final_psi_error": summary["final_psi_error"],
        "max_tracking_error": summary["max_tracking_error"],
        "max_abs_theta": peak["theta"],
        "max_abs_phi": peak["phi"],
        "max_abs_psi": peak["psi"],
        "max_abs_tau_theta": peak["tau_theta"],
        "max_abs_tau_phi": peak["tau_phi"],
        "max_u": peak["u"],
        "min_z": peak["min_z"],
        "max_z": peak["max_z"],
        "t_end": summary["t_end"],
        "steps": summary["steps"],
        "error": summary["reason"] or "",
    }


def _error_metrics(message: str) -> dict:
    m = {k: None for k in METRICS}
    m.update(status="error", passed=False, checks_failed="", error=message)
    return m


def execute(overrides: list[str] | tuple[str, ...], context: dict) -> dict:
    """Run one co-simulation of the base scenario with overrides.

    ``context`` holds ``base_text``, ``base_source``, ``fmu`` (a path, or the FMU's bytes
    on a cluster whose workers may not share this machine's files) and ``code`` (the
    :func:`code_digest` the sweep was planned with). What goes wrong in the run is its
    result (an error row); only a worker that runs other code raises. ``wall_time`` and
    ``cpu_time`` [s]: the run's elapsed time and its thread's processor time (less than the
    elapsed time by what other threads and processes took of the core meanwhile).
    """
    from ..run import run_scenario
    from ..verify import evaluate

    if context.get("code") not in (None, code_digest()):
        raise WorkerMismatch("this worker runs other quadcosim code than the machine that "
                             "planned the sweep: install the same version on every worker")
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        scenario = loads(context["base_text"], context["base_source"], list(overrides),
                         name=Path(context["base_source"]).stem)
    except ScenarioError as e:
        metrics = _error_metrics("invalid: " + "; ".join(e.lines))
    else:
        try:
            out = run_scenario(scenario, progress=False, figures=False,
                               fmu=_fmu_file(context["fmu"]))
            metrics = _metrics(out.summary, evaluate(scenario, out.summary))
        except Exception as e:  # an FMU that cannot load, a unit that raises
            metrics = _error_metrics(f"{type(e).__name__}: {e}")
    return {"metrics": metrics, "wall_time": time.perf_counter() - t0,
            "cpu_time": time.thread_time() - c0, "pid": os.getpid()}


def execute_chunk(chunk: bytes, context: dict) -> bytes:
    """:func:`execute` for each overrides of a chunk, in order (one Dask task). Both ways
    one pickle (:func:`pack`, :func:`unpack`): the chunk's overrides, and the list of
    their results. Dask walks a task's arguments looking for futures, and sends a list
    item by item (a pickle, a header and a compression attempt for each result): with
    lists, a chunk of 80 runs cost the client and the worker some 5 ms of processor time
    more (bench/bench_dask_task.py)."""
    return pack([execute(overrides, context) for overrides in unpack(chunk)])


def pack(obj) -> bytes:
    """One pickle of a chunk's overrides or results (:func:`execute_chunk`)."""
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def unpack(data: bytes):
    """What :func:`pack` packed: from the sweep's own client and workers, whose messages
    Dask unpickles as well."""
    return pickle.loads(data)  # noqa: S301


class WorkerMismatch(RuntimeError):
    """A worker's quadcosim is not the sweep's."""


def _pool_init(context: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _CONTEXT.update(context)


def _pool_execute_chunk(chunk: list[tuple[str, ...]]) -> list[dict]:
    return [execute(overrides, _CONTEXT) for overrides in chunk]
