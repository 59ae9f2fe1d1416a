"""Sweep specs and their plan: the spec's validation, the axes, the runs and their keys."""

from __future__ import annotations

import contextlib
import functools
import gc
import hashlib
import itertools
import json
import math
import os
import shlex
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field, ValidationError, model_validator

from .. import csvblocks
from ..scenario import (
    _FMU_START,
    FolderName,
    ScenarioError,
    _format_errors,
    _Strict,
    loads,
    read_text,
    read_toml,
)

Finite = Annotated[float, Field(allow_inf_nan=False)]
_GRID = ("values", "linspace")
_RANDOM = ("uniform", "normal", "integers")

#: The most runs one spec may plan (its plan is held in memory: ~1 kB a run).
MAX_RUNS = 1_000_000


class SpecError(ScenarioError):
    """A sweep spec (or the sweep's folder or cluster) is unusable; ``lines`` holds one
    message per problem."""


class Axis(_Strict):
    """One swept key: exactly one of the grid or distribution fields."""

    values: list[Any] | None = Field(None, min_length=1)  # any TOML values
    linspace: tuple[Finite, Finite, Annotated[int, Field(ge=1)]] | None = None
    uniform: tuple[Finite, Finite] | None = None  # [low, high]
    normal: tuple[Finite, Annotated[float, Field(ge=0, allow_inf_nan=False)]] | None = None
    integers: tuple[int, int] | None = None  # [low, high], both included
    relative: bool = False  # the numbers are factors of the base scenario's value

    @model_validator(mode="after")
    def _one_kind(self):
        given = [k for k in _GRID + _RANDOM if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of values, linspace, uniform, normal, "
                             f"integers (got {', '.join(given) or 'none'})")
        if self.values is not None and any(isinstance(v, float) and not math.isfinite(v)
                                           for v in self.values):
            raise ValueError("values must be finite numbers")
        if self.uniform and self.uniform[0] > self.uniform[1]:
            raise ValueError(f"uniform = {list(self.uniform)}: low must be <= high")
        if self.integers and self.integers[0] > self.integers[1]:
            raise ValueError(f"integers = {list(self.integers)}: low must be <= high")
        if self.relative and (self.integers is not None or self.values is not None and any(
                isinstance(v, bool) or not isinstance(v, int | float) for v in self.values)):
            raise ValueError("relative = true needs numbers (factors of the base value)")
        return self

    @property
    def random(self) -> bool:
        return any(getattr(self, k) is not None for k in _RANDOM)

    def size(self) -> int:
        return len(self.values) if self.values is not None else self.linspace[2]

    def grid(self) -> list:
        if self.values is not None:
            return list(self.values)
        lo, hi, n = self.linspace
        return [float(v) for v in np.linspace(lo, hi, n)]

    def draws(self, seed: int, key: str, n: int) -> list:
        """The first n draws of this axis: one stream per axis, seeded by (seed, key), drawn
        in one call; draw s is the same for any n > s (the generator fills its output in
        order), so raising ``samples`` keeps the runs already planned."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(key.encode())]))
        if self.uniform is not None:
            return rng.uniform(*self.uniform, size=n).tolist()
        if self.normal is not None:
            return rng.normal(*self.normal, size=n).tolist()
        return rng.integers(self.integers[0], self.integers[1], size=n,
                            endpoint=True).tolist()

    def nominal(self):
        """A representative value (to check the key before any run)."""
        if self.values is not None:
            return self.values[0]
        if self.linspace is not None:
            return float(self.linspace[0])
        if self.uniform is not None:
            return float(sum(self.uniform) / 2)
        if self.normal is not None:
            return float(self.normal[0])
        return int(self.integers[0])


class SweepExpect(_Strict):
    success_rate: Annotated[float, Field(ge=0, le=1)] | None = None  # fraction passing


class Spec(_Strict):
    name: FolderName = ""
    description: str = ""
    scenario: str  # the base scenario, relative to the spec file
    seed: Annotated[int, Field(ge=0)] = 0
    samples: Annotated[int, Field(ge=1)] | None = None
    set: dict[str, Any] = {}
    axes: dict[str, Axis] = Field(min_length=1)
    expect: SweepExpect | None = None

    @model_validator(mode="after")
    def _samples(self):
        random = [k for k, a in self.axes.items() if a.random]
        if random and self.samples is None:
            raise ValueError(f"axes {', '.join(random)} are distributions: give samples = N")
        if self.samples is not None and not random:
            raise ValueError("samples is given but no axis is a distribution "
                             "(uniform, normal, integers)")
        return self


def _flatten(d: dict, source: str, table: str, depth: int | None = None,
             leaf: Callable[[dict], bool] | None = None, prefix: str = "") -> dict:
    """{'plant': {'mass': x}} -> {'plant.mass': x}, to ``depth`` levels of tables (all if
    None; a table for which ``leaf`` holds is a value); a key given twice (quoted and as a
    table) is an error."""
    out: dict = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and (depth is None or depth > 0) and not (leaf and leaf(v)):
            items = _flatten(v, source, table, None if depth is None else depth - 1, leaf,
                             key + ".").items()
        else:
            items = [(key, v)]
        for kk, vv in items:
            if kk in out:
                raise SpecError([f"{source}: [{table}] gives '{kk}' twice"])
            out[kk] = vv
    return out


def _is_axis(d: dict) -> bool:
    """A table of an axis: any of its values is not itself a table."""
    return any(not isinstance(v, dict) for v in d.values())


def is_sweep_spec(path: str | Path) -> bool:
    """Whether a TOML file is a sweep spec (it has an ``[axes]`` table), not a scenario."""
    try:
        return "axes" in read_toml(path)
    except ScenarioError:
        return False


def toml_value(v: Any) -> str:
    """A value as TOML text that reads back exactly (floats by repr)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):  # a TOML basic string: JSON's escapes, and DEL escaped too
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


