"""Sweeps and Monte Carlo studies: many whole co-simulations of one base scenario, on a
local process pool or a ``dask.distributed`` cluster, gathered into one table.

A sweep spec (TOML, see ``docs/sweeps.md``) names a base scenario, fixed overrides and
axes. An axis is a grid (``values`` or ``linspace``) or a distribution (``uniform``,
``normal``, ``integers``) drawn ``samples`` times from ``seed``; ``relative = true`` makes
the numbers factors of the base scenario's value. The runs are the grid points crossed
with the samples; every grid point sees the same samples (common random numbers).

Each run is a key (a hash of the base scenario's text, its overrides, the FMU and the
code that computes a run), so a run's result does not depend on where, when or in which
order it ran:

- the table (``runs.parquet``, ``runs.csv``) is sorted by run number and carries no
  timing, so the same spec and seed give the same table on any backend;
- every finished run is appended to ``runs.jsonl`` at once; rerunning into the same
  folder skips the runs whose keys are there, so an interrupted sweep loses nothing;
- a run that fails (invalid parameters, divergence, an FMU error, a crashed worker) is a
  row with its error; a worker that dies has its runs retried on another.

Sample ``s`` of axis ``a`` is drawn from its own stream, seeded by ``(seed, s, a)``:
raising ``samples`` keeps the runs already done, and adding an axis does not move the
draws of the others.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import itertools
import json
import math
import os
import shlex
import signal
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field, ValidationError, model_validator

from .scenario import (
    _FMU_START,
    FolderName,
    ScenarioError,
    _format_errors,
    _Strict,
    loads,
    read_toml,
)

Finite = Annotated[float, Field(allow_inf_nan=False)]
_GRID = ("values", "linspace")
_RANDOM = ("uniform", "normal", "integers")

#: A worker process that dies while running a run: this many attempts, then an error row.
MAX_ATTEMPTS = 3
#: How long to try to reach a Dask scheduler [s].
CONNECT_TIMEOUT = 10
#: The most runs one spec may plan (its plan is held in memory: ~1 kB a run).
MAX_RUNS = 1_000_000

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


class SpecError(ScenarioError):
    """A sweep spec (or the sweep's folder or cluster) is unusable; ``lines`` holds one
    message per problem."""


class Axis(_Strict):
    """One swept key: exactly one of the grid or distribution fields."""

    values: list[Any] | None = Field(None, min_length=1)  # any TOML values
    linspace: tuple[Finite, Finite, Annotated[int, Field(ge=1)]] | None = None
    uniform: tuple[Finite, Finite] | None = None  # [low, high]
    normal: tuple[Finite, Annotated[float, Field(ge=0, allow_inf_nan=False)]] | None = None
    integers: tuple[int, int] | None = None  # [low, high], both included
    relative: bool = False  # the numbers are factors of the base scenario's value

    @model_validator(mode="after")
    def _one_kind(self):
        given = [k for k in _GRID + _RANDOM if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of values, linspace, uniform, normal, "
                             f"integers (got {', '.join(given) or 'none'})")
        if self.values is not None and any(isinstance(v, float) and not math.isfinite(v)
                                           for v in self.values):
            raise ValueError("values must be finite numbers")
        if self.uniform and self.uniform[0] > self.uniform[1]:
            raise ValueError(f"uniform = {list(self.uniform)}: low must be <= high")
        if self.integers and self.integers[0] > self.integers[1]:
            raise ValueError(f"integers = {list(self.integers)}: low must be <= high")
        if self.relative and (self.integers is not None or self.values is not None and any(
                isinstance(v, bool) or not isinstance(v, int | float) for v in self.values)):
            raise ValueError("relative = true needs numbers (factors of the base value)")
        return self

    @property
    def random(self) -> bool:
        return any(getattr(self, k) is not None for k in _RANDOM)

    def size(self) -> int:
        return len(self.values) if self.values is not None else self.linspace[2]

    def grid(self) -> list:
        if self.values is not None:
            return list(self.values)
        lo, hi, n = self.linspace
        return [float(v) for v in np.linspace(lo, hi, n)]

    def draw(self, rng: np.random.Generator):
        if self.uniform is not None:
            return float(rng.uniform(*self.uniform))
        if self.normal is not None:
            return float(rng.normal(*self.normal))
        return int(rng.integers(self.integers[0], self.integers[1], endpoint=True))

    def nominal(self):
        """A representative value (to check the key before any run)."""
        if self.values is not None:
            return self.values[0]
        if self.linspace is not None:
            return float(self.linspace[0])
        if self.uniform is not None:
            return float(sum(self.uniform) / 2)
        if self.normal is not None:
            return float(self.normal[0])
        return int(self.integers[0])


class SweepExpect(_Strict):
    success_rate: Annotated[float, Field(ge=0, le=1)] | None = None  # fraction passing


class Spec(_Strict):
    name: FolderName = ""
    description: str = ""
    scenario: str  # the base scenario, relative to the spec file
    seed: Annotated[int, Field(ge=0)] = 0
    samples: Annotated[int, Field(ge=1)] | None = None
    set: dict[str, Any] = {}
    axes: dict[str, Axis] = Field(min_length=1)
    expect: SweepExpect | None = None

    @model_validator(mode="after")
    def _samples(self):
        random = [k for k, a in self.axes.items() if a.random]
        if random and self.samples is None:
            raise ValueError(f"axes {', '.join(random)} are distributions: give samples = N")
        if self.samples is not None and not random:
            raise ValueError("samples is given but no axis is a distribution "
                             "(uniform, normal, integers)")
        return self


def _flatten(d: dict, source: str, table: str, depth: int | None = None,
             leaf: Callable[[dict], bool] | None = None, prefix: str = "") -> dict:
    """{'plant': {'mass': x}} -> {'plant.mass': x}, to ``depth`` levels of tables (all if
    None; a table for which ``leaf`` holds is a value); a key given twice (quoted and as a
    table) is an error."""
    out: dict = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and (depth is None or depth > 0) and not (leaf and leaf(v)):
            items = _flatten(v, source, table, None if depth is None else depth - 1, leaf,
                             key + ".").items()
        else:
            items = [(key, v)]
        for kk, vv in items:
            if kk in out:
                raise SpecError([f"{source}: [{table}] gives '{kk}' twice"])
            out[kk] = vv
    return out


def _is_axis(d: dict) -> bool:
    """A table of an axis: any of its values is not itself a table."""
    return any(not isinstance(v, dict) for v in d.values())


def is_sweep_spec(path: str | Path) -> bool:
    """Whether a TOML file is a sweep spec (it has an ``[axes]`` table), not a scenario."""
    try:
        return "axes" in read_toml(path)
    except ScenarioError:
        return False


def toml_value(v: Any) -> str:
    """A value as TOML text that reads back exactly (floats by repr)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):  # a TOML basic string: JSON's escapes, and DEL escaped too
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


