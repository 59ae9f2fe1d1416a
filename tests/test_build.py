"""Building: validation by fmpy, the cache, the GUID, source FMUs, the CLI."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu
from hypothesis import given
from hypothesis import strategies as st

from quadcosim.fmu import build
from quadcosim.fmu.plant import Plant
from quadcosim.fmu.variables import REALS, STATES, T_PAPER

#: fmpy's command line, run with this interpreter (the `fmpy` script may not be on PATH).
FMPY_CLI = [sys.executable, "-c", "import sys; from fmpy.cli import main; sys.exit(main())"]


def test_fmpy_validate_finds_no_problems(fmu_path):
    assert validate_fmu(str(fmu_path)) == []
    # and the command-line tool agrees (it exits with the number of problems)
    proc = subprocess.run([*FMPY_CLI, "validate", str(fmu_path)], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "No problems found" in proc.stdout


def test_model_description(fmu_path):
    md = read_model_description(str(fmu_path))
    assert md.fmiVersion == "2.0"
    assert md.coSimulation.modelIdentifier == "Quadrotor"
    assert md.modelExchange.modelIdentifier == "Quadrotor"
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert md.coSimulation.canHandleVariableCommunicationStepSize
    assert float(md.defaultExperiment.stepSize) == pytest.approx(T_PAPER, rel=1e-15)
    assert md.numberOfContinuousStates == len(STATES) == 16
    assert md.numberOfEventIndicators == 2
    by_name = {v.name: v for v in md.modelVariables}
    for v in REALS:  # every variable carries its unit and description, bounds where set
        sv = by_name[v.name]
        assert sv.unit == v.unit and sv.description
        if v.min is not None:
            assert float(sv.min) == v.min and float(sv.max) == v.max
    assert [d.variable.name for d in md.derivatives][:3] == ["vx", "vy", "vz"]
    # the GUID is derived from the source hash
    assert md.guid == build.guid_for(build.source_hash())


def test_the_plant_reads_the_identity_that_fmpy_reads(fmu_path, tmp_path):
    """Plant instantiates with the guid and model identifier of plant.identity, which
    reads the XML up to its CoSimulation element: fmpy's full reading is the oracle."""
    from quadcosim.fmu.plant import identity, unpacked

    xml = unpacked(fmu_path) / "modelDescription.xml"
    md = read_model_description(str(xml))
    assert identity(xml) == (md.guid, md.coSimulation.modelIdentifier)
    # a description without Co-Simulation (or without a guid) is refused in one line
    text = xml.read_text()
    no_cs = tmp_path / "no-cs.xml"
    no_cs.write_text(re.sub(r"<CoSimulation.*?</CoSimulation>", "", text, flags=re.S))
    no_guid = tmp_path / "no-guid.xml"
    no_guid.write_text(text.replace(f'guid="{md.guid}"', ""))
    for bad in (no_cs, no_guid):
        with pytest.raises(ValueError, match="not an FMI 2.0 Co-Simulation"):
            identity(bad)


def test_fmu_carries_its_sources_and_no_stale_binary(fmu_path):
    with zipfile.ZipFile(fmu_path) as z:
        names = set(z.namelist())
    for f in ("model.c", "fmi2Functions.c", "variables.c", "variables.h", "config.h",
              "fmi2Functions.h"):
        assert f"sources/{f}" in names
    assert "binaries/linux64/Quadrotor.so" in names or sys.platform != "linux"


@given(st.text(alphabet=st.sampled_from("ab&<>\"'\n\r\t é")))
def test_an_attribute_is_quoted_as_the_standard_library_quotes_it(text):
    from xml.sax.saxutils import quoteattr

    assert build.quoteattr(text) == quoteattr(text)


