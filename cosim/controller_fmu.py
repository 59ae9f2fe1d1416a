"""The built-in controller as an FMI 2.0 co-simulation FMU (pythonfmu).

The FMU runs the same code as a scenario run: :class:`~quadcosim.cosim.controller.
ControllerUnit` for the law of section 3, :class:`~quadcosim.cosim.units.SensorUnit` for
the pose tracker and the trajectories of :mod:`quadcosim.cosim.reference` for the
reference, all three inside one FMU, so that a loop of two FMUs (the plant and this) is the
whole closed loop of a scenario. Its inputs are the plant's pose; its outputs are the motor
commands and what the law computed; every setting of the scenario's ``[controller]``,
``[reference]`` and ``[sensor]`` sections is a parameter (see ``docs/fmi.md``).

The FMU embeds no Python: the Python that hosts it (fmpy, libcosimpy, or any FMI tool that
runs inside a Python process) must have ``pythonfmu`` and ``quadcosim`` installed.
"""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
from pathlib import Path

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real

from .controller import ControllerUnit, Gains, ManualInputs, Model
from .reference import Circle, Hold, Waypoints
from .units import POSE, ReferenceUnit, SensorUnit

#: Waypoints the FMU can hold (parameters wp1_x ... wp16_z).
MAX_WAYPOINTS = 16
#: Values of the ``trajectory`` parameter.
TRAJECTORIES = {"hold": 0, "waypoints": 1, "circle": 2}

_M = (2.0, 1.0, 0.2, 0.1)
#: Real parameters: name -> (default, description). Defaults are the scenario defaults.
REAL_PARAMETERS: dict[str, tuple[float, str]] = {
    "T": (1.0 / 14.0, "Sampling period of the (67) backward differences [s]"),
    "a_z1": (4 * 0.52, "Altitude gain on the vertical speed error, (25)"),
    "a_z2": (4 * 0.52, "Altitude gain on the height error, (25)"),
    "a_psi1": (4.0, "Yaw gain on the yaw rate, (26)"),
    "a_psi2": (4.0, "Yaw gain on the yaw error, (26)"),
    **{f"M_theta{i + 1}": (m, f"Saturation level M{i + 1} of the pitch law (66) [rad/s2]")
       for i, m in enumerate(_M)},
    **{f"M_phi{i + 1}": (m, f"Saturation level M{i + 1} of the roll law (61) [rad/s2]")
       for i, m in enumerate(_M)},
    "mass": (Model.m, "The controller's model of the mass [kg]"),
    "Ixx": (Model.Ixx, "Model inertia about the body x axis [kg.m2]"),
    "Iyy": (Model.Iyy, "Model inertia about the body y axis [kg.m2]"),
    "Izz": (Model.Izz, "Model inertia about the body z axis [kg.m2]"),
    "l": (Model.l, "Model arm length [m]"),
    "k": (Model.k, "Model thrust coefficient, (5) [N.s2/rad2]"),
    "b": (Model.b, "Model reaction-couple coefficient, (7) [N.m.s2/rad2]"),
    "g": (Model.g, "Model gravitational acceleration [m/s2]"),
    "w_min": (Model.w_min, "Lowest motor speed the allocation commands [rad/s]"),
    "w_max": (Model.w_max, "Highest motor speed the allocation commands [rad/s]"),
    "manual_throttle": (0.0, "Manual throttle u [N] (used when mode_throttle = 1)"),
    "manual_yaw": (0.0, "Manual tau~_psi [rad/s2] (used when mode_yaw = 1)"),
    "manual_pitch": (0.0, "Manual tau~_theta [rad/s2] (used when mode_pitch = 1)"),
    "manual_roll": (0.0, "Manual tau~_phi [rad/s2] (used when mode_roll = 1)"),
    "ref_x": (0.0, "Reference x of a hold [m]"),
    "ref_y": (0.0, "Reference y of a hold [m]"),
    "ref_z": (0.3, "Reference height of a hold or a circle [m]"),
    "ref_psi": (0.0, "Reference yaw [rad]"),
    "traj_start": (0.0, "Time at which a waypoints or circle trajectory starts [s]"),
    "traj_speed": (1.0, "Speed along the waypoints [m/s]"),
    "circle_cx": (0.0, "Circle centre x [m]"),
    "circle_cy": (0.0, "Circle centre y [m]"),
    "circle_radius": (1.0, "Circle radius [m]"),
    "circle_period": (30.0, "Time of one turn of the circle [s]"),
    **{f"wp{i}_{a}": (0.0, f"Waypoint {i}, {a} [m]") for i in range(1, MAX_WAYPOINTS + 1)
       for a in "xyz"},
    "noise_position": (0.0, "Standard deviation of the sensor's position noise [m]"),
    "noise_angle": (0.0, "Standard deviation of the sensor's angle noise [rad]"),
}
#: Integer parameters: name -> (default, description).
INTEGER_PARAMETERS: dict[str, tuple[int, str]] = {
    "trajectory": (0, "Reference: 0 hold at ref_x, ref_y, ref_z; 1 waypoints; 2 circle"),
    "wp_count": (1, f"Number of waypoints used (1 to {MAX_WAYPOINTS})"),
    "seed": (0, "Seed of the sensor noise"),
    **{f"mode_{a}": (0, f"{a}: 0 automatic, 1 manual (section 4.1)")
       for a in ("throttle", "yaw", "pitch", "roll")},
}

