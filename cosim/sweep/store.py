"""A sweep's results on disk: ``runs.jsonl`` as the runs finish (and to resume), and the
table, ``runs.parquet`` and ``runs.csv``, in run order."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from .spec import Run, SpecError, Sweep, toml_value
from .worker import METRICS


def _kept(rec: dict) -> dict:
    """What the store keeps in memory of a record: its metrics and whether it is to be
    retried (the plan has the values; a sweep of many runs keeps its memory small)."""
    return {"metrics": rec["metrics"], "retry": True} if rec.get("retry") \
        else {"metrics": rec["metrics"]}


class Store:
    """``runs.jsonl`` in the output folder: one line per finished run, appended and flushed
    as it arrives, read back to resume (``results``: key -> the record's metrics); a lock
    keeps two sweeps out of one folder.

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
                self.results[rec["key"]] = _kept(rec)
            except (json.JSONDecodeError, KeyError, TypeError):
                self.torn += 1

    @property
    def finished(self) -> set[str]:
        return {k for k, rec in self.results.items() if not rec.get("retry")}

    def add(self, run: Run, result: dict) -> dict:
        rec = {"key": run.key, "run": run.index, "values": run.values, **result}
        self._file.write(json.dumps(rec, allow_nan=True) + "\n")
        self._file.flush()
        self.results[run.key] = _kept(rec)
        return rec

    def resync(self) -> None:
        """The results as the file has them, after an interruption: Ctrl-C may fall
        between a line's writing and its noting here (or cut a line short)."""
        with contextlib.suppress(OSError):
            self._file.flush()
        self.results, self.torn = {}, 0
        self._read()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._file.flush()
            os.fsync(self._file.fileno())
        with contextlib.suppress(OSError):
            self._file.close()
        self._lock.close()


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


#: Rows per Parquet row group (and per batch made of the rows): the table is written in
#: batches, never held whole in Arrow's memory.
BATCH_ROWS = 8192


def write_table(sweep: Sweep, rows: list[dict], out: Path) -> list[Path]:
    """runs.parquet and runs.csv (floats written so that they read back exactly), both
    streamed in batches of BATCH_ROWS rows."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns(sweep)
    types = {"int64": pa.int64(), "float64": pa.float64(), "string": pa.string(),
             "bool": pa.bool_()}
    schema = pa.schema([(k, types[t]) for k, t in cols.items()])
    tmp_pq, tmp_csv = out / ".runs.parquet.part", out / ".runs.csv.part"
    with pq.ParquetWriter(tmp_pq, schema) as pw, \
            open(tmp_csv, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(0, max(len(rows), 1), BATCH_ROWS):
            batch = rows[i:i + BATCH_ROWS]
            data = {k: [_cast(r.get(k), t) for r in batch] for k, t in cols.items()}
            pw.write_table(pa.table(data, schema=schema))
            w.writerows(zip(*([_csv(v) for v in data[k]] for k in cols), strict=True))
    os.replace(tmp_pq, out / "runs.parquet")
    os.replace(tmp_csv, out / "runs.csv")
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
