"""A sweep's summary: success overall and by axis, settle times, the worst runs."""

from __future__ import annotations

import math

import numpy as np

from .spec import Sweep, toml_value
from .store import _axis_type


def _quantiles(values: list[float]) -> dict | None:
    if not values:
        return None
    a = np.asarray(values, dtype=float)
    q = np.quantile(a, [0.05, 0.5, 0.95])
    return {"min": float(a.min()), "p5": float(q[0]), "median": float(q[1]),
            "p95": float(q[2]), "max": float(a.max()), "mean": float(a.mean())}


def axis_bins(sweep: Sweep, rows: list[dict], key: str, n_bins: int = 8) -> list[dict]:
    """Success per value of a grid axis, or per equal-width bin of a distribution axis."""
    if not sweep.spec.axes[key].random or _axis_type(sweep, key) in ("bool", "string"):
        groups: dict = {}
        for r in rows:
            groups.setdefault(toml_value(r[key]), []).append(r["passed"])
        order: dict[str, int] = {}
        for run in sweep.runs:
            order.setdefault(toml_value(run.values[key]), len(order))
        return [{"value": label, "runs": len(p), "success_rate": sum(p) / len(p)}
                for label, p in sorted(groups.items(), key=lambda kv: order.get(kv[0], 0))]
    vals = np.asarray([r[key] for r in rows], dtype=float)
    if vals.size == 0:
        return []
    lo, hi = float(vals.min()), float(vals.max())
    if lo == hi:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, vals, side="right") - 1, 0, n_bins - 1)
    out = []
    for b in range(n_bins):
        p = [rows[i]["passed"] for i in np.flatnonzero(idx == b)]
        out.append({"low": float(edges[b]), "high": float(edges[b + 1]), "runs": len(p),
                    "success_rate": (sum(p) / len(p)) if p else None})
    return out


def summarize_sweep(sweep: Sweep, rows: list[dict], wall_time: float | None = None,
                    n_worst: int = 5) -> dict:
    n = len(rows)
    passed = sum(r["passed"] for r in rows)
    errors = sum(r["status"] == "error" for r in rows)
    unit_failed = sum(r["status"] == "failed" for r in rows)
    settle = [r["settle_time"] for r in rows if r["settle_time"] is not None]
    checks: dict[str, int] = {}
    for r in rows:
        for c in filter(None, (r["checks_failed"] or "").split("; ")):
            checks[c] = checks.get(c, 0) + 1

    def badness(r):
        nfail = len(list(filter(None, (r["checks_failed"] or "").split("; "))))
        st = r["settle_time"]
        return (r["status"] != "error", r["status"] != "failed", r["passed"], -nfail,
                -(r["final_error"] if r["final_error"] is not None else math.inf),
                -(st if st is not None else math.inf))

    runs_by_index = {run.index: run for run in sweep.runs}
    worst = []
    for r in sorted(rows, key=badness)[:n_worst]:
        worst.append({
            "run": r["run"], "values": {k: r[k] for k in sweep.spec.axes},
            "status": r["status"], "passed": r["passed"],
            "checks_failed": r["checks_failed"], "error": r["error"],
            "settle_time": r["settle_time"], "final_error": r["final_error"],
            "command": sweep.command(runs_by_index[r["run"]])})
    rate = passed / n if n else None
    want = sweep.spec.expect.success_rate if sweep.spec.expect else None
    return {
        "sweep": sweep.name,
        "description": sweep.spec.description,
        "base_scenario": str(sweep.base_path),
        "seed": sweep.spec.seed,
        "samples": sweep.spec.samples,
        "axes": {k: sweep.spec.axes[k].model_dump(exclude_none=True) for k in sweep.spec.axes},
        "planned": len(sweep.runs),
        "done": n,
        "passed": passed,
        "failed_checks": n - passed - errors - unit_failed,
        "unit_failures": unit_failed,
        "errors": errors,
        "success_rate": rate,
        "expected_success_rate": want,
        "meets_expectation": None if want is None or rate is None or n < len(sweep.runs)
        else rate >= want,
        "settle_time": {"settled": len(settle), "never_settled": n - len(settle),
                        "distribution": _quantiles(settle)},
        "checks_failing": dict(sorted(checks.items(), key=lambda kv: -kv[1])),
        "by_axis": {k: axis_bins(sweep, rows, k) for k in sweep.spec.axes},
        "worst": worst,
        "wall_time": wall_time,
        "fmu_sha256": sweep.fmu_sha,
    }


def format_summary(s: dict) -> str:
    def f(v, spec=".3g"):
        return "-" if v is None else format(v, spec)

    lines = [f"# {s['sweep']}: {s['done']} of {s['planned']} runs",
             "", s["description"] or "", "",
             f"- passed: {s['passed']} ({f(s['success_rate'] and 100 * s['success_rate'], '.1f')}"
             f" %), failed checks: {s['failed_checks']}, unit failures: "
             f"{s['unit_failures']}, errors: {s['errors']}"]
    if s["expected_success_rate"] is not None:
        verdict = {True: "met", False: "NOT met", None: "not judged (sweep unfinished)"}
        lines.append(f"- expected success rate >= {s['expected_success_rate']:g}: "
                     f"{verdict[s['meets_expectation']]}")
    st = s["settle_time"]
    d = st["distribution"]
    lines.append(f"- settle time: {st['settled']} settled, {st['never_settled']} never"
                 + (f"; min {f(d['min'])} s, p5 {f(d['p5'])}, median {f(d['median'])}, "
                    f"p95 {f(d['p95'])}, max {f(d['max'])}" if d else ""))
    if s["checks_failing"]:
        lines += ["", "Checks that failed (runs):", ""]
        lines += [f"- {name}: {n}" for name, n in s["checks_failing"].items()]
    lines += ["", "Success by axis:", ""]
    for key, bins in s["by_axis"].items():
        cells = []
        for b in bins:
            label = b["value"] if "value" in b else f"[{b['low']:.4g}, {b['high']:.4g})"
            rate = "-" if b["success_rate"] is None else f"{100 * b['success_rate']:.0f}%"
            cells.append(f"{label}: {rate} of {b['runs']}")
        lines.append(f"- {key}: " + ", ".join(cells))
    lines += ["", "Worst runs:", ""]
    for w in s["worst"]:
        what = w["error"] or w["checks_failed"] or "all checks held"
        lines.append(f"- run {w['run']} ({w['status']}; {what}): "
                     + ", ".join(f"{k} = {toml_value(v)}" for k, v in w["values"].items()))
        lines.append(f"  `{w['command']}`")
    return "\n".join(lines) + "\n"
