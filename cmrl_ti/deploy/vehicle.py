"""The simulator as the vehicle for hardware-in-the-loop runs.

:class:`SimVehicle` steps the training dynamics (the same Taichi kernel, first-order acceleration lag, swept
collision checks) at the setpoint rate (100 Hz, one substep per step) for one drone in one scene. A setpoint
is tracked like a PX4-style offboard position controller would: acceleration feed-forward plus PD on the
position and velocity errors, clamped to the training acceleration limits; yaw follows the yaw setpoint with
its rate as feed-forward. Without a setpoint it holds the position it has (hover). Depth is rendered on
demand (the HIL node does it at 10 Hz) with the training renderer.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from ..config import Config
from ..sim.scene import Scene
from ..sim.scene_batch import pack_scenes
from ..sim.world import World
from ..task import rollout

KP_POS = 2.0
"""Position gain of the tracking controller, 1/s^2."""
KD_VEL = 3.0
"""Velocity gain, 1/s."""
KP_YAW = 2.0
"""Yaw gain, 1/s."""


def hil_config(cfg: Config) -> Config:
    """``cfg`` with the dynamics stepped at the setpoint rate, one substep per step."""
    return dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, control_hz=cfg.deploy.setpoint_hz,
                                                                  substeps=1))


class SimVehicle:
    """One drone in one of ``scenes`` at a time (see the module docstring)."""

    def __init__(self, cfg: Config, scenes: Scene | list[Scene], device: torch.device | str = "cpu") -> None:
        self.cfg = hil_config(cfg)
        scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
        self.world = World(self.cfg, pack_scenes(scenes, device), num_envs=1, device=device)
        self.scale = np.array(cfg.dynamics.action_scale)
        self.hold: np.ndarray | None = None

    def reset(self, start_m, goal_m, scene_index: int = 0) -> None:
        """Place the drone at rest at ``start_m`` facing ``goal_m`` in scene ``scene_index``."""
        w = self.world
        w.reset(scene_ids=torch.tensor([scene_index]), start_m=torch.tensor([start_m], dtype=torch.float32),
                goal_m=torch.tensor([goal_m], dtype=torch.float32))
        self.hold = np.array(start_m, np.float64)

    def brake_in_place(self) -> None:
        """Hold where a maximum-deceleration stop from the current velocity ends (what an autopilot's position
        hold does when the offboard stream is lost), instead of flying back to the last setpoint.
        """
        v = self.vel_mps
        lim = np.asarray(self.cfg.dynamics.accel_limit_mps2, np.float64)
        self.hold = self.pos_m + v * np.abs(v) / (2.0 * lim)  # per axis: v^2 / 2a along the motion

    @property
    def pos_m(self) -> np.ndarray:
        """Position, world frame. Shape: (3,)."""
        return self.world.pos_w[0].cpu().numpy().astype(np.float64)

    @property
    def vel_mps(self) -> np.ndarray:
        """Velocity, world frame. Shape: (3,)."""
        return self.world.vel_w[0].cpu().numpy().astype(np.float64)

    @property
    def euler_rad(self) -> np.ndarray:
        """Roll, pitch, yaw of body-to-world. Shape: (3,)."""
        return self.world.euler_rad[0].cpu().numpy().astype(np.float64)

    @property
    def omega_radps(self) -> np.ndarray:
        """Body angular velocity (body frame). Shape: (3,)."""
        return self.world.omega_b[0].cpu().numpy().astype(np.float64)

    def step(self, setpoint=None) -> str | None:
        """One 100 Hz step towards ``setpoint`` (a :class:`~cmrl_ti.deploy.messages.Setpoint`, or None: hold).

        Returns the event name (``collision``, ``exceed``, ``arrive``, ``diverged``) or None.
        """
        p, v, yaw = self.pos_m, self.vel_mps, float(self.euler_rad[2])
        if setpoint is None:
            target = self.hold if self.hold is not None else p
            a_w = KP_POS * (target - p) - KD_VEL * v
            yaw_rate = 0.0
        else:
            a_w = (np.asarray(setpoint.acc_mps2) + KP_POS * (np.asarray(setpoint.pos_m) - p)
                   + KD_VEL * (np.asarray(setpoint.vel_mps) - v))
            yaw_rate = setpoint.yaw_rate_radps + KP_YAW * math.remainder(setpoint.yaw_rad - yaw, 2 * math.pi)
            self.hold = np.asarray(setpoint.pos_m, np.float64)
        c, s = math.cos(yaw), math.sin(yaw)
        a_yaw = np.array([c * a_w[0] + s * a_w[1], -s * a_w[0] + c * a_w[1], a_w[2]])
        action = np.concatenate([a_yaw, [yaw_rate]]) / self.scale
        code = rollout.classify(self.world.step(torch.tensor(action[None], dtype=torch.float32)))
        return None if int(code[0]) == rollout.FLYING else rollout.outcome_names(code)[0]

    def render(self) -> np.ndarray:
        """The depth image now. Shape: (H, W), metres."""
        return self.world.render()[0].cpu().numpy().copy()
