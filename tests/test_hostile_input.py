"""Hostile and careless input to scenario files and to every flag of the CLI: one line
(one per problem) and exit 2, never a traceback, never a hang, never a file outside the
output folder; SIGTERM ends ``quadcosim run`` as cleanly as Ctrl-C.

The CLI is called in-process (``quadcosim.cli.main``), so that an exception escaping it is
seen as one; subprocesses only where the exit status of a signal is the point.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path

import pytest

from quadcosim.cli import main
from quadcosim.cosim import scenario as scenario_module
from quadcosim.cosim.scenario import ScenarioError, load, loads
from quadcosim.cosim.sweep import SpecError, load_spec

from helpers import start_run
from vehicle import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
HOVER = SCENARIOS / "hover.toml"


def call(*argv, cwd: Path | None = None) -> tuple[int, str, str]:
    """``quadcosim ARGV`` in this process: (exit status, stdout, stderr). An exception that
    escapes main() is what a user would see as a traceback: it is returned as one."""
    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in argv])
            except SystemExit as e:
                code = e.code
            except BaseException:  # noqa: BLE001 - reported as the traceback it would be
                err.write("Traceback (escaped main):\n" + traceback.format_exc())
                code = "traceback"
    finally:
        os.chdir(old)
    return code, out.getvalue(), err.getvalue()


def one_line(code, err: str, *expected: str) -> None:
    """Exit 2 with one line on stderr that contains every ``expected``."""
    assert code == 2, err
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    for e in expected:
        assert e in err, err


def refused(text: str, *expected: str) -> None:
    with pytest.raises(ScenarioError) as e:
        loads(text, "s.toml")
    assert len(e.value.lines) == 1, e.value.lines
    for x in expected:
        assert x in e.value.lines[0], e.value.lines


# ---- files the TOML parser must not see ------------------------------------------------

def test_nesting_of_400_inline_tables_is_one_line():
    # tomllib recurses once per level: ~330 levels of inline tables raise RecursionError
    refused("[controller]\nmodes = " + "{a = " * 400 + "1" + "}" * 400 + "\n",
            "s.toml: tables or arrays nested deeper than 32, at line 2")


def test_nesting_of_600_arrays_is_one_line():
    refused("x = " + "[" * 600 + "]" * 600 + "\n", "nested deeper than 32")


def test_nesting_within_the_limit_reaches_validation():
    # 32 levels are parsed, and the schema says what is wrong with them
    refused("[controller]\nmodes = " + "[" * 32 + "]" * 32 + "\n",
            "key 'controller.modes'")


def test_an_integer_of_5000_digits_is_one_line():
    # tomllib's int() refuses more than 4300 digits with a ValueError, not a TOMLDecodeError
    refused("[simulation]\nstop_time = " + "9" * 5000 + "\n",
            "a bare key or value longer than 256 characters, at line 2")


def test_a_dotted_key_of_100000_parts_is_refused_at_once():
    # tomllib takes minutes over it; the bound is checked before parsing
    t0 = time.perf_counter()
    refused("a" + ".a" * 100_000 + " = 1\n", "a dotted key of more than 32 parts")
    refused("[a" + ".a" * 100_000 + "]\n", "a dotted key of more than 32 parts")
    assert time.perf_counter() - t0 < 10


def test_strings_and_comments_are_not_counted():
    # brackets, dots and long words inside strings and comments are text, not structure
    s = loads('name = "a.b.c"\n'
              'description = """' + "[{." * 100 + '\\"""' + "x" * 1000 + '"""\n'
              "# " + "[" * 100 + "." * 100 + "\n"
              "[simulation]\nstop_time = 1.5  # ]]]]]\n", "s.toml")
    assert s.name == "a.b.c" and s.simulation.stop_time == 1.5
    assert s.description.startswith("[{.[{.") and s.description.endswith("x" * 1000)


def test_an_error_the_bounds_do_not_foresee_is_still_one_line(monkeypatch):
    """Whatever tomllib raises besides TOMLDecodeError (here the ValueError of a long
    integer, with the word bound lifted) is one line too."""
    monkeypatch.setattr(scenario_module, "_LONG_WORD", scenario_module.re.compile("(?!)"))
    refused("[simulation]\nstop_time = " + "9" * 5000 + "\n", "cannot be parsed: ValueError")


