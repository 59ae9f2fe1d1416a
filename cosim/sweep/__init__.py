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

Each sampled axis ``a`` draws its samples in order from a stream of its own, seeded by
``(seed, a)``: raising ``samples`` keeps the runs already done, and adding an axis does
not move the draws of the others.

Modules: :mod:`.spec` (the spec and its plan), :mod:`.worker` (one run), :mod:`.backends`
(local pool, Dask), :mod:`.store` (runs.jsonl and the table), :mod:`.report` (the summary);
this module runs a sweep.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .backends import _run_dask, _run_local, local_workers
from .report import axis_bins, format_summary, summarize_sweep
from .spec import (
    MAX_RUNS,
    RUN_MODULES,
    Axis,
    Run,
    Spec,
    SpecError,
    Sweep,
    code_digest,
    fmu_digest,
    is_sweep_spec,
    load_spec,
    toml_value,
)
from .store import Store, columns, table_rows, write_table
from .worker import METRICS, WorkerMismatch, execute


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
            store.resync()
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
            from ..plots import write_sweep_figures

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


__all__ = ["MAX_RUNS", "METRICS", "RUN_MODULES", "Axis", "Run", "Spec", "SpecError", "Store",
           "Sweep", "SweepInterrupted", "SweepOutput", "WorkerMismatch", "axis_bins",
           "code_digest", "columns", "execute", "fmu_digest", "format_summary",
           "is_sweep_spec", "load_spec", "local_workers", "run_sweep", "summarize_sweep",
           "table_rows", "toml_value", "write_table"]
