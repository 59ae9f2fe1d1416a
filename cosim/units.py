"""Co-simulation units other than the controller: the plant FMU, the pose sensor, the
reference and the disturbance.

A unit has a ``name``, ``INPUTS`` and ``OUTPUTS`` (names), lists ``inputs`` and
``outputs`` of the same lengths, ``setup(t0)``, ``terminate()``, and either
``do_step(k, t, h)`` (a unit with state, stepped by the master; its outputs at t_k are
known before it sees its inputs at t_k) or ``evaluate(k, t)`` with ``feedthrough = True``
(its outputs at t_k follow from its inputs at t_k and t; evaluated in dependency order at
each communication point, so it adds no delay).
"""

from __future__ import annotations

import math
import random
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from quadcosim.fmu.plant import Plant, PlantError, resolve

from .reference import Hold

POSE = ("x", "y", "z", "psi", "theta", "phi")


class UnitFailure(RuntimeError):
    """A unit failed: names the unit, the time and, where known, the variable."""

    def __init__(self, unit: str, t: float, message: str, variable: str | None = None):
        self.unit, self.t, self.variable, self.message = unit, t, variable, message
        super().__init__(f"unit '{unit}' failed at t = {t:.6g} s: {message}")


class PlantUnit:
    """The Quadrotor FMU (Co-Simulation, through fmpy)."""

    feedthrough = False
    INPUTS = ("w1_cmd", "w2_cmd", "w3_cmd", "w4_cmd", "F_ext_x", "F_ext_y", "F_ext_z")
    OUTPUTS = POSE + ("vx", "vy", "vz", "psi_dot", "theta_dot", "phi_dot", "p", "q", "r",
                      "w1", "w2", "w3", "w4", "u", "tau_psi", "tau_theta", "tau_phi")

    def __init__(self, params: Mapping[str, float] | None = None, *, fmu=None,
                 name: str = "plant"):
        self.name = name
        self.params = dict(params or {})
        self.fmu = fmu
        self.inputs = [0.0] * len(self.INPUTS)
        self.outputs = [0.0] * len(self.OUTPUTS)
        self._in_vrs = resolve(self.INPUTS)
        self._out_vrs = resolve(self.OUTPUTS)
        self.plant: Plant | None = None
        self._exchange = None

    def setup(self, t0: float) -> None:
        try:
            self.plant = Plant(self.params, fmu=self.fmu, instance_name=self.name,
                               start_time=t0)
            _, get = self.plant.io(self._in_vrs, self._out_vrs)
            self.outputs[:] = get()
            self._exchange = self.plant.exchanger(self._in_vrs, self._out_vrs)
        except PlantError as e:
            raise UnitFailure(self.name, t0, str(e), _variable_in(e)) from e

    def do_step(self, k: int, t: float, h: float) -> None:
        try:
            self.outputs[:] = self._exchange(self.inputs, t + h)
        except PlantError as e:
            raise UnitFailure(self.name, t, str(e), _variable_in(e)) from e

    def terminate(self) -> None:
        if self.plant is not None:
            self.plant.close()
            self.plant = None


def _variable_in(err) -> str | None:
    """The variable that an FMU message names, if any."""
    text = str(err)
    m = re.search(r"(?:state |fmi2SetReal: )(\w+)", text)
    return m.group(1) if m else None


@dataclass
class SensorUnit:
    """The pose tracker (a Polhemus in the paper): it measures the pose only, with
    optional white Gaussian noise (seeded, so runs are reproducible)."""

    noise_position: float = 0.0
    noise_angle: float = 0.0
    seed: int = 0
    name: str = "sensor"
    feedthrough = True
    INPUTS = POSE
    OUTPUTS = POSE

    def __post_init__(self):
        self.inputs = [0.0] * 6
        self.outputs = [0.0] * 6
        self._rng = random.Random(self.seed)

    def setup(self, t0: float) -> None:
        self._rng = random.Random(self.seed)

    def evaluate(self, k: int, t: float) -> None:
        sp, sa = self.noise_position, self.noise_angle
        i = self.inputs
        if sp == 0.0 and sa == 0.0:
            self.outputs[:] = i
            return
        g = self._rng.gauss
        self.outputs[:] = (i[0] + g(0, sp), i[1] + g(0, sp), i[2] + g(0, sp),
                           i[3] + g(0, sa), i[4] + g(0, sa), i[5] + g(0, sa))

    def terminate(self) -> None:
        pass


@dataclass
class ReferenceUnit:
    """The setpoint or trajectory, as outputs x_ref ... vz_ref at each communication point."""

    reference: object  # t -> 7-tuple, see quadcosim.cosim.reference
    name: str = "reference"
    feedthrough = True
    INPUTS = ()
    OUTPUTS = ("x_ref", "y_ref", "z_ref", "psi_ref", "vx_ref", "vy_ref", "vz_ref")

    def __post_init__(self):
        self.inputs = []
        self.outputs = [0.0] * 7
        self._held = None  # a Hold whose (constant) values the outputs hold

    def setup(self, t0: float) -> None:
        self._held = None
        self.evaluate(0, t0)

    def evaluate(self, k: int, t: float) -> None:
        ref = self.reference
        if ref is self._held:  # a setpoint (frozen) already written: nothing changes
            return
        self.outputs[:] = ref(t)
        self._held = ref if type(ref) is Hold else None

    def terminate(self) -> None:
        pass


@dataclass(frozen=True)
class Gust:
    """A force on the centre of mass, inertial frame [N], from ``start`` for ``duration``
    seconds, ramped up and down over ``rise`` seconds."""

    start: float
    duration: float
    force: tuple[float, float, float]
    rise: float = 0.0

    def scale(self, t: float) -> float:
        if t < self.start or t > self.start + self.duration:
            return 0.0
        if self.rise <= 0.0:
            return 1.0
        return min(1.0, (t - self.start) / self.rise,
                   (self.start + self.duration - t) / self.rise)


@dataclass
class DisturbanceUnit:
    """External forces on the plant (gusts), as a function of time."""

    gusts: Sequence[Gust] = field(default_factory=tuple)
    name: str = "disturbance"
    feedthrough = True
    INPUTS = ()
    OUTPUTS = ("F_ext_x", "F_ext_y", "F_ext_z")

    def __post_init__(self):
        self.inputs = []
        self.outputs = [0.0] * 3

    def setup(self, t0: float) -> None:
        self.evaluate(0, t0)

    def evaluate(self, k: int, t: float) -> None:
        if not self.gusts:
            self.outputs[:] = (0.0, 0.0, 0.0)
            return
        f = [0.0, 0.0, 0.0]
        for gust in self.gusts:
            s = gust.scale(t)
            if s:
                for i in range(3):
                    f[i] += s * gust.force[i]
        self.outputs[:] = f

    def terminate(self) -> None:
        pass


def check_finite(unit, t: float) -> None:
    """Raise UnitFailure if any output of the unit is NaN or infinite."""
    if math.isfinite(sum(unit.outputs)):  # NaN and inf propagate through the sum
        return
    for name, v in zip(unit.OUTPUTS, unit.outputs, strict=True):
        if not math.isfinite(v):
            raise UnitFailure(unit.name, t, f"output {name} is {v}", name)
