"""Sweeps (``quadcosim sweep``): the plan a spec describes, the same table from the local
pool and from a real dask.distributed cluster, worker processes killed mid-sweep, an
interrupted sweep resumed, failures as rows, and the physics of the table (the static
altitude offset of (24)-(25) under mass and thrust uncertainty).
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from quadcosim.cosim.scenario import load, parse_assignment
from quadcosim.cosim.sweep import SpecError, Store, load_spec, run_sweep, toml_value

from helpers import cli_here

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "scenarios" / "robust-hover.toml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

SMALL = """
name = "small"
scenario = "{base}"
seed = 5
samples = 6

[set]
"simulation.stop_time" = 10.0

[axes]
"plant.mass" = {{ values = [0.45, 0.6] }}
"plant.k" = {{ uniform = [0.8, 1.2], relative = true }}
"initial.x" = {{ uniform = [-0.5, 0.5] }}
"sensor.noise_position" = {{ uniform = [0.0, 0.002] }}
"sensor.seed" = {{ integers = [0, 1000] }}
"""


def write_spec(folder: Path, text: str = SMALL, name: str = "spec.toml", **fmt) -> Path:
    path = folder / name
    path.write_text(text.format(base=BASE.as_posix(), **fmt))
    return path


def cli(*args, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "quadcosim.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)




def table(folder: Path):
    return pq.read_table(folder / "runs.parquet")


def same_table(a: Path, b: Path) -> None:
    ta, tb = table(a), table(b)
    assert ta.schema.equals(tb.schema)
    assert ta.equals(tb), "the Parquet tables differ"
    assert (a / "runs.csv").read_bytes() == (b / "runs.csv").read_bytes()


def jsonl_keys(folder: Path) -> list[str]:
    return [json.loads(line)["key"] for line in
            (folder / "runs.jsonl").read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def small(tmp_path_factory, fmu_path):
    """The small sweep on a local pool of two processes: the reference table."""
    folder = tmp_path_factory.mktemp("sweep")
    sweep = load_spec(write_spec(folder))
    out = run_sweep(sweep, folder / "local", workers=2, progress=False)
    return sweep, folder / "local", out


def _cluster():
    from distributed import LocalCluster

    return LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                        host="127.0.0.1", dashboard_address="127.0.0.1:0")


# ---- the plan ------------------------------------------------------------------------

def test_the_plan_crosses_the_grid_with_the_same_samples(tmp_path, fmu_path):
    sweep = load_spec(write_spec(tmp_path))
    assert len(sweep.runs) == 2 * 6
    assert [r.index for r in sweep.runs] == list(range(12))
    assert len({r.key for r in sweep.runs}) == 12
    first, second = sweep.runs[:6], sweep.runs[6:]
    assert {r.values["plant.mass"] for r in first} == {0.45}
    assert {r.values["plant.mass"] for r in second} == {0.6}
    for a, b in zip(first, second, strict=True):  # common random numbers
        assert {k: v for k, v in a.values.items() if k != "plant.mass"} == \
               {k: v for k, v in b.values.items() if k != "plant.mass"}
    for r in sweep.runs:
        k = r.values["plant.k"] / 2.98e-6  # relative to the FMU's default k
        assert 0.8 <= k <= 1.2
        assert -0.5 <= r.values["initial.x"] <= 0.5
        assert isinstance(r.values["sensor.seed"], int) and 0 <= r.values["sensor.seed"] <= 1000
        # every run is the base scenario with its overrides, as `quadcosim run --set` reads
        s = load(BASE, list(r.overrides))
        assert s.plant.mass == r.values["plant.mass"] and s.plant.k == r.values["plant.k"]
        assert s.simulation.stop_time == 10.0


def test_the_plan_is_reproducible_and_extends_without_moving_runs(tmp_path, fmu_path):
    spec = write_spec(tmp_path)
    a, b = load_spec(spec), load_spec(spec)
    assert [(r.key, r.values) for r in a.runs] == [(r.key, r.values) for r in b.runs]
    other = load_spec(spec, seed=6)
    assert not {r.key for r in a.runs} & {r.key for r in other.runs}
    more = load_spec(spec, samples=9)
    assert {r.key for r in a.runs} < {r.key for r in more.runs}
    # an added axis leaves the draws of the others where they were
    extra = write_spec(tmp_path, SMALL + '"initial.y" = {{ normal = [0.0, 0.1] }}\n',
                       name="extra.toml")
    for r, e in zip(a.runs, load_spec(extra).runs, strict=True):
        assert {k: e.values[k] for k in r.values} == r.values


def test_sampled_axes_follow_their_distributions(tmp_path, fmu_path):
    spec = write_spec(tmp_path, """
