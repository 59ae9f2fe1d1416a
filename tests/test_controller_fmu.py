"""The built-in controller packaged as an FMU: `fmpy validate` passes, every variable is
documented, the command writes it, and a process can run it more than once."""

from __future__ import annotations

import subprocess
import sys
import zipfile

from fmpy import read_model_description

from quadcosim.cosim.controller import ControllerUnit
from quadcosim.cosim.controller_fmu import INTEGER_PARAMETERS, REAL_PARAMETERS

from fmus import in_child

FMPY_CLI = [sys.executable, "-c", "import sys; from fmpy.cli import main; sys.exit(main())"]


def test_fmpy_validate_passes(controller_fmu):
    proc = subprocess.run([*FMPY_CLI, "validate", str(controller_fmu)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "No problems found" in proc.stdout


def test_interface_is_documented(controller_fmu):
    md = read_model_description(str(controller_fmu))
    assert md.coSimulation is not None and md.modelExchange is None
    by = {}
    for v in md.modelVariables:
        assert v.description, f"{v.name} has no description"
        by.setdefault(v.causality, []).append(v.name)
    assert by["input"] == ["x", "y", "z", "psi", "theta", "phi"]
    # the law's own outputs, in its order, then the reference
    assert by["output"][:len(ControllerUnit.OUTPUTS)] == list(ControllerUnit.OUTPUTS)
    assert by["output"][len(ControllerUnit.OUTPUTS):] == ["x_ref", "y_ref", "z_ref",
                                                          "psi_ref", "vx_ref", "vy_ref",
                                                          "vz_ref"]
    assert set(by["parameter"]) == {*REAL_PARAMETERS, *INTEGER_PARAMETERS, "armed"}


def test_the_command_writes_it(tmp_path):
    out = tmp_path / "sub" / "Controller.fmu"
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "fmu", "build",
                           "--controller", "-o", str(out)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(out)
    with zipfile.ZipFile(out) as z:
        names = set(z.namelist())
    assert {"modelDescription.xml", "binaries/linux64/Controller.so",
            "resources/quadcosim_controller.py", "resources/slavemodule.txt"} <= names


def test_one_process_runs_the_controller_fmu_twice(tmp_path):
    """pythonfmu leaves its slave module behind in the hosting Python; the FMU unit
    forgets it before the next instance, which would otherwise fail to instantiate."""
    from quadcosim.cli import main

    ssp = tmp_path / "hover.ssp"
    assert main(["ssp", "export", "scenarios/hover.toml", "-o", str(ssp),
                 "--set", "simulation.stop_time=2"]) == 0
    first, second = in_child("run_ssp_twice", ssp)
    assert first == second


def test_bad_gains_fail_with_the_laws_own_message(tmp_path, controller_fmu):
    """The FMU checks the gains when it leaves initialization, as a scenario does (42);
    the FMU's message reaches the user through the FMU unit: one line, exit 1."""
    from fmus import connections_toml, run_cli

    wiring = [(f"plant.{v}", f"controller.{v}") for v in ("x", "y", "z", "psi", "theta",
                                                         "phi")]
    wiring += [(f"controller.w{i}_cmd", f"plant.w{i}_cmd") for i in range(1, 5)]
    path = tmp_path / "bad-gains.toml"
    path.write_text(f'[units.controller]\nfmu = "{controller_fmu}"\n'
                    'parameters = { M_theta2 = 1.5 }\n' + connections_toml(wiring))
    rc, _, err = run_cli("run", path, "--out", tmp_path / "o", "--no-progress",
                         "--no-figures")
    assert rc == 1
    last = err.strip().splitlines()[-1]
    assert last.startswith("quadcosim: unit 'controller' failed at t = 0 s: ")
    assert "M_theta1 = 2 must be >= 2 M_theta2 = 3, (42)" in last
