"""Running a scenario: the recorder, the progress bar, the summary, the files of a run."""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import csvblocks, proof
from .csvblocks import rows_text
from .figure_job import FigureJob
from .master import Master, Observer, RunResult, written_out
from .scenario import Scenario
from .system import record_columns

#: results.csv: column -> "unit.variable" (an output, or else an input). SI units, the
#: paper's frame (z up). The reference is what the controller was given (by the
#: reference unit, or the vehicle). u and tau_* are the controller's inputs of (24)-(26),
#: (61), (66): thrust [N] and tau~ [rad/s^2]; thrust is what the plant's motors produce.
COLUMNS = {
    **{v: f"plant.{v}" for v in ("x", "y", "z", "psi", "theta", "phi")},
    **{v: f"controller.{v}" for v in ("x_ref", "y_ref", "z_ref", "psi_ref")},
    **{v: f"controller.{v}" for v in ("u", "tau_psi", "tau_theta", "tau_phi")},
    **{f"w{i}": f"plant.w{i}" for i in range(1, 5)},
    **{f"w{i}_cmd": f"controller.w{i}_cmd" for i in range(1, 5)},
    "thrust": "plant.u",
    **{v: f"plant.{v}" for v in ("vx", "vy", "vz", "psi_dot", "theta_dot", "phi_dot")},
    **{v: f"controller.{v}" for v in ("nu1_theta", "nu2_theta", "nu3_theta", "nu1_phi",
                                      "nu2_phi", "nu3_phi")},
    **{f"sat{i}_{a}": f"controller.sat{i}_{a}" for a in ("theta", "phi") for i in range(1, 5)},
    **{v: f"disturbance.{v}" for v in ("F_ext_x", "F_ext_y", "F_ext_z")},
}


#: results.csv's columns of a run with a vehicle, besides COLUMNS: armed (1 or 0), the
#: flight mode and the landed state (their index in FlightMode and LandedState), the
#: mission item flown (from 0).
VEHICLE_COLUMNS = {v: f"vehicle.{v}" for v in ("armed", "flight_mode", "landed_state",
                                               "mission_seq")}


def format_rows(table: np.ndarray) -> str:
    """CSV lines of a float table (see :func:`quadcosim.cosim.csvblocks.rows_text`)."""
    return rows_text(table.tolist())


def _large_pipe(f, size: int = 1 << 20) -> None:
    """Make a pipe hold ``size`` bytes where the system allows it (Linux: up to
    /proc/sys/fs/pipe-max-size, 1 MiB by default), so that the CSV helper, which reads
    between pauses, does not make the run wait: 1 MiB is some 2700 points of results.csv.
    Elsewhere, or refused, the pipe stays as it is."""
    try:
        import fcntl

        fcntl.fcntl(f.fileno(), fcntl.F_SETPIPE_SZ, size)
    except (ImportError, AttributeError, OSError):
        pass


