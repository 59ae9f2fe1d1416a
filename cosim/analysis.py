"""Linear analysis of the four closed loops, continuous and as sampled at T = 1/14 s.

Equation numbers refer to Castillo, Dzul and Lozano (the shared paper). With the
saturations inactive (every sigma_i the identity) the controller of section 3 is linear,
and linearised about hover each axis is a chain of integrators:

===========  ==============================  ====================  =====================
loop         plant                           law                   states
===========  ==============================  ====================  =====================
altitude     m z_ddot = r1, (29)             r1 of (25)            z, z_dot
yaw          psi_ddot = tau_psi~, (30)       (26)                  psi, psi_dot
roll         y_ddot = g phi, (33);           (61)                  y, y_dot, phi, phi_dot
             phi_ddot = tau_phi~, (34)
pitch        x_ddot = -g theta, (65);        (66)                  x, x_dot, theta,
             theta_ddot = tau_theta~, (64)                         theta_dot
===========  ==============================  ====================  =====================

The linear feedback of (61) and (66) is *derived* here by evaluating the law that the
controller flies, ``controller.nested_saturation``, with every level unsaturated
(M -> infinity, every sigma the identity); it places the four poles of roll and of pitch
at s = -1, i.e. (s + 1)^4, whatever g is.

The sampled loop (:func:`discrete_loops`) is the one the co-simulation runs:

* the plant is held by a zero-order hold and discretised exactly (ZOH);
* the controller sees the pose only (section 4.1: the tracker measures pose) and forms
  the velocities by the backward differences of (67), ``q_dot_k = (q_k - q_{k-1}) / T``;
* the master is Jacobi, so the control computed from the pose sampled at t_k reaches the
  plant at t_{k+1} and is held during [t_{k+1}, t_{k+2}): one step of delay
  (``delay_steps=1``).

Margins are those of the loop broken at the plant input, L = K P with the negative
feedback convention u = -K y (closed-loop characteristic equation 1 + L = 0).

python-control is imported by this module, and only by it, so that the commands which do
not analyse do not pay for the import.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import control
import numpy as np

from . import controller

__all__ = [
    "LOOPS",
    "PAPER_GAINS",
    "continuous_loops",
    "discrete_loops",
    "format_report",
    "linear_feedback",
    "margins",
    "open_loops",
    "pole_placement_gains",
    "report",
]

#: The four loops, in the order in which they are reported.
LOOPS = ("roll", "pitch", "altitude", "yaw")

#: The gains printed in section 4.2. The altitude and yaw gains act on the radio's units
#: there; used literally in SI the altitude loop barely moves (see :func:`report`).
PAPER_GAINS: dict[str, float] = {
    "a_psi1": 2.374, "a_psi2": 0.08, "a_z1": 0.001, "a_z2": 0.002,
    "M_theta1": 2.0, "M_theta2": 1.0, "M_theta3": 0.2, "M_theta4": 0.1,
    "M_phi1": 2.0, "M_phi2": 1.0, "M_phi3": 0.2, "M_phi4": 0.1,
}

_LINEAR_GAINS = ("a_z1", "a_z2", "a_psi1", "a_psi2")
_DEADBEAT = 1e-12  # |z| below this is a pole at the origin (deadbeat): no damping defined


#: Saturation levels that never bind: with them every sigma_i of figure 3 is the identity
#: (``controller.sat(s, inf)`` is s), so the flown law is its own linearisation.
_UNSATURATED = (math.inf,) * 4


def _roll_law(y: float, y_dot: float, phi: float, phi_dot: float, g: float) -> float:
    """tau~_phi of (61) as the controller flies it (``controller.nested_saturation``,
    sign +1), every level unsaturated."""
    return controller.nested_saturation(phi, phi_dot, y, y_dot, g, _UNSATURATED, 1.0)


def _pitch_law(x: float, x_dot: float, theta: float, theta_dot: float, g: float) -> float:
    """tau~_theta of (66) as the controller flies it (sign -1), every level unsaturated."""
    return controller.nested_saturation(theta, theta_dot, x, x_dot, g, _UNSATURATED, -1.0)


def _linearise(law: Callable[..., float], g: float) -> np.ndarray:
    """K with law(state) = -K state when every sigma is the identity (M -> infinity: the
    law is then linear, so evaluating it on the unit vectors gives its coefficients
    exactly)."""
    return np.array([-law(*e, g) for e in np.eye(4)])


@dataclass(frozen=True)
class _Loop:
    """One linearised loop: x_dot = A x + B v, measured q = C x (positions only),
    law v = -(Kp q + Kv q_dot) + Kr r for the setpoint r of the loop's position."""

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Kp: np.ndarray
    Kv: np.ndarray
    states: tuple[str, ...]
    input: str
    setpoint: str

    @property
    def measured(self) -> tuple[str, ...]:
        return self.states[0::2]

    @property
    def K(self) -> np.ndarray:
        """The state feedback (states are position, velocity pairs)."""
        K = np.empty(2 * len(self.Kp))
        K[0::2], K[1::2] = self.Kp, self.Kv
        return K

    @property
    def Kr(self) -> float:
        """The law acts on the error ``position - setpoint`` of the first measured signal."""
        return float(self.Kp[0])


