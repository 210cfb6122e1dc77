"""The project's z-up world and body frames <-> an autopilot's NED and FRD frames (MAVLink, PX4, ArduPilot).

Conventions (see ``docs/protocol.md``):

- **Project world**: x east, y north, z up (ENU). Positions in metres, the garage's floor at z = 0.
- **Project body**: x forward, y left, z up (FLU); attitude ``[roll, pitch, yaw]`` with body-to-world
  ``R = Rz(yaw) Ry(pitch) Rx(roll)``; yaw 0 faces +x (east), positive yaw turns left (counter-clockwise seen
  from above); positive pitch tilts the nose **down** (rotation about the left axis).
- **Autopilot world**: x north, y east, z down (NED), the ``LOCAL_POSITION_NED`` frame.
- **Autopilot body**: x forward, y right, z down (FRD); yaw 0 faces north, positive yaw turns right
  (clockwise seen from above); positive pitch tilts the nose up.

World vectors (position, velocity, acceleration) map by ``(x, y, z)_NED = (y, x, -z)_ENU``, an involution, so
the same function converts both ways. Attitudes map through the rotation matrices,
``R_NED = T @ R_ENU @ F`` with ``T`` the world swap above and ``F = diag(1, -1, -1)`` (FRD -> FLU), which works
out to roll unchanged, pitch negated and ``yaw_NED = pi/2 - yaw_ENU``; body rates (p, q, r) map by
``(p, -q, -r)`` and a yaw rate by its negation. Everything here takes and returns numpy arrays of shape (..., 3)
(or (...,) for yaw), float64.
"""

from __future__ import annotations

import numpy as np

WORLD_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""ENU world vector -> NED world vector (its own inverse)."""
BODY_FLIP = np.diag([1.0, -1.0, -1.0])
"""FRD body vector -> FLU body vector (its own inverse)."""


def wrap_pi(angle_rad: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle_rad, np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """A world vector (position, velocity, acceleration), ENU -> NED; also NED -> ENU. Shape: (..., 3)."""
    v = np.asarray(v, np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned


def yaw_enu_to_ned(yaw_rad: np.ndarray | float) -> np.ndarray:
    """Heading: ENU (from east, counter-clockwise) -> NED (from north, clockwise); also back. Wrapped."""
    return wrap_pi(np.pi / 2.0 - np.asarray(yaw_rad, np.float64))


yaw_ned_to_enu = yaw_enu_to_ned


def yaw_rate_enu_to_ned(rate_radps: np.ndarray | float) -> np.ndarray:
    """A yaw rate, either way: the sense of rotation flips with the vertical axis."""
    return -np.asarray(rate_radps, np.float64)


def body_rates_flu_to_frd(omega: np.ndarray) -> np.ndarray:
    """Body angular rates (p, q, r), FLU -> FRD; also back. Shape: (..., 3)."""
    omega = np.asarray(omega, np.float64)
    return omega * np.array([1.0, -1.0, -1.0])


body_rates_frd_to_flu = body_rates_flu_to_frd


def euler_to_matrix(euler_rad: np.ndarray) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` for ``[roll, pitch, yaw]`` (either frame pair). Shape: (..., 3) -> (..., 3, 3)."""
    e = np.asarray(euler_rad, np.float64)
    cr, sr, cp, sp, cy, sy = (np.cos(e[..., 0]), np.sin(e[..., 0]), np.cos(e[..., 1]), np.sin(e[..., 1]),
                              np.cos(e[..., 2]), np.sin(e[..., 2]))
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def matrix_to_euler(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` (pitch in [-pi/2, pi/2]). Shape: (..., 3, 3) -> (..., 3)."""
    r = np.asarray(r, np.float64)
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def attitude_enu_to_ned(euler_enu_rad: np.ndarray) -> np.ndarray:
    """Attitude ``[roll, pitch, yaw]``: project (FLU body in ENU) -> autopilot (FRD body in NED)."""
    e = np.asarray(euler_enu_rad, np.float64)
    return np.stack([wrap_pi(e[..., 0]), -e[..., 1], yaw_enu_to_ned(e[..., 2])], -1)


def attitude_ned_to_enu(euler_ned_rad: np.ndarray) -> np.ndarray:
    """Attitude ``[roll, pitch, yaw]``: autopilot (FRD body in NED) -> project (FLU body in ENU)."""
    e = np.asarray(euler_ned_rad, np.float64)
    return np.stack([wrap_pi(e[..., 0]), -e[..., 1], yaw_ned_to_enu(e[..., 2])], -1)