# ---- the plan ------------------------------------------------------------------------

@dataclass(frozen=True)
class Run:
    index: int
    values: dict[str, Any]  # axis key -> the value set (absolute)
    overrides: tuple[str, ...]  # KEY=VALUE for the base scenario: [set], then the axes
    key: str  # content hash: base text, overrides, FMU


@dataclass
class Sweep:
    """A loaded spec and its runs."""

    spec: Spec
    path: Path
    base_path: Path
    base_text: str
    runs: list[Run]
    fmu_sha: str
    code: str = ""  # code_digest() of the planning machine

    @property
    def name(self) -> str:
        return self.spec.name or self.path.stem

    def command(self, run: Run) -> str:
        """The command that reproduces one run on its own."""
        base = os.path.relpath(self.base_path.resolve())  # from here if below here
        if base.startswith(".."):
            base = str(self.base_path.resolve())
        return "quadcosim run " + " ".join(
            [shlex.quote(base)] + [f"--set {shlex.quote(o)}" for o in run.overrides])


def _dig(data: dict, key: str):
    for part in key.split("."):
        if isinstance(data, list | tuple) and part.isdigit() and int(part) < len(data):
            data = data[int(part)]
        elif isinstance(data, dict) and part in data:
            data = data[part]
        else:
            return None
    return data