scenario = "{base}"
seed = 11
samples = 2000
[axes]
"initial.x" = {{ uniform = [-1.0, 1.0] }}
"initial.y" = {{ normal = [0.2, 0.3] }}
"plant.mass" = {{ uniform = [0.7, 1.3], relative = true }}
""")
    runs = load_spec(spec).runs
    x = [r.values["initial.x"] for r in runs]
    y = [r.values["initial.y"] for r in runs]
    m = [r.values["plant.mass"] for r in runs]
    assert stats.kstest(x, stats.uniform(-1, 2).cdf).pvalue > 1e-3
    assert stats.kstest(y, stats.norm(0.2, 0.3).cdf).pvalue > 1e-3
    assert stats.kstest(m, stats.uniform(0.7 * 0.52, 0.6 * 0.52).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(x, y)[0, 1]) < 0.1  # independent streams


def test_the_planned_overrides_are_each_values_own_text():
    """The axes' KEY=VALUE texts, made a column at a time (floats by csvblocks' fast
    repr), against toml_value of each run's value, one at a time: a run's key hashes
    these texts, so a different text would invalidate finished runs."""
    sweep = load_spec(ROOT / "scenarios" / "robustness.toml", samples=2000)
    n_fixed = len(sweep.runs[0].overrides) - len(sweep.runs[0].values)
    for run in sweep.runs:
        assert run.overrides[n_fixed:] == tuple(f"{k}={toml_value(v)}"
                                                for k, v in run.values.items())


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=False) | st.integers(-2**63, 2**63 - 1) | st.booleans()
       | st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=20))
def test_values_reach_the_scenario_exactly(v):
    key, back = parse_assignment(f"a.b={toml_value(v)}")
    assert key == "a.b" and type(back) is type(v) and (back == v)


@pytest.mark.parametrize("text, expected", [
    ('scenario = "{base}"\n[axes]\n"plant.mass" = {{ uniform = [0.4, 0.6] }}\n',
     "give samples = N"),
    ('scenario = "{base}"\nsamples = 3\n[axes]\n"plant.mass" = {{ values = [0.5] }}\n',
     "no axis is a distribution"),
    ('scenario = "{base}"\n[axes]\n"plant.mass" = {{ values = [0.5], uniform = [0, 1] }}\n',
     "exactly one of"),
    ('scenario = "{base}"\n[axes]\n"plant.mas" = {{ values = [0.5] }}\n',
     "unknown key 'plant.mas'"),
    ('scenario = "{base}"\n[axes]\n"sensor.seed" = {{ integers = [0, 9], relative = true }}\n',
     "relative = true needs numbers"),
    ('scenario = "{base}"\n[axes]\n"reference.trajectory.kind" = {{ values = [1.5], '
     'relative = true }}\n', "relative = true needs a nonzero number"),
    ('scenario = "{base}"\n[axes]\n"initial.z" = {{ values = [1.5], relative = true }}\n',
     "it has 0.0"),
    ('scenario = "{base}"\nseed = -1\nsamples = 2\n[axes]\n"initial.x" = '
     '{{ uniform = [0, 1] }}\n', "key 'seed'"),
    ('scenario = "{base}"\n[axes]\n"plant.mass" = {{ values = [0.5] }}\n[axes.plant]\n'
     'mass = {{ values = [0.6] }}\n', "gives 'plant.mass' twice"),
    ('scenario = "{base}"\n[axes]\n"plant.mass" = {{ valuez = [0.5] }}\n',
     "unknown key 'axes.plant.mass.valuez'"),
    ('scenario = "{base}"\n[axes]\n"plant.mass" = {{ values = [0.5, nan] }}\n',
     "finite"),
    ('scenario = "{base}"\n[axes]\n"initial.x" = {{ linspace = [0.0, 1.0, 30000000] }}\n',
     "30,000,000 runs planned"),
    ('scenario = "nowhere.toml"\n[axes]\n"plant.mass" = {{ values = [0.5] }}\n',
     "nowhere.toml: no such file"),
    ('scenario = "{base}"\n[axes]\n', "axes"),
    ('scenario = "{base}"\nsamplez = 3\n[axes]\n"plant.mass" = {{ values = [0.5] }}\n',
     "unknown key 'samplez'"),
    ('scenario = "{base}"\n[axes]\n"plant.mass" = {{ uniform = [0.6, 0.4] }}\nsamples = 2\n',
     "low must be <= high"),
    ('scenario = "{base}"\n[set]\n"plant.mass" = -1.0\n[axes]\n"initial.x" = '
     '{{ values = [0.0] }}\n', "plant.mass"),
    ('scenario = = 3', "not valid TOML"),
])
def test_bad_specs_name_the_problem(tmp_path, fmu_path, capsys, text, expected):
    """The command in this process, but for invalid TOML in a fresh interpreter."""
    spec = write_spec(tmp_path, text)
    with pytest.raises(SpecError) as e:
        load_spec(spec)
    assert expected in str(e.value), e.value.lines
    assert all(line.startswith(str(spec)) for line in e.value.lines)
    if expected == "not valid TOML":
        proc = cli("sweep", spec, "--out", tmp_path / "out", cwd=tmp_path)
    else:
        proc = cli_here(capsys, "sweep", spec, "--out", tmp_path / "out", cwd=tmp_path)
    assert proc.returncode == 2 and expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_more_bad_input_is_one_line(tmp_path, fmu_path, capsys):
    (tmp_path / "latin1.toml").write_bytes("name = 'caf\xe9'\n".encode("latin-1"))
    spec = write_spec(tmp_path, 'scenario = "latin1.toml"\n[axes]\n'
                      '"plant.mass" = {{ values = [0.5] }}\n')
    with pytest.raises(SpecError, match="latin1.toml: not UTF-8 text"):
        load_spec(spec)
    # the base is read within a scenario file's bounds (/dev/zero would fill the memory)
    (tmp_path / "huge.toml").write_text("# padding\n" * 200_000)
    spec = write_spec(tmp_path, 'scenario = "huge.toml"\n[axes]\n'
                      '"plant.mass" = {{ values = [0.5] }}\n', name="huge-spec.toml")
    with pytest.raises(SpecError, match="huge.toml: larger than 1,048,576 bytes"):
        load_spec(spec)
    grid = write_spec(tmp_path, 'scenario = "{base}"\n[axes]\n'
                      '"plant.mass" = {{ values = [0.5] }}\n', name="grid.toml")
    with pytest.raises(SpecError, match="no axis is sampled"):
        load_spec(grid, seed=3)
    (tmp_path / "a-file").write_text("")
    for args, expected in [
            (["--out", tmp_path / "a-file"], "cannot write the sweep here"),
            (["--scheduler", "not-an-address"], "--scheduler not-an-address"),
            (["--workers", "0"], "--workers must be >= 1"),
            (["--samples", "0"], "key 'samples'")]:
        proc = cli_here(capsys, "sweep",
                        grid if "--samples" not in args else write_spec(tmp_path), *args,
                        cwd=tmp_path)
        assert proc.returncode == 2 and expected in proc.stderr, (args, proc.stderr)
        assert "Traceback" not in proc.stderr


def test_the_shipped_study_is_a_valid_spec(fmu_path):
    sweep = load_spec(ROOT / "scenarios" / "robustness.toml")
    assert len(sweep.runs) == 500 and sweep.base_path.resolve() == BASE
    masses = [r.values["plant.mass"] / 0.52 for r in sweep.runs]
    ks = [r.values["plant.k"] / 2.98e-6 for r in sweep.runs]
    assert 0.7 <= min(masses) < 0.72 and 1.28 < max(masses) <= 1.3
    assert 0.8 <= min(ks) < 0.82 and 1.18 < max(ks) <= 1.2


# ---- backends ------------------------------------------------------------------------

def test_local_pool_writes_the_table_summary_and_plots(small):
    sweep, folder, out = small
    assert out.executed == 12 and out.reused == 0 and not out.interrupted
    t = table(folder).to_pydict()
    assert t["run"] == list(range(12))
    assert t["key"] == [r.key for r in sweep.runs]
    assert set(t["status"]) == {"completed"}
    s = json.loads((folder / "summary.json").read_text())
    assert s["done"] == s["planned"] == 12
    assert s["passed"] == sum(t["passed"])
    settle = [v for v in t["settle_time"] if v is not None]
    assert s["settle_time"]["settled"] == len(settle)
    if settle:
        assert s["settle_time"]["distribution"]["median"] == pytest.approx(np.median(settle))
    for name in ("success.png", "settle_time.png"):
        assert (folder / name).read_bytes()[:8] == PNG_MAGIC
    assert "small: 12 of 12 runs" in (folder / "summary.md").read_text()


def test_a_row_equals_the_run_its_command_reproduces(small, tmp_path):
    sweep, folder, out = small
    worst = out.summary["worst"][0]
    row = next(r for r in out.rows if r["run"] == worst["run"])
    cmd = shlex.split(worst["command"])
    assert cmd[:2] == ["quadcosim", "run"]
    proc = cli(*cmd[1:], "--out", tmp_path / "one",
               "--no-figures", "--no-progress", cwd=ROOT)
    assert proc.returncode in (0, 1), proc.stderr
    summary = json.loads((tmp_path / "one" / "summary.json").read_text())
    for key in ("final_error", "settle_time", "max_tracking_error", "steps"):
        assert summary[key] == row[key], key
    assert summary["peak"]["theta"] == row["max_abs_theta"]


def run_times(folder: Path) -> list[tuple[float, float]]:
    return [(r["wall_time"], r["cpu_time"]) for r in map(
        json.loads, (folder / "runs.jsonl").read_text().splitlines())]


def test_a_dask_cluster_gives_the_same_table(small, tmp_path):
    sweep, folder, _ = small
    with _cluster() as cluster:
        out = run_sweep(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address,
                        progress=False)
    assert out.executed == 12
    same_table(folder, tmp_path / "dask")
    # each record's processor time is its own run's, in a pool process and in a Dask
    # worker's task thread: more than none, never more than the run's elapsed time (a
    # clock read once, or the process's time with the worker's other threads, exceeds it)
    for where in (folder, tmp_path / "dask"):
        for wall, cpu in run_times(where):
            assert 0 < cpu <= wall + 1e-3, (where.name, wall, cpu)


def test_fmu_bytes_are_written_once_and_not_hashed_again(tmp_path, monkeypatch, fmu_path):
    import hashlib
    from types import SimpleNamespace

    from quadcosim.cosim.sweep import worker

    monkeypatch.setenv("QUADCOSIM_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(worker, "_FMU_FILES", {})
    monkeypatch.setattr(worker, "_LAST_FMU", None)
    hashed = []
    monkeypatch.setattr(worker, "hashlib", SimpleNamespace(
        sha256=lambda b: hashed.append(len(b)) or hashlib.sha256(b)))
    data = Path(fmu_path).read_bytes()
    first = worker._fmu_file(data)
    assert Path(first).read_bytes() == data
    assert worker._fmu_file(data) == first and len(hashed) == 1  # the same object
    assert worker._fmu_file(bytes(bytearray(data))) == first and len(hashed) == 2
    other = data + b"\0"
    assert worker._fmu_file(other) != first and Path(worker._fmu_file(other)).read_bytes() \
        == other
    assert worker._fmu_file(data) == first  # not the last one's file


def test_killing_a_dask_worker_mid_sweep(small, tmp_path):
    sweep, folder, _ = small
    from distributed import Client

    killed = []
    with _cluster() as cluster, Client(cluster.scheduler_address) as client:
        pids = list(client.run(os.getpid).values())

        def kill_one(rec):
            if not killed:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])

        out = run_sweep(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address,
                        progress=False, on_result=kill_one)
    assert killed
    assert out.executed == 12
    keys = jsonl_keys(tmp_path / "dask")
    assert sorted(keys) == sorted(r.key for r in sweep.runs)  # every run, once
    same_table(folder, tmp_path / "dask")


def test_losing_the_scheduler_keeps_what_is_done_and_stores_no_false_errors(small,
                                                                            tmp_path):
    """The scheduler process dies mid-sweep: the sweep stops with one error line, the runs
    done are kept, none of the lost ones is stored as a result, and a rerun on a new
    cluster completes the same table."""
    sweep, folder, _ = small
    started = []

    def cluster_processes():
        file = tmp_path / f"scheduler-{len(started)}.json"
        sched = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                                  "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(file)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        address = json.loads(file.read_text())["address"]
        work = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                 "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        started.extend([sched, work])
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        return sched, address

    try:
        sched, address = cluster_processes()

        def kill_scheduler(rec):
            if sched.poll() is None:
                sched.kill()

        with pytest.raises(SpecError) as e:
            run_sweep(sweep, tmp_path / "out", scheduler=address, progress=False,
                      figures=False, on_result=kill_scheduler)
        assert f"--scheduler {address}" in e.value.lines[0]
        assert "run the same command again" in e.value.lines[-1]
        kept = jsonl_keys(tmp_path / "out")
        assert 1 <= len(kept) < 12
        stored = [json.loads(line) for line in
                  (tmp_path / "out" / "runs.jsonl").read_text().splitlines()]
        assert all(r["metrics"]["status"] == "completed" for r in stored)

        _, address = cluster_processes()
        again = run_sweep(sweep, tmp_path / "out", scheduler=address, progress=False)
        assert again.executed == 12 - len(kept) and again.reused == len(kept)
        assert sorted(jsonl_keys(tmp_path / "out")) == sorted(r.key for r in sweep.runs)
        same_table(folder, tmp_path / "out")
    finally:
        for p in started:
            p.kill()
            p.wait(timeout=30)


def test_killing_a_local_worker_mid_sweep(small, tmp_path):
    sweep, folder, _ = small
    killed, logs = [], []

    def kill_one(rec):  # the process that ran the first run, busy with the next
        if not killed:
            os.kill(rec["pid"], signal.SIGKILL)
            killed.append(rec["pid"])

    out = run_sweep(sweep, tmp_path / "local", workers=2, progress=False,
                    on_result=kill_one, log=logs.append)
    assert killed and any("died" in m for m in logs), logs
    assert out.executed == 12
    assert sorted(jsonl_keys(tmp_path / "local")) == sorted(r.key for r in sweep.runs)
    same_table(folder, tmp_path / "local")


# ---- resuming ------------------------------------------------------------------------

def _sweep_midway(tmp_path, runs_done: int):
    """``quadcosim sweep`` of 30 runs started in a session of its own (so that a signal to
    the group reaches the sweep and its pool's processes, as a terminal's Ctrl-C does),
    once ``runs_done`` runs are done: the process, its output folder, its process group
    (the sweep, the fork server, workers) and the number of runs planned."""
    import psutil

    spec = write_spec(tmp_path, SMALL.replace("samples = 6", "samples = 30"))
    total = len(load_spec(spec).runs)
    out = tmp_path / "out"
    args = [sys.executable, "-m", "quadcosim.cli", "sweep", str(spec), "--out", str(out),
            "--workers", "2", "--no-progress", "--no-figures"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path, start_new_session=True)
    log = out / "runs.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and len(log.read_text().splitlines()) >= runs_done:
            break
        time.sleep(0.01)
    group = [p for p in psutil.process_iter(["pid"]) if _pgid(p.pid) == proc.pid]
    assert len(group) >= 3  # the sweep, the fork server, workers
    return proc, out, group, total, spec


def _stopped(proc, group, code: int, says: str) -> None:
    """The sweep ended with ``code`` and one message, and left no process behind."""
    import psutil

    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stdout + stderr
    assert says in stderr and "Traceback" not in stderr, stderr
    gone, alive = psutil.wait_procs(group, timeout=10)
    assert not alive, f"left behind: {alive}"


def test_an_interrupted_sweep_resumes_without_redoing_runs(fmu_path, tmp_path):
    """SIGINT (Ctrl-C) to ``quadcosim sweep`` midway, then the same command again."""
    proc, out, group, total, spec = _sweep_midway(tmp_path, 5)
    os.killpg(proc.pid, signal.SIGINT)
    _stopped(proc, group, 130, "interrupted")
    first = jsonl_keys(out)
    assert 5 <= len(first) < total
    assert len(table(out)) == len(first)  # the table of what was done is written

    again = cli("sweep", spec, "--out", out, "--workers", "2", "--no-progress",
                "--no-figures", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert f"{total - len(first)} runs done, {len(first)} found done" in again.stdout
    keys = jsonl_keys(out)
    assert keys[:len(first)] == first and len(keys) == len(set(keys)) == total

    whole = run_sweep(load_spec(spec), tmp_path / "whole", workers=2, progress=False,
                      figures=False)
    assert whole.executed == total
    same_table(tmp_path / "whole", out)


def _pgid(pid: int) -> int | None:
    try:
        return os.getpgid(pid)
    except OSError:
        return None


def test_sigterm_to_the_sweep_alone_stops_its_pool_and_keeps_what_is_done(fmu_path,
                                                                           tmp_path):
    """SIGTERM to the sweep's process only (as a process manager or a CI timeout sends
    it): its workers and fork server do not outlive it, the runs done and their table are
    kept, and it ends with 128 + SIGTERM and one line saying so."""
    proc, out, group, total, _ = _sweep_midway(tmp_path, 3)
    proc.send_signal(signal.SIGTERM)
    _stopped(proc, group, 128 + signal.SIGTERM, "stopped by SIGTERM")
    done = jsonl_keys(out)
    assert 3 <= len(done) < total
    assert len(table(out)) == len(done)


def test_ctrl_c_between_a_lines_writing_and_its_noting_keeps_file_and_table_one(
        small, tmp_path, monkeypatch):
    """Ctrl-C can fall between the store's writing of a run's line and its noting of it
    (one bytecode apart): the table written then has what the file has, no fewer."""
    from quadcosim.cosim.sweep import SweepInterrupted
    from quadcosim.cosim.sweep import store as store_module

    sweep, _, _ = small
    kept, calls = store_module._kept, []

    def interrupted_on_the_third(rec):  # called by Store.add once the line is written
        calls.append(rec["key"])
        if len(calls) == 3:
            raise KeyboardInterrupt
        return kept(rec)

    monkeypatch.setattr(store_module, "_kept", interrupted_on_the_third)
    out = tmp_path / "out"
    with pytest.raises(SweepInterrupted) as e:
        run_sweep(sweep, out, workers=1, progress=False, figures=False)
    assert len(jsonl_keys(out)) == 3
    assert len(e.value.output.rows) == len(table(out)) == 3


def test_a_torn_last_line_is_redone_once(small, tmp_path):
    sweep, folder, _ = small
    import shutil

    out = tmp_path / "out"
    shutil.copytree(folder, out)
    lines = (out / "runs.jsonl").read_text().splitlines(keepends=True)
    (out / "runs.jsonl").write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    logs = []
    again = run_sweep(sweep, out, workers=1, progress=False, figures=False, log=logs.append)
    assert again.executed == 1 and again.reused == 11
    assert any("unreadable" in m for m in logs)
    same_table(folder, out)
    logs.clear()  # the redone run's line stands on its own: nothing torn, nothing redone
    third = run_sweep(sweep, out, workers=1, progress=False, figures=False, log=logs.append)
    assert third.executed == 0 and not logs
    assert sorted(jsonl_keys(out)) == sorted(r.key for r in sweep.runs)


def test_a_folder_takes_one_sweep_at_a_time(tmp_path):
    store = Store(tmp_path)
    try:
        with pytest.raises(SpecError, match="another sweep"):
            Store(tmp_path)
    finally:
        store.close()
    Store(tmp_path).close()  # free again


# ---- failures and verdicts -----------------------------------------------------------

def test_failures_are_rows_with_their_error(tmp_path, fmu_path):
    spec = write_spec(tmp_path, """
