"""The ``quadcosim`` command."""

from __future__ import annotations

import argparse
import gc
import math
import os
import re
import signal
import sys
import threading

#: --realtime: from a hundred times slower than real time (a stop, which takes effect at
#: the next communication point, then takes up to 100 T of wall-clock time) to 10^6 faster.
MIN_REALTIME, MAX_REALTIME = 0.01, 1e6
#: --workers: at most this many local processes per core.
WORKERS_PER_CORE = 4
#: --signing-key: the longest key file read.
MAX_KEY_FILE = 4096
#: --mavlink: the pymavlink connection strings the bridge is given (a host and a port).
MAVLINK_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")
_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,252})?")


class _Parser(argparse.ArgumentParser):
    """argparse with every error as one line (and exit 2)."""

    def error(self, message):
        m = re.match(r"argument ([^:]+): (.*)", message, re.S)
        if m and m[2].startswith(tuple(m[1].split("/"))):  # the message names the flag
            message = m[2]
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _fail(message: str):
    return argparse.ArgumentTypeError(message)


def _float(flag: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise _fail(f"{flag} {text!r}: not a number") from None
    if not math.isfinite(v):
        raise _fail(f"{flag} {text}: must be a finite number")
    return v


def _int(flag: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise _fail(f"{flag} {text[:40]!r}: not an integer") from None


def _positive(flag: str, lo: float = 0.0, hi: float = math.inf):
    """A finite number > 0 (and within [lo, hi])."""
    def parse(text: str) -> float:
        v = _float(flag, text)
        if not v > 0:
            raise _fail(f"{flag} {text}: must be > 0")
        if not lo <= v <= hi:
            raise _fail(f"{flag} {text}: must be from {lo:g} to {hi:g}")
        return v
    return parse


def mavlink_url(text: str) -> str:
    """A --mavlink URL: SCHEME:HOST:PORT with SCHEME one of MAVLINK_SCHEMES (udpin binds
    HOST:PORT and answers whoever sends; udpout sends to HOST:PORT; tcp connects to a
    server; tcpin listens); SCHEME://HOST:PORT (MAVSDK's spelling) is read the same."""
    scheme, sep, rest = text.partition(":")
    rest = rest.removeprefix("//")
    host, sep2, port = rest.rpartition(":")
    if scheme not in MAVLINK_SCHEMES or not sep or not sep2:
        raise _fail(f"--mavlink {text[:80]!r}: expected SCHEME:HOST:PORT with SCHEME one of "
                    f"{', '.join(MAVLINK_SCHEMES)}, e.g. udpout:127.0.0.1:14550")
    if not _HOST.fullmatch(host):
        raise _fail(f"--mavlink {text[:80]!r}: {host[:80]!r} is not a host name or an IPv4 "
                    "address")
    if not (port.isascii() and port.isdigit() and len(port) <= 5 and 1 <= int(port) <= 65535):
        raise _fail(f"--mavlink {text[:80]!r}: the port must be a number from 1 to 65535")
    return f"{scheme}:{host}:{int(port)}"


def _home(text: str):
    from quadcosim.mavlink_bridge.serve import parse_home

    try:
        return parse_home(text)
    except ValueError as e:
        msg = str(e)
        raise _fail(msg if msg.startswith("--home") else
                    f"--home {text[:80]!r}: expected LAT,LON,ALT (degrees, degrees, metres)") \
            from None


def _signing_key(text: str) -> bytes:
    """The file's 32 bytes, or the SHA-256 of its (stripped) text."""
    import hashlib

    try:
        with open(text, "rb") as f:
            raw = f.read(MAX_KEY_FILE + 1)
    except (OSError, ValueError) as e:
        raise _fail(f"--signing-key {text!r}: {getattr(e, 'strerror', None) or e}") from None
    if len(raw) > MAX_KEY_FILE:
        raise _fail(f"--signing-key {text!r}: longer than {MAX_KEY_FILE} bytes")
    raw = raw.strip()
    if not raw:
        raise _fail(f"--signing-key {text!r}: the file is empty")
    return raw if len(raw) == 32 else hashlib.sha256(raw).digest()


def _path(flag: str, folder: bool | None = None):
    """A path to write: not empty, no NUL; a folder (True) or a file (False) if it exists."""
    def parse(text: str) -> str:
        if not text or "\0" in text:
            raise _fail(f"{flag} {text!r}: not a path")
        if folder is True and os.path.exists(text) and not os.path.isdir(text):
            raise _fail(f"{flag} {text}: is a file, not a folder")
        if folder is False and os.path.isdir(text):
            raise _fail(f"{flag} {text}: is a folder, not a file")
        return text
    return parse


def _assignment(text: str) -> str:
    from quadcosim.cosim.scenario import ScenarioError, parse_assignment

    try:
        parse_assignment(text)
    except ScenarioError as e:
        raise _fail(e.lines[0]) from None
    return text


def _workers(text: str) -> int:
    n = _int("--workers", text)
    most = WORKERS_PER_CORE * (os.cpu_count() or 1)
    if n < 1:
        raise _fail(f"--workers must be >= 1 (got {n})")
    if n > most:
        raise _fail(f"--workers {n}: at most {most} ({WORKERS_PER_CORE} per core)")
    return n


def _seed(text: str) -> int:
    n = _int("--seed", text)
    if n < 0:
        raise _fail(f"--seed {n}: must be >= 0")
    return n


def _samples(text: str) -> int:
    from quadcosim.cosim.sweep import MAX_RUNS

    n = _int("--samples", text)
    if not 1 <= n <= MAX_RUNS:
        raise _fail(f"--samples {n}: must be from 1 to {MAX_RUNS:,} (it replaces the spec's "
                    "key 'samples')")
    return n


def _scheduler(text: str) -> str:
    m = re.fullmatch(r"(?:([a-z]+)://)?([^:/\s]+):(\d{1,5})", text)
    if not m or not 1 <= int(m[3]) <= 65535:
        raise _fail(f"--scheduler {text[:80]}: expected a Dask scheduler's address, "
                    "[tcp://]HOST:PORT, e.g. tcp://127.0.0.1:8786")
    return text


def _pole(text: str) -> float:
    v = _float("--poles", text)
    if not v < 0:
        raise _fail(f"--poles {text}: a pole of a stable loop is negative")
    return v


class _StopOnSignals:
    """SIGINT and SIGTERM during ``quadcosim run``: the run stops at its next communication
    point (or at its first, if the signal came during the set-up) and ends as any run
    does, results.csv, summary.json and the figures written. An observer of the run."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.received: list[int] = []
        self.master = None
        self.old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self.old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h)

    def _handle(self, signum, _frame):
        self.received.append(signum)
        if self.master is not None:
            self.master.request_stop(f"stopped by {signal.Signals(signum).name}")

    def on_start(self, master) -> None:
        self.master = master
        if self.received:
            master.request_stop(f"stopped by {signal.Signals(self.received[0]).name}")

    def on_step(self, master, k, t) -> None: ...

    def on_stop(self, master, result) -> None:
        self.master = None  # from here a signal is only noted: the files are being written


class _CollectFromStart:
    """An observer: the garbage collector, off since the command started (:func:`main`),
    on again at the run's start, once the objects made until then are frozen
    (:func:`gc.freeze`). Those (the modules of numpy, pydantic, fmpy and the project, the
    scenario, the units) live as long as the process, and a collection during the
    start-up walks them again each time: about 30 ms of the 250 ms of processor time of
    ``quadcosim run`` on the hover scenario, measured. Frozen, no later collection walks
    them; what the run makes is collected as usual."""

    def on_start(self, master) -> None:
        _collect_from_here()

    def on_step(self, master, k, t) -> None: ...

    def on_stop(self, master, result) -> None: ...


#: main() turned the garbage collector off (and _collect_from_here has not turned it on)
_collector_off = False


def _collect_from_here() -> None:
    """The collector on, with everything alive frozen, if :func:`main` turned it off."""
    global _collector_off
    if _collector_off:
        _collector_off = False
        gc.freeze()
        gc.enable()


class _Signalled(BaseException):
    """A stop signal outside a run's own handling (set-up, FMU build)."""

    def __init__(self, signum: int):
        self.signum = signum


def _raise_signalled(signum, _frame):
    raise _Signalled(signum)


def _fmu_build(args: argparse.Namespace) -> int:
    if args.controller:
        return _fmu_build_controller(args)
    from quadcosim.fmu import BuildError, build_fmu

    try:
        path = build_fmu(args.output, binary=not args.sources_only, force=args.force)
    except BuildError as e:
        print(f"quadcosim fmu build: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"quadcosim fmu build: cannot write {e.filename or args.output}: "
              f"{e.strerror or e}", file=sys.stderr)
        return 2
    print(path)
    return 0


def _fmu_build_controller(args: argparse.Namespace) -> int:
    from quadcosim.cosim.controller_fmu import build_controller_fmu

    if args.sources_only:
        print("quadcosim fmu build: --sources-only is for the plant; the controller FMU is "
              "Python", file=sys.stderr)
        return 2
    out = args.output or "Controller.fmu"
    try:
        path = build_controller_fmu(out)
    except OSError as e:
        print(f"quadcosim fmu build: {out}: {e.strerror or e}", file=sys.stderr)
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
    _collect_from_here()  # (run_ssp takes no observers)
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


def _make_folder(out: str) -> bool:
    from pathlib import Path

    try:
        Path(out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"quadcosim: cannot create the output folder {out}: {e.strerror or e}",
              file=sys.stderr)
        return False
    return True


def _os_error(e: OSError, urls: list[str], opened: int | None = None) -> str:
    """One line for an OSError of a run: a file that could not be written, or a --mavlink
    link that could not be opened (the first ``opened`` of ``urls`` were)."""
    if e.filename:
        return f"cannot write {e.filename}: {e.strerror or e}"
    which = urls[opened] if opened is not None and opened < len(urls) else " or ".join(urls)
    return f"--mavlink {which}: cannot be opened: {e.strerror or e}"


def _run(args: argparse.Namespace) -> int:
    if args.scenario.lower().endswith(".ssp"):
        return _run_ssp(args)
    if args.no_figures:
        return _run_scenario(args, False)
    # first of all: the child that draws the figures loads matplotlib meanwhile; it is a
    # fork of this process (one thread here, and one BLAS thread: main set it) made once
    # numpy is imported, which both need
    import numpy  # noqa: F401

    from quadcosim.cosim.figure_job import FigureJob

    with FigureJob.start(fork=True) as figures:
        return _run_scenario(args, figures)


def _run_scenario(args: argparse.Namespace, figures) -> int:
    from quadcosim.cosim.figure_job import FigureError
    from quadcosim.cosim.run import run_scenario

    scenario = _load(args.scenario, args)
    if scenario is None:
        return 2
    for warning in scenario._warnings:
        print(f"quadcosim: warning: {warning}", file=sys.stderr)
    out = args.out or f"results/{scenario.name}"  # a name is one safe folder name
    if not _make_folder(out):
        return 2
    realtime = args.realtime
    observers, bridge = [], None
    if args.mavlink:
        from pathlib import Path

        from quadcosim.mavlink_bridge.bridge import MavlinkBridge

        # a scenario with a vehicle takes commands; without one, the run streams
        bridge = MavlinkBridge(args.mavlink, tlog=Path(out) / f"{scenario.name}.tlog")
        observers.append(bridge)
    try:
        with _StopOnSignals() as stop:
            output = run_scenario(scenario, out, realtime=realtime,
                                  progress=False if args.no_progress else None,
                                  figures=figures,
                                  observers=[_CollectFromStart(), stop, *observers])
    except OSError as e:
        print(f"quadcosim: {_os_error(e, args.mavlink or [], bridge and len(bridge.links))}",
              file=sys.stderr)
        return 1
    except FigureError as e:  # results.csv and summary.json are written
        print(f"quadcosim: {e}", file=sys.stderr)
        return 1
    r, s = output.result, output.summary
    print(f"{scenario.name}: {r.status} at t = {r.t_end:.3f} s ({r.steps} steps, "
          f"{r.wall_time:.2f} s wall, real-time factor {r.realtime_factor:.1f}"
          + (f", {r.deadline_misses} deadline misses" if realtime else "") + ")")
    if r.status == "failed":
        print(f"quadcosim: {r.reason}", file=sys.stderr)
    settle = s["settle_time"]
    print(f"  settle time {settle:.2f} s" if settle is not None else "  did not settle",
          f"| final error {s['final_error']:.3g} m" if s["final_error"] is not None else "")
    for c in s.get("vehicle", {}).get("commands", []):
        if not c["accepted"]:
            print(f"  t = {c['t']:.2f} s: {c['command']} refused: {c['reason']}")
    for f in output.files:
        print(f"  wrote {f}")
    if stop.received:
        sig = stop.received[0]
        print(f"quadcosim: stopped by {signal.Signals(sig).name} at t = {r.t_end:.3f} s; "
              "the files above hold the run up to there", file=sys.stderr)
        return 128 + sig
    return {"completed": 0, "failed": 1}.get(r.status, 130)


def _serve(args: argparse.Namespace) -> int:
    from quadcosim.mavlink_bridge.serve import DEFAULT_HOME, DEFAULT_URLS, serve_scenario

    scenario = _load(args.scenario, args)
    if scenario is None:
        return 2
    urls = args.mavlink or DEFAULT_URLS
    out = args.out or f"results/{scenario.name}-serve"
    if not _make_folder(out):
        return 2
    print(f"serving {scenario.name} on {', '.join(urls)} (Ctrl-C to stop)", flush=True)
    try:
        result, _bridge = serve_scenario(
            scenario, urls, home=args.home or DEFAULT_HOME, autopilot=args.autopilot,
            out_dir=out, realtime=args.realtime, signing_key=args.signing_key,
            stop_after=args.duration)
    except OSError as e:
        print(f"quadcosim: {_os_error(e, urls)}", file=sys.stderr)
        return 1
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
    if args.out and not _make_folder(args.out):
        return 2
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
    # with --out, one figure process (a fork of this one, where that is safe) draws every
    # scenario's figures in turn, while the next scenario runs
    from quadcosim.cosim.figure_job import FigureError, FigureJob

    figures = FigureJob.start(fork=True) if args.out else None
    try:
        for s in scenarios:
            out = Path(args.out) / s.name if args.out else None
            output = run_scenario(s, out, progress=False,
                                  figures=figures if figures is not None else False,
                                  observers=[_CollectFromStart()], wait_figures=False)
            times[s.name] = output.result.wall_time
            found = evaluate(s, output.summary)
            checks += found
            print(format_table(found) if found else f"----  {s.name}  (no [expect] criteria)")
        drawn = True
        if figures is not None and figures.submitted:
            try:
                figures.wait()
            except OSError as e:
                print(f"quadcosim: verify: {_os_error(e, [])}", file=sys.stderr)
                drawn = False
            except FigureError as e:
                print(f"quadcosim: verify: {e}", file=sys.stderr)
                drawn = False
    finally:
        if figures is not None:
            figures.close()
    failed = sum(not c.passed for c in checks)
    print(f"{len(checks) - failed} passed, {failed} failed")
    if args.junit:
        try:
            write_junit(args.junit, checks, times)
        except OSError as e:
            print(f"quadcosim: --junit {args.junit}: cannot write: {e.strerror or e}",
                  file=sys.stderr)
            return 2
    return 1 if failed or not drawn else 0


def _sweep(args: argparse.Namespace) -> int:
    if args.workers is not None and args.scheduler:
        print("quadcosim: sweep: --workers is for the local pool; a --scheduler's cluster "
              "has its own workers", file=sys.stderr)
        return 2
    # SIGTERM stops a sweep as Ctrl-C does (the pool stopped, what is done kept and its
    # table written), then ends with 128 + SIGTERM; a second one during the writing waits
    terms: list[int] = []

    def on_term(signum, _frame):
        terms.append(signum)
        if len(terms) == 1:
            raise KeyboardInterrupt

    old = None
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, on_term)
    try:
        return _sweep_in(args, terms)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _sweep_stop(terms: list[int]) -> tuple[str, int]:
    """How an interrupted sweep ends: its message's opening and its exit status."""
    return ("stopped by SIGTERM", 128 + signal.SIGTERM) if terms else ("interrupted", 130)


def _sweep_in(args: argparse.Namespace, terms: list[int]) -> int:
    from quadcosim.cosim.sweep import (
        SpecError,
        SweepInterrupted,
        load_spec,
        local_workers,
        run_sweep,
    )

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
        how, code = _sweep_stop(terms)
        print(f"{how}: {len(o.rows)} of {o.summary['planned']} runs done (kept in "
              f"{out}); run the same command again to do the rest", file=sys.stderr)
        return code
    except KeyboardInterrupt:  # before the runs started, or while the files were written
        how, code = _sweep_stop(terms)
        print(f"{how}; the runs done are kept: run the same command again",
              file=sys.stderr)
        return code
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
        try:
            with open(args.json, "w") as f:
                json.dump({"scenario": scenario.name, "report": rep,
                           "pole_placement": placed}, f, indent=2)
        except OSError as e:
            print(f"quadcosim: --json {args.json}: cannot write: {e.strerror or e}",
                  file=sys.stderr)
            return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    from quadcosim import __version__

    p = _Parser(prog="quadcosim", description=__doc__)
    p.add_argument("--version", action="version", version=f"quadcosim {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fmu = sub.add_parser("fmu", help="build or describe the plant FMU")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = fsub.add_parser("build", help="build Quadrotor.fmu (cached by source hash)")
    b.add_argument("-o", "--output", metavar="PATH", type=_path("--output"),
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
    xe.add_argument("-o", "--output", required=True, metavar="FILE.ssp",
                    type=_path("--output", folder=False), help="the archive")
    xe.add_argument("--set", action="append", metavar="KEY=VALUE", type=_assignment,
                    help="override a key")
    xe.set_defaults(func=_ssp_export)

    r = sub.add_parser("run", help="run a scenario: results.csv, summary.json, figures; or "
                                   "an SSP archive of co-simulation FMUs")
    r.add_argument("scenario", help="a scenario file (TOML), e.g. scenarios/hover.toml, or an "
                                    "SSP archive (FILE.ssp)")
    r.add_argument("--out", metavar="DIR", type=_path("--out", folder=True),
                   help="output folder (default results/NAME)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", type=_assignment,
                   help="override a scenario key, e.g. --set controller.a_z1=3 (repeatable)")
    r.add_argument("--stop-time", type=_positive("--stop-time"), metavar="S",
                   help="override the stop time")
    r.add_argument("--realtime", nargs="?", type=_positive("--realtime", MIN_REALTIME,
                                                           MAX_REALTIME),
                   const=1.0, metavar="FACTOR",
                   help=f"pace to wall-clock time (times FACTOR, default 1; {MIN_REALTIME:g} "
                        f"to {MAX_REALTIME:g})")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--no-figures", action="store_true", help="skip fig4.png and fig5.png")
    r.add_argument("--mavlink", action="append", metavar="URL", type=mavlink_url,
                   help="also stream the run on MAVLink: SCHEME:HOST:PORT, SCHEME one of "
                        f"{', '.join(MAVLINK_SCHEMES)}, e.g. udpout:127.0.0.1:14550 "
                        "(repeatable)")
    r.set_defaults(func=_run)

    sv = sub.add_parser("serve", help="the scenario's vehicle live on MAVLink, in real time, "
                                      "until Ctrl-C")
    sv.add_argument("scenario", help="a scenario file (TOML)")
    sv.add_argument("--mavlink", action="append", metavar="URL", type=mavlink_url,
                    help="SCHEME:HOST:PORT, SCHEME one of "
                         f"{', '.join(MAVLINK_SCHEMES)} (repeatable); default "
                         "udpout:127.0.0.1:14550 (where QGroundControl listens)")
    sv.add_argument("--home", metavar="LAT,LON,ALT", type=_home,
                    help="home position (default 49.4017,2.7956,0)")
    sv.add_argument("--autopilot", choices=("px4", "generic"), default="px4",
                    help="the dialect the vehicle speaks (default px4)")
    sv.add_argument("--signing-key", metavar="FILE", type=_signing_key,
                    help="MAVLink 2 signing: a 32-byte key, or any text whose SHA-256 is used")
    sv.add_argument("--realtime", type=_positive("--realtime", MIN_REALTIME, MAX_REALTIME),
                    default=1.0, metavar="FACTOR",
                    help=f"real-time factor (default 1; {MIN_REALTIME:g} to {MAX_REALTIME:g})")
    sv.add_argument("--duration", type=_positive("--duration", 0.0, threading.TIMEOUT_MAX),
                    metavar="S", help="stop after S wall-clock seconds")
    sv.add_argument("--out", metavar="DIR", type=_path("--out", folder=True),
                    help="folder for results.csv and the .tlog")
    sv.add_argument("--set", action="append", metavar="KEY=VALUE", type=_assignment,
                    help="override a key")
    sv.set_defaults(func=_serve)

    v = sub.add_parser("verify", help="check scenarios' [expect] criteria (exit 1 on failure)")
    v.add_argument("scenarios", nargs="+", metavar="SCENARIO",
                   help="scenario files or folders of them")
    v.add_argument("--junit", metavar="FILE", type=_path("--junit", folder=False),
                   help="write a JUnit XML report")
    v.add_argument("--out", metavar="DIR", type=_path("--out", folder=True),
                   help="also keep each run's files in DIR/NAME")
    v.add_argument("--set", action="append", metavar="KEY=VALUE", type=_assignment,
                   help="override a key in every scenario (repeatable)")
    v.set_defaults(func=_verify)

    w = sub.add_parser("sweep", help="many runs of a scenario over grids or distributions "
                                     "(a local pool or a Dask cluster): a table, a summary")
    w.add_argument("spec", help="a sweep spec (TOML), e.g. scenarios/robustness.toml")
    w.add_argument("--out", metavar="DIR", type=_path("--out"),
                   help="output folder (default results/sweeps/NAME); rerunning into it "
                        "skips the runs already done")
    w.add_argument("--workers", type=_workers, metavar="N",
                   help="local worker processes (default: this machine's cores; at most "
                        f"{WORKERS_PER_CORE} per core)")
    w.add_argument("--scheduler", metavar="ADDRESS", type=_scheduler,
                   help="run on an existing dask.distributed cluster, e.g. "
                        "tcp://127.0.0.1:8786")
    w.add_argument("--seed", type=_seed, help="override the spec's seed (an integer >= 0)")
    w.add_argument("--samples", type=_samples, metavar="N",
                   help="override the spec's samples")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    w.add_argument("--no-figures", action="store_true",
                   help="skip success.png and settle_time.png")
    w.set_defaults(func=_sweep)

    a = sub.add_parser("analyze", help="linearised loops of a scenario (python-control): "
                                       "poles, discrete loop at T, margins, SI gains")
    a.add_argument("scenario", help="a scenario file (TOML)")
    a.add_argument("--set", action="append", metavar="KEY=VALUE", type=_assignment,
                   help="override a key")
    a.add_argument("--poles", type=_pole, nargs=2, default=(-2.0, -2.0), metavar="P",
                   help="poles for the altitude and yaw pole placement (default -2 -2)")
    a.add_argument("--json", metavar="FILE", type=_path("--json", folder=False),
                   help="also write the report as JSON")
    a.set_defaults(func=_analyze)
    return p


def _only_thread() -> bool:
    """No thread but this one and daemon threads (which end with the process anyway)."""
    return all(t is threading.current_thread() or t.daemon for t in threading.enumerate())


def main(argv: list[str] | None = None) -> int:
    """The command: its exit status (argparse's errors exit 2 by SystemExit)."""
    global _collector_off
    args = build_parser().parse_args(argv)
    runs_here = argv is None and args.func in (_run, _verify)
    if runs_here:
        # this process runs: one BLAS thread (the loop's arrays are a few numbers long;
        # numpy starts 40-50 ms faster, and the figure process is forked from a process
        # without BLAS threads), unless the environment says otherwise
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        # and no garbage collection until the run starts (_CollectFromStart)
        _collector_off = True
        gc.disable()
    # until a run installs its own handling (which stops it at a communication point),
    # SIGTERM ends the command as Ctrl-C does, with a message (a sweep has its own)
    old = None
    if args.func is not _sweep and threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, _raise_signalled)
    try:
        code = args.func(args)
        if runs_here and not getattr(args, "mavlink", None) and _only_thread():
            # the process ends here: its files are written and closed (results.csv is
            # synced, the figure process has answered, the JUnit report is written) and
            # no other thread runs; the interpreter's teardown of every module and object
            # (50-100 ms after a run) is left out
            for f in (sys.stdout, sys.stderr):
                try:
                    if f is not None:  # (None: started without it)
                        f.flush()
                except ValueError:  # closed
                    pass
                except OSError:  # the reader has gone: exit 120, as Python does
                    code = code or 120
            os._exit(code)
        return code
    except KeyboardInterrupt:
        print("quadcosim: interrupted (SIGINT)", file=sys.stderr)
        return 128 + signal.SIGINT
    except _Signalled as e:
        print(f"quadcosim: stopped by {signal.Signals(e.signum).name}", file=sys.stderr)
        return 128 + e.signum
    except Exception as e:
        # the FMU's module is imported here, not first: a run starts its figure process
        # before anything heavy is imported
        from quadcosim.fmu import BuildError

        if not isinstance(e, BuildError):
            raise
        print(f"quadcosim: the plant FMU cannot be built: {e}", file=sys.stderr)
        return 1
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    sys.exit(main())