def _base_value(scenario, key: str) -> float | None:
    v = _dig(scenario.model_dump(), key)
    if v is None and key.startswith("plant."):
        name = key.removeprefix("plant.")
        v = _FMU_START.get("m" if name == "mass" else name)
    return v if isinstance(v, int | float) and not isinstance(v, bool) else None


@functools.cache
def code_digest() -> str:
    """A hash of the package's version and of the Python code that computes a run (this
    folder but its figures and analysis), part of every run's key: results of other code
    are not reused, and workers that run other code are refused."""
    from quadcosim import __version__

    h = hashlib.sha256(__version__.encode())
    for f in sorted(Path(__file__).parent.glob("*.py")):
        if f.name not in ("plots.py", "analysis.py"):
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def fmu_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_spec(path: str | Path, *, seed: int | None = None, samples: int | None = None,
              fmu: str | Path | None = None) -> Sweep:
    """Read and validate a sweep spec and plan its runs (SpecError lists the problems)."""
    path = Path(path)
    source = str(path)
    data = read_toml(path, SpecError)
    if isinstance(data.get("axes"), dict):
        data["axes"] = _flatten(data["axes"], source, "axes", leaf=_is_axis)
    if isinstance(data.get("set"), dict):
        # one level: [set.plant] mass = 0.6 is "plant.mass"; a table value deeper down
        # replaces the base's table, as `quadcosim run --set` does
        data["set"] = _flatten(data["set"], source, "set", depth=1)
    if seed is not None:
        data["seed"] = seed
    if samples is not None:
        data["samples"] = samples
    try:
        spec = Spec.model_validate(data)
    except ValidationError as e:
        raise SpecError(_format_errors(source, e)) from None

    base_path = path.parent / spec.scenario
    try:
        base_text = base_path.read_text(encoding="utf-8")
    except OSError as e:
        raise SpecError([f"{source}: key 'scenario': cannot read {base_path}: "
                         f"{e.strerror or e}"]) from None
    except UnicodeDecodeError as e:
        raise SpecError([f"{source}: key 'scenario': {base_path} is not UTF-8 text "
                         f"({e.reason} at byte {e.start})"]) from None
    fixed = [f"{k}={toml_value(v)}" for k, v in spec.set.items()]
    try:
        base = loads(base_text, str(base_path), fixed, name=base_path.stem)
    except ScenarioError as e:
        raise SpecError([f"{source}: the base scenario with [set]: {line}"
                         for line in e.lines]) from None
    if base.expect is None and spec.expect is not None:
        raise SpecError([f"{source}: [expect] success_rate needs an [expect] table in "
                         f"{base_path}: a run passes when its checks hold"])

    scale = {}
    for key, axis in spec.axes.items():
        if axis.relative:
            b = _base_value(base, key)
            if b is None or b == 0:
                raise SpecError([f"{source}: axis '{key}': relative = true needs a nonzero "
                                 f"number in the base scenario to scale (it has {b!r})"])
            scale[key] = b
    nominal = [f"{k}={toml_value(a.nominal() * scale[k] if k in scale else a.nominal())}"
               for k, a in spec.axes.items()]
    try:
        loads(base_text, str(base_path), fixed + nominal, name=base_path.stem)
    except ScenarioError as e:
        raise SpecError([f"{source}: with the axes at their first or central values: {line}"
                         for line in e.lines]) from None

    if fmu is None:
        from quadcosim.fmu.build import build_fmu

        fmu = build_fmu()
    fmu_sha = fmu_digest(fmu)
    grid_keys = [k for k, a in spec.axes.items() if not a.random]
    random_keys = [k for k, a in spec.axes.items() if a.random]
    if seed is not None and not random_keys:
        raise SpecError([f"{source}: --seed: no axis is sampled, the seed changes nothing"])
    n_runs = math.prod(spec.axes[k].size() for k in grid_keys) * (spec.samples or 1)
    if n_runs > MAX_RUNS:
        raise SpecError([f"{source}: {n_runs:,} runs planned, more than {MAX_RUNS:,} in one "
                         "sweep: split the study into several specs"])
    code = code_digest()
    grid_points = [dict(zip(grid_keys, combo, strict=True))
                   for combo in itertools.product(*(spec.axes[k].grid() for k in grid_keys))]
    n_samples = spec.samples or 1
    draws = [{k: spec.axes[k].draw(_stream(spec.seed, s, k)) for k in random_keys}
             for s in range(n_samples)] if random_keys else [{}]
    runs = []
    for g, point in enumerate(grid_points):
        for s, drawn in enumerate(draws):
            values = {}
            for k in spec.axes:  # in the spec's order
                v = point[k] if k in point else drawn[k]
                if k in scale:
                    v = float(v) * scale[k]
                values[k] = v
            overrides = tuple(fixed + [f"{k}={toml_value(v)}" for k, v in values.items()])
            digest = hashlib.sha256(json.dumps([base_text, overrides, fmu_sha, code]).encode())
            runs.append(Run(g * n_samples + s, values, overrides, digest.hexdigest()[:20]))
    return Sweep(spec, path, base_path, base_text, runs, fmu_sha, code)