scenario = "{base}"
[set]
"simulation.stop_time" = 5.0
"initial.z" = 1.0
"controller.modes.roll" = "manual"
"controller.manual.roll" = 2.0
[axes]
"plant.Ixx" = {{ values = [6.228e-3, 1e-9, -1.0] }}
""")
    out = run_sweep(load_spec(spec), tmp_path / "out", workers=2, progress=False)
    rows = {r["plant.Ixx"]: r for r in out.rows}
    assert rows[6.228e-3]["status"] == "completed" and not rows[6.228e-3]["error"]
    diverged = rows[1e-9]
    assert diverged["status"] == "failed" and not diverged["passed"]
    assert "unit 'plant' failed" in diverged["error"]
    assert diverged["t_end"] < 5.0
    invalid = rows[-1.0]
    assert invalid["status"] == "error" and invalid["error"].startswith("invalid: ")
    assert "plant.Ixx" in invalid["error"] and invalid["final_error"] is None
    s = out.summary
    assert (s["errors"], s["unit_failures"]) == (1, 1)
    assert [w["run"] for w in s["worst"][:2]] == [2, 1]  # errors first, then failures


def test_the_expected_success_rate_gates_the_exit_code(tmp_path, fmu_path):
    text = """
scenario = "{base}"
[axes]
"plant.mass" = {{ values = [0.52, 0.9] }}
[expect]
success_rate = {rate}
"""
    bad = cli("sweep", write_spec(tmp_path, text, rate=0.9), "--out", tmp_path / "a",
              "--workers", "2", "--no-progress", "--no-figures", cwd=tmp_path)
    assert bad.returncode == 1, bad.stdout + bad.stderr
    assert "success rate 0.500 is below the expected 0.9" in bad.stderr
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["meets_expectation"] is False and s["worst"][0]["values"] == {"plant.mass": 0.9}
    assert "final position error [m]" in s["worst"][0]["checks_failed"]
    ok = cli("sweep", write_spec(tmp_path, text, rate=0.5, name="ok.toml"), "--out",
             tmp_path / "b", "--workers", "2", "--no-progress", "--no-figures", cwd=tmp_path)
    assert ok.returncode == 0, ok.stdout + ok.stderr


# ---- physics -------------------------------------------------------------------------

def test_the_altitude_settles_at_the_static_offset_of_24_25(tmp_path, fmu_path):
    """No integral action in (24)-(25): at rest u = m g / (k_p / k) must come from
    r1 = -a_z2 (z - z_d) + m g, so z - z_d = -(m_p k / k_p - m) g / a_z2 for a plant of
    mass m_p and motor constant k_p against the model's m, k."""
    spec = write_spec(tmp_path, """
scenario = "{base}"
[set]
"simulation.stop_time" = 40.0
[axes]
"plant.mass" = {{ values = [0.7, 1.0, 1.3], relative = true }}
"plant.k" = {{ values = [0.8, 1.0, 1.2], relative = true }}
""")
    out = run_sweep(load_spec(spec), tmp_path / "out", workers=2, progress=False,
                    figures=False)
    base = load(BASE)
    m, k, g = base.controller.mass, base.controller.k, base.controller.g
    a_z2 = base.controller.a_z2
    assert len(out.rows) == 9
    for r in out.rows:
        dz = (r["plant.mass"] * k / r["plant.k"] - m) * g / a_z2
        assert r["max_tracking_error"] < 2e-3  # horizontally at the setpoint
        assert r["final_error"] == pytest.approx(abs(dz), abs=2e-3), r