def test_a_file_over_a_mebibyte_is_refused_unread(tmp_path):
    big = tmp_path / "big.toml"
    big.write_text("# padding\n" * 120_000)
    with pytest.raises(ScenarioError, match=r"big\.toml: larger than 1,048,576 bytes"):
        load(big)


def test_set_values_are_bounded_as_files_are():
    for assignment, expected in [
            ("controller.modes=" + "[" * 400 + "]" * 400, "--set controller.modes: tables "
                                                           "or arrays nested deeper than 32"),
            ("plant.mass=" + "9" * 5000, "--set plant.mass: a bare key or value longer"),
            ("a" + ".a" * 100_000 + "=1", "a key of more than 32 parts")]:
        with pytest.raises(ScenarioError) as e:
            load(HOVER, overrides=[assignment])
        assert len(e.value.lines) == 1 and expected in e.value.lines[0], e.value.lines
        code, _, err = call("run", HOVER, "--set", assignment, "--no-figures")
        one_line(code, err, expected)


def test_sweep_specs_are_bounded_as_scenarios_are(tmp_path):
    spec = tmp_path / "deep.toml"
    spec.write_text('scenario = "hover.toml"\n[axes]\nx = ' + "{a = " * 400 + "1"
                    + "}" * 400 + "\n")
    with pytest.raises(SpecError, match="nested deeper than 32"):
        load_spec(spec)
    spec.write_text('scenario = "hover.toml"\nseed = ' + "1" * 5000 + "\n")
    with pytest.raises(SpecError, match="a bare key or value longer than 256"):
        load_spec(spec)


# ---- values validation must refuse -------------------------------------------------------

def test_stop_time_1e9_is_refused_with_the_maximum():
    for v in ("1e9", "1e308"):
        with pytest.raises(ScenarioError) as e:
            load(HOVER, overrides=[f"simulation.stop_time={v}"])
        (line,) = e.value.lines
        assert "key 'simulation.stop_time'" in line and "at most 1,000,000 steps" in line
    code, _, err = call("run", HOVER, "--stop-time", "1e308", "--no-figures")
    one_line(code, err, "at most 1,000,000 steps (71428.6 s)")


def test_the_longest_run_is_accepted():
    s = load(HOVER, stop_time=1_000_000 / 14)  # exactly the maximum number of steps
    assert s.simulation.n_steps == 1_000_000
    with pytest.raises(ScenarioError, match="at most 1,000,000 steps"):
        load(HOVER, stop_time=1_000_001 / 14)


def test_steps_times_substeps_are_bounded():
    with pytest.raises(ScenarioError, match=r"key 'plant\.substeps': 700,000 steps of "
                                            r"100,000 substeps .* more than 1e\+09"):
        load(HOVER, overrides=["plant.substeps=100000"], stop_time=50_000)
    with pytest.raises(ScenarioError, match="at least 1e-9 s"):
        load(HOVER, overrides=['simulation.step="1e-5000"'])


def test_controller_b_zero_is_refused_with_its_reason(tmp_path):
    """b = 0 in the controller's model: no reaction couple in (7), the allocation's b/k
    is 0 and yaw cannot be commanded (it divided by it). Refused, with the reason."""
    with pytest.raises(ScenarioError) as e:
        load(HOVER, overrides=["controller.b=0"])
    (line,) = e.value.lines
    assert "key 'controller.b'" in line and "(7)" in line and "yaw" in line
    code, _, err = call("run", HOVER, "--set", "controller.b=0", "--stop-time", "1",
                        "--no-figures", "--out", tmp_path / "o")
    one_line(code, err, "key 'controller.b': b = 0")
    from quadcosim.cosim.controller import Model

    with pytest.raises(ValueError, match="b = 0: the motors could not make a yaw moment"):
        Model(b=0.0)  # the controller's own model, built from Python