# ---- the plan ------------------------------------------------------------------------

@dataclass(frozen=True)
class Run:
    index: int
    values: dict[str, Any]  # axis key -> the value set (absolute)
    overrides: tuple[str, ...]  # KEY=VALUE for the base scenario: [set], then the axes
    key: str  # content hash: base text, overrides, FMU


@dataclass
class Sweep:
    """A loaded spec and its runs."""

    spec: Spec
    path: Path
    base_path: Path
    base_text: str
    runs: list[Run]
    fmu_sha: str
    code: str = ""  # code_digest() of the planning machine

    @property
    def name(self) -> str:
        return self.spec.name or self.path.stem

    def command(self, run: Run) -> str:
        """The command that reproduces one run on its own."""
        base = os.path.relpath(self.base_path.resolve())  # from here if below here
        if base.startswith(".."):
            base = str(self.base_path.resolve())
        return "quadcosim run " + " ".join(
            [shlex.quote(base)] + [f"--set {shlex.quote(o)}" for o in run.overrides])


def _dig(data: dict, key: str):
    for part in key.split("."):
        if isinstance(data, list | tuple) and part.isdigit() and int(part) < len(data):
            data = data[int(part)]
        elif isinstance(data, dict) and part in data:
            data = data[part]
        else:
            return None
    return data


def _base_value(scenario, key: str) -> float | None:
    v = _dig(scenario.model_dump(), key)
    if v is None and key.startswith("plant."):
        name = key.removeprefix("plant.")
        v = _FMU_START.get("m" if name == "mass" else name)
    return v if isinstance(v, int | float) and not isinstance(v, bool) else None


