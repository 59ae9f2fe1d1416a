"""SSP out and in: the exported archive validates against the SSP 1.0 schema; libcosim and
fmpy run it and end where ``quadcosim run`` ends; ``quadcosim run FILE.ssp`` equals the
scenario's run; an SSP written by hand (as another tool would) runs too.

Tolerances, and why:
- ``quadcosim run FILE.ssp`` against ``quadcosim run SCENARIO``: the same FMU and the same
  Python law, stepped by the same master: equal to the last bit.
- libcosim: its step is an integer number of nanoseconds, 71,428,571 ns for 1/14 s, 0.43
  ns (6e-9 relatively) short, so after N steps its time is N * 0.43 ns behind ours
  (1.2e-7 s for hover's 280 steps, 3e-7 s for tracking's 700); the vehicle moves at under
  0.1 m/s by then and the reference velocity is at most 0.063 m/s (the circle), which
  accounts for ~3e-8 m: 1e-6 m and 1e-6 rad leave a wide margin. libcosim gives the units'
  initial outputs to the first step, as our master does.
- fmpy's ``simulate_ssp`` starts every connector at 0.0 instead of the units' initial
  outputs: in the first step the law sees the pose (0, 0, 0, 0, 0, 0) and the plant's
  motors are commanded 0 rad/s. That 1/14 s disturbance (2 cm off within 5 s) decays with
  the loop's poles; at the end (20 s, 50 s) it is below 1e-5 m: the test allows 1e-4 m and
  1e-4 rad, and checks that the difference was there at the start.
"""

from __future__ import annotations

import csv
import zipfile
from fractions import Fraction
from pathlib import Path

import pytest
from lxml import etree

from quadcosim.cli import main
from quadcosim.fmu.variables import SUBSTEPS_PER_T

from fmus import PD_WIRING, in_child, run_cli

SCENARIOS = Path(__file__).parent.parent / "scenarios"
POSE = ("x", "y", "z", "psi", "theta", "phi")
STOP = {"hover": 20.0, "tracking": 50.0}


def read_csv(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) for r in rows] for k in rows[0]}


@pytest.fixture(scope="module")
def exported(tmp_path_factory, fmu_path):
    """hover and tracking: the exported SSP and both runs' results (made once)."""
    out = {}
    for name in STOP:
        d = tmp_path_factory.mktemp(f"ssp-{name}")
        ssp = d / f"{name}.ssp"
        assert main(["ssp", "export", str(SCENARIOS / f"{name}.toml"), "-o", str(ssp)]) == 0
        assert main(["run", str(SCENARIOS / f"{name}.toml"), "--out", str(d / "toml"),
                     "--no-progress", "--no-figures"]) == 0
        rc, _, err = run_cli("run", ssp, "--out", d / "ssp", "--no-progress")
        assert rc == 0, err
        out[name] = (ssp, read_csv(d / "toml" / "results.csv"),
                     read_csv(d / "ssp" / "results.csv"))
    return out


def test_export_validates_against_the_ssp_schema(exported):
    import fmpy.ssp

    schema_dir = Path(fmpy.ssp.__file__).parent / "schema"
    ssd_schema = etree.XMLSchema(file=str(schema_dir / "SystemStructureDescription.xsd"))
    ssv_schema = etree.XMLSchema(file=str(schema_dir / "SystemStructureParameterValues.xsd"))
    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
          "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
          "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations"}
    for name, (ssp, _, _) in exported.items():
        with zipfile.ZipFile(ssp) as z:
            names = set(z.namelist())
            root = etree.fromstring(z.read("SystemStructure.ssd"))
        assert names == {"SystemStructure.ssd", "resources/plant.fmu",
                         "resources/controller.fmu"}
        ssd_schema.assertValid(etree.ElementTree(root))
        sets = root.findall(".//ssv:ParameterSet", ns)
        assert [s.get("name") for s in sets] == ["plant", "controller"]
        for s in sets:
            ssv_schema.assertValid(etree.ElementTree(s))
        comps = root.findall("ssd:System/ssd:Elements/ssd:Component", ns)
        assert [c.get("name") for c in comps] == ["plant", "controller"]
        de = root.find("ssd:DefaultExperiment", ns)
        assert float(de.get("stopTime")) == STOP[name]
        step = de.find(".//osp:FixedStepAlgorithm", ns).get("baseStepSize")
        assert float(step) == 1 / 14
        # parameter values: the plant's mass and start, the controller's gains
        params = {(s.get("name"), p.get("name")): p[0].get("value")
                  for s in sets for p in s.findall("ssv:Parameters/ssv:Parameter", ns)}
        assert float(params[("plant", "m")]) == 0.52
        assert float(params[("plant", "solver_step")]) == (1 / 14) / SUBSTEPS_PER_T
        assert float(params[("controller", "a_z1")]) == 2.08


