"""The co-simulation master: fixed-step Jacobi at T, time as an integer step count.

At each communication point t_k = t0 + k T the master

1. applies queued commands (scenario script, MAVLink bridge): they take effect exactly at
   a communication point, so a run with a recorded command log is reproducible;
2. evaluates the feedthrough units (sensor, reference, disturbance) in dependency order,
   moving values along the connections;
3. moves the outputs of the stepped units (plant, controller) to their inputs;
4. calls the observers (recorder, progress, bridge);
5. steps every stepped unit from t_k to t_k+1 (Jacobi: each with its inputs of t_k).

Jacobi between the controller and the plant means one step of delay, as in the paper's
sampled loop (the PC computes while the vehicle flies): the motor commands that the plant
holds during [t_k, t_k+1) were computed from the pose sampled at t_k-1. The controller's
``setup`` provides the initial data for the first step (mosaik's ``time_shifted``).
"""

from __future__ import annotations

import functools
import math
import queue
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction

from .units import UnitFailure, check_finite

#: Paced runs sleep until this long before a communication point is due, then spin.
SPIN_S = 0.0015


class ConnectionError_(ValueError):
    """A connection names a unit or variable that does not exist."""


@dataclass(frozen=True)
class Connection:
    src: str  # "unit.output"
    dst: str  # "unit.input"


@dataclass
class RunResult:
    steps: int  # communication steps completed
    t_end: float
    status: str  # "completed" | "failed" | "interrupted"
    reason: str = ""
    wall_time: float = 0.0
    realtime_factor: float = math.inf  # achieved: simulated seconds per wall second
    deadline_misses: int = 0
    failure: UnitFailure | None = None


class Observer:
    """Base class of observers; override what you need."""

    def on_start(self, master: Master) -> None: ...

    def on_step(self, master: Master, k: int, t: float) -> None: ...

    def on_stop(self, master: Master, result: RunResult) -> None: ...


def _slices(incoming: list[tuple[object, int, object, int]]) -> list[tuple]:
    """A unit's incoming connections (src unit, output index, dst unit, input index) as
    the fewest slice copies (src, s0, s1, dst, d0, d1): runs of consecutive outputs of one
    unit going to consecutive inputs, as the wiring of pose, references and motor
    commands is (five copies instead of 26 in the closed loop); the values moved are the
    same."""
    out: list[list] = []
    for su, si, du, di in sorted(incoming, key=lambda c: c[3]):
        last = out[-1] if out else None
        if last and last[0] is su and last[2] == si and last[5] == di:
            last[2], last[5] = si + 1, di + 1
        else:
            out.append([su, si, si + 1, du, di, di + 1])
    return [tuple(c) for c in out]


@functools.lru_cache(maxsize=256)
def _compiled(source: str, filename: str):
    return compile(source, filename, "exec")


def written_out(source: str, name: str, env: dict, filename: str) -> Callable:
    """The function ``name`` that ``source`` defines, with ``env`` as its globals: a
    function written out for its objects (as namedtuple and dataclasses write their
    methods), which refers to them by the names that ``env`` gives them. The code of a
    source is compiled once per process (a sweep's runs share their wiring's)."""
    exec(_compiled(source, filename), env)  # noqa: S102
    return env[name]


def _straight_line(ft_plan: list, stepped_copies: list, apply_commands: Callable[[], None],
                   no_commands: Callable[[], bool]) -> Callable[[int, float], None]:
    """``exchange(k, t)``: the queued commands (if any), then the plan's copies and
    evaluations in its order, as one function written out line by line
    (:func:`written_out`), each copy a slice assignment between the lists themselves
    (``dst[d0:d1] = src[s0:s1]``, or ``= src`` for a whole list)."""
    env: dict[str, object] = {"apply_commands": apply_commands, "no_commands": no_commands}
    lines = ["def exchange(k, t):", "    if not no_commands():", "        apply_commands()"]

    def copies(items):
        for src, s0, s1, dst, d0, d1, whole in items:
            n = len(env)
            env[f"src{n}"], env[f"dst{n}"] = src, dst
            lines.append(f"    dst{n}[{d0}:{d1}] = src{n}" + ("" if whole else f"[{s0}:{s1}]"))

    for i, (evaluate, items) in enumerate(ft_plan):
        copies(items)
        env[f"evaluate{i}"] = evaluate
        lines.append(f"    evaluate{i}(k, t)")
    copies(stepped_copies)
    return written_out("\n".join(lines), "exchange", env, "<quadcosim.cosim.master exchange>")