def test_the_response_to_small_noise_scales_with_the_noise(tmp_path, fmu_path):
    """Hovering at the setpoint, the loop is linear for small deviations (no saturation
    is reached), and the same seed gives the same noise sequence scaled by its standard
    deviation: doubling the attitude noise doubles every deviation it causes."""
    spec = write_spec(tmp_path, """
scenario = "{base}"
[set]
"initial.x" = 0.0
"initial.y" = 0.0
"initial.z" = 1.0
"initial.psi" = 0.0
"sensor.seed" = 3
[axes]
"sensor.noise_angle" = {{ values = [1e-4, 2e-4, 4e-4] }}
""")
    rows = run_sweep(load_spec(spec), tmp_path / "out", workers=2, progress=False,
                     figures=False).rows
    assert [r["sensor.noise_angle"] for r in rows] == [1e-4, 2e-4, 4e-4]
    for key in ("max_tracking_error", "max_abs_theta", "max_abs_phi", "max_abs_tau_theta",
                "max_abs_tau_phi"):
        a, b, c = (r[key] for r in rows)
        assert a > 0 and b / a == pytest.approx(2, rel=2e-3) and c / a == \
            pytest.approx(4, rel=4e-3), (key, a, b, c)


def test_the_progress_bar_counts_runs_and_failures(tmp_path, fmu_path, capsys):
    spec = write_spec(tmp_path, """
scenario = "{base}"
[set]
"simulation.stop_time" = 2.0
[axes]
"plant.mass" = {{ values = [0.52, 0.6, -1.0] }}
""")
    run_sweep(load_spec(spec), tmp_path / "out", workers=1, progress=True, figures=False)
    err = capsys.readouterr().err
    # 2 s flights cannot settle by 20 s, and a mass of -1 kg is no plant: all three fail
    assert "3/3" in err and "run/s" in err and "failed=3" in err, err