def _stream(seed: int, sample: int, key: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, sample, zlib.crc32(key.encode())]))


# ---- one run (in a worker) -----------------------------------------------------------

_FMU_FILES: dict[str, str] = {}
_CONTEXT: dict[str, Any] = {}


def _fmu_file(fmu: str | bytes) -> str:
    """A path to the FMU: as given, or the bytes written once into this machine's cache."""
    if isinstance(fmu, str | os.PathLike):
        return str(fmu)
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
    result (an error row); only a worker that runs other code raises.
    """
    from .run import run_scenario
    from .verify import evaluate

    if context.get("code") not in (None, code_digest()):
        raise WorkerMismatch("this worker runs other quadcosim code than the machine that "
                             "planned the sweep: install the same version on every worker")
    t0 = time.perf_counter()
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
    return {"metrics": metrics, "wall_time": time.perf_counter() - t0, "pid": os.getpid()}


class WorkerMismatch(RuntimeError):
    """A worker's quadcosim is not the sweep's."""


def _pool_init(context: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _CONTEXT.update(context)


def _pool_execute(overrides) -> dict:
    return execute(overrides, _CONTEXT)


# ---- backends ------------------------------------------------------------------------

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
    ctx.set_forkserver_preload(["quadcosim.cosim.sweep", "quadcosim.cosim.run",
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


# ---- the store -----------------------------------------------------------------------

class Store:
    """``runs.jsonl`` in the output folder: one line per finished run, appended and flushed
    as it arrives, read back to resume; a lock keeps two sweeps out of one folder.

    A record marked ``retry`` (a run whose workers kept dying) is shown in the table but
    run again by the next sweep into the folder."""

    def __init__(self, out: Path):
        self.out = out
        self.path = out / "runs.jsonl"
        try:
            out.mkdir(parents=True, exist_ok=True)
            self._lock = open(out / ".lock", "w")  # noqa: SIM115 (held for the sweep)
        except OSError as e:
            raise SpecError([f"{out}: cannot write the sweep here: {e.strerror or e}"]) \
                from None
        try:
            import fcntl

            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # not POSIX: no lock
            pass
        except OSError:
            self._lock.close()
            raise SpecError([f"{out}: another sweep is writing into this folder"]) from None
        self.results: dict[str, dict] = {}
        self.torn = 0
        try:
            if self.path.exists():
                self._read()
            self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        except OSError as e:
            self._lock.close()
            raise SpecError([f"{self.path}: {e.strerror or e}"]) from None

    def _read(self) -> None:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):  # cut short by a hard stop: drop the tail
            keep = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(keep)
            data = data[:keep]
            self.torn += 1
        for line in data.decode("utf-8", errors="replace").splitlines():
            try:
                rec = json.loads(line)
                self.results[rec["key"]] = rec
            except (json.JSONDecodeError, KeyError, TypeError):
                self.torn += 1

    @property
    def finished(self) -> set[str]:
        return {k for k, rec in self.results.items() if not rec.get("retry")}

    def add(self, run: Run, result: dict) -> dict:
        rec = {"key": run.key, "run": run.index, "values": run.values, **result}
        self._file.write(json.dumps(rec, allow_nan=True) + "\n")
        self._file.flush()
        self.results[run.key] = rec
        return rec

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._file.flush()
            os.fsync(self._file.fileno())
        with contextlib.suppress(OSError):
            self._file.close()
        self._lock.close()


# ---- the table and the summary -------------------------------------------------------

def table_rows(sweep: Sweep, results: dict[str, dict]) -> list[dict]:
    """One row per planned run that has a result, in run order (no timing columns)."""
    rows = []
    for run in sweep.runs:
        rec = results.get(run.key)
        if rec is None:
            continue
        rows.append({"run": run.index, "key": run.key, **run.values, **rec["metrics"]})
    return rows


def _axis_type(sweep: Sweep, key: str) -> str:
    kinds = {type(r.values[key]) for r in sweep.runs}
    if kinds <= {bool}:
        return "bool"
    if kinds <= {int}:
        return "int64"
    if kinds <= {int, float}:
        return "float64"
    return "string"


def columns(sweep: Sweep) -> dict[str, str]:
    return {"run": "int64", "key": "string",
            **{k: _axis_type(sweep, k) for k in sweep.spec.axes}, **METRICS}


def write_table(sweep: Sweep, rows: list[dict], out: Path) -> list[Path]:
    """runs.parquet and runs.csv (floats written so that they read back exactly)."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns(sweep)
    types = {"int64": pa.int64(), "float64": pa.float64(), "string": pa.string(),
             "bool": pa.bool_()}
    schema = pa.schema([(k, types[t]) for k, t in cols.items()])
    data = {k: [_cast(r.get(k), t) for r in rows] for k, t in cols.items()}
    tmp = out / ".runs.parquet.part"
    pq.write_table(pa.table(data, schema=schema), tmp)
    os.replace(tmp, out / "runs.parquet")
    tmp = out / ".runs.csv.part"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_csv(_cast(r.get(k), t)) for k, t in cols.items()])
    os.replace(tmp, out / "runs.csv")
    return [out / "runs.parquet", out / "runs.csv"]