@dataclass
class Master:
    """Fixed-step Jacobi master.

    Parameters
    ----------
    units : sequence of units (see :mod:`quadcosim.cosim.units`)
    connections : iterable of (source "unit.output", destination "unit.input")
    step : communication step T [s] (a float or a Fraction, e.g. Fraction(1, 14))
    observers : observers called at each communication point
    realtime : None to run as fast as possible, or a real-time factor (2.0: twice as fast
        as real time)
    """

    units: Sequence
    connections: Iterable[tuple[str, str]]
    step: float | Fraction = Fraction(1, 14)
    observers: list[Observer] = field(default_factory=list)
    realtime: float | None = None
    t0: float = 0.0

    def __post_init__(self):
        self.by_name = {}
        for u in self.units:
            if u.name in self.by_name:
                raise ValueError(f"two units are named {u.name!r}")
            self.by_name[u.name] = u
        self.T = float(self.step)
        if isinstance(self.step, Fraction):
            self._num, self._den = self.step.numerator, self.step.denominator
        else:
            self._num, self._den = 0, 0
        if not (self.T > 0 and math.isfinite(self.T)):
            raise ValueError(f"the communication step must be positive, got {self.step}")
        if self.realtime is not None and not self.realtime > 0:
            raise ValueError(f"the real-time factor must be positive, got {self.realtime}")
        self.connections = [Connection(*c) if not isinstance(c, Connection) else c
                            for c in self.connections]
        self.commands: queue.SimpleQueue[Callable[[Master], None]] = queue.SimpleQueue()
        self._compile()
        self.k = 0
        #: paced runs: perf_counter() time at which the next communication point is due
        #: (threads beside the master, such as the MAVLink receiver, keep out of its way)
        self.next_due: float | None = None
        self._stop_requested: str | None = None

    # ---- wiring --------------------------------------------------------------------
    def _port(self, ref: str, kind: str) -> tuple[object, int]:
        unit_name, _, var = ref.partition(".")
        if unit_name not in self.by_name:
            raise ConnectionError_(f"connection {ref!r}: no unit {unit_name!r}; units: "
                                   f"{', '.join(self.by_name)}")
        unit = self.by_name[unit_name]
        names = unit.OUTPUTS if kind == "output" else unit.INPUTS
        if var not in names:
            raise ConnectionError_(f"connection {ref!r}: unit {unit_name!r} has no {kind} "
                                   f"{var!r}; its {kind}s: {', '.join(names)}")
        return unit, names.index(var)

    def _compile(self) -> None:
        seen_dst = set()
        incoming: dict[str, list[tuple[object, int, object, int]]] = {n: [] for n in self.by_name}
        for c in self.connections:
            su, si = self._port(c.src, "output")
            du, di = self._port(c.dst, "input")
            if c.dst in seen_dst:
                raise ConnectionError_(f"input {c.dst!r} is connected twice")
            seen_dst.add(c.dst)
            incoming[du.name].append((su, si, du, di))
        # feedthrough units in dependency order (topological sort), cycles are errors
        ft = [u for u in self.units if getattr(u, "feedthrough", False)]
        order, state = [], {}

        def visit(u, path):
            if state.get(u.name) == 2:
                return
            if state.get(u.name) == 1:
                raise ConnectionError_("algebraic loop through feedthrough units: "
                                       + " -> ".join(path + [u.name]))
            state[u.name] = 1
            for su, _, _, _ in incoming[u.name]:
                if getattr(su, "feedthrough", False):
                    visit(su, path + [u.name])
            state[u.name] = 2
            order.append(u)

        for u in ft:
            visit(u, [])
        self.feedthrough_order = order
        self.stepped = [u for u in self.units if not getattr(u, "feedthrough", False)]
        self._incoming = incoming
        self._copies = {name: _slices(c) for name, c in incoming.items()}
        self._plan()

    def _plan(self) -> None:
        """What ``_exchange`` does each point: each feedthrough unit's evaluate after its
        copies, in order; then the copies into every stepped unit, in the units' order.
        A copy is (source list, s0, s1, destination list, d0, d1), on the lists that the
        units hold now (``run`` makes the plan again after the set-up); a copy of a whole
        source list takes the list itself (no slice of it is made).

        The plan is written out as one function without loops (:func:`_straight_line`):
        walking it as data cost some 0.4 us a point, a tenth of what the co-simulation
        adds to the plant's step."""

        def lists(copies):
            return [(su.outputs, s0, s1, du.inputs, d0, d1, s0 == 0 and s1 == len(su.outputs))
                    for su, s0, s1, du, d0, d1 in copies]

        self._exchange = _straight_line(
            [(u.evaluate, lists(self._copies[u.name])) for u in self.feedthrough_order],
            lists([c for u in self.stepped for c in self._copies[u.name]]),
            self._apply_commands, self.commands.empty)

    def time_of(self, k: int) -> float:
        """t_k = t0 + k T, from the integer k (no accumulated float step); for a Fraction
        T = num/den, k num / den is one correctly rounded division."""
        return self.t0 + k * self._num / self._den if self._den else self.t0 + k * self.T

    def value(self, ref: str) -> float:
        """Current value of "unit.output" (or "unit.input")."""
        unit_name, _, var = ref.partition(".")
        unit = self.by_name[unit_name]
        if var in unit.OUTPUTS:
            return unit.outputs[unit.OUTPUTS.index(var)]
        return unit.inputs[unit.INPUTS.index(var)]

    # ---- running -------------------------------------------------------------------
    def submit(self, command: Callable[[Master], None]) -> None:
        """Queue a command; it runs at the next communication point (thread-safe)."""
        self.commands.put(command)

    def request_stop(self, reason: str = "interrupted") -> None:
        """Ask the run to stop at the next communication point (thread-safe)."""
        self._stop_requested = reason

    def _apply_commands(self) -> None:
        """Run the queued commands, in order."""
        commands = self.commands
        while not commands.empty():
            try:
                cmd = commands.get_nowait()
            except queue.Empty:  # pragma: no cover - a single consumer
                break
            cmd(self)

    def run(self, n_steps: int | None = None, *,
            script: Callable[[Master, int], None] | None = None) -> RunResult:
        """Run n_steps communication steps (None: until :meth:`request_stop`).

        ``script(master, k)``, if given, is called at each communication point before the
        exchange (scenario scripts use it). A failing unit stops the run with status
        "failed" and the failure; KeyboardInterrupt stops it with "interrupted". The
        observers' ``on_stop`` runs in every case.
        """
        result = RunResult(steps=0, t_end=self.t0, status="completed")
        wall0 = time.perf_counter()
        period = self.T / self.realtime if self.realtime else 0.0
        started = []
        k = 0
        T, t0, num, den = self.T, self.t0, self._num, self._den
        stepped, isfinite = self.stepped, math.isfinite
        try:
            for u in self.units:
                u.setup(self.t0)
                started.append(u)
            self._plan()  # on the lists that the units hold after their set-up
            exchange = self._exchange
            for obs in self.observers:
                obs.on_start(self)
            pace0 = time.perf_counter()  # pacing starts at point 0, after the set-up
            while True:
                t = t0 + k * num / den if den else t0 + k * T  # time_of(k)
                self.k = k
                if script is not None:
                    script(self, k)
                exchange(k, t)
                for obs in self.observers:
                    obs.on_step(self, k, t)
                result.steps, result.t_end = k, t
                if (n_steps is not None and k >= n_steps) or self._stop_requested:
                    if self._stop_requested:
                        result.status, result.reason = "interrupted", self._stop_requested
                    break
                for u in stepped:
                    u.do_step(k, t, T)
                    if not isfinite(sum(u.outputs)):  # check_finite's test, then its report
                        check_finite(u, t)
                k += 1
                if period:
                    deadline = pace0 + k * period
                    self.next_due = deadline
                    now = time.perf_counter()
                    if now > deadline:  # the step's work ended after the next point was due
                        result.deadline_misses += 1
                    else:
                        # sleep, then spin the last SPIN_S: waking from a sleep on an idle
                        # (virtual) machine can take milliseconds; the spin costs ~2% CPU
                        if deadline - now > SPIN_S:
                            time.sleep(deadline - now - SPIN_S)
                        while time.perf_counter() < deadline:
                            pass
        except UnitFailure as e:
            result.status, result.reason, result.failure = "failed", str(e), e
        except KeyboardInterrupt:
            result.status, result.reason = "interrupted", "interrupted (Ctrl-C)"
        finally:
            result.wall_time = time.perf_counter() - wall0
            sim = result.t_end - self.t0
            result.realtime_factor = sim / result.wall_time if result.wall_time > 0 else math.inf
            for u in reversed(started):
                try:
                    u.terminate()
                except Exception:  # noqa: S110 - terminate must not hide the run's result
                    pass
            for obs in self.observers:
                obs.on_stop(self, result)
        return result
