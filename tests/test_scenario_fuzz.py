"""Mutated scenario files through ``quadcosim run`` (in-process): values, types, keys,
nesting, huge numbers, strings, broken syntax. Every case ends with exit 0, 1 or 2, no
traceback, within 10 s, and writes nothing outside its output folder.

A seeded generator, so that a failure is reproducible: the case's number and its file
are in the failure message.
"""

from __future__ import annotations

import random
import re
import time
from pathlib import Path

from test_hostile_input import call

from quadcosim.cosim.sweep import is_sweep_spec

ROOT = Path(__file__).resolve().parents[1]
BASES = [p for p in sorted((ROOT / "scenarios").glob("*.toml")) if not is_sweep_spec(p)]
CASES = 500
SEED = 20261216

#: TOML values, good and bad (as text)
VALUES = [
    "0", "-1", "1", "0.0", "-0.0", "2.5", "1e-300", "1e308", "-1e308", "1e309", "nan", "inf",
    "-inf", "1" + "0" * 30, "9" * 300, "9" * 5000, "0x10", "0b101", "true", "false",
    '"x"', '""', '"' + "x" * 1000 + '"', "'lit'", '"1/0"', '"1/14"', '"abc"', '"\\u0000"',
    "[]", "[1, 2, 3]", "[0.0, 0.0, 0.0]", "[1e308, 1e308, 1e308]", '["a", 1]', "{}",
    "{a = 1}", '{type = "circle"}', '{type = "spiral"}', "[[1]]", "[{start = -1}]",
    "1979-05-27", "07:32:00", '"manual"', '"auto"', '"hold"', '"waypoints"',
    "[" * 40 + "]" * 40, "{a = " * 40 + "1" + "}" * 40, "[" * 400 + "]" * 400,
    "[" * 3, "{", '"unterminated', "1 2", "= =",
]
NAMES = ['"../../x"', '"' + "n" * 300 + '"', '"a\\u0000b"', '""', '"."', '"a/b"',
         '"a\\\\b"', '"ok-name"', '"ünï code"', '"tab\\there"']
KEYS = ["colour", "a.b.c", "controller.b", "plant.b", "simulation.step", "plant.substeps",
        "reference.trajectory.type", "initial.z", "initial.psi", "name", "expect.min_z",
        "script", "disturbance.gusts", "sensor.seed", "controller.modes.yaw",
        '"quoted key"', "a" + ".a" * 40, "a" + ".a" * 20000, "1234", "x" * 300]
HEADERS = ["[x]", "[simulation]", "[[script]]", "[controller.modes]", "[simulation.x.y]",
           "[[disturbance.gusts]]", "[reference.trajectory]", "[expect]", "[", "[[a]]",
           "[a" + ".a" * 50 + "]"]
LINE = re.compile(r"^(\s*)([A-Za-z_\"][\w.\"-]*)(\s*=\s*)(.+)$")
NUMBER = re.compile(r"^-?\d+(\.\d+)?([eE][-+]?\d+)?$")


def mutate(text: str, rng: random.Random) -> str:
    lines = text.splitlines()
    kind = rng.choice(["value", "value", "number", "number", "number", "key", "delete",
                       "duplicate", "header", "nest", "truncate", "char", "name", "integer"])
    assigns = [i for i, ln in enumerate(lines) if LINE.match(ln)]
    i = rng.choice(assigns) if assigns else 0
    m = LINE.match(lines[i]) if assigns else None
    if kind == "value" and m:
        lines[i] = m[1] + m[2] + m[3] + rng.choice(VALUES)
    elif kind == "number" and m and NUMBER.match(m[4].split("#")[0].strip()):
        v = float(m[4].split("#")[0]) * rng.choice([0, -1, 0.5, 2, 10, 1e3, 1e-3, 1e300])
        lines[i] = m[1] + m[2] + m[3] + repr(v)
    elif kind == "key" and m:
        lines[i] = m[1] + rng.choice(KEYS) + m[3] + m[4]
    elif kind == "delete" and lines:
        del lines[rng.randrange(len(lines))]
    elif kind == "duplicate" and lines:
        lines.insert(i, lines[i])
    elif kind == "header":
        lines.insert(rng.randrange(len(lines) + 1), rng.choice(HEADERS))
    elif kind == "nest":
        n = rng.choice([5, 31, 33, 400, 1000])
        opener, closer = rng.choice([("[", "]"), ("{a = ", "}")])
        lines.insert(0, "deep = " + opener * n + ("1" if "{" in opener else "") + closer * n)
    elif kind == "truncate":
        return text[:rng.randrange(len(text) + 1)]
    elif kind == "char":
        pos = rng.randrange(len(text) + 1)
        return text[:pos] + rng.choice("\"'[]{}=#\\\n\x00\x7fé.,") + text[pos:]
    elif kind == "name":
        lines.insert(0, "name = " + rng.choice(NAMES))
    elif kind == "integer":
        lines.insert(0, "n = " + "7" * rng.choice([10, 300, 4301, 6000]))
    return "\n".join(lines) + "\n"


def test_mutated_scenarios_exit_0_1_or_2_without_traceback(tmp_path, fmu_path):
    rng = random.Random(SEED)
    cwd = tmp_path / "cwd" / "a" / "b"  # results/ is made here: ../../x must not escape
    cwd.mkdir(parents=True)
    codes, problems = {}, []
    for case in range(CASES):
        base = rng.choice(BASES)
        text = base.read_text()
        for _ in range(rng.choice([1, 1, 2, 3])):
            text = mutate(text, rng)
        path = tmp_path / "in" / f"{case:03d}-{base.name}"
        path.parent.mkdir(exist_ok=True)
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        argv = ["run", path, "--stop-time", "1", "--no-figures", "--no-progress"]
        if rng.random() < 0.3:  # also through --set
            argv += ["--set", f"{rng.choice(KEYS)}={rng.choice(VALUES + NAMES)}"]
        if rng.random() < 0.8:  # else the default folder, results/NAME
            argv += ["--out", tmp_path / "out" / str(case)]
        t0 = time.perf_counter()
        code, out, err = call(*argv, cwd=cwd)
        took = time.perf_counter() - t0
        codes[code] = codes.get(code, 0) + 1
        if code not in (0, 1, 2) or "Traceback" in out + err or took > 10:
            problems.append(f"case {case} ({path}, {argv[6:]}): exit {code} in {took:.1f} s\n"
                            f"{err[-2000:]}")
        elif code == 2:
            # one line per problem, each naming its source
            lines = err.splitlines()
            if not lines or not all(ln.startswith("quadcosim") for ln in lines):
                problems.append(f"case {case} ({path}): exit 2 with {err!r}")
    assert not problems, "\n".join(problems[:10]) + f"\n{len(problems)} of {CASES} failed"
    # the generator makes both kinds, and runs really ran
    assert codes.get(0, 0) > CASES // 20 and codes.get(2, 0) > CASES // 3, codes
    # nothing was written outside results/ of the working folder
    assert sorted(p.name for p in (tmp_path / "cwd").rglob("*")
                  if "results" not in p.relative_to(tmp_path / "cwd").parts) == ["a", "b"]