def test_plant_b_zero_flies_without_yaw_moment(fmu_path):
    """A plant with b = 0 is a valid vehicle: by (7) its motors make no yaw moment. From a
    level hover over the setpoint with a yaw offset, roll and pitch stay 0 (the allocation
    keeps opposite motors equal), so psi'' = 0 and psi stays at its start although the law
    asks for yaw; the same vehicle with b > 0 turns back towards psi_d = 0."""
    level = ["initial.x=0", "initial.y=0", "initial.z=0.3", "initial.psi=0.1"]
    s = load(HOVER, overrides=[*level, "plant.b=0"], stop_time=5)
    out = load_and_run(s, fmu_path)
    assert out.result.status == "completed"
    assert max(abs(p - 0.1) for p in out.data["psi"]) < 1e-12
    assert max(abs(v) for v in out.data["tau_psi"]) > 0.1  # the law did ask for yaw
    turning = load_and_run(load(HOVER, overrides=level, stop_time=5), fmu_path)
    assert abs(turning.data["psi"][-1]) < 0.05


def load_and_run(s, fmu_path):
    from quadcosim.cosim.run import run_scenario

    return run_scenario(s, None, progress=False, figures=False, fmu=fmu_path)


# ---- output folders ---------------------------------------------------------------------

@pytest.mark.parametrize("name, shown", [
    ("x" * 300, "'xxxxxxxx"),        # OSError: file name too long
    ("a\\u0000b", r"'a\x00b'"),       # ValueError: embedded null byte
    ("../../x", "'../../x'"),         # a folder outside results/
    ("a/b", "'a/b'"),
    ("..", "'..'"),
    ("", "''"),                       # results/ itself
])
def test_unsafe_names_are_refused(tmp_path, name, shown):
    cwd = tmp_path / "a" / "b" / "c"
    cwd.mkdir(parents=True)
    path = tmp_path / "s.toml"
    path.write_text(f'name = "{name}"\n[simulation]\nstop_time = 0.5\n')
    code, out, err = call("run", path, "--no-figures", cwd=cwd)
    one_line(code, err, "key 'name'", "1 to 100 characters", shown)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b", "c", "s.toml"]


def test_a_safe_name_is_the_folder(tmp_path, fmu_path):
    path = tmp_path / "s.toml"
    path.write_text('name = "hover räpido 2"\n[simulation]\nstop_time = 0.5\n')
    code, out, err = call("run", path, "--no-figures", "--no-progress", cwd=tmp_path)
    assert code == 0, err
    assert (tmp_path / "results" / "hover räpido 2" / "summary.json").is_file()