def _gain(gains: Mapping[str, float], name: str) -> float:
    try:
        v = float(gains[name])
    except KeyError:
        raise KeyError(f"gains lack {name!r}; the linear loops need {list(_LINEAR_GAINS)}")\
            from None
    if not math.isfinite(v):
        raise ValueError(f"gain {name} must be finite, got {v}")
    return v


def _loops(gains: Mapping[str, float], mass: float, g: float) -> dict[str, _Loop]:
    if not (mass > 0 and math.isfinite(mass)):
        raise ValueError(f"mass must be positive and finite, got {mass}")
    if not (g > 0 and math.isfinite(g)):
        raise ValueError(f"g must be positive and finite, got {g}")
    a_z1, a_z2, a_psi1, a_psi2 = (_gain(gains, n) for n in _LINEAR_GAINS)
    chain2 = np.array([[0.0, 1.0], [0.0, 0.0]])
    pos2 = np.array([[1.0, 0.0]])

    def chain4(c: float) -> np.ndarray:
        # position'' = c angle, angle'' = v
        A = np.zeros((4, 4))
        A[0, 1], A[1, 2], A[2, 3] = 1.0, c, 1.0
        return A

    B4 = np.array([[0.0], [0.0], [0.0], [1.0]])
    C4 = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    k_roll = _linearise(_roll_law, g)
    k_pitch = _linearise(_pitch_law, g)
    return {
        "roll": _Loop("roll", chain4(g), B4, C4, k_roll[0::2], k_roll[1::2],
                      ("y", "y_dot", "phi", "phi_dot"), "tau_phi", "y_d"),
        "pitch": _Loop("pitch", chain4(-g), B4, C4, k_pitch[0::2], k_pitch[1::2],
                       ("x", "x_dot", "theta", "theta_dot"), "tau_theta", "x_d"),
        "altitude": _Loop("altitude", chain2, np.array([[0.0], [1.0 / mass]]), pos2,
                          np.array([a_z2]), np.array([a_z1]), ("z", "z_dot"), "r1", "z_d"),
        "yaw": _Loop("yaw", chain2, np.array([[0.0], [1.0]]), pos2,
                     np.array([a_psi2]), np.array([a_psi1]), ("psi", "psi_dot"),
                     "tau_psi", "psi_d"),
    }


def linear_feedback(gains: Mapping[str, float], mass: float,
                    g: float = 9.81) -> dict[str, np.ndarray]:
    """The state feedback of each loop with the saturations inactive.

    Parameters
    ----------
    gains : mapping
        ``a_z1, a_z2, a_psi1, a_psi2`` (the M's do not enter).
    mass : float
        m [kg] of (29).
    g : float
        Gravity [m/s^2] of (33) and (65).

    Returns
    -------
    dict
        ``loop -> K`` with control ``-K @ state``, states ordered as in
        :func:`continuous_loops`. For roll, (61) with every sigma the identity gives
        ``tau_phi~ = -(y/g + 4 y_dot/g + 6 phi + 4 phi_dot)``; for pitch (66) gives the
        same with ``-x`` for ``y``; altitude (25) ``[a_z2, a_z1]``; yaw (26)
        ``[a_psi2, a_psi1]``.
    """
    return {name: loop.K.copy() for name, loop in _loops(gains, mass, g).items()}


