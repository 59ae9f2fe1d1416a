"""The system a scenario describes: its units and connections, checked before a run.

Without ``[units]`` and ``[[connections]]`` a scenario is the built-in closed loop (plant
FMU, sensor, reference, disturbance, controller) with its fixed wiring. ``[units.NAME]``
adds an FMU unit, or replaces the built-in unit of that name; ``[[connections]]``, when
given, are the whole wiring. Every problem is one line (:class:`SystemError_`): an unknown
unit or variable (with the valid names), a connection from an input or to an output, a
type mismatch, an input connected twice, an algebraic loop, an FMU file that is missing,
corrupt or not co-simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .fmu_unit import FmuError, FmuUnit
from .master import ConnectionError_, Master
from .units import POSE

#: The built-in units, by name, in the order the master keeps them.
BUILTIN = ("plant", "sensor", "reference", "vehicle", "disturbance", "controller")


class SystemError_(ValueError):
    """The system cannot be built; ``lines`` holds one message per problem."""

    def __init__(self, lines: list[str]):
        self.lines = lines
        super().__init__("\n".join(lines))


@dataclass
class System:
    units: list
    connections: list[tuple[str, str]]
    declared: bool  # True: the scenario's [[connections]]; False: the default wiring
    warnings: list[str] = field(default_factory=list)


def _types(unit) -> dict[str, str]:
    return getattr(unit, "TYPES", None) or {}


def _type_of(unit, var: str) -> str:
    return _types(unit).get(var, "Real")  # the built-in units move Reals only


def check_connections(units: dict, connections: list[tuple[str, str]]) -> list[str]:
    """One line per problem of the connections among ``units`` (name -> unit)."""
    problems = []
    seen: dict[str, str] = {}
    names = ", ".join(units)
    for n, (src, dst) in enumerate(connections, 1):
        where = f"connection {n} (from = {src!r}, to = {dst!r})"
        ends = []
        for ref, kind, key in ((src, "output", "from"), (dst, "input", "to")):
            unit_name, _, var = ref.partition(".")
            unit = units.get(unit_name)
            if unit is None:
                problems.append(f"{where}: no unit {unit_name!r}; units: {names}")
                break
            own = unit.OUTPUTS if kind == "output" else unit.INPUTS
            other = unit.INPUTS if kind == "output" else unit.OUTPUTS
            if var not in own:
                if var in other:
                    other_kind = "input" if kind == "output" else "output"
                    problems.append(f"{where}: {ref} is an {other_kind}, '{key}' must name an "
                                    f"{kind}; {unit_name}'s {kind}s: {', '.join(own) or '-'}")
                else:
                    problems.append(f"{where}: unit {unit_name!r} has no {kind} {var!r}; its "
                                    f"{kind}s: {', '.join(own) or '-'}")
                break
            ends.append((unit, var))
        else:
            (su, sv), (du, dv) = ends
            ts, td = _type_of(su, sv), _type_of(du, dv)
            if ts != td:
                problems.append(f"{where}: type mismatch, {src} is {ts} and {dst} is {td}")
            elif ts == "String":
                problems.append(f"{where}: String variables cannot be connected (set them "
                                "as parameters)")
            if dst in seen:
                problems.append(f"{where}: input {dst} is already connected (from "
                                f"{seen[dst]!r}); an input takes one connection")
            else:
                seen[dst] = src
    return problems


def _fmu_path(scenario, path: str) -> Path:
    p = Path(path).expanduser()
    base = getattr(scenario, "_base_dir", None)
    return p if p.is_absolute() or base is None else base / p


def build_system(scenario, fmu=None, vehicle: bool | None = None) -> System:
    """The units and connections of a scenario (raises :class:`SystemError_`); with the
    vehicle in place of the reference if ``vehicle`` (None: if the scenario has one)."""
    builtin_list, default_wiring = scenario.builtin_units(fmu=fmu, vehicle=vehicle)
    builtin = {u.name: u for u in builtin_list}
    problems = []
    declared_units: dict[str, object] = {}
    for name, section in scenario.units.items():
        try:
            declared_units[name] = FmuUnit(name, _fmu_path(scenario, section.fmu),
                                           section.parameters)
        except FmuError as e:
            problems.append(f"[units.{name}]: {e}")
    for n, ev in enumerate(scenario.script):  # script events act on built-in units
        if (ev.modes or ev.manual) and "controller" in declared_units:
            problems.append(f"script.{n}: modes and manual values need the built-in "
                            "controller, and [units.controller] replaces it")
        if ev.reference and "reference" in declared_units:
            problems.append(f"script.{n}: a reference change needs the built-in reference, "
                            "and [units.reference] replaces it")
    if problems:
        raise SystemError_(problems)
    every = {**builtin, **declared_units}  # a declared unit replaces the built-in one
    declared = bool(scenario.connections)
    if declared:
        connections = [(c.from_, c.to) for c in scenario.connections]
        used = {"plant", "reference", *declared_units}
        used.update(ref.partition(".")[0] for c in connections for ref in c)
        suffix = ""
    else:
        connections = default_wiring
        used = set(every)
        suffix = (" (this is the default wiring: declare [[connections]] to wire the units "
                  "otherwise)") if declared_units else ""
    order = [n for n in BUILTIN if n in every] + [n for n in declared_units if n not in BUILTIN]
    units = {n: every[n] for n in order if n in used}
    problems = [p + suffix for p in check_connections(
        {n: every[n] for n in order}, connections)]
    if problems:
        raise SystemError_(problems)
    try:  # the master's own checks: two inputs, algebraic loops through feedthrough units
        Master(list(units.values()), connections)
    except (ConnectionError_, ValueError) as e:
        raise SystemError_([str(e) + suffix]) from None
    warnings = []
    if declared:
        connected = {dst for _, dst in connections}
        free = [f"{n}.{v}" for n, u in units.items() for v in u.INPUTS
                if f"{n}.{v}" not in connected]
        if free:
            warnings.append("unconnected inputs keep their start values: " + ", ".join(free))
    system = System(list(units.values()), connections, declared, warnings)
    scenario._warnings = list(warnings)
    return system


def record_columns(units, connections, declared: bool, default: dict[str, str]) -> dict:
    """results.csv's columns (name -> "unit.variable"): the default columns for the default
    wiring; otherwise the pose of the unit named plant (if it has one) and every connected
    value, under its "unit.variable" name."""
    if not declared:
        return default
    by_name = {u.name: u for u in units}
    cols = {}
    plant = by_name.get("plant")
    if plant is not None:
        for v in POSE:
            if v in plant.OUTPUTS:
                cols[v] = f"plant.{v}"
    for src, _ in connections:
        cols.setdefault(src, src)
    return cols