def test_a_sweep_name_is_checked_too(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('name = "../x"\nscenario = "hover.toml"\n[axes]\n'
                    '"plant.mass" = { values = [0.5] }\n')
    with pytest.raises(SpecError, match="key 'name'"):
        load_spec(spec)


# ---- flags ----------------------------------------------------------------------------

def _closed_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens on it once closed


def _bad_flags(tmp: Path) -> list[tuple[list, str]]:
    (tmp / "folder").mkdir(exist_ok=True)
    (tmp / "empty").write_bytes(b"")
    (tmp / "big").write_bytes(b"k" * 5000)
    (tmp / "file").write_text("")
    run = ["run", HOVER, "--stop-time", "1", "--no-figures", "--out", tmp / "o"]
    serve = ["serve", HOVER, "--duration", "1", "--out", tmp / "s"]
    sweep = ["sweep", SCENARIOS / "robustness.toml", "--out", tmp / "w", "--no-figures"]
    cases = []
    for base in (run, serve):
        cases += [
            (base + ["--realtime", "0"], "--realtime 0: must be > 0"),
            (base + ["--realtime", "-1"], "--realtime -1: must be > 0"),
            (base + ["--realtime", "nan"], "--realtime nan: must be a finite number"),
            (base + ["--realtime", "inf"], "--realtime inf: must be a finite number"),
            (base + ["--realtime", "1e-9"], "must be from 0.01 to 1e+06"),
            (base + ["--realtime", "fast"], "--realtime 'fast': not a number"),
            (base + ["--mavlink", "bogus:xx"], "--mavlink 'bogus:xx': expected SCHEME:HOST:PORT"),
            (base + ["--mavlink", "udpin:0.0.0.0:99999"], "the port must be a number from 1"),
            (base + ["--mavlink", "udpin:0.0.0.0:0"], "the port must be a number from 1"),
            (base + ["--mavlink", "udpout:127.0.0.1"], "expected SCHEME:HOST:PORT"),
            (base + ["--mavlink", "/bin/ls"], "expected SCHEME:HOST:PORT"),  # pymavlink runs it
            (base + ["--mavlink", "udpout:a b:14550"], "is not a host name"),
            (base + ["--mavlink", "udpout::14550"], "is not a host name"),
            (base + ["--set", "controller.a_z1"], "--set 'controller.a_z1': expected KEY=VALUE"),
            (base + ["--out", ""], "--out '': not a path"),
            (base + ["--out", tmp / "file"], "is a file, not a folder"),
        ]
    cases += [
        (run + ["--stop-time", "0"], "--stop-time 0: must be > 0"),
        (run + ["--stop-time", "-1"], "--stop-time -1: must be > 0"),
        (run + ["--stop-time", "nan"], "--stop-time nan: must be a finite number"),
        (run + ["--stop-time", "1e400"], "--stop-time 1e400: must be a finite number"),
        (serve + ["--duration", "0"], "--duration 0: must be > 0"),
        (serve + ["--duration", "nan"], "--duration nan: must be a finite number"),
        (serve + ["--duration", "1e300"], "--duration 1e300: must be from 0 to"),
        (serve + ["--home", "1,2"], "--home '1,2': expected LAT,LON,ALT"),
        (serve + ["--home", "a,b,c"], "--home 'a,b,c': expected LAT,LON,ALT"),
        (serve + ["--home", "91,0,0"], "out of range"),
        (serve + ["--home", "nan,0,0"], "out of range"),
        (serve + ["--signing-key", tmp / "missing"], "No such file or directory"),
        (serve + ["--signing-key", tmp / "empty"], "the file is empty"),
        (serve + ["--signing-key", tmp / "big"], "longer than 4096 bytes"),
        (serve + ["--signing-key", tmp / "folder"], "--signing-key"),
        (serve + ["--autopilot", "ardupilot"], "invalid choice: 'ardupilot'"),
        (sweep + ["--workers", "0"], "--workers must be >= 1"),
        (sweep + ["--workers", "-3"], "--workers must be >= 1"),
        (sweep + ["--workers", "100000"], "--workers 100000: at most"),
        (sweep + ["--workers", "two"], "--workers 'two': not an integer"),
        (sweep + ["--seed", "-1"], "--seed -1: must be >= 0"),
        (sweep + ["--seed", "1.5"], "--seed '1.5': not an integer"),
        (sweep + ["--seed", "9" * 5000], "not an integer"),
        (sweep + ["--samples", "0"], "--samples 0: must be from 1 to 1,000,000"),
        (sweep + ["--samples", "10000000"], "must be from 1 to 1,000,000"),
        (sweep + ["--scheduler", "not-an-address"], "--scheduler not-an-address: expected"),
        (sweep + ["--scheduler", "tcp://127.0.0.1:99999"], "--scheduler tcp://127.0.0.1:99999"),
        (sweep + ["--out", ""], "--out '': not a path"),
        (["verify", HOVER, "--junit", tmp / "folder"], "--junit"),
        (["verify", HOVER, "--out", tmp / "file"], "is a file, not a folder"),
        (["verify", HOVER, "--set", "="], "expected KEY=VALUE"),
        (["analyze", HOVER, "--poles", "1", "-2"], "--poles 1: a pole of a stable loop"),
        (["analyze", HOVER, "--poles", "nan", "-2"], "--poles nan: must be a finite number"),
        (["analyze", HOVER, "--poles", "-2"], "--poles: expected 2 arguments"),
        (["analyze", HOVER, "--json", tmp / "folder"], "is a folder, not a file"),
        (["fmu", "build", "-o", ""], "--output '': not a path"),
        (["run"], "the following arguments are required: scenario"),
        (["run", HOVER, "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
        (["launch"], "invalid choice: 'launch'"),
    ]
    return cases


@pytest.mark.parametrize("command", ["run", "serve"])
@pytest.mark.parametrize("flag, value, expected", [
    ("--realtime", "0", "--realtime 0: must be > 0"),
    ("--realtime", "-1", "--realtime -1: must be > 0"),
    ("--realtime", "nan", "--realtime nan: must be a finite number"),
    ("--mavlink", "bogus:xx", "--mavlink 'bogus:xx': expected SCHEME:HOST:PORT with SCHEME "
                              "one of udpin, udpout, udp, udpbcast, tcp, tcpin"),
    ("--mavlink", "udpin:0.0.0.0:99999", "--mavlink 'udpin:0.0.0.0:99999': the port must be "
                                         "a number from 1 to 65535"),
])
def test_realtime_and_mavlink_are_checked_by_the_parser(tmp_path, command, flag, value,
                                                        expected):
    extra = ["--stop-time", "1", "--no-figures"] if command == "run" else ["--duration", "1"]
    code, out, err = call(command, HOVER, flag, value, "--out", tmp_path / "o", *extra)
    one_line(code, err, f"quadcosim {command}: {expected}")
    assert out == "" and not (tmp_path / "o").exists()


def test_every_bad_flag_is_one_line_and_exit_2(tmp_path):
    """Each flag of each subcommand, given a bad value: exit 2, one line that names it,
    and nothing run (no output folder)."""
    failures = []
    for argv, expected in _bad_flags(tmp_path):
        code, out, err = call(*argv)
        if not (code == 2 and len(err.splitlines()) == 1 and expected in err
                and "Traceback" not in err):
            failures.append(f"{[str(a) for a in argv[2:]]}: exit {code}, {err!r}")
    assert not failures, "\n".join(failures)
    assert not any((tmp_path / d).exists() for d in ("o", "s", "w"))


def test_a_mavlink_url_in_mavsdks_spelling_is_read_the_same():
    from quadcosim.cli import mavlink_url

    assert mavlink_url("udpin://0.0.0.0:14540") == "udpin:0.0.0.0:14540"
    assert mavlink_url("tcpin:localhost:5760") == "tcpin:localhost:5760"
    assert mavlink_url("udp:127.0.0.1:14550") == "udp:127.0.0.1:14550"


@pytest.mark.parametrize("command", ["run", "serve"])
def test_a_link_that_cannot_be_opened_is_one_line_and_exit_1(tmp_path, command, fmu_path):
    """tcp: to a port where nothing listens: one attempt, no retry (pymavlink's default
    retries twice, a second apart, printing "Connection refused sleeping" to stdout)."""
    url = f"tcp:127.0.0.1:{_closed_port()}"
    extra = ["--stop-time", "1", "--no-figures"] if command == "run" else ["--duration", "5"]
    code, out, err = call(command, HOVER, "--mavlink", url, "--out", tmp_path / "o", *extra)
    assert code == 1, err
    assert "Traceback" not in err
    assert err.splitlines() == [f"quadcosim: --mavlink {url}: cannot be opened: "
                                "Connection refused"], err
    assert "sleeping" not in out, out


def test_an_unwritable_output_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    code, _, err = call("run", HOVER, "--out", tmp_path / "file" / "sub", "--no-figures")
    one_line(code, err, "cannot create the output folder")
    code, _, err = call("analyze", HOVER, "--json", tmp_path / "file" / "a.json")
    one_line(code, err, "--json", "cannot write")


# ---- signals --------------------------------------------------------------------------

def _start_run(tmp_path: Path, *extra) -> tuple[subprocess.Popen, Path]:
    return start_run(tmp_path, HOVER, *extra)


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_stop_signal_ends_run_with_its_files(tmp_path, sig, code, fmu_path):
    proc, out = _start_run(tmp_path)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == code, stdout + stderr
    assert "Traceback" not in stdout + stderr
    name = sig.name
    assert stderr.splitlines()[-1].startswith(f"quadcosim: stopped by {name} at t = "), stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["reason"] == f"stopped by {name}"
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    # every point up to the stop, and the summary's end is the file's last row
    assert len(rows) == summary["steps"] + 1 > 10
    assert float(rows[-1][0]) == summary["t_end"] < 60


def test_sigterm_ends_serve_cleanly(tmp_path, fmu_path):
    """serve runs until stopped: SIGTERM is its ordinary end (exit 0), with its files."""
    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", "quadcosim.cli", "serve", str(HOVER),
                             "--mavlink", f"udpout:127.0.0.1:{free_udp_port()}",
                             "--out", str(out), "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(out.glob("*.tlog")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    time.sleep(1)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stdout + stderr
    assert "Traceback" not in stdout + stderr
    assert "stopped by signal SIGTERM" in stdout
    assert (out / "results.csv").read_text().count("\n") > 5