def _cast(v, t: str):
    if v is None:
        return None
    if t == "float64":
        return float(v)
    if t == "int64":
        return int(v)
    if t == "bool":
        return bool(v)
    return v if isinstance(v, str) else toml_value(v)


def _csv(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _quantiles(values: list[float]) -> dict | None:
    if not values:
        return None
    a = np.asarray(values, dtype=float)
    q = np.quantile(a, [0.05, 0.5, 0.95])
    return {"min": float(a.min()), "p5": float(q[0]), "median": float(q[1]),
            "p95": float(q[2]), "max": float(a.max()), "mean": float(a.mean())}


def axis_bins(sweep: Sweep, rows: list[dict], key: str, n_bins: int = 8) -> list[dict]:
    """Success per value of a grid axis, or per equal-width bin of a distribution axis."""
    if not sweep.spec.axes[key].random or _axis_type(sweep, key) in ("bool", "string"):
        groups: dict = {}
        for r in rows:
            groups.setdefault(toml_value(r[key]), []).append(r["passed"])
        order: dict[str, int] = {}
        for run in sweep.runs:
            order.setdefault(toml_value(run.values[key]), len(order))
        return [{"value": label, "runs": len(p), "success_rate": sum(p) / len(p)}
                for label, p in sorted(groups.items(), key=lambda kv: order.get(kv[0], 0))]
    vals = np.asarray([r[key] for r in rows], dtype=float)
    if vals.size == 0:
        return []
    lo, hi = float(vals.min()), float(vals.max())
    if lo == hi:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, vals, side="right") - 1, 0, n_bins - 1)
    out = []
    for b in range(n_bins):
        p = [rows[i]["passed"] for i in np.flatnonzero(idx == b)]
        out.append({"low": float(edges[b]), "high": float(edges[b + 1]), "runs": len(p),
                    "success_rate": (sum(p) / len(p)) if p else None})
    return out


