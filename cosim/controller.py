"""The controller of section 3: nested saturations for roll and pitch, PD altitude and yaw,
sampled at T with backward-difference derivatives, as a co-simulation unit.

Equation numbers refer to the paper (shared as four-rotor-mini-rotorcraft.md). The hot
path is plain scalar ``math``: one sample costs a few tens of microseconds.

What the law is fed (section 4.2, tracking): position errors ``x - x_d``, ``y - y_d``,
``z - z_d``, ``psi - psi_d`` and velocity errors ``(67)-derivative - reference velocity``;
the reference acceleration is not fed forward. The horizontal errors are turned into the
yaw frame (by -psi) before (61) and (66), which were derived at psi = 0, so that the laws
keep their meaning at any heading; at psi = 0 this is the identity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

#: The four control inputs of section 4.1, each manual or automatic.
AXES = ("throttle", "yaw", "pitch", "roll")


@dataclass(frozen=True)
class Gains:
    """Gains named as in the paper. ``M_theta[i]`` is M_theta(i+1), likewise ``M_phi``."""

    a_z1: float
    a_z2: float
    a_psi1: float
    a_psi2: float
    M_theta: tuple[float, float, float, float] = (2.0, 1.0, 0.2, 0.1)
    M_phi: tuple[float, float, float, float] = (2.0, 1.0, 0.2, 0.1)

    def problems(self) -> list[tuple[str, str]]:
        """Every broken condition, as (gain name, message): M1 >= 2 M2 >= 4 M3 >= 8 M4 > 0,
        (42), (47), (54), and positive, finite gains."""
        out = []
        for name in ("a_z1", "a_z2", "a_psi1", "a_psi2"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                out.append((name, f"{name} must be positive and finite, got {v}"))
        for name, M in (("theta", self.M_theta), ("phi", self.M_phi)):
            if any(not (m > 0 and math.isfinite(m)) for m in M):
                out.append((f"M_{name}1", f"M_{name}1..4 must be positive and finite, got "
                                          f"{list(M)}"))
                continue
            for i, eq in ((0, "(42)"), (1, "(47)"), (2, "(54)")):
                if M[i] < 2 * M[i + 1]:
                    out.append((f"M_{name}{i + 1}",
                                f"M_{name}{i + 1} = {M[i]:g} must be >= 2 M_{name}{i + 2} = "
                                f"{2 * M[i + 1]:g}, {eq}"))
        return out

    def as_mapping(self) -> dict[str, float]:
        """Flat names a_z1, ..., M_theta1..4, M_phi1..4 (the inverse of
        :func:`gains_from_mapping`)."""
        return {"a_z1": self.a_z1, "a_z2": self.a_z2, "a_psi1": self.a_psi1,
                "a_psi2": self.a_psi2,
                **{f"M_theta{i + 1}": m for i, m in enumerate(self.M_theta)},
                **{f"M_phi{i + 1}": m for i, m in enumerate(self.M_phi)}}

    def check(self) -> None:
        """Raise ValueError with the first of :meth:`problems`, if any."""
        found = self.problems()
        if found:
            raise ValueError(found[0][1])


@dataclass(frozen=True)
class Model:
    """What the controller knows of the vehicle (its model, not the plant's truth)."""

    m: float = 0.52
    Ixx: float = 6.228e-3
    Iyy: float = 6.228e-3
    Izz: float = 1.121e-2
    l: float = 0.205
    k: float = 2.98e-6
    b: float = 1.14e-7
    g: float = 9.81
    w_min: float = 0.0
    w_max: float = 1000.0

    def __post_init__(self):
        # allocate() divides by b / k: without a reaction couple, (7), no speeds make yaw
        if self.b == 0:
            raise ValueError("b = 0: the motors could not make a yaw moment, (7)")


def sat(s: float, M: float) -> float:
    """The saturation sigma_i of figure 3: linear in [-M, M], constant outside."""
    return M if s > M else (-M if s < -M else s)


def wrap_angle(a: float) -> float:
    """An angle difference in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def nested_saturation(angle: float, rate: float, pos: float, vel: float, g: float,
                      M: tuple[float, float, float, float], sign: float,
                      out: list[float] | None = None) -> float:
    """(61) for roll (sign = +1, pos = y) and (66) for pitch (sign = -1, pos = x).

    With the chain of (39), (49), (56):
    nu1 = a + a_dot, nu2 = 2 a + a_dot + s v/g, nu3 = 3 a + a_dot + 3 s v/g + s p/g,
    and tau~ = -sigma1(a_dot + sigma2(nu1 + sigma3(nu2 + sigma4(nu3)))).
    ``out``, if given, receives [nu1, nu2, nu3, s1, s2, s3, s4] (the saturation
    arguments s_i, whose |s_i| > M_i means level i saturates).
    """
    v = sign * vel / g
    p = sign * pos / g
    nu1 = angle + rate  # (39)
    nu2 = nu1 + angle + v  # (49)
    nu3 = nu2 + 2.0 * v + angle + p  # (56)
    # each sigma_i(s) = sat(s, M_i), written out as sat's comparisons (a call costs more
    # than the level: 0.3 us of a law's 5 us)
    M1, M2, M3, M4 = M
    s4 = nu3  # (59)
    s3 = nu2 + (M4 if s4 > M4 else (-M4 if s4 < -M4 else s4))  # (52)
    s2 = nu1 + (M3 if s3 > M3 else (-M3 if s3 < -M3 else s3))  # (45)
    s1 = rate + (M2 if s2 > M2 else (-M2 if s2 < -M2 else s2))  # (35)
    if out is not None:
        out[:] = (nu1, nu2, nu3, s1, s2, s3, s4)
    return -(M1 if s1 > M1 else (-M1 if s1 < -M1 else s1))


def trig(theta: float, phi: float) -> tuple[float, float, float, float]:
    """(sin theta, cos theta, sin phi, cos phi), computed once per sample."""
    return math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)


def _W(tr):
    sth, cth, sph, cph = tr
    return ((sth * cph, 0.0, -cth), (-sph, -1.0, 0.0), (cth * cph, 0.0, sth))


def W_matrix(theta: float, phi: float) -> tuple[tuple[float, ...], ...]:
    """w_body = W(eta) eta_dot for the plant's convention R = Rz(psi) Rx(-phi) Ry(-theta)
    (columns psi, theta, phi); see docs/model.md."""
    return _W(trig(theta, phi))


def _J(tr, model: Model):
    sth, cth, sph, cph = tr
    Ix, Iy, Iz = model.Ixx, model.Iyy, model.Izz
    a, c = sth * cph, cth * cph  # W[0][0], W[2][0]
    j00 = Ix * a * a + Iy * sph * sph + Iz * c * c
    j02 = -Ix * a * cth + Iz * c * sth
    j22 = Ix * cth * cth + Iz * sth * sth
    return ((j00, Iy * sph, j02), (Iy * sph, Iy, 0.0), (j02, 0.0, j22))


def J_matrix(theta: float, phi: float, model: Model):
    """J(eta) = W^T I W of (2) and (14), written out (W as in :func:`W_matrix`)."""
    return _J(trig(theta, phi), model)


def _coriolis(tr, eta_dot, model: Model):
    psi_d, theta_d, phi_d = eta_dot
    sth, cth, sph, cph = tr
    # w = W eta_dot
    w0 = sth * cph * psi_d - cth * phi_d
    w1 = -sph * psi_d - theta_d
    w2 = cth * cph * psi_d + sth * phi_d
    # W_dot eta_dot = (dW/dtheta theta_dot + dW/dphi phi_dot) eta_dot
    wd0 = theta_d * (cth * cph * psi_d + sth * phi_d) - phi_d * sth * sph * psi_d
    wd1 = -phi_d * cph * psi_d
    wd2 = theta_d * (-sth * cph * psi_d + cth * phi_d) - phi_d * cth * sph * psi_d
    Ix, Iy, Iz = model.Ixx, model.Iyy, model.Izz
    # v = I W_dot eta_dot + w x (I w)
    v0 = Ix * wd0 + (Iz - Iy) * w1 * w2
    v1 = Iy * wd1 + (Ix - Iz) * w2 * w0
    v2 = Iz * wd2 + (Iy - Ix) * w0 * w1
    # W^T v
    return (sth * cph * v0 - sph * v1 + cth * cph * v2, -v1, -cth * v0 + sth * v2)


def coriolis(theta: float, phi: float, eta_dot, model: Model):
    """C(eta, eta_dot) eta_dot of (10)-(12). For T_rot = 1/2 w^T I w with w = W eta_dot the
    Euler-Lagrange equations give C eta_dot = W^T (I W_dot eta_dot + w x I w)."""
    return _coriolis(trig(theta, phi), eta_dot, model)


def _body_moments(tr, tau):
    sth, cth, sph, cph = tr
    t_psi, t_theta, t_phi = tau
    return (sth / cph * t_psi - sph * sth / cph * t_theta - cth * t_phi,
            -t_theta,
            cth / cph * t_psi - sph * cth / cph * t_theta + sth * t_phi)


def body_moments(theta: float, phi: float, tau) -> tuple[float, float, float]:
    """Moments about the body axes for generalized forces tau: M = W^-T tau."""
    return _body_moments(trig(theta, phi), tau)


def input_change(tr, eta_dot, tau_tilde, model: Model):
    """(15): tau = C(eta, eta_dot) eta_dot + J(eta) tau~."""
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = _J(tr, model)
    c0, c1, c2 = _coriolis(tr, eta_dot, model)
    t0, t1, t2 = tau_tilde
    return (c0 + j00 * t0 + j01 * t1 + j02 * t2,
            c1 + j10 * t0 + j11 * t1 + j12 * t2,
            c2 + j20 * t0 + j21 * t1 + j22 * t2)


def _thrusts(u, M, k, l, c, sr, sy):
    a = 0.5 * (u + sy * M[2] / c)
    bb = 0.5 * (u - sy * M[2] / c)
    return (0.5 * (a + sr * M[0] / l), 0.5 * (bb - sr * M[1] / l),
            0.5 * (a - sr * M[0] / l), 0.5 * (bb + sr * M[1] / l))


def _fits(f, lo, hi):
    lo, hi = lo - 1e-12, hi + 1e-12
    return lo <= f[0] <= hi and lo <= f[1] <= hi and lo <= f[2] <= hi and lo <= f[3] <= hi


def _largest_share(make, lo_f, hi_f):
    # the largest share in [0, 1] whose thrusts fit (they fit at 0; monotone in between)
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _fits(make(mid), lo_f, hi_f) else (lo, mid)
    return make(lo)


def allocation_constants(model: Model) -> tuple[float, ...]:
    """What :func:`allocate` needs of the model, computed once: k, l, c = b / k (the
    reaction couple per thrust of (7)), the thrust bounds k w_min^2 and k w_max^2 of (5),
    the same widened by 1e-12 (the fit test), and the total thrust's bounds."""
    k, l, c = model.k, model.l, model.b / model.k
    f_lo, f_hi = k * model.w_min**2, k * model.w_max**2
    return (k, l, c, f_lo, f_hi, f_lo - 1e-12, f_hi + 1e-12, 4 * f_lo, 4 * f_hi)


def allocate(u: float, M: tuple[float, float, float], model: Model,
             constants: tuple[float, ...] | None = None) -> tuple[list[float], int]:
    """Motor speeds for total thrust u and body moments M, inverting (5) and (7).

    Thrusts are bounded by [k w_min^2, k w_max^2]. When the demand does not fit, the yaw
    moment gives way first, then roll and pitch together; the total thrust is kept as long
    as it fits at all. Returns the speeds and a flag: 0 fitted, 1 yaw reduced, 2 roll/pitch
    reduced (and yaw dropped). ``constants``: :func:`allocation_constants` of the model,
    if the caller keeps them.
    """
    k, l, c, f_lo, f_hi, lo, hi, u_lo, u_hi = constants or allocation_constants(model)
    # min(max(u, u_lo), u_hi) and the clamps below written as comparisons (the same
    # results, NaN included)
    u = u_lo if u_lo > u else u
    u = u_hi if u_hi < u else u
    flag = 0
    # _thrusts(u, M, k, l, c, 1.0, 1.0) and _fits written out (the same operations: the
    # common case, every step)
    a, bb, r, p = 0.5 * (u + M[2] / c), 0.5 * (u - M[2] / c), M[0] / l, M[1] / l
    f0, f1, f2, f3 = 0.5 * (a + r), 0.5 * (bb - p), 0.5 * (a - r), 0.5 * (bb + p)
    if not (lo <= f0 <= hi and lo <= f1 <= hi and lo <= f2 <= hi and lo <= f3 <= hi):
        if _fits(_thrusts(u, M, k, l, c, 1.0, 0.0), f_lo, f_hi):
            flag = 1
            f = _largest_share(lambda sy: _thrusts(u, M, k, l, c, 1.0, sy), f_lo, f_hi)
        else:
            flag = 2
            f = _largest_share(lambda sr: _thrusts(u, M, k, l, c, sr, 0.0), f_lo, f_hi)
        f0, f1, f2, f3 = f
    sq = math.sqrt
    f0 = f_lo if f_lo > f0 else f0
    f1 = f_lo if f_lo > f1 else f1
    f2 = f_lo if f_lo > f2 else f2
    f3 = f_lo if f_lo > f3 else f3
    return [sq((f_hi if f_hi < f0 else f0) / k), sq((f_hi if f_hi < f1 else f1) / k),
            sq((f_hi if f_hi < f2 else f2) / k), sq((f_hi if f_hi < f3 else f3) / k)], flag


@dataclass
class ManualInputs:
    """Manual values of the four control inputs of section 4.1, in the law's units:
    throttle u [N]; yaw, pitch, roll: tau~ [rad/s^2]."""

    throttle: float = 0.0
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0


#: The controller's inputs: the measured pose, the reference, and section 4.1's switches
#: (armed; each input's mode, 1 manual, 0 automatic; the manual values).
CONTROLLER_INPUTS = ("x", "y", "z", "psi", "theta", "phi", "x_ref", "y_ref", "z_ref",
                     "psi_ref", "vx_ref", "vy_ref", "vz_ref", "armed",
                     "mode_throttle", "mode_yaw", "mode_pitch", "mode_roll",
                     "manual_throttle", "manual_yaw", "manual_pitch", "manual_roll")
_ARMED = CONTROLLER_INPUTS.index("armed")
_MODE = {a: CONTROLLER_INPUTS.index(f"mode_{a}") for a in AXES}
_MANUAL = {a: CONTROLLER_INPUTS.index(f"manual_{a}") for a in AXES}


class _ManualView:
    """``controller.manual``: the manual-value inputs by axis name."""

    __slots__ = ("_inputs",)

    def __init__(self, inputs: list[float]):
        object.__setattr__(self, "_inputs", inputs)

    def __getattr__(self, axis):
        if axis in _MANUAL:
            return self._inputs[_MANUAL[axis]]
        raise AttributeError(axis)

    def __setattr__(self, axis, value):
        if axis not in _MANUAL:
            raise AttributeError(f"no manual input {axis!r}; inputs: {', '.join(AXES)}")
        self._inputs[_MANUAL[axis]] = float(value)


class ControllerUnit:
    """The sampled controller as a co-simulation unit.

    Inputs: the measured pose (x, y, z, psi, theta, phi), the reference (setpoint and
    its velocity), and the switches of section 4.1: ``armed`` (0: the motors are
    commanded to stop), ``mode_<axis>`` (1: the input is manual, 0: the law computes it)
    and ``manual_<axis>`` (the manual values: throttle u [N]; yaw, pitch, roll tau~
    [rad/s^2]). A vehicle unit drives the reference and the switches through
    connections; without one, the switches keep the values given here (``modes``,
    ``manual``, ``armed``) unless a scenario's script changes them at a communication
    point. Outputs: the four motor speed commands, and what the law computed (see
    ``OUTPUTS``: u [N] and tau~ [rad/s^2] of (24)-(26), (61), (66), the (67)
    derivatives, the nu's of (39), (49), (56), and which saturation levels are active).
    ``do_step(k, t, h)`` samples the inputs at t = k T and computes the commands that the
    master hands to the plant at the next communication point (the loop's one-step delay).
    """

    feedthrough = False
    INPUTS = CONTROLLER_INPUTS
    OUTPUTS = ("w1_cmd", "w2_cmd", "w3_cmd", "w4_cmd", "u", "tau_psi", "tau_theta",
               "tau_phi", "x_dot", "y_dot", "z_dot", "psi_dot", "theta_dot", "phi_dot",
               "nu1_theta", "nu2_theta", "nu3_theta", "nu1_phi", "nu2_phi", "nu3_phi",
               "sat1_theta", "sat2_theta", "sat3_theta", "sat4_theta",
               "sat1_phi", "sat2_phi", "sat3_phi", "sat4_phi", "alloc_limited")

    def __init__(self, gains: Gains, model: Model, T: float,
                 modes: dict[str, str] | None = None, manual: ManualInputs | None = None,
                 name: str = "controller", min_tilt_cos: float = 0.5, armed: bool = True):
        self.gains, self.model, self.T = gains, model, T
        self.name, self.min_tilt_cos = name, min_tilt_cos
        self.inputs = [0.0] * len(self.INPUTS)
        self.outputs = [0.0] * len(self.OUTPUTS)
        for axis, mode in (modes or {}).items():
            self.set_mode(axis, mode)
        manual = manual or ManualInputs()
        for axis in AXES:
            self.inputs[_MANUAL[axis]] = float(getattr(manual, axis))
        self.armed = armed
        self.__post_init__()

    def __post_init__(self) -> None:
        """After the arguments are in place (as a dataclass would call it): the gains'
        check, the memory of (67) and of the saturation chains."""
        self.gains.check()
        self._prev: list[float] | None = None
        self._chain_t = [0.0] * 7
        self._chain_p = [0.0] * 7
        self._alloc_model: Model | None = None  # allocate's constants, of this model
        self._alloc: tuple[float, ...] = ()

    @property
    def armed(self) -> bool:
        """The ``armed`` input (disarmed: the motors are commanded to stop)."""
        return self.inputs[_ARMED] >= 0.5

    @armed.setter
    def armed(self, value: bool) -> None:
        self.inputs[_ARMED] = 1.0 if value else 0.0

    @property
    def modes(self) -> dict[str, str]:
        """The modes of the four inputs, from the ``mode_*`` inputs (a copy)."""
        i = self.inputs
        return {a: "manual" if i[_MODE[a]] >= 0.5 else "auto" for a in AXES}

    @property
    def manual(self) -> _ManualView:
        """The ``manual_*`` inputs by axis name (``controller.manual.yaw``)."""
        return _ManualView(self.inputs)

    def setup(self, t0: float) -> None:
        """Initial data of the loop break: before its first sample the controller asks for
        the model's hover speed, which holds a vehicle on the ground and nearly holds one
        in the air."""
        self._prev = None
        hover = math.sqrt(self.model.m * self.model.g / (4 * self.model.k))
        self.outputs[:4] = [min(hover, self.model.w_max) if self.armed else 0.0] * 4

    def set_gains(self, gains: Gains) -> None:
        gains.check()
        self.gains = gains

    def set_mode(self, axis: str, mode: str) -> None:
        """Set the ``mode_<axis>`` input (for a switch that no connection drives)."""
        if axis not in AXES or mode not in ("auto", "manual"):
            raise ValueError(f"mode of {axis!r} must be 'auto' or 'manual', got {mode!r}")
        self.inputs[_MODE[axis]] = 1.0 if mode == "manual" else 0.0

    def do_step(self, k: int, t: float, h: float) -> None:
        inputs = self.inputs
        (x, y, z, psi, theta, phi, x_r, y_r, z_r, psi_r, vx_r, vy_r, vz_r, armed,
         m_thr, m_yaw, m_pitch, m_roll, u_man, yaw_man, pitch_man, roll_man) = inputs
        T = self.T
        prev = self._prev
        if prev is None:
            prev = inputs
        # (67): backward differences of the sampled pose; the first sample has none
        xd, yd, zd = (x - prev[0]) / T, (y - prev[1]) / T, (z - prev[2]) / T
        psid, thetad, phid = (psi - prev[3]) / T, (theta - prev[4]) / T, (phi - prev[5]) / T
        self._prev = inputs[:6]

        gains, model = self.gains, self.model
        g = model.g
        sin, cos = math.sin, math.cos
        tr = sth, cth, sph, cph = sin(theta), cos(theta), sin(phi), cos(phi)

        # altitude (24)-(25) and yaw (26), on the error coordinates
        r1 = -gains.a_z1 * (zd - vz_r) - gains.a_z2 * (z - z_r)
        tilt = cth * cph
        if self.min_tilt_cos > tilt:  # the guard of (24): max(cos theta cos phi, min)
            tilt = self.min_tilt_cos
        u = (r1 + model.m * g) / tilt
        tau_psi = -gains.a_psi1 * psid - gains.a_psi2 * wrap_angle(psi - psi_r)

        # horizontal errors in the yaw frame; then pitch (66) and roll (61)
        c, s = cos(psi), sin(psi)
        ex, ey = x - x_r, y - y_r
        evx, evy = xd - vx_r, yd - vy_r
        ex, ey = c * ex + s * ey, -s * ex + c * ey
        evx, evy = c * evx + s * evy, -s * evx + c * evy
        ct, cp = self._chain_t, self._chain_p
        Mt, Mp = gains.M_theta, gains.M_phi
        tau_theta = nested_saturation(theta, thetad, ex, evx, g, Mt, -1.0, ct)
        tau_phi = nested_saturation(phi, phid, ey, evy, g, Mp, 1.0, cp)

        # section 4.1: any input may be manual
        if m_thr >= 0.5:
            u = u_man
        if m_yaw >= 0.5:
            tau_psi = yaw_man
        if m_pitch >= 0.5:
            tau_theta = pitch_man
        if m_roll >= 0.5:
            tau_phi = roll_man

        # (15): tau = C(eta, eta_dot) eta_dot + J(eta) tau~, then to the body axes, (7)
        tau = input_change(tr, (psid, thetad, phid), (tau_psi, tau_theta, tau_phi), model)
        if self._alloc_model is not model:
            self._alloc_model, self._alloc = model, allocation_constants(model)
        w, limited = allocate(u, _body_moments(tr, tau), model, self._alloc)
        if not armed >= 0.5:
            w = (0.0, 0.0, 0.0, 0.0)

        # the outputs: which saturation levels are active, |s_i| > M_i, as s_i > M_i or
        # s_i < -M_i (the same test without a call)
        s1, s2, s3, s4 = ct[3], ct[4], ct[5], ct[6]
        q1, q2, q3, q4 = cp[3], cp[4], cp[5], cp[6]
        M1, M2, M3, M4 = Mt
        P1, P2, P3, P4 = Mp
        self.outputs[:] = (
            *w, u, tau_psi, tau_theta, tau_phi, xd, yd, zd, psid, thetad, phid,
            ct[0], ct[1], ct[2], cp[0], cp[1], cp[2],
            1.0 if s1 > M1 or s1 < -M1 else 0.0, 1.0 if s2 > M2 or s2 < -M2 else 0.0,
            1.0 if s3 > M3 or s3 < -M3 else 0.0, 1.0 if s4 > M4 or s4 < -M4 else 0.0,
            1.0 if q1 > P1 or q1 < -P1 else 0.0, 1.0 if q2 > P2 or q2 < -P2 else 0.0,
            1.0 if q3 > P3 or q3 < -P3 else 0.0, 1.0 if q4 > P4 or q4 < -P4 else 0.0,
            float(limited))

    def terminate(self) -> None:
        pass


def gains_from_mapping(d: Mapping[str, float]) -> Gains:
    """Gains from flat names a_z1, ..., M_theta1..4, M_phi1..4."""
    return Gains(a_z1=d["a_z1"], a_z2=d["a_z2"], a_psi1=d["a_psi1"], a_psi2=d["a_psi2"],
                 M_theta=tuple(d[f"M_theta{i}"] for i in range(1, 5)),
                 M_phi=tuple(d[f"M_phi{i}"] for i in range(1, 5)))


def model_fields() -> tuple[str, ...]:
    return tuple(f.name for f in fields(Model))
