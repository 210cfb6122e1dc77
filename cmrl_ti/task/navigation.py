"""The navigation task of the paper (Section 4): observation ``s_t``, reward ``r_t``, terminations.

Observation (14 values, world frame unless noted), eq. (4):
``s_t = [log d_hor, d_z, d_norm (3), v_w (3), euler (3), omega_b (3)]`` with ``d_hor`` the horizontal distance
to the goal (floored at ``min_log_distance_m`` inside the log), ``d_z = z_goal - z`` (signed), ``d_norm`` the
unit vector to the goal, ``v_w`` the velocity, ``euler = [roll, pitch, yaw]`` and ``omega_b`` the body rates.

Reward, eq. (5)-(6) with Table 1: the terminal constant for arrival, collision or leaving the flight region,
otherwise the dense progress reward

``lambda_d log d_hor + lambda_z |d_z| + lambda_v max(0, v_hor - v_max) v_hor + lambda_dir |d_norm - v_norm|_1
+ lambda_ang |omega_b| + lambda_lat (|v_y^B| + max(0, -v_x^B))``.

``reward.distance_floor_m`` (off by default and in ``paper.yaml``) evaluates the distance term at
``max(d_hor, floor)``: at 1 m the term is never positive, so lingering near the goal is not paid.

``reward.approach_decel_mps2 > 0`` adds a braking envelope, a departure from Table 1 (off by default and in
``paper.yaml``): ``lambda_approach max(0, v_hor - v_cap) v_hor`` with ``v_cap = approach_speed_mps +
sqrt(2 approach_decel_mps2 d_hor)``, so that a policy slows down before the goal instead of passing it.

The vertical term uses ``|d_z|`` so that, with a negative weight, it penalises distance on either side of the
goal altitude. ``v_norm`` is zero at rest. A diverged state (non-finite or runaway) terminates with reward 0;
it is counted, never learned from.
"""

from __future__ import annotations

import torch

from ..config import RewardConfig
from ..sim import dynamics
from ..sim.world import World

OBS_DIM = 14
OBS_NAMES = ("log_d_hor", "d_z", "d_norm_x", "d_norm_y", "d_norm_z", "v_x", "v_y", "v_z", "roll", "pitch", "yaw",
             "omega_x", "omega_y", "omega_z")


def _unit(v: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    n = v.norm(dim=-1, keepdim=True)
    return torch.where(n > eps, v / n.clamp_min(eps), torch.zeros_like(v))


def goal_geometry(world: World, reward: RewardConfig) -> dict[str, torch.Tensor]:
    """Distances and directions to the goal. Each value has shape (N,) or (N, 3)."""
    return _geometry(world.pos_w, world.goal_w, reward)


def _geometry(pos_w: torch.Tensor, goal_w: torch.Tensor, reward: RewardConfig) -> dict[str, torch.Tensor]:
    d = goal_w - pos_w
    d_hor = d[:, :2].norm(dim=-1)
    return {"d": d, "d_hor": d_hor, "log_d_hor": torch.log(d_hor.clamp_min(reward.min_log_distance_m)),
            "d_z": d[:, 2], "d_norm": _unit(d)}


def observation(world: World, reward: RewardConfig) -> torch.Tensor:
    """The state part ``s_t`` of the observation. Shape: (N, 14)."""
    return state_vector(world.pos_w, world.vel_w, world.euler_rad, world.omega_b, world.goal_w, reward)


def state_vector(pos_w: torch.Tensor, vel_w: torch.Tensor, euler_rad: torch.Tensor, omega_b: torch.Tensor,
                 goal_w: torch.Tensor, reward: RewardConfig) -> torch.Tensor:
    """``s_t`` from explicit state (simulator or odometry). Inputs (N, 3) each; returns (N, 14)."""
    g = _geometry(pos_w, goal_w, reward)
    return torch.cat([g["log_d_hor"][:, None], g["d_z"][:, None], g["d_norm"], vel_w, euler_rad, omega_b], dim=-1)


def progress_terms(world: World, reward: RewardConfig) -> dict[str, torch.Tensor]:
    """The weighted terms of the dense progress reward, each of shape (N,), already multiplied by their lambda.

    Table 1's six, then ``approach`` (the braking envelope) only when ``reward.approach_decel_mps2 > 0``.
    """
    g = goal_geometry(world, reward)
    v = world.vel_w
    v_hor = v[:, :2].norm(dim=-1)
    v_b = world.body_velocity()
    log_d_hor = g["log_d_hor"]
    if reward.distance_floor_m is not None:  # a departure: no pay for lingering near the goal
        log_d_hor = torch.log(g["d_hor"].clamp_min(max(reward.distance_floor_m, reward.min_log_distance_m)))
    terms = {
        "distance": reward.lambda_d * log_d_hor,
        "vertical": reward.lambda_z * g["d_z"].abs(),
        "speed": reward.lambda_v * (v_hor - reward.v_max_mps).clamp_min(0.0) * v_hor,
        "direction": reward.lambda_dir * (g["d_norm"] - _unit(v)).abs().sum(-1),
        "angular": reward.lambda_ang * world.omega_b.norm(dim=-1),
        "lateral": reward.lambda_lat * (v_b[:, 1].abs() + (-v_b[:, 0]).clamp_min(0.0)),
    }
    if reward.approach_decel_mps2 > 0:
        v_cap_mps = reward.approach_speed_mps + torch.sqrt(2.0 * reward.approach_decel_mps2 * g["d_hor"])
        terms["approach"] = reward.lambda_approach * (v_hor - v_cap_mps).clamp_min(0.0) * v_hor
    return terms


def compute_reward(world: World, event: torch.Tensor, reward: RewardConfig) -> torch.Tensor:
    """Reward of the step that produced ``event`` (state after the step). Shape: (N,)."""
    r = torch.stack(list(progress_terms(world, reward).values()), 0).sum(0)
    r = torch.where(event == dynamics.EVENT_ARRIVE, torch.full_like(r, reward.r_arrive), r)
    r = torch.where(event == dynamics.EVENT_COLLISION, torch.full_like(r, reward.r_collision), r)
    r = torch.where(event == dynamics.EVENT_EXCEED, torch.full_like(r, reward.r_exceed), r)
    r = torch.where(event == dynamics.EVENT_DIVERGED, torch.zeros_like(r), r)
    return torch.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0)
