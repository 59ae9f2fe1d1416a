"""Running a scenario: the recorder, the progress bar, the summary, the files of a run."""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from . import proof
from .master import Master, Observer, RunResult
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


class Recorder(Observer):
    """Writes results.csv row by row as the run goes (flushed every ``flush_every`` rows
    and at the end, whatever the end), and keeps the columns for the summary."""

    def __init__(self, path: Path | None, columns: dict[str, str] = COLUMNS,
                 flush_every: int = 1, keep: bool = True):
        self.path = path
        self.keep = keep  # False: the file only (a long live session's memory stays flat)
        self.columns = columns
        self.flush_every = flush_every
        self.data: dict[str, list[float]] = {"time": [], **{c: [] for c in columns}}
        self._file = None
        self._ports = None

    def on_start(self, master: Master) -> None:
        self._ports = []
        for ref in self.columns.values():
            unit_name, _, var = ref.partition(".")
            unit = master.by_name[unit_name]
            if var in unit.OUTPUTS:
                self._ports.append((unit.outputs, unit.OUTPUTS.index(var)))
            else:
                self._ports.append((unit.inputs, unit.INPUTS.index(var)))
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", newline="")  # noqa: SIM115
            csv.writer(self._file).writerow(["time", *self.columns])
            self._file.flush()

    def on_step(self, master: Master, k: int, t: float) -> None:
        row = [values[i] for values, i in self._ports]
        if self.keep:
            self.data["time"].append(t)
            for name, v in zip(self.columns, row, strict=True):
                self.data[name].append(v)
        f = self._file
        if f is not None:
            # numbers only (repr round-trips floats exactly): no quoting needed
            f.write(repr(t) + "," + ",".join(map(repr, row)) + "\n")
            if k % self.flush_every == 0:
                f.flush()

    def on_stop(self, master: Master, result: RunResult) -> None:
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None


class Progress(Observer):
    """A tqdm progress bar over the communication steps."""

    def __init__(self, n_steps: int | None, T: float, enabled: bool | None = None):
        self.n_steps, self.T = n_steps, T
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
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
    if not times or not ok[-1]:
        return None
    t = times[0]
    for ti, good in zip(times, ok, strict=True):
        if not good:
            t = None
        elif t is None:
            t = ti
    return t


def summarize(data: dict[str, list[float]], scenario: Scenario, result: RunResult) -> dict:
    """Settle time, final error, peaks, time in saturation, the proof's phases."""
    t = data["time"]
    T = float(scenario.simulation.T)
    exp = scenario.expect
    tol = exp.tolerance if exp else 0.02
    psi_tol = exp.psi_tolerance if exp else 0.01
    n = len(t)
    err = [math.dist((data["x"][i], data["y"][i], data["z"][i]),
                     (data["x_ref"][i], data["y_ref"][i], data["z_ref"][i])) for i in range(n)]
    herr = [math.dist((data["x"][i], data["y"][i]), (data["x_ref"][i], data["y_ref"][i]))
            for i in range(n)]
    psi_err = [abs(math.remainder(data["psi"][i] - data["psi_ref"][i], 2 * math.pi))
               for i in range(n)]
    z_tol = exp.z_tolerance if exp else None
    if z_tol is None:
        settled = [err[i] <= tol and psi_err[i] <= psi_tol for i in range(n)]
    else:  # horizontal within tol, altitude within its own band
        settled = [herr[i] <= tol and abs(data["z"][i] - data["z_ref"][i]) <= z_tol
                   and psi_err[i] <= psi_tol for i in range(n)]
    c = scenario.controller

    def peak(name):
        return max((abs(v) for v in data[name]), default=None)

    after = exp.tracking_after if exp else 0.0
    tracking = [herr[i] for i in range(n) if t[i] >= after]
    return {
        "scenario": scenario.name,
        "status": result.status,
        "reason": result.reason,
        "steps": result.steps,
        "t_end": result.t_end,
        "step": T,
        "settle_time": _last_violation(t, settled),
        "settle_tolerance": {"position": tol, "psi": psi_tol, "z": z_tol},
        "final_error": err[-1] if n else None,
        "final_psi_error": psi_err[-1] if n else None,
        "max_tracking_error": max(tracking, default=None),
        "tracking_after": after,
        "peak": {"theta": peak("theta"), "phi": peak("phi"), "psi": peak("psi"),
                 "tau_theta": peak("tau_theta"), "tau_phi": peak("tau_phi"),
                 "tau_psi": peak("tau_psi"), "u": peak("u"),
                 "min_z": min(data["z"], default=None), "max_z": max(data["z"], default=None)},
        # saturation, saturation_time, proof_phases (cosim/proof.py)
        **proof.analyse(data, {"theta": c.gains().M_theta, "phi": c.gains().M_phi}, c.g, T),
        "wall_time": result.wall_time,
        "realtime_factor": result.realtime_factor,
        "deadline_misses": result.deadline_misses,
    }


@dataclass
class RunOutput:
    result: RunResult
    summary: dict
    data: dict[str, list[float]]
    files: list[Path] = field(default_factory=list)


def run_scenario(scenario: Scenario, out_dir: str | Path | None = None, *,
                 realtime: float | None = None, progress: bool | None = None,
                 figures: bool = True, observers: list[Observer] | None = None,
                 fmu=None) -> RunOutput:
    """Run a scenario; with out_dir, write results.csv, summary.json and the figures."""
    units, connections = scenario.build(fmu=fmu)
    T = scenario.simulation.T
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    declared = bool(scenario.connections)
    columns = record_columns(units, connections, declared, COLUMNS)
    if not declared and any(u.name == "vehicle" for u in units):
        columns = {**columns, **VEHICLE_COLUMNS}
    recorder = Recorder(out / "results.csv" if out else None, columns=columns,
                        flush_every=1 if realtime else 50)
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
    data = recorder.data
    if summary_recorder is not None:  # absent quantities are NaN in the summary
        n_rows = len(data["time"])
        data = {**{k: [math.nan] * n_rows for k in COLUMNS}, **summary_recorder.data, **data}
    summary = summarize(data, scenario, result)
    vehicle = master.by_name.get("vehicle")
    if vehicle is not None:
        summary["vehicle"] = vehicle.report()
    files = []
    if out is not None:
        files.append(out / "results.csv")
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        files.append(out / "summary.json")
        if figures and not declared:  # fig4 and fig5 plot the built-in loop's columns
            from .plots import write_figures

            c = scenario.controller
            files += write_figures(out / "results.csv", out,
                                   title=f"{scenario.name}: {result.status}",
                                   saturation={"theta": c.M_theta1, "phi": c.M_phi1})
    return RunOutput(result, summary, recorder.data, files)