_OUTPUT_DOC = {
    "w1_cmd": "Speed command of motor 1 [rad/s]", "w2_cmd": "Speed command of motor 2 [rad/s]",
    "w3_cmd": "Speed command of motor 3 [rad/s]", "w4_cmd": "Speed command of motor 4 [rad/s]",
    "u": "Thrust u of (24) [N]", "tau_psi": "tau~_psi of (26) [rad/s2]",
    "tau_theta": "tau~_theta of (66) [rad/s2]", "tau_phi": "tau~_phi of (61) [rad/s2]",
    "alloc_limited": "1 if the yaw moment gave way to the motor limits, 2 roll/pitch too",
}
REFERENCE_OUTPUTS = ReferenceUnit.OUTPUTS


def _output_doc(name: str) -> str:
    if name in _OUTPUT_DOC:
        return _OUTPUT_DOC[name]
    if name.endswith("_dot"):
        return f"(67) backward difference of {name[:-4]}"
    if name.startswith("nu"):
        return f"{name.split('_')[0]} of (39), (49), (56) for {name.split('_')[1]}"
    if name.startswith("sat"):
        return f"1 while saturation level {name[3]} of the {name[5:]} law is active"
    return name


class Controller(Fmi2Slave):
    """The nested-saturation controller with its reference and pose sensor."""

    author = "quadcosim"
    description = ("Nested-saturation controller of Castillo, Dzul and Lozano (section 3), "
                   "with its reference trajectory and pose sensor; inputs: the plant's pose; "
                   "outputs: motor speed commands")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name, (default, _) in REAL_PARAMETERS.items():
            setattr(self, name, float(default))
        for name, (default, _) in INTEGER_PARAMETERS.items():
            setattr(self, name, int(default))
        for name in POSE:
            setattr(self, name, 0.0)
        self.armed = True
        self._unit = self._make_unit()
        self._unit.setup(0.0)
        self._sensor = SensorUnit()
        self._reference = Hold(0.0, 0.0, 0.3)
        self._ref_now = self._reference(0.0)

        fixed, param = Fmi2Variability.fixed, Fmi2Causality.parameter
        for name, (_, doc) in REAL_PARAMETERS.items():
            self.register_variable(Real(name, causality=param, variability=fixed,
                                        description=doc))
        for name, (_, doc) in INTEGER_PARAMETERS.items():
            self.register_variable(Integer(name, causality=param, variability=fixed,
                                           description=doc))
        self.register_variable(Boolean("armed", causality=param, variability=fixed,
                                       description="false: the motors are commanded to stop"))
        for name in POSE:
            self.register_variable(Real(name, causality=Fmi2Causality.input,
                                        description=f"Plant pose {name} (before the sensor)"))
        for i, name in enumerate(ControllerUnit.OUTPUTS):
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        description=_output_doc(name),
                                        getter=lambda i=i: self._unit.outputs[i]))
        for i, name in enumerate(REFERENCE_OUTPUTS):
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        description=f"Reference {name[:-4]} at this point",
                                        getter=lambda i=i: self._ref_now[i]))

    def to_xml(self, model_options=None):
        """pythonfmu's model description, with the outputs listed as initial unknowns too
        (they are calculated from the parameters during initialization)."""
        from xml.etree.ElementTree import SubElement

        root = super().to_xml(model_options or {})
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        if outputs is not None:
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", attrib=dict(unknown.attrib))
        return root

    # ---- from the parameters to the units -------------------------------------------
    def _make_unit(self) -> ControllerUnit:
        gains = Gains(self.a_z1, self.a_z2, self.a_psi1, self.a_psi2,
                      tuple(getattr(self, f"M_theta{i}") for i in range(1, 5)),
                      tuple(getattr(self, f"M_phi{i}") for i in range(1, 5)))
        model = Model(m=self.mass, Ixx=self.Ixx, Iyy=self.Iyy, Izz=self.Izz, l=self.l,
                      k=self.k, b=self.b, g=self.g, w_min=self.w_min, w_max=self.w_max)
        modes = {a: ("manual" if getattr(self, f"mode_{a}") else "auto")
                 for a in ("throttle", "yaw", "pitch", "roll")}
        manual = ManualInputs(self.manual_throttle, self.manual_yaw, self.manual_pitch,
                              self.manual_roll)
        return ControllerUnit(gains, model, self.T, modes=modes, manual=manual,
                              armed=bool(self.armed))

    def _make_reference(self):
        if self.trajectory == TRAJECTORIES["waypoints"]:
            n = self.wp_count
            if not 1 <= n <= MAX_WAYPOINTS:
                raise ValueError(f"wp_count = {n} must be in 1..{MAX_WAYPOINTS}")
            pts = tuple((getattr(self, f"wp{i}_x"), getattr(self, f"wp{i}_y"),
                         getattr(self, f"wp{i}_z")) for i in range(1, n + 1))
            return Waypoints(pts, self.traj_speed, self.traj_start, self.ref_psi)
        if self.trajectory == TRAJECTORIES["circle"]:
            return Circle((self.circle_cx, self.circle_cy), self.circle_radius, self.ref_z,
                          self.circle_period, self.traj_start, self.ref_psi)
        if self.trajectory != TRAJECTORIES["hold"]:
            raise ValueError(f"trajectory = {self.trajectory} must be 0, 1 or 2")
        return Hold(self.ref_x, self.ref_y, self.ref_z, self.ref_psi)

    def setup_experiment(self, start_time, stop_time, tolerance):
        self._t0 = start_time

    def exit_initialization_mode(self):
        if not (self.T > 0 and math.isfinite(self.T)):
            raise ValueError(f"T = {self.T} must be positive")
        self._unit = self._make_unit()  # checks the gains, as a scenario does
        self._sensor = SensorUnit(self.noise_position, self.noise_angle, self.seed)
        self._reference = self._make_reference()
        t0 = getattr(self, "_t0", 0.0)
        self._sensor.setup(t0)
        self._unit.setup(t0)
        self._ref_now = self._reference(t0)

    def do_step(self, current_time, step_size):
        s, u = self._sensor, self._unit
        s.inputs[:] = (self.x, self.y, self.z, self.psi, self.theta, self.phi)
        s.evaluate(0, current_time)
        self._ref_now = ref = self._reference(current_time)
        u.inputs[0:6] = s.outputs
        u.inputs[6:13] = ref
        u.do_step(0, current_time, step_size)
        return True