def test_an_unreachable_scheduler_is_one_error_line(tmp_path, fmu_path, monkeypatch, capsys):
    """The command in this process (``cli.main``), the connection given 0.5 s, not 10 s."""
    import socket

    from quadcosim.cli import main
    from quadcosim.cosim.sweep import backends

    with socket.socket() as s:  # a loopback port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(backends, "CONNECT_TIMEOUT", 0.5)
    monkeypatch.chdir(tmp_path)
    rc = main(["sweep", str(write_spec(tmp_path)), "--scheduler", f"tcp://127.0.0.1:{port}",
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot connect" in err, err
    assert "Traceback" not in err


def test_gusts_sampled_by_index(tmp_path, fmu_path):
    """An axis on an element of the base's gust list: the sampled force is the one flown,
    and a stronger push along x carries the vehicle farther."""
    spec = write_spec(tmp_path, """
scenario = "{gust}"
seed = 2
samples = 4
[set]
"simulation.stop_time" = 16.0
[axes]
"disturbance.gusts.0.force.0" = {{ uniform = [0.5, 1.5], relative = true }}
""", gust=(ROOT / "scenarios" / "gust.toml").as_posix())
    sweep = load_spec(spec)
    forces = [r.values["disturbance.gusts.0.force.0"] for r in sweep.runs]
    assert all(0.075 <= f <= 0.225 for f in forces)  # 0.15 N times 0.5 .. 1.5
    assert load(ROOT / "scenarios" / "gust.toml",
                list(sweep.runs[0].overrides)).disturbance.gusts[0].force[0] == forces[0]
    rows = run_sweep(sweep, tmp_path / "out", workers=2, progress=False, figures=False).rows
    by_force = sorted((r["disturbance.gusts.0.force.0"], r["max_tracking_error"])
                      for r in rows)
    pushed = [e for _, e in by_force]
    assert pushed == sorted(pushed) and pushed[0] > 0.1


def test_the_run_key_hashes_the_code_that_computes_a_run_and_no_other():
    """The key's code digest covers the run's code (the co-simulation, the plant handle,
    the worker's metrics) and not the planning, backends, store, report or figures: a
    change to those keeps the runs already done."""
    import hashlib

    from quadcosim import __version__
    from quadcosim.cosim import sweep as sw

    pkg = ROOT
    expected = {pkg / "fmu" / "plant.py", pkg / "cosim" / "run.py",
                pkg / "cosim" / "controller.py", pkg / "cosim" / "units.py",
                pkg / "cosim" / "master.py", pkg / "cosim" / "scenario.py",
                pkg / "cosim" / "sweep" / "worker.py", pkg / "fmu" / "c" / "exchange.c"}
    files = {f.resolve() for f in sw.spec.run_files()}
    assert expected <= files
    for name in ("plots.py", "analysis.py", "sweep/report.py", "sweep/store.py",
                 "sweep/backends.py", "sweep/spec.py", "sweep/__init__.py"):
        assert pkg / "cosim" / name not in files, name
    h = hashlib.sha256(__version__.encode())
    for name in sw.RUN_MODULES:
        rel = name.removeprefix("quadcosim.").split(".")
        h.update(name.encode() + b"\0" + (pkg.joinpath(*rel[:-1]) / f"{rel[-1]}.py").read_bytes())
    h.update(b"exchange.c\0" + (pkg / "fmu" / "c" / "exchange.c").read_bytes())
    assert sw.code_digest() == h.hexdigest()


def test_raising_samples_keeps_every_earlier_draw_of_every_kind(tmp_path, fmu_path):
    """Each axis draws its samples from one stream in one call: the first n draws do not
    depend on how many follow (odd counts too: integers come two from one 64-bit word)."""
    text = """
scenario = "{base}"
seed = 3
samples = {n}
[axes]
"initial.x" = {{ uniform = [-1.0, 1.0] }}
"initial.y" = {{ normal = [0.0, 0.2] }}
"sensor.seed" = {{ integers = [0, 7] }}
"plant.mass" = {{ values = [0.5, 0.55] }}
"""
    few = load_spec(write_spec(tmp_path, text, name="few.toml", n=7))
    many = load_spec(write_spec(tmp_path, text, name="many.toml", n=1001))
    for g in range(2):  # each grid point sees the same first 7 samples
        a = few.runs[7 * g:7 * g + 7]
        b = many.runs[1001 * g:1001 * g + 7]
        assert [(r.key, r.values) for r in a] == [(r.key, r.values) for r in b]
    assert len({r.values["sensor.seed"] for r in many.runs}) == 8  # every integer drawn


SHORT = """
name = "short"
scenario = "{base}"
seed = 9
samples = 48

[set]
"simulation.stop_time" = 1.0

[axes]
"initial.x" = {{ uniform = [-0.5, 0.5] }}
"sensor.noise_angle" = {{ uniform = [0.0, 0.001] }}
"sensor.seed" = {{ integers = [0, 1000] }}
"""


def test_dask_tasks_carry_chunks_of_runs_and_survive_a_dead_worker(tmp_path, fmu_path,
                                                                    monkeypatch):
    """Once a run's time is known the Dask tasks carry several runs; a worker killed with
    chunks in flight loses nothing: every run once, the local pool's table."""
    from distributed import Client

    from quadcosim.cosim.sweep import backends

    sweep = load_spec(write_spec(tmp_path, SHORT))
    run_sweep(sweep, tmp_path / "local", workers=2, progress=False, figures=False)
    sizes = []
    real = backends.chunk_size

    def recorded(*args):
        sizes.append(real(*args))
        return sizes[-1]

    monkeypatch.setattr(backends, "chunk_size", recorded)
    killed = []
    with _cluster() as cluster, Client(cluster.scheduler_address) as client:
        pids = list(client.run(os.getpid).values())

        def kill_one(rec):
            if sizes and max(sizes) > 1 and not killed:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])

        out = run_sweep(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address,
                        progress=False, figures=False, on_result=kill_one)
    assert max(sizes) > 1 and killed
    assert out.executed == 48
    assert sorted(jsonl_keys(tmp_path / "dask")) == sorted(r.key for r in sweep.runs)
    same_table(tmp_path / "local", tmp_path / "dask")


