"""The paper's frame (z up, x north) against MAVLink's (NED, FRD), converted in one place."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadcosim.mavlink_bridge import frames

from helpers import rotation

T_FLIP = np.diag([1.0, -1.0, -1.0])  # (x, y, z up) <-> (north, east, down); FLU <-> FRD


def test_positions_and_velocities():
    assert frames.ned_from_paper(1.0, 2.0, 3.0) == (1.0, -2.0, -3.0)
    assert frames.paper_from_ned(*frames.ned_from_paper(0.3, -0.7, 1.1)) == (0.3, -0.7, 1.1)


def test_attitude_matches_an_independent_euler_extraction():
    rng = np.random.default_rng(1)
    for _ in range(200):
        psi, theta, phi = rng.uniform(-3, 3), rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2)
        R_ned = T_FLIP @ rotation(psi, theta, phi) @ T_FLIP
        yaw, pitch, roll = Rotation.from_matrix(R_ned).as_euler("ZYX")
        assert frames.attitude_ned(psi, theta, phi) == pytest.approx((roll, pitch, yaw),
                                                                    abs=1e-9)
        x, y, z, w = Rotation.from_matrix(R_ned).as_quat()
        q = np.array(frames.quaternion_ned(psi, theta, phi))
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert q == pytest.approx(ref, abs=1e-9)


def test_signs_mean_what_a_pilot_expects():
    # the paper's positive yaw turns counter-clockwise seen from above: heading decreases
    roll, pitch, yaw = frames.attitude_ned(0.3, 0.0, 0.0)
    assert yaw == pytest.approx(-0.3) and roll == pitch == 0.0
    # positive pitch tilts the thrust to -x (nose up): NED pitch up
    assert frames.attitude_ned(0.0, 0.2, 0.0)[1] == pytest.approx(0.2)
    # positive roll tilts the thrust to +y, i.e. west, the left: left wing down
    assert frames.attitude_ned(0.0, 0.0, 0.2)[0] == pytest.approx(-0.2)
    assert frames.yaw_to_psi(-0.3) == pytest.approx(0.3)
    assert frames.body_rates_frd(0.1, 0.2, 0.3) == (0.1, -0.2, -0.3)


def test_global_positions_round_trip_and_scale():
    home = (49.4017, 2.7956, 41.0)
    lat, lon, alt = frames.global_from_ned(home, 111.32, 0.0, -2.0)
    assert lat - home[0] == pytest.approx(111.32 / 6378137.0 * 180 / math.pi)
    assert alt == 43.0
    n, e, d = frames.ned_from_global(home, *frames.global_from_ned(home, 3.0, -4.0, -1.5))
    assert (n, e, d) == pytest.approx((3.0, -4.0, -1.5), abs=1e-9)


def test_wire_units():
    assert frames.degE7(49.4017) == 494017000
    assert frames.mm(0.3) == 300 and frames.mm(-1.25) == -1250
    assert frames.cm_s(-0.12) == -12 and frames.cm_s(2.5) == 250
