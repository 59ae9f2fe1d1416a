"""The one place where the paper's frame meets MAVLink's.

The paper's inertial frame I has z up; its x axis is taken as north, so y points west
(right-handed). MAVLink's local frame is north-east-down (NED), its body frame
forward-right-down (FRD); the paper's body frame is forward-left-up. So

    north = x,  east = -y,  down = -z,

and the attitude is converted through the rotation matrix (the Euler sequences differ:
the plant uses R = Rz(psi) Rx(-phi) Ry(-theta), MAVLink reports Z-Y-X yaw, pitch, roll).
Units at the wire are MAVLink's own (degE7, mm, cm/s) and are converted here as well.
"""

from __future__ import annotations

import math

EARTH_RADIUS = 6378137.0  # m, WGS-84 equatorial radius (flat-earth offsets around home)


def ned_from_paper(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A position or velocity in the paper's frame as (north, east, down)."""
    return x, -y, -z


def paper_from_ned(n: float, e: float, d: float) -> tuple[float, float, float]:
    return n, -e, -d


def _rotation(psi: float, theta: float, phi: float):
    """The plant's body-to-inertial rotation R = Rz(psi) Rx(-phi) Ry(-theta)."""
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    cph, sph = math.cos(phi), math.sin(phi)
    # Rx(-phi) Ry(-theta)
    a = ((cth, 0.0, -sth), (sph * sth, cph, sph * cth), (cph * sth, -sph, cph * cth))
    rz = ((cps, -sps, 0.0), (sps, cps, 0.0), (0.0, 0.0, 1.0))
    return tuple(tuple(sum(rz[i][k] * a[k][j] for k in range(3)) for j in range(3))
                 for i in range(3))


def ned_rotation(psi: float, theta: float, phi: float):
    """Rotation from the FRD body frame to NED: diag(1,-1,-1) R diag(1,-1,-1)."""
    R = _rotation(psi, theta, phi)
    s = (1.0, -1.0, -1.0)
    return tuple(tuple(s[i] * R[i][j] * s[j] for j in range(3)) for i in range(3))


def attitude_ned(psi: float, theta: float, phi: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of MAVLink (Z-Y-X, NED/FRD) for the plant's angles [rad]."""
    R = ned_rotation(psi, theta, phi)
    pitch = -math.asin(max(-1.0, min(1.0, R[2][0])))
    roll = math.atan2(R[2][1], R[2][2])
    yaw = math.atan2(R[1][0], R[0][0])
    return roll, pitch, yaw


def quaternion_ned(psi: float, theta: float, phi: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the FRD-to-NED rotation, w >= 0."""
    R = ned_rotation(psi, theta, phi)
    tr = R[0][0] + R[1][1] + R[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (R[2][1] - R[1][2]) / s, (R[0][2] - R[2][0]) / s, (R[1][0] - R[0][1]) / s)
    elif R[0][0] > R[1][1] and R[0][0] > R[2][2]:
        s = math.sqrt(1.0 + R[0][0] - R[1][1] - R[2][2]) * 2
        q = ((R[2][1] - R[1][2]) / s, 0.25 * s, (R[0][1] + R[1][0]) / s, (R[0][2] + R[2][0]) / s)
    elif R[1][1] > R[2][2]:
        s = math.sqrt(1.0 + R[1][1] - R[0][0] - R[2][2]) * 2
        q = ((R[0][2] - R[2][0]) / s, (R[0][1] + R[1][0]) / s, 0.25 * s, (R[1][2] + R[2][1]) / s)
    else:
        s = math.sqrt(1.0 + R[2][2] - R[0][0] - R[1][1]) * 2
        q = ((R[1][0] - R[0][1]) / s, (R[0][2] + R[2][0]) / s, (R[1][2] + R[2][1]) / s, 0.25 * s)
    return q if q[0] >= 0 else tuple(-c for c in q)


def body_rates_frd(p: float, q: float, r: float) -> tuple[float, float, float]:
    """Body rates of the plant (forward-left-up axes) about the FRD axes."""
    return p, -q, -r


def yaw_to_psi(yaw_ned: float) -> float:
    """A MAVLink heading (NED yaw, clockwise from north) as the paper's psi."""
    return -yaw_ned


def global_from_ned(home: tuple[float, float, float], n: float, e: float, d: float
                    ) -> tuple[float, float, float]:
    """(lat, lon [deg], alt AMSL [m]) of a local NED offset from home, flat earth."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(n / EARTH_RADIUS)
    lon = lon0 + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - d


def ned_from_global(home: tuple[float, float, float], lat: float, lon: float, alt: float
                    ) -> tuple[float, float, float]:
    lat0, lon0, alt0 = home
    n = math.radians(lat - lat0) * EARTH_RADIUS
    e = math.radians(lon - lon0) * EARTH_RADIUS * math.cos(math.radians(lat0))
    return n, e, alt0 - alt


def degE7(deg: float) -> int:
    return int(round(deg * 1e7))


def mm(m: float) -> int:
    return int(round(m * 1000.0))


def cm_s(v: float) -> int:
    return int(round(v * 100.0))
