"""Independent expectations for the tests: the rotation convention written from its
definition, J(eta) of (14) from it, a runner for the FMU, the ground stations'
flat-earth conversions around home, and a probe of the garbage collector's state."""

from __future__ import annotations

import math

import numpy as np


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotation(psi, theta, phi):
    """Body-to-inertial rotation of the documented convention, R = Rz(psi) Rx(-phi) Ry(-theta)."""
    return Rz(psi) @ Rx(-phi) @ Ry(-theta)


def W_matrix(eta):
    """w_body = W(eta) eta_dot for R = Rz(psi) Rx(-phi) Ry(-theta): column k is
    vee(R^T dR/deta_k). Differentiating the product factor by factor gives
    psi: R^T e3; theta: -e2; phi: -Ry(-theta)^T e1."""
    psi, theta, phi = eta
    R = rotation(psi, theta, phi)
    e1, e2, e3 = np.eye(3)
    return np.column_stack([R.T @ e3, -e2, -(Ry(-theta).T @ e1)])


def J_matrix(eta, inertia):
    """J(eta) = W^T I W, the inertia of the rotational kinetic energy (2)."""
    W = W_matrix(eta)
    return W.T @ np.diag(inertia) @ W


def coriolis_times_rate(eta, eta_dot, inertia, d=1e-5):
    """C(eta, eta_dot) eta_dot = J_dot eta_dot - 1/2 d/deta (eta_dot^T J eta_dot), (10)-(12)."""
    eta = np.asarray(eta, float)
    eta_dot = np.asarray(eta_dot, float)
    dJ = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = d
        dJ.append((J_matrix(eta + e, inertia) - J_matrix(eta - e, inertia)) / (2 * d))
    J_dot = sum(dJ[k] * eta_dot[k] for k in range(3))
    grad = np.array([eta_dot @ dJ[k] @ eta_dot for k in range(3)])
    return J_dot @ eta_dot - 0.5 * grad


#: Motor positions in the body frame (figure 2): 2 front (+x), 4 rear, 1 at +y, 3 at -y.
MOTOR_POSITIONS = np.array([[0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, 0, 0]], float)
#: Spin of each rotor about body z seen from above: 1, 3 clockwise (-1), 2, 4 counter-clockwise.
MOTOR_SPIN = np.array([-1, 1, -1, 1], float)


def motor_moments(w, l, k, b):
    """Moments about the body axes from geometry: sum of r_i x (0, 0, k w_i^2), plus the
    reaction couples b w_i^2 opposite to each rotor's spin."""
    w = np.asarray(w, float)
    M = np.zeros(3)
    for i in range(4):
        M += np.cross(l * MOTOR_POSITIONS[i], [0.0, 0.0, k * w[i] ** 2])
        M += np.array([0.0, 0.0, -MOTOR_SPIN[i] * b * w[i] ** 2])
    return M


def cli_here(capsys, *args, cwd):
    """``quadcosim ARGS`` in this process (``quadcosim.cli.main``, whose status is the
    command's exit status), its output captured with pytest's ``capsys``: for the many
    bad-input cases, where a fresh interpreter for each would only add its start-up."""
    import os
    import subprocess

    from quadcosim.cli import main

    capsys.readouterr()
    here = os.getcwd()
    os.chdir(cwd)
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:  # argparse's errors
        code = e.code if isinstance(e.code, int) else 1
    finally:
        os.chdir(here)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out.out, out.err)


def start_run(tmp_path, scenario, *extra, figures=False, own_session=False):
    """``quadcosim run SCENARIO`` in real time for 60 s as a child process, once a few
    points are in its results.csv (the run is going): the process and its output folder.
    ``own_session``: in a session of its own, so that a signal to its group reaches the
    whole command, as a terminal's Ctrl-C does."""
    import subprocess
    import sys
    import time

    import pytest

    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "quadcosim.cli", "run", str(scenario),
                             "--realtime", "1", "--stop-time", "60", "--no-progress",
                             "--out", str(out), *extra, *([] if figures else ["--no-figures"])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path, start_new_session=own_session)
    csv_path = out / "results.csv"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if csv_path.exists() and csv_path.read_text().count("\n") > 10:
            break
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the run did not start within 60 s")
    return proc, out


def mavlink_crc32(data: bytes) -> int:
    """The CRC32 of PX4's crc32part and of component metadata's fileCrc, bit by bit
    (reflected polynomial 0xEDB88320, from 0, no final inversion): an oracle beside the
    code's zlib-based one."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc


#: WGS 84's equatorial radius [m]: the ground stations' flat-earth conversions near home
#: (1e-5 deg of latitude is about 1.11 m), written here from their definition, not from
#: the bridge's frames module
EARTH_RADIUS = 6378137.0


def north_east(home, lat: float, lon: float) -> tuple[float, float]:
    """(north, east) [m] of a latitude and longitude [deg] around home (lat, lon, ...)."""
    return (math.radians(lat - home[0]) * EARTH_RADIUS,
            math.radians(lon - home[1]) * EARTH_RADIUS * math.cos(math.radians(home[0])))


def lat_lon(home, north: float, east: float) -> tuple[float, float]:
    """The latitude and longitude [deg] of (north, east) [m] from home: north_east's
    inverse."""
    return (home[0] + math.degrees(north / EARTH_RADIUS),
            home[1] + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(home[0])))))


#: The start of a ``python -c`` script: ``probe(module, name)`` wraps ``module.name`` so
#: that each call first writes a JSON line [name, gc.isenabled(), gc.get_freeze_count()]
#: to the file named by the script's first argument, from the process making the call.
GC_PROBE = """
import gc, json, sys
log = open(sys.argv[1], "a")
def probe(module, name):
    inner = getattr(module, name)
    def noted(*a, **k):
        log.write(json.dumps([name, gc.isenabled(), gc.get_freeze_count()]) + "\\n")
        log.flush()
        return inner(*a, **k)
    setattr(module, name, noted)
"""
