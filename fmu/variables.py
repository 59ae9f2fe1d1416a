"""The Quadrotor FMU's variables: one table, from which the C header and the XML are made.

Keeping the table here (and only here) means the value references in the C code and in
``modelDescription.xml`` cannot drift apart. :mod:`quadcosim.fmu.build` writes
``variables.h`` and ``modelDescription.xml`` from it.

Frames and conventions (see ``docs/model.md``): inertial frame with z up (the paper's
figure 2); Euler angles eta = (psi, theta, phi) with body-to-inertial rotation
``R = Rz(psi) Rx(-phi) Ry(-theta)``, which makes (13) hold exactly at psi = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The paper's sampling period T (section 4.2): 1/14 s.
T_PAPER = 1.0 / 14.0

#: Internal RK4 steps per paper sampling period (default of parameter ``solver_step``),
#: chosen by the accuracy study of docs/model.md (bench/bench_fmu_substeps.py).
SUBSTEPS_PER_T = 20

#: The most RK4 steps one ``fmi2DoStep`` takes: it bounds the work of a single call (about
#: 0.3 s on a 2020s core). With the default solver_step the largest step is about 3571 s;
#: a longer step is refused with a message that gives the largest one.
MAX_SOLVER_STEPS_PER_DOSTEP = 1_000_000


@dataclass(frozen=True)
class Var:
    name: str
    causality: str  # parameter | input | output | local
    unit: str
    description: str
    start: float | None = None
    min: float | None = None
    max: float | None = None
    variability: str = "continuous"
    derivative_of: str | None = None  # for derivatives of continuous states
    type: str = "Real"


def _param(name, unit, start, lo, hi, desc):
    return Var(name, "parameter", unit, desc, start=start, min=lo, max=hi, variability="fixed")


def _out(name, unit, desc, der=None):
    return Var(name, "output", unit, desc, derivative_of=der)


#: Continuous states, in the order of the Model Exchange state vector.
STATES = ("x", "y", "z", "vx", "vy", "vz", "psi", "theta", "phi", "p", "q", "r",
          "w1", "w2", "w3", "w4")


REALS: tuple[Var, ...] = (
    # -- physical parameters ------------------------------------------------------------
    _param("m", "kg", 0.52, 1e-3, 1e3, "Mass m of the rotorcraft, eq. (1)"),
    _param("Ixx", "kg.m2", 6.228e-3, 1e-9, 1e3, "Moment of inertia about the body x axis"),
    _param("Iyy", "kg.m2", 6.228e-3, 1e-9, 1e3, "Moment of inertia about the body y axis"),
    _param("Izz", "kg.m2", 1.121e-2, 1e-9, 1e3, "Moment of inertia about the body z axis"),
    _param("l", "m", 0.205, 1e-3, 10.0, "Distance l from each motor to the centre of mass (7)"),
    _param("k", "N.s2/rad2", 2.98e-6, 1e-12, 1.0, "Thrust coefficient k in f_i = k w_i^2, eq. (5)"),
    _param("b", "N.m.s2/rad2", 1.14e-7, 0.0, 1.0,
           "Reaction-couple coefficient: |tau_Mi| = b w_i^2, eq. (7)"),
    _param("tau_motor", "s", 0.02, 0.0, 10.0,
           "Motor time constant of the first-order lag (0: speeds follow commands at once)"),
    _param("w_min", "rad/s", 0.0, 0.0, 1e5, "Lowest motor speed"),
    _param("w_max", "rad/s", 1000.0, 0.0, 1e5, "Highest motor speed"),
    _param("g", "m/s2", 9.81, 0.0, 100.0, "Gravitational acceleration g, eq. (3)"),
    _param("solver_step", "s", T_PAPER / SUBSTEPS_PER_T, 1e-7, 1.0,
           "Fixed RK4 step of Co-Simulation, on the grid startTime + n solver_step (a "
           "communication step that ends off the grid ends with a shorter RK4 step); one "
           f"fmi2DoStep takes at most {MAX_SOLVER_STEPS_PER_DOSTEP} RK4 steps, so the "
           f"largest communication step is {MAX_SOLVER_STEPS_PER_DOSTEP} solver_step "
           f"({MAX_SOLVER_STEPS_PER_DOSTEP * T_PAPER / SUBSTEPS_PER_T:.0f} s at the default)"),
    # -- initial state ------------------------------------------------------------------
    _param("x0", "m", 0.0, -1e6, 1e6, "Initial x"),
    _param("y0", "m", 0.0, -1e6, 1e6, "Initial y"),
    _param("z0", "m", 0.0, 0.0, 1e6, "Initial z (height above the ground, z up)"),
    _param("vx0", "m/s", 0.0, -1e3, 1e3, "Initial x velocity"),
    _param("vy0", "m/s", 0.0, -1e3, 1e3, "Initial y velocity"),
    _param("vz0", "m/s", 0.0, -1e3, 1e3, "Initial z velocity"),
    _param("psi0", "rad", 0.0, -1e3, 1e3, "Initial yaw angle psi"),
    _param("theta0", "rad", 0.0, -1e3, 1e3, "Initial pitch angle theta"),
    _param("phi0", "rad", 0.0, -1.5, 1.5,
           "Initial roll angle phi (the Euler angles are singular at |phi| = pi/2)"),
    _param("psi_dot0", "rad/s", 0.0, -100.0, 100.0, "Initial yaw rate"),
    _param("theta_dot0", "rad/s", 0.0, -100.0, 100.0, "Initial pitch rate"),
    _param("phi_dot0", "rad/s", 0.0, -100.0, 100.0, "Initial roll rate"),
    _param("w_init", "rad/s", 0.0, 0.0, 1e5,
           "Initial speed of all four motors (clipped to [w_min, w_max])"),
    # -- inputs -------------------------------------------------------------------------
    Var("w1_cmd", "input", "rad/s", "Speed command of motor 1 (lateral, +y side, clockwise)",
        start=0.0),
    Var("w2_cmd", "input", "rad/s", "Speed command of motor 2 (front, +x, counter-clockwise)",
        start=0.0),
    Var("w3_cmd", "input", "rad/s", "Speed command of motor 3 (lateral, -y side, clockwise)",
        start=0.0),
    Var("w4_cmd", "input", "rad/s", "Speed command of motor 4 (rear, -x, counter-clockwise)",
        start=0.0),
    Var("F_ext_x", "input", "N", "External force on the centre of mass, inertial x (gusts)",
        start=0.0),
    Var("F_ext_y", "input", "N", "External force on the centre of mass, inertial y (gusts)",
        start=0.0),
    Var("F_ext_z", "input", "N", "External force on the centre of mass, inertial z (gusts)",
        start=0.0),
    # -- outputs: pose and rates --------------------------------------------------------
    _out("x", "m", "Position x of the centre of mass, frame I", der=None),
    _out("y", "m", "Position y of the centre of mass, frame I"),
    _out("z", "m", "Height z of the centre of mass, frame I (up)"),
    _out("vx", "m/s", "Velocity dx/dt", der="x"),
    _out("vy", "m/s", "Velocity dy/dt", der="y"),
    _out("vz", "m/s", "Velocity dz/dt", der="z"),
    _out("ax", "m/s2", "Acceleration d2x/dt2, eq. (13)", der="vx"),
    _out("ay", "m/s2", "Acceleration d2y/dt2, eq. (13)", der="vy"),
    _out("az", "m/s2", "Acceleration d2z/dt2, eq. (13)", der="vz"),
    _out("psi", "rad", "Yaw angle psi"),
    _out("theta", "rad", "Pitch angle theta"),
    _out("phi", "rad", "Roll angle phi"),
    _out("psi_dot", "rad/s", "Yaw rate dpsi/dt", der="psi"),
    _out("theta_dot", "rad/s", "Pitch rate dtheta/dt", der="theta"),
    _out("phi_dot", "rad/s", "Roll rate dphi/dt", der="phi"),
    _out("p", "rad/s", "Body angular rate about the body x axis"),
    _out("q", "rad/s", "Body angular rate about the body y axis"),
    _out("r", "rad/s", "Body angular rate about the body z axis"),
    _out("w1", "rad/s", "Speed of motor 1"),
    _out("w2", "rad/s", "Speed of motor 2"),
    _out("w3", "rad/s", "Speed of motor 3"),
    _out("w4", "rad/s", "Speed of motor 4"),
    # -- outputs: what the motors apply -------------------------------------------------
    _out("u", "N", "Total thrust u = f1 + f2 + f3 + f4, eq. (5)"),
    _out("tau_psi", "N.m", "Generalized yaw moment of (14): sum of motor couples at level"),
    _out("tau_theta", "N.m", "Generalized pitch moment of (14): (f2 - f4) l at level"),
    _out("tau_phi", "N.m", "Generalized roll moment of (14): (f3 - f1) l at level"),
    _out("M_x", "N.m", "Moment about the body x axis: (f1 - f3) l"),
    _out("M_y", "N.m", "Moment about the body y axis: (f4 - f2) l"),
    _out("M_z", "N.m", "Moment about the body z axis: sum of the motors' reaction couples"),
    # -- locals: derivatives of the remaining states ------------------------------------
    Var("der(p)", "local", "rad/s2", "Derivative of p", derivative_of="p"),
    Var("der(q)", "local", "rad/s2", "Derivative of q", derivative_of="q"),
    Var("der(r)", "local", "rad/s2", "Derivative of r", derivative_of="r"),
    Var("der(w1)", "local", "rad/s2", "Derivative of w1", derivative_of="w1"),
    Var("der(w2)", "local", "rad/s2", "Derivative of w2", derivative_of="w2"),
    Var("der(w3)", "local", "rad/s2", "Derivative of w3", derivative_of="w3"),
    Var("der(w4)", "local", "rad/s2", "Derivative of w4", derivative_of="w4"),
)

BOOLEANS: tuple[Var, ...] = (
    Var("in_contact", "output", "", "True while the rotorcraft rests on the ground (z = 0)",
        variability="discrete", type="Boolean"),
)

#: Units used above, as (name, {base unit: exponent}).
UNITS = {
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "s": {"s": 1},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.s2/rad2": {"kg": 1, "m": 1, "rad": -2},
    "N.m.s2/rad2": {"kg": 1, "m": 2, "rad": -2},
}

N_EVENT_INDICATORS = 2


def value_references() -> dict[str, int]:
    """Name -> value reference (Real and Boolean spaces are separate, both from 0)."""
    vrs = {v.name: i for i, v in enumerate(REALS)}
    vrs.update({v.name: i for i, v in enumerate(BOOLEANS)})
    return vrs


def c_ident(name: str) -> str:
    return name.replace("der(", "der_").replace(")", "")