class Recorder(Observer):
    """Writes results.csv as the run goes and keeps the columns for the summary.

    Each communication point packs the time and the output (or input) lists of the
    recorded units into the next row of a float64 block (one ``struct`` call); every
    ``flush_every`` rows the columns are picked from the block with one numpy index and
    written to the file as CSV text in one piece, and flushed (and at the end, whatever
    the end). ``keep=False`` keeps nothing once written (a long live
    session's memory stays flat). The values are the units' floats: a row of results.csv
    reads back to exactly what the units output at that point.

    ``background=True`` (a run as fast as possible) hands the blocks to a helper process
    that turns them into text and appends them, on another processor: the text of the
    floats leaves the loop. The helper starts with the run (:func:`run_recorder` asks
    for it in long runs only: its start costs a process's start and imports, more than
    the text of a short run). The file is the same; ``on_stop`` returns when it is
    complete. The helper runs in a session of its own (Ctrl-C at the terminal does not
    reach it) and, if the recording process dies, still writes every block it received.
    Without ``background`` (paced, live sessions), each block is on disk when ``on_step``
    returns.
    """

    #: rows gathered before a block is made when nothing asks for an earlier flush: the
    #: block's buffer (64 rows of some 60 doubles) stays below malloc's threshold for new
    #: pages, which a run's first block would otherwise fault in (some 0.2 ms a run, as
    #: much as 5 % of a short flight in a sweep), and a block costs 0.05 us a point
    BLOCK = 64

    def __init__(self, path: Path | None, columns: dict[str, str] = COLUMNS,
                 flush_every: int = 1, keep: bool = True, background: bool = False):
        self.path = path
        self.keep = keep  # False: the file only (a long live session's memory stays flat)
        self.columns = columns
        self.flush_every = max(1, int(flush_every))
        self.background = background
        #: whether the helper process writes the text (False: this process does)
        self.helper_started = False
        self._file = None
        self._writer: subprocess.Popen | None = None
        self._whole: list[list[float]] = []  # the lists gathered whole at each point
        self._parts: list[tuple] = []  # (list, lo, hi): the spans gathered of the others
        self._width = 1  # floats per gathered row: t, the whole lists, the spans
        self._buf = bytearray()  # rows gathered, packed: self._at bytes of them so far
        self._at = 0
        self._perm = np.zeros(1, dtype=np.intp)  # column j of a block: a gathered row's item
        self._packer = _not_started
        self._blocks: list[np.ndarray] = []  # kept blocks, n x (1 + len(columns))
        self._lists: dict[str, list[float]] | None = None

    def on_start(self, master: Master) -> None:
        units, picks = [], []  # the recorded lists; (list position, index) per column
        position: dict[int, int] = {}  # id of a recorded list -> its place in units
        for ref in self.columns.values():
            unit_name, _, var = ref.partition(".")
            unit = master.by_name[unit_name]
            if var in unit.OUTPUTS:
                values, i = unit.outputs, unit.OUTPUTS.index(var)
            else:  # an input: what the unit was given at the point
                values, i = unit.inputs, unit.INPUTS.index(var)
            n = position.setdefault(id(values), len(units))
            if n == len(units):
                units.append(values)
            picks.append((n, i))
        # a list is gathered whole, or (where less than half of it is recorded, as the
        # reference among the controller's inputs) the span of its recorded items
        spans = [[len(v), 0] for v in units]
        for n, i in picks:
            spans[n] = [min(spans[n][0], i), max(spans[n][1], i + 1)]
        spans = [(0, len(v)) if 2 * (hi - lo) > len(v) else (lo, hi)
                 for v, (lo, hi) in zip(units, spans, strict=True)]
        whole = [n for n, v in enumerate(units) if spans[n] == (0, len(v))]
        parts = [n for n, v in enumerate(units) if spans[n] != (0, len(v))]
        self._whole = [units[n] for n in whole]
        self._parts = [(units[n], *spans[n]) for n in parts]
        # the gathered row: t, the whole lists in order, then the spans in order
        offset, at = {}, 1
        for n in whole + parts:
            offset[n] = at
            at += spans[n][1] - spans[n][0]
        self._width = at
        self._perm = np.array([0] + [offset[u] + i - spans[u][0] for u, i in picks],
                              dtype=np.intp)
        self._blocks, self._lists = [], None
        every = min(self.flush_every, self.BLOCK) if self.path else self.BLOCK
        row = struct.Struct(f"{self._width}d")
        self._buf, self._at = bytearray(every * row.size), 0
        self.on_step = self._packer = _row_packer(self, row, every)
        self.helper_started = False
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", newline="")  # noqa: SIM115
            csv.writer(self._file).writerow(["time", *self.columns])
            self._file.flush()
            if self.background:
                self._start_writer()

    def _start_writer(self) -> None:
        """Hand the file to the helper (it appends); without one, text stays here."""
        try:
            self._writer = subprocess.Popen(
                [sys.executable, "-I", csvblocks.__file__, str(self.path),
                 str(1 + len(self.columns))],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                start_new_session=True)
        except OSError:  # no helper: the text is made here
            return
        _large_pipe(self._writer.stdin)
        self._file.close()
        self._file = None
        self.helper_started = True

    def on_step(self, master: Master, k: int, t: float) -> None:
        """Pack point k's row into the block, and flush a full block: the run's packer,
        written out for its lists by ``on_start`` (:func:`_row_packer`), which also puts
        it in this method's place on the instance, so that the master calls it directly."""
        self._packer(master, k, t)

    def _flush(self) -> None:
        """The gathered rows as one block: to the file (flushed), and kept if asked."""
        at = self._at
        if not at:
            return
        self._at = 0
        rows = np.frombuffer(self._buf, dtype=np.float64, count=at // 8)
        # a copy in C order (the buffer is reused; the helper reads rows)
        block = rows.reshape(-1, self._width).take(self._perm, axis=1)
        del rows
        if self._writer is not None:
            try:
                self._writer.stdin.write(block.nbytes.to_bytes(8, "little"))
                self._writer.stdin.write(block)
                self._writer.stdin.flush()
            except OSError:
                self._end_writer()  # raises with the helper's message
        elif self._file is not None:
            self._file.write(format_rows(block))
            self._file.flush()
        if self.keep:
            self._blocks.append(block)
            self._lists = None

    def _end_writer(self) -> None:
        """Close the helper's input and wait until it has written everything."""
        w, self._writer = self._writer, None
        try:
            w.stdin.close()
        except OSError:
            pass
        err = w.stderr.read().decode("utf-8", "replace").strip()
        if w.wait() != 0:
            raise OSError(f"{self.path}: writing failed: "
                          f"{err.splitlines()[-1] if err else f'exit {w.returncode}'}")

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded columns (``time`` first) as float64 arrays (empty with keep=False)."""
        self._flush()
        n = 1 + len(self.columns)
        table = np.concatenate(self._blocks) if self._blocks else np.empty((0, n))
        return {name: table[:, j] for j, name in enumerate(("time", *self.columns))}

    @property
    def data(self) -> dict[str, list[float]]:
        """The recorded columns as lists of floats."""
        if self._lists is None or self._at:
            self._lists = {k: v.tolist() for k, v in self.arrays.items()}
        return self._lists

    def on_stop(self, master: Master, result: RunResult) -> None:
        # the run's packer refers to this recorder: no cycle is left for the collector
        self.__dict__.pop("on_step", None)
        self._packer = _not_started
        try:
            self._flush()
        finally:
            if self._writer is not None:
                self._end_writer()
            if self._file is not None:
                self._file.flush()
                os.fsync(self._file.fileno())
                self._file.close()
                self._file = None


def _not_started(master: Master, k: int, t: float) -> None:
    raise RuntimeError("Recorder.on_step outside a run (before on_start or after on_stop)")


def _row_packer(rec: Recorder, row: struct.Struct, rows: int):
    """``on_step(master, k, t)`` of a recorder's run: ``row.pack_into`` of the time, each
    whole list (``*values``) and each span (``*values[lo:hi]``) into the next row of
    ``rec._buf``, which holds ``rows`` rows; a full buffer is flushed. It is written out
    for the run's lists (:func:`~quadcosim.cosim.master.written_out`): one call with the
    lists unpacked into it, where a loop over the lists and a list of the row's floats
    cost some 0.5 us a point more (measured in the closed loop)."""
    env: dict[str, object] = {"pack_into": row.pack_into, "buf": rec._buf, "rec": rec}
    args = ["t"]
    for i, values in enumerate(rec._whole):
        env[f"whole{i}"] = values
        args.append(f"*whole{i}")
    for i, (values, lo, hi) in enumerate(rec._parts):
        env[f"part{i}"] = values
        args.append(f"*part{i}[{lo}:{hi}]")
    code = (f"def on_step(master, k, t):\n"
            f"    at = rec._at\n"
            f"    pack_into(buf, at, {', '.join(args)})\n"
            f"    rec._at = at = at + {row.size}\n"
            f"    if at == {row.size * rows}:\n"
            f"        rec._flush()\n")
    return written_out(code, "on_step", env, "<quadcosim.cosim.run recorder row>")


#: a run as fast as possible of at least this many steps (or of no set length) has its
#: text made by the CSV helper, started with the run (it is ready within 30-50 ms, while
#: the loop fills the pipe, and at the end the run waits 3-6 ms for its last lines and
#: the file's sync); a shorter run writes its text itself (6-7 us a point): measured in
#: hover, the helper is the faster from between 5000 and 20000 steps
LONG_RUN = 8192


def run_recorder(path: Path | None, columns: dict[str, str], realtime: float | None,
                 n_steps: int | None) -> Recorder:
    """The recorder of a run, as ``run_scenario`` and the SSP runner set it up: paced,
    each point on disk at once; as fast as possible, blocks of 50 points, their text
    made by the helper process in a run of ``LONG_RUN`` steps or more."""
    if realtime:
        return Recorder(path, columns=columns, flush_every=1)
    long = n_steps is None or n_steps >= LONG_RUN
    return Recorder(path, columns=columns, flush_every=50, background=long)


class Progress(Observer):
    """A tqdm progress bar over the communication steps."""

    def __init__(self, n_steps: int | None, T: float, enabled: bool | None = None):
        self.n_steps, self.T = n_steps, T
        self.enabled = (sys.stderr is not None and sys.stderr.isatty()) if enabled is None \
            else enabled
        self.bar = None

    def on_start(self, master: Master) -> None:
        if self.enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=self.n_steps, unit="step", desc="co-simulation",
                            file=sys.stderr, mininterval=0.25)

    def on_step(self, master: Master, k: int, t: float) -> None:
        if self.bar is not None and k:
            self.bar.update(1)
            if k % 14 == 0:
                self.bar.set_postfix_str(f"t = {t:.1f} s", refresh=False)

    def on_stop(self, master: Master, result: RunResult) -> None:
        if self.bar is not None:
            self.bar.close()


# ---- summary -------------------------------------------------------------------------

def _last_violation(times, ok) -> float | None:
    """First time from which ok holds to the end (None if it fails at the end)."""
    ok = np.asarray(ok, dtype=bool)
    if not len(times) or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(times[bad[-1] + 1 if bad.size else 0])


def _max(a) -> float | None:
    return float(np.max(a)) if len(a) else None


def summarize(data: dict[str, list[float]], scenario: Scenario, result: RunResult) -> dict:
    """Settle time, final error, peaks, time in saturation, the proof's phases.

    ``data``: the recorded columns (lists or arrays). Computed with numpy over whole
    columns; the distances with ``math.dist`` and the yaw error with ``math.remainder``,
    mapped over the columns, so that every figure is the float that a row-by-row
    evaluation gives."""
    d = {k: np.asarray(v, dtype=float) for k, v in data.items()}
    t = d["time"]
    T = float(scenario.simulation.T)
    exp = scenario.expect
    tol = exp.tolerance if exp else 0.02
    psi_tol = exp.psi_tolerance if exp else 0.01
    n = len(t)
    x, y, z, xr, yr, zr = (d[k].tolist() for k in ("x", "y", "z", "x_ref", "y_ref", "z_ref"))
    pos, ref = zip(x, y, z, strict=True), zip(xr, yr, zr, strict=True)
    err = np.fromiter(map(math.dist, pos, ref), float, n)
    hpos, href = zip(x, y, strict=True), zip(xr, yr, strict=True)
    herr = np.fromiter(map(math.dist, hpos, href), float, n)
    psi_err = np.abs(np.fromiter(map(math.remainder, (d["psi"] - d["psi_ref"]).tolist(),
                                     itertools.repeat(2 * math.pi, n)), float, n))
    z_tol = exp.z_tolerance if exp else None
    if z_tol is None:
        settled = (err <= tol) & (psi_err <= psi_tol)
    else:  # horizontal within tol, altitude within its own band
        settled = (herr <= tol) & (np.abs(d["z"] - d["z_ref"]) <= z_tol) & (psi_err <= psi_tol)
    c = scenario.controller

    def peak(name):
        return _max(np.abs(d[name]))

    after = exp.tracking_after if exp else 0.0
    return {
        "scenario": scenario.name,
        "status": result.status,
        "reason": result.reason,
        "steps": result.steps,
        "t_end": result.t_end,
        "step": T,
        "settle_time": _last_violation(t, settled),
        "settle_tolerance": {"position": tol, "psi": psi_tol, "z": z_tol},
        "final_error": float(err[-1]) if n else None,
        "final_psi_error": float(psi_err[-1]) if n else None,
        "max_tracking_error": _max(herr[t >= after]),
        "tracking_after": after,
        "peak": {"theta": peak("theta"), "phi": peak("phi"), "psi": peak("psi"),
                 "tau_theta": peak("tau_theta"), "tau_phi": peak("tau_phi"),
                 "tau_psi": peak("tau_psi"), "u": peak("u"),
                 "min_z": float(np.min(d["z"])) if n else None, "max_z": _max(d["z"])},
        # saturation, saturation_time, proof_phases (cosim/proof.py)
        **proof.analyse(d, {"theta": c.gains().M_theta, "phi": c.gains().M_phi}, c.g, T),
        "wall_time": result.wall_time,
        "realtime_factor": result.realtime_factor,
        "deadline_misses": result.deadline_misses,
    }


def summary_json(summary: dict) -> str:
    """summary.json's text: strict JSON, a quantity that the run has no value for (NaN or
    infinite, e.g. an input of a declared system that nothing computes) written as null."""

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(summary), indent=2, allow_nan=False) + "\n"


@dataclass
class RunOutput:
    result: RunResult
    summary: dict
    recorder: Recorder = field(repr=False)
    files: list[Path] = field(default_factory=list)

    @property
    def data(self) -> dict[str, list[float]]:
        """The recorded columns as lists of floats, made when first asked for: a sweep's
        run needs only the summary, and the lists (a column of floats per output) cost
        the run about a twentieth of its time, most of it the garbage collector's,
        which traverses them while they are young."""
        return self.recorder.data


def run_scenario(scenario: Scenario, out_dir: str | Path | None = None, *,
                 realtime: float | None = None, progress: bool | None = None,
                 figures: bool | FigureJob = True, observers: list[Observer] | None = None,
                 fmu=None, wait_figures: bool = True) -> RunOutput:
    """Run a scenario; with out_dir, write results.csv, summary.json and the figures.

    The figures are drawn by a child process started here, which loads matplotlib while
    the run goes (:mod:`quadcosim.cosim.figure_job`); ``figures`` may also be a
    :class:`FigureJob` started earlier by the caller (the caller closes it). A figure that
    cannot be drawn raises (OSError, FigureError) once results.csv and summary.json are
    written. With the caller's job, ``wait_figures=False`` returns once the run's data is
    sent: the caller waits (:meth:`FigureJob.wait`, for every run it has sent), and the
    figures are not in the output's files."""
    own = None
    if figures is True and out_dir is not None and not scenario.connections:
        own = figures = FigureJob.start()
    try:
        return _run(scenario, out_dir, realtime, progress, figures, observers, fmu,
                    wait_figures or own is not None)
    finally:
        if own is not None:
            own.close()


