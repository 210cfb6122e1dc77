"""deploy/depth.py and deploy/controller.py: the depth adapter and the policy node's logic; the ONNX runner
against the torch policy."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cmrl_ti.config import Config
from cmrl_ti.deploy import messages as m

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "cmrl"


def h(seq=0):
    return m.header(seq, 123)






def test_depth_adapter_crops_resizes_and_keeps_invalid_pixels_invalid():
    from cmrl_ti.deploy.depth import adapt_depth_mm

    cam = Config().camera
    mm = np.full((480, 640), 3000, np.uint16)
    mm[:, :80] = 0          # cropped away
    mm[:120, 80:200] = 0    # an invalid block inside the crop: stays invalid
    mm[300:, 400:] = 20000  # beyond range: clipped
    out = adapt_depth_mm(mm, cam)
    assert out.shape == (cam.height_px, cam.width_px) and out.dtype == np.float32
    assert (out[:15, :15] == 0).all()
    assert out.max() == pytest.approx(cam.max_range_m)
    assert np.allclose(out[30, 20], 3.0)
    sim = np.random.default_rng(0).uniform(0.5, 9.0, (cam.height_px, cam.width_px))
    same = adapt_depth_mm((sim * 1000).astype(np.uint16), cam)
    assert np.abs(same - sim).max() < 1e-3  # at the profile's resolution: metres back, nothing else


class _CountingPolicy:
    name = "stub"

    def __init__(self):
        self.resets = 0
        self.calls = []

    def reset(self, mask):
        self.resets += 1

    def __call__(self, depth, state):
        self.calls.append((depth.shape, state.clone()))
        return torch.tensor([[0.5, -2.0, 0.0, 1.0]])


def test_policy_core_commands_only_with_fresh_inputs_and_stops_at_the_goal():
    from cmrl_ti.deploy.controller import PolicyCore

    cfg = Config()
    pol = _CountingPolicy()
    core = PolicyCore(pol, cfg)
    frame = m.depth_frame(np.full((64, 64), 5.0), 0, 0)
    t = 10 ** 12
    assert core.on_depth(frame, t) is None and core.reason == "no goal"
    core.on_goal(m.Goal(h(), 1, (0.0, 29.0, 3.0)))
    assert pol.resets == 1
    assert core.on_depth(frame, t) is None and core.reason == "no odometry"
    odom = m.Odometry(h(), (0.0, 1.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2), (0.0, 0.0, 0.0))
    core.on_odom(odom, t)
    cmd = core.on_depth(frame, t + 1)
    assert cmd == pytest.approx((2.0, -4.0, 0.0, 0.6))  # scaled by the training limits, clipped to [-1, 1] first
    assert pol.calls[0][0] == (1, 64, 64)
    assert core.on_depth(frame, t + int(0.5e9)) is None and core.reason == "stale odometry"
    core.on_goal(m.Goal(h(), 1, (0.0, 29.0, 3.0)))
    assert pol.resets == 1  # same goal: memory kept
    core.on_odom(m.Odometry(h(), (0.0, 28.8, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), t + 2)
    assert core.on_depth(frame, t + 3) is None and core.reason == "at goal"
    core.on_goal(m.Goal(h(), 2, (0.0, 1.0, 3.0)))
    assert pol.resets == 2 and not core.arrived


def test_onnx_runtime_matches_torch_policy():
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.onnx import OnnxPolicy

    if not SHIPPED.is_dir():
        pytest.skip("no shipped policy")
    cfg = Config()
    torch_pol, onnx_pol = load_policy(str(SHIPPED), cfg), OnnxPolicy.from_folder(SHIPPED)
    gen = torch.Generator().manual_seed(0)
    for p in (torch_pol, onnx_pol):
        p.reset(torch.ones(2, dtype=torch.bool))
    for _ in range(5):
        depth = torch.rand(2, 64, 64, generator=gen) * 10
        state = torch.randn(2, 14, generator=gen)
        assert torch.allclose(torch_pol(depth, state), onnx_pol(depth, state), atol=1e-4)
