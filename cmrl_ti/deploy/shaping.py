"""Setpoint shaping: 10 Hz acceleration commands -> 100 Hz jerk- and acceleration-limited setpoints (ruckig).

:class:`Shaper` holds four degrees of freedom (x, y, z, yaw) in a ruckig velocity-control trajectory:

- a valid command (yaw-frame acceleration ``a`` and yaw rate) sets the target velocity to the setpoint's
  velocity when it arrived plus ``R(yaw) a * period`` (what the command asks for over one 0.1 s period),
  clamped to the speed limit, and the target yaw rate to the (clamped) command;
- with no valid command for ``command_timeout_s`` (3 periods) it enters ``failsafe``: target velocity and yaw
  rate zero, so it brakes within the jerk and acceleration limits and then holds its position; a fresh
  command resumes ``track``;
- ``idle`` until the first command: holding the position it was synchronised to (:meth:`sync`).

Each setpoint also carries attitude and collective thrust from the point-mass model's differential flatness
(thrust along ``a + g``, heading from yaw), for flight controllers that take those. Time is passed in, so
the logic is tested without clocks or sockets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import Config

MODES = ("idle", "track", "failsafe")


@dataclass(frozen=True)
class ShapedSetpoint:
    """One output sample. World frame, SI units."""

    mode: str
    pos_m: np.ndarray
    vel_mps: np.ndarray
    acc_mps2: np.ndarray
    yaw_rad: float
    yaw_rate_radps: float
    quat_wxyz: np.ndarray
    thrust_n: float


def flat_attitude(acc_w: np.ndarray, yaw_rad: float, mass_kg: float, gravity_mps2: float
                  ) -> tuple[np.ndarray, float]:
    """Attitude quaternion (w, x, y, z) and collective thrust (N) that produce ``acc_w`` at ``yaw_rad``."""
    from scipy.spatial.transform import Rotation

    f = np.asarray(acc_w, np.float64) + np.array([0.0, 0.0, gravity_mps2])
    norm = float(np.linalg.norm(f))
    z_b = f / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= max(float(np.linalg.norm(y_b)), 1e-9)
    x_b = np.cross(y_b, z_b)
    q = Rotation.from_matrix(np.stack([x_b, y_b, z_b], axis=1)).as_quat()  # x, y, z, w
    return np.array([q[3], q[0], q[1], q[2]]), mass_kg * norm


class Shaper:
    """The shaping state machine (see the module docstring).

    Args:
        cfg: Limits (``dynamics.accel_limit_mps2``, ``dynamics.yaw_rate_limit_radps``, ``deploy.*``), command
            period (``dynamics.control_hz``) and output rate (``deploy.setpoint_hz``).
    """

    def __init__(self, cfg: Config) -> None:
        from ruckig import ControlInterface, InputParameter, OutputParameter, Ruckig

        self.cfg = cfg
        d, dep = cfg.dynamics, cfg.deploy
        self.dt_s = 1.0 / dep.setpoint_hz
        self.command_period_s = 1.0 / d.control_hz
        ax, ay, az = d.accel_limit_mps2
        self.acc_limit = np.array([max(ax, ay), max(ax, ay), az])
        self.yaw_rate_limit = d.yaw_rate_limit_radps
        self._otg = Ruckig(4, self.dt_s)
        self._inp = InputParameter(4)
        self._out = OutputParameter(4)
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.max_velocity = [dep.max_speed_mps] * 3 + [self.yaw_rate_limit]
        self._inp.max_acceleration = [*list(self.acc_limit), dep.max_yaw_accel_radps2]
        self._inp.max_jerk = [dep.max_jerk_mps3] * 3 + [dep.max_yaw_jerk_radps3]
        self.mode = "idle"
        self.last_command_s: float | None = None
        self.clamped = 0
        """Commands whose acceleration or yaw rate was beyond the limits (clamped)."""
        self.sync(np.zeros(3), 0.0)

    def sync(self, pos_m, yaw_rad: float) -> None:
        """Restart from rest at ``pos_m`` / ``yaw_rad`` (a new flight, or the vehicle's odometry), mode idle."""
        self._inp.current_position = [float(v) for v in pos_m] + [float(yaw_rad)]
        self._inp.current_velocity = [0.0] * 4
        self._inp.current_acceleration = [0.0] * 4
        self._inp.target_velocity = [0.0] * 4
        self._inp.target_acceleration = [0.0] * 4
        self.mode, self.last_command_s = "idle", None

    @property
    def yaw_rad(self) -> float:
        """Current shaped yaw."""
        return float(self._inp.current_position[3])

    def command(self, acc_yaw_frame_mps2, yaw_rate_radps: float, now_s: float) -> None:
        """A validated command (yaw-frame acceleration, yaw rate) received at ``now_s``; limits are clamped."""
        a = np.asarray(acc_yaw_frame_mps2, np.float64)
        a_c = np.clip(a, -self.acc_limit, self.acc_limit)
        r_c = float(np.clip(yaw_rate_radps, -self.yaw_rate_limit, self.yaw_rate_limit))
        self.clamped += int(not (np.array_equal(a, a_c) and r_c == yaw_rate_radps))
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_w = np.clip([c * a_c[0] - s * a_c[1], s * a_c[0] + c * a_c[1], a_c[2]], -self.acc_limit, self.acc_limit)
        v_max = self.cfg.deploy.max_speed_mps
        v = np.clip(np.asarray(self._inp.current_velocity[:3]) + a_w * self.command_period_s, -v_max, v_max)
        self._inp.target_velocity = [float(x) for x in v] + [r_c]
        # Arrive at the commanded velocity still accelerating as commanded (zero where it hits the limit).
        a_t = np.where(np.abs(v) >= v_max, 0.0, a_w)
        self._inp.target_acceleration = [float(x) for x in a_t] + [0.0]
        self.mode, self.last_command_s = "track", now_s

    def step(self, now_s: float) -> ShapedSetpoint:
        """Advance one output period; applies the watchdog first."""
        if self.mode == "track" and (self.last_command_s is None
                                     or now_s - self.last_command_s > self.cfg.deploy.command_timeout_s):
            self.mode = "failsafe"
            self._inp.target_velocity = [0.0] * 4
            self._inp.target_acceleration = [0.0] * 4
        if self.mode != "idle":
            self._otg.update(self._inp, self._out)
            self._out.pass_to_input(self._inp)
        pos = np.array(self._inp.current_position[:3])
        vel = np.array(self._inp.current_velocity[:3])
        acc = np.array(self._inp.current_acceleration[:3])
        yaw = math.remainder(self.yaw_rad, 2 * math.pi)
        quat, thrust = flat_attitude(acc, yaw, self.cfg.airframe.mass_kg, self.cfg.dynamics.gravity_mps2)
        return ShapedSetpoint(self.mode, pos, vel, acc, yaw, float(self._inp.current_velocity[3]), quat, thrust)
