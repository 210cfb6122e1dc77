"""Depth renderer: analytic cases, thin-pole visibility, and equality with the brute-force torch reference."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import f32, make_scene

from cmrl_ti.config import CAMERA_PROFILES, DepthNoiseConfig

# 63 x 63: an odd size puts the centre pixel's ray exactly on the optical axis.
ODD = dataclasses.replace(CAMERA_PROFILES["cpu"], width_px=63, height_px=63, sampling="point")


def render_one(camera, scene, pose):
    from cmrl_ti.sim.render import DepthRenderer
    from cmrl_ti.sim.scene_batch import pack_scenes

    r = DepthRenderer(camera, 1)
    x, y, z, roll, pitch, yaw = pose
    return r.render(f32([x, y, z]), f32([roll, pitch, yaw]), pack_scenes([scene]),
                    torch.zeros(1, dtype=torch.int32))[0].clone()


@pytest.mark.parametrize("sampling", ["point", "footprint"])
def test_cylinder_straight_ahead_reads_distance_minus_radius(rt, sampling):
    cam = dataclasses.replace(ODD, sampling=sampling)
    # Camera at (0, 5, 3) looking along +y (yaw = 90 deg); cylinder axis 4 m ahead, radius 0.3 m.
    depth = render_one(cam, make_scene([[0.0, 9.0, 0.3]]), (0.0, 5.0, 3.0, 0.0, 0.0, math.pi / 2))
    assert depth[31, 31].item() == pytest.approx(4.0 - 0.3, abs=1e-4)


def test_floor_depth_at_known_pitch(rt):
    pitch = 0.5  # positive pitch looks down
    depth = render_one(ODD, make_scene([]), (0.0, 5.0, 3.0, 0.0, pitch, math.pi / 2))
    # Centre ray (1, 0, 0) tilted down by `pitch` meets z = 0 at t = z / sin(pitch) (z-depth = t).
    assert depth[31, 31].item() == pytest.approx(3.0 / math.sin(pitch), rel=1e-5)
    # Rows below the centre look further down: strictly nearer floor.
    assert depth[40, 31] < depth[31, 31]


def test_no_hit_reads_max_range(rt):
    # From mid-room along +y the far wall is 18 m away, beyond the 10 m range; level attitude.
    depth = render_one(ODD, make_scene([]), (0.0, 20.0, 3.0, 0.0, 0.0, math.pi / 2))
    assert depth[31, 31].item() == ODD.max_range_m
    assert depth.max().item() == ODD.max_range_m
    assert depth.min().item() > 0.0


def test_obstacle_on_the_left_appears_in_the_left_half(rt):
    # Looking along +x (yaw 0): camera y axis points to world +y, i.e. left.
    depth = render_one(ODD, make_scene([[4.0, 6.5, 0.3]]), (0.0, 5.0, 3.0, 0.0, 0.0, 0.0))
    rows = slice(25, 38)
    left, right = depth[rows, :31], depth[rows, 32:]
    assert left.min().item() < 4.5
    assert right.min().item() > 5.0


def test_wall_depth_matches_plane_geometry(rt):
    # Facing the x = +10 wall from x = 6: centre ray reads 4 m, and an off-axis column reads z-depth 4 m too
    # (z-depth of a fronto-parallel plane is constant across the image).
    depth = render_one(ODD, make_scene([]), (6.0, 10.0, 3.0, 0.0, 0.0, 0.0))
    assert depth[31, 31].item() == pytest.approx(4.0, abs=1e-5)
    assert depth[31, 5].item() == pytest.approx(4.0, abs=1e-5)


def _pole_trials(camera, trials, seed, tilt_rad=0.15):
    """Render a 2 cm pole at random bearing (inside the FOV) and range (0.5-4 m); yield (depth, truth, empty)."""
    from cmrl_ti.sim.render import DepthRenderer
    from cmrl_ti.sim.scene_batch import pack_scenes

    rng = np.random.default_rng(seed)
    half = math.radians(camera.hfov_deg) / 2.0
    renderer = DepthRenderer(camera, 1)
    for _ in range(trials):
        dist = rng.uniform(0.5, 4.0)
        bearing = rng.uniform(-0.95, 0.95) * half
        yaw = rng.uniform(-math.pi, math.pi)
        pos = np.array([0.0, 15.0, 3.0])
        axis = pos[:2] + dist * np.array([math.cos(yaw + bearing), math.sin(yaw + bearing)])
        pose = (f32(pos.tolist()), f32([rng.uniform(-tilt_rad, tilt_rad), rng.uniform(-tilt_rad, tilt_rad), yaw]))
        idx = torch.zeros(1, dtype=torch.int32)
        with_pole = renderer.render(*pose, pack_scenes([make_scene([[*axis, 0.01]])]), idx)[0].clone()
        empty = renderer.render(*pose, pack_scenes([make_scene([])]), idx)[0].clone()
        truth = dist * math.cos(bearing) - 0.01  # z-depth of the pole's near side (level approximation)
        yield with_pole, truth, empty


@pytest.mark.parametrize("tilt_rad", [0.0, 0.15])
def test_thin_pole_is_visible_at_cpu_profile(rt, tilt_rad):
    cam = CAMERA_PROFILES["cpu"]
    assert cam.sampling == "footprint"
    for depth, truth, empty in _pole_trials(cam, trials=60, seed=1, tilt_rad=tilt_rad):
        changed = depth < empty - 1e-4
        assert changed.any(), "2 cm pole invisible"
        err = ((depth[changed] - truth).abs() / truth).min().item()
        assert err <= 0.05, f"pole depth off by {err:.1%}"


def test_point_sampling_loses_thin_poles_at_low_resolution(rt):
    # The reason footprint sampling exists: at 64 px, level, a 2 cm pole beyond ~1 m can fall between pixel centres.
    cam = dataclasses.replace(CAMERA_PROFILES["cpu"], sampling="point")
    trials = _pole_trials(cam, trials=60, seed=1, tilt_rad=0.0)
    missed = sum(not bool((d < e - 1e-4).any()) for d, _, e in trials)
    assert missed >= 10


def _random_batch(n, k, seed):
    g = torch.Generator().manual_seed(seed)
    cyl = torch.zeros(n, k, 3)
    cyl[..., 0] = torch.rand(n, k, generator=g) * 20 - 10
    cyl[..., 1] = torch.rand(n, k, generator=g) * 30 + 3
    cyl[..., 2] = torch.rand(n, k, generator=g) ** 3 * 2.5 + 0.005  # 1 cm to 5 m, mostly thin
    counts = torch.randint(0, k + 1, (n,), generator=g, dtype=torch.int32)
    pos = torch.stack([torch.rand(n, generator=g) * 18 - 9, torch.rand(n, generator=g) * 38 - 1.5,
                       torch.rand(n, generator=g) * 5 + 0.5], -1).contiguous()
    eul = torch.stack([(torch.rand(n, generator=g) - 0.5) * 1.0, (torch.rand(n, generator=g) - 0.5) * 1.0,
                       (torch.rand(n, generator=g) - 0.5) * 2 * math.pi], -1).contiguous()
    return cyl.contiguous(), counts, pos, eul


@pytest.mark.parametrize("profile,size", [("cpu", None), ("paper", 96)])
def test_taichi_renderer_equals_reference_at_point_sampling(rt, profile, size):
    from cmrl_ti.sim.reference import render_reference
    from cmrl_ti.sim.render import DepthRenderer
    from cmrl_ti.sim.scene_batch import SceneBatch

    cam = dataclasses.replace(CAMERA_PROFILES[profile], sampling="point")
    if size:
        cam = dataclasses.replace(cam, width_px=size, height_px=size)
    n, k = 48, 60
    cyl, counts, pos, eul = _random_batch(n, k, seed=7)
    room = ((-10.0, -2.0, 0.0), (10.0, 38.0, 6.0))
    batch = SceneBatch(cylinders_m=cyl, counts=counts, start_m=pos, goal_m=pos, shortest_path_m=counts.float(),
                       room_min_m=room[0], room_max_m=room[1], min_altitude_m=0.4, scenes=())
    r = DepthRenderer(cam, n)
    depth = r.render(pos, eul, batch, torch.arange(n, dtype=torch.int32))
    ref = render_reference(cam, pos, eul, cyl, counts, *room)
    err = (depth - ref).abs()
    # float32 kernels vs a float64 oracle disagree only on rays grazing a silhouette (a few per 100 k pixels).
    assert (err > 1e-3).float().mean().item() < 2e-4
    assert torch.quantile(err.flatten(), 0.999).item() < 1e-3
    # Culling did its job: far fewer cylinders per camera than in the scene, same image.
    assert r.vis_count.float().mean() < 0.6 * counts.float().mean()


def test_noise_model_is_off_by_default_and_seeded_when_on(rt):
    from cmrl_ti.sim.render import apply_depth_noise

    cam = CAMERA_PROFILES["cpu"]
    assert not cam.noise.enabled
    noisy = dataclasses.replace(cam, noise=DepthNoiseConfig(enabled=True, dropout_prob=0.1))
    base = torch.full((2, 64, 64), 5.0)
    a, b = base.clone(), base.clone()
    apply_depth_noise(a, noisy, torch.Generator().manual_seed(3))
    apply_depth_noise(b, noisy, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    dropped = (a == 0).float().mean().item()
    assert 0.07 < dropped < 0.13
    kept = a[a > 0]
    sigma = noisy.noise.sigma_base_m + noisy.noise.sigma_quadratic_per_m * 25.0
    assert kept.std().item() == pytest.approx(sigma, rel=0.1)


def test_renderer_rejects_wrong_shapes(rt):
    from cmrl_ti.sim.render import DepthRenderer
    from cmrl_ti.sim.scene_batch import pack_scenes

    r = DepthRenderer(ODD, 2)
    with pytest.raises(ValueError, match="cam_pos_w"):
        r.render(torch.zeros(3, 3), torch.zeros(2, 3), pack_scenes([make_scene([])]), torch.zeros(2, dtype=torch.int32))
