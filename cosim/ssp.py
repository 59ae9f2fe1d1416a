"""SSP 1.0 archives: a scenario's loop out (``quadcosim ssp export``), any SSP of
co-simulation FMUs in (``quadcosim run FILE.ssp``).

The archive holds ``SystemStructure.ssd`` and the FMUs under ``resources/``, one component
per unit, named as the scenario's units (``plant``, ``controller``). Parameter values
are bound to each component inline (``ssd:ParameterBindings`` with an ``ssv:ParameterSet``,
as libcosim reads them); the default experiment gives the start and stop time, and the
communication step in the Open Simulation Platform's annotation
(``osp:FixedStepAlgorithm baseStepSize``), which libcosim reads. The mapping is described in
``docs/fmi.md``.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
OSP_ANNOTATION = "com.opensimulationplatform"


class SspError(ValueError):
    """An SSP archive cannot be written or run: a one-line message."""


# ---- writing ---------------------------------------------------------------------------

@dataclass
class Component:
    name: str
    fmu: Path  # the FMU file to pack
    parameters: dict  # name -> value (bool, int, float or str)


def _type_element(var_type: str) -> str:
    return {"Enumeration": "Integer"}.get(var_type, var_type)


def _value_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _value_type(value) -> str:
    if isinstance(value, bool):
        return "Boolean"
    if isinstance(value, int):
        return "Integer"
    if isinstance(value, float):
        return "Real"
    return "String"


def system_structure(name: str, components: list[Component], connections, *,
                     step: Fraction, stop_time: float, description: str = "") -> bytes:
    """SystemStructure.ssd for the components and connections ("unit.var" pairs)."""
    from fmpy import read_model_description
    from lxml import etree

    def q(prefix, tag):
        return f"{{{NS[prefix]}}}{tag}"

    root = etree.Element(q("ssd", "SystemStructureDescription"), nsmap=NS,
                         name=name, version="1.0")
    system = etree.SubElement(root, q("ssd", "System"), name=name)
    if description:
        system.set("description", description)
    elements = etree.SubElement(system, q("ssd", "Elements"))
    used = {ref for c in connections for ref in c}
    for comp in components:
        md = read_model_description(str(comp.fmu), validate=False)
        e = etree.SubElement(elements, q("ssd", "Component"), name=comp.name,
                             source=f"resources/{comp.name}.fmu",
                             type="application/x-fmu-sharedlibrary")
        connectors = [v for v in md.modelVariables if v.causality in ("input", "output")
                      and (f"{comp.name}.{v.name}" in used)]
        if connectors:
            ce = etree.SubElement(e, q("ssd", "Connectors"))
            for v in connectors:
                c = etree.SubElement(ce, q("ssd", "Connector"), name=v.name, kind=v.causality)
                etree.SubElement(c, q("ssc", _type_element(v.type)))
        if comp.parameters:
            pbs = etree.SubElement(e, q("ssd", "ParameterBindings"))
            pb = etree.SubElement(pbs, q("ssd", "ParameterBinding"))
            pv = etree.SubElement(pb, q("ssd", "ParameterValues"))
            ps = etree.SubElement(pv, q("ssv", "ParameterSet"), version="1.0",
                                  name=comp.name)
            params = etree.SubElement(ps, q("ssv", "Parameters"))
            for pname, value in comp.parameters.items():
                p = etree.SubElement(params, q("ssv", "Parameter"), name=pname)
                etree.SubElement(p, q("ssv", _value_type(value)), value=_value_text(value))
    if connections:
        ce = etree.SubElement(system, q("ssd", "Connections"))
        for src, dst in connections:
            su, _, sv = src.partition(".")
            du, _, dv = dst.partition(".")
            etree.SubElement(ce, q("ssd", "Connection"), startElement=su, startConnector=sv,
                             endElement=du, endConnector=dv)
    de = etree.SubElement(root, q("ssd", "DefaultExperiment"), startTime="0.0",
                          stopTime=repr(float(stop_time)))
    anns = etree.SubElement(de, q("ssd", "Annotations"))
    ann = etree.SubElement(anns, q("ssc", "Annotation"), type=OSP_ANNOTATION)
    alg = etree.SubElement(ann, q("osp", "Algorithm"))
    etree.SubElement(alg, q("osp", "FixedStepAlgorithm"), baseStepSize=repr(float(step)))
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)


def validate_ssd(xml: bytes) -> list[str]:
    """Problems of an SSD against the SSP 1.0 schema (fmpy ships the XSDs), and of each
    inline parameter set against the parameter-values schema; [] when it is valid."""
    import fmpy.ssp
    from lxml import etree

    schema_dir = Path(fmpy.ssp.__file__).parent / "schema"
    root = etree.fromstring(xml)
    out = []
    for tree, xsd in [(root, "SystemStructureDescription.xsd")] + [
            (ps, "SystemStructureParameterValues.xsd")
            for ps in root.iter(f"{{{NS['ssv']}}}ParameterSet")]:
        schema = etree.XMLSchema(file=str(schema_dir / xsd))
        if not schema.validate(etree.ElementTree(tree)):
            out += [f"line {e.line}: {e.message}" for e in schema.error_log]
    return out


def write_ssp(path: str | Path, name: str, components: list[Component], connections, *,
              step: Fraction, stop_time: float, description: str = "") -> Path:
    """Write an SSP archive (validated against the schema before it is written)."""
    xml = system_structure(name, components, connections, step=step, stop_time=stop_time,
                           description=description)
    problems = validate_ssd(xml)
    if problems:  # pragma: no cover - what we write is valid; a guard for the future
        raise SspError("the SystemStructure.ssd does not validate: " + problems[0])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("SystemStructure.ssd", xml)
        for comp in components:
            z.write(comp.fmu, f"resources/{comp.name}.fmu")
    tmp.replace(path)
    return path


def export_scenario(scenario, path: str | Path, *, fmu=None) -> Path:
    """The scenario's loop as an SSP: the plant FMU and the controller FMU (with the
    reference and the sensor inside it), or the scenario's own [units] and
    [[connections]] when every unit of them is an FMU or the built-in plant."""
    from quadcosim.fmu import build_fmu

    from .controller_fmu import build_controller_fmu, scenario_parameters
    from .fmu_unit import FmuUnit
    from .units import POSE, PlantUnit

    if scenario.script:
        raise SspError("a scenario with [[script]] events cannot be exported: an SSP has no "
                       "place for them")
    if scenario.disturbance.gusts and not scenario.connections:
        raise SspError("a scenario with gusts cannot be exported: the disturbance unit is "
                       "built in and has no FMU")
    plant_fmu = Path(fmu) if fmu is not None else build_fmu()
    with tempfile.TemporaryDirectory(prefix="quadcosim-ssp-") as tmp:
        components = []
        if not scenario.connections and not scenario.units:
            ctl = build_controller_fmu(Path(tmp) / "Controller.fmu")
            try:
                ctl_params = scenario_parameters(scenario)
            except ValueError as e:
                raise SspError(str(e)) from None
            components = [Component("plant", plant_fmu, scenario.fmu_params()),
                          Component("controller", ctl, ctl_params)]
            connections = [(f"plant.{v}", f"controller.{v}") for v in POSE]
            connections += [(f"controller.w{i}_cmd", f"plant.w{i}_cmd") for i in range(1, 5)]
        else:
            units, connections = scenario.build(fmu=fmu)
            for u in units:
                if isinstance(u, FmuUnit):
                    components.append(Component(u.name, u.path, dict(u.parameters)))
                elif isinstance(u, PlantUnit):
                    components.append(Component(u.name, plant_fmu, dict(u.params)))
                elif any(u.name in (s.partition(".")[0], d.partition(".")[0])
                         for s, d in connections):
                    raise SspError(f"unit {u.name!r} is built in and has no FMU: an SSP can "
                                   "hold the plant and FMU units only")
        return write_ssp(path, scenario.name, components, connections,
                         step=scenario.simulation.T,
                         stop_time=float(scenario.simulation.stop_time),
                         description=scenario.description)


# ---- reading ---------------------------------------------------------------------------

@dataclass
class SspSystem:
    name: str
    units: list
    connections: list[tuple[str, str]]
    step: Fraction
    stop_time: float | None
    start_time: float
    folder: Path  # where the archive was unpacked (removed by close())

    def close(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def _step_of(text: str) -> Fraction:
    v = float(text)
    if not (v > 0 and math.isfinite(v)):
        raise SspError(f"baseStepSize = {text!r} must be a positive number of seconds")
    f = Fraction(v).limit_denominator(10**6)
    return f if abs(float(f) - v) <= 1e-12 * v else Fraction(v)


def _parse_value(param):
    t, v = param.type, param.value
    if t == "Real":
        return float(v)
    if t in ("Integer", "Enumeration"):
        return int(v)
    if t == "Boolean":
        return v in ("true", "1")
    return v


def load_ssp(path: str | Path, step: Fraction | None = None) -> SspSystem:
    """Read an SSP archive (validated by fmpy against the SSP 1.0 schema) into units and
    connections; one-line SspError for what cannot be run."""
    from fmpy.ssp.ssd import Component as SsdComponent
    from fmpy.ssp.ssd import System as SsdSystem
    from fmpy.ssp.ssd import read_ssd
    from lxml import etree

    from .fmu_unit import FmuError, FmuUnit
    from .system import check_connections

    path = Path(path)
    if not path.is_file():
        raise SspError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise SspError(f"{path}: not an SSP archive (not a zip file)")
    with zipfile.ZipFile(path) as z:
        if "SystemStructure.ssd" not in z.namelist():
            raise SspError(f"{path}: no SystemStructure.ssd in the archive")
        raw = z.read("SystemStructure.ssd")
    try:
        ssd = read_ssd(str(path))
    except Exception as e:
        raise SspError(f"{path}: {' '.join(str(e).split()[:40])}") from None
    root = etree.fromstring(raw)
    start_time, stop_time, step_found = 0.0, None, None
    de = root.find("ssd:DefaultExperiment", NS)
    if de is not None:
        start_time = float(de.get("startTime", 0.0))
        stop_time = float(de.get("stopTime")) if de.get("stopTime") is not None else None
        fs = de.find(f"ssd:Annotations/ssc:Annotation[@type='{OSP_ANNOTATION}']/"
                     "osp:Algorithm/osp:FixedStepAlgorithm", NS)
        if fs is not None and fs.get("baseStepSize"):
            step_found = _step_of(fs.get("baseStepSize"))
    step = step or step_found or Fraction(1, 14)

    system = ssd.system
    system_params = {}  # "component.variable" -> value, from bindings on the system
    for b in system.parameterBindings:
        for ps in b.parameterValues:
            for p in ps.parameters:
                system_params[p.name] = _parse_value(p)
    folder = Path(tempfile.mkdtemp(prefix="quadcosim-ssp-"))
    try:
        with zipfile.ZipFile(path) as z:
            z.extractall(folder)
        units = []
        for el in system.elements:
            if isinstance(el, SsdSystem):
                raise SspError(f"{path}: nested system {el.name!r}: only flat systems of "
                               "FMU components are run")
            if not isinstance(el, SsdComponent):
                continue
            if el.type not in (None, "application/x-fmu-sharedlibrary"):
                raise SspError(f"{path}: component {el.name!r} is of type {el.type}, not an "
                               "FMU")
            params = {}
            for b in el.parameterBindings:
                prefix = b.prefix or ""
                for ps in b.parameterValues:
                    for p in ps.parameters:
                        params[p.name.removeprefix(prefix)] = _parse_value(p)
            for key, value in system_params.items():
                if key.startswith(el.name + "."):
                    params[key[len(el.name) + 1:]] = value
            try:
                units.append(FmuUnit(el.name, folder / el.source, params))
            except FmuError as e:
                raise SspError(f"{path}: {e}") from None
        connections = []
        for c in system.connections:
            if c.startElement is None or c.endElement is None:
                raise SspError(f"{path}: a connection to the system's own connectors "
                               f"({c.startConnector} -> {c.endConnector}) is not supported")
            if getattr(c, "linearTransformation", None) is not None:
                raise SspError(f"{path}: connection {c.startElement}.{c.startConnector} -> "
                               f"{c.endElement}.{c.endConnector} has a transformation, "
                               "which is not supported")
            connections.append((f"{c.startElement}.{c.startConnector}",
                                f"{c.endElement}.{c.endConnector}"))
        problems = check_connections({u.name: u for u in units}, connections)
        if problems:
            raise SspError(f"{path}: {problems[0]}")
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return SspSystem(system.name or path.stem, units, connections, step, stop_time,
                     start_time, folder)


def run_ssp(path: str | Path, out_dir: str | Path | None, *, stop_time: float | None = None,
            realtime: float | None = None, progress: bool | None = None):
    """Run an SSP archive with the master; results.csv (the pose of a component named
    plant, and every connected value as "component.variable") and summary.json."""
    from .master import Master
    from .run import Progress, run_recorder, summary_json
    from .scenario import MAX_STEPS
    from .system import record_columns

    s = load_ssp(path)
    try:
        stop = stop_time if stop_time is not None else (s.stop_time or 10.0)
        n = int(round(Fraction(stop - s.start_time).limit_denominator(10**9) / s.step))
        if n < 1:
            raise SspError(f"{path}: the stop time {stop:g} s is not after the start time "
                           f"{s.start_time:g} s")
        if n > MAX_STEPS:
            raise SspError(f"{path}: {stop - s.start_time:g} s is {n:.3g} steps of "
                           f"{float(s.step):g} s; at most {MAX_STEPS:,} steps in one run")
        out = Path(out_dir) if out_dir is not None else None
        columns = record_columns(s.units, s.connections, True, {})
        recorder = run_recorder(out / "results.csv" if out else None, columns, realtime, n)
        obs = [recorder]
        if progress is not False:
            obs.append(Progress(n, float(s.step), enabled=progress))
        master = Master(s.units, s.connections, step=s.step, observers=obs,
                        realtime=realtime, t0=s.start_time)
        result = master.run(n)
    finally:
        s.close()
    summary = {"system": s.name, "status": result.status, "reason": result.reason,
               "steps": result.steps, "t_end": result.t_end, "step": float(s.step),
               "wall_time": result.wall_time, "realtime_factor": result.realtime_factor}
    files = []
    if out is not None:
        (out / "summary.json").write_text(summary_json(summary))
        files = [out / "results.csv", out / "summary.json"]
    return result, summary, recorder.data, files