#: The modules whose code computes a run (its metrics from its overrides): their text is
#: part of every run's key. The planning, the backends, the store, the report and the
#: figures are not: a change there keeps the runs already done.
RUN_MODULES = (
    "quadcosim.fmu.plant", "quadcosim.fmu.variables",
    "quadcosim.cosim.controller", "quadcosim.cosim.master", "quadcosim.cosim.reference",
    "quadcosim.cosim.run", "quadcosim.cosim.csvblocks", "quadcosim.cosim.scenario",
    "quadcosim.cosim.units", "quadcosim.cosim.verify", "quadcosim.cosim.sweep.worker",
    "quadcosim.cosim.proof", "quadcosim.cosim.system", "quadcosim.cosim.fmu_unit",
)
#: Files of the run's code besides the modules': the master's exchange in C (the FMU's
#: own sources are in the FMU, which a run's key holds by its hash)
RUN_C_FILES = ("exchange.c",)


def run_files() -> list[Path]:
    """The source files of :data:`RUN_MODULES`, then :data:`RUN_C_FILES` (found without
    importing them)."""
    import importlib.util

    c_dir = Path(importlib.util.find_spec("quadcosim.fmu").origin).parent / "c"
    return [Path(importlib.util.find_spec(m).origin) for m in RUN_MODULES] + \
        [c_dir / name for name in RUN_C_FILES]


