"""The companion-computer controller: depth + odometry + goal -> acceleration command, one step per frame.

:class:`PolicyCore` is the policy node's logic without sockets or clocks (times are passed in, ns):

- a new ``goal_id`` resets the memory (LSTM state) and starts a flight;
- each valid depth frame is adapted (:func:`~cmrl_ti.deploy.depth.adapt_depth_mm`), the state ``s_t`` is built
  from the newest odometry with the function training uses (:func:`cmrl_ti.task.navigation.state_vector`),
  and the policy takes one step; its ``[-1, 1]`` action is scaled with the training limits;
- it does not command when it has no goal, when the depth or odometry is stale, or once the vehicle is within
  the arrival radius of the goal (then the shaper's watchdog brakes and holds), and says why in ``reason``.

The policy is any :class:`cmrl_ti.policy.Policy`: the torch encoder + actor that evaluation flies, or
:class:`OnnxPolicy` over the exported ``policy.onnx`` (onnxruntime, one thread by default).
"""

from __future__ import annotations

import time
from pathlib import Path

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


class OnnxPolicy:
    """``policy.onnx`` of a policy folder as a batched policy (LSTM state carried between calls)."""

    def __init__(self, folder: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        from ..policy import read_manifest

        manifest = read_manifest(folder)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # No busy-waiting worker threads: on a loaded companion computer a spinning pool steals the cores the
        # camera driver and the estimator need, and a 10 Hz node gains nothing from it.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        path = Path(folder) / manifest["params"].get("onnx", "policy.onnx")
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        names = [i.name for i in self.session.get_inputs()]
        self.recurrent = "h" in names
        self.hidden_dim = self.session.get_inputs()[names.index("h")].shape[2] if self.recurrent else 0
        self.name = str(folder)
        self._hc: list[np.ndarray] | None = None

    def reset(self, mask: torch.Tensor) -> None:
        if self._hc is not None:
            keep = (~mask.cpu().numpy()).astype(np.float32)[None, :, None]
            self._hc = [x * keep for x in self._hc] if len(keep[0]) == self._hc[0].shape[1] else None

    def select(self, env_ids: torch.Tensor) -> None:
        if self._hc is not None:
            ids = env_ids.cpu().numpy()
            self._hc = [x[:, ids] for x in self._hc]

    def __call__(self, depth_m: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        n = depth_m.shape[0]
        feeds = {"depth_m": depth_m.detach().cpu().numpy().astype(np.float32),
                 "state": state.detach().cpu().numpy().astype(np.float32)}
        if self.recurrent:
            if self._hc is None or self._hc[0].shape[1] != n:
                self._hc = [np.zeros((1, n, self.hidden_dim), np.float32) for _ in range(2)]
            feeds.update(h=self._hc[0], c=self._hc[1])
        out = self.session.run(None, feeds)
        if self.recurrent:
            self._hc = [out[1], out[2]]
        return torch.from_numpy(out[0])


def load_controller(spec: str, cfg: Config, runtime: str = "torch", threads: int = 1):
    """The policy ``spec`` for the node: ``torch`` (evaluation's code path) or ``onnx`` (onnxruntime)."""
    from ..policy import check_camera, load_policy, read_manifest

    if runtime == "torch":
        return load_policy(spec, cfg)
    if runtime == "onnx":
        check_camera(read_manifest(spec), cfg.camera, spec)
        return OnnxPolicy(spec, threads)
    raise ValueError(f"runtime must be torch or onnx, got {runtime!r}")


class PolicyCore:
    """See the module docstring."""

    def __init__(self, policy, cfg: Config) -> None:
        self.policy, self.cfg = policy, cfg
        lim = cfg.dynamics.accel_limit_mps2
        self.scale = np.array([lim[0], lim[1], lim[2], cfg.dynamics.yaw_rate_limit_radps])
        self.goal: messages.Goal | None = None
        self.odom: messages.Odometry | None = None
        self.odom_ns = 0
        self.depth_ns = 0
        self.arrived = False
        self.reason = "no goal"
        self.steps = 0
        self.inference_ms: list[float] = []

    def on_goal(self, goal: messages.Goal) -> None:
        if self.goal is None or goal.goal_id != self.goal.goal_id:
            self.policy.reset(torch.ones(1, dtype=torch.bool))
            self.arrived, self.steps = False, 0
        self.goal = goal

    def on_odom(self, odom: messages.Odometry, t_ns: int) -> None:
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
