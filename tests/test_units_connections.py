"""[units] and [[connections]]: a controller FMU that the project did not make replaces the
built-in one; its loop equals an independent Jacobi master written here with fmpy alone;
every bad wiring is one line and exit 2."""

from __future__ import annotations

import csv
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from quadcosim.cli import main
from quadcosim.cosim.run import COLUMNS, run_scenario
from quadcosim.cosim.scenario import ScenarioError, load
from quadcosim.fmu.variables import SUBSTEPS_PER_T

from conftest import hover_speed
from fmus import PD_WIRING, connections_toml, in_child, run_cli

T = 1 / 14
POSE = ("x", "y", "z", "psi", "theta", "phi")
N = 140  # 10 s


def read_csv(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) for r in rows] for k in rows[0]}


def pd_scenario(folder: Path, pd_fmu: Path, extra: str = "", wiring=PD_WIRING,
                parameters: str = "z_ref = 0.4") -> Path:
    text = f"""
name = "pd"
[simulation]
stop_time = 10.0
[initial]
z = 0.2
theta = 0.05
phi = -0.04
[units.controller]
fmu = "{pd_fmu}"
parameters = {{ {parameters} }}
{extra}
""" + connections_toml(wiring)
    path = folder / "pd.toml"
    path.write_text(text)
    return path


def test_pd_controller_fmu_replaces_the_builtin_one_and_hovers(tmp_path, pd_fmu, fmu_path):
    path = pd_scenario(tmp_path, pd_fmu)
    rc, out, err = run_cli("run", path, "--out", tmp_path / "out", "--no-progress")
    assert rc == 0, err
    assert "Traceback" not in err
    d = read_csv(tmp_path / "out" / "results.csv")
    # it hovers at its own parameter z_ref = 0.4 (not its default 0.5), level
    assert abs(d["z"][-1] - 0.4) < 0.01
    assert max(abs(d["theta"][-1]), abs(d["phi"][-1])) < 1e-3
    assert abs(d["theta"][0] - 0.05) < 1e-12 and abs(d["phi"][0] + 0.04) < 1e-12

    ref = in_child("jacobi_with_fmpy", fmu_path, pd_fmu,
                   {"z0": 0.2, "theta0": 0.05, "phi0": -0.04, "solver_step": T / SUBSTEPS_PER_T,
                    "w_init": hover_speed()},  # in the air: the motors at hover, (5)
                   {"z_ref": 0.4}, N, tmp_path / "jacobi")
    assert len(ref) == len(d["time"]) == N + 1
    worst = max(abs(ref[k][i] - d[v][k]) for k in range(N + 1) for i, v in enumerate(POSE))
    assert worst <= 1e-9

    # results.csv: the pose, then every connected value as unit.variable
    assert list(d) == ["time", *POSE, *(a for a, _ in PD_WIRING)]


def test_declared_default_wiring_equals_the_default(tmp_path):
    """The built-in units wired by [[connections]] as the default wiring does: the same
    run, bit for bit (so the declared path moves values exactly as the default one)."""
    base = Path(__file__).parent.parent / "scenarios" / "hover.toml"
    default = load(base)
    _, conns = default.builtin_units()
    path = tmp_path / "hover-declared.toml"
    path.write_text(base.read_text() + connections_toml(conns))
    declared = load(path)
    a = run_scenario(default, None, progress=False, figures=False).data
    b = run_scenario(declared, None, progress=False, figures=False).data
    for v in POSE:
        assert a[v] == b[v]
    for i in range(1, 5):
        assert a[f"w{i}_cmd"] == b[f"controller.w{i}_cmd"]


def test_default_scenarios_keep_their_columns(tmp_path):
    s = load(Path(__file__).parent.parent / "scenarios" / "hover.toml", stop_time=0.5)
    run_scenario(s, tmp_path, progress=False, figures=False)
    with open(tmp_path / "results.csv") as f:
        assert next(csv.reader(f)) == ["time", *COLUMNS]


def test_unconnected_input_keeps_its_start_value_with_one_warning(tmp_path, pd_fmu):
    wiring = [w for w in PD_WIRING if w[1] != "controller.vz"]
    path = pd_scenario(tmp_path, pd_fmu, wiring=wiring)
    rc, _, err = run_cli("run", path, "--out", tmp_path / "o", "--no-progress",
                         "--no-figures")
    assert rc == 0, err
    err = err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("quadcosim: warning: unconnected inputs")
    assert "controller.vz" in err[0] and "plant.F_ext_x" in err[0]
    # vz stays at its start value 0: the PD has no damping, so the climb overshoots more
    d = read_csv(tmp_path / "o" / "results.csv")
    assert max(d["z"]) > 0.45


