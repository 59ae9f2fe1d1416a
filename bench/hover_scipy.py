#!/usr/bin/env python
"""The hover experiment as the scipy script a user would write instead of quadcosim.

The ideal model (18)-(23) of the paper integrated with ``scipy.integrate.solve_ivp``
(its defaults: RK45, rtol 1e-3, atol 1e-6) between communication points, closed by the
sampled law of section 3 at T = 1/14 s: altitude (24)-(25), yaw (26), pitch (66) and roll
(61) with the nested saturations, velocities by the backward differences (67), the
commands held for one period (zero-order hold) and applied one period late (the loop's
one-step delay). The initial pose, the setpoint, the mass and the gains are read from
scenarios/hover.toml. No figures: the trajectory goes to a CSV with ``--out``.

    python bench/hover_scipy.py [--stop-time 20] [--out traj.csv]

This is the baseline of bench/bench_main_job.py; it imports nothing of quadcosim.
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "hover.toml"
T = 1 / 14
G = 9.81


def sat(s, M):
    """sigma_i of figure 3."""
    return M if s > M else (-M if s < -M else s)


def nested(angle, rate, pos, vel, M, sign):
    """(61) (roll, sign +1) and (66) (pitch, sign -1), with (39), (49), (56)."""
    v, p = sign * vel / G, sign * pos / G
    nu1 = angle + rate
    nu2 = nu1 + angle + v
    nu3 = nu2 + 2 * v + angle + p
    return -sat(rate + sat(nu1 + sat(nu2 + sat(nu3, M[3]), M[2]), M[1]), M[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stop-time", type=float, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    spec = tomllib.loads(SCENARIO.read_text())
    stop = args.stop_time or spec["simulation"]["stop_time"]
    ini, ref, c = spec["initial"], spec["reference"], spec["controller"]
    m = spec["plant"]["mass"]
    Mt = [c[f"M_theta{i}"] for i in range(1, 5)]
    Mp = [c[f"M_phi{i}"] for i in range(1, 5)]
    xr, yr, zr, psir = ref["x"], ref["y"], ref["z"], ref["psi"]

    def rhs(_t, s, u, tp, tt, tf):
        _, _, _, _, th, ph, vx, vy, vz, wp, wt, wf = s
        return [vx, vy, vz, wp, wt, wf,
                -u * math.sin(th) / m,  # (18)
                u * math.cos(th) * math.sin(ph) / m,  # (19)
                u * math.cos(th) * math.cos(ph) / m - G,  # (20)
                tp, tt, tf]  # (21)-(23)

    state = np.array([ini.get(k, 0.0) for k in ("x", "y", "z", "psi", "theta", "phi")]
                     + [0.0] * 6)
    n = int(round(stop / T))
    traj = np.empty((n + 1, 7))
    traj[0] = [0.0, *state[:6]]
    applied = (m * G, 0.0, 0.0, 0.0)  # hover thrust before the first sample
    prev = state[:6].copy()
    for k in range(n):
        x, y, z, psi, th, ph = state[:6]
        xd, yd, zd, psid, thd, phd = (state[:6] - prev) / T  # (67)
        prev = state[:6].copy()
        u = (-c["a_z1"] * zd - c["a_z2"] * (z - zr) + m * G) / max(
            math.cos(th) * math.cos(ph), 0.5)  # (24)-(25)
        tp = -c["a_psi1"] * psid - c["a_psi2"] * (psi - psir)  # (26)
        tt = nested(th, thd, x - xr, xd, Mt, -1.0)  # (66)
        tf = nested(ph, phd, y - yr, yd, Mp, 1.0)  # (61)
        sol = solve_ivp(rhs, (k * T, (k + 1) * T), state, args=applied)
        state = sol.y[:, -1]
        applied = (u, tp, tt, tf)  # held from the next communication point on
        traj[k + 1] = [(k + 1) * T, *state[:6]]
    err = np.hypot(np.hypot(traj[:, 1] - xr, traj[:, 2] - yr), traj[:, 3] - zr)
    if args.out:
        np.savetxt(args.out, traj, delimiter=",", header="time,x,y,z,psi,theta,phi",
                   comments="")
    print(f"hover (scipy): t = {traj[-1, 0]:.3f} s, {n} steps, final error {err[-1]:.3g} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
