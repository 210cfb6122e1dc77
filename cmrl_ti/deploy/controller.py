"""The companion-computer controller: depth + odometry + goal -> acceleration command, one step per frame.

:class:`PolicyCore` is the policy node's logic without sockets or clocks (times are passed in, ns):

- a new ``goal_id`` resets the memory (LSTM state) and starts a flight;
- each valid depth frame is adapted (:func:`~cmrl_ti.deploy.depth.adapt_depth_mm`), the state ``s_t`` is built
  from the newest odometry with the function training uses (:func:`cmrl_ti.task.navigation.state_vector`),
  and the policy takes one step; its ``[-1, 1]`` action is scaled with the training limits;
- it does not command when it has no goal, when the depth or odometry is stale, or once the vehicle is within
  the arrival radius of the goal (then the shaper's watchdog brakes and holds), and says why in ``reason``.

The policy is any :class:`cmrl_ti.agent.base.Policy`: the torch encoder + actor that evaluation flies, or
:class:`~cmrl_ti.agent.onnx.OnnxPolicy` over the exported ``policy.onnx`` (onnxruntime, one thread by default).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..config import Config
from ..task.navigation import state_vector
from . import messages
from .depth import adapt_depth_mm


def odom_state(odom: messages.Odometry, goal: messages.Goal, reward) -> torch.Tensor:
    """``s_t`` of one vehicle from its odometry and goal, with the training code's function. Shape: (1, 14)."""
    def t(v) -> torch.Tensor:
        return torch.tensor([v], dtype=torch.float32)

    return state_vector(t(odom.pos_m), t(odom.vel_mps), t(odom.euler_rad), t(odom.omega_radps), t(goal.pos_m), reward)


def load_controller(spec: str, cfg: Config, runtime: str = "torch", threads: int = 1):
    """The policy ``spec`` for the node: ``torch`` (evaluation's code path) or ``onnx`` (onnxruntime)."""
    from ..agent.loading import load_policy
    from ..agent.manifest import check_camera, read_manifest
    from ..agent.onnx import OnnxPolicy

    if runtime == "torch":
        return load_policy(spec, cfg)
    if runtime == "onnx":
        check_camera(read_manifest(spec), cfg.camera, spec)
        return OnnxPolicy.from_folder(spec, threads)
    raise ValueError(f"runtime must be torch or onnx, got {runtime!r}")


class PolicyCore:
    """See the module docstring."""

    def __init__(self, policy, cfg: Config) -> None:
        self.policy, self.cfg = policy, cfg
        self.scale = np.array(cfg.dynamics.action_scale)
        self.goal: messages.Goal | None = None
        self.odom: messages.Odometry | None = None
        self.odom_ns = 0
        self.depth_ns = 0
        self.arrived = False
        self.reason = "no goal"
        self.steps = 0
        self.inference_ms: list[float] = []

    def on_goal(self, goal: messages.Goal) -> None:
        """A goal arrived; a new ``goal_id`` resets the memory and starts a flight."""
        if self.goal is None or goal.goal_id != self.goal.goal_id:
            self.policy.reset(torch.ones(1, dtype=torch.bool))
            self.arrived, self.steps = False, 0
        self.goal = goal

    def on_odom(self, odom: messages.Odometry, t_ns: int) -> None:
        """Keep the newest odometry and when it arrived (ns)."""
        self.odom, self.odom_ns = odom, t_ns

    def stale(self, now_ns: int) -> str | None:
        """Why the node must not command now (no goal, stale inputs, at the goal), or None."""
        dep = self.cfg.deploy
        if self.goal is None:
            return "no goal"
        if self.odom is None or (now_ns - self.odom_ns) * 1e-9 > dep.stale_odom_s:
            return "stale odometry" if self.odom is not None else "no odometry"
        if self.depth_ns == 0 or (now_ns - self.depth_ns) * 1e-9 > dep.stale_depth_s:
            return "stale depth" if self.depth_ns else "no depth"
        if self.arrived:
            return "at goal"
        return None

    def on_depth(self, frame: messages.DepthFrame, t_ns: int) -> tuple[float, float, float, float] | None:
        """One policy step on ``frame``: ``(a_x, a_y, a_z, yaw_rate)`` in physical units, or None (see ``reason``)."""
        self.depth_ns = t_ns
        reason = self.stale(t_ns)
        if reason is None:
            o, g = self.odom, self.goal
            if np.linalg.norm(np.subtract(g.pos_m, o.pos_m)) < self.cfg.episode.arrive_radius_m:
                self.arrived, reason = True, "at goal"
        self.reason = reason or "commanding"
        if reason is not None:
            return None
        depth = torch.from_numpy(adapt_depth_mm(messages.depth_mm_array(frame), self.cfg.camera))[None]
        state = odom_state(o, g, self.cfg.reward)
        t0 = time.perf_counter()
        action = self.policy(depth, state)[0].detach().cpu().numpy()
        self.inference_ms.append(1e3 * (time.perf_counter() - t0))
        self.steps += 1
        a = np.clip(np.nan_to_num(action, nan=0.0), -1.0, 1.0) * self.scale
        return float(a[0]), float(a[1]), float(a[2]), float(a[3])
