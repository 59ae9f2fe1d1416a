"""``quadcosim verify``: check a scenario's ``[expect]`` criteria; a CI gate."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

from .scenario import Scenario


@dataclass(frozen=True)
class Check:
    scenario: str
    name: str
    expected: str
    actual: str
    passed: bool


def _fmt(v) -> str:
    if v is None:
        return "never"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _saturation(st: dict, short: bool = False) -> str:
    if st["time"] <= 0:
        return "never saturated"
    return (f"{st['time']:.3g} s saturated, last at {st['last']:.3g} s" if short else
            f"{st['time']:.4g} (last at {st['last']:.4g} s)")


def evaluate(scenario: Scenario, summary: dict) -> list[Check]:
    """The checks of the scenario's [expect] table against a run's summary."""
    exp = scenario.expect
    name = scenario.name
    if exp is None:
        return []
    checks: list[Check] = []

    def add(label, expected, actual, ok):
        checks.append(Check(name, label, expected, _fmt(actual), bool(ok)))

    completed = summary["status"] == "completed"
    if exp.completes:
        add("completes", "completed", summary["status"] + (
            f" ({summary['reason']})" if summary["reason"] else ""), completed)
    peak = summary["peak"]

    def le(label, actual, bound):
        add(label, f"<= {bound:g}", actual, actual is not None and actual <= bound)

    if exp.settle_time is not None:
        tol = summary["settle_tolerance"]
        band = f"{tol['position']:g} m" if tol.get("z") is None else \
            f"{tol['position']:g} m horizontally, {tol['z']:g} m in z"
        le(f"settle time (within {band}, {tol['psi']:g} rad) [s]",
           summary["settle_time"], exp.settle_time)
    if exp.final_error is not None:
        le("final position error [m]", summary["final_error"], exp.final_error)
    for axis in ("theta", "phi", "psi"):
        bound = getattr(exp, f"max_abs_{axis}")
        if bound is not None:
            le(f"max |{axis}| [rad]", peak[axis], bound)
    if exp.min_abs_psi is not None:
        add("max |psi| reached [rad]", f">= {exp.min_abs_psi:g}", peak["psi"],
            peak["psi"] is not None and peak["psi"] >= exp.min_abs_psi)
    if exp.min_z is not None:
        add("min z [m]", f">= {exp.min_z:g}", peak["min_z"],
            peak["min_z"] is not None and peak["min_z"] >= exp.min_z)
    if exp.max_z is not None:
        le("max z [m]", peak["max_z"], exp.max_z)
    c = scenario.controller
    if exp.tau_within_M1:
        for axis, M1 in (("theta", c.M_theta1), ("phi", c.M_phi1)):
            le(f"max |tau~_{axis}| (M_{axis}1) [rad/s^2]", peak[f"tau_{axis}"], M1 + 1e-12)
    sat = summary.get("saturation", {})
    for level in exp.saturated_levels:
        for axis in ("theta", "phi"):
            st = sat[axis][str(level)]
            add(f"level {level} of {axis} saturated [s]", "> 0", _saturation(st),
                st["time"] > 0)
    if exp.proof_phases:
        for axis, ph in summary["proof_phases"].items():
            M = ph["M"]
            what = {1: f"|{axis}_dot| <= {M[1]:g}", 2: f"|nu1| <= {M[2]:g}",
                    3: f"|nu2| <= {M[3]:g}"}
            for i in (1, 2, 3):
                key = f"T{i}"
                measured, bound = ph[key], ph["bound"][key]
                levels = (i, 4) if i == 3 else (i,)
                note = "; ".join(f"level {lv} " + _saturation(sat[axis][str(lv)], True)
                                 for lv in levels)
                left = ph["left_by"][key]
                if left is not None and left > 0:
                    note += f"; left it by {left:.2g} after"
                checks.append(Check(name, f"{key} of {axis}: {what[i]} reached [s]",
                                    f"<= {bound:.4g} (derived)",
                                    f"{_fmt(measured)} ({note})",
                                    measured is not None and measured <= bound))
            env = ph["angle_after_T2"]
            add(f"|{axis}| after T2 within M3 + (|{axis}(T2)| - M3) exp(-(t - T2)) "
                "[excess, rad]", "<= 0", None if env is None else env["excess"],
                env is not None and env["excess"] <= 0)
    if exp.max_tracking_error is not None:
        le(f"tracking error after {exp.tracking_after:g} s [m]",
           summary["max_tracking_error"], exp.max_tracking_error)
    _mission_checks(exp, summary.get("vehicle"), add, le)
    return checks


def _mission_checks(exp, vehicle: dict | None, add, le) -> None:
    """The vehicle's criteria: every mission item reached, in order (and by when), the
    end: landed and disarmed at home, and the first geofence breach's action."""
    if vehicle is None:
        if exp.mission_reached or exp.mission_within is not None or \
                exp.home_within is not None or exp.fence_action is not None:
            add("vehicle", "a vehicle", "none", False)
        return
    n = vehicle["mission_items"]
    seqs = [r["seq"] for r in vehicle["reached"]]
    in_order = n > 0 and seqs == list(range(n))
    if exp.mission_reached:
        add("mission items reached in order", ", ".join(map(str, range(n))),
            ", ".join(map(str, seqs)) if seqs else "none", in_order)
    if exp.mission_within is not None:
        le("last mission item reached at [s]",
           vehicle["reached"][-1]["t"] if in_order else None, exp.mission_within)
    if exp.home_within is not None:
        landed = vehicle["landed"] == "on_ground" and not vehicle["armed"]
        d = vehicle["distance_from_home"]
        add("landed and disarmed at home [m]",
            f"landed, disarmed, <= {exp.home_within:g} from home",
            f"{vehicle['landed'].replace('_', ' ')}, "
            f"{'armed' if vehicle['armed'] else 'disarmed'}, {d:.3g} from home",
            landed and d <= exp.home_within)
    if exp.fence_action is not None:
        breaches = vehicle.get("fence_breaches", [])
        first = breaches[0]["action"] if breaches else "no breach"
        add("geofence breach action", exp.fence_action,
            f"{first} at {breaches[0]['t']:.2f} s" if breaches else first,
            first == exp.fence_action)


