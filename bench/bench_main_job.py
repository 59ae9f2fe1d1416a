#!/usr/bin/env python
"""The README's main job end to end against the scipy script a user would write instead.

Each figure is the wall time of a whole process (imports, start-up, writing the files),
run in turn with the others in every repeat so that the machine's drifts are shared;
the table gives the median and the lowest of the repeats, and the ratios of the medians:

1. end to end: ``quadcosim run scenarios/hover.toml`` (20 s simulated, results.csv,
   summary.json, fig4.png, fig5.png) against ``python bench/hover_scipy.py`` (the ideal
   loop of (18)-(23) under the same sampled law with ``solve_ivp``, no figures, its
   trajectory to a CSV);
2. per simulated second: ``quadcosim run --no-figures`` against the script, both over
   ``--long`` simulated seconds; the marginal cost (long run - 20 s run) / (long - 20)
   leaves the start-up out, the plain cost (long run / long) keeps it in (at the default
   1500 s the long runs are about 1 s and 6 s; at 300 s the 0.2 s between quadcosim's
   two runs drowns in a shared machine's noise);
3. the fixed cost of ``quadcosim run``: one communication step, no figures (imports,
   scenario, FMU instantiation, files).

Both sides run from bytecode: quadcosim's sources are compiled first, as pip compiles the
script's libraries when it installs them.

The time of a process runs from its start to its exit, and the main job's figures are
checked to be whole PNGs at each exit (the process that draws them is waited for). The
CPU column is the processor time of a run, its child processes included: the main job
draws its figures in a process of their own beside the run, so its wall time is shorter
than its processor time where a second processor is free, and a machine busy with other
work narrows that gap (the load average is printed).

    python bench/bench_main_job.py [--repeat 5] [--long 1500]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SCENARIO = ROOT / "scenarios" / "hover.toml"
SHORT = 20.0  # [s] the scenario's own stop time


def _quadcosim() -> list[str]:
    exe = Path(sys.executable).with_name("quadcosim")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "quadcosim.cli"]


def _time(cmd: list[str]) -> tuple[float, float]:
    """Wall time and processor time (user + system, the process and every process it
    waited for) of one run of ``cmd``."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stdout}{p.stderr}")
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _compile_sources() -> str:
    """Compile quadcosim's modules to bytecode, as the script's libraries are (pip
    compiles what it installs; an editable install's sources are compiled at their first
    import, unless PYTHONDONTWRITEBYTECODE is set, where every run would compile them
    again: 60-80 ms that a user's second run does not pay). What was done, in words."""
    import compileall

    ok = all(compileall.compile_dir(ROOT / d, quiet=1)
             for d in ("quadcosim", "cosim", "fmu", "mavlink_bridge"))
    why = (" (PYTHONDONTWRITEBYTECODE is set here)" if os.environ.get("PYTHONDONTWRITEBYTECODE")
           else "")
    return (f"quadcosim's sources compiled before the runs{why}" if ok
            else "quadcosim's sources could not all be compiled: its runs compile them")