# ---- bad units and connections: one line, exit 2 --------------------------------------

def _not_cosimulation(fmu: Path, folder: Path) -> Path:
    """The plant FMU with its CoSimulation element removed: model exchange only."""
    out = folder / "me_only.fmu"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                start = text.index("<CoSimulation")
                end = text.index(">", text.index("</CoSimulation") if "</CoSimulation" in
                                 text[start:] else start) + 1
                data = (text[:start] + text[end:]).encode()
            dst.writestr(item, data)
    return out


def _swap(wiring, old, new):
    return [new if w == old else w for w in wiring]


BAD = {
    "unknown unit": (dict(wiring=_swap(PD_WIRING, ("plant.z", "controller.z"),
                                       ("plnat.z", "controller.z"))),
                     "no unit 'plnat'; units: plant, "),
    "unknown variable": (dict(wiring=_swap(PD_WIRING, ("plant.z", "controller.z"),
                                           ("plant.height", "controller.z"))),
                         "unit 'plant' has no output 'height'; its outputs: x, y, z"),
    "from an input": (dict(wiring=_swap(PD_WIRING, ("plant.z", "controller.z"),
                                        ("plant.w1_cmd", "controller.z"))),
                      "plant.w1_cmd is an input, 'from' must name an output"),
    "to an output": (dict(wiring=PD_WIRING + [("plant.x", "controller.w1_cmd")]),
                     "controller.w1_cmd is an output, 'to' must name an input"),
    "type mismatch": (dict(wiring=_swap(PD_WIRING, ("controller.w1_cmd", "plant.w1_cmd"),
                                        ("controller.steps", "plant.w1_cmd"))),
                      "type mismatch, controller.steps is Integer and plant.w1_cmd is Real"),
    "input connected twice": (dict(wiring=PD_WIRING + [("plant.vx", "controller.vz")]),
                              "input controller.vz is already connected (from 'plant.vz')"),
    "algebraic loop": (dict(wiring=PD_WIRING + [("plant.x", "sensor.x"),
                                                ("sensor.y", "sensor.y")]),
                       "algebraic loop through feedthrough units: sensor -> sensor"),
    "unknown parameter": (dict(parameters="z_reff = 0.4"),
                          "parameter 'z_reff' is no variable of it; its parameters: z_ref"),
    "parameter of the wrong type": (dict(parameters='z_ref = "high"'),
                                    "parameter z_ref is Real, got 'high'"),
    "script on a replaced controller": (
        dict(extra='[[script]]\ntime = 1.0\nmodes = { yaw = "manual" }\n'),
        "script.0: modes and manual values need the built-in controller"),
    "malformed connection": (dict(wiring=PD_WIRING + [("plant", "controller.vz")]),
                             "key 'connections.10.from'"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_wiring_is_one_line_and_exit_2(tmp_path, pd_fmu, capsys, case):
    kwargs, expected = BAD[case]
    path = pd_scenario(tmp_path, pd_fmu, **kwargs)
    with pytest.raises(ScenarioError):
        load(path)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert expected in err[0], err[0]
    assert err[0].startswith(f"quadcosim: {path}: ")


@pytest.mark.parametrize("case", ["missing", "corrupt", "not a zip", "model exchange only",
                                  "a folder"])
def test_bad_fmu_file_is_one_line_and_exit_2(tmp_path, fmu_path, capsys, case):
    if case == "missing":
        fmu, expected = tmp_path / "nowhere.fmu", "no FMU at"
    elif case == "corrupt":  # a zip, but not an FMU
        fmu = tmp_path / "corrupt.fmu"
        with zipfile.ZipFile(fmu, "w") as z:
            z.writestr("modelDescription.xml", "<fmiModelDescription fmiVersion='2.0'")
        expected = "is not a valid FMU"
    elif case == "not a zip":
        fmu = tmp_path / "text.fmu"
        fmu.write_bytes(b"\x00garbage" * 100)
        expected = "is not an FMU (not a zip archive)"
    elif case == "a folder":
        fmu, expected = tmp_path, "is a folder, not an FMU file"
    else:
        fmu, expected = _not_cosimulation(fmu_path, tmp_path), "is not a co-simulation FMU"
    path = tmp_path / "bad.toml"
    path.write_text(f'[units.controller]\nfmu = "{fmu.name if fmu != tmp_path else "."}"\n')
    assert main(["run", str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "[units.controller]: unit 'controller': " in err[0] and expected in err[0], err[0]


def test_bad_wiring_from_the_command_line_has_no_traceback(tmp_path, pd_fmu):
    path = pd_scenario(tmp_path, pd_fmu, wiring=PD_WIRING + [("plant.vx", "controller.vz")])
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "run", str(path)],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "results").exists()  # refused before anything ran
