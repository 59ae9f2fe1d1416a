"""The ``quadcosim`` command."""

from __future__ import annotations

import argparse
import sys


def _fmu_build(args: argparse.Namespace) -> int:
    if args.controller:
        return _fmu_build_controller(args)
    from quadcosim.fmu import BuildError, build_fmu

    try:
        path = build_fmu(args.output, binary=not args.sources_only, force=args.force)
    except BuildError as e:
        print(f"quadcosim fmu build: {e}", file=sys.stderr)
        return 1
    print(path)
    return 0


def _fmu_build_controller(args: argparse.Namespace) -> int:
    from quadcosim.cosim.controller_fmu import build_controller_fmu

    if args.sources_only:
        print("quadcosim fmu build: --sources-only is for the plant; the controller FMU is "
              "Python", file=sys.stderr)
        return 2
    try:
        path = build_controller_fmu(args.output or "Controller.fmu")
    except OSError as e:
        print(f"quadcosim fmu build: {args.output}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(path)
    return 0


def _ssp_export(args: argparse.Namespace) -> int:
    from quadcosim.cosim.ssp import SspError, export_scenario

    scenario = _load(args.scenario, args)
    if scenario is None:
        return 2
    try:
        path = export_scenario(scenario, args.output)
    except SspError as e:
        print(f"quadcosim ssp export: {args.scenario}: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"quadcosim ssp export: {args.output}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(path)
    return 0


def _run_ssp(args: argparse.Namespace) -> int:
    from quadcosim.cosim.ssp import SspError, run_ssp

    for flag in ("set", "mavlink"):
        if getattr(args, flag, None):
            print(f"quadcosim: --{flag} is for scenario files, not SSP archives",
                  file=sys.stderr)
            return 2
    from pathlib import Path

    out = args.out or f"results/{Path(args.scenario).stem}"
    try:
        result, _summary, _data, files = run_ssp(
            args.scenario, out, stop_time=args.stop_time, realtime=args.realtime,
            progress=False if args.no_progress else None)
    except SspError as e:
        print(f"quadcosim: {e}", file=sys.stderr)
        return 2
    r = result
    print(f"{Path(args.scenario).name}: {r.status} at t = {r.t_end:.3f} s ({r.steps} steps, "
          f"{r.wall_time:.2f} s wall, real-time factor {r.realtime_factor:.1f})")
    if r.status == "failed":
        print(f"quadcosim: {r.reason}", file=sys.stderr)
    for f in files:
        print(f"  wrote {f}")
    return {"completed": 0, "failed": 1}.get(r.status, 130)


def _fmu_info(args: argparse.Namespace) -> int:
    from quadcosim.fmu import REALS, build_fmu, value_references

    print(f"FMU: {build_fmu()}")
    vrs = value_references()
    for v in REALS:
        if v.causality in ("input", "output", "parameter"):
            print(f"  {v.causality:9s} {v.name:12s} vr={vrs[v.name]:<3d} [{v.unit}] "
                  f"{v.description}")
    return 0


def _load(path, args):
    from quadcosim.cosim.scenario import ScenarioError, load

    try:
        return load(path, getattr(args, "set", None) or [],
                    stop_time=getattr(args, "stop_time", None))
    except ScenarioError as e:
        for line in e.lines:
            print(f"quadcosim: {line}", file=sys.stderr)
        return None


def _run(args: argparse.Namespace) -> int:
    from quadcosim.cosim.run import run_scenario

    if args.scenario.lower().endswith(".ssp"):
        return _run_ssp(args)
    scenario = _load(args.scenario, args)
    if scenario is None:
        return 2
    for warning in scenario._warnings:
        print(f"quadcosim: warning: {warning}", file=sys.stderr)
    out = args.out or f"results/{scenario.name}"
    realtime = args.realtime
    observers = []
    if args.mavlink:
        from pathlib import Path

        from quadcosim.mavlink_bridge.bridge import MavlinkBridge

        observers.append(MavlinkBridge(args.mavlink, tlog=Path(out) / f"{scenario.name}.tlog",
                                       armed=True, take_reference=False))
    output = run_scenario(scenario, out, realtime=realtime,
                          progress=False if args.no_progress else None,
                          figures=not args.no_figures, observers=observers)
    r, s = output.result, output.summary
    print(f"{scenario.name}: {r.status} at t = {r.t_end:.3f} s ({r.steps} steps, "
          f"{r.wall_time:.2f} s wall, real-time factor {r.realtime_factor:.1f}"
          + (f", {r.deadline_misses} deadline misses" if realtime else "") + ")")
    if r.status == "failed":
        print(f"quadcosim: {r.reason}", file=sys.stderr)
    settle = s["settle_time"]
    print(f"  settle time {settle:.2f} s" if settle is not None else "  did not settle",
          f"| final error {s['final_error']:.3g} m" if s["final_error"] is not None else "")
    for f in output.files:
        print(f"  wrote {f}")
    return {"completed": 0, "failed": 1}.get(r.status, 130)


def _serve(args: argparse.Namespace) -> int:
    from quadcosim.mavlink_bridge.serve import DEFAULT_URLS, parse_home, serve_scenario

    scenario = _load(args.scenario, args)
    if scenario is None:
        return 2
    try:
        home = parse_home(args.home)
    except ValueError as e:
        print(f"quadcosim: {e}", file=sys.stderr)
        return 2
    key = None
    if args.signing_key:
        import hashlib

        try:
            raw = open(args.signing_key, "rb").read().strip()
        except OSError as e:
            print(f"quadcosim: --signing-key: {e}", file=sys.stderr)
            return 2
        key = raw if len(raw) == 32 else hashlib.sha256(raw).digest()
    urls = args.mavlink or DEFAULT_URLS
    out = args.out or f"results/{scenario.name}-serve"
    print(f"serving {scenario.name} on {', '.join(urls)} (Ctrl-C to stop)", flush=True)
    result, _bridge = serve_scenario(
        scenario, urls, home=home, autopilot=args.autopilot, out_dir=out,
        realtime=args.realtime, signing_key=key, stop_after=args.duration)
    print(f"stopped at t = {result.t_end:.2f} s: {result.reason or result.status}; "
          f"real-time factor {result.realtime_factor:.3f}, "
          f"{result.deadline_misses} deadline misses; results in {out}")
    if result.status == "failed":
        print(f"quadcosim: {result.reason}", file=sys.stderr)
        return 1
    return 0


def _verify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from quadcosim.cosim.run import run_scenario
    from quadcosim.cosim.sweep import is_sweep_spec
    from quadcosim.cosim.verify import evaluate, format_table, write_junit

    paths = []
    for p in args.scenarios:
        p = Path(p)
        if p.is_dir():  # a folder's sweep specs are for `quadcosim sweep`
            paths += [f for f in sorted(p.glob("*.toml")) if not is_sweep_spec(f)]
        else:
            paths.append(p)
    scenarios, bad = [], False
    for p in paths:
        s = _load(p, args)
        if s is None:
            bad = True
        else:
            scenarios.append(s)
    if not paths:
        print("quadcosim: verify: no scenario files in " + ", ".join(args.scenarios),
              file=sys.stderr)
        return 2
    names = [s.name for s in scenarios]
    for name in sorted({n for n in names if names.count(n) > 1}):
        print(f"quadcosim: verify: two scenarios are named {name!r} (the reports are keyed "
              "by name)", file=sys.stderr)
        bad = True
    if bad:
        return 2
    checks, times = [], {}
    for s in scenarios:
        out = Path(args.out) / s.name if args.out else None
        output = run_scenario(s, out, progress=False, figures=out is not None)
        times[s.name] = output.result.wall_time
        found = evaluate(s, output.summary)
        checks += found
        print(format_table(found) if found else f"----  {s.name}  (no [expect] criteria)")
    if args.junit:
        write_junit(args.junit, checks, times)
    failed = sum(not c.passed for c in checks)
    print(f"{len(checks) - failed} passed, {failed} failed")
    return 1 if failed else 0


def _sweep(args: argparse.Namespace) -> int:
    from quadcosim.cosim.sweep import (
        SpecError,
        SweepInterrupted,
        load_spec,
        local_workers,
        run_sweep,
    )

    if args.workers is not None and args.workers < 1:
        print("quadcosim: sweep: --workers must be >= 1", file=sys.stderr)
        return 2
    if args.workers is not None and args.scheduler:
        print("quadcosim: sweep: --workers is for the local pool; a --scheduler's cluster "
              "has its own workers", file=sys.stderr)
        return 2
    try:
        sweep = load_spec(args.spec, seed=args.seed, samples=args.samples)
        out = args.out or f"results/sweeps/{sweep.name}"
        where = f"the Dask cluster at {args.scheduler}" if args.scheduler else \
            f"{local_workers(args.workers)} local worker process(es)"
        print(f"{sweep.name}: {len(sweep.runs)} runs of {sweep.base_path} on {where}, "
              f"into {out}", flush=True)
        output = run_sweep(sweep, out, workers=args.workers, scheduler=args.scheduler,
                           progress=False if args.no_progress else None,
                           figures=not args.no_figures)
    except SpecError as e:
        for line in e.lines:
            print(f"quadcosim: {line}", file=sys.stderr)
        return 2
    except SweepInterrupted as e:
        o = e.output
        print(f"interrupted: {len(o.rows)} of {o.summary['planned']} runs done (kept in "
              f"{out}); run the same command again to do the rest", file=sys.stderr)
        return 130
    except KeyboardInterrupt:  # before the runs started, or while the files were written
        print("interrupted; the runs done are kept: run the same command again",
              file=sys.stderr)
        return 130
    s = output.summary
    rate = s["success_rate"]
    print(f"{output.executed} runs done, {output.reused} found done in {out}; "
          f"passed {s['passed']} of {s['done']}"
          + (f" ({100 * rate:.1f} %)" if rate is not None else "")
          + f"; unit failures {s['unit_failures']}, errors {s['errors']}"
          + (f"; {s['runs_per_second']:.1f} runs/s" if s["runs_per_second"] else ""))
    d = s["settle_time"]["distribution"]
    if d:
        print(f"  settle time: median {d['median']:.2f} s, p95 {d['p95']:.2f} s, "
              f"max {d['max']:.2f} s; {s['settle_time']['never_settled']} never settled")
    for w in s["worst"][:3]:
        if not w["passed"]:
            print(f"  worst: run {w['run']}: {w['error'] or w['checks_failed']}\n"
                  f"    {w['command']}")
    for f in output.files:
        print(f"  wrote {f}")
    status = 0
    if s["meets_expectation"] is False:
        print(f"quadcosim: sweep: success rate {rate:.3f} is below the expected "
              f"{s['expected_success_rate']:g}", file=sys.stderr)
        status = 1
    if s["errors"]:
        print(f"quadcosim: sweep: {s['errors']} run(s) could not run (status error: invalid "
              "parameters, a crash); see the table's error column", file=sys.stderr)
        status = 1
    return status


def _analyze(args: argparse.Namespace) -> int:
    import json

    scenario = _load(args.scenario, args)
    if scenario is None:
        return 2
    from quadcosim.cosim.analysis import format_report, pole_placement_gains, report

    c = scenario.controller
    gains = c.gains().as_mapping()
    rep = report(gains, c.mass, T=float(scenario.simulation.T), g=c.g)
    print(format_report(rep))
    poles = tuple(args.poles)
    placed = pole_placement_gains(c.mass, altitude_poles=poles, yaw_poles=poles)
    print(f"\npole placement, double pole at s = {poles[0]:g} (m = {c.mass:g} kg): "
          + ", ".join(f"{k} = {v:.4g}" for k, v in placed.items())
          + "   (scenario: " + ", ".join(f"{k} = {gains[k]:.4g}" for k in placed) + ")")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"scenario": scenario.name, "report": rep, "pole_placement": placed},
                      f, indent=2)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from quadcosim import __version__

    p = argparse.ArgumentParser(prog="quadcosim", description=__doc__)
    p.add_argument("--version", action="version", version=f"quadcosim {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fmu = sub.add_parser("fmu", help="build or describe the plant FMU")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = fsub.add_parser("build", help="build Quadrotor.fmu (cached by source hash)")
    b.add_argument("-o", "--output", metavar="PATH",
                   help="write the .fmu here (a file or a folder); default: print the "
                        "cached FMU's path")
    b.add_argument("--sources-only", action="store_true",
                   help="write a source FMU without a binary, for other platforms")
    b.add_argument("--force", action="store_true", help="rebuild even if cached")
    b.add_argument("--controller", action="store_true",
                   help="build the controller (with its reference and sensor) as an FMU "
                        "instead, with pythonfmu: Controller.fmu by default")
    b.set_defaults(func=_fmu_build)
    i = fsub.add_parser("info", help="list the FMU's variables")
    i.set_defaults(func=_fmu_info)

    x = sub.add_parser("ssp", help="SSP 1.0 archives of a scenario's loop")
    xsub = x.add_subparsers(dest="ssp_command", required=True, metavar="ACTION")
    xe = xsub.add_parser("export", help="write the scenario's units and connections as an "
                                        "SSP (the FMUs, parameters, default experiment)")
    xe.add_argument("scenario", help="a scenario file (TOML)")
    xe.add_argument("-o", "--output", required=True, metavar="FILE.ssp", help="the archive")
    xe.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a key")
    xe.set_defaults(func=_ssp_export)

    r = sub.add_parser("run", help="run a scenario: results.csv, summary.json, figures; or "
                                   "an SSP archive of co-simulation FMUs")
    r.add_argument("scenario", help="a scenario file (TOML), e.g. scenarios/hover.toml, or an "
                                    "SSP archive (FILE.ssp)")
    r.add_argument("--out", metavar="DIR", help="output folder (default results/NAME)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set controller.a_z1=3 (repeatable)")
    r.add_argument("--stop-time", type=float, metavar="S", help="override the stop time")
    r.add_argument("--realtime", nargs="?", type=float, const=1.0, metavar="FACTOR",
                   help="pace to wall-clock time (times FACTOR, default 1)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--no-figures", action="store_true", help="skip fig4.png and fig5.png")
    r.add_argument("--mavlink", action="append", metavar="URL",
                   help="also stream the run on MAVLink (pymavlink connection string, "
                        "e.g. udpout:127.0.0.1:14550; repeatable)")
    r.set_defaults(func=_run)

    sv = sub.add_parser("serve", help="the scenario's vehicle live on MAVLink, in real time, "
                                      "until Ctrl-C")
    sv.add_argument("scenario", help="a scenario file (TOML)")
    sv.add_argument("--mavlink", action="append", metavar="URL",
                    help="pymavlink connection string (repeatable); default "
                         "udpout:127.0.0.1:14550 (where QGroundControl listens)")
    sv.add_argument("--home", metavar="LAT,LON,ALT", help="home position (default "
                    "49.4017,2.7956,0)")
    sv.add_argument("--autopilot", choices=("px4", "generic"), default="px4",
                    help="the dialect the vehicle speaks (default px4)")
    sv.add_argument("--signing-key", metavar="FILE",
                    help="MAVLink 2 signing: a 32-byte key, or any text whose SHA-256 is used")
    sv.add_argument("--realtime", type=float, default=1.0, metavar="FACTOR",
                    help="real-time factor (default 1)")
    sv.add_argument("--duration", type=float, metavar="S",
                    help="stop after S wall-clock seconds")
    sv.add_argument("--out", metavar="DIR", help="folder for results.csv and the .tlog")
    sv.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a key")
    sv.set_defaults(func=_serve)

    v = sub.add_parser("verify", help="check scenarios' [expect] criteria (exit 1 on failure)")
    v.add_argument("scenarios", nargs="+", metavar="SCENARIO",
                   help="scenario files or folders of them")
    v.add_argument("--junit", metavar="FILE", help="write a JUnit XML report")
    v.add_argument("--out", metavar="DIR", help="also keep each run's files in DIR/NAME")
    v.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a key in every scenario (repeatable)")
    v.set_defaults(func=_verify)

    w = sub.add_parser("sweep", help="many runs of a scenario over grids or distributions "
                                     "(a local pool or a Dask cluster): a table, a summary")
    w.add_argument("spec", help="a sweep spec (TOML), e.g. scenarios/robustness.toml")
    w.add_argument("--out", metavar="DIR",
                   help="output folder (default results/sweeps/NAME); rerunning into it "
                        "skips the runs already done")
    w.add_argument("--workers", type=int, metavar="N",
                   help="local worker processes (default: this machine's cores)")
    w.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing dask.distributed cluster, e.g. "
                        "tcp://127.0.0.1:8786")
    w.add_argument("--seed", type=int, help="override the spec's seed")
    w.add_argument("--samples", type=int, metavar="N", help="override the spec's samples")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    w.add_argument("--no-figures", action="store_true",
                   help="skip success.png and settle_time.png")
    w.set_defaults(func=_sweep)

    a = sub.add_parser("analyze", help="linearised loops of a scenario (python-control): "
                                       "poles, discrete loop at T, margins, SI gains")
    a.add_argument("scenario", help="a scenario file (TOML)")
    a.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a key")
    a.add_argument("--poles", type=float, nargs=2, default=(-2.0, -2.0), metavar="P",
                   help="poles for the altitude and yaw pole placement (default -2 -2)")
    a.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    a.set_defaults(func=_analyze)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
