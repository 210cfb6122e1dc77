"""A non-learned, depth-reactive controller: the anchor of every results table, and the demo's pilot.

Vector-field-histogram style, batched over environments, using only what a real vehicle has: the depth
image and the state observation. Per step:

1. Free distance per image column: the minimum depth over a horizontal band of rows around the image centre,
   then a sliding minimum over the columns a body-wide corridor spans at ``corridor_m`` ahead (so a gap is
   only free if the whole vehicle fits).
2. Each column is scored by its free distance (capped at the lookahead) minus a penalty on its angle to the
   goal direction; the best column is the heading.
3. Acceleration drives the yaw-frame velocity toward ``speed * heading`` (slower when the free distance
   is short), altitude is held on the goal's, and the yaw rate turns the camera toward the heading.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..config import Config


class ReactiveController:
    """Batched depth-reactive controller.

    Args:
        cfg: Configuration (camera intrinsics, limits, body radius).
        cruise_speed_mps: Horizontal speed in free space.
        lookahead_m: Free distances are capped here when scoring columns.
        goal_weight_m_per_rad: Score penalty (m) per radian between a column and the goal direction.
    """

    name = "baseline/reactive"

    def __init__(self, cfg: Config, *, cruise_speed_mps: float = 2.0, lookahead_m: float = 6.0,
                 goal_weight_m_per_rad: float = 4.0, corridor_m: float = 2.0) -> None:
        cam = cfg.camera
        self.cfg = cfg
        self.cruise_speed_mps = cruise_speed_mps
        self.lookahead_m = lookahead_m
        self.goal_weight = goal_weight_m_per_rad
        j = torch.arange(cam.width_px, dtype=torch.float32) + 0.5
        self.column_az_rad = torch.atan((cam.width_px / 2.0 - j) / cam.focal_px)
        """Azimuth of each column centre in the camera frame (left positive). Shape: (W,)."""
        half_width_m = cfg.airframe.body_radius_m * 2.0
        self.window_px = max(1, math.ceil(2.0 * math.atan(half_width_m / corridor_m) * cam.focal_px) | 1)
        band = max(1, cam.height_px // 6)
        self.rows = slice(cam.height_px // 2 - band, cam.height_px // 2 + band)

    def reset(self, mask: torch.Tensor) -> None:
        """Stateless: nothing to reset."""

    def select(self, env_ids: torch.Tensor) -> None:
        """Stateless: nothing to select."""

    def __call__(self, depth_m: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1] from depth ``(N, H, W)`` and the observation state ``(N, >=14)``. Shape: (N, 4)."""
        d = self.cfg.dynamics
        free = depth_m[:, self.rows, :].amin(dim=1)                                    # (N, W)
        free = torch.where(free <= 0.0, torch.full_like(free, self.cfg.camera.max_range_m), free)
        free = -F.max_pool1d(-free[:, None, :], self.window_px, stride=1, padding=self.window_px // 2)[:, 0]
        yaw = state[:, 10]
        d_norm = state[:, 2:5]
        goal_az = torch.atan2(d_norm[:, 1], d_norm[:, 0]) - yaw
        goal_az = torch.atan2(torch.sin(goal_az), torch.cos(goal_az))                  # relative to heading
        az = self.column_az_rad.to(depth_m.device)
        score = free.clamp(max=self.lookahead_m) - self.goal_weight * (az[None, :] - goal_az[:, None]).abs()
        best = score.argmax(dim=1)
        heading = az[best]
        clearance = free.gather(1, best[:, None])[:, 0]
        # When the goal lies outside the view and the way ahead is open, turn in place toward it first.
        outside = goal_az.abs() > az.max()
        heading = torch.where(outside, goal_az.clamp(-1.2, 1.2), heading)
        speed = self.cruise_speed_mps * ((clearance - 1.0) / 3.0).clamp(0.0, 1.0)
        speed = torch.where(outside, speed * 0.3, speed)
        c, s = torch.cos(yaw), torch.sin(yaw)
        v_w = state[:, 5:8]
        v_fwd = c * v_w[:, 0] + s * v_w[:, 1]
        v_left = -s * v_w[:, 0] + c * v_w[:, 1]
        a_fwd = 1.5 * (speed * torch.cos(heading) - v_fwd)
        a_left = 1.5 * (speed * torch.sin(heading) - v_left)
        a_up = 1.0 * state[:, 1] - 1.2 * v_w[:, 2]
        yaw_rate = 1.5 * heading
        scale = d.action_scale
        act = torch.stack([a_fwd / scale[0], a_left / scale[1], a_up / scale[2], yaw_rate / scale[3]], -1)
        return act.clamp(-1.0, 1.0)