def test_checking_the_cached_fmu_imports_no_xml_sax(fmu_path):
    """Every run checks the cached FMU against the sources' hash, which includes the
    model description: xml.sax.saxutils, which imports urllib.request (http, email,
    ssl), cost each run 13 to 18 ms."""
    code = ("import sys; from quadcosim.fmu.build import build_fmu; build_fmu(); "
            "print(sorted(m for m in ('xml.sax', 'urllib.request', 'email', 'http') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_cache_is_reused_and_keyed_by_sources(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADCOSIM_CACHE_DIR", str(tmp_path / "cache"))
    first = build.build_fmu()
    mtime = first.stat().st_mtime_ns
    assert build.build_fmu() == first and first.stat().st_mtime_ns == mtime
    # a changed source gives another hash, file and GUID
    c_dir = tmp_path / "c"
    shutil.copytree(build.C_DIR, c_dir)
    (c_dir / "model.c").write_text((c_dir / "model.c").read_text() + "\n/* changed */\n")
    monkeypatch.setattr(build, "C_DIR", c_dir)
    second = build.build_fmu()
    assert second != first
    assert read_model_description(str(second)).guid != read_model_description(str(first)).guid


def test_a_relative_cache_folder_and_fmu_path_work(tmp_path, fmu_path, monkeypatch):
    """The FMU's resource location is a file URI: a relative cache folder or FMU path,
    taken as it is, made fmi2Instantiate fail with no message."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("QUADCOSIM_CACHE_DIR", "cache")
    shutil.copyfile(fmu_path, tmp_path / "Quadrotor.fmu")
    with Plant({"z0": 1.0}, fmu="Quadrotor.fmu") as plant:
        plant.step_to(1 / 14)
        assert plant.get(["z"])[0] < 1.0  # falls: the motors are off
    assert build.cache_dir() == tmp_path / "cache"


def test_concurrent_builds_are_safe(tmp_path):
    """Four processes build at once into an empty cache: one FMU, compiled once (the
    others wait for it), valid, and no build folder left behind."""
    log = tmp_path / "compiles.log"
    cc = tmp_path / "cc"  # the compiler, counting its runs
    cc.write_text(f'#!/bin/sh\necho run >> "{log}"\nexec {os.environ.get("CC", "cc")} "$@"\n')
    cc.chmod(0o755)
    env = {**os.environ, "QUADCOSIM_CACHE_DIR": str(tmp_path / "cache"), "CC": str(cc)}
    code = "from quadcosim.fmu import build_fmu; print(build_fmu())"
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    paths = {o.strip() for o, _ in outs}
    assert len(paths) == 1
    assert log.read_text().splitlines() == ["run"]
    assert validate_fmu(paths.pop()) == []
    leftovers = [p.name for p in (tmp_path / "cache").iterdir() if p.name.startswith(".build")]
    assert leftovers == []


def test_cli_writes_the_fmu(tmp_path):
    out = tmp_path / "dist" / "Quadrotor.fmu"
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "fmu", "build", "-o",
                           str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert Path(proc.stdout.strip()) == out and out.exists()
    assert validate_fmu(str(out)) == []


def test_missing_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADCOSIM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    with pytest.raises(build.BuildError, match="no C compiler: 'no-such-compiler-xyz'"):
        build.build_fmu()


@pytest.mark.skipif(not (shutil.which("cmake") and shutil.which("c++")),
                    reason="fmpy compile needs cmake and a C++ compiler")
def test_source_fmu_rebuilds_with_fmpy_compile(tmp_path, monkeypatch):
    """Another tool can rebuild the FMU from sources/: fmpy's CMake build."""
    from fmpy import simulate_fmu

    monkeypatch.setenv("QUADCOSIM_CACHE_DIR", str(tmp_path / "cache"))
    src = build.build_fmu(tmp_path / "Quadrotor.fmu", binary=False)
    with zipfile.ZipFile(src) as z:
        assert not any(n.startswith("binaries/") for n in z.namelist())
    proc = subprocess.run([*FMPY_CLI, "compile", str(src)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    with zipfile.ZipFile(src) as z:
        assert any(n.startswith("binaries/") for n in z.namelist())
    res = simulate_fmu(str(src), start_values={"z0": 2.0}, stop_time=0.5,
                       output=["z"], output_interval=T_PAPER)
    assert res["z"][-1] == pytest.approx(2.0 - 0.5 * 9.81 * 0.5**2, abs=1e-9)