def _run(scenario, out_dir, realtime, progress, figures, observers, fmu,
         wait_figures) -> RunOutput:
    units, connections = scenario.build(fmu=fmu)
    T = scenario.simulation.T
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    declared = bool(scenario.connections)
    columns = record_columns(units, connections, declared, COLUMNS)
    if not declared and any(u.name == "vehicle" for u in units):
        columns = {**columns, **VEHICLE_COLUMNS}
    recorder = run_recorder(out / "results.csv" if out else None, columns, realtime,
                            scenario.simulation.n_steps)
    obs: list[Observer] = [recorder, *(observers or [])]
    summary_recorder = None
    if declared:  # what the summary reads, where the declared system has it (memory only)
        by_name = {u.name: u for u in units}
        unit_of = {k: by_name.get(ref.partition(".")[0]) for k, ref in COLUMNS.items()}
        extra = {k: ref for k, ref in COLUMNS.items() if k not in columns
                 and ref.partition(".")[2] in (*getattr(unit_of[k], "OUTPUTS", ()),
                                               *getattr(unit_of[k], "INPUTS", ()))}
        summary_recorder = Recorder(None, columns=extra)
        obs.append(summary_recorder)
    n = scenario.simulation.n_steps
    if progress is not False:
        obs.append(Progress(n, float(T), enabled=progress))
    master = Master(units, connections, step=T, observers=obs, realtime=realtime)
    result = master.run(n, script=scenario.script_runner(T))
    data = recorder.arrays
    # fig4 and fig5 plot the built-in loop's columns: drawn while the summary is made
    drawing = out is not None and isinstance(figures, FigureJob) and not declared
    if drawing:
        c = scenario.controller
        figures.submit(data, out, title=f"{scenario.name}: {result.status}",
                       saturation={"theta": c.M_theta1, "phi": c.M_phi1})
    if summary_recorder is not None:  # absent quantities are NaN in the summary
        n_rows = len(data["time"])
        data = {**{k: np.full(n_rows, math.nan) for k in COLUMNS}, **summary_recorder.arrays,
                **data}
    summary = summarize(data, scenario, result)
    vehicle = master.by_name.get("vehicle")
    if vehicle is not None:
        summary["vehicle"] = vehicle.report()
    files = []
    if out is not None:
        files.append(out / "results.csv")
        (out / "summary.json").write_text(summary_json(summary))
        files.append(out / "summary.json")
        if drawing and wait_figures:
            files += figures.wait()
    return RunOutput(result, summary, recorder, files)