def continuous_loops(gains: Mapping[str, float], mass: float,
                     g: float = 9.81) -> dict[str, control.StateSpace]:
    """The linearised continuous closed loops, saturations inactive.

    Altitude: (29), ``m z_ddot = -a_z1 z_dot - a_z2 (z - z_d)`` from (24)-(25); yaw: (30)
    from (26); roll: (33)-(34) closed by (61); pitch: (65), (64) closed by (66), with
    every sigma_i the identity. The derivatives are exact here (no sampling).

    Parameters
    ----------
    gains : mapping
        ``a_z1, a_z2, a_psi1, a_psi2`` and optionally the saturation levels (unused).
    mass : float
        m [kg].
    g : float
        Gravity [m/s^2].

    Returns
    -------
    dict of control.StateSpace
        ``"roll"`` (states y, y_dot, phi, phi_dot), ``"pitch"`` (x, x_dot, theta,
        theta_dot), ``"altitude"`` (z, z_dot), ``"yaw"`` (psi, psi_dot). Input: the
        setpoint of the loop's position (y_d, x_d, z_d, psi_d); outputs: the states. The
        roll and pitch loops have the characteristic polynomial (s + 1)^4.
    """
    out = {}
    for name, lp in _loops(gains, mass, g).items():
        n = len(lp.states)
        out[name] = control.ss(lp.A - lp.B @ lp.K[None, :], lp.B * lp.Kr, np.eye(n),
                               np.zeros((n, 1)), states=list(lp.states),
                               inputs=[lp.setpoint], outputs=list(lp.states), name=name)
    return out


def _check_sampling(T: float, delay_steps: int) -> None:
    if not (T > 0 and math.isfinite(T)):
        raise ValueError(f"T must be positive and finite, got {T}")
    if int(delay_steps) != delay_steps or delay_steps < 0:
        raise ValueError(f"delay_steps must be a non-negative integer, got {delay_steps}")


def _plant_d(lp: _Loop, T: float) -> control.StateSpace:
    """The plant held by a ZOH over T, discretised exactly."""
    P = control.ss(lp.A, lp.B, lp.C, np.zeros((lp.C.shape[0], 1)), states=list(lp.states),
                   inputs=["u"], outputs=list(lp.measured), name="plant")
    return control.sample_system(P, T, method="zoh", name="plant")


def _delay(T: float, d: int, inp: str, out: str) -> control.StateSpace:
    """z^-d as a shift register of d held controls."""
    if d == 0:
        return control.ss([], [], [], [[1.0]], dt=T, inputs=[inp], outputs=[out],
                          name="delay")
    A = np.eye(d, k=-1)
    B = np.zeros((d, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, d))
    C[0, -1] = 1.0
    return control.ss(A, B, C, [[0.0]], dt=T, inputs=[inp], outputs=[out],
                      states=[f"u_held{i + 1}" for i in range(d)], name="delay")


def _sampled_law(lp: _Loop, T: float, with_setpoint: bool) -> control.StateSpace:
    """The law with the backward differences of (67): its state is the previous pose.

    With the setpoint: inputs (q, r), output c = -(Kp q + Kv (q - q_prev)/T) + Kr r.
    Without: inputs q, output Kp q + Kv (q - q_prev)/T (the loop's K, u = -K q).
    """
    m = len(lp.Kp)
    Kp, Kv = lp.Kp[None, :], lp.Kv[None, :]
    prev = [f"{q}_prev" for q in lp.measured]
    if with_setpoint:
        return control.ss(np.zeros((m, m)), np.hstack([np.eye(m), np.zeros((m, 1))]),
                          Kv / T, np.hstack([-(Kp + Kv / T), [[lp.Kr]]]), dt=T,
                          inputs=[*lp.measured, lp.setpoint], outputs=["c"], states=prev,
                          name="law")
    return control.ss(np.zeros((m, m)), np.eye(m), -Kv / T, Kp + Kv / T, dt=T,
                      inputs=list(lp.measured), outputs=["c"], states=prev, name="law")