def _complete_png(path: Path) -> bool:
    """A whole PNG: its signature first and its IEND chunk last."""
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and data[-12:-4] == b"\x00\x00\x00\x00IEND"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="repeats (default 5)")
    ap.add_argument("--long", type=float, default=1500.0,
                    help="simulated seconds of the per-simulated-second runs (default 1500)")
    args = ap.parse_args(argv)
    if args.repeat < 1 or not args.long > SHORT:
        ap.error(f"--repeat must be >= 1 and --long > {SHORT:g}")

    q = _quadcosim()
    script = [sys.executable, str(HERE / "hover_scipy.py")]
    with tempfile.TemporaryDirectory(prefix="bench_main_job-") as tmp:
        out = Path(tmp)
        cmds = {
            "main": q + ["run", str(SCENARIO), "--no-progress", "--out", str(out / "main")],
            "base": script + ["--out", str(out / "base.csv")],
            "run_short": q + ["run", str(SCENARIO), "--no-progress", "--no-figures",
                              "--out", str(out / "short")],
            "run_long": q + ["run", str(SCENARIO), "--no-progress", "--no-figures",
                             "--stop-time", f"{args.long:g}", "--out", str(out / "long")],
            "base_long": script + ["--stop-time", f"{args.long:g}",
                                   "--out", str(out / "base_long.csv")],
            "run_one": q + ["run", str(SCENARIO), "--no-progress", "--no-figures",
                            "--stop-time", "0.0714285714285714", "--out", str(out / "one")],
        }
        compiled = _compile_sources()
        for cmd in cmds.values():  # warm-up: caches, the FMU build
            _time(cmd)
        w: dict[str, list[float]] = {k: [] for k in cmds}
        cpu: dict[str, list[float]] = {k: [] for k in cmds}
        load = [os.getloadavg()[0]]
        for _ in range(args.repeat):
            for key, cmd in cmds.items():
                if key == "main":
                    for f in (out / "main").glob("fig*.png"):
                        f.unlink()
                wall, used = _time(cmd)
                w[key].append(wall)
                cpu[key].append(used)
                # the figures are whole when the command has exited: their drawing is
                # inside the time measured
                if key == "main" and not all(_complete_png(out / "main" / f)
                                             for f in ("fig4.png", "fig5.png")):
                    raise RuntimeError("the main job exited before its figures were written")
        load.append(os.getloadavg()[0])
        files = sorted(p.name for p in (out / "main").iterdir())

    med = {k: statistics.median(v) for k, v in w.items()}
    low = {k: min(v) for k, v in w.items()}
    span = args.long - SHORT
    # per simulated second, marginal, from the medians and per repeat
    per = {"run": (med["run_long"] - med["run_short"]) / span,
           "base": (med["base_long"] - med["base"]) / span}
    print("quadcosim's main job against the scipy script (whole processes, wall time)")
    print(f"{args.repeat} repeats, interleaved, after one warm-up; Python "
          f"{platform.python_version()}, {platform.machine()}, {os.cpu_count()} CPUs")
    print(f"main job's files: {', '.join(files)} (the figures whole at every exit)")
    print(f"bytecode: {compiled}")
    print(f"load average (1 min) before and after the repeats: {load[0]:.2f}, {load[1]:.2f} "
          "(the processes that the main job runs side by side need a free processor)")
    print()
    head = f"{'':<58} {'median s':>9} {'lowest s':>9} {'CPU s':>7}"
    print(head)
    print("-" * len(head))
    rows = (("main", "quadcosim run hover.toml (figures), end to end"),
            ("base", "scipy script, 20 s, end to end"),
            ("run_short", "quadcosim run --no-figures, 20 s"),
            ("run_long", f"quadcosim run --no-figures, {args.long:g} s"),
            ("base_long", f"scipy script, {args.long:g} s"),
            ("run_one", "quadcosim run --no-figures, one step (fixed cost)"))
    for key, what in rows:
        print(f"{what:<58} {med[key]:>9.3f} {low[key]:>9.3f} "
              f"{statistics.median(cpu[key]):>7.3f}")
    print()
    head = f"{'per simulated second':<58} {'ms':>9}"
    print(head)
    print("-" * len(head))
    print(f"{'quadcosim run --no-figures, marginal':<58} {per['run'] * 1e3:>9.3f}")
    print(f"{'scipy script, marginal':<58} {per['base'] * 1e3:>9.3f}")
    print(f"{'quadcosim run --no-figures, whole long run / long':<58} "
          f"{med['run_long'] / args.long * 1e3:>9.3f}")
    print(f"{'scipy script, whole long run / long':<58} "
          f"{med['base_long'] / args.long * 1e3:>9.3f}")
    print()
    e2e = med["main"] / med["base"]
    speed = per["base"] / per["run"]
    speed_plain = med["base_long"] / med["run_long"]
    head = f"{'ratios (of the medians)':<58} {'ratio':>9}"
    print(head)
    print("-" * len(head))
    print(f"{'main job end to end / scipy script end to end':<58} {e2e:>9.2f}"
          f"   (at most 1, target 0.5)")
    print(f"{'per simulated second, scipy / quadcosim (marginal)':<58} {speed:>9.2f}"
          f"   (at least 5, target 10)")
    print(f"{'per simulated second, scipy / quadcosim (whole long runs)':<58} "
          f"{speed_plain:>9.2f}")
    spread = [(bl - b) / (rl - rs) for bl, b, rl, rs in
              zip(w["base_long"], w["base"], w["run_long"], w["run_short"], strict=True)]
    print(f"{'  same marginal ratio, per repeat: lowest .. highest':<58} "
          f"{min(spread):>9.2f} .. {max(spread):.2f}")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
