"""Frame conversions between the project's ENU/FLU frames and an autopilot's NED/FRD frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmrl_ti.deploy import ned


def test_world_vectors_by_hand():
    # 1 m east, 2 m north, 3 m up -> north 2, east 1, down -3.
    assert ned.enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    # climbing at 0.5 m/s while flying north at 4 m/s: NED velocity (4, 0, -0.5).
    assert ned.enu_to_ned([0.0, 4.0, 0.5]).tolist() == [4.0, 0.0, -0.5]


def test_headings_by_hand():
    # ENU yaw 0 faces east; in NED east is 90 degrees clockwise from north.
    assert ned.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)
    # ENU yaw 90 degrees faces north: NED yaw 0.
    assert ned.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    # ENU yaw 180 degrees faces west: NED -90 degrees (270 clockwise from north, wrapped).
    assert ned.yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)
    # Turning left at 0.5 rad/s is counter-clockwise seen from above: NED yaw rate -0.5 (clockwise positive).
    assert ned.yaw_rate_enu_to_ned(0.5) == -0.5
    # A nose-down pitch of 0.1 rad (positive in the project's FLU convention) is -0.1 rad in FRD.
    assert ned.attitude_enu_to_ned([0.0, 0.1, math.pi / 2]) == pytest.approx([0.0, -0.1, 0.0])


def test_closed_forms_equal_the_rotation_matrices():
    rng = np.random.default_rng(0)
    e = np.stack([rng.uniform(-1.2, 1.2, 500), rng.uniform(-1.4, 1.4, 500), rng.uniform(-np.pi, np.pi, 500)], -1)
    r_ned = ned.WORLD_SWAP @ ned.euler_to_matrix(e) @ ned.BODY_FLIP  # FRD -> FLU -> ENU -> NED
    np.testing.assert_allclose(ned.euler_to_matrix(ned.attitude_enu_to_ned(e)), r_ned, atol=1e-12)
    np.testing.assert_allclose(ned.matrix_to_euler(ned.euler_to_matrix(e)), e, atol=1e-12)
    # Body rates: omega_world = R omega_body in both frame pairs.
    w_flu = rng.normal(size=(500, 3))
    w_world_enu = np.einsum("nij,nj->ni", ned.euler_to_matrix(e), w_flu)
    w_world_ned = np.einsum("nij,nj->ni", r_ned, ned.body_rates_flu_to_frd(w_flu))
    # The same rotation seen in NED: its world axis is the ENU axis swapped (the z-up turn rate becomes minus the
    # z-down one, matching yaw_rate_enu_to_ned).
    np.testing.assert_allclose(w_world_ned, ned.enu_to_ned(w_world_enu), atol=1e-12)


def test_round_trips():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(100, 3))
    np.testing.assert_array_equal(ned.ned_to_enu(ned.enu_to_ned(v)), v)
    e = np.stack([rng.uniform(-1, 1, 100), rng.uniform(-1.4, 1.4, 100), rng.uniform(-np.pi, np.pi, 100)], -1)
    np.testing.assert_allclose(ned.attitude_ned_to_enu(ned.attitude_enu_to_ned(e)), e, atol=1e-12)
    np.testing.assert_allclose(ned.body_rates_frd_to_flu(ned.body_rates_flu_to_frd(v)), v)
    yaw = rng.uniform(-np.pi, np.pi, 100)
    np.testing.assert_allclose(ned.yaw_ned_to_enu(ned.yaw_enu_to_ned(yaw)), yaw, atol=1e-12)