@functools.cache
def code_digest() -> str:
    """A hash of the package's version and of the code that computes a run
    (:data:`RUN_MODULES`), part of every run's key: results of other code are not reused,
    and workers that run other code are refused."""
    from quadcosim import __version__

    h = hashlib.sha256(__version__.encode())
    for name, f in zip(RUN_MODULES + RUN_C_FILES, run_files(), strict=True):
        h.update(name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def fmu_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


#: json.dumps of a str (its C encoder, without the per-call set-up)
_json_str = json.encoder.encode_basestring_ascii


def _assignments(key: str, values: list) -> list[str]:
    """``key=value`` texts of an axis's values (as :func:`toml_value`; finite floats as
    ``repr`` writes them, made in one piece by :func:`csvblocks.rows_text`, whose text is
    ``repr``'s, about twice as fast as ``repr`` a value)."""
    if values and all(type(v) is float for v in values) and all(map(math.isfinite, values)):
        prefix = key + "="
        return [prefix + r for r in csvblocks.rows_text([values])[:-1].split(",")]
    return [f"{key}={toml_value(v)}" for v in values]


def load_spec(path: str | Path, *, seed: int | None = None, samples: int | None = None,
              fmu: str | Path | None = None) -> Sweep:
    """Read and validate a sweep spec and plan its runs (SpecError lists the problems)."""
    path = Path(path)
    source = str(path)
    data = read_toml(path, SpecError)
    if isinstance(data.get("axes"), dict):
        data["axes"] = _flatten(data["axes"], source, "axes", leaf=_is_axis)
    if isinstance(data.get("set"), dict):
        # one level: [set.plant] mass = 0.6 is "plant.mass"; a table value deeper down
        # replaces the base's table, as `quadcosim run --set` does
        data["set"] = _flatten(data["set"], source, "set", depth=1)
    if seed is not None:
        data["seed"] = seed
    if samples is not None:
        data["samples"] = samples
    try:
        spec = Spec.model_validate(data)
    except ValidationError as e:
        raise SpecError(_format_errors(source, e)) from None

    base_path = path.parent / spec.scenario
    try:  # bounded as a scenario file is
        base_text = read_text(base_path)
    except ScenarioError as e:
        raise SpecError([f"{source}: key 'scenario': {line}" for line in e.lines]) from None
    fixed = [f"{k}={toml_value(v)}" for k, v in spec.set.items()]
    try:
        base = loads(base_text, str(base_path), fixed, name=base_path.stem)
    except ScenarioError as e:
        raise SpecError([f"{source}: the base scenario with [set]: {line}"
                         for line in e.lines]) from None
    if base.expect is None and spec.expect is not None:
        raise SpecError([f"{source}: [expect] success_rate needs an [expect] table in "
                         f"{base_path}: a run passes when its checks hold"])

    scale = {}
    for key, axis in spec.axes.items():
        if axis.relative:
            b = _base_value(base, key)
            if b is None or b == 0:
                raise SpecError([f"{source}: axis '{key}': relative = true needs a nonzero "
                                 f"number in the base scenario to scale (it has {b!r})"])
            scale[key] = b
    nominal = [f"{k}={toml_value(a.nominal() * scale[k] if k in scale else a.nominal())}"
               for k, a in spec.axes.items()]
    try:
        loads(base_text, str(base_path), fixed + nominal, name=base_path.stem)
    except ScenarioError as e:
        raise SpecError([f"{source}: with the axes at their first or central values: {line}"
                         for line in e.lines]) from None

    if fmu is None:
        from quadcosim.fmu.build import build_fmu

        fmu = build_fmu()
    fmu_sha = fmu_digest(fmu)
    grid_keys = [k for k, a in spec.axes.items() if not a.random]
    random_keys = [k for k, a in spec.axes.items() if a.random]
    if seed is not None and not random_keys:
        raise SpecError([f"{source}: --seed: no axis is sampled, the seed changes nothing"])
    n_runs = math.prod(spec.axes[k].size() for k in grid_keys) * (spec.samples or 1)
    if n_runs > MAX_RUNS:
        raise SpecError([f"{source}: {n_runs:,} runs planned, more than {MAX_RUNS:,} in one "
                         "sweep: split the study into several specs"])
    code = code_digest()
    n_samples = spec.samples or 1
    # each axis's values (scaled) and their override texts, once: the grid's points, and
    # for a distribution its n_samples draws from one stream of its own (vectorised)
    col_values, col_texts, col_json = {}, {}, {}
    for k, axis in spec.axes.items():
        vals = axis.grid() if not axis.random else axis.draws(spec.seed, k, n_samples)
        if k in scale:
            vals = [float(v) * scale[k] for v in vals]
        col_values[k], col_texts[k] = vals, _assignments(k, vals)
        col_json[k] = list(map(_json_str, col_texts[k]))
    # the key is sha256 of json.dumps([base_text, overrides, fmu_sha, code]) (a list of
    # strings is dumped as its dumped items, ", "-joined): the head, the same for every
    # run, is hashed once, the items are dumped once per value
    head = hashlib.sha256(("[" + json.dumps(base_text) + ", [").encode())
    tail = "], " + json.dumps(fmu_sha) + ", " + json.dumps(code) + "]"
    fixed_json = list(map(_json_str, fixed))
    order = list(spec.axes)
    runs: list[Run] = []
    with _no_gc():  # the plan only grows: collector passes over it would find nothing
        _plan(runs, spec, grid_keys, n_samples, order, col_values, col_texts, col_json,
              fixed, fixed_json, head, tail)
    return Sweep(spec, path, base_path, base_text, runs, fmu_sha, code)


@contextlib.contextmanager
def _no_gc():
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _plan(runs, spec, grid_keys, n_samples, order, col_values, col_texts, col_json, fixed,
          fixed_json, head, tail) -> None:
    """Append the runs: the grid points crossed with the samples, in run order."""
    index = 0
    for combo in itertools.product(*(range(spec.axes[k].size()) for k in grid_keys)):
        at = dict(zip(grid_keys, combo, strict=True))

        def column(c, k, at=at):  # the axis's entries over the samples of this point
            return itertools.repeat(c[k][at[k]], n_samples) if k in at else c[k]

        rows = zip(zip(*(column(col_values, k) for k in order), strict=False),
                   zip(*(column(col_texts, k) for k in order), strict=False),
                   zip(*(column(col_json, k) for k in order), strict=False), strict=False)
        for vals, texts, dumped in itertools.islice(rows, n_samples):
            h = head.copy()
            h.update((", ".join((*fixed_json, *dumped)) + tail).encode())
            runs.append(Run(index, dict(zip(order, vals, strict=True)), (*fixed, *texts),
                            h.hexdigest()[:20]))
            index += 1