def test_local_tasks_carry_chunks_of_runs_and_survive_a_dead_worker(tmp_path, fmu_path,
                                                                    monkeypatch):
    """The local pool's tasks carry several runs once a run's time is known; a worker
    killed with chunks in flight loses nothing: every run once, and the table of a sweep
    of one run per task."""
    from quadcosim.cosim.sweep import backends

    sweep = load_spec(write_spec(tmp_path, SHORT))
    real = backends.chunk_size
    monkeypatch.setattr(backends, "chunk_size", lambda *args: 1)
    run_sweep(sweep, tmp_path / "single", workers=2, progress=False, figures=False)
    sizes = []

    def recorded(*args):
        sizes.append(real(*args))
        return sizes[-1]

    monkeypatch.setattr(backends, "chunk_size", recorded)
    killed, logs = [], []

    def kill_one(rec):  # its process is busy with the rest of a chunk, or the next one
        if sizes and max(sizes) > 1 and not killed:
            os.kill(rec["pid"], signal.SIGKILL)
            killed.append(rec["pid"])

    out = run_sweep(sweep, tmp_path / "chunks", workers=2, progress=False, figures=False,
                    on_result=kill_one, log=logs.append)
    assert max(sizes) > 1 and killed and any("died" in m for m in logs), (sizes, logs)
    assert out.executed == 48
    assert sorted(jsonl_keys(tmp_path / "chunks")) == sorted(r.key for r in sweep.runs)
    same_table(tmp_path / "single", tmp_path / "chunks")