def summarize_sweep(sweep: Sweep, rows: list[dict], wall_time: float | None = None,
                    n_worst: int = 5) -> dict:
    n = len(rows)
    passed = sum(r["passed"] for r in rows)
    errors = sum(r["status"] == "error" for r in rows)
    unit_failed = sum(r["status"] == "failed" for r in rows)
    settle = [r["settle_time"] for r in rows if r["settle_time"] is not None]
    checks: dict[str, int] = {}
    for r in rows:
        for c in filter(None, (r["checks_failed"] or "").split("; ")):
            checks[c] = checks.get(c, 0) + 1

    def badness(r):
        nfail = len(list(filter(None, (r["checks_failed"] or "").split("; "))))
        st = r["settle_time"]
        return (r["status"] != "error", r["status"] != "failed", r["passed"], -nfail,
                -(r["final_error"] if r["final_error"] is not None else math.inf),
                -(st if st is not None else math.inf))

    runs_by_index = {run.index: run for run in sweep.runs}
    worst = []
    for r in sorted(rows, key=badness)[:n_worst]:
        worst.append({
            "run": r["run"], "values": {k: r[k] for k in sweep.spec.axes},
            "status": r["status"], "passed": r["passed"],
            "checks_failed": r["checks_failed"], "error": r["error"],
            "settle_time": r["settle_time"], "final_error": r["final_error"],
            "command": sweep.command(runs_by_index[r["run"]])})
    rate = passed / n if n else None
    want = sweep.spec.expect.success_rate if sweep.spec.expect else None
    return {
        "sweep": sweep.name,
        "description": sweep.spec.description,
        "base_scenario": str(sweep.base_path),
        "seed": sweep.spec.seed,
        "samples": sweep.spec.samples,
        "axes": {k: sweep.spec.axes[k].model_dump(exclude_none=True) for k in sweep.spec.axes},
        "planned": len(sweep.runs),
        "done": n,
        "passed": passed,
        "failed_checks": n - passed - errors - unit_failed,
        "unit_failures": unit_failed,
        "errors": errors,
        "success_rate": rate,
        "expected_success_rate": want,
        "meets_expectation": None if want is None or rate is None or n < len(sweep.runs)
        else rate >= want,
        "settle_time": {"settled": len(settle), "never_settled": n - len(settle),
                        "distribution": _quantiles(settle)},
        "checks_failing": dict(sorted(checks.items(), key=lambda kv: -kv[1])),
        "by_axis": {k: axis_bins(sweep, rows, k) for k in sweep.spec.axes},
        "worst": worst,
        "wall_time": wall_time,
        "fmu_sha256": sweep.fmu_sha,
    }


def format_summary(s: dict) -> str:
    def f(v, spec=".3g"):
        return "-" if v is None else format(v, spec)

    lines = [f"# {s['sweep']}: {s['done']} of {s['planned']} runs",
             "", s["description"] or "", "",
             f"- passed: {s['passed']} ({f(s['success_rate'] and 100 * s['success_rate'], '.1f')}"
             f" %), failed checks: {s['failed_checks']}, unit failures: "
             f"{s['unit_failures']}, errors: {s['errors']}"]
    if s["expected_success_rate"] is not None:
        verdict = {True: "met", False: "NOT met", None: "not judged (sweep unfinished)"}
        lines.append(f"- expected success rate >= {s['expected_success_rate']:g}: "
                     f"{verdict[s['meets_expectation']]}")
    st = s["settle_time"]
    d = st["distribution"]
    lines.append(f"- settle time: {st['settled']} settled, {st['never_settled']} never"
                 + (f"; min {f(d['min'])} s, p5 {f(d['p5'])}, median {f(d['median'])}, "
                    f"p95 {f(d['p95'])}, max {f(d['max'])}" if d else ""))
    if s["checks_failing"]:
        lines += ["", "Checks that failed (runs):", ""]
        lines += [f"- {name}: {n}" for name, n in s["checks_failing"].items()]
    lines += ["", "Success by axis:", ""]
    for key, bins in s["by_axis"].items():
        cells = []
        for b in bins:
            label = b["value"] if "value" in b else f"[{b['low']:.4g}, {b['high']:.4g})"
            rate = "-" if b["success_rate"] is None else f"{100 * b['success_rate']:.0f}%"
            cells.append(f"{label}: {rate} of {b['runs']}")
        lines.append(f"- {key}: " + ", ".join(cells))
    lines += ["", "Worst runs:", ""]
    for w in s["worst"]:
        what = w["error"] or w["checks_failed"] or "all checks held"
        lines.append(f"- run {w['run']} ({w['status']}; {what}): "
                     + ", ".join(f"{k} = {toml_value(v)}" for k, v in w["values"].items()))
        lines.append(f"  `{w['command']}`")
    return "\n".join(lines) + "\n"