def format_table(checks: list[Check]) -> str:
    if not checks:
        return "no [expect] criteria"
    w_s = max(len(c.scenario) for c in checks)
    w_n = max(len(c.name) for c in checks)
    w_e = max(len(c.expected) for c in checks)
    lines = []
    for c in checks:
        mark = "PASS" if c.passed else "FAIL"
        lines.append(f"{mark}  {c.scenario:<{w_s}}  {c.name:<{w_n}}  {c.expected:<{w_e}}  "
                     f"{c.actual}")
    return "\n".join(lines)


def write_junit(path: str | Path, checks: list[Check], times: dict[str, float]) -> None:
    """JUnit XML: a test suite per scenario, a test case per check."""
    root = ET.Element("testsuites", name="quadcosim verify")
    by_scn: dict[str, list[Check]] = {}
    for c in checks:
        by_scn.setdefault(c.scenario, []).append(c)
    for scn in times:
        cs = by_scn.get(scn, [])
        suite = ET.SubElement(root, "testsuite", name=scn, tests=str(len(cs)),
                              failures=str(sum(not c.passed for c in cs)), errors="0",
                              time=f"{times[scn]:.3f}")
        for c in cs:
            case = ET.SubElement(suite, "testcase", classname=f"scenario.{scn}", name=c.name)
            if not c.passed:
                f = ET.SubElement(case, "failure", message=f"expected {c.expected}, got "
                                                           f"{c.actual}")
                f.text = f"{c.name}: expected {c.expected}, got {c.actual}"
    tree = ET.ElementTree(root)
    ET.indent(tree)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tree.write(path, encoding="utf-8", xml_declaration=True)
