"""Deployment section: setpoint shaping limits and the nodes' timing."""

from __future__ import annotations

from dataclasses import dataclass

from .base import check


@dataclass(frozen=True, kw_only=True)
class DeployConfig:
    """Deployment: setpoint shaping limits and the nodes' timing."""

    max_speed_mps: float = 4.0
    """Speed limit (each axis) of the shaped setpoints."""
    max_jerk_mps3: float = 40.0
    """Jerk limit (each axis) of the shaped setpoints: a 4 m/s^2 step in 0.1 s, as fast as the training
    dynamics' 0.1 s acceleration lag."""
    max_yaw_accel_radps2: float = 12.0
    """Yaw acceleration limit of the shaped setpoints: the full 0.6 rad/s yaw rate in 0.05 s. The policy was
    trained with yaw-rate commands that act at once; 2 rad/s^2 and 10 rad/s^3 dropped HIL success on 20
    nominal layouts from 0.95 to 0.75 (synchronous test of the deployed chain)."""
    max_yaw_jerk_radps3: float = 500.0
    """Yaw jerk limit of the shaped setpoints."""
    setpoint_hz: float = 100.0
    """Shaper output and vehicle (HIL) rate."""
    command_timeout_s: float = 0.3
    """Shaper watchdog: no valid command for this long -> failsafe (brake, hold)."""
    stale_depth_s: float = 0.3
    """Policy node: newest depth older than this -> stop commanding."""
    stale_odom_s: float = 0.2
    """Policy node: newest odometry older than this -> stop commanding."""

    def __post_init__(self) -> None:
        for k in ("max_speed_mps", "max_jerk_mps3", "max_yaw_accel_radps2", "max_yaw_jerk_radps3", "setpoint_hz",
                  "command_timeout_s", "stale_depth_s", "stale_odom_s"):
            check(getattr(self, k) > 0, k, "must be positive")