def test_a_chunk_travels_as_one_pickle_that_dask_does_not_walk(tmp_path, fmu_path):
    """A Dask task's chunk of overrides and its results are one pickle each: a worker
    sends a result wrapped for serialization (as ``Worker.get_data`` does), and Dask then
    sends a list item by item (a header, a pickle and a compression attempt for each
    result); it also walks a task's arguments item by item looking for futures. The
    results are execute()'s for each overrides, in order."""
    from distributed.protocol import serialize, to_serialize

    from quadcosim.cosim.sweep.worker import execute, execute_chunk, pack, unpack

    sweep = load_spec(write_spec(tmp_path, SHORT))
    context = {"base_text": sweep.base_text, "base_source": str(sweep.base_path),
               "fmu": str(fmu_path)}
    overrides = [r.overrides for r in sweep.runs[:3]]
    data = execute_chunk(pack(overrides), context)
    header, frames = serialize(to_serialize(data))
    assert not header.get("is-collection") and len(frames) == 1
    header, frames = serialize(to_serialize([execute(overrides[0], context)] * 3))
    assert header.get("is-collection") and len(frames) == 3  # a list of results
    results = unpack(data)
    assert [r["metrics"] for r in results] == [execute(o, context)["metrics"]
                                               for o in overrides]


def test_the_chunk_size_follows_the_run_time():
    from quadcosim.cosim.sweep.backends import TASK_SECONDS, chunk_size

    assert chunk_size(TASK_SECONDS / 10, 10_000, 2) == 10  # about TASK_SECONDS a task
    assert chunk_size(TASK_SECONDS * 3, 10_000, 2) == 1  # long runs: one a task
    assert chunk_size(TASK_SECONDS / 100, 200, 2) == 50  # the tail spreads over workers
    assert chunk_size(TASK_SECONDS / 100, 40, 2) == 12  # down to an eighth of a task
    assert chunk_size(TASK_SECONDS / 100, 20, 2) == 20  # leaving no less than that
    assert chunk_size(TASK_SECONDS / 100, 24, 2) == 12  # 12 left: as many as the least
    assert chunk_size(TASK_SECONDS / 100, 23, 2) == 23
    assert chunk_size(TASK_SECONDS / 100, 5, 2) == 5  # never more than remain
    assert chunk_size(TASK_SECONDS / 5, 3, 4) == 1  # long runs at the end: one a task
    assert chunk_size(0.01, 10_000, 2, seconds=0.1) == 10  # the local pool's