@pytest.mark.parametrize("name", list(STOP))
def test_run_of_the_ssp_equals_the_run_of_its_scenario(exported, name):
    _, toml, ssp = exported[name]
    assert len(toml["time"]) == len(ssp["time"]) == round(STOP[name] * 14) + 1
    for v in POSE:
        assert toml[v] == ssp[v], v
    for i in range(1, 5):
        assert toml[f"w{i}_cmd"] == ssp[f"controller.w{i}_cmd"]


@pytest.mark.parametrize("name", list(STOP))
def test_fmpy_runs_the_exported_ssp_to_where_quadcosim_ends(exported, name):
    ssp, toml, _ = exported[name]
    r = in_child("fmpy_simulate_ssp", ssp, STOP[name])
    (last,) = [i for i, t in enumerate(r["time"]) if abs(t - STOP[name]) < 1e-9]
    assert last == len(toml["time"]) - 2  # its row i ends at our point i + 1
    for v in POSE:
        assert abs(r[v][last] - toml[v][-1]) <= 1e-4, v
    # the first step differs (connectors start at 0): the tolerance is for that
    early = 2 * 14
    assert max(abs(r[v][early - 1] - toml[v][early]) for v in ("x", "z")) > 1e-3


@pytest.mark.parametrize("name", list(STOP))
def test_libcosim_runs_the_exported_ssp_to_where_quadcosim_ends(exported, name):
    ssp, toml, _ = exported[name]
    n = round(STOP[name] * 14)
    ok, t_ns, pose = in_child("libcosim_ssp", ssp, n)
    assert ok and t_ns == n * 71_428_571
    for v, got in zip(POSE, pose, strict=True):
        assert abs(got - toml[v][-1]) <= 1e-6, (v, got, toml[v][-1])


# ---- an SSP another tool wrote ----------------------------------------------------------

def _hand_written_ssp(path: Path, plant_fmu: Path, pd_fmu: Path) -> Path:
    """An SSP as another tool writes it: parameters in a separate .ssv resource bound to
    the system with component-prefixed names, other FMU file names, no step annotation,
    connectors typed and listed, and an extra unconnected component."""
    conns = "\n".join(
        f'      <ssd:Connection startElement="{a.split(".")[0].replace("controller", "pd")}" '
        f'startConnector="{a.split(".")[1]}" '
        f'endElement="{b.split(".")[0].replace("controller", "pd")}" '
        f'endConnector="{b.split(".")[1]}"/>' for a, b in PD_WIRING)
    ssd = f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription version="1.0" name="handmade"
    xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
    xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon">
  <ssd:System name="loop">
    <ssd:ParameterBindings>
      <ssd:ParameterBinding source="resources/start.ssv"/>
    </ssd:ParameterBindings>
    <ssd:Elements>
      <ssd:Component name="plant" source="resources/Quad.fmu">
        <ssd:Connectors>
          <ssd:Connector name="z" kind="output"><ssc:Real/></ssd:Connector>
        </ssd:Connectors>
      </ssd:Component>
      <ssd:Component name="pd" source="resources/PD_1.fmu"/>
    </ssd:Elements>
    <ssd:Connections>
{conns}
    </ssd:Connections>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0" stopTime="6"/>
</ssd:SystemStructureDescription>
"""
    ssv = """<?xml version="1.0" encoding="UTF-8"?>
<ssv:ParameterSet version="1.0" name="start"
    xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues">
  <ssv:Parameters>
    <ssv:Parameter name="plant.z0"><ssv:Real value="0.1"/></ssv:Parameter>
    <ssv:Parameter name="plant.solver_step"><ssv:Real value="0.000714285714285714"/>
    </ssv:Parameter>
    <ssv:Parameter name="pd.z_ref"><ssv:Real value="0.7"/></ssv:Parameter>
  </ssv:Parameters>