def discrete_loops(gains: Mapping[str, float], mass: float, T: float = 1 / 14,
                   g: float = 9.81, delay_steps: int = 1) -> dict[str, control.StateSpace]:
    """The sampled closed loops at period T, as the co-simulation runs them.

    The plant of each loop ((29), (30), (33)-(34), (64)-(65)) is discretised exactly with
    a zero-order hold; the law ((25), (26), (61), (66), sigmas the identity) sees the
    measured positions and forms their velocities by the backward differences of (67);
    its output reaches the plant ``delay_steps`` periods later (1 for the Jacobi master:
    the control applied during [t_k, t_{k+1}) was computed from the pose at t_{k-1}).

    Parameters
    ----------
    gains : mapping
        ``a_z1, a_z2, a_psi1, a_psi2``.
    mass : float
        m [kg].
    T : float
        Sampling period [s]; the paper's is 1/14 s (section 4.2).
    g : float
        Gravity [m/s^2].
    delay_steps : int
        Whole periods between sampling the pose and applying the control computed
        from it.

    Returns
    -------
    dict of control.StateSpace
        Discrete (``dt = T``) closed loops, keyed as in :func:`continuous_loops`. Input:
        the setpoint; outputs: the measured positions and the control applied to the
        plant; states: the plant's, the previous pose kept by (67), the held controls of
        the delay.
    """
    _check_sampling(T, delay_steps)
    out = {}
    for name, lp in _loops(gains, mass, g).items():
        parts = [_plant_d(lp, T), _sampled_law(lp, T, True), _delay(T, delay_steps, "c", "u")]
        out[name] = control.interconnect(
            parts, inplist=[lp.setpoint], outlist=[*lp.measured, "u"],
            inputs=[lp.setpoint], outputs=[*lp.measured, lp.input], name=name)
    return out


def open_loops(gains: Mapping[str, float], mass: float, T: float | None = None,
               g: float = 9.81, delay_steps: int = 1) -> dict[str, control.StateSpace]:
    """The loop transfer L of each loop, broken at the plant input.

    Continuous (``T=None``): ``L(s) = K (sI - A)^-1 B`` with the state feedback K of
    :func:`linear_feedback`. Discrete: ``L(z) = z^-d K(z) P_zoh(z)``, with
    ``K(z) = Kp + Kv (1 - z^-1)/T`` the law with the backward differences of (67).
    Negative feedback convention: the closed loop's characteristic equation is 1 + L = 0.

    Parameters
    ----------
    gains, mass, g
        As for :func:`continuous_loops`.
    T : float or None
        None for the continuous loops, else the sampling period [s].
    delay_steps : int
        Delay of the sampled loop, in periods (ignored when ``T`` is None).

    Returns
    -------
    dict of control.StateSpace
        SISO loop transfers, from the plant input to the (delayed) law output.
    """
    out = {}
    loops = _loops(gains, mass, g)
    if T is None:
        for name, lp in loops.items():
            out[name] = control.ss(lp.A, lp.B, lp.K[None, :], [[0.0]], states=list(lp.states),
                                   inputs=[lp.input], outputs=["c"], name=name)
        return out
    _check_sampling(T, delay_steps)
    for name, lp in loops.items():
        L = _delay(T, delay_steps, "c", "c_delayed") * _sampled_law(lp, T, False) \
            * _plant_d(lp, T)
        out[name] = control.ss(L, inputs=[lp.input], outputs=["c"], name=name)
    return out