# ---- building --------------------------------------------------------------------------

_SCRIPT = "from quadcosim.cosim.controller_fmu import Controller  # noqa: F401\n"


def build_controller_fmu(output: str | Path) -> Path:
    """Write Controller.fmu (a file path, or a folder to put it in); returns its path."""
    from pythonfmu.builder import FmuBuilder

    out = Path(output)
    if out.is_dir():
        out = out / "Controller.fmu"
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="quadcosim-controller-") as tmp:
        script = Path(tmp) / "quadcosim_controller.py"
        script.write_text(_SCRIPT)
        tmp_fmu = Path(tmp) / "Controller.fmu"
        # a controller FMU that ran in this process left its own copy of the module
        sys.modules.pop(script.stem, None)
        try:
            FmuBuilder.build_FMU(script, dest=tmp_fmu)
        finally:  # the builder imports the script from its folder: leave no trace
            if tmp in sys.path:
                sys.path.remove(tmp)
            sys.modules.pop(script.stem, None)
        tmp_out = out.with_name(f".{out.name}.tmp")
        shutil.copyfile(tmp_fmu, tmp_out)
        tmp_out.replace(out)
    return out


def scenario_parameters(scenario) -> dict[str, float | int | bool]:
    """The FMU's parameter values that make it the scenario's controller, reference and
    sensor. Raises ValueError for what the FMU cannot carry (a script, waypoints beyond
    MAX_WAYPOINTS)."""
    c, r, s = scenario.controller, scenario.reference, scenario.sensor
    p: dict[str, float | int | bool] = {"T": float(scenario.simulation.T)}
    for name in ("a_z1", "a_z2", "a_psi1", "a_psi2", "mass", "Ixx", "Iyy", "Izz", "l", "k",
                 "b", "g", "w_min", "w_max", *(f"M_theta{i}" for i in range(1, 5)),
                 *(f"M_phi{i}" for i in range(1, 5))):
        p[name] = float(getattr(c, name))
    for axis in ("throttle", "yaw", "pitch", "roll"):
        p[f"mode_{axis}"] = int(getattr(c.modes, axis) == "manual")
        p[f"manual_{axis}"] = float(getattr(c.manual, axis))
    p.update(ref_x=r.x, ref_y=r.y, ref_z=r.z, ref_psi=r.psi)
    tr = r.trajectory
    if tr is None or tr.type == "hold":
        p["trajectory"] = TRAJECTORIES["hold"]
    elif tr.type == "circle":
        p.update(trajectory=TRAJECTORIES["circle"], circle_cx=tr.center[0],
                 circle_cy=tr.center[1], circle_radius=tr.radius, circle_period=tr.period,
                 traj_start=tr.start)
    else:
        pts = [tr.start_point, tr.end_point] if tr.type == "line" else list(tr.points)
        if len(pts) > MAX_WAYPOINTS:
            raise ValueError(f"the controller FMU holds at most {MAX_WAYPOINTS} waypoints, "
                             f"the scenario has {len(pts)}")
        p.update(trajectory=TRAJECTORIES["waypoints"], wp_count=len(pts),
                 traj_speed=tr.speed, traj_start=tr.start)
        for i, pt in enumerate(pts, 1):
            p[f"wp{i}_x"], p[f"wp{i}_y"], p[f"wp{i}_z"] = (float(v) for v in pt)
    p.update(noise_position=s.noise_position, noise_angle=s.noise_angle, seed=int(s.seed))
    return p