def test_the_chunk_size_follows_the_latest_runs_times():
    """The runs got ten times faster: the next chunk is sized from the latest RECENT_RUNS
    times, not from the median of all of them (which sorting every time so far for each
    task would also make slow)."""
    from quadcosim.cosim.sweep.backends import (
        RECENT_RUNS,
        TASK_SECONDS,
        _recent_times,
        _take_chunk,
        chunk_size,
    )

    times = _recent_times()
    times.extend([TASK_SECONDS / 10] * RECENT_RUNS)
    times.extend([TASK_SECONDS / 100] * RECENT_RUNS)
    queue = list(range(10_000))
    chunk = _take_chunk(queue, times, 2, 10_000, TASK_SECONDS)
    assert len(chunk) == chunk_size(TASK_SECONDS / 100, 10_000, 2) == 100


def test_a_sweep_tail_is_not_a_run_per_task():
    """The tasks of the study's 500 runs (12 ms each) on two workers, as the backends take
    them (two tasks per worker in flight; a task done, the next one taken): one run per
    task until two runs have their time, chunks of about TASK_SECONDS, then a tail that
    halves the remaining runs per worker down to an eighth of a chunk, not one-run
    tasks, and no smaller task after it."""
    from quadcosim.cosim.sweep.backends import TASK_SECONDS, _take_chunk

    queue, times, sizes, inflight = list(range(500)), [], [], []
    while queue or inflight:
        while queue and len(inflight) < 4:
            inflight.append(_take_chunk(queue, times, 2, 500, TASK_SECONDS))
            sizes.append(len(inflight[-1]))
        times += [0.012] * len(inflight.pop(0))
    assert sum(sizes) == 500
    assert len(sizes) <= 18, sizes
    chunks = [n for n in sizes if n > 1]
    probes = len(sizes) - len(chunks)
    assert sizes[:probes] == [1] * probes and probes <= 5, sizes
    assert chunks[:-1] == sorted(chunks[:-1], reverse=True), sizes
    assert min(chunks) >= int(TASK_SECONDS / 0.012) // 8, sizes


def test_the_table_written_in_batches_is_the_table(small, tmp_path, monkeypatch):
    from quadcosim.cosim.sweep import store, write_table

    sweep, folder, out = small
    monkeypatch.setattr(store, "BATCH_ROWS", 5)  # 12 rows: batches of 5, 5, 2
    write_table(sweep, out.rows, tmp_path)
    same_table(folder, tmp_path)
    assert pq.ParquetFile(tmp_path / "runs.parquet").metadata.num_row_groups == 3


def test_the_run_and_sweep_modules_load_no_heavy_library():
    """matplotlib, Dask, pyarrow, python-control, tqdm: loaded where used, not on import
    (`quadcosim run` and `verify` start fast)."""
    code = ("import sys, quadcosim.cli, quadcosim.cosim.run, quadcosim.cosim.sweep; "
            "print(sorted(m for m in ('matplotlib', 'distributed', 'dask', 'pyarrow', "
            "'control', 'tqdm', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