def _none_if_inf(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


_GAIN_RANGE = 1e6  # gain factors beyond [1/_GAIN_RANGE, _GAIN_RANGE] count as no margin


def _closed_loop_eigs(L: control.StateSpace, k: float) -> np.ndarray:
    """Eigenvalues of L closed by u = -k y."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in (L.A, L.B, L.C, L.D))
    return np.linalg.eigvals(A - k * B @ np.linalg.solve(np.eye(D.shape[0]) + k * D, C))


def _boundary_distance(L: control.StateSpace, ev: np.ndarray) -> np.ndarray:
    """Signed distance of eigenvalues to the stability boundary (> 0: unstable side)."""
    return np.abs(ev) - 1.0 if L.isdtime(strict=True) else ev.real


def _stable(L: control.StateSpace, k: float) -> bool:
    return bool(np.max(_boundary_distance(L, _closed_loop_eigs(L, k))) < 0.0)


def _confirm_gain(L: control.StateSpace, k: float,
                  spread: float = 1.05) -> tuple[float, float] | None:
    """The loop gain near k at which the closed loop changes stability, found by bisection
    on the closed loop's eigenvalues, and the frequency of the eigenvalue that then sits on
    the stability boundary; None if stability does not change in [k/spread, k*spread]
    (a crossing that is not one, or a touch)."""
    lo, hi = k / spread, k * spread
    s_lo = _stable(L, lo)
    if s_lo == _stable(L, hi):
        return None
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        if _stable(L, mid) == s_lo:
            lo = mid
        else:
            hi = mid
        if hi / lo - 1.0 < 1e-13:
            break
    k = math.sqrt(lo * hi)
    ev = _closed_loop_eigs(L, k)
    e = ev[np.argmin(np.abs(_boundary_distance(L, ev)))]
    w = abs(np.angle(e)) / float(L.dt) if L.isdtime(strict=True) else abs(e.imag)
    return k, float(w)


def _freq_eval(L: control.StateSpace) -> Callable[[float], complex]:
    """w -> L(jw) or L(exp(jwT)), from the state-space model."""
    if L.isdtime(strict=True):
        T = float(L.dt)
        return lambda w: complex(L(np.exp(1j * w * T)))
    return lambda w: complex(L(1j * w))


def _refine_crossover(f: Callable[[float], complex], w: float) -> float:
    """|L(w)| = 1 near the candidate w, by bisection on log|L|."""
    lo, hi = w / 1.02, w * 1.02
    g_lo = math.log(abs(f(lo)))
    if g_lo * math.log(abs(f(hi))) > 0:
        return w
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        g = math.log(abs(f(mid)))
        if g * g_lo > 0:
            lo, g_lo = mid, g
        else:
            hi = mid
        if hi / lo - 1.0 < 1e-14:
            break
    return math.sqrt(lo * hi)


def _omega_grid(L: control.StateSpace, per_decade: int = 200) -> np.ndarray:
    """Frequencies for the margins: 1e-6 rad/s up to Nyquist (sampled) or to 1e3 times the
    fastest closed-loop pole (continuous)."""
    if L.isdtime(strict=True):
        w_hi = math.pi / float(L.dt) * (1 - 1e-9)
    else:
        w_hi = 1e3 * max(1.0, float(np.max(np.abs(_closed_loop_eigs(L, 1.0)))))
    w_lo = 1e-6
    n = int(per_decade * math.log10(w_hi / w_lo)) + 1
    return np.logspace(math.log10(w_lo), math.log10(w_hi), n)


def _loop_margins(L: control.StateSpace) -> dict[str, float | None]:
    """Margins of L (negative feedback). python-control's ``stability_margins`` finds the
    candidate crossings on the frequency response of the state-space model (sampled on
    :func:`_omega_grid`); each gain margin is then confirmed and made exact on the closed
    loop's eigenvalues, each gain crossover refined on the frequency response.

    Its polynomial method is not used: the transfer-function form of a loop with four
    poles at z = 1 is ill-conditioned (python-control 0.10.2 then misplaces the discrete
    roll loop's gain crossover by more than 5 % and misses its lower gain margin).
    """
    f = _freq_eval(L)
    omega = _omega_grid(L)
    resp = control.frequency_response(L, omega)
    mag, phase = np.ravel(resp.magnitude), np.degrees(np.ravel(resp.phase))
    _, _, _, wpc_all, wgc_all, wms_all = control.stability_margins((mag, phase, omega),
                                                                    returnall=True)
    candidates = [1.0 / abs(f(float(w))) for w in np.atleast_1d(wpc_all)
                  if f(float(w)).real < 0]
    if L.isdtime(strict=True) and complex(L(-1.0)).real < 0:  # at Nyquist, L is real
        candidates.append(1.0 / abs(complex(L(-1.0))))
    crossings = []
    for k in candidates:
        if 1.0 / _GAIN_RANGE < k < _GAIN_RANGE:
            c = _confirm_gain(L, k)
            if c is not None:
                crossings.append(c)
    up = [c for c in crossings if c[0] > 1]
    low = [c for c in crossings if c[0] < 1]
    gm_up, w_up = min(up) if up else (math.inf, math.nan)
    gm_low, w_low = max(low) if low else (0.0, math.nan)

    pms = []
    for w in np.atleast_1d(wgc_all):
        w = _refine_crossover(f, float(w))
        pm = math.degrees(np.angle(f(w))) + 180.0  # in (0, 360]
        pms.append((pm - 360.0 if pm > 180.0 else pm, w))
    if pms:
        pm, wgc = min(pms)
        dms = [math.radians(p) / w for p, w in pms if p > 0]
        dm = min(dms) if pm > 0 else 0.0
    else:
        pm, wgc, dm = math.inf, math.nan, math.inf
    # |1 + L| at the candidate extrema and at the top of the frequency range
    top = complex(L(-1.0)) if L.isdtime(strict=True) else complex(L.D[0, 0])
    sm = min([abs(1.0 + f(float(w))) for w in np.atleast_1d(wms_all)] + [abs(1.0 + top)])
    return {
        "gain_margin": _none_if_inf(gm_up),
        "gain_margin_db": _none_if_inf(20 * math.log10(gm_up)),
        "phase_crossover_rad_s": _none_if_inf(w_up),
        "gain_margin_lower": float(gm_low) if gm_low > 0 else None,
        "gain_margin_lower_db": 20 * math.log10(gm_low) if gm_low > 0 else None,
        "phase_crossover_lower_rad_s": _none_if_inf(w_low),
        "phase_margin_deg": _none_if_inf(pm),
        "gain_crossover_rad_s": _none_if_inf(wgc),
        "delay_margin_s": _none_if_inf(dm),
        "stability_margin": float(sm),
    }


def margins(gains: Mapping[str, float], mass: float, T: float = 1 / 14, g: float = 9.81,
            delay_steps: int = 1) -> dict[str, dict[str, dict[str, float | None]]]:
    """Gain and phase margins of each loop broken at the plant input, continuous and
    sampled.

    The loop transfers are those of :func:`open_loops`: (25), (26), (61), (66) with the
    sigmas the identity, and for the sampled loops the ZOH plant, the backward differences
    of (67) and ``delay_steps`` periods of delay. python-control's ``stability_margins``
    finds the crossings on the state-space frequency response (1e-6 rad/s up to Nyquist,
    or to 1e3 times the fastest closed-loop pole); the gain margins are then made exact on
    the closed loop's eigenvalues (a crossing that does not change stability is dropped,
    and so is one beyond a factor 1e6), the gain crossovers by bisection on |L| = 1.

    Parameters
    ----------
    gains, mass, T, g, delay_steps
        As for :func:`discrete_loops`.

    Returns
    -------
    dict
        ``loop -> {"continuous": m, "discrete": m}`` where ``m`` holds, with None for a
        margin that is infinite (no crossing) or a frequency that does not exist:

        - ``gain_margin`` (``_db``): the least factor > 1 on the loop gain that makes the
          closed loop marginal, at ``phase_crossover_rad_s``;
        - ``gain_margin_lower`` (``_db``): the greatest factor < 1 that does (the four
          integrators of roll and pitch make those loops conditionally stable), at
          ``phase_crossover_lower_rad_s``;
        - ``phase_margin_deg`` at ``gain_crossover_rad_s`` (the smallest, if several);
        - ``delay_margin_s``: the extra pure delay the loop tolerates;
        - ``stability_margin``: the least distance of L to -1.

        The margins mean what they say only for a loop that is stable at unit gain (see
        :func:`report`).
    """
    cont = open_loops(gains, mass, None, g)
    disc = open_loops(gains, mass, T, g, delay_steps)
    return {name: {"continuous": _loop_margins(cont[name]),
                   "discrete": _loop_margins(disc[name])} for name in LOOPS}


def pole_placement_gains(mass: float, altitude_poles=(-2.0, -2.0),
                         yaw_poles=(-2.0, -2.0)) -> dict[str, float]:
    """SI gains for the altitude (24)-(25) and yaw (26) loops by pole placement.

    The linearised loops are (29), ``m z_ddot = -a_z1 z_dot - a_z2 z``, and (30),
    ``psi_ddot = -a_psi1 psi_dot - a_psi2 psi``: double integrators, placed with
    python-control's ``acker`` (which, unlike ``place``, allows repeated poles). For the
    double integrator the closed form is ``a_1 = -m (p1 + p2)``, ``a_2 = m p1 p2``
    (m = 1 for yaw).

    Parameters
    ----------
    mass : float
        m [kg].
    altitude_poles, yaw_poles : pair of complex
        The closed-loop poles [1/s]: real, or a conjugate pair, in the open left
        half-plane (so that the gains are positive, as section 3.1 requires).

    Returns
    -------
    dict
        ``a_z1`` [N s/m], ``a_z2`` [N/m], ``a_psi1`` [1/s], ``a_psi2`` [1/s^2].
    """
    if not (mass > 0 and math.isfinite(mass)):
        raise ValueError(f"mass must be positive and finite, got {mass}")
    out = {}
    for (k1, k2), b, poles, what in ((("a_z1", "a_z2"), 1.0 / mass, altitude_poles,
                                      "altitude_poles"),
                                     (("a_psi1", "a_psi2"), 1.0, yaw_poles, "yaw_poles")):
        p = np.asarray(poles, dtype=complex)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"{what} must be two finite poles, got {poles!r}")
        if not np.allclose(np.sort_complex(p), np.sort_complex(p.conj()), rtol=1e-12,
                           atol=1e-12):
            raise ValueError(f"{what} must be real or a conjugate pair, got {poles!r}")
        if np.any(p.real >= 0):
            raise ValueError(f"{what} must lie in the open left half-plane, got {poles!r}")
        K = np.real(np.asarray(control.acker([[0.0, 1.0], [0.0, 0.0]], [[0.0], [b]], p),
                               dtype=complex)).ravel()
        out[k1], out[k2] = float(K[1]), float(K[0])
    return out


def _pole_rows(poles: np.ndarray, T: float | None) -> list[dict]:
    rows = []
    for p in poles:
        p = complex(p)
        if T is None:
            s = p
        elif abs(p) < _DEADBEAT:
            s = None
        else:
            s = complex(np.log(p)) / T
        wn = abs(s) if s is not None else None
        zeta = (-s.real / wn) if s is not None and wn > 0 else None
        rows.append({"pole": [p.real, p.imag], "wn_rad_s": wn, "zeta": zeta})
    return rows


def _domain_report(poles: np.ndarray, T: float | None, m: dict) -> dict:
    if T is None:
        poles = sorted(poles, key=lambda p: (-p.real, -abs(p.imag), p.imag))
        slow = max(p.real for p in poles)
        stable = bool(slow < 0)
        tc = -1.0 / slow if slow < 0 else None
        extra = {"max_real_part": float(slow)}
    else:
        poles = sorted(poles, key=lambda p: (-abs(p), -abs(p.imag), p.imag))
        rho = float(max(abs(p) for p in poles))
        stable = bool(rho < 1)
        tc = -T / math.log(rho) if 0 < rho < 1 else None
        extra = {"spectral_radius": rho}
    rows = _pole_rows(np.asarray(poles), T)
    zetas = [r["zeta"] for r in rows if r["zeta"] is not None]
    return {
        "poles": [r["pole"] for r in rows],
        "wn_rad_s": [r["wn_rad_s"] for r in rows],
        "zeta": [r["zeta"] for r in rows],
        **extra,
        "min_zeta": min(zetas) if zetas else None,
        "time_constant_s": tc,
        "stable": stable,
        "margins": m,
    }


def report(gains: Mapping[str, float], mass: float, T: float = 1 / 14, g: float = 9.81,
           delay_steps: int = 1) -> dict:
    """Poles, damping, margins and stability of the four loops, continuous and sampled.

    Parameters
    ----------
    gains : mapping
        ``a_z1, a_z2, a_psi1, a_psi2`` and, if given, ``M_theta1..4`` and ``M_phi1..4``
        (reported as the saturation levels of (66) and (61); the linear loops do not
        depend on them).
    mass, T, g, delay_steps
        As for :func:`discrete_loops`.

    Returns
    -------
    dict
        JSON-serialisable: ``mass, g, T, delay_steps, gains, saturation`` and ``loops``,
        ``loop -> {"continuous": r, "discrete": r}`` where ``r`` has ``poles`` (a list of
        ``[re, im]``, slowest first: in s for continuous, in z for discrete),
        ``wn_rad_s`` and ``zeta`` per pole (of ``s = ln(z)/T`` for discrete poles; None
        for a pole at the origin), ``max_real_part`` or ``spectral_radius``,
        ``min_zeta``, ``time_constant_s`` of the slowest mode, ``stable``, and the
        ``margins`` of :func:`margins`.
    """
    cont = continuous_loops(gains, mass, g)
    disc = discrete_loops(gains, mass, T, g, delay_steps)
    marg = margins(gains, mass, T, g, delay_steps)
    saturation = {}
    for loop, sym in (("pitch", "theta"), ("roll", "phi")):
        names = [f"M_{sym}{i}" for i in range(1, 5)]
        if all(n in gains for n in names):
            saturation[loop] = [float(gains[n]) for n in names]
    loops = {}
    for name in LOOPS:
        loops[name] = {
            "continuous": _domain_report(control.poles(cont[name]), None,
                                         marg[name]["continuous"]),
            "discrete": _domain_report(control.poles(disc[name]), T, marg[name]["discrete"]),
        }
    return {
        "mass": float(mass), "g": float(g), "T": float(T), "delay_steps": int(delay_steps),
        "gains": {n: float(gains[n]) for n in _LINEAR_GAINS},
        "saturation": saturation,
        "loops": loops,
    }


def _fmt(v: float | None, spec: str = ".4g", none: str = "-") -> str:
    return none if v is None else format(v, spec)


def _fmt_pole(p: list[float]) -> str:
    re, im = p
    if abs(im) < 1e-12 * max(1.0, abs(re)):
        return f"{re:.4g}"
    return f"{re:.4g}{'+' if im >= 0 else '-'}{abs(im):.4g}j"


def format_report(rep: Mapping) -> str:
    """A readable table of :func:`report`'s result.

    Parameters
    ----------
    rep : mapping
        What :func:`report` returned.

    Returns
    -------
    str
        A summary line, one row per loop and domain (slowest pole, time constant,
        least damping, stability, gain margins upper/lower, phase margin at its
        crossover, delay margin), then the poles. ``inf`` stands for a margin without a
        crossing.
    """
    T = rep["T"]
    gains = ", ".join(f"{k}={v:g}" for k, v in rep["gains"].items())
    lines = [f"m = {rep['mass']:g} kg, g = {rep['g']:g} m/s^2, T = {T:.6g} s "
             f"(1/{1 / T:.4g}), delay {rep['delay_steps']} step(s); {gains}"]
    for loop, M in rep.get("saturation", {}).items():
        lines.append(f"saturation levels M1..M4 of {loop}: {M}")
    head = (f"{'loop':<9} {'domain':<10} {'stable':<6} {'slowest':>10} {'t_c [s]':>9} "
            f"{'zeta_min':>8} {'GM':>8} {'GM_low':>8} {'PM [deg]':>8} {'w_gc':>8} "
            f"{'DM [s]':>8}")
    lines += ["", head, "-" * len(head)]
    for loop, doms in rep["loops"].items():
        for dom, r in doms.items():
            m = r["margins"]
            slow = (f"Re {r['max_real_part']:.4g}" if dom == "continuous"
                    else f"|z| {r['spectral_radius']:.5f}")
            lines.append(
                f"{loop:<9} {dom:<10} {'yes' if r['stable'] else 'NO':<6} {slow:>10} "
                f"{_fmt(r['time_constant_s'], '.4g', 'inf'):>9} {_fmt(r['min_zeta'], '.3f'):>8} "
                f"{_fmt(m['gain_margin'], '.3g', 'inf'):>8} "
                f"{_fmt(m['gain_margin_lower'], '.3g', '0'):>8} "
                f"{_fmt(m['phase_margin_deg'], '.1f', 'inf'):>8} "
                f"{_fmt(m['gain_crossover_rad_s'], '.3g'):>8} "
                f"{_fmt(m['delay_margin_s'], '.3g', 'inf'):>8}")
    lines += ["", "poles (s for continuous, z for discrete, slowest first):"]
    for loop, doms in rep["loops"].items():
        for dom, r in doms.items():
            lines.append(f"  {loop:<9} {dom:<10} " + ", ".join(_fmt_pole(p) for p in r["poles"]))
    return "\n".join(lines)
