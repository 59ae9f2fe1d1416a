"""The proof of section 3.2 as checks that can fail: time in saturation per level, the
phases T1, T2, T3 measured on a run, and upper bounds on them derived from the state.

Equation numbers refer to Castillo, Dzul and Lozano (the shared paper); the derivation
is written out in ``docs/proof.md``. Everything here works on numpy arrays of a run's
samples (the columns of ``results.csv``) and imports nothing heavier than numpy.

The chain of one axis, for roll (sign = +1, position y) and pitch (sign = -1, x), with
the angle a, its rate a_dot and the scaled position and velocity P = s p / g, V = s v / g
(``controller.nested_saturation``):

    nu0 = a_dot,  nu1 = a + a_dot (39),  nu2 = nu1 + a + V (49),
    nu3 = nu2 + 2 V + a + P (56),  zeta3 = nu3 (59).

On the ideal model of (21)-(23) with small angles (y_ddot = g phi (33), x_ddot = -g theta
(65)) V_dot = a and P_dot = V, so ``nu_i - nu_(i-1)`` grows at the rate ``nu_(i-1)``.
Level i (i = 1, 2, 3) is the phase that ends at T_i, after which |nu_(i-1)| <= M_(i+1)
holds for good. :func:`phase_duration` bounds how long it can last (the lemma of
``docs/proof.md``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "AXES",
    "a_priori_bounds",
    "analyse",
    "angle_after_T2",
    "chain",
    "entry_time",
    "phase_duration",
    "saturation_stats",
]

#: (axis, sign of (61)/(66), horizontal position, velocity) as in the controller.
AXES = (("theta", -1.0, "x", "vx"), ("phi", 1.0, "y", "vy"))


def chain(angle, rate, pos, vel, g: float, sign: float) -> dict[str, np.ndarray]:
    """nu0..nu3 of (39), (49), (56) from the true state (arrays), as
    ``controller.nested_saturation`` forms them from its estimates."""
    a = np.asarray(angle, float)
    r = np.asarray(rate, float)
    V = sign * np.asarray(vel, float) / g
    P = sign * np.asarray(pos, float) / g
    nu1 = a + r  # (39)
    nu2 = nu1 + a + V  # (49)
    nu3 = nu2 + 2.0 * V + a + P  # (56)
    return {"nu0": r, "nu1": nu1, "nu2": nu2, "nu3": nu3, "a": a, "V": V, "P": P}


def entry_time(t, x, m: float, after: float) -> tuple[float | None, int | None]:
    """The first time at or after ``after`` at which |x| <= m, linearly interpolated
    between the last sample outside and the first inside (the samples are T apart; the
    crossing lies between them). Returns (time, index of the first sample inside), or
    (None, None) if |x| never gets within m."""
    t = np.asarray(t, float)
    ax = np.abs(np.asarray(x, float))
    k0 = int(np.searchsorted(t, after - 1e-12))
    inside = np.flatnonzero(ax[k0:] <= m)
    if inside.size == 0:
        return None, None
    k = k0 + int(inside[0])
    if k == k0:
        return float(max(after, t[k])), k
    x0, x1 = ax[k - 1], ax[k]
    frac = (x0 - m) / (x0 - x1) if x0 != x1 else 1.0
    return float(t[k - 1] + frac * (t[k] - t[k - 1])), k


def phase_duration(x: float, w: float, m: float, f: float) -> float:
    """Longest time that phase i can last on the ideal model, from its start.

    In phase i, x = nu_(i-1) obeys x_dot = -sigma_i(x + sigma_(i+1)(x + w + e)) with
    |e| <= f = M_(i+2) (f = 0 for i = 3, where zeta3 = nu3), w = nu_i - nu_(i-1) and
    w_dot = x; m = M_(i+1) <= M_i / 2. While |x| > m, |x| does not grow, and s w (s the
    sign of x) grows at least at the rate m, so after (f - s w) / m it is at least f;
    then sigma_(i+1) = s m and |x| falls at least at min(M_i, 2 m) = 2 m. Hence the phase
    ends within max(0, (f - s w)/m) + (|x| - m) / (2 m); 0 if |x| <= m already (that
    set is invariant).
    """
    if abs(x) <= m:
        return 0.0
    s = 1.0 if x > 0 else -1.0
    return max(0.0, (f - s * w) / m) + (abs(x) - m) / (2.0 * m)


def a_priori_bounds(a: float, r: float, V: float, P: float, M: Sequence[float],
                    t_start: float = 0.0) -> dict[str, float]:
    """Upper bounds on T1, T2, T3 from the initial state alone (docs/proof.md).

    ``a, r, V, P`` are the angle, its rate and the scaled velocity and position of the
    chain at t = 0. Phase by phase the state at its end is bounded over the longest time
    the phase can last (the rate within |r| in phase 1 and within M2 after it; in phase 2
    |a| within max(|a(T1)|, |nu1(T1)|), a_dot = nu1 - a being a first-order lag); while
    every phase so far lasted 0 the state is known exactly and the signs are used.
    """
    M1, M2, M3, M4 = (float(m) for m in M)
    # the levels whose set holds the state at t0 (a set the law keeps is left for none)
    inside = [abs(r) <= M2, abs(a + r) <= M3, abs(2 * a + r + V) <= M4]
    if t_start > 0:  # the law is not acting yet: the ideal integrators coast
        h = t_start
        a, V, P = a + r * h, V + a * h + r * h**2 / 2, P + V * h + a * h**2 / 2 + r * h**3 / 6
    # phase 1: x = nu0 = a_dot, w = a
    D1 = phase_duration(r, a, M2, M3)
    if D1 == 0.0:
        exact = True
        A, R, Vb, Pb = a, r, V, P
    else:
        exact = False
        A0, R0, V0, P0 = abs(a), abs(r), abs(V), abs(P)
        A = A0 + R0 * D1
        R = M2
        Vb = V0 + A0 * D1 + R0 * D1**2 / 2
        Pb = P0 + V0 * D1 + A0 * D1**2 / 2 + R0 * D1**3 / 6
    # phase 2: x = nu1 = a + a_dot, w = a + V
    if exact:
        D2 = phase_duration(A + R, A + Vb, M3, M4)
    else:
        X = abs(A) + abs(R)
        D2 = 0.0 if X <= M3 else (M4 + abs(A) + abs(Vb)) / M3 + (X - M3) / (2 * M3)
    if not (exact and D2 == 0.0):
        X1 = abs(A + R) if exact else abs(A) + abs(R)
        A0, V0, P0 = abs(A), abs(Vb), abs(Pb)
        A = max(A0, X1)
        Vb = V0 + A * D2
        Pb = P0 + V0 * D2 + A * D2**2 / 2
        N1 = min(M3, X1)
        exact = False
    # phase 3: x = nu2 = 2 a + a_dot + V, w = nu3 - nu2 = 2 V + a + P
    if exact:
        D3 = phase_duration(2 * A + R + Vb, 2 * Vb + A + Pb, M4, 0.0)
    else:
        X = N1 + A + Vb
        D3 = 0.0 if X <= M4 else (2 * Vb + A + Pb) / M4 + (X - M4) / (2 * M4)
    h = max(t_start, 0.0)
    out, total = {}, 0.0
    for i, D in enumerate((D1, D2, D3)):
        total += D
        out[f"T{i + 1}"] = 0.0 if total == 0.0 and all(inside[:i + 1]) else h + total
    return out


def angle_after_T2(t, a, T2: float | None, M3: float) -> dict | None:
    """The correct statement after (47): from |nu1| <= M3 for t >= T2 and
    a_dot = nu1 - a, |a(t)| <= M3 + max(0, |a(T2)| - M3) exp(-(t - T2)); the printed
    |a| <= M3 holds only in the limit. Returns the largest excess over that envelope
    (<= 0 when it holds), and the largest |a| - M3 after T2 (> 0 where the printed
    statement fails)."""
    if T2 is None:
        return None
    t, a = np.asarray(t, float), np.asarray(a, float)
    after = t >= T2
    k2 = int(np.argmax(after))
    tt, aa = t[after], np.abs(a[after])
    envelope = M3 + max(0.0, aa[0] - M3) * np.exp(-(tt - t[k2]))
    return {"excess": float(np.max(aa - envelope)),
            "printed_excess": float(np.max(aa) - M3)}


def saturation_stats(t, flags, T: float) -> dict[str, float | None]:
    """Time that a level spent saturated and the sample times it was first and last
    saturated. ``flags`` is a run's ``sat{i}_{axis}`` column: row k holds the flag of the
    law's sample at t_(k-1), whose command the plant holds from t_k (the loop's delay)."""
    f = np.asarray(flags, float) > 0.5
    idx = np.flatnonzero(f)
    if idx.size == 0:
        return {"time": 0.0, "first": None, "last": None}
    ts = np.asarray(t, float) - T
    return {"time": float(T * idx.size), "first": float(ts[idx[0]]),
            "last": float(ts[idx[-1]])}


def _yaw_frame(d: Mapping, g: float):
    """Horizontal errors and velocity errors turned by -psi, as the controller turns
    them; the reference velocity is the derivative of the recorded reference."""
    t = np.asarray(d["time"], float)
    psi = np.asarray(d["psi"], float)
    c, s = np.cos(psi), np.sin(psi)
    ex = np.asarray(d["x"], float) - np.asarray(d["x_ref"], float)
    ey = np.asarray(d["y"], float) - np.asarray(d["y_ref"], float)
    if t.size > 1:
        vxr = np.gradient(np.asarray(d["x_ref"], float), t)
        vyr = np.gradient(np.asarray(d["y_ref"], float), t)
    else:
        vxr = vyr = np.zeros_like(t)
    evx = np.asarray(d["vx"], float) - vxr
    evy = np.asarray(d["vy"], float) - vyr
    return {"x": c * ex + s * ey, "y": -s * ex + c * ey,
            "vx": c * evx + s * evy, "vy": -s * evx + c * evy}


def analyse(data: Mapping[str, Sequence[float]], M: Mapping[str, Sequence[float]],
            g: float, T: float) -> dict:
    """The saturation record and the proof's phases of one run, for ``summary.json``.

    ``data`` holds the run's columns (``time``, the plant's pose, velocities and rates,
    the references, the controller's ``sat{i}_{axis}`` flags); ``M`` maps ``theta`` and
    ``phi`` to their M1..M4. Returns the keys ``saturation`` (per axis and level 1..4:
    time saturated, first and last saturated sample), ``saturation_time`` (the times
    alone, as ``theta1``...) and ``proof_phases`` (per axis: the measured T1..T3 on the
    true state, the a-priori bounds from the state at t0, the bound of each phase from the
    measured state where it starts, and the check after (47)).
    """
    t = np.asarray(data["time"], float)
    sat = {a: {str(i): saturation_stats(t, data[f"sat{i}_{a}"], T) for i in range(1, 5)}
           for a, *_ in AXES}
    out = {"saturation": sat,
           "saturation_time": {f"{a}{i}": sat[a][str(i)]["time"]
                               for a, *_ in AXES for i in range(1, 5)},
           "proof_phases": {}}
    if t.size == 0:
        return out
    hor = _yaw_frame(data, g)
    for a, sign, p, v in AXES:
        Ma = [float(m) for m in M[a]]
        ch = chain(data[a], data[f"{a}_dot"], hor[p], hor[v], g, sign)
        nus = [ch["nu0"], ch["nu1"], ch["nu2"], ch["nu3"]]
        bounds = a_priori_bounds(ch["a"][0], ch["nu0"][0], ch["V"][0], ch["P"][0], Ma,
                                 2.0 * T)
        measured, phase, left_by, final = {}, {}, {}, {}
        start, k_start = float(t[0]), 0
        for i in (1, 2, 3):
            key = f"T{i}"
            Ti, k = entry_time(t, nus[i - 1], Ma[i], start) if start is not None \
                else (None, None)
            measured[key] = Ti
            final[key] = float(abs(nus[i - 1][-1]) - Ma[i])
            if Ti is None:
                phase[key] = left_by[key] = None
            else:
                # phase i from the measured state where it starts
                x = float(nus[i - 1][k_start])
                w = float(nus[i][k_start] - nus[i - 1][k_start])
                f = Ma[i + 1] if i < 3 else 0.0
                phase[key] = start + phase_duration(x, w, Ma[i], f)
                left_by[key] = float(np.max(np.abs(nus[i - 1][k:]) - Ma[i]))
                k_start = k
            start = Ti
        out["proof_phases"][a] = {
            **measured,
            "M": Ma,
            "bound": bounds,
            "phase_bound": phase,
            "left_by": left_by,
            "final_excess": final,
            "initial": {"angle": float(ch["a"][0]), "rate": float(ch["nu0"][0]),
                        "nu1": float(ch["nu1"][0]), "nu2": float(ch["nu2"][0]),
                        "nu3": float(ch["nu3"][0])},
            "angle_after_T2": angle_after_T2(t, ch["a"], measured["T2"], Ma[2]),
        }
    return out