</ssv:ParameterSet>
"""
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("SystemStructure.ssd", ssd)
        z.writestr("resources/start.ssv", ssv)
        z.write(plant_fmu, "resources/Quad.fmu")
        z.write(pd_fmu, "resources/PD_1.fmu")
    return path


def test_an_ssp_another_tool_wrote_runs(tmp_path, fmu_path, pd_fmu):
    ssp = _hand_written_ssp(tmp_path / "handmade.ssp", fmu_path, pd_fmu)
    rc, _, err = run_cli("run", ssp, "--out", tmp_path / "o", "--no-progress")
    assert rc == 0, err
    d = read_csv(tmp_path / "o" / "results.csv")
    assert d["z"][0] == 0.1  # the .ssv's start value reached the plant
    assert len(d["time"]) == 6 * 14 + 1  # the default step of 1/14 s, to the stop time
    assert abs(d["z"][-1] - 0.7) < 0.01  # and the PD's parameter reached the PD
    assert "pd.w1_cmd" in d and "plant.vz" in d


# ---- what cannot be exported or run: one line, exit 2 ----------------------------------

@pytest.mark.parametrize("extra, expected", [
    ("[[script]]\ntime = 1.0\nreference = { z = 0.5 }\n", "[[script]] events cannot be "
                                                          "exported"),
    ("[[disturbance.gusts]]\nstart = 1.0\nduration = 1.0\nforce = [0.1, 0, 0]\n",
     "gusts cannot be exported"),
])
def test_export_refuses_what_an_ssp_cannot_hold(tmp_path, capsys, extra, expected):
    path = tmp_path / "s.toml"
    path.write_text((SCENARIOS / "hover.toml").read_text().replace("[expect]", extra +
                                                                     "\n[expect]"))
    assert main(["ssp", "export", str(path), "-o", str(tmp_path / "s.ssp")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not (tmp_path / "s.ssp").exists()


@pytest.mark.parametrize("case", ["missing", "not a zip", "no ssd", "bad xml"])
def test_bad_ssp_is_one_line_and_exit_2(tmp_path, capsys, case):
    ssp = tmp_path / "bad.ssp"
    if case == "not a zip":
        ssp.write_text("hello")
    elif case == "no ssd":
        with zipfile.ZipFile(ssp, "w") as z:
            z.writestr("readme.txt", "nothing")
    elif case == "bad xml":
        with zipfile.ZipFile(ssp, "w") as z:
            z.writestr("SystemStructure.ssd", "<ssd:SystemStructureDescription")
    assert main(["run", str(ssp), "--no-progress", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"quadcosim: {ssp}: "), err


def test_step_read_from_the_osp_annotation():
    from quadcosim.cosim.ssp import _step_of

    assert _step_of(repr(1 / 14)) == Fraction(1, 14)
    assert _step_of("0.01") == Fraction(1, 100)


def test_export_of_declared_units_runs_as_the_scenario(tmp_path, pd_fmu):
    """A scenario with [units.controller] and [[connections]] exports its own units: the
    SSP's run equals the scenario's."""
    from test_units_connections import pd_scenario

    path = pd_scenario(tmp_path, pd_fmu)
    ssp = tmp_path / "pd.ssp"
    assert main(["ssp", "export", str(path), "-o", str(ssp)]) == 0
    with zipfile.ZipFile(ssp) as z:
        assert {"resources/plant.fmu", "resources/controller.fmu"} <= set(z.namelist())
    for args in (("run", path, "--out", tmp_path / "a", "--no-figures"),
                 ("run", ssp, "--out", tmp_path / "b")):
        rc, _, err = run_cli(*args, "--no-progress")
        assert rc == 0, err
    a, b = read_csv(tmp_path / "a" / "results.csv"), read_csv(tmp_path / "b" / "results.csv")
    assert a == b


def test_export_refuses_a_built_in_unit_in_declared_connections(tmp_path, pd_fmu, capsys):
    from test_units_connections import pd_scenario

    path = pd_scenario(tmp_path, pd_fmu, wiring=PD_WIRING + [("plant.x", "sensor.x")])
    assert main(["ssp", "export", str(path), "-o", str(tmp_path / "x.ssp")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unit 'sensor' is built in and has no FMU" in err[0], err
