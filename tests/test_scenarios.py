"""The shipped scenarios as a CI gate (``quadcosim verify``), the criteria that catch a
broken scenario, the one-line-per-problem errors of bad scenario files, and the files of a
run (``quadcosim run``).

Most runs go through the Python API; the CLI (``python -m quadcosim.cli``) is used where
its exit codes, stdout and stderr are the point.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree as ET

import pytest

from quadcosim.cosim.run import run_scenario
from quadcosim.cosim.scenario import ScenarioError, load, parse_assignment
from quadcosim.cosim.sweep import is_sweep_spec
from quadcosim.cosim.verify import evaluate

from helpers import GC_PROBE, cli_here

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
SCENARIO_FILES = sorted(p for p in SCENARIOS.glob("*.toml") if not is_sweep_spec(p))
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SUMMARY_LINE = re.compile(r"^(\d+) passed, (\d+) failed$", re.M)


def cli(*args, cwd: Path) -> subprocess.CompletedProcess:
    """``quadcosim ARGS`` in a fresh interpreter (the FMU cache comes from conftest's
    environment)."""
    return subprocess.run([sys.executable, "-m", "quadcosim.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=120, cwd=cwd)




def no_traceback(proc: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stdout + proc.stderr


def read_csv(path: Path) -> tuple[list[str], list[list[float]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [[float(v) for v in row] for row in rows[1:]]


# ---- the gate ------------------------------------------------------------------------

def test_the_scenarios_are_shipped():
    assert {p.stem for p in SCENARIO_FILES} == {
        "hover", "tracking", "paper-gains", "gust", "uncertain-mass", "noisy-sensor",
        "manual-yaw", "robust-hover", "throw", "far", "mission"}
    for p in SCENARIO_FILES:
        assert load(p).expect is not None, f"{p.name} has no [expect] table"


def test_verify_passes_and_writes_junit(tmp_path, fmu_path):
    junit = tmp_path / "results" / "verify.xml"
    proc = cli("verify", SCENARIOS, "--junit", junit, cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = SUMMARY_LINE.search(proc.stdout)
    assert m, proc.stdout
    n_passed, n_failed = int(m[1]), int(m[2])
    assert n_failed == 0 and n_passed > 0
    assert proc.stdout.rstrip().endswith(f"{n_passed} passed, 0 failed")
    lines = proc.stdout.splitlines()
    assert sum(ln.startswith("PASS  ") for ln in lines) == n_passed
    assert not any(ln.startswith("FAIL") for ln in lines)

    root = ET.parse(junit).getroot()
    assert root.tag == "testsuites"
    suites = root.findall("testsuite")
    assert sorted(s.get("name") for s in suites) == sorted(load(p).name
                                                           for p in SCENARIO_FILES)
    total = 0
    for s in suites:
        cases = s.findall("testcase")
        assert s.get("failures") == "0" and s.get("errors") == "0", s.attrib
        assert int(s.get("tests")) == len(cases) > 0
        assert float(s.get("time")) >= 0
        assert all(c.get("classname") == f"scenario.{s.get('name')}" for c in cases)
        total += len(cases)
    assert total == n_passed
    assert root.find(".//failure") is None


# ---- each scenario's criteria catch a broken variant ---------------------------------

GUST_X4 = ("disturbance.gusts=[{start = 10.0, duration = 2.0, force = [0.6, 0.0, 0.0], "
           "rise = 0.5}]")
SLOW_NU = ["controller.M_theta3=0.001", "controller.M_theta4=0.0005",
           "controller.M_phi3=0.001", "controller.M_phi4=0.0005"]

#: scenario -> (overrides that break it, the criterion they break, other checks that then
#: fail too); no other check may fail
BROKEN = {
    # a double pole at s = -0.024 instead of -2: not within 2 cm of 0.3 m after 15 s
    "hover": (["controller.a_z2=0.05"], "settle time (within 0.02 m, 0.01 rad) [s]", set()),
    # one turn in 8 s instead of 30 s: the lag behind the circle grows far above 8 cm
    "tracking": (["reference.trajectory.period=8"], "tracking error after 15 s [m]", set()),
    # the two inner saturations 200 times narrower: x and y converge too slowly
    "paper-gains": (SLOW_NU, "tracking error after 20 s [m]", set()),
    # a gust four times as strong pushes the vehicle about 3 m away instead of 0.6 m
    "gust": ([GUST_X4], "tracking error after 0 s [m]", set()),
    # 44 percent heavier than the model: the altitude offset dm g / a_z2 exceeds 15 cm
    "uncertain-mass": (["plant.mass=0.75"], "final position error [m]", set()),
    # 1 cm of position noise instead of 2 mm: the hover wanders by more than 3 cm
    "noisy-sensor": (["sensor.noise_position=0.01"], "tracking error after 15 s [m]", set()),
    # 73 percent heavier than the model: the static altitude offset (0.9 - 0.52) g / a_z2
    # = 0.93 m leaves the 0.85 m band
    "robust-hover": (["plant.mass=0.9"], "final position error [m]",
                     {"settle time (within 0.02 m horizontally, 0.85 m in z, 0.01 rad) [s]"}),
    # motors twice as slow (40 ms): the law's torque reaches the rate later than the
    # double integrator of (23) allows, so phase 1 of pitch outlasts its derived bound
    "throw": (["plant.tau_motor=0.04"], "T1 of theta: |theta_dot| <= 1 reached [s]",
              {"settle time (within 0.02 m, 0.01 rad) [s]"}),
    # the outer level half as wide: the approach at g M4 is half as fast
    "far": (["controller.M_theta4=0.05", "controller.M_phi4=0.05"],
            "settle time (within 0.02 m, 0.01 rad) [s]", set()),
    # a yaw loop 40 times softer: psi is not back within 0.01 rad by t = 22 s
    "manual-yaw": (["controller.a_psi2=0.1"], "settle time (within 0.02 m, 0.01 rad) [s]",
                   set()),
    # the second waypoint 30 m away: not reached before the return (at 0.5 m/s), which
    # then cannot bring the vehicle home and land by the end
    "mission": (["mission.items.1.x=30"], "mission items reached in order",
                {"last mission item reached at [s]", "landed and disarmed at home [m]"}),
}


def failing(path: Path, overrides: list[str], fmu) -> tuple[list[str], list[str]]:
    scenario = load(path, overrides=overrides)
    out = run_scenario(scenario, progress=False, figures=False, fmu=fmu)
    checks = evaluate(scenario, out.summary)
    assert checks, f"{path.name}: no checks"
    return [c.name for c in checks if not c.passed], [c.name for c in checks]


def test_every_scenario_has_a_breaking_override():
    assert set(BROKEN) == {p.stem for p in SCENARIO_FILES}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_an_override_breaks_the_scenario_on_the_right_criterion(name, fmu_path):
    overrides, criterion, also = BROKEN[name]
    path = SCENARIOS / f"{name}.toml"
    failed, names = failing(path, [], fmu_path)
    assert failed == [], f"{name} fails as shipped: {failed}"
    assert criterion in names  # ... and passes
    failed, _ = failing(path, overrides, fmu_path)
    assert failed, f"{name} with {overrides} still passes"
    assert criterion in failed
    assert set(failed) == {criterion} | also, f"{name} with {overrides}: failed {failed}"


def test_manual_yaw_checks_that_the_pilot_turned_the_vehicle(fmu_path):
    """With yaw left automatic the pilot's input does nothing: psi stays at psi_d and the
    turn that tau~_psi = +-0.05 for 2.5 s each predicts (0.3125 rad) is not reached."""
    failed, _ = failing(SCENARIOS / "manual-yaw.toml", ["controller.modes.yaw=auto"],
                        fmu_path)
    assert failed == ["max |psi| reached [rad]"]


def test_verify_of_a_broken_scenario_exits_1_with_a_fail_line(tmp_path, fmu_path):
    junit = tmp_path / "verify.xml"
    proc = cli("verify", SCENARIOS / "hover.toml", "--set", "controller.a_z2=0.05",
               "--junit", junit, cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    fails = [ln for ln in proc.stdout.splitlines() if ln.startswith("FAIL")]
    assert len(fails) == 1, proc.stdout
    assert re.match(r"FAIL  hover  settle time \(within 0\.02 m, 0\.01 rad\) \[s\]\s+<= 15\s+"
                    r"never$", fails[0]), fails[0]
    assert re.search(r"^\d+ passed, 1 failed$", proc.stdout, re.M), proc.stdout
    suite = ET.parse(junit).getroot().find("testsuite")
    assert suite.get("name") == "hover" and suite.get("failures") == "1"
    (failure,) = suite.findall("testcase/failure")
    assert failure.get("message") == "expected <= 15, got never"


# ---- bad scenario files --------------------------------------------------------------

#: file contents -> a pattern per stderr line (after "quadcosim: FILE: "), in any order
BAD_FILES = {
    "unknown-top-level-key": ('name = "x"\ncolour = "red"\n',
                              [r"unknown key 'colour'"]),
    "unknown-nested-key": ("[controller]\na_z3 = 1.0\n",
                           [r"unknown key 'controller\.a_z3'"]),
    "wrong-type": ('[simulation]\nstop_time = "long"\n',
                   [r"key 'simulation\.stop_time': Input should be a valid number.* "
                    r"\(got 'long'\)"]),
    # stop_time belongs to [simulation]: at the top level it is an unknown key
    "stop-time-at-top-level": ('stop_time = "long"\n', [r"unknown key 'stop_time'"]),
    "negative-mass": ("[plant]\nmass = -1\n",
                      [r"key 'plant\.mass': Input should be greater than 0 \(got -1\)"]),
    "broken-M-inequality": ("[controller]\nM_phi1 = 1\nM_phi2 = 1\n",
                            [r"key 'controller.M_phi1': M_phi1 = 1 must be >= 2 M_phi2 = 2, "
                             r"\(42\)"]),
    "invalid-toml": ("[controller\na_z1 = 1\n", [r"not valid TOML: .*\(at line 1, column \d+\)"]),
    "two-problems": ("[plant]\nmass = -1\n\n[controller]\na_z3 = 1.0\n",
                     [r"key 'plant\.mass': Input should be greater than 0 \(got -1\)",
                      r"unknown key 'controller\.a_z3'"]),
    "missing-file": (None, [r"no such file"]),
}


def check_lines(stderr: str, path: Path, patterns: list[str]) -> None:
    lines = stderr.splitlines()
    assert len(lines) == len(patterns), stderr
    prefix = f"quadcosim: {path}: "
    rests = []
    for line in lines:
        assert line.startswith(prefix), line
        rests.append(line.removeprefix(prefix))
    for pat in patterns:
        matching = [r for r in rests if re.fullmatch(pat, r)]
        assert len(matching) == 1, f"{pat!r} in {rests}"


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_scenario_file_api(tmp_path, case):
    text, patterns = BAD_FILES[case]
    path = tmp_path / f"{case}.toml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load(path)
    check_lines("\n".join(f"quadcosim: {ln}" for ln in e.value.lines), path, patterns)


@pytest.mark.parametrize("command", ["run", "verify"])
@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_scenario_file_exits_2(tmp_path, capsys, case, command):
    """In this process, but for one case of each command in a fresh interpreter."""
    text, patterns = BAD_FILES[case]
    path = tmp_path / f"{case}.toml"
    if text is not None:
        path.write_text(text)
    out = tmp_path / "out"
    extra = ["--out", out, "--no-figures", "--no-progress"] if command == "run" else []
    if case == "invalid-toml":
        proc = cli(command, path, *extra, cwd=tmp_path)
    else:
        proc = cli_here(capsys, command, path, *extra, cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stdout == ""
    check_lines(proc.stderr, path, patterns)
    assert not out.exists()


def test_verify_checks_every_file_before_running_any(tmp_path):
    """One bad file in a folder: exit 2, every problem listed, no scenario run."""
    (tmp_path / "a-hover.toml").write_text((SCENARIOS / "hover.toml").read_text())
    bad = tmp_path / "b-bad.toml"
    bad.write_text(BAD_FILES["two-problems"][0])
    junit = tmp_path / "verify.xml"
    proc = cli("verify", tmp_path, "--junit", junit, cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 2
    assert proc.stdout == ""
    check_lines(proc.stderr, bad, BAD_FILES["two-problems"][1])
    assert not junit.exists()


@pytest.mark.parametrize("assignment, message", [
    # the parser's own check names the command
    ("controller.a_z1", r"--set 'controller\.a_z1': expected KEY=VALUE, e\.g\. .*"),
    ("name.x=1", r"--set name\.x: 'name' is not a table"),
    # hover has no gusts: the index makes a table, which is no list of gusts
    ("disturbance.gusts.0.force.0=1", r".*hover\.toml: key 'disturbance\.gusts': Input should "
     r"be a valid list"),
    ("script.0.time=1", r".*hover\.toml: key 'script': Input should be a valid list.*"),
])
def test_bad_set_exits_2(tmp_path, capsys, assignment, message):
    proc = cli_here(capsys, "run", SCENARIOS / "hover.toml", "--set", assignment, "--out",
                    tmp_path / "o", cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 2
    assert re.fullmatch(f"quadcosim( run)?: {message}\n", proc.stderr), proc.stderr


def test_set_values_are_toml_or_bare_strings():
    assert parse_assignment("controller.a_z1=2.5") == ("controller.a_z1", 2.5)
    assert parse_assignment(" plant.substeps = 10 ") == ("plant.substeps", 10)
    assert parse_assignment("controller.modes.yaw=manual") == ("controller.modes.yaw",
                                                               "manual")
    assert parse_assignment("reference.trajectory={type = \"hold\"}") == (
        "reference.trajectory", {"type": "hold"})
    assert parse_assignment(GUST_X4)[1] == [
        {"start": 10.0, "duration": 2.0, "force": [0.6, 0.0, 0.0], "rise": 0.5}]
    s = load(SCENARIOS / "hover.toml", overrides=["controller.a_z1=3.0", "name=other"],
             stop_time=2)
    assert s.controller.a_z1 == 3.0 and s.name == "other"
    assert s.simulation.stop_time == 2.0 and s.simulation.n_steps == 28
    # a number indexes an existing list
    g = load(SCENARIOS / "gust.toml", overrides=["disturbance.gusts.0.force.1=-0.2",
                                                 "disturbance.gusts.0.start=12.5"])
    assert g.disturbance.gusts[0].force == (0.15, -0.2, 0.0)
    assert g.disturbance.gusts[0].start == 12.5
    with pytest.raises(ScenarioError, match=r"'1' is not an index of a list of 1 \(0 to 0\)"):
        load(SCENARIOS / "gust.toml", overrides=["disturbance.gusts.1.start=1"])


# ---- the files of a run, --set and --stop-time ---------------------------------------

REQUIRED_COLUMNS = ["time", "x", "y", "z", "psi", "theta", "phi", "x_ref", "y_ref", "z_ref",
                    "psi_ref", "u", "tau_psi", "tau_theta", "tau_phi", "w1", "w2", "w3", "w4"]
SUMMARY_KEYS = {"settle_time", "final_error", "peak", "saturation_time", "proof_phases",
                "status"}


def test_run_writes_csv_summary_and_figures(tmp_path, fmu_path):
    out = tmp_path / "hover"
    proc = cli("run", SCENARIOS / "hover.toml", "--stop-time", "2", "--out", out,
               "--no-progress", cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("hover: completed at t = 2.000 s (28 steps")
    for name in ("results.csv", "summary.json", "fig4.png", "fig5.png"):
        assert f"  wrote {out / name}" in proc.stdout.splitlines()

    header, rows = read_csv(out / "results.csv")
    assert header[0] == "time"
    assert set(REQUIRED_COLUMNS) <= set(header), set(REQUIRED_COLUMNS) - set(header)
    assert len(rows) == 2 * 14 + 1
    assert all(len(r) == len(header) for r in rows)
    # t_k = k T from the integer step count: exactly the float nearest to k/14
    assert [r[0] for r in rows] == [k / 14 for k in range(29)]
    z = header.index("z")
    assert rows[0][z] == 0.0 and rows[-1][z] > 0.05  # it took off

    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["status"] == "completed" and summary["t_end"] == 2.0
    assert summary["steps"] == 28
    assert set(summary["proof_phases"]) == {"theta", "phi"}
    assert {"T1", "T2", "T3", "M", "bound"} <= set(summary["proof_phases"]["theta"])
    assert set(summary["saturation"]["phi"]) == {"1", "2", "3", "4"}

    for name in ("fig4.png", "fig5.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC


COMMAND_GC_PROBE = GC_PROBE + """
from quadcosim.cosim import run, scenario
import quadcosim.cli
probe(scenario, "load")  # the start-up
probe(run, "summarize")  # after the run
sys.argv = ["quadcosim", *sys.argv[2:]]
quadcosim.cli.main()
"""


@pytest.mark.parametrize("command", ["run", "verify"])
def test_the_command_collects_garbage_from_the_runs_start_on(tmp_path, fmu_path, command):
    """``quadcosim run`` and ``verify`` start with the garbage collector off (the imports
    and the scenario's set-up make objects that live as long as the process) and turn it
    on when the run starts, with what the start-up made frozen. Fails if the collector
    stays off through a run (a long real-time run would keep every cycle it makes), or is
    turned on without the freeze (every collection would walk the start-up's objects)."""
    log = tmp_path / "gc.jsonl"
    args = [command, str(SCENARIOS / "hover.toml"), "--out", str(tmp_path / "o")]
    if command == "run":
        args += ["--stop-time", "1", "--no-figures"]
    proc = subprocess.run([sys.executable, "-c", COMMAND_GC_PROBE, str(log), *args],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    seen = [json.loads(line) for line in log.read_text().splitlines()]
    assert [name for name, _, _ in seen] == ["load", "summarize"]
    (_, on_at_load, _), (_, on_after, frozen) = seen
    assert on_at_load is False
    assert on_after is True and frozen > 10_000, seen


def test_set_and_stop_time_change_the_run(tmp_path, fmu_path):
    base, changed = tmp_path / "base", tmp_path / "changed"
    runs = [cli("run", SCENARIOS / "hover.toml", "--stop-time", "2", "--no-figures",
                "--no-progress", "--out", d, *extra, cwd=tmp_path)
            for d, extra in ((base, []), (changed, ["--set", "controller.a_z1=3.0"]))]
    for proc in runs:
        no_traceback(proc)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    for d in (base, changed):
        assert sorted(p.name for p in d.iterdir()) == ["results.csv", "summary.json"]
        assert json.loads((d / "summary.json").read_text())["t_end"] == 2.0
    header, rows_b = read_csv(base / "results.csv")
    _, rows_c = read_csv(changed / "results.csv")
    z, u = header.index("z"), header.index("u")
    assert len(rows_b) == len(rows_c) == 29
    assert [r[0] for r in rows_b] == [r[0] for r in rows_c]
    assert rows_b[0] == rows_c[0]  # same start
    # a_z1 = 3.0 instead of 2.08 damps the climb: lower and later
    assert rows_c[-1][z] != pytest.approx(rows_b[-1][z], rel=1e-3)
    assert max(abs(b[u] - c[u]) for b, c in zip(rows_b, rows_c, strict=True)) > 1e-3


def test_api_stop_time_and_overrides_match_the_cli(tmp_path, fmu_path):
    """The Python API gives the CLI's numbers for the same overrides."""
    s = load(SCENARIOS / "hover.toml", overrides=["controller.a_z1=3.0"], stop_time=2.0)
    out = run_scenario(s, tmp_path, progress=False, figures=False, fmu=fmu_path)
    assert out.summary["t_end"] == 2.0 and len(out.data["time"]) == 29
    assert [p.name for p in out.files] == ["results.csv", "summary.json"]
    header, rows = read_csv(tmp_path / "results.csv")
    assert [r[header.index("z")] for r in rows] == out.data["z"]


# ---- unreadable files, several problems, plant bounds, setup failures ------------------

@pytest.mark.parametrize("case", ["folder", "not-utf-8"])
def test_unreadable_scenario_is_one_line(tmp_path, case):
    path = tmp_path / "scenario.toml"
    if case == "folder":
        path.mkdir()
    else:
        path.write_bytes(b"\xff\xfe[plant]\n")
    proc = cli("run", path, "--out", tmp_path / "out", "--no-figures", cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and str(path) in proc.stderr


def test_two_broken_inequalities_are_two_lines(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text("[controller]\nM_phi1 = 1\nM_phi2 = 1\nM_theta1 = 1\nM_theta2 = 1\n")
    with pytest.raises(ScenarioError) as e:
        load(path)
    assert len(e.value.lines) == 2, e.value.lines
    assert any("key 'controller.M_phi1'" in line for line in e.value.lines)
    assert any("key 'controller.M_theta1'" in line for line in e.value.lines)


@pytest.mark.parametrize("override, message", [
    ("plant.mass=2000", "mass = 2000 is outside the plant's [0.001, 1000]"),
    ("plant.w_min=1200", "w_min = 1200 must be <= w_max = 1000"),
    ("controller.w_min=1200", "w_min = 1200 must be <= w_max = 1000"),
    ("initial.z=1e7", "z = 1e+07 is outside the plant's [0, 1e+06]"),
    ("initial.psi=1001", "psi = 1001 is outside the plant's [-1000, 1000]"),
    ("initial.x=1e308", "x = 1e+308 is outside the plant's [-1e+06, 1e+06]"),
    ("initial.theta_dot=101", "theta_dot = 101 is outside the plant's [-100, 100]"),
    ("initial.vz=-1e4", "vz = -10000 is outside the plant's [-1000, 1000]"),
])
def test_values_the_plant_or_the_controller_would_refuse_are_scenario_errors(override, message):
    with pytest.raises(ScenarioError) as e:
        load(SCENARIOS / "hover.toml", overrides=[override])
    assert len(e.value.lines) == 1 and message in e.value.lines[0]


def test_initial_velocities_and_rates_reach_the_plant(fmu_path):
    """A vehicle released while moving: over the first step (the motors held at hover, so
    thrust and weight nearly cancel) x, z and phi move by about v T, to O(T^2)."""
    s = load(SCENARIOS / "hover.toml", stop_time=1 / 14,
             overrides=["initial.z=1.0", "initial.vx=1.5", "initial.vz=-0.5",
                        "initial.phi_dot=0.3", "reference.z=1.0"])
    out = run_scenario(s, None, progress=False, figures=False, fmu=fmu_path)
    T = 1 / 14
    assert out.data["x"][-1] - s.initial.x == pytest.approx(1.5 * T, abs=0.02)
    assert out.data["z"][-1] == pytest.approx(1.0 - 0.5 * T, abs=0.02)
    assert out.data["phi"][-1] == pytest.approx(0.3 * T, abs=0.01)
    assert out.data["vx"][0] == 1.5 and out.data["phi_dot"][0] == 0.3


def test_a_unit_failing_in_setup_is_a_failed_run_with_a_summary(tmp_path):
    bogus = tmp_path / "broken.fmu"
    bogus.write_bytes(b"not a zip file")
    s = load(SCENARIOS / "hover.toml", stop_time=1)
    with pytest.raises(Exception):  # noqa: B017 - the FMU cannot even be opened
        run_scenario(s, tmp_path / "new", progress=False, figures=False, fmu=bogus)
    assert (tmp_path / "new").is_dir()


def test_verify_with_no_scenario_files_is_an_error(tmp_path):
    proc = cli("verify", tmp_path, cwd=tmp_path)
    no_traceback(proc)
    assert proc.returncode == 2 and "no scenario files" in proc.stderr