# ---- the sweep -----------------------------------------------------------------------

@dataclass
class SweepOutput:
    summary: dict
    rows: list[dict]
    files: list[Path]
    executed: int  # runs done by this call (not taken from the folder)
    reused: int  # runs found done in the folder
    interrupted: bool = False


def run_sweep(sweep: Sweep, out: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, progress: bool | None = None,
              figures: bool = True, fmu: str | Path | None = None,
              on_result: Callable[[dict], None] | None = None,
              log: Callable[[str], None] | None = None) -> SweepOutput:
    """Run the sweep's missing runs into ``out`` and write the table, summary and plots.

    ``scheduler``: the address of a dask.distributed scheduler; otherwise a local pool of
    ``workers`` processes (default: this machine's cores). On KeyboardInterrupt the
    finished runs are kept and the table of what is done is written before re-raising.
    """
    from tqdm import tqdm

    out = Path(out)
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if fmu is None:
        from quadcosim.fmu.build import build_fmu

        fmu = build_fmu()
    if fmu_digest(fmu) != sweep.fmu_sha:
        raise SpecError([f"{fmu}: not the FMU the sweep was planned with"])
    store = Store(out)
    try:
        finished = store.finished
        unique = {r.key: r for r in sweep.runs}  # identical runs are run once
        todo = [r for k, r in unique.items() if k not in finished]
        reused = len(unique) - len(todo)
        if store.torn:
            log(f"{store.path}: {store.torn} unreadable line(s) ignored (their runs are redone)")
        context = {"base_text": sweep.base_text, "base_source": str(sweep.base_path),
                   "fmu": str(fmu), "code": sweep.code}
        counts = {"failed": sum(not store.results[k]["metrics"]["passed"]
                                for k in unique if k in finished)}
        bar = tqdm(total=len(unique), initial=reused, unit="run", desc=sweep.name,
                   disable=(not progress) if progress is not None else None, smoothing=0.1,
                   dynamic_ncols=True)
        bar.set_postfix(failed=counts["failed"], refresh=False)
        executed = 0

        def done(run: Run, result: dict) -> None:
            nonlocal executed
            rec = store.add(run, result)
            executed += 1
            counts["failed"] += not result["metrics"]["passed"]
            bar.set_postfix(failed=counts["failed"], refresh=False)
            bar.update(1)
            if on_result is not None:
                on_result(rec)

        t0 = time.perf_counter()
        interrupted = False
        aborted: SpecError | None = None
        try:
            if todo:
                if scheduler:
                    _run_dask(todo, context, scheduler, done, log)
                else:
                    _run_local(todo, context, local_workers(workers), done, log)
        except KeyboardInterrupt:
            interrupted = True
        except SpecError as e:  # the cluster failed: what is done is kept and written
            aborted = SpecError([*e.lines, f"{executed} runs done are kept in {out}; run the "
                                 "same command again to do the rest"])
        finally:
            bar.close()
        wall = time.perf_counter() - t0
        rows = table_rows(sweep, store.results)
        summary = summarize_sweep(sweep, rows, wall_time=wall)
        summary["executed"] = executed
        summary["reused"] = reused
        summary["runs_per_second"] = executed / wall if executed and wall > 0 else None
        files = write_table(sweep, rows, out)
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (out / "summary.md").write_text(format_summary(summary))
        files += [out / "summary.json", out / "summary.md"]
        if figures and rows:
            from .plots import write_sweep_figures

            files += write_sweep_figures(summary, rows, out)
    finally:
        store.close()
    if aborted is not None:
        raise aborted
    output = SweepOutput(summary, rows, files, executed, reused, interrupted)
    if interrupted:
        raise SweepInterrupted(output)
    return output


class SweepInterrupted(KeyboardInterrupt):
    """The sweep was interrupted; ``output`` holds what was done (and written)."""

    def __init__(self, output: SweepOutput):
        super().__init__("interrupted")
        self.output = output


__all__ = ["Axis", "Spec", "SpecError", "Sweep", "SweepInterrupted", "SweepOutput",
           "execute", "is_sweep_spec", "load_spec", "run_sweep"]
